"""The supernodal sparse Cholesky (solve/cholesky.py) against dense and scipy factorisations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from colmap_rig.solve import linear
from colmap_rig.solve.cholesky import SymbolicCholesky


def random_block_spd(seed: int, num_blocks: int = 60, k: int = 6, num_dense: int = 2, grid: bool = True,
                     shuffle: bool = True) -> sp.csr_matrix:
    """A symmetric positive-definite matrix of k×k blocks on a 2-D grid (or band) of neighbouring blocks,
    plus ``num_dense`` dense trailing blocks of 3 columns coupled to all (rigs and intrinsics), columns
    shuffled (the groups are found by their patterns, not by their positions)."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(num_blocks)))
    xy = np.stack([np.arange(num_blocks) % side, np.arange(num_blocks) // side], axis=1) if grid else \
        np.stack([np.arange(num_blocks), np.zeros(num_blocks)], axis=1)
    near = np.abs(xy[:, None, :] - xy[None, :, :]).max(axis=2) <= (1 if grid else 3)
    n = num_blocks * k + 3 * num_dense
    # S = JᵀJ + εI with J's rows touching neighbouring blocks and the dense columns: positive definite
    rows = []
    for a, b in zip(*np.nonzero(np.triu(near))):
        row = np.zeros(n)
        row[a * k:(a + 1) * k] = rng.normal(size=k)
        row[b * k:(b + 1) * k] += rng.normal(size=k)
        row[num_blocks * k:] = rng.normal(size=3 * num_dense)
        rows.append(row)
    J = np.array(rows)
    S = J.T @ J + 1e-2 * np.eye(n)
    pattern = np.kron(near, np.ones((k, k), bool))
    mask = np.ones((n, n), bool)
    mask[:num_blocks * k, :num_blocks * k] = pattern
    S = np.where(mask, S, 0.0)            # still positive definite: the masked entries are those of J's products
    if shuffle:
        p = rng.permutation(n)
        S = S[np.ix_(p, p)]
    return sp.csr_matrix(S)


@pytest.mark.parametrize("grid", [True, False])
@pytest.mark.parametrize("seed", [0, 1])
def test_factor_equals_dense_cholesky_and_solves(seed, grid):
    S = random_block_spd(seed, grid=grid)
    sym = SymbolicCholesky.analyse(S)
    assert sym.num_groups == 60 + 1                 # the exposures' blocks and one of the dense columns
    factor = sym.factorize(S)
    assert factor is not None
    # the panels hold the dense Cholesky factor of P S Pᵀ (explicit zeros where supernodes were joined)
    Sp = S.toarray()[np.ix_(sym.perm, sym.perm)]
    L_ref = np.linalg.cholesky(Sp)
    L = np.zeros_like(L_ref)
    stored = np.zeros(L.shape, bool)
    for s in range(sym.num_supernodes):
        c0, c1 = sym.snode_col[s], sym.snode_col[s + 1]
        rows = np.concatenate([np.arange(c0, c1), sym.rows[sym.row_ptr[s]:sym.row_ptr[s + 1]]])
        panel = factor.L[sym.panel_offset[s]:sym.panel_offset[s + 1]].reshape(c1 - c0, rows.size).T
        L[np.ix_(rows, np.arange(c0, c1))] = panel
        stored[np.ix_(rows, np.arange(c0, c1))] = True
    L = np.tril(L)
    np.testing.assert_allclose(L, L_ref, rtol=0, atol=1e-10 * np.abs(L_ref).max())
    assert np.all(np.abs(L_ref[~stored]) <= 1e-12 * np.abs(L_ref).max())      # the structure holds the factor
    assert sym.num_supernodes < sym.num_groups                                  # chains were joined

    rng = np.random.default_rng(seed + 10)
    b = rng.normal(size=S.shape[0])
    B = rng.normal(size=(S.shape[0], 4))
    ref = scipy.linalg.solve(S.toarray(), b, assume_a="pos")
    np.testing.assert_allclose(factor.solve(b), ref, rtol=0, atol=1e-10 * np.abs(ref).max())
    lu = spla.splu(sp.csc_matrix(S))
    np.testing.assert_allclose(factor.solve(B), lu.solve(B), rtol=0, atol=1e-10 * np.abs(lu.solve(B)).max())
    f = linear.factorize(S)
    assert f.kind is linear.LinearSolver.SPARSE
    np.testing.assert_allclose(f.inverse_form(B), B.T @ lu.solve(B), rtol=1e-10, atol=1e-12)


def test_dense_factor_inverted_in_place():
    """Factorization.invert_in_place, on a dense factor and on one sharing S's memory: S⁻¹ in the factor's
    strict lower triangle (the view's upper) and a diagonal apart, equal to numpy's inverse; the factor
    still solves exactly as before, S is rebuilt as UᵀU, and a second call gives the same arrays."""
    S = random_block_spd(3, num_blocks=12).toarray()
    reference = np.linalg.inv(S)
    b = np.arange(S.shape[0], dtype=np.float64)
    for f in (linear.factorize(S), linear.factorize(S.copy(), share=True)):
        before, U = f.solve(b), np.triu(f.factor)
        A, d = f.invert_in_place()
        upper = np.triu(np.ones_like(S, dtype=bool), k=1)
        inverse = np.where(upper, A, A.T)
        np.fill_diagonal(inverse, d)
        np.testing.assert_allclose(inverse, reference, rtol=0, atol=1e-10 * np.abs(reference).max())
        np.testing.assert_array_equal(np.triu(f.factor), U)
        np.testing.assert_array_equal(f.solve(b), before)
        assert f.diagonal is None
        np.testing.assert_allclose(f.matrix(), S, rtol=0, atol=1e-12 * np.abs(S).max())
        again = f.invert_in_place()
        assert np.shares_memory(again[0], A) and again[1] is d
    assert linear.factorize(np.zeros((0, 0))).invert_in_place()[1].shape == (0,)
    with pytest.raises(ValueError, match="dense"):
        linear.factorize(sp.csr_matrix(random_block_spd(3, num_blocks=12))).invert_in_place()


@pytest.mark.parametrize("grid", [True, False])
@pytest.mark.parametrize("seed", [0, 1])
def test_selected_inverse_is_the_inverse_on_the_factors_pattern(seed, grid):
    """Every entry the selected inverse holds (the lower triangles of the diagonal blocks and the rows below)
    equals numpy's inverse there; read back on S's pattern in S's own order; off the pattern: ValueError."""
    S = random_block_spd(seed, num_blocks=40, grid=grid)
    reference = np.linalg.inv(S.toarray())
    factor = linear.factorize(S).factor
    sy = factor.symbolic
    Z = factor.selected_inverse()
    new_rows, new_cols, positions = [], [], []
    for s in range(sy.num_supernodes):       # every stored lower entry, in the factor's (new) order
        c0, w = sy.snode_col[s], sy.snode_col[s + 1] - sy.snode_col[s]
        local = np.concatenate([np.arange(c0, c0 + w), sy.rows[sy.row_ptr[s]:sy.row_ptr[s + 1]]])
        m = local.size
        for j in range(w):
            new_rows.append(local[j:])
            new_cols.append(np.full(m - j, c0 + j))
            positions.append(sy.panel_offset[s] + j * m + np.arange(j, m))
    a, b, at = (np.concatenate(x) for x in (new_rows, new_cols, positions))
    assert at.size > 0.3 * sy.factor_entries
    np.testing.assert_allclose(Z[at], reference[sy.perm[a], sy.perm[b]], rtol=0, atol=1e-10 * np.abs(reference).max())
    coo = S.tocoo()
    np.testing.assert_allclose(factor.pattern_entries(Z, coo.row, coo.col), reference[coo.row, coo.col],
                               rtol=0, atol=1e-10 * np.abs(reference).max())
    stored = np.zeros((sy.n, sy.n), bool)
    stored[a, b] = True
    r, c = np.argwhere(np.tril(~stored, k=-1))[0]         # a lower entry the factor does not hold
    with pytest.raises(ValueError, match="pattern"):
        factor.pattern_entries(Z, sy.perm[[r]], sy.perm[[c]])


def test_analysis_is_reused_while_the_pattern_stays():
    S = random_block_spd(2)
    analysis = linear.SparseAnalysis()
    a = linear.factorize(S, analysis=analysis)
    S2 = S.copy()
    S2.data *= 1.5
    S2.setdiag(S2.diagonal() + 1.0)                 # same pattern, other values
    b = linear.factorize(S2, analysis=analysis)
    assert analysis.num_analyses == 1
    x = np.arange(S.shape[0], dtype=float) + 1.0
    np.testing.assert_allclose(b.solve(S2 @ x), x, rtol=1e-8)
    np.testing.assert_allclose(a.solve(S @ x), x, rtol=1e-8)
    S3 = S + sp.csr_matrix(([1.0, 1.0], ([0, 5], [5, 0])), shape=S.shape)     # a new pattern: analysed again
    linear.factorize(S3, analysis=analysis)
    assert analysis.num_analyses == 2 or analysis.symbolic.matches(S3)


def test_not_positive_definite_is_none():
    S = random_block_spd(3, num_blocks=20)
    S_indefinite = (S - np.median(np.linalg.eigvalsh(S.toarray())) * sp.eye(S.shape[0])).tocsr()
    assert np.linalg.eigvalsh(S_indefinite.toarray()).min() < 0
    assert linear.factorize(S_indefinite) is None
    assert linear.factorize(sp.csr_matrix((0, 0))).solve(np.zeros(0)).shape == (0,)


def test_reduced_system_of_a_simulated_block_and_lm_agree_with_the_dense_path():
    """The reduced system of a small aerial rig block: the sparse factor solves it as scipy's SuperLU
    does, and LM on the sparse path ends at the dense path's cost to 1e-9 relative."""
    from colmap_rig.config import GroupingOptions, RefineOptions
    from colmap_rig.pipeline import refine_scene
    from colmap_rig.simulate.maltese import maltese_block
    import colmap_rig.solve.lm as lm

    block = maltese_block(noise_px=0.5, seed=1, num_strips=2, exposures_per_strip=6)
    grouping = GroupingOptions(frame_pattern=r"(?P<sensor>[a-z]+/)(?P<frame>.*)", ref_sensor="nadir/")
    options = RefineOptions(grouping=grouping)
    dense = refine_scene(block.observed, options)
    systems = []
    original = lm.factorize

    def spy(S, **kwargs):
        if sp.issparse(S):
            systems.append(S.copy())
        return original(S, **kwargs)

    sparse_options = dataclasses.replace(options, solver=dataclasses.replace(options.solver, dense_max_unknowns=0))
    lm.factorize = spy
    try:
        sparse = refine_scene(block.observed, sparse_options)
    finally:
        lm.factorize = original
    assert sparse.solution.summary.linear_solver is linear.LinearSolver.SPARSE
    assert dense.solution.summary.linear_solver is linear.LinearSolver.DENSE
    assert sparse.solution.summary.final_cost == pytest.approx(dense.solution.summary.final_cost, rel=1e-9)
    assert systems
    S = systems[0].tocsr()
    b = np.random.default_rng(0).normal(size=S.shape[0])
    ref = spla.splu(sp.csc_matrix(S), permc_spec="COLAMD", diag_pivot_thresh=0.0,
                    options={"SymmetricMode": True}).solve(b)
    np.testing.assert_allclose(linear.factorize(S).solve(b), ref, rtol=0, atol=1e-9 * np.abs(ref).max())
