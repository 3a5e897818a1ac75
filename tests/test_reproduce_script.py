"""scripts/reproduce_maset2023.py end to end: 1 trial at 2 noise levels (0.5 and 5 px) in a temp dir."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from colmap_rig.simulate.maltese import maltese_block
from tests.script_loader import load_script

COLUMNS = ["noise_px", "mode", "trial", "seed", "rmsre_px", "sigma0_px", "rrv_paper_px", "points_rms_m",
           "centres_rms_m", "iterations", "converged", "seconds"]


@pytest.fixture(scope="module")
def script():
    return load_script("reproduce_maset2023")


@pytest.fixture(scope="module")
def run(script, tmp_path_factory):
    out = tmp_path_factory.mktemp("maset2023")
    result = script.main(["--trials", "1", "--levels", "2", "--seed", "3", "--out", str(out)])
    with open(out / "data" / "maset2023.csv", newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames
        rows = list(reader)
    with open(out / "data" / "maset2023_summary.csv", newline="") as f:
        summary = list(csv.DictReader(f))
    return {"out": out, "header": header, "rows": rows, "summary": summary, "result": result}


def _by(rows):
    return {(float(r["noise_px"]), r["mode"]): r for r in rows}


def test_csv_columns_and_rows(run):
    assert run["header"] == COLUMNS
    assert sorted(_by(run["rows"])) == [(0.5, "constrained"), (0.5, "unconstrained"),
                                        (5.0, "constrained"), (5.0, "unconstrained")]
    assert all(r["converged"] == "True" and r["trial"] == "0" for r in run["rows"])
    summary = _by(run["summary"])
    for key, row in _by(run["rows"]).items():   # one trial: the means are the values
        assert summary[key]["trials"] == "1"
        for m in ("rmsre_px", "sigma0_px", "rrv_paper_px", "points_rms_m", "centres_rms_m"):
            assert float(summary[key][m]) == pytest.approx(float(row[m]), rel=1e-12)
    for name in ("maset2023_image_space.png", "maset2023_object_space.png"):
        assert (run["out"] / "figures" / name).stat().st_size > 10_000


def test_constrained_object_space_errors_are_lower(run):
    rows = _by(run["rows"])
    for noise in (0.5, 5.0):
        c, u = rows[(noise, "constrained")], rows[(noise, "unconstrained")]
        assert float(c["points_rms_m"]) < float(u["points_rms_m"])
        assert float(c["centres_rms_m"]) < float(u["centres_rms_m"])


def test_image_space_figures_match_the_paper(run):
    """σ0 and RRV ≈ the added σ (r ≈ 2·10⁴: a few ‰ sampling error); RMSRE below σ, lower unconstrained."""
    rows = _by(run["rows"])
    for noise in (0.5, 5.0):
        for mode in ("constrained", "unconstrained"):
            r = rows[(noise, mode)]
            assert float(r["sigma0_px"]) == pytest.approx(noise, rel=0.03)
            assert float(r["sigma0_px"]) < float(r["rrv_paper_px"]) < 1.01 * float(r["sigma0_px"])
            assert float(r["rmsre_px"]) < 0.97 * float(r["sigma0_px"])
        assert float(rows[(noise, "unconstrained")]["rmsre_px"]) < float(rows[(noise, "constrained")]["rmsre_px"])


def test_rrv_uses_the_papers_counts(run):
    """rrv_paper = RMSRE·sqrt(ℓ/(ℓ−p)) with ℓ = 2·image points and the paper's p = 6mk + 3n (BBA),
    6(m + k − 1) + 3n (CRO-BBA), counted on the block regenerated from the CSV's seed."""
    rows = _by(run["rows"])
    for noise in (0.5, 5.0):
        seed = int(rows[(noise, "constrained")]["seed"])
        observed = maltese_block(noise_px=noise, seed=seed).observed
        ell = 2 * len(observed.obs_image)
        n = len(np.unique(observed.obs_point))
        m, k = observed.num_images // 5, 5
        for mode, p in (("unconstrained", 6 * m * k + 3 * n), ("constrained", 6 * (m + k - 1) + 3 * n)):
            r = rows[(noise, mode)]
            assert float(r["rrv_paper_px"]) == pytest.approx(float(r["rmsre_px"]) * np.sqrt(ell / (ell - p)),
                                                             rel=1e-6)


def test_trial_seeds_are_distinct_and_reproducible(script):
    seeds = {script.trial_seed(0, level, trial) for level in range(10) for trial in range(100)}
    assert len(seeds) == 1000
    assert script.trial_seed(3, 1, 0) == script.trial_seed(3, 1, 0) != script.trial_seed(4, 1, 0)
    np.testing.assert_allclose(script.noise_levels(10)[[0, -1]], [0.5, 5.0])
    assert np.allclose(np.diff(np.log(script.noise_levels(10))), np.log(10) / 9)
