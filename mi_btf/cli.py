"""The ``mi-btf`` command line: one subcommand per step of the pipeline."""
from __future__ import annotations

import argparse
import json
import os
import sys


#: Modules with an ``add_commands(subparsers)`` function, in --help order.
COMMAND_MODULES = ["mi_btf.demo", "mi_btf.synth", "mi_btf.formats", "mi_btf.render", "mi_btf.server"]


def _subset(text: str):
    return "all" if text == "all" else int(text)


def cmd_compress(a):
    from compress.encoder import compress_file
    from compress.report import format_report
    from .raw import open_raw

    raw = open_raw(a.raw)
    size = raw.shape[0] if a.subset == "all" else a.subset
    meta = compress_file(a.raw, a.output, subset_size=size, components=a.components, bits=a.bits,
                         method=a.method, quant=a.quant, power_iters=a.power_iters, seed=a.seed,
                         progress=not a.quiet)
    print(f"wrote {a.output} ({os.path.getsize(a.output) / 1e6:.3f} MB): {meta['subsets']} subsets of "
          f"{meta['subset_size']} views, C = {meta['components']}, {meta['bits']}-bit L, "
          f"{meta['error_report']['encode_seconds']:.1f} s")
    print(format_report(meta["error_report"]))


def cmd_info(a):
    from compress.report import format_report
    from .packed import read_packed

    p = read_packed(a.file)
    m = dict(p.meta)
    rep = m.pop("error_report", None)
    if a.json:
        print(json.dumps(p.meta, indent=1))
        return
    print(f"{a.file}: {os.path.getsize(a.file)} bytes, header {p.header_bytes()} bytes")
    for k, v in m.items():
        print(f"  {k}: {json.dumps(v)}")
    print("  tensors:")
    for name, (b, e) in sorted(p.offsets.items(), key=lambda kv: kv[1]):
        print(f"    {name:<14} bytes {b:>10}..{e:<10} ({e - b} bytes)")
    if rep:
        print(format_report(rep))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mi-btf", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    import importlib
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)

    p = sub.add_parser("compress", help="compress a raw BTF into a packed .btfz file")
    p.add_argument("raw", help="raw BTF folder")
    p.add_argument("-o", "--output", required=True, help="packed file to write (.btfz)")
    p.add_argument("--subset", type=_subset, default=3, help="views per PCA subset, or 'all' (default 3)")
    p.add_argument("--components", "-C", type=int, default=8, help="principal components (default 8)")
    p.add_argument("--bits", type=int, choices=(8, 16), default=8, help="bits per L value (default 8)")
    p.add_argument("--method", choices=("randomized", "exact"), default="randomized",
                   help="streamed randomized SVD (default) or the full SVD of the seed")
    p.add_argument("--quant", choices=("layer", "seed"), default="layer",
                   help="per-layer ranges (default) or the seed's fixed x10 mapping")
    p.add_argument("--power-iters", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_compress)

    p = sub.add_parser("info", help="print the header, sizes and error report of a packed file")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print the metadata as JSON")
    p.set_defaults(func=cmd_info)
    return ap


def main(argv=None) -> int:
    from .env import BackendError
    from .raw import FormatError

    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (FormatError, BackendError, FileNotFoundError, ValueError) as e:
        print(f"mi-btf: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
