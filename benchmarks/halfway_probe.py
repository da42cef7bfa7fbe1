r"""Probe, not in the format: does warping each view vertex's light so that it keeps the
query's half vector bring the glossy samples' interpolation closer to the ground truth?

For a query (v, l) with half vector h = (v + l) / |v + l|, view vertex a (measured view v_a)
is read at the light that shows it the same half vector,

.. math::  l_a = 2 (h \cdot v_a)\, h - v_a, \qquad l_a(μ) = \mathrm{normalize}\big(μ\, l_a + (1 - μ)\, l\big),

(z floored at 10⁻³), blended on the light side as the apparent BRDF (value / cos θ at l_a,
times the query's cos θ_l), so that a Lambertian stays exact for every μ. μ = 0 is the
format's Hatka–Haindl blend (with the stored height map, bilinear), μ = 1 the full warp.
Everything else is parallax_bench.py's: 64² raws at 64 spp, random pairs per θ_view band up
to 75°, ground truth at the same spp with another sampling seed, relative RMSE per texel and
of the tile mean (numpy only).

Measured: not kept (README, "Grazing views"). Results: benchmarks/results/halfway_probe.{json,md}.

Usage: python benchmarks/halfway_probe.py [--materials embossed,cloth] [--pairs 10] [--mix 0,0.5,1]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import parse_args, save, table  # noqa: E402
from parallax_bench import material_data, pairs_in, rel, texel_centres  # noqa: E402

BANDS = ((0, 45), (45, 60), (60, 75))


def warped(fetch, raw, vt, lt, uv, view, light, hmap, mix: float) -> np.ndarray:
    """(N, 3) the blend of ``mi_btf.decode.interpolate`` with view vertex a's light at
    l_a(mix) (module docstring); view, light (N, 3), uv (N, 2)."""
    from mi_btf import decode as D
    from mi_btf.interp import cosine_weights, lookup, to_hemisphere
    res = hmap.shape[0]
    vd = np.asarray(raw.view_dirs, np.float64)
    vi, wv = lookup(vt, view)
    uv_of = D.parallax_uv(hmap, raw.view_dirs, uv, view)
    h = view + light
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    lq = to_hemisphere(light)
    out = np.zeros((len(vi), 3))
    for a in range(3):
        taps = D.texel_taps(uv_of(vi[:, a]), res, res, "bilinear")
        va = vd[vi[:, a]]
        la = mix * (2 * (h * va).sum(axis=1, keepdims=True) * h - va) + (1 - mix) * lq
        la[:, 2] = np.maximum(la[:, 2], 1e-3)
        la /= np.linalg.norm(la, axis=1, keepdims=True)
        li, wl = lookup(lt, la)
        wl = cosine_weights(li, wl, la, raw.light_dirs) * (lq[:, 2:3] / la[:, 2:3])
        for b in range(3):
            out += (wv[:, a] * wl[:, b])[:, None] * fetch(vi[:, a], li[:, b], *taps)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="embossed,cloth")
    ap.add_argument("--pairs", type=int, default=10, help="random (view, light) pairs per θ_view band")
    ap.add_argument("--mix", default="0,0.5,1", help="warp shares μ (0: the format's blend)")
    a = parse_args(ap)
    from mi_btf.decode import raw_fetch
    from mi_btf.env import set_variant
    from mi_btf.synth.render import render_pairs
    set_variant()
    mixes = [float(x) for x in a.mix.split(",")]
    rows = []
    for m in a.materials.split(","):
        raw, vt, lt, hmap = material_data(m, 64, 64)
        hmap = hmap.astype(np.float64)
        fetch = raw_fetch(raw)
        uv = texel_centres(64)
        rng = np.random.default_rng(5)
        errs, refs = {k: [] for k in mixes}, []
        for lo, hi in BANDS:
            view, light = pairs_in(rng, lo, hi, a.pairs)
            gt = render_pairs(m, view, light, res=64, spp=64, seed=3).astype(np.float64).reshape(a.pairs, -1, 3)
            refs.append(gt)
            for k in mixes:
                errs[k].append(np.stack([warped(fetch, raw, vt, lt, uv, np.tile(view[i], (4096, 1)),
                                                np.tile(light[i], (4096, 1)), hmap, k) - gt[i]
                                         for i in range(a.pairs)]))
        for k in mixes:
            texel, mean = rel(np.concatenate(errs[k]), np.concatenate(refs))
            rows.append({"material": m, "mix": k, "pairs": a.pairs * len(BANDS), "texel": texel, "mean": mean})
            print(f"  {m} μ = {k}: {texel:.1f} / {mean:.2f}", file=sys.stderr, flush=True)
    cols = [("material", "material", "s"), ("mix", "warp share μ", ".2f"), ("pairs", "pairs", "d"),
            ("texel", "per texel (%)", ".1f"), ("mean", "tile mean (%)", ".2f")]
    save("halfway_probe", rows, "Half-vector warp of each view vertex's light (not in the format), 64² raws at "
         f"64 spp, {a.pairs} random pairs per θ_view band up to 75°, relative RMSE against the ground truth "
         "(μ = 0: the format's blend):\n\n" + table(rows, cols) + "\n")


if __name__ == "__main__":
    main()
