"""``mi-btf site OUT_DIR FILE.btfz …``: a self-contained static folder for any web host.

The folder holds the viewer (``index.html``, ``site.js``), the three.js material and loader
(``BTFMaterial.js``, ``BTFLoader.js``, the GLSL sources), the parts of three.js they import
(copied from the npm-installed ``node_modules/three``, never from this repository), the
materials and ``materials.json``. ``index.html`` opens the first material; ``?material=NAME``
another; ``?model=URL.glb`` shows a glTF model. The loader streams each file over plain
HTTP: Range requests where the host answers them, else one streaming GET.

Where npm installed esbuild (package.json's devDependencies), the viewer is also bundled and
minified into ``site.min.js`` (three.js included, about 0.65 MB instead of 2.4 MB of modules),
which ``index.html`` then loads; the modules stay for pages of one's own.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

from .atomic import atomic_path

WEB = Path(__file__).resolve().parent / "web"
#: the modules of mi_btf/web the site uses
MODULES = ["BTFMaterial.js", "BTFLoader.js", "packed.js", "check.js", "wavelet.js", "glsl.js", "btf_decode.glsl",
           "btf_material.vert.glsl", "btf_material.frag.glsl", "btf_sky.frag.glsl"]
#: files of the three npm package the site imports (GLTFLoader's own imports included)
THREE_FILES = ["build/three.module.js", "build/three.core.js", "examples/jsm/controls/OrbitControls.js",
               "examples/jsm/loaders/GLTFLoader.js", "examples/jsm/utils/BufferGeometryUtils.js",
               "examples/jsm/utils/SkeletonUtils.js", "LICENSE", "package.json"]


def find_three(explicit=None) -> Path:
    """The installed ``three`` npm package: `explicit`, else ``node_modules/three`` in the current
    folder or beside this package's source tree."""
    places = [Path(explicit)] if explicit else [Path.cwd() / "node_modules" / "three",
                                                 WEB.parent.parent / "node_modules" / "three"]
    for p in places:
        if (p / "build" / "three.module.js").is_file():
            return p
    raise OSError(f"three.js is not installed at {places[0]}: run 'npm ci' in the repository root "
                  "(package.json pins it), or pass --three PATH/node_modules/three")


def bundle(site: Path, node_modules: Path) -> bool:
    """Bundle and minify ``site/site.js`` with its imports into ``site/site.min.js`` with the
    npm-installed esbuild; False where there is none."""
    esbuild = node_modules / ".bin" / "esbuild"
    if not esbuild.is_file():
        return False
    out = subprocess.run([str(esbuild), str(site / "site.js"), "--bundle", "--minify", "--format=esm",
                          "--log-level=error", f"--outfile={site / 'site.min.js'}"],
                         env={**os.environ, "NODE_PATH": str(node_modules)}, capture_output=True, text=True)
    if out.returncode:
        raise OSError(f"esbuild could not bundle the viewer: {' '.join(out.stderr.split())[:300]}")
    index = site / "index.html"
    index.write_text(index.read_text().replace('src="./site.js"', 'src="./site.min.js"'))
    return True


def title_of(meta: dict, stem: str) -> str:
    """A material's display title from its metadata: `title`, else the sample material or
    source file it came from, with its size."""
    src = meta.get("source") or {}
    name = meta.get("title") or src.get("material") or src.get("file") or src.get("raw") or stem
    return f"{name} ({meta['width']}×{meta['height']} texels, {meta['views']}×{meta['lights']} directions)"


def write_site(out_dir, files, three=None, ws: str | None = None) -> Path:
    """Write the static site for the packed `files` into `out_dir` (atomically); returns it.
    ws: the WebSocket path (e.g. ``/ws``) of a stream server that will serve the materials;
    then they are streamed from it (docs/streaming.md) instead of copied."""
    from .packed import read_packed
    three = find_three(three)
    entries, names = [], set()
    for f in map(Path, files):
        p = read_packed(f)                                   # a bad file: one FormatError naming it
        name = f.stem
        if name in names:
            raise ValueError(f"{f}: another file is already named {name}.btfz in the site")
        names.add(name)
        entries.append({"name": name, "file": f.name, "title": title_of(p.meta, name), "bytes": f.stat().st_size,
                        "components": p.meta["components"], **({"ws": ws} if ws else {})})
    with atomic_path(out_dir, directory=True) as tmp:
        for m in MODULES:
            shutil.copy2(WEB / m, tmp / m)
        for m in ("index.html", "site.js"):
            shutil.copy2(WEB / "site" / m, tmp / m)
        for rel in THREE_FILES:
            dst = tmp / "vendor" / "three" / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(three / rel, dst)
        (tmp / "materials").mkdir()
        for f in files if ws is None else []:
            shutil.copy2(f, tmp / "materials" / Path(f).name)
        (tmp / "materials.json").write_text(json.dumps(entries, indent=1))
        bundle(tmp, three.parent)
    return Path(out_dir)


def cmd_site(a):
    out = write_site(a.out_dir, a.files, a.three)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"wrote {out}/ ({size / 1e6:.2f} MB, {len(a.files)} material(s)); serve it with any static web host, "
          f"e.g. python -m http.server -d {out}")


def add_commands(sub):
    from .cliargs import add, output_folder
    p = add(sub, "site", "write a static web folder (three.js viewer + materials) for any web host",
            "Writes OUT_DIR with index.html (the three.js viewer: orbit controls, a sun and ambient light,\n"
            "?material=NAME, ?model=URL.glb), the BTFMaterial module, three.js (from node_modules, see\n"
            "package.json) and the given packed files. The page streams each file over plain HTTP\n"
            "(Range requests where the host offers them) and keeps window.miBtf.state.")
    p.add_argument("out_dir", type=output_folder, help="folder to write (replaced as a whole)")
    p.add_argument("files", nargs="+", help="packed .btfz files")
    p.add_argument("--three", help="the installed three npm package (default: node_modules/three)")
    p.set_defaults(func=cmd_site)
