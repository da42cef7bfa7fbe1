"""The WebGL2 viewer in headless Chromium: shader parity and progressive streaming."""
import numpy as np
import pytest

from conftest import ServerThread, f32_image, launch_chromium, mi_eval, packed_cloth, probe_random_pairs
from mi_btf import sampling
from mi_btf.decode import decode
from mi_btf.packed import read_packed

playwright = pytest.importorskip("playwright.sync_api")


@pytest.fixture(scope="module")
def cloth_16bit(tmp_path_factory, cloth_raw):
    return packed_cloth(tmp_path_factory, cloth_raw, "cloth16_u16", components=6, bits=16, parallax=False)


@pytest.fixture(scope="module")
def files(cloth_btfz, cloth_16bit, cloth_parallax):
    """8-bit (the default: the estimated parallax height), 16-bit without a height, and 8-bit
    with a varying height map (docs/format.md §3.9)."""
    return {"8-bit": cloth_btfz, "16-bit": cloth_16bit, "parallax": cloth_parallax}


@pytest.fixture(scope="module")
def page(files):
    srv = ServerThread(list(files.values()))
    with playwright.sync_playwright() as p:
        browser = launch_chromium(p)
        pg = browser.new_page(viewport={"width": 900, "height": 660})
        errors = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.goto(f"{srv.url}/classic?autostart=0")
        pg.wait_for_function("window.miBtf && window.miBtf.state.ready", timeout=60000)
        pg.errors = errors
        yield pg
        browser.close()
    srv.stop()


@pytest.mark.parametrize("which", ["8-bit", "16-bit", "parallax"])
def test_shader_matches_numpy_and_mitsuba(page, files, variant, which):
    """Probe pass (flat quad, constant texture-frame directions, level-0 bilinear):
    the shader equals the numpy reference within 2e-3 absolute, and Mitsuba's eval with the
    bilinear filter (which its default, docs/format.md §3.5, replaces by bicubic where the
    height map varies, as in the "parallax" file)."""
    import mi_btf
    mi_btf.register()
    import mitsuba as mi
    cloth_btfz = files[which]
    page.evaluate(f"window.miBtf.loadWhole({cloth_btfz.stem!r})")
    p = read_packed(cloth_btfz)
    bsdf = mi.load_dict({"type": "btf", "filename": str(cloth_btfz), "filter": "bilinear"})   # the shader's filter
    angles = [((0, 0), (0, 0)), ((30, 60), (45, 200)), ((37, 17), (52, 291)), ((68, 133), (20, 10)),
              ((80, 300), (10, 45)), ((20, 50), (85, 120)), ((45, 10), (88, 300))]  # measured, between,
    # and below 75° for the view and (apparent-BRDF blend, docs/format.md §3.5 step 5) for the light
    w = h = 12
    y, x = np.mgrid[0:h, 0:w]
    uv = np.stack([(x.ravel() + 0.5) / w, (y.ravel() + 0.5) / h], 1) * 1.7   # tiling 1.7: between texels
    worst = 0.0
    for (tv, pv), (tl, pl) in angles:
        v = sampling.angles_to_dirs(np.array([tv]), np.array([pv]))[0].astype(float)
        l = sampling.angles_to_dirs(np.array([tl]), np.array([pl]))[0].astype(float)
        got = f32_image(page.evaluate(f"window.miBtf.probe({w}, {h}, {v.tolist()}, {l.tolist()}, [1.7, 1.7])"), h, w)
        got = got.reshape(-1, 3)
        ref = decode(p, uv, np.tile(v, (len(uv), 1)), np.tile(l, (len(uv), 1)))
        worst = max(worst, np.abs(got - ref).max())
        assert np.abs(got - ref).max() < 2e-3, ((tv, pv), (tl, pl))
        mit = mi_eval(bsdf, uv, np.tile(v, (len(uv), 1)), np.tile(l, (len(uv), 1)))
        assert np.abs(np.maximum(got, 0) - mit).max() < 2e-3
    assert worst > 0           # a real comparison, not two copies of one code path
    assert not page.errors


@pytest.mark.parametrize("which", ["8-bit", "16-bit", "parallax"])
def test_shader_random_pairs(page, files, which):
    """1 024 random (view, light) pairs, one per pixel, each at its own uv, grazing ones and
    multi-step walks included: the shader equals the numpy reference to float32 precision
    (1e-5 of the peak). Both bit depths store exact values (q / 255 in R8, q / 65535 in
    R32F) and SwiftShader filters in float32; a GPU whose texture unit filters with 8-bit
    weights would need Σ_k d_k |R_k| 2^-8 for 8-bit files (about 5e-3 here)."""
    from mi_btf.interp import _walk, grid_cell, to_hemisphere
    path = files[which]
    page.evaluate(f"window.miBtf.loadWhole({path.stem!r})")
    p = read_packed(path)
    got, uv, view, light = probe_random_pairs(page, 32, 32, seed=21)
    ref = decode(p, uv, view, light)
    tol = 1e-5 * np.abs(ref).max() + 1e-6
    err = np.abs(got - ref)
    assert err.max() <= tol, (which, err.max(), tol)
    assert err.max() > 0                                      # two code paths, not one
    for tri, dd in ((p.view_tri, view), (p.light_tri, light)):   # the pairs exercise the walk
        dd = to_hemisphere(dd)
        r0, c0 = grid_cell(tri.grid.shape[0], dd)
        _, moved = _walk(tri.planes.astype(np.float64), tri.adj, tri.grid[r0, c0].astype(np.int64), dd, 8)
        assert moved.max() >= 2
    assert not page.errors


@pytest.mark.parametrize("which", ["8-bit", "parallax"])
def test_stream_progress_and_final_image(page, files, which):
    """Stream component by component (resuming ranges): the first preview needs only
    tables + mean + first component, the error against the full image falls, and the
    final image equals the one-piece load; also for a file with a parallax height, whose
    height arrives with the tables."""
    cloth_btfz = files[which]
    p = read_packed(cloth_btfz)
    c = p.components
    page.evaluate("window.miBtf.setMesh('plane')")
    page.evaluate("window.miBtf.setControls({ltheta: 40, lphi: 120, tiling: 2})")
    page.evaluate(f"window.miBtf.loadWhole({cloth_btfz.stem!r})")
    full = f32_image(page.evaluate("window.miBtf.snapshot(96, 96)"), 96, 96)
    page.evaluate(f"window.miBtf.startStream({cloth_btfz.stem!r}, 0, 1)")
    st = page.evaluate("window.miBtf.state")
    assert st["components"] == 1
    page.wait_for_function("window.miBtf.state.frames > 0 && window.miBtf.state.firstFrameBytes !== null")
    first = page.evaluate("window.miBtf.state.firstFrameBytes")
    total = page.evaluate("window.miBtf.state.total")
    tables = sum(e - b for k, (b, e) in p.offsets.items() if k not in ("L", "R"))
    assert first <= tables + 2 * (p.L[0].nbytes + p.R[0].nbytes)
    # after each streamed component k, the probe pass (constant directions) equals the numpy
    # reference decode with the first k components: the stream is in order and complete
    w = h = 8
    y, x = np.mgrid[0:h, 0:w]
    uv = np.stack([(x.ravel() + 0.5) / w, (y.ravel() + 0.5) / h], 1) * 1.3
    v = sampling.angles_to_dirs(np.array([35.0]), np.array([20.0]))[0].astype(float)
    l = sampling.angles_to_dirs(np.array([50.0]), np.array([250.0]))[0].astype(float)

    def probe_error(k):
        got = f32_image(page.evaluate(f"window.miBtf.probe({w}, {h}, {v.tolist()}, {l.tolist()}, [1.3, 1.3])"), h, w)
        ref = decode(p, uv, np.tile(v, (len(uv), 1)), np.tile(l, (len(uv), 1)), components=k)
        return np.abs(got.reshape(-1, 3) - ref).max(), np.abs(ref - decode_full).max()

    decode_full = decode(p, uv, np.tile(v, (len(uv), 1)), np.tile(l, (len(uv), 1)))
    errors = [np.sqrt(np.mean((f32_image(page.evaluate("window.miBtf.snapshot(96, 96)"), 96, 96) - full) ** 2))]
    probes = [probe_error(1)]
    for k in range(2, c + 1):
        page.evaluate(f"window.miBtf.startStream({cloth_btfz.stem!r}, {k}, {k})")
        errors.append(np.sqrt(np.mean((f32_image(page.evaluate("window.miBtf.snapshot(96, 96)"), 96, 96) - full) ** 2)))
        probes.append(probe_error(k))
    st = page.evaluate("window.miBtf.state")
    assert st["percent"] == 100 and st["received"] == total and st["components"] == c
    assert errors[-1] == 0.0                                  # identical to the one-piece load
    assert all(b <= a * 1.05 for a, b in zip(errors, errors[1:])), errors
    assert errors[0] > 0
    for k, (shader_vs_ref, ref_vs_full) in enumerate(probes, start=1):
        assert shader_vs_ref < 2e-3, (k, shader_vs_ref)        # the prefix k, not another one
        assert k == c or ref_vs_full > 4 * shader_vs_ref or ref_vs_full < 1e-4, (k, ref_vs_full)
    print(f"first preview after {first} of {total} bytes ({100 * first / total:.1f} %); "
          f"RMSE vs full: {[round(float(e), 5) for e in errors]}")
    assert not page.errors


def test_page_streams_on_open(page, cloth_btfz):
    page.goto(page.url.split("?")[0] + f"?material={cloth_btfz.stem}")
    page.wait_for_function("window.miBtf && window.miBtf.state.done", timeout=60000)
    st = page.evaluate("window.miBtf.state")
    assert st["percent"] == 100 and st["frames"] >= 1
    assert "components 8 / 8" in page.inner_text("#status")
