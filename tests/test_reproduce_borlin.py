"""scripts/reproduce_borlin.py (paper 001, Table 1) on the quick network, and self-calibration of
noisy data recovering the true intrinsics within their predicted precision."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from colmap_rig import RefineOptions, refine
from colmap_rig.config import Mode
from colmap_rig.io.colmap_model import reconstruction_from_scene
from colmap_rig.simulate.convergent import B1_PAPER, convergent_network, dslr_camera
from tests.script_loader import load_script


@pytest.fixture(scope="module")
def script():
    return load_script("reproduce_borlin")


@pytest.fixture(scope="module")
def run(script, tmp_path_factory):
    out = tmp_path_factory.mktemp("borlin")
    rows = script.main(["--quick", "--out", str(out)])
    return {"out": out, "rows": {(r["simulated_model"], r["analysis_model"]): r for r in rows}}


def test_table_rows_and_files(script, run):
    rows = run["rows"]
    assert sorted(rows) == [(s, m) for s in (3, 4) for m in (2, 3, 4)]
    assert all(r["converged"] for r in rows.values())
    assert {k: r["n"] for k, r in rows.items()} == {k: 8 if k[1] == 2 else 10 for k in rows}
    with open(run["out"] / "data" / "borlin_table1.csv", newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == script.COLUMNS
        written = list(reader)
    assert len(written) == 6
    for w in written:
        r = rows[(int(w["simulated_model"]), int(w["analysis_model"]))]
        assert float(w["sigma0"]) == pytest.approx(r["sigma0"], rel=1e-12)
    table = (run["out"] / "data" / "borlin_table1.md").read_text()
    assert table.count("\n") == 8 and "| 3 | 3 |" in table


@pytest.mark.parametrize("simulated", [3, 4])
def test_correct_model_recovers_b1_and_wrong_ones_do_not(run, simulated):
    rows = run["rows"]
    right = rows[(simulated, simulated)]
    wrong = rows[(simulated, 7 - simulated)]        # the other affinity placement
    none = rows[(simulated, 2)]
    assert right["b1_true"] == B1_PAPER
    assert abs(right["b1_hat"] - B1_PAPER) < 1e-5
    assert right["sigma0"] < 1e-3 and right["rms_2d_px"] < 1e-4 and right["rmse_um"] < 1e-3
    assert none["sigma0"] > 10 * right["sigma0"] and none["sigma0"] > 10.0      # b1 missing: px-level residuals
    assert none["rmse_um"] > 100.0
    assert wrong["sigma0"] > 10 * right["sigma0"] and wrong["rmse_um"] > 0.5
    assert 1e-5 < abs(wrong["b1_hat"] - B1_PAPER) < 1e-3
    # the image figures agree with each other: 2-D RMS = √2 · per-coordinate RMSRE (image points only)
    for r in (right, wrong, none):
        assert r["rms_2d_px"] == pytest.approx(np.sqrt(2) * r["rmsre_px"], rel=1e-9)
        assert r["sigma0"] * 0.1 == pytest.approx(r["sigma0_px"], rel=1e-12)


def test_noisy_self_calibration_recovers_the_truth_within_its_precision(script):
    calibration, params = dslr_camera("before_distortion")
    block = convergent_network(calibration=calibration, params=params, seed=0, noise_px=0.1)
    options = RefineOptions(mode=Mode.UNCONSTRAINED, image_sigma_px=0.1, cameras=(script.camera_options(3),))
    result = refine(reconstruction_from_scene(block.observed), options=options)
    assert result.report["termination"]["converged"]
    assert 0.93 < result.report["sigma0"] < 1.07              # the noise is the a-priori σ
    camera = script.camera_estimates(result.report)
    assert camera["param_names"] == list(calibration.param_names)
    for name in ("c_mm", "xp_mm", "yp_mm", "K1", "b1"):
        true = params[calibration.param_names.index(name)]
        std = camera["std"][name]
        assert 0 < std < 0.05 * max(abs(true), 1e-3), name
        assert abs(camera["values"][name] - true) < 3 * std, (name, camera["values"][name], true, std)
