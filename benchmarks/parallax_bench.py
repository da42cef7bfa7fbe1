"""Interpolation against the microgeometry ground truth per θ_view band, without and with the
parallax height of docs/format.md §3.9 (issue #11's grazing-view table).

For every material: the raw BTF at --res² and --spp (cached under out/bench/, shared with
rate_bench.py), its height from ``compress --parallax`` (the estimate the packed file stores),
and per θ_view band --pairs random (view, light) pairs (view uniform in θ within the band,
light uniform in solid angle up to 75°), rendered as ground truth at the same spp with another
sampling seed. Each pair is decoded at every texel centre by the numpy reference
(``mi_btf.decode.decode_raw``: the raw data, so only the interpolation is measured) with no
height, with the tile's single height h* (what the writer stored before it estimated a map)
and with the height map it stores now, with the bilinear filter and with nearest texels (at
texel centres bilinear reads one texel; with a shifted uv it blends two, which blurs), and the
map with the bicubic filter (Catmull-Rom: sharper between texels). The "BSDF default" columns
repeat the map's bilinear or bicubic figures, whichever the BSDF's ``filter="auto"`` reads for
that map (``mi_btf.decode.choose_filter``: bicubic where it varies, docs/format.md §3.5).
Reported: relative RMSE in % per texel and of the tile mean (RMS error / RMS ground truth);
"all ≤ 75°" pools the bands up to 75° with equal pairs each, "all > 60°" the bands from 60°
on (issue #11's grazing-view goal), the one beyond the last ring included, "all ≤ 85°" every
band. The ground truth's own noise is in every figure (the raw and the ground truth are both
rendered at --spp); its rays cross the periodic surface at any θ
(mi_btf.synth.render.crossings).

Results: benchmarks/results/parallax.{json,md} (and README.md with --update-readme); crops
at θ_view 70° (ground truth | no height | height map | height map, bicubic) in
renders/parallax_MATERIAL.png.

Usage: python benchmarks/parallax_bench.py [--materials cloth,stone,embossed,leather] [--res 64]
       [--spp 64] [--pairs 60] [--crops-only] [--update-readme]
"""
import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, parse_args, save, table  # noqa: E402
from rate_bench import raw_of  # noqa: E402

BANDS = ((0, 45), (45, 60), (60, 75), (75, 85))
#: variant (the key of its columns) -> (height: none, the tile's single one or the map; filter)
VARIANTS = {"today": ("none", "bilinear"), "single": ("single", "bilinear"), "height": ("map", "bilinear"),
            "today_nearest": ("none", "nearest"), "height_nearest": ("map", "nearest"),
            "height_bicubic": ("map", "bicubic")}


def pairs_in(rng, lo, hi, n):
    tv, pv = np.radians(rng.uniform(lo, hi, n)), rng.uniform(0, 2 * np.pi, n)
    tl, pl = np.arccos(rng.uniform(np.cos(np.radians(75)), 1, n)), rng.uniform(0, 2 * np.pi, n)
    view = np.stack([np.sin(tv) * np.cos(pv), np.sin(tv) * np.sin(pv), np.cos(tv)], 1)
    light = np.stack([np.sin(tl) * np.cos(pl), np.sin(tl) * np.sin(pl), np.cos(tl)], 1)
    return view, light


def rel(err, ref):
    """(per texel, tile mean) relative RMSE in % of errors and ground truth (P, texels, 3)."""
    return (100 * np.sqrt(np.mean(err ** 2)) / np.sqrt(np.mean(ref ** 2)),
            100 * np.sqrt(np.mean(err.mean(axis=1) ** 2)) / np.sqrt(np.mean(ref.mean(axis=1) ** 2)))


def one_height(raw, res: int) -> np.ndarray:
    """(res, res) the tile's single height h* (what the writer stored at every texel before
    it estimated a map), from the raw's light- and colour-mean view images."""
    from compress.parallax import alignment_views, estimate_height
    d = np.asarray(raw.view_dirs, np.float64)
    views = alignment_views(d)
    img = np.stack([np.asarray(raw.view(v), np.float64).mean(axis=(0, 3)).ravel() for v in views])
    return np.full((res, res), estimate_height(img, d[views], res, res), np.float32)


def texel_centres(res: int) -> np.ndarray:
    """(res², 2) uv of every texel centre, row-major."""
    ys, xs = np.mgrid[0:res, 0:res]
    return np.stack([(xs.ravel() + 0.5) / res, (ys.ravel() + 0.5) / res], 1)


def material_data(material: str, res: int, spp: int, sampling: str = "ubo2003"):
    """The cached raw of `material` at res², spp and the directions of `sampling`, in memory,
    its view and light triangulations and the height map ``compress --parallax`` stores for
    it: (raw, vt, lt, hmap)."""
    from compress import compress_file
    from mi_btf.interp import triangulate
    from mi_btf.packed import read_packed
    from mi_btf.raw import open_raw
    path = raw_of(material, res, spp, sampling=sampling)
    with tempfile.TemporaryDirectory() as d:
        compress_file(path, Path(d) / "p.btfz", parallax=True, progress=False)
        hmap = np.array(read_packed(Path(d) / "p.btfz").parallax_height)
    raw = open_raw(path)
    raw = type(raw)(np.asarray(raw.array()), raw.view_dirs, raw.light_dirs, raw.meta, raw.path)   # in memory
    return raw, triangulate(raw.view_dirs), triangulate(raw.light_dirs), hmap


def default_filter(hmap) -> str:
    """The filter the BSDF's ``filter="auto"`` reads a file with height map `hmap` with."""
    from mi_btf.decode import AUTO, choose_filter
    return choose_filter(AUTO, bool(np.ptp(hmap) > 0))


def crops(material, raw, vt, lt, hmap, res, spp):
    """(H, 4W + 3, 3) linear image: ground truth | no height | height map | height map, bicubic
    at θ_view 70°."""
    from mi_btf.decode import decode_raw
    from mi_btf.synth.render import render_pairs
    tv, pv, tl, pl = np.radians([70.0, 30.0, 35.0, 200.0])
    view = np.array([[np.sin(tv) * np.cos(pv), np.sin(tv) * np.sin(pv), np.cos(tv)]])
    light = np.array([[np.sin(tl) * np.cos(pl), np.sin(tl) * np.sin(pl), np.cos(tl)]])
    gt = render_pairs(material, view, light, res=res, spp=spp, seed=3)[0]
    uv = texel_centres(res)
    vq, lq = np.tile(view, (len(uv), 1)), np.tile(light, (len(uv), 1))
    a = decode_raw(raw, vt, lt, uv, vq, lq).reshape(res, res, 3)
    b = decode_raw(raw, vt, lt, uv, vq, lq, parallax_height=hmap).reshape(res, res, 3)
    c = decode_raw(raw, vt, lt, uv, vq, lq, filter="bicubic", parallax_height=hmap).reshape(res, res, 3)
    gap = np.ones((res, 1, 3)) * gt.max()
    return np.concatenate([gt, gap, a, gap, b, gap, c], axis=1)


def write_crops(material, raw, vt, lt, hmap, res, spp):
    """renders/parallax_MATERIAL.png: :func:`crops`, 4 × 4 pixels per texel, sRGB."""
    from mi_btf.imageio import srgb, write_png
    img = crops(material, raw, vt, lt, hmap, res, spp)
    img = np.repeat(np.repeat(img / max(float(np.percentile(img, 99)), 1e-6) * 0.8, 4, axis=0), 4, axis=1)
    write_png(ROOT / "renders" / f"parallax_{material}.png", srgb(img))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="cloth,stone,embossed,leather")
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--pairs", type=int, default=60, help="random (view, light) pairs per θ_view band")
    ap.add_argument("--crops-only", action="store_true", help="only the crops in renders/ (no table)")
    a = parse_args(ap)
    from mi_btf.decode import decode_raw
    from mi_btf.env import set_variant
    from mi_btf.synth.render import render_pairs
    set_variant()
    rows = []
    for m in a.materials.split(","):
        raw, vt, lt, hmap = material_data(m, a.res, a.spp)
        if a.crops_only:
            write_crops(m, raw, vt, lt, hmap, a.res, a.spp)
            continue
        heights = {"none": None, "single": one_height(raw, a.res), "map": hmap}
        texels = a.res * a.res
        uv = texel_centres(a.res)
        rng = np.random.default_rng(5)
        bands = []                                     # per band: (lo, hi, errors per variant, ground truth)
        for lo, hi in BANDS:
            view, light = pairs_in(rng, lo, hi, a.pairs)
            gt = render_pairs(m, view, light, res=a.res, spp=a.spp, seed=3).astype(np.float64).reshape(a.pairs, -1, 3)
            errs = {k: [] for k in VARIANTS}
            for i in range(a.pairs):
                vq, lq = np.tile(view[i], (texels, 1)), np.tile(light[i], (texels, 1))
                for k, (which, f) in VARIANTS.items():
                    errs[k].append(decode_raw(raw, vt, lt, uv, vq, lq, filter=f, parallax_height=heights[which]) - gt[i])
            errs = {k: np.stack(e) for k, e in errs.items()}
            bands.append((lo, hi, errs, gt))
            row = {"material": m, "band": f"{lo}–{hi}°", "pairs": a.pairs, "height": float(hmap.mean()),
                   "spread": float(hmap.std())}
            for k in VARIANTS:
                row[f"{k}_texel"], row[f"{k}_mean"] = rel(errs[k], gt)
            rows.append(row)
            print(f"  {m} θ_view {lo}–{hi}°: " + ", ".join(f"{k} {row[k + '_texel']:.1f}/{row[k + '_mean']:.2f}"
                                                        for k in VARIANTS), file=sys.stderr, flush=True)
        pools = (("all ≤ 75°", lambda lo, hi: hi <= 75),             # the measured rings
                 ("all > 60°", lambda lo, hi: lo >= 60),             # beyond the last ring too
                 (f"all ≤ {BANDS[-1][1]}°", lambda lo, hi: True))    # every band
        for band, chosen in pools:
            part = [b for b in bands if chosen(b[0], b[1])]
            row = {"material": m, "band": band, "pairs": a.pairs * len(part), "height": float(hmap.mean()),
                   "spread": float(hmap.std())}
            ref = np.concatenate([b[3] for b in part])
            for k in VARIANTS:
                row[f"{k}_texel"], row[f"{k}_mean"] = rel(np.concatenate([b[2][k] for b in part]), ref)
            rows.append(row)
        default = default_filter(hmap)
        for r in rows[-len(BANDS) - len(pools):]:
            r["default_filter"] = default
            for part in ("texel", "mean"):
                r[f"default_{part}"] = r[f"height_{part}" if default == "bilinear" else f"height_{default}_{part}"]
        write_crops(m, raw, vt, lt, hmap, a.res, a.spp)
    if a.crops_only:
        return
    cols = [("material", "material", "s"), ("band", "θ_view", "s"), ("pairs", "pairs", "d"),
            ("height", "height: mean", ".4f"), ("spread", "height: std", ".4f"),
            ("default_filter", "BSDF default", "s"), ("default_texel", "BSDF default, per texel", ".1f"),
            ("default_mean", "BSDF default, tile mean", ".2f"),
            ("today_texel", "no height, per texel", ".1f"), ("single_texel", "one height, per texel", ".1f"),
            ("height_texel", "height map, per texel", ".1f"), ("height_bicubic_texel", "height map, bicubic", ".1f"),
            ("today_nearest_texel", "no height, nearest", ".1f"), ("height_nearest_texel", "height map, nearest", ".1f"),
            ("today_mean", "no height, tile mean", ".2f"), ("single_mean", "one height, tile mean", ".2f"),
            ("height_mean", "height map, tile mean", ".2f"), ("height_bicubic_mean", "height map, bicubic, tile mean", ".2f")]
    links = ", ".join(f"[{m}](renders/parallax_{m}.png)" for m in a.materials.split(","))
    text = (f"Interpolation of the raw BTF against the microgeometry ground truth, {a.res}² texels at {a.spp} spp, "
            f"{a.pairs} random (view, light) pairs per θ_view band (lights up to 75°), evaluated at texel centres; "
            "relative RMSE in %, with no height, the tile's single height h* (what `mi-btf compress` stored "
            "before) and the height map it stores now "
            "(docs/format.md §3.9), bilinear, nearest texels and the bicubic (Catmull-Rom) filter; "
            "\"BSDF default\": the filter the BSDF's `filter=\"auto\"` reads this map with (bicubic where the map "
            "varies, docs/format.md §3.5) and its figures; \"all ≤ 75°\" pools the bands "
            "up to 75° (the measured rings), \"all > 60°\" those from 60° on (beyond the last ring too), "
            f"\"all ≤ {BANDS[-1][1]}°\" every band:\n\n" + table(rows, cols)
            + f"\n\nCrops at θ_view 70° (ground truth | no height | height map | height map, bicubic): {links}\n")
    save("parallax", rows, text)


if __name__ == "__main__":
    main()
