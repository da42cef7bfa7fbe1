r"""Importance sampling of light directions from the measured data itself.

The texels are grouped into K clusters of similar light response (:func:`cluster_texels`:
k-means over each texel's normalised light distribution at a few measured views), and for
every cluster κ and measured view v a piecewise-constant distribution over the hemisphere
of light directions follows the *cluster-mean* decoded value (which already holds
cos θ_light, so it is the shape of f · cos θ_o that a path tracer wants; where the clusters
would not lower the sampling weight's variance by more than they cost in render time,
one cluster, the tile mean, :func:`sampling_tables`):

.. math::  T_{κv}(c) = \max\big(0, \bar A_κ(v, \omega_c)\big), \qquad
           \bar A_κ(v, \omega) = \sum_b w'_b(\omega)\, \bar A_{κ, v, l_b},

on an ``n × n`` grid of cells of the unit square mapped onto the hemisphere by Mitsuba's
area-preserving concentric map (``mi.warp.square_to_uniform_hemisphere``), so that every
cell has the solid angle :math:`Δω = 2π / n^2` and stays compact (no pole singularity);
ω_c is a cell centre, :math:`\bar A_{κ,v,l}` the mean over the cluster's texels of the
value at measured pair (v, l) and :math:`w'_b` the light weights of
:func:`mi_btf.interp.cosine_weights`. One cluster (K = 1) is the tile mean.

A query at texture coordinate uv takes the cluster κ(uv) of its nearest texel; its view
ω_v has Hatka–Haindl vertices :math:`v_a` with weights :math:`w_a`. Sampling picks the
cosine lobe with probability α, else vertex a with probability :math:`w_a`, then inverts
the table's piecewise-constant distribution on the square (:func:`inverse_cdfs`): a row
from the marginal CDF of the rows at u_y, a column from that row's conditional CDF at u_x,
the remainders placing the point across the cell. The map u ↦ point is monotone in each
coordinate, so stratified or low-discrepancy sample points (Mitsuba's ``multijitter``,
``stratified``, ``ldsampler``) stay stratified over the lobe, as they do through the cosine
warp. The density is exact for every ω:

.. math::  p(\omega) = α \frac{\cos θ}{π} + (1 - α) \sum_a w_a \frac{P_{κ v_a}(c(\omega))}{Δω},
           \qquad P_{κv}(c) = T_{κv}(c) / \textstyle\sum_{c'} T_{κv}(c').

A cluster and view whose means are all zero get a cosine-shaped table. Tables are built at
load from the packed file (cluster means of the layers times R) or a raw folder (cluster
means of the values), in under a second for a 256² file (2 cores). :func:`glossiness`
(of the tile mean) decides the BSDF flags.
The mapping is Mitsuba's own in both the numpy and the Dr.Jit code (a variant must be set).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .interp import cosine_weights, lookup

N_SIDE = 32        #: cells per side of the square grid (1024 cells of 6.1e-3 sr; 48 sampled no better)
CLUSTERS = 16      #: K, texel clusters with their own tables (embossed: 16 lower the variance 2.5-4x below the tile mean's)
#: α, the share of cosine-weighted samples (robustness where the cluster mean misleads; 0.2
#: before the stop of 2026-12-25, docs/format.md §4 "The cosine share")
COSINE_MIX = 0.1
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])   #: Rec. 709 weights of the sampling density
FIT_TEXELS = 4096  #: texels the k-means is fitted on (a seeded random subset); every texel is then assigned
CDF_ROWS = 128     #: (cluster, view) tables whose CDFs are formed at once (bounded memory)


def feature_views(view_dirs) -> list[int]:
    """The measured views whose light distributions describe a texel for clustering: the
    ones nearest θ = 0°, 30° and 60° at φ = 0 (distinct)."""
    d = np.asarray(view_dirs, np.float64)
    out = []
    for t in np.radians([0.0, 30.0, 60.0]):
        v = int(np.argmax(d @ np.array([np.sin(t), 0.0, np.cos(t)])))
        if v not in out:
            out.append(v)
    return out


def _shapes(values) -> np.ndarray:
    """(N, Lt) float32 luminance of N texels' light responses normalised to sum 1 (zero rows stay zero)."""
    v = np.maximum(np.asarray(values, np.float32), 0.0)
    s = v.sum(axis=1, keepdims=True)
    return np.where(s > 0, v / np.where(s > 0, s, 1.0), 0.0).astype(np.float32)


ASSIGN_CHUNK = 8192  #: texels whose features are formed at once when assigning clusters (bounded memory)


def cluster_texels(features_of, n: int, k: int = CLUSTERS, seed: int = 0) -> np.ndarray:
    """(n,) int64 cluster of each of n texels, whose feature rows (len(rows), F) float32
    ``features_of(rows)`` gives: k-means (scipy ``kmeans2``, k-means++ start, seeded) fitted
    on at most :data:`FIT_TEXELS` texels, then every texel assigned to its nearest centroid,
    :data:`ASSIGN_CHUNK` texels at a time. Fewer distinct texels than k leave clusters empty."""
    import warnings

    from scipy.cluster.vq import kmeans2
    k = max(1, min(int(k), n))
    if k == 1:
        return np.zeros(n, np.int64)
    rng = np.random.default_rng(seed)
    fit = np.arange(n) if n <= FIT_TEXELS else np.sort(rng.choice(n, FIT_TEXELS, replace=False))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                 # "one of the clusters is empty": allowed
        cent, _ = kmeans2(np.asarray(features_of(fit), np.float64), k, iter=20, minit="++", seed=rng)
    cent = cent.astype(np.float32)
    c2 = (cent ** 2).sum(axis=1)[None, :]
    out = np.empty(n, np.int64)
    for b in range(0, n, ASSIGN_CHUNK):
        rows = np.arange(b, min(n, b + ASSIGN_CHUNK))
        out[rows] = np.argmin(c2 - 2.0 * features_of(rows) @ cent.T, axis=1)
    return out


def _cluster_means(x, labels, k: int) -> np.ndarray:
    """(R, k) float64 mean over each cluster's columns of x (R, N); empty clusters give 0."""
    counts = np.bincount(labels, minlength=k)
    order = np.argsort(labels, kind="stable")
    live = np.flatnonzero(counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[live]
    out = np.zeros((len(x), k))
    out[:, live] = np.add.reduceat(np.asarray(x)[:, order], starts, axis=1, dtype=np.float64) / counts[live]
    return out


def cluster_means_packed(p, k: int = CLUSTERS) -> tuple[np.ndarray, np.ndarray]:
    """Texel clusters of a packed file and their mean luminance at every measured pair:
    (labels (H, W) int64, means (k, V, Lt) float64). The decode is linear in L, so a
    cluster's mean is Σ_j mean_κ(L_j(s(v), ·)) · R[j, v, l] exactly."""
    lay_q = np.asarray(p.L)                                              # (C+1, S, H, W)
    c1, s_count, h, w = lay_q.shape
    rng = np.asarray(p.L_range, np.float64)                             # (C+1, S, 2)
    sub = np.asarray(p.view_subset)
    r_lum = np.asarray(p.R, np.float64) @ LUMINANCE                      # (C+1, V, Lt)
    scale = rng[..., 1] / p.qmax
    flat = lay_q.reshape(c1, s_count, -1)
    views = feature_views(p.view_dirs)

    def features_of(rows):                                               # layers dequantized at the rows
        return np.concatenate([_shapes((rng[:, sub[v], 0, None] + scale[:, sub[v], None] * flat[:, sub[v]][:, rows])
                                       .T @ r_lum[:, v]) for v in views], 1)
    labels = cluster_texels(features_of, h * w, k)
    mean_q = np.stack([_cluster_means(flat[j], labels, k) for j in range(c1)])       # (C+1, S, k)
    mean_l = rng[..., 0, None] + scale[..., None] * mean_q
    means = np.einsum("jvk,jvl->kvl", mean_l[:, sub], r_lum)
    return labels.reshape(h, w), np.maximum(means, 0.0)


def cluster_means_raw(raw, k: int = CLUSTERS) -> tuple[np.ndarray, np.ndarray]:
    """As :func:`cluster_means_packed` for a raw BTF: (labels (H, W), means (k, V, Lt)),
    one pass over the views after the feature views."""
    v_count, lt, h, w = raw.shape

    def lum(v):
        return (raw.view(v).astype(np.float32) @ LUMINANCE.astype(np.float32)).reshape(lt, -1)    # (Lt, N)
    feats = [lum(v) for v in feature_views(raw.view_dirs)]
    labels = cluster_texels(lambda rows: np.concatenate([_shapes(f[:, rows].T) for f in feats], 1), h * w, k)
    del feats
    means = np.stack([_cluster_means(lum(v), labels, k).T for v in range(v_count)], 1)
    return labels.reshape(h, w), np.maximum(means, 0.0)


def tile_mean(labels, means) -> np.ndarray:
    """(V, Lt) texel mean of the cluster means (k, V, Lt), weighted by cluster size."""
    counts = np.bincount(np.asarray(labels).ravel(), minlength=len(means)).astype(np.float64)
    return np.einsum("k,kvl->vl", counts / counts.sum(), means)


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
    """Sampling tables (numpy): pmf (K, V, n, n) float64 cell probabilities per cluster
    and view, row = square y, column = square x, each (cluster, view) summing to 1;
    labels (H, W) int64, the cluster of each texel; gain, what sampling by them gains over
    the cosine lobe (:func:`sampling_tables`)."""

    pmf: np.ndarray
    labels: np.ndarray
    #: what sampling by them gains over the cosine lobe (:func:`sampling_tables`; NaN: not known)
    gain: float = float("nan")

    @property
    def shape(self):
        return self.pmf.shape


def inverse_cdfs(pmf) -> np.ndarray:
    """Inclusive CDFs of the tables pmf (T, n, n) (row = square y), (T, n + n · n) float64:
    per table the marginal CDF over its n rows, then each row's conditional CDF over its n
    columns. A row (or a table) of zero mass gets a uniform CDF; sampling never selects a row
    of zero mass, as its marginal step is empty."""
    pmf = np.asarray(pmf, np.float64)
    t, n, _ = pmf.shape

    def cdf(x):
        c = np.cumsum(x, axis=-1)
        tot = c[..., -1:]
        return np.where(tot > 0, c / np.where(tot > 0, tot, 1.0), (np.arange(n) + 1.0) / n)
    return np.concatenate([cdf(pmf.sum(axis=2)), cdf(pmf).reshape(t, n * n)], axis=1)


def _invert(cdf, u) -> tuple[np.ndarray, np.ndarray]:
    """(index, remainder in [0, 1)) of u in the inclusive CDFs cdf (N, n): the first index
    whose CDF reaches u, and where u lies within that index's step."""
    n = cdf.shape[1]
    i = np.minimum((cdf < u[:, None]).sum(axis=1), n - 1)
    r = np.arange(len(u))
    lo = np.where(i > 0, cdf[r, np.maximum(i - 1, 0)], 0.0)
    return i, np.clip((u - lo) / np.maximum(cdf[r, i] - lo, 1e-20), 0.0, 1.0 - 1e-7)


def reference_square_sample(cdfs, table, u) -> np.ndarray:
    """(N, 2) numpy reference of the point of the unit square that :func:`sample` draws
    from table indices table (N,) of cdfs (:func:`inverse_cdfs`) at uniform u (N, 2)
    (x, y; u ≥ 1e-7 as :func:`sample` clamps it)."""
    cdfs = np.asarray(cdfs, np.float64)
    n = int(round(np.sqrt(cdfs.shape[1] + 0.25) - 0.5))
    table = np.asarray(table, np.int64)
    u = np.maximum(np.asarray(u, np.float64).reshape(-1, 2), 1e-7)
    row, fy = _invert(cdfs[table, :n], u[:, 1])
    col, fx = _invert(cdfs[table[:, None], n + row[:, None] * n + np.arange(n)], u[:, 0])   # the chosen row's CDF
    return np.stack([(col + fx) / n, (row + fy) / n], axis=1)


def build_tables(labels, means, light_tri, light_dirs, n: int = N_SIDE) -> Tables:
    """Sampling tables of :math:`T_{κv}` from the texel clusters (H, W) and the (K, V, Lt)
    cluster means of the measured pairs."""
    d = cell_centres(n)
    idx, w = lookup(light_tri, d)
    w = cosine_weights(idx, w, d, light_dirs)                              # (N, 3)
    means = np.asarray(means, np.float64)
    t = np.stack([np.einsum("nb,vnb->vn", w, m[:, idx]) for m in means])   # cluster by cluster: bounded memory
    t = np.maximum(t, 0.0).reshape(*t.shape[:2], n, n)
    empty = t.sum(axis=(2, 3)) <= 0
    t[empty] = d[:, 2].reshape(n, n)                  # no data: a cosine-shaped table
    return Tables(t / t.sum(axis=(2, 3), keepdims=True), np.asarray(labels, np.int64))


#: render time of data-driven sampling with texel clusters over that with one table (the tile
#: mean): the label reads and the tables' memory; 1.02–1.15 measured (in-process A/B runs with
#: every variant's scene loaded at once, whose kernels then hold every BSDF alive: preview
#: sphere and cloth drape, cloth and leather files; 1.031 for the leather at sampling_bench's
#: 128² in one run of 40 rounds), 1.017 (cloth) and 1.074 (leather) timed one scene at a time
#: (one run of 11 rounds, noisy host; 2026-12-25); 1.05 assumed
CLUSTER_COST = 1.05


def weight_moment(pmf, table, mix: float = COSINE_MIX) -> np.ndarray:
    r"""Second moment of the sampling weight, :math:`E_q[(P/q)^2] = \sum_c P_c^2 / q_c`, of the
    cell distributions pmf (..., n, n) sampled by the mixture
    :math:`q = α\,c + (1 − α)\,Q` of the cosine lobe's cells (:math:`c_c ∝ \cos θ_c`, the cell
    centre's) and the tables Q (broadcastable to pmf): 1 where q = P, more the worse q fits.
    Returns pmf's leading shape."""
    n = np.shape(pmf)[-1]
    cos = cell_centres(n)[:, 2].reshape(n, n)
    q = mix * cos / cos.sum() + (1.0 - mix) * np.asarray(table, np.float64)
    return (np.asarray(pmf, np.float64) ** 2 / q).sum(axis=(-2, -1))


def sampling_tables(labels, means, light_tri, light_dirs, mix: float = COSINE_MIX,
                    cost: float = CLUSTER_COST) -> Tables:
    r"""The tables a BSDF samples with: :func:`build_tables` of the texel clusters (labels
    (H, W), means (K, V, Lt)) where they pay for their render time, else of one cluster, the
    tile mean (zero labels). A sampler's efficiency is 1 / (variance × time). The clusters are
    kept where the second moment of the weight (:func:`weight_moment`) of sampling each
    cluster's distribution :math:`P_{κv}` by the tile-mean table, averaged over the views and
    weighted by cluster size, exceeds `cost` times the same with each cluster sampled by its
    own table: :math:`\overline{M}(P, \text{tile mean}) > \text{cost} · \overline{M}(P, P)`.
    That ratio is what a render's variance showed (docs/format.md §4): the sample files score
    1.015 (leather) and 1.018 (stone), one table, and 1.060 (cloth) and 1.295 (embossed), kept;
    with one table instead of the clusters their renders' variance at equal spp grew 1.005,
    1.024, 1.063 and 1.325× (sun and sky, α = 0.2). (The relative variance M − 1 is not:
    6.9–42 here, as M(P, P) − 1 is what α leaves.) One table where the clusters share one
    shape (their ratio 1).

    The tables' ``gain`` is the same measure of cosine sampling over them,
    :math:`\overline{M}(P, \text{cosine}) / \overline{M}(P, \text{tables})`: the factor by which
    data-driven sampling lowers the second moment of a sample's weight, 1 for a Lambertian
    (P is the cosine lobe). It pays where it exceeds its render time per sample over cosine
    sampling's (:data:`DATA_COST`; the BSDF's ``sampling="auto"``). The 32² sample files:
    cloth 1.09, stone 1.15, leather 2.30, embossed 4.94."""
    labels = np.asarray(labels, np.int64)
    means = np.asarray(means, np.float64)
    own = build_tables(labels, means, light_tri, light_dirs)
    size = np.bincount(labels.ravel(), minlength=len(means)) / labels.size
    score = lambda table, m=mix: float((size[:, None] * weight_moment(own.pmf, table, m)).sum(axis=0).mean())
    chosen = own
    if len(means) > 1:
        one = build_tables(np.zeros_like(labels), tile_mean(labels, means)[None], light_tri, light_dirs)
        chosen = own if score(one.pmf) > cost * score(own.pmf) else one
    return dataclasses.replace(chosen, gain=score(own.pmf, 1.0) / score(chosen.pmf))   # mix 1: the cosine lobe alone


#: data-driven sampling's render time per sample over cosine sampling's: 1.12, the median of
#: the rows of benchmarks/sampling_bench.py (5.8–16.4 %), timed one scene at a time
#: (2026-12-25). The BSDF's ``sampling="auto"`` samples the data where the tables' ``gain``
#: (:func:`sampling_tables`) exceeds it.
DATA_COST = 1.12


def glossiness(tile_means, light_tri, light_dirs) -> float:
    """Largest cell probability of any view's tile-mean table (tile_means (V, Lt)) over that
    of a cosine lobe's largest cell (1 for a Lambertian, ≫ 1 for a peaked lobe)."""
    t = build_tables(np.zeros((1, 1)), np.asarray(tile_means)[None], light_tri, light_dirs)
    n = t.shape[2]
    cos_peak = cell_centres(n)[:, 2].max() / np.pi * (2 * np.pi / n ** 2)
    return float(t.pmf.max() / cos_peak)


def texel_label(tables: Tables, uv) -> np.ndarray:
    """(N,) cluster of the texel nearest each uv (N, 2) (wrapping with period 1, texel
    centres at (i + ½) / W): the texel the ``nearest`` filter reads."""
    h, w = tables.labels.shape
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    col = np.floor(uv[:, 0] * w).astype(np.int64) % w
    row = np.floor(uv[:, 1] * h).astype(np.int64) % h
    return tables.labels[row, col]


def reference_pdf(tables: Tables, uv, view_idx, view_w, wo, mix: float = COSINE_MIX, uv_of=None) -> np.ndarray:
    """(N,) numpy reference of :func:`pdf`: the density of light directions wo (N, 3, texture
    frame) at texture coordinates uv (N, 2) for views with Hatka–Haindl indices view_idx
    (N, 3) and weights view_w (N, 3); each vertex a with the cluster of the texel at
    uv_of(view_idx[:, a]) (:func:`mi_btf.decode.parallax_uv`, where the decode fetches it;
    None: at uv)."""
    wo = np.asarray(wo, np.float64).reshape(-1, 3)
    k_count, v_count, n, _ = tables.shape
    cell = cell_of(wo, n)
    vidx = np.asarray(view_idx)
    kappa = [texel_label(tables, uv if uv_of is None else uv_of(vidx[:, a])) for a in range(3)]
    flat = tables.pmf.reshape(k_count, v_count, -1)
    dw = 2 * np.pi / (n * n)
    data = np.zeros(len(wo))
    cos = np.maximum(wo[:, 2], 0) / np.pi
    for a in range(3):
        data += np.asarray(view_w)[:, a] * flat[kappa[a], vidx[:, a], cell] / dw
    return np.where(wo[:, 2] > 0, mix * cos + (1 - mix) * data, 0.0)


# --- Dr.Jit ---------------------------------------------------------------------------------

@dataclass
class Device:
    """:class:`Tables` on the device: pmf Float (K·V·n·n,); cdf Float (K·V·(n + n·n),), the
    inclusive CDFs of :func:`inverse_cdfs` per table; labels UInt32 (H·W,), the cluster of
    each texel; top Float (K·V·(n + 1)·n/8,), :func:`cdf_tops` of cdf (None where
    :func:`_packet_search` is false); clusters K (1: one table, whose labels are not read)."""

    pmf: object
    cdf: object
    labels: object
    n: int
    views: int
    height: int
    width: int
    mix: float = COSINE_MIX
    top: object = None
    clusters: int = 1

    @staticmethod
    def from_tables(t: Tables, mix: float = COSINE_MIX) -> "Device":
        import mitsuba as mi
        from .arrays import aligned
        k_count, v_count, n, _ = t.shape
        pmf = t.pmf.reshape(k_count * v_count, n, n)
        cdf = aligned(np.empty((len(pmf), n + n * n), np.float32))
        for b in range(0, len(pmf), CDF_ROWS):                 # a block of tables at a time: bounded memory
            cdf[b:b + CDF_ROWS] = inverse_cdfs(pmf[b:b + CDF_ROWS])
        f = lambda a: mi.Float(aligned(a, np.float32).ravel())
        h, w = t.labels.shape
        top = f(cdf_tops(cdf, n)) if _packet_search(n) else None
        return Device(f(pmf), f(cdf), mi.UInt32(aligned(t.labels, np.uint32).ravel()), n, v_count, h, w, float(mix),
                      top, k_count)


def label(dev: Device, uv, active=True):
    """UInt32 cluster of the texel nearest uv (Point2f, wrapping): :func:`texel_label`."""
    import drjit as dr
    import mitsuba as mi
    from .drdecode import texel_taps
    idx, _ = texel_taps(uv, dev.height, dev.width, "nearest")
    return dr.gather(mi.UInt32, dev.labels, idx[0], active)


def _packet_search(n: int) -> bool:
    """Whether n-entry CDFs are inverted from packets (:func:`_invert_device`): n a multiple
    of the packet width with n / width one too (8, 16, 32, 64)."""
    from .drdecode import PACKET
    return n % PACKET == 0 and (n // PACKET) in (1, 2, 4, 8)


def cdf_tops(cdf, n: int) -> np.ndarray:
    """(M · n/8,) float32 of the n-entry CDFs cdf (M · n,): the last entry of every packet
    of 8 entries, the first level of :func:`_invert_device`."""
    from .drdecode import PACKET
    return np.ascontiguousarray(np.asarray(cdf, np.float32).reshape(-1, PACKET)[:, -1])


def _invert_device(dev, j, u, active):
    """(UInt32 index, Float remainder) of u in the j-th n-entry inclusive CDF of dev.cdf
    (UInt32 j; it starts at entry j·n): :func:`_invert`, i = #{k < n − 1: c_k < u},
    lo = c_{i−1} (0 for i = 0), hi = c_i. The CDF is non-decreasing, so from packets
    (:func:`_packet_search`) of 8 entries: the packet q = #{p < n/8 − 1: c_{8p+7} < u} from
    the packets' last entries (dev.top), then in it i = 8q + #{m < 7: c_{8q+m} < u},
    lo = max({c_{8q−1}} ∪ {c_{8q+m} < u}), hi = min({c_{8q+7}} ∪ {c_{8q+m} ≥ u}): two
    packet loads; else by binary search (log2 n gathers, then the step's two ends)."""
    import drjit as dr
    import mitsuba as mi
    from .drdecode import PACKET, _gather_packet
    n = dev.n
    if _packet_search(n):
        m = n // PACKET
        tops = _gather_packet(dev.top, j, m, active)
        q, lo = mi.UInt32(0), mi.Float(0.0)
        for t in tops[:m - 1]:
            below = t < u
            q += dr.select(below, 1, 0)
            lo = dr.maximum(lo, dr.select(below, t, 0.0))
        c = _gather_packet(dev.cdf, j * m + q, PACKET, active)
        i, hi = q * PACKET, c[PACKET - 1]
        for ck in c[:PACKET - 1]:
            below = ck < u
            i += dr.select(below, 1, 0)
            lo = dr.maximum(lo, dr.select(below, ck, 0.0))
            hi = dr.minimum(hi, dr.select(below, hi, ck))
    else:
        base = j * n
        i = dr.binary_search(0, n - 1, lambda k: dr.gather(mi.Float, dev.cdf, base + k, active) < u)
        lo = dr.gather(mi.Float, dev.cdf, base + i - 1, active & (i > 0))      # 0 below the first step
        hi = dr.gather(mi.Float, dev.cdf, base + i, active)
    return i, dr.clip((u - lo) / dr.maximum(hi - lo, 1e-20), 0.0, 1.0 - 1e-7)


def sample(dev: Device, kappa, vi, wv, u1, u2, active=True):
    """Vector3f light direction (texture frame) for view vertices vi (3 UInt32) with
    weights wv (3 Float) and clusters kappa (3 UInt32: each vertex's texel's), from uniform
    u1 (Float) and u2 (Point2f): the cosine lobe for u1 < α, else the vertex that
    (u1 − α) / (1 − α) picks by weight, and in its cluster's table a row by u2.y and a
    column by u2.x (:func:`reference_square_sample`)."""
    import drjit as dr
    import mitsuba as mi
    v, k, use_data = choose_table(dev, kappa, vi, wv, u1, active)
    n = dev.n
    j = (k * dev.views + v) * (n + 1)            # the table's marginal CDF; row r's is j + 1 + r
    row, fy = _invert_device(dev, j, dr.maximum(u2.y, 1e-7), use_data)
    col, fx = _invert_device(dev, j + 1 + row, dr.maximum(u2.x, 1e-7), use_data)
    sq = dr.select(use_data, mi.Point2f((mi.Float(col) + fx) / n, (mi.Float(row) + fy) / n), u2)
    return square_to_direction(sq, use_data)


def choose_table(dev: Device, kappa, vi, wv, u1, active=True):
    """(view UInt32, cluster UInt32, Bool: the lanes that sample a table) that uniform u1
    (Float) picks for view vertices vi with weights wv and clusters kappa (3 each): the
    cosine lobe for u1 < α (no table), else the vertex that (u1 − α) / (1 − α) picks by
    weight, with its cluster."""
    import drjit as dr
    a = (u1 - dev.mix) / (1.0 - dev.mix)
    first, second = a < wv[0], a < wv[0] + wv[1]
    v = dr.select(first, vi[0], dr.select(second, vi[1], vi[2]))
    k = dr.select(first, kappa[0], dr.select(second, kappa[1], kappa[2]))
    return v, k, active & (u1 >= dev.mix)


def square_to_direction(sq, table):
    """Vector3f (texture frame) of unit-square points sq (Point2f): the uniform hemisphere's
    concentric map where `table` (a table's cells are laid out by it), else the cosine
    lobe's. Both are the concentric disk map p(sq) lifted: the uniform hemisphere's to
    (p √(2 − |p|²), 1 − |p|²), the cosine lobe's to (p, √(1 − |p|²)); one map serves both."""
    import drjit as dr
    import mitsuba as mi
    p = mi.warp.square_to_uniform_disk_concentric(sq)
    r2 = dr.squared_norm(p)
    s = dr.select(table, dr.safe_sqrt(2.0 - r2), 1.0)
    return mi.Vector3f(p.x * s, p.y * s, dr.select(table, 1.0 - r2, dr.safe_sqrt(1.0 - r2)))


def pdf(dev: Device, kappa, vi, wv, wo, active=True):
    """Float density of light directions wo (Vector3f, texture frame) for view vertices vi
    with weights wv and clusters kappa (3 UInt32):
    α cos θ / π + (1 − α) Σ_a w_a P_{κ_a v_a}(cell) / Δω."""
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
        data += wv[a] * dr.gather(mi.Float, dev.pmf, (kappa[a] * dev.views + vi[a]) * (n * n) + cell, active) * inv_dw
    return dr.select(active & (wo.z > 0), dev.mix * cos + (1.0 - dev.mix) * data, 0.0)
