"""The batched averaging gives every sensor (and every row of the medians) the result it has alone."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_rig.config import AveragingOptions
from colmap_rig.geometry import averaging, so3
from colmap_rig.geometry.averaging import average_rig, average_sensors, geodesic_median, geometric_median
from colmap_rig.scene.types import RigLayout
from test_averaging import corrupt, hand_block

FLOOR_ROT = np.deg2rad(0.01)
P_HALF = 0.5e-6


def assert_same(a, b, path="", rtol=1e-12):
    """Equal reports: floats to ``rtol`` (summation order), everything else exactly."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_same(a[k], b[k], f"{path}.{k}", rtol)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]", rtol)
    elif isinstance(a, float):
        assert b == pytest.approx(a, rel=rtol, abs=0.0), path
    else:
        assert a == b, path


def scattered_rows(seed):
    """(R (B, K, 3, 3), c (B, K, 3), mask (B, K)) for K = 30: scattered rows with outliers and gaps (two of
    12 exposures, scattered 10× apart), a row with 3 exposures, a row agreeing to round-off; masked entries
    hold unrelated finite poses."""
    rng = np.random.default_rng(seed)
    n_rows, K = 6, 30
    counts = [30, 12, 3, 25, 21, 12]
    sigma_rot = [1e-3, 2e-3, 1e-3, 1e-17, 5e-4, 2e-2]
    sigma_ctr = [1e-3, 5e-4, 1e-3, 1e-16, 2e-3, 1e-2]
    outliers = [3, 1, 0, 0, 2, 0]
    R = so3.exp(rng.normal(0.0, 1.0, (n_rows, K, 3)))                 # the masked entries: anything finite
    c = rng.normal(0.0, 1.0, (n_rows, K, 3))
    mask = np.zeros((n_rows, K), dtype=bool)
    for b in range(n_rows):
        mask[b, np.sort(rng.choice(K, counts[b], replace=False))] = True
        k = counts[b]
        noise = rng.normal(0.0, 1.0, (k, 3)) * sigma_rot[b]
        if b == 4:                                                   # anisotropic: mostly about one axis
            noise *= np.array([0.1, 0.2, 3.0])
        R_b = so3.exp(rng.normal(0.0, 1.0, 3))[None] @ so3.exp(noise)
        c_b = rng.normal(0.0, 0.1, 3) + rng.normal(0.0, 1.0, (k, 3)) * sigma_ctr[b]
        bad = rng.choice(k, outliers[b], replace=False)
        R_b[bad] = so3.exp(rng.normal(0.0, 0.05, (bad.size, 3))) @ R_b[bad]
        c_b[bad] += rng.normal(0.0, 0.05, (bad.size, 3))
        R[b, mask[b]], c[b, mask[b]] = R_b, c_b
    return R, c, mask


def test_medians_stop_row_by_row_as_alone():
    """Rows of one batch converge after very different numbers of iterations (round-off agreement, scatter,
    a tight cluster with far points); each must stop where it stops alone."""
    rng = np.random.default_rng(1)
    K = 16
    spread = np.array([1e-15, 1e-3, 0.3, 1e-2])[:, None, None]
    R = so3.exp(rng.normal(0.0, 1.0, (4, 1, 3)) + rng.normal(0.0, 1.0, (4, K, 3)) * spread)
    x = rng.normal(0.0, 1.0, (4, 1, 3)) + rng.normal(0.0, 1.0, (4, K, 3)) * spread
    x[3, :3] += 5.0
    ones = np.ones((4, K), dtype=bool)
    R_batch, x_batch = geodesic_median(R, ones), geometric_median(x, ones)
    for b in range(4):
        np.testing.assert_allclose(R_batch[b], geodesic_median(R[b:b + 1], ones[:1])[0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(x_batch[b], geometric_median(x[b:b + 1], ones[:1])[0], rtol=0, atol=1e-15)


def test_medians_of_rows_with_gaps_as_alone():
    """Rows with different counts and masked gaps (the frames posed from their other members, the sensors)."""
    R, c, mask = scattered_rows(2)
    R_med, c_med = averaging._medians(R, c, mask)
    for b in range(len(mask)):
        one = np.ones((1, mask[b].sum()), dtype=bool)
        np.testing.assert_allclose(R_med[b], geodesic_median(R[b][mask[b]][None], one)[0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(c_med[b], geometric_median(c[b][mask[b]][None], one)[0], rtol=0, atol=1e-15)


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_average_sensors_batched_as_one_at_a_time(seed):
    R, c, mask = scattered_rows(seed)
    floor_ctr = 1e-4
    names = [f"s{b}" for b in range(len(mask))]
    batch = average_sensors(R, c, mask, FLOOR_ROT, floor_ctr, P_HALF, 5, names)
    assert batch.outlier[0].sum() >= 3 and batch.outlier[1].sum() >= 1 and not batch.outlier[3].any()
    assert batch.outlier_test[2] == {"applied": False} and batch.outlier_test[0]["applied"]
    for b in range(len(mask)):
        m = mask[b]
        alone = average_sensors(R[b][m][None], c[b][m][None], np.ones((1, m.sum()), dtype=bool),
                                FLOOR_ROT, floor_ctr, P_HALF, 5, names[b:b + 1])
        np.testing.assert_array_equal(batch.outlier[b][m], alone.outlier[0])
        assert not batch.outlier[b][~m].any()
        np.testing.assert_allclose(batch.rotation[b], alone.rotation[0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(batch.centre[b], alone.centre[0], rtol=1e-14, atol=0)
        np.testing.assert_allclose(batch.angle[b][m], alone.angle[0], rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(batch.distance[b][m], alone.distance[0], rtol=1e-12, atol=1e-18)
        assert_same(alone.outlier_test[0], batch.outlier_test[b])


def sub_rig(lay: RigLayout, keep_sensors: list[int]):
    """The rig of ``lay`` with only ``keep_sensors`` (the reference 0 first) and their images: (layout, image rows)."""
    images = np.flatnonzero(np.isin(lay.image_sensor, keep_sensors))
    new_index = {s: i for i, s in enumerate(keep_sensors)}
    sub = RigLayout(
        rig_id=lay.rig_id, rig_ref_sensor=np.array([0]), sensor_rig=np.zeros(len(keep_sensors), dtype=np.int64),
        sensor_camera=np.arange(len(keep_sensors)), sensor_name=tuple(lay.sensor_name[s] for s in keep_sensors),
        frame_id=lay.frame_id, frame_rig=lay.frame_rig, frame_name=lay.frame_name,
        image_sensor=np.array([new_index[s] for s in lay.image_sensor[images]]), image_frame=lay.image_frame[images])
    return sub, images


def test_each_sensor_as_in_a_rig_of_its_own():
    """average_rig on a 5-sensor rig (scattered, outliers, 30 / 22 / 4 / 30 exposures with the reference, one
    sensor agreeing to round-off) against a rig of the reference and that sensor alone. The centre floor
    scales with the rig's median lever arm, so it is set below every scatter here."""
    rng = np.random.default_rng(6)
    lay, truth, rfw, cfw = hand_block(31, num_sensors=5, num_frames=30, rot_sigma=1e-3, ctr_sigma=1e-3)
    exact_rig = truth[lay.image_sensor].compose(rfw[lay.image_frame])      # sensor 4 and the reference, exact
    exact = np.isin(lay.image_sensor, [0, 4])
    cfw = type(cfw)(np.where(exact[:, None, None], exact_rig.rotation, cfw.rotation),
                    np.where(exact[:, None], exact_rig.translation, cfw.translation))
    posed = np.ones(len(cfw), dtype=bool)
    posed[(lay.image_sensor == 2) & (lay.image_frame < 8)] = False          # 22 exposures
    posed[(lay.image_sensor == 3) & (lay.image_frame >= 4)] = False         # 4: below min_exposures
    img = {s: np.flatnonzero(lay.image_sensor == s) for s in range(5)}
    cfw = corrupt(cfw, img[1][[3, 17, 25]], rng)                          # never two sensors in one frame
    cfw = corrupt(cfw, img[2][[10, 21]], rng, angle_deg=2.0, shift=0.0)
    names = tuple(f"{lay.sensor_name[s]}/{lay.frame_name[f]}" for s, f in zip(lay.image_sensor, lay.image_frame))
    options = AveragingOptions(min_translation_sigma=1e-9)
    full = average_rig(cfw, posed, lay, None, options, image_name=names)
    by_sensor = full.report["sensors"]
    assert len(by_sensor[1]["exposures_rejected"]) == 3 and len(by_sensor[2]["exposures_rejected"]) == 2
    assert len(by_sensor[2]["exposures_used"]) == 20 and by_sensor[3]["outlier_test"] == {"applied": False}
    for s in range(1, 5):
        sub, images = sub_rig(lay, [0, s])
        alone = average_rig(cfw[images], posed[images], sub, None, options,
                            image_name=tuple(names[i] for i in images))
        assert_same(alone.report["sensors"][1], by_sensor[s], f"sensor {s}")
        np.testing.assert_allclose(full.sensor_from_rig.rotation[s], alone.sensor_from_rig.rotation[1],
                                   rtol=0, atol=1e-15)
        np.testing.assert_allclose(full.sensor_from_rig.translation[s], alone.sensor_from_rig.translation[1],
                                   rtol=1e-13, atol=0)
        np.testing.assert_array_equal(full.rig_from_world.rotation, alone.rig_from_world.rotation)


@pytest.mark.parametrize("noise, shortcut", [(0.0, True), (2e-6, True), (1e-5, False), (1e-4, False)])
def test_agreeing_sensors_skip_the_robust_pass_with_its_result(monkeypatch, noise, shortcut):
    """An exact rig model's relative poses (noise 0: they agree to round-off) and poses scattered well below
    the floors (1.7e-4 rad, 6.9e-5 here) skip the robust pass (no _classify); closer to them they are tested.
    Either way the report is the robust pass's."""
    lay, _, _, cfw = hand_block(32, num_sensors=4, num_frames=25, rot_sigma=noise, ctr_sigma=noise)
    calls = []
    classify = averaging._classify
    monkeypatch.setattr(averaging, "_classify", lambda *a: calls.append(1) or classify(*a))
    result = average_rig(cfw, np.ones(len(cfw), bool), lay, None, AveragingOptions())
    assert (not calls) == shortcut
    monkeypatch.setattr(averaging, "_flags_nothing", lambda angle, *args: np.zeros(len(angle), dtype=bool))
    robust = average_rig(cfw, np.ones(len(cfw), bool), lay, None, AveragingOptions())
    assert calls
    assert_same(robust.report, result.report, rtol=1e-14)
    np.testing.assert_array_equal(robust.sensor_from_rig.rotation, result.sensor_from_rig.rotation)
