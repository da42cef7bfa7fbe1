"""``mi-btf demo``: the whole pipeline on a built-in sample material.

synthesise (raw BTF) → compress (packed file) → render the scenes → compare
against the raw data and the microgeometry, plus the progressive-quality strip
and a mosaic of the sample materials; prints where everything went.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def material_mosaic(out, res: int = 64, spp: int = 4, names=None, pairs=None) -> Path:
    """PNG grid: one row per sample material, columns = (view θ/φ, light θ/φ) pairs (degrees)."""
    from . import sampling
    from .imageio import srgb, write_png
    from .synth import MATERIALS
    from .synth.render import render_pairs

    pairs = pairs or [((0, 0), (0, 0)), ((0, 0), (60, 0)), ((0, 0), (60, 90)),
                      ((45, 0), (45, 180)), ((60, 90), (30, 270)), ((75, 0), (75, 0))]
    v = sampling.angles_to_dirs(np.array([p[0][0] for p in pairs], float), np.array([p[0][1] for p in pairs], float))
    l = sampling.angles_to_dirs(np.array([p[1][0] for p in pairs], float), np.array([p[1][1] for p in pairs], float))
    rows = []
    for name in names or MATERIALS:
        imgs = render_pairs(name, v, l, res=res, spp=spp)
        gap = np.ones((res, 2, 3), np.float32)
        rows.append(np.concatenate([np.concatenate([im, gap], 1) for im in imgs], 1))
        rows.append(np.ones((2, rows[-1].shape[1], 3), np.float32))
    mosaic = np.concatenate(rows, 0) * np.pi          # BRDF·cos of albedo ~0.3 -> visible range
    return write_png(out, srgb(np.kron(mosaic, np.ones((2, 2, 1)))))


def progressive_strip(scene_path, btf, out, ks=(0, 1, 2, 4, 8), spp=16, res=160, progress=True) -> Path:
    """PNG strip of the card scene rendered with the first k components, with labels."""
    from PIL import Image, ImageDraw
    from compress.report import format_db
    from .imageio import srgb, write_png
    from .packed import read_packed
    from .render import load_scene, render

    meta = read_packed(btf).meta
    curve = {r["components"]: r for r in meta["error_report"]["prefix"]}
    tiles = []
    for k in ks:
        if k > meta["components"]:
            continue
        scene = load_scene(scene_path, btf=Path(btf).resolve(), components=k, res=res)
        im = Image.fromarray(srgb(render(scene, spp, progress=progress, desc=f"k={k}")))
        ImageDraw.Draw(im).text((6, 4), f"k = {k}  ({format_db(curve[k]['psnr_db']).strip()})", fill=(255, 255, 255))
        tiles.append(im)
    strip = Image.new("RGB", (sum(t.width for t in tiles), tiles[0].height))
    x = 0
    for t in tiles:
        strip.paste(t, (x, 0))
        x += t.width
    return write_png(out, np.asarray(strip))


def run_demo(material="cloth", out="out/demo", res=64, spp=32, components=8, subset=3, gallery=None,
             variant=None, progress=True) -> dict:
    from compress import compress_file
    from compress.report import format_report
    from .env import set_variant
    from .render import compare, format_metrics, load_scene, render, save
    from .synth.render import synth_raw

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    set_variant(variant)
    t = {}
    raw, btf = out / f"{material}.raw", out / f"{material}.btfz"

    t0 = time.perf_counter()
    print(f"[1/5] synthesise {material}: 81 x 81 directions, {res}x{res} texels")
    synth_raw(material, raw, res=res, spp=4, progress=progress)
    t["synth"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    print(f"[2/5] compress: subsets of {subset} views, C = {components}, 8-bit")
    meta = compress_file(raw, btf, subset_size=subset, components=components, bits=8, progress=progress)
    t["compress"] = time.perf_counter() - t0
    print(format_report(meta["error_report"]))

    t0 = time.perf_counter()
    print("[3/5] render scenes/preview_sphere.xml and scenes/cloth_drape.xml")
    outputs = []
    for name in ("preview_sphere", "cloth_drape"):
        scene = load_scene(SCENES / f"{name}.xml", variant, btf=btf.resolve())
        outputs += save(render(scene, spp, progress=progress, desc=name), out / name)
    t["render"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    print("[4/5] compare compressed / raw / microgeometry on scenes/sample_card.xml")
    res_cmp = compare(SCENES / "sample_card.xml", btf, raw, material, out / "compare", spp=spp, variant=variant,
                      progress=progress)
    print(format_metrics(res_cmp))
    t["compare"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    print("[5/5] progressive quality strip")
    strip = progressive_strip(SCENES / "sample_card.xml", btf, out / "progressive.png", spp=max(spp // 2, 4),
                              progress=progress)
    t["progressive"] = time.perf_counter() - t0

    if gallery:
        import shutil
        g = Path(gallery)
        g.mkdir(parents=True, exist_ok=True)
        for p in [o for o in outputs if o.suffix == ".png"] + [strip]:
            shutil.copy(p, g / f"{material}_{p.name}")
        for p in (out / "compare").glob("*.png"):
            shutil.copy(p, g / f"{material}_compare_{p.name}")
        shutil.copy(out / "compare" / "metrics.json", g / f"{material}_compare_metrics.json")
        material_mosaic(g / "materials.png")

    print("\noutputs:")
    print(f"  raw BTF        {raw}")
    print(f"  packed file    {btf} ({btf.stat().st_size / 1e6:.2f} MB; mi-btf info {btf})")
    for o in outputs:
        print(f"  render         {o}")
    print(f"  comparison     {out / 'compare'} (renders, diff_*.png, metrics.json)")
    print(f"  progressive    {strip}")
    print("  seconds        " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    return {"seconds": t, "compare": res_cmp, "error_report": meta["error_report"]}


def cmd_demo(a):
    run_demo(a.material, a.output, a.res, a.spp, a.components, a.subset, a.gallery, a.variant, not a.quiet)


def add_commands(sub):
    from .cliargs import add, int_range, output_folder
    from .synth import MATERIALS
    p = add(sub, "demo", "synthesise -> compress -> render -> compare on a sample material",
            "The whole pipeline on a built-in sample material: synthesise its raw BTF, compress it,\n"
            "render scenes/preview_sphere.xml and scenes/cloth_drape.xml, compare compressed / raw /\n"
            "microgeometry on scenes/sample_card.xml and render the progressive-quality strip.")
    p.add_argument("--material", choices=sorted(MATERIALS), default="cloth", help="sample material")
    p.add_argument("-o", "--output", default="out/demo", type=output_folder, help="output folder")
    p.add_argument("--res", type=int, choices=(16, 32, 64, 128, 256), default=64, help="BTF texels per side")
    p.add_argument("--spp", type=int_range(1, 1 << 16), default=32, help="samples per pixel of the renders")
    p.add_argument("-C", "--components", type=int_range(0, 4096), default=8, help="principal components")
    p.add_argument("--subset", type=int_range(1, 81), default=3, help="views per PCA subset (1 .. 81)")
    p.add_argument("--gallery", type=output_folder, help="also copy the PNGs into this folder (e.g. renders)")
    p.add_argument("--variant", help="Mitsuba variant (default: cuda_ad_rgb if usable, else llvm_ad_rgb)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_demo)
