"""``mi-btf serve``: the WebGL viewer and a WebSocket stream of packed BTF files.

One aiohttp process serves

- ``/``: the three.js viewer of ``mi-btf site`` at ``/site/`` (built on the first request), or
  where three.js is not installed the classic WebGL2 viewer, which is always at ``/classic``
  with its files at ``/web/NAME`` (``mi_btf/web``, listed at start);
- ``/meshes/NAME.glb``: the plane, sphere and cloth meshes (built at start with trimesh);
- ``/materials``: JSON list of the materials it was started with;
- ``/btf/NAME``: a packed file in one piece;
- ``/ws``: the stream (protocol in ``docs/streaming.md``).

Materials are addressed by name only (the file stem); client-supplied paths never
reach the file system. Each connection is served by its own task with a bounded
send (a stalled client times out and is closed, costing nothing but its socket).
"""
from __future__ import annotations

import asyncio
import json
import logging
import struct
from dataclasses import dataclass
from pathlib import Path

WEB = Path(__file__).resolve().parent / "web"
SEND_TIMEOUT = 20.0          #: seconds a single frame may take to leave before the client is dropped
HEARTBEAT = 30.0             #: seconds between the server's pings; a socket whose client answers none is closed
MAX_REQUEST = 4096           #: bytes of a client message
TAG_TABLES = b"TABL"
TAG_LAYER = b"LAYR"
log = logging.getLogger("mi_btf.server")
try:
    from aiohttp.web import AppKey
    MATERIALS = AppKey("materials", dict)
    SITE = AppKey("site", object)
    SITE_BUILD = AppKey("site_build", object)
except ImportError:                  # aiohttp < 3.9
    MATERIALS, SITE, SITE_BUILD = "materials", "site", "site_build"


@dataclass
class Material:
    """A packed file being served: its name, path, metadata and byte ranges."""

    name: str
    path: Path
    meta: dict
    tensors: dict            # name -> {"dtype", "shape", "offset" (in the tables blob), "bytes"}
    small: list              # [(begin, end)] absolute file ranges of the tables blob, in blob order
    layers: list             # per component k: [(begin, end) of L[k], (begin, end) of R[k]]
    size: int

    def header(self) -> dict:
        small_bytes = sum(e - b for b, e in self.small)
        return {"op": "header", "material": self.name, "meta": self.meta, "tensors": self.tensors,
                "file_bytes": self.size, "tables_bytes": small_bytes,
                "layer_bytes": [sum(e - b for b, e in r) for r in self.layers],
                "L_bytes": [r[0][1] - r[0][0] for r in self.layers],
                "L_layer_bytes": self.layers[0][0][1] - self.layers[0][0][0], "components": len(self.layers) - 1}


def load_material(path) -> Material:
    """Validate a packed file and index its byte ranges (nothing is decoded). Version 2: the
    ranges are the coded streams, sent as they are; ``tensors`` gives each table's logical
    dtype and shape besides its coded bytes."""
    from .packed import _NP_TO_ST, read_packed, tables_of, v2_names
    p = read_packed(path)
    st = lambda a: _NP_TO_ST[a.dtype.newbyteorder("<")]
    path = Path(path)
    arrays = {"L_range": p.L_range, "view_subset": p.view_subset, "view_dirs": p.view_dirs,
              "light_dirs": p.light_dirs}
    arrays.update(tables_of("view", p.view_tri) | tables_of("light", p.light_tri))
    v2 = p.version >= 2
    coded = {"codec": "deflate"} if v2 else {}
    if v2:
        arrays.update(R_range=p.R_range, preview=p.preview)
        if p.parallax_height is not None:
            arrays["parallax_height"] = p.parallax_height
        order = [k for k in v2_names(arrays) if k != "layers"]
    else:
        order = sorted((k for k in p.offsets if k not in ("L", "R")), key=lambda k: p.offsets[k][0])
    tensors, small, off = {}, [], 0
    for k in order:
        b, e = p.offsets[k]
        tensors[k] = {"dtype": st(arrays[k]), "shape": list(arrays[k].shape), "offset": off, "bytes": e - b, **coded}
        small.append((b, e))
        off += e - b
    if v2:
        lr = p.chunks["layers"]
        layers = [[lr[2 * k], lr[2 * k + 1]] for k in range(p.components + 1)]
    else:
        r0, r1 = p.offsets["R"]
        rk = (r1 - r0) // (p.components + 1)                 # R is component-major too
        layers = [[p.component_range(k), (r0 + k * rk, r0 + (k + 1) * rk)] for k in range(p.components + 1)]
    tensors["L"] = {"dtype": st(p.L), "shape": list(p.L.shape), **coded}
    tensors["R"] = {"dtype": "U8" if v2 else st(p.R), "shape": list(p.R.shape), **coded}
    return Material(path.stem, path, p.meta, tensors, small, layers, path.stat().st_size)


def _read(path: Path, ranges) -> bytes:
    with open(path, "rb") as f:
        out = []
        for b, e in ranges:
            f.seek(b)
            out.append(f.read(e - b))
    return b"".join(out)


def frame(tag: bytes, index: int, payload: bytes) -> bytes:
    """Binary message: 4-byte tag, u32 little-endian index, payload (for ``LAYR``
    frames: L[k] of every subset, then R[k])."""
    return tag + struct.pack("<I", index) + payload


def parse_request(text: str, materials: dict) -> tuple[Material, int, int, bool]:
    """Validate an ``open`` request; returns (material, first, last, with_tables)."""
    from .raw import MAX_JSON_DEPTH, FormatError, parse_json
    try:
        req = parse_json(text, "request", "it")
    except FormatError as e:
        raise ValueError(f"request is not JSON of at most {MAX_JSON_DEPTH} levels ({e})") from None
    if not isinstance(req, dict) or req.get("op") != "open":
        raise ValueError("expected {\"op\": \"open\", \"material\": NAME, ...}")
    name = req.get("material")
    if not isinstance(name, str) or name not in materials:
        raise ValueError(f"unknown material {name!r}; this server has {sorted(materials)}")
    m = materials[name]
    c = len(m.layers) - 1
    first, last = req.get("from", 0), req.get("to", c)
    if not all(isinstance(x, int) and not isinstance(x, bool) for x in (first, last)) or not 0 <= first <= last <= c:
        raise ValueError(f"component range must satisfy 0 <= from <= to <= {c}")
    tables = req.get("tables", first == 0)
    if not isinstance(tables, bool):
        raise ValueError("'tables' must be true or false")
    return m, first, last, tables


def sender(ws, timeout: float = SEND_TIMEOUT):
    """``send(data)`` for the socket `ws`: one frame (bytes: binary, else a JSON text message)
    that must leave within `timeout` seconds (asyncio.TimeoutError otherwise). Every frame of a
    socket goes through its one sender, so none escapes the timeout."""
    async def send(data):
        out = ws.send_bytes(data) if isinstance(data, bytes) else ws.send_str(json.dumps(data))
        await asyncio.wait_for(out, timeout)
    return send


async def stream(send, m: Material, first: int, last: int, tables: bool) -> int:
    """Send (with `send`, see :func:`sender`) the header, optionally the tables blob, then
    layers first..last; returns bytes sent."""
    sent = 0
    await send(m.header())
    if tables:
        blob = await asyncio.to_thread(_read, m.path, m.small)
        await send(frame(TAG_TABLES, 0, blob))
        sent += len(blob)
    for k in range(first, last + 1):
        data = await asyncio.to_thread(_read, m.path, m.layers[k])
        await send(frame(TAG_LAYER, k, data))
        sent += len(data)
    await send({"op": "done", "material": m.name, "from": first, "to": last, "bytes": sent})
    return sent


def make_app(paths, deflate: bool = True, send_timeout: float = SEND_TIMEOUT, heartbeat: float = HEARTBEAT):
    """The aiohttp application serving the packed files `paths`. Every frame must leave within
    `send_timeout` seconds; every `heartbeat` seconds each socket is pinged, and one whose client
    answers no ping is closed (docs/streaming.md, "Server behaviour")."""
    from aiohttp import WSMsgType, web

    materials: dict[str, Material] = {}
    for p in paths:
        m = load_material(p)
        if m.name in materials:
            raise ValueError(f"two files named {m.name!r}: {materials[m.name].path} and {p}")
        materials[m.name] = m
    web_files = {f.name: f for f in WEB.iterdir() if f.is_file()}
    meshes = _meshes()

    async def classic(request):
        return web.FileResponse(WEB / "index.html")

    async def index(request):                 # the three.js viewer where it builds, else the classic one
        if isinstance(await app[SITE_BUILD](), str):
            return web.FileResponse(WEB / "index.html")
        raise web.HTTPFound("/site/" + (f"?{request.query_string}" if request.query_string else ""))

    async def static(request):
        f = web_files.get(request.match_info["name"])
        if f is None:
            raise web.HTTPNotFound(text="not a viewer file")
        types = {".js": "text/javascript", ".glsl": "text/plain", ".html": "text/html", ".css": "text/css"}
        return web.FileResponse(f, headers={"Content-Type": types.get(f.suffix, "application/octet-stream")})

    async def mesh(request):
        data = meshes.get(request.match_info["name"])
        if data is None:
            raise web.HTTPNotFound(text="no such mesh")
        return web.Response(body=data, content_type="model/gltf-binary")

    async def listing(request):
        return web.json_response([{"name": m.name, "bytes": m.size, "components": len(m.layers) - 1,
                                   "width": m.meta["width"], "height": m.meta["height"],
                                   "source": m.meta.get("source", {})} for m in materials.values()])

    async def whole(request):
        m = materials.get(request.match_info["name"])
        if m is None:
            raise web.HTTPNotFound(text="unknown material")
        return web.FileResponse(m.path, headers={"Content-Type": "application/octet-stream"})

    async def socket(request):
        ws = web.WebSocketResponse(compress=deflate, max_msg_size=MAX_REQUEST, heartbeat=heartbeat)
        await ws.prepare(request)
        send = sender(ws, send_timeout)
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    try:
                        m, first, last, tables = parse_request(msg.data, materials)
                    except ValueError as e:
                        await send({"op": "error", "message": str(e)})
                        continue
                    await stream(send, m, first, last, tables)
                elif msg.type == WSMsgType.BINARY:
                    await send({"op": "error", "message": "binary requests are not understood"})
                elif msg.type == WSMsgType.ERROR:
                    break
        except (asyncio.TimeoutError, ConnectionResetError, RuntimeError) as e:
            log.info("dropping a client: %s", e.__class__.__name__)
        finally:
            await ws.close()
        return ws

    app = web.Application(client_max_size=MAX_REQUEST)
    app.add_routes([web.get("/", index), web.get("/classic", classic), web.get("/web/{name}", static),
                    web.get("/meshes/{name}.glb", mesh),
                    web.get("/materials", listing), web.get("/btf/{name}", whole), web.get("/ws", socket)])
    app[MATERIALS] = materials
    _add_site(app, [m.path for m in materials.values()])
    return app


def _add_site(app, paths):
    """The three.js viewer of `mi-btf site` at /site/, streaming the materials over /ws. Built
    into a temporary folder on the first request for it, not at start-up; where three.js is not
    installed (or esbuild fails) /site/ answers 404 and says why."""
    import tempfile
    from aiohttp import web
    from .site import find_three, write_site
    state: dict = {}
    lock = asyncio.Lock()

    def build():
        tmp = tempfile.TemporaryDirectory(prefix="mi-btf-site-")
        try:
            return tmp, write_site(Path(tmp.name) / "site", paths, find_three(), ws="/ws").resolve()
        except OSError as e:                    # no three.js, or esbuild failed: the rest still serves
            tmp.cleanup()
            log.warning("no /site/: %s", e)
            return None, str(e)

    async def built():
        """The built site's folder, or why there is none (a string)."""
        async with lock:
            if not state:
                state["tmp"], state["site"] = await asyncio.get_running_loop().run_in_executor(None, build)
        return state["site"]

    async def site_file(request):
        site = await built()
        if isinstance(site, str):
            raise web.HTTPNotFound(text=f"no three.js viewer here: {site}")
        f = (site / (request.match_info["tail"] or "index.html")).resolve()
        if not f.is_relative_to(site) or not f.is_file():
            raise web.HTTPNotFound(text="not a file of the site")
        return web.FileResponse(f)

    async def to_site(request):
        raise web.HTTPFound("/site/")
    app[SITE_BUILD] = built
    app[SITE] = state                           # the build's folder lives as long as the app
    app.router.add_get("/site", to_site)
    app.router.add_get("/site/{tail:.*}", site_file)


def _meshes() -> dict[str, bytes]:
    """GLB bytes of the viewer's meshes (positions, normals, uv)."""
    from .meshes import standard_meshes, to_glb
    return {name: to_glb(*mesh) for name, mesh in standard_meshes().items()}


def serve(paths, host: str = "127.0.0.1", port: int = 8000, deflate: bool = True):
    from aiohttp import web
    app = make_app(paths, deflate)
    print(f"serving {', '.join(app[MATERIALS])} at http://{host}:{port}/ (the three.js viewer; classic WebGL2 "
          "viewer: /classic)  (Ctrl-C stops)")
    web.run_app(app, host=host, port=port, print=None)


def cmd_serve(a):
    serve(a.files, a.host, a.port, not a.no_deflate)


def add_commands(sub):
    from .cliargs import add, int_range
    p = add(sub, "serve", "serve the WebGL viewer and stream packed files over a WebSocket",
            "Serves the WebGL2 viewer at http://HOST:PORT/ and streams the given packed files, component\n"
            "by component (docs/streaming.md). Only the files named here are served, by file stem.")
    p.add_argument("files", nargs="+", help="packed .btfz files (a raw BTF folder must be compressed first)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind")
    p.add_argument("--port", type=int_range(0, 65535), default=8000, help="TCP port (0: any free port)")
    p.add_argument("--no-deflate", action="store_true", help="turn off permessage-deflate")
    p.set_defaults(func=cmd_serve)
