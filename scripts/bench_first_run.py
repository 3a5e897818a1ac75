"""First run against warm run of the command line, from a fresh clone with an empty cache.

    python scripts/bench_first_run.py [--repo .] [--keep]

Clones the repository's HEAD into a temporary folder, makes a venv and ``pip install .`` there
(timed: the compiled loops are built here), then with an empty ``XDG_CACHE_HOME`` runs twice each:
``colmap-rig demo`` and ``colmap-rig refine`` of the simulated Maltese-cross block (400 images,
default report). Prints install time, first and warm wall time of each command and their ratio,
and the load average before each run (the machine may be shared: ratios of runs side by side
mean more than absolute times). Needs the package index that ``pip`` is configured with.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _timed(command: list[str], env: dict, cwd: Path) -> float:
    load = os.getloadavg()[0]
    start = time.perf_counter()
    subprocess.run(command, env=env, cwd=cwd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    print(f"  {wall:7.2f} s  load {load:4.1f}  {' '.join(Path(c).name if i == 0 else c for i, c in enumerate(command))}",
          flush=True)
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repo", type=Path, default=Path(__file__).resolve().parents[1])
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder (its path is printed)")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="colmap_rig_first_run_"))
    try:
        clone = tmp / "clone"
        subprocess.run(["git", "clone", "-q", str(args.repo), str(clone)], check=True)
        commit = subprocess.run(["git", "-C", str(clone), "rev-parse", "--short", "HEAD"], check=True,
                                capture_output=True, text=True).stdout.strip()
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "COLMAP_RIG_CACHE_DIR")}
        env["XDG_CACHE_HOME"] = str(tmp / "cache")
        print(f"fresh clone of {args.repo} at {commit} in {tmp}, {os.cpu_count()} cores")
        subprocess.run([sys.executable, "-m", "venv", str(clone / ".venv")], check=True)
        bin_ = clone / ".venv" / "bin"
        install = _timed([str(bin_ / "pip"), "install", "-q", "."], env, clone)
        cli = str(bin_ / "colmap-rig")
        _timed([cli, "simulate", "maltese", str(tmp / "maltese")], env, clone)
        rows = []
        for name, command in (("demo", [cli, "demo", str(tmp / "demo")]),
                              ("refine maltese", [cli, "refine", str(tmp / "maltese" / "model"), str(tmp / "out"),
                                                  "--rig-config", str(tmp / "maltese" / "rig_config.json"),
                                                  "--overwrite"])):
            first = _timed(command, env, clone)
            warm = _timed(command, env, clone)
            rows.append((name, first, warm))
        print(f"\npip install . {install:.1f} s")
        print(f"{'command':16s} {'first s':>8s} {'warm s':>8s} {'first/warm':>10s}")
        for name, first, warm in rows:
            print(f"{name:16s} {first:8.2f} {warm:8.2f} {first / warm:10.2f}")
    finally:
        if args.keep:
            print(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
