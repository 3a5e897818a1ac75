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


_COMPILE_ONE_LOOP = ("import numpy as np; from colmap_rig.solve.kernels import target_blocks; "
                     "print(target_blocks(np.array([0, 1, 1]), np.array([0, 2, 3]), 2)[2])")


def _package_copy(tmp_path):
    """A copy of the package's sources in its own folder (as an installed package would be)."""
    import shutil
    from pathlib import Path

    import colmap_rig

    root = tmp_path / "site"
    shutil.copytree(Path(colmap_rig.__file__).parent, root / "colmap_rig",
                    ignore=shutil.ignore_patterns("__pycache__"))
    return root


def _cache_files(folder):
    return sorted(p.name for p in folder.rglob("*") if p.suffix in (".nbi", ".nbc"))


def test_the_compiled_loops_are_cached_in_the_user_folder_not_in_the_package(tmp_path):
    site = _package_copy(tmp_path)
    env = {k: v for k, v in os.environ.items() if k not in ("COLMAP_RIG_CACHE_DIR", "NUMBA_CACHE_DIR")}
    env.update(PYTHONPATH=str(site), XDG_CACHE_HOME=str(tmp_path / "xdg"), PYTHONDONTWRITEBYTECODE="1")
    assert _run(_COMPILE_ONE_LOOP, env) == "4"
    assert _cache_files(site) == []
    assert any(name.startswith("kernels._count_pairs") for name in _cache_files(tmp_path / "xdg" / "colmap-rig"))
    env["COLMAP_RIG_CACHE_DIR"] = str(tmp_path / "mine")                 # the override wins
    assert _run(_COMPILE_ONE_LOOP, env) == "4"
    assert _cache_files(tmp_path / "mine") != [] and _cache_files(site) == []


def test_without_a_writable_cache_folder_the_loops_compile_and_nothing_is_written(tmp_path):
    site = _package_copy(tmp_path)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR",)}
    env.update(PYTHONPATH=str(site), COLMAP_RIG_CACHE_DIR=str(blocker / "cache"), PYTHONDONTWRITEBYTECODE="1")
    assert _run(_COMPILE_ONE_LOOP, env) == "4"
    assert _cache_files(tmp_path) == []
