"""The one entry point to OpenCV's image files: reading, writing, encoding, with the import-order guard.

pycolmap and OpenCV's wheels each bring a zlib; with pycolmap loaded *before* cv2, zlib's
``deflateEnd`` inside ``cv2.imwrite``/``cv2.imencode`` of a PNG frees a pointer of the other
copy and the interpreter aborts (``free(): invalid pointer``). Importing cv2 first works, so
``colmap_rig/__init__.py`` imports this module before anything imports pycolmap. When a caller
imported pycolmap before colmap_rig (the Python API), writes that may deflate (PNG, TIFF) go to a
worker process started by ``spawn`` that imports this module first (:func:`cv2_first`).
"""

from __future__ import annotations

import logging
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from colmap_rig.errors import InputError

_CV2_FIRST = "pycolmap" not in sys.modules   # pycolmap already loaded: assume the aborting order

import cv2  # noqa: E402  (after the import-order check)

logger = logging.getLogger(__name__)

JPEG_QUALITY = 95                   # default quality of the JPEGs written (undistorted images)
_DEFLATING = (".png", ".tif", ".tiff")
_worker: ProcessPoolExecutor | None = None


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


def _write_here(path: str, image: np.ndarray, params: list[int]) -> bool:
    return bool(cv2.imwrite(path, image, params))


def write_image(path: Path, image: np.ndarray, *, jpeg_quality: int = JPEG_QUALITY) -> None:
    """Write ``image`` (as :func:`read_image` returns it) in the format of ``path``'s suffix, keeping its
    dtype (16-bit PNG/TIFF stay 16-bit); JPEG at ``jpeg_quality``. Raises OSError when OpenCV refuses."""
    global _worker
    path = Path(path)
    suffix = path.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if suffix in (".jpg", ".jpeg") else []
    if _CV2_FIRST or suffix not in _DEFLATING:
        ok = _write_here(str(path), image, params)
    else:                            # pycolmap came first: deflate in a process that loaded cv2 first
        if _worker is None:
            import multiprocessing

            logger.info("pycolmap was imported before cv2: PNG/TIFF files are written by a worker process")
            _worker = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        ok = _worker.submit(_write_here, str(path), image, params).result()
    if not ok:
        raise OSError(f"{path}: OpenCV could not write a {image.dtype} image of shape {image.shape}")


def encode_jpeg(image: np.ndarray, quality: int = 80) -> bytes:
    """An 8-bit (H, W) or BGR (H, W, 3) image as JPEG bytes (no zlib involved: safe in any import order)."""
    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"cannot encode a {image.dtype} image of shape {image.shape} as JPEG")
    return buffer.tobytes()
