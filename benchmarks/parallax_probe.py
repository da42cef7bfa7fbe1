"""Probe for the parallax correction, from before it entered the format: does a per-texel
height estimated from the BTF itself make the blend of neighbouring views closer to the
microgeometry ground truth at grazing views? numpy only. On the cloth its per-texel estimate
came out no better than one height per tile. It reads the height at the query's uv; the
format's writer now estimates a map that the decoders read at the point the query sees,
which helps where the relief varies, as on the stone (compress/parallax.py, docs/format.md
§3.9); the decoders' own table is benchmarks/parallax_bench.py.

A point at height h (tile units) above the reference plane appears in the rectified image of
view d at p − h·t(d), t(d) = (d_x, d_y) / d_z. A query pixel p_q of view q therefore shows
the point p_q + h·t(q), which view vertex a shows at p_q + h·(t(q) − t(a)).

Height: per texel, the h of a grid in [−0.12, 0.12] that best aligns every view's
light-averaged, mean-normalised image with the nadir view after that shift (squared
difference, summed over views with θ ≤ 60°, smoothed over 3 × 3 texels before the argmin).
Then, at random (view, light) pairs with θ_view in each band: the raw BTF interpolated as
today (`mi_btf.decode.decode_raw`) and with each view vertex fetched at the shifted uv,
against the ground truth rendered at the same directions, and with the shift rounded to whole
texels. Reported: relative RMSE per texel and of the tile mean, per θ_view band.

Usage: python benchmarks/parallax_probe.py [--res 32] [--spp 64] [--pairs 120]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CACHE, parse_args, save, table  # noqa: E402

BANDS = ((0, 45), (45, 60), (60, 75))


def bilinear(img, x, y):
    """img (..., H, W) sampled at texel coordinates x, y (texel centres at integers), wrapping."""
    h, w = img.shape[-2:]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    g = lambda yy, xx: img[..., yy % h, xx % w]
    return ((1 - fx) * (1 - fy) * g(y0, x0) + fx * (1 - fy) * g(y0, x0 + 1)
            + (1 - fx) * fy * g(y0 + 1, x0) + fx * fy * g(y0 + 1, x0 + 1))


def estimate_height(vals, view_dirs, candidates):
    """(H, W) height (tile units) of every texel: the candidate that best aligns the views."""
    lum = vals.mean(axis=(1, 4))                                        # (V, H, W): light- and RGB-mean
    lum = lum / lum.mean(axis=(1, 2), keepdims=True)
    v_count, h, w = lum.shape
    use = [v for v in range(v_count) if view_dirs[v, 2] >= np.cos(np.radians(60))]
    nadir = int(np.argmax(view_dirs[:, 2]))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    err = np.zeros((len(candidates), h, w))
    for i, c in enumerate(candidates):
        for v in use:
            t = view_dirs[v, :2] / view_dirs[v, 2]
            shifted = bilinear(lum[v], xx - c * t[0] * w, yy - c * t[1] * h)     # M_v(p − h t_v)
            err[i] += (shifted - lum[nadir]) ** 2
    k = np.ones(3) / 3                                                  # 3 × 3 box, wrapping
    for axis in (1, 2):
        err = sum(np.roll(err, s, axis=axis) * k[s + 1] for s in (-1, 0, 1))
    return np.asarray(candidates)[np.argmin(err, axis=0)]


def shifted_decode(vals, view_tri, light_tri, view_dirs, light_dirs, height, uv, view, light, whole=False):
    """decode_raw with each view vertex fetched at uv + h (t(q) − t(a)) (tile units); with
    `whole`, the shift rounded to whole texels (no resampling blur, at most half a texel off)."""
    from mi_btf.decode import texel_taps
    from mi_btf.interp import cosine_weights, lookup
    _, _, h, w, _ = vals.shape
    vi, wv = lookup(view_tri, view)
    li, wl = lookup(light_tri, light)
    wl = cosine_weights(li, wl, light, light_dirs)
    hq = bilinear(height, uv[:, 0] * w - 0.5, uv[:, 1] * h - 0.5)
    tq = view[:, :2] / np.maximum(view[:, 2:], 1e-6)
    out = np.zeros((len(uv), 3))
    for a in range(3):
        da = view_dirs[vi[:, a]]
        ta = da[:, :2] / np.maximum(da[:, 2:], 1e-6)
        shift = hq[:, None] * (tq - ta)
        if whole:
            shift = np.rint(shift * [w, h]) / [w, h]
        rows, cols, wts = texel_taps(uv + shift, h, w)
        for b in range(3):
            val = sum(wts[:, j, None] * vals[vi[:, a], li[:, b], rows[:, j], cols[:, j]] for j in range(rows.shape[1]))
            out += (wv[:, a] * wl[:, b])[:, None] * val
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--pairs", type=int, default=120, help="random (view, light) pairs per θ_view band")
    a = parse_args(ap)
    from mi_btf.decode import decode_raw
    from mi_btf.env import set_variant
    from mi_btf.interp import triangulate
    from mi_btf.raw import open_raw
    from mi_btf.synth.render import render_pairs, synth_raw
    set_variant()
    path = CACHE / f"horizon_cloth{a.res}_{a.spp}.raw"
    if not (path / "btf.json").is_file():
        synth_raw("cloth", path, res=a.res, spp=a.spp, progress=True)
    raw = open_raw(path)
    vals = raw.array().astype(np.float64)
    vd, ld = np.asarray(raw.view_dirs, np.float64), np.asarray(raw.light_dirs, np.float64)
    view_tri, light_tri = triangulate(vd), triangulate(ld)
    height = estimate_height(vals, vd, np.linspace(-0.12, 0.12, 49))
    print(f"height: mean {height.mean():+.4f}, std {height.std():.4f} tile units", file=sys.stderr)
    rng = np.random.default_rng(5)
    texels = a.res * a.res
    ys, xs = np.mgrid[0:a.res, 0:a.res]
    uv = np.stack([(xs.ravel() + 0.5) / a.res, (ys.ravel() + 0.5) / a.res], 1)
    rows = []
    for lo, hi in BANDS:
        tv = np.radians(rng.uniform(lo, hi, a.pairs))
        pv = rng.uniform(0, 2 * np.pi, a.pairs)
        tl = np.arccos(rng.uniform(np.cos(np.radians(75)), 1, a.pairs))
        pl = rng.uniform(0, 2 * np.pi, a.pairs)
        view = np.stack([np.sin(tv) * np.cos(pv), np.sin(tv) * np.sin(pv), np.cos(tv)], 1)
        light = np.stack([np.sin(tl) * np.cos(pl), np.sin(tl) * np.sin(pl), np.cos(tl)], 1)
        gt = render_pairs("cloth", view, light, res=a.res, spp=a.spp, seed=3).astype(np.float64)   # (P, H, W, 3)
        errs = {"today": [], "parallax": [], "whole": []}
        for i in range(a.pairs):
            vq, lq = np.tile(view[i], (texels, 1)), np.tile(light[i], (texels, 1))
            ref = gt[i].reshape(-1, 3)
            errs["today"].append(decode_raw(raw, view_tri, light_tri, uv, vq, lq) - ref)
            errs["parallax"].append(shifted_decode(vals, view_tri, light_tri, vd, ld, height, uv, vq, lq) - ref)
            errs["whole"].append(shifted_decode(vals, view_tri, light_tri, vd, ld, height, uv, vq, lq, True) - ref)
        ref_all = gt.reshape(a.pairs, -1, 3)
        rms = np.sqrt(np.mean(ref_all ** 2))
        rms_mean = np.sqrt(np.mean(ref_all.mean(axis=1) ** 2))
        row = {"band": f"{lo}–{hi}°", "pairs": a.pairs}
        for key, e in errs.items():
            e = np.stack(e)                                                 # (P, texels, 3)
            row[f"{key}_texel"] = 100 * np.sqrt(np.mean(e ** 2)) / rms
            row[f"{key}_mean"] = 100 * np.sqrt(np.mean(e.mean(axis=1) ** 2)) / rms_mean
        rows.append(row)
        print(f"  θ_view {lo}–{hi}°: {row}", file=sys.stderr)
    text = (f"Parallax probe (numpy, not in the format): cloth {a.res}² at {a.spp} spp, per-texel height "
            f"estimated from the BTF (mean {height.mean():+.4f}, std {height.std():.4f} tile units); random "
            f"(view, light) pairs against the ground truth at {a.spp} spp, relative RMSE in %:\n\n"
            + table(rows, [("band", "θ_view", "s"), ("pairs", "pairs", "d"),
                           ("today_texel", "today, per texel", ".1f"), ("parallax_texel", "with height, per texel", ".1f"),
                           ("whole_texel", "whole-texel shift, per texel", ".1f"),
                           ("today_mean", "today, tile mean", ".1f"), ("parallax_mean", "with height, tile mean", ".1f"),
                           ("whole_mean", "whole-texel shift, tile mean", ".1f")]))
    save("parallax_probe", rows, text)


if __name__ == "__main__":
    main()
