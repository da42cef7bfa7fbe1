"""Bonn UBO2003 / ATRIUM image zips: one 8-bit JPEG per (view, light) pair.

Entry names carry the angles in degrees, e.g. ``00008 tl000 pl000 tv030 pv030.jpg``
(θ and φ of the light, then of the view); folders inside the zip are ignored.
Pixels are gamma-encoded: value = scale · (byte / 255) ^ gamma (gamma 2.2 by default).
Images are read one view at a time, so a zip larger than memory converts with
bounded memory.

What a reader accepts, and why (``docs/format.md`` §5): entries named ``.jpg`` /
``.jpeg`` whose bytes are baseline or progressive JPEG (other formats under those
names are refused: Bonn's zips hold JPEGs only); every image is measured from its
header before it is decoded, and one of more than :data:`MAX_PIXELS` pixels, or of
another size than the first, is refused; the optional ``mi-btf.json`` sidecar is
read only up to :data:`MAX_SIDECAR` bytes, and its ``scale`` must be a finite
positive number.
"""
from __future__ import annotations

import io
import json
import math
import re
import zipfile
from pathlib import Path

import numpy as np

from ..raw import FormatError, RawWriter, open_raw, parse_json
from ..sampling import angles_to_dirs, dirs_to_angles

NAME = re.compile(r"tl(\d{1,3}(?:\.\d{1,6})?)\s*pl(\d{1,3}(?:\.\d{1,6})?)\s*tv(\d{1,3}(?:\.\d{1,6})?)"
                  r"\s*pv(\d{1,3}(?:\.\d{1,6})?)\.jpe?g$", re.IGNORECASE)
MAX_ENTRIES = 1 << 20
SIDECAR = "mi-btf.json"
MAX_SIDECAR = 64 << 10            #: bytes of sidecar JSON a reader reads
MAX_PIXELS = 4096 * 4096          #: pixels of one image (UBO2003: 256², UBO2014: 400²)
#: what zipfile and zlib raise for archives they cannot read
ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, NotImplementedError, RuntimeError,
              UnicodeDecodeError, ValueError, KeyError, IndexError, OverflowError, MemoryError)


def _scan(path: Path, zf: zipfile.ZipFile):
    """{(tv, pv): {(tl, pl): entry name}} of the image entries."""
    grid: dict = {}
    infos = zf.infolist()
    if len(infos) > MAX_ENTRIES:
        raise FormatError(path, f"{len(infos)} entries, more than a BTF zip holds")
    for info in infos:
        m = NAME.search(Path(info.filename).name)
        if not m or info.is_dir():
            continue
        tl, pl, tv, pv = (float(x) for x in m.groups())
        if tl >= 90 or tv >= 90:
            raise FormatError(path, f"entry {info.filename!r}: θ must be below 90 degrees")
        key_l = (tl, pl % 360.0)
        cell = grid.setdefault((tv, pv % 360.0), {})
        if key_l in cell:
            raise FormatError(path, f"two images for view (θ {tv:g}, φ {pv:g}) light (θ {tl:g}, φ {pl:g}): "
                                    f"{cell[key_l]!r} and {info.filename!r}")
        cell[key_l] = info.filename
    if not grid:
        raise FormatError(path, "no images named like '... tl000 pl000 tv030 pv030.jpg'")
    return grid


MAX_IMAGE_BYTES = 256 << 20      #: an entry claiming more is refused before it is read


def _entry_bytes(path, zf, name, limit):
    """The bytes of entry `name`, reading at most `limit` (the size in the directory can lie)."""
    if zf.getinfo(name).file_size > limit:
        raise FormatError(path, f"entry {name!r} claims {zf.getinfo(name).file_size} bytes uncompressed; "
                                f"refusing more than {limit}")
    try:
        with zf.open(name) as f:
            data = f.read(limit + 1)
    except ZIP_ERRORS as e:
        raise FormatError(path, f"entry {name!r} cannot be read ({e.__class__.__name__}: {e})") from None
    if len(data) > limit:
        raise FormatError(path, f"entry {name!r} is larger than {limit} bytes")
    return data


def _decode(path, zf, name, gamma, order, shape=None):
    from PIL import Image
    data = _entry_bytes(path, zf, name, MAX_IMAGE_BYTES)
    if not data.startswith(b"\xff\xd8\xff"):
        raise FormatError(path, f"entry {name!r} is not a JPEG image (starts with {data[:8]!r})")
    try:
        with Image.open(io.BytesIO(data), formats=["JPEG"]) as img:
            w, h = img.size                      # from the header, nothing decoded yet
            if w * h > MAX_PIXELS or w < 1 or h < 1:
                raise FormatError(path, f"entry {name!r} is {w}x{h} pixels; refusing more than {MAX_PIXELS}")
            if shape is not None and (h, w) != shape:
                raise FormatError(path, f"entry {name!r} is {w}x{h}, the others {shape[1]}x{shape[0]}")
            img.load()
            a = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    except FormatError:
        raise
    except Exception as e:           # PIL raises many types for broken images
        raise FormatError(path, f"entry {name!r} is not a readable image ({e.__class__.__name__}: {e})") from None
    if order == "bgr":
        a = a[..., ::-1]
    return a ** gamma


def _sidecar_scale(path, zf) -> float:
    """`scale` of the zip's sidecar (1 without one): a finite number > 0."""
    if SIDECAR not in zf.namelist():
        return 1.0
    doc = parse_json(_entry_bytes(path, zf, SIDECAR, MAX_SIDECAR), f"{path}: entry {SIDECAR!r}", "the sidecar")
    scale = doc.get("scale") if isinstance(doc, dict) else None
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not math.isfinite(scale) or scale <= 0:
        raise FormatError(path, f"entry {SIDECAR!r}: 'scale' must be a finite number > 0, not {scale!r:.40}")
    return float(scale)


def read_ubo2003(path, out, gamma: float = 2.2, order: str = "rgb", scale: float | None = None,
                 progress: bool = True, store: str = "zarr", compression: str = "none"):
    """Convert a UBO2003/ATRIUM zip into a raw BTF folder `out`; returns its path.

    ``order``: channel order of the JPEGs ('rgb' or 'bgr'); ``scale``: value of a
    white pixel (default: the zip's mi-btf.json sidecar, else 1).
    """
    from tqdm import tqdm
    path = Path(path)
    if order not in ("rgb", "bgr"):
        raise ValueError(f"channel order must be 'rgb' or 'bgr', not {order!r}")
    if not (math.isfinite(gamma) and 0 < gamma <= 10):
        raise ValueError(f"gamma must be a number in (0, 10], not {gamma}")
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a finite number > 0, not {scale}")
    try:
        zf = zipfile.ZipFile(path)
    except ZIP_ERRORS as e:
        raise FormatError(path, f"not a readable zip file ({e.__class__.__name__}: {e})") from None
    with zf:
        grid = _scan(path, zf)
        views = sorted(grid)
        lights = sorted(set().union(*[set(c) for c in grid.values()]))
        for v in views:
            missing = [l for l in lights if l not in grid[v]]
            if missing:
                tl, pl = missing[0]
                raise FormatError(path, f"{len(missing)} image(s) missing for view (θ {v[0]:g}, φ {v[1]:g}), "
                                        f"e.g. light (θ {tl:g}, φ {pl:g})")
        if len(views) < 3 or len(lights) < 3:
            raise FormatError(path, f"{len(views)} view and {len(lights)} light directions; need at least 3 each")
        if scale is None:
            scale = _sidecar_scale(path, zf)
        first = _decode(path, zf, grid[views[0]][lights[0]], gamma, order)
        h, w = first.shape[:2]
        vd = angles_to_dirs(np.array([v[0] for v in views]), np.array([v[1] for v in views]))
        ld = angles_to_dirs(np.array([l[0] for l in lights]), np.array([l[1] for l in lights]))
        meta = {"source": {"kind": "ubo2003-zip", "file": path.name, "gamma": gamma, "order": order,
                           "scale": scale}}
        with RawWriter(out, vd, ld, h, w, meta, source=path, store=store, compression=compression) as wr:
            for i, v in enumerate(tqdm(views, desc=f"import {path.name}", unit="view", disable=not progress)):
                for j, l in enumerate(lights):
                    wr.values[i, j] = scale * _decode(path, zf, grid[v][l], gamma, order, (h, w))
    return Path(out)


def _deg(x: float) -> str:
    """Angle for an entry name: 3 digits, with one decimal only where needed (23.5)."""
    r = round(float(x), 1)
    return f"{r:03.0f}" if abs(r - round(r)) < 1e-6 else f"{r:05.1f}"


def write_ubo2003(raw_path, out, gamma: float = 2.2, order: str = "rgb", scale: float | None = None,
                  quality: int = 100, progress: bool = True) -> Path:
    """Export a raw BTF folder as a UBO2003-style zip of JPEGs (written atomically).

    Values are divided by ``scale`` (default: the largest value, so nothing clips),
    gamma encoded and rounded to 8 bits; the scale goes into ``mi-btf.json``.
    """
    from PIL import Image
    from tqdm import tqdm
    from ..atomic import atomic_path

    raw = open_raw(raw_path)
    if scale is None:
        scale = max(float(np.max(raw.view(v))) for v in range(raw.shape[0])) or 1.0
    tv, pv = dirs_to_angles(raw.view_dirs)
    tl, pl = dirs_to_angles(raw.light_dirs)
    with atomic_path(out) as tmp:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf:
            zf.writestr(SIDECAR, json.dumps({"scale": scale, "gamma": gamma, "order": order}))
            n = 0
            for v in tqdm(range(raw.shape[0]), desc=f"export {Path(out).name}", unit="view", disable=not progress):
                view = raw.view(v)
                for l in range(raw.shape[1]):
                    a = np.clip(view[l].astype(np.float64) / scale, 0, 1) ** (1 / gamma)
                    if order == "bgr":
                        a = a[..., ::-1]
                    buf = io.BytesIO()
                    Image.fromarray((a * 255 + 0.5).astype(np.uint8)).save(buf, "JPEG", quality=quality, subsampling=0)   # 4:4:4
                    name = (f"{n:05d} tl{_deg(tl[l])} pl{_deg(pl[l] % 360)} "
                            f"tv{_deg(tv[v])} pv{_deg(pv[v] % 360)}.jpg")
                    zf.writestr(name, buf.getvalue())
                    n += 1
    return Path(out)
