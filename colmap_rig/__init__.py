"""colmap-rig: rig-constrained photogrammetric bundle block adjustment for COLMAP models."""

# cv2 before pycolmap (see colmap_rig.imageio): a cv2 loaded after pycolmap aborts on writing a PNG
from colmap_rig import imageio as _imageio  # noqa: F401
from colmap_rig._version_check import check_pycolmap  # noqa: E402

__version__ = "0.1.0"
PYCOLMAP_VERSION = check_pycolmap()

from colmap_rig.api import RefineResult, refine, sfm  # noqa: E402  (after the version check)
from colmap_rig.config import RefineOptions, load_options  # noqa: E402
from colmap_rig.io.colmap_model import read_model, write_model  # noqa: E402

__all__ = ["RefineOptions", "RefineResult", "__version__", "load_options", "read_model", "refine", "sfm", "write_model"]
