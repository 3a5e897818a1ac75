"""``colmap-rig`` command line: argparse subcommands, each a thin call into ``pipeline``.

The only place where logging is configured. stdout carries results (or only the JSON document
with ``--json``); logs and progress go to stderr.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
from pathlib import Path

from colmap_rig import __version__
from colmap_rig.errors import AdjustmentError, ColmapRigError

log = logging.getLogger(__name__)

EXIT_BAD_INPUT = 2          # the input (a file, an option) was refused; nothing written
EXIT_ADJUSTMENT_FAILED = 3  # the adjustment failed; the output holds the best state found
EXIT_INTERNAL = 1           # an unexpected error (a bug): one line, the traceback with --debug


def finite_float(text: str) -> float:
    """argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = finite_float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    value = finite_float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return value


def _add_grouping(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("grouping (at most one source; none = the rigs and frames in the model)")
    g.add_argument("--rig-config", type=Path, help="COLMAP rig config JSON (rig_configurator format)")
    g.add_argument("--frame-pattern", help="regex with named groups 'sensor' and 'frame', matched on image names")
    g.add_argument("--frame-map", type=Path, help="CSV with columns image_name,sensor,frame[,rig]")
    g.add_argument("--ref-sensor", help="reference sensor label for --frame-pattern / --frame-map")
    g.add_argument("--merge-cameras", action="store_true", default=None,
                   help="merge each sensor's per-image cameras into one (median intrinsics)")
    g.add_argument("--keep-model-scale", action="store_false", dest="estimate_scale", default=None,
                   help="the model is already metric: do not rescale it to a rig config's lever arms")
    p.add_argument("--config", type=Path, help="sectioned YAML options (configs/default.yaml); flags override it")


def _add_adjustment(p: argparse.ArgumentParser) -> None:
    from colmap_rig.config import Loss, Mode

    g = p.add_argument_group("adjustment")
    g.add_argument("--mode", type=Mode, choices=list(Mode), help="constrained (CRO-BBA, default) | unconstrained | fixed-rig")
    g.add_argument("--image-sigma-px", type=positive_float,
                   help="a-priori σ of image coordinates in pixels (default 1)")
    g.add_argument("--loss", type=Loss, choices=list(Loss), help="robust loss (default trivial)")
    g.add_argument("--loss-scale", type=positive_float, help="robust loss scale in pixels (default 1)")
    g.add_argument("--max-iterations", type=positive_int,
                   help="Levenberg–Marquardt iterations at most (default 100)")
    g.add_argument("--reject-outliers", type=positive_float, metavar="K",
                   help="remove image points whose χ²₂ test statistic exceeds K and re-adjust")
    g.add_argument("--retriangulate", action="store_true", default=None,
                   help="triangulate every point robustly from the model's poses first (stale points, or points "
                        "made with other intrinsics)")
    g.add_argument("--variance-components", action="store_true", default=None,
                   help="estimate the image σ per sensor from the data (Förstner) and re-adjust with it")
    c = p.add_argument_group("control and navigation (define the datum; the output is in the control frame)")
    c.add_argument("--control-points", type=Path, help="CSV point3D_id|name,x,y,z,sx,sy,sz (σ 0 fixed, empty free)")
    c.add_argument("--check-points", type=Path, help="CSV as --control-points, reported, not used")
    c.add_argument("--marks", type=Path, help="CSV image_name,point_name,u,v[,sigma_px] of named points")
    c.add_argument("--exposure-priors", type=Path, help="CSV image_name,x,y,z,sx,sy,sz of GNSS antenna positions")
    c.add_argument("--database", type=Path, help="COLMAP database whose pose priors are exposure priors")
    c.add_argument("--antenna-lever-arm", type=finite_float, nargs=3, metavar=("X", "Y", "Z"),
                   help="GNSS antenna in the rig frame, control units")


def _add_refined_output(p: argparse.ArgumentParser) -> None:
    """What a refinement writes (refine, sfm): the model's format, the report, the statistics it carries by
    default (each with the flag that skips it) and COLMAP's rig BA beside it."""
    p.add_argument("--text", action="store_true", help="write the COLMAP text format")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    p.add_argument("--no-html", action="store_true", help="skip report.html and its figures (faster)")
    p.add_argument("--no-outlier-tests", action="store_false", dest="outlier_tests", default=True,
                   help="skip the redundancy numbers and outlier tests per image point (faster)")
    p.add_argument("--no-point-covariances", action="store_false", dest="point_covariances", default=True,
                   help="skip the 3×3 covariance of every point (faster)")
    p.add_argument("--compare-colmap", action="store_true",
                   help="also adjust with COLMAP's rig bundle adjustment and report both side by side")


def _add_image_residuals(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("residuals on the images (report.html)")
    g.add_argument("--images", type=Path, help="image folder (paths as the image names): draw the residuals on "
                                                "the worst images and on --show-images")
    g.add_argument("--show-images", nargs="+", default=[], metavar="NAME", help="images to show besides the worst")
    g.add_argument("--worst-images", type=int, default=6, metavar="N", help="how many worst images by RMS (default 6)")


def _options(args: argparse.Namespace):
    from colmap_rig.config import RefineOptions, apply_overrides, load_options

    overrides = {
        "grouping.rig_config": args.rig_config,
        "grouping.frame_pattern": args.frame_pattern,
        "grouping.frame_map": args.frame_map,
        "grouping.ref_sensor": args.ref_sensor,
        "grouping.merge_cameras": args.merge_cameras,
        "averaging.estimate_scale": args.estimate_scale,
    }
    for key, attr in (("mode", "mode"), ("image_sigma_px", "image_sigma_px"),
                      ("solver.max_iterations", "max_iterations"), ("solver.loss", "loss"),
                      ("solver.loss_scale_px", "loss_scale"), ("statistics.reject_outliers", "reject_outliers"),
                      ("statistics.outlier_tests", "outlier_tests"),
                      ("statistics.variance_components", "variance_components"),
                      ("statistics.point_covariances", "point_covariances"), ("control_points", "control_points"),
                      ("check_points", "check_points"), ("marks", "marks"), ("exposure_priors", "exposure_priors"),
                      ("database", "database"), ("retriangulate", "retriangulate")):
        if hasattr(args, attr):
            overrides[key] = getattr(args, attr)
    if getattr(args, "antenna_lever_arm", None) is not None:
        overrides["antenna_lever_arm"] = tuple(args.antenna_lever_arm)
    if args.config is not None:
        return load_options(args.config, overrides)
    return apply_overrides(RefineOptions(), overrides)


def _print_json(doc: dict) -> None:
    from colmap_rig.jsonio import dumps

    sys.stdout.write(dumps(doc) + "\n")


def cmd_inspect(args: argparse.Namespace) -> int:
    from colmap_rig import pipeline
    from colmap_rig.report import summary

    report = pipeline.inspect_model(args.model, _options(args))
    if args.json:
        _print_json(report)
    else:
        print(summary.grouping_summary(report))
    return 0


def cmd_group(args: argparse.Namespace) -> int:
    from colmap_rig import pipeline
    from colmap_rig.report import summary

    report = pipeline.group_model(args.model, args.out, _options(args), overwrite=args.overwrite, text=args.text)
    print(summary.grouping_summary(report))
    print(f"wrote {args.out}")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from colmap_rig.simulate.forward_rig import simulate_forward_rig
    from colmap_rig.simulate.maltese import simulate_maltese

    if args.images:
        return _simulate_images(args)

    simulate_fn = {"maltese": simulate_maltese, "forward": simulate_forward_rig}[args.kind]
    block = simulate_fn(args.out, noise_px=args.noise_px, seed=args.seed, shared_camera=args.shared_camera,
                        overwrite=args.overwrite)
    obs = block.observed
    print(f"wrote {args.out}: model/ ({obs.num_images} images, {len(obs.cameras)} cameras, "
          f"{len(obs.point_id)} points, {len(obs.obs_image)} image points, σ = {args.noise_px} px), "
          "rig_config.json, truth.json")
    return 0


def _simulate_images(args: argparse.Namespace) -> int:
    from colmap_rig.simulate.render import RenderOptions, simulate_images

    options = RenderOptions(noise_dn=args.image_noise, vignetting=args.vignetting, seed=args.seed)
    truth = simulate_images(args.kind, args.out, num_exposures=args.exposures, width=args.width, height=args.height,
                            num_heads=args.heads, distortion=args.distortion, num_markers=args.markers,
                            marker_size_m=args.marker_size, gsd_m=args.gsd, options=options, seed=args.seed,
                            overwrite=args.overwrite)
    n_img = len(truth["cam_from_world"])
    print(f"wrote {args.out}: images/ ({n_img} images, {len(truth['rig_from_world'])} exposures × "
          f"{len(truth['sensor_from_rig'])} heads, {args.width}×{args.height}), rig_config.json, truth.json"
          + (f" ({len(truth['markers'])} ArUco markers)" if truth["markers"] else ""))
    return 0


def _progress_bar():
    """A tqdm bar over LM iterations on a terminal's stderr (the solver calls it once per trial step), and
    its update; (None, None) elsewhere, where the log lines say what is done (tqdm, 3.4 MiB of imports
    with its importlib.metadata, is not loaded)."""
    if not sys.stderr.isatty():
        return None, None
    from tqdm import tqdm

    bar = tqdm(desc="adjusting", unit="it", file=sys.stderr, leave=False)

    def update(record) -> None:
        bar.update(1)
        bar.set_postfix(cost=f"{record.cost:.6g}", lam=f"{record.lam:.1e}", refresh=False)

    return bar, update


def cmd_refine(args: argparse.Namespace) -> int:
    from colmap_rig import pipeline
    from colmap_rig.report import summary

    bar, update = _progress_bar()
    try:
        outcome = pipeline.refine_model(args.input, args.output, _options(args), overwrite=args.overwrite,
                                        text=args.text, html=not args.no_html,
                                        compare_colmap=args.compare_colmap, progress=update, images=args.images,
                                        show_images=tuple(args.show_images), worst_images=args.worst_images)
    finally:
        if bar is not None:
            bar.close()
    print(summary.refine_summary(outcome.report))
    if args.compare_colmap:
        print()
        print(summary.compare_summary({"model": str(args.input), "mode": outcome.report["mode"],
                                       "counts": outcome.report["counts"], **outcome.report["compare_colmap"]}))
    extra = ", cameras.yaml" if "cameras" in outcome.report else ""
    print(f"wrote {args.output} (COLMAP model, rig_config.json, report.json{extra}"
          f"{'' if args.no_html else ', report.html'})")
    if outcome.solution.summary.status == "failure":
        log.error("the adjustment failed (%s): %s holds the best state found", outcome.solution.summary.message,
                  args.output)
        return EXIT_ADJUSTMENT_FAILED
    return 0


def cmd_sfm(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from colmap_rig import pipeline
    from colmap_rig.io.sfm import SfmOptions
    from colmap_rig.report import summary

    sfm = SfmOptions(camera_model=args.camera_model, matcher=args.matcher, max_features=args.max_features,
                     use_rigs=not args.no_rigs, num_threads=args.threads, seed=args.seed,
                     mapper_final_ba=args.mapper_final_ba)
    mapping = []                          # the bar, made when the mapper registers its first frame

    def on_image() -> None:
        if not mapping:
            mapping.append(tqdm(desc="mapping: registrations", unit="step", disable=args.quiet))
        mapping[0].update(1)

    def stage(name: str) -> None:
        log.info("stage: %s", name)

    bar, update = _progress_bar()
    try:
        report = pipeline.sfm_images(args.images, args.out, _options(args), sfm, overwrite=args.overwrite,
                                     all_models=args.all_models, text=args.text, html=not args.no_html,
                                     compare_colmap=args.compare_colmap, progress=update, stage=stage,
                                     on_image=on_image)
    finally:
        for b in mapping:
            b.close()
        if bar is not None:
            bar.close()
    print(summary.sfm_summary(report))
    for entry in report["refined"]:
        print()
        print(summary.refine_summary(entry["report"]))
        if args.compare_colmap:
            print()
            print(summary.compare_summary({"model": entry["report"]["input"], "mode": entry["report"]["mode"],
                                           "counts": entry["report"]["counts"], **entry["report"]["compare_colmap"]}))
    print(f"wrote {args.out} (database.db, sparse/, refined/, sfm.json)")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from colmap_rig import pipeline
    from colmap_rig.report import summary

    doc = pipeline.compare_model(args.input, _options(args))
    if args.json:
        _print_json(doc)
    else:
        print(summary.compare_summary(doc))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from colmap_rig import pipeline

    pipeline.regenerate_report(args.output_dir, args.out, overwrite=args.overwrite, images=args.images,
                               show_images=tuple(args.show_images), worst_images=args.worst_images)
    print(f"wrote {args.out} (report.json, report.html)")
    return 0


def cmd_undistort(args: argparse.Namespace) -> int:
    from colmap_rig.imagetools.undistort import undistort_workspace

    doc = undistort_workspace(args.refined, args.images, args.out, scale=args.scale, interpolation=args.interpolation,
                              jpeg_quality=args.jpeg_quality, workers=args.workers, overwrite=args.overwrite)
    sizes = ", ".join(f"{c['key']}: {c['width']}x{c['height']}" for c in doc["cameras"][:8])
    more = f" (+{len(doc['cameras']) - 8} more)" if len(doc["cameras"]) > 8 else ""
    print(f"wrote {args.out}: images/ ({doc['images']} undistorted), sparse/ (PINHOLE: {sizes}{more}), stereo/")
    return 0


def cmd_marks_detect(args: argparse.Namespace) -> int:
    from colmap_rig.imagetools.marks import detect_marks

    doc = detect_marks(args.images, args.out, dict_name=args.dictionary, board=args.board, names=args.names,
                       point=args.point, workers=args.workers)
    shown = ", ".join(doc["points"][:12]) + (" ..." if len(doc["points"]) > 12 else "")
    print(f"wrote {args.out}: {doc['marks']} marks of {len(doc['points'])} points ({shown}) in "
          f"{doc['images_with_marks']} of {doc['images']} images")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from colmap_rig import demo

    print(demo.run_demo(args.out, noise_px=args.noise_px, seed=args.seed))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="colmap-rig", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"colmap-rig {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors on stderr")
    parser.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("inspect", help="counts, rig/exposure grouping and averaging report of a model")
    p.add_argument("model", type=Path, help="COLMAP model folder (binary or text)")
    _add_grouping(p)
    p.add_argument("--json", action="store_true", help="print only the JSON report on stdout")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("group", help="write the rig model (averaged relative orientations), no adjustment")
    p.add_argument("model", type=Path)
    p.add_argument("out", type=Path)
    _add_grouping(p)
    p.add_argument("--text", action="store_true", help="write the COLMAP text format")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    p.set_defaults(func=cmd_group)

    p = sub.add_parser("refine", help="rig-constrained bundle adjustment: group → average → adjust → write")
    p.add_argument("input", type=Path, help="COLMAP model folder (unconstrained SfM model or one with rigs)")
    p.add_argument("output", type=Path, help="output folder: COLMAP model, rig_config.json, report.json")
    _add_grouping(p)
    _add_adjustment(p)
    _add_refined_output(p)
    _add_image_residuals(p)
    p.set_defaults(func=cmd_refine)

    p = sub.add_parser("sfm", help="images → pycolmap SfM (with COLMAP's rig workflow) → colmap-rig's final adjustment")
    p.add_argument("images", type=Path, help="image folder: one sub-folder per sensor (<sensor>/<frame>.png)")
    p.add_argument("out", type=Path, help="new folder: database.db, sparse/<k>/, refined/, sfm.json")
    s = p.add_argument_group("structure from motion (pycolmap)")
    s.add_argument("--camera-model", default="SIMPLE_RADIAL", help="COLMAP camera model per sensor (default SIMPLE_RADIAL)")
    s.add_argument("--matcher", choices=["exhaustive", "sequential", "spatial"], default="exhaustive")
    s.add_argument("--max-features", type=int, default=8192, help="SIFT features per image at most (default 8192)")
    s.add_argument("--no-rigs", action="store_true",
                   help="SfM without COLMAP's rig configuration (colmap-rig still adjusts with the grouping)")
    s.add_argument("--threads", type=int, default=2, help="pycolmap threads (default 2)")
    s.add_argument("--seed", type=int, default=0, help="the mapper's random seed")
    s.add_argument("--mapper-final-ba", choices=["skip", "keep"], default="skip",
                   help="the mapper's closing global BA of each model: skip (default: colmap-rig's adjustment "
                        "replaces it) or keep (pycolmap's incremental_mapping as it is)")
    s.add_argument("--all-models", action="store_true", help="refine every model the mapper made, not only the largest")
    _add_grouping(p)
    _add_adjustment(p)
    _add_refined_output(p)
    p.set_defaults(func=cmd_sfm)

    p = sub.add_parser("compare", help="colmap-rig and COLMAP's rig bundle adjustment on the same input, side by side")
    p.add_argument("input", type=Path, help="COLMAP model folder")
    _add_grouping(p)
    _add_adjustment(p)
    p.add_argument("--json", action="store_true", help="print only the JSON document on stdout")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("report", help="draw report.html again from what refine saved (no adjustment)")
    p.add_argument("output_dir", type=Path, help="a colmap-rig refine output folder")
    p.add_argument("--out", type=Path, required=True, help="new folder for report.json and report.html")
    p.add_argument("--overwrite", action="store_true")
    _add_image_residuals(p)
    p.set_defaults(func=cmd_report)

    from colmap_rig.config import JPEG_QUALITY, MARK_POINTS, Interpolation, UndistortScale as Scale

    p = sub.add_parser("undistort", help="pinhole images of the adjusted cameras + PINHOLE model: COLMAP's dense workspace")
    p.add_argument("refined", type=Path, help="a colmap-rig refine output folder (cameras.yaml: the exact cameras)")
    p.add_argument("images", type=Path, help="folder of the input images (paths as the image names)")
    p.add_argument("out", type=Path, help="new workspace folder: images/, sparse/, stereo/")
    p.add_argument("--scale", type=Scale, choices=list(Scale), default=Scale.MAX,
                   help="max: every source pixel kept (blank borders, default); min: no blank pixel (cropped); "
                        "1: the source size and focal length")
    p.add_argument("--interpolation", type=Interpolation, choices=list(Interpolation), default=Interpolation.LINEAR)
    p.add_argument("--jpeg-quality", type=int, default=JPEG_QUALITY,
                   help=f"quality of the JPEGs written (default {JPEG_QUALITY})")
    p.add_argument("--workers", type=int, default=2, help="threads remapping and writing images (default 2)")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_undistort)

    p = sub.add_parser("marks", help="image marks of coded targets (ArUco markers, ChArUco boards)")
    marks_sub = p.add_subparsers(dest="marks_command", required=True)
    p = marks_sub.add_parser("detect", help="detect ArUco markers / ChArUco corners: the marks CSV of refine --marks")
    p.add_argument("images", type=Path, help="image folder (names relative to it, as in the COLMAP model)")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="OpenCV ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--board", type=Path, help="ChArUco board YAML (squares: [x, y], square_length, marker_length)")
    p.add_argument("--names", type=Path, help="CSV id,point_name: marker (or board corner) id → point name; ids not "
                                              "listed are ignored (default: the id is the name)")
    p.add_argument("--point", choices=MARK_POINTS, default="centre", help="which point of a marker is marked (default centre)")
    p.add_argument("--workers", type=int, default=2, help="threads over the images (default 2)")
    p.add_argument("--out", type=Path, required=True, help="marks CSV to write (image_name,point_name,u,v,sigma_px)")
    p.set_defaults(func=cmd_marks_detect)

    p = sub.add_parser("demo", help="simulate the Maltese-cross block, refine it and compare with the truth")
    p.add_argument("out", type=Path, nargs="?", default=Path("colmap-rig-demo"),
                   help="working folder (default ./colmap-rig-demo; replaced if it exists)")
    p.add_argument("--noise-px", type=non_negative_float, default=0.5)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("simulate", help="write a synthetic block with ground truth")
    p.add_argument("kind", choices=["maltese", "forward"], help="maltese: paper 000 §5.1; forward: street rig")
    p.add_argument("out", type=Path)
    p.add_argument("--noise-px", type=non_negative_float, default=0.5, help="image noise σ in pixels (default 0.5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shared-camera", action="store_true", help="one camera for all heads (as COLMAP's importer)")
    p.add_argument("--overwrite", action="store_true")
    g = p.add_argument_group("rendered images (--images)")
    g.add_argument("--images", action="store_true",
                   help="render real images OUT/images/<sensor>/<frame>.png of a textured scene instead of a model")
    g.add_argument("--exposures", type=int, default=25, help="number of exposures (default 25)")
    g.add_argument("--width", type=int, default=1024)
    g.add_argument("--height", type=int, default=768)
    g.add_argument("--heads", type=int, default=5, choices=[4, 5, 6], help="forward rig: number of heads (default 5)")
    g.add_argument("--distortion", type=float, default=0.0, metavar="K1",
                   help="radial distortion k1 of the true cameras (RADIAL model, k2 = -k1/4; default 0: PINHOLE)")
    g.add_argument("--markers", type=int, default=0, help="ArUco markers on the ground (default 0)")
    g.add_argument("--marker-size", type=float, default=None, help="marker side in metres (default 40 GSD / 0.6 m)")
    g.add_argument("--gsd", type=float, default=0.25, help="maltese: nadir ground sampling distance in metres")
    g.add_argument("--image-noise", type=float, default=2.0, help="Gaussian noise σ in grey levels (default 2)")
    g.add_argument("--vignetting", type=float, default=0.0, help="relative fall-off at the corners (default 0)")
    p.set_defaults(func=cmd_simulate)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname).1s %(name)s: %(message)s", stream=sys.stderr, force=True)
    with _signals_as_exceptions():
        try:
            return args.func(args)
        except BaseException as exc:
            if args.debug or isinstance(exc, SystemExit):
                raise
            code, line = _one_line(exc)
            print(f"colmap-rig: {line}", file=sys.stderr)
            return code


class Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt for SIGINT, so that the temporary
    output folder is removed on the way out (``io.output.output_folder``)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


class _signals_as_exceptions:
    """While a command runs: SIGTERM raises :class:`Terminated` (SIGINT raises KeyboardInterrupt)."""

    def __enter__(self):
        main_thread = threading.current_thread() is threading.main_thread()
        self._previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None

    def __exit__(self, *exc_info) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)


def _one_line(exc: BaseException) -> tuple[int, str]:
    """Exit code and message of an exception that ends a command (no traceback)."""
    unchanged = "stopped, no partial output left; the input and any earlier output unchanged"
    if isinstance(exc, KeyboardInterrupt):
        return 128 + signal.SIGINT, f"interrupted (SIGINT): {unchanged}"
    if isinstance(exc, Terminated):
        return 128 + signal.SIGTERM, f"terminated (SIGTERM): {unchanged}"
    if isinstance(exc, AdjustmentError):
        return EXIT_ADJUSTMENT_FAILED, f"adjustment failed: {exc}"
    if isinstance(exc, ColmapRigError):
        return EXIT_BAD_INPUT, f"error: {exc}"
    if isinstance(exc, OSError):     # a file the command reads or writes: the OS said no
        problem = exc.strerror or str(exc) or type(exc).__name__
        return EXIT_BAD_INPUT, f"error: {exc.filename}: {problem}" if exc.filename else f"error: {problem}"
    if isinstance(exc, MemoryError):
        return EXIT_INTERNAL, "error: out of memory"
    message = " ".join(str(exc).split())[:300] or type(exc).__name__
    return EXIT_INTERNAL, f"error: internal error ({type(exc).__name__}: {message}); run with --debug for the traceback"
