"""Shared helpers of the benchmarks: cached sample BTFs, subprocess peak memory, tables."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / "out" / "bench"
RESULTS = ROOT / "benchmarks" / "results"


def sample_raw(material: str = "cloth", res: int = 64) -> Path:
    """A synthesised raw BTF, rendered once and cached under out/bench/."""
    path = CACHE / f"{material}{res}.raw"
    if not (path / "btf.json").is_file():
        from mi_btf.env import set_variant
        from mi_btf.synth.render import synth_raw
        set_variant()
        synth_raw(material, path, res=res, spp=4, progress=True)
    return path


def sample_btfz(material: str = "cloth", res: int = 64) -> Path:
    """:func:`sample_raw` compressed with the defaults, cached beside it."""
    raw = sample_raw(material, res)
    btf = raw.with_suffix(".btfz")
    if not btf.is_file():
        from compress import compress_file
        compress_file(raw, btf, progress=False)
    return btf


#: ``_peak()``: this process's own peak resident MB (VmHWM). ``ru_maxrss`` is no use in a child:
#: it inherits the parent's peak across fork and exec. ``_mem()``: current anonymous and
#: file-mapped resident MB (a memory-mapped raw counts in RSS but is reclaimable).
PEAK = """
def _status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")
_peak = lambda: _status("VmHWM")
_mem = lambda: {"anon_mb": _status("RssAnon"), "mapped_mb": _status("RssFile")}
"""

#: ``_maxmem``: the largest anonymous and file-mapped resident MB seen so far, sampled every
#: 50 ms by a thread (the kernel keeps a peak of the total only, VmHWM).
SAMPLER = """
import threading as _th, time as _time
_maxmem = {"anon_mb": 0.0, "mapped_mb": 0.0}
def _sample():
    while True:
        for _k, _v in _mem().items():
            _maxmem[_k] = max(_maxmem[_k], _v)
        _time.sleep(0.05)
_th.Thread(target=_sample, daemon=True).start()
"""


def principled_scene(scene_path, btf) -> Path:
    """A copy of the scene file scene_path (in a new temporary folder; the scene's own folder
    is put first on Mitsuba's file resolver) with its btf BSDF replaced by Mitsuba's
    principled BSDF (roughness 0.6) whose base colour is a bitmap of the packed file btf's
    head-on colour (π × the value at view 0, light 0, clipped to [0, 1]), with the same uv
    transform, and inside ``twosided`` where the btf BSDF is two-sided. A variant must be set."""
    import re
    import tempfile

    import mitsuba as mi
    import numpy as np
    from mi_btf.decode import decode_image
    from mi_btf.imageio import write_exr
    from mi_btf.packed import read_packed
    scene_path = Path(scene_path)
    tmp = Path(tempfile.mkdtemp())
    albedo = np.clip(decode_image(read_packed(btf), 0, 0) * np.pi, 0, 1).astype(np.float32)
    write_exr(tmp / "albedo.exr", albedo)
    text = scene_path.read_text()
    block = re.search(r'<bsdf type="btf">(.*?)</bsdf>', text, re.S)
    to_uv = re.search(r'<transform name="to_uv">.*?</transform>', block.group(1), re.S)
    tex = ('<texture type="bitmap" name="base_color"><string name="filename" value="%s"/>'
           '<boolean name="raw" value="true"/>%s</texture>' % (tmp / "albedo.exr", to_uv.group(0) if to_uv else ""))
    principled = '<bsdf type="principled">' + tex + '<float name="roughness" value="0.6"/></bsdf>'
    if re.search(r'<boolean name="twosided" value="true"/>', block.group(1)):
        principled = '<bsdf type="twosided">' + principled + '</bsdf>'     # what principled needs for both sides
    text = text[:block.start()] + principled + text[block.end():]
    (tmp / scene_path.name).write_text(text)
    mi.file_resolver().prepend(str(scene_path.parent))
    return tmp / scene_path.name


def run_measured(code: str, cold_kernels: bool = False, sample: bool = False) -> dict:
    """Run Python `code` in a fresh interpreter, so its memory peak is its own. The code
    may call ``_peak()`` (its own peak resident MB so far) and ``_mem()`` and must print one JSON object as its
    last line. ``cold_kernels``: give it an empty home, so Dr.Jit's kernel cache
    (~/.drjit) is empty and compile times are real. ``sample``: also run :data:`SAMPLER`, so the
    code may read ``_maxmem``."""
    import tempfile
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    home = tempfile.TemporaryDirectory() if cold_kernels else None
    if home:
        env["HOME"] = home.name
    out = subprocess.run([sys.executable, "-c", PEAK + (SAMPLER if sample else "") + code], capture_output=True,
                         text=True, cwd=ROOT, env=env)
    if home:
        home.cleanup()
    if out.returncode:
        raise RuntimeError(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def table(rows: list[dict], cols: list[tuple[str, str, str]]) -> str:
    """Markdown table; cols = (key, header, format)."""
    head = "| " + " | ".join(h for _, h, _ in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    body = ["| " + " | ".join(("" if r.get(k) is None else format(r[k], f)) for k, _, f in cols) + " |" for r in rows]
    return "\n".join([head, sep, *body])


LINK = r"(\]\()(?!https?:|/|#)([^)]+\))"   # a relative Markdown link target


def relink(text: str, prefix: str) -> str:
    """`text` with every relative Markdown link target ``](x)`` prefixed by `prefix`."""
    import re
    return re.sub(LINK, lambda m: m.group(1) + prefix + m.group(2), text)


def parse_args(ap):
    """The arguments of argparse parser `ap`, parsed strictly: an unknown or misspelt option
    is an error, not ignored (a benchmark runs for minutes to hours). ``--update-readme``,
    which :func:`save` reads, is added where `ap` does not define it."""
    if not any("--update-readme" in act.option_strings for act in ap._actions):
        ap.add_argument("--update-readme", action="store_true",
                        help="also write the results table into README.md (where README.md has its place)")
    return ap.parse_args()


def save(name: str, rows: list[dict], text: str):
    """Write results/NAME.{json,md}; with ``--update-readme`` on the command line, also
    the table into README.md between ``<!-- results:NAME -->`` and ``<!-- /results -->``.
    Links in `text` are relative to the repository root (README.md's); the copy in
    results/ gets them relative to itself."""
    import re
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(rows, indent=1))
    (RESULTS / f"{name}.md").write_text(relink(text, os.path.relpath(ROOT, RESULTS) + "/") + "\n")
    readme = ROOT / "README.md"
    doc = readme.read_text()
    pat = re.compile(rf"(<!-- results:{re.escape(name)} -->\n).*?(<!-- /results -->)", re.S)
    if "--update-readme" in sys.argv and pat.search(doc):
        readme.write_text(pat.sub(lambda m: m.group(1) + text + "\n" + m.group(2), doc))
    print(text)
