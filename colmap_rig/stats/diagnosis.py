"""Rank and datum diagnosis: which unknowns a (numerically) singular reduced system leaves free.

Works on the reduced camera system S (points eliminated), Jacobi-scaled so that rotations,
translations and intrinsics compare: a null vector's large components name the parameters that
move together without changing any residual (DBAT's numerical rank diagnosis).
"""

from __future__ import annotations

import numpy as np


def null_space_parameters(S: np.ndarray, column_names: tuple[str, ...], *, rtol: float = 1e-10,
                          max_vectors: int = 8, share: float = 0.1) -> list[dict]:
    """The null space of a dense symmetric PSD S (n × n), named.

    Returns one entry per (near-)null eigenvector of the Jacobi-scaled S, smallest first (at most
    ``max_vectors``): its relative eigenvalue and the parameters whose squared components carry at
    least ``share`` of the vector, largest first. Columns with no information at all (zero diagonal)
    come first as their own entries.
    """
    S = np.asarray(S, dtype=np.float64)
    n = S.shape[0]
    if S.shape != (n, n) or len(column_names) != n:
        raise ValueError(f"{S.shape=} with {len(column_names)} names but expected (n,n) and n names")
    if n == 0:
        return []
    d = np.diagonal(S).copy()
    empty = np.flatnonzero(d <= 0)
    out = [{"relative_eigenvalue": 0.0, "parameters": [column_names[i]], "reason": "no observation constrains it"}
           for i in empty]
    scale = 1.0 / np.sqrt(np.where(d > 0, d, 1.0))
    eig, vec = np.linalg.eigh(S * scale[:, None] * scale[None, :])
    top = eig[-1] if eig[-1] > 0 else 1.0
    for k in np.flatnonzero(eig <= rtol * top)[:max_vectors]:
        v = vec[:, k] * vec[:, k]
        v[empty] = 0.0
        if v.sum() <= 0:
            continue
        order = np.argsort(v)[::-1]
        chosen = [column_names[i] for i in order if v[i] >= share * v.sum()]
        reason = "these move together without changing any residual"
        if not chosen:                      # a mode spread over many unknowns, e.g. the block's scale
            spread = int(np.count_nonzero(v >= 0.01 * v.max()))
            chosen = [column_names[i] for i in order[:5]]
            reason = (f"a motion spread over {spread} unknowns (e.g. the block's scale or a bending) leaves the "
                      f"residuals unchanged; its largest components are listed")
        out.append({"relative_eigenvalue": float(eig[k] / top), "parameters": chosen, "reason": reason})
    return out[:max_vectors]
