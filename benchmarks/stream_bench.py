"""Streaming: bytes and time to the first preview and to full quality on loopback.

Ours: the WebSocket stream of `mi-btf serve` (tables, then per component L[k] + R[k] as
file slices), with and without permessage-deflate. Baseline, the seed's scheme: one PNG
per component (the layer of every subset tiled into one 8-bit image, R[k] as a 16-bit
PNG), fetched over HTTP one after another. Same material, same machine, one run.
Also takes the viewer screenshots (mid-stream and full quality) for renders/.

Then in headless Chromium throttled to 2 Mbit/s (CDP Network.emulateNetworkConditions, 20 ms
latency), one fresh page per transport: the WebSocket viewer of `mi-btf serve`, the static
site of `mi-btf site` over a host without Range requests (python -m http.server: one
streaming GET) and over one with them (aiohttp static files), and the seed's scheme (one
PNG per component, fetched one after another). Reported: material bytes at the first
preview, seconds to the first preview and to full quality from navigation (page and
scripts included), and the bytes of the page itself.
Usage: python benchmarks/stream_bench.py [--update-readme]
"""
import argparse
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
from _common import ROOT, parse_args, sample_raw, save, table  # noqa: E402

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
            page.goto(f"{srv.url}/classic?material={btf.stem}")
            page.wait_for_function("window.miBtf && window.miBtf.state.frames > 0", timeout=60000)
            out["browser_first_frame_s"] = time.perf_counter() - t0
            page.wait_for_function("window.miBtf.state.done", timeout=60000)
            out["browser_full_s"] = time.perf_counter() - t0
            out["browser_first_frame_bytes"] = page.evaluate("window.miBtf.state.firstFrameBytes")
            page.goto(f"{srv.url}/classic?material={btf.stem}&autostart=0")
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


THROTTLE_BPS = 2e6          #: emulated downlink and uplink, bit/s (conftest.throttled_page, 20 ms latency)

PAGE_BYTES = """(() => performance.getEntriesByType("resource").concat(performance.getEntriesByType("navigation"))
    .filter((e) => !/\\.btfz|\\.png/.test(e.name)).reduce((a, e) => a + (e.transferSize || 0), 0))()"""


def browser_transports(btf, pngs):
    """One row per transport at THROTTLE_BPS: first preview and full quality in Chromium."""
    import shutil
    import subprocess
    import tempfile
    from conftest import AppThread, ServerThread, launch_chromium, static_app, throttled_page
    from playwright.sync_api import sync_playwright
    from mi_btf.site import write_site
    rows = []
    tmp = Path(tempfile.mkdtemp())
    site = write_site(tmp / "site", [btf])
    from mi_btf.meshes import draped_cloth, to_glb
    (site / "drape.glb").write_bytes(to_glb(*draped_cloth()))            # a glTF model, for the screenshot
    port = free_port()
    plain = subprocess.Popen([sys.executable, "-m", "http.server", "-b", "127.0.0.1", "-d", str(site), str(port)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    from aiohttp import web
    ranged = AppThread(static_app(site))                                # aiohttp: answers Range requests

    async def seed_page(request):
        return web.Response(text="<!doctype html><title>seed</title>", content_type="text/html")
    sapp = seed_server(pngs)
    sapp.router.add_get("/", seed_page)
    seed = AppThread(sapp)
    rport, sport = ranged.port, seed.port
    ws = ServerThread([btf])
    time.sleep(1.0)
    size = btf.stat().st_size
    try:
        with sync_playwright() as p:
            b = launch_chromium(p)
            for label, url, kind in (("WebSocket (mi-btf serve, classic viewer)", f"{ws.url}/classic?material={btf.stem}",
                                      "ws"),
                                     ("WebSocket (mi-btf serve, three.js viewer)", f"{ws.url}/site/?material={btf.stem}",
                                      "site"),
                                     ("static site, streaming GET (no Range)", f"http://127.0.0.1:{port}/", "site"),
                                     ("static site, Range requests", f"http://127.0.0.1:{rport}/", "site")):
                ctx, page, _ = throttled_page(b, THROTTLE_BPS)
                t0 = time.perf_counter()
                page.goto(url, timeout=120000)
                page.wait_for_function("window.miBtf && window.miBtf.state.frames > 0 && "
                                       "window.miBtf.state.firstFrameBytes !== null", timeout=300000, polling=50)
                first = time.perf_counter() - t0
                shots = "Range" in label
                if shots:
                    page.screenshot(path=str(ROOT / "renders" / "site_midstream.png"))
                page.wait_for_function("window.miBtf.state.done", timeout=300000, polling=50)
                full = time.perf_counter() - t0
                if shots:
                    page.wait_for_timeout(200)
                    page.screenshot(path=str(ROOT / "renders" / "site_full.png"))
                st = page.evaluate("window.miBtf.state")
                rows.append({"transport": label, "first_bytes": st["firstFrameBytes"],
                             "first_pct": 100 * st["firstFrameBytes"] / size, "first_s": first, "full_s": full,
                             "page_bytes": page.evaluate(PAGE_BYTES)})
                ctx.close()
            page = b.new_page(viewport={"width": 640, "height": 480})            # a glTF model, unthrottled
            page.goto(f"http://127.0.0.1:{rport}/?model=drape.glb", timeout=120000)
            page.wait_for_function("window.miBtf && window.miBtf.state.done", timeout=120000)
            page.evaluate("(() => { const c = window.miBtf.camera; c.position.set(0, 2.2, 2.6); c.lookAt(0, 0, 0); "
                          "window.miBtf.redraw(); })()")
            page.wait_for_timeout(400)
            page.screenshot(path=str(ROOT / "renders" / "site_gltf.png"))
            page.goto(f"http://127.0.0.1:{rport}/?sun=0&sky=2.5", timeout=120000)     # the uniform sky alone
            page.wait_for_function("window.miBtf && window.miBtf.state.done", timeout=120000)
            page.wait_for_timeout(400)
            page.screenshot(path=str(ROOT / "renders" / "site_sky.png"))
            page.close()
            ctx, page, _ = throttled_page(b, THROTTLE_BPS)
            page.goto(f"http://127.0.0.1:{sport}/", timeout=120000)
            marks = page.evaluate("""(async (n) => {
                const out = []; let bytes = 0;
                for (let k = 0; k < n; ++k) {
                    for (const part of ["L", "R"]) bytes += (await (await fetch(`/seed/${k}/${part}.png`)).arrayBuffer()).byteLength;
                    out.push([performance.now(), bytes]);
                }
                return out;
            })""", len(pngs))
            rows.append({"transport": "seed: one PNG per component", "first_bytes": marks[0][1],      # ms since
                         "first_pct": 100 * marks[0][1] / marks[-1][1], "first_s": marks[0][0] / 1e3,  # navigation
                         "full_s": marks[-1][0] / 1e3, "page_bytes": page.evaluate(PAGE_BYTES)})
            ctx.close()
            b.close()
    finally:
        plain.terminate()
        for srv in (ws, ranged, seed):
            srv.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


SEED_BYTES = 1411954          #: the seed configuration's file size at 64² (the size the issue measured)


def main():
    parse_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))     # --help, --update-readme
    from compress import compress_file
    from mi_btf.server import make_app
    btf = sample_raw("cloth", 64).with_name("cloth64_seedsize.btfz")
    if not btf.is_file():               # version 2, rate controlled to the seed configuration's size
        compress_file(sample_raw("cloth", 64), btf, target_bytes=SEED_BYTES, progress=False)
    name = btf.stem
    rows = []
    for deflate in (False, True):
        marks = measured(make_app([btf], deflate), lambda base, proxy: ws_run(f"{base}/ws", name, proxy))
        rows.append({"scheme": f"WebSocket file slices{' + deflate' if deflate else ''}", **flat(marks)})
    pngs = seed_pngs(btf)
    marks = measured(seed_server(pngs), lambda base, proxy: http_run(base, len(pngs), proxy))
    rows.append({"scheme": "seed: one PNG per component (HTTP)", **flat(marks)})
    shots = screenshots(btf)
    browser_rows = browser_transports(btf, pngs)
    size = btf.stat().st_size
    from mi_btf.packed import read_packed
    meta = read_packed(btf).meta
    text = (f"`cloth` 64² (4 spp), format version {meta['version']}, `compress --bytes {SEED_BYTES}` (the seed "
            f"configuration's size; subsets of 3, up to C = {meta['components']}), {size / 1e6:.2f} MB file, "
            f"loopback, median of {REPEAT}; "
            f"bytes are counted on the wire by a relay (framing, HTTP headers and compression included):\n\n"
            + table(rows, [("scheme", "scheme", "s"), ("mean_bytes", "wire bytes to mean", "d"),
                           ("mean_ms", "ms to mean", ".1f"), ("k1_bytes", "bytes to k = 1", "d"),
                           ("k1_pct", "% of full", ".1f"), ("k1_ms", "ms to k = 1", ".1f"),
                           ("full_bytes", "bytes to full", "d"), ("full_ms", "ms to full", ".1f")])
            + f"\n\nIn headless Chromium (SwiftShader): first frame after {shots['browser_first_frame_s']:.2f} s "
            f"(page load included) with {shots['browser_first_frame_bytes']} bytes received "
            f"({100 * shots['browser_first_frame_bytes'] / rows[0]['full_bytes']:.0f} %), full quality after "
            f"{shots['browser_full_s']:.2f} s."
            + f"\n\nIn headless Chromium at {THROTTLE_BPS / 1e6:g} Mbit/s (CDP throttling, 20 ms latency), one fresh "
            "page each; seconds from navigation, page and scripts included (\"page bytes\": everything but the "
            "material; the site's viewer is one esbuild bundle with three.js, minified, not gzipped by these hosts); "
            "material bytes at the first "
            "preview:\n\n"
            + table(browser_rows, [("transport", "transport", "s"), ("first_bytes", "material bytes at first preview", "d"),
                                   ("first_pct", "% of the file", ".1f"), ("first_s", "s to first preview", ".1f"),
                                   ("full_s", "s to full quality", ".1f"), ("page_bytes", "page bytes", "d")]))
    save("stream", rows + [shots] + browser_rows, text)


def flat(marks):
    full = marks["full"][0]
    return {"mean_bytes": marks[0][0], "mean_ms": 1e3 * marks[0][1], "k1_bytes": marks[1][0],
            "k1_pct": 100 * marks[1][0] / full, "k1_ms": 1e3 * marks[1][1], "full_bytes": full,
            "full_ms": 1e3 * marks["full"][1]}


if __name__ == "__main__":
    main()
