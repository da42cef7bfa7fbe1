import re

import numpy as np
import pytest

from mi_btf import raw as rawm
from mi_btf import sampling


# The slowest files first (as measured in CI, slowest first), so that no long file starts when
# the others are done: pytest-xdist hands out whole files in collection order (run.sh: --dist
# loadfile --no-loadscope-reorder); the other files follow in their own order.
SLOW_FIRST = ("test_rate.py", "test_site.py", "test_dask.py", "test_sampling.py", "test_drdecode.py",
              "test_docs.py", "test_store.py", "test_formats.py", "test_fuzz.py", "test_dfmf_direct.py",
              "test_parallax.py", "test_packed.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))      # stable: a file's own order kept


def exactly(text: str) -> str:
    """The regex of `text` and nothing else (for ``pytest.raises(match=...)``)."""
    return "^" + re.escape(text) + "$"


def file_then(path, pattern: str, field: str = "") -> str:
    """The regex of a refusal that names `path` first, then (after an optional `field` prefix)
    matches `pattern`."""
    return rf"^{re.escape(str(path))}: {field}{pattern}"


def low_rank_values(rank: int, views: int, lights: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    """(V, Lt, H, W, 3) float32 BTF of exact rank `rank + 1` in the per-texel arrangement."""
    rng = np.random.default_rng(seed)
    u = rng.random((rank + 1, h * w))
    r = rng.random((rank + 1, views, lights, 3)) / (rank + 1)
    return np.einsum("kx,kvlc->vlxc", u, r).reshape(views, lights, h, w, 3).astype(np.float32)


@pytest.fixture(scope="session")
def ubo():
    return sampling.directions("ubo2003")


@pytest.fixture(scope="session")
def low_rank_raw(tmp_path_factory, ubo):
    path = tmp_path_factory.mktemp("raw") / "lowrank.raw"
    rawm.write_raw(path, low_rank_values(3, 81, 81, 12, 10), ubo, ubo, meta={"source": {"kind": "test"}})
    return path


@pytest.fixture(scope="session")
def variant():
    from mi_btf.env import set_variant
    return set_variant()


@pytest.fixture(scope="session")
def cloth_raw(tmp_path_factory, variant):
    """The cloth sample material at 16² texels, 81 x 81 directions (about 3 s)."""
    from mi_btf.synth.render import synth_raw
    path = tmp_path_factory.mktemp("synth") / "cloth16.raw"
    synth_raw("cloth", path, res=16, spp=4, seed=1, mesh_res=64, progress=False)
    return path


def packed_cloth(tmp_path_factory, cloth_raw, name: str, **options):
    """cloth_raw compressed into a fresh folder as NAME.btfz (the stem names the material on
    the test servers): subsets of 3 views, C = 8, 8-bit, the rest as `options` say."""
    from compress import compress_file
    path = tmp_path_factory.mktemp(name) / f"{name}.btfz"
    compress_file(cloth_raw, path, **{"subset_size": 3, "components": 8, "bits": 8, "progress": False, **options})
    return path


@pytest.fixture(scope="session")
def cloth_btfz(tmp_path_factory, cloth_raw):
    """cloth_raw compressed with the defaults (subsets of 3 views, C = 8, 8-bit, the estimated
    parallax height)."""
    return packed_cloth(tmp_path_factory, cloth_raw, "cloth16")


def height_map(h: int, w: int) -> np.ndarray:
    """(H, W) float32 test height (tile widths): 0.03 ± 0.02, varying along both axes, so that
    a decoder's bilinear lookup of the map and its wrap-around matter."""
    y, x = np.mgrid[0:h, 0:w]
    return (0.03 + 0.02 * np.sin(2 * np.pi * x / w) * np.cos(2 * np.pi * (y + 0.5) / h)).astype(np.float32)


@pytest.fixture(scope="session")
def cloth_flat(tmp_path_factory, cloth_raw):
    """cloth_raw compressed as cloth_btfz but without a parallax height (§3.9)."""
    return packed_cloth(tmp_path_factory, cloth_raw, "cloth16_flat", parallax=False)


@pytest.fixture(scope="session")
def cloth_parallax(tmp_path_factory, cloth_raw):
    """cloth_raw compressed as cloth_btfz with the varying :func:`height_map` stored (§3.9)."""
    return packed_cloth(tmp_path_factory, cloth_raw, "cloth16_parallax", parallax=height_map(16, 16))


def random_queries(n: int, seed: int = 0, grazing: float = 0.05):
    """uv (n, 2) in [-1, 2)², and view / light (n, 3) upper-hemisphere unit vectors."""
    rng = np.random.default_rng(seed)

    def dirs():
        d = rng.normal(size=(n, 3))
        d[:, 2] = np.abs(d[:, 2]) + grazing
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    return rng.random((n, 2)) * 3 - 1, dirs(), dirs()


def local_si(wi, uv):
    """A surface interaction with local incident directions `wi` (n, 3) at `uv` (n, 2),
    float32, in the identity shading frame."""
    import drjit as dr
    import mitsuba as mi
    si = dr.zeros(mi.SurfaceInteraction3f, len(uv))
    si.wi = mi.Vector3f(*np.asarray(wi, np.float32).T)
    si.uv = mi.Point2f(*np.asarray(uv, np.float32).T)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    return si


def mi_eval_dr(bsdf, uv, wi, wo):
    """bsdf.eval at local directions (float32 queries), as a Dr.Jit Color3f."""
    import mitsuba as mi
    return bsdf.eval(mi.BSDFContext(), local_si(wi, uv), mi.Vector3f(*np.asarray(wo, np.float32).T))


def mi_eval(bsdf, uv, wi, wo):
    """(n, 3) numpy: bsdf.eval at local directions (float32 queries)."""
    return np.asarray(mi_eval_dr(bsdf, uv, wi, wo).numpy()).T


class AppThread:
    """An aiohttp application on 127.0.0.1:<free port>, served from a background thread."""

    def __init__(self, app):
        import asyncio
        import socket
        import threading
        from aiohttp import web
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.loop = asyncio.new_event_loop()
        started = threading.Event()

        def run():
            asyncio.set_event_loop(self.loop)
            self.runner = web.AppRunner(app)
            self.loop.run_until_complete(self.runner.setup())
            self.loop.run_until_complete(web.TCPSite(self.runner, "127.0.0.1", self.port).start())
            started.set()
            self.loop.run_forever()

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        started.wait(30)

    def stop(self):
        import asyncio
        asyncio.run_coroutine_threadsafe(self.runner.cleanup(), self.loop).result(30)
        self.loop.call_soon_threadsafe(self.loop.stop)


def static_app(folder, routes=()):
    """aiohttp's static files of `folder` (they answer Range requests with 206), / its index.html,
    and `routes` (path, handler) before them."""
    from pathlib import Path
    from aiohttp import web
    app = web.Application()

    async def index(request):
        return web.FileResponse(Path(folder) / "index.html")
    for path, handler in routes:
        app.router.add_get(path, handler)
    app.router.add_get("/", index)
    app.router.add_static("/", str(folder))
    return app


class ServerThread(AppThread):
    """The mi-btf app (`mi-btf serve` of `paths`) in a background thread."""

    def __init__(self, paths, deflate=True):
        from mi_btf.server import make_app
        super().__init__(make_app(paths, deflate))


def f32_image(b64, h, w):
    """(h, w, 3) float32 of a base64 RGBA float32 image read back from a page."""
    import base64
    return np.frombuffer(base64.b64decode(b64), np.float32).reshape(h, w, 4)[..., :3]


def probe_random_pairs(page, w: int, h: int, seed: int, tiling: float = 2.3):
    """A page's ``window.miBtf.probePairs`` at w·h random (view, light) pairs (upper hemisphere,
    z >= 0.02 before normalising), pixel (x, y) at uv = ((x, y) + 0.5) / (w, h) · tiling.
    Returns the probed values (w·h, 3), uv, view and light."""
    rng = np.random.default_rng(seed)

    def dirs(n):
        d = rng.normal(size=(n, 3))
        d[:, 2] = np.abs(d[:, 2]) + 0.02
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    view, light = dirs(w * h), dirs(w * h)
    y, x = np.mgrid[0:h, 0:w]
    uv = np.stack([(x.ravel() + 0.5) / w, (y.ravel() + 0.5) / h], 1) * tiling
    flat = np.concatenate([view, light]).ravel().tolist()
    got = f32_image(page.evaluate(f"window.miBtf.probePairs({w}, {h}, {flat}, [{tiling}, {tiling}])"), h, w)
    return got.reshape(-1, 3), uv, view, light


def throttled_page(browser, bits_per_s: float = 2e6, latency_ms: float = 20):
    """(context, page, throttle) of a fresh 640 × 480 browser context whose network is
    throttled to `bits_per_s` both ways with `latency_ms` (CDP Network.emulateNetworkConditions);
    throttle(bits_per_s, latency_ms) sets new conditions on it (bits_per_s = -1: none)."""
    ctx = browser.new_context(viewport={"width": 640, "height": 480})
    page = ctx.new_page()
    cdp = ctx.new_cdp_session(page)
    cdp.send("Network.enable")

    def throttle(bits, latency=latency_ms):
        rate = bits / 8 if bits > 0 else -1
        cdp.send("Network.emulateNetworkConditions", {"offline": False, "latency": latency,
                                                      "downloadThroughput": rate, "uploadThroughput": rate})

    throttle(bits_per_s)
    return ctx, page, throttle


def launch_chromium(playwright):
    """Debian's chromium, WebGL2 on SwiftShader (never --disable-software-rasterizer)."""
    return playwright.chromium.launch(executable_path="/usr/bin/chromium",
                                      args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                                            "--ignore-gpu-blocklist"])


@pytest.fixture
def finished_bars(monkeypatch):
    """[(desc, n, total)] of every tqdm bar made during the test, as it closes (n counts only
    where the bar is shown). Bars of earlier tests that the garbage collector closes now are
    left out."""
    import tqdm
    seen, real_init, real_close = [], tqdm.tqdm.__init__, tqdm.tqdm.close

    def init(self, *a, **kw):
        real_init(self, *a, **kw)
        self._watched = True

    def close(self):
        if getattr(self, "_watched", False):
            self._watched = False
            seen.append((getattr(self, "desc", None), self.n, self.total))      # a disabled bar has no desc
        real_close(self)
    monkeypatch.setattr(tqdm.tqdm, "__init__", init)
    monkeypatch.setattr(tqdm.tqdm, "close", close)
    return seen
