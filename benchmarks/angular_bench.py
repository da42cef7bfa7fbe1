"""Which side of the angular interpolation limits a material at the measured 81 x 81
directions (or UBO2014's 151 x 151, ``--sampling ubo2014``): the view side, the light side
or both (issue #11's grazing-view goal).

For every material: the raw BTF at --res² and --spp (cached under out/bench/, shared with
rate_bench.py and parallax_bench.py) and the height map ``compress --parallax`` stores, and per
θ_view band --pairs random (view, light) pairs drawn as in parallax_bench.py, in three forms:
both directions as drawn ("both interpolated", parallax_bench.py's BSDF-default column), the
view moved to the nearest measured view ("light interpolated": the view side reads one measured
view, its parallax shift is 0) and the light moved to the nearest measured light ("view
interpolated"). Each pair is rendered as ground truth at the same spp with another sampling
seed and decoded at every texel centre by the numpy reference (``mi_btf.decode.decode_raw``
with the file's height and the filter the BSDF's ``filter="auto"`` reads it with). Reported:
relative RMSE in % per texel and of the tile mean; "all" pools the bands up to 75°.

A side whose error alone, with the other side measured, exceeds a goal bounds what any
correction of the other side can reach.

Results: benchmarks/results/angular.{json,md} (and README.md with --update-readme).

Usage: python benchmarks/angular_bench.py [--materials cloth,stone,embossed,leather] [--res 64] [--spp 64]
       [--pairs 60] [--sampling ubo2003] [--name angular] [--update-readme]
       python benchmarks/angular_bench.py --materials embossed,leather --sampling ubo2014 --name angular2014
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import parse_args, save, table  # noqa: E402
from parallax_bench import default_filter, material_data, pairs_in, rel, texel_centres  # noqa: E402

BANDS = ((0, 45), (45, 60), (60, 75))
MODES = ("both", "view_measured", "light_measured")


def nearest(d, dirs) -> np.ndarray:
    """(N, 3) the measured direction of `dirs` (M, 3) nearest each of d (N, 3)."""
    dirs = np.asarray(dirs, np.float64)
    return dirs[np.argmax(d @ dirs.T, axis=1)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="cloth,stone,embossed,leather")
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--pairs", type=int, default=60, help="random (view, light) pairs per θ_view band")
    ap.add_argument("--sampling", choices=("ubo2003", "ubo2014"), default="ubo2003",
                    help="measured directions of the raws (ubo2003: 81 x 81, ubo2014: 151 x 151)")
    ap.add_argument("--name", default="angular", help="results/NAME.{json,md} (default angular)")
    a = parse_args(ap)
    from mi_btf.decode import decode_raw
    from mi_btf.env import set_variant
    from mi_btf.synth.render import render_pairs
    set_variant()
    rows = []
    for m in a.materials.split(","):
        raw, vt, lt, hmap = material_data(m, a.res, a.spp, a.sampling)
        filt = default_filter(hmap)
        texels = a.res * a.res
        uv = texel_centres(a.res)
        rng = np.random.default_rng(5)
        pooled = {k: ([], []) for k in MODES}
        for lo, hi in BANDS:
            view, light = pairs_in(rng, lo, hi, a.pairs)
            forms = {"both": (view, light), "view_measured": (nearest(view, raw.view_dirs), light),
                     "light_measured": (view, nearest(light, raw.light_dirs))}
            row = {"material": m, "band": f"{lo}–{hi}°", "pairs": a.pairs, "filter": filt}
            for k, (vw, lg) in forms.items():
                gt = render_pairs(m, vw, lg, res=a.res, spp=a.spp, seed=3).astype(np.float64).reshape(a.pairs, -1, 3)
                err = np.stack([decode_raw(raw, vt, lt, uv, np.tile(vw[i], (texels, 1)), np.tile(lg[i], (texels, 1)),
                                           filter=filt, parallax_height=hmap) - gt[i] for i in range(a.pairs)])
                row[f"{k}_texel"], row[f"{k}_mean"] = rel(err, gt)
                pooled[k][0].append(err)
                pooled[k][1].append(gt)
            rows.append(row)
            print(f"  {m} θ_view {lo}–{hi}°: " + ", ".join(f"{k} {row[k + '_texel']:.1f}/{row[k + '_mean']:.2f}"
                                                        for k in MODES), file=sys.stderr, flush=True)
        row = {"material": m, "band": "all ≤ 75°", "pairs": a.pairs * len(BANDS), "filter": filt}
        for k in MODES:
            row[f"{k}_texel"], row[f"{k}_mean"] = rel(np.concatenate(pooled[k][0]), np.concatenate(pooled[k][1]))
        rows.append(row)
    cols = [("material", "material", "s"), ("band", "θ_view", "s"), ("pairs", "pairs", "d"),
            ("filter", "filter", "s"),
            ("both_texel", "both interpolated, per texel", ".1f"),
            ("view_measured_texel", "light interpolated (view measured), per texel", ".1f"),
            ("light_measured_texel", "view interpolated (light measured), per texel", ".1f"),
            ("both_mean", "both, tile mean", ".2f"), ("view_measured_mean", "light interpolated, tile mean", ".2f"),
            ("light_measured_mean", "view interpolated, tile mean", ".2f")]
    dirs = {"ubo2003": "81 × 81", "ubo2014": "151 × 151"}[a.sampling]
    text = (f"Angular interpolation of the raw BTF ({dirs} directions) against the microgeometry ground truth, "
            f"{a.res}² texels at {a.spp} spp, {a.pairs} random (view, light) pairs per θ_view band (lights up to 75°), each also with "
            "the view moved to the nearest measured view and with the light moved to the nearest measured light; "
            "decoded at texel centres with the stored height map and the BSDF's default filter; relative RMSE in %:"
            "\n\n" + table(rows, cols) + "\n")
    save(a.name, rows, text)


if __name__ == "__main__":
    main()
