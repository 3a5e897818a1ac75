"""The one entry to OpenCV (cv2) and image files: reading, writing, encoding, with the import-order guard.

pycolmap 4.2.1's ``_core`` exports its bundled zlib symbols; loaded before any other zlib, it
takes over the deflate calls of cv2's libpng and ``cv2.imwrite``/``cv2.imencode`` of a PNG aborts
the interpreter (``free(): invalid pointer``). colmap_rig imports pycolmap only through
``colmap_rig._version_check``, which loads the system zlib first, and with it cv2 is safe in
either order (so the CLI and ``import colmap_rig`` need not load cv2 at all). When a caller
imported pycolmap before colmap_rig and cv2 (the Python API), writes that may deflate (PNG, TIFF)
go to a child interpreter that loads cv2 alone (a plain subprocess: scripts need no
``if __name__ == "__main__"`` guard); :func:`cv2_first` tells which case this process is.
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

from colmap_rig import _version_check
from colmap_rig.config import JPEG_QUALITY
from colmap_rig.errors import ColmapRigError, InputError

# pycolmap loaded before any zlib and cv2: writing PNGs here would abort the process (checked on write)
_LOADED_AFTER_PYCOLMAP = ("pycolmap" in sys.modules and "cv2" not in sys.modules
                          and not _version_check.ZLIB_BEFORE_PYCOLMAP)

import cv2  # noqa: E402  (after the import-order check)

__all__ = ["JPEG_QUALITY", "as_8bit", "cv2", "cv2_first", "encode_jpeg", "read_image", "write_image"]

logger = logging.getLogger(__name__)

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
    """True when PNG writes are safe in this process (cv2 or the system zlib was loaded before pycolmap)."""
    return not _LOADED_AFTER_PYCOLMAP


def read_image(path: Path, *, gray: bool = False, unchanged: bool = False) -> np.ndarray:
    """Read an image as uint8 (H, W) if ``gray`` else (H, W, 3) BGR; ``unchanged``: as stored, (H, W) or
    (H, W, C) in its own dtype (uint8, uint16, float32). An unreadable file raises InputError."""
    flag = cv2.IMREAD_UNCHANGED if unchanged else cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR
    image = cv2.imread(str(path), flag)
    if image is None:
        raise InputError(path, "no such image file" if not Path(path).exists() else "not a readable image")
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
            raise ColmapRigError(f"{path}: the image writer process ended (exit code {_child.poll()})") from None


def write_image(path: Path, image: np.ndarray, *, jpeg_quality: int = JPEG_QUALITY) -> None:
    """Write ``image`` (H, W) or (H, W, C) BGR(A) in the format of ``path``'s suffix, keeping its dtype
    (16-bit PNG/TIFF stay 16-bit); JPEG at ``jpeg_quality``; folders are made."""
    path = Path(path)
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise ValueError(f"{image.shape=} but expected (H,W) or (H,W,C)")
    suffix = path.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if suffix in (".jpg", ".jpeg") else []
    path.parent.mkdir(parents=True, exist_ok=True)
    if _LOADED_AFTER_PYCOLMAP and suffix in _DEFLATING:   # deflate in a process that loaded cv2 first
        ok = _write_in_child(str(path), image, params)
    else:
        ok = bool(cv2.imwrite(str(path), image, params))
    if not ok:
        raise ColmapRigError(f"{path}: could not be written (a {image.dtype} image of shape {image.shape})")


def as_8bit(image: np.ndarray, *, gray: bool = False) -> np.ndarray:
    """An 8-bit view of any image (alpha dropped): BGR (H, W, 3), or (H, W) if ``gray``; 16-bit and float
    images are stretched between their 0.5 and 99.5 percentiles."""
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
    if image.dtype != np.uint8:
        lo, hi = np.percentile(image, [0.5, 99.5])
        image = np.clip((image.astype(np.float32) - lo) * (255.0 / max(hi - lo, 1e-12)), 0, 255).astype(np.uint8)
    if gray:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image


def encode_jpeg(image: np.ndarray, quality: int = 80) -> bytes:
    """An 8-bit (H, W) or BGR (H, W, 3) image as JPEG bytes (no zlib involved: safe in any import order)."""
    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"cannot encode a {image.dtype} image of shape {image.shape} as JPEG")
    return buffer.tobytes()
