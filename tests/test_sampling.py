"""Importance sampling from the data (mi_btf.importance): exact densities, χ² against
the sampler's own histogram for every sample material, flags that follow the material,
and lower variance than cosine sampling on a glossy one."""
import numpy as np
import pytest

from conftest import local_si, random_queries
from mi_btf import importance
from mi_btf.decode import parallax_uv
from mi_btf.interp import lookup, triangulate
from mi_btf.raw import open_raw


@pytest.fixture(scope="module")
def samples(tmp_path_factory, variant):
    """Every sample material: a small raw BTF and its packed file (defaults)."""
    from compress import compress_file
    from mi_btf.synth.materials import MATERIALS
    from mi_btf.synth.render import synth_raw
    d = tmp_path_factory.mktemp("sampling")
    out = {}
    for name in MATERIALS:
        synth_raw(name, d / f"{name}.raw", res=8, spp=4, mesh_res=48, progress=False)
        compress_file(d / f"{name}.raw", d / f"{name}.btfz", progress=False)
        out[name] = (d / f"{name}.raw", d / f"{name}.btfz")
    return out


def _bsdf(params):
    import mitsuba as mi
    import mi_btf
    mi_btf.register()
    return mi.load_dict({"type": "btf", **params})


def _sampled(bsdf, n: int, seed: int, query_seed: int):
    """(si, ctx, bs, weight) of bsdf.sample() at n random_queries(query_seed) with uniform
    sample1, sample2 from seed."""
    import mitsuba as mi
    rng = np.random.default_rng(seed)
    uv, wi, _ = random_queries(n, seed=query_seed)
    si = local_si(wi, uv)
    ctx = mi.BSDFContext()
    bs, w = bsdf.sample(ctx, si, mi.Float(rng.random(n).astype(np.float32)),
                        mi.Point2f(*rng.random((2, n)).astype(np.float32)))
    return si, ctx, bs, w


@pytest.mark.parametrize("theta", [0.0, 30.0, 60.0, 75.0])
def test_chi2_every_sample_material(samples, theta):
    """mitsuba.chi2: the histogram of sample() matches pdf() for each material."""
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain
    import mi_btf
    mi_btf.register()
    t = np.radians(theta)
    wi = [float(np.sin(t) * np.cos(0.7)), float(np.sin(t) * np.sin(0.7)), float(np.cos(t))]
    for name, (_, btfz) in samples.items():
        sample, pdf = BSDFAdapter("btf", {"type": "btf", "filename": str(btfz), "sampling": "data"}, wi=wi, uv=[0.3, 0.6])
        # ires 16: the density is piecewise constant, so its bin integrals need a fine quadrature
        chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3,
                             sample_count=200_000, res=32, ires=16)
        assert chi2.run(), (name, chi2.messages)


@pytest.mark.parametrize("mode", ["packed", "raw"])
def test_density_matches_reference_and_weight_is_eval_over_pdf(samples, mode):
    """pdf() equals the numpy reference mixture for random views and directions, sample()
    returns that pdf and weight = eval / pdf, for a raw folder and a packed file."""
    import mitsuba as mi
    from mi_btf.packed import read_packed
    ctx = mi.BSDFContext()
    n = 2000
    rng = np.random.default_rng(3)
    for name, (raw_path, btfz) in samples.items():
        if mode == "raw":
            raw = open_raw(raw_path)
            vt, lt, ldirs, cl = (triangulate(raw.view_dirs), triangulate(raw.light_dirs), raw.light_dirs,
                                 importance.cluster_means_raw(raw))
            bsdf = _bsdf({"raw": str(raw_path), "sampling": "data"})
        else:
            p = read_packed(btfz)
            vt, lt, ldirs, cl = p.view_tri, p.light_tri, p.light_dirs, importance.cluster_means_packed(p)
            bsdf = _bsdf({"filename": str(btfz), "sampling": "data"})
        tables = importance.sampling_tables(*cl, lt, ldirs)
        uv, wi, wo = random_queries(n, seed=5)
        si = local_si(wi, uv)
        vi, vw = lookup(vt, wi)
        got = np.asarray(bsdf.pdf(ctx, si, mi.Vector3f(*wo.T.astype(np.float32))).numpy())
        uv_of = None
        if mode == "packed" and p.parallax_height is not None:
            uv_of = parallax_uv(p.parallax_height, p.view_dirs, uv, wi)
        ref = importance.reference_pdf(tables, uv, vi, vw, wo, uv_of=uv_of)
        assert np.allclose(got, ref, rtol=1e-4, atol=1e-7), name
        s1 = mi.Float(rng.random(n).astype(np.float32))
        s2 = mi.Point2f(*rng.random((2, n)).astype(np.float32))
        bs, w = bsdf.sample(ctx, si, s1, s2)
        val, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
        w, val, pdf, spdf = (np.asarray(x.numpy()) for x in (w, val, pdf, bs.pdf))
        assert np.all(spdf > 0) and np.allclose(pdf, spdf, rtol=1e-6), name
        assert np.allclose(w, val / pdf, rtol=1e-5, atol=0), name


def test_flags_follow_the_material(samples):
    """Glossy where the data peaks (the GGX-coated samples), diffuse elsewhere."""
    import mitsuba as mi
    from mi_btf.bsdf import GLOSSY_PEAK
    from mi_btf.synth.materials import MATERIALS
    for name, (_, btfz) in samples.items():
        b = _bsdf({"filename": str(btfz)})
        glossy = bool(b.flags() & mi.BSDFFlags.GlossyReflection)
        assert glossy == ("ggx" in MATERIALS[name].summary.lower()), (name, b.glossiness)
        assert (b.glossiness > GLOSSY_PEAK) == glossy, (name, b.glossiness)
        assert bool(b.flags() & mi.BSDFFlags.DiffuseReflection) != glossy


def test_data_sampling_lowers_variance_on_a_glossy_material(samples):
    """Directional albedo ∫ eval dω of the embossed sample near its highlight: the
    estimator's variance with data-driven samples is under half of cosine sampling's,
    and both estimate the same mean."""
    import mitsuba as mi
    bsdf = _bsdf({"filename": str(samples["embossed"][1]), "sampling": "data"})
    ctx = mi.BSDFContext()
    n = 200_000
    rng = np.random.default_rng(4)
    wi = np.tile([[np.sin(0.6), 0.0, np.cos(0.6)]], (n, 1))
    uv = rng.random((n, 2))
    si = local_si(wi, uv)
    bs, w = bsdf.sample(ctx, si, mi.Float(rng.random(n).astype(np.float32)),
                        mi.Point2f(*rng.random((2, n)).astype(np.float32)))
    cos_wo = mi.warp.square_to_cosine_hemisphere(mi.Point2f(*rng.random((2, n)).astype(np.float32)))
    cos = np.asarray(bsdf.eval(ctx, si, cos_wo).numpy()) / np.maximum(np.asarray(cos_wo.z) / np.pi, 1e-20)
    dat = np.asarray(w.numpy())
    assert np.allclose(dat.mean(axis=1), cos.mean(axis=1), rtol=0.03)
    assert dat.var(axis=1).sum() < 0.5 * cos.var(axis=1).sum(), (dat.var(axis=1), cos.var(axis=1))


def test_cosine_sampling_option(samples):
    """sampling = "cosine" (the comparison baseline): pdf = cos θ / π, weight = eval / pdf;
    anything else is refused with the property named."""
    btfz = str(samples["embossed"][1])
    bsdf = _bsdf({"filename": btfz, "sampling": "cosine"})
    si, ctx, bs, w = _sampled(bsdf, 1000, 6, 7)
    wo = np.asarray(bs.wo.numpy()).T
    assert np.allclose(np.asarray(bs.pdf.numpy()), wo[:, 2] / np.pi, rtol=1e-5)
    val = np.asarray(bsdf.eval(ctx, si, bs.wo).numpy())
    assert np.allclose(np.asarray(w.numpy()), val / (wo[:, 2] / np.pi), rtol=1e-4)
    with pytest.raises(Exception, match="sampling must be 'auto', 'data' or 'cosine'"):
        _bsdf({"filename": btfz, "sampling": "ggx"})


def test_inverse_cdfs_map_each_cells_share_of_the_square_onto_it():
    """The u of the centre of each cell's step (the middle of its row's marginal step, the
    middle of its column's conditional step) lands at that cell's centre, so each cell with
    mass gets a rectangle of u of area pmf; random u never reach a cell without mass; the
    point's y grows with u_y and, for a fixed u_y, its x with u_x (stratified u stay
    stratified); an all-zero table samples uniformly."""
    rng = np.random.default_rng(8)
    n = 6
    pmf = rng.random((3, n, n)) ** 4
    pmf[1, 2:4] = 0                                  # two rows without mass
    pmf[1, :, 5] = 0                                 # and a column
    pmf[2] = 0
    pmf[:2] /= pmf[:2].sum(axis=(1, 2), keepdims=True)
    cdf = importance.inverse_cdfs(pmf)
    for t in range(2):
        marg = np.concatenate([[0.0], cdf[t, :n]])
        for r in range(n):
            cond = np.concatenate([[0.0], cdf[t, n + r * n:n + (r + 1) * n]])
            for c in range(n):
                if pmf[t, r, c] == 0:
                    continue
                assert np.isclose((marg[r + 1] - marg[r]) * (cond[c + 1] - cond[c]), pmf[t, r, c], rtol=1e-9)
                u = [[0.5 * (cond[c] + cond[c + 1]), 0.5 * (marg[r] + marg[r + 1])]]
                assert np.allclose(importance.reference_square_sample(cdf, [t], u), [[(c + 0.5) / n, (r + 0.5) / n]])
    u = rng.random((20000, 2))
    for t in range(3):
        pt = importance.reference_square_sample(cdf, np.full(len(u), t), u)
        cells = np.floor(pt * n).astype(int)
        if t < 2:
            assert np.all(pmf[t][cells[:, 1], cells[:, 0]] > 0)
        else:
            assert abs(np.mean(pt[:, 0]) - 0.5) < 0.01 and abs(np.mean(pt[:, 1]) - 0.5) < 0.01
        order = np.argsort(u[:, 1])
        assert np.all(np.diff(pt[order, 1]) >= 0)
    grid = np.linspace(0.0, 1.0, 501)
    for uy in (0.1, 0.5, 0.93):
        pt = importance.reference_square_sample(cdf, np.zeros(len(grid), int), np.stack([grid, np.full_like(grid, uy)], 1))
        assert np.all(np.diff(pt[:, 0]) >= 0) and np.ptp(pt[:, 1]) < 1.0 / n


@pytest.mark.parametrize("n", [6, 8, 12, 32, 64])
def test_device_inversion_matches_numpy(variant, n):
    """importance._invert_device gives numpy's _invert: the same index and remainder for
    every CDF of tables with empty rows and columns (flat CDF steps) and u at, between
    and just below the steps, from packets (n = 8, 32, 64: the packets' last entries, then
    one packet) and by binary search (n = 6, 12)."""
    from types import SimpleNamespace

    import mitsuba as mi
    rng = np.random.default_rng(21)
    pmf = rng.random((3, n, n)) ** 4
    pmf[1, 1:3] = 0
    pmf[1, :, n // 2:] = 0
    pmf /= pmf.sum(axis=(1, 2), keepdims=True)
    cdf = importance.inverse_cdfs(pmf).astype(np.float32).ravel()
    m = len(cdf) // n                                        # CDFs: a marginal and n rows per table
    assert importance._packet_search(n) == (n in (8, 32, 64))
    dev = SimpleNamespace(n=n, cdf=mi.Float(cdf),
                          top=mi.Float(importance.cdf_tops(cdf, n)) if importance._packet_search(n) else None)
    j = np.repeat(np.arange(m), 40)
    steps = cdf.reshape(m, n)[j, rng.integers(0, n, len(j))]
    u = np.concatenate([rng.random(len(j)), steps, np.nextafter(steps, 0), np.full(len(j), 1 - 1e-7)]).astype(np.float32)
    j = np.tile(j, 4)
    i, rem = importance._invert_device(dev, mi.UInt32(j), mi.Float(u), mi.Bool(True))
    want_i, want_rem = importance._invert(cdf.reshape(m, n)[j].astype(np.float64), u.astype(np.float64))
    assert np.array_equal(np.asarray(i.numpy()), want_i)
    assert np.abs(np.asarray(rem.numpy()) - want_rem).max() < 1e-4


def test_device_sampling_matches_the_reference_map(samples):
    """importance.sample (Dr.Jit) draws the direction of reference_square_sample's point
    under Mitsuba's concentric map, on a file's tables, for random clusters, views and u,
    and for u1 < α Mitsuba's cosine warp of u2."""
    import mitsuba as mi
    from mi_btf.packed import read_packed
    p = read_packed(samples["embossed"][1])
    tables = importance.build_tables(*importance.cluster_means_packed(p), p.light_tri, p.light_dirs)
    dev = importance.Device.from_tables(tables)
    k_count, v_count = tables.shape[:2]
    rng = np.random.default_rng(9)
    n = 5000
    kappa, view = rng.integers(0, k_count, n), rng.integers(0, v_count, n)
    u = rng.random((n, 2)).astype(np.float32)
    one = [mi.UInt32(kappa), mi.UInt32(kappa), mi.UInt32(kappa)]
    vi = [mi.UInt32(view), mi.UInt32(view), mi.UInt32(view)]
    wv = [mi.Float(np.ones(n, np.float32)), mi.Float(np.zeros(n, np.float32)), mi.Float(np.zeros(n, np.float32))]
    got = importance.sample(dev, one, vi, wv, mi.Float(np.full(n, 0.9, np.float32)), mi.Point2f(*u.T))
    cdf32 = importance.inverse_cdfs(tables.pmf.reshape(k_count * v_count, tables.shape[2], -1)).astype(np.float32)
    ref = importance._square_to_hemisphere(importance.reference_square_sample(cdf32, kappa * v_count + view, u))
    assert np.abs(np.asarray(got.numpy()).T - ref).max() < 2e-4
    # u1 < α: the cosine lobe, Mitsuba's warp of u2 (the two warps share one disk map)
    got = importance.sample(dev, one, vi, wv, mi.Float(np.full(n, 0.5 * dev.mix, np.float32)), mi.Point2f(*u.T))
    ref = np.asarray(mi.warp.square_to_cosine_hemisphere(mi.Point2f(*u.T)).numpy()).T
    assert np.abs(np.asarray(got.numpy()).T - ref).max() < 1e-6


def test_stratified_samples_stay_stratified_through_the_data_sampler(samples):
    """Directional albedo ∫ eval dω of the embossed sample at a measured view, estimated
    from 16 × 16 jittered (stratified) u2 per estimate: its variance over repeated
    estimates is under half of that from independent u2 (0.26 here), as through the cosine
    warp: the sampler's map keeps the strata apart. The alias method used before shuffled
    the cells and gave 1.1."""
    import mitsuba as mi
    from mi_btf.packed import read_packed
    bsdf = _bsdf({"filename": str(samples["embossed"][1])})
    p = read_packed(samples["embossed"][1])
    ctx = mi.BSDFContext()
    side, reps = 16, 200
    m = side * side
    rng = np.random.default_rng(10)
    wi = np.tile(p.view_dirs[np.argmin(np.abs(np.degrees(np.arccos(p.view_dirs[:, 2])) - 45))], (m * reps, 1))
    uv = np.tile([[0.31, 0.62]], (m * reps, 1))
    si = local_si(wi, uv)
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)
    jitter = (np.tile(cells, (reps, 1)) + rng.random((m * reps, 2))) / side
    u1 = mi.Float(np.full(m * reps, 0.9, np.float32))        # the data lobe for every sample
    var = {}
    for name, u2 in (("stratified", jitter), ("independent", rng.random((m * reps, 2)))):
        bs, w = bsdf.sample(ctx, si, u1, mi.Point2f(*u2.T.astype(np.float32)))
        lum = np.asarray(w.numpy()).T @ importance.LUMINANCE
        var[name] = lum.reshape(reps, m).mean(axis=1).var()
    assert var["stratified"] < 0.5 * var["independent"], var


def test_clusters_follow_the_texels(tmp_path, variant):
    """Two kinds of texel with opposite lobes (even columns towards φ = 0, odd ones
    towards φ = 180°): the clustering separates them exactly, each cluster's tables equal
    the tables of that kind's own mean computed from the values, and the BSDF samples
    each texel towards its own lobe."""
    import mitsuba as mi
    from mi_btf.raw import write_raw
    from mi_btf.sampling import directions
    d = directions("ubo2003")
    lobes = np.array([[np.sin(0.7), 0.0, np.cos(0.7)], [-np.sin(0.7), 0.0, np.cos(0.7)]])
    kind = np.tile(np.arange(8) % 2, (8, 1))                                    # (H, W): 0 even, 1 odd columns
    peak = np.exp(-((d[:, None, :] - lobes[None]) ** 2).sum(-1) / 0.05)        # (Lt, 2)
    per_kind = (0.05 + peak) * np.maximum(d[:, 2:], 0) * 0.3                    # (Lt, 2)
    vals = np.broadcast_to(per_kind[None, :, kind, None], (len(d), len(d), 8, 8, 3)).astype(np.float32)
    raw = open_raw(write_raw(tmp_path / "two.raw", vals, d, d))
    labels, means = importance.cluster_means_raw(raw)
    assert len(np.unique(labels)) == 2
    assert np.all(labels[kind == 0] == labels[0, 0]) and np.all(labels[kind == 1] == labels[0, 1])
    lt = triangulate(d)
    tables = importance.build_tables(labels, means, lt, d)
    for c in (0, 1):
        lum = np.broadcast_to(per_kind[None, :, c] * importance.LUMINANCE.sum(), (len(d), len(d)))
        own = importance.build_tables(np.zeros((1, 1)), lum[None], lt, d)
        assert np.allclose(tables.pmf[labels[0, c]], own.pmf[0], rtol=1e-5, atol=1e-12)
    bsdf = _bsdf({"raw": str(tmp_path / "two.raw"), "sampling": "data"})
    n = 4000
    rng = np.random.default_rng(11)
    for c in (0, 1):
        uv = np.tile([[(c + 0.5) / 8, 0.5 / 8]], (n, 1))
        si = local_si(np.tile([[0.0, 0.0, 1.0]], (n, 1)), uv)
        bs, _ = bsdf.sample(mi.BSDFContext(), si, mi.Float(rng.random(n).astype(np.float32)),
                            mi.Point2f(*rng.random((2, n)).astype(np.float32)))
        wo = np.asarray(bs.wo.numpy()).T
        near = ((wo @ lobes.T) > np.cos(0.3)).mean(axis=0)                      # share within 17° of each lobe
        assert near[c] > 4 * near[1 - c], (c, near)


def test_weight_moment_is_the_mean_squared_weight(variant):
    """weight_moment: Σ P² / q against the mean of (P / q)² over cells drawn from the mixture
    q = α c + (1 − α) Q (Monte Carlo, 4 standard errors), 1 for q = P and above 1 otherwise."""
    rng = np.random.default_rng(21)
    n = 8
    P = rng.random((n, n)) ** 4
    P /= P.sum()
    Q = rng.random((n, n)) + 0.1
    Q /= Q.sum()
    cos = importance.cell_centres(n)[:, 2]
    q = 0.2 * cos / cos.sum() + 0.8 * Q.ravel()
    cells = rng.choice(n * n, 400_000, p=q)
    w2 = (P.ravel()[cells] / q[cells]) ** 2
    got = float(importance.weight_moment(P, Q, 0.2))
    assert abs(got - w2.mean()) < 4 * w2.std() / np.sqrt(len(w2)), (got, w2.mean())
    assert np.isclose(importance.weight_moment(P, P, 0.0), 1.0, rtol=1e-12)
    assert got > 1.0
    both = importance.weight_moment(np.stack([P, Q]), Q, 0.2)                  # a leading shape
    assert both.shape == (2,) and np.isclose(both[0], got)


def _kinds(d, same: bool):
    """(labels (8, 8), means (2, V, Lt)) of two texel kinds (every third column the second):
    lobes towards φ = 0 and φ = 180° at 40°, or both towards φ = 0 (`same`)."""
    lobes = np.array([[np.sin(0.7), 0.0, np.cos(0.7)], [-np.sin(0.7), 0.0, np.cos(0.7)]])
    if same:
        lobes[1] = lobes[0]
    peak = np.exp(-((d[:, None, :] - lobes[None]) ** 2).sum(-1) / 0.05)        # (Lt, 2)
    per_kind = ((0.05 + peak) * np.maximum(d[:, 2:], 0) * 0.3).T                # (2, Lt)
    labels = np.tile((np.arange(8) % 3 == 0).astype(np.int64), (8, 1))
    return labels, np.broadcast_to(per_kind[:, None, :], (2, len(d), len(d))).copy()


def test_sampling_tables_keep_clusters_only_where_they_pay(variant):
    """sampling_tables: clusters of opposite lobes keep their own tables; clusters of one
    lobe shape become one table, of the size-weighted tile mean; at the boundary the choice
    flips with the cost, at the ratio of the size-weighted mean second moments of the weight
    under the tile-mean table and under the own tables."""
    from mi_btf.sampling import directions
    d = directions("ubo2003")
    lt = triangulate(d)
    labels, means = _kinds(d, same=False)
    own = importance.build_tables(labels, means, lt, d)
    got = importance.sampling_tables(labels, means, lt, d)
    assert np.array_equal(got.labels, labels) and np.array_equal(got.pmf, own.pmf)
    s_labels, s_means = _kinds(d, same=True)
    s_means[1] *= 2.0                                    # the same shape, another brightness
    share = (s_labels == 1).mean()
    got = importance.sampling_tables(s_labels, s_means, lt, d)
    tile = importance.build_tables(np.zeros((1, 1)), ((1 - share) * s_means[0] + share * s_means[1])[None], lt, d)
    assert got.shape[0] == 1 and not got.labels.any() and got.labels.shape == s_labels.shape
    assert np.allclose(got.pmf, tile.pmf, rtol=1e-12)
    one = importance.build_tables(np.zeros((1, 1)), ((1 - share) * means[0] + share * means[1])[None], lt, d)
    size = np.array([1 - share, share])
    ratio = ((size[:, None] * importance.weight_moment(own.pmf, one.pmf)).sum(0).mean()
             / (size[:, None] * importance.weight_moment(own.pmf, own.pmf)).sum(0).mean())
    assert ratio > 1.2 > importance.CLUSTER_COST
    assert importance.sampling_tables(labels, means, lt, d, cost=0.99 * ratio).shape[0] == 2
    assert importance.sampling_tables(labels, means, lt, d, cost=1.01 * ratio).shape[0] == 1


@pytest.mark.parametrize("same", [False, True])
def test_one_table_reads_no_texel_clusters(tmp_path, variant, monkeypatch, same):
    """A BTF whose texels share one lobe samples from one table and reads no texel
    cluster; one with two kinds of lobe reads each vertex's; both keep pdf == bs.pdf and
    weight = eval / pdf."""
    from mi_btf.raw import write_raw
    from mi_btf.sampling import directions
    d = directions("ubo2003")
    labels, means = _kinds(d, same)
    vals = np.broadcast_to(means[labels][:, :, 0].transpose(2, 0, 1)[None, ..., None] / importance.LUMINANCE.sum(),
                           (len(d), len(d), 8, 8, 3)).astype(np.float32)
    path = write_raw(tmp_path / "kinds.raw", vals, d, d)
    reads = []
    label = importance.label
    monkeypatch.setattr(importance, "label", lambda *a, **k: (reads.append(1), label(*a, **k))[1])
    bsdf = _bsdf({"raw": str(path), "sampling": "data"})
    si, ctx, bs, w = _sampled(bsdf, 2000, 13, 8)
    val, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
    assert (bsdf._imp.clusters > 1) == (not same)
    assert bool(reads) == (not same)
    w, val, pdf, spdf = (np.asarray(x.numpy()) for x in (w, val, pdf, bs.pdf))
    ok = spdf > 0
    assert ok.mean() > 0.5 and np.allclose(pdf, spdf, rtol=1e-6)
    assert np.allclose(w[:, ok], val[:, ok] / pdf[ok], rtol=1e-5, atol=0)


def _lambert_means(d, rho: float = 0.5):
    """(labels (4, 4), means (1, V, Lt)) of a Lambertian: ρ / π · cos θ_l at every view."""
    lam = rho / np.pi * np.maximum(d[:, 2], 0.0)
    return np.zeros((4, 4), np.int64), np.broadcast_to(lam[None, None, :], (1, len(d), len(d))).copy()


def test_gain_over_cosine_sampling(variant):
    """The tables' gain is M(P, cosine) / M(P, tables), the size-weighted, view-averaged
    second moments Σ_c P_c² / q_c of the clusters' distributions (formed here from the
    tables themselves): 1 for a Lambertian, whose tables are the cosine lobe, and above the
    data sampler's cost for two kinds of peaked lobe."""
    from mi_btf.sampling import directions
    d = directions("ubo2003")
    lt = triangulate(d)
    lam = importance.sampling_tables(*_lambert_means(d), lt, d)
    assert abs(lam.gain - 1.0) < 1e-9
    labels, means = _kinds(d, same=False)
    own = importance.build_tables(labels, means, lt, d)
    got = importance.sampling_tables(labels, means, lt, d)
    n = own.shape[2]
    cos = importance.cell_centres(n)[:, 2].reshape(n, n)
    cos = cos / cos.sum()
    size = np.array([(labels == 0).mean(), (labels == 1).mean()])
    moment = lambda q: float((size[:, None] * (own.pmf ** 2 / q).sum(axis=(2, 3))).sum(axis=0).mean())
    a = importance.COSINE_MIX
    ref = moment(cos) / moment(a * cos + (1 - a) * got.pmf)
    assert got.gain == pytest.approx(ref, rel=1e-12)
    assert ref > 2 * importance.DATA_COST


def test_auto_sampling_follows_the_gain(tmp_path, variant):
    """sampling="auto" (the default) samples the cosine lobe for a Lambertian BTF (gain 1)
    and the data for one of peaked lobes, whose pdf then is the data sampler's; "data" and
    "cosine" stay as given; another value is refused, naming the choices."""
    import mitsuba as mi
    from mi_btf.raw import write_raw
    from mi_btf.sampling import directions
    d = directions("ubo2003")
    raws = {}
    for kind, (labels, means) in (("lambert", _lambert_means(d)), ("kinds", _kinds(d, same=False))):
        vals = np.broadcast_to(means[labels][:, :, 0].transpose(2, 0, 1)[None, ..., None] / importance.LUMINANCE.sum(),
                               (len(d), len(d), *labels.shape, 3)).astype(np.float32)
        raws[kind] = str(write_raw(tmp_path / f"{kind}.raw", vals, d, d))
    lam, kinds = _bsdf({"raw": raws["lambert"]}), _bsdf({"raw": raws["kinds"]})
    assert lam.sampling == "cosine" and lam.sampling_gain == pytest.approx(1.0, abs=1e-6)
    assert kinds.sampling == "data" and kinds.sampling_gain > importance.DATA_COST
    assert _bsdf({"raw": raws["lambert"], "sampling": "data"}).sampling == "data"
    assert _bsdf({"raw": raws["kinds"], "sampling": "cosine"}).sampling == "cosine"
    si, ctx, bs, _ = _sampled(kinds, 2000, 3, 4)
    cosine_pdf = np.asarray(mi.warp.square_to_cosine_hemisphere_pdf(bs.wo).numpy())
    ok = np.asarray(bs.pdf.numpy()) > 0
    assert np.abs(np.asarray(bs.pdf.numpy())[ok] / cosine_pdf[ok] - 1).max() > 0.5   # not the cosine lobe's
    si, ctx, bs, _ = _sampled(lam, 2000, 3, 4)
    assert np.allclose(bs.pdf.numpy(), mi.warp.square_to_cosine_hemisphere_pdf(bs.wo).numpy(), rtol=1e-6)
    with pytest.raises(RuntimeError, match="'auto', 'data' or 'cosine', not 'tables'"):
        _bsdf({"raw": raws["lambert"], "sampling": "tables"})
