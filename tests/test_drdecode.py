"""The Dr.Jit decoders called directly, at their defaults and with each option, against the
numpy reference (mi_btf.decode) evaluated on the values the device holds (float16 R, and
float16 L for an 8-bit file), so that only float32 arithmetic separates the two."""
import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import random_queries
from mi_btf import decode as ref
from mi_btf.interp import WALK_STEPS, _walk, locate
from mi_btf.packed import read_packed


@pytest.fixture(scope="module")
def dd(variant):
    from mi_btf import drdecode
    return drdecode


def as_on_device(p, half: bool):
    """A stand-in for PackedBTF p with the layers and R rounded as packed_to_device stores them."""
    lay = p.layers()
    lay = lay.astype(np.float16).astype(np.float32) if half else lay.astype(np.float32)
    r = np.asarray(p.R, np.float16).astype(np.float32)
    return SimpleNamespace(L=lay, R=r, layers=lambda c=None: lay if c is None else lay[: c + 1],
                           view_subset=p.view_subset, view_tri=p.view_tri, light_tri=p.light_tri,
                           light_dirs=p.light_dirs, view_dirs=p.view_dirs, parallax_height=p.parallax_height)


def queries(mi, n, seed):
    uv, wv, wl = (np.asarray(x, np.float32) for x in random_queries(n, seed=seed))
    return ((uv, wv, wl), mi.Point2f(uv[:, 0], uv[:, 1]), mi.Vector3f(*wv.T), mi.Vector3f(*wl.T))


def host(c) -> np.ndarray:
    return np.asarray(c.numpy(), np.float64).T


def close(got, want, rtol=1e-5):
    assert np.abs(got - want).max() <= rtol * np.abs(want).max(), np.abs(got - want).max() / np.abs(want).max()


@pytest.mark.parametrize("which", ["decode", "decode_packets"])
@pytest.mark.parametrize("file", ["cloth_flat", "cloth_btfz", "cloth_parallax"])
def test_device_decoders_at_their_defaults_match_numpy(dd, request, file, which):
    """Every default (all components, bilinear, every lane active, the view looked up), for a
    file without a parallax height, with the estimated one (the default) and with a varying
    map (docs/format.md §3.9)."""
    import mitsuba as mi
    p = read_packed(request.getfixturevalue(file))
    assert (p.parallax_height is None) == (file == "cloth_flat")
    data = dd.packed_to_device(p)
    (uv, wv, wl), *args = queries(mi, 500, seed=11)
    got = dd.decode(data, *args) if which == "decode" else dd.decode_packets(data, dd.packets_of(data), *args)
    close(host(got), ref.decode(as_on_device(p, half=True), uv, wv, wl))


@pytest.mark.parametrize("components", [None, 3, 0])
def test_packets_with_a_mean_row_other_than_one_match_numpy(dd, cloth_parallax, components):
    """The packet copy leaves R[0] out where it is 1 (the format's mean row) and keeps it
    where it is not (R changed through mi.traverse): both decode what numpy decodes."""
    import mitsuba as mi
    p = read_packed(cloth_parallax)
    data = dd.packed_to_device(p)
    r = np.asarray(data.R.numpy()).copy()                                 # (V, Lt, C+1, 3) float16
    assert np.all(r[:, :, 0] == 1) and dd.packets_of(data).r0 == 1
    r[:, :, 0] *= np.random.default_rng(3).uniform(0.5, 1.5, r.shape[:2] + (3,)).astype(np.float16)
    moved = dataclasses.replace(data, R=dd._jit_module().TensorXf16(r))
    packets = dd.packets_of(moved)
    assert packets.r0 == 0
    (uv, wv, wl), *args = queries(mi, 400, seed=13)
    on_device = as_on_device(p, half=True)
    on_device.R = r.astype(np.float32).transpose(2, 0, 1, 3)
    want = ref.decode(on_device, uv, wv, wl, components=components)
    close(host(dd.decode_packets(moved, packets, *args, components=components)), want)


@pytest.mark.parametrize("which", ["decode", "decode_packets"])
@pytest.mark.parametrize("components, filter", [(3, "bilinear"), (0, "nearest"), (None, "nearest"), (None, "bicubic"),
                                                (2, "bicubic")])
@pytest.mark.parametrize("file", ["cloth_flat", "cloth_parallax"])
def test_device_decoders_options_match_numpy(dd, request, file, which, components, filter):
    """Fewer components, nearest texels, the bicubic filter; a lookup passed in as `view` is the one it would make;
    lanes masked off give 0 and leave the others as they were."""
    import mitsuba as mi
    p = read_packed(request.getfixturevalue(file))
    data = dd.packed_to_device(p, precision="single")
    (uv, wv, wl), uvd, wvd, wld = queries(mi, 400, seed=12)
    run = ((lambda *a, **k: dd.decode(data, *a, **k)) if which == "decode" else
           (lambda *a, **k: dd.decode_packets(data, dd.packets_of(data), *a, **k)))
    want = ref.decode(as_on_device(p, half=False), uv, wv, wl, components=components, filter=filter)
    close(host(run(uvd, wvd, wld, components=components, filter=filter)), want)
    close(host(run(uvd, wvd, wld, components=components, filter=filter, view=dd.lookup(data.view, wvd))), want)
    mask = np.arange(len(uv)) % 3 != 0
    got = host(run(uvd, wvd, wld, components=components, filter=filter, active=mi.Bool(mask)))
    assert np.all(got[~mask] == 0)
    close(got[mask], want[mask])


@pytest.mark.parametrize("parallax", [False, True])
def test_raw_decoder_matches_numpy(dd, cloth_raw, parallax):
    """decode_raw at its defaults, with nearest texels, bicubic, and with a lookup passed in; without and
    with a parallax height map."""
    import mitsuba as mi
    from conftest import height_map
    from mi_btf.interp import triangulate
    from mi_btf.raw import open_raw
    raw = open_raw(cloth_raw)
    hm = height_map(16, 16) if parallax else None
    vt, lt = triangulate(raw.view_dirs), triangulate(raw.light_dirs)
    data = dd.raw_to_device(raw, vt, lt, parallax_height=hm)
    (uv, wv, wl), uvd, wvd, wld = queries(mi, 400, seed=13)
    close(host(dd.decode_raw(data, uvd, wvd, wld)), ref.decode_raw(raw, vt, lt, uv, wv, wl, parallax_height=hm))
    close(host(dd.decode_raw(data, uvd, wvd, wld, filter="nearest", view=dd.lookup(data.view, wvd))),
          ref.decode_raw(raw, vt, lt, uv, wv, wl, filter="nearest", parallax_height=hm))
    close(host(dd.decode_raw(data, uvd, wvd, wld, filter="bicubic")),
          ref.decode_raw(raw, vt, lt, uv, wv, wl, filter="bicubic", parallax_height=hm))


def test_an_unknown_filter_is_refused_as_by_the_reference(dd):
    import mitsuba as mi
    for call in (lambda: dd.texel_taps(mi.Point2f(0.5, 0.5), 4, 4, "cubic"),
                 lambda: ref.texel_taps(np.zeros((1, 2)), 4, 4, "cubic")):
        with pytest.raises(ValueError, match="filter must be 'bilinear', 'nearest' or 'bicubic', not 'cubic'"):
            call()


def test_device_walk_stops_after_as_many_steps_as_the_reference(dd, cloth_btfz):
    """From one start triangle for every direction (a 1 × 1 grid), most walks need more than
    WALK_STEPS steps; the device walk ends where the numpy walk of WALK_STEPS steps does,
    which is not where one more step would go."""
    import mitsuba as mi
    p = read_packed(cloth_btfz)
    tab = dd.Tables.from_numpy(p.view_tri, p.view_dirs)
    start = len(p.view_tri.index) - 1
    tab = dataclasses.replace(tab, grid=mi.UInt32([start]), grid_size=1)
    rng = np.random.default_rng(3)
    d = rng.normal(size=(2000, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.05
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    got = np.asarray(dd.locate(tab, mi.Vector3f(*d.T))[0])
    planes, t0 = p.view_tri.planes.astype(np.float64), np.full(len(d), start)
    want = _walk(planes, p.view_tri.adj, t0, d.astype(np.float64), WALK_STEPS)[0]
    one_more = _walk(planes, p.view_tri.adj, t0, d.astype(np.float64), WALK_STEPS + 1)[0]
    assert (want != one_more).mean() > 0.3 and (want != locate(p.view_tri, d)).mean() > 0.3
    assert (got == want).mean() > 0.99


def height_points(hmap, uv, view):
    """The uvs (N, 2) at which the height map is read for queries at uv seen from view:
    uv, then uv + h t(q) after each fixed-point step (docs/format.md §3.9)."""
    rows, cols = hmap.shape
    t = ref.parallax_t(view, rows, cols)
    points, q = [uv], uv
    for _ in range(ref.PARALLAX_STEPS):
        r, c, w = ref.texel_taps(q, rows, cols)
        q = uv + (hmap[r, c] * w).sum(axis=1)[:, None] * t
        points.append(q)
    return points


@pytest.mark.parametrize("side", ["view", "light"])
@pytest.mark.parametrize("file", ["cloth_flat", "cloth_parallax"])
def test_gradient_with_respect_to_a_direction_matches_finite_differences(dd, request, file, side):
    """d(decode)/d(direction) of the attached path (the edge distances taken again with the
    direction attached, and with a height the parallax-shifted uv) against central differences
    of the float64 reference, at queries whose triangles (and shifted texels, and the texels
    of every height-map read) do not change within the difference step (1e-5: near the horizon t ∝ 1/z bends fast)."""
    import drjit as dr
    import mitsuba as mi
    p = read_packed(request.getfixturevalue(file))
    data = dd.packed_to_device(p, precision="single")
    stand_in = as_on_device(p, half=False)
    (uv, wv, wl), uvd, wvd, wld = queries(mi, 300, seed=14)
    d = wvd if side == "view" else wld
    dr.enable_grad(d)
    out = dd.decode(data, uvd, wvd, wld)
    dr.backward(out.x + out.y + out.z)
    got = np.stack([np.asarray(dr.grad(c)) for c in (d.x, d.y, d.z)], axis=1).astype(np.float64)

    h, tri = 1e-5, p.view_tri if side == "view" else p.light_tri
    base = (wv if side == "view" else wl).astype(np.float64)
    fd, same = np.zeros_like(got), np.ones(len(base), bool)
    for k in range(3):
        f = []
        for sign in (1, -1):
            moved = base.copy()
            moved[:, k] += sign * h
            a, b = (moved, wl) if side == "view" else (wv, moved)
            f.append(ref.decode(stand_in, uv, a, b).sum(axis=1))
            same &= locate(tri, moved) == locate(tri, base)
            if p.parallax_height is not None and side == "view":        # the bilinear taps' kinks
                vi = ref.lookup(p.view_tri, base)[0]
                for i in range(3):
                    cell = lambda q: np.floor(ref.parallax_uv(p.parallax_height, p.view_dirs, uv, q)(vi[:, i]) * 16 - 0.5)
                    same &= (cell(moved) == cell(base)).all(axis=1)
                for q_a, q_b in zip(height_points(p.parallax_height, uv, moved), height_points(p.parallax_height, uv, base)):
                    same &= (np.floor(q_a * 16 - 0.5) == np.floor(q_b * 16 - 0.5)).all(axis=1)
        fd[:, k] = (f[0] - f[1]) / (2 * h)
    assert same.mean() > 0.8
    scale = np.abs(fd[same]).max()
    assert scale > 0 and np.abs(got[same] - fd[same]).max() <= 2e-3 * scale


def test_directions_of_any_length_or_below_the_horizon_decode_as_the_reference(dd, cloth_btfz):
    """The documented extension: z clamped to 0, then renormalized, whatever the length
    (here 0.3 to 3, a third of them below the horizon); the numpy reference does the same."""
    import mitsuba as mi
    p = read_packed(cloth_btfz)
    data = dd.packed_to_device(p, precision="single")
    (uv, wv, wl), uvd, _, _ = queries(mi, 400, seed=15)
    rng = np.random.default_rng(15)
    wv, wl = (w * rng.uniform(0.3, 3.0, (len(w), 1)).astype(np.float32) for w in (wv, wl))
    wv[::3, 2] *= -0.2
    wl[1::3, 2] *= -0.2
    got = host(dd.decode(data, uvd, mi.Vector3f(*wv.T), mi.Vector3f(*wl.T)))
    close(got, ref.decode(as_on_device(p, half=False), uv, wv, wl))


@pytest.mark.parametrize("filter, exact", [("bicubic", True), ("bilinear", False)])
def test_the_bicubic_filter_reproduces_a_quadratic_image_exactly(dd, filter, exact):
    """Catmull-Rom passes through every texel and reproduces quadratics: an image
    f(x, y) = 1 + 2x + 3y² + xy sampled at the texel centres (away from the wrap) is read
    back exactly between them by both decoders' taps, which bilinear filtering (exact only
    for bilinear functions) is not; at texel centres both give the texel."""
    import mitsuba as mi
    w = 32
    x = (np.arange(w) + 0.5) / w
    f = lambda u, v: 1 + 2 * u + 3 * v * v + u * v
    img = f(x[None, :], x[:, None])
    uv = np.random.default_rng(3).uniform(0.2, 0.8, (300, 2))
    rows, cols, wts = ref.texel_taps(uv, w, w, filter)
    assert np.allclose(wts.sum(axis=1), 1.0, atol=1e-12)
    err = np.abs((img[rows, cols] * wts).sum(axis=1) - f(uv[:, 0], uv[:, 1])).max()
    assert (err < 1e-12) if exact else (err > 1e-4)
    idx, tw = dd.texel_taps(mi.Point2f(*uv.astype(np.float32).T), w, w, filter)
    got = sum(np.asarray(t) * img.ravel()[np.asarray(i)] for i, t in zip(idx, tw))
    assert np.abs(got - f(uv[:, 0], uv[:, 1])).max() < (2e-5 if exact else 1.0)
    centres = ref.texel_taps(np.stack([x[[3, 17]], x[[9, 5]]], 1), w, w, filter)
    assert np.allclose((img[centres[0], centres[1]] * centres[2]).sum(axis=1), img[[9, 5], [3, 17]], atol=1e-12)
