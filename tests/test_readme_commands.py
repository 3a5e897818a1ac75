"""The README's quick-start commands are what CI runs: `.ci/run` holds them verbatim, in order."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_quick_start_lines_in_order():
    readme = (ROOT / "README.md").read_text()
    quick_start = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    demo_line, test_line = re.findall(r"```bash\n(.+?)\n```", quick_start)[:2]
    assert "colmap-rig demo" in demo_line and "pytest" in test_line
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line and not line.startswith("#")]
    assert ci.index(demo_line) < ci.index(test_line) < ci.index(".venv/bin/colmap-rig --help")
