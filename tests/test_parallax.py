"""Parallax height (docs/format.md §3.9): estimated at compression time, stored, and used
by the decoders. The oracle is an analytic BTF whose every view is one smooth periodic
pattern shifted by h·t(v), as a flat material at height h above the rectification plane
shows it, under a Lambertian light term."""
from pathlib import Path

import numpy as np
import pytest

from mi_btf import sampling
from mi_btf.raw import RawBTF

RES = 32


def pattern(x, y):
    """A smooth periodic test image over the unit tile (positive)."""
    return (1.0 + 0.5 * np.sin(2 * np.pi * x) * np.cos(2 * np.pi * 2 * y)
            + 0.3 * np.cos(2 * np.pi * (x + 3 * y)))


def lambert(light):
    """(Lt,) ρ/π cos θ_l with ρ = 0.5, the stored value's light term."""
    return 0.5 / np.pi * np.maximum(np.asarray(light, np.float64)[:, 2], 0.0)


def texel_centres(res: int):
    """(x, y), each (res, res): the tile coordinates of the texel centres, (i + ½) / res."""
    c = (np.arange(res) + 0.5) / res
    y, x = np.meshgrid(c, c, indexing="ij")
    return x, y


def shifted_btf(h0: float) -> RawBTF:
    """The UBO2003-sampled analytic BTF of a flat pattern at height h0: view v shows
    pattern(p + h0 t(v)) at texel p, t(d) = (d_x, d_y) / d_z."""
    dirs = sampling.directions("ubo2003").astype(np.float64)
    x, y = texel_centres(RES)
    t = dirs[:, :2] / dirs[:, 2:]
    img = pattern(x[None] + h0 * t[:, 0, None, None], y[None] + h0 * t[:, 1, None, None])      # (V, H, W)
    vals = img[:, None, :, :, None] * lambert(dirs)[None, :, None, None, None] * np.array([1.0, 0.8, 0.6])
    return RawBTF(vals.astype(np.float32), dirs.astype(np.float32), dirs.astype(np.float32))


@pytest.mark.parametrize("h0", [0.04, -0.03, 0.0])
def test_compress_finds_the_height_the_views_were_shifted_by(h0):
    """--parallax estimates h from the compressed factors within 1e-3 tile widths of the one
    height the views were shifted by, and stores it at every texel: a per-texel map that
    varies less than MAP_MIN_STD is stored as the tile's height."""
    from compress import compress
    from mi_btf.packed import read_packed
    tensors, meta = compress(shifted_btf(h0), components=4, progress=False, parallax=True)
    assert meta["coding"]["chunks"]["parallax_height"]
    import tempfile

    from mi_btf.packed import write_packed
    with tempfile.TemporaryDirectory() as d:
        p = read_packed(write_packed(Path(d) / "s.btfz", tensors, meta))
        assert p.parallax_height.shape == (RES, RES) and p.parallax_height.dtype == np.float32
        assert np.all(p.parallax_height == p.parallax_height[0, 0])
        assert abs(float(p.parallax_height[0, 0]) - h0) < 1e-3, p.parallax_height[0, 0]


def test_the_estimate_does_not_depend_on_the_light_term_or_scale():
    """estimate_height on the views' images directly: the same h for any positive scale of
    each view (the images are mean-normalised)."""
    from compress.parallax import estimate_height
    raw = shifted_btf(0.05)
    imgs = np.asarray(raw.values[:, 0, :, :, 0], np.float64).reshape(len(raw.view_dirs), -1)
    scale = np.random.default_rng(0).uniform(0.2, 5.0, len(imgs))[:, None]
    a = estimate_height(imgs, raw.view_dirs, RES, RES)
    b = estimate_height(imgs * scale, raw.view_dirs, RES, RES)
    assert abs(a - 0.05) < 1e-3 and abs(a - b) < 1e-6


def relief(x, y):
    """A periodic height field (tile widths): 0.05 ± 0.04."""
    return 0.05 + 0.04 * np.sin(2 * np.pi * x) * np.cos(2 * np.pi * y)


def seen(p, t):
    """(N, 2) the point x = p + relief(x) t that a view of parallax direction t (N, 2) or (2,)
    sees at p (N, 2): the fixed point, iterated to convergence (the map contracts where
    |∇relief| |t| < 1: here up to θ = 75°)."""
    x = np.array(p, np.float64)
    for _ in range(60):
        x = p + relief(x[..., 0], x[..., 1])[..., None] * t
    return x


def relief_btf(res: int) -> RawBTF:
    """The UBO2003-sampled analytic BTF of the pattern on the relief: view v shows
    pattern(x) at texel p, with x the point of :func:`seen`."""
    dirs = sampling.directions("ubo2003").astype(np.float64)
    x, y = texel_centres(res)
    p = np.stack([x, y], -1)
    t = dirs[:, :2] / dirs[:, 2:]
    img = np.stack([pattern(*np.moveaxis(seen(p, t[v]), -1, 0)) for v in range(len(dirs))])
    vals = img[:, None, :, :, None] * lambert(dirs)[None, :, None, None, None] * np.array([1.0, 0.8, 0.6])
    return RawBTF(vals.astype(np.float32), dirs.astype(np.float32), dirs.astype(np.float32))


def test_a_varying_height_is_estimated_per_texel_and_decoded_at_the_point_seen():
    """On a relief of 0.05 ± 0.04 tile widths (64², views shifted point by point):
    estimate_height_map recovers the relief within a fifth of its own spread (RMS), and a
    query between the measured views at θ 40–60° decoded with that map (the fixed-point
    steps of docs/format.md §3.9) lies within 0.8 % of the peak of the analytic value,
    less than half the error of the relief's mean height at every texel, and less than
    without the steps (h read at uv itself)."""
    import mi_btf.decode as dec
    from compress.parallax import estimate_height_map
    from mi_btf.decode import decode_raw
    from mi_btf.interp import triangulate
    res = 64
    raw = relief_btf(res)
    x, y = texel_centres(res)
    truth = relief(x, y)
    imgs = np.asarray(raw.values[:, 0, :, :, 0], np.float64).reshape(len(raw.view_dirs), -1)
    hmap = estimate_height_map(imgs, raw.view_dirs, res, res)
    assert np.sqrt(np.mean((hmap - truth) ** 2)) < 0.2 * truth.std(), np.sqrt(np.mean((hmap - truth) ** 2))
    vt, lt = triangulate(raw.view_dirs), triangulate(raw.light_dirs)
    uv, view, light = _queries(3000, 3, 60, theta_min=40)
    xs = seen(uv, view[:, :2] / view[:, 2:])
    want = (pattern(xs[:, 0], xs[:, 1]) * lambert(light))[:, None] * [1.0, 0.8, 0.6]
    peak = np.abs(want).max()
    err = lambda m: np.abs(decode_raw(raw, vt, lt, uv, view, light, parallax_height=m.astype(np.float32)) - want).max()
    with_map = err(hmap)
    assert with_map < 0.008 * peak, with_map / peak
    assert with_map < 0.5 * err(np.full_like(hmap, truth.mean()))
    steps, dec.PARALLAX_STEPS = dec.PARALLAX_STEPS, 0
    try:
        at_uv = err(hmap)
    finally:
        dec.PARALLAX_STEPS = steps
    assert with_map < 0.5 * at_uv, (with_map / peak, at_uv / peak)


def test_compress_stores_the_map_of_a_varying_relief(tmp_path):
    """Through the encoder (the images of the compressed factors): a relief of 0.05 ± 0.04
    at 32² is stored as a map, not one height (whose RMS error would be the relief's whole
    spread), within 0.3 of its spread (RMS; the 2-texel window, 1/16 of the tile here,
    flattens the relief's peaks a little)."""
    from compress import compress
    from mi_btf.packed import read_packed, write_packed
    res = 32
    tensors, meta = compress(relief_btf(res), components=4, progress=False, parallax=True)
    truth = relief(*texel_centres(res))
    h = read_packed(write_packed(tmp_path / "r.btfz", tensors, meta)).parallax_height.astype(np.float64)
    assert np.sqrt(np.mean((h - truth) ** 2)) < 0.3 * truth.std(), np.sqrt(np.mean((h - truth) ** 2))


def _queries(n, seed, theta_max, theta_min=0):
    rng = np.random.default_rng(seed)
    tv = np.radians(rng.uniform(theta_min, theta_max, n))
    pv = rng.uniform(0, 2 * np.pi, n)
    view = np.stack([np.sin(tv) * np.cos(pv), np.sin(tv) * np.sin(pv), np.cos(tv)], 1)
    tl = np.radians(rng.uniform(0, 70, n))
    pl = rng.uniform(0, 2 * np.pi, n)
    light = np.stack([np.sin(tl) * np.cos(pl), np.sin(tl) * np.sin(pl), np.cos(tl)], 1)
    return rng.random((n, 2)) * 2 - 0.5, view, light


def test_decoding_with_the_height_sees_the_point_the_query_sees():
    """At views between the measured ones (θ_view up to 70°), the raw BTF decoded with its
    height equals the analytic value pattern(uv + h t(q)) · ρ/π cos θ_l within 2 % of the
    peak (bilinear filtering of a smooth image); without the height the blend of shifted
    views is at least 4 times further off."""
    from mi_btf.decode import decode_raw
    from mi_btf.interp import triangulate
    h0 = 0.08
    raw = shifted_btf(h0)
    vt, lt = triangulate(raw.view_dirs), triangulate(raw.light_dirs)
    uv, view, light = _queries(3000, 3, 70)
    t = view[:, :2] / view[:, 2:]
    want = (pattern(uv[:, 0] + h0 * t[:, 0], uv[:, 1] + h0 * t[:, 1]) * lambert(light))[:, None] * [1.0, 0.8, 0.6]
    hmap = np.full((RES, RES), h0, np.float32)
    with_h = np.abs(decode_raw(raw, vt, lt, uv, view, light, parallax_height=hmap) - want)
    without = np.abs(decode_raw(raw, vt, lt, uv, view, light) - want)
    peak = np.abs(want).max()
    assert with_h.max() < 0.02 * peak, with_h.max() / peak
    assert np.sqrt(np.mean(without ** 2)) > 4 * np.sqrt(np.mean(with_h ** 2))


def test_a_packed_file_decodes_with_its_height(cloth_parallax, cloth_flat):
    """The file's height is the map it was given; decoding it equals fetching each view vertex
    at uv + h_q (t(q) − t(v)) from the same layers, h_q after 2 steps h ← h(uv + h t(q)) from
    h(uv) (docs/format.md §3.9), computed here from the formula with the map sampled
    bilinearly by hand."""
    from conftest import height_map
    from mi_btf.decode import decode, interpolate, packed_fetch, texel_taps
    from mi_btf.interp import lookup
    from mi_btf.packed import read_packed
    p = read_packed(cloth_parallax)
    assert np.array_equal(p.parallax_height, height_map(16, 16))
    flat = read_packed(cloth_flat)
    assert flat.parallax_height is None
    uv, view, light = _queries(400, 5, 85)
    got = decode(p, uv, view, light)
    # by hand: h at uv, bilinear with wrap-around; t with z floored at 0.01
    H = p.parallax_height.astype(np.float64)
    g = lambda r, c: H[r % 16, c % 16]

    def h_at(q):
        x, y = q[:, 0] * 16 - 0.5, q[:, 1] * 16 - 0.5
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - x0, y - y0
        return ((1 - fx) * (1 - fy) * g(y0, x0) + fx * (1 - fy) * g(y0, x0 + 1) + (1 - fx) * fy * g(y0 + 1, x0)
                + fx * fy * g(y0 + 1, x0 + 1))
    tq = view[:, :2] / np.maximum(view[:, 2:], 0.01)
    hq = h_at(uv)
    for _ in range(2):
        hq = h_at(uv + hq[:, None] * tq)
    vi, _ = lookup(p.view_tri, view)
    fetch = packed_fetch(p)
    # the reference's blend with one vertex's taps swapped in at a time: only vertex a's uv moves
    total = np.zeros_like(got)
    for a in range(3):
        va = np.asarray(p.view_dirs, np.float64)[vi[:, a]]
        uva = uv + hq[:, None] * (tq - va[:, :2] / va[:, 2:])

        def fetch_a(v, l, rows, cols, wts, _a=a, _uva=uva):
            return fetch(v, l, *texel_taps(_uva, 16, 16)) if np.array_equal(v, vi[:, _a]) else 0.0 * fetch(
                v, l, rows, cols, wts)
        total += interpolate(fetch_a, p.view_tri, p.light_tri, p.light_dirs, uv, view, light, 16, 16)
    assert np.abs(got - total).max() <= 1e-7 * np.abs(got).max()
    assert np.abs(got - decode(flat, uv, view, light)).max() > 0.01 * np.abs(got).max()


def test_parallax_options_are_checked(cloth_raw, tmp_path):
    from compress import compress_file
    with pytest.raises(ValueError, match=r"--parallax writes version-2 files \(version 1 has no height\)"):
        compress_file(cloth_raw, tmp_path / "a.btfz", version=1, parallax=True, progress=False)
    for bad in (np.zeros((16, 15)), np.full((16, 16), np.nan), np.full((16, 16), 1.5)):
        with pytest.raises(ValueError, match=r"a height map must be \(16, 16\) finite values within ±1.0 tile"):
            compress_file(cloth_raw, tmp_path / "b.btfz", parallax=bad, progress=False)
    assert not list(tmp_path.iterdir())


def test_cli_parallax_flag_and_the_server_sends_the_height(cloth_raw, tmp_path, capsys):
    """`mi-btf compress` stores the estimate by default (format version 2); --no-parallax and
    --format-version 1 store none, --parallax with version 1 is refused; the stream's header
    lists the height among the tables, with its logical dtype and shape."""
    from mi_btf.cli import main
    from mi_btf.packed import read_packed
    from mi_btf.server import load_material
    out = tmp_path / "c.btfz"
    assert main(["compress", str(cloth_raw), "-o", str(out), "-q"]) == 0
    p = read_packed(out)
    assert p.parallax_height is not None and 0.0 < float(p.parallax_height[0, 0]) < 0.1    # the cloth lies above its plane
    for flags in (["--no-parallax"], ["--format-version", "1"]):
        assert main(["compress", str(cloth_raw), "-o", str(tmp_path / "n.btfz"), "-q", *flags]) == 0
        assert read_packed(tmp_path / "n.btfz").parallax_height is None
    capsys.readouterr()
    assert main(["compress", str(cloth_raw), "-o", str(tmp_path / "v1.btfz"), "-q", "--parallax",
                 "--format-version", "1"]) != 0
    assert "--parallax writes version-2 files (version 1 has no height)" in capsys.readouterr().err
    assert not (tmp_path / "v1.btfz").exists()
    m = load_material(out)
    assert m.tensors["parallax_height"]["dtype"] == "F32" and m.tensors["parallax_height"]["shape"] == [16, 16]
    names = list(m.tensors)
    assert names.index("light_grid") < names.index("parallax_height") < names.index("preview")


def test_bsdf_raw_mode_decodes_with_the_height_of_a_packed_file(cloth_raw, cloth_parallax, cloth_flat, variant):
    """`height_from` (raw mode, for `mi-btf compare`): eval equals the numpy reference's
    decode_raw with that file's height (and, by default, the filter that file's varying map
    chooses: bicubic, docs/format.md §3.5), × cos θ handled as for every eval (value · scale);
    the packed mode refuses it, as a file without a height does."""
    import mitsuba as mi

    import mi_btf
    from conftest import mi_eval, random_queries
    from mi_btf.decode import decode_raw
    from mi_btf.interp import triangulate
    from mi_btf.packed import read_packed
    from mi_btf.raw import open_raw
    mi_btf.register()
    raw = open_raw(cloth_raw)
    bsdf = mi.load_dict({"type": "btf", "raw": str(cloth_raw), "height_from": str(cloth_parallax)})
    uv, wv, wl = (np.asarray(x, np.float32) for x in random_queries(300, seed=8))
    want = np.maximum(decode_raw(raw, triangulate(raw.view_dirs), triangulate(raw.light_dirs), uv, wv, wl,
                                 filter="bicubic", parallax_height=read_packed(cloth_parallax).parallax_height), 0)
    got = mi_eval(bsdf, uv, wv, wl)
    assert np.abs(got - want).max() <= 1e-5 * want.max()
    plain = mi_eval(mi.load_dict({"type": "btf", "raw": str(cloth_raw)}), uv, wv, wl)
    assert np.abs(plain - want).max() > 0.01 * want.max()
    with pytest.raises(Exception, match="btf: height_from applies to a raw BTF; a packed file holds its own height"):
        mi.load_dict({"type": "btf", "filename": str(cloth_parallax), "height_from": str(cloth_parallax)})
    with pytest.raises(Exception, match="holds no parallax height"):
        mi.load_dict({"type": "btf", "raw": str(cloth_raw), "height_from": str(cloth_flat)})


def test_compare_asks_for_the_height_parameter_a_user_scene_lacks(cloth_raw, cloth_parallax, tmp_path):
    from mi_btf.render import compare
    scene = tmp_path / "card.xml"
    scene.write_text((Path(__file__).resolve().parent.parent / "scenes" / "sample_card.xml").read_text()
                     .replace('<string name="height_from" value="$height_from"/>', ""))
    with pytest.raises(ValueError, match=r'give the scene\'s btf BSDF <string name="height_from"'):
        compare(scene, cloth_parallax, raw=cloth_raw, out_dir=tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_a_dfmf_file_converts_with_the_height_of_its_views(tmp_path):
    """The direct DFMF conversion estimates the height from its own factors as the raw path
    does: the shifted analytic BTF, exported as DFMF, converts with h within 1e-3."""
    from compress.encoder import compress_files
    from mi_btf.formats import write_bonn_btf
    from mi_btf.packed import read_packed
    from mi_btf.raw import write_raw
    raw = shifted_btf(0.04)
    write_raw(tmp_path / "s.raw", raw.values, raw.view_dirs, raw.light_dirs)
    btf = write_bonn_btf(tmp_path / "s.raw", tmp_path / "s.btf", components=12, progress=False)
    compress_files([btf], [tmp_path / "s.btfz"], components=6, progress=False)
    h = read_packed(tmp_path / "s.btfz").parallax_height
    assert h is not None and abs(float(h[0, 0]) - 0.04) < 1e-3, h[0, 0]


def test_the_estimate_block_averages_large_tiles_to_the_same_height():
    """A 256² tile (block-averaged to 64² before the Fourier alignment, so that memory is
    bounded by ALIGN_SIDE, not by the texture): the height within 1e-3, from the images of
    the views alignment_views picks (the nadir and those within 60°) alone."""
    from compress.parallax import alignment_views, estimate_height
    dirs = sampling.directions("ubo2003").astype(np.float64)
    views = alignment_views(dirs)
    assert 1 < len(views) < len(dirs) and int(np.argmax(dirs[:, 2])) in views
    res, h0 = 256, 0.05
    x, y = texel_centres(res)
    t = dirs[views, :2] / dirs[views, 2:]
    img = pattern(x[None] + h0 * t[:, 0, None, None], y[None] + h0 * t[:, 1, None, None]).reshape(len(views), -1)
    assert abs(estimate_height(img, dirs[views], res, res) - h0) < 1e-3
