r"""The packed-BTF decoder in Dr.Jit: vectorized over the wavefront, differentiable.

It computes what :mod:`mi_btf.decode` (the numpy reference) computes, from the
same tables of the packed file, so that the Mitsuba BSDF, the WebGL shader and
the reference agree:

1. each direction (texture frame, upper hemisphere) picks a parabolic-map grid
   cell, the cell names a starting triangle, and a visibility walk of at most
   :data:`~mi_btf.interp.WALK_STEPS` steps across the edge with the most
   negative edge-plane distance reaches the containing triangle;
2. the Hatka–Haindl weights are :math:`w_i \propto |d \cdot n_i|` with
   :math:`n_i` the edge normal opposite vertex i (the volume of the tetrahedron
   (O, d, P_j, P_k)), normalized to sum 1;
3. the value is :math:`\sum_{a,b} w^v_a w^l_b \sum_k \tilde L_k(s(v_a), x)\, R_{k, v_a, l_b}`
   with :math:`\tilde L_k` the bilinearly filtered (wrapping) layer k.

Every function here is traced into a kernel; none uses numpy on lanes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .interp import WALK_STEPS


def _mod(i, n: int):
    """Non-negative i mod n for Int32 lanes."""
    import drjit as dr
    r = i % n
    return dr.select(r < 0, r + n, r)


@dataclass
class Tables:
    """One triangulation as flat Dr.Jit arrays (see ``docs/format.md``)."""

    planes: object     # Float (T·9,), row-major (T, 3 edges, xyz)
    index: object      # UInt32 (T·3,)
    adj: object        # Int32 (T·3,)
    grid: object       # UInt32 (G·G,)
    grid_size: int

    @staticmethod
    def from_numpy(tri) -> "Tables":
        import mitsuba as mi
        return Tables(mi.Float(np.ascontiguousarray(tri.planes, np.float32).ravel()),
                      mi.UInt32(np.ascontiguousarray(tri.index, np.uint32).ravel()),
                      mi.Int32(np.ascontiguousarray(tri.adj, np.int32).ravel()),
                      mi.UInt32(np.ascontiguousarray(tri.grid, np.uint32).ravel()),
                      int(tri.grid.shape[0]))


def to_hemisphere(d):
    """Clamp z to >= 0 and renormalize (the documented extension below the horizon)."""
    import drjit as dr
    import mitsuba as mi
    v = mi.Vector3f(d.x, d.y, dr.maximum(d.z, 0.0))
    n = dr.norm(v)
    return dr.select(n > 1e-12, v / dr.maximum(n, 1e-30), mi.Vector3f(0, 0, 1))


def _edge_dots(tab: Tables, t, d):
    import drjit as dr
    import mitsuba as mi
    base = t * 9
    out = []
    for e in range(3):
        n = mi.Vector3f(dr.gather(mi.Float, tab.planes, base + 3 * e),
                        dr.gather(mi.Float, tab.planes, base + 3 * e + 1),
                        dr.gather(mi.Float, tab.planes, base + 3 * e + 2))
        out.append(dr.dot(n, d))
    return out


def locate(tab: Tables, d, active=True):
    """UInt32 triangle containing each hemisphere direction d (Vector3f)."""
    import drjit as dr
    import mitsuba as mi

    g = tab.grid_size
    px = 0.5 + 0.5 * d.x / (1.0 + d.z)
    py = 0.5 + 0.5 * d.y / (1.0 + d.z)
    col = dr.clip(mi.Int32(dr.floor(px * g)), 0, g - 1)
    row = dr.clip(mi.Int32(dr.floor(py * g)), 0, g - 1)
    t = dr.gather(mi.UInt32, tab.grid, mi.UInt32(row * g + col), active)
    d = dr.detach(d)

    def cond(t, i, moving):
        return moving & (i < WALK_STEPS)

    def body(t, i, moving):
        s0, s1, s2 = _edge_dots(tab, t, d)
        worst = dr.select((s0 <= s1) & (s0 <= s2), 0, dr.select(s1 <= s2, 1, 2))
        smin = dr.minimum(dr.minimum(s0, s1), s2)
        nxt = dr.gather(mi.Int32, tab.adj, t * 3 + mi.UInt32(worst))
        move = (smin < 0.0) & (nxt >= 0)
        t = dr.select(move, mi.UInt32(dr.maximum(nxt, 0)), t)
        return t, i + 1, move

    t, _, _ = dr.while_loop((t, mi.UInt32(0), mi.Bool(active)), cond, body, labels=("t", "i", "moving"))
    return t


def lookup(tab: Tables, d, active=True):
    """Measured indices (3 × UInt32) and Hatka–Haindl weights (3 × Float) of
    directions d (Vector3f, local/texture frame; below-horizon ones are clamped)."""
    import drjit as dr
    import mitsuba as mi

    d = to_hemisphere(d)
    t = locate(tab, d, active)
    s = [dr.abs(x) for x in _edge_dots(tab, t, d)]
    total = dr.maximum(s[0] + s[1] + s[2], 1e-30)
    idx = [dr.gather(mi.UInt32, tab.index, t * 3 + i) for i in range(3)]
    return idx, [x / total for x in s]


def texel_taps(uv, height: int, width: int, filter: str = "bilinear"):
    """Flat texel indices (row·W + col, UInt32) and weights (Float) of the spatial
    filter at uv (Point2f); wraps with period 1, texel centres at (i + ½) / W."""
    import drjit as dr
    import mitsuba as mi

    if filter == "nearest":
        c = _mod(mi.Int32(dr.floor(uv.x * width)), width)
        r = _mod(mi.Int32(dr.floor(uv.y * height)), height)
        return [mi.UInt32(r * width + c)], [mi.Float(1.0)]
    x = uv.x * width - 0.5
    y = uv.y * height - 0.5
    x0, y0 = dr.floor(x), dr.floor(y)
    fx, fy = x - x0, y - y0
    # reduce before the integer cast so that huge tiling factors stay exact
    x0 = x0 - dr.floor(x0 / width) * width
    y0 = y0 - dr.floor(y0 / height) * height
    c0, r0 = _mod(mi.Int32(x0), width), _mod(mi.Int32(y0), height)
    c1, r1 = _mod(c0 + 1, width), _mod(r0 + 1, height)
    idx = [mi.UInt32(r * width + c) for r, c in ((r0, c0), (r0, c1), (r1, c0), (r1, c1))]
    wts = [(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]
    return idx, wts


@dataclass
class Packed:
    """Decoded packed BTF data on the device, in the layout that keeps each lookup's
    data together (the file is component-major for streaming; here the C+1 values of
    one texel, or of one (view, light) pair, are adjacent: 2.7x faster decoding at
    C = 8 than the file layout, measured on random directions).

    L: TensorXf16 or TensorXf (S, H, W, C+1), dequantized layers;
    R: TensorXf16 (V, Lt, C+1, 3); subset: UInt32 (V,).
    """

    L: object
    R: object
    subset: object
    view: Tables
    light: Tables

    @property
    def shape(self):
        s, h, w, k1 = self.L.shape
        v, lt, _, _ = self.R.shape
        return k1 - 1, s, h, w, v, lt


def packed_to_device(p, precision: str = "auto") -> Packed:
    """Upload a :class:`~mi_btf.packed.PackedBTF`. ``precision``: 'half' keeps L
    as float16 (2 bytes per value), 'single' as float32; 'auto' picks half for
    8-bit files and single for 16-bit ones (float16 cannot hold 16 bits)."""
    import mitsuba as mi

    if precision == "auto":
        precision = "half" if int(p.meta["bits"]) <= 8 else "single"
    if precision not in ("half", "single"):
        raise ValueError(f"precision must be 'auto', 'half' or 'single', not {precision!r}")
    lay = np.ascontiguousarray(p.layers().transpose(1, 2, 3, 0))             # (S, H, W, C+1)
    mod = _jit_module()
    L = mod.TensorXf16(lay.astype(np.float16)) if precision == "half" else mi.TensorXf(lay)
    R = mod.TensorXf16(np.ascontiguousarray(np.asarray(p.R, np.float16).transpose(1, 2, 0, 3)))
    return Packed(L, R, mi.UInt32(np.asarray(p.view_subset, np.uint32)),
                  Tables.from_numpy(p.view_tri), Tables.from_numpy(p.light_tri))


def _gather_f(arr, idx, active=True):
    """Gather as float32 from a float16 or float32 flat array."""
    import drjit as dr
    import mitsuba as mi
    return mi.Float(dr.gather(type(arr), arr, idx, active))


def decode(data: Packed, uv, wv, wl, components: int | None = None, filter: str = "bilinear", active=True):
    """Color3f: decoded value (apparent BRDF × cos θ_light) at uv (Point2f) for view
    wv and light wl (Vector3f, texture frame), using the first `components`."""
    import drjit as dr
    import mitsuba as mi

    c, _, h, w, _, lt = data.shape
    k1 = (c if components is None else min(int(components), c)) + 1
    vi, wvt = lookup(data.view, wv, active)
    li, wlt = lookup(data.light, wl, active)
    taps, twts = texel_taps(uv, h, w, filter)
    Lf, Rf = data.L.array, data.R.array
    out = mi.Color3f(0.0)
    kf = c + 1                                       # stride: components stored per texel / pair
    for a in range(3):
        sub = dr.gather(mi.UInt32, data.subset, vi[a], active)
        rows = [(sub * (h * w) + t) * kf for t in taps]
        lay = [sum(tw * _gather_f(Lf, r + k, active) for r, tw in zip(rows, twts)) for k in range(k1)]
        for b in range(3):
            acc = mi.Color3f(0.0)
            rb = (vi[a] * lt + li[b]) * (kf * 3)
            for k in range(k1):
                ri = rb + 3 * k
                acc += lay[k] * mi.Color3f(_gather_f(Rf, ri, active), _gather_f(Rf, ri + 1, active),
                                           _gather_f(Rf, ri + 2, active))
            out += (wvt[a] * wlt[b]) * acc
    return out


def _half_bits_to_float(h):
    """Float from the IEEE half bits in the low 16 bits of a UInt32 (finite values,
    exact; denormals are built from their mantissa since kernels flush float32
    denormals to zero)."""
    import drjit as dr
    import mitsuba as mi
    mag = h & 0x7FFF
    normal = dr.reinterpret_array(mi.Float, (mag << 13) + ((127 - 15) << 23))
    f = dr.select(mag < 0x400, mi.Float(mag) * 5.9604644775390625e-08, normal)    # 2^-24
    return dr.select((h & 0x8000) != 0, -f, f)


@dataclass
class Words:
    """Render-time copy of :class:`Packed`: each texel's C+1 layer values packed four
    float16 (or two float32) to a 64-bit word, and each (view, light) pair's weights
    R[k, c] as float32, padded to whole groups of those four (or two) components, so
    that one loop step over a group gathers whole words. Not differentiable; rebuilt
    from the tensors whenever they change.

    L: UInt64 (S·H·W·pl,); R: UInt64 (V·Lt·pr,); per: components per group.
    """

    L: object
    R: object
    l_half: bool
    per: int
    pl: int
    pr: int


def _pack_words(a: np.ndarray, per_item: int):
    """(N, per_item) float16/float32 -> (N·words,) uint64, zero padded."""
    item = a.dtype.itemsize
    slots = 8 // item
    words = -(-per_item // slots)
    pad = np.zeros((a.shape[0], words * slots), a.dtype)
    pad[:, :per_item] = a
    return pad.view(np.uint64).ravel(), words


def words_of(data: Packed) -> Words:
    """Pack the L and R tensors of `data` into 64-bit words (host round trip)."""
    mod = _jit_module()
    c, s, h, w, v, lt = data.shape
    lay = np.asarray(data.L.numpy())
    l_half = lay.dtype == np.float16
    per = 4 if l_half else 2
    groups = -(-(c + 1) // per)
    lw, pl = _pack_words(lay.reshape(s * h * w, c + 1), c + 1)
    r = np.zeros((v * lt, groups * per, 3), np.float32)
    r[:, :c + 1] = np.asarray(data.R.numpy(), np.float32).reshape(v * lt, c + 1, 3)
    return Words(mod.UInt64(lw), mod.UInt64(r.reshape(-1).view(np.uint64)), bool(l_half), per, pl,
                 groups * per * 3 // 2)


def _jit_module():
    import drjit as dr
    import mitsuba as mi
    return dr.cuda.ad if mi.variant().startswith("cuda") else dr.llvm.ad


def _unpack(word, half: bool, count: int):
    """The first `count` floats of a UInt64 word (float16 x 4 or float32 x 2)."""
    import drjit as dr
    import mitsuba as mi
    if half:
        return [_half_bits_to_float(mi.UInt32((word >> (16 * i)) & 0xFFFF)) for i in range(count)]
    return [dr.reinterpret_array(mi.Float, mi.UInt32((word >> (32 * i)) & 0xFFFFFFFF)) for i in range(count)]


def decode_words(data: Packed, words: Words, uv, wv, wl, components: int | None = None, filter: str = "bilinear",
                 active=True):
    """:func:`decode` from the 64-bit word copy: the same sum, as a symbolic loop over
    groups of components (the component count is an opaque value, so changing it does
    not recompile, and the kernel stays small)."""
    import drjit as dr
    import mitsuba as mi

    c, _, h, w, _, lt = data.shape
    k1 = (c if components is None else min(int(components), c)) + 1
    per = words.per
    groups = dr.opaque(mi.UInt32, -(-k1 // per))
    k1o = dr.opaque(mi.UInt32, k1)
    vi, wvt = lookup(data.view, wv, active)
    li, wlt = lookup(data.light, wl, active)
    taps, twts = texel_taps(uv, h, w, filter)
    rwords = 3 * per // 2                       # R words per group and pair
    subs = [dr.gather(mi.UInt32, data.subset, vi[a], active) for a in range(3)]
    pick = lambda xs, a: dr.select(a == 0, xs[0], dr.select(a == 1, xs[1], xs[2]))

    def cond(i, out):
        return i < 3 * groups

    def body(i, out):                          # step i: view vertex a = i mod 3, group j = i div 3
        a, j = i % 3, i // 3
        sub, v, wa = pick(subs, a), pick(vi, a), pick(wvt, a)
        lay = [mi.Float(0.0)] * per
        for t, tw in zip(taps, twts):
            vals = _unpack(dr.gather(mi.UInt64, words.L, (sub * (h * w) + t) * words.pl + j, active),
                           words.l_half, per)
            lay = [x + tw * y for x, y in zip(lay, vals)]
        lay = [dr.select(j * per + k < k1o, x, 0.0) for k, x in enumerate(lay)]
        for b in range(3):
            base = (v * lt + li[b]) * words.pr + j * rwords
            r = []
            for q in range(rwords):
                r += _unpack(dr.gather(mi.UInt64, words.R, base + q, active), False, 2)
            acc = mi.Color3f(0.0)
            for k in range(per):
                acc += lay[k] * mi.Color3f(r[3 * k], r[3 * k + 1], r[3 * k + 2])
            out = out + (wa * wlt[b]) * acc
        return i + 1, out

    _, out = dr.while_loop((mi.UInt32(0), mi.Color3f(0.0)), cond, body, labels=("step", "value"))
    return out


@dataclass
class Raw:
    """A raw BTF on the device: values Float (V·Lt·H·W·3,), float32."""

    values: object
    shape: tuple
    view: Tables
    light: Tables


def raw_to_device(raw, view_tri, light_tri) -> Raw:
    import mitsuba as mi
    vals = mi.Float(np.ascontiguousarray(raw.values, np.float32).ravel())
    return Raw(vals, raw.shape, Tables.from_numpy(view_tri), Tables.from_numpy(light_tri))


def decode_raw(data: Raw, uv, wv, wl, filter: str = "bilinear", active=True):
    """Color3f: raw BTF values with the same interpolation as :func:`decode`."""
    import mitsuba as mi

    v_count, lt, h, w = data.shape
    vi, wvt = lookup(data.view, wv, active)
    li, wlt = lookup(data.light, wl, active)
    taps, twts = texel_taps(uv, h, w, filter)
    out = mi.Color3f(0.0)
    for a in range(3):
        for b in range(3):
            base = (vi[a] * lt + li[b]) * (h * w)
            acc = mi.Color3f(0.0)
            for t, tw in zip(taps, twts):
                i = (base + t) * 3
                acc += tw * mi.Color3f(_gather_f(data.values, i, active), _gather_f(data.values, i + 1, active),
                                       _gather_f(data.values, i + 2, active))
            out += (wvt[a] * wlt[b]) * acc
    return out
