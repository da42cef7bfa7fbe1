"""Real BTF formats in and out: Bonn UBO2003/ATRIUM image zips and DFMF ``.btf`` files."""
from __future__ import annotations

from pathlib import Path

from .bonn_btf import read_bonn_btf, write_bonn_btf
from .ubo2003 import read_ubo2003, write_ubo2003

__all__ = ["read_bonn_btf", "write_bonn_btf", "read_ubo2003", "write_ubo2003", "import_btf", "add_commands"]


def detect(path) -> str:
    """'ubo2003' for a zip, 'dfmf' for a Bonn .btf file (by content, not by name)."""
    from ..raw import FormatError
    path = Path(path)
    if path.is_dir():
        raise FormatError(path, "is a folder; expected a UBO2003 zip or a DFMF .btf file")
    if not path.is_file():
        raise FormatError(path, "no such file")
    with open(path, "rb") as f:
        head = f.read(10)
    if head.startswith(b"PK"):
        return "ubo2003"
    if head.startswith(b"!DFMF"):
        return "dfmf"
    if head.startswith(b"!FMF") or head.startswith(b"!PVF"):
        raise FormatError(path, f"Bonn format {head[:10]!r} is not supported (only DFMF, !DFMF08FCR)")
    raise FormatError(path, f"unknown BTF format (starts with {head!r}); expected a UBO2003 zip or a DFMF .btf")


def import_btf(src, out, fmt: str = "auto", gamma: float = 2.2, order: str = "rgb", progress: bool = True,
               store: str = "zarr", compression: str = "none") -> Path:
    """Convert a UBO2003 zip or a DFMF file `src` (`fmt`: 'auto', 'ubo2003', 'dfmf') into the
    raw BTF folder `out` (`store`, `compression`: as :class:`~mi_btf.raw.RawWriter`)."""
    fmt = detect(src) if fmt == "auto" else fmt
    if fmt == "ubo2003":
        return read_ubo2003(src, out, gamma=gamma, order=order, progress=progress, store=store,
                            compression=compression)
    if fmt == "dfmf":
        return read_bonn_btf(src, out, progress=progress, store=store, compression=compression)
    raise ValueError(f"unknown format {fmt!r}")


def cmd_import(a):
    out = import_btf(a.src, a.output, a.format, a.gamma, a.order, not a.quiet, a.store, a.compression)
    from ..raw import open_raw
    r = open_raw(out)
    print(f"wrote {out}: {r.shape[0]} views x {r.shape[1]} lights, {r.shape[3]}x{r.shape[2]} texels")


def cmd_export(a):
    if a.to == "ubo2003":
        out = write_ubo2003(a.raw, a.output, gamma=a.gamma, order=a.order, progress=not a.quiet)
    else:
        out = write_bonn_btf(a.raw, a.output, components=a.components, colour_model=a.colour_model,
                             refine_iters=a.fit_iters, progress=not a.quiet)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")


def add_commands(sub):
    from ..cliargs import add, add_store_options, float_range, int_range, output_file, output_folder
    p = add(sub, "import", "convert a Bonn UBO2003 zip or DFMF .btf file into a raw BTF",
            "Reads a Bonn UBO2003 / ATRIUM zip of JPEGs or a DFMF .btf file (colour models 0 and 11,\n"
            "as Bonn's btflib decodes them) into a raw BTF folder, view by view (docs/format.md §5).")
    p.add_argument("src", help="UBO2003 / ATRIUM .zip or DFMF .btf file")
    p.add_argument("-o", "--output", required=True, type=output_folder, help="raw BTF folder to write")
    p.add_argument("--format", choices=("auto", "ubo2003", "dfmf"), default="auto",
                   help="input format; auto: from the file's first bytes")
    p.add_argument("--gamma", type=float_range(0, 10, lo_open=True), default=2.2,
                   help="JPEG decoding gamma (zip only)")
    p.add_argument("--order", choices=("rgb", "bgr"), default="rgb", help="JPEG channel order (zip only)")
    add_store_options(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_import)

    p = add(sub, "export", "write a raw BTF as a UBO2003 zip or a DFMF .btf file",
            "Writes a raw BTF folder as a UBO2003-style zip of JPEGs or as a DFMF .btf file\n"
            "(!DFMF08FCR, float16 factors, the layout Bonn's btflib reads). A DFMF file keeps the first\n"
            "C principal components of each colour channel; the error falls with C (measured on the stone\n"
            "sample, 16² texels, 16 spp, relative RMSE: colour model 0 14.1 % at C = 32, 6.8 % at\n"
            "C = 128; colour model 11 14.3 % and 7.4 %, after its linear-domain fit, which costs\n"
            "one pass over the raw per iteration).")
    p.add_argument("raw", help="raw BTF folder")
    p.add_argument("--to", choices=("ubo2003", "dfmf"), required=True, help="output format")
    p.add_argument("-o", "--output", required=True, type=output_file, help="file to write (.zip or .btf)")
    p.add_argument("--gamma", type=float_range(0, 10, lo_open=True), default=2.2,
                   help="JPEG encoding gamma (ubo2003 only)")
    p.add_argument("--order", choices=("rgb", "bgr"), default="rgb", help="JPEG channel order (ubo2003 only)")
    p.add_argument("-C", "--components", type=int_range(1, 4096), default=64,
                   help="DFMF components per colour channel, 1 .. 4096 (dfmf only)")
    p.add_argument("--colour-model", type=int, choices=(0, 11), default=0,
                   help="DFMF colour model: 0 = RGB, 11 = log Y, U/Y, V/Y (dfmf only)")
    p.add_argument("--fit-iters", type=int_range(0, 10000), default=60,
                   help="L-BFGS iterations of the colour-model-11 linear-domain fit per channel; "
                        "0: log-domain PCA only (dfmf, colour model 11 only)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_export)
