"""The arrays the report's figures are drawn from, kept beside report.json so that
``colmap-rig report`` can draw the page again without the adjustment (report_data.npz)."""

from __future__ import annotations

import zipfile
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
    """Write ``data`` as a numpy archive (no pickles), uncompressed: deflating it took 5.3 s of a
    real 740k-observation ``refine`` for about half its size."""
    arrays = {f.name: np.asarray(getattr(data, f.name)) for f in fields(FigureData)}
    arrays["sensor_name"] = np.array(data.sensor_name, dtype=str)
    arrays["image_name"] = np.array(data.image_name, dtype=str)
    np.savez(path, **arrays)


# per array: its shape (letters are sizes that must agree between arrays) and dtype kinds
_SCHEMA = {
    "sensor_name": (("S",), "U"), "sensor_is_ref": (("S",), "b"), "sensor_size": (("S", 2), "iuf"),
    "image_sensor": (("I",), "iu"), "image_frame": (("I",), "iu"), "obs_sensor": (("M",), "iu"),
    "obs_xy": (("M", 2), "f"), "v_px": (("M", 2), "f"), "scene_obs_image": (("A",), "iu"),
    "scene_obs_point": (("A",), "iu"), "num_points": ((), "iu"), "offset_sensor": (("N",), "iu"),
    "offset_rotation_arcsec": (("N", 3), "f"), "offset_centre": (("N", 3), "f"), "has_offsets": ((), "b"),
    "cost_history": (("K",), "f"),
}
# index arrays and the size their values index into
_INDEXES = {"image_sensor": "S", "obs_sensor": "S", "offset_sensor": "S", "scene_obs_image": "I",
            "scene_obs_point": "num_points"}


def _check_arrays(values: dict[str, np.ndarray]) -> str | None:
    """The first way ``values`` differ from what :func:`save_figure_data` writes, None if they do not."""
    sizes: dict[str, int] = {}
    for name, (shape, kinds) in _SCHEMA.items():
        a = values[name]
        if a.dtype.kind not in kinds or a.ndim != len(shape):
            return f"{name} is a {a.ndim}-d {a.dtype} array"
        for dim, n in zip(shape, a.shape):
            if (n != dim) if isinstance(dim, int) else (sizes.setdefault(dim, n) != n):
                return f"{name} has shape {a.shape}, inconsistent with the other arrays"
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            return f"{name} holds non-finite values"
    sizes["num_points"] = int(values["num_points"])
    # the optional arrays of the residuals drawn on the images: absent, empty, or sized like the rest
    for name, shape, kinds in (("obs_image", ("M",), "iu"), ("obs_statistic", ("M",), "f"),
                               ("image_size", ("I", 2), "iu"), ("image_name", ("I",), "U")):
        a = values.get(name)
        if a is not None and a.size and (a.dtype.kind not in kinds or a.shape != tuple(
                n if isinstance(n, int) else sizes[n] for n in shape)):
            return f"{name} has shape {a.shape} ({a.dtype}), inconsistent with the other arrays"
    a = values.get("outlier_threshold")
    if a is not None and (a.shape != () or a.dtype.kind not in "iuf"):
        return f"outlier_threshold is a {a.ndim}-d {a.dtype} array, not a number"
    a = values.get("obs_image")
    if a is not None and a.size and (a.min() < 0 or a.max() >= sizes["I"]):
        return f"obs_image holds indices outside 0..{sizes['I'] - 1}"
    for name, bound in _INDEXES.items():
        a = values[name]
        if a.size and (a.min() < 0 or a.max() >= sizes[bound]):
            return f"{name} holds indices outside 0..{sizes[bound] - 1}"
    return None


def _available_memory() -> int:
    """Bytes of memory available now (Linux: MemAvailable; elsewhere the physical memory)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    import os

    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _inflated_bytes(path: Path) -> int:
    """What reading every array of the archive would allocate (bytes), from the arrays' own headers, or
    raises ValueError where an array claims more than its member holds (a zip bomb or a forged header)."""
    total = 0
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            if not info.filename.endswith(".npy"):
                continue
            with archive.open(info) as member:
                version = np.lib.format.read_magic(member)
                read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                               (2, 0): np.lib.format.read_array_header_2_0}.get(version)
                if read_header is None:
                    raise ValueError(f"{info.filename} is in .npy format {version}, not one numpy writes for us")
                shape, _, dtype = read_header(member)
                nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if nbytes > info.file_size:
                raise ValueError(f"{info.filename} claims {nbytes} bytes in a member of {info.file_size}")
            total += info.file_size
    return total


def load_figure_data(path: Path) -> FigureData:
    """Read a report_data.npz written by :func:`save_figure_data`; InputError if it is not one (also
    before any allocation when its arrays would not fit in the memory available)."""
    hint = "was it written by colmap-rig refine?"
    try:
        if zipfile.is_zipfile(path):
            need, free = _inflated_bytes(path), _available_memory()
            if need > free:
                raise InputError(path, f"the report data would take {need / 2**30:.1f} GiB to read, more than the "
                                       f"{free / 2**30:.1f} GiB available; {hint}")
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise InputError(path, f"is a single numpy array, not the report data archive; {hint}")
        with loaded as z:
            values = {f.name: z[f.name] for f in fields(FigureData)
                      if f.name in z.files or (f.default is MISSING and f.default_factory is MISSING)}
    except InputError:
        raise
    except Exception as exc:   # numpy reading a damaged archive: BadZipFile, zlib.error, EOFError, TokenError, ...
        problem = exc.strerror if isinstance(exc, OSError) and exc.strerror else " ".join(str(exc).split())[:200]
        raise InputError(path, f"cannot read the report data ({type(exc).__name__}: {problem}); {hint}") from None
    problem = _check_arrays(values)
    if problem is not None:
        raise InputError(path, f"not the report data colmap-rig writes: {problem}; {hint}")
    values["sensor_name"] = tuple(str(x) for x in values["sensor_name"])
    if "image_name" in values:
        values["image_name"] = tuple(str(x) for x in values["image_name"])
    if "outlier_threshold" in values:
        values["outlier_threshold"] = float(values["outlier_threshold"])
    values["num_points"] = int(values["num_points"])
    values["has_offsets"] = bool(values["has_offsets"])
    return FigureData(**values)
