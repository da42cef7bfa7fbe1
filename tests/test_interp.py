import numpy as np
import pytest

from mi_btf import interp, sampling


@pytest.fixture(scope="module", params=["ubo2003", "ubo2014", "random"])
def tri_dirs(request):
    if request.param == "random":
        rng = np.random.default_rng(3)
        d = rng.normal(size=(60, 3))
        d[:, 2] = np.abs(d[:, 2]) + 0.2
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d = d.astype(np.float32)
    else:
        d = sampling.directions(request.param)
    return interp.triangulate(d), d


def hemisphere(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 3))
    q[:, 2] = np.abs(q[:, 2])
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_sampling_counts():
    assert sampling.directions("ubo2003").shape == (81, 3)
    assert sampling.directions("ubo2014").shape == (151, 3)
    th, ph = sampling.dirs_to_angles(sampling.directions("ubo2003"))
    assert sorted(set(np.round(th).astype(int))) == [0, 15, 30, 45, 60, 75]
    assert np.sum(np.round(th) == 75) == 24 and ph[np.round(th) == 75].min() == pytest.approx(0, abs=1e-4)


def test_located_triangle_contains_query(tri_dirs):
    tri, _ = tri_dirs
    q = hemisphere(100_000)
    t = interp.locate(tri, q)
    s = np.einsum("nk,nik->ni", q, tri.planes[t].astype(np.float64))
    assert s.min() > -1e-6          # inside (or on an edge of) the cone of its triangle


def test_weights_against_determinant_formula(tri_dirs):
    tri, _ = tri_dirs
    q = hemisphere(2000, 1)
    t = interp.locate(tri, q)
    w = interp.hh_weights(tri, t, q)
    v = tri.verts[t].astype(np.float64)
    det = lambda a, b, c: np.abs(np.einsum("ni,ni->n", a, np.cross(b, c)))
    ref = np.stack([det(q, v[:, 1], v[:, 2]), det(v[:, 0], q, v[:, 2]), det(v[:, 0], v[:, 1], q)], axis=1)
    ref /= ref.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(w, ref, atol=1e-6)
    assert w.min() >= 0
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    # the weights reproduce the query on the triangle's plane (barycentric of the central projection)
    x = np.einsum("ni,nij->nj", w, v)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    np.testing.assert_allclose(x, q, atol=1e-5)


def test_measured_directions_exact(tri_dirs):
    tri, d = tri_dirs
    idx, w = interp.lookup(tri, d)
    top = np.argmax(w, axis=1)
    assert np.array_equal(idx[np.arange(len(d)), top], np.arange(len(d)))
    assert np.abs(w.max(axis=1) - 1).max() < 1e-5     # float32 edge normals


def test_continuous_across_every_edge(tri_dirs):
    """Probe both sides of every interior edge: the blended weights per measured
    direction must agree to first order in the offset."""
    tri, d = tri_dirs
    n_dirs = len(d)
    eps = 1e-6
    worst = 0.0
    for t in range(tri.n_triangles):
        for i in range(3):
            if tri.adj[t, i] < 0:
                continue
            a, b = tri.verts[t, (i + 1) % 3].astype(np.float64), tri.verts[t, (i + 2) % 3].astype(np.float64)
            for f in (0.25, 0.5, 0.75):
                m = (1 - f) * a + f * b
                m /= np.linalg.norm(m)
                nrm = tri.planes[t, i].astype(np.float64)
                nrm /= np.linalg.norm(nrm)
                sides = np.stack([m + eps * nrm, m - eps * nrm])
                sides /= np.linalg.norm(sides, axis=1, keepdims=True)
                idx, w = interp.lookup(tri, sides)
                dense = np.zeros((2, n_dirs))
                np.add.at(dense, (np.repeat([0, 1], 3), idx.ravel()), w.ravel())
                worst = max(worst, np.abs(dense[0] - dense[1]).max())
    assert worst < 1e-4


def test_below_horizon_extension_is_continuous(tri_dirs):
    tri, d = tri_dirs
    phi = np.linspace(0, 2 * np.pi, 721)
    dense = []
    for theta in np.radians([80.0, 89.9, 90.0, 95.0]):
        q = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.full_like(phi, np.cos(theta))], 1)
        idx, w = interp.lookup(tri, q)
        m = np.zeros((len(q), len(d)))
        np.add.at(m, (np.repeat(np.arange(len(q)), 3), idx.ravel()), w.ravel())
        dense.append(m)
        # continuous in azimuth
        assert np.abs(np.diff(m, axis=0)).sum(axis=1).max() < 0.2
    # below the horizon equals at the horizon
    np.testing.assert_allclose(dense[2], dense[3], atol=1e-9)
    np.testing.assert_allclose(dense[1], dense[2], atol=5e-3)


def test_walk_is_rarely_long(tri_dirs):
    tri, _ = tri_dirs
    q = hemisphere(20000, 5)
    row, col = interp.grid_cell(tri.grid.shape[0], q)
    t = tri.grid[row, col]
    s = np.einsum("nk,nik->ni", q, tri.planes[t].astype(np.float64))
    assert np.mean(s.min(axis=1) >= 0) > 0.8      # most queries need no step at all
    _, moved = interp._walk(tri.planes.astype(np.float64), tri.adj, t.astype(np.int64), q, interp.WALK_STEPS)
    assert moved.max() <= interp.WALK_STEPS - 2  # margin left


def test_rejects_bad_directions():
    with pytest.raises(ValueError, match="horizon"):
        interp.triangulate(np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0], [0.6, 0.0, 0.8]]))
    with pytest.raises(ValueError, match="surround"):
        interp.triangulate(np.array([[0.6, 0, 0.8], [0.6, 0.1, 0.7937], [0.5, 0.3, 0.8124]]))


def test_refined_grid_finds_the_same_triangles_in_fewer_steps(tri_dirs):
    tri, _ = tri_dirs
    fine = interp.refine_grid(tri, 256)
    assert fine.grid.shape == (256, 256) and interp.refine_grid(tri, 32) is tri
    q = hemisphere(50_000, 2)
    planes = tri.planes.astype(np.float64)
    steps = {}
    for name, t in (("coarse", tri), ("fine", fine)):
        row, col = interp.grid_cell(t.grid.shape[0], q)
        found, moved = interp._walk(planes, t.adj, t.grid[row, col].astype(np.int64), q, interp.WALK_STEPS)
        steps[name] = moved.mean()
        s = np.einsum("nk,nik->ni", q, planes[found])
        assert s.min() > -1e-6                     # both end in a triangle that contains q
    assert steps["fine"] < 0.5 * steps["coarse"]


def test_to_hemisphere_normalises_clamps_and_copies():
    """Non-unit vectors are normalised, those below the horizon moved onto it, the zero
    vector and -z go to +z, in float64 whatever the input, and the input is not touched."""
    q = np.array([[0, 0, 0], [0, 0, -2], [3, 0, 4], [1, 2, -5], [1e-7, 0, 1]], np.float32)
    want = np.array([[0, 0, 1], [0, 0, 1], [0.6, 0, 0.8], [1 / 5 ** 0.5, 2 / 5 ** 0.5, 0], [1e-7, 0, 1]])
    x = float(np.float32(1e-7))
    want[4] = np.array([x, 0, 1]) / np.hypot(x, 1.0)
    for arr in (q, q.astype(np.float64), q.tolist()):
        before = np.array(arr, copy=True)
        got = interp.to_hemisphere(arr)
        assert got.dtype == np.float64 and got.shape == (5, 3)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
        assert np.array_equal(np.asarray(arr), before)                       # the caller's array is untouched
    assert interp.to_hemisphere([0.0, 0.0, 2.0]).tolist() == [[0.0, 0.0, 1.0]]


def test_parabolic_map_is_float64_and_inverts():
    """(x, y) / (1 + z) mapped to [0, 1]², computed in float64 from float32 input, and
    :func:`from_parabolic` is its inverse (points outside the disk go to the horizon)."""
    d = hemisphere(1000, seed=5).astype(np.float32)
    uv = interp.parabolic(d)
    d64 = d.astype(np.float64)
    assert uv.dtype == np.float64
    np.testing.assert_allclose(uv, 0.5 + 0.5 * d64[:, :2] / (1 + d64[:, 2:3]), rtol=0, atol=1e-15)
    unit = hemisphere(1000, seed=5)
    np.testing.assert_allclose(interp.from_parabolic(interp.parabolic(unit)), unit, atol=1e-12)
    back = interp.from_parabolic(uv.astype(np.float32))
    assert back.dtype == np.float64
    np.testing.assert_allclose(back, interp.from_parabolic(uv.astype(np.float32).astype(np.float64)), rtol=0,
                               atol=1e-15)
    far = interp.from_parabolic([[1.0, 0.5], [0.5, -3.0], [0.95, 0.95], [0.0, 0.0]])    # on, far and just outside
    h = np.sqrt(0.5)
    np.testing.assert_allclose(far, [[1, 0, 0], [0, -1, 0], [h, h, 0], [-h, -h, 0]], atol=1e-12)


def test_refined_grid_is_int32_and_coarser_sizes_keep_the_grid(tri_dirs):
    tri, _ = tri_dirs
    g = tri.grid.shape[0]
    fine = interp.refine_grid(tri, 2 * g)
    assert fine.grid.dtype == np.int32 and fine.grid.shape == (2 * g, 2 * g)
    assert interp.refine_grid(tri, g // 2) is tri


def _random_cap(rng, n):
    """n random directions down to 1° above the horizon, with a ring at 80° around the normal."""
    q = rng.normal(size=(n, 3))
    q[:, 2] = np.abs(q[:, 2]) + 0.02
    ring = rng.uniform(0, 2 * np.pi) + np.arange(5) * 2 * np.pi / 5
    r = np.stack([np.sin(np.radians(80)) * np.cos(ring), np.sin(np.radians(80)) * np.sin(ring),
                  np.full(5, np.cos(np.radians(80)))], axis=1)
    q = np.vstack([q, r])
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _solid_angle(v):
    """Solid angles (T,) of spherical triangles with unit vertices v (T, 3, 3) (Van Oosterom–Strackee)."""
    a, b, c = v[:, 0], v[:, 1], v[:, 2]
    num = np.abs(np.einsum("ij,ij->i", a, np.cross(b, c)))
    den = 1 + np.einsum("ij,ij->i", a, b) + np.einsum("ij,ij->i", b, c) + np.einsum("ij,ij->i", c, a)
    return 2 * np.arctan2(num, den)


def check_triangulation(tri, d, what=""):
    """An oracle that shares nothing with the construction: the triangles tile the hemisphere
    (solid angles sum to 2π, every edge shared by two triangles or on the horizon), the
    measured ones are Delaunay (no measured direction inside any triangle's circumcircle), the
    horizon vertices lie at z = 0 under their measured twins, and each cell of the grid holds
    the triangle that contains the cell's centre."""
    d = np.asarray(d, np.float64)
    v = np.asarray(tri.verts, np.float64) if tri.verts is not None else None
    if v is None:                                   # a file's tables: vertices from the planes
        n = np.asarray(tri.planes, np.float64)      # rows b x c, c x a, a x b: a ∝ (c x a) x (a x b)
        v = np.stack([np.cross(n[:, 1], n[:, 2]), np.cross(n[:, 2], n[:, 0]), np.cross(n[:, 0], n[:, 1])], axis=1)
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
    assert _solid_angle(v).sum() == pytest.approx(2 * np.pi, rel=1e-5), what
    hor = np.abs(v[:, :, 2]) < 1e-6
    for t in range(len(v)):
        for i in range(3):
            a, b = (i + 1) % 3, (i + 2) % 3
            if hor[t, a] and hor[t, b]:
                assert tri.adj[t, i] == -1
            else:
                u = tri.adj[t, i]
                assert u >= 0 and {tuple(v[t, a].round(5)), tuple(v[t, b].round(5))} <= {
                    tuple(x) for x in v[u].round(5)}, (what, t, i)
    twin = d[np.asarray(tri.index)]
    flat = twin.copy()
    flat[..., 2] = 0
    with np.errstate(invalid="ignore"):             # the zenith flattens to 0 / 0; it is never a twin
        flat /= np.linalg.norm(flat, axis=-1, keepdims=True)
    np.testing.assert_allclose(v[hor], flat[hor], atol=1e-5)
    np.testing.assert_allclose(v[~hor], twin[~hor], atol=1e-5)
    cap = ~hor.any(axis=1)
    n = np.cross(v[cap, 1] - v[cap, 0], v[cap, 2] - v[cap, 0])
    n *= np.sign(np.einsum("ij,ij->i", n, v[cap, 0]))[:, None]
    assert (d @ n.T - np.einsum("ij,ij->i", n, v[cap, 0])).max() < 1e-5, what
    g = tri.grid.shape[0]
    c = (np.arange(g) + 0.5) / g
    cu, cv = np.meshgrid(c, c)
    centres = interp.from_parabolic(np.stack([cu.ravel(), cv.ravel()], axis=1))
    s = np.einsum("nk,nik->ni", centres, np.asarray(tri.planes, np.float64)[np.asarray(tri.grid).ravel()])
    assert s.min() > -1e-6, what


def test_triangulation_against_its_definition():
    """:func:`check_triangulation` on 30 random direction sets reaching 1° above the horizon."""
    rng = np.random.default_rng(11)
    for trial in range(30):
        d = _random_cap(rng, int(rng.integers(6, 40)))
        check_triangulation(interp.triangulate(d), d, trial)


def test_file_tables_meet_the_definition():
    """The tables of the shipped sample file, read back, rebuilt from its direction lists alone:
    the same triangles, and the definition holds for the file's own tables."""
    from pathlib import Path
    from mi_btf.packed import read_packed
    p = read_packed(Path(__file__).resolve().parent.parent / "scenes" / "materials" / "cloth.btfz")
    for tri, dirs in ((p.view_tri, p.view_dirs), (p.light_tri, p.light_dirs)):
        check_triangulation(tri, dirs, "file")
        ref = interp.triangulate(dirs, tri.grid.shape[0])
        for k in ("planes", "index", "adj", "grid"):
            assert np.array_equal(np.asarray(getattr(tri, k)), getattr(ref, k)), k


def test_grid_cell_is_the_cell_of_the_parabolic_map():
    """Directions at the centres of the cells of an 8 x 8 parabolic map (row = y, column = x),
    border cells included, land in those cells."""
    g = 8
    c = (np.arange(g) + 0.5) / g
    cu, cv = np.meshgrid(c, c)
    inside = (2 * cu - 1) ** 2 + (2 * cv - 1) ** 2 < 1
    d = interp.from_parabolic(np.stack([cu[inside], cv[inside]], axis=1))
    row, col = interp.grid_cell(g, d)
    rows, cols = np.nonzero(inside)
    assert np.array_equal(row, rows) and np.array_equal(col, cols) and row.min() == 0 and col.min() == 0


def test_duplicate_direction_is_named():
    d = sampling.directions("ubo2003").copy()
    d[5] = d[6]
    with pytest.raises(ValueError, match="some measured directions are not hull vertices"):
        interp.triangulate(d)
