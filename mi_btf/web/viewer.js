// The viewer page: mesh + orbit camera + light, progressive BTF stream with a progress bar.
// window.miBtf exposes the state and a few calls for automated tests.
import { BTFStream, parsePacked } from "./packed.js";
import { Renderer } from "./renderer.js";
import { loadGLB } from "./glb.js";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);

function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
}
function lookAt(e, t, up) {
    const sub = (a, b) => a.map((x, i) => x - b[i]);
    const norm = (a) => { const l = Math.hypot(...a); return a.map((x) => x / l); };
    const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    const z = norm(sub(e, t)), x = norm(cross(up, z)), y = cross(z, x);
    return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0, -dot(x, e), -dot(y, e), -dot(z, e), 1];
}
function mul(a, b) {                     // column-major 4x4
    const o = new Array(16).fill(0);
    for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) for (let k = 0; k < 4; k++) o[c * 4 + r] += a[k * 4 + r] * b[c * 4 + k];
    return o;
}
const dirOf = (thetaDeg, phiDeg) => {
    const t = thetaDeg * Math.PI / 180, p = phiDeg * Math.PI / 180;
    return [Math.sin(t) * Math.cos(p), Math.sin(t) * Math.sin(p), Math.cos(t)];
};

const state = { material: null, header: null, received: 0, total: 0, components: -1, frames: 0,
                firstFrameBytes: null, done: false, error: null, psnr: null };
let renderer, stream, meshes = {}, current = "sphere";
const cam = { yaw: -0.6, pitch: 0.45, dist: 3.4 };

function camera() {
    const c = $("view");
    const e = [cam.dist * Math.cos(cam.pitch) * Math.sin(cam.yaw), -cam.dist * Math.cos(cam.pitch) * Math.cos(cam.yaw),
               cam.dist * Math.sin(cam.pitch)];
    return { eye: e, viewProj: new Float32Array(mul(perspective(0.7, c.width / c.height, 0.05, 50), lookAt(e, [0, 0, 0], [0, 0, 1]))) };
}

function uniforms() {
    const t = parseFloat($("tiling").value);
    return { ...camera(), lightDir: dirOf(parseFloat($("ltheta").value), parseFloat($("lphi").value)),
             tiling: [t, current === "sphere" ? t / 2 : t], irradiance: 3.0, exposure: parseFloat($("exposure").value) };
}

function progress() {
    const h = state.header;
    const pct = state.total ? Math.round(100 * state.received / state.total) : 0;
    $("bar").style.width = pct + "%";
    let txt = `${(state.received / 1e6).toFixed(2)} / ${(state.total / 1e6).toFixed(2)} MB`;
    if (h) {
        txt += ` · components ${Math.max(state.components, 0)} / ${h.components}`;
        const row = h.meta.error_report.prefix[Math.max(state.components, 0)];
        if (state.components >= 0) { state.psnr = row.psnr_db; txt += ` · ${row.psnr_db === null ? 'exact' : row.psnr_db.toFixed(1) + ' dB'} (rel. RMSE ${row.rel_rmse_pct.toFixed(1)} %)`; }
    }
    $("status").textContent = txt;
    state.percent = pct;
}

let pending = false;
function redraw() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => {
        pending = false;
        if (!meshes[current]) return;
        renderer.draw(meshes[current], uniforms());
        if (renderer.ready()) {
            state.frames++;
            if (state.firstFrameBytes === null) state.firstFrameBytes = state.received;
        }
    });
}

async function startStream(name, from = 0, to = null) {
    state.material = name; state.done = false; state.error = null;
    if (from === 0) { state.received = 0; state.components = -1; state.firstFrameBytes = null; }
    if (!stream) {
        stream = new BTFStream(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
        stream.on("header", (h) => {
            state.header = h;
            state.total = h.tables_bytes + h.layer_bytes.reduce((a, b) => a + b, 0);
            progress();
        }).on("tables", (t) => {
            renderer.setTables(state.header.meta, t, state.header.tensors.L.dtype);
            state.received = stream.received; progress();
        }).on("layer", (k, data, r) => {
            renderer.setLayer(k, data, r);
            state.components = renderer.components;
            state.received = stream.received; progress(); redraw();
        }).on("done", () => { state.done = true; progress(); })
          .on("error", (m) => { state.error = m.message; $("status").textContent = "error: " + m.message; });
        await stream.connect();
    }
    stream.received = state.received;
    return stream.open(name, from, to);
}

async function loadWhole(name) {
    const buf = await (await fetch(`/btf/${encodeURIComponent(name)}`)).arrayBuffer();
    const p = await parsePacked(buf, name);
    renderer.setTables(p.meta, p.tensors, p.Ldtype);
    p.layers.forEach(([l, r], k) => renderer.setLayer(k, l, r));
    state.components = renderer.components;
    redraw();
    return p.meta;
}

function b64(f32) {
    const u8 = new Uint8Array(f32.buffer);
    let s = "";
    for (let i = 0; i < u8.length; i += 0x8000) s += String.fromCharCode.apply(null, u8.subarray(i, i + 0x8000));
    return btoa(s);
}

window.miBtf = {
    state, startStream, loadWhole,
    // Probe: decode at constant texture-frame directions over a w x h grid of texel uvs.
    probe: (w, h, view, light, tiling = [1, 1], components) =>
        b64(renderer.renderFloat(w, h, { probe: true, probeView: view, probeLight: light, tiling, components })),
    // Probe with one (view, light) pair per pixel (texture frame). dirs: w·h views then w·h
    // lights, xyz each, pixel i = y·w + x with row 0 at the bottom (v = 0).
    probePairs: (w, h, dirs, tiling = [1, 1], components) => {
        const rgba = new Float32Array(2 * w * h * 4);
        for (let i = 0; i < 2 * w * h; ++i) rgba.set(dirs.slice(3 * i, 3 * i + 3), 4 * i);
        return b64(renderer.renderFloat(w, h, { probeDirs: [w, h, rgba], tiling, components }));
    },
    // The current mesh view into a float target, linear.
    snapshot: (w, h) => b64(renderer.renderFloat(w, h, uniforms(), meshes[current])),
    setMesh: (m) => { current = m; $("mesh").value = m; redraw(); },
    setControls: (o) => { for (const [k, v] of Object.entries(o)) $(k).value = v; redraw(); },
};

async function main() {
    const canvas = $("view");
    renderer = await Renderer.create(canvas);
    for (const m of ["plane", "sphere", "cloth"]) meshes[m] = renderer.mesh(await loadGLB(`/meshes/${m}.glb`));
    const list = await (await fetch("/materials")).json();
    const pick = $("material");
    for (const m of list) pick.add(new Option(`${m.name} (${(m.bytes / 1e6).toFixed(2)} MB, C = ${m.components})`, m.name));
    pick.onchange = () => startStream(pick.value);
    $("mesh").onchange = () => window.miBtf.setMesh($("mesh").value);
    for (const id of ["ltheta", "lphi", "tiling", "exposure"]) $(id).oninput = redraw;
    let drag = null;
    canvas.onpointerdown = (e) => { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); };
    canvas.onpointerup = () => { drag = null; };
    canvas.onpointermove = (e) => {
        if (!drag) return;
        cam.yaw += (e.clientX - drag[0]) * 0.01;
        cam.pitch = Math.max(-1.4, Math.min(1.4, cam.pitch + (e.clientY - drag[1]) * 0.01));
        drag = [e.clientX, e.clientY];
        redraw();
    };
    canvas.onwheel = (e) => { cam.dist = Math.max(1.2, Math.min(10, cam.dist * Math.exp(e.deltaY * 0.001))); redraw(); e.preventDefault(); };
    state.ready = true;
    const first = params.get("material") || (list[0] && list[0].name);
    if (first) { pick.value = first; if (params.get("autostart") !== "0") startStream(first); }
}

main().catch((e) => { state.error = String(e); $("status").textContent = "error: " + e; });
