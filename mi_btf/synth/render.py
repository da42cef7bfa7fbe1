"""Rectified BTF rendering of a sample material's microgeometry (a Dr.Jit wavefront).

For a view direction ω_v and a texel (i, j) of an H × W grid over the unit tile,
``spp`` stratified rays start above the point x = ((i, j) + ξ) / (W, H) of the
reference plane z = 0 and travel along −ω_v; they hit the periodic
microgeometry at p. For every light direction ω_l the stored value is

    L(p, ω_v; ω_l) = f(p, ω_v, ω_l) · cos θ_l(p) · V(p, ω_l)
                   + (1/N) Σ_s  w_s · f(q_s, −d_s, ω_l) · cos θ_l(q_s) · V(q_s, ω_l),

the radiance under a directional light of unit irradiance at normal incidence
(apparent BRDF × cos θ_light, the measured convention), with one bounce of
interreflection: d_s is sampled from the BSDF at p with weight w_s = f cos / pdf
and q_s is the next hit. Rays that leave the 3 × 3 tile patch are wrapped back
into the central tile (the tile is periodic), so grazing rays see an endless
surface: the primary rays, the shadow rays and the bounce rays alike, the first two for
as many tile crossings as their direction needs to cross the layer under TOP
(:func:`crossings`; a primary ray at θ_v = 88° crosses 6 tiles before it reaches z = 0).
All lights of a view share one batch of primary rays; lanes are light-major over
Morton-ordered texels, so each light's shadow rays are coherent.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from ..meshes import mitsuba_mesh
from .materials import MAX_HEIGHT, Material, colour_texture, get, tile_mesh

TOP = MAX_HEIGHT + 0.01          #: height where primary rays start and shadow rays end (tile units)
EPS = 2e-5                       #: offset of secondary ray origins along the geometric normal
MAX_LANES = 1 << 22              #: lanes per light batch (bounds memory at large resolutions)
WRAP_STEPS = 6                   #: tile wraps for a grazing bounce ray before it counts as escaped
MAX_CROSSINGS = 1024             #: tile crossings at most for a primary or shadow ray (θ ≤ 89.98°
                                 #: crosses the whole layer; beyond, a ray's last crossings are cut)


@dataclass
class SynthScene:
    """A loaded microgeometry: the Mitsuba scene, its material, mesh resolution."""

    scene: object
    material: Material
    mesh_res: int
    white: bool


def microgeometry_mesh(material: Material | str, mesh_res: int = 128, copies: int = 1, seed: int = 0,
                       white: bool = False, to_world=None):
    """The material's microgeometry over (2·copies + 1)² tiles as a Mitsuba mesh with
    its BSDF (``white``: every albedo 1). `to_world`: optional (4, 4) matrix."""
    if isinstance(material, str):
        material = get(material)
    v, f, uv, col = tile_mesh(material, mesh_res, copies=copies, seed=seed)
    if to_world is not None:
        m = np.asarray(to_world, np.float64)
        v = (v @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
    refl = {"type": "rgb", "value": 1.0} if white else colour_texture(col)
    return mitsuba_mesh(material.name, v, f, uv, material.bsdf(refl))


def build_scene(material: Material | str, mesh_res: int = 128, seed: int = 0, white: bool = False) -> SynthScene:
    """Load the 3 × 3-tile microgeometry of `material` as an in-memory Mitsuba scene
    (current variant must be a JIT one)."""
    import mitsuba as mi

    if isinstance(material, str):
        material = get(material)
    mesh = microgeometry_mesh(material, mesh_res, 1, seed, white)
    scene = mi.load_dict({"type": "scene", "tile": mesh})
    return SynthScene(scene, material, mesh_res, white)


@functools.lru_cache(maxsize=8)
def morton_order(h: int, w: int) -> np.ndarray:
    """(H·W,) int64, read-only (cached per size): flat texel indices (row-major) in
    Morton (Z-curve) order."""
    def spread(x):
        x = x.astype(np.uint64)
        out = np.zeros_like(x)
        for b in range(16):
            out |= ((x >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b)
        return out
    y, x = np.divmod(np.arange(h * w), w)
    order = np.argsort(spread(x) | (spread(y) << np.uint64(1)), kind="stable")
    order.flags.writeable = False
    return order


def _stratified(n_texels: int, spp: int, rng) -> np.ndarray:
    """(n_texels, spp, 2) jitter in [0, 1)², one sample per cell of a √spp grid
    (random in the cell; plain random when spp is not a square)."""
    k = int(round(np.sqrt(spp)))
    u = rng.random((n_texels, spp, 2))
    if k * k == spp:
        cy, cx = np.divmod(np.arange(spp), k)
        u = (u + np.stack([cx, cy], -1)) / k
    return u


def _wrap(p):
    """Move a point into the central tile (x, y in [0, 1)); z unchanged."""
    import drjit as dr
    import mitsuba as mi
    return mi.Point3f(p.x - dr.floor(p.x), p.y - dr.floor(p.y), p.z)


def _rgb(x) -> np.ndarray:
    """(n, 3) float32 numpy copy of a width-n Dr.Jit colour."""
    return np.asarray(x.numpy(), np.float32).reshape(3, -1).T


def crossings(d) -> int:
    """Tile crossings that rays of directions d (..., 3) need to cross the layer
    0 ≤ z ≤ TOP of the periodic surface: each step of :func:`_trace_periodic` moves a ray
    0.999 tile widths along its larger horizontal axis, so a direction of slope
    s = max(|d_x|, |d_y|) / |d_z| crosses the layer in ⌈TOP · s / 0.999⌉ steps; one more for
    the origins that the edge nudges move (2 up to θ = 78° at any azimuth, 14 at 89°; at most
    :data:`MAX_CROSSINGS`)."""
    d = np.asarray(d, np.float64).reshape(-1, 3)
    slope = np.max(np.abs(d[:, :2]), axis=1) / np.maximum(np.abs(d[:, 2]), 1e-12)
    return int(min(MAX_CROSSINGS, max(1.0, np.ceil(TOP * slope.max() / 0.999)) + 1))


def _segments(o, d):
    """(wrapped origin, segment length, whether it ends at TOP) of the next step of a ray
    (o, d) across the periodic surface: to the top of the layer or 0.999 tile widths along its
    larger horizontal axis, whichever is nearer, so that a ray starting in the central tile
    stays within the 3 × 3 patch."""
    import drjit as dr
    o = _wrap(o)
    lat = dr.maximum(dr.maximum(dr.abs(d.x), dr.abs(d.y)), 1e-6)
    t_side = 0.999 / lat
    t_top = dr.select(d.z > 0, (TOP - o.z) / dr.maximum(d.z, 1e-6), dr.inf)
    return o, dr.minimum(t_side, t_top), (d.z > 0) & (t_top <= t_side)


def _occluded_periodic(scene, o, d, active, steps: int):
    """Whether the shadow ray (o, d), d.z > 0, meets the periodic surface before it
    leaves the layer through z = TOP, wrapping as :func:`_trace_periodic` does for at most
    `steps` tile crossings (:func:`crossings`). Returns Bool."""
    import drjit as dr
    import mitsuba as mi
    occluded = mi.Bool(False)
    for _ in range(steps):
        if not dr.any(active):
            break
        o, tmax, top = _segments(o, d)
        occluded |= active & scene.ray_test(mi.Ray3f(mi.Ray3f(o, d), tmax), active)   # masked lanes may say True
        active = active & ~occluded & ~top
        o = o + d * tmax
        dr.eval(occluded, active, o)
    return occluded


def _trace_periodic(scene, o, d, active, steps: int = WRAP_STEPS):
    """First hit of the ray (o, d) on the periodic surface, wrapping into the central
    tile whenever the ray would leave the 3 × 3 patch, for at most `steps` tile
    crossings. Returns (si, hit)."""
    import drjit as dr
    import mitsuba as mi

    hit = mi.Bool(False)
    si = dr.zeros(mi.SurfaceInteraction3f, dr.width(o))
    for _ in range(steps):
        if not dr.any(active & ~hit):
            break
        o, tmax, top = _segments(o, d)
        s = scene.ray_intersect(mi.Ray3f(mi.Ray3f(o, d), tmax), active & ~hit)   # (o, d, x) would set the time
        new = active & ~hit & s.is_valid()
        si = dr.select(new, s, si)
        hit = hit | new
        active = active & ~top                # continue from the side exit unless it left through the top
        o = o + d * tmax
        dr.eval(si, hit, o, active)
    return si, hit


def _bounce(scene, si, active, rng):
    """Sample the BSDF at `si` (three uniform numbers per lane from `rng`) and trace the
    periodic surface: (next si, hit, BSDF weight, ok), ok = a sample above the
    geometric surface."""
    import drjit as dr
    import mitsuba as mi

    u = rng.random((3, dr.width(si.p))).astype(np.float32)
    bs, wgt = si.bsdf().sample(mi.BSDFContext(), si, mi.Float(u[0]), mi.Point2f(mi.Float(u[1]), mi.Float(u[2])),
                               active)
    d = si.to_world(bs.wo)
    ok = active & (bs.pdf > 0) & (dr.dot(si.n, d) > 0)
    si2, hit = _trace_periodic(scene, _wrap(si.p) + si.n * EPS, d, ok)
    return si2, hit, wgt, ok


def _primary(scene, view_dir, h: int, w: int, spp: int, rng):
    """Hit points of the rectified rays of one view, Morton texel order, `spp`
    consecutive samples per texel. Returns (si, valid) of width H·W·spp."""
    import drjit as dr
    import mitsuba as mi

    order = morton_order(h, w)
    y, x = np.divmod(order, w)
    jit = _stratified(len(order), spp, rng)
    px = ((x[:, None] + jit[..., 0]) / w).ravel()
    py = ((y[:, None] + jit[..., 1]) / h).ravel()
    wv = mi.Vector3f(dr.opaque(mi.Float, float(view_dir[0])), dr.opaque(mi.Float, float(view_dir[1])),
                     dr.opaque(mi.Float, float(view_dir[2])))
    t = TOP / wv.z
    o = _wrap(mi.Point3f(mi.Float(px) + wv.x * t, mi.Float(py) + wv.y * t, TOP))
    d = -wv
    steps = crossings(view_dir)                # a grazing ray crosses tiles before it reaches z = 0
    si, hit = _trace_periodic(scene, o, d, mi.Bool(True), steps)
    for k in range(3):                        # about 1e-5 of rays slip through shared edges
        miss = ~hit
        if not dr.any(miss):
            break
        nudge = 1e-5 * (k + 1)
        s2, h2 = _trace_periodic(scene, o + mi.Vector3f(nudge, 0.7 * nudge, 0), d, miss, steps)
        si, hit = dr.select(miss, s2, si), hit | h2
    dr.eval(si, hit)
    return si, hit


def _direct_all_lights(scene, si, valid, lights, weight=None):
    """Σ over the samples of f·cos·V for every light: (Lt, n, 3) float32 numpy,
    lanes light-major. `weight` (Spectrum, width n) multiplies each sample."""
    import drjit as dr
    import mitsuba as mi

    n = dr.width(si.p)
    lt = len(lights)
    per = max(1, MAX_LANES // max(n, 1))
    out = np.empty((lt, n, 3), np.float32)
    ctx = mi.BSDFContext()
    dr.eval(si, valid)
    for a in range(0, lt, per):
        b = min(lt, a + per)
        m = b - a
        lane = dr.arange(mi.UInt32, m * n)
        src = lane % n
        li = lane // n
        s = dr.gather(mi.SurfaceInteraction3f, si, src)
        ok = dr.gather(mi.Bool, valid, src)
        ld = mi.Vector3f(dr.gather(mi.Float, mi.Float(lights[a:b, 0]), li),
                         dr.gather(mi.Float, mi.Float(lights[a:b, 1]), li),
                         dr.gather(mi.Float, mi.Float(lights[a:b, 2]), li))
        ok &= dr.dot(s.n, ld) > 0                 # geometric normal must face the light
        o = _wrap(s.p) + s.n * EPS
        ok &= ~_occluded_periodic(scene, o, ld, ok, crossings(lights[a:b]))
        bsdf = s.bsdf()
        val = bsdf.eval(ctx, s, s.to_local(ld), ok)
        if weight is not None:
            val *= dr.gather(mi.Spectrum, weight, src)
        val = dr.select(ok, val, 0.0)
        out[a:b] = _rgb(val).reshape(m, n, 3)
    return out


def split_halves(spp: int) -> np.ndarray:
    """(spp,) bool: one half of a texel's samples, the black cells of a checkerboard over
    the √spp × √spp strata of :func:`_stratified` (every other sample where spp is not a
    square), so that each half covers the whole texel."""
    k = int(round(np.sqrt(spp)))
    if k * k == spp:
        cy, cx = np.divmod(np.arange(spp), k)
        return (cy + cx) % 2 == 0
    return np.arange(spp) % 2 == 0


def split_noise(samples: np.ndarray) -> float:
    r"""Estimated noise energy of the per-texel means of `samples` (..., spp, 3), spp ≥ 2:
    Σ E[(x̄ − E x̄)²] over every mean x̄, from the means a, b of the two halves of
    :func:`split_halves` (n_a, n_b samples), whose difference has the variance
    σ² (1/n_a + 1/n_b) where x̄ has σ² / spp:

    .. math::  \hat E = \sum (a - b)^2 \, n_a n_b / \mathrm{spp}^2 .

    Measured against two renders with different sampling seeds (64² texels, 64 spp, six
    views from 0° to 75°): within 1–10 % (relative RMS) on the leather and within 3 % on
    the cloth; at 16 spp it reads 5–20 % high (aliasing of sub-texel detail into the
    halves' difference)."""
    black = split_halves(samples.shape[-2])
    na, nb = int(black.sum()), int((~black).sum())
    d = samples[..., black, :].mean(axis=-2, dtype=np.float64) - samples[..., ~black, :].mean(axis=-2, dtype=np.float64)
    return float(np.vdot(d.ravel(), d.ravel())) * na * nb / (na + nb) ** 2


def render_view(ss: SynthScene, view_dir, light_dirs, res: int = 64, spp: int = 4, seed: int = 0,
                bounce: bool = True, noise: bool = False):
    """(Lt, H, W, 3) float32: the rectified images of one view under every light; with
    `noise`, (images, the estimated noise energy of these values, :func:`split_noise`:
    0 for a flat material, which has no sampling noise, None at 1 spp).

    view_dir: (3,) unit vector, local frame; light_dirs: (Lt, 3) unit vectors with z > 0.
    Deterministic for (seed, view_dir).
    """
    import drjit as dr

    view_dir = np.asarray(view_dir, np.float64)
    lights = np.asarray(light_dirs, np.float32).reshape(-1, 3)
    h = w = int(res)
    key = np.frombuffer(np.round(view_dir, 6).astype(np.float64).tobytes(), np.uint32)
    rng = np.random.default_rng([seed, *key.tolist()])
    spp = 1 if ss.material.flat else spp
    si, valid = _primary(ss.scene, view_dir, h, w, spp, rng)
    acc = _direct_all_lights(ss.scene, si, valid, lights)
    if bounce and not ss.material.flat:
        si2, hit, wgt, _ = _bounce(ss.scene, si, valid, rng)
        wgt = dr.select(hit, wgt, 0.0)
        dr.eval(si2, hit, wgt)
        acc += _direct_all_lights(ss.scene, si2, hit, lights, weight=wgt)
    samples = acc.reshape(len(lights), h * w, spp, 3)
    img = samples.mean(axis=2)
    out = np.empty_like(img)
    out[:, morton_order(h, w)] = img
    out = out.reshape(len(lights), h, w, 3)
    if not noise:
        return out
    return out, (0.0 if ss.material.flat else split_noise(samples) if spp >= 2 else None)


def render_furnace(ss: SynthScene, view_dir, res: int = 32, spp: int = 16, seed: int = 0) -> np.ndarray:
    """(H, W, 3): rectified radiance of the material under a uniform environment of
    radiance 1, with up to two scattering events (direct + one bounce). For an
    energy-conserving material built with ``white=True`` no texel exceeds 1."""
    import drjit as dr
    import mitsuba as mi

    h = w = int(res)
    rng = np.random.default_rng([seed, 7])
    si, valid = _primary(ss.scene, np.asarray(view_dir, np.float64), h, w, spp, rng)
    total = mi.Spectrum(0.0)
    throughput = dr.select(valid, mi.Spectrum(1.0), 0.0)
    alive = mi.Bool(valid)
    for _ in range(2):
        si, hit, wgt, alive = _bounce(ss.scene, si, alive, rng)
        throughput = dr.select(alive, throughput * wgt, 0.0)
        total += dr.select(alive & ~hit, throughput, 0.0)      # escaped: sees the unit sky
        alive = alive & hit
        dr.eval(si, alive, throughput, total)
    img = _rgb(total).reshape(h * w, spp, 3).mean(axis=1)
    out = np.empty_like(img)
    out[morton_order(h, w)] = img
    return out.reshape(h, w, 3)


def render_btf(material: Material | str, view_dirs, light_dirs, res: int = 64, spp: int = 4, seed: int = 0,
               mesh_res: int = 128, out=None, progress: bool = False, geometry_seed: int = 0,
               noise_out=None) -> np.ndarray:
    """(V, Lt, H, W, 3) float32 rectified BTF of a sample material at any directions.

    `seed` drives the sampling (texel jitter, bounce directions); `geometry_seed` the
    microgeometry (its noise), so two seeds compare sampling noise of one material.
    `out`: optional preallocated (e.g. memory-mapped) array to fill view by view.
    `noise_out`: optional (V,) float64 array to fill with each view's estimated noise
    energy (:func:`render_view` with `noise`; NaN at 1 spp).
    """
    from tqdm import tqdm

    ss = build_scene(material, mesh_res, geometry_seed)
    view_dirs = np.asarray(view_dirs, np.float64).reshape(-1, 3)
    light_dirs = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    if out is None:
        out = np.empty((len(view_dirs), len(light_dirs), res, res, 3), np.float32)
    for v in tqdm(range(len(view_dirs)), desc=f"synth {ss.material.name}", unit="view", disable=not progress):
        if noise_out is None:
            out[v] = render_view(ss, view_dirs[v], light_dirs, res, spp, seed)
        else:
            out[v], e = render_view(ss, view_dirs[v], light_dirs, res, spp, seed, noise=True)
            noise_out[v] = np.nan if e is None else e
    return out


def render_pairs(material: Material | str, view_dirs, light_dirs, res: int = 64, spp: int = 4, seed: int = 0,
                 mesh_res: int = 128, geometry_seed: int = 0) -> np.ndarray:
    """(P, H, W, 3) ground truth at P arbitrary (view, light) pairs (grouped by view);
    seeds as in :func:`render_btf`."""
    ss = build_scene(material, mesh_res, geometry_seed)
    view_dirs = np.asarray(view_dirs, np.float64).reshape(-1, 3)
    light_dirs = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    out = np.empty((len(view_dirs), res, res, 3), np.float32)
    keys = [tuple(np.round(v, 9)) for v in view_dirs]
    for key in dict.fromkeys(keys):
        idx = [i for i, k in enumerate(keys) if k == key]
        out[idx] = render_view(ss, view_dirs[idx[0]], light_dirs[idx], res, spp, seed)
    return out


def synth_raw(name: str, path, res: int = 64, spp: int = 4, seed: int = 0, sampling_name: str = "ubo2003",
              mesh_res: int = 128, progress: bool = True, geometry_seed: int = 0, store: str = "zarr",
              compression: str = "none"):
    """Render sample material `name` at a built-in sampling into a raw BTF folder
    (`seed`: sampling, `geometry_seed`: microgeometry, as in :func:`render_btf`; `store`,
    `compression`: as :class:`~mi_btf.raw.RawWriter`)."""
    import drjit as dr
    from .. import sampling
    from ..raw import RawWriter

    dirs = sampling.directions(sampling_name)
    meta = {"source": {"kind": "mi-btf synth", "material": name, "res": res, "spp": spp, "seed": seed,
                       "geometry_seed": geometry_seed, "mesh_res": mesh_res}, "material": name}
    t0 = time.perf_counter()
    energy = np.zeros(len(dirs))
    with RawWriter(path, dirs, dirs, res, res, meta, store=store, compression=compression) as wr:
        render_btf(name, dirs, dirs, res, spp, seed, mesh_res, out=wr.values, progress=progress,
                   geometry_seed=geometry_seed, noise_out=energy)
        if np.isfinite(energy).all():                 # no estimate at 1 spp: the field is left out
            wr.meta["noise"] = {"estimator": "split", "energy": energy.tolist()}
    dr.sync_thread()
    return time.perf_counter() - t0
