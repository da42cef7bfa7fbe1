r"""Probe, not in the format: does a fitted GGX highlight per surface point, evaluated at the
query's exact half vector, with only the rest blended, bring the glossy samples' grazing
views closer to the ground truth?

The glossy samples' highlights are about as wide as the 15° spacing of the measured rings
(README, "Grazing views"), so the format's blend of 3 × 3 measured (view, light) pairs
spreads a measured mirror pair's peak over queries beside it. Here every surface point p
(the rectified texel of the nadir view; view v shows p at p − h* t(v), h* the tile's height,
docs/format.md §3.9) gets a highlight s_p, fitted to the channel-mean values of p over every
measured pair by least squares beside a nuisance term c_v cos θ_l, with (n, α) searched on a
grid of normals (slopes up to ±MAX_SLOPE in steps of SLOPE_STEP) and the roughnesses ALPHAS:

- "one lobe": one amplitude k ≥ 0 for all views, of the microfacet lobe
  .. math::  s(v, l) = k\, \frac{D_α(n \cdot h)\, G_1(n \cdot v)\, G_1(n \cdot l)\, F(v \cdot h)}{4\, n \cdot v}
  (GGX D, Smith G_1, Schlick's F with F_0 = 0.04; c is one for all views);
- "per-view amplitude": s(v, l) = a_v D_α(n · h), an amplitude a_v ≥ 0 (and c_v) per measured
  view, which takes whatever the view does to the peak (Fresnel, masking, the texel's own
  normal spread); a query's amplitude is the Hatka–Haindl blend of its view vertices'.

The query's value is then

.. math::  \hat f(uv, v, l) = \mathrm{HH}[f - s](uv, v, l) + s_{p_q}(v, l), \qquad p_q = uv + h_q\, t(v),

the format's blend (with the stored height, bilinear) of the raw minus every point's
highlight, plus the highlight of the point the query sees (bilinear over the four points
around p_q). Everything else is parallax_bench.py's: 64² raws at 64 spp, --pairs random pairs
per θ_view band up to 75° (angular_bench.py's pairs), ground truth at the same spp with another
sampling seed, relative RMSE per texel and of the tile mean (numpy only).

Measured: not kept (README, "Grazing views"). Results: benchmarks/results/lobe_probe.{json,md}.

Usage: python benchmarks/lobe_probe.py [--materials embossed,leather] [--pairs 60]
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import parse_args, save, table  # noqa: E402
from parallax_bench import default_filter, material_data, pairs_in, rel, texel_centres  # noqa: E402

BANDS = ((0, 45), (45, 60), (60, 75))
MAX_SLOPE = 0.8
SLOPE_STEP = 0.05
ALPHAS = (0.08, 0.1, 0.12, 0.14, 0.17, 0.2, 0.24, 0.3)
F0 = 0.04
MODELS = ("one", "view")


def ggx_d(nh, alpha):
    """GGX normal distribution D_α at cosines nh (0 below the horizon)."""
    a2 = alpha * alpha
    return np.where(nh > 0, a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2), 0.0)


def microfacet(n, alpha, v, l) -> np.ndarray:
    """(...) lobe D G_1 G_1 F / (4 n·v) of normals n (..., 3) and roughness alpha (...) at
    directions v, l (..., 3)."""
    h = v + l
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    nh, nv, nl = (np.sum(n * x, axis=-1) for x in (h, v, l))
    a2 = alpha * alpha

    def g1(c):
        c = np.maximum(c, 1e-6)
        return 2 * c / (c + np.sqrt(a2 + (1 - a2) * c * c))
    f = F0 + (1 - F0) * (1 - np.clip(np.sum(v * h, axis=-1), 0, 1)) ** 5
    ok = (nv > 0) & (nl > 0)
    return np.where(ok, ggx_d(nh, alpha) * g1(nv) * g1(nl) * f / (4 * np.maximum(nv, 1e-6)), 0.0)


def candidates():
    """(J, 3) normals and (J,) roughnesses of the grid."""
    s = np.arange(-MAX_SLOPE, MAX_SLOPE + 1e-9, SLOPE_STEP)
    px, py = np.meshgrid(s, s)
    n = np.stack([-px.ravel(), -py.ravel(), np.ones(px.size)], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.repeat(n, len(ALPHAS), axis=0), np.tile(np.asarray(ALPHAS), len(s) ** 2)


def half(v, l):
    h = v + l
    return h / np.linalg.norm(h, axis=-1, keepdims=True)


def aligned(vals, view_dirs, h: float) -> np.ndarray:
    """(V, L, T) float32 channel-mean values of every surface point p (T = H·W, row-major),
    read in view v at p − h t(v) (bilinear)."""
    from mi_btf.decode import parallax_t, texel_taps
    nv, nl, hh, ww, _ = vals.shape
    p, t = texel_centres(hh), parallax_t(view_dirs, hh, ww)
    out = np.empty((nv, nl, hh * ww), np.float32)
    for v in range(nv):
        rows, cols, wts = texel_taps(p - h * t[v], hh, ww)
        img = vals[v].mean(axis=3)                                # (L, H, W)
        out[v] = sum(wts[None, :, j] * img[:, rows[:, j], cols[:, j]] for j in range(rows.shape[1]))
    return out


def _ls2(yc, ys, cc, cs, ss):
    """Least squares of y on (c, s) from the products: (coefficient of c, of s, the fit's
    reduction of |y|², with s's coefficient held ≥ 0)."""
    det = cc * ss - cs * cs + 1e-20
    a, b = (yc * ss - ys * cs) / det, (ys * cc - yc * cs) / det
    return a, b, np.where(b > 0, a * yc + b * ys, yc * yc / cc)


def fit(al, view_dirs, light_dirs, model: str):
    """(normals (T, 3), roughness (T,), amplitudes (V, T)) of every point's highlight from
    aligned values al (V, L, T); "one": every view's amplitude is k times the microfacet
    lobe's shape, so the returned amplitude multiplies :func:`microfacet`, "view": it
    multiplies D_α alone."""
    nv, nl, t = al.shape
    vd, ld = np.asarray(view_dirs, np.float64), np.asarray(light_dirs, np.float64)
    n, alpha = candidates()
    c = np.maximum(ld[:, 2], 0)
    if model == "one":
        v, l = np.repeat(vd, nl, axis=0), np.tile(ld, (nv, 1))
        y = al.reshape(nv * nl, t).T                               # (T, N)
        cn = np.tile(c, nv).astype(np.float32)
        gain = np.full((t, len(n)), -np.inf, np.float32)
        for j0 in range(0, len(n), 1024):
            s = microfacet(n[j0:j0 + 1024, None], alpha[j0:j0 + 1024, None], v[None], l[None]).T.astype(np.float32)
            yc, ys = (y @ cn)[:, None], y @ s
            _, b, g = _ls2(yc, ys, cn @ cn, cn @ s, np.einsum("nj,nj->j", s, s))
            gain[:, j0:j0 + 1024] = np.where(b > 0, g, -np.inf)
        j = np.argmax(gain, axis=1)
        s = microfacet(n[j][None], alpha[j][None], v[:, None], l[:, None])      # (N, T)
        _, b, _ = _ls2(cn @ y.T, np.sum(y.T * s, 0), cn @ cn, cn @ s, np.sum(s * s, 0))
        return n[j], alpha[j], np.tile(np.maximum(b, 0), (nv, 1))
    gain = np.zeros((t, len(n)), np.float32)
    for v in range(nv):
        s = ggx_d(half(vd[v], ld) @ n.T, alpha[None, :]).astype(np.float32)    # (L, J)
        y = al[v].T                                                              # (T, L)
        gain += _ls2((y @ c)[:, None], y @ s, c @ c, c @ s, np.einsum("lj,lj->j", s, s))[2]
    j = np.argmax(gain, axis=1)
    amp = np.empty((nv, t))
    for v in range(nv):
        s = ggx_d(half(vd[v], ld) @ n[j].T, alpha[j][None, :])                  # (L, T)
        y = al[v]
        amp[v] = np.maximum(_ls2(c @ y, np.sum(y * s, 0), c @ c, c @ s, np.sum(s * s, 0))[1], 0)
    return n[j], alpha[j], amp


def shape(model, n, alpha, v, l):
    """The highlight's shape at points of normals n (..., 3), roughness alpha (...) for
    directions v, l (..., 3), to multiply by the amplitude :func:`fit` returns."""
    return microfacet(n, alpha, v, l) if model == "one" else ggx_d(np.sum(n * half(v, l), axis=-1), alpha)


def residual(vals, view_dirs, light_dirs, h: float, model, n, alpha, amp) -> np.ndarray:
    """(V, L, H, W, 3) the raw minus every point's highlight: image texel uv of view v shows
    point p = uv + h t(v) (the nearest point)."""
    from mi_btf.decode import parallax_t
    nv, _, res, _, _ = vals.shape
    ld = np.asarray(light_dirs, np.float64)
    p, t = texel_centres(res), parallax_t(view_dirs, res, res)
    out = vals.copy()
    for v in range(nv):
        q = p + h * t[v]
        k = (np.floor(q[:, 1] * res).astype(int) % res) * res + np.floor(q[:, 0] * res).astype(int) % res
        s = amp[v, k] * shape(model, n[k], alpha[k], view_dirs[v], ld[:, None])  # (L, T)
        out[v] -= s.reshape(len(ld), res, res)[..., None].astype(np.float32)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="embossed,leather")
    ap.add_argument("--pairs", type=int, default=60, help="random (view, light) pairs per θ_view band")
    a = parse_args(ap)
    from mi_btf.decode import decode_raw, parallax_uv, texel_taps
    from mi_btf.env import set_variant
    from mi_btf.interp import lookup
    from mi_btf.synth.render import render_pairs
    set_variant()
    rows = []
    for m in a.materials.split(","):
        raw, vt, lt, hmap = material_data(m, 64, 64)
        filt, res = default_filter(hmap), hmap.shape[0]
        texels, p = res * res, texel_centres(res)
        vd = np.asarray(raw.view_dirs, np.float64)
        vals, hstar = np.asarray(raw.array(), np.float32), float(np.mean(hmap))
        al = aligned(vals, vd, hstar)
        fits, rest = {}, {}
        for k in MODELS:
            t0 = time.perf_counter()
            fits[k] = fit(al, vd, raw.light_dirs, k)
            rest[k] = type(raw)(residual(vals, vd, raw.light_dirs, hstar, k, *fits[k]), raw.view_dirs,
                                raw.light_dirs, raw.meta, raw.path)
            print(f"{m}, {k}: fit {time.perf_counter() - t0:.0f} s, α {np.quantile(fits[k][1], [0.1, 0.5, 0.9])}, "
                  f"normal z ≥ {fits[k][0][:, 2].min():.3f}", file=sys.stderr, flush=True)
        rng = np.random.default_rng(5)
        errs, refs = {k: [] for k in ("today", *MODELS)}, []
        for lo, hi in BANDS:
            view, light = pairs_in(rng, lo, hi, a.pairs)
            gt = render_pairs(m, view, light, res=res, spp=64, seed=3).astype(np.float64).reshape(a.pairs, -1, 3)
            e = {k: [] for k in errs}
            for i in range(a.pairs):
                vq, lq = np.tile(view[i], (texels, 1)), np.tile(light[i], (texels, 1))
                e["today"].append(decode_raw(raw, vt, lt, p, vq, lq, filter=filt, parallax_height=hmap) - gt[i])
                # the point the query sees, uv + h_q t(q): parallax_uv's shift for a vertex with t = 0
                pq = parallax_uv(hmap, np.array([[0.0, 0.0, 1.0]]), p, vq)(np.zeros(texels, int))
                rr, cc, ww = texel_taps(pq, res, res)
                kk = rr * res + cc                                                      # (T, 4)
                vi, wv = lookup(vt, view[i:i + 1])
                for k in MODELS:
                    n, alpha, amp = fits[k]
                    ak = sum(wv[0, j] * amp[vi[0, j]][kk] for j in range(3))
                    s = np.sum(ww * ak * shape(k, n[kk], alpha[kk], view[i], light[i]), axis=1)
                    e[k].append(decode_raw(rest[k], vt, lt, p, vq, lq, filter=filt, parallax_height=hmap)
                                + s[:, None] - gt[i])
            row = {"material": m, "band": f"{lo}–{hi}°", "pairs": a.pairs}
            for k in errs:
                err = np.stack(e[k])
                row[f"{k}_texel"], row[f"{k}_mean"] = rel(err, gt)
                errs[k].append(err)
            refs.append(gt)
            rows.append(row)
            print(f"  {m} {lo}–{hi}°: " + ", ".join(f"{k} {row[k + '_texel']:.1f}/{row[k + '_mean']:.2f}" for k in errs),
                  file=sys.stderr, flush=True)
        row = {"material": m, "band": "all ≤ 75°", "pairs": a.pairs * len(BANDS)}
        g = np.concatenate(refs)
        for k in errs:
            row[f"{k}_texel"], row[f"{k}_mean"] = rel(np.concatenate(errs[k]), g)
        rows.append(row)
    cols = [("material", "material", "s"), ("band", "θ_view", "s"), ("pairs", "pairs", "d"),
            ("today_texel", "format's blend, per texel", ".1f"), ("one_texel", "one lobe, per texel", ".1f"),
            ("view_texel", "per-view amplitude, per texel", ".1f"), ("today_mean", "format's blend, tile mean", ".2f"),
            ("one_mean", "one lobe, tile mean", ".2f"), ("view_mean", "per-view amplitude, tile mean", ".2f")]
    text = ("A fitted GGX highlight per surface point at the query's half vector plus the format's blend of the rest "
            "(not in the format; benchmarks/lobe_probe.py), 64² raws at 64 spp, random (view, light) pairs per θ_view "
            "band (lights up to 75°), the stored height and the BSDF's default filter; relative RMSE in % against "
            "the ground truth:\n\n" + table(rows, cols) + "\n")
    save("lobe_probe", rows, text)


if __name__ == "__main__":
    main()
