"""Rendering Mitsuba scenes that use the ``btf`` BSDF, and comparison renders.

``compare`` renders one card scene three ways: the compressed file, the raw BTF
with the same interpolation, and, for the built-in sample materials, the real
microgeometry (ground truth: the tiled mesh with one more bounce, since the BTF
already holds one bounce of interreflection).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .imageio import error_map, metrics, srgb, write_exr, write_png

PASS_SPP = 16        #: samples per pixel per progress step


def load_scene(path, variant: str | None = None, **params):
    """Set the variant, register ``btf`` and load a scene file (``$name`` defaults
    overridden by `params`)."""
    from . import register
    from .env import set_variant
    set_variant(variant)
    register()
    import mitsuba as mi
    if (Path(path) / "btf.json").is_file() or Path(path).suffix == ".btfz":
        raise ValueError(f"{path}: is a BTF, not a scene file; render it through a scene, e.g. "
                         f"mi-btf render scenes/preview_sphere.xml -D btf={path} -o out.exr")
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: scene file not found")
    try:
        # serial loading: Mitsuba's parallel loader numbers the objects (emitter ids baked
        # into the kernel) in thread order, so the traced kernel's hash would vary per process
        return mi.load_file(str(path), parallel=False, **{k: str(v) for k, v in params.items()})
    except RuntimeError as e:
        # Mitsuba wraps errors from Python plugins with their traceback: keep the message
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        raise ValueError(f"{path}: {lines[-1] if lines else e}") from None


def render(scene, spp: int | None = None, seed: int = 0, progress: bool = True, desc: str = "render") -> np.ndarray:
    """(H, W, 3) float32 linear RGB, rendered in passes of :data:`PASS_SPP` with a
    progress bar; `spp` defaults to the scene sampler's count."""
    import drjit as dr
    import mitsuba as mi
    from tqdm import tqdm

    sensor = scene.sensors()[0]
    spp = int(spp or sensor.sampler().sample_count())
    passes = [PASS_SPP] * (spp // PASS_SPP) + ([spp % PASS_SPP] if spp % PASS_SPP else [])
    acc = None
    with tqdm(total=spp, desc=desc, unit="spp", disable=not progress) as bar:
        for i, n in enumerate(passes):
            img = mi.render(scene, spp=n, seed=seed * 1000 + i)
            dr.eval(img)
            img = np.asarray(img.numpy(), np.float64)[..., :3] * n
            acc = img if acc is None else acc + img
            bar.update(n)
    return (acc / spp).astype(np.float32)


def save(img, out, exposure: float = 0.0) -> tuple[Path, Path]:
    """Write `out` (.exr, linear) and the tonemapped PNG beside it."""
    out = Path(out)
    exr = write_exr(out.with_suffix(".exr"), img)
    png = write_png(out.with_suffix(".png"), srgb(img, exposure))
    return exr, png


def card_to_world(tiles: int) -> np.ndarray:
    """(4, 4) map from tile units of a (tiles × tiles) microgeometry patch centred on
    tile 0 (``copies = (tiles - 1) / 2``) onto Mitsuba's rectangle [-1, 1]² (uv [0, 1]²
    scaled by `tiles`), heights scaled alike."""
    if tiles % 2 != 1:
        raise ValueError("ground truth needs an odd tile count")
    k = (tiles - 1) // 2
    s = 2.0 / tiles
    m = np.eye(4) * s
    m[3, 3] = 1
    m[:2, 3] = -1 + k * s
    return m


def ground_truth_scene(scene, material: str, tiles: int, mesh_res: int = 128, card_id: str = "card"):
    """`scene` with the shape `card_id` replaced by the tiled microgeometry of the
    sample material (everything else, integrator included, is reused)."""
    import mitsuba as mi
    from .synth.render import microgeometry_mesh

    shapes = [s for s in scene.shapes() if s.id() != card_id]
    if len(shapes) == len(scene.shapes()):
        raise ValueError(f"the scene has no shape with id {card_id!r} to replace")
    attached = [s.emitter() for s in scene.shapes() if s.is_emitter()]
    d = {"type": "scene", "sensor": scene.sensors()[0], "integrator": scene.integrator()}
    d.update({f"shape_{i}": s for i, s in enumerate(shapes)})
    d.update({f"emitter_{i}": e for i, e in enumerate(scene.emitters()) if not any(e is a for a in attached)})
    d["microgeometry"] = microgeometry_mesh(material, mesh_res, copies=(tiles - 1) // 2,
                                            to_world=card_to_world(tiles))
    return mi.load_dict(d)


def _sampling_of(scene) -> dict:
    """``{"sampling": s}``: the light sampling the scene's first btf BSDF chose (``"auto"``
    resolved); ``{}`` where the scene has none."""
    from . import register
    btf = register()
    for shape in scene.shapes():
        if isinstance(shape.bsdf(), btf):
            return {"sampling": shape.bsdf().sampling}
    return {}


def compare(scene_path, btf, raw=None, material: str | None = None, out_dir="renders/compare",
            spp: int = 64, gt_spp: int | None = None, tiles: int = 5, max_depth: int = 2, variant=None,
            progress=True, exposure: float = 0.0) -> dict:
    """Render `scene_path` (a card scene with parameters ``$btf``, ``$tiles`` and
    ``$max_depth``) with the packed file, the raw BTF and (for a sample material) its
    microgeometry at ``max_depth + 1``; write EXR/PNG renders, difference images and
    ``metrics.json`` into `out_dir`; return the metrics. Every render samples lights as the
    compressed one chose to (``sampling="auto"`` may choose otherwise for the raw BTF, whose
    tables differ a little), so that the same seeds give comparable noise."""
    from .packed import read_packed
    from .raw import open_raw
    has_height = read_packed(btf).parallax_height is not None     # fail early, with the file's own error
    params = Path(scene_path).read_text()        # which $parameters the scene file takes
    if raw:
        open_raw(raw)
        if has_height and "$height_from" not in params:
            raise ValueError(f"{scene_path}: {btf} has a parallax height; for the raw BTF to render with it "
                             "(the same interpolation), give the scene's btf BSDF "
                             '<string name="height_from" value="$height_from"/> (see scenes/sample_card.xml)')
    if material:
        from .synth import get
        get(material)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    renders, seconds = {}, {}
    runs = [("compressed", btf)] + ([("raw", raw)] if raw else [])
    chosen = {}              # the compressed render's light sampling, for every other render of the card
    for name, src in runs:
        extra = {"height_from": Path(btf).resolve()} if name == "raw" and has_height else {}   # same interpolation
        scene = load_scene(scene_path, variant, btf=Path(src).resolve(), tiles=tiles, max_depth=max_depth,
                           **extra, **chosen)
        if not chosen and "$sampling" in params:
            chosen = _sampling_of(scene)
        t0 = time.perf_counter()
        renders[name] = render(scene, spp, progress=progress, desc=name)
        seconds[name] = time.perf_counter() - t0
    if material:
        t0 = time.perf_counter()
        deeper = load_scene(scene_path, variant, btf=Path(runs[0][1]).resolve(), tiles=tiles,
                            max_depth=max_depth + 1, **chosen)
        gt = ground_truth_scene(deeper, material, tiles)
        renders["ground_truth"] = render(gt, gt_spp or 4 * spp, progress=progress, desc="ground truth")
        seconds["ground_truth"] = time.perf_counter() - t0
    for name, img in renders.items():
        save(img, out_dir / name, exposure)
    refs = [r for r in ("ground_truth", "raw") if r in renders]
    rel = lambda p: os.path.relpath(p) if p else None
    result = {"scene": rel(scene_path), "btf": rel(btf), "raw": rel(raw), "material": material, "spp": spp,
              "sampling": chosen.get("sampling"), "seconds": seconds, "metrics": {}}
    for ref in refs:
        for test in renders:
            if test == ref or (ref == "raw" and test == "ground_truth"):
                continue
            m = metrics(renders[test], renders[ref])
            result["metrics"][f"{test}_vs_{ref}"] = m
            write_png(out_dir / f"diff_{test}_vs_{ref}.png", error_map(renders[test], renders[ref]))
    with atomic_path(out_dir / "metrics.json") as tmp:
        tmp.write_text(json.dumps(result, indent=1))
    return result


def format_metrics(result: dict) -> str:
    lines = [f"{'comparison':<32} {'RMSE':>10} {'PSNR':>9} {'FLIP':>7}"]
    for k, m in result["metrics"].items():
        lines.append(f"{k:<32} {m['rmse']:>10.3e} {m['psnr_db']:>7.2f}dB {m['flip']:>7.4f}")
    return "\n".join(lines)


def _defines(items) -> dict:
    out = {}
    for it in items or []:
        if "=" not in it:
            raise ValueError(f"-D expects name=value, got {it!r}")
        k, v = it.split("=", 1)
        out[k] = v
    return out


def cmd_render(a):
    params = _defines(a.define)
    if a.spp:
        params["spp"] = a.spp
    scene = load_scene(a.scene, a.variant, **params)
    t0 = time.perf_counter()
    img = render(scene, a.spp, seed=a.seed, progress=not a.quiet)
    exr, png = save(img, a.output, a.exposure)
    print(f"wrote {exr} and {png} ({img.shape[1]}x{img.shape[0]}, {time.perf_counter() - t0:.1f} s)")


def cmd_compare(a):
    res = compare(a.scene, a.btf, a.raw, a.material, a.output, spp=a.spp, gt_spp=a.gt_spp, tiles=a.tiles,
                  variant=a.variant, progress=not a.quiet, exposure=a.exposure)
    print(format_metrics(res))
    print(f"renders, difference images and metrics.json in {a.output}")


def add_commands(sub):
    from .cliargs import add, float_range, int_range, output_file, output_folder
    p = add(sub, "render", "render a Mitsuba scene file that uses the btf BSDF (EXR + PNG)",
            "Renders a Mitsuba 3 scene XML whose materials may be <bsdf type=\"btf\">, with a progress\n"
            "bar, into a linear EXR and a tonemapped PNG beside it. Every scene in scenes/ renders as\n"
            "it is (its default material is scenes/materials/cloth.btfz); -D btf=FILE swaps it.")
    p.add_argument("scene", help="scene XML")
    p.add_argument("-o", "--output", required=True, type=output_file,
                   help="output image (.exr; a .png is written beside it)")
    p.add_argument("--spp", type=int_range(1, 1 << 20), help="samples per pixel (default: the scene's)")
    p.add_argument("--variant", help="Mitsuba variant (default: cuda_ad_rgb if usable, else llvm_ad_rgb)")
    p.add_argument("-D", "--define", action="append", metavar="NAME=VALUE",
                   help="set a scene parameter $NAME (repeatable), e.g. -D btf=stone.btfz")
    p.add_argument("--seed", type=int_range(0, 1 << 20), default=0, help="sampler seed")
    p.add_argument("--exposure", type=float_range(-30, 30), default=0.0, help="PNG exposure in stops")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_render)

    p = add(sub, "compare", "render a card scene compressed / raw / ground truth, with differences",
            "Renders a card scene with the packed file, with the raw BTF it came from (same\n"
            "interpolation) and, for a built-in sample material, with the microgeometry itself; writes\n"
            "the renders, false-colour difference images and metrics.json (RMSE, PSNR, FLIP).")
    p.add_argument("btf", help="packed file (.btfz)")
    p.add_argument("--raw", help="raw BTF folder it was compressed from")
    p.add_argument("--material", help="built-in sample material, for the microgeometry ground truth")
    p.add_argument("--scene", default=str(Path(__file__).resolve().parent.parent / "scenes" / "sample_card.xml"),
                   help="card scene")
    p.add_argument("-o", "--output", default="renders/compare", type=output_folder, help="output folder")
    p.add_argument("--spp", type=int_range(1, 1 << 16), default=64, help="samples per pixel of the BTF renders")
    p.add_argument("--gt-spp", type=int_range(1, 1 << 18), help="ground-truth spp (default 4 x spp)")
    p.add_argument("--tiles", type=int, choices=range(1, 100, 2), metavar="{1,3,...,99}", default=5,
                   help="odd number of BTF tiles across the card")
    p.add_argument("--variant", help="Mitsuba variant (default: cuda_ad_rgb if usable, else llvm_ad_rgb)")
    p.add_argument("--exposure", type=float_range(-30, 30), default=0.0, help="PNG exposure in stops")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_compare)
