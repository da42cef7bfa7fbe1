"""Streaming: bytes and time to the first preview and to full quality on loopback.

Ours: the WebSocket stream of `mi-btf serve` (tables, then per component L[k] + R[k] as
file slices), with and without permessage-deflate. Baseline, the seed's scheme: one PNG
per component (the layer of every subset tiled into one 8-bit image, R[k] as a 16-bit
PNG), fetched over HTTP one after another. Same material, same machine, one run.
Also takes the viewer screenshots (mid-stream and full quality) for renders/.
Usage: python benchmarks/stream_bench.py
"""
import asyncio
import io
import json
import socket
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from _common import ROOT, sample_btfz, save, table  # noqa: E402

REPEAT = 5


def seed_pngs(btf: Path) -> list[bytes]:
    """The seed's progressive pieces: per component, PNG(L[k] tiled) and PNG(R[k] 16-bit)."""
    from PIL import Image
    from mi_btf.packed import read_packed
    p = read_packed(btf)
    out = []
    for k in range(p.components + 1):
        lay = np.asarray(p.L[k]).reshape(-1, p.L.shape[3])            # (S·H, W) 8-bit
        b = io.BytesIO()
        Image.fromarray(lay).save(b, "PNG", optimize=True)
        r = np.asarray(p.R[k], np.float32).reshape(-1, p.R.shape[2] * 3)
        lo, hi = float(r.min()), float(r.max())
        q = np.round((r - lo) / max(hi - lo, 1e-12) * 65535).astype(">u2")
        b2 = io.BytesIO()
        Image.fromarray(q.astype(np.uint16)).save(b2, "PNG")
        out.append((b.getvalue(), b2.getvalue()))
    return out


async def ws_run(url, name, proxy):
    """(wire bytes, seconds) at the mean, at the first component and at the end of one stream."""
    import aiohttp
    marks = {}
    proxy.down = 0
    t0 = time.perf_counter()
    async with aiohttp.ClientSession() as s:
        async with s.ws_connect(url, max_msg_size=0, compress=15) as ws:
            await ws.send_str(json.dumps({"op": "open", "material": name}))
            async for msg in ws:
                if msg.type == aiohttp.WSMsgType.BINARY:
                    if msg.data[:4] == b"LAYR":
                        k = int.from_bytes(msg.data[4:8], "little")
                        if k <= 1:
                            marks[k] = (proxy.down, time.perf_counter() - t0)
                elif json.loads(msg.data)["op"] == "done":
                    marks["full"] = (proxy.down, time.perf_counter() - t0)
                    break
    return marks


async def http_run(base, n, proxy):
    import aiohttp
    marks = {}
    proxy.down = 0
    t0 = time.perf_counter()
    async with aiohttp.ClientSession() as s:
        for k in range(n):
            for part in ("L", "R"):
                async with s.get(f"{base}/seed/{k}/{part}.png") as r:
                    await r.read()
            if k <= 1:
                marks[k] = (proxy.down, time.perf_counter() - t0)
    marks["full"] = (proxy.down, time.perf_counter() - t0)
    return marks


def seed_server(pngs):
    from aiohttp import web

    async def get(request):
        k, part = int(request.match_info["k"]), request.match_info["part"]
        return web.Response(body=pngs[k][0 if part == "L" else 1], content_type="image/png")

    app = web.Application()
    app.add_routes([web.get("/seed/{k}/{part}.png", get)])
    return app


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def serve_and(app, fn):
    from aiohttp import web
    port = free_port()
    runner = web.AppRunner(app)
    await runner.setup()
    await web.TCPSite(runner, "127.0.0.1", port).start()
    try:
        return await fn(port)
    finally:
        await runner.cleanup()


class Proxy:
    """TCP relay on loopback that counts the bytes flowing from the server to the client
    (what the wire carries: framing, headers and compression included)."""

    def __init__(self, target_port):
        self.target, self.down = target_port, 0

    async def start(self):
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    async def _handle(self, cr, cw):
        sr, sw = await asyncio.open_connection("127.0.0.1", self.target)

        async def pipe(r, w, count):
            try:
                while data := await r.read(1 << 16):
                    if count:
                        self.down += len(data)
                    w.write(data)
                    await w.drain()
            finally:
                w.close()
        await asyncio.gather(pipe(cr, sw, False), pipe(sr, cw, True), return_exceptions=True)


def measured(app, client):
    """Median marks of REPEAT runs of ``client(base_url, proxy)`` against `app`, served on
    loopback behind a counting :class:`Proxy`."""
    async def go(port):
        proxy = Proxy(port)
        base = f"http://127.0.0.1:{await proxy.start()}"
        return [await client(base, proxy) for _ in range(REPEAT)]
    return median_marks(asyncio.run(serve_and(app, go)))


def median_marks(runs):
    keys = runs[0].keys()
    return {k: (runs[0][k][0], float(np.median([r[k][1] for r in runs]))) for k in keys}


def screenshots(btf):
    from conftest import ServerThread, launch_chromium
    from playwright.sync_api import sync_playwright
    srv = ServerThread([btf])
    out = {}
    try:
        with sync_playwright() as p:
            b = launch_chromium(p)
            page = b.new_page(viewport={"width": 900, "height": 660})
            t0 = time.perf_counter()
            page.goto(f"{srv.url}/?material={btf.stem}")
            page.wait_for_function("window.miBtf && window.miBtf.state.frames > 0", timeout=60000)
            out["browser_first_frame_s"] = time.perf_counter() - t0
            page.wait_for_function("window.miBtf.state.done", timeout=60000)
            out["browser_full_s"] = time.perf_counter() - t0
            out["browser_first_frame_bytes"] = page.evaluate("window.miBtf.state.firstFrameBytes")
            page.goto(f"{srv.url}/?material={btf.stem}&autostart=0")
            page.wait_for_function("window.miBtf && window.miBtf.state.ready", timeout=60000)
            page.evaluate(f"window.miBtf.startStream({btf.stem!r}, 0, 1)")
            page.wait_for_timeout(300)
            page.screenshot(path=str(ROOT / "renders" / "viewer_midstream.png"))
            page.evaluate(f"window.miBtf.startStream({btf.stem!r}, 2)")
            page.wait_for_timeout(300)
            page.screenshot(path=str(ROOT / "renders" / "viewer_full.png"))
            b.close()
    finally:
        srv.stop()
    return out


def main():
    from mi_btf.server import make_app
    btf = sample_btfz("cloth", 64)
    name = btf.stem
    rows = []
    for deflate in (False, True):
        marks = measured(make_app([btf], deflate), lambda base, proxy: ws_run(f"{base}/ws", name, proxy))
        rows.append({"scheme": f"WebSocket file slices{' + deflate' if deflate else ''}", **flat(marks)})
    pngs = seed_pngs(btf)
    marks = measured(seed_server(pngs), lambda base, proxy: http_run(base, len(pngs), proxy))
    rows.append({"scheme": "seed: one PNG per component (HTTP)", **flat(marks)})
    shots = screenshots(btf)
    size = btf.stat().st_size
    text = (f"`cloth` 64², subsets of 3, C = 8, 8-bit ({size / 1e6:.2f} MB file), loopback, median of {REPEAT}; "
            f"bytes are counted on the wire by a relay (framing, HTTP headers and compression included):\n\n"
            + table(rows, [("scheme", "scheme", "s"), ("mean_bytes", "wire bytes to mean", "d"),
                           ("mean_ms", "ms to mean", ".1f"), ("k1_bytes", "bytes to k = 1", "d"),
                           ("k1_pct", "% of full", ".1f"), ("k1_ms", "ms to k = 1", ".1f"),
                           ("full_bytes", "bytes to full", "d"), ("full_ms", "ms to full", ".1f")])
            + f"\n\nIn headless Chromium (SwiftShader): first frame after {shots['browser_first_frame_s']:.2f} s "
            f"(page load included) with {shots['browser_first_frame_bytes']} bytes received "
            f"({100 * shots['browser_first_frame_bytes'] / rows[0]['full_bytes']:.0f} %), full quality after "
            f"{shots['browser_full_s']:.2f} s.")
    save("stream", rows + [shots], text)


def flat(marks):
    full = marks["full"][0]
    return {"mean_bytes": marks[0][0], "mean_ms": 1e3 * marks[0][1], "k1_bytes": marks[1][0],
            "k1_pct": 100 * marks[1][0] / full, "k1_ms": 1e3 * marks[1][1], "full_bytes": full,
            "full_ms": 1e3 * marks["full"][1]}


if __name__ == "__main__":
    main()
