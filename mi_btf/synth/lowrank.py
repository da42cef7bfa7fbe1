r"""A BTF of known quality at any size, written at disk speed: a low-rank field plus noise.

For scale tests, where rendering microgeometry would take hours. With texel factors
a_k ≥ 0 (uniform in [0, 1)) and directional factors b_k ≥ 0 (uniform in [0, 1/r)), k < r,

.. math::

    \text{values}[v, l, y, x, c] = \cos θ_l \sum_{k<r} a_k(x, y)\, b_k(v, l, c) + σ\, n,
    \qquad n \sim \mathcal N(0, 1) \text{ (seeded per view)}.

In the per-texel arrangement the noise-free part has rank r in every view subset (and so
has it once centred: the texel means lie in the span of the a_k), so a PCA with the mean
plus C ≥ r components keeps all of it: what remains is noise, an
RMSE of about σ (slightly less, since C + 1 of the columns' dimensions absorb some). The
error of a compression is therefore known before it runs.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np


def lowrank_view(a: np.ndarray, b_v: np.ndarray, h: int, w: int, noise: float, seed: int, v: int) -> np.ndarray:
    """(Lt, H, W, 3) float32 values of view v: a (H·W, r) texel factors, b_v (r, Lt·3)
    directional factors (cos θ_l folded in), plus σ·n from the generator seeded (seed, v)."""
    lt = b_v.shape[1] // 3
    field = (a @ b_v).reshape(h, w, lt, 3).transpose(2, 0, 1, 3)
    n = np.random.default_rng([seed, v]).standard_normal((lt, h, w, 3), dtype=np.float32)
    n *= np.float32(noise)
    n += field
    return n


def lowrank_raw(path, sampling_name: str = "ubo2003", res: int = 256, rank: int = 8, noise: float = 0.01,
                seed: int = 0, store: str = "zarr", compression: str = "none", progress: bool = True,
                threads: int = 2) -> float:
    """Write the low-rank BTF above (res² texels, a built-in sampling for views and lights)
    as a raw BTF folder `path`, `threads` views at a time; returns the seconds taken."""
    from tqdm import tqdm
    from .. import sampling
    from ..raw import RawWriter

    dirs = sampling.directions(sampling_name)
    v_count, lt = len(dirs), len(dirs)
    rng = np.random.default_rng([seed, 1 << 20])
    a = rng.random((res * res, rank), dtype=np.float32)
    b = rng.random((rank, v_count, lt, 3), dtype=np.float32) / np.float32(rank)
    b *= dirs[None, None, :, 2, None].astype(np.float32)
    meta = {"source": {"kind": "mi-btf generate", "rank": rank, "noise": noise, "seed": seed, "res": res},
            "material": f"lowrank{rank}",
            "noise": {"estimator": "exact", "energy": [float(noise) ** 2 * lt * res * res * 3] * v_count}}
    t0 = time.perf_counter()
    with RawWriter(path, dirs, dirs, res, res, meta, store=store, compression=compression) as wr:
        def one(v):
            wr.values[v] = lowrank_view(a, np.ascontiguousarray(b[:, v].reshape(rank, lt * 3)), res, res,
                                        noise, seed, v)
        with ThreadPoolExecutor(max(1, threads)) as pool:
            list(tqdm(pool.map(one, range(v_count)), total=v_count, desc="generate", unit="view",
                      disable=not progress))
    return time.perf_counter() - t0
