"""`mi-btf site` and the three.js BTFMaterial in headless Chromium: static hosting with and without
Range requests, parity with the numpy decoder, three's own Lambert material as the oracle of the
lighting (sun and uniform sky), a user's glTF model, and the README's own-page snippet."""
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import AppThread, launch_chromium, probe_random_pairs, static_app, throttled_page
from mi_btf.decode import decode
from mi_btf.packed import read_packed

playwright = pytest.importorskip("playwright.sync_api")
ROOT = Path(__file__).resolve().parent.parent


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PlainServer:
    """python -m http.server: no Range requests, the file in one GET."""

    def __init__(self, folder):
        self.port = _port()
        self.proc = subprocess.Popen([sys.executable, "-m", "http.server", "-b", "127.0.0.1", "-d", str(folder),
                                      str(self.port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.url = f"http://127.0.0.1:{self.port}"
        import time
        import urllib.request
        for _ in range(100):
            try:
                urllib.request.urlopen(self.url + "/materials.json", timeout=1).read()
                break
            except OSError:
                time.sleep(0.05)

    def stop(self):
        self.proc.terminate()
        self.proc.wait(10)


class RangeServer(AppThread):
    """The site as static files on a host that answers Range requests."""

    def __init__(self, folder):
        super().__init__(static_app(folder))


@pytest.fixture(scope="module")
def lambert_btfz(tmp_path_factory, variant):
    from compress import compress_file
    from mi_btf.synth.render import synth_raw
    root = tmp_path_factory.mktemp("lambert")
    synth_raw("lambert", root / "lambert.raw", res=16, spp=1, mesh_res=16, progress=False)
    compress_file(root / "lambert.raw", root / "lambert.btfz", subset_size=81, components=2, bits=16,
                  progress=False)
    return root / "lambert.btfz"


@pytest.fixture(scope="module")
def site(tmp_path_factory, cloth_btfz, lambert_btfz, cloth_parallax):
    from mi_btf.cli import main
    from mi_btf.meshes import plane, to_glb
    out = tmp_path_factory.mktemp("site") / "site"
    assert main(["site", str(out), str(cloth_btfz), str(lambert_btfz), str(cloth_parallax)]) == 0
    (out / "model.glb").write_bytes(to_glb(*plane(2.0, 4)))             # a user's glTF model
    return out


@pytest.fixture(scope="module")
def browser():
    with playwright.sync_playwright() as p:
        b = launch_chromium(p)
        yield b
        b.close()


@pytest.fixture(scope="module", params=["plain", "range"])
def served(request, site, browser):
    srv = (PlainServer if request.param == "plain" else RangeServer)(site)
    yield request.param, srv.url, browser
    srv.stop()


def _open(browser, url, query=""):
    pg = browser.new_page(viewport={"width": 640, "height": 480})
    pg.errors = []
    pg.on("pageerror", lambda e: pg.errors.append(str(e)))
    pg.goto(f"{url}/{query}")
    pg.wait_for_function("window.miBtf && (window.miBtf.state.done || window.miBtf.state.error)", timeout=90000)
    pg.wait_for_function("window.miBtf.state.frames >= 1", timeout=30000)
    return pg


def test_site_streams_over_either_host(served, cloth_btfz):
    kind, url, browser = served
    pg = _open(browser, url)
    st = pg.evaluate("window.miBtf.state")
    size = cloth_btfz.stat().st_size
    assert st["error"] is None and st["done"] and st["total"] == size and st["components"] == 9
    assert st["transport"] == ("range" if kind == "range" else "stream")
    meta = read_packed(cloth_btfz).meta
    b = meta["error_report"]["bytes"]
    preview_end = read_packed(cloth_btfz).offsets["preview"][1]      # version 2: draws from the preview
    if kind == "range":          # the header (first 16 KiB asked), then the tables, which end with the preview
        assert st["firstFrameBytes"] == PROBE + b["tables"], st
    else:                        # file order: header, tables, preview, then the components
        assert st["firstFrameBytes"] >= preview_end, st
    assert st["received"] == size                         # the file's bytes, each counted once
    assert st["title"].startswith("cloth (16×16 texels")
    assert pg.title().startswith("cloth")
    assert not pg.errors, pg.errors
    pg.close()


@pytest.mark.parametrize("file", ["cloth_btfz", "cloth_parallax"])
def test_material_matches_numpy_on_random_pairs(served, request, file):
    """BTFMaterial's probe (one random (view, light) pair per pixel, its own uv, level-0
    bilinear) against the numpy reference: within 2e-3, as the viewer's shader; also for a
    file with a parallax height (docs/format.md §3.9)."""
    kind, url, browser = served
    if kind != "range":
        pytest.skip("one host is enough for the decode")
    path = request.getfixturevalue(file)
    pg = _open(browser, url, f"?material={path.stem}")
    p = read_packed(path)
    got, uv, view, light = probe_random_pairs(pg, 32, 32, seed=5)
    ref = decode(p, uv, view, light)
    err = np.abs(got - ref)
    assert err.max() < 2e-3 and err.max() > 0, err.max()
    assert not pg.errors
    pg.close()


LAMBERT_VIEW = """
(async () => {
    const THREE = await import("three");
    const { renderFloat, scene, camera, material } = window.miBtf;
    const sphere = scene.children.find((o) => o.isMesh);
    const rho = %r, E = 2.0, A = 0.7;
    scene.children.filter((o) => o.isLight).forEach((l) => scene.remove(l));
    const sun = new THREE.DirectionalLight(0xffffff, E);
    sun.position.set(-3, 1, -0.5);              // from the side: half the visible sphere unlit
    scene.add(sun, new THREE.AmbientLight(0xffffff, A));
    camera.position.set(0.4, 0.5, 3.0);
    camera.lookAt(0, 0, 0);
    camera.updateMatrixWorld();
    const shot = (m) => {
        sphere.material = m;
        return Array.from(renderFloat(scene, camera, 96, 96));
    };
    const lam = new THREE.MeshLambertMaterial({ color: new THREE.Color().setRGB(rho, rho, rho, THREE.LinearSRGBColorSpace) });
    const a = shot(material), b = shot(lam);
    sphere.material = material;
    return [a, b];
})()
"""


def test_lighting_matches_threes_own_lambert(served, lambert_btfz):
    """The Lambert BTF (ρ = 0.5) under a sun and an ambient light against three.js's
    MeshLambertMaterial of albedo ρ in the same scene: the sun term (ρ/π E cos θ) and the
    uniform-sky term (ρ A / π, from the sky table of the BTF) both agree."""
    kind, url, browser = served
    if kind != "plain":
        pytest.skip("one host is enough for the lighting")
    pg = _open(browser, url, "?material=lambert")
    a, b = (np.array(x).reshape(96, 96, 4) for x in pg.evaluate(LAMBERT_VIEW % 0.5))
    on = b[..., 0] > 0.05                           # the sphere's pixels (the background is 0.0075 linear)
    assert on.sum() > 2000
    ba, bb = a[on][:, :3], b[on][:, :3]
    assert np.abs(ba - bb).max() < 0.02 * bb.max() + 1e-3, np.abs(ba - bb).max()
    assert abs(ba.mean() / bb.mean() - 1) < 0.01
    dark = on & (b[..., 0] < 0.5 * 0.7 / np.pi * 1.002)             # the side the sun does not reach
    assert dark.sum() > 50 and np.allclose(a[dark][:, :3], 0.5 * 0.7 / np.pi, rtol=0.03)
    assert not pg.errors
    pg.close()


def served_site_file(url, name) -> bytes:
    import urllib.request
    with urllib.request.urlopen(f"{url}/{name}", timeout=10) as r:
        return r.read()


def test_user_gltf_model_loads(served):
    kind, url, browser = served
    if kind != "range":
        pytest.skip("one host is enough")
    pg = _open(browser, url, "?material=lambert&model=model.glb")
    pg.wait_for_function("window.miBtf.scene.children.some((o) => o.isGroup || o.type === 'Group')", timeout=30000)
    n = pg.evaluate("(() => { let n = 0; window.miBtf.scene.traverse((o) => { if (o.isMesh && o.material.isBTFMaterial) n++; }); return n; })()")
    assert n >= 1
    st = pg.evaluate("window.miBtf.state")
    glb = served_site_file(url, "model.glb")
    assert st["model"] == {"received": len(glb), "total": len(glb)}, st["model"]   # counted in the bar
    assert "model " in pg.evaluate("document.getElementById('status').textContent")
    assert not pg.errors
    pg.close()


def test_readme_snippet_runs_on_its_own_page(served, site, tmp_path):
    """The README's 'BTF on your own three.js page' snippet, saved as a page of the site."""
    kind, url, browser = served
    if kind != "plain":
        pytest.skip("one host is enough")
    html = re.findall(r"```html\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert len(html) == 1
    (site / "own.html").write_text(html[0].replace("materials/cloth.btfz", "materials/cloth16.btfz"))
    pg = browser.new_page(viewport={"width": 320, "height": 240})
    errors = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(f"{url}/own.html")
    pg.wait_for_function("window.done === true", timeout=90000)
    pg.wait_for_timeout(300)
    import io
    from PIL import Image
    img = np.asarray(Image.open(io.BytesIO(pg.locator("canvas").screenshot())).convert("RGB"), float)
    lit = (img.max(axis=2) > 40).mean()
    assert 0.05 < lit < 0.9, lit                     # the knot is drawn, lit, and not everywhere
    assert not errors, errors
    pg.close()
    (site / "own.html").unlink()


class Relay(AppThread):
    """The site over HTTP with Range requests (or without: `ranges=False`), where the material
    file's answers can be cut: `drop(start, after)` makes the next request whose range starts at
    byte `start` send `after` bytes and drop the connection. `ranges` logs every (start, end,
    complete) it served."""

    def __init__(self, folder, ranges=True):
        self.folder, self.allow_ranges = Path(folder), ranges
        self.ranges, self.drops = [], {}
        self.fail_listing = 0                         # answer materials.json with 503 this many times
        super().__init__(static_app(folder, [("/materials/{name}", self.material),
                                             ("/materials.json", self.listing)]))

    async def listing(self, request):
        from aiohttp import web
        if self.fail_listing > 0:
            self.fail_listing -= 1
            return web.Response(status=503, text="busy")
        return web.FileResponse(self.folder / "materials.json")

    def drop(self, start, after=1000):
        self.drops[start] = after

    async def material(self, request):
        from aiohttp import web
        data = (self.folder / "materials" / request.match_info["name"]).read_bytes()
        rng = request.headers.get("Range") if self.allow_ranges else None
        a, b = 0, len(data)
        if rng:
            lo, hi = rng.split("=")[1].split("-")
            a, b = int(lo), min(int(hi) + 1, len(data))
        resp = web.StreamResponse(status=206 if rng else 200, headers={
            "Content-Length": str(b - a), "Last-Modified": "Mon, 14 Dec 2026 00:00:00 GMT",
            **({"Content-Range": f"bytes {a}-{b - 1}/{len(data)}", "Accept-Ranges": "bytes"} if rng else {})})
        await resp.prepare(request)
        if a in self.drops:
            import asyncio
            await resp.write(data[a:a + self.drops.pop(a)])
            await asyncio.sleep(0.5)                     # let the bytes arrive: a reset discards unread ones
            self.ranges.append((a, b, False))
            request.transport.abort()
            return resp
        await resp.write(data[a:b])
        self.ranges.append((a, b, True))
        return resp


PROBE = 16384                    #: BTFLoader.js: bytes of the first request


def _pieces(path):
    """Byte ranges (start, end) of the tables, R[k] and L[k] in a packed file, as the loader asks
    (version 2: the streams of docs/format.md §3.8, the tables first, as one span)."""
    from mi_btf.packed import read_header, read_packed
    p = read_packed(path)
    if p.version >= 2:
        tables = [r for n, rs in p.chunks.items() if n != "layers" for r in rs]
        lr = p.chunks["layers"]
        return ([(min(a for a, _ in tables), max(b for _, b in tables))]
                + [lr[2 * k + (n == "R")] for k in range(p.components + 1) for n in ("R", "L")])
    entries, meta, start = read_header(path)
    tables = [e["data_offsets"] for n, e in entries.items() if n not in ("L", "R")]
    c1 = entries["L"]["shape"][0]

    def comp(name, k):
        a, b = (o + start for o in entries[name]["data_offsets"])
        return a + (b - a) // c1 * k, a + (b - a) // c1 * (k + 1)
    return ([(min(t[0] for t in tables) + start, max(t[1] for t in tables) + start)]
            + [comp(n, k) for k in range(c1) for n in ("R", "L")])


def test_drop_then_resume_and_reload_from_cache(site, cloth_btfz, browser):
    """A connection dropped in the middle of L[3] is retried with backoff and resumes at that
    piece: every other piece crossed the wire once. A reload takes every piece from the Cache
    API and asks the network for the first 64 KiB at most (the browser's HTTP cache may hold it)."""
    relay = Relay(site)
    pieces = _pieces(site / "materials" / cloth_btfz.name)
    cut = pieces[1 + 2 * 3 + 1]                                     # L[3]
    relay.drop(cut[0])
    ctx = browser.new_context()
    try:
        if True:
            pg = ctx.new_page()
            pg.goto(f"{relay.url}/?material=cloth16")
            pg.wait_for_function("window.miBtf && (window.miBtf.state.done || window.miBtf.state.error)",
                                 timeout=90000)
            st = pg.evaluate("window.miBtf.state")
            assert st["done"] and st["error"] is None and st["reconnects"] >= 1, st
            served = [(a, b) for a, b, ok in relay.ranges if ok]
            assert (cut[0], cut[1], False) in relay.ranges
            for piece in pieces:
                assert served.count(piece) == 1, (piece, relay.ranges)   # once each, the cut one included
            assert st["wire"] == PROBE + sum(b - a for a, b in pieces), st      # the cut piece's part is lost
            relay.ranges.clear()
            pg.reload()
            pg.wait_for_function("window.miBtf && window.miBtf.state.done", timeout=90000)
            st = pg.evaluate("window.miBtf.state")
            assert [(a, b) for a, b, _ in relay.ranges] in ([], [(0, PROBE)]), relay.ranges   # the probe, or
            assert st["fromCache"] == sum(b - a for a, b in pieces) and st["wire"] == PROBE, st  # its HTTP cache
    finally:
        ctx.close()
        relay.stop()


def test_drop_without_range_support_reconnects(site, cloth_btfz, browser):
    """A host without Range requests, dropping the one GET mid-file: the loader reconnects, reads
    the file again and finishes (the components it had are not uploaded twice)."""
    relay = Relay(site, ranges=False)
    relay.drop(0, after=120_000)                                    # after the tables and some components
    pg = browser.new_page()
    try:
        if True:
            pg.goto(f"{relay.url}/?material=cloth16")
            pg.wait_for_function("window.miBtf && (window.miBtf.state.done || window.miBtf.state.error)",
                                 timeout=90000)
            st = pg.evaluate("window.miBtf.state")
            assert st["done"] and st["reconnects"] >= 1 and st["transport"] == "stream", (str(st), relay.ranges)
            assert [ok for *_, ok in relay.ranges] == [False, True]
    finally:
        pg.close()
        relay.stop()


DROP = """
(async () => {
    const files = [];
    for (const name of %r) {
        const bytes = await (await fetch(name)).arrayBuffer();
        files.push(new File([bytes], name.split("/").pop()));
    }
    const dt = new DataTransfer();
    for (const f of files) dt.items.add(f);
    window.dispatchEvent(new DragEvent("drop", { dataTransfer: dt, cancelable: true }));
})()
"""


def test_drag_and_drop_of_a_material_and_a_model(served):
    """A .btfz dropped on the page replaces the material (its title from its metadata), a .glb
    the model, which then wears the material."""
    kind, url, browser = served
    if kind != "range":
        pytest.skip("one host is enough")
    pg = _open(browser, url, "?material=cloth16")
    pg.evaluate(DROP % ["model.glb"])
    pg.wait_for_function("window.miBtf.scene.children.some((o) => o.isGroup || (o.type === 'Group'))", timeout=30000)
    pg.evaluate(DROP % ["materials/lambert.btfz"])
    pg.wait_for_function("window.miBtf.state.done && window.miBtf.state.title.startsWith('lambert')", timeout=60000)
    n = pg.evaluate("(() => { let n = 0; window.miBtf.scene.traverse((o) => { if (o.isMesh && o.material === "
                    "window.miBtf.material) n++; }); return n; })()")
    assert n >= 1
    assert pg.evaluate("window.miBtf.btf.meta.source.material") == "lambert"
    assert pg.evaluate("window.miBtf.state.transport") in ("range", "stream")
    assert not pg.errors, pg.errors
    pg.close()


def test_a_dropped_file_the_format_refuses_names_itself_and_the_field(served, site):
    """A dropped .btfz whose metadata the format refuses ('bits' 7) gets one error naming the
    file and the field (check.js, docs/format.md §3.7); the material and its title stay."""
    kind, url, browser = served
    if kind != "range":
        pytest.skip("one host is enough")
    data = (site / "materials" / "lambert.btfz").read_bytes()
    assert data.count(b'\\"bits\\": 16') == 1
    (site / "materials" / "bits7.btfz").write_bytes(data.replace(b'\\"bits\\": 16', b'\\"bits\\": 7 '))
    pg = _open(browser, url, "?material=cloth16")
    pg.evaluate("window.before = { material: window.miBtf.material, title: window.miBtf.state.title }")
    pg.evaluate(DROP % ["materials/bits7.btfz"])
    pg.wait_for_function("window.miBtf.state.error", timeout=30000)
    error = pg.evaluate("window.miBtf.state.error")
    assert error.startswith("bits7.btfz: metadata field 'bits' is 7, expected the integer 8 or 16"), error
    assert pg.evaluate("window.miBtf.material === window.before.material")
    assert pg.evaluate("window.miBtf.state.title === window.before.title && document.title.startsWith(window.before.title)")
    assert not pg.errors, pg.errors
    pg.close()


def test_browser_reader_answers_as_the_python_reader(served, tmp_path):
    """In Chromium, where JSON.parse shows a number's source text, the browser's reader
    (check.js through parsePacked) answers every packed regression of tests/test_fuzz.py and
    every mutated file whose metadata holds an integer written as 8.0 (seeds 0..399) as the
    Python reader does: refused naming the same field, or read to the same layers; the 8.0
    integers refused too (docs/format.md §3.7)."""
    import base64

    import fuzzing
    from test_fuzz import PACKED_CASES
    kind, url, browser = served
    if kind != "range":
        pytest.skip("one host is enough")
    cases = {f"regression_{i}.btfz": PACKED_CASES[c][0] for i, c in enumerate(sorted(PACKED_CASES))}
    answers = {}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        answers[name] = fuzzing.python_answer(tmp_path / name)
    integral = 0
    for r in ("packed", "packed2", "packed2w"):
        for seed in range(400):
            (tmp_path / "x.btfz").write_bytes(data := fuzzing.mutate(r, seed))
            answer = fuzzing.python_answer(tmp_path / "x.btfz")
            if fuzzing.INTEGRAL_FLOAT.search(answer[0] or ""):
                cases[f"{r}_{seed}.btfz"], answers[f"{r}_{seed}.btfz"] = data, answer
                integral += 1
    pg = _open(browser, url)
    web = pg.evaluate("""async (files) => {
        const { parsePacked } = await import("./packed.js");
        const out = {};
        for (const [name, b64] of Object.entries(files)) {
            const bytes = Uint8Array.from(atob(b64), (ch) => ch.charCodeAt(0));
            try {
                const p = await parsePacked(bytes.buffer, name);
                let sum = 0;
                for (const [l] of p.layers) for (let i = 0; i < l.length; ++i) sum += l[i];
                out[name] = { outcome: "accepted", layers: p.layers.length, sum };
            } catch (e) { out[name] = { outcome: e.constructor.name, message: String(e.message) }; }
        }
        return out;
    }""", {n: base64.b64encode(d).decode() for n, d in cases.items()})
    pg.close()
    assert integral >= 5
    for name, (error, layers) in answers.items():
        assert fuzzing.web_agrees(name, error, web[name], exact_integers=True), (name, error, web[name])
        if error is None:
            assert (web[name]["layers"], web[name]["sum"]) == layers, name


def test_site_viewer_is_bundled(site):
    """With npm's esbuild installed (package.json devDependencies), index.html loads one
    minified bundle instead of 2.4 MB of modules; the modules stay for pages of one's own."""
    assert 'src="./site.min.js"' in (site / "index.html").read_text()
    assert 100_000 < (site / "site.min.js").stat().st_size < 1_000_000
    assert (site / "BTFMaterial.js").is_file() and (site / "vendor/three/build/three.module.js").is_file()


def test_a_failing_material_list_is_retried(site, browser):
    """The page's own files (materials.json, a model) get the loader's retries: two 503 answers
    to materials.json, then the page loads as usual."""
    relay = Relay(site)
    relay.fail_listing = 2
    pg = browser.new_page()
    try:
        pg.goto(f"{relay.url}/?material=lambert")
        pg.wait_for_function("window.miBtf && (window.miBtf.state.done || window.miBtf.state.error)", timeout=90000)
        st = pg.evaluate("window.miBtf.state")
        assert st["done"] and st["error"] is None and st["reconnects"] == 2 and relay.fail_listing == 0, st
    finally:
        pg.close()
        relay.stop()


def test_serve_offers_the_site_over_its_websocket(cloth_btfz, browser):
    """`mi-btf serve` also serves the three.js viewer at /site/, which streams the material over
    the server's WebSocket (docs/streaming.md), every byte of the file once."""
    from conftest import ServerThread
    srv = ServerThread([cloth_btfz])
    pg = browser.new_page()
    errors = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    try:
        pg.goto(f"{srv.url}/site/")
        pg.wait_for_function("window.miBtf && (window.miBtf.state.done || window.miBtf.state.error)", timeout=90000)
        st = pg.evaluate("window.miBtf.state")
        size = cloth_btfz.stat().st_size
        assert st["done"] and st["transport"] == "websocket" and st["received"] == size, st
        assert st["components"] == read_packed(cloth_btfz).meta["components"] + 1
        assert not errors, errors
        import urllib.error
        import urllib.request
        for bad in ("/site/..%2F..%2F..%2Fetc%2Fpasswd", "/site/%2Fetc%2Fpasswd", "/site/vendor"):
            with pytest.raises(urllib.error.HTTPError) as e:          # only the site's own files
                urllib.request.urlopen(srv.url + bad, timeout=10)
            assert (e.value.code, e.value.read()) == (404, b"not a file of the site"), bad
    finally:
        pg.close()
        srv.stop()


@pytest.fixture(scope="module")
def big_site(tmp_path_factory):
    """A 64² file at the default settings (a low-rank BTF plus noise: about 1.09 MB, below the
    seed configuration's 1.41 MB, so its 5 % leave fewer bytes for the header, the tables and
    the preview), in a site of its own."""
    from compress import compress_file
    from mi_btf.cli import main
    from mi_btf.synth.lowrank import lowrank_raw
    root = tmp_path_factory.mktemp("big")
    lowrank_raw(root / "big.raw", res=64, rank=8, noise=0.01)
    compress_file(root / "big.raw", root / "big.btfz", progress=False)
    assert 1.0e6 < (root / "big.btfz").stat().st_size < 1411954
    assert main(["site", str(root / "site"), str(root / "big.btfz")]) == 0
    return root / "big.btfz", root / "site"


@pytest.mark.parametrize("transport", ["range", "stream", "websocket"])
def test_first_preview_within_five_percent(big_site, browser, transport):
    """docs/streaming.md: a version-2 file draws its first preview (the coarse mean layer)
    before 5 % of its bytes have crossed the wire, over every transport, at 500 kbit/s.

    The count is of the bytes in hand when the preview was decoded, so a renderer stalled by a
    busy machine reads more of them at once (one CI run on 2 cores: 97 kB, against 23 kB when
    quiet, over a streaming GET at 2 Mbit/s); at 500 kbit/s the same stall adds a quarter of
    that. Once the preview is in, the link is unthrottled for the rest of the file."""
    from conftest import ServerThread
    btfz, site = big_site
    srv = (ServerThread([btfz]) if transport == "websocket"
           else RangeServer(site) if transport == "range" else PlainServer(site))
    ctx, pg, throttle = throttled_page(browser, 5e5)
    try:
        pg.goto(f"{srv.url}/site/" if transport == "websocket" else f"{srv.url}/")
        pg.wait_for_function("window.miBtf && window.miBtf.state.firstFrameBytes !== null", timeout=90000)
        st = pg.evaluate("window.miBtf.state")
        size = btfz.stat().st_size
        assert st["transport"] == transport and st["error"] is None, st
        assert st["firstFrameBytes"] <= 0.05 * size, (st["firstFrameBytes"], size)
        assert not st["done"]                              # the preview came long before the file
        throttle(-1, 0)
        pg.wait_for_function("window.miBtf.state.done", timeout=90000)
        assert pg.evaluate("window.miBtf.state.received") == size
    finally:
        ctx.close()
        srv.stop()


class TCPRelay:
    """A TCP relay in front of `port` that cuts the first connection whose request is the
    WebSocket upgrade of /ws once `limit` bytes have gone from the server to the client."""

    def __init__(self, port, limit):
        import threading
        self.target, self.limit, self.cut, self.log = port, limit, False, []
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        import threading
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._pair, args=(c,), daemon=True).start()

    def _pair(self, c):
        import threading
        s = socket.create_connection(("127.0.0.1", self.target))
        first = c.recv(65536)
        self.log.append(first[:40])
        ws = first.startswith(b"GET /ws") and not self.cut
        if ws:
            self.cut = True
        s.sendall(first)

        def up():
            try:
                while (data := c.recv(65536)):
                    s.sendall(data)
            except OSError:
                pass
        threading.Thread(target=up, daemon=True).start()
        sent = 0
        try:
            while (data := s.recv(8192)):
                if ws and sent + len(data) > self.limit:
                    c.sendall(data[:self.limit - sent])
                    break                                   # the drop, mid-frame
                c.sendall(data)
                sent += len(data)
        except OSError:
            pass
        for x in (c, s):
            try:
                x.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            x.close()

    def stop(self):
        self.sock.close()


def test_websocket_drop_resumes_without_resending(cloth_btfz, browser, monkeypatch):
    """docs/streaming.md: the site over `mi-btf serve`'s WebSocket, its connection cut in the
    middle of the stream: the loader reconnects and asks for the components it lacks (from =
    those it has, no tables); the server sends each component once, apart from the one cut."""
    from conftest import ServerThread
    import mi_btf.server as server
    calls = []
    real = server.stream

    async def recording(send, m, first, last, tables):
        calls.append((first, last, tables))
        return await real(send, m, first, last, tables)
    monkeypatch.setattr(server, "stream", recording)
    srv = ServerThread([cloth_btfz])
    size = cloth_btfz.stat().st_size
    relay = TCPRelay(srv.port, limit=size // 2)
    pg = browser.new_page()
    try:
        pg.goto(f"{relay.url}/site/")
        pg.wait_for_function("window.miBtf && (window.miBtf.state.done || window.miBtf.state.error)", timeout=90000)
        st = pg.evaluate("window.miBtf.state")
        c = read_packed(cloth_btfz).components
        assert relay.cut and len(calls) == 2, (calls, relay.log)
        assert st["done"] and st["error"] is None and st["reconnects"] >= 1, st
        (f0, l0, t0), (f1, l1, t1) = calls
        assert (f0, l0, t0) == (0, c, True) and l1 == c and t1 is False and 1 <= f1 <= c, calls
        # every byte of the file counted once; the wire: the cut connection's half, then the rest
        assert st["received"] == size, st
        assert st["wire"] < 1.5 * size, st
    finally:
        pg.close()
        relay.stop()
        srv.stop()


VIEWER_PLANE = """
(async ([n, tiling, light, E]) => {
    const THREE = await import("three");
    const { BTFMaterial } = await import("./BTFMaterial.js");
    const { renderFloat, btf } = window.miBtf;
    const scene = new THREE.Scene();
    const plane = new THREE.Mesh(new THREE.PlaneGeometry(2, 2), new BTFMaterial({ btf, tiling: [tiling, tiling] }));
    const sun = new THREE.DirectionalLight(0xffffff, E);
    sun.position.set(...light);                  // towards the light, as Mitsuba's -direction
    scene.add(plane, sun);
    const camera = new THREE.OrthographicCamera(-1, 1, 1, -1, 0.1, 10);
    camera.position.set(0, 0, 5);
    camera.lookAt(0, 0, 0);
    return Array.from(renderFloat(scene, camera, n, n));
})
"""


def test_viewer_matches_a_mitsuba_render(served, cloth_btfz, variant):
    """The viewer's image of a BTF plane (orthographic camera from above, a sun, tiling 2)
    against Mitsuba's render of the same scene with the `btf` BSDF (a rectangle, a
    directional emitter of the same irradiance, an orthographic sensor), pixel by pixel. The
    viewer renders at 4 × 4 samples per pixel (box-averaged), Mitsuba at 256; both average
    the pixel's footprint of the texture. (It found BTFMaterial taking an orthographic
    camera's view direction as a perspective one's.)"""
    kind, url, browser = served
    if kind != "range":
        pytest.skip("one host is enough")
    import mitsuba as mi
    import mi_btf
    mi_btf.register()
    n, sub, tiling, E = 32, 4, 2.0, 1.5
    light = np.array([0.5, -0.3, 0.8])
    pg = _open(browser, url, "?material=cloth16")
    vals = np.asarray(pg.evaluate(VIEWER_PLANE + f"([{n * sub}, {tiling}, {light.tolist()}, {E}])"), np.float32)
    img = vals.reshape(n * sub, n * sub, 4)[::-1, :, :3]                 # row 0 at the top, as Mitsuba
    viewer = img.reshape(n, sub, n, sub, 3).mean(axis=(1, 3))
    pg.close()
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "orthographic", "to_world": T().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": n, "height": n, "rfilter": {"type": "box"},
                            "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": 256}},
        "plane": {"type": "rectangle",
                  "bsdf": {"type": "btf", "filename": str(cloth_btfz), "to_uv": T().scale([tiling, tiling, 1])}},
        "sun": {"type": "directional", "direction": (-light).tolist(), "irradiance": {"type": "rgb", "value": E}},
    })
    ref = np.asarray(mi.render(scene), np.float32)[..., :3]
    diff = viewer - ref
    rel = np.sqrt(np.mean(diff ** 2)) / np.sqrt(np.mean(ref ** 2))
    # measured: 0.5 % relative RMSE, largest pixel difference 1.4 % of the peak (with the view
    # direction of a perspective camera on this orthographic one: 8 %)
    assert ref.mean() > 0.02 and rel < 0.015, (rel, ref.mean(), viewer.mean())
    assert np.abs(diff).max() < 0.04 * ref.max(), (np.abs(diff).max(), ref.max())


def test_browser_inflate_refuses_streams_beyond_their_tensor(served):
    """packed.js inflates a version-2 stream chunk by chunk into its tensor's size: a stream
    that inflates to more (a 1 MiB bomb for a 1 000-byte tensor) or to fewer bytes is an
    error, before anything larger than the tensor is allocated."""
    kind, url, browser = served
    if kind != "range":
        pytest.skip("one host is enough")
    pg = _open(browser, url)
    res = pg.evaluate("""(async () => {
        const { inflate } = await import("./packed.js");
        const z = async (n) => new Uint8Array(await new Response(new Blob([new Uint8Array(n).fill(7)]).stream()
            .pipeThrough(new CompressionStream("deflate"))).arrayBuffer());
        const big = await z(1 << 20), ok = await z(1000), out = [];
        for (const [b, e] of [[big, 1000], [ok, 1000], [ok, 2000]]) {
            try { const r = await inflate(b, e); out.push([r.byteLength, r[999]]); } catch (err) { out.push(String(err.message)); }
        }
        return out;
    })()""")
    pg.close()
    assert "more than the 1000 bytes" in res[0], res
    assert res[1] == [1000, 7], res
    assert "inflates to 1000 bytes, its tensor has 2000" in res[2], res


def test_browser_wavelet_layers_equal_numpy(served):
    """packed.js reads a layer stored as 5/3 coefficients (coded by mi_btf.packed, odd sizes,
    8- and 16-bit) back to exactly the integers numpy started from, and refuses a coefficient
    beyond the guard and coefficients whose inverse leaves 0 … 2^bits − 1 (docs/format.md §3.8)."""
    import base64
    import zlib

    from mi_btf import packed, wavelet
    kind, url, browser = served
    if kind != "range":
        pytest.skip("one host is enough")
    rng = np.random.default_rng(8)
    y, x = np.mgrid[0:7, 0:9]
    cases = []
    for bits, levels in ((8, 3), (16, 2), (8, 8)):
        top = (1 << bits) - 1
        q = np.stack([np.rint(top * (0.3 + 0.05 * x + 0.04 * y)).clip(0, top), rng.integers(0, top + 1, (7, 9))])
        q = q.astype(np.uint8 if bits == 8 else np.uint16)
        c = wavelet.forward(q, levels)
        guard, low = c.copy(), c.copy()
        guard[1, 6, 8] = 1 << (bits + wavelet.GUARD_BITS)
        low[0, 0, 0] -= 3 * top
        streams = [packed.layer_stream(q, levels)] + [wavelet.zigzag(a, wavelet.coded_dtype(bits)) for a in (guard, low)]
        coded = [base64.b64encode(zlib.compress(packed.shuffle(s))).decode() for s in streams]
        cases.append({"bits": bits, "levels": levels, "streams": coded, "want": q.ravel().tolist()})
    pg = _open(browser, url)
    res = pg.evaluate("""async (cases) => {
        const { v2Component } = await import("./packed.js");
        const b64 = (s) => Uint8Array.from(atob(s), (ch) => ch.charCodeAt(0));
        const r = await new Response(new Blob([new Uint8Array(3 * 3 * 3)]).stream()
            .pipeThrough(new CompressionStream("deflate"))).arrayBuffer();
        const out = [];
        for (const c of cases) {
            const meta = { views: 3, lights: 3, subsets: 2, height: 7, width: 9, bits: c.bits,
                           coding: { wavelet: [0, c.levels] } };
            const got = [];
            for (const s of c.streams) {
                try { const [l] = await v2Component(meta, 1, b64(s), new Uint8Array(r), new Float32Array(12));
                      got.push([l.constructor.name, Array.from(l)]); }
                catch (err) { got.push(String(err.message)); }
            }
            out.push(got);
        }
        return out;
    }""", cases)
    pg.close()
    for case, (ok, guard, low) in zip(cases, res):
        assert ok[0] == ("Uint8Array" if case["bits"] == 8 else "Uint16Array") and ok[1] == case["want"], case["bits"]
        assert f"beyond ±2^{case['bits'] + 4}" in guard, guard
        assert f"values outside 0 .. {(1 << case['bits']) - 1}" in low, low
