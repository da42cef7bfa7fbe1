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
        if name != "embossed":                      # two bounces of a white diffuse surface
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
    assert np.isfinite(raw.values).all() and raw.values.min() >= 0
    # the measured convention: the light's cos factor is in the data, so grazing light is darker
    assert raw.values[0, 80].mean() < raw.values[0, 0].mean()


def test_pairs_match_views(variant, ubo):
    """Ground truth at arbitrary pairs equals the per-view renderer at the same directions."""
    vs, ls = ubo[[5, 5, 60]], ubo[[7, 70, 7]]
    gt = R.render_pairs("cloth", vs, ls, res=8, spp=4, mesh_res=64)
    ss = R.build_scene("cloth", 64)
    ref = R.render_view(ss, ubo[5], ubo[[7, 70]], res=8, spp=4)
    assert np.allclose(gt[:2], ref)


def test_synth_cli_list(capsys):
    from mi_btf.cli import main
    assert main(["synth", "--list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in MATERIALS)
