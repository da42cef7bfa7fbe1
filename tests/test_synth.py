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


def test_synth_raw_file(cloth_raw, ubo):
    raw = rawm.open_raw(cloth_raw)
    assert raw.shape == (81, 81, 16, 16)
    assert raw.meta["material"] == "cloth"
    assert np.isfinite(raw.array()).all() and raw.array().min() >= 0
    # the measured convention: the light's cos factor is in the data, so grazing light is darker
    assert raw.array()[0, 80].mean() < raw.array()[0, 0].mean()


def test_pairs_match_views(variant, ubo):
    """Ground truth at arbitrary pairs equals the per-view renderer at the same directions."""
    vs, ls = ubo[[5, 60, 5, 33]], ubo[[7, 7, 70, 50]]          # views in two groups, interleaved
    gt = R.render_pairs("cloth", vs, ls, res=8, spp=4, mesh_res=64)
    ss = R.build_scene("cloth", 64)
    for i, (v, l) in enumerate(zip([5, 60, 5, 33], [7, 7, 70, 50])):
        ref = R.render_view(ss, ubo[v], ubo[[l]], res=8, spp=4)[0]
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
