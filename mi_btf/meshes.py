"""Meshes with UVs for BTF scenes (built with numpy, written with trimesh).

Every mesh carries texture coordinates whose u direction is continuous and
consistent (dp/du never flips), because a BTF's azimuths are measured from
the texture u axis.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def grid_faces(nu: int, nv: int) -> np.ndarray:
    """(2·nu·nv, 3) triangles of an (nv+1) × (nu+1) vertex grid (row-major, counter-clockwise)."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv))
    a = (j * (nu + 1) + i).ravel()
    b, c, d = a + 1, a + nu + 1, a + nu + 2
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int64)


def plane(size: float = 2.0, n: int = 1):
    """Square in z = 0 centred at the origin: vertices (N, 3), faces, uv (N, 2) in [0, 1]
    with u along +x and v along +y; normal +z."""
    c = np.linspace(0.0, 1.0, n + 1)
    u, v = np.meshgrid(c, c)
    verts = np.stack([(u - 0.5) * size, (v - 0.5) * size, np.zeros_like(u)], -1).reshape(-1, 3)
    return verts, grid_faces(n, n), np.stack([u, v], -1).reshape(-1, 2)


def uv_sphere(radius: float = 1.0, n_lon: int = 96, n_lat: int = 48):
    """Latitude-longitude sphere: u = longitude / 2π (east), v = colatitude / π (from the
    south pole), with a seam column of duplicated vertices so u stays continuous."""
    lon = np.linspace(0.0, 2 * np.pi, n_lon + 1)
    lat = np.linspace(0.0, np.pi, n_lat + 1)              # from the south pole
    ph, th = np.meshgrid(lon, lat)
    verts = radius * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)], -1).reshape(-1, 3)
    uv = np.stack([ph / (2 * np.pi), th / np.pi], -1).reshape(-1, 2)
    faces = grid_faces(n_lon, n_lat)
    p = verts[faces]
    area = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return verts, faces[area > 1e-12], uv


def draped_cloth(size: float = 2.4, n: int = 120, radius: float = 0.6, folds: int = 7, seed: int = 0):
    """A square cloth hanging over a sphere of `radius` at the origin: flat on top, falling
    in `folds` soft folds around it. uv = the cloth's undeformed (x, y) in [0, 1]²."""
    rng = np.random.default_rng(seed)
    c = np.linspace(0.0, 1.0, n + 1)
    u, v = np.meshgrid(c, c)
    x, y = (u - 0.5) * size, (v - 0.5) * size
    r = np.hypot(x, y)
    phi = np.arctan2(y, x)
    # arc length from the top -> point on the sphere, then straight down (hanging)
    s_cap = radius * np.pi / 2
    ang = np.minimum(r, s_cap) / radius
    below = np.maximum(r - s_cap, 0.0)
    rr = radius * np.sin(ang)
    zz = radius * np.cos(ang) - below
    # folds grow as the cloth hangs, shortening the radius where it gathers
    phase = rng.random() * 2 * np.pi
    amp = 0.12 * np.tanh(below / 0.3)
    rr = rr + amp * np.sin(folds * phi + phase) + 0.05 * np.tanh(below / 0.2)
    verts = np.stack([rr * np.cos(phi), rr * np.sin(phi), zz], -1).reshape(-1, 3)
    return verts, grid_faces(n, n), np.stack([u, v], -1).reshape(-1, 2)


def to_trimesh(verts, faces, uv):
    """A trimesh.Trimesh with texture coordinates, vertices kept as given."""
    import trimesh
    m = trimesh.Trimesh(np.asarray(verts, np.float64), np.asarray(faces), process=False)
    m.visual = trimesh.visual.TextureVisuals(uv=np.asarray(uv, np.float64))
    return m


def write_ply(path, verts, faces, uv) -> Path:
    """Binary PLY with per-vertex texture coordinates (s, t), written atomically."""
    import trimesh
    from .atomic import atomic_path
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(trimesh.exchange.ply.export_ply(to_trimesh(verts, faces, uv), encoding="binary",
                                                              vertex_normal=True))
    return Path(path)


def to_glb(verts, faces, uv) -> bytes:
    """glTF binary of one textured mesh (trimesh writes glTF's v-down texture coordinates)."""
    import trimesh
    return trimesh.exchange.gltf.export_glb(trimesh.Scene(to_trimesh(verts, faces, uv)), include_normals=True)


def sky(width: int = 128, height: int = 64) -> np.ndarray:
    """(H, W, 3) float32 lat-long environment: blue sky, warm horizon, dim ground."""
    v = (np.arange(height) + 0.5) / height
    vv = np.repeat(v[:, None], width, axis=1)
    elev = (0.5 - vv) * np.pi                          # +π/2 at the top row
    up = np.clip(np.sin(elev), 0, 1)[..., None]
    sky_c = (1 - up) * np.array([1.0, 0.85, 0.7]) + up * np.array([0.35, 0.55, 1.0])
    ground = np.array([0.18, 0.16, 0.14])
    img = np.where((elev > 0)[..., None], sky_c, ground)
    return (0.8 * img).astype(np.float32)


def standard_meshes() -> dict[str, tuple]:
    """name -> (verts, faces, uv) of the meshes the scenes and the web viewer use."""
    return {"plane": plane(2.0, 1), "sphere": uv_sphere(), "cloth": draped_cloth()}


def mitsuba_mesh(name: str, verts, faces, uv, bsdf):
    """A Mitsuba mesh with texture coordinates from numpy arrays; `bsdf` is a loaded
    BSDF or a dict for ``mi.load_dict``."""
    import mitsuba as mi
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf) if isinstance(bsdf, dict) else bsdf
    mesh = mi.Mesh(name, len(verts), len(faces), props=props, has_vertex_normals=False, has_vertex_texcoords=True)
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(np.asarray(verts, np.float32).ravel())
    p["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    p["vertex_texcoords"] = mi.Float(np.asarray(uv, np.float32).ravel())
    p.update()
    return mesh


def build_assets(folder) -> list[Path]:
    """Write the meshes and the environment map the scenes in ``scenes/`` use."""
    from .imageio import write_exr
    folder = Path(folder)
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    out = [write_ply(folder / "meshes" / f"{name}.ply", *mesh) for name, mesh in standard_meshes().items()]
    out.append(write_exr(folder / "sky.exr", sky()))
    return out
