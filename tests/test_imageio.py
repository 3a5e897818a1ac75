"""The cv2-before-pycolmap guard: in a fresh interpreter, pycolmap then colmap_rig then a PNG write."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str, tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT)}, timeout=120)


def test_png_written_after_colmap_rig_then_pycolmap(tmp_path):
    code = ("import colmap_rig, pycolmap, numpy as np\n"
            "from colmap_rig.imageio import read_image, write_image\n"
            "write_image('a/b.png', np.arange(64, dtype=np.uint8).reshape(8, 8))\n"
            "assert read_image('a/b.png', gray=True)[7, 7] == 63\n"
            "print('ok')\n")
    done = _run(code, tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_png_refused_with_one_line_when_pycolmap_came_first(tmp_path):
    code = ("import pycolmap, numpy as np\n"
            "from colmap_rig.imageio import write_image\n"
            "from colmap_rig.errors import ColmapRigError\n"
            "try:\n"
            "    write_image('b.png', np.zeros((4, 4), np.uint8))\n"
            "except ColmapRigError as exc:\n"
            "    print('refused:', exc)\n")
    done = _run(code, tmp_path)
    assert done.returncode == 0, done.stderr
    assert "import colmap_rig (or cv2) before pycolmap" in done.stdout
    assert not (tmp_path / "b.png").exists()
