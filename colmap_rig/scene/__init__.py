"""Scene and RigLayout types; grouping images into rigs and exposures."""

from colmap_rig.scene.types import CameraTable, RigLayout, Scene

__all__ = ["CameraTable", "RigLayout", "Scene"]
