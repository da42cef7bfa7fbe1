"""mi-btf: measured materials (BTFs) for Mitsuba 3 and the web.

One subcommand per step of the data flow: synth or import a raw BTF, compress it
into a packed .btfz file, then render, compare or serve it. 'mi-btf COMMAND -h'
describes each. Errors are one line on stderr with exit status 2.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import traceback

from .cliargs import HelpFormatter, add, float_range, int_range


#: Modules with an ``add_commands(subparsers)`` function, in --help order.
COMMAND_MODULES = ["mi_btf.demo", "mi_btf.synth", "mi_btf.formats", "mi_btf.render", "mi_btf.server", "mi_btf.site"]


def _subset(text: str):
    return "all" if text == "all" else int_range(1, 1 << 16)(text)


def _snr_target(a) -> dict:
    """The SNR target and weighting of ``mi-btf compress`` options `a`: --snr as given, or,
    with no target and no -C (and a file rate control can write), the default SNR target
    (compress.rate.DEFAULT_SNR), which a DFMF input does without; --weight defaults to
    ``views`` for an SNR target and ``values`` for the others."""
    default = (a.snr is None and a.bytes is None and a.psnr is None and a.components is None
               and a.format_version >= 2 and a.quant == "layer")
    snr = _default_snr() if default else a.snr
    weighting = a.weight or ("views" if snr is not None else "values")
    return {"target_snr": snr, "weighting": weighting, "snr_default": default}


def cmd_compress(a):
    import time
    from pathlib import Path

    from compress.encoder import compress_files
    from compress.report import format_db, format_report, target_note
    from .atomic import check_output

    if len(a.inputs) > 1:
        check_output(a.output, directory=True)
        stems = [Path(p.rstrip("/")).name.split(".")[0] or "btf" for p in a.inputs]
        dup = sorted({s for s in stems if stems.count(s) > 1})
        if dup:
            raise ValueError(f"inputs {', '.join(dup)} would write the same {dup[0]}.btfz in {a.output}; "
                             "convert them in separate runs")
        outputs = [Path(a.output) / f"{s}.btfz" for s in stems]
    else:
        outputs = [Path(check_output(a.output))]
    t0 = time.perf_counter()
    metas = compress_files(a.inputs, outputs, scheduler=a.scheduler, progress=not a.quiet,
                           subset_size=a.subset, components=a.components, bits=a.bits, method=a.method,
                           quant=a.quant, power_iters=a.power_iters, seed=a.seed, version=a.format_version,
                           target_bytes=a.bytes, target_psnr=a.psnr, parallax=a.parallax, deflate=a.deflate,
                           **_snr_target(a))
    wall = time.perf_counter() - t0
    for out, meta in zip(outputs, metas):
        size = os.path.getsize(out)
        print(f"wrote {out} ({size / 1e6:.3f} MB): {meta['subsets']} subsets of "
              f"{meta['subset_size']} views, C = {meta['components']}, {meta['bits']}-bit L")
        rate = meta["encoder"].get("rate") or {}
        if rate.get("target_snr") is not None:
            reached = "∞ (no error beyond the noise)" if rate["snr_db"] is None else f"{rate['snr_db']:.2f} dB"
            noise = ", the raw's noise not counted" if rate["noise"] > 0 else ""
            print(f"  SNR {reached} (target {rate['target_snr']:g} dB, --weight {rate['weighting']}{noise})")
        note = target_note(meta, size)
        if note:
            print(f"mi-btf: note: {out}: {note}", file=sys.stderr)
        if len(outputs) == 1:
            print(format_report(meta["error_report"]))
        else:
            rep = meta["error_report"]
            print(f"  rel. RMSE {rep['rel_rmse_pct']:.2f} %, PSNR {format_db(rep['psnr_db']).strip()}")
    print(f"{len(outputs)} file(s) in {wall:.1f} s" + (f" on {a.scheduler}" if a.scheduler else ""))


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


def _default_snr() -> float:
    from compress.rate import DEFAULT_SNR
    return DEFAULT_SNR


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mi-btf", description=__doc__, formatter_class=HelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    import importlib
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)

    p = add(sub, "compress", "compress raw BTFs (or Bonn DFMF .btf files, UBO2003 zips) into packed .btfz files",
            "PCA over subsets of neighbouring views (L = [m | UΣ], R = [1; Vᵀ]), quantized layers and an\n"
            "error report for every prefix of components (docs/format.md). A DFMF .btf file (colour\n"
            "model 0) is converted straight from its own factors, with no raw BTF in between: the exact\n"
            "PCA from a QR of each factor and a small SVD (--method and the randomized options do not\n"
            "apply), then one decoding pass for the error report. A UBO2003 zip is imported into a\n"
            "temporary raw folder beside the output first.\n\n"
            "The passes over the data run as Dask graphs, on the local threaded scheduler or, with\n"
            "--scheduler, on a dask.distributed cluster whose workers see the inputs at the same paths.\n"
            "Several inputs (-o is then a folder, one NAME.btfz per input) run side by side on the\n"
            "same scheduler under one progress bar.")
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="raw BTF folder (btf.json + values.zarr or values.npy), DFMF .btf file or UBO2003 .zip")
    p.add_argument("-o", "--output", required=True,
                   help="packed file to write (.btfz); with several inputs, the folder to write them into")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="dask.distributed scheduler to run on, e.g. tcp://127.0.0.1:8786 (default: the local "
                        "threaded scheduler)")
    p.add_argument("--subset", type=_subset, default=3, help="views per PCA subset (1 .. views), or 'all'")
    p.add_argument("--components", "-C", type=int_range(0, 4096), default=None,
                   help="principal components per subset, 0 .. 4096: a fixed C, without rate control (for a "
                        "DFMF file and --format-version 1 the default is 8); with a target, the most a subset "
                        "may get (default 48, doubled up to 192 while the target needs more). With none of -C, "
                        "--bytes, --psnr and --snr, the default --snr target applies")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--bytes", type=int_range(1024, 2 ** 50), metavar="N",
                        help="rate control: the component count of every subset and the quantization step "
                             "that give the best PSNR in at most N file bytes (docs/format.md §3.8); a note "
                             "on stderr says when the -C cap leaves more than 1 %% of them unused")
    target.add_argument("--psnr", type=float_range(1.0, 200.0), metavar="DB",
                        help="rate control: the fewest bytes for at least this PSNR (dB, against the raw); "
                             "a note on stderr says when the file falls short of it")
    target.add_argument("--snr", type=float_range(1.0, 200.0), metavar="DB",
                        help="rate control: the fewest bytes for at least this signal-to-error ratio (dB) "
                             "against the raw, each view weighted as --weight says, with the raw's own noise, "
                             "where its btf.json records it, not counted as error (docs/format.md §3.8); "
                             f"the default target is --snr {_default_snr():g} --weight views")
    p.add_argument("--weight", choices=("values", "views"), default=None,   # compress.rate.WEIGHTINGS
                   help="what --bytes and --snr weigh: the squared error of every measured value alike (the "
                        "PSNR against the raw), or each view's weighted by cos θ_view, its share of a rendered "
                        "surface (better renders, a lower PSNR; docs/format.md §3.8); default: views for "
                        "--snr, values for --bytes")
    p.add_argument("--format-version", type=int, choices=(1, 2), default=2,
                   help="packed format version to write: 2 (deflate-coded, 8-bit R, a preview layer) or 1 "
                        "(read by mi-btf 0.1)")
    p.add_argument("--parallax", action=argparse.BooleanOptionalAction, default=None,
                   help="estimate the material's height above the rectification plane and store it, so that "
                        "decoders shift each blended view by its parallax (docs/format.md §3.9; default: on "
                        "for format version 2)")
    p.add_argument("--deflate", choices=("best", "fast"), default="best",        # mi_btf.packed.DEFLATE
                   help="version 2 stream coder: zopfli (the smallest file, about 200 KB/s) or zlib level 9 "
                        "(fast); every reader inflates both")
    p.add_argument("--bits", type=int, choices=(8, 16), default=8, help="bits per stored layer value")
    p.add_argument("--method", choices=("randomized", "exact"), default="randomized",
                   help="streamed randomized SVD, or the full SVD of each subset (as in the thesis)")
    p.add_argument("--quant", choices=("layer", "seed"), default="layer",
                   help="a quantization range per layer and subset, or the thesis' fixed x10 mapping")
    p.add_argument("--power-iters", type=int_range(0, 20), default=2,
                   help="power iterations of the randomized SVD (more: closer to the exact SVD, slower)")
    p.add_argument("--seed", type=int_range(0, 2 ** 32 - 1), default=0, help="random seed of the randomized SVD")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_compress)

    p = add(sub, "info", "print the header, sizes and error report of a packed file",
            "Validates a packed .btfz file field by field and prints its metadata, the byte range of\n"
            "every tensor and the error report.")
    p.add_argument("file", help="packed file (.btfz)")
    p.add_argument("--json", action="store_true", help="print the metadata as JSON")
    p.set_defaults(func=cmd_info)
    return ap


def reference(columns: int = 100) -> str:
    """The command-line reference, ``docs/cli.md``: ``mi-btf -h`` and every ``mi-btf COMMAND -h``
    as argparse writes them at `columns` columns, with this checkout's root written as ``./``
    (the default paths beside the package)."""
    from pathlib import Path
    root = str(Path(__file__).resolve().parent.parent) + os.sep
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(columns)       # argparse sizes its help to the terminal
    try:
        ap = build_parser()
        sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
        parts = ["# mi-btf: command-line reference", "",
                 "Generated from the parsers (`mi_btf.cli.reference()`; `tests/test_cli.py` checks that it",
                 "is current). Each section is what `mi-btf COMMAND -h` prints.", "",
                 "```text", ap.format_help().rstrip(), "```", ""]
        for name, p in sub.choices.items():
            for act in p._actions:              # before formatting: argparse wraps the text it is given
                if isinstance(act.default, str) and act.default.startswith(root):
                    act.default = "./" + act.default[len(root):]
            parts += [f"## mi-btf {name}", "", "```text", p.format_help().rstrip(), "```", ""]
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old
    return "\n".join(parts)


#: errors a user can fix: one line, exit status 2
USER_ERRORS = (ValueError, OSError)


def main(argv=None) -> int:
    from .env import BackendError

    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except KeyboardInterrupt:
        print("mi-btf: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:                                 # 'mi-btf info F | head': the reader left
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # no second error at exit
        return 141
    except (BackendError, *USER_ERRORS) as e:            # FormatError is a ValueError
        text = str(e) if not isinstance(e, OSError) or not e.filename else f"{e.filename}: {e.strerror}"
        print(f"mi-btf: error: {' '.join(text.split())}", file=sys.stderr)
        return 2
    except Exception:                                       # noqa: BLE001
        print("mi-btf: internal error - this is a bug, please report it with the command line and the "
              "traceback below", file=sys.stderr)
        traceback.print_exc()
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
