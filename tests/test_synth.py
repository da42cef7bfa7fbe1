import numpy as np
import pytest

from mi_btf import raw as rawm
from mi_btf import sampling
from mi_btf.synth import MATERIALS
from mi_btf.synth import render as R


def test_lambert_is_analytic(variant, ubo):
    """Flat albedo-0.5 plane: every texel equals 0.5/π · cos θ_light (1 % bound)."""
    ss = R.build_scene("lambert")
    ref = 0.5 / np.pi * ubo[:, 2]
    for v in (0, 33, 80):
        img = R.render_view(ss, ubo[v], ubo, res=8, spp=4)
        rel = img / ref[:, None, None, None] - 1
        assert np.abs(rel).max() < 0.01


@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_white_furnace_conserves_energy(variant, ubo, name):
    """White version under a unit sky: no texel exceeds 1; diffuse ones lose little."""
    ss = R.build_scene(name, mesh_res=64, white=True)
    for v in (0, 45, 80):
        img = R.render_furnace(ss, ubo[v], res=12, spp=16)
        assert img.max() <= 1 + 1e-5
        assert img.min() >= 0
        if "ggx" not in MATERIALS[name].summary.lower():   # two bounces of a white diffuse surface
            assert img.mean() > 0.85


def test_cloth_is_anisotropic(variant):
    """Rotating the light by 90° in azimuth changes the cloth image; it does not for lambert."""
    view = sampling.angles_to_dirs(np.array([0.0]), np.array([0.0]))[0]
    lights = sampling.angles_to_dirs(np.array([60.0, 60.0]), np.array([0.0, 90.0]))
    cloth = R.render_view(R.build_scene("cloth", 64), view, lights, res=16, spp=4)
    flat = R.render_view(R.build_scene("lambert"), view, lights, res=16, spp=4)
    d_cloth = np.abs(cloth[0] - cloth[1]).mean() / cloth.mean()
    d_flat = np.abs(flat[0] - flat[1]).max() / flat.mean()
    assert d_cloth > 0.2
    assert d_flat < 1e-5


def test_deterministic_for_a_seed(variant, ubo):
    ss = R.build_scene("stone", 64)
    a = R.render_view(ss, ubo[30], ubo[::10], res=8, spp=4, seed=3)
    b = R.render_view(ss, ubo[30], ubo[::10], res=8, spp=4, seed=3)
    c = R.render_view(ss, ubo[30], ubo[::10], res=8, spp=4, seed=4)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_a_view_given_in_float32_or_float64_samples_alike(variant, ubo):
    """The sampling noise is keyed by the view rounded to 6 decimals, so a direction read as
    float32 (a raw's directions) renders exactly as the float64 one it came from, here one
    whose float32 rounding crosses a 7th-decimal boundary."""
    a, b = 0.12345675, 0.2
    v64 = np.array([a, b, np.sqrt(1 - a * a - b * b)])
    v32 = v64.astype(np.float32)
    assert np.round(v32.astype(np.float64), 7)[0] != np.round(v64, 7)[0]
    ss = R.build_scene("stone", 32)
    one = R.render_view(ss, v64, ubo[[3, 40]], res=6, spp=4)
    assert np.array_equal(one, R.render_view(ss, v32, ubo[[3, 40]], res=6, spp=4))


def test_synth_raw_file(cloth_raw, ubo):
    raw = rawm.open_raw(cloth_raw)
    assert raw.shape == (81, 81, 16, 16)
    assert raw.meta["material"] == "cloth"
    # the provenance that compress copies into the packed file (conftest's call)
    assert raw.meta["source"] == {"kind": "mi-btf synth", "material": "cloth", "res": 16, "spp": 4, "seed": 1,
                                  "geometry_seed": 0, "mesh_res": 64}
    assert np.isfinite(raw.array()).all() and raw.array().min() >= 0
    # the measured convention: the light's cos factor is in the data, so grazing light is darker
    assert raw.array()[0, 80].mean() < raw.array()[0, 0].mean()


def test_pairs_match_views(variant, ubo):
    """Ground truth at arbitrary pairs equals the per-view renderer at the same directions,
    and by default at the sampling of `mi-btf synth` (so that a default ground truth and a
    default raw compare like with like)."""
    from mi_btf.cli import build_parser
    cli = build_parser().parse_args(["synth", "cloth"])
    vs, ls = ubo[[5, 60, 5, 33]], ubo[[7, 7, 70, 50]]          # views in two groups, interleaved
    gt = R.render_pairs("cloth", vs, ls, res=8)
    ss = R.build_scene("cloth", cli.mesh_res, cli.geometry_seed)
    for i, (v, l) in enumerate(zip([5, 60, 5, 33], [7, 7, 70, 50])):
        ref = R.render_view(ss, ubo[v], ubo[[l]], res=8, spp=cli.spp)[0]       # its default seed: synth's
        assert np.array_equal(gt[i], ref), (v, l)
    assert not np.allclose(gt[0], gt[1], rtol=0.05)               # the views differ: a real check


def test_synth_cli_list(capsys):
    from mi_btf.cli import main
    assert main(["synth", "--list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in MATERIALS)


def test_interpolation_error_between_measured_directions(variant, cloth_raw):
    """Ground truth at directions between the measured ones against the Hatka–Haindl
    interpolation of the raw BTF: exact (up to render noise) at measured pairs, a bounded
    error in between, and larger in between than at measured pairs."""
    from mi_btf.decode import decode_raw
    from mi_btf.interp import triangulate

    raw = rawm.open_raw(cloth_raw)
    vt, lt = triangulate(raw.view_dirs), triangulate(raw.light_dirs)
    h = w = 16
    y, x = np.mgrid[0:h, 0:w]
    uv = np.stack([(x.ravel() + 0.5) / w, (y.ravel() + 0.5) / h], 1)

    def err(v_deg, l_deg):
        v = sampling.angles_to_dirs(np.array([v_deg[0]]), np.array([v_deg[1]]))
        l = sampling.angles_to_dirs(np.array([l_deg[0]]), np.array([l_deg[1]]))
        gt = R.render_pairs("cloth", v, l, res=16, spp=4, seed=1, mesh_res=64)[0].reshape(-1, 3)
        ip = decode_raw(raw, vt, lt, uv, np.repeat(v, len(uv), 0), np.repeat(l, len(uv), 0))
        return np.sqrt(np.mean((ip - gt) ** 2)) / np.sqrt(np.mean(gt ** 2))

    measured = err((30, 60), (45, 200))              # both in the UBO2003 set
    between = np.mean([err((22, 37), (52, 190)), err((38, 100), (37, 10)), err((52, 280), (20, 77))])
    assert measured < 1e-5                           # same seed, same samples: the raw value itself
    assert 0.02 < between < 0.5
    print(f"relative RMSE of interpolation: measured {measured:.2e}, between {between:.3f}")


#: internal repeats per tile of the patterned samples (cloth: a 4-yarn weave, 8 yarns;
#: embossed: 4 diamonds), where a wrap must look exactly like the same phase inside
REPEATS = {"cloth": 2, "embossed": 4}


@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_every_material_tiles_exactly(variant, name):
    """The difference across the tile wrap (last column to first, last row to first) lies
    within the interior differences; for a patterned sample it equals the difference at the
    same phase inside the tile (the cloth used to have a dark last column: 0.566 of the mean
    against 0.73 at the same weave gap inside)."""
    res = 32
    pairs = sampling.angles_to_dirs(np.array([0.0, 40.0, 0.0, 30.0]), np.array([0.0, 30.0, 0.0, 200.0]))
    ss = R.build_scene(name, 96)
    for view, light in ((pairs[0], pairs[2:3]), (pairs[1], pairs[3:4])):
        img = R.render_view(ss, view, light, res=res, spp=64)[0].mean(-1)
        img = img / img.mean()
        for prof in (img.mean(0), img.mean(1)):                     # columns, rows
            d = np.abs(np.diff(prof))
            wrap = abs(prof[-1] - prof[0])
            assert wrap <= d.max() + 1e-6, (name, wrap, d.max())
            if name in REPEATS:
                k = res // REPEATS[name]
                assert abs(wrap - abs(prof[k - 1] - prof[k])) < 0.06, (name, wrap, prof[k - 1:k + 1])


def test_sampling_seed_keeps_the_geometry(variant):
    """--seed changes only the sampling noise, --geometry-seed the material: two sampling
    seeds differ by far less than two geometries."""
    d = sampling.directions("ubo2003")[[0, 40]]
    base = R.render_btf("stone", d[:1], d, res=16, spp=64, seed=0, mesh_res=64)
    other = R.render_btf("stone", d[:1], d, res=16, spp=64, seed=1, mesh_res=64)
    geom = R.render_btf("stone", d[:1], d, res=16, spp=64, seed=0, mesh_res=64, geometry_seed=1)
    again = R.render_btf("stone", d[:1], d, res=16, spp=64, seed=0, mesh_res=64)
    rel = lambda a, b: np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(b ** 2))
    assert np.array_equal(base, again)
    assert 0 < rel(other, base) < 0.5 * rel(geom, base), (rel(other, base), rel(geom, base))


def _wrapped_hits(si, hit):
    """(n, 3) hit points and (n,) hit flags as numpy."""
    return np.asarray(si.p.numpy()).reshape(3, -1).T, np.asarray(hit.numpy())


@pytest.mark.parametrize("name", ["cloth", "stone", "embossed"])
def test_periodic_trace_equals_a_trace_through_a_large_patch(variant, name):
    """Grazing rays (θ 60–86°, any azimuth) from the top of the central tile: the wrapping
    tracer on the 3 × 3 patch finds, modulo the tile, the same first hit as a plain trace
    through an 11 × 11 patch of the same tile, for every ray whose reference hit lies within
    4.9 tiles (the wrapper's reach is WRAP_STEPS steps of just under one tile)."""
    import mitsuba as mi

    n, rng = 20000, np.random.default_rng(1)
    th, ph = np.radians(rng.uniform(60, 86, n)), rng.uniform(0, 2 * np.pi, n)
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)], 1)
    xy = rng.random((n, 2))
    o = mi.Point3f(mi.Float(xy[:, 0]), mi.Float(xy[:, 1]), mi.Float(np.full(n, R.TOP)))
    dv = mi.Vector3f(*(mi.Float(d[:, k]) for k in range(3)))
    scene = R.build_scene(name, 32).scene
    p, hit = _wrapped_hits(*R._trace_periodic(scene, o, dv, mi.Bool(True)))
    big = mi.load_dict({"type": "scene", "tile": R.microgeometry_mesh(name, 32, copies=5)})
    ref = big.ray_intersect(mi.Ray3f(o, dv))
    rp, rhit = _wrapped_hits(ref, ref.is_valid())
    reach = rhit & (np.abs(rp[:, :2] - xy).max(1) < 4.9)
    assert reach.mean() > 0.99 and np.abs(rp[reach, :2] - xy[reach]).max(1).max() > 2   # grazing far
    assert hit[reach].all(), int((~hit[reach]).sum())
    dp = rp - p
    dp[:, :2] -= np.round(dp[:, :2])
    assert np.abs(dp[reach]).max() < 2e-5
    # rays leaving those hits upwards (as bounces do), 60-88° from the zenith: the same first
    # hit, and none where the reference escapes above the patch
    start = (rp + np.asarray(ref.n.numpy()).reshape(3, -1).T * R.EPS)[reach]
    start[:, :2] -= np.floor(start[:, :2])
    m = len(start)
    th, ph = np.radians(rng.uniform(60, 88, m)), rng.uniform(0, 2 * np.pi, m)
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    o = mi.Point3f(*(mi.Float(start[:, k]) for k in range(3)))
    dv = mi.Vector3f(*(mi.Float(d[:, k]) for k in range(3)))
    p, hit = _wrapped_hits(*R._trace_periodic(scene, o, dv, mi.Bool(True)))
    up = big.ray_intersect(mi.Ray3f(o, dv))
    rp, rhit = _wrapped_hits(up, up.is_valid())
    near = rhit & (np.abs(rp[:, :2] - start[:, :2]).max(1) < 4.9)
    assert 0.05 < near.mean() < 0.95 and not (rhit & ~near).any()          # some hit, some escape
    assert hit[near].all() and not hit[~rhit].any(), (int((~hit[near]).sum()), int(hit[~rhit].sum()))
    dp = rp - p
    dp[:, :2] -= np.round(dp[:, :2])
    assert np.abs(dp[near]).max() < 2e-5


def _rectified_rays(v, h, w, spp):
    """The origins (Point3f, at TOP in the central tile) and direction (Vector3f) of
    `_primary`'s rays for view v (the module docstring's rays, float32)."""
    import mitsuba as mi
    y, x = np.divmod(R.morton_order(h, w), w)
    jit = R._stratified(h * w, spp, np.random.default_rng(0))
    px, py = ((x[:, None] + jit[..., 0]) / w).ravel(), ((y[:, None] + jit[..., 1]) / h).ravel()
    wv = mi.Vector3f(*(float(c) for c in v))
    t = R.TOP / wv.z
    return R._wrap(mi.Point3f(mi.Float(px) + wv.x * t, mi.Float(py) + wv.y * t, R.TOP)), wv


def _direction(theta, phi):
    """(3,) float64 unit vector at inclination θ (degrees) and azimuth φ (radians)."""
    t = np.radians(theta)
    return np.array([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)])


@pytest.mark.parametrize("name", ["cloth", "stone", "embossed"])
def test_grazing_primary_and_shadow_rays_see_the_endless_surface(variant, name):
    """Views and lights beyond the measured rings (views 80–88°, lights 85–89°, where a ray
    crosses up to 13 tiles of the layer under TOP), against a plain trace through a 17 × 17
    patch of the tile (wide enough for every ray below the samples' highest point):
    `_primary` on the 3 × 3 patch hits every ray, at the same point modulo the tile (the
    primary rays used to stop at the 3 × 3 patch's border: 23 % missed at 82°, all from 86°),
    and the periodic shadow test agrees with a plain shadow ray through the large patch,
    including where only a tile beyond the 3 × 3 patch casts the shadow."""
    import mitsuba as mi

    h = w = 24
    spp = 4
    scene = R.build_scene(name, 32).scene
    big = mi.load_dict({"type": "scene", "tile": R.microgeometry_mesh(name, 32, copies=8)})
    for tv, phv in ((80, 0.3), (84, 1.9), (86, 2.6), (88, 4.2)):
        v = _direction(tv, phv)
        org, wv = _rectified_rays(v, h, w, spp)
        ref = big.ray_intersect(mi.Ray3f(org, -wv))
        rp, rhit = _wrapped_hits(ref, ref.is_valid())
        p, ok = _wrapped_hits(*R._primary(scene, v, h, w, spp, np.random.default_rng(0)))
        assert ok.all() and rhit.mean() > 0.9999, (tv, int((~ok).sum()), float(rhit.mean()))
        dp = rp - p
        dp[:, :2] -= np.round(dp[:, :2])
        assert (np.abs(dp).max(1) < 2e-5)[rhit].mean() > 0.9999, tv         # edge slips aside
    # shadow rays towards grazing lights from the points a 45° view sees (low ones too)
    org, wv = _rectified_rays(_direction(45, 1.0), h, w, spp)
    ref = big.ray_intersect(mi.Ray3f(org, -wv))
    rp, rhit = _wrapped_hits(ref, ref.is_valid())
    n = np.asarray(ref.n.numpy()).reshape(3, -1).T
    start = rp + n * R.EPS
    start[:, :2] -= np.floor(start[:, :2])
    o = mi.Point3f(*(mi.Float(start[:, k]) for k in range(3)))
    shadowed = beyond = 0
    for tl, phl in ((85, 4.0), (88.5, 1.0), (89, 1.0), (89, 3.0)):
        ld = _direction(tl, phl)
        lit = rhit & (n @ ld > 0)
        dl = mi.Vector3f(*(float(c) for c in ld))
        got = np.asarray(R._occluded_periodic(scene, o, dl, mi.Bool(lit), R.crossings(ld)).numpy())
        ray = mi.Ray3f(mi.Ray3f(o, dl), (R.TOP - o.z) / dl.z)
        want = np.asarray(big.ray_test(ray, mi.Bool(lit)).numpy()) & lit
        assert (got == want)[lit].mean() > 0.9999, (tl, int((got != want)[lit].sum()))
        assert not got[~lit].any()
        shadowed += int(want.sum())
        beyond += int((want & ~np.asarray(scene.ray_test(ray, mi.Bool(lit)).numpy())).sum())   # before: lit
    assert shadowed > 1000, shadowed                              # the comparison saw shadows
    if name == "stone":            # the tallest sample (0.13 tile widths): some cast from beyond 3 × 3
        assert beyond > 0, beyond


def test_lambert_is_analytic_at_grazing_views(variant, ubo):
    """The flat Lambertian plane seen from beyond the measured rings (80–89.9°): every
    texel equals its value seen head-on (a Lambertian's radiance does not depend on the
    view), where the rays that left the 3 × 3 patch used to give 0 from 86° on."""
    ss = R.build_scene("lambert")
    head_on = R.render_view(ss, ubo[0], ubo[::9], res=8, spp=4)
    for tv in (80, 85, 88, 89.9):
        t = np.radians(tv)
        img = R.render_view(ss, np.array([np.sin(t) * 0.6, np.sin(t) * 0.8, np.cos(t)]), ubo[::9], res=8, spp=4)
        np.testing.assert_allclose(img, head_on, rtol=1e-5, atol=1e-7)


def test_primary_rays_that_slip_through_an_edge_are_retried(variant, ubo):
    """About one rectified ray in a million passes between two triangles of the watertight
    mesh; `_primary` retries those a hair's breadth aside. Every ray then hits, each hit lies
    on its ray (within the nudge), and rays that hit at once keep their first hit."""
    import mitsuba as mi

    ss = R.build_scene("embossed", 128)
    h = w = 128
    spp, missed = 16, 0
    for v in ubo[::4]:
        org, wv = _rectified_rays(v, h, w, spp)
        first = ss.scene.ray_intersect(mi.Ray3f(org, -wv))
        p0, ok0 = _wrapped_hits(first, first.is_valid())
        o = np.asarray(org.numpy()).reshape(3, -1).T[:, :2]
        si, valid = R._primary(ss.scene, v, h, w, spp, np.random.default_rng(0))
        p, ok = _wrapped_hits(si, valid)
        assert ok.all(), int((~ok).sum())
        assert np.array_equal(p[ok0], p0[ok0])
        rel = np.concatenate([o, np.full((len(o), 1), R.TOP)], 1) - p
        off = rel - np.outer(rel @ v, v)                                 # distance from the ray
        assert np.linalg.norm(off, axis=1).max() < 1e-4
        missed += int((~ok0).sum())
    assert missed > 0, "no ray slipped through: the retry went untested"


@pytest.mark.parametrize("name", ["cloth", "stone", "leather"])
def test_stored_values_integrate_to_the_white_furnace(variant, name):
    """Integrated over every light direction, the stored value of the white material is the
    radiance under a unit sky: ∫ L(ω_v; ω_l) dω_l (a stratified 24 × 24 quadrature of the
    hemisphere) equals the independent path-traced furnace (direct + one bounce) within
    2 %. The direct term alone falls short by 7–17 %: the one bounce is in the default."""
    n = 24
    u = (np.arange(n) + 0.5) / n
    z, ph = (a.ravel() for a in np.meshgrid(u, 2 * np.pi * u))
    lights = np.stack([np.sqrt(1 - z * z) * np.cos(ph), np.sqrt(1 - z * z) * np.sin(ph), z], 1)
    ss = R.build_scene(name, 64, white=True)
    for th in (0.0, 60.0):
        v = np.array([np.sin(np.radians(th)), 0.0, np.cos(np.radians(th))])
        integral = lambda img: img.mean(axis=(1, 2, 3)).sum() * 2 * np.pi / len(lights)
        full = integral(R.render_view(ss, v, lights, res=8, spp=16))
        direct = integral(R.render_view(ss, v, lights, res=8, spp=16, bounce=False))
        furnace = R.render_furnace(ss, v, res=8, spp=256).mean()
        assert abs(full / furnace - 1) < 0.02, (name, th, full, furnace)
        assert 1 - direct / furnace > 0.05, (name, th, direct, furnace)


def test_lanes_marked_invalid_give_zero(variant, ubo):
    """`_direct_all_lights` zeroes every lane its mask marks invalid, even where the
    interaction holds a real hit, and leaves the others as they are."""
    import mitsuba as mi

    ss = R.build_scene("stone", 32)
    si, valid = R._primary(ss.scene, ubo[0], 8, 8, 1, np.random.default_rng(0))
    mask = np.arange(64) % 3 != 0
    full = R._direct_all_lights(ss.scene, si, valid, ubo[[0, 40]].astype(np.float32))
    part = R._direct_all_lights(ss.scene, si, valid & mi.Bool(mask), ubo[[0, 40]].astype(np.float32))
    assert (full[:, ~mask].sum(-1) > 0).mean() > 0.9 and not part[:, ~mask].any()
    assert np.array_equal(part[:, mask], full[:, mask])


def test_lights_in_several_batches_give_the_same_image(variant, ubo, monkeypatch):
    """Lights are batched so that no batch exceeds MAX_LANES lanes: batches of 3, 3 and 2
    lights give exactly the image of one batch."""
    ss = R.build_scene("stone", 32)
    lights = ubo[::10][:8]                                       # 8 lights: batches of 3, 3, 2
    one = R.render_view(ss, ubo[30], lights, res=8, spp=4)
    monkeypatch.setattr(R, "MAX_LANES", 3 * 8 * 8 * 4 + 5)
    assert np.array_equal(R.render_view(ss, ubo[30], lights, res=8, spp=4), one)


def test_stratified_jitter_puts_one_sample_in_every_cell():
    """spp = k²: each texel's samples fall one in each cell of the k × k grid; any other
    spp: plain uniform samples in [0, 1)²."""
    u = R._stratified(500, 16, np.random.default_rng(0))
    assert u.shape == (500, 16, 2) and u.min() >= 0 and u.max() < 1
    cells = np.floor(u[..., 1] * 4) * 4 + np.floor(u[..., 0] * 4)
    assert (np.sort(cells, axis=1) == np.arange(16)).all()
    u = R._stratified(4000, 5, np.random.default_rng(0))
    assert u.shape == (4000, 5, 2) and u.min() >= 0 and u.max() < 1
    assert abs(u.mean() - 0.5) < 0.01 and abs(u.var() - 1 / 12) < 0.002


@pytest.mark.parametrize("h, w", [(8, 8), (16, 16), (6, 10)])
def test_morton_order_visits_squares_one_after_another(h, w):
    """A permutation of the texels, read-only; on a 2^n grid every run of 4^j consecutive
    texels (aligned) is a 2^j × 2^j square, and the first four are the top-left 2 × 2."""
    order = R.morton_order(h, w)
    assert np.array_equal(np.sort(order), np.arange(h * w)) and not order.flags.writeable
    y, x = np.divmod(order, w)
    assert set(zip(y[:4], x[:4])) == {(0, 0), (0, 1), (1, 0), (1, 1)}
    if h == w and h & (h - 1) == 0:
        for j in range(1, int(np.log2(h)) + 1):
            sy, sx = y.reshape(-1, 4 ** j), x.reshape(-1, 4 ** j)
            assert ((sy.max(1) - sy.min(1) == 2 ** j - 1) & (sx.max(1) - sx.min(1) == 2 ** j - 1)).all()
            assert (sy.min(1) % 2 ** j == 0).all() and (sx.min(1) % 2 ** j == 0).all()


def test_microgeometry_mesh_places_the_patch_by_its_matrix(variant):
    """`to_world` moves every vertex of the patch by the affine matrix (the compare card's
    ground truth stands where the BTF card does)."""
    import mitsuba as mi
    from mi_btf.synth.materials import get, tile_mesh
    m = np.array([[0.1, -2.3, 0.0, 5.7], [3.1, 0.3, 0.0, -1.3], [0.0, 0.0, 0.47, 0.25], [0, 0, 0, 1]], np.float32)
    mesh = R.microgeometry_mesh("stone", 16, copies=1, to_world=m)
    got = np.asarray(mi.traverse(mesh)["vertex_positions"]).reshape(-1, 3)
    v, m64 = tile_mesh(get("stone"), 16, copies=1)[0].astype(np.float64), m.astype(np.float64)
    assert np.array_equal(got, (v @ m64[:3, :3].T + m64[:3, 3]).astype(np.float32))   # in float64, then rounded


def test_a_new_view_compiles_no_new_kernel(variant, ubo):
    """The view direction enters the primary-ray kernel as an opaque value, not a constant
    baked into it: twelve views reuse a handful of kernels (2–4 variants are seen in one
    process) instead of compiling one each."""
    import drjit as dr
    ss = R.build_scene("stone", 16)
    seen = set()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        for v in ubo[::7]:
            R._primary(ss.scene, v, 8, 8, 1, np.random.default_rng(0))
            seen.add(tuple(k["hash"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert len(ubo[::7]) == 12 and len(seen) <= 6, len(seen)


@pytest.mark.parametrize("store, compression", [("npy", "none"), ("zarr", "zstd")])
def test_synth_raw_writes_the_store_asked_for_with_its_bar(variant, tmp_path, store, compression, finished_bars):
    """synth_raw hands store and compression to the raw writer and counts one step per view;
    the values equal render_btf's for the same seeds."""
    import json
    from mi_btf import sampling as S
    path = tmp_path / "s.raw"
    R.synth_raw("stone", path, res=4, spp=1, seed=2, sampling_name="ubo2003", mesh_res=16, progress=True,
                store=store, compression=compression)
    assert (path / f"values.{store}").exists() and not (path / f"values.{'zarr' if store == 'npy' else 'npy'}").exists()
    if store == "zarr":
        z = json.loads((path / "values.zarr" / "zarr.json").read_text())
        assert [c["name"] for c in z["codecs"]][-1] == "zstd"
    assert ("synth stone", 81, 81) in finished_bars
    d = S.directions("ubo2003")
    got = rawm.open_raw(path).array()
    assert np.array_equal(got[[0, 40]], R.render_btf("stone", d[[0, 40]], d, res=4, spp=1, seed=2, mesh_res=16))


def test_render_btf_fills_the_array_it_is_given(variant, ubo):
    """`out`: a preallocated array is filled view by view and returned as it is."""
    out = np.full((2, 3, 4, 4, 3), np.nan, np.float32)
    got = R.render_btf("stone", ubo[[0, 9]], ubo[[0, 5, 9]], res=4, spp=1, mesh_res=16, out=out)
    assert got is out and np.isfinite(out).all()
    assert np.array_equal(out, R.render_btf("stone", ubo[[0, 9]], ubo[[0, 5, 9]], res=4, spp=1, mesh_res=16))


def test_noise_estimate_matches_two_sampling_seeds(variant, ubo):
    """render_view(noise=True): the checkerboard split of each texel's 64 samples estimates
    the noise energy of the stored means; the independent reference is half the squared
    difference of two renders with different sampling seeds (the same material). Within 25 %
    in energy at three views (measured 0.94–1.06 here); a flat material has none; 1 spp gives no estimate."""
    ss = R.build_scene("leather", 64)
    for v in (0, 30, 70):
        a, est = R.render_view(ss, ubo[v], ubo[::8], res=16, spp=64, seed=0, noise=True)
        b = R.render_view(ss, ubo[v], ubo[::8], res=16, spp=64, seed=1)
        twin = float(((a.astype(np.float64) - b) ** 2).sum()) / 2
        assert 0.75 < est / twin < 1.25, (v, est, twin)
    assert np.array_equal(a, R.render_view(ss, ubo[70], ubo[::8], res=16, spp=64, seed=0))  # values unchanged
    assert R.render_view(R.build_scene("lambert"), ubo[5], ubo[::9], res=4, spp=4, noise=True)[1] == 0.0
    assert R.render_view(ss, ubo[5], ubo[::9], res=4, spp=1, noise=True)[1] is None


def test_split_halves_cover_every_row_and_column_of_the_strata():
    """split_halves: half of the samples (the black cells of the √spp grid's checkerboard),
    each half with one sample in every row and column of cells pair (so both cover the
    texel); every other sample where spp is not a square."""
    for spp in (4, 16, 64):
        k = int(np.sqrt(spp))
        black = R.split_halves(spp).reshape(k, k)
        assert black.sum() == spp // 2 and (black.sum(0) == k // 2).all() and (black.sum(1) == k // 2).all()
        assert not (black[:, 1:] & black[:, :-1]).any()
    assert R.split_halves(6).tolist() == [True, False] * 3


def test_synth_raw_records_its_noise(variant, tmp_path):
    """synth_raw writes btf.json's noise field (docs/format.md §2): one energy per view, each
    the estimate render_view gives for that view; none at 1 spp."""
    from mi_btf import sampling
    dirs = sampling.directions("ubo2003")
    R.synth_raw("stone", tmp_path / "s.raw", res=4, spp=4, seed=2, mesh_res=16, progress=False)
    raw = rawm.open_raw(tmp_path / "s.raw")
    ss = R.build_scene("stone", 16)
    for v in (0, 44):
        img, est = R.render_view(ss, dirs[v], dirs, 4, 4, 2, noise=True)
        assert raw.noise[v] == pytest.approx(est, rel=1e-12) and np.array_equal(raw.view(v), img)
    assert raw.meta["noise"]["estimator"] == "split" and len(raw.noise) == 81 and (raw.noise > 0).all()
    R.synth_raw("stone", tmp_path / "one.raw", res=4, spp=1, seed=2, mesh_res=16, progress=False)
    assert rawm.open_raw(tmp_path / "one.raw").noise is None
