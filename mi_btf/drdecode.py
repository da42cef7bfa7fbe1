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
3. on the light side the weights become :math:`w^l_b \cos θ_l / \cos θ_b` (the apparent
   BRDF is blended, :func:`mi_btf.interp.cosine_weights`);
4. the value is :math:`\sum_{a,b} w^v_a w^l_b \sum_k \tilde L_k(s(v_a), x_a)\, R_{k, v_a, l_b}`
   with :math:`\tilde L_k` the bilinearly filtered (wrapping) layer k, and
   :math:`x_a = x + h(x)\,(t(q) - t(v_a))` with a parallax height h (``docs/format.md`` §3.9),
   else :math:`x_a = x`.

Every function here is traced into a kernel; none uses numpy on lanes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .arrays import aligned
from .decode import PARALLAX_STEPS, Z_FLOOR, catmull_rom, check_filter
from .interp import WALK_STEPS, refine_grid

DEVICE_GRID = 256      # start-grid cells per side on the device (256 KB per triangulation)
RECORD = 32            # floats per triangle record on the device (Tables.rec)


def _mod(i, n: int):
    """Non-negative i mod n for Int32 lanes."""
    import drjit as dr
    r = i % n
    return dr.select(r < 0, r + n, r)


@dataclass
class Tables:
    """One triangulation on the device: the tables of ``docs/format.md`` with one
    32-float record per triangle (so that a walk step is two packet loads within one cache
    line, and the vertices with their 1 / cos θ one more) and the start grid refined to
    :data:`DEVICE_GRID` cells (:func:`~mi_btf.interp.refine_grid`)."""

    #: Float (T·32,): planes (3 edges × xyz), adj (3, Int32 bits), 0 × 4, index (3, UInt32
    #: bits), 1 / cos θ of the three vertices (:func:`~mi_btf.interp.cosine_weights`), 0 × 10
    rec: object
    grid: object       # UInt32 (G·G,)
    grid_size: int

    @staticmethod
    def from_numpy(tri, dirs) -> "Tables":
        """Tables of triangulation `tri` over the measured unit directions `dirs` (N, 3)."""
        import mitsuba as mi
        tri = refine_grid(tri, DEVICE_GRID)
        t = len(tri.index)
        index = np.asarray(tri.index, np.int64).reshape(t, 3)
        rec = np.zeros((t, RECORD), np.float32)
        rec[:, :9] = np.asarray(tri.planes, np.float32).reshape(t, 9)
        rec[:, 9:12] = np.asarray(tri.adj, np.int32).reshape(t, 3).view(np.float32)
        rec[:, 16:19] = index.astype(np.uint32).view(np.float32)
        rec[:, 19:22] = (1.0 / np.asarray(dirs, np.float64)[:, 2])[index]
        return Tables(mi.Float(aligned(rec.ravel())), mi.UInt32(aligned(tri.grid, np.uint32).ravel()),
                      int(tri.grid.shape[0]))


def to_hemisphere(d):
    """Clamp z to >= 0 and renormalize (the documented extension below the horizon)."""
    import drjit as dr
    import mitsuba as mi
    v = mi.Vector3f(d.x, d.y, dr.maximum(d.z, 0.0))
    n = dr.norm(v)
    return dr.select(n > 1e-12, v / dr.maximum(n, 1e-30), mi.Vector3f(0, 0, 1))


def _triangle(tab: Tables, t, d, active):
    """Edge-plane distances (3 Floats) of d in triangle t and its neighbours (3 Int32)."""
    import drjit as dr
    import mitsuba as mi
    r = _gather_packet(tab.rec, t * 4, 8, active) + _gather_packet(tab.rec, t * 8 + 2, 4, active)
    dots = [r[3 * e] * d.x + r[3 * e + 1] * d.y + r[3 * e + 2] * d.z for e in range(3)]
    return dots, [dr.reinterpret_array(mi.Int32, r[9 + e]) for e in range(3)]


def locate(tab: Tables, d, active=True):
    """UInt32 triangle containing each hemisphere direction d (Vector3f) and the
    edge-plane distances of d in it (3 Floats): the grid cell's triangle, then at
    most WALK_STEPS steps across the edge with the most negative distance."""
    import drjit as dr
    import mitsuba as mi

    g = tab.grid_size
    px = 0.5 + 0.5 * d.x / (1.0 + d.z)
    py = 0.5 + 0.5 * d.y / (1.0 + d.z)
    col = dr.clip(mi.Int32(dr.floor(px * g)), 0, g - 1)
    row = dr.clip(mi.Int32(dr.floor(py * g)), 0, g - 1)
    t = dr.gather(mi.UInt32, tab.grid, mi.UInt32(row * g + col), active)

    def step(t, active):
        (s0, s1, s2), adj = _triangle(tab, t, d, active)
        nxt = dr.select((s0 <= s1) & (s0 <= s2), adj[0], dr.select(s1 <= s2, adj[1], adj[2]))
        move = active & (dr.minimum(dr.minimum(s0, s1), s2) < 0.0) & (nxt >= 0)
        return s0, s1, s2, mi.UInt32(dr.maximum(nxt, 0)), move

    s0, s1, s2, nxt, move = step(t, mi.Bool(active))

    def body(t, s0, s1, s2, nxt, move, i):
        t = dr.select(move, nxt, t)
        n0, n1, n2, nxt2, move2 = step(t, move)
        s0, s1, s2 = dr.select(move, n0, s0), dr.select(move, n1, s1), dr.select(move, n2, s2)
        return t, s0, s1, s2, nxt2, move & move2, i + 1

    t, s0, s1, s2, _, _, _ = dr.while_loop(
        (t, s0, s1, s2, nxt, move, mi.UInt32(0)), lambda t, s0, s1, s2, nxt, move, i: move & (i < WALK_STEPS),
        body, labels=("t", "s0", "s1", "s2", "next", "moving", "i"))
    return t, (s0, s1, s2)


def lookup(tab: Tables, d, active=True):
    """Measured indices (3 × UInt32) and Hatka–Haindl weights (3 × Float) of
    directions d (Vector3f, local/texture frame; below-horizon ones are clamped)."""
    return _lookup(tab, d, active, cosine=False)


def light_lookup(tab: Tables, d, active=True):
    """:func:`lookup` with the weights of :func:`mi_btf.interp.cosine_weights`:
    w'_b = w_b cos θ_d / cos θ_b, so that the apparent BRDF is blended (1 / cos θ_b is read
    with the vertices, from the triangle's record)."""
    return _lookup(tab, d, active, cosine=True)


def _lookup(tab: Tables, d, active, cosine: bool):
    import drjit as dr
    import mitsuba as mi

    d = to_hemisphere(d)
    t, dots = locate(tab, dr.detach(d), active)
    if dr.grad_enabled(d):             # the distances again with d attached, so gradients reach it
        dots, _ = _triangle(tab, t, d, active)
    s = [dr.abs(x) for x in dots]
    total = dr.maximum(s[0] + s[1] + s[2], 1e-30)
    if not cosine:
        vert = _gather_packet(tab.rec, t * 8 + 4, 4, active)
        return [dr.reinterpret_array(mi.UInt32, x) for x in vert[:3]], [x / total for x in s]
    vert = _gather_packet(tab.rec, t * 4 + 2, 8, active)       # the vertices and their 1 / cos θ
    z = d.z / total
    return [dr.reinterpret_array(mi.UInt32, x) for x in vert[:3]], [x * z * r for x, r in zip(s, vert[3:6])]


def texel_taps(uv, height: int, width: int, filter: str = "bilinear"):
    """Flat texel indices (row·W + col, UInt32) and weights (Float) of the spatial
    filter at uv (Point2f); wraps with period 1, texel centres at (i + ½) / W."""
    import drjit as dr
    import mitsuba as mi

    if filter == "nearest":
        c = _mod(mi.Int32(dr.floor(uv.x * width)), width)
        r = _mod(mi.Int32(dr.floor(uv.y * height)), height)
        return [mi.UInt32(r * width + c)], [mi.Float(1.0)]
    check_filter(filter)
    x = uv.x * width - 0.5
    y = uv.y * height - 0.5
    x0, y0 = dr.floor(x), dr.floor(y)
    fx, fy = x - x0, y - y0
    # reduce before the integer cast so that huge tiling factors stay exact
    x0 = x0 - dr.floor(x0 / width) * width
    y0 = y0 - dr.floor(y0 / height) * height
    c0, r0 = _mod(mi.Int32(x0), width), _mod(mi.Int32(y0), height)
    if filter == "bicubic":                  # mi_btf.decode.catmull_rom, 4 × 4 texels row-major
        wx, wy = catmull_rom(fx), catmull_rom(fy)
        cols = [_mod(c0 + i, width) for i in range(-1, 3)]
        rows = [_mod(r0 + j, height) * width for j in range(-1, 3)]
        return ([mi.UInt32(r + c) for r in rows for c in cols],
                [wr * wc for wr in wy for wc in wx])
    c1, r1 = _mod(c0 + 1, width), _mod(r0 + 1, height)
    idx = [mi.UInt32(r * width + c) for r, c in ((r0, c0), (r0, c1), (r1, c0), (r1, c1))]
    wts = [(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]
    return idx, wts


@dataclass
class Parallax:
    """A file's parallax height on the device (docs/format.md §3.9): the (H, W) height map
    (Float (H·W,), tile widths) and t(v) of every measured view (Float (V·2,)); `constant`:
    every texel has the same height, `h0` (an opaque Float): then the decoders take it without
    reading the map, and the fixed-point steps are skipped (they change nothing)."""

    height: object
    t: object
    shape: tuple
    constant: bool = False
    h0: object = None

    @staticmethod
    def from_numpy(hmap, view_dirs) -> "Parallax | None":
        import drjit as dr
        import mitsuba as mi
        from .decode import parallax_t
        if hmap is None:
            return None
        h, w = np.shape(hmap)
        t = parallax_t(view_dirs, h, w)
        hmap = aligned(hmap, np.float32)
        constant = bool(np.all(hmap == hmap.flat[0]))
        return Parallax(mi.Float(hmap.ravel()), mi.Float(aligned(t, np.float32).ravel()), (h, w), constant,
                        dr.opaque(mi.Float, float(hmap.flat[0])) if constant else None)


def vertex_uv(par: "Parallax | None", uv, wv, active=True):
    """uv_of(v) -> Point2f: where view vertex v (UInt32 measured index) is fetched for a
    query at uv (Point2f) seen from wv: uv itself, or with `par` uv + h_q (t(wv) − t(v))
    (docs/format.md §3.9: h_q after PARALLAX_STEPS fixed-point steps h ← h(uv + h t(wv)) from
    h(uv), as :func:`mi_btf.decode.parallax_uv`; h_q and t(wv) computed once for the three
    vertices)."""
    import drjit as dr
    import mitsuba as mi
    if par is None:
        return lambda v: uv
    ph, pw = par.shape

    def height_at(p):
        idx, wts = texel_taps(p, ph, pw)
        return sum(tw * dr.gather(mi.Float, par.height, i, active) for i, tw in zip(idx, wts))
    hq = mi.Float(par.h0) if par.constant else height_at(uv)    # one height: no reads of the map
    d = to_hemisphere(wv)
    z = dr.maximum(d.z, Z_FLOOR)
    tq = (d.x / z, d.y * (pw / ph) / z)
    for _ in range(0 if par.constant else PARALLAX_STEPS):     # a constant map: every step gives h(uv)
        hq = height_at(mi.Point2f(uv.x + hq * tq[0], uv.y + hq * tq[1]))

    def uv_of(v):
        ta = _gather_packet(par.t, v, 2, active)
        return mi.Point2f(uv.x + hq * (tq[0] - ta[0]), uv.y + hq * (tq[1] - ta[1]))
    return uv_of


def vertex_taps(par: "Parallax | None", uv, wv, filter: str, active=True):
    """taps(v) -> (texel indices, weights) of :func:`texel_taps` for view vertex v (UInt32
    measured index) at :func:`vertex_uv`."""
    uv_of = vertex_uv(par, uv, wv, active)
    return lambda v, h, w: texel_taps(uv_of(v), h, w, filter)


@dataclass
class Packed:
    """Decoded packed BTF data on the device, in the layout that keeps each lookup's
    data together (the file is component-major for streaming; here the C+1 values of
    one texel, or of one (view, light) pair, are adjacent: 2.8x faster decoding at
    C = 8 than the file layout, measured on random directions).

    L: TensorXf16 or TensorXf (S, H, W, C+1), dequantized layers;
    R: TensorXf16 (V, Lt, C+1, 3); subset: UInt32 (V,).
    """

    L: object
    R: object
    subset: object
    view: Tables
    light: Tables
    parallax: "Parallax | None" = None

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
    L = mod.TensorXf16(aligned(lay, np.float16)) if precision == "half" else mi.TensorXf(aligned(lay, np.float32))
    R = mod.TensorXf16(aligned(np.asarray(p.R, np.float16).transpose(1, 2, 0, 3)))
    return Packed(L, R, mi.UInt32(aligned(p.view_subset, np.uint32)),
                  Tables.from_numpy(p.view_tri, p.view_dirs), Tables.from_numpy(p.light_tri, p.light_dirs),
                  Parallax.from_numpy(p.parallax_height, p.view_dirs))


def _gather_f(arr, idx, active=True):
    """Gather as float32 from a float16 or float32 flat array."""
    import drjit as dr
    import mitsuba as mi
    return mi.Float(dr.gather(type(arr), arr, idx, active))


def decode(data: Packed, uv, wv, wl, components: int | None = None, filter: str = "bilinear", active=True,
           view=None, view_active=None):
    """Color3f: decoded value (apparent BRDF × cos θ_light) at uv (Point2f) for view
    wv and light wl (Vector3f, texture frame), using the first `components`.
    ``view``: the result of :func:`lookup` for wv, when the caller has it already;
    ``view_active``: the mask of the reads that depend on uv and wv alone (a superset of
    `active`; default `active`), so that two decodes of one interaction share them."""
    import drjit as dr
    import mitsuba as mi

    c, _, h, w, _, lt = data.shape
    k1 = (c if components is None else min(int(components), c)) + 1
    up = active if view_active is None else view_active
    vi, wvt = view if view is not None else lookup(data.view, wv, up)
    li, wlt = light_lookup(data.light, wl, active)
    taps_of = vertex_taps(data.parallax, uv, wv, filter, up)
    Lf, Rf = data.L.array, data.R.array
    out = mi.Color3f(0.0)
    kf = c + 1                                       # stride: components stored per texel / pair
    for a in range(3):
        taps, twts = taps_of(vi[a], h, w)
        sub = dr.gather(mi.UInt32, data.subset, vi[a], up)
        rows = [(sub * (h * w) + t) * kf for t in taps]
        lay = [sum(tw * _gather_f(Lf, r + k, up) for r, tw in zip(rows, twts)) for k in range(k1)]
        for b in range(3):
            acc = mi.Color3f(0.0)
            rb = (vi[a] * lt + li[b]) * (kf * 3)
            for k in range(k1):
                ri = rb + 3 * k
                acc += lay[k] * mi.Color3f(_gather_f(Rf, ri, active), _gather_f(Rf, ri + 1, active),
                                           _gather_f(Rf, ri + 2, active))
            out += (wvt[a] * wlt[b]) * acc
    return out


PACKET = 8       # widest packet gather: up to 8 adjacent values of one query in one vector load


def _chunks(n: int) -> list[tuple[int, int]]:
    """(start, width) pieces of n adjacent values, widths powers of two <= PACKET,
    widest first: 9 -> [(0, 8), (8, 1)]."""
    out, start = [], 0
    while start < n:
        w = PACKET
        while w > n - start:
            w //= 2
        out.append((start, w))
        start += w
    return out


@dataclass
class Packets:
    """Render-time copy of :class:`Packed` laid out for packet gathers (one aligned
    vector load per query and piece instead of one gather per value). Not
    differentiable; rebuilt from the tensors whenever they change.

    L: list of (start, width, array): the layer values start .. start+width-1 of every
    texel, texel-major, as Float16 (or Float, as the L tensor) (S·H·W·width,);
    R: Float16 (V·Lt·pr·PACKET,), each pair's weights of components r0 .. C (3 each)
    padded to pr packets; r0 = 1 where every R[0] is 1 (the format's mean row, §3.2: then
    the mean layer is added as it is, and a pair's C·3 = 24 weights at C = 8 fill 3 packets
    instead of 4), else 0 (R changed through ``mi.traverse``).
    """

    L: list
    R: object
    pr: int
    r0: int = 0


def packets_of(data: Packed) -> Packets:
    """Lay the L and R tensors of `data` out for packet gathers (host round trip)."""
    mod = _jit_module()
    c, s, h, w, v, lt = data.shape
    lay = np.asarray(data.L.numpy()).reshape(s * h * w, c + 1)
    arr = mod.Float16 if lay.dtype == np.float16 else mod.Float
    pieces = [(k, n, arr(aligned(lay[:, k:k + n]).ravel())) for k, n in _chunks(c + 1)]
    rv = np.asarray(data.R.numpy(), np.float16).reshape(v * lt, c + 1, 3)
    r0 = int(bool(np.all(rv[:, 0] == 1)))
    pr = max(1, -(-(c + 1 - r0) * 3 // PACKET))
    r = np.zeros((v * lt, pr * PACKET), np.float16)
    r[:, :(c + 1 - r0) * 3] = rv[:, r0:].reshape(v * lt, -1)
    return Packets(pieces, mod.Float16(aligned(r).ravel()), pr, r0)


def _jit_module():
    import drjit as dr
    import mitsuba as mi
    return dr.cuda.ad if mi.variant().startswith("cuda") else dr.llvm.ad


def _gather_packet(arr, index, width: int, active):
    """`width` Floats arr[index·width + i] (one packet load per lane for width > 1)."""
    import drjit as dr
    import mitsuba as mi
    if width == 1:
        return [_gather_f(arr, index, active)]
    mod = _jit_module()
    kind = mod.ArrayXf16 if isinstance(arr, mod.Float16) else mod.ArrayXf
    g = dr.gather(kind, arr, index, active, shape=(width, dr.width(index)))
    return [mi.Float(g[i]) for i in range(width)]


def vertex_layers(data: Packed, packets: Packets, uv, wv, vi, components: int | None = None,
                  filter: str = "bilinear", active=True, cluster_of=None):
    """The spatially filtered layers :math:`\\tilde L_k(s(v_a), x_a)` of the three view
    vertices vi (3 × UInt32) at uv (Point2f) seen from wv: 3 lists of k1 Floats, read as
    whole packets, the vertices as a symbolic loop. They depend on the interaction
    alone, so that the decodes of one interaction (emitter sample and BSDF sample) share
    them: 3 % less render time on scenes/preview_sphere.xml (64² cloth, CPU time, six
    interleaved pairs of processes) than reading them in each decode.
    ``cluster_of``: a function of a fetch uv (Point2f -> UInt32, e.g. the texel cluster of
    :func:`mi_btf.importance.label`) evaluated at each vertex's x_a in the same loop.
    Returns (layers, the 3 values of cluster_of or None)."""
    import drjit as dr
    import mitsuba as mi

    c, _, h, w, _, _ = data.shape
    k1 = (c if components is None else min(int(components), c)) + 1
    uv_of = vertex_uv(data.parallax, uv, wv, active)
    fixed = data.parallax is None                     # without a height: one uv for all vertices
    taps0 = texel_taps(uv, h, w, filter) if fixed else None
    k0 = cluster_of(uv) if fixed and cluster_of is not None else None

    def body(a, vs, out, ks):
        v = vs[0]
        x = uv if fixed else uv_of(v)
        taps, twts = taps0 if fixed else texel_taps(x, h, w, filter)
        sub = dr.gather(mi.UInt32, data.subset, v, active)
        lay = [mi.Float(0.0)] * k1
        for start, n, arr in packets.L:
            if start >= k1:
                break
            for t, tw in zip(taps, twts):
                vals = _gather_packet(arr, sub * (h * w) + t, n, active)
                for k, x_k in enumerate(vals[:k1 - start]):
                    lay[start + k] = lay[start + k] + tw * x_k
        if cluster_of is not None and not fixed:
            ks = ks[1:] + [cluster_of(x)]
        return a + 1, vs[1:] + vs[:1], out[1:] + [lay], ks   # rotated: after 3 steps, in vertex order

    ks = [mi.UInt32(0) for _ in range(3)] if cluster_of is not None and not fixed else []
    _, _, out, ks = dr.while_loop((mi.UInt32(0), list(vi), [[mi.Float(0.0)] * k1 for _ in range(3)], ks),
                                  lambda a, vs, out, ks: a < 3, body,
                                  labels=("vertex", "vertices", "layers", "clusters"))
    if cluster_of is None:
        return out, None
    return out, ([k0] * 3 if fixed else list(ks))


def decode_packets(data: Packed, packets: Packets, uv, wv, wl, components: int | None = None,
                   filter: str = "bilinear", active=True, view=None, view_active=None, layers=None):
    """:func:`decode` from the packet copy: the same sum, with each texel's and pair's
    values read as whole packets and the three view vertices' light sums as a symbolic
    loop (which keeps the megakernel small). ``layers``: :func:`vertex_layers` of this
    query, when the caller has them already."""
    import drjit as dr
    import mitsuba as mi

    c, _, h, w, _, lt = data.shape
    k1 = (c if components is None else min(int(components), c)) + 1
    up = active if view_active is None else view_active
    vi, wvt = view if view is not None else lookup(data.view, wv, up)
    li, wlt = light_lookup(data.light, wl, active)
    if layers is None:
        layers, _ = vertex_layers(data, packets, uv, wv, vi, components, filter, up)
    r0 = packets.r0
    pr = -(-(k1 - r0) * 3 // PACKET)           # R packets that hold components r0 .. k1 - 1

    def body(a, vs, ws, lays, out):          # vertex a is vs[0], ws[0], lays[0]; the lists rotate
        v, wa, lay = vs[0], ws[0], lays[0]
        for b in range(3):
            pair = (v * lt + li[b]) * packets.pr
            r = []
            for q in range(pr):
                r += _gather_packet(packets.R, pair + q, PACKET, active)
            acc = mi.Color3f(lay[0]) if r0 else mi.Color3f(0.0)      # R[0] = 1: the mean layer as it is
            for k in range(r0, k1):
                j = 3 * (k - r0)
                acc += lay[k] * mi.Color3f(r[j], r[j + 1], r[j + 2])
            out = out + (wa * wlt[b]) * acc
        return a + 1, vs[1:] + vs[:1], ws[1:] + ws[:1], lays[1:] + lays[:1], out

    _, _, _, _, out = dr.while_loop((mi.UInt32(0), list(vi), list(wvt), [list(x[:k1]) for x in layers], mi.Color3f(0.0)),
                                    lambda a, *_: a < 3, body,
                                    labels=("vertex", "vertices", "weights", "layers", "value"))
    return out


@dataclass
class Raw:
    """A raw BTF on the device: values Float (V·Lt·H·W·3,), float32."""

    values: object
    shape: tuple
    view: Tables
    light: Tables
    parallax: "Parallax | None" = None


def raw_to_device(raw, view_tri, light_tri, parallax_height=None) -> Raw:
    """Upload a raw BTF (with the parallax of the (H, W) height map `parallax_height`, if given)."""
    import mitsuba as mi
    vals = mi.Float(aligned(raw.array(), np.float32).ravel())
    return Raw(vals, raw.shape, Tables.from_numpy(view_tri, raw.view_dirs),
               Tables.from_numpy(light_tri, raw.light_dirs), Parallax.from_numpy(parallax_height, raw.view_dirs))


def decode_raw(data: Raw, uv, wv, wl, filter: str = "bilinear", active=True, view=None, view_active=None):
    """Color3f: raw BTF values with the same interpolation as :func:`decode`."""
    import mitsuba as mi

    v_count, lt, h, w = data.shape
    up = active if view_active is None else view_active
    vi, wvt = view if view is not None else lookup(data.view, wv, up)
    li, wlt = light_lookup(data.light, wl, active)
    taps_of = vertex_taps(data.parallax, uv, wv, filter, up)
    out = mi.Color3f(0.0)
    for a in range(3):
        taps, twts = taps_of(vi[a], h, w)
        for b in range(3):
            base = (vi[a] * lt + li[b]) * (h * w)
            acc = mi.Color3f(0.0)
            for t, tw in zip(taps, twts):
                i = (base + t) * 3
                acc += tw * mi.Color3f(_gather_f(data.values, i, active), _gather_f(data.values, i + 1, active),
                                       _gather_f(data.values, i + 2, active))
            out += (wvt[a] * wlt[b]) * acc
    return out
