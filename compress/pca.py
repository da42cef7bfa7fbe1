r"""PCA of the per-texel ("BRDF") arrangement of one view subset.

The subset's data matrix ``A`` has one row per texel (H·W) and one column per
(view in subset, light, RGB channel). With the row means ``m`` and
``B = A − m 1ᵀ = U Σ Vᵀ``, the first ``k`` components give

.. math::  L = [\,m \mid U_k \Sigma_k\,], \qquad R = [\,1 ; V_k^\top\,], \qquad A \approx L R .

:func:`pca_exact` forms ``A`` and takes a full SVD (the method of the seed).
:func:`pca_randomized` never forms ``A``: it streams column blocks (one view
at a time) through a randomized range finder with power iterations
(Halko, Martinsson & Tropp 2011, Alg. 4.3), centring on the fly, so memory is
O(H·W·(k + p)) plus one block, and each pass reads the data once.
"""
from __future__ import annotations

from typing import Callable

import numpy as np


def pca_exact(blocks: list[np.ndarray], k: int):
    """Mean (R,), L-part U_kΣ_k (R, k) and V_kᵀ (k, cols) of hstack(blocks)."""
    a = np.hstack(blocks).astype(np.float64)
    m = a.mean(axis=1)
    a -= m[:, None]
    u, s, vt = np.linalg.svd(a, full_matrices=False)
    k = min(k, len(s))
    return m, u[:, :k] * s[:k], vt[:k]


def pca_randomized(get_block: Callable[[int], np.ndarray], widths: list[int], k: int,
                   oversample: int = 8, power_iters: int = 2, seed: int = 0,
                   tick: Callable[[], None] | None = None):
    """Like :func:`pca_exact` for the column blocks ``get_block(j)`` ((rows,
    widths[j]) float32 each), streamed in ``power_iters + 2`` passes."""
    tick = tick or (lambda: None)
    rng = np.random.default_rng(seed)
    ncols = int(sum(widths))
    starts = np.concatenate([[0], np.cumsum(widths)]).astype(np.int64)
    omega = None
    # Pass 1: row sums (the mean m) and A Ω together; then Y = B Ω = A Ω − m (1ᵀ Ω).
    rowsum = y = None
    for j in range(len(widths)):
        b = get_block(j)
        if y is None:
            rows = b.shape[0]
            ell = min(k + oversample, ncols, rows)
            omega = rng.standard_normal((ncols, ell)).astype(np.float32)
            rowsum, y = np.zeros(rows), np.zeros((rows, ell))
        rowsum += b.sum(axis=1, dtype=np.float64)
        y += b @ omega[starts[j]:starts[j + 1]]
        tick()
    m = rowsum / ncols
    y -= np.outer(m, omega.sum(axis=0, dtype=np.float64))
    # Power iterations Y ← B Bᵀ Q, one pass each: Z_j = B_jᵀ Q, Y = Σ_j B_j Z_j.
    for _ in range(power_iters):
        q, _ = np.linalg.qr(y)
        qf, mq = q.astype(np.float32), m @ q
        y, zsum = np.zeros_like(y), np.zeros(ell)
        for j in range(len(widths)):
            b = get_block(j)
            z = (b.T @ qf).astype(np.float64) - mq[None, :]
            y += b @ z.astype(np.float32)
            zsum += z.sum(axis=0)
            tick()
        y -= np.outer(m, zsum)
    # Last pass: P = Qᵀ B (ell × cols), then the small SVD P = Ũ S Vᵀ, U = Q Ũ.
    q, _ = np.linalg.qr(y)
    qf, qm = q.astype(np.float32), q.T @ m
    p = np.empty((ell, ncols))
    for j in range(len(widths)):
        b = get_block(j)
        p[:, starts[j]:starts[j + 1]] = (qf.T @ b).astype(np.float64) - qm[:, None]
        tick()
    ut, s, vt = np.linalg.svd(p, full_matrices=False)
    k = min(k, len(s))
    return m, (q @ ut[:, :k]) * s[:k], vt[:k]


def passes(method: str, power_iters: int) -> int:
    """Reads of the data that a method makes."""
    return 1 if method == "exact" else power_iters + 2
