"""Strict YAML options: the documented defaults, unknown/duplicate keys, types, overrides."""

from __future__ import annotations

from pathlib import Path

import pytest

from colmap_rig.config import Loss, Mode, Refine, RefineOptions, apply_overrides, load_options
from colmap_rig.errors import InputError

DEFAULT_YAML = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"


def test_default_yaml_is_the_builtin_defaults():
    assert load_options(DEFAULT_YAML) == RefineOptions()


def _write(tmp_path, text: str) -> Path:
    path = tmp_path / "c.yaml"
    path.write_text(text)
    return path


def test_sections_enums_paths_and_sensors(tmp_path):
    path = _write(tmp_path, """
mode: fixed-rig
grouping: {rig_config: rigs/r.json}
solver: {loss: huber, loss_scale_px: 2.5, max_iterations: 7}
sensors:
  forward/: {refine: rotation, prior_rotation_sigma_deg: [0.1, 0.1, 0.2]}
""")
    opt = load_options(path)
    assert opt.mode is Mode.FIXED_RIG and opt.solver.loss is Loss.HUBER and opt.solver.max_iterations == 7
    assert opt.grouping.rig_config == tmp_path.resolve() / "rigs" / "r.json"   # relative to the YAML file
    assert opt.sensors["forward/"].refine is Refine.ROTATION
    assert opt.sensors["forward/"].prior_rotation_sigma_deg == (0.1, 0.1, 0.2)


@pytest.mark.parametrize("text, message", [
    ("solver: {max_iteration: 3}", "unknown key solver.max_iteration"),
    ("mode: constrained\nmode: fixed-rig\n", "duplicate key 'mode'"),
    ("mode: rigid", "mode: 'rigid' is not one of"),
    ("solver: {max_iterations: many}", "solver.max_iterations must be a number"),
    ("solver: {max_iterations: 0}", "solver.max_iterations=0 must be >= 1"),
    ("solver: {loss_scale_px: -1}", "loss_scale_px=-1.0 must be > 0"),
    ("grouping: {rig_config: a.json, frame_pattern: x}", "give at most one of"),
    ("sensors: {a: {prior_rotation_sigma_deg: [1, 2]}}", "must be a list of 3 values"),
    ("mode: [", "invalid YAML"),
])
def test_errors_name_the_file_and_key(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(InputError, match=message) as exc:
        load_options(path)
    assert exc.value.path == path


def test_cli_overrides_win_and_are_checked(tmp_path):
    path = _write(tmp_path, "solver: {max_iterations: 7}\nimage_sigma_px: 2.0\n")
    opt = load_options(path, {"solver.max_iterations": 3, "image_sigma_px": None})
    assert opt.solver.max_iterations == 3 and opt.image_sigma_px == 2.0
    with pytest.raises(InputError, match="--max-iterations"):
        apply_overrides(RefineOptions(), {"solver.max_iterations": -1})


def test_readme_calibration_example_loads(tmp_path):
    """The self-calibration YAML shown in the README is a valid config."""
    import re

    readme = (Path(__file__).parent.parent / "README.md").read_text()
    block = re.search(r"```yaml\n(# colmap-rig refine IN OUT --rig-config rig.json --config calib.yaml\n.*?)```",
                      readme, re.S).group(1)
    (tmp_path / "calib.yaml").write_text(block)
    options = load_options(tmp_path / "calib.yaml")
    (camera,) = options.cameras
    assert camera.camera_id == "all" and camera.affinity == "before_distortion" and camera.refine[-1] == "b1"
    assert camera.image_variant.groups == r"flight(?P<group>\d+)"
    assert options.control_points == tmp_path / "gcp.csv" and options.antenna_lever_arm == (0.0, 0.0, 0.1)


@pytest.mark.parametrize("entry, message", [
    ("{camera_id: 1, model: photogrammetric, refine: [focal]}", "pixel_size_mm or sensor_size_mm is required"),
    ("{camera_id: 1, model: photogrammetric, pixel_size_mm: 0.004, refine: [b1]}", "affinity='none'"),
    ("{camera_id: 1, model: computer_vision, pixel_size_mm: 0.004, tangential: 0, refine: [tangential]}",
     "tangential=0"),
    ("{camera_id: 1, model: photogrammetric, pixel_size_mm: 0.004, refine: [focus]}", "known names"),
    ("{camera_id: 1, model: photogrammetric, pixel_size_mm: 0.004, radial: 4}", "radial=4 must be 0..3"),
    ("{camera_id: 1, priors: {fx: [400, 0]}}", "must be > 0"),
    ("{camera_id: 1, lens: x}", "unknown key cameras[0].lens"),
    ("{camera_id: best}", "'best' must be a camera id or 'all'"),
])
def test_camera_entries_are_checked_when_loading(tmp_path, entry, message):
    path = tmp_path / "c.yaml"
    path.write_text(f"cameras:\n  - {entry}\n")
    with pytest.raises(InputError) as err:
        load_options(path)
    assert str(path) in str(err.value) and message in str(err.value)
