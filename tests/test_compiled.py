"""numba's worker threads: launched on import with the passive wait policy, environment restored."""

from __future__ import annotations

import os
import subprocess
import sys


def _run(code: str, env: dict) -> str:
    return subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True,
                          text=True).stdout.strip()


def test_threads_launched_on_import_and_the_environment_left_as_it_was():
    code = ("import os, numba, colmap_rig.compiled; "
            "print(os.environ.get('OMP_WAIT_POLICY'), numba.threading_layer() in ('omp', 'tbb', 'workqueue'))")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    assert _run(code, env) == "None True"
    assert _run(code, {**env, "OMP_WAIT_POLICY": "ACTIVE"}) == "ACTIVE True"     # a user's setting is kept
