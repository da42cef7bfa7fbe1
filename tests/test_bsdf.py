"""The Mitsuba ``btf`` BSDF against the numpy reference decoder and analytic cases."""
import numpy as np
import pytest

from conftest import local_si, mi_eval, mi_eval_dr, random_queries
from mi_btf.decode import decode, decode_raw, interpolate, parallax_uv
from mi_btf.interp import triangulate
from mi_btf.packed import read_packed
from mi_btf.raw import open_raw


@pytest.fixture(scope="module")
def mi(variant):
    import mitsuba
    import mi_btf
    mi_btf.register()
    return mitsuba


def _f32(*a):
    return [np.asarray(x, np.float32).astype(np.float64) for x in a]


def _scene_bsdf(mi, **kw):
    scene = mi.load_dict({"type": "scene", "plane": {"type": "rectangle", "bsdf": {"type": "btf", **kw}}})
    return scene.shapes()[0].bsdf()


def test_parity_single_precision(mi, cloth_btfz):
    """eval through Mitsuba == numpy reference (clamped at 0) within 1e-5 relative."""
    bsdf = _scene_bsdf(mi, filename=str(cloth_btfz), precision="single")
    uv, wi, wo = _f32(*random_queries(400, seed=1))
    got = mi_eval(bsdf, uv, wi, wo)
    ref = np.maximum(decode(read_packed(cloth_btfz), uv, wi, wo), 0)
    assert np.all(np.abs(got - ref) <= 1e-5 * np.abs(ref) + 2e-7)


def test_parity_half_precision(mi, cloth_btfz):
    """Default storage keeps 8-bit files' layers as float16: the error stays within the
    float16 rounding of each term, Σ_k |L_k| |R_k| · 2^-11."""
    p = read_packed(cloth_btfz)
    bsdf = _scene_bsdf(mi, filename=str(cloth_btfz))
    uv, wi, wo = _f32(*random_queries(400, seed=2))
    got = mi_eval(bsdf, uv, wi, wo)
    ref = np.maximum(decode(p, uv, wi, wo), 0)
    lay = np.abs(p.layers()).astype(np.float64)
    r_abs = np.abs(np.asarray(p.R, np.float64))
    sub = np.asarray(p.view_subset)

    def abs_fetch(v, l, rows, cols, wts):       # the reference sum with every term made positive
        return np.einsum("knj,nj,knc->nc", lay[:, sub[v][:, None], rows, cols], wts, r_abs[:, v, l, :])

    bound = interpolate(abs_fetch, p.view_tri, p.light_tri, p.light_dirs, uv, wi, wo, *p.L.shape[2:]) * 2.0 ** -11
    assert np.all(np.abs(got - ref) <= bound + 1e-7)
    assert np.abs(got - ref).max() > 0                   # it is float16, not float32


def test_raw_mode_matches_reference(mi, cloth_raw):
    raw = open_raw(cloth_raw)
    bsdf = _scene_bsdf(mi, raw=str(cloth_raw))
    uv, wi, wo = _f32(*random_queries(300, seed=3))
    got = mi_eval(bsdf, uv, wi, wo)
    ref = decode_raw(raw, triangulate(raw.view_dirs), triangulate(raw.light_dirs), uv, wi, wo)
    assert np.all(np.abs(got - ref) <= 1e-5 * np.abs(ref) + 2e-7)
    as_filename = _scene_bsdf(mi, filename=str(cloth_raw))         # a raw folder given as `filename`
    assert as_filename.raw is not None and np.array_equal(mi_eval(as_filename, uv, wi, wo), got)


def test_components_and_filter(mi, cloth_btfz):
    p = read_packed(cloth_btfz)
    uv, wi, wo = _f32(*random_queries(200, seed=4))
    for k, filt in ((0, "bilinear"), (3, "nearest"), (2, "bicubic")):
        bsdf = _scene_bsdf(mi, filename=str(cloth_btfz), components=k, filter=filt, precision="single")
        ref = np.maximum(decode(p, uv, wi, wo, components=k, filter=filt), 0)
        assert np.all(np.abs(mi_eval(bsdf, uv, wi, wo) - ref) <= 1e-5 * np.abs(ref) + 2e-7)


def test_an_unknown_filter_is_refused_with_the_decoders_names(mi, cloth_btfz):
    with pytest.raises(Exception, match="btf: filter must be 'auto', 'bilinear', 'nearest' or 'bicubic', not 'cubic'"):
        _scene_bsdf(mi, filename=str(cloth_btfz), filter="cubic")


@pytest.mark.parametrize("fixture, varies", [("cloth_parallax", True), ("cloth_flat", False), ("cloth_btfz", False)])
def test_the_default_filter_is_bicubic_where_the_height_map_varies(mi, request, fixture, varies):
    """docs/format.md §3.5: without a `filter`, the BSDF decodes as the numpy reference with
    'bicubic' where the file's height map varies, with 'bilinear' where it has none or one
    height; and the two filters differ on these queries, so the choice is seen."""
    path = request.getfixturevalue(fixture)
    p = read_packed(path)
    assert (p.parallax_height is not None and np.ptp(p.parallax_height) > 0) == varies
    uv, wi, wo = _f32(*random_queries(300, seed=14))
    bsdf = _scene_bsdf(mi, filename=str(path), precision="single")
    want = "bicubic" if varies else "bilinear"
    assert bsdf.filter == want
    ref = {f: np.maximum(decode(p, uv, wi, wo, filter=f), 0) for f in ("bilinear", "bicubic")}
    assert np.max(np.abs(ref["bicubic"] - ref["bilinear"])) > 100 * (1e-5 * np.max(ref["bilinear"]) + 2e-7)
    got = mi_eval(bsdf, uv, wi, wo)
    assert np.abs(got - ref[want]).max() <= 1e-5 * ref[want].max()        # as the Dr.Jit decoder's tests
    explicit = _scene_bsdf(mi, filename=str(path), precision="single", filter="bilinear")
    assert explicit.filter == "bilinear"


def test_the_default_filter_of_a_raw_follows_its_height_from_file(mi, cloth_raw, cloth_parallax, cloth_btfz):
    """A raw folder decoded with another file's height (`height_from`) chooses as that file."""
    assert _scene_bsdf(mi, raw=str(cloth_raw), height_from=str(cloth_parallax)).filter == "bicubic"
    assert _scene_bsdf(mi, raw=str(cloth_raw), height_from=str(cloth_btfz)).filter == "bilinear"
    assert _scene_bsdf(mi, raw=str(cloth_raw)).filter == "bilinear"


def test_below_horizon_and_back_faces_are_black(mi, cloth_btfz):
    bsdf = _scene_bsdf(mi, filename=str(cloth_btfz))
    uv, wi, wo = random_queries(50, seed=5)
    assert np.all(mi_eval(bsdf, uv, wi, wo * [1, 1, -1]) == 0)
    assert np.all(mi_eval(bsdf, uv, wi * [1, 1, -1], wo) == 0)


def test_a_view_or_light_on_the_horizon_is_black(mi, cloth_btfz):
    """cos θ = 0 exactly counts as below the surface, as in Mitsuba's own BSDFs: eval, pdf
    and sample give 0 for a view on the horizon, eval and pdf for a light there (every
    azimuth), while the same pairs a little above the horizon are not black."""
    bsdf = _scene_bsdf(mi, filename=str(cloth_btfz))
    ph = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    flat = np.stack([np.cos(ph), np.sin(ph), np.zeros_like(ph)], 1)
    up = np.tile([[0.3, 0.2, 0.93]], (64, 1)) / np.linalg.norm([0.3, 0.2, 0.93])
    lifted = flat + [0, 0, 0.05]
    uv = np.full((64, 2), 0.3)
    assert not mi_eval(bsdf, uv, flat, up).any() and not mi_eval(bsdf, uv, up, flat).any()
    assert (mi_eval(bsdf, uv, lifted, up).sum(1) > 0).all() and (mi_eval(bsdf, uv, up, lifted).sum(1) > 0).all()
    ctx = mi.BSDFContext()
    for wi, wo in ((flat, up), (up, flat)):
        assert not np.asarray(bsdf.pdf(ctx, local_si(wi, uv), mi.Vector3f(*wo.T.astype(np.float32))).numpy()).any()
    bs, w = bsdf.sample(ctx, local_si(flat, uv), mi.Float(0.5), mi.Point2f(0.3, 0.6))
    assert not np.asarray(bs.pdf.numpy()).any() and not np.asarray(w.numpy()).any()


def test_to_uv_rotation_rotates_appearance(mi, cloth_btfz):
    """to_uv = rotate 90°: eval(uv, wi, wo) == eval_identity(A uv, T wi, T wo) with the
    texture u axis A⁻¹ e_x = -y, i.e. T(x, y, z) = (-y, x, z)."""
    rot = _scene_bsdf(mi, filename=str(cloth_btfz), to_uv=mi.ScalarTransform4f().rotate([0, 0, 1], 90),
                      precision="single")
    ident = _scene_bsdf(mi, filename=str(cloth_btfz), precision="single")
    uv, wi, wo = _f32(*random_queries(300, seed=6))
    T = lambda d: np.stack([-d[:, 1], d[:, 0], d[:, 2]], 1)
    auv = np.stack([-uv[:, 1], uv[:, 0]], 1)
    a = mi_eval(rot, uv, wi, wo)
    b = mi_eval(ident, auv, T(wi), T(wo))
    assert np.allclose(a, b, rtol=1e-4, atol=1e-6)
    c = mi_eval(ident, auv, wi, wo)                          # without rotating the directions
    assert np.abs(a - c).mean() > 0.05 * np.abs(a).mean()   # the cloth is anisotropic


@pytest.mark.parametrize("case", ["mirror", "scale+translate", "mirror+rotate"])
def test_to_uv_mirror_scale_translate(mi, cloth_btfz, case):
    """to_uv beyond a rotation, against what the geometry says, eval(uv, wi, wo) =
    eval_identity(A uv + t, T wi, T wo): a mirrored texture (u' = -u) is the original seen
    with x mirrored, T(x, y, z) = (-x, y, z); a non-uniform scale with a translation moves uv
    only (T = identity: the texture's u axis stays the local x axis); a mirror after a 90°
    rotation is the reflection across the diagonal, u' = v, v' = u, T(x, y, z) = (y, x, z)."""
    S = mi.ScalarTransform4f
    to_uv, A, t, T = {
        "mirror": (S().scale([-1, 1, 1]), [[-1, 0], [0, 1]], [0, 0], lambda d: d * [-1, 1, 1]),
        "scale+translate": (S().translate([0.25, 0.5, 0]) @ S().scale([2, 3, 1]), [[2, 0], [0, 3]],
                            [0.25, 0.5], lambda d: d),
        "mirror+rotate": (S().scale([-1, 1, 1]) @ S().rotate([0, 0, 1], 90), [[0, 1], [1, 0]], [0, 0],
                          lambda d: d[:, [1, 0, 2]]),
    }[case]
    tex = _scene_bsdf(mi, filename=str(cloth_btfz), to_uv=to_uv, precision="single")
    ident = _scene_bsdf(mi, filename=str(cloth_btfz), precision="single")
    uv, wi, wo = _f32(*random_queries(300, seed=12))
    auv = uv @ np.asarray(A, float).T + t
    a = mi_eval(tex, uv, wi, wo)
    assert np.allclose(a, mi_eval(ident, auv, T(wi), T(wo)), rtol=1e-4, atol=1e-6)
    if case != "scale+translate":                            # the directions matter (anisotropic cloth)
        assert np.abs(a - mi_eval(ident, auv, wi, wo)).mean() > 0.05 * np.abs(a).mean()


def _plane(mi, uv, bsdf: dict):
    """Unit square in z = 0 as two triangles, with the given corner uv (4, 2)."""
    from mi_btf.meshes import mitsuba_mesh
    m = mitsuba_mesh("plane", [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], uv, bsdf)
    return mi.load_dict({"type": "scene", "plane": m})


def test_uses_texture_u_direction_of_the_mesh(mi, cloth_btfz):
    """A plane whose u runs along -y (triangle edges still along x and y): the local
    frame must follow dp/du, so world directions rotated by R give the values of the
    texture-frame directions."""
    bsdf = {"type": "btf", "filename": str(cloth_btfz), "precision": "single"}
    ident = _scene_bsdf(mi, **bsdf)
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    n = 200
    xy = np.random.default_rng(7).random((n, 2)) * 0.8 + 0.1
    _, wi, wo = random_queries(n, seed=8)
    for uv, R in ((corners, np.eye(3)),
                  (np.stack([1 - corners[:, 1], corners[:, 0]], 1),          # u = 1 - y, v = x
                   np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]]))):          # local (x, y) -> world (y, -x)
        scene = _plane(mi, uv, bsdf)
        wiw, wow = wi @ R.T, wo @ R.T
        o = np.c_[xy, np.zeros(n)] + wiw
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)),
                                          mi.Vector3f(*(-wiw).T.astype(np.float32))))
        got = np.asarray(si.bsdf().eval(mi.BSDFContext(), si,
                                        si.to_local(mi.Vector3f(*wow.T.astype(np.float32)))).numpy()).T
        ref = mi_eval(ident, si.uv.numpy().T, wi, wo)
        assert np.allclose(got, ref, rtol=2e-3, atol=1e-5)


@pytest.mark.parametrize("theta", [0.0, 40.0, 70.0])
def test_chi2_sampling(mi, cloth_btfz, theta):
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain
    t = np.radians(theta)
    wi = [float(np.sin(t) * np.cos(0.3)), float(np.sin(t) * np.sin(0.3)), float(np.cos(t))]
    sample, pdf = BSDFAdapter("btf", {"type": "btf", "filename": str(cloth_btfz), "sampling": "data"}, wi=wi, uv=[0.3, 0.6])
    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3,
                         sample_count=200_000, res=32)
    assert chi2.run(), chi2.messages


def test_weight_is_eval_over_pdf(mi, cloth_btfz):
    import drjit as dr
    bsdf = _scene_bsdf(mi, filename=str(cloth_btfz), sampling="data")
    n = 1000
    uv, wi, _ = random_queries(n, seed=9)
    rng = np.random.default_rng(10)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(*wi.T.astype(np.float32))
    si.uv = mi.Point2f(*uv.T.astype(np.float32))
    ctx = mi.BSDFContext()
    s2 = rng.random((2, n)).astype(np.float32)
    bs, w = bsdf.sample(ctx, si, mi.Float(rng.random(n).astype(np.float32)), mi.Point2f(*s2))
    val, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
    w, val, pdf, spdf = (np.asarray(x.numpy()) for x in (w, val, pdf, bs.pdf))
    assert np.allclose(pdf, spdf, rtol=1e-6)
    assert np.allclose(w, val / pdf, rtol=1e-6, atol=0)
    # the density against the numpy reference of the data-driven sampler
    from mi_btf import importance
    from mi_btf.interp import lookup
    p = read_packed(cloth_btfz)
    tables = importance.sampling_tables(*importance.cluster_means_packed(p), p.light_tri, p.light_dirs)
    vi, vw = lookup(p.view_tri, wi)
    assert p.parallax_height is not None        # each vertex's cluster at its shifted uv
    uv_of = parallax_uv(p.parallax_height, p.view_dirs, uv, wi)
    ref = importance.reference_pdf(tables, uv, vi, vw, np.asarray(bs.wo.numpy()).T, uv_of=uv_of)
    assert np.allclose(bsdf.pdf(ctx, si, bs.wo).numpy(), ref, rtol=1e-4)


def test_one_view_lookup_per_interaction(mi, cloth_btfz, monkeypatch):
    """eval_pdf() and sample() of one interaction, traced in a symbolic loop as the path
    tracer calls them, walk the view triangulation and read the filtered layers once; the reuse gives what a BSDF that
    never saw the first call gives, also where the first call's mask left lanes out; a new
    interaction (other arrays) is looked up again, and evaluated calls (outside a symbolic
    loop, whose arrays a memo would keep alive) are each looked up."""
    import drjit as dr
    from mi_btf import drdecode
    bsdf, fresh = (_scene_bsdf(mi, filename=str(cloth_btfz), sampling="data") for _ in range(2))
    walks = []                                  # True: a walk over the view triangulation
    lookup = drdecode.lookup
    monkeypatch.setattr(drdecode, "lookup", lambda tab, d, active=True: (
        walks.append(tab is bsdf._view_tab), lookup(tab, d, active))[1])
    reads = []                                  # the view vertices' filtered layers, read
    layers = drdecode.vertex_layers
    monkeypatch.setattr(drdecode, "vertex_layers", lambda *a, **k: (reads.append(1), layers(*a, **k))[1])
    n = 500
    uv, wi, wo = random_queries(n, seed=12)
    rng = np.random.default_rng(13)
    ctx = mi.BSDFContext()
    u1, u2 = mi.Float(rng.random(n).astype(np.float32)), mi.Point2f(*rng.random((2, n)).astype(np.float32))
    wo = mi.Vector3f(*wo.T.astype(np.float32))
    half = mi.Bool(np.arange(n) % 2 == 0)

    si_of = lambda wi: local_si(wi, uv)          # new arrays on every call: a new interaction

    def pair(b, si):
        (val, pdf), (bs, weight) = b.eval_pdf(ctx, si, wo, half), b.sample(ctx, si, u1, u2)
        return [val, pdf, bs.wo, bs.pdf, weight]

    def traced(fn):
        """fn()'s arrays, computed in the body of a one-iteration symbolic loop."""
        init = [dr.zeros(t, n) for t in (mi.Color3f, mi.Float, mi.Vector3f, mi.Float, mi.Color3f)]
        with dr.scoped_set_flag(dr.JitFlag.OptimizeLoops, False):        # the body traced once
            _, out = dr.while_loop((dr.zeros(mi.UInt32, n), init), lambda i, _: i < 1,
                                   lambda i, _: (i + 1, fn()))
        return [np.asarray(x.numpy()) for x in out]

    got = traced(lambda: pair(bsdf, si_of(wi)))
    assert walks.count(True) == 1 and len(reads) == 1
    want = [np.asarray(x.numpy()) for x in pair(fresh, si_of(wi))]
    assert walks.count(True) == 3 and len(reads) == 3     # evaluated: eval_pdf and sample each look up
    for g, w in zip(got, want):
        assert np.array_equal(g, w)
    assert got[1][1::2].max() == 0 and got[3].min() > 0
    flipped = traced(lambda: [*pair(bsdf, si_of(wi))[:2], *pair(bsdf, si_of(wi[::-1].copy()))[2:]])
    assert walks.count(True) == 5
    want = [*pair(fresh, si_of(wi))[:2], *pair(fresh, si_of(wi[::-1].copy()))[2:]]
    for g, w in zip(flipped, want):
        assert np.array_equal(g, np.asarray(w.numpy()))


def test_twosided_option_equals_the_twosided_wrapper(mi, cloth_btfz):
    """<boolean name="twosided" value="true"/> gives what Mitsuba's twosided BSDF around
    the one-sided btf gives (eval, pdf, sample) for queries from both sides, and flags both sides."""
    own = _scene_bsdf(mi, filename=str(cloth_btfz), twosided=True, sampling="data")
    scene = mi.load_dict({"type": "scene", "plane": {"type": "rectangle", "bsdf": {
        "type": "twosided", "inner": {"type": "btf", "filename": str(cloth_btfz), "sampling": "data"}}}})
    wrapped = scene.shapes()[0].bsdf()
    n = 1000
    uv, wi, wo = random_queries(n, seed=14)
    rng = np.random.default_rng(15)
    sign = np.where(rng.random((2, n)) < 0.5, -1.0, 1.0)       # back-side views, lights on either side
    wi[:, 2] *= sign[0]
    wo[:, 2] *= sign[1]
    si, ctx = local_si(wi, uv), mi.BSDFContext()
    wo_ = mi.Vector3f(*wo.T.astype(np.float32))
    u1, u2 = mi.Float(rng.random(n).astype(np.float32)), mi.Point2f(*rng.random((2, n)).astype(np.float32))
    arrays = lambda b: [b.eval(ctx, si, wo_), b.pdf(ctx, si, wo_), *b.eval_pdf(ctx, si, wo_),
                        *(lambda bs, w: (bs.wo, bs.pdf, w))(*b.sample(ctx, si, u1, u2))]
    got, want = ([np.asarray(x.numpy()) for x in arrays(b)] for b in (own, wrapped))
    for g, w in zip(got, want):
        assert np.allclose(g, w, rtol=1e-6, atol=1e-9)
    back = wi[:, 2] < 0
    val = got[0].max(axis=0)                                # (3, n) arrays
    assert val[back & (wo[:, 2] < 0)].max() > 0 and val[back & (wo[:, 2] > 0)].max() == 0
    assert got[4][2][back & (got[5] > 0)].max() < 0         # back-side samples leave below the surface
    assert own.flags() & mi.BSDFFlags.BackSide and not _scene_bsdf(mi, filename=str(cloth_btfz)).flags() & \
        mi.BSDFFlags.BackSide


def test_traverse_update_and_gradient(mi, cloth_btfz):
    """scale, L and R are parameters: updating scale rescales eval, and the gradient of
    a loss w.r.t. L matches the finite difference (eval is linear in L)."""
    import drjit as dr
    bsdf = _scene_bsdf(mi, filename=str(cloth_btfz), precision="single")
    uv, wi, wo = random_queries(64, seed=11)
    base = mi_eval(bsdf, uv, wi, wo)
    params = mi.traverse(bsdf)
    assert {"L", "R", "scale"} <= set(params.keys())
    params["scale"] = 2.0
    params.update()
    assert np.allclose(mi_eval(bsdf, uv, wi, wo), 2 * base, rtol=1e-6)
    params["scale"] = 1.0
    params.update()

    L = params["L"]
    dr.enable_grad(L)
    params.update()
    loss = dr.sum(dr.sum(mi_eval_dr(bsdf, uv, wi, wo)))
    dr.backward(loss)
    g = dr.grad(L).numpy().ravel()
    assert np.abs(g).max() > 0
    i = int(np.argmax(np.abs(g)))
    bump = L.numpy().ravel().copy()
    bump[i] += 0.5
    params["L"] = mi.TensorXf(bump.reshape(L.shape))
    params.update()
    fd = (mi_eval(bsdf, uv, wi, wo).sum() - base.sum()) / 0.5
    assert fd == pytest.approx(g[i], rel=1e-3)


def test_gradients_stay_with_their_bsdf(mi, cloth_btfz):
    """Two BSDFs of one file share the uploaded data, not its gradient state: enabling
    gradients on one's L leaves the other on its fast (packet) path."""
    import drjit as dr
    a = _scene_bsdf(mi, filename=str(cloth_btfz), precision="single")
    b = _scene_bsdf(mi, filename=str(cloth_btfz), precision="single")
    pa = mi.traverse(a)
    dr.enable_grad(pa["L"])
    pa.update()
    assert dr.grad_enabled(mi.traverse(a)["L"]) and not dr.grad_enabled(mi.traverse(b)["L"])
    assert b._packets is not None


def test_gradient_path_with_fewer_components(mi, cloth_btfz):
    """With components = 3 of the file's 8, the gradient path (L and R attached) gives zero
    gradient to layers and weights k > 3, and matches finite differences of the render path
    on the five largest entries of each, for L and for R."""
    import drjit as dr
    bsdf = _scene_bsdf(mi, filename=str(cloth_btfz), precision="single", components=3)
    uv, wi, wo = random_queries(64, seed=13)
    params = mi.traverse(bsdf)
    for key in ("L", "R"):
        base = mi_eval(bsdf, uv, wi, wo).sum()
        x = params[key]
        dr.enable_grad(x)
        params.update()
        dr.backward(dr.sum(dr.sum(mi_eval_dr(bsdf, uv, wi, wo))))
        g = np.asarray(dr.grad(x).numpy(), np.float64)
        vals = np.asarray(x.numpy()).copy()
        dr.disable_grad(x)
        kaxis = 3 if key == "L" else 2                         # L (S, H, W, C+1), R (V, Lt, C+1, 3)
        assert np.all(np.take(g, range(4, g.shape[kaxis]), axis=kaxis) == 0), key
        assert np.abs(np.take(g, range(4), axis=kaxis)).max() > 0, key
        for i in np.argsort(np.abs(g).ravel())[-5:]:
            bump = vals.copy().ravel()
            bump[i] += 0.25
            params[key] = type(x)(bump.reshape(vals.shape))
            params.update()
            fd = (mi_eval(bsdf, uv, wi, wo).sum() - base) / 0.25
            assert fd == pytest.approx(g.ravel()[i], rel=2e-3, abs=1e-6), (key, i)
        params[key] = type(x)(vals)
        params.update()


def test_register_needs_jit_variant():
    import subprocess, sys
    code = ("import mitsuba as mi, mi_btf\n"
            "try:\n mi_btf.register()\nexcept Exception as e: print('A', e)\n"
            "mi.set_variant('scalar_rgb')\n"
            "try:\n mi_btf.register()\nexcept Exception as e: print('B', e)\n"
            "for v in ('llvm_ad_spectral', 'llvm_ad_mono'):\n mi.set_variant(v)\n"
            " try:\n  mi_btf.register()\n except Exception as e: print('C', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout
    assert ("A mi_btf.register(): no Mitsuba variant is set; call mi.set_variant('llvm_ad_rgb') "
            "(or mi_btf.env.set_variant()) first\n") in out
    assert "B the btf BSDF needs an RGB JIT variant (llvm_ad_rgb or cuda_ad_rgb), not 'scalar_rgb'" in out
    for v in ("llvm_ad_spectral", "llvm_ad_mono"):     # refused in one line, not std::bad_cast at render
        assert f"C the btf BSDF needs an RGB JIT variant (llvm_ad_rgb or cuda_ad_rgb), not '{v}'" in out


def test_bad_parameters(mi, cloth_btfz, tmp_path):
    with pytest.raises(Exception, match="exactly one of"):
        mi.load_dict({"type": "btf"})
    with pytest.raises(Exception, match="not found"):
        mi.load_dict({"type": "btf", "filename": str(tmp_path / "missing.btfz")})
    with pytest.raises(Exception, match="components = 99"):
        mi.load_dict({"type": "btf", "filename": str(cloth_btfz), "components": 99})
    bad = tmp_path / "bad.btfz"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}")
    with pytest.raises(Exception, match="bad.btfz"):
        mi.load_dict({"type": "btf", "filename": str(bad)})
    with pytest.raises(Exception, match=r"btf: to_uv is singular"):
        mi.load_dict({"type": "btf", "filename": str(cloth_btfz), "to_uv": mi.ScalarTransform4f().scale([1, 0, 1])})


def test_an_update_to_other_shapes_is_refused_and_the_render_copy_rebuilt(mi, cloth_btfz):
    """params.update() with R of another component count names both shapes; a plain update of
    L rebuilds the packet copy that renders use (eval then reads the new values from it)."""
    bsdf = _scene_bsdf(mi, filename=str(cloth_btfz), precision="single")
    params = mi.traverse(bsdf)
    kind_l, kind_r = type(params["L"]), type(params["R"])
    lay, r = np.asarray(params["L"].numpy()).copy(), np.asarray(params["R"].numpy()).copy()
    params["R"] = kind_r(r[:, :, :-1].copy())
    with pytest.raises(ValueError) as e:
        params.update()
    v, lt, k1, _ = r.shape
    assert str(e.value) == f"btf: L {lay.shape} and R {(v, lt, k1 - 1, 3)} do not agree"
    params["R"] = kind_r(r)
    params.update()
    uv, wi, wo = random_queries(64, seed=12)
    once = mi_eval(bsdf, uv, wi, wo)
    params["L"] = kind_l(lay * 2)
    params.update()
    assert bsdf._packets is not None
    assert np.allclose(mi_eval(bsdf, uv, wi, wo), 2 * once, rtol=1e-5)      # eval is linear in L


def test_file_is_read_once_and_kept_compact(mi, cloth_btfz):
    """Many BSDFs on one file share one upload; L stays float16 (2 bytes per value)."""
    import mi_btf.bsdf as B
    B.clear_cache()
    scene = mi.load_dict({"type": "scene",
                          **{f"s{i}": {"type": "rectangle", "bsdf": {"type": "btf", "filename": str(cloth_btfz),
                                                                      "components": i}} for i in range(4)}})
    assert len(B._CACHE) == 1
    ls = [mi.traverse(s.bsdf())["L"] for s in scene.shapes()]
    assert len({x.index for x in ls}) == 1
    p = read_packed(cloth_btfz)
    assert type(ls[0]).__name__ == "TensorXf16" and tuple(ls[0].shape) == (p.L.shape[1], *p.L.shape[2:], p.L.shape[0])


def test_parity_many_components_16_bit(mi, cloth_raw, cloth_btfz, tmp_path):
    """C = 12 at 16 bits: float32 layers, the 13 values of a texel split 8 + 4 + 1 and a
    pair's 39 weights over five packets, each prefix of components still exact."""
    from compress import compress_file
    path = tmp_path / "c12.btfz"
    compress_file(cloth_raw, path, subset_size=3, components=12, bits=16, progress=False)
    p = read_packed(path)
    uv, wi, wo = _f32(*random_queries(300, seed=6))
    for k in (12, 9, 5):
        bsdf = _scene_bsdf(mi, filename=str(path), components=k)
        ref = np.maximum(decode(p, uv, wi, wo, components=k), 0)
        assert np.all(np.abs(mi_eval(bsdf, uv, wi, wo) - ref) <= 1e-5 * np.abs(ref) + 2e-7)
    # precision "auto" (load_packed's default, the plugin's too) keeps 16-bit layers in float32
    import mi_btf.bsdf as B
    assert [type(B.load_packed(f)[0].L).__name__ for f in (path, cloth_btfz)] == ["TensorXf", "TensorXf16"]
