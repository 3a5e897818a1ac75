"""A block without priors whose reduced system is dense is refined, statistics and report.html
included, without importing scipy (any of its Python modules costs 20–30 MiB and 0.3–0.45 s: the whole
gap between our peak memory and pycolmap's on small blocks). The dense Cholesky comes from numpy's BLAS
(solve/lapack.py), the distributions from colmap_rig/distributions.py; priors and the sparse path use
scipy.sparse."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
NOT_IMPORTED = "scipy"             # the module that must stay out of sys.modules (and its submodules)

_REFINE = """
import json, sys
from pathlib import Path
from colmap_rig.cli import main
from colmap_rig.io.colmap_model import write_model
from colmap_rig.simulate.generic import generic_block

tmp = Path(sys.argv[1])
block = generic_block(num_rigs=1, num_cameras_per_rig=3, num_frames_per_rig=6, num_points3D=200, seed=4)
write_model(block.observed, tmp / "model")
assert main(["-q", "refine", str(tmp / "model"), str(tmp / "out")]) == 0
report = json.loads((tmp / "out" / "report.json").read_text())
name = sys.argv[2]
print(json.dumps({"linear_solver": report["solver"]["linear_solver"], "html": (tmp / "out" / "report.html").exists(),
                  "loaded": sorted(m for m in sys.modules if m == name or m.startswith(name + "."))}))
"""


def test_a_dense_block_without_priors_does_not_import_scipy(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    run = subprocess.run([sys.executable, "-c", _REFINE, str(tmp_path), NOT_IMPORTED], env=env, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["linear_solver"] == "dense" and out["html"]
    assert out["loaded"] == []
