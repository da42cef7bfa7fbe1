"""Argument types and the help format shared by every ``mi-btf`` subcommand.

Each number is range-checked where it is parsed, so a bad value is one argparse
error line (exit 2) before any work starts.
"""
from __future__ import annotations

import argparse
import math

from .atomic import check_output


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written, and every option's default after its help (options
    without a value, flags and required ones have none to show)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (action.default is not None and action.default is not False and action.default != argparse.SUPPRESS
                and not action.required
                and action.option_strings and "%(default)" not in text):
            text += " (default: %(default)s)"
        return text


def int_range(lo: int, hi: int | None = None):
    """argparse type: an integer in [lo, hi]."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{v} is outside [{lo}, {hi if hi is not None else '∞'}]")
        return v
    parse.__name__ = "integer"
    return parse


def float_range(lo: float, hi: float, lo_open: bool = False):
    """argparse type: a finite number in [lo, hi] ((lo, hi] when `lo_open`)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(v) or v > hi or v < lo or (lo_open and v == lo):
            raise argparse.ArgumentTypeError(f"{text} is outside {'(' if lo_open else '['}{lo:g}, {hi:g}]")
        return v
    parse.__name__ = "number"
    return parse


def _output(directory: bool):
    """argparse type: a path that can be written as a file (not an existing folder), or
    as a folder (not an existing file)."""
    def parse(text: str) -> str:
        try:
            check_output(text, directory)
        except OSError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return text
    parse.__name__ = "folder" if directory else "file"
    return parse


output_file = _output(directory=False)
output_folder = _output(directory=True)


def add(sub, name: str, help: str, description: str):
    """A subcommand parser with the shared help format."""
    return sub.add_parser(name, help=help, description=description, formatter_class=HelpFormatter)


def add_store_options(p):
    """--store and --compression of a command that writes a raw BTF folder."""
    p.add_argument("--store", choices=("zarr", "npy"), default="zarr",
                   help="value store of the raw folder: values.zarr (Zarr v3, one chunk per view) or "
                        "values.npy (one memory-mappable file)")
    p.add_argument("--compression", choices=("none", "zstd"), default="none",
                   help="chunk compression of a zarr store (lossless; measured noise compresses little)")
