r"""PCA of the per-texel ("BRDF") arrangement of one view subset.

The subset's data matrix ``A`` has one row per texel (H·W) and one column per
(view in subset, light, RGB channel). With the row means ``m`` and
``B = A − m 1ᵀ = U Σ Vᵀ``, the first ``k`` components give

.. math::  L = [\,m \mid U_k \Sigma_k\,], \qquad R = [\,1 ; V_k^\top\,], \qquad A \approx L R .

:func:`pca_exact` forms ``A`` and takes a full SVD (the method of the seed).
:func:`randomized_job` never forms ``A``: it streams column blocks (one view
at a time) through a randomized range finder with power iterations
(Halko, Martinsson & Tropp 2011, Alg. 4.3), centring on the fly, so memory is
O(H·W·(k + p)) plus one block, and each pass reads the data once. It is a job of
:mod:`compress.passes` (each pass one Dask graph over the views); the kernels below
are the per-view work of its passes:

.. math::

    \text{pass 1:}\; (A_j 1,\; A_j Ω_j), \qquad
    \text{power:}\; Z_j = B_j^\top Q,\; (A_j Z_j,\; 1^\top Z_j), \qquad
    \text{last:}\; Q^\top B_j,

with B_j = A_j − m 1ᵀ applied implicitly (m: the texel means).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .passes import Pass, add


def pca_exact(blocks: list[np.ndarray], k: int, stats: bool = False):
    """Mean (R,), L-part U_kΣ_k (R, k) and V_kᵀ (k, cols) of hstack(blocks); with `stats`
    also (‖A − m 1ᵀ‖², max A), what the rate control of :mod:`compress.rate` needs."""
    a = np.hstack(blocks).astype(np.float64)
    peak = float(a.max())
    m = a.mean(axis=1)
    a -= m[:, None]
    energy = float(np.vdot(a, a))
    u, s, vt = np.linalg.svd(a, full_matrices=False)
    k = min(k, len(s))
    out = m, u[:, :k] * s[:k], vt[:k]
    return (*out, (energy, peak)) if stats else out


def start_kernel(b: np.ndarray, omega_j: np.ndarray):
    """Pass 1 of view block b (rows, w): (row sums (rows,), b Ω_j (rows, ell), Σ b², max b), float64."""
    b64 = b.astype(np.float64)
    return b.sum(axis=1, dtype=np.float64), (b @ omega_j).astype(np.float64), float(np.vdot(b64, b64)), float(b.max())


def start_add(x, y):
    """Combine two :func:`start_kernel` results (sums, and the largest value)."""
    return x[0] + y[0], x[1] + y[1], x[2] + y[2], max(x[3], y[3])


def power_kernel(b: np.ndarray, qf: np.ndarray, mq: np.ndarray):
    """A power iteration's share of block b: Z = bᵀQ − 1 (mᵀQ); returns (b Z, 1ᵀZ)."""
    z = (b.T @ qf).astype(np.float64) - mq[None, :]
    return (b @ z.astype(np.float32)).astype(np.float64), z.sum(axis=0)


def project_kernel(b: np.ndarray, qf: np.ndarray, qm: np.ndarray):
    """Last pass: Qᵀ b − (Qᵀm) 1ᵀ, (ell, w) float64."""
    return (qf.T @ b).astype(np.float64) - qm[:, None]


def exact_kernel(reader, views, k: int, stats: bool = False):
    """The whole subset read and decomposed at once (:func:`pca_exact`): one task."""
    return pca_exact([reader(v) for v in views], k, stats)


def randomized_job(reader, views, rows: int, width: int, k: int, oversample: int = 8, power_iters: int = 2,
                   seed: int = 0, stats: bool = False):
    """Job (compress.passes) of the randomized PCA of the views' column blocks ((rows, width)
    float32 each), in ``power_iters + 2`` passes; returns as :func:`pca_exact`."""
    rng = np.random.default_rng(seed)
    ncols = width * len(views)
    ell = min(k + oversample, ncols, rows)
    omega = rng.standard_normal((ncols, ell)).astype(np.float32)
    per = [(omega[j * width:(j + 1) * width],) for j in range(len(views))]
    # Pass 1: row sums (the mean m) and A Ω together; then Y = B Ω = A Ω − m (1ᵀ Ω).
    [(rowsum, y, a2, peak)] = yield [Pass(reader, list(views), start_kernel, per=per, reduce=start_add)]
    m = rowsum / ncols
    y = y - np.outer(m, omega.sum(axis=0, dtype=np.float64))
    # Power iterations Y ← B Bᵀ Q, one pass each.
    for _ in range(power_iters):
        q, _ = np.linalg.qr(y)
        qf = q.astype(np.float32)
        [(y, zsum)] = yield [Pass(reader, list(views), power_kernel, shared=(qf, m @ q), reduce=add)]
        y = y - np.outer(m, zsum)
    # Last pass: P = Qᵀ B (ell × cols), then the small SVD P = Ũ S Vᵀ, U = Q Ũ.
    q, _ = np.linalg.qr(y)
    [parts] = yield [Pass(reader, list(views), project_kernel, shared=(q.astype(np.float32), q.T @ m))]
    ut, s, vt = np.linalg.svd(np.hstack(parts), full_matrices=False)
    k = min(k, len(s))
    out = m, (q @ ut[:, :k]) * s[:k], vt[:k]
    return (*out, (max(a2 - ncols * float(m @ m), 0.0), peak)) if stats else out


def exact_job(reader, views, k: int, stats: bool = False):
    """Job of :func:`pca_exact` over the views: one task that reads them all."""
    [[out]] = yield [Pass(None, [0], exact_kernel, shared=(reader, list(views), k, stats), weight=len(views))]
    return out


def pca_randomized(get_block: Callable[[int], np.ndarray], widths: list[int], k: int,
                   oversample: int = 8, power_iters: int = 2, seed: int = 0):
    """:func:`randomized_job` run in this process over the column blocks ``get_block(j)``
    ((rows, widths[j]) float32, all widths equal)."""
    from .passes import run_serial
    rows = get_block(0).shape[0]
    return run_serial(randomized_job(get_block, range(len(widths)), rows, widths[0], k, oversample,
                                     power_iters, seed))


def passes(method: str, power_iters: int) -> int:
    """Reads of the data that a method makes."""
    return 1 if method == "exact" else power_iters + 2
