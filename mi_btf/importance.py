r"""Importance sampling of light directions from the measured data itself.

For every measured view v a piecewise-constant distribution over the hemisphere of
light directions follows the *tile-mean* decoded value (which already holds
cos θ_light, so it is the shape of f · cos θ_o that a path tracer wants):

.. math::  T_v(c) = \max\big(0, \bar A(v, \omega_c)\big), \qquad
           \bar A(v, \omega) = \sum_b w'_b(\omega)\, \bar A_{v, l_b},

on an ``n × n`` grid of cells of the unit square mapped onto the hemisphere by Mitsuba's
area-preserving concentric map (``mi.warp.square_to_uniform_hemisphere``), so that every
cell has the solid angle :math:`Δω = 2π / n^2` and stays compact (no pole singularity);
ω_c is a cell centre, :math:`\bar A_{v,l}` the mean over texels of the value at measured
pair (v, l) and :math:`w'_b` the light weights of :func:`mi_btf.interp.cosine_weights`.

A query view ω_v has Hatka–Haindl vertices :math:`v_a` with weights :math:`w_a`.
Sampling picks the cosine lobe with probability α, else vertex a with probability
:math:`w_a`, then a cell of :math:`T_{v_a}` by the alias method (:func:`alias_tables`),
then a uniform point in the cell. The density is exact for every ω:

.. math::  p(\omega) = α \frac{\cos θ}{π} + (1 - α) \sum_a w_a \frac{P_{v_a}(c(\omega))}{Δω},
           \qquad P_v(c) = T_v(c) / \textstyle\sum_{c'} T_v(c').

A view whose tile means are all zero gets a cosine-shaped table. Tables are built at
load from the packed file (layer means times R) or a raw folder (texel means), in
0.4 s for a 256² file (2 cores). :func:`glossiness` decides the BSDF flags.
The mapping is Mitsuba's own in both the numpy and the Dr.Jit code (a variant must be set).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .interp import cosine_weights, lookup

N_SIDE = 48        #: cells per side of the square grid (2304 cells of 2.7e-3 sr)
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
        out[v] = raw.view(v).astype(np.float64).mean(axis=(1, 2)) @ LUMINANCE
    return np.maximum(out, 0.0)


def _square_to_hemisphere(sq) -> np.ndarray:
    """(N, 3) directions of unit-square points (N, 2): Mitsuba's concentric uniform map."""
    import mitsuba as mi
    sq = np.asarray(sq, np.float32).reshape(-1, 2)
    return np.asarray(mi.warp.square_to_uniform_hemisphere(mi.Point2f(*sq.T)).numpy(), np.float64).T


def _hemisphere_to_square(d) -> np.ndarray:
    """(N, 2) unit-square points of hemisphere directions (N, 3): the inverse map."""
    import mitsuba as mi
    d = np.asarray(d, np.float32).reshape(-1, 3)
    return np.asarray(mi.warp.uniform_hemisphere_to_square(mi.Vector3f(*d.T)).numpy(), np.float64).T


def cell_centres(n: int = N_SIDE) -> np.ndarray:
    """(n · n, 3) unit vectors of the cell centres, row-major (row = square y)."""
    c = (np.arange(n) + 0.5) / n
    x, y = np.meshgrid(c, c)
    return _square_to_hemisphere(np.stack([x.ravel(), y.ravel()], 1))


def cell_of(d, n: int = N_SIDE) -> np.ndarray:
    """(N,) int64 cell index (row · n + column) of upper-hemisphere directions (N, 3)."""
    sq = np.clip(np.floor(_hemisphere_to_square(d) * n), 0, n - 1).astype(np.int64)
    return sq[:, 1] * n + sq[:, 0]


@dataclass(frozen=True)
class Tables:
    """Per-view sampling tables (numpy): pmf (V, n, n) float64 cell probabilities,
    row = square y, column = square x, each view summing to 1."""

    pmf: np.ndarray

    @property
    def shape(self):
        return self.pmf.shape


def alias_tables(pmf) -> tuple[np.ndarray, np.ndarray]:
    """Walker–Vose alias tables of each row of pmf (V, M): (prob (V, M) float64, alias
    (V, M) int64). Cell i is kept with probability prob[i], else alias[i] is taken; all
    zero rows give prob 1."""
    pmf = np.asarray(pmf, np.float64)
    v_count, m = pmf.shape
    prob = np.ones((v_count, m))
    alias = np.tile(np.arange(m), (v_count, 1))
    for v in range(v_count):
        if pmf[v].sum() <= 0:
            continue
        q = pmf[v] * (m / pmf[v].sum())
        small = [i for i in range(m) if q[i] < 1.0]
        large = [i for i in range(m) if q[i] >= 1.0]
        while small and large:
            s, g = small.pop(), large.pop()
            prob[v, s], alias[v, s] = q[s], g
            q[g] -= 1.0 - q[s]
            (small if q[g] < 1.0 else large).append(g)
    return prob, alias


def build_tables(tile_mean, light_tri, light_dirs, n: int = N_SIDE) -> Tables:
    """Sampling tables of :math:`T_v` from the (V, Lt) tile means of the measured pairs."""
    d = cell_centres(n)
    idx, w = lookup(light_tri, d)
    w = cosine_weights(idx, w, d, light_dirs)                              # (N, 3)
    t = np.einsum("nb,vnb->vn", w, np.asarray(tile_mean, np.float64)[:, idx])
    t = np.maximum(t, 0.0).reshape(-1, n, n)
    empty = t.sum(axis=(1, 2)) <= 0
    t[empty] = d[:, 2].reshape(n, n)                  # no data in a view: a cosine-shaped table
    return Tables(t / t.sum(axis=(1, 2), keepdims=True))


def glossiness(tables: Tables) -> float:
    """Largest cell probability of any view over that of a cosine lobe's largest cell
    (1 for a Lambertian, ≫ 1 for a peaked lobe)."""
    n = tables.shape[1]
    cos_peak = cell_centres(n)[:, 2].max() / np.pi * (2 * np.pi / n ** 2)
    return float(tables.pmf.max() / cos_peak)


def reference_pdf(tables: Tables, view_idx, view_w, wo, mix: float = COSINE_MIX) -> np.ndarray:
    """(N,) numpy reference of :func:`pdf`: the density of light directions wo (N, 3, texture frame) for views with
    Hatka–Haindl indices view_idx (N, 3) and weights view_w (N, 3)."""
    wo = np.asarray(wo, np.float64).reshape(-1, 3)
    v_count, n, _ = tables.shape
    cell = cell_of(wo, n)
    flat = tables.pmf.reshape(v_count, -1)
    dw = 2 * np.pi / (n * n)
    data = np.zeros(len(wo))
    cos = np.maximum(wo[:, 2], 0) / np.pi
    for a in range(3):
        data += np.asarray(view_w)[:, a] * flat[np.asarray(view_idx)[:, a], cell] / dw
    return np.where(wo[:, 2] > 0, mix * cos + (1 - mix) * data, 0.0)


# --- Dr.Jit ---------------------------------------------------------------------------------

@dataclass
class Device:
    """:class:`Tables` on the device: pmf Float (V·n·n,); alias Float (V·n·n·2,), per cell
    its keep probability and (as UInt32 bits) its alias, one 2-wide packet."""

    pmf: object
    alias: object
    n: int
    mix: float = COSINE_MIX

    @staticmethod
    def from_tables(t: Tables, mix: float = COSINE_MIX) -> "Device":
        import mitsuba as mi
        from .drdecode import aligned
        flat = t.pmf.reshape(len(t.pmf), -1)
        prob, alias = alias_tables(flat)
        pair = np.empty(flat.shape + (2,), np.float32)
        pair[..., 0] = prob
        pair[..., 1] = alias.astype(np.uint32).view(np.float32)
        f = lambda a: mi.Float(aligned(a, np.float32).ravel())
        return Device(f(flat), f(pair), t.shape[1], float(mix))


def sample(dev: Device, vi, wv, u1, u2, active=True):
    """Vector3f light direction (texture frame) for view vertices vi (3 UInt32) with
    weights wv (3 Float), from uniform u1 (Float) and u2 (Point2f): the cosine lobe for
    u1 < α, else the vertex that (u1 − α) / (1 − α) picks by weight, a cell of its table by
    the alias method on u2.x (whose remainder places the point across the cell) and u2.y
    (down the cell)."""
    import drjit as dr
    import mitsuba as mi
    from .drdecode import _gather_packet
    cos_dir = mi.warp.square_to_cosine_hemisphere(u2)
    a = (u1 - dev.mix) / (1.0 - dev.mix)
    v = dr.select(a < wv[0], vi[0], dr.select(a < wv[0] + wv[1], vi[1], vi[2]))
    use_data = active & (u1 >= dev.mix)
    n = dev.n
    m = n * n
    x = u2.x * m
    i = mi.UInt32(dr.minimum(dr.floor(x), m - 1))
    frac = dr.clip(x - mi.Float(i), 0.0, 1.0)
    prob, alias = _gather_packet(dev.alias, v * m + i, 2, use_data)
    keep = frac < prob
    cell = dr.select(keep, i, dr.reinterpret_array(mi.UInt32, alias))
    ux = dr.select(keep, frac / dr.maximum(prob, 1e-20), (frac - prob) / dr.maximum(1.0 - prob, 1e-20))
    ux = dr.clip(ux, 0.0, 1.0 - 1e-7)
    row, col = cell // n, cell % n
    sq = mi.Point2f((mi.Float(col) + ux) / n, (mi.Float(row) + u2.y) / n)
    data_dir = mi.warp.square_to_uniform_hemisphere(sq)
    return dr.select(use_data, data_dir, cos_dir)


def pdf(dev: Device, vi, wv, wo, active=True):
    """Float density of light directions wo (Vector3f, texture frame) for view vertices
    vi with weights wv: α cos θ / π + (1 − α) Σ_a w_a P_{v_a}(cell) / Δω."""
    import drjit as dr
    import mitsuba as mi
    n = dev.n
    sq = mi.warp.uniform_hemisphere_to_square(wo)
    col = dr.clip(mi.Int32(dr.floor(sq.x * n)), 0, n - 1)
    row = dr.clip(mi.Int32(dr.floor(sq.y * n)), 0, n - 1)
    cell = mi.UInt32(row * n + col)
    cos = dr.maximum(wo.z, 0.0) * dr.inv_pi
    inv_dw = n * n / (2.0 * dr.pi)
    data = mi.Float(0.0)
    for a in range(3):
        data += wv[a] * dr.gather(mi.Float, dev.pmf, vi[a] * (n * n) + cell, active) * inv_dw
    return dr.select(active & (wo.z > 0), dev.mix * cos + (1.0 - dev.mix) * data, 0.0)
