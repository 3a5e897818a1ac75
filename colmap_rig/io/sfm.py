"""pycolmap's structure from motion, stage by stage: features, COLMAP's rig configuration of the
database, rig-aware matching, incremental mapping (the thin adapter ``colmap-rig sfm`` runs).

COLMAP's rig workflow (``colmap rig_configurator``): one camera per sensor folder at extraction;
the rig config assigns the database's images to rigs, sensors and frames (an image's frame is its
name after the sensor's ``image_prefix``); matching then also pairs the images of neighbouring
frames (sequential: ``expand_rig_images``) and the mapper registers whole frames and refines
``sensor_from_rig`` in its bundle adjustments. Where the config gives no ``cam_from_rig``, COLMAP
maps once without rigs, derives them from that model and maps again: so do we.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from colmap_rig.errors import InputError

logger = logging.getLogger(__name__)

MATCHERS = ("exhaustive", "sequential", "spatial")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm")


@dataclass(frozen=True, kw_only=True)
class SfmOptions:
    """The pycolmap stages' settings."""

    camera_model: str = "SIMPLE_RADIAL"   # COLMAP model of the per-sensor cameras at extraction
    matcher: str = "exhaustive"           # exhaustive | sequential | spatial (spatial needs position priors)
    max_features: int = 8192              # SIFT features per image at most
    first_octave: int = -1                # SIFT's first octave (-1: from the image upsampled 2×, COLMAP's default)
    sequential_overlap: int = 10          # sequential matcher: frames paired with each frame
    use_rigs: bool = True                 # COLMAP's rig configuration of the database (False: SfM without rigs)
    multiple_models: bool = True          # the mapper may start new models for what does not register
    min_model_size: int = 10
    num_threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher={self.matcher!r} but expected one of {', '.join(MATCHERS)}")
        if not hasattr(pycolmap.CameraModelId, self.camera_model):
            raise ValueError(f"camera_model={self.camera_model!r} is not a COLMAP camera model")


def image_names(images: Path) -> list[str]:
    """Image files below ``images`` (names relative to it, '/'-separated, sorted)."""
    names = sorted(p.relative_to(images).as_posix() for p in Path(images).rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not names:
        raise InputError(images, f"no images ({', '.join(IMAGE_SUFFIXES)}) in this folder or below it")
    return names


def folder_rig_config(names: list[str], ref_sensor: str | None = None) -> list:
    """One rig whose sensors are the image folders (``<sensor>/<frame>``), the reference ``ref_sensor``
    (a folder name) or the first folder: the pycolmap rig config COLMAP's rig workflow would take."""
    folders = sorted({n.rsplit("/", 1)[0] + "/" for n in names if "/" in n})
    if len(folders) < 2 or any("/" not in n for n in names):
        raise InputError(None, "without --rig-config the images must lie in one folder per sensor "
                               "(<images>/<sensor>/<frame>), at least two of them")
    ref = folders[0] if ref_sensor is None else ref_sensor.rstrip("/") + "/"
    if ref not in folders:
        raise InputError(None, f"--ref-sensor {ref_sensor!r} is not one of the image folders {', '.join(folders)}")
    cameras = []
    for prefix in [ref, *(f for f in folders if f != ref)]:
        cam = pycolmap.RigConfigCamera()
        cam.image_prefix = prefix
        cam.ref_sensor = prefix == ref
        cameras.append(cam)
    config = pycolmap.RigConfig()
    config.cameras = cameras
    return [config]


def read_rig_configs(path: Path) -> list:
    """COLMAP's rig config file as pycolmap's RigConfig objects (what ``apply_rig_config`` takes)."""
    return pycolmap.read_rig_config(str(path))


def has_all_poses(configs: list) -> bool:
    """Every non-reference sensor of every rig has a ``cam_from_rig``."""
    return all(cam.ref_sensor or cam.cam_from_rig is not None for config in configs for cam in config.cameras)


def extract_features(database: Path, images: Path, names: list[str], options: SfmOptions) -> None:
    """SIFT features of ``names`` into ``database``, one camera per sensor folder (model ``camera_model``)."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_features
    extraction.sift.first_octave = options.first_octave
    extraction.use_gpu = False
    pycolmap.extract_features(database, images, image_names=names, camera_mode=pycolmap.CameraMode.PER_FOLDER,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)


def apply_rigs(database: Path, configs: list, reconstruction=None) -> None:
    """COLMAP's rig configuration of the database (rigs, sensors, frames); with ``reconstruction``,
    missing ``cam_from_rig`` are derived from it (and its rigs/frames replaced)."""
    db = pycolmap.Database.open(database)
    try:
        pycolmap.apply_rig_config(configs, db, reconstruction)
    finally:
        db.close()


def match(database: Path, options: SfmOptions) -> None:
    """Feature matching and geometric verification (rig-aware where the database has rigs)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    matching.use_gpu = False
    if options.matcher == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    elif options.matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pairing.expand_rig_images = True
        pairing.num_threads = options.num_threads
        pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                  device=pycolmap.Device.cpu)
    else:
        pairing = pycolmap.SpatialPairingOptions()
        pairing.num_threads = options.num_threads
        pycolmap.match_spatial(database, matching_options=matching, pairing_options=pairing,
                               device=pycolmap.Device.cpu)


def incremental_mapping(database: Path, images: Path, sparse: Path, options: SfmOptions,
                        on_image=None) -> dict:
    """pycolmap's incremental mapper (its final global BA included) → {index: Reconstruction}, written
    to ``sparse/<index>``; ``on_image()`` is called after each registration."""
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.num_threads = options.num_threads
    pipeline.random_seed = options.seed
    pipeline.multiple_models = options.multiple_models
    pipeline.min_model_size = options.min_model_size
    sparse.mkdir(parents=True, exist_ok=True)
    return pycolmap.incremental_mapping(database, images, sparse, options=pipeline, next_image_callback=on_image)


def database_counts(database: Path) -> dict:
    """Images, cameras, rigs, frames and verified pairs in the database."""
    db = pycolmap.Database.open(database)
    try:
        return {"images": db.num_images(), "cameras": db.num_cameras(), "rigs": db.num_rigs(),
                "frames": db.num_frames(), "keypoints": db.num_keypoints(),
                "verified_pairs": db.num_verified_image_pairs()}
    finally:
        db.close()


def model_summary(index: int, rec) -> dict:
    """Counts of one mapper model."""
    return {"index": index, "registered_images": rec.num_reg_images(), "images": rec.num_images(),
            "points3D": rec.num_points3D(), "frames": rec.num_frames(), "rigs": rec.num_rigs(),
            "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error())}


class Stopwatch:
    """Times named stages for the report."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    def run(self, name: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        result = fn(*args, **kwargs)
        self.times[name] = time.perf_counter() - t0
        logger.info("%s: %.1f s", name, self.times[name])
        return result
