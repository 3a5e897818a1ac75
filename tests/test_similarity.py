"""Helmert (7-parameter similarity) alignment used for object-space errors."""

import numpy as np

from colmap_rig.geometry import so3
from colmap_rig.geometry.similarity import fit_similarity, helmert_rms


def test_recovers_a_known_similarity_exactly():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(50, 3)) * 100
    R = so3.exp(np.array([[0.3, -1.2, 2.9]]))[0]          # near π as well as generic
    dst = 0.37 * src @ R.T + np.array([4.2e6, 1.1e6, 4.7e6])
    sim = fit_similarity(src, dst)
    assert abs(sim.scale - 0.37) < 1e-12
    np.testing.assert_allclose(sim.rotation, R, atol=1e-12)
    rms, _ = helmert_rms(src, dst)
    assert rms < 1e-6


def test_rms_measures_non_similar_deformation():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(200, 3))
    noise = rng.normal(scale=0.01, size=src.shape)
    rms, _ = helmert_rms(src, src * 2 + noise)
    # residuals of 2·src + noise fitted by a similarity ≈ the noise (3-D RMS ≈ 0.01·√3, less 7 dof)
    assert 0.8 * 0.01 * np.sqrt(3) < rms < 1.05 * 0.01 * np.sqrt(3)


def test_reflection_is_not_returned():
    src = np.eye(3) * [1, 2, 3]
    src = np.vstack([src, -src])
    sim = fit_similarity(src, src * [1, 1, -1])
    assert np.linalg.det(sim.rotation) > 0
