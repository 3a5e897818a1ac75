"""Robust rig averaging against truth and against pycolmap.apply_rig_config."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pycolmap
import pytest

from colmap_rig.config import AveragingOptions
from colmap_rig.errors import InputError
from colmap_rig.geometry import so3
from colmap_rig.geometry.averaging import (average_rig, chordal_mean, geodesic_median, geometric_median,
                                           scale_points_and_poses)
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.scene.types import RigLayout

ARCSEC = 180 / np.pi * 3600


@dataclass
class Given:
    sensor_from_rig: Rigid
    given: np.ndarray


def random_rotations(rng, n, angle_sigma):
    return so3.exp(rng.normal(0.0, angle_sigma, (n, 3)))


def make_layout(num_sensors: int, num_frames: int) -> RigLayout:
    """One rig, sensor 0 the reference, image i = frame i // S, sensor i % S."""
    return RigLayout(
        rig_id=np.array([1]), rig_ref_sensor=np.array([0]),
        sensor_rig=np.zeros(num_sensors, dtype=np.int64), sensor_camera=np.arange(num_sensors),
        sensor_name=tuple(f"cam{s}" for s in range(num_sensors)),
        frame_id=np.arange(1, num_frames + 1), frame_rig=np.zeros(num_frames, dtype=np.int64),
        frame_name=tuple(f"f{f:03d}" for f in range(num_frames)),
        image_sensor=np.tile(np.arange(num_sensors), num_frames),
        image_frame=np.repeat(np.arange(num_frames), num_sensors))


def truth_rig(rng, num_sensors, lever=0.1):
    R = so3.exp(rng.normal(0, 0.5, (num_sensors, 3)))
    c = rng.normal(0, lever, (num_sensors, 3))
    R[0], c[0] = np.eye(3), 0.0
    return Rigid(R, -np.einsum("sij,sj->si", R, c))


def hand_block(seed, num_sensors=4, num_frames=20, rot_sigma=1e-3, ctr_sigma=1e-3):
    """Truth rig, truth frames, and independently perturbed image poses (rotation left-perturbed, centre moved)."""
    rng = np.random.default_rng(seed)
    sensor_from_rig = truth_rig(rng, num_sensors)
    R_f = so3.exp(rng.normal(0, 1.0, (num_frames, 3)))
    C_f = rng.normal(0, 20.0, (num_frames, 3))
    rig_from_world = Rigid(R_f, -np.einsum("fij,fj->fi", R_f, C_f))
    lay = make_layout(num_sensors, num_frames)
    cfw = sensor_from_rig[lay.image_sensor].compose(rig_from_world[lay.image_frame])
    cfw = perturb(rng, cfw, rot_sigma, ctr_sigma)
    return lay, sensor_from_rig, rig_from_world, cfw


def perturb(rng, cfw: Rigid, rot_sigma, ctr_sigma, index=None):
    index = np.arange(len(cfw)) if index is None else np.asarray(index)
    R, t = cfw.rotation.copy(), cfw.translation.copy()
    C = cfw.target_origin_in_source()
    R[index] = random_rotations(rng, index.size, rot_sigma) @ R[index]
    C[index] = C[index] + rng.normal(0, ctr_sigma, (index.size, 3))
    t[index] = -np.einsum("nij,nj->ni", R[index], C[index])
    return Rigid(R, t)


def corrupt(cfw: Rigid, index, rng, angle_deg=5.0, shift=1.0):
    """Rotate the given images by angle_deg about a random axis and move their centres by `shift`."""
    index = np.asarray(index)
    axis = rng.normal(size=(index.size, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    R, t = cfw.rotation.copy(), cfw.translation.copy()
    C = cfw.target_origin_in_source()
    direction = rng.normal(size=(index.size, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    R[index] = so3.exp(axis * np.deg2rad(angle_deg)) @ R[index]
    C[index] = C[index] + shift * direction
    t[index] = -np.einsum("nij,nj->ni", R[index], C[index])
    return Rigid(R, t)


def sensor_errors(est: Rigid, truth: Rigid):
    """Per sensor: rotation error (arcsec) and lever-arm error (units)."""
    rot = so3.angle_between(est.rotation, truth.rotation) * ARCSEC
    lev = np.linalg.norm(est.target_origin_in_source() - truth.target_origin_in_source(), axis=1)
    return rot, lev


# ---------------------------------------------------------------- pycolmap reference


def colmap_block(tmp_path, seed, corrupt_fraction=0.0, num_cameras=3, num_frames=20,
                 rot_sigma=1e-3, ctr_sigma=1e-3, unposed=()):
    """A pycolmap synthetic rig, re-posed image by image with noise (and corruption) in a trivial-rig
    reconstruction, then apply_rig_config. Returns our inputs, truth and COLMAP's averages."""
    rng = np.random.default_rng(seed)
    pycolmap.set_random_seed(seed)
    opt = pycolmap.SyntheticDatasetOptions(num_rigs=1, num_cameras_per_rig=num_cameras,
                                           num_frames_per_rig=num_frames, num_points3D=10)
    db = pycolmap.Database.open(str(tmp_path / f"db{seed}.db"))
    rec = pycolmap.synthesize_dataset(opt, db)
    (rig,) = rec.rigs.values()
    cams = sorted(rec.cameras)
    ref_cam = rig.ref_sensor_id.id
    cams = [ref_cam] + [c for c in cams if c != ref_cam]
    images = sorted(rec.images.values(), key=lambda im: im.image_id)
    frame_names = sorted({im.name.split("_", 1)[1] for im in images})
    truth_sfr = Rigid.identity(num_cameras)
    for s, c in enumerate(cams[1:], start=1):
        m = rig.sensor_from_rig(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, c)).matrix()
        truth_sfr = Rigid(np.where(np.arange(num_cameras)[:, None, None] == s, m[None, :, :3], truth_sfr.rotation),
                          np.where(np.arange(num_cameras)[:, None] == s, m[None, :, 3], truth_sfr.translation))
    mats = np.stack([im.cam_from_world().matrix() for im in images])
    cfw = Rigid(mats[:, :, :3], mats[:, :, 3])
    cfw = perturb(rng, cfw, rot_sigma, ctr_sigma)
    image_sensor = np.array([cams.index(im.camera_id) for im in images])
    image_frame = np.array([frame_names.index(im.name.split("_", 1)[1]) for im in images])
    n_bad = int(round(corrupt_fraction * num_frames))
    bad_frames = rng.choice(num_frames, n_bad, replace=False)
    if n_bad:
        # corrupt one non-reference image in each bad exposure
        bad_img = np.flatnonzero(np.isin(image_frame, bad_frames) & (image_sensor == 1))
        cfw = corrupt(cfw, bad_img, rng)

    new = pycolmap.Reconstruction()
    for cam in rec.cameras.values():
        new.add_camera_with_trivial_rig(cam)
    posed = np.ones(len(images), bool)
    for s, f in unposed:                    # (sensor, frame) pairs left unregistered
        posed[(image_sensor == s) & (image_frame == f)] = False
    for i, im in enumerate(images):
        image = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id)
        if posed[i]:
            pose = pycolmap.Rigid3d(np.concatenate([cfw.rotation[i], cfw.translation[i][:, None]], axis=1))
            new.add_image_with_trivial_frame(image, pose)
        else:
            new.add_image_with_trivial_frame(image)
    config = pycolmap.RigConfig(cameras=[
        pycolmap.RigConfigCamera(image_prefix=f"camera{c:06d}_", ref_sensor=(s == 0)) for s, c in enumerate(cams)])
    pycolmap.apply_rig_config([config], db, new)
    (new_rig,) = new.rigs.values()
    colmap_R, colmap_t = np.tile(np.eye(3), (num_cameras, 1, 1)), np.zeros((num_cameras, 3))
    for s, c in enumerate(cams[1:], start=1):
        m = new_rig.sensor_from_rig(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, c)).matrix()
        colmap_R[s], colmap_t[s] = m[:, :3], m[:, 3]
    colmap_rfw = {}
    for frame in new.frames.values():
        names = {new.images[d.id].name.split("_", 1)[1] for d in frame.image_ids}
        (fname,) = names
        m = frame.rig_from_world.matrix()
        colmap_rfw[frame_names.index(fname)] = m
    db.close()
    lay = RigLayout(
        rig_id=np.array([1]), rig_ref_sensor=np.array([0]), sensor_rig=np.zeros(num_cameras, dtype=np.int64),
        sensor_camera=np.arange(num_cameras), sensor_name=tuple(f"camera{c:06d}_" for c in cams),
        frame_id=np.arange(1, num_frames + 1), frame_rig=np.zeros(num_frames, dtype=np.int64),
        frame_name=tuple(frame_names), image_sensor=image_sensor, image_frame=image_frame)
    rfw = np.stack([colmap_rfw[f] for f in range(num_frames)])
    return dict(layout=lay, cfw=cfw, posed=posed, truth=truth_sfr, colmap=Rigid(colmap_R, colmap_t),
                colmap_rfw=Rigid(rfw[:, :, :3], rfw[:, :, 3]), names=tuple(im.name for im in images),
                bad_frames=bad_frames)


def test_clean_matches_apply_rig_config(tmp_path):
    b = colmap_block(tmp_path, seed=3)
    lay = b["layout"]
    res = average_rig(b["cfw"], np.ones(len(b["cfw"]), bool), lay, None, AveragingOptions(), image_name=b["names"])
    json.dumps(res.report)
    for entry in res.report["sensors"]:
        assert entry["exposures_rejected"] == []
    ours, colmap = res.sensor_from_rig, b["colmap"]
    rot_diff = so3.angle_between(ours.rotation, colmap.rotation)
    scale = np.linalg.norm(colmap.translation, axis=1).max()
    t_diff = np.linalg.norm(ours.translation - colmap.translation, axis=1) / scale
    assert rot_diff.max() < 1e-9 and t_diff.max() < 1e-9
    assert res.frame_posed.all()
    assert so3.angle_between(res.rig_from_world.rotation, b["colmap_rfw"].rotation).max() < 1e-9
    assert np.abs(res.rig_from_world.translation - b["colmap_rfw"].translation).max() < 1e-9
    rot_ours, lev_ours = sensor_errors(ours, b["truth"])
    rot_col, lev_col = sensor_errors(colmap, b["truth"])
    print(f"\n[clean]     ours   rot err {rot_ours[1:].max():8.2f} arcsec  lever err {lev_ours[1:].max():.2e}"
          f"\n[clean]     COLMAP rot err {rot_col[1:].max():8.2f} arcsec  lever err {lev_col[1:].max():.2e}")


def test_reference_missing_matches_apply_rig_config(tmp_path):
    # frame 8: reference and sensor 2 unposed (one member left); frame 3: reference unposed
    b = colmap_block(tmp_path, seed=9, unposed=[(0, 3), (0, 8), (2, 8)])
    res = average_rig(b["cfw"], b["posed"], b["layout"], None, AveragingOptions())
    assert so3.angle_between(res.sensor_from_rig.rotation, b["colmap"].rotation).max() < 1e-9
    assert np.abs(res.sensor_from_rig.translation - b["colmap"].translation).max() < 1e-9
    assert sorted(res.report["frames_from_other_members"]) == [b["layout"].frame_name[3], b["layout"].frame_name[8]]
    ours, theirs = res.rig_from_world[8], b["colmap_rfw"][8]
    assert so3.angle_between(ours.rotation, theirs.rotation)[0] < 1e-9
    assert np.abs(ours.translation - theirs.translation).max() < 1e-9
    print(f"\n[ref missing, 2 members] ours vs COLMAP rig pose: "
          f"{so3.angle_between(res.rig_from_world[3].rotation, b['colmap_rfw'][3].rotation)[0] * ARCSEC:.2f} arcsec")


def test_corrupted_exposures_rejected(tmp_path):
    b = colmap_block(tmp_path, seed=5, corrupt_fraction=0.1)
    lay = b["layout"]
    res = average_rig(b["cfw"], np.ones(len(b["cfw"]), bool), lay, None, AveragingOptions(), image_name=b["names"])
    by_name = {e["name"]: e for e in res.report["sensors"]}
    bad_names = sorted(lay.frame_name[f] for f in b["bad_frames"])
    assert sorted(by_name[lay.sensor_name[1]]["exposures_rejected"]) == bad_names
    assert by_name[lay.sensor_name[2]]["exposures_rejected"] == []
    assert len(by_name[lay.sensor_name[1]]["images_rejected"]) == len(bad_names)
    rot_ours, lev_ours = sensor_errors(res.sensor_from_rig, b["truth"])
    rot_col, lev_col = sensor_errors(b["colmap"], b["truth"])
    n = 18
    # noise of a mean of n relative poses: per image 1e-3 rad and 1e-3 per centre axis
    rot_noise = 5 * np.sqrt(3 * 2) * 1e-3 / np.sqrt(n) * ARCSEC
    lev_noise = 5 * np.sqrt(3 * 2) * 1e-3 / np.sqrt(n)
    assert rot_ours[1] < rot_noise and lev_ours[1] < lev_noise
    assert rot_col[1] > 10 * rot_ours[1] and lev_col[1] > 10 * lev_ours[1]
    print(f"\n[corrupted] ours   rot err {rot_ours[1]:8.2f} arcsec  lever err {lev_ours[1]:.2e}"
          f"\n[corrupted] COLMAP rot err {rot_col[1]:8.2f} arcsec  lever err {lev_col[1]:.2e}")


def test_clean_rejects_none_over_many_seeds():
    options = AveragingOptions()
    for seed in range(150):
        rng = np.random.default_rng(10_000 + seed)
        num_frames = int(rng.integers(options.min_exposures, 60))
        lay, truth, _, cfw = hand_block(seed, num_sensors=3, num_frames=num_frames)
        # anisotropic noise well above the floors, as SfM has it: roll about and depth along the optical axis
        R = so3.exp(np.array([0.0, 0.0, 1.0]) * rng.normal(0, 3e-3, (len(cfw), 1))) @ cfw.rotation
        C = cfw.target_origin_in_source() + cfw.rotation[:, 2, :] * rng.normal(0, 5e-3, (len(cfw), 1))
        cfw = Rigid(R, -np.einsum("nij,nj->ni", R, C))
        res = average_rig(cfw, np.ones(len(cfw), bool), lay, None, options)
        rejected = [e["exposures_rejected"] for e in res.report["sensors"]]
        assert all(r == [] for r in rejected), (seed, rejected)


def test_reference_missing_and_bad():
    rng = np.random.default_rng(7)
    lay, truth, rfw, cfw = hand_block(11, num_sensors=4, num_frames=25, rot_sigma=1e-4, ctr_sigma=1e-4)
    posed = np.ones(len(cfw), bool)
    ref_img = np.flatnonzero(lay.image_sensor == 0)
    posed[ref_img[[2, 9]]] = False                       # reference missing in frames 2 and 9
    cfw = corrupt(cfw, ref_img[[4, 17]], rng)             # reference bad in frames 4 and 17
    posed[np.flatnonzero((lay.image_frame == 20))] = False  # frame 20 unposed
    names = tuple(f"s{s}_{f}" for s, f in zip(lay.image_sensor, lay.image_frame))
    res = average_rig(cfw, posed, lay, None, AveragingOptions(), image_name=names)
    assert sorted(res.report["frames_from_other_members"]) == ["f002", "f004", "f009", "f017"]
    assert res.report["frames_unposed"] == ["f020"]
    assert res.frame_posed.sum() == 24 and not res.frame_posed[20]
    ref_entry = res.report["sensors"][0]
    assert sorted(ref_entry["exposures_rejected"]) == ["f004", "f017"]
    assert sorted(ref_entry["images_rejected"]) == ["s0_17", "s0_4"]
    for e in res.report["sensors"][1:]:
        assert sorted(e["exposures_rejected"]) == ["f004", "f017"]
        assert e["images_rejected"] == []
    rot, lev = sensor_errors(res.sensor_from_rig, truth)
    assert rot.max() < 5 * 1e-4 * ARCSEC and lev.max() < 5e-4
    f = np.array([2, 4, 9, 17])
    assert so3.angle_between(res.rig_from_world.rotation[f], rfw.rotation[f]).max() < 5e-4
    centre_err = res.rig_from_world[f].target_origin_in_source() - rfw[f].target_origin_in_source()
    assert np.abs(centre_err).max() < 5e-3   # centre noise + rotation noise × 0.1 lever


def test_rig_pose_is_reference_pose():
    lay, _, _, cfw = hand_block(2, num_sensors=3, num_frames=12)
    res = average_rig(cfw, np.ones(len(cfw), bool), lay, None, AveragingOptions())
    ref_img = np.flatnonzero(lay.image_sensor == 0)
    np.testing.assert_array_equal(res.rig_from_world.rotation, cfw.rotation[ref_img])
    np.testing.assert_array_equal(res.rig_from_world.translation, cfw.translation[ref_img])
    assert res.scale is None


def test_scale_recovered_from_metric_rig_config():
    lay, truth, rfw, _ = hand_block(4, num_sensors=4, num_frames=30)
    s_model = 0.37
    rng = np.random.default_rng(1)
    model_rfw = Rigid(rfw.rotation, rfw.translation * s_model)
    model_sfr = Rigid(truth.rotation, truth.translation * s_model)
    cfw = model_sfr[lay.image_sensor].compose(model_rfw[lay.image_frame])
    cfw = perturb(rng, cfw, 1e-4, 1e-4)
    given = Given(truth, np.array([False, True, True, False]))
    res = average_rig(cfw, np.ones(len(cfw), bool), lay, given, AveragingOptions())
    assert res.scale == pytest.approx(1 / s_model, rel=1e-2)
    assert res.report["scale"] == res.scale
    np.testing.assert_array_equal(res.sensor_from_rig.translation[1:3], truth.translation[1:3])
    rot, lev = sensor_errors(res.sensor_from_rig, truth)
    assert lev[3] < 0.01 * np.linalg.norm(truth.target_origin_in_source()[3])  # averaged one, brought to metric
    assert res.report["sensors"][1]["given_vs_averaged"]["lever_arm_difference"] < 0.01
    # rig poses in metric units too
    centre_err = res.rig_from_world.target_origin_in_source() - rfw.target_origin_in_source()
    assert np.abs(centre_err).max() < 0.02 * 20
    pts = rng.normal(size=(5, 3))
    cfw2, pts2 = scale_points_and_poses(cfw, pts, res.scale)
    # scaled model projects the scaled points the same way (same rays)
    ray = cfw[lay.image_sensor == 0][:5].apply(pts)
    ray2 = cfw2[lay.image_sensor == 0][:5].apply(pts2)
    np.testing.assert_allclose(ray2, ray * res.scale, rtol=1e-12, atol=1e-12)


def test_scale_ill_determined_refused():
    lay, truth, rfw, cfw = hand_block(6, num_sensors=3, num_frames=15)
    zero = Rigid(truth.rotation, np.zeros((3, 3)))
    with pytest.raises(InputError, match="scale is ill-determined"):
        average_rig(cfw, np.ones(len(cfw), bool), lay, Given(zero, np.array([False, True, True])),
                    AveragingOptions())
    # given lever arms inconsistent with each other (ratios differ by 2×)
    bad = Rigid(truth.rotation, truth.translation * np.array([[1.0], [1.0], [2.0]]))
    with pytest.raises(InputError, match="disagree"):
        average_rig(cfw, np.ones(len(cfw), bool), lay, Given(bad, np.array([False, True, True])),
                    AveragingOptions())
    # lever arms swamped by their dispersion: co-located sensors, metre-level centre noise
    rng = np.random.default_rng(0)
    colocated = Rigid(truth.rotation, np.zeros((3, 3)))
    cfw2 = colocated[lay.image_sensor].compose(rfw[lay.image_frame])
    cfw2 = perturb(rng, cfw2, 1e-4, 1.0)
    with pytest.raises(InputError, match="ill-determined"):
        average_rig(cfw2, np.ones(len(cfw2), bool), lay, Given(truth, np.array([False, True, True])),
                    AveragingOptions())
    # without scale estimation the given pose is used as is
    res = average_rig(cfw, np.ones(len(cfw), bool), lay, Given(zero, np.array([False, True, True])),
                      AveragingOptions(estimate_scale=False))
    assert res.scale is None and np.all(res.sensor_from_rig.translation == 0)


def test_sensor_never_posed_with_reference():
    lay, truth, _, cfw = hand_block(8, num_sensors=3, num_frames=10)
    posed = np.ones(len(cfw), bool)
    posed[(lay.image_sensor == 2) & (lay.image_frame < 5)] = False
    posed[(lay.image_sensor == 0) & (lay.image_frame >= 5)] = False
    with pytest.raises(InputError, match="'cam2'") as err:
        average_rig(cfw, posed, lay, None, AveragingOptions(), source="model/sparse/0")
    assert str(err.value).startswith("model/sparse/0:")
    assert "\n" not in str(err.value)
    # a given pose makes it usable
    res = average_rig(cfw, posed, lay, Given(truth, np.array([False, False, True])),
                      AveragingOptions(estimate_scale=False))
    np.testing.assert_array_equal(res.sensor_from_rig.rotation[2], truth.rotation[2])
    assert res.report["sensors"][2]["exposures_used"] == []
    assert res.frame_posed.all()


def test_batched_means():
    rng = np.random.default_rng(3)
    center = so3.exp(rng.normal(0, 1, (2, 3)))
    R = center[:, None] @ so3.exp(rng.normal(0, 0.01, (2, 9, 3)))
    mask = np.ones((2, 9), bool)
    mask[1, 7:] = False
    R[1, 7:] = np.eye(3)                       # masked entries must not count
    # chordal mean minimises Σ‖R − R_i‖²_F: compare with the SVD projection of the arithmetic mean
    ref = so3.project_to_so3(np.stack([R[0].mean(0), R[1, :7].mean(0)]))
    assert so3.angle_between(chordal_mean(R, mask), ref).max() < 1e-12
    # geodesic median: tangent-space residuals at it have unit vectors summing to ~0
    Rm = geodesic_median(R, mask)
    v = so3.log(np.swapaxes(Rm, -1, -2)[:, None] @ R)
    u = v / np.linalg.norm(v, axis=-1, keepdims=True)
    assert np.abs(np.sum(u * mask[..., None], axis=1)).max() < 1e-6
    x = rng.normal(size=(2, 9, 3))
    m = geometric_median(x, mask)
    d = x - m[:, None]
    u = d / np.linalg.norm(d, axis=-1, keepdims=True)
    assert np.abs(np.sum(u * mask[..., None], axis=1)).max() < 1e-6


def test_two_rigs_equal_separate_runs():
    lay_a, _, _, cfw_a = hand_block(21, num_sensors=3, num_frames=12)
    lay_b, _, _, cfw_b = hand_block(22, num_sensors=2, num_frames=9)
    S_a, F_a = lay_a.num_sensors, lay_a.num_frames
    # rig b's images first, with its reference as its second sensor index, to exercise the indexing
    lay = RigLayout(
        rig_id=np.array([1, 2]), rig_ref_sensor=np.array([0, S_a + 1]),
        sensor_rig=np.array([0] * S_a + [1, 1]), sensor_camera=np.arange(S_a + 2),
        sensor_name=lay_a.sensor_name + ("b1", "b0"),
        frame_id=np.arange(1, F_a + lay_b.num_frames + 1),
        frame_rig=np.array([0] * F_a + [1] * lay_b.num_frames),
        frame_name=lay_a.frame_name + tuple("b" + n for n in lay_b.frame_name),
        image_sensor=np.concatenate([np.where(lay_b.image_sensor == 0, S_a + 1, S_a), lay_a.image_sensor]),
        image_frame=np.concatenate([lay_b.image_frame + F_a, lay_a.image_frame]))
    cfw = Rigid.concatenate([cfw_b, cfw_a])
    res = average_rig(cfw, np.ones(len(cfw), bool), lay, None, AveragingOptions())
    res_a = average_rig(cfw_a, np.ones(len(cfw_a), bool), lay_a, None, AveragingOptions())
    res_b = average_rig(cfw_b, np.ones(len(cfw_b), bool), lay_b, None, AveragingOptions())
    np.testing.assert_allclose(res.sensor_from_rig.rotation[:S_a], res_a.sensor_from_rig.rotation, atol=1e-15)
    np.testing.assert_allclose(res.sensor_from_rig.translation[:S_a], res_a.sensor_from_rig.translation, atol=1e-15)
    np.testing.assert_allclose(res.sensor_from_rig.rotation[[S_a + 1, S_a]], res_b.sensor_from_rig.rotation,
                               atol=1e-15)
    np.testing.assert_allclose(res.sensor_from_rig.translation[[S_a + 1, S_a]], res_b.sensor_from_rig.translation,
                               atol=1e-15)
    np.testing.assert_allclose(res.rig_from_world.translation,
                               np.concatenate([res_a.rig_from_world.translation, res_b.rig_from_world.translation]),
                               atol=1e-15)
    assert res.report["sensors"][S_a + 1]["reference"] and res.report["sensors"][S_a + 1]["rig"] == 2


def test_rotation_or_centre_alone_rejects():
    rng = np.random.default_rng(12)
    lay, truth, _, cfw = hand_block(13, num_sensors=2, num_frames=30, rot_sigma=1e-4, ctr_sigma=1e-4)
    img = np.flatnonzero(lay.image_sensor == 1)
    cfw = corrupt(cfw, img[[5]], rng, angle_deg=0.5, shift=0.0)     # rotation only
    cfw = corrupt(cfw, img[[12]], rng, angle_deg=0.0, shift=0.05)   # centre only
    res = average_rig(cfw, np.ones(len(cfw), bool), lay, None, AveragingOptions())
    assert sorted(res.report["sensors"][1]["exposures_rejected"]) == ["f005", "f012"]
    test = res.report["sensors"][1]["outlier_test"]
    assert test["applied"] and 5 < test["bound_sigma"] < 15


def test_noise_free_rig_is_exact():
    lay, truth, rfw, cfw = hand_block(14, num_sensors=3, num_frames=25, rot_sigma=0.0, ctr_sigma=0.0)
    res = average_rig(cfw, np.ones(len(cfw), bool), lay, None, AveragingOptions())
    assert all(e["exposures_rejected"] == [] for e in res.report["sensors"])
    rot, lev = sensor_errors(res.sensor_from_rig, truth)
    assert rot.max() < 1e-6 and lev.max() < 1e-12


@pytest.fixture
def norm_calls(monkeypatch) -> dict:
    """{"n": the calls of np.linalg.norm in colmap_rig.geometry.averaging so far} (its iterations)."""
    from colmap_rig.geometry import averaging

    calls = {"n": 0}
    norm = np.linalg.norm

    def counting_norm(*args, **kwargs):
        calls["n"] += 1
        return norm(*args, **kwargs)

    monkeypatch.setattr(averaging.np.linalg, "norm", counting_norm)
    return calls


def test_medians_stop_when_the_points_agree_to_round_off(norm_calls):
    """Lever arms composed from one exact rig differ by round-off only: the step tolerance (relative
    to that spread) is below the arithmetic's resolution and Weiszfeld cycles; the solver stops once
    the sum of distances stops decreasing."""
    rng = np.random.default_rng(4)
    base = np.array([-0.0694931890005, 0.0573639766192, -0.0360751298664])
    x = (base * (1.0 + rng.normal(0.0, 1e-14, size=(20, 3))))[None]
    m = geometric_median(x, np.ones((1, 20), bool))
    assert norm_calls["n"] < 50 and np.abs(m[0] - base).max() < 1e-15
    norm_calls["n"] = 0
    R = so3.exp((np.array([0.3, -0.2, 0.1]) * (1.0 + rng.normal(0.0, 1e-14, size=(20, 3))))[None])
    Rm = geodesic_median(R, np.ones((1, 20), bool))
    assert norm_calls["n"] < 50 and so3.angle_between(Rm, R[:, 0]).max() < 1e-13


def test_geometric_median_of_points_equal_to_round_off_is_their_mean(norm_calls):
    """The lever arms of an exact rig model agree to a few ulps: no Weiszfeld iteration (it would only cycle on
    round-off), the mean is returned."""
    rng = np.random.default_rng(5)
    base = np.array([-0.0694931890005, 0.0573639766192, -0.0360751298664])
    x = (base * (1.0 + np.finfo(float).eps * rng.integers(-2, 3, size=(20, 3))))[None]
    m = geometric_median(x, np.ones((1, 20), bool))
    assert norm_calls["n"] == 0
    np.testing.assert_array_equal(m, x.mean(axis=1))
