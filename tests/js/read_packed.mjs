// Read packed files with the browser's reader (mi_btf/web/packed.js) under Node:
//     node tests/js/read_packed.mjs LIST.json
// LIST.json: a list of paths. Prints one JSON object: path -> { outcome: "accepted" or the
// error's class name, message, ms (the time it took), and for an accepted file the layers'
// count and value sum }, and "__process__" -> { peak_rss_mb }.
import fs from "node:fs";
import path from "node:path";
import { parsePacked } from "../../mi_btf/web/packed.js";

const out = {};
for (const file of JSON.parse(fs.readFileSync(process.argv[2], "utf8"))) {
    const buf = fs.readFileSync(file);
    const name = path.basename(file);
    const t = performance.now();
    try {
        const p = await parsePacked(buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength), name);
        let sum = 0;
        for (const [l] of p.layers) for (let i = 0; i < l.length; ++i) sum += l[i];
        out[file] = { outcome: "accepted", layers: p.layers.length, sum };
    } catch (e) {
        out[file] = { outcome: e.constructor.name, message: String(e.message) };
    }
    out[file].ms = performance.now() - t;
}
out.__process__ = { peak_rss_mb: process.resourceUsage().maxRSS / 1024 };
process.stdout.write(JSON.stringify(out));
