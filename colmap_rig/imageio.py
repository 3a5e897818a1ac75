"""The one entry point to OpenCV's image files: reading, writing, encoding, with the import-order guard.

pycolmap and OpenCV's wheels each bring a zlib; with pycolmap loaded *before* cv2, zlib's
``deflateEnd`` inside ``cv2.imwrite``/``cv2.imencode`` of a PNG frees a pointer of the other
copy and the interpreter aborts (``free(): invalid pointer``). Importing cv2 first works, so
``colmap_rig/__init__.py`` imports this module before anything imports pycolmap. When a caller
imported pycolmap before colmap_rig (the Python API), writes that may deflate (PNG, TIFF) go to a
child interpreter that loads cv2 alone (:func:`cv2_first` tells which case this process is; the child
is a plain subprocess, so scripts need no ``if __name__ == "__main__"`` guard).
"""

from __future__ import annotations

import atexit
import logging
import pickle
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from colmap_rig.errors import InputError

_CV2_FIRST = "pycolmap" not in sys.modules   # pycolmap already loaded: assume the aborting order

import cv2  # noqa: E402  (after the import-order check)

logger = logging.getLogger(__name__)

JPEG_QUALITY = 95                   # default quality of the JPEGs written (undistorted images)
_DEFLATING = (".png", ".tif", ".tiff")
# the child: one (path, image, params) request after the other on stdin, True/False back on stdout
_CHILD = ("import pickle, sys, cv2\n"
          "while True:\n"
          "    try:\n"
          "        path, image, params = pickle.load(sys.stdin.buffer)\n"
          "    except EOFError:\n"
          "        break\n"
          "    pickle.dump(bool(cv2.imwrite(path, image, params)), sys.stdout.buffer)\n"
          "    sys.stdout.buffer.flush()\n")
_child: subprocess.Popen | None = None
_child_lock = threading.Lock()


def cv2_first() -> bool:
    """True when cv2 was loaded before pycolmap in this process (PNG writes are safe here)."""
    return _CV2_FIRST


def read_image(path: Path) -> np.ndarray:
    """The image as stored: (H, W) or (H, W, C) in BGR(A) order, its own dtype (uint8, uint16, float32)."""
    path = Path(path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        why = "no such file" if not path.exists() else "not an image OpenCV can read"
        raise InputError(path, f"cannot read the image: {why}")
    return image


def _write_in_child(path: str, image: np.ndarray, params: list[int]) -> bool:
    """cv2.imwrite in the child interpreter (started on first use, ended at exit)."""
    global _child
    with _child_lock:
        if _child is None or _child.poll() is not None:
            logger.info("pycolmap was imported before cv2: PNG/TIFF files are written by a child process")
            _child = subprocess.Popen([sys.executable, "-c", _CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
            atexit.register(_child.stdin.close)
        try:
            pickle.dump((path, np.ascontiguousarray(image), params), _child.stdin)
            _child.stdin.flush()
            return bool(pickle.load(_child.stdout))
        except (BrokenPipeError, EOFError):
            raise OSError(f"{path}: the image writer process ended (exit code {_child.poll()})") from None


def write_image(path: Path, image: np.ndarray, *, jpeg_quality: int = JPEG_QUALITY) -> None:
    """Write ``image`` (as :func:`read_image` returns it) in the format of ``path``'s suffix, keeping its
    dtype (16-bit PNG/TIFF stay 16-bit); JPEG at ``jpeg_quality``. Raises OSError when OpenCV refuses."""
    path = Path(path)
    suffix = path.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if suffix in (".jpg", ".jpeg") else []
    if _CV2_FIRST or suffix not in _DEFLATING:
        ok = bool(cv2.imwrite(str(path), image, params))
    else:                            # pycolmap came first: deflate in a process that loaded cv2 first
        ok = _write_in_child(str(path), image, params)
    if not ok:
        raise OSError(f"{path}: OpenCV could not write a {image.dtype} image of shape {image.shape}")


def encode_jpeg(image: np.ndarray, quality: int = 80) -> bytes:
    """An 8-bit (H, W) or BGR (H, W, 3) image as JPEG bytes (no zlib involved: safe in any import order)."""
    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"cannot encode a {image.dtype} image of shape {image.shape} as JPEG")
    return buffer.tobytes()
