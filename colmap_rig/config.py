"""Options of every stage as frozen kw_only dataclasses, and strict YAML loading.

One sectioned YAML schema (``configs/default.yaml`` documents it): ``grouping``, ``averaging``,
``solver``, ``statistics``, ``sensors``, ``cameras`` (self-calibration), and the control and
navigation files (``control_points``, ``check_points``, ``marks``, ``exposure_priors``). Unknown and duplicate keys are errors naming the key and the file;
relative paths are relative to the YAML file.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from colmap_rig.errors import InputError


def _require(owner, condition, names: tuple[str, ...], rule: str) -> None:
    """ValueError naming the first of ``names`` (fields of ``owner``, None skipped) whose values
    (a number or a tuple of numbers) are not all finite and ``condition``."""
    for name in names:
        value = getattr(owner, name)
        if value is None:
            continue
        values = value if isinstance(value, tuple) else (value,)
        if not all(math.isfinite(v) and condition(v) for v in values):
            raise ValueError(f"{name}={value} must be{rule or ' finite'}")


def _positive(owner, *names: str) -> None:
    _require(owner, lambda v: v > 0, names, " > 0 and finite")


class Mode(enum.StrEnum):
    CONSTRAINED = "constrained"      # CRO-BBA: shared sensor_from_rig, one pose per exposure
    UNCONSTRAINED = "unconstrained"  # classic BBA: every image its own pose
    FIXED_RIG = "fixed-rig"          # relative orientations held


class Refine(enum.StrEnum):
    """Which part of a sensor's ``sensor_from_rig`` is adjusted."""

    BOTH = "both"
    ROTATION = "rotation"
    TRANSLATION = "translation"
    NONE = "none"


class Gauge(enum.StrEnum):
    """How the free-network gauge picks the frame whose translation component fixes the scale."""

    FARTHEST = "farthest"   # the frame farthest from the first: a well-conditioned scale
    COLMAP = "colmap"       # COLMAP's TWO_CAMS_FROM_WORLD exactly (side-by-side comparisons)


class Loss(enum.StrEnum):
    TRIVIAL = "trivial"
    HUBER = "huber"
    CAUCHY = "cauchy"
    SOFT_L1 = "soft_l1"


@dataclass(frozen=True, kw_only=True)
class GroupingOptions:
    """Where the rig/exposure grouping comes from: at most one of the three sources;
    none of them means the rigs and frames already in the model."""

    rig_config: Path | None = None        # COLMAP rig_configurator JSON
    frame_pattern: str | None = None      # regex with named groups `sensor` and `frame`
    frame_map: Path | None = None         # CSV image_name,sensor,frame[,rig]
    ref_sensor: str | None = None         # reference sensor label (frame_pattern / frame_map)
    merge_cameras: bool = False           # merge a sensor's per-image cameras into one

    def __post_init__(self) -> None:
        if sum(s is not None for s in (self.rig_config, self.frame_pattern, self.frame_map)) > 1:
            raise InputError(None, "give at most one of --rig-config, --frame-pattern, --frame-map")


@dataclass(frozen=True, kw_only=True)
class AveragingOptions:
    """Robust averaging of the initial relative orientations (geometry/averaging.py)."""

    outlier_probability: float = 1e-6     # per-exposure false-rejection rate of the χ²₃-type bound
    min_rotation_sigma_deg: float = 0.01  # floor of the robust angular scale
    min_translation_sigma: float = 1e-3   # floor of the robust centre scale, relative to the lever arm scale
    min_exposures: int = 5                # fewer exposures posed with the reference: no rejection at all
    estimate_scale: bool = True           # given (rig config) lever arms fix the model-to-rig scale
    min_lever_arm_snr: float = 10.0       # averaged lever arm / its standard error, to enter the scale
    max_scale_dispersion: float = 0.05    # robust relative dispersion of the per-sensor scale ratios

    def __post_init__(self) -> None:
        _positive(self, "min_rotation_sigma_deg", "min_translation_sigma", "min_lever_arm_snr", "max_scale_dispersion")
        _require(self, lambda v: 0 < v < 1, ("outlier_probability",), " in (0, 1)")
        if self.min_exposures < 1:
            raise ValueError(f"min_exposures={self.min_exposures} must be >= 1")


@dataclass(frozen=True, kw_only=True)
class SensorOptions:
    """Per-sensor adjustment options, addressed by sensor name (prefix) or camera id."""

    refine: Refine = Refine.BOTH
    image_sigma_px: float | None = None                       # overrides the global σ
    prior_rotation_sigma_deg: tuple[float, float, float] | None = None   # soft rig constraint
    prior_translation_sigma: tuple[float, float, float] | None = None    # model units

    def __post_init__(self) -> None:   # > 0 is checked where the sensor is known (problem.build_problem)
        _require(self, lambda v: True, ("image_sigma_px", "prior_rotation_sigma_deg", "prior_translation_sigma"),
                 " finite")


class UndistortScale(enum.StrEnum):
    """Size of the pinhole image: ``max`` every source pixel kept (blank borders), ``min`` only pixels
    that have a source pixel (cropped), ``1`` the source's size and nominal focal length and principal point."""

    MAX = "max"
    MIN = "min"
    ONE = "1"


class Interpolation(enum.StrEnum):
    """cv2.remap's kernel. ``linear`` (COLMAP's choice) measured closest to the true values on smooth images
    (tests/test_undistort.py); OpenCV's cubic (a = −0.75) and Lanczos sharpen, at a larger error there."""

    LINEAR = "linear"
    CUBIC = "cubic"
    LANCZOS = "lanczos"


MARK_POINTS = ("centre", "corner0", "corner1", "corner2", "corner3")   # cv2's corner order: clockwise from top-left
JPEG_QUALITY = 95      # default quality of the JPEGs written (undistorted images)


class CameraModelKind(enum.StrEnum):
    """How a camera is modelled in the adjustment (docs/camera_models.md)."""

    COLMAP = "colmap"                    # the COLMAP model of the camera in the input model
    PHOTOGRAMMETRIC = "photogrammetric"  # Brown correction of the measurement (DBAT backward formulation)
    COMPUTER_VISION = "computer_vision"  # Brown distortion of the ideal projection (forward formulation)


class Affinity(enum.StrEnum):
    NONE = "none"
    BEFORE_DISTORTION = "before_distortion"   # DBAT model 3
    AFTER_DISTORTION = "after_distortion"     # DBAT model 4


@dataclass(frozen=True, kw_only=True)
class ImageVariantOptions:
    """Image-variant intrinsics: the block value plus one delta per group with a zero-mean prior."""

    params: tuple[str, ...]                  # refine groups that vary (e.g. focal, principal_point)
    groups: str = "image"                    # "image" (one group per image) or a regex whose named group
                                             # `group` (or whole match) on the image name labels the group
    group_file: Path | None = None           # CSV image_name,group (instead of `groups`)
    prior_sigma: dict[str, float] = field(default_factory=dict)   # σ of the deltas, by group with unit

    def __post_init__(self) -> None:
        if not self.params:
            raise ValueError("image_variant.params is empty")
        if self.group_file is not None and self.groups != "image":
            raise ValueError("give image_variant.groups or image_variant.group_file, not both")


@dataclass(frozen=True, kw_only=True)
class CameraOptions:
    """Self-calibration of one camera (by COLMAP camera id) or of ``all``."""

    camera_id: int | str                     # a COLMAP camera id, or "all"
    model: CameraModelKind = CameraModelKind.COLMAP
    pixel_size_mm: float | None = None       # or sensor_size_mm: [w, h] (pixel size = w / image width)
    sensor_size_mm: tuple[float, float] | None = None
    radial: int = 3                          # K terms (photogrammetric / computer_vision)
    tangential: int = 2                      # 0 or 2 (P1, P2)
    affinity: Affinity = Affinity.NONE
    values: dict[str, float] = field(default_factory=dict)    # starting values, e.g. {focal_mm: 7.5}
    priors: dict[str, tuple[float, float]] = field(default_factory=dict)  # value and σ, e.g. {focal_mm: [7.457, 0.002]}
    refine: tuple[str, ...] = ()             # free parameter groups (focal, principal_point, radial, ...)
    image_variant: ImageVariantOptions | None = None
    image_values: dict[str, dict[str, float]] = field(default_factory=dict)  # per image group, starting values
                                             # of the image-variant parameters (cameras.yaml writes them)

    def __post_init__(self) -> None:
        if isinstance(self.camera_id, str) and self.camera_id != "all":
            raise ValueError(f"camera_id {self.camera_id!r} must be a camera id or 'all'")
        if self.pixel_size_mm is not None and self.sensor_size_mm is not None:
            raise ValueError("give pixel_size_mm or sensor_size_mm, not both")
        if self.model != CameraModelKind.COLMAP and self.pixel_size_mm is None and self.sensor_size_mm is None:
            raise ValueError(f"model {self.model}: pixel_size_mm or sensor_size_mm is required")
        if not 0 <= self.radial <= 3:
            raise ValueError(f"radial={self.radial} must be 0..3")
        if self.tangential not in (0, 2):
            raise ValueError(f"tangential={self.tangential} must be 0 or 2")
        _positive(self, "pixel_size_mm", "sensor_size_mm")
        for name, (value, sigma) in self.priors.items():
            if not (math.isfinite(value) and math.isfinite(sigma) and sigma > 0):
                raise ValueError(f"priors.{name}: σ={sigma} must be > 0 (value {value} and σ finite)")
        for name, value in self.values.items():
            if not math.isfinite(value):
                raise ValueError(f"values.{name}={value} must be finite")
        if self.model != CameraModelKind.COLMAP:     # the parameter set is known without the model: check it now
            from colmap_rig.camera.calibration import PhotogrammetricCalibration, admissible

            calibration = PhotogrammetricCalibration(
                formulation=str(self.model), pixel_size_mm=self.pixel_size_mm or 1.0, width=2, height=2,
                radial=self.radial, tangential=self.tangential, affinity=str(self.affinity))
            admissible(calibration, self.refine)
            if self.image_variant is not None:
                admissible(calibration, self.image_variant.params)


@dataclass(frozen=True, kw_only=True)
class SolverOptions:
    """Levenberg–Marquardt with Schur complement (solve/lm.py)."""

    max_iterations: int = 100
    function_tolerance: float = 1e-10     # Gauss–Newton predicted relative decrease
    gradient_tolerance: float = 1e-10     # scaled gradient: max |J_jᵀr| / (‖J_j‖‖r‖)
    parameter_tolerance: float = 1e-10    # relative step size: ‖D^½ δ‖ / ‖r‖ (D = diag JᵀJ)
    initial_lambda: float = 1e-4          # Marquardt damping λ·diag(JᵀJ)
    max_lambda: float = 1e16              # no decrease found beyond this λ: failure
    min_diagonal: float = 1e-6            # floor of diag(JᵀJ) in the damping
    loss: Loss = Loss.TRIVIAL
    loss_scale_px: float = 1.0
    dense_max_unknowns: int = 2000        # reduced systems up to this size use dense Cholesky, sparse above
    rank_check_max_unknowns: int = 2000   # eigenvalue rank check of the reduced system up to this size
    rank_tolerance: float = 1e-10         # eigenvalues below this × the largest (Jacobi-scaled) are deficient
    blas_threads: int | None = 1          # BLAS threads inside the solver (None: numpy's default)

    def __post_init__(self) -> None:
        if self.max_iterations < 0:
            raise ValueError(f"max_iterations={self.max_iterations} must be >= 0")
        _require(self, lambda v: v >= 0, ("function_tolerance", "gradient_tolerance", "parameter_tolerance",
                                          "rank_tolerance"), " >= 0 and finite")
        _positive(self, "initial_lambda", "max_lambda", "min_diagonal", "loss_scale_px")
        if self.blas_threads is not None and self.blas_threads < 1:
            raise ValueError(f"blas_threads={self.blas_threads} must be >= 1 (or null for numpy's default)")
        if self.dense_max_unknowns < 0 or self.rank_check_max_unknowns < 0:
            raise ValueError("dense_max_unknowns and rank_check_max_unknowns must be >= 0")


@dataclass(frozen=True, kw_only=True)
class StatisticsOptions:
    """Opt-in statistics (stats/): per-observation redundancy numbers, outlier tests and rejection,
    per-point covariances."""

    outlier_tests: bool = False           # exact redundancy numbers and a χ²₂ test per image point
    point_covariances: bool = False       # the 3×3 covariance of every point (report: precision summary)
    alpha: float = 0.001                  # significance of the test per image point
    reject_outliers: float | None = None  # remove image points whose statistic exceeds this, re-adjust
    variance_components: bool = False     # estimate the image σ per sensor from the data, re-adjust with it
    max_rejection_rounds: int = 5

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha={self.alpha} must be in (0, 1)")
        _positive(self, "reject_outliers")
        if self.max_rejection_rounds < 1:
            raise ValueError(f"max_rejection_rounds={self.max_rejection_rounds} must be >= 1")


@dataclass(frozen=True, kw_only=True)
class RefineOptions:
    """Everything ``colmap_rig.refine`` and ``colmap-rig refine`` take."""

    mode: Mode = Mode.CONSTRAINED
    image_sigma_px: float = 1.0
    gauge: Gauge = Gauge.FARTHEST
    grouping: GroupingOptions = field(default_factory=GroupingOptions)
    averaging: AveragingOptions = field(default_factory=AveragingOptions)
    solver: SolverOptions = field(default_factory=SolverOptions)
    statistics: StatisticsOptions = field(default_factory=StatisticsOptions)
    sensors: dict[str, SensorOptions] = field(default_factory=dict)
    cameras: tuple[CameraOptions, ...] = ()
    control_points: Path | None = None     # CSV point3D_id|name,x,y,z,sx,sy,sz (σ 0 fixed, empty: axis free)
    check_points: Path | None = None       # same format, reported after the adjustment, not used in it
    marks: Path | None = None              # CSV image_name,point_name,u,v[,sigma_px] of named points
    exposure_priors: Path | None = None    # CSV image_name,x,y,z,sx,sy,sz (GNSS antenna positions)
    database: Path | None = None           # COLMAP database whose pose priors are exposure priors
    antenna_lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)   # antenna in the rig frame, control units
    retriangulate: bool = False            # triangulate every point robustly from the model's poses first
    source: Path | None = field(default=None, compare=False, metadata={"yaml": False})  # the YAML read, for messages

    def __post_init__(self) -> None:
        _positive(self, "image_sigma_px")
        _require(self, lambda v: True, ("antenna_lever_arm",), "")
        if self.exposure_priors is not None and self.database is not None:
            raise ValueError("give exposure_priors or database, not both")
        ids = [c.camera_id for c in self.cameras]
        if "all" in ids and len(ids) > 1:
            raise ValueError("cameras: 'all' must be the only entry")
        if len(set(ids)) != len(ids):
            raise ValueError("cameras: a camera_id appears twice")


# ---------------------------------------------------------------- strict YAML loading


class _UniqueKeyLoader:
    """Built lazily: a yaml SafeLoader that rejects duplicate keys."""

    _cls = None

    @classmethod
    def get(cls):
        if cls._cls is None:
            import yaml

            class Loader(yaml.SafeLoader):
                pass

            def construct_mapping(loader, node, deep=False):
                seen = set()
                for key_node, _ in node.value:
                    key = loader.construct_object(key_node, deep=deep)
                    if not isinstance(key, (str, int, float, bool, type(None))):
                        raise yaml.constructor.ConstructorError(
                            None, None, f"a key must be a name, not a {type(key).__name__}", key_node.start_mark)
                    if key in seen:
                        raise yaml.constructor.ConstructorError(
                            None, None, f"duplicate key {key!r}", key_node.start_mark)
                    seen.add(key)
                return yaml.SafeLoader.construct_mapping(loader, node, deep)

            Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, construct_mapping)
            cls._cls = Loader
        return cls._cls


def _convert(value, hint, where: str, path: Path, base: Path):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        for candidate in inner[:-1]:       # e.g. int | str: the first type the value is
            if isinstance(value, candidate) and not isinstance(value, bool):
                return value
        return _convert(value, inner[-1], where, path, base)
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, where, path, base)
    if origin is dict:
        if not isinstance(value, dict):
            raise InputError(path, f"{where} must be a mapping")
        return {str(k): _convert(v, args[1], f"{where}.{k}", path, base) for k, v in value.items()}
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        if not isinstance(value, (list, tuple)):
            raise InputError(path, f"{where} must be a list")
        return tuple(_convert(v, args[0], f"{where}[{i}]", path, base) for i, v in enumerate(value))
    if origin is tuple:
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise InputError(path, f"{where} must be a list of {len(args)} values")
        return tuple(_convert(v, a, f"{where}[{i}]", path, base) for i, (v, a) in enumerate(zip(value, args)))
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            allowed = ", ".join(m.value for m in hint)
            raise InputError(path, f"{where}: {value!r} is not one of {allowed}") from None
    if hint is Path:
        if not isinstance(value, str):
            raise InputError(path, f"{where} must be a path string")
        p = Path(value)
        return p if p.is_absolute() else (base / p)
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(path, f"{where} must be true or false")
        return value
    if hint in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (hint is int and not isinstance(value, int)):
            raise InputError(path, f"{where} must be a number ({hint.__name__})")
        if not math.isfinite(value):      # YAML's .inf and .nan
            raise InputError(path, f"{where} must be a finite number, not {value}")
        return hint(value)
    if hint is str:
        if not isinstance(value, str):
            raise InputError(path, f"{where} must be a string")
        return value
    return value


def _build(cls, data, where: str, path: Path, base: Path):
    if not isinstance(data, dict):
        raise InputError(path, f"{where or 'top level'} must be a mapping")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.metadata.get("yaml", True)}
    unknown = sorted(set(map(str, data)) - names)
    if unknown:
        raise InputError(path, f"unknown key {(where + '.') if where else ''}{unknown[0]} "
                               f"(allowed: {', '.join(sorted(names))})")
    kwargs = {k: _convert(v, hints[k], f"{where}.{k}" if where else k, path, base) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except InputError as exc:
        if exc.path is not None:
            raise
        raise InputError(path, f"{where or 'top level'}: {exc.problem}") from None
    except (TypeError, ValueError) as exc:
        raise InputError(path, f"{where or 'top level'}: {exc}") from None


def load_options(path: str | Path, overrides: dict | None = None) -> RefineOptions:
    """Read a sectioned YAML file into RefineOptions; ``overrides`` (CLI flags) win over it."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(path, f"cannot read config: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(path, "the config is not UTF-8 text") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader.get()) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1} column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputError(path, f"invalid YAML: {where}{' '.join(str(problem).split())}") from None
    options = dataclasses.replace(_build(RefineOptions, data, "", path, path.parent.resolve()), source=path)
    if options.solver.max_iterations < 1:      # 0 is the API's "statistics at the given state", not an adjustment
        raise InputError(path, f"solver.max_iterations={options.solver.max_iterations} must be >= 1")
    return apply_overrides(options, overrides or {})


def apply_overrides(options: RefineOptions, overrides: dict) -> RefineOptions:
    """Replace fields by dotted keys, e.g. ``{"solver.max_iterations": 20, "mode": "fixed-rig"}``;
    values that are None are skipped (a CLI flag not given)."""
    for key, value in overrides.items():
        if value is None:
            continue
        section, _, name = key.rpartition(".")
        try:
            if section:
                sub = getattr(options, section)
                options = dataclasses.replace(options, **{section: dataclasses.replace(sub, **{name: value})})
            else:
                options = dataclasses.replace(options, **{name: value})
        except ValueError as exc:
            raise InputError(None, f"--{name.replace('_', '-')}: {exc}") from None
    return options
