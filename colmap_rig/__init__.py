"""colmap-rig: rig-constrained photogrammetric bundle block adjustment for COLMAP models."""

from colmap_rig._version_check import check_pycolmap

__version__ = "0.1.0"
PYCOLMAP_VERSION = check_pycolmap()
