import numpy as np
import pytest

from mi_btf import raw as rawm
from mi_btf import sampling


def low_rank_values(rank: int, views: int, lights: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    """(V, Lt, H, W, 3) float32 BTF of exact rank `rank + 1` in the per-texel arrangement."""
    rng = np.random.default_rng(seed)
    u = rng.random((rank + 1, h * w))
    r = rng.random((rank + 1, views, lights, 3)) / (rank + 1)
    return np.einsum("kx,kvlc->vlxc", u, r).reshape(views, lights, h, w, 3).astype(np.float32)


@pytest.fixture(scope="session")
def ubo():
    return sampling.directions("ubo2003")


@pytest.fixture(scope="session")
def low_rank_raw(tmp_path_factory, ubo):
    path = tmp_path_factory.mktemp("raw") / "lowrank.raw"
    rawm.write_raw(path, low_rank_values(3, 81, 81, 12, 10), ubo, ubo, meta={"source": {"kind": "test"}})
    return path


@pytest.fixture(scope="session")
def variant():
    from mi_btf.env import set_variant
    return set_variant()


@pytest.fixture(scope="session")
def cloth_raw(tmp_path_factory, variant):
    """The cloth sample material at 16² texels, 81 x 81 directions (about 3 s)."""
    from mi_btf.synth.render import synth_raw
    path = tmp_path_factory.mktemp("synth") / "cloth16.raw"
    synth_raw("cloth", path, res=16, spp=4, seed=1, mesh_res=64, progress=False)
    return path
