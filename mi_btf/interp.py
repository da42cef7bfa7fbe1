r"""Hatka–Haindl interpolation between measured directions.

The measured directions of one hemisphere are triangulated once (spherical
Delaunay: the convex hull of the unit vectors). A *horizon ring* of virtual
vertices closes the cap: every measured direction on the border of the cap
(for UBO2003 the 24 directions at θ = 75°) gets a copy pushed down to θ = 90°
at the same azimuth, which carries the value of its measured twin. The value is
thus extended continuously below the lowest measured inclination, constant
along each meridian and interpolated in azimuth. Query directions below the
horizon are first clamped onto it (z = 0). On the light side the blend is of the
apparent BRDF, value / cos θ_light, times the query's cosine (:func:`cosine_weights`),
so that the extension does not gain energy.

For a query P inside the spherical triangle P1 P2 P3 the weights are the
volumes of the tetrahedra with the origin O opposite each vertex,

.. math::

    w_1 \propto |\det(P, P_2, P_3)|, \quad
    w_2 \propto |\det(P_1, P, P_3)|, \quad
    w_3 \propto |\det(P_1, P_2, P)|, \qquad \textstyle\sum w_i = 1,

which are the barycentric coordinates of the point where the ray O→P meets
the plane of the triangle. ``det(P, P2, P3) = P · (P2 × P3)``, so each
triangle stores its three *edge normals* ``n_i`` (cross products of the two
vertices other than ``i``) and ``s_i = P · n_i``; ``s_i >= 0`` for all ``i``
exactly when P lies in the triangle's cone.

Locating the triangle needs no search: a grid over the parabolic map
``(x, y) / (1 + z)`` of the hemisphere stores the triangle that contains each
cell centre; from there a visibility walk moves across the edge with the most
negative ``s_i``, for at most :data:`WALK_STEPS` steps (near a vertex shared by
many triangles the walk circles it, so a few queries need 3–5 steps). This module is the
reference that the drjit and GLSL decoders follow line by line.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import ConvexHull

#: Most steps of the visibility walk from the grid's triangle. A walk stops as
#: soon as the query is inside; over 3·10⁵ random queries the built-in
#: samplings need at most 5 steps, 99 % need at most 1.
WALK_STEPS = 8
#: Cells per side of the parabolic-map grid.
GRID_SIZE = 64


@dataclass(frozen=True)
class Triangulation:
    """Triangulated hemisphere of measured directions, in table form.

    planes: (T, 3, 3) float32, edge normal ``n_i`` of each triangle (row i
        is the cross product of the two vertices other than vertex i).
    index:  (T, 3) int32, measured direction index of each vertex.
    adj:    (T, 3) int32, triangle across the edge opposite vertex i, -1 if none.
    grid:   (G, G) int32, triangle containing the centre of each parabolic
        map cell; row = map y, column = map x.
    verts:  (T, 3, 3) float32, vertex positions (unit vectors), for tests and
        plots; decoders need only the four tables above.
    """

    planes: np.ndarray
    index: np.ndarray
    adj: np.ndarray
    grid: np.ndarray
    verts: np.ndarray

    @property
    def n_triangles(self) -> int:
        return int(self.index.shape[0])


def to_hemisphere(d) -> np.ndarray:
    """(N, 3) float64 unit vectors with z clamped to >= 0 (directions below the
    horizon are moved onto it; the zero vector and -z map to +z)."""
    d = np.array(d, dtype=np.float64, copy=True).reshape(-1, 3)
    d[:, 2] = np.maximum(d[:, 2], 0.0)
    n = np.linalg.norm(d, axis=1)
    bad = n < 1e-12
    d[bad] = (0.0, 0.0, 1.0)
    n[bad] = 1.0
    return d / n[:, None]


def parabolic(d) -> np.ndarray:
    """(N, 2) parabolic-map coordinates in [0, 1]² of upper-hemisphere unit
    vectors: ``0.5 + 0.5 (x, y) / (1 + z)`` (the horizon is the unit circle)."""
    d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
    return 0.5 + 0.5 * d[:, :2] / (1.0 + d[:, 2:3])


def from_parabolic(uv) -> np.ndarray:
    """Inverse of :func:`parabolic`; points outside the disk go to the horizon."""
    p = 2.0 * np.asarray(uv, dtype=np.float64).reshape(-1, 2) - 1.0
    r2 = np.sum(p * p, axis=1)
    scale = np.where(r2 > 1.0, 1.0 / np.sqrt(np.maximum(r2, 1e-300)), 1.0)
    p = p * scale[:, None]
    r2 = np.minimum(r2, 1.0)
    return np.concatenate([2.0 * p, (1.0 - r2)[:, None]], axis=1) / (1.0 + r2)[:, None]


def _edge_normals(v) -> np.ndarray:
    """(T, 3, 3) edge normals of triangles with vertices v (T, 3, 3)."""
    a, b, c = v[:, 0], v[:, 1], v[:, 2]
    return np.stack([np.cross(b, c), np.cross(c, a), np.cross(a, b)], axis=1)


def triangulate(dirs, grid_size: int = GRID_SIZE) -> Triangulation:
    """Triangulate (N, 3) measured unit directions (z > 0) with a horizon ring."""
    from .sampling import check_directions

    pts = check_directions(dirs).astype(np.float64)
    n = len(pts)
    # The cap: hull facets of the measured directions that the south pole does
    # not see; the facets through the south pole name the border edges.
    hull = ConvexHull(np.vstack([pts, [[0.0, 0.0, -1.0]]]))
    through_s = np.any(hull.simplices == n, axis=1)
    cap = hull.simplices[~through_s]
    if not np.all(np.isin(np.arange(n), cap)):
        raise ValueError("triangulation failed: some measured directions are not hull vertices")
    rim = np.sort(hull.simplices[through_s], axis=1)[:, :2]     # border edges (the south pole is id n)
    border = np.unique(rim)
    horizon = pts[border].copy()
    horizon[:, 2] = 0.0
    horizon /= np.linalg.norm(horizon, axis=1, keepdims=True)
    h_of = {int(b): n + i for i, b in enumerate(border)}
    # Skirt: each border edge (a, b) and the horizon copies (ha, hb) below it
    # span exactly the directions between the meridians of a and b under the
    # border arc; the quad is split into two triangles.
    skirt = [t for a_, b_ in rim for t in ((a_, b_, h_of[b_]), (a_, h_of[b_], h_of[a_]))]
    allp = np.vstack([pts, horizon])
    to_measured = np.concatenate([np.arange(n), border])
    simp = np.vstack([cap, np.asarray(skirt, dtype=cap.dtype)])
    v = allp[simp]
    flip = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])) < 0
    simp[flip] = simp[flip][:, [0, 2, 1]]
    v = allp[simp]
    zen = _edge_normals(allp[cap]) @ np.array([0.0, 0.0, 1.0])
    zen = np.where(np.einsum("ij,ij->i", allp[cap][:, 0], np.cross(allp[cap][:, 1], allp[cap][:, 2]))[:, None] < 0,
                   -zen, zen)
    if not np.any(zen.min(axis=1) >= -1e-9):
        raise ValueError("the measured directions must surround the surface normal (z axis)")

    t_count = len(simp)
    adj = np.full((t_count, 3), -1, dtype=np.int64)
    edges: dict[tuple[int, int], tuple[int, int]] = {}
    for t in range(t_count):
        for i in range(3):
            e = tuple(sorted((int(simp[t, (i + 1) % 3]), int(simp[t, (i + 2) % 3]))))
            if e in edges:
                t2, i2 = edges.pop(e)
                adj[t, i], adj[t2, i2] = t2, t
            else:
                edges[e] = (t, i)

    planes = _edge_normals(v)
    grid = _build_grid(planes, grid_size)
    return Triangulation(
        planes=planes.astype(np.float32),
        index=to_measured[simp].astype(np.int32),
        adj=adj.astype(np.int32),
        grid=grid.astype(np.int32),
        verts=v.astype(np.float32),
    )


def _walk(planes, adj, t, d, steps):
    """Visibility walk from triangles t (N,) towards directions d (N, 3);
    returns the final triangles and the number of steps each one moved."""
    moved = np.zeros(len(t), dtype=np.int64)
    for _ in range(steps):
        s = np.einsum("nk,nik->ni", d, planes[t])
        worst = np.argmin(s, axis=1)
        nxt = adj[t, worst]
        move = (s[np.arange(len(t)), worst] < 0.0) & (nxt >= 0)
        t = np.where(move, nxt, t)
        moved += move
    return t, moved


def _build_grid(planes, g: int) -> np.ndarray:
    """(g, g) triangle containing the centre of each parabolic-map cell."""
    c = (np.arange(g) + 0.5) / g
    cu, cv = np.meshgrid(c, c)                                   # row = y, column = x
    centres = from_parabolic(np.stack([cu.ravel(), cv.ravel()], axis=1))
    s = np.einsum("nk,tik->nti", centres, planes)
    return np.argmax(s.min(axis=2), axis=1).reshape(g, g)


def refine_grid(tri: Triangulation, grid_size: int) -> Triangulation:
    """The same triangulation with a finer (grid_size, grid_size) start grid: each cell
    holds the triangle that :func:`locate` finds for its centre. Lookups end in the same
    triangles, after fewer walk steps (cosine-distributed directions: 14 % of them walk
    with G = 64, 4 % with G = 256)."""
    g = int(grid_size)
    if g <= tri.grid.shape[0]:
        return tri
    c = (np.arange(g) + 0.5) / g
    cu, cv = np.meshgrid(c, c)                                   # row = y, column = x
    centres = from_parabolic(np.stack([cu.ravel(), cv.ravel()], axis=1))
    return replace(tri, grid=locate(tri, centres).reshape(g, g).astype(np.int32))


def grid_cell(grid_size: int, d) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of the grid cell of hemisphere directions d (N, 3)."""
    uv = parabolic(d)
    cell = np.clip(np.floor(uv * grid_size), 0, grid_size - 1).astype(np.int64)
    return cell[:, 1], cell[:, 0]


def locate(tri: Triangulation, d) -> np.ndarray:
    """(N,) int64 triangle containing each hemisphere direction (N, 3): grid
    lookup, then :data:`WALK_STEPS` steps of the visibility walk."""
    d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
    row, col = grid_cell(tri.grid.shape[0], d)
    t = tri.grid[row, col].astype(np.int64)
    return _walk(tri.planes.astype(np.float64), tri.adj, t, d, WALK_STEPS)[0]


def hh_weights(tri: Triangulation, t, d) -> np.ndarray:
    """(N, 3) float64 Hatka–Haindl weights of directions d (N, 3) in triangles t."""
    d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
    s = np.abs(np.einsum("nk,nik->ni", d, tri.planes[np.asarray(t)].astype(np.float64)))
    total = s.sum(axis=1, keepdims=True)
    return s / np.maximum(total, 1e-30)


def cosine_weights(idx, w, d, dirs) -> np.ndarray:
    r"""(N, 3) light weights that blend the apparent BRDF, not the value.

    A stored value already holds cos θ_light. Blending values would hold the value of
    the last measured ring up to the horizon (energy gain: ×3 at 85° for a Lambertian);
    instead the decoders blend :math:`A_b / \cos θ_b` and multiply by the query's cosine,

    .. math:: \hat A(d) = \cos θ_d \sum_b w_b\, A_b / \cos θ_b
              = \sum_b w'_b A_b, \qquad w'_b = w_b \cos θ_d / \cos θ_b,

    where b runs over the triangle's vertices and θ_b is the inclination of the measured
    direction ``idx_b`` (for a horizon vertex: its measured twin). Exact for a Lambertian,
    continuous, and 0 at the horizon.

    idx (N, 3) measured indices and w (N, 3) weights from :func:`lookup`; d (N, 3) the query
    directions; dirs (M, 3) the measured unit directions (z > 0).
    """
    z = to_hemisphere(d)[:, 2:3]
    return w * z / np.asarray(dirs, np.float64)[np.asarray(idx), 2]


def lookup(tri: Triangulation, d) -> tuple[np.ndarray, np.ndarray]:
    """Measured indices (N, 3) int64 and weights (N, 3) float64 for directions
    d (N, 3) in the local frame (any direction; below-horizon ones are clamped)."""
    d = to_hemisphere(d)
    t = locate(tri, d)
    return tri.index[t].astype(np.int64), hh_weights(tri, t, d)
