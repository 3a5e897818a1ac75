"""Image files through colmap_rig.imageio: formats and bit depths kept, and the pycolmap/cv2 import order."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from colmap_rig import imageio

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("suffix,dtype,channels", [(".png", np.uint16, 1), (".png", np.uint8, 3),
                                                   (".tif", np.uint16, 1), (".tiff", np.uint16, 3)])
def test_lossless_formats_keep_dtype_and_values(tmp_path, suffix, dtype, channels):
    rng = np.random.default_rng(0)
    shape = (17, 23) if channels == 1 else (17, 23, channels)
    image = rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype)
    imageio.write_image(tmp_path / f"a{suffix}", image)
    back = imageio.read_image(tmp_path / f"a{suffix}", unchanged=True)
    assert back.dtype == dtype and np.array_equal(back, image)


def test_jpeg_quality_is_used(tmp_path):
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, size=(64, 64, 3), dtype=np.uint8)
    imageio.write_image(tmp_path / "lo.jpg", image, jpeg_quality=30)
    imageio.write_image(tmp_path / "hi.jpg", image, jpeg_quality=98)
    assert (tmp_path / "lo.jpg").stat().st_size < (tmp_path / "hi.jpg").stat().st_size
    assert imageio.read_image(tmp_path / "hi.jpg", unchanged=True).dtype == np.uint8


def test_missing_image_is_an_input_error(tmp_path):
    from colmap_rig.errors import InputError

    with pytest.raises(InputError, match="no such image file"):
        imageio.read_image(tmp_path / "nope.png")


def test_png_written_after_pycolmap_was_imported_first(tmp_path):
    """pycolmap before cv2 aborts cv2.imwrite of a PNG; through imageio it is written (by a child process)."""
    code = ("import pycolmap, numpy as np, sys\n"
            "from colmap_rig import imageio\n"
            "assert not imageio.cv2_first()\n"
            "img = np.arange(12 * 10, dtype=np.uint16).reshape(12, 10) * 500\n"
            f"imageio.write_image({str(tmp_path / 'x.png')!r}, img)\n"
            f"assert np.array_equal(imageio.read_image({str(tmp_path / 'x.png')!r}, unchanged=True), img)\n"
            "print('ok')\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() == "ok"


def test_pycolmap_loaded_by_colmap_rig_then_cv2_writes_pngs_in_process(tmp_path):
    """colmap_rig loads the system zlib before pycolmap: cv2 imported afterwards writes PNGs itself."""
    code = ("import colmap_rig.io, pycolmap, numpy as np\n"
            "from colmap_rig.imageio import cv2_first, read_image, write_image\n"
            "assert cv2_first()\n"
            "write_image('a/b.png', np.arange(64, dtype=np.uint8).reshape(8, 8))\n"
            "assert read_image('a/b.png', gray=True)[7, 7] == 63\n"
            "print('ok')\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() == "ok"
