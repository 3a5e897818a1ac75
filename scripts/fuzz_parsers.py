"""Fuzz every input parser: each case must end in a valid result or an InputError (one clear line).

Parsers: the binary model (cameras/images/points3D/rigs/frames .bin: truncation, random bytes,
bit flips, huge counts, inserted and deleted bytes), the text model, the rig config (parsed and
used for grouping), the frame map (parsed and used for grouping), the YAML config, control
points, marks, exposure priors and report_data.npz. Each case mutates one valid file of a small
synthetic block (the others stay valid). Anything else — another exception, a blow-up reported
as an error (``bad_alloc``/``MemoryError``), a case slower than ``--slow`` seconds — is a failure.

    PYTHONPATH=. python scripts/fuzz_parsers.py --cases 10000     # all parsers, 10 000 cases each
    PYTHONPATH=. python scripts/fuzz_parsers.py --cases 500 --parsers binary_model,text_model --seed 3

Prints per parser: ok / clean error / failure counts, the slowest case and the first failures;
the process runs under an address-space limit (``--memory-gb``), so that a blow-up fails one
case instead of the machine. ``tests/test_fuzz_parsers.py`` runs the same cases, fewer of them.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import string
import struct
import tempfile
import time
from collections import Counter
from dataclasses import fields
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from colmap_rig.config import GroupingOptions, load_options
from colmap_rig.errors import InputError
from colmap_rig.io import control_files
from colmap_rig.io.colmap_model import read_model
from colmap_rig.io.frame_map import read_frame_map
from colmap_rig.io.rig_config import read_rig_config
from colmap_rig.report.figure_data import FigureData, load_figure_data, save_figure_data
from colmap_rig.scene.grouping import group_images

MODEL_FILES = ("cameras", "images", "points3D", "rigs", "frames")
NASTY_TOKENS = ("nan", "inf", "-inf", "-1", "0", "-0", "1e308", "1e-320", "4294967296", "99999999999999999999",
                "", " ", "abc", "CAMERA", "IMU", "PINHOLE", "FULL_OPENCV", "true", "null", "[]", "{}", '"', ",", "#",
                "\t", "\x00", "é", "1,2", "0x10", "1_000")
NASTY_WORDS = (0, 1, 2, 0xFF, 2 ** 31 - 1, 2 ** 31, 2 ** 32 - 1, 2 ** 32, 2 ** 40, 2 ** 63, 2 ** 64 - 1)
BLOW_UP = ("bad_alloc", "MemoryError", "std::length_error")


class Corpus:
    """A small valid block and one valid file of every kind, in ``root``; ``work`` is where cases go."""

    def __init__(self, root: Path, work: Path, scene, files: dict):
        self.root, self.work, self.scene = root, work, scene
        self.files = files               # parser or model file -> (file name, valid bytes)
        self.work_model = None           # ".bin"/".txt": the work folder holds that valid model
        self.last_key = None             # the model file the last case replaced


def _synth_model(folder: Path, text: bool) -> None:
    import pycolmap

    pycolmap.set_random_seed(0)
    opts = pycolmap.SyntheticDatasetOptions(num_rigs=2, num_cameras_per_rig=2, num_frames_per_rig=3,
                                            num_points3D=25)
    rec = pycolmap.synthesize_dataset(opts)
    folder.mkdir(parents=True)
    (rec.write_text if text else rec.write_binary)(str(folder))


def _figure_data(scene) -> FigureData:
    rng = np.random.default_rng(0)
    lay = scene.layout
    m = len(scene.obs_image)
    return FigureData(
        sensor_name=tuple(lay.sensor_name), sensor_is_ref=lay.sensor_is_ref,
        sensor_size=np.stack([scene.cameras.width, scene.cameras.height], axis=1)[lay.sensor_camera],
        image_sensor=lay.image_sensor, image_frame=lay.image_frame, obs_sensor=lay.image_sensor[scene.obs_image],
        obs_xy=scene.obs_xy, v_px=rng.normal(size=(m, 2)), scene_obs_image=scene.obs_image,
        scene_obs_point=scene.obs_point, num_points=len(scene.point_id), offset_sensor=np.zeros(0, np.int64),
        offset_rotation_arcsec=np.zeros((0, 3)), offset_centre=np.zeros((0, 3)), has_offsets=False,
        cost_history=np.array([10.0, 2.0, 1.0]))


def build_corpus(root: Path) -> Corpus:
    """Write the valid block (binary and text) and one valid file per parser under ``root``."""
    _synth_model(root / "bin", text=False)
    _synth_model(root / "txt", text=True)
    scene = read_model(root / "bin")
    names = scene.image_name
    cams = sorted({n.split("_")[0] for n in names})
    rig_of = {cam: int(scene.layout.sensor_rig[scene.layout.image_sensor[names.index(next(
        n for n in names if n.startswith(cam)))]]) for cam in cams}
    rigs = []
    for r in sorted(set(rig_of.values())):
        members = [c for c in cams if rig_of[c] == r]
        rigs.append({"cameras": [{"image_prefix": f"{c}_", **({"ref_sensor": True} if k == 0 else {})}
                                 for k, c in enumerate(members)]})
    frame_map = "image_name,sensor,frame,rig\n" + "".join(
        f"{n},{n.split('_')[0]},{n.split('_')[1]},{rig_of[n.split('_')[0]]}\n" for n in names)
    xyz = scene.points_in_world + scene.origin
    control = "point3D_id,x,y,z,sx,sy,sz\n" + "".join(
        f"{pid},{x:.6f},{y:.6f},{z:.6f},0.01,0.01,{'' if k % 3 == 0 else 0.02}\n"
        for k, (pid, (x, y, z)) in enumerate(zip(scene.point_id[:8], xyz[:8])))
    marks = "image_name,point_name,u,v,sigma_px\n" + "".join(
        f"{names[k]},P{k % 3},{100.5 + k},{200.25 - k},{'' if k % 2 else 0.5}\n" for k in range(6))
    priors = "image_name,x,y,z,sx,sy,sz,omega,phi,kappa,somega,sphi,skappa\n" + "".join(
        f"{n},{k}.0,{2 * k}.5,100.0,0.05,0.05,0.1,0.1,-0.2,{k * 10}.0,0.01,0.01,0.05\n"
        for k, n in enumerate(names[:6]))
    yaml_text = (Path(__file__).resolve().parents[1] / "configs" / "default.yaml").read_text() + (
        "sensors:\n  'camera 1': {refine: rotation, image_sigma_px: 0.7, prior_rotation_sigma_deg: [0.1, 0.1, 0.1]}\n"
        "cameras:\n  - {camera_id: 1, model: photogrammetric, pixel_size_mm: 0.004, radial: 2, "
        "priors: {focal_mm: [35.0, 0.05]}, refine: [focal, radial]}\n")
    npz = io.BytesIO()
    save_figure_data(npz, _figure_data(scene))
    files = {
        "rig_config": ("rig_config.json", json.dumps(rigs, indent=1).encode()),
        "frame_map": ("frame_map.csv", frame_map.encode()),
        "yaml_config": ("config.yaml", yaml_text.encode()),
        "control_points": ("control.csv", control.encode()),
        "marks": ("marks.csv", marks.encode()),
        "exposure_priors": ("priors.csv", priors.encode()),
        "report_data": ("report_data.npz", npz.getvalue()),
    }
    for name in MODEL_FILES:
        files[f"model:{name}.bin"] = (f"{name}.bin", (root / "bin" / f"{name}.bin").read_bytes())
        files[f"model:{name}.txt"] = (f"{name}.txt", (root / "txt" / f"{name}.txt").read_bytes())
    work = root / "work"
    work.mkdir()
    return Corpus(root=root, work=work, scene=scene, files=files)


# ------------------------------------------------------------------------------------------ mutations


def _mutate_bytes(draw, data: bytes) -> bytes:
    """One to three byte-level mutations of ``data``."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(("truncate", "random", "flip", "word", "insert", "delete", "count")))
        n = len(out)
        if kind == "truncate":
            del out[draw(st.integers(0, n)):]
        elif kind == "random":
            out = bytearray(draw(st.binary(max_size=2 * n + 16)))
        elif kind == "flip" and n:
            for _ in range(draw(st.integers(1, 8))):
                k = draw(st.integers(0, n - 1))
                out[k] ^= 1 << draw(st.integers(0, 7))
        elif kind in ("word", "count") and n >= 8:
            size = draw(st.sampled_from((4, 8)))
            k = 0 if kind == "count" else draw(st.integers(0, n - size))
            value = draw(st.sampled_from(NASTY_WORDS) | st.integers(0, 2 ** 64 - 1)) % (1 << (8 * size))
            out[k:k + size] = value.to_bytes(size, "little")
        elif kind == "insert":
            k = draw(st.integers(0, n))
            out[k:k] = draw(st.binary(min_size=1, max_size=64))
        elif kind == "delete" and n:
            k = draw(st.integers(0, n - 1))
            del out[k:k + draw(st.integers(1, 64))]
    return bytes(out)


def _mutate_text(draw, data: bytes) -> bytes:
    """One to three line- and token-level mutations of ``data`` (UTF-8 text); sometimes byte-level."""
    if draw(st.integers(0, 9)) == 0:
        return _mutate_bytes(draw, data)
    lines = data.decode("utf-8").split("\n")
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(("token", "token", "token", "delete", "duplicate", "swap", "truncate",
                                     "insert", "split")))
        k = draw(st.integers(0, max(len(lines) - 1, 0)))
        if not lines:
            lines = [""]
        if kind == "token":
            sep = draw(st.sampled_from((" ", ",", ":")))
            tokens = lines[k].split(sep)
            j = draw(st.integers(0, max(len(tokens) - 1, 0)))
            tokens[j:j + 1] = [draw(st.sampled_from(NASTY_TOKENS) | st.text(string.printable, max_size=12))]
            lines[k] = sep.join(tokens)
        elif kind == "delete":
            del lines[k]
        elif kind == "duplicate":
            lines.insert(k, lines[k])
        elif kind == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[k], lines[j] = lines[j], lines[k]
        elif kind == "truncate":
            lines[k] = lines[k][:draw(st.integers(0, len(lines[k])))]
            del lines[k + 1:]
        elif kind == "insert":
            lines.insert(k, draw(st.text(max_size=40)))
        elif kind == "split":
            cut = draw(st.integers(0, len(lines[k])))
            lines[k:k + 1] = [lines[k][:cut], lines[k][cut:]]
    return "\n".join(lines).encode("utf-8", errors="surrogatepass")


def _json_values():
    scalars = st.none() | st.booleans() | st.integers(-2 ** 40, 2 ** 40) | st.floats() | st.text(max_size=12)
    return st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                        | st.dictionaries(st.sampled_from(("cameras", "image_prefix", "ref_sensor",
                                                           "cam_from_rig_rotation", "cam_from_rig_translation",
                                                           "camera_model_name", "camera_params", "x")),
                                          inner, max_size=6), max_leaves=20)


def _crafted_npz(draw, corpus: Corpus) -> bytes:
    """A numpy archive of the report data with some arrays replaced, dropped or added."""
    arrays = dict(np.load(io.BytesIO(corpus.files["report_data"][1]), allow_pickle=False))
    for name in draw(st.lists(st.sampled_from([f.name for f in fields(FigureData)]), max_size=4, unique=True)):
        kind = draw(st.sampled_from(("drop", "shape", "dtype", "values")))
        if kind == "drop":
            del arrays[name]
        elif kind == "shape":
            shape = tuple(draw(st.lists(st.integers(0, 4), max_size=3)))
            arrays[name] = np.zeros(shape, dtype=arrays[name].dtype)
        elif kind == "dtype":
            dtype = draw(st.sampled_from(("f8", "i4", "u1", "?", "U3", "c16")))
            try:
                arrays[name] = arrays[name].astype(dtype)
            except ValueError:           # text that is not a number
                arrays[name] = np.zeros(arrays[name].shape, dtype=dtype)
        else:
            a = arrays[name]
            if a.size and a.dtype.kind in "iuf":
                a = a.copy()
                a.flat[draw(st.integers(0, a.size - 1))] = draw(st.sampled_from(
                    (-1, 10 ** 6, np.nan, np.inf) if a.dtype.kind == "f" else (-1, 10 ** 6, 2 ** 31 - 1)))
                arrays[name] = a
    if draw(st.booleans()):
        arrays["extra"] = np.arange(3)
    out = io.BytesIO()
    np.savez(out, **arrays)
    return out.getvalue()


def case_strategy(parser: str, corpus: Corpus):
    """Strategy of (file key, content) cases for ``parser``."""

    @st.composite
    def cases(draw):
        if parser in ("binary_model", "text_model"):
            ext = ".bin" if parser == "binary_model" else ".txt"
            key = f"model:{draw(st.sampled_from(MODEL_FILES))}{ext}"
            mutate = _mutate_bytes if ext == ".bin" else _mutate_text
            return key, mutate(draw, corpus.files[key][1])
        if parser == "rig_config" and draw(st.integers(0, 3)) == 0:
            return parser, json.dumps(draw(_json_values())).encode()
        if parser == "report_data":
            if draw(st.booleans()):
                return parser, _crafted_npz(draw, corpus)
            return parser, _mutate_bytes(draw, corpus.files[parser][1])
        return parser, _mutate_text(draw, corpus.files[parser][1])

    return cases()


# ------------------------------------------------------------------------------------------ running


def _write_case(corpus: Corpus, key: str, content: bytes) -> Path:
    """The case's file in the work folder, beside the valid files of its model."""
    ext = Path(corpus.files[key][0]).suffix
    model_ext = ext if key.startswith("model:") else None
    if corpus.work_model != model_ext:        # the work folder holds the valid files of another format
        shutil.rmtree(corpus.work)
        if model_ext is None:
            corpus.work.mkdir()
        else:
            shutil.copytree(corpus.root / model_ext[1:], corpus.work)
        corpus.work_model = model_ext
    elif model_ext is not None and corpus.last_key not in (None, key):
        previous = corpus.files[corpus.last_key]
        (corpus.work / previous[0]).write_bytes(previous[1])     # the previous case's file made valid again
    corpus.last_key = key if model_ext is not None else None
    for p in corpus.work.iterdir():
        if model_ext is None or p.suffix != model_ext:
            p.unlink() if p.is_file() else shutil.rmtree(p)
    path = corpus.work / corpus.files[key][0]
    path.write_bytes(content)
    return path


def run_case(parser: str, corpus: Corpus, key: str, content: bytes) -> str:
    """'ok' or 'error' (an InputError); any other exception propagates."""
    path = _write_case(corpus, key, content)
    try:
        if parser in ("binary_model", "text_model"):
            read_model(corpus.work)
        elif parser == "rig_config":
            parsed = read_rig_config(path)
            group_images(corpus.scene, GroupingOptions(rig_config=path), rig_config=parsed)
        elif parser == "frame_map":
            parsed = read_frame_map(path)
            group_images(corpus.scene, GroupingOptions(frame_map=path), frame_map=parsed)
        elif parser == "yaml_config":
            load_options(path)
        elif parser == "control_points":
            control_files.read_control_points(path)
        elif parser == "marks":
            control_files.read_marks(path)
        elif parser == "exposure_priors":
            control_files.read_exposure_priors(path)
        elif parser == "report_data":
            load_figure_data(path)
        else:
            raise ValueError(f"unknown parser {parser!r}")
    except InputError as exc:
        text = str(exc)
        # a failed allocation reported as an error is a blow-up, unless the message only quotes the input
        if "\n" in text or any(word in text and word.encode() not in content for word in BLOW_UP):
            raise AssertionError(f"not a clean one-line error: {text!r}") from None
        return "error"
    return "ok"


PARSERS = ("binary_model", "text_model", "rig_config", "frame_map", "yaml_config", "control_points", "marks",
           "exposure_priors", "report_data")


def fuzz(parser: str, corpus: Corpus, cases: int, seed_value: int, slow_s: float) -> dict:
    """Run ``cases`` cases of ``parser``; counts of ok / error / failure, the slowest case, failures."""
    counts: Counter = Counter()
    failures: list[str] = []
    slowest = [0.0]

    @settings(max_examples=cases, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(case_strategy(parser, corpus))
    def one(case):
        key, content = case
        t0 = time.perf_counter()
        try:
            outcome = run_case(parser, corpus, key, content)
        except Exception as exc:     # the failure is the finding: count it, keep going
            outcome = "failure"
            if len(failures) < 5:
                failures.append(f"{key} ({len(content)} bytes): {type(exc).__name__}: "
                                f"{' '.join(str(exc).split())[:200]}")
        elapsed = time.perf_counter() - t0
        slowest[0] = max(slowest[0], elapsed)
        if elapsed > slow_s and outcome != "failure":
            outcome = "failure"
            failures.append(f"{key}: {elapsed:.1f} s")
        counts[outcome] += 1

    seed(seed_value)(one)()
    return {"ok": counts["ok"], "error": counts["error"], "failure": counts["failure"],
            "slowest_s": slowest[0], "failures": failures}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=10000, help="cases per parser (default 10000)")
    p.add_argument("--parsers", default=",".join(PARSERS), help=f"comma-separated, from {', '.join(PARSERS)}")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--slow", type=float, default=10.0, help="a case slower than this (seconds) is a failure")
    p.add_argument("--memory-gb", type=float, default=4.0, help="address-space limit of this process")
    args = p.parse_args(argv)
    import logging
    import resource

    import pycolmap

    logging.disable(logging.WARNING)          # the parsers' warnings about the mutated files
    limit = int(args.memory_gb * 2 ** 30)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    print(f"pycolmap {pycolmap.__version__}, numpy {np.__version__}, {args.cases} cases per parser, "
          f"seed {args.seed}, address space ≤ {args.memory_gb:g} GB")
    print(f"{'parser':<16} {'ok':>7} {'error':>7} {'failure':>7} {'slowest s':>10} {'time s':>8}")
    total_failures = 0
    with tempfile.TemporaryDirectory(prefix="colmap-rig-fuzz-") as tmp:
        corpus = build_corpus(Path(tmp))
        for parser in args.parsers.split(","):
            t0 = time.perf_counter()
            r = fuzz(parser, corpus, args.cases, args.seed, args.slow)
            total_failures += r["failure"]
            print(f"{parser:<16} {r['ok']:>7} {r['error']:>7} {r['failure']:>7} {r['slowest_s']:>10.3f} "
                  f"{time.perf_counter() - t0:>8.1f}", flush=True)
            for line in r["failures"]:
                print(f"    {line}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory {peak:.0f} MiB")
    return 1 if total_failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
