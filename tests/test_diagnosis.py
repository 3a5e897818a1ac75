"""Rank diagnosis: a singular block names the parameters it leaves free, instead of failing."""

from __future__ import annotations

import numpy as np

from colmap_rig.config import GroupingOptions, Mode, RefineOptions
from colmap_rig.pipeline import refine_scene
from colmap_rig.simulate.maltese import maltese_block
from colmap_rig.stats.diagnosis import null_space_parameters

PATTERN = GroupingOptions(frame_pattern=r"(?P<sensor>[a-z]+/)(?P<frame>.*)", ref_sensor="nadir/")


def test_named_null_space_of_a_small_matrix():
    J = np.array([[1.0, 1.0, 0.0], [2.0, 2.0, 0.0]])          # a − b unobserved, c never observed
    names = ("a", "b", "c")
    entries = null_space_parameters(J.T @ J, names)
    assert entries[0]["parameters"] == ["c"] and "no observation" in entries[0]["reason"]
    assert sorted(entries[1]["parameters"]) == ["a", "b"]


def test_an_image_left_with_two_points_is_named():
    block = maltese_block(noise_px=0.5, seed=3, num_strips=2, exposures_per_strip=5)
    scene = block.observed
    victim = scene.image_name.index("left/0003.jpg")
    mine = np.flatnonzero(scene.obs_image == victim)
    keep = np.ones(len(scene.obs_image), dtype=bool)
    keep[mine[2:]] = False                                      # two image points left: 4 equations, 6 unknowns
    scene = scene.with_changes(obs_image=scene.obs_image[keep], obs_point=scene.obs_point[keep],
                               obs_keypoint=scene.obs_keypoint[keep], obs_xy=scene.obs_xy[keep])
    outcome = refine_scene(scene, RefineOptions(mode=Mode.UNCONSTRAINED, grouping=PATTERN))
    datum = outcome.report["datum"]
    assert datum["numerical_rank_deficiency"] == 2 and datum["consistent"] is False
    named = {p for entry in datum["null_space"] for p in entry["parameters"]}
    assert named and all("'left/0003.jpg'" in p for p in named)
    # the rig-constrained block stays determined: the exposure's other images carry it
    outcome = refine_scene(scene, RefineOptions(mode=Mode.CONSTRAINED, grouping=PATTERN))
    assert outcome.report["datum"]["consistent"] is True


def test_a_spread_null_vector_lists_its_largest_components():
    rng = np.random.default_rng(1)
    direction = 1.0 + 0.1 * rng.normal(size=40)                      # every share ≈ 1/40
    basis = np.linalg.qr(np.column_stack([direction, rng.normal(size=(40, 39))]))[0][:, 1:]
    S = basis @ np.diag(rng.uniform(1, 2, 39)) @ basis.T               # null vector = direction, spread over 40
    entries = null_space_parameters(S, tuple(f"u{i}" for i in range(40)))
    assert len(entries) == 1 and len(entries[0]["parameters"]) == 5
    assert entries[0]["parameters"][0] == f"u{int(np.argmax(np.abs(direction)))}"
    assert "spread over" in entries[0]["reason"]
