r"""Importance sampling of light directions from the measured data itself.

For every measured view v a piecewise-constant distribution over the hemisphere of
light directions follows the *tile-mean* decoded value (which already holds
cos θ_light, so it is the shape of f · cos θ_o that a path tracer wants):

.. math::  T_v(c) = \max\big(0, \bar A(v, \omega_c)\big), \qquad
           \bar A(v, \omega) = \sum_b w'_b(\omega)\, \bar A_{v, l_b},

on a grid of ``n_mu × n_phi`` cells uniform in μ = cos θ and φ, so that every
cell has the solid angle :math:`Δω = 2π / (n_μ n_φ)`; ω_c is a cell centre,
:math:`\bar A_{v,l}` the mean over texels of the value at measured pair (v, l) and
:math:`w'_b` the light weights of :func:`mi_btf.interp.cosine_weights`.

A query view ω_v has Hatka–Haindl vertices :math:`v_a` with weights :math:`w_a`.
Sampling picks the cosine lobe with probability α, else vertex a with probability
:math:`w_a`, then a cell of :math:`T_{v_a}` (marginal over μ rows, conditional over
φ in the row), then a uniform point in the cell. The density is exact for every ω:

.. math::  p(\omega) = α \frac{\cos θ}{π} + (1 - α) \sum_a w_a \frac{P_{v_a}(c(\omega))}{Δω},
           \qquad P_v(c) = T_v(c) / \textstyle\sum_{c'} T_v(c').

A view whose table is all zero falls back to the cosine lobe. Tables are built at
load from the packed file (layer means times R) or a raw folder (texel means), in
well under a second for a 256² file. :func:`glossiness` decides the BSDF flags.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .interp import cosine_weights, lookup

N_MU = 32          #: cells in cos θ
N_PHI = 64         #: cells in φ
COSINE_MIX = 0.2   #: α, the share of cosine-weighted samples (robustness where the tile mean misleads)
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])   #: Rec. 709 weights of the sampling density


def tile_means_packed(p) -> np.ndarray:
    """(V, Lt) float64 luminance of the texel-mean decoded value at every measured pair:
    Σ_k mean_x(L_k(s(v), x)) · R[k, v, l] (linear, so the mean decodes exactly)."""
    lay = p.layers().astype(np.float64).mean(axis=(2, 3))                 # (k+1, S)
    m = lay[:, np.asarray(p.view_subset)]                                # (k+1, V)
    rgb = np.einsum("kv,kvlc->vlc", m, np.asarray(p.R, np.float64))
    return np.maximum(rgb @ LUMINANCE, 0.0)


def tile_means_raw(raw) -> np.ndarray:
    """(V, Lt) float64 luminance of the texel-mean value of a raw BTF, view by view."""
    v_count, lt, _, _ = raw.shape
    out = np.empty((v_count, lt))
    for v in range(v_count):
        out[v] = np.asarray(raw.values[v], np.float64).mean(axis=(1, 2)) @ LUMINANCE
    return np.maximum(out, 0.0)


def cell_centres(n_mu: int = N_MU, n_phi: int = N_PHI) -> np.ndarray:
    """(n_mu · n_phi, 3) unit vectors of the cell centres, row-major (μ rows, φ columns)."""
    mu = (np.arange(n_mu) + 0.5) / n_mu
    phi = (np.arange(n_phi) + 0.5) / n_phi * 2 * np.pi
    m, p = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - m * m)
    return np.stack([s * np.cos(p), s * np.sin(p), m], -1).reshape(-1, 3)


def cell_of(d, n_mu: int = N_MU, n_phi: int = N_PHI) -> np.ndarray:
    """(N,) int64 cell index (row · n_phi + column) of upper-hemisphere directions (N, 3)."""
    d = np.asarray(d, np.float64).reshape(-1, 3)
    row = np.clip(np.floor(d[:, 2] * n_mu), 0, n_mu - 1).astype(np.int64)
    phi = np.arctan2(d[:, 1], d[:, 0]) % (2 * np.pi)
    col = np.clip(np.floor(phi / (2 * np.pi) * n_phi), 0, n_phi - 1).astype(np.int64)
    return row * n_phi + col


@dataclass(frozen=True)
class Tables:
    """Per-view sampling tables (numpy), normalised.

    pmf: (V, n_mu, n_phi) float64 cell probabilities (each view sums to 1, or is all 0);
    row_cdf: (V, n_mu) cumulative row probabilities; col_cdf: (V, n_mu, n_phi) cumulative
    column probabilities within each row (each row ends at 1, or is all 0).
    """

    pmf: np.ndarray
    row_cdf: np.ndarray
    col_cdf: np.ndarray

    @property
    def shape(self):
        return self.pmf.shape


def build_tables(tile_mean, light_tri, light_dirs, n_mu: int = N_MU, n_phi: int = N_PHI) -> Tables:
    """Sampling tables of :math:`T_v` from the (V, Lt) tile means of the measured pairs."""
    d = cell_centres(n_mu, n_phi)
    idx, w = lookup(light_tri, d)
    w = cosine_weights(idx, w, d, light_dirs)                              # (N, 3)
    t = np.einsum("nb,vnb->vn", w, np.asarray(tile_mean, np.float64)[:, idx])
    t = np.maximum(t, 0.0).reshape(-1, n_mu, n_phi)
    total = t.sum(axis=(1, 2), keepdims=True)
    pmf = np.where(total > 0, t / np.where(total > 0, total, 1), 0.0)
    rows = pmf.sum(axis=2)
    row_cdf = np.cumsum(rows, axis=1)
    col_cdf = np.cumsum(pmf, axis=2) / np.where(rows > 0, rows, 1)[..., None]
    return Tables(pmf, row_cdf, col_cdf)


def glossiness(tables: Tables) -> float:
    """Largest cell probability of any view over that of a cosine lobe's largest cell
    (1 for a Lambertian, ≫ 1 for a peaked lobe)."""
    n_mu, n_phi = tables.shape[1:]
    cos_peak = ((n_mu ** 2 - (n_mu - 1) ** 2) / n_mu ** 2) / n_phi      # ∫ over the top ring cell
    return float(tables.pmf.max() / cos_peak)


def reference_pdf(tables: Tables, view_idx, view_w, wo, mix: float = COSINE_MIX) -> np.ndarray:
    """(N,) numpy reference of :func:`pdf`: the density of light directions wo (N, 3, texture frame) for views with
    Hatka–Haindl indices view_idx (N, 3) and weights view_w (N, 3)."""
    wo = np.asarray(wo, np.float64).reshape(-1, 3)
    v_count, n_mu, n_phi = tables.shape
    cell = cell_of(wo, n_mu, n_phi)
    flat = tables.pmf.reshape(v_count, -1)
    dw = 2 * np.pi / (n_mu * n_phi)
    has = flat.sum(axis=1) > 0
    data = np.zeros(len(wo))
    cos = np.maximum(wo[:, 2], 0) / np.pi
    for a in range(3):
        v = np.asarray(view_idx)[:, a]
        data += np.asarray(view_w)[:, a] * np.where(has[v], flat[v, cell] / dw, cos)
    return np.where(wo[:, 2] > 0, mix * cos + (1 - mix) * data, 0.0)


# --- Dr.Jit ---------------------------------------------------------------------------------

@dataclass
class Device:
    """:class:`Tables` on the device: pmf, col_cdf Float (V·n_mu·n_phi,), row_cdf Float
    (V·n_mu,), has Bool-as-Float (V,): 1 where a view has data."""

    pmf: object
    row_cdf: object
    col_cdf: object
    has: object
    n_mu: int
    n_phi: int
    mix: float = COSINE_MIX

    @staticmethod
    def from_tables(t: Tables, mix: float = COSINE_MIX) -> "Device":
        import mitsuba as mi
        from .drdecode import aligned
        f = lambda a: mi.Float(aligned(a, np.float32).ravel())
        has = (t.pmf.reshape(len(t.pmf), -1).sum(axis=1) > 0).astype(np.float32)
        return Device(f(t.pmf), f(t.row_cdf), f(t.col_cdf), f(has), t.shape[1], t.shape[2], float(mix))


def _search(cdf, base, n: int, u, active):
    """Index i in [0, n) of the first cdf[base + i] > u, and the cdf value before it."""
    import drjit as dr
    import mitsuba as mi
    i = dr.binary_search(0, n - 1, lambda j: dr.gather(mi.Float, cdf, base + j, active) <= u)
    prev = dr.select(i > 0, dr.gather(mi.Float, cdf, base + dr.maximum(i, 1) - 1, active), 0.0)
    return i, prev, dr.gather(mi.Float, cdf, base + i, active)


def sample(dev: Device, vi, wv, u1, u2, active=True):
    """Vector3f light direction (texture frame) for view vertices vi (3 UInt32) with
    weights wv (3 Float), from uniform u1 (Float) and u2 (Point2f)."""
    import drjit as dr
    import mitsuba as mi
    cos_dir = mi.warp.square_to_cosine_hemisphere(u2)
    a = (u1 - dev.mix) / (1.0 - dev.mix)
    v = dr.select(a < wv[0], vi[0], dr.select(a < wv[0] + wv[1], vi[1], vi[2]))
    use_data = active & (u1 >= dev.mix) & (dr.gather(mi.Float, dev.has, v, active) > 0)
    n_mu, n_phi = dev.n_mu, dev.n_phi
    row, prev, cur = _search(dev.row_cdf, v * n_mu, n_mu, u2.x, use_data)
    ur = dr.clip((u2.x - prev) / dr.maximum(cur - prev, 1e-20), 0.0, 1.0 - 1e-7)
    col, prev, cur = _search(dev.col_cdf, (v * n_mu + row) * n_phi, n_phi, u2.y, use_data)
    uc = dr.clip((u2.y - prev) / dr.maximum(cur - prev, 1e-20), 0.0, 1.0 - 1e-7)
    mu = (mi.Float(row) + ur) / n_mu
    phi = (mi.Float(col) + uc) * (2.0 * dr.pi / n_phi)
    s = dr.safe_sqrt(1.0 - mu * mu)
    data_dir = mi.Vector3f(s * dr.cos(phi), s * dr.sin(phi), mu)
    return dr.select(use_data, data_dir, cos_dir)


def pdf(dev: Device, vi, wv, wo, active=True):
    """Float density of light directions wo (Vector3f, texture frame) for view vertices
    vi with weights wv: α cos θ / π + (1 − α) Σ_a w_a P_{v_a}(cell) / Δω."""
    import drjit as dr
    import mitsuba as mi
    n_mu, n_phi = dev.n_mu, dev.n_phi
    row = dr.clip(mi.Int32(dr.floor(wo.z * n_mu)), 0, n_mu - 1)
    phi = dr.atan2(wo.y, wo.x)
    phi = dr.select(phi < 0, phi + 2.0 * dr.pi, phi)
    col = dr.clip(mi.Int32(dr.floor(phi * (n_phi / (2.0 * dr.pi)))), 0, n_phi - 1)
    cell = mi.UInt32(row * n_phi + col)
    cos = dr.maximum(wo.z, 0.0) * dr.inv_pi
    inv_dw = n_mu * n_phi / (2.0 * dr.pi)
    data = mi.Float(0.0)
    for a in range(3):
        p = dr.gather(mi.Float, dev.pmf, vi[a] * (n_mu * n_phi) + cell, active) * inv_dw
        data += wv[a] * dr.select(dr.gather(mi.Float, dev.has, vi[a], active) > 0, p, cos)
    return dr.select(active & (wo.z > 0), dev.mix * cos + (1.0 - dev.mix) * data, 0.0)
