"""What a grouping source says, as plain data: a parsed rig config or frame map.

``colmap_rig.io`` reads the files into these; ``scene.grouping`` consumes them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class RigConfigCamera:
    """One sensor of a rig config. Rotation is a unit quaternion [w, x, y, z] (normalised on reading)."""

    image_prefix: str
    ref_sensor: bool = False
    cam_from_rig_rotation: tuple[float, float, float, float] | None = None   # [w, x, y, z]
    cam_from_rig_translation: tuple[float, float, float] | None = None
    camera_model_name: str | None = None
    camera_params: tuple[float, ...] | None = None

    @property
    def has_pose(self) -> bool:
        return self.cam_from_rig_rotation is not None


@dataclass(frozen=True, kw_only=True)
class RigConfigRig:
    """One rig: its cameras in file order, exactly one with ``ref_sensor``."""

    cameras: tuple[RigConfigCamera, ...]

    @property
    def ref_index(self) -> int:
        return next(k for k, cam in enumerate(self.cameras) if cam.ref_sensor)


@dataclass(frozen=True, kw_only=True)
class FrameMapRow:
    """One CSV row; ``line`` is its 1-based line number in the file (for error messages)."""

    line: int
    image_name: str
    sensor: str
    frame: str
    rig: str | None = None      # None when the file has no rig column
