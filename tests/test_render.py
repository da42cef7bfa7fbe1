"""Rendering with the btf BSDF: analytic Lambert plane, scene files, comparison renders."""
import json

import numpy as np
import pytest

from mi_btf import sampling


@pytest.fixture(scope="module")
def lambert_btfz(tmp_path_factory, variant):
    from compress import compress_file
    from mi_btf.synth.render import synth_raw
    d = tmp_path_factory.mktemp("lambert")
    synth_raw("lambert", d / "lambert.raw", res=8, spp=1, progress=False)
    meta = compress_file(d / "lambert.raw", d / "lambert.btfz", subset_size=3, components=2, bits=8)
    return d / "lambert.btfz", meta


def _plane_scene(mi, btf, light_dir, view_dir, irradiance=2.0):
    """Rectangle with the BTF, a directional light towards -light_dir, an orthographic
    camera looking along -view_dir."""
    view_dir = np.asarray(view_dir, float)
    up = [0, 0, 1] if abs(view_dir[2]) < 0.99 else [0, 1, 0]
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2},
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at(origin=(3 * view_dir).tolist(), target=[0, 0, 0], up=up)
                   @ mi.ScalarTransform4f().scale([0.5, 0.5, 1]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 4}},
        "light": {"type": "directional", "direction": (-np.asarray(light_dir, float)).tolist(),
                  "irradiance": {"type": "rgb", "value": irradiance}},
        "card": {"type": "rectangle", "bsdf": {"type": "btf", "filename": str(btf)}},
    })


@pytest.mark.parametrize("light_deg,tol", [((45.0, 0.0), 0.005), ((37.0, 20.0), 0.02)])
def test_lambert_plane_render_is_analytic(variant, lambert_btfz, light_deg, tol):
    """ρ/π · E · cos θ_light on a rendered plane; at a measured light within the
    quantization error (0.5 %), between measured lights within the interpolation error (2 %)."""
    import mitsuba as mi
    import mi_btf
    mi_btf.register()
    btf, meta = lambert_btfz
    light = sampling.angles_to_dirs(np.array([light_deg[0]]), np.array([light_deg[1]]))[0]
    view = sampling.angles_to_dirs(np.array([30.0]), np.array([200.0]))[0]
    img = np.asarray(mi.render(_plane_scene(mi, btf, light, view), spp=4).numpy())[..., :3]
    expected = 0.5 / np.pi * 2.0 * light[2]
    assert np.abs(img / expected - 1).max() < tol
    assert meta["error_report"]["prefix"][-1]["rel_rmse_pct"] < 0.5


def test_scene_files_load_and_render(variant, tmp_path):
    """Each XML scene in scenes/ loads with a packed file given by a path relative to
    the scene file and renders what Mitsuba's diffuse BSDF renders for the same (flat,
    albedo 0.5) material: image mean within 3 %, 8 x 8 blocks within 10 % of the peak."""
    import shutil
    from pathlib import Path
    from compress import compress_file
    from mi_btf.imageio import read_exr
    from mi_btf.render import load_scene, render, save
    from mi_btf.synth.render import synth_raw
    root = tmp_path / "scenes"
    shutil.copytree(Path(__file__).resolve().parent.parent / "scenes", root,
                    ignore=shutil.ignore_patterns("materials"))
    synth_raw("lambert", tmp_path / "l.raw", res=8, spp=1, progress=False)
    compress_file(tmp_path / "l.raw", root / "materials" / "flat.btfz", components=1)
    xmls = sorted(root.glob("*.xml"))
    assert len(xmls) >= 3
    import re
    for xml in xmls:
        scene = load_scene(xml, btf="materials/flat.btfz", res=32)
        img = render(scene, 64, progress=False)
        assert img.shape == (32, 32, 3) and np.isfinite(img).all()
        # the same scene with Mitsuba's own diffuse BSDF (albedo 0.5) in place of the flat BTF:
        # an independent renderer of the same material, equal up to render noise
        text = re.sub(r'<bsdf type="btf">.*?</bsdf>', '<bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf>',
                      xml.read_text(), flags=re.S)
        ref_xml = xml.with_name(xml.stem + "_diffuse.xml")
        ref_xml.write_text(text)
        ref = render(load_scene(ref_xml, res=32), 64, progress=False)
        ref_xml.unlink()
        blocks = lambda a: a.reshape(4, 8, 4, 8, 3).mean(axis=(1, 3))
        assert abs(img.mean() / ref.mean() - 1) < 0.03, (xml.name, img.mean(), ref.mean())
        assert np.abs(blocks(img) - blocks(ref)).max() < 0.1 * blocks(ref).max(), xml.name
    exr, png = save(img, tmp_path / "out.exr")
    assert np.allclose(read_exr(exr), img)
    assert png.stat().st_size > 0


def test_compare_writes_images_and_metrics(variant, cloth_raw, cloth_btfz, tmp_path):
    from mi_btf.render import compare
    from pathlib import Path
    scene = Path(__file__).resolve().parent.parent / "scenes" / "sample_card.xml"
    res = compare(scene, cloth_btfz, cloth_raw, "cloth", tmp_path, spp=4, gt_spp=8, tiles=3,
                  progress=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert set(saved["metrics"]) == {"compressed_vs_ground_truth", "raw_vs_ground_truth", "compressed_vs_raw"}
    for name in ("compressed", "raw", "ground_truth", "diff_compressed_vs_raw"):
        assert (tmp_path / f"{name}.png").is_file()
    m = res["metrics"]
    # compression error is far below the representation error of a BTF at 16² texels
    assert m["compressed_vs_raw"]["rmse"] < m["raw_vs_ground_truth"]["rmse"]
    # the reported numbers are those of the written images, recomputed here from the EXRs
    from mi_btf.imageio import read_exr
    img = {n: read_exr(tmp_path / f"{n}.exr").astype(np.float64) for n in ("compressed", "raw", "ground_truth")}
    for pair, (a, b) in {"compressed_vs_ground_truth": ("compressed", "ground_truth"),
                         "raw_vs_ground_truth": ("raw", "ground_truth"), "compressed_vs_raw": ("compressed", "raw")}.items():
        rmse = np.sqrt(np.mean((img[a] - img[b]) ** 2))
        assert m[pair]["rmse"] == pytest.approx(rmse, rel=1e-5), pair
        assert m[pair]["psnr_db"] == pytest.approx(20 * np.log10(img[b].max() / rmse), abs=1e-3), pair
        assert saved["metrics"][pair]["rmse"] == pytest.approx(m[pair]["rmse"], rel=1e-9)


def test_render_and_compare_errors_are_one_line(variant, tmp_path, capsys):
    from pathlib import Path
    from mi_btf.cli import main
    scene = Path(__file__).resolve().parent.parent / "scenes" / "sample_card.xml"
    junk = tmp_path / "junk.btfz"
    junk.write_bytes(b"junk")
    assert main(["render", str(scene), "-D", f"btf={junk}", "-o", str(tmp_path / "x.exr")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "junk.btfz: truncated" in err
    assert main(["compare", str(junk), "-o", str(tmp_path / "c")]) == 2
    assert main(["render", str(tmp_path / "none.xml"), "-o", str(tmp_path / "x.exr")]) == 2
    assert "scene file not found" in capsys.readouterr().err
    assert not (tmp_path / "x.exr").exists() and not (tmp_path / "c").exists()


def test_gradient_descent_through_a_render(variant, cloth_btfz):
    """Differentiable parameters end to end: recover the BSDF's scale from a target
    render with Mitsuba's prb integrator and Adam (60 steps)."""
    import drjit as dr
    import mitsuba as mi
    import mi_btf
    mi_btf.register()
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "prb", "max_depth": 2},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, -2, 2], target=[0, 0, 0], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}}},
        "light": {"type": "directional", "direction": [0.3, 0.2, -1], "irradiance": {"type": "rgb", "value": 2.0}},
        "card": {"type": "rectangle", "bsdf": {"type": "btf", "filename": str(cloth_btfz)}}})
    params = mi.traverse(scene)
    key = "card.bsdf.scale"
    params[key] = 1.7
    params.update()
    target = mi.render(scene, params, spp=16, seed=0)
    params[key] = 1.0
    params.update()
    opt = mi.ad.Adam(lr=0.03)
    opt[key] = params[key]
    params.update(opt)
    for it in range(60):
        img = mi.render(scene, params, spp=4, seed=it + 1)
        dr.backward(dr.mean(dr.square(img - target), axis=None))
        opt.step()
        params.update(opt)
    assert abs(float(params[key][0]) - 1.7) < 0.05


def test_compare_renders_every_card_with_the_compressed_files_sampler(variant, cloth_raw, cloth_btfz, tmp_path,
                                                                      monkeypatch):
    """`sampling="auto"` chooses per source, and a raw folder's tables differ a little from its
    packed file's: with the data sampler's cost set between the two gains, the file and the
    raw folder alone choose differently, and compare still renders the raw with the
    compressed file's choice (the same seeds then give comparable noise) and reports it."""
    import mitsuba as mi
    import mi_btf
    from pathlib import Path
    from mi_btf import importance, render
    mi_btf.register()
    gain = {k: mi.load_dict({"type": "btf", k: str(v)}).sampling_gain for k, v in
            (("filename", cloth_btfz), ("raw", cloth_raw))}
    assert gain["filename"] != gain["raw"]
    monkeypatch.setattr(importance, "DATA_COST", (gain["filename"] + gain["raw"]) / 2)
    alone = {k: mi.load_dict({"type": "btf", k: str(v)}).sampling for k, v in
             (("filename", cloth_btfz), ("raw", cloth_raw))}
    assert alone["filename"] != alone["raw"]
    seen = []
    load = render.load_scene

    def spy(*a, **k):
        scene = load(*a, **k)
        seen.extend(s.bsdf().sampling for s in scene.shapes() if isinstance(s.bsdf(), mi_btf.register()))
        return scene
    monkeypatch.setattr(render, "load_scene", spy)
    scene = Path(__file__).resolve().parent.parent / "scenes" / "sample_card.xml"
    res = render.compare(scene, cloth_btfz, cloth_raw, None, tmp_path, spp=2, tiles=3, progress=False)
    assert seen == [alone["filename"]] * 2 and res["sampling"] == alone["filename"]
