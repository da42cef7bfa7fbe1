"""What a byte target minimises, seen in renders: ``compress --bytes N`` with ``--weight values``
(every measured value alike) against ``--weight views`` (each view by cos θ_view), at the size
N of the former default file (subsets of 3, C = 8), per material, on the 64-spp raws of
rate_bench.py.

Each file and its raw render the comparison card (scenes/sample_card.xml, 45° views) and the
preview sphere (scenes/preview_sphere.xml, every view), 256², 32 spp, cosine sampling (so that
file and raw trace the same paths and the difference is the compression's); PSNR of each
render against the raw's (peak = the raw render's largest value), and the PSNR over every
measured value from the file's error report. Streams are coded with ``--deflate fast``.
Results: benchmarks/results/weighting.{json,md}.

Usage: python benchmarks/weighting_bench.py [--materials cloth,stone,embossed,leather] [--spp 64]
"""
import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, parse_args, save, table  # noqa: E402
from rate_bench import raw_of  # noqa: E402

SCENES = {"card": ("sample_card.xml", {"tiles": 5, "max_depth": 2}), "sphere": ("preview_sphere.xml", {})}
RES, SPP = 256, 32


def renders(src, height_from=None) -> dict:
    """{scene: (H, W, 3) render} of a packed file or raw folder."""
    from mi_btf.render import load_scene, render
    extra = {"height_from": Path(height_from).resolve()} if height_from else {}
    return {name: render(load_scene(ROOT / "scenes" / xml, None, btf=Path(src).resolve(), res=RES,
                                    sampling="cosine", **kw, **extra), SPP, progress=False)
            for name, (xml, kw) in SCENES.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="cloth,stone,embossed,leather")
    ap.add_argument("--spp", type=int, default=64, help="samples per texel of the raws")
    a = parse_args(ap)
    from compress import compress_file
    from mi_btf.env import set_variant
    from mi_btf.imageio import metrics
    from mi_btf.packed import read_packed
    set_variant()
    tmp = Path(tempfile.mkdtemp())
    rows = []
    for m in a.materials.split(","):
        raw = raw_of(m, 64, a.spp)
        files = {"C = 8 (the former default)": (tmp / f"{m}_default.btfz", {})}
        meta = compress_file(raw, files["C = 8 (the former default)"][0], progress=False, deflate="fast")
        n = files["C = 8 (the former default)"][0].stat().st_size
        files["--bytes N --weight values"] = (tmp / f"{m}_values.btfz", {"target_bytes": n, "weighting": "values"})
        files["--bytes N --weight views"] = (tmp / f"{m}_views.btfz", {"target_bytes": n, "weighting": "views"})
        for label, (path, opts) in files.items():
            if opts:
                meta = compress_file(raw, path, progress=False, deflate="fast", **opts)
            ref = renders(raw, path if read_packed(path).parallax_height is not None else None)
            img = renders(path)
            row = {"material": m, "file": label, "bytes": path.stat().st_size,
                   "value_psnr": meta["error_report"]["psnr_db"],
                   **{f"{s}_psnr": metrics(img[s], ref[s])["psnr_db"] for s in SCENES}}
            rows.append(row)
            print(f"  {m}, {label}: {row['bytes']} bytes, values {row['value_psnr']:.2f} dB, card "
                  f"{row['card_psnr']:.2f} dB, sphere {row['sphere_psnr']:.2f} dB", file=sys.stderr)
    cols = [("material", "material", "s"), ("file", "file", "s"), ("bytes", "bytes", "d"),
            ("value_psnr", "PSNR over values (dB)", ".2f"), ("card_psnr", "card render vs raw (dB)", ".2f"),
            ("sphere_psnr", "sphere render vs raw (dB)", ".2f")]
    text = (f"`compress --bytes N` minimising the error of every value (`--weight values`) or of every view "
            f"weighted by cos θ_view (`--weight views`), N = the size of the file at C = 8; 64² raws at {a.spp} spp. "
            f"Renders {RES}², {SPP} spp, cosine sampling, against the same render of the raw:\n\n"
            f"{table(rows, cols)}")
    save("weighting", rows, text)


if __name__ == "__main__":
    main()
