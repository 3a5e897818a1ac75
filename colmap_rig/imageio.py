"""The one entry to OpenCV (cv2) and image files.

pycolmap 4.2.1's ``_core`` exports its bundled zlib symbols; a cv2 loaded *after* it resolves
libpng's ``deflateEnd`` to them and ``cv2.imwrite`` of a PNG aborts the interpreter
(``free(): invalid pointer``). cv2 loaded first is safe, so ``colmap_rig/__init__`` imports this
module before anything touches pycolmap, and every cv2 user imports ``cv2`` from here.
"""

from __future__ import annotations

import sys

# pycolmap already loaded and cv2 not: writing PNGs would abort the process (checked on write)
_LOADED_AFTER_PYCOLMAP = "pycolmap" in sys.modules and "cv2" not in sys.modules

import cv2  # noqa: E402

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from colmap_rig.errors import ColmapRigError, InputError  # noqa: E402

__all__ = ["cv2", "read_image", "write_image"]


def write_image(path: Path, image: np.ndarray) -> None:
    """Write an 8-bit image (H, W) or (H, W, 3) BGR to ``path`` (format from the suffix); folders are made."""
    if _LOADED_AFTER_PYCOLMAP and Path(path).suffix.lower() == ".png":
        raise ColmapRigError("cv2 was imported after pycolmap, and writing a PNG would abort the process: "
                             "import colmap_rig (or cv2) before pycolmap")
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"{image.shape=} {image.dtype=} but expected uint8 (H,W) or (H,W,3)")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise ColmapRigError(f"{path}: could not be written")


def read_image(path: Path, *, gray: bool = False) -> np.ndarray:
    """Read an image as uint8 (H, W) if ``gray`` else (H, W, 3) BGR; an unreadable file raises InputError."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(path, "not a readable image")
    return image
