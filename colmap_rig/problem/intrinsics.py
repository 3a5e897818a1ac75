"""Intrinsics in the adjustment: calibration groups, free parameters, image-variant deltas and priors.

Cameras are grouped by their :class:`~colmap_rig.camera.calibration.Calibration` (one per COLMAP
model and image size, one per configured photogrammetric camera). Per group: a value table
(C_g, P) of block-invariant parameters, its reduced-system columns (−1 held) and, for
image-variant parameters (paper 001, 3.3), a delta table (G_g, P) — one row per (camera, image
group) — whose deltas add to the block value and carry zero-mean priors. An observation uses
``values[obs_camera] + deltas[obs_delta]`` (no delta where obs_delta is −1).

Configuration keys (``CameraOptions.values``, ``priors``, ``image_variant.prior_sigma``) name a
parameter (``c_mm``, ``fx``, ``K1``) or a group (``focal``, ``principal_point``, ``radial``),
optionally with a unit suffix ``_mm`` / ``_px``: values in the parameter's own unit, except that
the focal length and every σ convert between mm and px through the pixel size.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from colmap_rig.camera.calibration import Calibration, ColmapCalibration, PhotogrammetricCalibration, admissible
from colmap_rig.camera.fitting import colmap_from_calibration, photogrammetric_from_colmap
from colmap_rig.config import CameraModelKind, CameraOptions, ImageVariantOptions
from colmap_rig.csvtable import read_image_groups
from colmap_rig.errors import InputError
from colmap_rig.problem.projection import FUSED_MODELS
from colmap_rig.scene.types import CameraTable, Scene

logger = logging.getLogger(__name__)

_WRITE_BACK_MODEL = "FULL_OPENCV"    # the COLMAP model a photogrammetric camera is written as


@dataclass(frozen=True, kw_only=True)
class IntrinsicsGroup:
    """The observations of the cameras sharing one calibration structure."""

    calibration: Calibration
    cameras: np.ndarray          # (C_g,) scene camera index
    obs: np.ndarray              # (M_g,) problem observation rows, ascending
    obs_camera: np.ndarray       # (M_g,) row of ``cameras``
    columns: np.ndarray          # (C_g, P) int64 reduced-system column, −1 held
    delta_columns: np.ndarray    # (G_g, P) int64 column of each image-variant delta, −1 none
    delta_camera: np.ndarray     # (G_g,) row of ``cameras`` of each delta row
    delta_label: tuple[str, ...]  # (G_g,) image group of each delta row
    obs_delta: np.ndarray        # (M_g,) row of the delta table, −1 for none
    pixel_size_mm: np.ndarray    # (C_g,) mm per px, NaN where unknown

    @property
    def adjusted(self) -> bool:
        """Any block or delta parameter free."""
        return bool(np.any(self.columns >= 0) or np.any(self.delta_columns >= 0))

    @property
    def fused(self) -> bool:
        """Held COLMAP pinhole-family intrinsics: the fused projection kernel applies."""
        return (not self.adjusted and isinstance(self.calibration, ColmapCalibration)
                and self.calibration.name in FUSED_MODELS)


@dataclass(frozen=True, kw_only=True)
class ParameterPriors:
    """Q weighted rows on intrinsics: r = (x − value) / σ, x = values[group][row, param] (or a delta)."""

    group: np.ndarray            # (Q,) group index
    row: np.ndarray              # (Q,) camera row (block value) or delta row
    param: np.ndarray            # (Q,) parameter index
    is_delta: np.ndarray         # (Q,) bool
    value: np.ndarray            # (Q,)
    inv_sigma: np.ndarray        # (Q,)
    column: np.ndarray           # (Q,) reduced-system column
    label: tuple[str, ...]       # (Q,) for reports

    @property
    def num_rows(self) -> int:
        return len(self.group)

    def current(self, values: tuple[np.ndarray, ...], deltas: tuple[np.ndarray, ...]) -> np.ndarray:
        """(Q,) the parameters the rows observe."""
        out = np.empty(self.num_rows)
        for g in np.unique(self.group):
            sel = self.group == g
            d = sel & self.is_delta
            b = sel & ~self.is_delta
            out[b] = values[g][self.row[b], self.param[b]]
            out[d] = deltas[g][self.row[d], self.param[d]]
        return out

    def residual(self, values: tuple[np.ndarray, ...], deltas: tuple[np.ndarray, ...]) -> np.ndarray:
        return (self.current(values, deltas) - self.value) * self.inv_sigma


@dataclass(frozen=True, kw_only=True)
class Intrinsics:
    """All groups, their starting values and priors, and column bookkeeping."""

    groups: tuple[IntrinsicsGroup, ...]
    values: tuple[np.ndarray, ...]     # per group (C_g, P)
    deltas: tuple[np.ndarray, ...]     # per group (G_g, P), zeros at the start
    priors: ParameterPriors
    column_names: tuple[str, ...]      # names of the columns added, in column order
    num_columns: int                   # columns added
    camera_group: np.ndarray           # (C,) group of each scene camera, −1 unobserved
    camera_row: np.ndarray             # (C,) row in its group

    @property
    def adjusted(self) -> bool:
        return any(g.adjusted for g in self.groups)

    @property
    def converted(self) -> bool:
        """Some camera is not a COLMAP calibration (written back as a fitted COLMAP model)."""
        return any(not isinstance(g.calibration, ColmapCalibration) for g in self.groups)


# ---------------------------------------------------------------- configuration resolution


def _options_of_camera(scene: Scene, cameras: tuple[CameraOptions, ...]) -> list[CameraOptions | None]:
    out: list[CameraOptions | None] = [None] * len(scene.cameras)
    for entry in cameras:
        if entry.camera_id == "all":
            return [entry] * len(scene.cameras)
        hit = np.flatnonzero(scene.cameras.camera_id == int(entry.camera_id))
        if hit.size == 0:
            raise InputError(None, f"cameras: no camera with id {entry.camera_id} in the model "
                                   f"(ids: {', '.join(map(str, scene.cameras.camera_id[:20]))})")
        out[int(hit[0])] = entry
    return out


def _pixel_size(entry: CameraOptions | None, width: int) -> float:
    if entry is None:
        return float("nan")
    if entry.pixel_size_mm is not None:
        return float(entry.pixel_size_mm)
    if entry.sensor_size_mm is not None:
        return float(entry.sensor_size_mm[0]) / float(width)
    return float("nan")


def _calibration_of(scene: Scene, c: int, entry: CameraOptions | None, cache: dict) -> tuple[Calibration, np.ndarray]:
    """The calibration of scene camera c and its starting parameters (P,)."""
    cams = scene.cameras
    model, w, h = cams.model[c], int(cams.width[c]), int(cams.height[c])
    key = (model, w, h)
    if key not in cache:
        cache[key] = ColmapCalibration(model, w, h)
    colmap = cache[key]
    params = np.asarray(cams.params[c], dtype=np.float64)
    if entry is None or entry.model == CameraModelKind.COLMAP:
        return colmap, params.copy()
    target = PhotogrammetricCalibration(
        formulation=str(entry.model), pixel_size_mm=_pixel_size(entry, w), width=w, height=h,
        radial=entry.radial, tangential=entry.tangential, affinity=str(entry.affinity))
    try:
        start, rms, worst = photogrammetric_from_colmap(colmap, params, target)
    except ValueError as exc:
        raise InputError(None, f"camera {cams.camera_id[c]}: cannot start {target.name} from its {model} "
                               f"camera: {exc}") from None
    logger.info("camera %d: %s started from its %s camera (fit rms %.3g px, max %.3g px)",
                cams.camera_id[c], target.name, model, rms, worst)
    return target, start


_UNIT_SUFFIX = re.compile(r"^(?P<base>.+?)_(?P<unit>mm|px)$")


def resolve_key(calibration: Calibration, key: str, where: str) -> tuple[tuple[int, ...], str | None]:
    """(parameter indices, unit given or None) of a configuration key."""
    if key in calibration.param_names:
        return (calibration.param_names.index(key),), None
    if key in calibration.groups:
        return tuple(calibration.groups[key]), None
    m = _UNIT_SUFFIX.match(key)
    if m:
        base, unit = m["base"], m["unit"]
        for name in (base, f"{base}_{unit}"):
            if name in calibration.param_names:
                return (calibration.param_names.index(name),), unit
        if base in calibration.groups:
            return tuple(calibration.groups[base]), unit
    known = sorted(set(calibration.groups) | set(calibration.param_names))
    raise InputError(None, f"{where}: {key!r} is not a parameter or group of {calibration.name} "
                           f"(known: {', '.join(known)})")


def _convert(calibration: Calibration, index: int, unit: str | None, value: float, pixel_size: float,
             is_sigma: bool, where: str) -> float:
    """``value`` given in ``unit`` -> the parameter's own unit (mm ↔ px via the pixel size)."""
    own = calibration.param_units[index]
    if unit is None or unit == own:
        return value
    name = calibration.param_names[index]
    convertible = is_sigma or index in calibration.groups.get("focal", ())
    if not convertible or {unit, own} != {"mm", "px"}:
        raise InputError(None, f"{where}: {name} is in {own}, not {unit}")
    if not np.isfinite(pixel_size):
        raise InputError(None, f"{where}: converting {unit} to {own} needs pixel_size_mm or sensor_size_mm")
    return value / pixel_size if own == "px" else value * pixel_size


def _image_labels(scene: Scene, variant: ImageVariantOptions) -> list[str]:
    """(I,) image group label of every scene image."""
    names = scene.image_name
    if variant.group_file is not None:
        path = Path(variant.group_file)
        table = read_image_groups(path)
        missing = [n for n in names if n not in table]
        if missing:
            raise InputError(path, f"image {missing[0]!r} has no group ({len(missing)} images without)")
        return [table[n] for n in names]
    if variant.groups == "image":
        return list(names)
    try:
        pattern = re.compile(variant.groups)
    except re.error as exc:
        raise InputError(None, f"image_variant.groups: invalid regex {variant.groups!r}: {exc}") from None
    out = []
    for n in names:
        m = pattern.search(n)
        if m is None:
            raise InputError(None, f"image_variant.groups: image {n!r} does not match {variant.groups!r}")
        out.append(m.group("group") if "group" in pattern.groupindex else m.group(0))
    return out


def build_intrinsics(scene: Scene, cameras: tuple[CameraOptions, ...], obs_image: np.ndarray,
                     first_column: int) -> Intrinsics:
    """Groups, starting values, free columns (from ``first_column``) and priors for ``scene``'s cameras
    observed by ``obs_image`` (M,) (scene image of each problem observation)."""
    C = len(scene.cameras)
    entries = _options_of_camera(scene, cameras)
    obs_camera = scene.image_camera[obs_image].astype(np.int64)
    observed = np.bincount(obs_camera, minlength=C) > 0
    cache: dict = {}
    calib, start = [None] * C, [None] * C
    for c in np.flatnonzero(observed):
        calib[c], start[c] = _calibration_of(scene, int(c), entries[c], cache)

    # groups: cameras with the same calibration object (COLMAP: same model and size) and free-set
    keys: dict[int, int] = {}
    members: list[list[int]] = []
    objects: list[Calibration] = []
    camera_group = np.full(C, -1, dtype=np.int64)
    for c in np.flatnonzero(observed):
        k = id(calib[c])
        if k not in keys:
            keys[k] = len(members)
            members.append([])
            objects.append(calib[c])
        camera_group[c] = keys[k]
        members[keys[k]].append(int(c))
    camera_row = np.full(C, -1, dtype=np.int64)
    for cams in members:
        camera_row[cams] = np.arange(len(cams))

    column = first_column
    groups, values, deltas, names = [], [], [], []
    prior_rows: list[tuple] = []     # (group, row, param, is_delta, value, inv_sigma, column, label)
    labels_cache: dict[int, list[str]] = {}
    for g, (cal, cams) in enumerate(zip(objects, members)):
        cams_arr = np.asarray(cams, dtype=np.int64)
        P = cal.num_params
        value_table = np.stack([start[c] for c in cams])
        free = np.zeros((len(cams), P), dtype=bool)
        variant = np.zeros((len(cams), P), dtype=bool)
        ps = np.array([_pixel_size(entries[c], int(scene.cameras.width[c])) for c in cams])
        block_priors = []
        for r, c in enumerate(cams):
            entry = entries[c]
            if entry is None:
                continue
            cid = scene.cameras.camera_id[c]
            where = f"cameras (camera {cid})"
            try:
                warnings = admissible(cal, entry.refine)
            except ValueError as exc:
                raise InputError(None, f"{where}: refine {list(entry.refine)}: {exc}") from None
            for w in warnings:
                logger.warning("camera %d: %s", cid, w)
            for name in entry.refine:
                idx, _ = resolve_key(cal, name, f"{where}.refine")
                free[r, list(idx)] = True
            for key, val in entry.values.items():
                idx, unit = resolve_key(cal, key, f"{where}.values")
                if len(idx) != 1:
                    raise InputError(None, f"{where}.values: {key} has {len(idx)} parameters; give them one by one")
                value_table[r, idx[0]] = _convert(cal, idx[0], unit, float(val), ps[r], False, f"{where}.values")
            for key, (val, sig) in entry.priors.items():
                idx, unit = resolve_key(cal, key, f"{where}.priors")
                if len(idx) != 1:
                    raise InputError(None, f"{where}.priors: {key} has {len(idx)} parameters; give them one by one")
                j = idx[0]
                block_priors.append((r, j, _convert(cal, j, unit, float(val), ps[r], False, f"{where}.priors"),
                                     1.0 / _convert(cal, j, unit, float(sig), ps[r], True, f"{where}.priors")))
            if entry.image_variant is not None:
                for name in entry.image_variant.params:
                    idx, _ = resolve_key(cal, name, f"{where}.image_variant.params")
                    variant[r, list(idx)] = True

        columns = np.full((len(cams), P), -1, dtype=np.int64)
        columns[free] = column + np.arange(int(free.sum()))
        for r, j in zip(*np.nonzero(free)):
            names.append(f"intrinsics of camera {scene.cameras.camera_id[cams[r]]}: {cal.param_names[j]}")
        column += int(free.sum())
        for r, j, val, inv in block_priors:
            if columns[r, j] < 0:
                logger.info("camera %d: %s held, its prior is ignored", scene.cameras.camera_id[cams[r]],
                            cal.param_names[j])
                continue
            prior_rows.append((g, r, j, False, val, inv, columns[r, j],
                               f"camera {scene.cameras.camera_id[cams[r]]}: {cal.param_names[j]}"))

        # image-variant deltas: one row per (camera, image group) observed
        in_group = np.flatnonzero(camera_group[obs_camera] == g)
        obs_row = camera_row[obs_camera[in_group]]
        obs_delta = np.full(in_group.size, -1, dtype=np.int64)
        d_cam, d_label, d_cols, d_start = [], [], [], []
        for r in np.flatnonzero(variant.any(axis=1)):
            c = cams[r]
            entry = entries[c]
            opts = entry.image_variant
            if id(opts) not in labels_cache:
                labels_cache[id(opts)] = _image_labels(scene, opts)
            labels = np.asarray(labels_cache[id(opts)], dtype=object)
            mine = np.flatnonzero(obs_row == r)
            obs_labels = labels[obs_image[in_group[mine]]]
            uniq, inverse = np.unique(obs_labels.astype(str), return_inverse=True)
            obs_delta[mine] = len(d_cam) + inverse.ravel()
            sig = np.full(P, np.nan)
            where = f"cameras (camera {scene.cameras.camera_id[c]}).image_variant.prior_sigma"
            for key, s in opts.prior_sigma.items():
                idx, unit = resolve_key(cal, key, where)
                for j in idx:
                    sig[j] = _convert(cal, j, unit, float(s), ps[r], True, where)
            if not (s_ok := np.isfinite(sig[variant[r]]) & (sig[variant[r]] > 0)).all():
                missing = [cal.param_names[j] for j, ok in zip(np.flatnonzero(variant[r]), s_ok) if not ok]
                raise InputError(None, f"{where}: no σ > 0 for the image-variant {', '.join(missing)}")
            for label in map(str, uniq):
                start_delta = np.zeros(P)
                for key, val in entry.image_values.get(label, {}).items():
                    at = f"cameras (camera {scene.cameras.camera_id[c]}).image_values.{label}"
                    idx, unit = resolve_key(cal, key, at)
                    start_delta[idx[0]] = _convert(cal, idx[0], unit, float(val), ps[r], False, at) \
                        - value_table[r, idx[0]]
                d_start.append(np.where(variant[r], start_delta, 0.0))
                cols = np.full(P, -1, dtype=np.int64)
                k = int(variant[r].sum())
                cols[variant[r]] = column + np.arange(k)
                for j in np.flatnonzero(variant[r]):
                    names.append(f"intrinsics of camera {scene.cameras.camera_id[c]}, group {label!r}: "
                                 f"delta {cal.param_names[j]}")
                    prior_rows.append((g, len(d_cam), j, True, 0.0, 1.0 / sig[j], cols[j],
                                       f"camera {scene.cameras.camera_id[c]}, group {label}: delta {cal.param_names[j]}"))
                column += k
                d_cam.append(r)
                d_label.append(str(label))
                d_cols.append(cols)
        delta_columns = np.array(d_cols, dtype=np.int64).reshape(-1, P)
        groups.append(IntrinsicsGroup(
            calibration=cal, cameras=cams_arr, obs=in_group, obs_camera=obs_row, columns=columns,
            delta_columns=delta_columns, delta_camera=np.array(d_cam, dtype=np.int64), delta_label=tuple(d_label),
            obs_delta=obs_delta, pixel_size_mm=ps))
        values.append(value_table)
        deltas.append(np.array(d_start, dtype=np.float64).reshape(delta_columns.shape))

    rows = list(zip(*prior_rows)) if prior_rows else [()] * 8
    priors = ParameterPriors(
        group=np.array(rows[0], dtype=np.int64), row=np.array(rows[1], dtype=np.int64),
        param=np.array(rows[2], dtype=np.int64), is_delta=np.array(rows[3], dtype=bool),
        value=np.array(rows[4], dtype=np.float64), inv_sigma=np.array(rows[5], dtype=np.float64),
        column=np.array(rows[6], dtype=np.int64), label=tuple(rows[7]))
    return Intrinsics(groups=tuple(groups), values=tuple(values), deltas=tuple(deltas), priors=priors,
                      column_names=tuple(names), num_columns=column - first_column,
                      camera_group=camera_group, camera_row=camera_row)


def write_back_cameras(intrinsics: Intrinsics, state, cameras: CameraTable) -> tuple[CameraTable, list[dict]]:
    """The camera table with the adjusted block values: COLMAP calibrations as they are, the others
    as the closest FULL_OPENCV camera (fit over the image). Returns it and, per converted camera,
    {camera_id, model, fit_rms_px, fit_max_px}."""
    models, params = list(cameras.model), list(cameras.params)
    fits = []
    for g, group in enumerate(intrinsics.groups):
        values = state.intrinsics[g]
        for r, c in enumerate(group.cameras):
            if isinstance(group.calibration, ColmapCalibration):
                params[c] = values[r].copy()
                continue
            colmap_params, rms, worst = colmap_from_calibration(group.calibration, values[r], _WRITE_BACK_MODEL)
            models[c], params[c] = _WRITE_BACK_MODEL, np.asarray(colmap_params, dtype=np.float64)
            fits.append({"camera_id": int(cameras.camera_id[c]), "model": _WRITE_BACK_MODEL,
                         "fit_rms_px": float(rms), "fit_max_px": float(worst)})
            logger.info("camera %d: %s written as %s (fit rms %.3g px, max %.3g px)", cameras.camera_id[c],
                        group.calibration.name, _WRITE_BACK_MODEL, rms, worst)
    return replace(cameras, model=tuple(models), params=tuple(params)), fits


def calibration_entries(intrinsics: Intrinsics, state, cameras: CameraTable) -> list[dict]:
    """The adjusted calibrations in the ``cameras:`` schema of the config (held: ``refine: []``), one per
    observed camera; image-variant values as ``image_values`` {group: {parameter: block + delta}}."""
    out = []
    for g, group in enumerate(intrinsics.groups):
        cal = group.calibration
        for r, c in enumerate(group.cameras):
            values = state.intrinsics[g][r]
            entry: dict = {"camera_id": int(cameras.camera_id[c])}
            if isinstance(cal, PhotogrammetricCalibration):
                entry.update(model=cal.formulation, pixel_size_mm=cal.pixel_size_mm, radial=cal.radial,
                             tangential=cal.tangential, affinity=cal.affinity)
            else:
                entry["model"] = "colmap"
            entry["values"] = {n: float(v) for n, v in zip(cal.param_names, values)}
            entry["refine"] = []
            rows = np.flatnonzero(group.delta_camera == r)
            if rows.size:
                free = group.delta_columns[rows] >= 0
                total = values[None, :] + state.intrinsics_delta[g][rows]
                entry["image_values"] = {group.delta_label[k]: {cal.param_names[j]: float(total[i, j])
                                                                for j in np.flatnonzero(free[i])}
                                         for i, k in enumerate(rows)}
            out.append(entry)
    return out


def image_groups(intrinsics: Intrinsics, obs_image: np.ndarray, scene: Scene) -> list[dict]:
    """{image_name, camera_id, group} of every image observed by a camera with image-variant intrinsics
    (the labels of ``calibration_entries``' ``image_values``); ``obs_image`` (M,) scene image per problem row."""
    rows: dict[int, dict] = {}
    for group in intrinsics.groups:
        has = group.obs_delta >= 0
        for i, d in zip(obs_image[group.obs[has]].tolist(), group.obs_delta[has].tolist()):
            if i not in rows:
                rows[i] = {"image_name": scene.image_name[i],
                           "camera_id": int(scene.cameras.camera_id[scene.image_camera[i]]),
                           "group": group.delta_label[d]}
    return [rows[i] for i in sorted(rows)]
