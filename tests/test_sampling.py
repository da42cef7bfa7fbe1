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


@pytest.mark.parametrize("theta", [0.0, 30.0, 60.0, 75.0])
def test_chi2_every_sample_material(samples, theta):
    """mitsuba.chi2: the histogram of sample() matches pdf() for each material."""
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain
    import mi_btf
    mi_btf.register()
    t = np.radians(theta)
    wi = [float(np.sin(t) * np.cos(0.7)), float(np.sin(t) * np.sin(0.7)), float(np.cos(t))]
    for name, (_, btfz) in samples.items():
        sample, pdf = BSDFAdapter("btf", {"type": "btf", "filename": str(btfz)}, wi=wi, uv=[0.3, 0.6])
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
            bsdf = _bsdf({"raw": str(raw_path)})
        else:
            p = read_packed(btfz)
            vt, lt, ldirs, cl = p.view_tri, p.light_tri, p.light_dirs, importance.cluster_means_packed(p)
            bsdf = _bsdf({"filename": str(btfz)})
        tables = importance.build_tables(*cl, lt, ldirs)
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
    bsdf = _bsdf({"filename": str(samples["embossed"][1])})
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
    import mitsuba as mi
    btfz = str(samples["embossed"][1])
    bsdf = _bsdf({"filename": btfz, "sampling": "cosine"})
    n = 1000
    rng = np.random.default_rng(6)
    uv, wi, _ = random_queries(n, seed=7)
    si = local_si(wi, uv)
    ctx = mi.BSDFContext()
    bs, w = bsdf.sample(ctx, si, mi.Float(rng.random(n).astype(np.float32)),
                        mi.Point2f(*rng.random((2, n)).astype(np.float32)))
    wo = np.asarray(bs.wo.numpy()).T
    assert np.allclose(np.asarray(bs.pdf.numpy()), wo[:, 2] / np.pi, rtol=1e-5)
    val = np.asarray(bsdf.eval(ctx, si, bs.wo).numpy())
    assert np.allclose(np.asarray(w.numpy()), val / (wo[:, 2] / np.pi), rtol=1e-4)
    with pytest.raises(Exception, match="sampling must be 'data' or 'cosine'"):
        _bsdf({"filename": btfz, "sampling": "ggx"})


def test_alias_tables_reproduce_the_pmf():
    """Keeping cell i with prob[i] and else taking alias[i] draws each cell with exactly
    its pmf (summed over the cells that alias to it); an all-zero view stays all-kept."""
    rng = np.random.default_rng(8)
    pmf = rng.random((3, 50)) ** 4
    pmf[1, 10:] = 0
    pmf[2] = 0
    pmf[:2] /= pmf[:2].sum(axis=1, keepdims=True)
    prob, alias = importance.alias_tables(pmf)
    for v in range(2):
        got = prob[v].copy()
        np.add.at(got, alias[v], 1 - prob[v])
        assert np.allclose(got / pmf.shape[1], pmf[v], atol=1e-12)
    assert np.all(prob[2] == 1)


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
    bsdf = _bsdf({"raw": str(tmp_path / "two.raw")})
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
