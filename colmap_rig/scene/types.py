"""Plain data types of the core: a COLMAP model as numpy arrays, ids mapped to dense indices.

Everything indexed by *index* (0..N-1); the COLMAP *ids* are kept in ``*_id`` arrays for
writing back. Coordinates are about ``Scene.origin``: ``world = local + origin``, so that
georeferenced models (UTM, ECEF: 10⁶–10⁷ m) keep full precision in the core.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from colmap_rig.geometry.se3 import Rigid


@dataclass(frozen=True, kw_only=True)
class CameraTable:
    """C cameras. ``params[c]`` is the COLMAP parameter vector of camera c (its model's order)."""

    camera_id: np.ndarray            # (C,) int64, COLMAP camera ids
    model: tuple[str, ...]           # (C,) COLMAP model names, e.g. "SIMPLE_RADIAL"
    width: np.ndarray                # (C,) int64
    height: np.ndarray               # (C,) int64
    params: tuple[np.ndarray, ...]   # (C,) each (P_c,) float64

    def __len__(self) -> int:
        return len(self.camera_id)

    def index_of(self, camera_id: int) -> int:
        hit = np.flatnonzero(self.camera_id == camera_id)
        if hit.size != 1:
            raise KeyError(f"no camera with id {camera_id}")
        return int(hit[0])


@dataclass(frozen=True, kw_only=True)
class RigLayout:
    """Which image is which sensor of which exposure (frame).

    R rigs, S sensors, F frames, I images. A sensor is one camera (COLMAP: sensor = camera id)
    of one rig; every rig has exactly one reference sensor whose ``sensor_from_rig`` is the
    identity. Every image is one sensor in one frame; a frame holds at most one image per sensor.
    """

    rig_id: np.ndarray               # (R,) int64, ids written to rigs.bin
    rig_ref_sensor: np.ndarray       # (R,) int64 sensor index of each rig's reference sensor
    sensor_rig: np.ndarray           # (S,) int64 rig index
    sensor_camera: np.ndarray        # (S,) int64 camera index (unique: one camera per sensor)
    sensor_name: tuple[str, ...]     # (S,) prefix / sensor label / "camera <id>"
    frame_id: np.ndarray             # (F,) int64, ids written to frames.bin
    frame_rig: np.ndarray            # (F,) int64 rig index
    frame_name: tuple[str, ...]      # (F,) exposure key (image name without prefix, or label)
    image_sensor: np.ndarray         # (I,) int64 sensor index
    image_frame: np.ndarray          # (I,) int64 frame index

    @property
    def sensor_is_ref(self) -> np.ndarray:
        """(S,) bool."""
        out = np.zeros(len(self.sensor_rig), dtype=bool)
        out[self.rig_ref_sensor] = True
        return out

    @property
    def num_sensors(self) -> int:
        return len(self.sensor_rig)

    @property
    def num_frames(self) -> int:
        return len(self.frame_rig)


@dataclass(frozen=True, kw_only=True)
class Scene:
    """A reconstruction: cameras, images, rig layout and poses, 3-D points and observations.

    Poses are held as the rig parametrisation: ``cam_from_world[i] =
    sensor_from_rig[image_sensor[i]] ∘ rig_from_world[image_frame[i]]`` (a model without rigs
    has one trivial rig per camera and one frame per image, so this is general).
    """

    cameras: CameraTable
    image_id: np.ndarray             # (I,) int64 COLMAP image ids
    image_name: tuple[str, ...]      # (I,)
    image_camera: np.ndarray         # (I,) int64 camera index
    keypoints: tuple[np.ndarray, ...]  # (I,) each (K_i, 2): all points2D of image i (pixels)
    layout: RigLayout
    sensor_from_rig: Rigid           # (S,) identity for reference sensors
    rig_from_world: Rigid            # (F,) in local coordinates
    frame_posed: np.ndarray          # (F,) bool: frame registered (has a pose)
    point_id: np.ndarray             # (P,) int64 COLMAP point3D ids
    points_in_world: np.ndarray      # (P, 3) local coordinates (world − origin)
    point_color: np.ndarray          # (P, 3) uint8
    obs_image: np.ndarray            # (M,) int64 image index
    obs_point: np.ndarray            # (M,) int64 point index
    obs_keypoint: np.ndarray         # (M,) int64 index into keypoints[obs_image] (point2D_idx)
    obs_xy: np.ndarray               # (M, 2) measured pixel coordinates (COLMAP: pixel centre at +0.5)
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) world = local + origin

    @property
    def num_images(self) -> int:
        return len(self.image_id)

    @property
    def image_posed(self) -> np.ndarray:
        """(I,) bool."""
        return self.frame_posed[self.layout.image_frame]

    def cam_from_world(self) -> Rigid:
        """Composed pose of every image (I,), in local coordinates (meaningless where unposed)."""
        lay = self.layout
        return self.sensor_from_rig[lay.image_sensor].compose(self.rig_from_world[lay.image_frame])

    def with_changes(self, **changes) -> "Scene":
        """A copy with some fields replaced (dataclasses.replace)."""
        return replace(self, **changes)
