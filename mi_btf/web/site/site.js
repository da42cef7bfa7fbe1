// The static viewer written by `mi-btf site`: materials.json lists the materials; ?material=NAME
// picks one (default: the first), ?model=URL.glb shows a glTF model instead of the sphere.
// Dropping a .btfz file on the page shows that material, a .glb file that model.
// window.miBtf.state = { received, total, firstFrameBytes, frames, done, transport, title, components,
//                        wire (bytes over the network), fromCache, reconnects, connection,
//                        firstFrameMs, fullMs (since navigation start) }.

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { BTFMaterial, fetchWithRetry, loadBTF } from "./BTFMaterial.js";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const state = { received: 0, total: 0, firstFrameBytes: null, frames: 0, done: false, transport: null,
                title: null, components: 0, error: null, wire: 0, fromCache: 0, reconnects: 0, connection: "connecting",
                firstFrameMs: null, fullMs: null,        // ms since navigation start
                model: { received: 0, total: 0 } };      // the glTF model's bytes, in the bar too

const renderer = new THREE.WebGLRenderer({ canvas: $("view"), antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
renderer.toneMapping = THREE.NeutralToneMapping;
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x151517);
const camera = new THREE.PerspectiveCamera(35, 1, 0.05, 100);
camera.position.set(0, 0.9, 3.2);
const controls = new OrbitControls(camera, renderer.domElement);
controls.enableDamping = true;
// A sun and a uniform sky (BTFMaterial lights an AmbientLight exactly, from the BTF's own
// light integral); ?sun=I&sky=I set their intensities (?sun=0: the sky alone).
const light = (name, value) => (params.has(name) && Number.isFinite(Number(params.get(name))) ? Number(params.get(name)) : value);
const sun = new THREE.DirectionalLight(0xffffff, light("sun", 2.5));
sun.position.set(2, 3, 2);
scene.add(sun, new THREE.AmbientLight(0xffffff, light("sky", 0.6)));

let material = null, object = null, btf = null;
let dirty = true;                                    // draw only when something changed
let pageRetries = 0;                                 // retries of the page's own files
const redraw = () => { dirty = true; };

function resize() {
    const w = renderer.domElement.clientWidth, h = renderer.domElement.clientHeight;
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
    dirty = true;
}
new ResizeObserver(resize).observe(renderer.domElement);

function status() {
    const mb = (x) => (x / 1e6).toFixed(2);
    const rep = btf?.meta.error_report?.prefix?.[Math.max(state.components - 1, 0)];
    const db = state.components === 0 && btf?.preview ? ` · preview (1/${btf.meta.preview_factor} resolution)`
        : rep?.psnr_db ? ` · ${rep.psnr_db.toFixed(1)} dB` : "";
    const all = state.total + state.model.total, got = state.received + state.model.received;
    $("fill").style.width = `${all ? (100 * got) / all : 0}%`;
    const model = state.model.total ? ` · model ${mb(state.model.received)} / ${mb(state.model.total)} MB` : "";
    const conn = state.connection === "reconnecting" ? ` · connection lost, retrying (attempt ${state.attempt})…`
        : state.fromCache ? ` · ${mb(state.fromCache)} MB from cache` : "";
    $("status").textContent = state.error ? `error: ${state.error}`
        : `${mb(state.received)} / ${mb(state.total)} MB · components ${state.components} / ${btf ? btf.C1 : "?"}${db}`
          + model + conn + (state.done ? " · done" : "");
}

// The default model: a box's six faces pushed onto the unit sphere, each face a quarter of a
// texture tile per side (the density of a latitude-longitude sphere with 4 tiles around), so
// that nothing pinches: a UV sphere squeezes a whole row of tiles into each pole.
function cubeSphere(n = 48) {
    const g = new THREE.BoxGeometry(2, 2, 2, n, n, n);
    const p = g.attributes.position, uv = g.attributes.uv, v = new THREE.Vector3();
    for (let i = 0; i < p.count; ++i) {
        v.fromBufferAttribute(p, i).normalize();
        p.setXYZ(i, v.x, v.y, v.z);
        uv.setXY(i, uv.getX(i) / 4, uv.getY(i) / 4);
    }
    g.setAttribute("normal", p.clone());
    return g;
}

// The model's bytes, counted into state.model as they arrive (the progress bar shows them).
async function fetchCounted(url) {
    const r = await fetchWithRetry(url);
    state.model = { received: 0, total: Number(r.headers.get("Content-Length")) || 0 };
    const reader = r.body.getReader(), parts = [];
    for (;;) {
        const { done, value } = await reader.read();
        if (done) break;
        parts.push(value);
        state.model.received += value.byteLength;
        state.model.total = Math.max(state.model.total, state.model.received);
        status();
    }
    return new Blob(parts).arrayBuffer();
}

async function showModel(url, buffer = null) {
    if (object) scene.remove(object);
    if (url || buffer) {
        const loader = new GLTFLoader();
        const data = buffer || await fetchCounted(url);
        const gltf = await loader.parseAsync(data, new URL(".", new URL(url || ".", location.href)).href);
        object = gltf.scene;
        object.traverse((o) => { if (o.isMesh) o.material = material; });
    } else {
        object = new THREE.Mesh(cubeSphere(), material);
    }
    scene.add(object);
}

function showTitle(title) {
    state.title = title;
    $("title").textContent = title;
    document.title = `${title} · mi-btf`;
}

async function open(entry, model = params.get("model")) {
    const before = { ...state };                     // what a file that fails to load leaves on screen
    Object.assign(state, { received: 0, total: 0, firstFrameBytes: null, done: false, components: 0, error: null,
                           firstFrameMs: null, fullMs: null });
    showTitle(entry.title);
    const sync = (b) => Object.assign(state, { wire: b.wire, fromCache: b.fromCache,
                                               reconnects: pageRetries + b.reconnects });
    const url = entry.blob ? entry.file
        : entry.ws ? new URL(entry.ws, location.href).href.replace(/^http/, "ws") : `materials/${entry.file}`;
    const loaded = loadBTF(url, {
        material: entry.name,
        name: entry.blob ? entry.name : undefined,       // a dropped file's errors name it, not its blob: URL
        onProgress: (e) => {
            Object.assign(state, { received: e.received, total: e.total, components: e.components });
            sync(e.target);
            status();
        },
        onStatus: (e) => { Object.assign(state, { connection: e.state, attempt: e.attempt }); sync(e.target); status(); },
    });
    try {
        btf = await loaded;
    } catch (e) {                                    // the material, its title and its state stay
        const { frames, ...kept } = before;
        Object.assign(state, kept);
        showTitle(before.title);
        throw e;
    }
    if (entry.blob) showTitle(btf.title);             // a dropped file: its title from its metadata
    state.transport = btf.transport;
    state.firstFrameBytes = btf.firstFrameBytes;
    material = new BTFMaterial({ btf, tiling: entry.tiling || [4, 4] });
    btf.addEventListener("component", redraw);
    if (typeof model === "string" || model === null) await showModel(model);
    else object.traverse((o) => { if (o.isMesh) o.material = material; });
    redraw();
    btf.done.then(() => {
        sync(btf);
        Object.assign(state, { done: true, components: btf.components, connection: "done" });
        redraw();
        status();
    })
        .catch((e) => { state.error = String(e.message || e); status(); });
}

controls.addEventListener("change", redraw);

function frame() {
    const moved = controls.update();
    if (material && (dirty || moved)) {
        renderer.render(scene, camera);
        state.frames++;
        if (state.firstFrameMs === null) state.firstFrameMs = performance.now();
        if (state.done && state.fullMs === null) state.fullMs = performance.now();
        dirty = false;
    }
    requestAnimationFrame(frame);
}

// `scn` seen by `cam` into a w x h float target: linear RGBA (no tone mapping), row 0 at the
// bottom, as a Float32Array (w·h·4). For the probes and for tests that compare images.
function renderFloat(scn, cam, w, h, depthBuffer = true) {
    const target = new THREE.WebGLRenderTarget(w, h, { type: THREE.FloatType, depthBuffer });
    const tone = renderer.toneMapping;
    renderer.toneMapping = THREE.NoToneMapping;
    renderer.setRenderTarget(target);
    renderer.render(scn, cam);
    const out = new Float32Array(w * h * 4);
    renderer.readRenderTargetPixels(target, 0, 0, w, h, out);
    renderer.setRenderTarget(null);
    renderer.toneMapping = tone;
    target.dispose();
    return out;
}

// Parity probe: one (view, light) pair per pixel in the texture frame, linear float output.
function probePairs(w, h, dirs, tiling = [1, 1]) {
    const rgba = new Float32Array(2 * w * h * 4);
    for (let i = 0; i < 2 * w * h; ++i) rgba.set(dirs.slice(3 * i, 3 * i + 3), 4 * i);
    const tex = new THREE.DataTexture(rgba, w, 2 * h, THREE.RGBAFormat, THREE.FloatType);
    tex.needsUpdate = true;
    const m = new BTFMaterial({ btf, tiling });
    m.uniforms.uProbe.value = 2;
    m.uniforms.uProbeDirs.value = tex;
    const quad = new THREE.Mesh(new THREE.PlaneGeometry(2, 2), m);
    quad.frustumCulled = false;
    const s = new THREE.Scene();
    s.add(quad);
    const out = renderFloat(s, camera, w, h, false);
    tex.dispose(); m.dispose();
    const bytes = new Uint8Array(out.buffer);
    let bin = "";
    for (let i = 0; i < bytes.length; i += 0x8000) bin += String.fromCharCode(...bytes.subarray(i, i + 0x8000));
    return btoa(bin);
}

window.miBtf = { state, probePairs, renderFloat, redraw, renderer, scene, camera, get btf() { return btf; },
                 get material() { return material; } };

async function main() {
    resize();
    const retrying = (attempt, delay) => {
        $("status").textContent = `connection lost, retrying in ${(delay / 1000).toFixed(1)} s (attempt ${attempt})…`;
        pageRetries++;
        state.reconnects = pageRetries;
    };
    const list = await (await fetchWithRetry("materials.json", {}, retrying)).json();
    for (const m of list) $("material").add(new Option(m.title, m.name));
    const pick = list.find((m) => m.name === params.get("material")) || list[0];
    $("material").value = pick.name;
    $("material").onchange = () => {
        const q = new URLSearchParams(location.search);
        q.set("material", $("material").value);
        location.search = q.toString();
    };
    requestAnimationFrame(frame);
    await open(pick);
}

// Drag and drop: a .btfz replaces the material, a .glb the model.
window.addEventListener("dragover", (e) => e.preventDefault());
window.addEventListener("drop", async (e) => {
    e.preventDefault();
    for (const file of e.dataTransfer.files) {
        try {
            if (/\.glb$/i.test(file.name)) {
                await showModel(null, await file.arrayBuffer());
                redraw();
            } else if (/\.btfz$/i.test(file.name)) {
                await open({ name: file.name, file: URL.createObjectURL(file), title: file.name, blob: true }, object);
            }
        } catch (err) { state.error = err.file ? err.message : `${file.name}: ${err.message || err}`; status(); }
    }
});

main().catch((e) => { state.error = String(e.message || e); status(); console.error(e); });
