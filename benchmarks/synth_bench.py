"""Sample-material rendering: seconds and peak memory for full 81 × 81-image BTFs.

Each resolution runs in its own interpreter (its own memory peak); the time covers
the whole `synth_raw` call (kernel compilation included) after `dr.sync_thread()`.
Usage: python benchmarks/synth_bench.py [--material cloth] [--res 32 64 128]
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import parse_args, run_measured, save, table  # noqa: E402

CODE = """
import json, os, tempfile, time
from mi_btf.env import set_variant
v = set_variant()
from mi_btf.synth.render import synth_raw
out = os.path.join(tempfile.mkdtemp(), "b.raw")
secs = synth_raw({material!r}, out, res={res}, spp=4, progress=False)
size = os.path.getsize(os.path.join(out, "values.npy"))
print(json.dumps({{"seconds": secs, "peak_rss_mb": _peak(), "raw_mb": size / 1e6, "variant": v}}))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--material", default="cloth")
    ap.add_argument("--res", type=int, nargs="+", default=[32, 64, 128])
    a = parse_args(ap)
    rows = []
    for res in a.res:
        r = run_measured(CODE.format(material=a.material, res=res))
        r.update(res=f"{res}²", images=81 * 81, per_image_ms=1e3 * r["seconds"] / 6561)
        rows.append(r)
        print(f"  {res}²: {r['seconds']:.1f} s", file=sys.stderr)
    text = (f"`mi-btf synth {a.material}` (4 spp, one bounce, mesh 128² per tile, {rows[0]['variant']}):\n\n"
            + table(rows, [("res", "texels", "s"), ("images", "images", "d"), ("seconds", "time (s)", ".1f"),
                           ("per_image_ms", "ms / image", ".2f"), ("peak_rss_mb", "peak RSS (MB)", ".0f"),
                           ("raw_mb", "raw size (MB)", ".0f")]))
    save(f"synth_{a.material}", rows, text)


if __name__ == "__main__":
    main()
