"""Start-up: ``import colmap_rig`` and the command line's parser load none of the heavy modules
(pycolmap, scipy, numba, matplotlib: 2.4 s of imports before ``--version`` printed), and the
public names still resolve on first use."""

from __future__ import annotations

import subprocess
import sys

HEAVY = ("pycolmap", "scipy", "numba", "matplotlib", "cv2")


def _loaded_heavy_modules(code: str) -> list[str]:
    probe = code + f"; import sys; print(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})))"
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True).stdout
    return eval(out.strip().splitlines()[-1])


def test_import_and_parser_load_no_heavy_module():
    assert _loaded_heavy_modules("import colmap_rig") == []
    assert _loaded_heavy_modules("import colmap_rig.cli; colmap_rig.cli.build_parser()") == []
    code = ("import contextlib, io, colmap_rig.cli\n"
            "for argv in (['--version'], ['--help'], ['refine', '--help']):\n"
            "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
            "        colmap_rig.cli.main(argv)\n"
            "pass")
    assert _loaded_heavy_modules(code) == []


def test_the_public_names_load_on_first_use():
    import colmap_rig
    from colmap_rig.io import PYCOLMAP_VERSION

    assert colmap_rig.refine.__module__ == "colmap_rig.api"
    assert colmap_rig.RefineOptions.__module__ == "colmap_rig.config"
    assert colmap_rig.PYCOLMAP_VERSION == PYCOLMAP_VERSION
    assert set(colmap_rig.__all__) <= set(dir(colmap_rig))
