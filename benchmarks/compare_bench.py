"""`mi-btf compare` at the defaults, on every sample material: compressed vs raw render.

For each material, its 64² raw at 64 spp (rate_bench.py's cache, which records the raw's
noise, docs/format.md §2) is compressed twice through the command line, as a user would:
``mi-btf compress RAW -o FILE`` (the default: the SNR target, docs/format.md §3.8) and
``mi-btf compress RAW -o FILE -C 8`` (the default before it); each file is then compared
with ``mi-btf compare FILE --raw RAW --material M`` at its defaults (scenes/sample_card.xml,
256², 64 spp, the BSDF's `sampling="auto"`; the microgeometry at 256 spp). Reported: the file's bytes
and SNR, the compress time, and the PSNR of each render against the raw's and the ground
truth's. Results: benchmarks/results/compare.{json,md}; the renders side by side (the
default file, the raw, their difference, per material) in renders/compare_defaults.png.

With ``--res 256 --spp 32`` the same on 256² raws (22–70 minutes each to synthesise, by
machine and material), into benchmarks/results/compare256.{json,md} and
renders/compare_defaults_256.png.

``--keep`` keeps the rows of the materials not run now from the earlier results (their
table rows, and their rows of the side-by-side sheet), so that the 256² materials can be
added one at a time.

Usage: python benchmarks/compare_bench.py [--materials cloth,stone,embossed,leather] [--res 64] [--spp 64]
[--keep] [--update-readme]
"""
import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, parse_args, save, table  # noqa: E402
from rate_bench import raw_of  # noqa: E402

FILES = {"default": [], "-C 8": ["-C", "8"]}


HEADS = ("compressed (default)", "raw", "|compressed - raw| (white: 99th percentile)")


PAD, TOP = 90, 24      # the sheet's label column and head row (pixels)


def side_by_side(rows_of_images, out: Path, heads=HEADS, kept=()):
    """One PNG of the sRGB PNGs given, one row per material: [(label, [png paths])], under
    a row of column heads; ``kept``: [(label, row image)] rows of an earlier sheet
    (:func:`sheet_rows`), placed first."""
    from PIL import Image, ImageDraw
    tiles = [[Image.open(p).convert("RGB") for p in paths] for _, paths in rows_of_images]
    w, h = tiles[0][0].size
    sheet = Image.new("RGB", (PAD + w * len(tiles[0]), TOP + h * (len(kept) + len(tiles))), "white")
    draw = ImageDraw.Draw(sheet)
    for c, head in enumerate(heads):
        draw.text((PAD + c * w + 6, 6), head, fill="black")
    for r, (_, row) in enumerate(kept):
        sheet.paste(row.resize((sheet.width, h)) if row.size != (sheet.width, h) else row, (0, TOP + r * h))
    for r, ((label, _), imgs) in enumerate(zip(rows_of_images, tiles), start=len(kept)):
        draw.text((6, TOP + r * h + h // 2), label, fill="black")
        for c, im in enumerate(imgs):
            sheet.paste(im, (PAD + c * w, TOP + r * h))
    sheet.save(out)


def sheet_rows(png: Path, labels) -> dict:
    """{label: row image} of an earlier :func:`side_by_side` sheet whose rows were `labels`
    (in order): each row with its label column."""
    from PIL import Image
    im = Image.open(png).convert("RGB")
    h = (im.height - TOP) // len(labels)
    return {m: im.crop((0, TOP + r * h, im.width, TOP + (r + 1) * h)) for r, m in enumerate(labels)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="cloth,stone,embossed,leather")
    ap.add_argument("--res", type=int, default=64, help="texels per side of the raws")
    ap.add_argument("--spp", type=int, default=64, help="samples per texel of the raws")
    ap.add_argument("--keep", action="store_true",
                    help="keep the earlier results of the materials not run now (rows and sheet rows)")
    a = parse_args(ap)
    from mi_btf.cli import main as cli
    from mi_btf.packed import read_packed
    from mi_btf.raw import open_raw
    tmp = Path(tempfile.mkdtemp())
    rows, sheet = [], []
    for m in a.materials.split(","):
        raw = raw_of(m, a.res, a.spp)
        if open_raw(raw).noise is None:
            print(f"  {raw}: no noise field (cached before synth recorded it); delete it to render it again",
                  file=sys.stderr)
        for label, flags in FILES.items():
            f = tmp / f"{m}_{label.replace(' ', '').replace('-', '')}.btfz"
            t0 = time.perf_counter()
            assert cli(["compress", str(raw), "-o", str(f), "-q", *flags]) == 0
            secs = time.perf_counter() - t0
            out = tmp / f"{f.stem}_compare"
            assert cli(["compare", str(f), "--raw", str(raw), "--material", m, "-o", str(out), "-q"]) == 0
            met = json.loads((out / "metrics.json").read_text())["metrics"]
            rate = read_packed(f).meta["encoder"].get("rate") or {}
            rows.append({"material": m, "file": label, "bytes": f.stat().st_size, "compress_s": secs,
                         "snr": rate.get("snr_db"), "max_k": max(rate["subset_components"]) if rate else 8,
                         "vs_raw": met["compressed_vs_raw"]["psnr_db"],
                         "vs_gt": met["compressed_vs_ground_truth"]["psnr_db"],
                         "raw_vs_gt": met["raw_vs_ground_truth"]["psnr_db"]})
            print(f"  {m}, {label}: {rows[-1]['bytes']} bytes, card vs raw {rows[-1]['vs_raw']:.2f} dB",
                  file=sys.stderr)
            if label == "default":
                sheet.append((m, [out / "compressed.png", out / "raw.png", out / "diff_compressed_vs_raw.png"]))
    suffix = "" if a.res == 64 else f"_{a.res}"
    name = "compare" + ("" if a.res == 64 else str(a.res))
    png = ROOT / "renders" / f"compare_defaults{suffix}.png"
    kept = []
    earlier = ROOT / "benchmarks" / "results" / f"{name}.json"
    if a.keep and earlier.is_file() and png.is_file():
        before = json.loads(earlier.read_text())
        imgs = sheet_rows(png, list(dict.fromkeys(r["material"] for r in before)))
        old = [r for r in before if r["material"] not in a.materials.split(",")]
        kept = [(m, imgs[m]) for m in dict.fromkeys(r["material"] for r in old)]
        rows = old + rows
    side_by_side(sheet, png, kept=kept)
    cols = [("material", "material", "s"), ("file", "compress options", "s"), ("bytes", "bytes", "d"),
            ("max_k", "max k_s", "d"), ("snr", "SNR (dB)", ".2f"), ("compress_s", "compress (s)", ".0f"),
            ("vs_raw", "compressed vs raw (dB)", ".2f"), ("vs_gt", "compressed vs ground truth (dB)", ".2f"),
            ("raw_vs_gt", "raw vs ground truth (dB)", ".2f")]
    text = ("`mi-btf compress RAW -o FILE` (the default: `--snr 22 --weight views`) and with `-C 8` (the "
            "default before), then `mi-btf compare FILE --raw RAW --material M` at its defaults (card, 256², "
            f"64 spp, the BTF BSDF's `sampling=\"auto\"`), {a.res}² raws at {a.spp} spp; PSNR of the card renders:\n\n"
            f"{table(rows, cols)}\n\nRenders (default file, raw, difference): "
            f"[compare_defaults{suffix}.png](renders/compare_defaults{suffix}.png)")
    save(name, rows, text)


if __name__ == "__main__":
    main()
