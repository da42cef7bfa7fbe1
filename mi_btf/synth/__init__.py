"""Sample materials: tileable microgeometry rendered into raw BTFs (ground truth at any direction)."""
from __future__ import annotations

from .materials import MATERIALS, Material, get, tile_mesh

__all__ = ["MATERIALS", "Material", "get", "tile_mesh", "add_commands"]


def cmd_synth(a):
    if a.list:
        for m in MATERIALS.values():
            print(f"{m.name:<10} {m.summary}")
        return
    if not a.name:
        raise ValueError(f"synth: give a material name, one of {', '.join(MATERIALS)} (mi-btf synth --list)")
    if not a.output:
        raise ValueError("synth: -o/--output RAW is required")
    from ..env import set_variant
    from .render import synth_raw

    set_variant(a.variant)
    get(a.name)
    secs = synth_raw(a.name, a.output, res=a.res, spp=a.spp, seed=a.seed, sampling_name=a.sampling,
                     mesh_res=a.mesh_res, progress=not a.quiet, geometry_seed=a.geometry_seed,
                     store=a.store, compression=a.compression)
    print(f"wrote {a.output}: {a.name}, {a.sampling} views x lights, {a.res}x{a.res} texels, "
          f"{a.spp} spp, {secs:.1f} s")


def cmd_generate(a):
    from .lowrank import lowrank_raw
    secs = lowrank_raw(a.output, a.sampling, a.res, a.rank, a.noise, a.seed, a.store, a.compression,
                       progress=not a.quiet)
    n = {"ubo2003": 81, "ubo2014": 151}[a.sampling]
    print(f"wrote {a.output}: rank {a.rank} + noise {a.noise:g}, {n} x {n} directions, {a.res}x{a.res} texels "
          f"({n * n * a.res * a.res * 12 / 1e9:.2f} GB of values), {secs:.1f} s")


def add_commands(sub):
    from ..cliargs import add, add_store_options, float_range, int_range, output_folder
    p = add(sub, "synth", "render a built-in sample material into a raw BTF",
            "Renders a tileable microgeometry (mi-btf synth --list) under every measured (view, light)\n"
            "pair, rectified like Bonn's data, with one bounce of interreflection.")
    p.add_argument("name", nargs="?", help="material name (see --list)")
    p.add_argument("-o", "--output", type=output_folder, help="raw BTF folder to write")
    p.add_argument("--list", action="store_true", help="list the built-in materials")
    p.add_argument("--res", type=int, choices=(16, 32, 64, 128, 256), default=64, help="texels per side")
    p.add_argument("--spp", type=int_range(1, 4096), default=4, help="stratified samples per texel")
    p.add_argument("--seed", type=int_range(0, 2 ** 31 - 1), default=0,
                   help="sampling seed (texel jitter, bounce directions): two seeds give two noisy "
                        "renders of one material")
    p.add_argument("--geometry-seed", type=int_range(0, 2 ** 31 - 1), default=0,
                   help="microgeometry seed (the material's noise); compare's ground truth uses 0")
    p.add_argument("--sampling", choices=("ubo2003", "ubo2014"), default="ubo2003",
                   help="view and light directions (ubo2003: 81 x 81, ubo2014: 151 x 151)")
    p.add_argument("--mesh-res", type=int_range(8, 1024), default=128, help="microgeometry vertices per tile side")
    p.add_argument("--variant", help="Mitsuba variant (default: cuda_ad_rgb if usable, else llvm_ad_rgb)")
    add_store_options(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_synth)

    p = add(sub, "generate", "write a BTF of known quality at any size (low rank plus noise), at disk speed",
            "For scale tests: values = cos θ_light · Σ_k a_k(texel) b_k(view, light, RGB) + σ·n, with\n"
            "r = --rank non-negative random factors and Gaussian noise of deviation σ = --noise, seeded\n"
            "per view. A PCA with the mean and C >= r components leaves only the noise, an RMSE of\n"
            "about σ, so a compression's error is known in advance. No microgeometry is rendered.")
    p.add_argument("-o", "--output", required=True, type=output_folder, help="raw BTF folder to write")
    p.add_argument("--sampling", choices=("ubo2003", "ubo2014"), default="ubo2003",
                   help="view and light directions (ubo2003: 81 x 81, ubo2014: 151 x 151)")
    p.add_argument("--res", type=int_range(1, 8192), default=256, help="texels per side")
    p.add_argument("--rank", type=int_range(1, 1024), default=8, help="rank r of the noise-free field")
    p.add_argument("--noise", type=float_range(0, 1), default=0.01, help="noise deviation σ")
    p.add_argument("--seed", type=int_range(0, 2 ** 31 - 1), default=0, help="seed of factors and noise")
    add_store_options(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_generate)
