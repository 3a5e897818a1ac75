"""Conversions between camera models by least squares over a grid of pixels.

- :func:`photogrammetric_from_colmap`: starting values of a :class:`PhotogrammetricCalibration`
  from a COLMAP camera.
- :func:`colmap_from_calibration`: the closest COLMAP model of any calibration (write-back).

Both unproject a grid of pixels covering the image with the source camera to rays, fit the
target's parameters to the (ray, pixel) pairs by Levenberg–Marquardt with the target's own
Jacobians, and report the pixel difference between the fitted target's ``project`` and the
grid pixels: ``rms_px`` = root mean square of the 2-D distance, ``max_px`` its maximum, over the
grid points where both cameras are defined (finite, ray in front, the inverse converged).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np

from colmap_rig.camera.calibration import (Calibration, ColmapCalibration,
                                           PhotogrammetricCalibration)

logger = logging.getLogger(__name__)

# starting values of COLMAP parameters that are neither focal nor principal point
# (FOV's ω has a zero derivative at ω = 0; EUCM with α = 0 is the pinhole)
_COLMAP_START = {"omega": 0.1, "beta": 1.0}
_ROUND_TRIP_PX = 1e-6
# FULL_OPENCV's denominator k4..k6 make the write-back degenerate (the fit drifts to a near
# pole-zero cancellation inside the image for ~0.001 px): held at 0 unless asked
_DEFAULT_HOLD = {"FULL_OPENCV": ("k4", "k5", "k6")}


def _held_columns(calibration: Calibration, hold) -> list[int]:
    """Indices of the parameter names ``hold`` of ``calibration``; ValueError for unknown ones."""
    unknown = [n for n in hold if n not in calibration.param_names]
    if unknown or isinstance(hold, str):
        raise ValueError(f"hold={hold!r}: expected a sequence of parameter names of "
                         f"{calibration.name}: {', '.join(calibration.param_names)}")
    return [calibration.param_names.index(n) for n in hold]


def image_grid(width: int, height: int, grid: tuple[int, int] = (30, 20)) -> np.ndarray:
    """Pixels (grid[0]·grid[1], 2) on a regular grid from the centre of the top-left pixel
    (0.5, 0.5) to the centre of the bottom-right one (W − 0.5, H − 0.5)."""
    nu, nv = grid
    if nu < 2 or nv < 2:
        raise ValueError(f"grid={grid} but expected at least 2 x 2 points")
    u, v = np.meshgrid(np.linspace(0.5, width - 0.5, nu), np.linspace(0.5, height - 0.5, nv))
    return np.column_stack([u.ravel(), v.ravel()])


def _defined_rays(calibration: Calibration, params: np.ndarray, pixels: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(rays (M,3), pixels (M,2)) of the grid pixels that ``calibration`` unprojects to a ray in
    front of the camera that projects back onto the pixel."""
    with np.errstate(all="ignore"):
        rays = calibration.unproject(pixels, params)
        back = calibration.project(rays, params)
    ok = (np.all(np.isfinite(rays), axis=1) & (rays[:, 2] > 0.0)
          & np.all(np.abs(back - pixels) < _ROUND_TRIP_PX, axis=1))
    return rays[ok], pixels[ok]


def _pixel_difference(calibration: Calibration, params: np.ndarray, rays: np.ndarray,
                      pixels: np.ndarray) -> tuple[float, float]:
    """(rms, max) of |calibration.project(rays) − pixels| over the rays it projects (the
    backward models' Newton inverse converged)."""
    with np.errstate(all="ignore"):
        predicted = calibration.project(rays, params)
        check = calibration.residual(rays, predicted, params)[0]
    ok = np.all(np.isfinite(predicted), axis=1) & np.all(np.abs(check) < _ROUND_TRIP_PX, axis=1)
    if not np.any(ok):
        raise ValueError(f"{calibration.name}: the fitted camera projects none of the grid rays")
    dist = np.linalg.norm(predicted[ok] - pixels[ok], axis=1)
    return float(np.sqrt(np.mean(dist * dist))), float(dist.max())


def _grid_rays(source: Calibration, params: np.ndarray, grid: tuple[int, int], target: Calibration
               ) -> tuple[np.ndarray, np.ndarray]:
    """(rays, pixels) of ``source`` over the image grid; ValueError when too few for ``target``."""
    rays, pixels = _defined_rays(source, params, image_grid(source.width, source.height, grid))
    if len(rays) < target.num_params:
        raise ValueError(f"{source.name}: only {len(rays)} grid pixels unproject to rays in "
                         f"front of the camera; cannot fit {target.name}")
    return rays, pixels


def _fit(target: Calibration, rays: np.ndarray, pixels: np.ndarray, p0: np.ndarray, held: list[int],
         what: str) -> tuple[np.ndarray, float, float]:
    """``target``'s parameters (from p0) whose residual vanishes on (rays, pixels), and (rms, max)."""
    def fun(p):
        r, _, J = target.residual(rays, pixels, p)
        return r, J

    params = _least_squares(fun, p0, held, what)
    rms, mx = _pixel_difference(target, params, rays, pixels)
    return params, rms, mx


def _least_squares(residual: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                   p0: np.ndarray, held: list[int], what: str, max_iterations: int = 200
                   ) -> np.ndarray:
    """Levenberg–Marquardt on residual(p) -> (r (N,2), J (N,2,P)) from p0 (P,), columns scaled
    to unit norm, parameters ``held`` kept at p0; steps that raise the cost or make it
    non-finite are rejected. ValueError naming ``what`` when the start is not finite."""
    free = np.setdiff1d(np.arange(len(p0)), held)
    p = p0.astype(np.float64).copy()
    with np.errstate(all="ignore"):
        r, J = residual(p)
    cost = float(np.sum(r * r))
    if not np.isfinite(cost) or not np.all(np.isfinite(J)):
        raise ValueError(f"{what}: residuals at the starting values are not finite")
    lam = 1e-8
    for iteration in range(max_iterations):
        A = J.reshape(-1, len(p))[:, free]
        scale = np.linalg.norm(A, axis=0)
        scale[scale == 0.0] = 1.0
        M = np.vstack([A / scale, np.sqrt(lam) * np.eye(len(free))])
        rhs = np.concatenate([-r.ravel(), np.zeros(len(free))])
        step = np.zeros(len(p))
        step[free] = np.linalg.lstsq(M, rhs, rcond=None)[0] / scale
        with np.errstate(all="ignore"):
            r_new, J_new = residual(p + step)
        cost_new = float(np.sum(r_new * r_new))
        if np.isfinite(cost_new) and np.all(np.isfinite(J_new)) and cost_new <= cost:
            small = cost - cost_new <= 1e-15 * cost or cost_new < 1e-30
            p, r, J, cost = p + step, r_new, J_new, cost_new
            lam = max(lam / 10.0, 1e-12)
            if small:
                break
        else:
            lam *= 10.0
            if lam > 1e12:
                break
    else:
        logger.warning("%s: no convergence after %d iterations", what, max_iterations)
    logger.debug("%s: %d iterations, rms residual %.3g px over %d points", what, iteration + 1,
                 np.sqrt(cost / len(r)), len(r))
    return p


def photogrammetric_from_colmap(colmap: ColmapCalibration, colmap_params: np.ndarray,
                                target: PhotogrammetricCalibration, *,
                                grid: tuple[int, int] = (30, 20), hold: Sequence[str] = ()
                                ) -> tuple[np.ndarray, float, float]:
    """Parameters (P,) of ``target`` that reproduce the COLMAP camera ``colmap_params`` (Q,)
    over a grid of pixels, with the rms and max pixel difference (see module docstring).
    Parameters named in ``hold`` stay at their starting values (distortion and b2: 0).

    ValueError when ``target`` is not photogrammetric, the image sizes differ, too few grid
    pixels unproject, ``hold`` names an unknown parameter, or the residuals at the starting
    values are not finite.
    """
    if not isinstance(target, PhotogrammetricCalibration):
        raise ValueError(f"target {target!r} is not a PhotogrammetricCalibration")
    if not isinstance(colmap, ColmapCalibration):
        raise ValueError(f"source {colmap!r} is not a ColmapCalibration")
    if (colmap.width, colmap.height) != (target.width, target.height):
        raise ValueError(f"image sizes differ: COLMAP {colmap.width}x{colmap.height}, "
                         f"target {target.width}x{target.height}")
    q = np.asarray(colmap_params, dtype=np.float64)
    if q.shape != (colmap.num_params,):
        raise ValueError(f"colmap_params.shape={q.shape} but expected ({colmap.num_params},)")
    rays, pixels = _grid_rays(colmap, q, grid, target)
    fx, fy, cx, cy = _pixel_intrinsics(colmap, q)
    s = target.pixel_size_mm
    p0 = np.zeros(target.num_params)
    backward = target.formulation == "photogrammetric"
    if target.affinity == "none":
        p0[0] = s * 0.5 * (fx + fy)
    else:
        # backward: c·n_x = (1 + b1)·s·fx·n_x; forward: s·fx = c·(1 + b1)
        p0[0] = s * fy
        p0[target.groups["b1"][0]] = fy / fx - 1.0 if backward else fx / fy - 1.0
    p0[1:3] = s * (cx - colmap.width / 2.0), s * (cy - colmap.height / 2.0)

    return _fit(target, rays, pixels, p0, _held_columns(target, hold), f"{target.name} from {colmap.name}")


def _pixel_intrinsics(calibration: Calibration, params: np.ndarray) -> tuple[float, ...]:
    """(fx, fy, cx, cy) in pixels of any calibration, for starting values."""
    if isinstance(calibration, PhotogrammetricCalibration):
        s, c = calibration.pixel_size_mm, params[0]
        b1 = params[calibration.groups["b1"][0]] if "b1" in calibration.groups else 0.0
        aspect = 1.0 / (1.0 + b1) if calibration.formulation == "photogrammetric" else 1.0 + b1
        return (c * aspect / s, c / s, calibration.width / 2.0 + params[1] / s,
                calibration.height / 2.0 + params[2] / s)
    focal = params[list(calibration.groups["focal"])]
    cx, cy = params[list(calibration.groups["principal_point"])]
    return focal[0], focal[-1], cx, cy


def colmap_from_calibration(calibration: Calibration, params: np.ndarray,
                            model_name: str = "FULL_OPENCV", *, grid: tuple[int, int] = (30, 20),
                            hold: Sequence[str] | None = None
                            ) -> tuple[np.ndarray, float, float]:
    """The parameters (Q,) of the COLMAP model ``model_name`` closest to ``calibration`` with
    ``params`` (P,) over a grid of pixels, with the rms and max pixel difference (module
    docstring). ``hold``: COLMAP parameter names kept at their starting values (distortion 0);
    None holds FULL_OPENCV's denominator k4, k5, k6 (nothing for the other models).
    ValueError for unsupported models (``UnsupportedCameraModel``), too few grid pixels,
    unknown ``hold`` names, or residuals that are not finite at the starting values.
    """
    p = np.asarray(params, dtype=np.float64)
    if p.shape != (calibration.num_params,):
        raise ValueError(f"params.shape={p.shape} but expected ({calibration.num_params},)")
    target = ColmapCalibration(model_name, calibration.width, calibration.height)
    held = _held_columns(target, _DEFAULT_HOLD.get(model_name, ()) if hold is None else hold)
    rays, pixels = _grid_rays(calibration, p, grid, target)
    fx, fy, cx, cy = _pixel_intrinsics(calibration, p)
    start = {"f": 0.5 * (fx + fy), "fx": fx, "fy": fy, "cx": cx, "cy": cy, **_COLMAP_START}
    q0 = np.array([start.get(n, 0.0) for n in target.param_names])
    return _fit(target, rays, pixels, q0, held, f"{model_name} from {calibration.name}")
