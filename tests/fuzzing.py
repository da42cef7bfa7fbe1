"""Mutation fuzzing of the three readers (packed ``.btfz``, DFMF ``.btf``, UBO2003 zip).

Shared by the bounded property-based run in ``tests/test_fuzz.py`` (hypothesis
draws the seeds) and by ``benchmarks/fuzz_bench.py`` (≥ 10 000 cases per reader).
A case is a seed: :func:`mutate` turns the reader's corpus file into one malformed
file, deterministically, by byte edits, edits of the JSON header / metadata (packed)
or of 32-bit fields (DFMF), or by rebuilding the zip with edited entries.

Every case ends in one of the outcomes of :data:`OUTCOMES`; only ``clean error``
and ``accepted`` are correct; ``left behind`` is a refused file that left its output
or a temporary file in the output's folder (the bench also counts hangs and
over-allocations).
"""
from __future__ import annotations

import io
import json
import random
import re
import shutil
import struct
import tempfile
import zipfile
from pathlib import Path

CORPUS = Path(__file__).resolve().parent / "corpus"
READERS = {"packed": "tiny.btfz", "packed2": "tiny2.btfz", "packed2w": "tiny2w.btfz", "dfmf": "tiny.btf",
           "zip": "tiny.zip"}
OUTCOMES = ("clean error", "accepted", "other exception", "left behind")

INTERESTING_INTS = [0, 1, 2, 3, -1, 7, 8, 255, 256, 65535, 65536, 1 << 31, (1 << 32) - 1, 1 << 40, 1 << 62,
                    -(1 << 31)]
INTERESTING_JSON = [None, True, False, 0, -1, 8.0, 1e308, "", "U8", [], {}, ["U8"], {"a": 1}, [[[[1]]]],
                    10 ** 300, "x" * 1000, [0, 1 << 62], [-5, 3], 3.5]


def corpus(reader: str) -> bytes:
    return (CORPUS / READERS[reader]).read_bytes()


# --- mutators -------------------------------------------------------------------------------

def _bytes(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.choice([1, 1, 2, 4, 16])):
        op = rng.randrange(7)
        at = rng.randrange(len(b)) if b else 0
        if op == 0 and b:
            b[at] ^= 1 << rng.randrange(8)
        elif op == 1 and b:
            b[at] = rng.choice([0, 0xFF, 0x7F, 0x80, 0x22, 0x5B, 0x7B])
        elif op == 2:
            del b[at:at + rng.randrange(1, 64)]
        elif op == 3:
            b[at:at] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 16)))
        elif op == 4:
            b = b[:rng.randrange(len(b) + 1)]
        elif op == 5 and len(b) >= 4:
            at -= at % 4
            b[at:at + 4] = struct.pack("<I", rng.choice(INTERESTING_INTS) & 0xFFFFFFFF)
        elif op == 6 and b:
            n = rng.randrange(1, 32)
            b[at:at] = b[at:at + n] * rng.randrange(1, 4)
    return bytes(b)


def _deep(rng):
    n = rng.choice([40, 1000, 100_000])
    return "[" * n + "]" * n


def _edit_json(rng: random.Random, obj):
    """Replace one random node of `obj` (in place where possible); returns the new root."""
    path, node = [], obj
    while isinstance(node, (dict, list)) and node and rng.random() < 0.75:
        key = rng.choice(list(node)) if isinstance(node, dict) else rng.randrange(len(node))
        path.append((node, key))
        node = node[key]
    new = rng.choice(INTERESTING_JSON + ["DEEP"])
    if new == "DEEP":
        new = json.loads("[" * 30 + "]" * 30)
    if isinstance(node, int) and not isinstance(node, bool) and rng.random() < 0.5:
        new = node + rng.choice([-1, 1, 1 << 20, -node - 1])
    if not path:
        return new
    parent, key = path[-1]
    if isinstance(parent, dict) and rng.random() < 0.15:
        del parent[key]
    elif isinstance(parent, dict) and rng.random() < 0.1:
        parent[f"extra{rng.randrange(9)}"] = new
    else:
        parent[key] = new
    return obj


def _packed(rng: random.Random, data: bytes) -> bytes:
    n = struct.unpack("<Q", data[:8])[0]
    hdr, body = json.loads(data[8:8 + n]), data[8 + n:]
    meta = json.loads(hdr["__metadata__"]["mi_btf"])
    op = rng.randrange(6)
    if op == 0:
        hdr = _edit_json(rng, hdr)
    elif op == 1:
        meta = _edit_json(rng, meta)
    elif op == 2:                                   # raw text edits of the header
        text = json.dumps(hdr)
        if rng.random() < 0.5:
            text = text.replace('"__metadata__"', f'"__metadata__": {_deep(rng)}, "m"', 1)
        else:
            enc = rng.choice(["utf-16", "utf-8-sig", "latin-1"])
            text = text.replace("mi-btf", "mi-btf\u00e9") if enc == "latin-1" else text
            head = text.encode(enc)
            return struct.pack("<Q", len(head)) + head + body
        head = text.encode()
        return struct.pack("<Q", len(head)) + head + body
    elif op == 3:                                   # body: trailing bytes, gaps, cuts
        body = body + b"\0" * rng.randrange(1, 64) if rng.random() < 0.5 else body[:rng.randrange(len(body))]
    elif op == 4:
        meta_text = json.dumps(meta)
        if rng.random() < 0.5:
            meta_text = meta_text.replace('"bits": 16', f'"bits": {_deep(rng)}', 1)
        else:
            v = str(meta.get("version", 1)) if isinstance(meta, dict) else "1"
            meta_text = meta_text.replace(f'"version": {v}', rng.choice(['"version": true', '"version": 1.0',
                                                                         '"version": 2', '"version": 1',
                                                                         '"version": ' + "1" * 5000]), 1)
        hdr["__metadata__"]["mi_btf"] = meta_text
        head = json.dumps(hdr).encode()
        return struct.pack("<Q", len(head)) + head + body
    else:
        return _bytes(rng, data)
    if isinstance(hdr, dict) and isinstance(hdr.get("__metadata__"), dict):
        try:
            hdr["__metadata__"]["mi_btf"] = json.dumps(meta)
        except TypeError:
            pass
    try:
        head = json.dumps(hdr).encode()
    except (TypeError, ValueError):
        head = b"{}"
    return struct.pack("<Q", len(head)) + head + body


def _dfmf(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    op = rng.randrange(4)
    if op == 0:                                     # a 32-bit field in the header and sampling
        at = rng.randrange(10, min(len(b) - 4, 700))
        b[at:at + 4] = struct.pack("<I", rng.choice(INTERESTING_INTS) & 0xFFFFFFFF)
        return bytes(b)
    if op == 1:                                     # a float: NaN, inf, huge, negative
        at = rng.randrange(10, len(b) - 4)
        b[at:at + 4] = struct.pack("<f", rng.choice([float("nan"), float("inf"), -1.0, 1e30, 0.0, 7.0]))
        return bytes(b)
    return _bytes(rng, data)


def _jpeg(rng: random.Random, size=(4, 3)) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    fmt = rng.choice(["JPEG", "JPEG", "PNG", "BMP", "TIFF", "PPM", "WEBP", "GIF"])
    w, h = size if rng.random() < 0.7 else rng.choice([(1, 1), (9000, 9000), (5, 3), (4, 4)])
    if w * h > 1 << 20:                             # a bomb: a small file claiming a huge image
        img = Image.new("L", (w, h))
        img.save(buf, "PNG" if fmt != "JPEG" else "JPEG", quality=1)
    else:
        Image.new("RGB", (w, h), (rng.randrange(256),) * 3).save(buf, fmt)
    return buf.getvalue()


def _zip(rng: random.Random, data: bytes) -> bytes:
    if rng.random() < 0.35:
        return _bytes(rng, data)
    src = zipfile.ZipFile(io.BytesIO(data))
    names = src.namelist()
    out = io.BytesIO()
    victim = rng.choice(names)
    op = rng.randrange(7)
    with zipfile.ZipFile(out, "w") as dst:
        for name in names:
            content = src.read(name)
            method = zipfile.ZIP_STORED
            if name == victim:
                if op == 0:
                    content = _jpeg(rng)
                elif op == 1:
                    content = _bytes(rng, content)
                elif op == 2 and name.endswith(".json"):
                    content = rng.choice([b'{"scale": NaN}', b'{"scale": -1}', b'{"scale": "2"}', b"[]",
                                          b'{"scale": ' + b"[" * 100_000 + b"]" * 100_000 + b"}",
                                          b'{"scale": 1, "pad": "' + b" " * 400_000 + b'"}'])
                    method = zipfile.ZIP_DEFLATED
                elif op == 3:
                    continue                        # a missing image
                elif op == 4:
                    name = rng.choice([name.replace("tv", "tv9"), name.replace(".jpg", ".png"),
                                       name.replace("tl0", "tl95"), name + ".jpg", "x/" + name])
                elif op == 5:
                    method = zipfile.ZIP_DEFLATED
                    dst.writestr(name + ".dup" if rng.random() < 0.5 else name.replace("00", "01", 1),
                                 content, method)
            dst.writestr(name, content, method)
    blob = bytearray(out.getvalue())
    if op == 6:                                     # directory fields: version, method, flags, name bytes
        at = blob.rfind(b"PK\x01\x02")
        if at >= 0:
            field = rng.choice([(6, 2), (8, 2), (10, 2), (46, 1)])
            blob[at + field[0]:at + field[0] + field[1]] = bytes(rng.randrange(256) for _ in range(field[1]))
    return bytes(blob)


MUTATORS = {"packed": _packed, "packed2": _packed, "packed2w": _packed, "dfmf": _dfmf,
            "zip": _zip}             # packed2: format version 2; packed2w: with wavelet layers


def mutate(reader: str, seed: int, base: bytes | None = None) -> bytes:
    """The malformed file of case `seed` for `reader` (deterministic)."""
    rng = random.Random(seed)
    return MUTATORS[reader](rng, corpus(reader) if base is None else base)


# --- running a case -------------------------------------------------------------------------

def read(reader: str, path: Path, out: Path):
    """Run `reader` on `path` the way the CLI does; raise whatever it raises."""
    if reader.startswith("packed"):
        from compress.report import format_report
        from mi_btf.packed import read_packed
        p = read_packed(path)
        p.layers(min(p.components, 1))
        if "error_report" in p.meta:
            format_report(p.meta["error_report"])
        return
    from mi_btf.formats import import_btf
    from mi_btf.raw import open_raw
    import_btf(path, out, progress=False)
    open_raw(out)                                   # an accepted file must give a readable raw


def _empty(folder: Path):
    for p in folder.iterdir():
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink()


def run_case(reader: str, data: bytes, workdir: Path) -> tuple[str, str]:
    """(outcome, detail) of reading the bytes `data` with `reader`."""
    import warnings
    from mi_btf.raw import FormatError
    _empty(workdir)
    path = workdir / ("case" + Path(READERS[reader]).suffix)
    out = workdir / "out.raw"
    path.write_bytes(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            read(reader, path, out)
        result = "accepted", ""
    except FormatError as e:
        result = "clean error", str(e)
    except Exception as e:                          # noqa: BLE001 - the point is to see them all
        result = "other exception", f"{e.__class__.__name__}: {e}"[:300]
    keep = {path.name} | ({out.name} if result[0] == "accepted" else set())
    leftovers = sorted(p.name for p in workdir.iterdir() if p.name not in keep)
    _empty(workdir)
    if leftovers and result[0] != "other exception":
        return "left behind", f"{result[0]}; left {leftovers}"
    return result


def workdir() -> Path:
    return Path(tempfile.mkdtemp(prefix="mi-btf-fuzz-"))


# --- the browser's reader -------------------------------------------------------------------

#: JSON gives JavaScript no integer type: where JSON.parse does not show a number's source text
#: (Node 20), the browser's reader reads a metadata integer written as 8.0 as 8, which the
#: Python reader refuses (mi_btf/web/check.js)
INTEGRAL_FLOAT = re.compile(r"metadata field '[\w.\[\]]+' is -?\d+\.0\b")


def python_answer(path) -> tuple[str | None, tuple[int, int] | None]:
    """The Python reader's answer on packed file `path`, in the terms of tests/js/read_packed.mjs:
    (its FormatError message, None) or (None, (layer count, sum of the layers' values))."""
    from mi_btf.packed import read_packed
    from mi_btf.raw import FormatError
    try:
        p = read_packed(path)
    except FormatError as e:
        return str(e), None
    return None, (p.L.shape[0], int(p.L.astype("int64").sum()))


def web_agrees(name: str, python_error: str | None, web: dict, exact_integers: bool = False) -> bool:
    """Whether the browser reader's answer `web` for file `name` (an entry of
    tests/js/read_packed.mjs's output) agrees with the Python reader's (`python_error`: its
    FormatError message, None where it read the file): both read it, or the browser refuses
    it with one BTFFormatError that starts with `name` and names the field the Python message
    names (its first '…'-quoted name, a JSON parser's parenthesized detail left out). Where
    the Python reader refuses an integer written as 8.0, either answer agrees, unless
    `exact_integers` (a JavaScript that shows JSON.parse a number's source text: browsers)."""
    if python_error is None:
        return web["outcome"] == "accepted"
    if INTEGRAL_FLOAT.search(python_error) and not exact_integers:
        return web["outcome"] in ("accepted", "BTFFormatError")
    field = re.search(r"'[^']*'", re.sub(r" \(.*\)$", "", python_error.split(": ", 1)[1]))
    return (web["outcome"] == "BTFFormatError" and web["message"].startswith(f"{name}: ")
            and (field is None or field.group(0) in web["message"]))
