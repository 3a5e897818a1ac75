"""Refuse a pycolmap outside the tested range with a clear message (its rig API moves)."""

from __future__ import annotations

# Load the system zlib before pycolmap: pycolmap 4.2.1's _core exports its bundled zlib-ng symbols
# (deflate, deflateInit2_, ...), and a zlib first loaded after it (Pillow writing matplotlib's PNGs,
# zlib.compress) resolved to them and corrupted the heap — the process aborted.
import zlib  # noqa: F401
# (the same early zlib keeps cv2's PNG and TIFF writes safe when pycolmap was loaded first)
import signal
import sys
import threading

# True when this module, and so the zlib above, was loaded before pycolmap (colmap_rig.imageio reads it)
ZLIB_BEFORE_PYCOLMAP = "pycolmap" not in sys.modules

SUPPORTED = ((4, 2), (4, 3))  # [min, max)


def check_pycolmap() -> str:
    """Return pycolmap's version; raise ImportError naming the supported range otherwise."""
    term = signal.getsignal(signal.SIGTERM)
    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - exercised only on broken installs
        raise ImportError("colmap-rig needs pycolmap>=4.2,<4.3: pip install 'pycolmap>=4.2,<4.3'") from exc
    if threading.current_thread() is threading.main_thread() and term is not None:
        signal.signal(signal.SIGTERM, term)   # pycolmap's failure handler took SIGTERM over (glog's stack dump)
    version = getattr(pycolmap, "__version__", "0")
    parts = tuple(int(p) for p in version.split(".")[:2] if p.isdigit())
    if not (SUPPORTED[0] <= parts < SUPPORTED[1]):
        raise ImportError(
            f"colmap-rig is tested with pycolmap>=4.2,<4.3 but pycolmap {version} is installed: "
            "pip install 'pycolmap>=4.2,<4.3'")
    return version
