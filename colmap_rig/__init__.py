"""colmap-rig: rig-constrained photogrammetric bundle block adjustment for COLMAP models.

The public names are imported on first use (PEP 562), so ``import colmap_rig`` and the command
line's ``--version`` / ``--help`` do not load pycolmap, scipy or numba.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_PUBLIC = {
    "RefineResult": "colmap_rig.api", "refine": "colmap_rig.api", "sfm": "colmap_rig.api",
    "RefineOptions": "colmap_rig.config", "load_options": "colmap_rig.config",
    "read_model": "colmap_rig.io.colmap_model", "write_model": "colmap_rig.io.colmap_model",
    "PYCOLMAP_VERSION": "colmap_rig.io",
}

__all__ = ["RefineOptions", "RefineResult", "__version__", "load_options", "read_model", "refine", "sfm", "write_model"]


def __getattr__(name: str):
    if name not in _PUBLIC:
        raise AttributeError(f"module 'colmap_rig' has no attribute {name!r}")
    value = getattr(importlib.import_module(_PUBLIC[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
