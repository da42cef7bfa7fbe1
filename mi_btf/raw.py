"""Raw (uncompressed) BTFs: the data model and its memory-mappable layout.

A raw BTF is a folder holding

- the values, (V, Lt, H, W, 3) little-endian float32, linear RGB; entry
  ``[v, l, y, x]`` is the texel in row y (texture v) and column x (texture u)
  seen from view direction v under light direction l, in one of two stores:
  ``values.zarr``, a Zarr v3 array chunked by view (one chunk per view or per
  block of lights of a view, optionally zstd-compressed; what ``synth``,
  ``generate`` and ``import`` write by default), or ``values.npy``, one
  memory-mappable NumPy file;
- ``btf.json``: the direction tables and metadata (see ``docs/format.md``).

Values follow the *measured convention*: apparent BRDF × cos θ_light, i.e. the
radiance leaving the texel under a directional light of unit irradiance at
normal incidence. Either store is read a view at a time, so BTFs larger than
RAM are processed in bounded memory.
"""
from __future__ import annotations

import errno
import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import sampling
from .atomic import atomic_path

RAW_FORMAT = "mi-btf-raw"
STORES = ("zarr", "npy")      #: value stores a raw folder may hold (values.zarr / values.npy)
COMPRESSIONS = ("none", "zstd")   #: chunk compression of a zarr store
RAW_VERSION = 1
CONVENTION = "brdf_cos_light"
COLOUR_SPACE = "linear_srgb"


class FormatError(ValueError):
    """A file that is not what it claims to be; the message names file and field."""

    def __init__(self, path, what: str):
        super().__init__(f"{path}: {what}")
        self.path = str(path)


MAX_JSON_DEPTH = 32          #: nesting of arrays and objects a reader accepts in any JSON it reads


def is_int(v) -> bool:
    """A JSON integer: an int that is not a bool."""
    return isinstance(v, int) and not isinstance(v, bool)


def json_depth(data: bytes) -> int:
    """Deepest nesting of arrays and objects in JSON text `data`, counted outside strings
    in linear time (numpy), before any parser recurses into it."""
    a = np.frombuffer(data, np.uint8)
    if not a.size:
        return 0
    idx = np.arange(a.size)
    bs = a == 0x5C                                                   # backslash
    last_plain = np.maximum.accumulate(np.where(bs, -1, idx))        # last non-backslash at or before i
    run = np.concatenate([[0], idx[:-1] - last_plain[:-1]])          # backslashes right before i
    quote = (a == 0x22) & (run % 2 == 0)                             # unescaped quotes
    inside = (np.cumsum(quote) - quote) % 2 == 1                     # after an opening quote
    opens = np.isin(a, (0x5B, 0x7B)) & ~inside
    closes = np.isin(a, (0x5D, 0x7D)) & ~inside
    return int(np.cumsum(opens.astype(np.int64) - closes).max(initial=0))


def _reject_constant(name):
    raise ValueError(f"{name} is not a JSON number")


def _finite_float(text):
    x = float(text)
    if not math.isfinite(x):
        raise ValueError(f"{text} is out of the float64 range")
    return x


def parse_json(data, path, what: str):
    """Parse `data` (bytes, strict UTF-8 without a byte-order mark) as JSON, or raise
    :class:`FormatError` naming `path` and `what`.

    Refuses nesting deeper than :data:`MAX_JSON_DEPTH` (checked before parsing, so no
    recursion limit is ever reached), ``NaN`` / ``Infinity``, and integer literals
    beyond Python's digit limit; floats that overflow float64.
    """
    if isinstance(data, str):
        data = data.encode("utf-8", "surrogatepass")
    if data.startswith(b"\xef\xbb\xbf"):
        raise FormatError(path, f"{what} starts with a byte-order mark; it must be plain UTF-8")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FormatError(path, f"{what} is not UTF-8 ({e.reason} at byte {e.start})") from None
    if json_depth(data) > MAX_JSON_DEPTH:
        raise FormatError(path, f"{what} nests deeper than {MAX_JSON_DEPTH} levels")
    try:
        return json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float)
    except (ValueError, RecursionError) as e:       # JSONDecodeError, digit limit, NaN
        raise FormatError(path, f"{what} is not valid JSON ({e})") from None


@dataclass
class RawBTF:
    """An opened raw BTF.

    values: (V, Lt, H, W, 3) float32: a read-only memory map (``values.npy``), a
    ``zarr.Array`` (``values.zarr``) or any array in memory; ``values[v]`` reads view v.
    view_dirs: (V, 3) float32 unit vectors, local frame.
    light_dirs: (Lt, 3) float32 unit vectors, local frame.
    meta: dict, the rest of ``btf.json`` (sampling names, source, ...).
    """

    values: np.ndarray
    view_dirs: np.ndarray
    light_dirs: np.ndarray
    meta: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def shape(self) -> tuple[int, int, int, int]:
        v, l, h, w, _ = self.values.shape
        return v, l, h, w

    @property
    def noise(self) -> np.ndarray | None:
        """(V,) float64 estimated noise energy of each view, Σ over its lights, texels and
        channels of the expected squared error of a stored value (``btf.json`` field
        ``noise``, docs/format.md §2), or None where the writer did not know it."""
        nz = self.meta.get("noise")
        return None if nz is None else np.asarray(nz["energy"], np.float64)

    def view_block(self, v: int) -> np.ndarray:
        """(H·W, Lt·3) float32: all lights of view v in the per-texel
        arrangement (columns ordered light-major, then RGB)."""
        _, lt, h, w, _ = self.values.shape
        blk = self.view(v)                                            # (Lt, H, W, 3)
        return np.ascontiguousarray(blk.transpose(1, 2, 0, 3).reshape(h * w, lt * 3))

    def view(self, v: int) -> np.ndarray:
        """(Lt, H, W, 3) float32 values of view v; a chunk the store cannot deliver
        is a :class:`FormatError` naming it."""
        if isinstance(self.values, np.ndarray):
            return np.asarray(self.values[v], dtype=np.float32)
        try:
            return np.asarray(self.values[v], dtype=np.float32)
        except Exception as e:                                        # noqa: BLE001  (codec, I/O, size)
            where = self.path / "values.zarr" if self.path else "raw BTF"
            raise FormatError(where, f"view {v}: its chunk cannot be read ({type(e).__name__}: "
                                     f"{' '.join(str(e).split())[:200]})") from None

    def array(self) -> np.ndarray:
        """All values as one (V, Lt, H, W, 3) float32 array (a memory map stays one)."""
        if isinstance(self.values, np.ndarray):
            return self.values
        return np.stack([self.view(v) for v in range(self.shape[0])])


def _meta_json(view_dirs, light_dirs, h, w, meta) -> dict:
    out = {
        "format": RAW_FORMAT,
        "version": RAW_VERSION,
        "shape": [len(view_dirs), len(light_dirs), h, w, 3],
        "dtype": "float32",
        "convention": CONVENTION,
        "colour_space": COLOUR_SPACE,
        "sampling": {
            "views": sampling.identify(view_dirs) or "custom",
            "lights": sampling.identify(light_dirs) or "custom",
        },
        "view_dirs": np.asarray(view_dirs, dtype=np.float64).round(8).tolist(),
        "light_dirs": np.asarray(light_dirs, dtype=np.float64).round(8).tolist(),
    }
    out.update({k: v for k, v in (meta or {}).items() if k not in out})
    return out


class _ZarrViews:
    """Write side of a zarr store, a view at a time: a whole view (``[v] = (Lt, H, W, 3)``)
    goes straight to its chunk (threads may write different views at once); partial writes
    (``[v, l]``) fill an in-memory view that is stored when another view is written or the
    writer closes."""

    def __init__(self, arr):
        self.arr, self.shape, self.dtype = arr, tuple(arr.shape), np.dtype("<f4")
        self._v, self._buf = None, None

    def __setitem__(self, key, value):
        if isinstance(key, (list, np.ndarray)):
            for i, v in enumerate(key):
                self[int(v)] = value[i]
            return
        v, rest = (key[0], key[1:]) if isinstance(key, tuple) else (key, ())
        v = int(v)
        if not rest and np.shape(value) == self.shape[1:]:       # a whole view: straight to its chunk
            if v == self._v:
                self._v, self._buf = None, None
            self.arr[v] = np.asarray(value, np.float32)
            return
        if v != self._v:
            self.flush()
            self._v, self._buf = v, np.zeros(self.shape[1:], np.float32)
        self._buf[rest] = value

    def flush(self):
        if self._v is not None:
            self.arr[self._v] = self._buf
            self._v, self._buf = None, None


class RawWriter:
    """Context manager that creates a raw BTF folder atomically.

    ``values`` takes (V, Lt, H, W, 3) float32 values, a view (``values[v] = …``) or a
    view and light (``values[v, l] = …``) at a time; fill it view by view, and on a clean
    exit the folder is renamed into place. store: 'zarr' (``values.zarr``, one chunk per
    view, `compression` 'none' or 'zstd') or 'npy' (``values.npy``, a writable memory map).
    The directions are checked, and so is the free space at the destination before
    anything is written; with a `source` (the file being converted) a failed check is a
    :class:`FormatError` naming it.
    """

    def __init__(self, path, view_dirs, light_dirs, height: int, width: int, meta=None, source=None,
                 store: str = "zarr", compression: str = "none"):
        self.path = Path(path)
        self.source = source
        if store not in STORES:
            raise ValueError(f"store must be one of {STORES}, not {store!r}")
        if compression not in COMPRESSIONS or (compression != "none" and store != "zarr"):
            raise ValueError(f"compression must be one of {COMPRESSIONS} (zstd for a zarr store only), "
                             f"not {compression!r}")
        self.store, self.compression = store, compression
        try:
            self.view_dirs = sampling.check_directions(view_dirs, "view directions")
            self.light_dirs = sampling.check_directions(light_dirs, "light directions")
        except ValueError as e:
            if source is None:
                raise
            raise FormatError(source, str(e)) from None
        self.h, self.w = int(height), int(width)
        self.meta = dict(meta or {})
        self._ctx = None

    def _check_room(self):
        if self.compression != "none":              # the compressed size is not known in advance
            return
        need = len(self.view_dirs) * len(self.light_dirs) * self.h * self.w * 12
        dest = next(p for p in self.path.resolve().parents if p.exists())
        free = shutil.disk_usage(dest).free
        if need > free:
            what = (f"{len(self.view_dirs)} x {len(self.light_dirs)} directions of {self.w}x{self.h} texels make a "
                    f"{need / 1e9:.1f} GB raw BTF, more than the {free / 1e9:.1f} GB free at {dest}")
            if self.source is None:
                raise OSError(errno.ENOSPC, what, str(self.path))
            raise FormatError(self.source, what)

    def __enter__(self):
        self._check_room()
        self._ctx = atomic_path(self.path, directory=True)
        self._tmp = self._ctx.__enter__()
        shape = (len(self.view_dirs), len(self.light_dirs), self.h, self.w, 3)
        if self.store == "npy":
            self.values = np.lib.format.open_memmap(self._tmp / "values.npy", mode="w+", dtype="<f4", shape=shape)
        else:
            import zarr
            from zarr.codecs import ZstdCodec
            arr = zarr.create_array(str(self._tmp / "values.zarr"), shape=shape, chunks=(1, *shape[1:]),
                                    dtype="<f4", fill_value=0.0, zarr_format=3,
                                    compressors=ZstdCodec(level=1) if self.compression == "zstd" else None)
            self.values = _ZarrViews(arr)
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.values.flush()
            del self.values
            doc = _meta_json(self.view_dirs, self.light_dirs, self.h, self.w, self.meta)
            (self._tmp / "btf.json").write_text(json.dumps(doc, indent=1))
        else:
            self.values = None
        return self._ctx.__exit__(exc_type, exc, tb)


def write_raw(path, values, view_dirs, light_dirs, meta=None, store: str = "zarr",
              compression: str = "none") -> Path:
    """Write (V, Lt, H, W, 3) values as a raw BTF folder at `path` (store as :class:`RawWriter`)."""
    values = np.asarray(values)
    v, l, h, w, c = values.shape
    if (v, l, c) != (len(view_dirs), len(light_dirs), 3):
        raise ValueError(f"values shape {values.shape} does not match {len(view_dirs)} views, "
                         f"{len(light_dirs)} lights, RGB")
    with RawWriter(path, view_dirs, light_dirs, h, w, meta, store=store, compression=compression) as wr:
        for i in range(v):
            wr.values[i] = values[i]
    return Path(path)


MAX_CHUNKS = 1 << 20            #: chunks a zarr store may have
MAX_CHUNK_BYTES = 4 << 30       #: dense bytes of one zarr chunk
MAX_ZSTD_RATIO = 10_000         #: dense bytes over stored bytes a compressed chunk may claim


def _open_npy(npath: Path, shape: list, mmap: bool):
    with open(npath, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            if version not in ((1, 0), (2, 0)):
                raise ValueError(f".npy format version {version} (1.0 and 2.0 are read)")
            hdr = (np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0)(f)
        except (ValueError, SyntaxError, UnicodeDecodeError) as e:
            raise FormatError(npath, f"not a .npy file ({e})") from None
        offset = f.tell()
    nshape, fortran, dtype = hdr
    if list(nshape) != shape or fortran or dtype != np.dtype("<f4"):
        raise FormatError(npath, f"array is {dtype}{list(nshape)}{' (Fortran order)' if fortran else ''}; "
                                 f"btf.json says <f4{shape}")
    need = offset + math.prod(shape) * 4
    have = npath.stat().st_size
    if have != need:
        raise FormatError(npath, f"file is {have} bytes, the header needs {need} (truncated or padded)")
    return np.load(npath, mmap_mode="r" if mmap else None)


def _open_zarr(zpath: Path, shape: list):
    """Validate a Zarr v3 array folder against btf.json's `shape` (docs/format.md §2.1) before
    zarr reads any of it: metadata, codecs, and every chunk present at a plausible size."""
    meta_path = zpath / "zarr.json"
    if not meta_path.is_file():
        raise FormatError(meta_path, "missing (values.zarr must be a Zarr v3 array)")
    if meta_path.stat().st_size > 1 << 20:
        raise FormatError(meta_path, "implausibly large (> 1 MiB)")
    doc = parse_json(meta_path.read_bytes(), meta_path, "the file")
    if not isinstance(doc, dict):
        raise FormatError(meta_path, "not a JSON object")

    def want(key, ok, expected):
        if not ok(doc.get(key)):
            raise FormatError(meta_path, f"field '{key}' is {doc.get(key)!r:.80}; expected {expected}")

    want("zarr_format", lambda x: is_int(x) and x == 3, "3")
    want("node_type", lambda x: x == "array", "'array'")
    want("shape", lambda x: x == shape, f"{shape} (btf.json's shape)")
    want("data_type", lambda x: x == "float32", "'float32'")
    want("storage_transformers", lambda x: x in (None, []), "none")
    grid = doc.get("chunk_grid")
    cs = grid.get("configuration", {}).get("chunk_shape") if isinstance(grid, dict) and isinstance(
        grid.get("configuration"), dict) else None
    if (not isinstance(grid, dict) or grid.get("name") != "regular" or not isinstance(cs, list) or len(cs) != 5
            or not all(is_int(c) and 0 < c <= n for c, n in zip(cs, shape)) or cs[2:] != shape[2:]):
        raise FormatError(meta_path, f"field 'chunk_grid' {grid!r:.120} must be regular with chunk_shape "
                                     f"[views, lights, {shape[2]}, {shape[3]}, 3] (whole images)")
    counts = [-(-n // c) for n, c in zip(shape, cs)]
    dense = math.prod(cs) * 4
    if math.prod(counts) > MAX_CHUNKS or dense > MAX_CHUNK_BYTES:
        raise FormatError(meta_path, f"chunk_shape {cs} makes {math.prod(counts)} chunks of {dense} bytes "
                                     f"(at most {MAX_CHUNKS} chunks of {MAX_CHUNK_BYTES} bytes)")
    enc = doc.get("chunk_key_encoding")
    sep = enc.get("configuration", {}).get("separator", "/") if isinstance(enc, dict) and isinstance(
        enc.get("configuration", {}), dict) else None
    if not isinstance(enc, dict) or enc.get("name") != "default" or sep not in ("/", "."):
        raise FormatError(meta_path, f"field 'chunk_key_encoding' {enc!r:.80} must be 'default' with "
                                     "separator '/' or '.'")
    codecs = doc.get("codecs")
    names = [c.get("name") if isinstance(c, dict) else None for c in codecs] if isinstance(codecs, list) else None
    first = codecs[0] if names else None
    endian = first.get("configuration", {}) if isinstance(first, dict) else None
    if (names is None or not names or names[0] != "bytes" or not isinstance(endian, dict)
            or endian.get("endian", "little") != "little" or any(n not in ("zstd", "crc32c") for n in names[1:])):
        raise FormatError(meta_path, f"field 'codecs' {codecs!r:.120} must be 'bytes' (little-endian), then "
                                     "optionally 'zstd' and 'crc32c'")
    compressed = len(names) > 1
    for idx in np.ndindex(*counts):
        key = "c" + sep + sep.join(map(str, idx))
        chunk = zpath / key
        rows = cs[0] if (idx[0] + 1) * cs[0] <= shape[0] else shape[0] - idx[0] * cs[0]
        lights = cs[1] if (idx[1] + 1) * cs[1] <= shape[1] else shape[1] - idx[1] * cs[1]
        size = chunk.stat().st_size if chunk.is_file() else None
        if size is None:
            raise FormatError(zpath, f"chunk {key} (views from {idx[0] * cs[0]}, lights from {idx[1] * cs[1]}) "
                                     "is missing")
        if not compressed and size != dense:
            raise FormatError(zpath, f"chunk {key} is {size} bytes; its shape {cs} needs {dense}")
        if compressed and (size == 0 or dense > MAX_ZSTD_RATIO * size):
            raise FormatError(zpath, f"chunk {key} is {size} bytes, implausibly small for {dense} bytes "
                                     f"of values ({rows} x {lights} images)")
    import zarr
    try:
        return zarr.open_array(str(zpath), mode="r")
    except Exception as e:                                            # noqa: BLE001
        raise FormatError(meta_path, f"zarr cannot open it ({type(e).__name__}: {e})") from None


def _float64_number(x) -> bool:
    """A JSON number (not a boolean) that float64 holds as a finite value."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:                 # an integer beyond float64
        return False


def _check_noise(jpath, nz, v_count: int):
    """The optional ``noise`` field of btf.json: {"energy": V numbers >= 0, "estimator": string}."""
    energy = nz.get("energy") if isinstance(nz, dict) else None
    if (not isinstance(nz, dict) or set(nz) - {"energy", "estimator"} or not isinstance(nz.get("estimator", ""), str)
            or not isinstance(energy, list) or len(energy) != v_count
            or not all(_float64_number(x) and x >= 0 for x in energy)):
        raise FormatError(jpath, f"field 'noise' must be {{\"energy\": [{v_count} numbers >= 0, one per view], "
                                 f"\"estimator\": string}}; it is {json.dumps(nz)[:60]}")


def open_raw(path, mmap: bool = True) -> RawBTF:
    """Open and validate a raw BTF folder; values are memory-mapped (``values.npy``) or
    read a chunk at a time (``values.zarr``), never loaded on opening."""
    path = Path(path)
    jpath = path / "btf.json"
    if path.is_file() and path.suffix == ".btfz":
        raise FormatError(path, "is a packed file; a raw BTF folder (btf.json and values.zarr or values.npy) "
                                "is expected here")
    if not path.is_dir():
        raise FormatError(path, "not a raw BTF folder (expected btf.json and values.zarr or values.npy inside)"
                          if path.exists() else "no such raw BTF folder")
    if not jpath.is_file():
        raise FormatError(jpath, "missing")
    stores = [n for n in ("values.zarr", "values.npy") if os.path.lexists(path / n)]
    if len(stores) != 1:
        raise FormatError(path, "holds both values.zarr and values.npy; keep one" if stores
                          else "values.zarr or values.npy missing")
    if jpath.stat().st_size > 64 << 20:
        raise FormatError(jpath, "implausibly large (> 64 MiB)")
    doc = parse_json(jpath.read_bytes(), jpath, "the file")
    if not isinstance(doc, dict):
        raise FormatError(jpath, "not a JSON object")
    for key, want in (("format", RAW_FORMAT), ("convention", CONVENTION), ("colour_space", COLOUR_SPACE),
                      ("dtype", "float32")):
        if doc.get(key) != want or not isinstance(doc.get(key), str):
            raise FormatError(jpath, f"field '{key}' is {doc.get(key)!r:.60}; expected {want!r}")
    if not is_int(doc.get("version")) or doc["version"] != RAW_VERSION:
        raise FormatError(jpath, f"field 'version' is {doc.get('version')!r:.60}; this reader knows {RAW_VERSION}")
    for key in ("sampling", "source"):
        if key in doc and not isinstance(doc[key], dict):
            raise FormatError(jpath, f"field '{key}' must be an object")
    try:
        vd = sampling.check_directions(doc.get("view_dirs"), "view_dirs")
        ld = sampling.check_directions(doc.get("light_dirs"), "light_dirs")
    except (ValueError, TypeError) as e:
        raise FormatError(jpath, f"field {e}") from None
    if "noise" in doc:
        _check_noise(jpath, doc["noise"], len(vd))
    shape = doc.get("shape")
    if (not isinstance(shape, list) or len(shape) != 5 or not all(is_int(s) and s > 0 for s in shape)
            or shape[4] != 3 or shape[0] != len(vd) or shape[1] != len(ld) or max(shape[2:4]) > 1 << 15):
        raise FormatError(jpath, f"field 'shape' {shape!r:.80} must be [V, Lt, H, W, 3] matching "
                                 f"{len(vd)} view_dirs and {len(ld)} light_dirs, H and W <= 32768")
    store = path / stores[0]
    if stores[0] == "values.npy":
        if not store.is_file():
            raise FormatError(store, "not a file")
        values = _open_npy(store, shape, mmap)
    else:
        if not store.is_dir():
            raise FormatError(store, "not a folder (a Zarr v3 array)")
        values = _open_zarr(store, shape)
    meta = {k: v for k, v in doc.items() if k not in ("view_dirs", "light_dirs")}
    return RawBTF(values=values, view_dirs=vd, light_dirs=ld, meta=meta, path=path)
