// GLSL sources with '#include "FILE"' lines resolved against the including file's URL (one
// level: btf_decode.glsl, the decoder the viewer and the three.js material share).

const cache = new Map();

async function fetchText(url) {
    if (!cache.has(url)) {
        cache.set(url, fetch(url).then((r) => {
            if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
            return r.text();
        }));
    }
    return cache.get(url);
}

export async function loadGLSL(url) {
    const src = await fetchText(url);
    const parts = src.split(/^#include "([^"]+)"$/m);        // text, name, text, name, ...
    const out = await Promise.all(parts.map((p, i) => (i % 2 ? fetchText(new URL(p, url).href) : p)));
    return out.join("");
}
