"""Broken inputs end in one line naming the file and the problem, exit 2, quickly, input untouched
(issue 10, "What was seen" item 3); exit codes and interruption of ``refine``."""

from __future__ import annotations

import hashlib
import io
import os
import signal
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_rig.cli import main
from colmap_rig.errors import InputError
from colmap_rig.io.colmap_model import read_model

ROOT = Path(__file__).resolve().parents[1]


def _synth(seed: int = 1) -> pycolmap.Reconstruction:
    pycolmap.set_random_seed(seed)
    opts = pycolmap.SyntheticDatasetOptions(num_rigs=2, num_cameras_per_rig=3, num_frames_per_rig=4,
                                            num_points3D=60)
    return pycolmap.synthesize_dataset(opts)


def _write(rec: pycolmap.Reconstruction, folder: Path, text: bool = False) -> Path:
    folder.mkdir(parents=True)
    (rec.write_text if text else rec.write_binary)(str(folder))
    return folder


@pytest.fixture
def model(tmp_path) -> Path:
    return _write(_synth(), tmp_path / "in")


def _hashes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def _refused(argv: list[str], capsys, *expected: str) -> str:
    """Run the CLI; it must exit 2 with one error line (after any warnings) holding every ``expected`` text."""
    assert main(["-q", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" not in err and [line for line in err if line.startswith("colmap-rig")] == err[-1:], err
    for text in expected:
        assert text in err[-1], err[-1]
    return err[-1]


def _no_pycolmap_read(monkeypatch) -> None:
    def fail(*args, **kwargs):
        raise AssertionError("pycolmap was asked to read a file the size check should have refused")

    monkeypatch.setattr(pycolmap.Reconstruction, "read_binary", fail)
    monkeypatch.setattr(pycolmap.Reconstruction, "read_text", fail)


# ------------------------------------------------------------------------------------- binary files


@pytest.mark.parametrize("name", ["cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin"])
def test_file_cut_by_8_bytes_is_refused_by_its_own_name(model, name, monkeypatch):
    f = model / name
    f.write_bytes(f.read_bytes()[:-8])
    _no_pycolmap_read(monkeypatch)
    with pytest.raises(InputError) as err:
        read_model(model)
    assert err.value.path == f and "truncated" in err.value.problem


@pytest.mark.parametrize("content", ["random", "cut to 20 bytes", "huge count", "trailing bytes"])
def test_points3D_of_random_bytes_is_refused_before_pycolmap_allocates(model, content, monkeypatch):
    f = model / "points3D.bin"
    data = f.read_bytes()
    data = {"random": np.random.default_rng(3).bytes(len(data)), "cut to 20 bytes": data[:20],
            "huge count": struct.pack("<Q", 2 ** 62) + data[8:], "trailing bytes": data + b"\0" * 5}[content]
    f.write_bytes(data)
    _no_pycolmap_read(monkeypatch)
    with pytest.raises(InputError) as err:
        read_model(model)
    assert err.value.path == f


def test_huge_track_length_is_refused(model, monkeypatch):
    f = model / "points3D.bin"
    data = bytearray(f.read_bytes())
    data[8 + 43:8 + 51] = struct.pack("<Q", 10 ** 15)         # the first point's track length
    f.write_bytes(bytes(data))
    _no_pycolmap_read(monkeypatch)
    with pytest.raises(InputError, match="3D point record 0 declares 1000000000000000 track elements"):
        read_model(model)


def test_unknown_camera_model_id_is_refused(model):
    f = model / "cameras.bin"
    data = bytearray(f.read_bytes())
    data[12:16] = struct.pack("<i", 99)
    f.write_bytes(bytes(data))
    with pytest.raises(InputError, match="unknown camera model id 99") as err:
        read_model(model)
    assert err.value.path == f


# ------------------------------------------------------------------------------------- model values


def _edit(tmp_path: Path, change, text: bool = False) -> Path:
    rec = _synth()
    change(rec)
    return _write(rec, tmp_path / "edited", text=text)


@pytest.mark.parametrize("focal", [0.0, -5.0])
def test_non_positive_focal_length_is_refused(tmp_path, focal):
    def change(rec):
        cam = rec.cameras[1]
        params = np.array(cam.params)
        params[list(cam.focal_length_idxs())] = focal
        cam.params = params

    with pytest.raises(InputError, match="focal length") as err:
        read_model(_edit(tmp_path, change))
    assert err.value.path.name == "cameras.bin"


def test_point_at_1e300_is_refused(tmp_path):
    def change(rec):
        rec.points3D[next(iter(rec.points3D))].xyz = np.array([1e300, 0.0, 0.0])

    with pytest.raises(InputError, match="cannot be adjusted") as err:
        read_model(_edit(tmp_path, change))
    assert err.value.path.name == "points3D.bin"


def test_point_absurdly_far_from_the_block_is_refused(tmp_path):
    def change(rec):
        rec.points3D[next(iter(rec.points3D))].xyz = np.array([0.0, 0.0, 1e11])

    with pytest.raises(InputError, match="block extents from the block"):
        read_model(_edit(tmp_path, change))


def test_duplicate_image_names_are_refused(tmp_path):
    def change(rec):
        ids = sorted(rec.images)
        rec.images[ids[1]].name = rec.images[ids[0]].name

    with pytest.raises(InputError, match="both named") as err:
        read_model(_edit(tmp_path, change))
    assert err.value.path.name == "images.bin"


def test_nan_frame_translation_is_refused_by_refine_and_group(model, tmp_path, capsys):
    f = model / "frames.bin"
    data = bytearray(f.read_bytes())
    data[8 + 8 + 32:8 + 8 + 40] = struct.pack("<d", float("nan"))   # frame record 0, translation x
    f.write_bytes(bytes(data))
    before = _hashes(model)
    _refused(["refine", str(model), str(tmp_path / "r")], capsys, "frames.bin", "not finite")
    _refused(["group", str(model), str(tmp_path / "g")], capsys, "frames.bin", "not finite")
    assert _hashes(model) == before and not (tmp_path / "r").exists() and not (tmp_path / "g").exists()


def test_zero_quaternion_in_frames_txt_is_refused(tmp_path):
    src = _write(_synth(), tmp_path / "t", text=True)
    lines = (src / "frames.txt").read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    tokens = lines[k].split()
    tokens[2:6] = ["0", "0", "0", "0"]
    lines[k] = " ".join(tokens)
    (src / "frames.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="norm 0") as err:
        read_model(src)
    assert err.value.path == src / "frames.txt"


@pytest.mark.parametrize("name, line, problem", [
    ("cameras.txt", "1 PINHOLE 100 100 50 50 50", "PINHOLE has 4 parameters"),
    ("points3D.txt", "1 0 0 0 255 255 255 0.5 1", "track values"),
    ("images.txt", "1 1 0 0 0 0 0 zz 1 a.png", "'zz' is not a number"),
])
def test_bad_text_line_is_named_by_file_and_line(tmp_path, name, line, problem):
    src = _write(_synth(), tmp_path / "t", text=True)
    lines = (src / name).read_text().splitlines()
    k = next(i for i, text in enumerate(lines) if not text.startswith("#"))
    lines[k] = line
    (src / name).write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as err:
        read_model(src)
    assert err.value.path == src / name and err.value.problem.startswith(f"line {k + 1}: ")
    assert problem in err.value.problem


def test_all_points_behind_their_cameras_are_refused(tmp_path, capsys):
    flip = np.diag([-1.0, 1.0, -1.0])          # half a turn about the camera's y axis: looks backwards

    def change(rec):
        for frame in rec.frames.values():
            m = frame.rig_from_world.matrix()
            frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(flip @ m[:, :3]), flip @ m[:, 3])
        for rig in rec.rigs.values():
            for sensor, pose in rig.non_ref_sensors.items():
                m = pose.matrix()
                rig.set_sensor_from_rig(sensor, pycolmap.Rigid3d(pycolmap.Rotation3d(flip @ m[:, :3] @ flip),
                                                                 flip @ m[:, 3]))

    src = _edit(tmp_path, change)
    _refused(["refine", str(src), str(tmp_path / "r"), "--keep-model-scale"], capsys, "behind their cameras",
             "nothing adjusted")


# ------------------------------------------------------------------------------------- options, output


@pytest.mark.parametrize("flag", [["--image-sigma-px", "inf"], ["--image-sigma-px", "0"],
                                  ["--antenna-lever-arm", "nan", "0", "0"], ["--loss-scale", "-1"],
                                  ["--max-iterations", "0"], ["--reject-outliers", "nan"]])
def test_bad_numbers_on_the_command_line_are_refused(model, tmp_path, flag, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["refine", str(model), str(tmp_path / "r"), *flag])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert flag[0] in err and "Traceback" not in err


@pytest.mark.parametrize("yaml_text, key", [("image_sigma_px: .inf", "image_sigma_px"),
                                            ("antenna_lever_arm: [.nan, 0, 0]", "antenna_lever_arm"),
                                            ("solver: {loss_scale_px: .inf}", "loss_scale_px"),
                                            ("sensors: {'camera 1': {image_sigma_px: -1}}", "image_sigma_px")])
def test_bad_numbers_in_the_yaml_are_refused(model, tmp_path, yaml_text, key, capsys):
    config = tmp_path / "c.yaml"
    config.write_text(yaml_text + "\n")
    _refused(["refine", str(model), str(tmp_path / "r"), "--config", str(config)], capsys, "c.yaml", key)


def test_unwritable_output_parent_is_one_line(model, tmp_path, capsys):
    (tmp_path / "file").write_text("in the way")
    _refused(["group", str(model), str(tmp_path / "file" / "out")], capsys, "is a file, not a folder")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        # root writes into a read-only folder: then a folder of sysfs, where nobody can create one
        parent = locked if not os.access(locked, os.W_OK) else Path("/sys")
        if not parent.is_dir():
            pytest.skip("no unwritable folder to test with")
        _refused(["group", str(model), str(parent / "out")], capsys, "cannot create the output folder")
    finally:
        locked.chmod(0o755)


def test_corrupt_report_data_is_one_line(tmp_path, capsys):
    out = tmp_path / "refined"
    out.mkdir()
    (out / "report.json").write_text("{}")
    (out / "report_data.npz").write_bytes(b"PK\x03\x04" + b"\x00" * 100)
    _refused(["report", str(out), "--out", str(tmp_path / "again")], capsys, "report_data.npz")
    np.savez(out / "report_data.npz", sensor_name=np.array(["a"]))
    _refused(["report", str(out), "--out", str(tmp_path / "again")], capsys, "report_data.npz")
    assert not (tmp_path / "again").exists()


def test_report_data_that_would_not_fit_in_memory_is_refused_before_reading(tmp_path, capsys, monkeypatch):
    """A forged array header (a shape beyond its member) and a zip bomb (members inflating past the memory
    available; here 64 MiB of zeros against 16 MiB said to be free) are refused by name, before numpy
    allocates anything."""
    import zipfile

    from colmap_rig.report import figure_data

    out = tmp_path / "refined"
    out.mkdir()
    (out / "report.json").write_text("{}")
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10 ** 12,)})
    with zipfile.ZipFile(out / "report_data.npz", "w") as z:
        z.writestr("residuals.npy", header.getvalue() + bytes(64))
    _refused(["report", str(out), "--out", str(tmp_path / "again")], capsys, "claims 8000000000000 bytes")
    monkeypatch.setattr(figure_data, "_available_memory", lambda: 2 ** 24)
    np.savez_compressed(out / "report_data.npz", residuals=np.zeros(2 ** 23))
    _refused(["report", str(out), "--out", str(tmp_path / "again")], capsys, "GiB to read")
    assert not (tmp_path / "again").exists()


def test_internal_and_os_errors_are_one_line_and_debug_shows_the_traceback(model, tmp_path, capsys, monkeypatch):
    from colmap_rig import pipeline

    def boom(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(pipeline, "inspect_model", boom)
    assert main(["-q", "inspect", str(model)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "internal error (RuntimeError: a bug)" in err[0] and "--debug" in err[0]
    with pytest.raises(RuntimeError):
        main(["-q", "--debug", "inspect", str(model)])

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied", "/somewhere/cameras.bin")

    monkeypatch.setattr(pipeline, "inspect_model", denied)
    _refused(["inspect", str(model)], capsys, "colmap-rig: error: /somewhere/cameras.bin: Permission denied")


# ------------------------------------------------------------------------------------- interruption


def test_sigterm_while_writing_removes_the_temporary_folder(model, tmp_path, capsys, monkeypatch):
    from colmap_rig import pipeline

    out = tmp_path / "out"
    out.mkdir()
    (out / "earlier.txt").write_text("an earlier output")

    def signalled(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(pipeline.rig_config, "write_rig_config", signalled)
    before = _hashes(model)
    assert main(["-q", "group", str(model), str(out), "--overwrite"]) == 143
    assert "terminated (SIGTERM)" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out"]        # no .out.tmp-*
    assert _hashes(out) == {"earlier.txt": hashlib.sha256(b"an earlier output").hexdigest()}
    assert _hashes(model) == before


@pytest.fixture(scope="module")
def maltese(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "m"
    assert main(["-q", "simulate", "maltese", str(out)]) == 0
    return out


@pytest.mark.parametrize("signum, code, word", [(signal.SIGTERM, 143, "terminated"),
                                                (signal.SIGINT, 130, "interrupted")])
def test_signal_during_refine_ends_in_one_line(maltese, tmp_path, signum, code, word):
    out = tmp_path / "out"
    out.mkdir()
    (out / "earlier.txt").write_text("an earlier output")
    before = _hashes(maltese)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "colmap_rig", "refine", str(maltese / "model"), str(out),
                             "--rig-config", str(maltese / "rig_config.json"), "--overwrite"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    lines = []
    for line in proc.stderr:                      # the INFO log: the adjustment starts after the grouping
        lines.append(line)
        if "grouped" in line:
            proc.send_signal(signum)
            break
    rest = proc.communicate(timeout=300)[1]
    assert proc.returncode == code, "".join(lines) + rest
    tail = [line for line in rest.splitlines() if line.startswith("colmap-rig")]
    assert tail and word in tail[-1] and "Traceback" not in rest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]              # no .out.tmp-*
    assert _hashes(out) == {"earlier.txt": hashlib.sha256(b"an earlier output").hexdigest()}
    assert _hashes(maltese) == before


# ------------------------------------------------------------------------------------- found by fuzzing


def test_camera_width_beyond_int64_is_refused(model):
    f = model / "cameras.bin"
    data = bytearray(f.read_bytes())
    data[16:24] = struct.pack("<Q", 2 ** 63 + 5)               # camera record 0's width
    f.write_bytes(bytes(data))
    with pytest.raises(InputError, match="camera width 9223372036854775813 is out of range") as err:
        read_model(model)
    assert err.value.path == f


def test_yaml_key_that_is_a_mapping_is_refused(tmp_path):
    from colmap_rig.config import load_options

    config = tmp_path / "c.yaml"
    config.write_text("mode: constrained\n? {a: 1}\n: 3\n")
    with pytest.raises(InputError, match="line 2 column 3: a key must be a name"):
        load_options(config)


def test_control_point_id_beyond_int64_is_refused(tmp_path):
    from colmap_rig.io.control_files import read_control_points

    csv = tmp_path / "gcp.csv"
    csv.write_text(f"point3D_id,x,y,z,sx,sy,sz\n{2 ** 64},1,2,3,0.1,0.1,0.1\n")
    with pytest.raises(InputError, match="line 2: point3D_id 18446744073709551616 is out of range"):
        read_control_points(csv)


def test_degenerate_calibration_ends_in_exit_3(maltese, tmp_path, monkeypatch, capsys):
    """A calibration no COLMAP camera can hold (the write-back fit fails) ends the refinement with exit 3
    and one line, nothing written."""
    from colmap_rig import pipeline

    def degenerate(*args, **kwargs):
        raise ValueError("photogrammetric: only 3 grid pixels unproject to rays")

    monkeypatch.setattr(pipeline, "write_back_cameras", degenerate)
    config = tmp_path / "calib.yaml"
    config.write_text("cameras:\n  - camera_id: all\n    model: colmap\n    refine: [focal]\n")
    out = tmp_path / "out"
    code = main(["-q", "refine", str(maltese / "model"), str(out), "--rig-config", str(maltese / "rig_config.json"),
                 "--config", str(config)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 3, err
    assert err[-1].startswith("colmap-rig: adjustment failed: the adjusted calibration is degenerate"), err
    assert "Traceback" not in "\n".join(err) and not out.exists()
