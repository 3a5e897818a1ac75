"""pycolmap's structure from motion, stage by stage: features, COLMAP's rig configuration of the
database, rig-aware matching, incremental mapping (the thin adapter ``colmap-rig sfm`` runs).

COLMAP's rig workflow (``colmap rig_configurator``): one camera per sensor folder at extraction;
the rig config assigns the database's images to rigs, sensors and frames (an image's frame is its
name after the sensor's ``image_prefix``); matching then also pairs the images of neighbouring
frames (sequential: ``expand_rig_images``) and the mapper registers whole frames and refines
``sensor_from_rig`` in its bundle adjustments. Where the config gives no ``cam_from_rig``, COLMAP
maps once without rigs, derives them from that model and maps again: so do we.

The mapper's final global BA (``mapper_final_ba``): ``keep`` runs pycolmap's own
``incremental_mapping``; ``skip`` drives pycolmap's ``IncrementalPipeline`` / ``IncrementalMapper`` step
by step with the same logic (registration, triangulation, local refinement after each frame, the
periodic global refinements its growth rule triggers, the retry refinement when frames that are
candidates fail) but ends each model where COLMAP runs its closing global refinement: that refinement's
track completion, merging and retriangulation are done, its bundle adjustment is not (nor the retry
refinement when nothing is left to register) — colmap-rig's adjustment takes their place.
"""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from colmap_rig.errors import InputError

logger = logging.getLogger(__name__)

MATCHERS = ("exhaustive", "sequential", "spatial")
FINAL_BA = ("skip", "keep")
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
    mapper_final_ba: str = "skip"         # skip | keep: the mapper's closing global BA (colmap-rig's adjustment replaces it)

    def __post_init__(self) -> None:
        if self.mapper_final_ba not in FINAL_BA:
            raise ValueError(f"mapper_final_ba={self.mapper_final_ba!r} but expected one of {', '.join(FINAL_BA)}")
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
    """pycolmap's incremental mapper → {index: Reconstruction}, written to ``sparse/<index>``; its closing
    global BA kept or skipped per ``options.mapper_final_ba``; ``on_image()`` after each registration."""
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.num_threads = options.num_threads
    pipeline.random_seed = options.seed
    pipeline.multiple_models = options.multiple_models
    pipeline.min_model_size = options.min_model_size
    sparse.mkdir(parents=True, exist_ok=True)
    if options.mapper_final_ba == "keep":
        return pycolmap.incremental_mapping(database, images, sparse, options=pipeline, next_image_callback=on_image)
    pipeline.image_path = str(images)
    models = _map_without_final_ba(database, pipeline, on_image or (lambda: None))
    for index, rec in models.items():
        (sparse / str(index)).mkdir()
        rec.write(sparse / str(index))
    return models


_Status = pycolmap.IncrementalPipelineStatus
_MIN_INITIAL_REG_TRIALS = 30          # COLMAP's: candidates tried before a small model gives up its initial pair


def _map_without_final_ba(database: Path, options, on_image) -> dict:
    """``IncrementalPipeline.run`` step by step (initial pair trials, two relaxations of the initialisation
    thresholds, several models), each model ending without its closing global BA."""
    manager = pycolmap.ReconstructionManager()
    db = pycolmap.Database.open(database)
    try:
        pipeline = pycolmap.IncrementalPipeline(options, db, manager)
    finally:
        db.close()
    cache = pipeline.database_cache
    unknown = [rig.rig_id for rig in cache.rigs.values() if any(p is None for p in rig.non_ref_sensors.values())]
    if unknown:
        raise InputError(database, f"rigs {unknown} have sensors without sensor_from_rig: map without rigs first")
    mapper = pycolmap.IncrementalMapper(cache)
    mapper_options = pipeline.options.get_mapper()
    relaxations = ("init_min_num_inliers", "init_min_tri_angle") * 2
    for relax in (None, *relaxations):
        if relax is not None:
            if mapper.num_total_reg_images() == cache.num_images():
                break
            value = getattr(mapper_options, relax)
            setattr(mapper_options, relax, value // 2 if isinstance(value, int) else value / 2)
            mapper.reset_initialization_stats()
        if _reconstruct(pipeline, mapper, mapper_options, on_image) == _Status.STOP:
            break
    return {i: manager.get(i) for i in range(manager.size())}


def _reconstruct(pipeline, mapper, mapper_options, on_image):
    """One round of models from fresh initial pairs (``IncrementalPipeline.reconstruct``): STOP or CONTINUE."""
    options, manager, cache = pipeline.options, pipeline.reconstruction_manager, pipeline.database_cache
    for _ in range(options.init_num_trials):
        index = manager.add()
        rec = manager.get(index)
        status = _reconstruct_model(pipeline, mapper, mapper_options, rec, on_image)
        if status != _Status.SUCCESS:                    # no or a bad initial pair: the model is dropped
            mapper.end_reconstruction(True)
            manager.delete(index)
            if status == _Status.NO_INITIAL_PAIR:
                return _Status.CONTINUE                  # only relaxed thresholds can find another pair
            continue
        registered, total = rec.num_reg_images(), mapper.num_total_reg_images()
        too_small = options.multiple_models and manager.size() > 1 and registered < options.min_model_size
        if too_small or registered == 0:
            mapper.end_reconstruction(True)
            manager.delete(index)
        else:
            rec.update_point_3d_errors()
            mapper.end_reconstruction(False)
            pycolmap.align_reconstruction_to_orig_rig_scales(cache.rigs, rec)
            if options.extract_colors:                   # the points' colours, as the pipeline gives them
                rec.extract_colors_for_all_images(options.image_path)
        if (not options.multiple_models or manager.size() >= options.max_num_models
                or total >= cache.num_images() - 1):
            return _Status.STOP
    return _Status.CONTINUE


def _reconstruct_model(pipeline, mapper, mapper_options, rec, on_image):
    """One model grown frame by frame (``IncrementalPipeline.reconstruct_sub_model``) up to, not including,
    its closing global BA; the closing refinement's track completion and retriangulation are done."""
    options = pipeline.options
    triangulation = options.get_triangulation()
    mapper.begin_reconstruction(rec)
    if rec.num_reg_frames() == 0:
        status = pipeline.initialize_reconstruction(mapper, mapper_options, rec)
        if status != _Status.SUCCESS:
            return status
    last_global = (rec.num_reg_frames(), rec.num_points3D())
    registered = prev_registered = True
    while registered or prev_registered:
        prev_registered = registered
        image_id, candidates = _register_next_frame(mapper, mapper_options, rec, options)
        registered = image_id is not None
        if registered:
            for data_id in rec.images[image_id].frame.image_ids:
                mapper.triangulate_image(triangulation, data_id.id)
            mapper.iterative_local_refinement(options.ba_local_max_refinements, options.ba_local_max_refinement_change,
                                              mapper_options, options.get_local_bundle_adjustment(),
                                              triangulation, image_id)
            if pipeline.check_run_global_refinement(rec, *last_global):
                _global_refinement(mapper, mapper_options, options)
                last_global = (rec.num_reg_frames(), rec.num_points3D())
            on_image()
        if mapper.num_shared_reg_images() >= options.max_model_overlap:
            break
        if not registered and prev_registered and candidates:
            _global_refinement(mapper, mapper_options, options)     # the retry: may let a candidate register
    mapper.complete_and_merge_tracks(triangulation)                 # the closing refinement without its BA
    mapper.retriangulate(triangulation)
    mapper.clear_modified_points3D()
    return _Status.SUCCESS


def _register_next_frame(mapper, mapper_options, rec, options) -> tuple:
    """Register the best next candidate (structure-based first, then structure-less where enabled):
    (its image id or None, whether there were candidates)."""
    if options.structure_less_registration_only:
        modes = (True,)
    else:
        modes = (False, True) if options.structure_less_registration_fallback else (False,)
    candidates = False
    for structure_less in modes:
        register = mapper.register_next_structure_less_image if structure_less else mapper.register_next_image
        for trial, image_id in enumerate(mapper.find_next_images(mapper_options, structure_less)):
            candidates = True
            if register(mapper_options, image_id):
                return image_id, True
            if trial >= _MIN_INITIAL_REG_TRIALS and rec.num_reg_images() < options.min_model_size:
                break
    return None, candidates


def _global_refinement(mapper, mapper_options, options) -> None:
    """COLMAP's retriangulation and iterated global BA (the mapper's periodic refinement)."""
    mapper.iterative_global_refinement(options.ba_global_max_refinements, options.ba_global_max_refinement_change,
                                       mapper_options, options.get_global_bundle_adjustment(),
                                       options.get_triangulation())
    mapper.filter_frames(mapper_options)


def final_ba_note(options: SfmOptions) -> str:
    """What the mapper did at the end of each model, for the report."""
    rigs = "with rigs" if options.use_rigs else "without rigs"
    if options.mapper_final_ba == "keep":
        return (f"kept: pycolmap's incremental_mapping ended each model with its global BA {rigs}; "
                "colmap-rig's adjustment starts from its result")
    return (f"skipped: each model ends after its last registration's refinements {rigs} and the closing track "
            "completion and retriangulation, without the closing global BA, which colmap-rig's adjustment replaces")


def database_counts(database: Path) -> dict:
    """Images, cameras, rigs, frames and verified pairs in the database."""
    db = pycolmap.Database.open(database)
    try:
        return {"images": db.num_images(), "cameras": db.num_cameras(), "rigs": db.num_rigs(),
                "frames": db.num_frames(), "keypoints": db.num_keypoints(),
                "verified_pairs": db.num_verified_image_pairs()}
    finally:
        db.close()


def models_by_size(models: dict) -> list:
    """The mapper's model indices, the most registered images first (ties: the lower index)."""
    return sorted(models, key=lambda k: (-models[k].num_reg_images(), k))


def exposures_split_across_models(models: dict, configs: list) -> dict:
    """Exposures whose registered images lie in more than one of the mapper's models:
    {"<frame name>" (or "rig <r>: <frame name>" with several rigs): [model indices]}. An exposure is
    the rig config's: the image name after its sensor's ``image_prefix``."""
    prefixes = [(r, cam.image_prefix) for r, config in enumerate(configs) for cam in config.cameras]
    seen: dict = {}
    for k, rec in models.items():
        for image in rec.images.values():
            match = next(((r, p) for r, p in prefixes if image.name.startswith(p)), None)
            if image.has_pose and match is not None:
                frame = image.name[len(match[1]):] if len(configs) == 1 else f"rig {match[0]}: {image.name[len(match[1]):]}"
                seen.setdefault(frame, set()).add(int(k))
    return {frame: sorted(ks) for frame, ks in sorted(seen.items()) if len(ks) > 1}


def model_summary(index: int, rec) -> dict:
    """Counts of one mapper model."""
    return {"index": index, "registered_images": rec.num_reg_images(), "images": rec.num_images(),
            "points3D": rec.num_points3D(), "frames": rec.num_frames(), "rigs": rec.num_rigs(),
            "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error())}


@contextmanager
def pycolmap_log_level():
    """pycolmap's own (glog) lines at WARNING and above while a stage runs, unless colmap-rig logs at
    DEBUG (``-vv``): its INFO lines (several per image, per block of pairs, per bundle adjustment)
    would bury the stage lines and progress bars."""
    before = pycolmap.logging.minloglevel
    if not logger.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = int(pycolmap.logging.Level.WARNING)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


class Stopwatch:
    """Times named stages for the report (pycolmap's INFO lines held back: :func:`pycolmap_log_level`)."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    def run(self, name: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        with pycolmap_log_level():
            result = fn(*args, **kwargs)
        self.times[name] = time.perf_counter() - t0
        logger.info("%s: %.1f s", name, self.times[name])
        return result
