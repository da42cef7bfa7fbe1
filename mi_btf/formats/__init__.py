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
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with open(path, "rb") as f:
        head = f.read(10)
    if head.startswith(b"PK"):
        return "ubo2003"
    if head.startswith(b"!DFMF"):
        return "dfmf"
    if head.startswith(b"!FMF") or head.startswith(b"!PVF"):
        raise FormatError(path, f"Bonn format {head[:10]!r} is not supported (only DFMF, !DFMF08FCR)")
    raise FormatError(path, f"unknown BTF format (starts with {head!r}); expected a UBO2003 zip or a DFMF .btf")


def import_btf(src, out, fmt: str = "auto", gamma: float = 2.2, order: str = "rgb", progress: bool = True) -> Path:
    fmt = detect(src) if fmt == "auto" else fmt
    if fmt == "ubo2003":
        return read_ubo2003(src, out, gamma=gamma, order=order, progress=progress)
    if fmt == "dfmf":
        return read_bonn_btf(src, out, progress=progress)
    raise ValueError(f"unknown format {fmt!r}")


def cmd_import(a):
    out = import_btf(a.src, a.output, a.format, a.gamma, a.order, not a.quiet)
    from ..raw import open_raw
    r = open_raw(out)
    print(f"wrote {out}: {r.shape[0]} views x {r.shape[1]} lights, {r.shape[3]}x{r.shape[2]} texels")


def cmd_export(a):
    if a.to == "ubo2003":
        out = write_ubo2003(a.raw, a.output, gamma=a.gamma, order=a.order, progress=not a.quiet)
    else:
        out = write_bonn_btf(a.raw, a.output, components=a.components, colour_model=a.colour_model,
                             progress=not a.quiet)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")


def add_commands(sub):
    p = sub.add_parser("import", help="convert a Bonn UBO2003 zip or DFMF .btf file into a raw BTF")
    p.add_argument("src")
    p.add_argument("-o", "--output", required=True, help="raw BTF folder to write")
    p.add_argument("--format", choices=("auto", "ubo2003", "dfmf"), default="auto")
    p.add_argument("--gamma", type=float, default=2.2, help="JPEG decoding gamma (default 2.2)")
    p.add_argument("--order", choices=("rgb", "bgr"), default="rgb", help="JPEG channel order")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("export", help="write a raw BTF as a UBO2003 zip or a DFMF .btf file")
    p.add_argument("raw")
    p.add_argument("--to", choices=("ubo2003", "dfmf"), required=True)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--gamma", type=float, default=2.2)
    p.add_argument("--order", choices=("rgb", "bgr"), default="rgb")
    p.add_argument("-C", "--components", type=int, default=32, help="DFMF components per channel")
    p.add_argument("--colour-model", type=int, choices=(0, 11), default=0)
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_export)
