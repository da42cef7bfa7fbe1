r"""Reference decoders in numpy: the ground truth every other decoder is tested against.

A packed BTF reconstructs the image of measured view v and light l as

.. math::

    \hat A(x, v, l, c) = \sum_{k=0}^{C} \big(o_{k,s} + d_{k,s}\, q_k(x) / q_{max}\big)\, R_{k, v, l, c},
    \qquad s = \mathrm{subset}(v),

where ``q`` are the stored layers, ``(o, d)`` their ranges and ``R[0] = 1``.
At arbitrary directions the 3 × 3 (view, light) pairs of the Hatka–Haindl
triangles are blended with weights ``w_view[a] · w_light[b] · cos θ_light / cos θ_b``
(the apparent BRDF is blended on the light side), and texels are
filtered bilinearly with wrap-around (texel centres at ``(i + ½) / W``).
With a parallax height h (docs/format.md §3.9), view vertex a is fetched at
``uv + h_q · (t(q) − t(v_a))``, ``t(d) = (d_x, d_y · W / H) / max(d_z, Z_FLOOR)``, where
h_q is the height of the point the query sees, found by PARALLAX_STEPS fixed-point steps
``h ← h(uv + h · t(q))`` from ``h(uv)`` (:func:`parallax_uv`).
"""
from __future__ import annotations

import numpy as np

from .interp import cosine_weights, lookup


FILTERS = ("bilinear", "nearest", "bicubic")      #: the spatial filters of every decoder but the shader's


def check_filter(filter: str, what: str = "", allowed=FILTERS) -> str:
    """`filter` itself if it is one of `allowed` (:data:`FILTERS`), else a ValueError that
    names them (its message starts with `what`, e.g. ``"btf: "``)."""
    if filter not in allowed:
        names = ", ".join(map(repr, allowed[:-1])) + f" or {allowed[-1]!r}"
        raise ValueError(f"{what}filter must be {names}, not {filter!r}")
    return filter


AUTO = "auto"      #: the BSDF's default filter: chosen by the file (:func:`choose_filter`)


def choose_filter(filter: str, height_varies: bool, what: str = "") -> str:
    """The spatial filter a reader that chooses for the user (the BSDF, its default
    :data:`AUTO`) applies: 'bicubic' where the file's parallax height varies over the tile
    (docs/format.md §3.5, §3.9: every view vertex is then read at its own shifted uv, between
    texels, where bicubic blurs less), else 'bilinear'; any other name must be one of
    :data:`FILTERS` (a ValueError that names them and :data:`AUTO`, starting with `what`)."""
    if check_filter(filter, what, (AUTO,) + FILTERS) == AUTO:
        return "bicubic" if height_varies else "bilinear"
    return filter


def catmull_rom(f) -> list:
    r"""The 4 weights of texels i − 1 … i + 2 at fraction f ∈ [0, 1) past texel i: the
    Catmull-Rom spline (Keys' cubic convolution with a = −½), which passes through every
    texel value and reproduces quadratics exactly. Arithmetic only, so that the numpy
    reference (f: (N,) float64) and the Dr.Jit decoder (f: Float) share it:

    .. math:: w_{-1} = \tfrac12(-f^3 + 2f^2 - f),\; w_0 = \tfrac12(3f^3 - 5f^2 + 2),\;
              w_1 = \tfrac12(-3f^3 + 4f^2 + f),\; w_2 = \tfrac12(f^3 - f^2).
    """
    f2 = f * f
    f3 = f2 * f
    return [0.5 * (-f3 + 2 * f2 - f), 0.5 * (3 * f3 - 5 * f2 + 2), 0.5 * (-3 * f3 + 4 * f2 + f), 0.5 * (f3 - f2)]


def texel_taps(uv, height: int, width: int, filter: str = "bilinear"):
    """Texel rows, columns (N, K) int64 and weights (N, K) float64 for uv (N, 2).

    ``u`` runs along columns (x), ``v`` along rows (y); both wrap with period 1.
    ``filter`` is 'bilinear' (K = 4), 'nearest' (K = 1) or 'bicubic' (K = 16: the
    Catmull-Rom spline, :func:`catmull_rom`, row-major over the 4 × 4 texels around uv).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if filter == "nearest":
        c = np.floor(uv[:, 0] * width).astype(np.int64) % width
        r = np.floor(uv[:, 1] * height).astype(np.int64) % height
        return r[:, None], c[:, None], np.ones((len(uv), 1))
    check_filter(filter)
    x = uv[:, 0] * width - 0.5
    y = uv[:, 1] * height - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    if filter == "bicubic":
        wx, wy = np.stack(catmull_rom(fx), axis=1), np.stack(catmull_rom(fy), axis=1)
        rows = np.repeat(y0[:, None] + np.arange(-1, 3), 4, axis=1) % height
        cols = np.tile(x0[:, None] + np.arange(-1, 3), (1, 4)) % width
        return rows, cols, (wy[:, :, None] * wx[:, None, :]).reshape(-1, 16)
    cols = np.stack([x0, x0 + 1, x0, x0 + 1], axis=1) % width
    rows = np.stack([y0, y0, y0 + 1, y0 + 1], axis=1) % height
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return rows, cols, wts


#: docs/format.md §3.9: t(d) grows as tan θ up to z = Z_FLOOR (θ = 89.4°), so a direction on
#: the horizon shifts by at most 100 heights
Z_FLOOR = 0.01
#: docs/format.md §3.9: fixed-point steps h ← h(uv + h·t(q)) from h(uv) towards the height of
#: the point a query sees (a constant map needs none: every step gives the same h)
PARALLAX_STEPS = 2


def parallax_t(d, height: int, width: int) -> np.ndarray:
    """(N, 2) float64 parallax direction t(d) = (d_x, d_y · W/H) / max(d_z, Z_FLOOR) of
    directions d (N, 3), clamped onto the upper hemisphere first (tile units per tile width
    of height)."""
    from .interp import to_hemisphere
    d = to_hemisphere(np.asarray(d, np.float64).reshape(-1, 3))
    return np.stack([d[:, 0], d[:, 1] * width / height], axis=1) / np.maximum(d[:, 2:3], Z_FLOOR)


def parallax_uv(hmap, view_dirs, uv, view):
    r"""uv_of(vertex) -> (N, 2): the uv at which view vertex `vertex` (N,) (measured view
    indices) is fetched for queries at uv (N, 2) seen from `view` (N, 3),
    uv + h_q (t(view) − t(view_dirs[vertex])) (docs/format.md §3.9), with h bilinear in the
    (H, W) height map `hmap` (tile widths) and

    .. math::  h^{(0)} = h(uv), \quad h^{(i+1)} = h\big(uv + h^{(i)}\, t(q)\big), \quad h_q = h^{(n)},

    n = PARALLAX_STEPS: the height of the point x = uv + h(x) t(q) the query sees. h_q and
    t(view) are computed once, for all three vertices."""
    hmap = np.asarray(hmap, np.float64)
    h, w = hmap.shape
    vd = np.asarray(view_dirs, np.float64)
    uv, tq = np.asarray(uv, np.float64).reshape(-1, 2), parallax_t(view, h, w)

    def height_at(p):
        rows, cols, wts = texel_taps(p, h, w)
        return (hmap[rows, cols] * wts).sum(axis=1)[:, None]
    hq = height_at(uv)
    for _ in range(PARALLAX_STEPS):
        hq = height_at(uv + hq * tq)
    return lambda vertex: uv + hq * (tq - parallax_t(vd[vertex], h, w))


def interpolate(fetch, view_tri, light_tri, light_dirs, uv, view, light, height, width, filter="bilinear",
                parallax=None):
    """(N, 3) float64 Hatka–Haindl blend of ``fetch`` over 3 × 3 (view, light) pairs,
    of the apparent BRDF on the light side (:func:`~mi_btf.interp.cosine_weights`).

    fetch(v, l, rows, cols, wts) -> (N, 3) returns the spatially filtered value
    at measured view indices v (N,) and light indices l (N,).
    view, light: (N, 3) directions in the local frame (towards camera / light).
    parallax: None, or (height map (H, W), measured view directions (V, 3)): each view
    vertex is fetched at its parallax-shifted uv (:func:`parallax_uv`).
    """
    vi, wv = lookup(view_tri, view)
    li, wl = lookup(light_tri, light)
    wl = cosine_weights(li, wl, light, light_dirs)
    taps = texel_taps(uv, height, width, filter)
    uv_of = None if parallax is None else parallax_uv(*parallax, uv, view)
    out = np.zeros((len(vi), 3))
    for a in range(3):
        if uv_of is not None:
            taps = texel_taps(uv_of(vi[:, a]), height, width, filter)
        for b in range(3):
            w = wv[:, a] * wl[:, b]
            out += w[:, None] * fetch(vi[:, a], li[:, b], *taps)
    return out


def parallax_of(p):
    """The ``parallax`` argument of :func:`interpolate` for packed file p: None without a height."""
    return None if p.parallax_height is None else (p.parallax_height, p.view_dirs)


def packed_fetch(p, components: int | None = None):
    """A ``fetch`` for :func:`interpolate` reading a :class:`~mi_btf.packed.PackedBTF`."""
    lay = p.layers(components).astype(np.float64)        # (k+1, S, H, W)
    r = np.asarray(p.R[: lay.shape[0]], dtype=np.float64)  # (k+1, V, Lt, 3)
    sub = np.asarray(p.view_subset)

    def fetch(v, l, rows, cols, wts):
        s = sub[v]
        tex = np.einsum("knj,nj->kn", lay[:, s[:, None], rows, cols], wts)   # (k+1, N)
        return np.einsum("kn,knc->nc", tex, r[:, v, l, :])

    return fetch


def raw_fetch(raw):
    """A ``fetch`` for :func:`interpolate` reading a :class:`~mi_btf.raw.RawBTF` (whole,
    into memory, unless it is memory-mapped)."""
    vals = raw.array()

    def fetch(v, l, rows, cols, wts):
        out = np.zeros((len(v), 3))
        for j in range(rows.shape[1]):
            out += wts[:, j, None] * np.asarray(vals[v, l, rows[:, j], cols[:, j]], dtype=np.float64)
        return out

    return fetch


def decode(p, uv, view, light, components=None, filter="bilinear") -> np.ndarray:
    """(N, 3) decoded values of packed BTF p at uv (N, 2) and directions (N, 3)."""
    h, w = p.L.shape[2:]
    return interpolate(packed_fetch(p, components), p.view_tri, p.light_tri, p.light_dirs, uv, view, light, h, w, filter,
                       parallax_of(p))


def decode_raw(raw, view_tri, light_tri, uv, view, light, filter="bilinear", parallax_height=None) -> np.ndarray:
    """(N, 3) raw BTF values with the same interpolation as :func:`decode` (with the
    parallax of the (H, W) height map `parallax_height`, if given)."""
    _, _, h, w = raw.shape
    return interpolate(raw_fetch(raw), view_tri, light_tri, raw.light_dirs, uv, view, light, h, w, filter,
                       None if parallax_height is None else (parallax_height, raw.view_dirs))


def decode_image(p, view: int, light: int, components=None) -> np.ndarray:
    """(H, W, 3) float32 image of measured view and light indices."""
    lay = p.layers(components)[:, int(p.view_subset[view])]                 # (k+1, H, W)
    r = np.asarray(p.R[: lay.shape[0], view, light, :], dtype=np.float32)   # (k+1, 3)
    return np.einsum("khw,kc->hwc", lay, r)
