"""The packed BTF file (``.btfz``): a safetensors container in GPU texture layout.

See ``docs/format.md`` for the normative description. In short, with C
components, S view subsets, V views, Lt lights and an H × W texel grid:

========================  =========  ================  ==========================================
tensor                    dtype      shape             meaning
========================  =========  ================  ==========================================
``L``                     u8 / u16   (C+1, S, H, W)    quantized layers [mean | UΣ], component-major
``L_range``               f32        (C+1, S, 2)       (offset, scale): x = offset + scale·q/qmax
``R``                     f16        (C+1, V, Lt, 3)   [1; Vᵀ] per view, light and RGB channel
``view_subset``           i32        (V,)              subset holding each view
``view_dirs``             f32        (V, 3)            measured view directions
``light_dirs``            f32        (Lt, 3)           measured light directions
``{view,light}_planes``   f32        (T, 3, 3)         triangle edge normals (Hatka–Haindl)
``{view,light}_index``    i32        (T, 3)            measured direction of each vertex
``{view,light}_adj``      i32        (T, 3)            neighbour across each edge, -1 none
``{view,light}_grid``     i32        (G, G)            triangle at each parabolic-map cell
========================  =========  ================  ==========================================

That is version 1. Version 2 (written by default, docs/format.md §3.8) stores every tensor
as zlib streams of its bytes by byte plane, in stream order; L and R become one tensor
``layers`` (L[0], R[0], L[1], …), R is 8-bit with ``R_range`` (C+1, V, 2), and a ``preview``
(S, ⌈H/4⌉, ⌈W/4⌉) of the mean layer comes before the layers; a layer L[k] may be stored as
its reversible 5/3 wavelet coefficients (``coding.wavelet``, :mod:`mi_btf.wavelet`).
:func:`read_packed` reads both versions and returns the same arrays (R as float16) for either.
"""
from __future__ import annotations

import json
import math
import mmap
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .interp import Triangulation
from .raw import COLOUR_SPACE, CONVENTION, FormatError, is_int, parse_json

FORMAT = "mi-btf"
VERSION = 2                      #: the version written
VERSIONS = (1, 2)                #: the versions read
CODEC = "deflate"                #: version 2: every tensor is zlib streams (RFC 1950), see docs/format.md §3.8
R_BITS = 8                       #: version 2: bits per stored R value
MAX_INFLATE = 1032               #: deflate expands at most 1032-fold (RFC 1951's longest match per 2 bits)
SUFFIX = ".btfz"
MAX_HEADER = 16 << 20            # bytes of JSON header a reader accepts
_ST_DTYPES = {"U8": np.uint8, "U16": np.uint16, "I32": np.int32, "F16": np.float16, "F32": np.float32}
_NP_TO_ST = {np.dtype(v).newbyteorder("<"): k for k, v in _ST_DTYPES.items()}
TABLES = ("planes", "index", "adj", "grid")


@dataclass
class PackedBTF:
    """An opened, validated packed BTF. Arrays are read-only memory maps.

    L: (C+1, S, H, W) uint8 or uint16; L_range: (C+1, S, 2) float32;
    R: (C+1, V, Lt, 3) float16; view_subset: (V,) int32;
    view_dirs, light_dirs: (N, 3) float32; view_tri, light_tri: Triangulation
    (without ``verts``); meta: the metadata dict; offsets: tensor name ->
    (begin, end) absolute byte range in the file.
    """

    L: np.ndarray
    L_range: np.ndarray
    R: np.ndarray
    view_subset: np.ndarray
    view_dirs: np.ndarray
    light_dirs: np.ndarray
    view_tri: Triangulation
    light_tri: Triangulation
    meta: dict
    offsets: dict = field(default_factory=dict)
    path: Path | None = None
    chunks: dict = field(default_factory=dict)       #: version 2: name -> [(begin, end)] of each stream
    preview: np.ndarray | None = None                #: version 2: (S, h, w) coarse mean layer, as L
    R_range: np.ndarray | None = None                #: version 2: (C+1, V, 2) (offset, scale) of the stored R
    parallax_height: np.ndarray | None = None        #: version 2, optional: (H, W) float32 (tile widths), §3.9

    @property
    def components(self) -> int:
        return int(self.L.shape[0]) - 1

    @property
    def qmax(self) -> int:
        return (1 << int(self.meta["bits"])) - 1

    def layers(self, components: int | None = None) -> np.ndarray:
        """(k+1, S, H, W) float32 dequantized layers [mean | first k components]."""
        k = self.components if components is None else int(components)
        q = np.asarray(self.L[: k + 1], dtype=np.float32)
        rng = np.asarray(self.L_range[: k + 1], dtype=np.float32)
        return rng[:, :, 0, None, None] + rng[:, :, 1, None, None] * (q / np.float32(self.qmax))

    @property
    def version(self) -> int:
        return int(self.meta["version"])

    def component_range(self, k: int) -> tuple[int, int]:
        """Absolute byte range of layer k (0 = mean) of every subset in the file (version 2:
        its deflate stream)."""
        if self.version >= 2:
            return self.chunks["layers"][2 * k]
        begin, end = self.offsets["L"]
        step = (end - begin) // self.L.shape[0]
        return begin + k * step, begin + (k + 1) * step

    def header_bytes(self) -> int:
        """Bytes before the first tensor (8-byte length + JSON header)."""
        return min(b for b, _ in self.offsets.values())


def tables_of(prefix: str, tri: Triangulation) -> dict[str, np.ndarray]:
    return {f"{prefix}_{t}": getattr(tri, t) for t in TABLES}


#: Version 2: the order of the tensors in the file, which is the order a stream sends them in:
#: everything a first preview needs, then the layers component by component.
V2_ORDER = ("L_range", "R_range", "view_subset", "view_dirs", "light_dirs",
            *(f"{pre}_{t}" for pre in ("view", "light") for t in TABLES), "parallax_height", "preview", "layers")
V2_OPTIONAL = ("parallax_height",)        #: version 2 tensors a file may leave out (docs/format.md §3.9)
MAX_HEIGHT = 1.0                 #: tile widths: the largest |height| a reader accepts


def v2_names(present) -> list[str]:
    """The version-2 tensors of a file whose optional tensors in `present` are there, in file order."""
    return [k for k in V2_ORDER if k not in V2_OPTIONAL or k in present]


#: code_tensors codes both forms of a layer at the writer's effort where their zlib sizes
#: differ by less than this share, else only the smaller
CLOSE = 0.05
DEFLATE = ("best", "fast")        #: writer efforts: zopfli (smallest streams) or zlib level 9 (fastest)


def check_deflate(effort: str) -> str:
    """`effort` if it is one of :data:`DEFLATE`, else a ValueError that names the option."""
    if effort not in DEFLATE:
        raise ValueError(f"deflate effort must be one of {DEFLATE}, not {effort!r}")
    return effort


def zlib_stream(data: bytes, effort: str = "best") -> bytes:
    """One zlib stream (RFC 1950) of `data`. ``best``: zopfli's optimal parsing and block
    splitting, 3–13 % smaller layer streams than zlib at level 9 (64² files at rate control:
    stone 4.3 %, leather 13 %), about 200 KB/s; ``fast``: zlib level 9. Any inflate reads
    both, so the choice is the writer's alone."""
    if check_deflate(effort) == "best":
        import zopfli.zlib
        return zopfli.zlib.compress(bytes(data), numiterations=5)
    import zlib
    return zlib.compress(data, 9)


def code_tensors(tensors: dict[str, np.ndarray], effort: str = "best", levels=None) -> tuple[dict[str, bytes], dict]:
    """Version 2 coding (docs/format.md §3.8): each tensor of `tensors` (logical arrays:
    L (C+1, S, H, W), R (C+1, V, Lt, 3) uint8, L_range, R_range, preview, the direction
    tables) as zlib streams (:func:`zlib_stream` at `effort`). L and R become one tensor
    ``layers`` of 2(C+1) streams, L[k] then R[k] for k = 0 … C; every other tensor is one
    stream. levels: (C+1,) 5/3 wavelet levels to try for each L[k] (:mod:`mi_btf.wavelet`;
    0: plain), or None for all plain; a layer keeps the form whose stream is smaller: the
    zlib (level 9) streams decide, and only where they are within :data:`CLOSE` of each
    other are both forms coded at `effort` (so that zopfli codes most layers once); it
    stays plain where a coefficient would reach the guard a reader rejects.
    Returns (name -> coded bytes in file order, the metadata's ``coding`` object)."""
    parts = {}
    L, R = tensors["L"], tensors["R"]
    levels = [0] * len(L) if levels is None else [int(x) for x in levels]
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:          # both coders release the GIL
        from .wavelet import within_guard
        bits = 8 * L.dtype.itemsize
        coeffs = {k: layer_stream(L[k], lev) for k, lev in enumerate(levels) if lev}
        coeffs = {k: z for k, z in coeffs.items() if within_guard(z, bits)}
        levels = [lev if k in coeffs else 0 for k, lev in enumerate(levels)]
        trials = {k: [pool.submit(zlib_stream, shuffle(a), "fast") for a in (L[k], z)] for k, z in coeffs.items()}
        close = {}                  # layers whose two zlib sizes are within CLOSE: coded both ways at `effort`
        final = {}                  # layer streams already coded at `effort` (the trials, when it is "fast")
        for k, (plain, coded) in trials.items():
            p, c = len(plain.result()), len(coded.result())
            if effort != "fast" and abs(c - p) < CLOSE * min(c, p):
                close[k] = pool.submit(zlib_stream, shuffle(coeffs[k]), effort)
            elif c >= p:
                levels[k] = 0
            if effort == "fast":
                final[k] = (coded if levels[k] else plain).result()
        for name in v2_names(tensors):
            if name == "layers":
                parts[name] = [x for k in range(len(L)) for x in (coeffs[k] if levels[k] and k not in close else L[k],
                                                                  R[k])]
            else:
                parts[name] = [tensors[name]]
        pending = {name: [None if name == "layers" and i % 2 == 0 and i // 2 in final else
                          pool.submit(zlib_stream, shuffle(a), effort) for i, a in enumerate(arrays)]
                   for name, arrays in parts.items()}
        streams = {name: [final[i // 2] if f is None else f.result() for i, f in enumerate(fs)]
                   for name, fs in pending.items()}
        for k, f in close.items():          # stream 2k holds the plain layer: keep the smaller
            if len(f.result()) < len(streams["layers"][2 * k]):
                streams["layers"][2 * k] = f.result()
            else:
                levels[k] = 0
    coding = {"codec": CODEC, "chunks": {name: [len(b) for b in x] for name, x in streams.items()}}
    if any(levels):
        coding["wavelet"] = levels
    return {name: b"".join(x) for name, x in streams.items()}, coding


def layer_stream(q: np.ndarray, levels: int) -> np.ndarray:
    """What stream 2k holds for the layer q = L[k] (S, H, W): q itself, or at `levels` > 0
    its zigzagged 5/3 coefficients (:mod:`mi_btf.wavelet`), one size wider."""
    if not levels:
        return q
    from . import wavelet
    return wavelet.zigzag(wavelet.pack(wavelet.forward(q, levels), levels), wavelet.coded_dtype(8 * q.dtype.itemsize))


def shuffle(a: np.ndarray) -> bytes:
    """Version 2 stream content: the little-endian bytes of `a` by byte plane (every value's
    byte 0, then every value's byte 1, …; for one-byte types the bytes themselves), which
    deflate codes better (the high bytes of small values are mostly equal)."""
    b = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).view(np.uint8)
    return np.ascontiguousarray(b.reshape(-1, a.dtype.itemsize).T).tobytes()


def unshuffle(data: bytes, dtype) -> np.ndarray:
    """Inverse of :func:`shuffle`: flat array of `dtype` (little-endian) from its byte planes."""
    dt = np.dtype(dtype).newbyteorder("<")
    planes = np.frombuffer(data, np.uint8).reshape(dt.itemsize, -1)
    return np.ascontiguousarray(planes.T).view(dt).ravel()


def v2_header(coded: dict[str, bytes], meta: dict) -> bytes:
    """The safetensors header of a version-2 file: U8 tensors in the order of `coded`
    (safetensors' own writer sorts them by name), padded with spaces to a multiple of 8
    bytes, as safetensors does."""
    header, off = {}, 0
    for name, data in coded.items():
        header[name] = {"dtype": "U8", "shape": [len(data)], "data_offsets": [off, off + len(data)]}
        off += len(data)
    header["__metadata__"] = {"mi_btf": json.dumps(meta, sort_keys=True, allow_nan=False)}
    text = json.dumps(header, separators=(",", ":")).encode()
    return text + b" " * (-len(text) % 8)


def _write_v2(path, coded: dict[str, bytes], meta: dict):
    text = v2_header(coded, meta)
    with open(path, "wb") as f:
        f.write(len(text).to_bytes(8, "little"))
        f.write(text)
        for data in coded.values():
            f.write(data)


def write_packed(path, tensors: dict, meta: dict) -> Path:
    """Write tensors + metadata as a safetensors file, atomically.

    Version 1: `tensors` are the arrays of docs/format.md §3.4. Version 2: the coded
    bytes of :func:`code_tensors` (and `meta` holds their stream sizes). The result is
    re-opened with :func:`read_packed` before it is renamed into place, so a file that
    would not validate is never written.
    """
    path = Path(path)
    with atomic_path(path) as tmp:
        if meta.get("version") == 2:
            _write_v2(tmp, tensors, meta)
        else:
            from safetensors.numpy import save_file
            arrays = {k: np.ascontiguousarray(v) for k, v in tensors.items()}
            save_file(arrays, str(tmp), metadata={"mi_btf": json.dumps(meta, sort_keys=True, allow_nan=False)})
        read_packed(tmp, _name=path)
    return path


def _fail(path, what):
    raise FormatError(path, what)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _int_field(path, meta, key, lo, hi):
    v = meta.get(key)
    if not is_int(v) or not lo <= v <= hi:
        _fail(path, f"metadata field '{key}' is {_short(v)}; expected an integer in [{lo}, {hi}]")
    return v


def _short(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


#: Object-valued metadata fields: key -> {member: (check, description)}; see docs/format.md §3.3.
_STR = (lambda v: isinstance(v, str), "a string")
_NAT = (lambda v: is_int(v) and 0 <= v < 1 << 31, "an integer >= 0")
_INT = (lambda v: is_int(v) and abs(v) < 1 << 63, "an integer")
_NUM = (_is_num, "a number")
_COUNT = (lambda v: is_int(v) and 0 <= v < 1 << 53, "an integer in 0 .. 2^53")   # a UBO2014 BTF: 1.1e10 values
_NUM_OR_NULL = (lambda v: v is None or _is_num(v), "a number or null")
OBJECT_FIELDS = {
    "sampling": ({}, {"views": _STR, "lights": _STR}),
    "interpolation": ({"method": _STR, "grid": _STR, "grid_size": _NAT, "walk_steps": _NAT, "extension": _STR},
                      {}),
    "encoder": ({"method": (lambda v: v in ("randomized", "exact"), "'randomized' or 'exact'"),
                 "power_iters": _NAT, "oversample": _NAT, "seed": _INT},
                {"rate": (lambda v: isinstance(v, dict), "an object")}),
    "source": ({}, None),                       # free form
}
_REPORT_ROW = {"components": _NAT, "rmse": _NUM, "rel_rmse_pct": _NUM, "psnr_db": _NUM_OR_NULL}
_REPORT = {"rmse": _NUM, "rel_rmse_pct": _NUM, "psnr_db": _NUM_OR_NULL, "peak": _NUM, "values": _COUNT,
           "ratio_float32": _NUM, "ratio_uint8": _NUM}
_REPORT_OPTIONAL = {"encode_seconds": _NUM}      #: written by files before 0.2 (a file is now reproducible)
_REPORT_BYTES = ("L", "R", "tables", "payload")


def _check_object(name, key, value, required: dict, optional: dict | None):
    """`value` must be a JSON object with the `required` members, and (unless
    `optional` is None, meaning free form) no members beyond `required` | `optional`."""
    if not isinstance(value, dict):
        _fail(name, f"metadata field '{key}' is {_short(value)}; expected an object")
    for member in required:
        if member not in value:
            _fail(name, f"metadata field '{key}.{member}' is missing")
    if optional is not None:
        known = required | optional
        for member, v in value.items():
            if member not in known:
                _fail(name, f"metadata field '{key}' has an unknown member {_short(member)}")
            ok, what = known[member]
            if not ok(v):
                _fail(name, f"metadata field '{key}.{member}' is {_short(v)}; expected {what}")
    return value


def check_meta(name, meta: dict) -> dict:
    """Type- and range-check every metadata field of docs/format.md §3.3 (raises
    :class:`FormatError` naming the field); returns `meta`."""
    for key, want in (("format", FORMAT), ("convention", CONVENTION), ("colour_space", COLOUR_SPACE)):
        if meta.get(key) != want or not isinstance(meta.get(key), str):
            _fail(name, f"metadata field '{key}' is {_short(meta.get(key))}, expected {want!r}")
    if not is_int(meta.get("version")) or meta["version"] not in VERSIONS:
        _fail(name, f"metadata field 'version' is {_short(meta.get('version'))}; this reader reads versions "
                    f"{', '.join(map(str, VERSIONS))}")
    if not is_int(meta.get("bits")) or meta["bits"] not in (8, 16):
        _fail(name, f"metadata field 'bits' is {_short(meta.get('bits'))}, expected the integer 8 or 16")
    if meta.get("quantization") not in ("layer", "seed"):
        _fail(name, f"metadata field 'quantization' is {_short(meta.get('quantization'))}, "
                    "expected 'layer' or 'seed'")
    _int_field(name, meta, "height", 1, 1 << 15)
    _int_field(name, meta, "width", 1, 1 << 15)
    v = _int_field(name, meta, "views", 3, 1 << 16)
    _int_field(name, meta, "lights", 3, 1 << 16)
    c = _int_field(name, meta, "components", 0, 4096)
    _int_field(name, meta, "subsets", 1, v)
    _int_field(name, meta, "subset_size", 1, v)
    for key, (required, optional) in OBJECT_FIELDS.items():
        if key in meta or required:
            _check_object(name, key, meta.get(key), required, optional)
    if "error_report" in meta:
        rep = _check_object(name, "error_report", meta["error_report"],
                            _REPORT | {"prefix": (lambda x: isinstance(x, list), "a list"),
                                       "bytes": (lambda x: isinstance(x, dict), "an object")}, _REPORT_OPTIONAL)
        rows = rep["prefix"]
        if len(rows) != c + 1:
            _fail(name, f"metadata field 'error_report.prefix' has {len(rows)} rows, expected {c + 1}")
        for k, row in enumerate(rows):
            _check_object(name, f"error_report.prefix[{k}]", row, _REPORT_ROW, {})
            if row["components"] != k:
                _fail(name, f"metadata field 'error_report.prefix[{k}].components' is {row['components']}")
        _check_object(name, "error_report.bytes", rep["bytes"], {b: _COUNT for b in _REPORT_BYTES}, {})
    if meta["version"] >= 2:
        _check_v2(name, meta, c)
    elif "rate" in meta["encoder"]:
        _fail(name, "metadata field 'encoder.rate' is a version 2 field, in a version 1 file")
    return meta


_SIZES = (lambda v: isinstance(v, list) and 1 <= len(v) <= 8194 and all(is_int(x) and 1 <= x < 1 << 40 for x in v),
          "a list of 1 to 8194 stream sizes >= 1")
_TRI = (lambda v: is_int(v) and 1 <= v <= 1 << 20, "an integer in 1 .. 2^20")
_RATE = {"step": _NUM, "lambda": _NUM_OR_NULL, "target_bytes": (lambda v: v is None or is_int(v), "an integer or null"),
         "target_psnr": _NUM_OR_NULL, "r_scale": _NUM,
         "subset_components": (lambda v: isinstance(v, list) and all(is_int(x) and x >= 0 for x in v),
                               "a list of integers >= 0"),
         "weighting": (lambda v: v in ("values", "views"), "'values' or 'views'"),      # compress.rate.WEIGHTINGS
         "cap": (lambda v: is_int(v) and 0 <= v <= 4096, "an integer in 0 .. 4096"),
         "target_snr": _NUM_OR_NULL, "snr_db": _NUM_OR_NULL,
         "noise": (lambda v: _NUM[0](v) and v >= 0, "a number >= 0")}


def _check_v2(name, meta: dict, c: int):
    """The metadata fields of version 2 (docs/format.md §3.8)."""
    if not is_int(meta.get("r_bits")) or meta["r_bits"] != R_BITS:
        _fail(name, f"metadata field 'r_bits' is {_short(meta.get('r_bits'))}, expected the integer {R_BITS}")
    f = meta.get("preview_factor")
    if not is_int(f) or f not in (1, 2, 4, 8, 16, 32, 64):
        _fail(name, f"metadata field 'preview_factor' is {_short(f)}, expected a power of two 1 .. 64")
    _check_object(name, "triangles", meta.get("triangles"), {"view": _TRI, "light": _TRI}, {})
    from .wavelet import MAX_LEVELS
    coding = _check_object(name, "coding", meta.get("coding"),
                           {"codec": (lambda v: v == CODEC, repr(CODEC)),
                            "chunks": (lambda v: isinstance(v, dict), "an object")},
                           {"wavelet": (lambda v: isinstance(v, list) and len(v) == c + 1 and
                                        all(is_int(x) and 0 <= x <= MAX_LEVELS for x in v),
                                        f"a list of {c + 1} integers 0 .. {MAX_LEVELS}")})
    chunks = coding["chunks"]
    for key in v2_names(chunks):
        if key not in chunks:
            _fail(name, f"metadata field 'coding.chunks.{key}' is missing")
    for key, sizes in chunks.items():
        if key not in V2_ORDER:
            _fail(name, f"metadata field 'coding.chunks' names an unknown tensor {_short(key)}")
        if not _SIZES[0](sizes):
            _fail(name, f"metadata field 'coding.chunks.{key}' is {_short(sizes)}; expected {_SIZES[1]}")
        want = 2 * (c + 1) if key == "layers" else 1
        if len(sizes) != want:
            _fail(name, f"metadata field 'coding.chunks.{key}' has {len(sizes)} streams, expected {want}")
    enc = meta["encoder"]
    if "rate" in enc:
        _check_object(name, "encoder.rate", enc["rate"], {}, _RATE)


def read_header(path, _name=None) -> tuple[dict, dict, int]:
    """Parse and check the safetensors header of `path` against its size.

    Returns (tensor entries, metadata dict, data start offset). Nothing is
    allocated from what the header claims before it is checked against the file.
    Refuses what safetensors refuses: a header that is not strict UTF-8 JSON
    starting with ``{``, and tensor bytes that do not tile the data section
    exactly (no gap, no overlap, nothing after the last tensor).
    """
    name = _name or path
    try:
        size = os.path.getsize(path)
        f = open(path, "rb")
    except IsADirectoryError:
        _fail(name, "is a folder, not a packed file")
    except OSError as e:
        _fail(name, f"cannot be read ({e.strerror or e})")
    with f:
        head = f.read(8)
        if len(head) < 8:
            _fail(name, f"truncated: {size} bytes, not even a header length")
        n = int.from_bytes(head, "little")
        if n > MAX_HEADER or n > size - 8:
            _fail(name, f"header length {n} exceeds the file ({size} bytes) or the limit {MAX_HEADER}")
        raw = f.read(n)
    if not raw.startswith(b"{"):
        _fail(name, "header does not start with '{' (not a safetensors file, or not UTF-8)")
    header = parse_json(raw, name, "header")
    if not isinstance(header, dict):
        _fail(name, "header is not a JSON object")
    md = header.pop("__metadata__", None)
    if not isinstance(md, dict) or not isinstance(md.get("mi_btf"), str):
        _fail(name, "no '__metadata__.mi_btf' entry: not a mi-btf packed file")
    if not all(isinstance(v, str) for v in md.values()):
        _fail(name, "'__metadata__' values must all be strings (safetensors)")
    meta = parse_json(md["mi_btf"], name, "metadata 'mi_btf'")
    if not isinstance(meta, dict):
        _fail(name, "metadata 'mi_btf' is not a JSON object")
    start = 8 + n
    data = size - start
    spans = []
    for key, ent in header.items():
        if not isinstance(ent, dict) or set(ent) != {"dtype", "shape", "data_offsets"}:
            _fail(name, f"tensor {_short(key)}: entry must have exactly dtype, shape and data_offsets")
        dt, shape, off = ent["dtype"], ent["shape"], ent["data_offsets"]
        if not isinstance(dt, str) or dt not in _ST_DTYPES:
            _fail(name, f"tensor {_short(key)}: dtype {_short(dt)} is not one of {sorted(_ST_DTYPES)}")
        if (not isinstance(shape, list) or not 1 <= len(shape) <= 8
                or not all(is_int(s) and 0 <= s < 1 << 40 for s in shape)):
            _fail(name, f"tensor {_short(key)}: shape {_short(shape)} is not a list of 1 to 8 sizes")
        if (not isinstance(off, list) or len(off) != 2 or not all(is_int(o) for o in off)
                or not 0 <= off[0] <= off[1] <= data):
            _fail(name, f"tensor {_short(key)}: data_offsets {_short(off)} lie outside the {data} data bytes "
                        "of the file")
        need = math.prod(shape) * np.dtype(_ST_DTYPES[dt]).itemsize
        if off[1] - off[0] != need:
            _fail(name, f"tensor {_short(key)}: shape {shape} of {dt} needs {need} bytes, "
                        f"data_offsets give {off[1] - off[0]}")
        spans.append((off[0], off[1], key))
    spans.sort()
    end = 0
    for b, e, key in spans:
        if b < end:
            _fail(name, f"tensor {_short(key)} overlaps the tensor before it (bytes {b}..{e}, previous ends at {end})")
        if b > end:
            _fail(name, f"gap of {b - end} bytes before tensor {_short(key)} (safetensors tensors are contiguous)")
        end = e
    if end != data:
        _fail(name, f"{data - end} bytes after the last tensor")
    return header, meta, start


def _map_v1(path, name, header, start, expect):
    """Version 1: check the tensors against `expect` (plus the tables' own shapes) and map them."""
    for pre in ("view", "light"):
        t = header.get(f"{pre}_planes", {}).get("shape", [None])[0]
        g = header.get(f"{pre}_grid", {}).get("shape", [None])[0]
        if not is_int(t) or not is_int(g) or not (1 <= t <= 1 << 20 and 1 <= g <= 4096):
            _fail(name, f"tensors '{pre}_planes' / '{pre}_grid' missing or of bad shape")
        expect.update({f"{pre}_planes": ("F32", [t, 3, 3]), f"{pre}_index": ("I32", [t, 3]),
                       f"{pre}_adj": ("I32", [t, 3]), f"{pre}_grid": ("I32", [g, g])})
    for key, (dt, shape) in expect.items():
        ent = header.get(key)
        if ent is None:
            _fail(name, f"tensor '{key}' is missing")
        if ent["dtype"] != dt or ent["shape"] != shape:
            _fail(name, f"tensor '{key}' is {ent['dtype']}{ent['shape']}, expected {dt}{shape} "
                        f"from the metadata")
    extra = sorted(set(header) - set(expect))
    if extra:
        _fail(name, f"unknown tensors {_short(extra)}")

    with open(path, "rb") as f:
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    arr, offsets = {}, {}
    for key, ent in header.items():
        b, e = ent["data_offsets"]
        offsets[key] = (start + b, start + e)
        dt = np.dtype(_ST_DTYPES[ent["dtype"]]).newbyteorder("<")
        arr[key] = np.frombuffer(mm, dtype=dt, count=math.prod(ent["shape"]), offset=start + b).reshape(ent["shape"])
    return arr, offsets


def _inflate_v2(path, name, header, meta, start, expect):
    """Version 2: every tensor of `expect` is a U8 tensor of zlib streams (sizes in
    ``coding.chunks``) that inflate to exactly the logical bytes; ``layers`` holds L[k], R[k]
    for k = 0 … C. Nothing is allocated before the coded sizes bound it (deflate expands at
    most 1032-fold). Returns (logical arrays, name -> [(begin, end)] absolute stream ranges)."""
    import zlib
    sizes = meta["coding"]["chunks"]
    names = v2_names(sizes)
    extra = sorted(set(header) - set(names))
    if extra:
        _fail(name, f"unknown tensors {_short(extra)}" if set(extra) - set(V2_ORDER) else
                    f"tensor {_short(extra[0])} is not in 'coding.chunks'")
    streams = {}
    for key in names:
        ent = header.get(key)
        if ent is None:
            _fail(name, f"tensor '{key}' is missing")
        total = sum(sizes[key])
        if ent["dtype"] != "U8" or ent["shape"] != [total]:
            _fail(name, f"tensor '{key}' is {ent['dtype']}{ent['shape']}, expected U8[{total}] "
                        "(the sum of its streams in 'coding.chunks')")
        b = start + ent["data_offsets"][0]
        ranges = []
        for n in sizes[key]:
            ranges.append((b, b + n))
            b += n
        streams[key] = ranges

    def nbytes(dt, shape):
        return math.prod(shape) * np.dtype(dt).itemsize
    want = {k: [nbytes(_ST_DTYPES[dt], shape)] for k, (dt, shape) in expect.items() if k in names}
    c1, *lshape = expect["L"][1]
    levels = meta["coding"].get("wavelet", [0] * c1)
    from .wavelet import coded_dtype
    plain = _ST_DTYPES[expect["L"][0]]
    ldt = [coded_dtype(8 * np.dtype(plain).itemsize) if lev else plain for lev in levels]
    want["layers"] = [n for k in range(c1)
                      for n in (nbytes(ldt[k], lshape), nbytes(_ST_DTYPES[expect["R"][0]], expect["R"][1][1:]))]
    for key, ranges in streams.items():
        for i, ((b, e), n) in enumerate(zip(ranges, want[key])):
            if n > MAX_INFLATE * (e - b) + 64:
                _fail(name, f"tensor '{key}' stream {i}: {e - b} bytes cannot inflate to the {n} bytes "
                            "the metadata gives")
    with open(path, "rb") as f:
        def inflate(key, i, b, e, n):
            f.seek(b)
            d = zlib.decompressobj()
            try:
                data = d.decompress(f.read(e - b), n)
            except zlib.error as err:
                _fail(name, f"tensor '{key}' stream {i} does not inflate ({err})")
            if len(data) != n or not d.eof or d.unused_data or d.unconsumed_tail:
                _fail(name, f"tensor '{key}' stream {i} inflates to other than the {n} bytes of its "
                            "shape (or holds bytes after its end)")
            return data
        data = {key: [inflate(key, i, b, e, n) for i, ((b, e), n) in enumerate(zip(streams[key], want[key]))]
                for key in names}
    split = {k: (v, expect[k]) for k, v in data.items() if k != "layers"}
    split.update(R=(data["layers"][1::2], expect["R"]))
    out = {k: np.concatenate([unshuffle(x, _ST_DTYPES[dt]) for x in parts]).reshape(shape)
           for k, (parts, (dt, shape)) in split.items()}
    out["L"] = np.stack([layer_of(name, k, unshuffle(x, ldt[k]).reshape(lshape), levels[k], plain)
                         for k, x in enumerate(data["layers"][0::2])])
    return out, streams


def layer_of(name, k: int, stored: np.ndarray, levels: int, dtype) -> np.ndarray:
    """Inverse of :func:`layer_stream`: L[k] (S, H, W) of `dtype` from what stream 2k holds,
    checking that coefficients lie within ±2^(bits + GUARD_BITS) and values within 0 … qmax."""
    if not levels:
        return stored
    from . import wavelet
    bits = 8 * np.dtype(dtype).itemsize
    if not wavelet.within_guard(stored, bits):
        _fail(name, f"layer {k}: a wavelet coefficient beyond ±2^{bits + wavelet.GUARD_BITS}")
    x = wavelet.inverse(wavelet.unpack(wavelet.unzigzag(stored, np.int32).ravel(), stored.shape, levels),
                        levels, np.int32)
    if x.size and (x.min() < 0 or x.max() >= 1 << bits):
        _fail(name, f"layer {k}: the wavelet coefficients give values outside 0 .. {(1 << bits) - 1}")
    return x.astype(dtype)


def dequantize_r(q: np.ndarray, r_range: np.ndarray) -> np.ndarray:
    """Version 2: (C+1, V, Lt, 3) float16 weights from stored R q (uint8) and R_range
    (C+1, V, 2) = (offset, scale): R = float16(offset + scale · q / 255), computed in float32."""
    qmax = np.float32((1 << R_BITS) - 1)
    rng = np.asarray(r_range, np.float32)
    with np.errstate(over="ignore"):                  # beyond float16: inf, which the reader refuses
        return (rng[:, :, None, None, 0] + rng[:, :, None, None, 1] * (np.asarray(q, np.float32) / qmax)
                ).astype(np.float16)


def read_packed(path, _name=None) -> PackedBTF:
    """Open and fully validate a packed BTF file (see ``docs/format.md``)."""
    path = Path(path)
    name = Path(_name) if _name else path
    if path.is_dir():
        if (path / "btf.json").is_file():
            _fail(name, "is a raw BTF folder, not a packed file; make one with "
                        f"'mi-btf compress {name} -o {name.with_suffix(SUFFIX).name}'")
        _fail(name, "is a folder, not a packed file")
    if not path.is_file():
        raise FormatError(name, "no such file")
    header, meta, start = read_header(path, name)
    check_meta(name, meta)
    h, w, v, lt = meta["height"], meta["width"], meta["views"], meta["lights"]
    c, s = meta["components"], meta["subsets"]

    ldt = "U8" if meta["bits"] == 8 else "U16"
    expect = {
        "L": (ldt, [c + 1, s, h, w]),
        "L_range": ("F32", [c + 1, s, 2]),
        "R": ("F16", [c + 1, v, lt, 3]),
        "view_subset": ("I32", [v]),
        "view_dirs": ("F32", [v, 3]),
        "light_dirs": ("F32", [lt, 3]),
    }
    chunks = {}
    if meta["version"] >= 2:
        expect["R"] = ("U8", [c + 1, v, lt, 3])
        expect["R_range"] = ("F32", [c + 1, v, 2])
        f = meta["preview_factor"]
        expect["preview"] = (ldt, [s, -(-h // f), -(-w // f)])
        expect["parallax_height"] = ("F32", [h, w])
        g = meta["interpolation"]["grid_size"]
        if not 1 <= g <= 4096:
            _fail(name, f"metadata field 'interpolation.grid_size' is {g}, expected 1 .. 4096")
        for pre in ("view", "light"):
            t = meta["triangles"][pre]
            expect.update({f"{pre}_planes": ("F32", [t, 3, 3]), f"{pre}_index": ("I32", [t, 3]),
                           f"{pre}_adj": ("I32", [t, 3]), f"{pre}_grid": ("I32", [g, g])})
        arr, chunks = _inflate_v2(path, name, header, meta, start, expect)
        offsets = {k: (start + ent["data_offsets"][0], start + ent["data_offsets"][1]) for k, ent in header.items()}
    else:
        arr, offsets = _map_v1(path, name, header, start, expect)

    finite = ["L_range", "R", "view_dirs", "light_dirs", "view_planes", "light_planes"]
    if meta["version"] >= 2:
        finite[1] = "R_range"
    for key in finite:
        if not np.all(np.isfinite(arr[key])):
            _fail(name, f"tensor '{key}' has non-finite values")
    for key in finite[:2]:
        if key.endswith("_range") and np.any(arr[key][..., 1] < 0):
            _fail(name, f"tensor '{key}' has a negative scale")
    if meta["version"] >= 2:
        arr["R"] = dequantize_r(arr["R"], arr["R_range"])
        if not np.all(np.isfinite(arr["R"])):
            _fail(name, "tensor 'R_range' gives weights beyond float16")
    ph = arr.get("parallax_height")
    if ph is not None and not (np.all(np.isfinite(ph)) and np.abs(ph).max() <= MAX_HEIGHT):
        _fail(name, f"tensor 'parallax_height' must hold finite heights within ±{MAX_HEIGHT} tile widths")
    sub = arr["view_subset"]
    if sub.min() < 0 or sub.max() >= s or len(np.unique(sub)) != s:
        _fail(name, f"tensor 'view_subset' must map views onto all of 0..{s - 1}")
    for key, n_dirs in (("view", v), ("light", lt)):
        d = arr[f"{key}_dirs"].astype(np.float64)
        if np.abs(np.linalg.norm(d, axis=1) - 1).max() > 1e-3 or d[:, 2].min() <= 0:
            _fail(name, f"tensor '{key}_dirs' must hold unit vectors above the horizon")
        t = arr[f"{key}_planes"].shape[0]
        idx, adj, grid = arr[f"{key}_index"], arr[f"{key}_adj"], arr[f"{key}_grid"]
        if idx.min() < 0 or idx.max() >= n_dirs:
            _fail(name, f"tensor '{key}_index' refers to directions outside 0..{n_dirs - 1}")
        if adj.min() < -1 or adj.max() >= t:
            _fail(name, f"tensor '{key}_adj' refers to triangles outside -1..{t - 1}")
        if grid.min() < 0 or grid.max() >= t:
            _fail(name, f"tensor '{key}_grid' refers to triangles outside 0..{t - 1}")

    def tri(pre):
        return Triangulation(planes=arr[f"{pre}_planes"], index=arr[f"{pre}_index"],
                             adj=arr[f"{pre}_adj"], grid=arr[f"{pre}_grid"], verts=None)

    return PackedBTF(L=arr["L"], L_range=arr["L_range"], R=arr["R"], view_subset=sub,
                     view_dirs=arr["view_dirs"], light_dirs=arr["light_dirs"],
                     view_tri=tri("view"), light_tri=tri("light"), meta=meta,
                     offsets=offsets, path=name, chunks=chunks, preview=arr.get("preview"),
                     R_range=arr.get("R_range"), parallax_height=arr.get("parallax_height"))
