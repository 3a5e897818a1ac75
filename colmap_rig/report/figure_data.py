"""The arrays the report's figures are drawn from, kept beside report.json so that
``colmap-rig report`` can draw the page again without the adjustment (report_data.npz)."""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

import numpy as np

from colmap_rig.errors import InputError
from colmap_rig.report import figures


@dataclass(frozen=True, kw_only=True)
class FigureData:
    """S sensors, I images, M adjusted image points, M_all scene observations, N exposure offsets."""

    sensor_name: tuple[str, ...]     # (S,)
    sensor_is_ref: np.ndarray        # (S,) bool
    sensor_size: np.ndarray          # (S, 2) image width, height [px]
    image_sensor: np.ndarray         # (I,)
    image_frame: np.ndarray          # (I,)
    obs_sensor: np.ndarray           # (M,) of the adjusted image points
    obs_xy: np.ndarray               # (M, 2) measured [px]
    v_px: np.ndarray                 # (M, 2) final residuals measured − projected [px]
    scene_obs_image: np.ndarray      # (M_all,) every observation of the scene (matches matrix)
    scene_obs_point: np.ndarray      # (M_all,)
    num_points: int
    offset_sensor: np.ndarray        # (N,) per-exposure relative-orientation offsets (paper 000 Fig. 13)
    offset_rotation_arcsec: np.ndarray   # (N, 3)
    offset_centre: np.ndarray        # (N, 3)
    has_offsets: bool                # False: the input images' poses were not at hand
    cost_history: np.ndarray         # (K,)
    # per image point and image, for the residuals drawn on the images (absent from older report_data.npz)
    obs_image: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))   # (M,) image of each point
    obs_statistic: np.ndarray = field(default_factory=lambda: np.zeros(0))   # (M,) outlier test T, NaN untested
    outlier_threshold: float = float("nan")                                  # T above it: flagged
    image_name: tuple[str, ...] = ()                                         # (I,)
    image_size: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))  # (I, 2) width, height


def figure_data(outcome) -> FigureData:
    """FigureData of a ``pipeline.RefineOutcome``."""
    rs, problem = outcome.rig_scene, outcome.problem
    lay = rs.layout
    image_r, _ = problem.residuals(outcome.solution.state)
    tests = getattr(outcome, "observation_tests", None)
    statistic = np.full(len(problem.obs_image), np.nan) if tests is None else np.asarray(tests["statistic"])
    threshold = (outcome.report.get("outliers") or {}).get("threshold", float("nan"))
    inp = outcome.input_scene
    if inp is not None:
        if inp.num_images != rs.num_images:
            raise ValueError(f"input_scene has {inp.num_images} images but the outcome {rs.num_images}")
        sensor, _, rot, ctr = figures.exposure_offsets(inp.cam_from_world(), inp.image_posed, lay,
                                                       rs.sensor_from_rig, scale=outcome.grouped.averaging.scale)
    else:
        sensor, rot, ctr = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    return FigureData(
        sensor_name=tuple(lay.sensor_name), sensor_is_ref=lay.sensor_is_ref,
        sensor_size=np.stack([rs.cameras.width, rs.cameras.height], axis=1)[lay.sensor_camera],
        image_sensor=lay.image_sensor, image_frame=lay.image_frame,
        obs_sensor=lay.image_sensor[problem.obs_image], obs_xy=problem.obs_xy,
        v_px=-image_r * problem.obs_sigma_px[:, None], scene_obs_image=rs.obs_image, scene_obs_point=rs.obs_point,
        num_points=len(rs.point_id), offset_sensor=sensor, offset_rotation_arcsec=rot, offset_centre=ctr,
        has_offsets=inp is not None, cost_history=np.asarray(outcome.solution.summary.cost_history),
        obs_image=problem.obs_image, obs_statistic=statistic, outlier_threshold=float(threshold),
        image_name=tuple(rs.image_name),
        image_size=np.stack([rs.cameras.width, rs.cameras.height], axis=1)[rs.image_camera])


def save_figure_data(path: Path, data: FigureData) -> None:
    """Write ``data`` as a numpy archive (no pickles)."""
    arrays = {f.name: np.asarray(getattr(data, f.name)) for f in fields(FigureData)}
    arrays["sensor_name"] = np.array(data.sensor_name, dtype=str)
    arrays["image_name"] = np.array(data.image_name, dtype=str)
    np.savez_compressed(path, **arrays)


def load_figure_data(path: Path) -> FigureData:
    """Read a report_data.npz written by :func:`save_figure_data`."""
    try:
        with np.load(path, allow_pickle=False) as z:
            values = {f.name: z[f.name] for f in fields(FigureData)
                      if f.name in z.files or (f.default is MISSING and f.default_factory is MISSING)}
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(path, f"cannot read the report data ({exc}); was it written by colmap-rig refine?") from None
    values["sensor_name"] = tuple(str(x) for x in values["sensor_name"])
    if "image_name" in values:
        values["image_name"] = tuple(str(x) for x in values["image_name"])
    if "outlier_threshold" in values:
        values["outlier_threshold"] = float(values["outlier_threshold"])
    values["num_points"] = int(values["num_points"])
    values["has_offsets"] = bool(values["has_offsets"])
    return FigureData(**values)
