"""The stream server: byte-exact streams to many clients, hostile clients, only named files."""
import asyncio
import json
import struct

import pytest

aiohttp = pytest.importorskip("aiohttp")
from aiohttp.test_utils import TestClient, TestServer  # noqa: E402

from mi_btf.packed import read_packed  # noqa: E402
from mi_btf.server import load_material, make_app  # noqa: E402


def run(coro):
    return asyncio.new_event_loop().run_until_complete(coro)


async def _client(app):
    c = TestClient(TestServer(app))
    await c.start_server()
    return c


async def receive_all(ws):
    """(header, tables bytes, {k: layer bytes} in arrival order, done) of one stream."""
    header, tables, layers = None, None, {}
    async for msg in ws:
        if msg.type == aiohttp.WSMsgType.TEXT:
            m = json.loads(msg.data)
            if m["op"] == "header":
                header = m
            elif m["op"] == "done":
                return header, tables, layers, m
            elif m["op"] == "error":
                return m, None, None, None
        else:
            tag, k = msg.data[:4], struct.unpack("<I", msg.data[4:8])[0]
            if tag == b"TABL":
                assert k == 0, k                                # streaming.md: index 0 for TABL
                tables = msg.data[8:]
            else:
                layers[k] = msg.data[8:]
    return header, tables, layers, None


def as_stored(p, blob: bytes) -> bytes:
    """A tensor's bytes as a frame carries them, as the file defines them: a version-2 stream
    inflated (zlib, independently of the reader)."""
    import zlib
    return zlib.decompress(blob) if p.version >= 2 else blob


def planes(p, arr) -> bytes:
    """The bytes of `arr` in the file: little-endian; version 2 by byte plane (format.md §3.8)."""
    import numpy as np
    b = np.ascontiguousarray(arr).tobytes()
    n = np.asarray(arr).dtype.itemsize if p.version >= 2 else 1
    return b"".join(b[j::n] for j in range(n))


def r_bytes(p, k) -> bytes:
    """R[k] as the file stores it (version 2: its stream, read from the file's bytes)."""
    import numpy as np
    if p.version >= 2:
        b, e = p.chunks["layers"][2 * k + 1]
        return p.path.read_bytes()[b:e]
    return np.ascontiguousarray(p.R[k]).tobytes()


def packed_dtype(arr) -> str:
    import numpy as np
    return {"uint8": "U8", "uint16": "U16", "int32": "I32", "float16": "F16", "float32": "F32"}[np.asarray(arr).dtype.name]


def expected(path):
    m = load_material(path)
    data = path.read_bytes()
    return b"".join(data[b:e] for b, e in m.small), [b"".join(data[b:e] for b, e in r) for r in m.layers]


def test_twenty_clients_get_the_file_ranges(cloth_btfz):
    tables_ref, layers_ref = expected(cloth_btfz)

    async def main():
        c = await _client(make_app([cloth_btfz]))
        try:
            async def one():
                async with c.ws_connect("/ws") as ws:
                    await ws.send_str(json.dumps({"op": "open", "material": cloth_btfz.stem}))
                    return await receive_all(ws)
            return await asyncio.gather(*[one() for _ in range(20)])
        finally:
            await c.close()

    results = run(main())
    for header, tables, layers, done in results:
        assert header["components"] == len(layers_ref) - 1
        assert tables == tables_ref
        assert list(layers.items()) == list(enumerate(layers_ref))      # in order, k = 0 .. C
        assert done["bytes"] == len(tables_ref) + sum(map(len, layers_ref))
    # the header's tensor table describes the blob exactly; layer frames are L[k] then R[k]
    p = read_packed(cloth_btfz)
    t = header["tensors"]["L_range"]
    assert as_stored(p, tables[t["offset"]:t["offset"] + t["bytes"]]) == planes(p, p.L_range)
    for k, data in layers.items():
        lk = header["L_bytes"][k]
        assert as_stored(p, data[:lk]) == planes(p, p.L[k]) and data[lk:] == r_bytes(p, k), k


def test_resume_a_component_range(cloth_btfz):
    _, layers_ref = expected(cloth_btfz)

    async def main():
        c = await _client(make_app([cloth_btfz]))
        try:
            async with c.ws_connect("/ws") as ws:
                await ws.send_str(json.dumps({"op": "open", "material": cloth_btfz.stem, "from": 3, "to": 5}))
                return await receive_all(ws)
        finally:
            await c.close()

    header, tables, layers, done = run(main())
    assert tables is None and list(layers) == [3, 4, 5]                  # in order
    assert all(layers[k] == layers_ref[k] for k in layers)


def test_hostile_clients_do_not_disturb_others(cloth_btfz):
    tables_ref, layers_ref = expected(cloth_btfz)

    async def main():
        c = await _client(make_app([cloth_btfz]))
        try:
            async def vanisher():
                ws = await c.ws_connect("/ws")
                await ws.send_str(json.dumps({"op": "open", "material": cloth_btfz.stem}))
                await ws.receive()
                await ws.close()                                  # gone mid-stream

            async def garbage():
                async with c.ws_connect("/ws") as ws:
                    replies = []
                    for junk in ("{not json", json.dumps({"op": "open", "material": "../../etc/passwd"}),
                                 json.dumps({"op": "open", "material": cloth_btfz.stem, "from": 7, "to": 2}),
                                 json.dumps([1, 2]), "x" * 3000, "[" * 1500 + "]" * 1500):
                        await ws.send_str(junk)
                        replies.append(json.loads((await ws.receive()).data))
                    await ws.send_bytes(b"\x00\x01garbage")
                    replies.append(json.loads((await ws.receive()).data))
                    # still usable afterwards
                    await ws.send_str(json.dumps({"op": "open", "material": cloth_btfz.stem, "from": 1, "to": 1}))
                    rest = await receive_all(ws)
                    return replies, rest

            async def good():
                async with c.ws_connect("/ws") as ws:
                    await ws.send_str(json.dumps({"op": "open", "material": cloth_btfz.stem}))
                    return await receive_all(ws)

            out = await asyncio.gather(vanisher(), garbage(), good(), vanisher(), good())
            return out
        finally:
            await c.close()

    _, (replies, rest), g1, _, g2 = run(main())
    assert all(r["op"] == "error" for r in replies)
    assert "unknown material '../../etc/passwd'" in replies[1]["message"]
    assert "0 <= from <= to" in replies[2]["message"]
    assert "nests deeper than 32" in replies[5]["message"]          # 3 KB nested 1500 deep: a reply
    assert rest[2] == {1: layers_ref[1]}
    for header, tables, layers, done in (g1, g2):
        assert tables == tables_ref and list(layers.items()) == list(enumerate(layers_ref))


async def _raw_ws(host, port):
    """A WebSocket client that does the handshake and then never reads (a tiny receive
    buffer, so the server's sends block at once), as a stalled browser tab would."""
    import base64
    import os
    import socket
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.setblocking(False)
    await asyncio.get_running_loop().sock_connect(sock, (host, port))
    reader, writer = await asyncio.open_connection(sock=sock)
    key = base64.b64encode(os.urandom(16)).decode()
    writer.write((f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    await writer.drain()
    head = await reader.readuntil(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 101"), head
    return reader, writer


async def _server_frames(reader, seconds: float) -> tuple[list[int], bool]:
    """The opcodes of the (unmasked, RFC 6455 5.2) frames the server sends within `seconds`,
    and whether it closed the connection by then."""
    ops = []
    try:
        while True:
            head = await asyncio.wait_for(reader.readexactly(2), seconds)
            n = head[1] & 0x7F
            if n >= 126:
                n = int.from_bytes(await reader.readexactly(2 if n == 126 else 8), "big")
            await reader.readexactly(n)
            ops.append(head[0] & 0x0F)
    except asyncio.IncompleteReadError:
        return ops, True
    except asyncio.TimeoutError:
        return ops, False


def _client_frame(payload: bytes) -> bytes:
    """One masked text frame (RFC 6455 5.2; clients must mask)."""
    import os
    mask = os.urandom(4)
    n = len(payload)
    head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n))
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def test_stalled_client_is_dropped(cloth_btfz, caplog):
    """A client that never reads: the server's bounded send times out and drops it (the
    server says so), while another client streams normally."""
    import logging
    caplog.set_level(logging.INFO, logger="mi_btf.server")
    tables_ref, layers_ref = expected(cloth_btfz)

    async def main():
        c = await _client(make_app([cloth_btfz], send_timeout=0.5))
        try:
            _, stalled = await _raw_ws(c.server.host, c.server.port)
            for _ in range(64):                                  # far more than the socket buffers hold
                stalled.write(_client_frame(json.dumps({"op": "open", "material": cloth_btfz.stem}).encode()))
            await stalled.drain()
            async with c.ws_connect("/ws") as ws:
                await ws.send_str(json.dumps({"op": "open", "material": cloth_btfz.stem}))
                res = await receive_all(ws)
            for _ in range(40):                                 # the drop: within 0.5 s + slack
                if any(r.getMessage() == "dropping a client: TimeoutError" for r in caplog.records):
                    break
                await asyncio.sleep(0.1)
            stalled.close()
            return res
        finally:
            await c.close()

    header, tables, layers, done = run(main())
    assert tables == tables_ref and list(layers.items()) == list(enumerate(layers_ref))
    assert any(r.getMessage() == "dropping a client: TimeoutError" for r in caplog.records)


def test_silent_client_is_pinged_then_closed_while_an_answering_one_streams(cloth_btfz):
    """The heartbeat: a client that answers no ping (a raw socket) gets one and is closed within
    1.5 heartbeats and a little slack; a client that answers (aiohttp's autoping, as browsers do)
    outlives many heartbeats and streams in full."""
    tables_ref, layers_ref = expected(cloth_btfz)

    async def main():
        c = await _client(make_app([cloth_btfz], heartbeat=0.4))
        try:
            reader, writer = await _raw_ws(c.server.host, c.server.port)
            async with c.ws_connect("/ws") as ws:
                silent = asyncio.create_task(_server_frames(reader, 3.0))
                try:                                            # idle, answering pings as it waits
                    idle = await asyncio.wait_for(ws.receive(), 2.5)
                except asyncio.TimeoutError:
                    idle = None
                silent = await silent
                writer.close()
                await ws.send_str(json.dumps({"op": "open", "material": cloth_btfz.stem}))
                return idle, silent, await receive_all(ws)
        finally:
            await c.close()

    idle, (ops, closed), (header, tables, layers, done) = run(main())
    assert idle is None and closed and ops[:1] == [0x9], ops                     # a ping first, then the close
    assert tables == tables_ref and list(layers.items()) == list(enumerate(layers_ref)) and done


def test_the_documented_timeouts_are_the_servers():
    """streaming.md's numbers are the ones the server runs with."""
    from pathlib import Path
    from mi_btf.server import HEARTBEAT, SEND_TIMEOUT
    text = " ".join((Path(__file__).parent.parent / "docs" / "streaming.md").read_text().split())
    assert f"every frame must leave within {SEND_TIMEOUT:g} s" in text
    assert f"Every {HEARTBEAT:g} s the server pings each socket" in text


def test_root_serves_the_classic_viewer_where_the_site_cannot_be_built(cloth_btfz, monkeypatch, caplog):
    """Without three.js, / is the classic viewer itself (not a redirect to a /site/ that
    cannot be built), and /site/ answers 404 saying why."""
    import mi_btf.site

    def no_three(explicit=None):
        raise OSError("three.js is not installed at /nowhere")
    monkeypatch.setattr(mi_btf.site, "find_three", no_three)

    async def main():
        c = await _client(make_app([cloth_btfz]))
        try:
            out = {}
            for url in ("/", "/site/", "/classic"):
                r = await c.get(url, allow_redirects=False)
                out[url] = (r.status, await r.text())
            return out
        finally:
            await c.close()

    out = run(main())
    assert out["/"] == out["/classic"] and out["/"][0] == 200 and "viewer.js" in out["/"][1]
    assert out["/site/"] == (404, "no three.js viewer here: three.js is not installed at /nowhere")
    assert any(r.getMessage() == "no /site/: three.js is not installed at /nowhere" for r in caplog.records)


def test_http_serves_only_what_it_was_given(cloth_btfz):
    async def main():
        c = await _client(make_app([cloth_btfz]))
        try:
            out = {}
            for url in ("/", "/classic", "/web/viewer.js", "/web/btf.frag.glsl", "/web/..%2F..%2Fpacked.py",
                        "/web/../server.py", "/btf/" + cloth_btfz.stem, "/btf/..%2Fcloth16", "/meshes/sphere.glb",
                        "/meshes/../x.glb", "/meshes/cube.glb", "/materials", "/btf/nope"):
                r = await c.get(url)
                out[url] = (r.status, await r.read())
            types = {u: (await c.get(u)).headers["Content-Type"] for u in ("/web/viewer.js", "/web/btf.frag.glsl",
                                                                         "/web/index.html", "/btf/" + cloth_btfz.stem)}
            return out, types
        finally:
            await c.close()

    out, types = run(main())
    assert types == {"/web/viewer.js": "text/javascript", "/web/btf.frag.glsl": "text/plain",
                     "/web/index.html": "text/html", "/btf/" + cloth_btfz.stem: "application/octet-stream"}
    assert out["/classic"][0] == 200 and b"viewer.js" in out["/classic"][1]
    assert out["/"][0] == 200 and b"site" in out["/"][1] and b"viewer.js" not in out["/"][1]   # -> /site/
    assert out["/web/viewer.js"][0] == 200 and out["/web/btf.frag.glsl"][0] == 200
    assert out["/btf/" + cloth_btfz.stem][1] == cloth_btfz.read_bytes()
    assert out["/meshes/sphere.glb"][1][:4] == b"glTF"
    p = read_packed(cloth_btfz)
    assert json.loads(out["/materials"][1]) == [{"name": cloth_btfz.stem, "bytes": cloth_btfz.stat().st_size,
                                                 "components": p.components, "width": p.meta["width"],
                                                 "height": p.meta["height"], "source": p.meta.get("source", {})}]
    assert out["/meshes/../x.glb"][0] == 404 and out["/meshes/cube.glb"] == (404, b"no such mesh")
    assert out["/btf/nope"] == out["/btf/..%2Fcloth16"] == (404, b"unknown material")
    for bad, body in (("/web/..%2F..%2Fpacked.py", b"not a viewer file"), ("/web/../server.py", b"404: Not Found"),
                      ("/meshes/../x.glb", b"404: Not Found")):
        assert out[bad] == (404, body), bad


def test_a_whole_file_is_binary_whatever_its_name(cloth_btfz, tmp_path):
    """/btf/NAME sends the packed bytes as application/octet-stream even where the file's
    suffix would make a guesser say otherwise (here .json)."""
    import shutil
    copy = tmp_path / "swatch.json"
    shutil.copyfile(cloth_btfz, copy)

    async def main():
        c = await _client(make_app([copy]))
        try:
            r = await c.get("/btf/swatch")
            return r.status, r.headers["Content-Type"], await r.read()
        finally:
            await c.close()

    assert run(main()) == (200, "application/octet-stream", cloth_btfz.read_bytes())


@pytest.fixture(scope="module", params=[2, 1], ids=["v2", "v1"])
def either_version(request, cloth_btfz, cloth_raw, tmp_path_factory):
    """The cloth file in format version 2 (the default) and in version 1."""
    if request.param == 2:
        return cloth_btfz
    from compress import compress_file
    path = tmp_path_factory.mktemp("v1") / cloth_btfz.name
    compress_file(cloth_raw, path, subset_size=3, components=8, bits=8, progress=False, version=1)
    return path


def test_protocol_promises(either_version):
    """docs/streaming.md, message by message, against the file read independently, for both
    format versions: the header's sizes and tensor offsets, TABL (the tensors but L and R, in
    file order) by default only from 0, LAYR k = L[k] of every subset then R[k], the done
    message, an error for a request that is not an open and for a binary message, and a
    closed socket for a request over 4096 bytes."""
    import numpy as np
    cloth_btfz = either_version
    p = read_packed(cloth_btfz)
    data = cloth_btfz.read_bytes()
    c = p.components

    async def main():
        cl = await _client(make_app([cloth_btfz]))
        try:
            async with cl.ws_connect("/ws") as ws:
                await ws.send_str(json.dumps({"op": "open", "material": cloth_btfz.stem, "from": 0, "to": 1}))
                first = await receive_all(ws)
                await ws.send_str(json.dumps({"op": "open", "material": cloth_btfz.stem, "from": 2}))
                second = await receive_all(ws)
                await ws.send_str(json.dumps({"op": "close", "material": cloth_btfz.stem}))
                not_open = json.loads((await ws.receive()).data)
                await ws.send_bytes(b"TABL\0\0\0\0")
                binary = json.loads((await ws.receive()).data)
                await ws.send_str(json.dumps({"op": "open", "material": "x" * 5000}))
                big = await ws.receive()
            return first, second, not_open, binary, big
        finally:
            await cl.close()

    (h, tables, layers, done), (h2, tables2, layers2, done2), not_open, binary, big = run(main())
    small = [k for k in sorted(p.offsets, key=lambda k: p.offsets[k][0]) if k not in ("L", "R", "layers")]
    assert sorted(small, key=lambda k: h["tensors"][k]["offset"]) == small          # file order
    assert set(h["tensors"]) == set(small) | {"L", "R"}
    assert h["op"] == "header" and h["material"] == cloth_btfz.stem and h["components"] == c
    assert set(h) == {"op", "material", "meta", "tensors", "file_bytes", "tables_bytes", "layer_bytes",   # the header
                      "L_bytes", "L_layer_bytes", "components"}
    assert h["L_layer_bytes"] == h["L_bytes"][0]
    assert h["file_bytes"] == len(data) and h["meta"] == p.meta
    for k in range(c + 1):
        b, e = p.component_range(k)
        r = r_bytes(p, k)
        assert h["layer_bytes"][k] == (e - b) + len(r) and h["L_bytes"][k] == e - b
        got = (layers if k <= 1 else layers2)[k]
        assert got == data[b:e] + r, k                          # L[k] of every subset, then R[k]
        assert as_stored(p, data[b:e]) == planes(p, p.L[k])
    assert list(layers) == [0, 1] and list(layers2) == list(range(2, c + 1))
    assert len(tables) == h["tables_bytes"] and tables2 is None  # tables only with from == 0
    coded = {"codec": "deflate"} if p.version >= 2 else {}
    assert h["tensors"]["L"] == {"dtype": packed_dtype(p.L), "shape": list(p.L.shape), **coded}
    assert h["tensors"]["R"] == {"dtype": "U8" if p.version >= 2 else "F16", "shape": list(p.R.shape), **coded}
    for name, t in h["tensors"].items():
        if name in ("L", "R"):
            continue
        arr = getattr(p, name) if hasattr(p, name) else getattr(getattr(p, name.split("_")[0] + "_tri"),
                                                               name.split("_", 1)[1])
        assert as_stored(p, tables[t["offset"]:t["offset"] + t["bytes"]]) == planes(p, arr), name
        assert [t["dtype"], t["shape"]] == [packed_dtype(arr), list(np.shape(arr))], name
    assert done == {"op": "done", "material": cloth_btfz.stem, "from": 0, "to": 1,   # payload bytes sent
                    "bytes": len(tables) + sum(len(v) for v in layers.values())}
    assert done2["from"] == 2 and done2["to"] == c
    assert not_open["op"] == "error" and "open" in not_open["message"]
    assert binary == {"op": "error", "message": "binary requests are not understood"}
    assert big.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING)


@pytest.mark.parametrize("deflate", [True, False])
def test_permessage_deflate_is_offered_unless_turned_off(cloth_btfz, deflate):
    """docs/streaming.md: the server accepts permessage-deflate (RFC 7692) from a client that
    offers it, unless started with --no-deflate; the stream is the same either way."""
    tables_ref, layers_ref = expected(cloth_btfz)

    async def main():
        c = await _client(make_app([cloth_btfz]) if deflate else make_app([cloth_btfz], deflate=False))
        try:
            async with c.ws_connect("/ws", compress=15) as ws:
                ext = ws._response.headers.get("Sec-WebSocket-Extensions", "")
                await ws.send_str(json.dumps({"op": "open", "material": cloth_btfz.stem}))
                return ext, await receive_all(ws)
        finally:
            await c.close()

    ext, (_, tables, layers, _) = run(main())
    assert ("permessage-deflate" in ext) == deflate, ext
    assert tables == tables_ref and list(layers.values()) == layers_ref


def test_serve_listens_on_loopback_only(cloth_btfz, tmp_path):
    """`mi-btf serve` with no --host: the listening socket is bound to 127.0.0.1
    (read from /proc/net/tcp, the kernel's own table), and it serves the file."""
    import os
    import socket
    import subprocess
    import sys
    import time
    from pathlib import Path
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.Popen([sys.executable, "-m", "mi_btf.cli", "serve", str(cloth_btfz), "--port", str(port)],
                            cwd=root, env={**os.environ, "PYTHONPATH": str(root), "PYTHONUNBUFFERED": "1"},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        listening = []
        for _ in range(100):
            rows = [ln.split() for ln in Path("/proc/net/tcp").read_text().splitlines()[1:]]
            rows += [ln.split() for ln in Path("/proc/net/tcp6").read_text().splitlines()[1:]] \
                if Path("/proc/net/tcp6").exists() else []
            listening = [r[1] for r in rows if r[3] == "0A" and int(r[1].split(":")[1], 16) == port]
            if listening:
                break
            time.sleep(0.1)
        assert listening == ["0100007F:%04X" % port], listening        # 127.0.0.1, nothing else
        import urllib.request
        body = urllib.request.urlopen(f"http://127.0.0.1:{port}/btf/{cloth_btfz.stem}", timeout=10).read()
        assert body == cloth_btfz.read_bytes()
        assert proc.stdout.readline() == (f"serving {cloth_btfz.stem} at http://127.0.0.1:{port}/ (the three.js "
                                          "viewer; classic WebGL2 viewer: /classic)  (Ctrl-C stops)\n")
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_parse_request_answers(cloth_btfz):
    """Each kind of request (docs/streaming.md, client -> server) gets its own answer: the
    defaults (from 0, to C, tables when from is 0), and one message per kind of error."""
    from mi_btf.server import parse_request
    m = load_material(cloth_btfz)
    mats, c, name = {m.name: m}, len(m.layers) - 1, m.name

    def req(**kw):
        return json.dumps({"op": "open", "material": name, **kw})

    assert parse_request(req(), mats) == (m, 0, c, True)
    assert parse_request(req(**{"from": 2}), mats) == (m, 2, c, False)
    assert parse_request(req(**{"from": 1, "to": 3, "tables": True}), mats) == (m, 1, 3, True)
    assert parse_request(req(**{"to": 0, "tables": False}), mats) == (m, 0, 0, False)
    bad = {
        "nope": r"^request is not JSON of at most 32 levels \(request: it is not valid JSON",
        "[" * 40 + "]" * 40: r"^request is not JSON of at most 32 levels \(request: it nests deeper than 32",
        "[1]": r'^expected \{"op": "open", "material": NAME, \.\.\.\}$',
        json.dumps({"op": "close", "material": name}): r'^expected \{"op": "open"',
        json.dumps({"op": "open", "material": "x"}): rf"^unknown material 'x'; this server has \['{name}'\]$",
        json.dumps({"op": "open"}): r"^unknown material None",
        req(**{"from": 3, "to": 2}): rf"^component range must satisfy 0 <= from <= to <= {c}$",
        req(**{"from": -1}): "component range",
        req(**{"to": c + 1}): "component range",
        req(**{"from": True}): "component range",
        req(**{"to": 2.0}): "component range",
        req(tables="yes"): r"^'tables' must be true or false$",
    }
    for text, pattern in bad.items():
        with pytest.raises(ValueError, match=pattern):
            parse_request(text, mats)
