"""The BSDF at grazing light and view (docs/format.md §3.5 step 5): beyond the last measured
ring the apparent BRDF, not the value, is continued, so nothing gains energy."""
import numpy as np
import pytest

from mi_btf import sampling
from mi_btf.raw import open_raw

from conftest import mi_eval
from mi_btf.synth.materials import LAMBERT_ALBEDO



@pytest.fixture(scope="module")
def lambert(tmp_path_factory, variant):
    """The analytic Lambert sample (value = ρ/π · cos θ_light exactly) as a raw folder and
    as a 16-bit packed file."""
    from compress import compress_file
    from mi_btf.synth.render import synth_raw
    d = tmp_path_factory.mktemp("horizon")
    synth_raw("lambert", d / "lambert.raw", res=8, spp=1, progress=False)
    compress_file(d / "lambert.raw", d / "lambert16.btfz", subset_size=3, components=2, bits=16, progress=False)
    return {"raw": {"raw": str(d / "lambert.raw")}, "packed": {"filename": str(d / "lambert16.btfz")}}


@pytest.fixture(scope="module")
def materials(tmp_path_factory, variant, cloth_raw):
    """Every sample material as a small raw BTF."""
    from mi_btf.synth.materials import MATERIALS
    from mi_btf.synth.render import synth_raw
    d = tmp_path_factory.mktemp("furnace")
    out = {"cloth": cloth_raw}
    for name in MATERIALS:
        if name not in out:
            synth_raw(name, d / f"{name}.raw", res=8, spp=4, mesh_res=48, progress=False)
            out[name] = d / f"{name}.raw"
    return out


def _load(params):
    import mitsuba as mi
    import mi_btf
    mi_btf.register()
    return mi.load_dict({"type": "btf", **params})


def _dirs(theta, phi):
    """(N, 3) unit vectors of all (θ, φ) pairs in degrees (θ outer)."""
    t, p = np.meshgrid(np.asarray(theta, float), np.asarray(phi, float), indexing="ij")
    return sampling.angles_to_dirs(t.ravel(), p.ravel()).astype(np.float64)


def _hemisphere(n_mu=48, n_phi=96):
    """Midpoint quadrature of the hemisphere in (cos θ, φ): directions (N, 3) and solid
    angles (N,) (exact for integrands linear in cos θ)."""
    mu = (np.arange(n_mu) + 0.5) / n_mu
    phi = (np.arange(n_phi) + 0.5) / n_phi * 2 * np.pi
    m, p = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - m ** 2)
    d = np.stack([s * np.cos(p), s * np.sin(p), m], -1).reshape(-1, 3)
    return d, np.full(len(d), 2 * np.pi / (n_mu * n_phi))


def _albedo(bsdf, view, uv, n_mu=48, n_phi=96):
    """(len(uv), 3) directional albedo ∫ eval(view, ω) dω at each uv (eval holds cos θ)."""
    d, dw = _hemisphere(n_mu, n_phi)
    n = len(d)
    wi = np.tile(view, (n * len(uv), 1))
    wo = np.tile(d, (len(uv), 1))
    f = mi_eval(bsdf, np.repeat(uv, n, 0), wi, wo).reshape(len(uv), n, 3)
    return np.einsum("unc,n->uc", f, dw)


@pytest.mark.parametrize("mode", ["raw", "packed"])
def test_lambert_eval_at_grazing_light(lambert, mode):
    """eval at lights 80°, 85°, 89° (beyond the last measured ring, 75°) within 2 % of
    ρ/π · cos θ_light, for views inside and beyond the measured rings."""
    bsdf = _load(lambert[mode])
    lights = _dirs([80, 85, 89, 89.9], [0, 33, 100, 250, 347])
    for view in _dirs([20, 60, 85], [50, 200]):
        got = mi_eval(bsdf, np.tile([[0.3, 0.6]], (len(lights), 1)), np.tile(view, (len(lights), 1)), lights)
        expected = LAMBERT_ALBEDO / np.pi * lights[:, 2:3]
        assert np.abs(got / expected - 1).max() < 0.02, view


@pytest.mark.parametrize("mode", ["raw", "packed"])
def test_lambert_directional_albedo(lambert, mode):
    """∫ eval dω = ρ within 0.5 % for views at 0°, 45°, 70°, 85° (blending the value would
    give 1.058 ρ: the last ring's value held to the horizon)."""
    bsdf = _load(lambert[mode])
    for view in _dirs([0, 45, 70, 85], [30]):
        a = _albedo(bsdf, view, np.array([[0.3, 0.6], [0.71, 0.15]]))
        assert np.abs(a / LAMBERT_ALBEDO - 1).max() < 0.005, (view, a)


def test_white_furnace_every_sample_material(materials):
    """The tile-mean directional albedo of every sample material is at most 1 for views
    over the whole hemisphere, up to 89.9°."""
    for name, path in materials.items():
        raw = open_raw(path)
        bsdf = _load({"raw": str(path)})
        _, _, h, w = raw.shape
        y, x = np.mgrid[0:h, 0:w]
        uv = np.stack([(x.ravel() + 0.5) / w, (y.ravel() + 0.5) / h], 1)
        worst = 0.0
        for view in _dirs([0, 30, 60, 75, 85, 89.9], [0, 120, 240]):
            a = _albedo(bsdf, view, uv, 24, 48).mean(0)
            worst = max(worst, a.max())
        assert 0.02 < worst <= 1.0, (name, worst)


def _steps_ok(v, slack=4.0):
    """No jump in the sweep v (N, 3): each difference is at most `slack` times the largest
    of its four neighbours (plus 1e-6 of the peak), so only a step, not a kink, fails."""
    d = np.abs(np.diff(v, axis=0))
    pad = np.pad(d, ((2, 2), (0, 0)), mode="edge")
    nb = np.maximum.reduce([pad[0:-4], pad[1:-3], pad[3:-1], pad[4:]])
    bad = d > slack * nb + 1e-6 * np.abs(v).max()
    return not bad.any(), np.argwhere(bad)[:5]


def test_sweeps_have_no_steps(cloth_raw):
    """Sweeps of θ_light and θ_view from 0 to 89.99° (0.05° steps) on the cloth: continuous
    (no step larger than the local slope), and the value falls to 0 at the light horizon."""
    bsdf = _load({"raw": str(cloth_raw)})
    theta = np.append(np.arange(0, 89.99, 0.05), 89.99)
    uv = np.array([[0.37, 0.61]])
    for phi in (0, 47, 200):
        sweep = _dirs(theta, [phi])
        fixed = _dirs([30], [10 + phi])
        n = len(sweep)
        light = mi_eval(bsdf, np.tile(uv, (n, 1)), np.tile(fixed, (n, 1)), sweep)
        view = mi_eval(bsdf, np.tile(uv, (n, 1)), sweep, np.tile(fixed, (n, 1)))
        for v in (light, view):
            ok, where = _steps_ok(v)
            assert ok, (phi, theta[where[:, 0]])
        assert light[-1].max() < 1e-3 * light.max()          # cos 89.99° = 1.7e-4
    # the check itself sees a step: the same sweep with one jump of 2 % of the peak
    stepped = light.copy()
    stepped[n // 3:] += 0.02 * light.max()
    assert not _steps_ok(stepped)[0]
