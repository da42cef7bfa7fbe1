"""Scale: Bonn DFMF files of UBO2003 and UBO2014 size to packed files, straight from the factors.

A UBO2014 BTF has 151 × 151 directions at 400² texels: 43.8 GB as a float32 raw, about
twice this machine's memory, which `mi-btf import` would have to write before compressing.
`mi-btf compress FILE.btf` converts from the file's factors instead (compress.dfmf). The
files here are generated: a known rank-r factorisation per channel (random positive
factors, `write_dfmf`), so the PCA at C ≥ 3r is exact and the report's error is the
quantization alone. Each case runs in a fresh interpreter; reported: wall time, the time of
the factor PCA alone (the rest is the error report's decoding pass and writing), the child's
own peak RSS (VmHWM) and the raw size it did not write.

Usage: python benchmarks/scale_bench.py [--rank 4] [-C 12] [--update-readme]
"""
import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import run_measured, save, table  # noqa: E402

CASES = [("UBO2003 size", "ubo2003", 256), ("UBO2014 size", "ubo2014", 400)]

CODE = """
import json, time
from compress.dfmf import compress_dfmf_file
t = time.perf_counter()
meta = compress_dfmf_file({btf!r}, {out!r}, components={c}, progress=False)
wall = time.perf_counter() - t
print(json.dumps({{"wall_s": wall, "pca_s": meta["error_report"]["encode_seconds"], "peak_rss_mb": _peak(),
                   "rel_rmse_pct": meta["error_report"]["rel_rmse_pct"]}}))
"""


def make_file(path, sampling_name: str, res: int, rank: int, seed: int = 0) -> Path:
    """A DFMF file of rank `rank` per channel at a built-in sampling and res² texels."""
    from mi_btf import sampling
    from mi_btf.formats.bonn_btf import write_dfmf
    d = sampling.directions(sampling_name)
    rng = np.random.default_rng(seed)

    def channels():
        for _ in range(3):
            u = rng.random((len(d) * len(d), rank)).astype(np.float32) / rank
            sv = rng.random((res * res, rank)).astype(np.float32)
            yield u, np.ones(rank, np.float32), sv
    return write_dfmf(path, d, d, res, res, channels(), scalar_size=4)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rank", type=int, default=4, help="factor rank per channel of the generated files")
    ap.add_argument("-C", "--components", type=int, default=12, help="components of the packed files")
    ap.add_argument("--update-readme", action="store_true", help="also write the table into README.md")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, name, res in CASES:
            btf = make_file(Path(tmp) / f"{name}.btf", name, res, a.rank)
            out = Path(tmp) / f"{name}.btfz"
            r = run_measured(CODE.format(btf=str(btf), out=str(out), c=a.components))
            n = (81 if name == "ubo2003" else 151)
            rows.append({"case": label, "directions": f"{n} x {n}", "texels": f"{res}²",
                         "file_mb": btf.stat().st_size / 1e6, "raw_gb": n * n * res * res * 3 * 4 / 1e9,
                         "packed_mb": out.stat().st_size / 1e6, **r})
            print(f"  {label}: {r}", file=sys.stderr)
    text = (f"DFMF → packed straight from the factors (`mi-btf compress FILE.btf`), generated files of rank "
            f"{a.rank} per channel, C = {a.components}, 8-bit; one fresh interpreter per case, peak RSS = its "
            "own VmHWM. \"raw\" is the float32 raw BTF that importing first would have written.\n\n"
            + table(rows, [("case", "case", "s"), ("directions", "directions", "s"), ("texels", "texels", "s"),
                           ("file_mb", "DFMF file (MB)", ".1f"), ("raw_gb", "raw not written (GB)", ".1f"),
                           ("packed_mb", "packed (MB)", ".1f"), ("pca_s", "PCA (s)", ".1f"),
                           ("wall_s", "total (s)", ".1f"), ("peak_rss_mb", "peak RSS (MB)", ".0f"),
                           ("rel_rmse_pct", "rel. RMSE (%)", ".3f")]))
    save("scale", rows, text)


if __name__ == "__main__":
    main()
