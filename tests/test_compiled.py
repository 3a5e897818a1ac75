"""The compiled loops' library: built beside no source, found when installed, OpenMP's passive
wait policy set for its runtime only (the environment left as it was)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import colmap_rig

_LOAD = "import colmap_rig.compiled as c; print(c.LIBRARY._name)"


def _run(code: str, env: dict) -> str:
    """``code``'s output in a new interpreter, started outside the source folder (so PYTHONPATH decides)."""
    return subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True,
                          cwd=os.sep).stdout.strip()


def _environment(**settings: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("COLMAP_RIG_CACHE_DIR", "OMP_WAIT_POLICY")}
    env.update(PYTHONDONTWRITEBYTECODE="1", **settings)
    return env


def _package_copy(tmp_path: Path) -> Path:
    """The package's sources, without a built library, in their own folder (a source checkout)."""
    root = tmp_path / "site"
    shutil.copytree(Path(colmap_rig.__file__).parent, root / "colmap_rig",
                    ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    return root


def _files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()}


def test_the_wait_policy_is_set_for_the_runtime_and_the_environment_left_as_it_was():
    code = "import os, colmap_rig.compiled; print(os.environ.get('OMP_WAIT_POLICY'))"
    here = str(Path(colmap_rig.__file__).parents[1])
    assert _run(code, _environment(PYTHONPATH=here)) == "None"
    assert _run(code, _environment(PYTHONPATH=here, OMP_WAIT_POLICY="ACTIVE")) == "ACTIVE"     # a user's setting is kept


def test_a_source_checkout_builds_into_the_user_cache_folder_not_beside_the_sources(tmp_path):
    site = _package_copy(tmp_path)
    sources = _files(site)
    env = _environment(PYTHONPATH=str(site), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    library = Path(_run(_LOAD, env))
    assert library.parent == tmp_path / "xdg" / "colmap-rig" and library.name.startswith("kernels-")
    assert _files(site) == sources
    assert Path(_run(_LOAD, env)) == library                                   # built once, then reused
    env["COLMAP_RIG_CACHE_DIR"] = str(tmp_path / "mine")                       # the override wins
    assert Path(_run(_LOAD, env)).parent == tmp_path / "mine"


def test_without_a_writable_cache_folder_it_builds_in_the_temporary_folder(tmp_path):
    site = _package_copy(tmp_path)
    sources = _files(site)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    env = _environment(PYTHONPATH=str(site), COLMAP_RIG_CACHE_DIR=str(blocker / "cache"),
                       TMPDIR=str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    assert Path(_run(_LOAD, env)).parent == tmp_path / "tmp"
    assert _files(site) == sources


def test_the_library_built_at_install_time_is_used(tmp_path):
    site = _package_copy(tmp_path)
    from colmap_rig.compiled import CFLAGS, SOURCE

    built = site / "colmap_rig" / f"_kernels{sysconfig.get_config_var('EXT_SUFFIX')}"
    subprocess.run(["cc", *CFLAGS, "-shared", str(SOURCE), "-o", str(built)], check=True)
    env = _environment(PYTHONPATH=str(site), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert Path(_run(_LOAD, env)) == built
    assert not (tmp_path / "xdg").exists() or not any((tmp_path / "xdg").rglob("kernels-*"))


def test_every_signature_has_the_c_functions_number_and_kinds_of_arguments():
    """Each loop's ctypes signature matches its definition in _kernels.c: one kind per parameter, i64 as q,
    int as i, pointers as p (a missing argument reads garbage and crashes inside the loop)."""
    import re

    from colmap_rig import compiled

    source = (Path(colmap_rig.__file__).parent / "_kernels.c").read_text()
    for name, kinds in compiled._SIGNATURES.items():
        found = re.search(r"^\w[\w\s\*]*\b" + name + r"\(([^)]*)\)\s*\{", source, flags=re.M)
        assert found, name
        params = [p.strip() for p in found.group(1).split(",")]
        expected = "".join("p" if "*" in p else "q" if p.startswith(("i64", "const i64")) else "i" for p in params)
        assert kinds == expected, (name, kinds, expected)
