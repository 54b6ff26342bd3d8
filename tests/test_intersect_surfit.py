"""SURFIT (seed §5.1, Fig. 7) and search-space normalisation (§7.7.2) on synthetic manifolds
whose mutual intersections are known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from sfmcal.errors import CalibrationError
from sfmcal.intersect import normalise
from sfmcal.intersect.surfit import (
    distance_to_grid,
    grid_coords_to_params,
    grid_triangles,
    mutual_intersections,
    refine_intersection,
    sum_distance_score,
    surfit_ransac,
)


# ---------------------------------------------------------------- synthetic manifolds


def plane_fn(q, rng, scale=3.0):
    """An affine map [0,1]^2 -> R^3 through q at a random parameter u0; returns (f, u0)."""
    B = np.linalg.qr(rng.normal(size=(3, 3)))[0][:, :2] * scale
    u0 = rng.uniform(0.2, 0.8, 2)
    return (lambda p: q + (p - u0) @ B.T), u0


def sphere_fn(c, r):
    def f(p):
        u, v = np.pi * p[:, 0], 2 * np.pi * p[:, 1]
        return c + r * np.stack([np.sin(u) * np.cos(v), np.sin(u) * np.sin(v), np.cos(u)], axis=1)

    return f


def spheres_through(P1, P2, rng, n=3):
    """n spheres all passing through P1 and P2 (centres on the bisecting plane)."""
    mid, a = (P1 + P2) / 2, (P2 - P1) / np.linalg.norm(P2 - P1)
    out = []
    for _ in range(n):
        w = rng.normal(size=3)
        w -= (w @ a) * a
        c = mid + w / np.linalg.norm(w) * rng.uniform(0.5, 1.5)
        out.append(sphere_fn(c, np.linalg.norm(c - P1)))
    return out


def grid_of(f, n1, n2, wrap2=False):
    u = np.linspace(0, 1, n1)
    v = np.arange(n2) / n2 if wrap2 else np.linspace(0, 1, n2)
    U, V = np.meshgrid(u, v, indexing="ij")
    return f(np.stack([U.ravel(), V.ravel()], axis=1)).reshape(n1, n2, -1)


def grid_normal(g):
    """Unit normal of a planar grid (from its first lattice square)."""
    n = np.cross(g[1, 0] - g[0, 0], g[0, 1] - g[0, 0])
    return n / np.linalg.norm(n)


Q = np.array([0.3, -0.2, 0.1])
P1, P2 = np.array([0.2, 0.1, -0.3]), np.array([-0.4, 0.5, 0.2])


# ---------------------------------------------------------------- normalisation


def test_fit_normalisation_whitens_the_cloud_and_inverts():
    rng = np.random.default_rng(0)
    M = np.array([[5.0, 1.0, 0.0], [0.0, 0.5, 0.2], [0.0, 0.0, 0.05]])
    pts = rng.normal(size=(3000, 3)) @ M.T + np.array([10.0, -3.0, 2.0])
    g1 = pts[:1500].reshape(30, 50, 3).copy()
    g2 = pts[1500:].reshape(50, 30, 3).copy()
    g1[0, :5] = np.nan  # holes are ignored
    A, c = normalise.fit_normalisation([g1, g2])
    y = normalise.apply(normalise.finite_points(np.concatenate([g1.reshape(-1, 3), g2.reshape(-1, 3)])), A, c)
    assert np.allclose(y.mean(axis=0), 0.0, atol=1e-12)
    assert np.allclose(np.cov(y.T, bias=True), np.eye(3), atol=1e-10)
    assert np.allclose(normalise.invert(normalise.apply(g2, A, c), A, c), g2, atol=1e-10)
    assert np.isnan(normalise.apply(g1, A, c)[0, 0]).all()


def test_fit_normalisation_rejects_a_flat_cloud():
    g = np.zeros((10, 10, 3))
    g[..., :2] = np.random.default_rng(1).normal(size=(10, 10, 2))
    with pytest.raises(CalibrationError):
        normalise.fit_normalisation([g])


def test_fit_plane_recovers_the_plane():
    rng = np.random.default_rng(2)
    f, _ = plane_fn(Q, rng)
    g = grid_of(f, 20, 20)
    c, nrm, resid = normalise.fit_plane(g)
    true_n = grid_normal(g)
    assert abs(abs(nrm @ true_n) - 1) < 1e-12
    assert abs((c - Q) @ true_n) < 1e-12
    assert resid < 1e-12


# ---------------------------------------------------------------- triangulation


def test_grid_triangles_follow_the_seed_split_and_skip_holes():
    g = np.arange(3 * 3 * 3, dtype=float).reshape(3, 3, 3)
    T, C = grid_triangles(g)
    assert T.shape == (8, 3, 3)
    # first lower triangle {g[0,0], g[1,0], g[0,1]}; first upper {g[1,1], g[1,0], g[0,1]}
    assert np.array_equal(T[0], np.stack([g[0, 0], g[1, 0], g[0, 1]]))
    assert np.array_equal(T[4], np.stack([g[1, 1], g[1, 0], g[0, 1]]))
    assert np.array_equal(C[4], [[1, 1], [1, 0], [0, 1]])
    g[1, 1] = np.nan  # the centre vertex touches 6 of the 8 triangles
    T2, _ = grid_triangles(g)
    assert len(T2) == 2
    Tw, Cw = grid_triangles(np.ones((4, 5, 3)), wrap=(False, True))
    assert len(Tw) == 3 * 5 * 2 and Cw[..., 1].max() == 5


# ---------------------------------------------------------------- mutual intersections


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_three_planes_meet_exactly_with_grid_coordinates(seed):
    rng = np.random.default_rng(seed)
    fs, u0s = zip(*[plane_fn(Q, rng) for _ in range(3)])
    gs = [grid_of(f, 50, 50) for f in fs]
    res = mutual_intersections(*gs)
    assert len(res) == 1
    assert np.abs(res.points[0] - Q).max() < 1e-9
    params = grid_coords_to_params(res.grid_coords[0], (50, 50))
    assert np.abs(params - np.array(u0s)).max() < 1e-9  # piecewise-linear truth: exact


def test_point_on_a_shared_lattice_vertex_is_reported_once():
    rng = np.random.default_rng(3)
    gs = []
    for _ in range(3):
        f, _ = plane_fn(Q, rng)
        B = np.linalg.qr(rng.normal(size=(3, 3)))[0][:, :2] * 3
        u0 = np.array([20, 31]) / 49.0  # Q exactly on lattice vertex (20, 31)
        gs.append(grid_of(lambda p, B=B, u0=u0: Q + (p - u0) @ B.T, 50, 50))
    res = mutual_intersections(*gs)
    assert len(res) == 1
    assert np.abs(res.points[0] - Q).max() < 1e-9
    assert np.allclose(res.grid_coords[0], [20, 31], atol=1e-6)


def test_two_points_on_wrapped_sphere_grids_then_refined():
    rng = np.random.default_rng(5)
    fs = spheres_through(P1, P2, rng)
    gs = [grid_of(f, 50, 50, wrap2=True) for f in fs]
    res = mutual_intersections(*gs, wrap=(False, True))
    assert len(res) == 2
    d = np.linalg.norm(res.points[:, None] - np.stack([P1, P2])[None], axis=-1)
    assert sorted(d.argmin(axis=1)) == [0, 1]
    assert d.min(axis=1).max() < 0.03  # piecewise-linear bound: ~ r (pi/49)^2
    for gc, truth in zip(res.grid_coords, np.stack([P1, P2])[d.argmin(axis=1)]):
        par = grid_coords_to_params(gc, (50, 50), (False, True))
        pt, _, rms = refine_intersection(fs, par)
        assert np.linalg.norm(pt - truth) < 1e-9 and rms < 1e-9


def test_nan_holes_away_from_and_over_the_point():
    rng = np.random.default_rng(0)
    fs, u0s = zip(*[plane_fn(Q, rng) for _ in range(3)])
    gs = [grid_of(f, 50, 50) for f in fs]
    i0, j0 = np.round(np.array(u0s[0]) * 49).astype(int)
    far = gs[0].copy()
    rows = slice(i0 + 8, i0 + 12) if i0 + 12 < 50 else slice(i0 - 12, i0 - 8)
    far[rows] = np.nan  # a band of holes away from the point
    far[::7, ::5] = np.nan  # and scattered single holes (none at the point's square)
    far[i0 - 1 : i0 + 2, j0 - 1 : j0 + 2] = gs[0][i0 - 1 : i0 + 2, j0 - 1 : j0 + 2]
    res = mutual_intersections(far, gs[1], gs[2])
    assert len(res) == 1 and np.abs(res.points[0] - Q).max() < 1e-9
    holed = gs[0].copy()
    holed[i0 - 2 : i0 + 3, j0 - 2 : j0 + 3] = np.nan
    assert len(mutual_intersections(holed, gs[1], gs[2])) == 0


def test_no_intersection_gives_empty_result():
    rng = np.random.default_rng(4)
    f, _ = plane_fn(Q, rng)
    g = grid_of(f, 30, 30)
    n = grid_normal(g)
    res = mutual_intersections(g, g + 0.5 * n, g + 1.0 * n)  # three parallel planes
    assert len(res) == 0 and res.points.shape == (0, 3)
    assert len(mutual_intersections(np.full((5, 5, 3), np.nan), g, g)) == 0


def test_distance_to_grid_is_exact_for_a_plane():
    rng = np.random.default_rng(6)
    f, _ = plane_fn(Q, rng)
    g = grid_of(f, 20, 20)
    n = grid_normal(g)
    pts = np.stack([Q + 0.25 * n, Q - 0.7 * n, Q])
    assert np.allclose(distance_to_grid(pts, g), [0.25, 0.7, 0.0], atol=1e-12)
    # beyond the patch's corner the distance is to the corner vertex
    corner = g[0, 0] + 2.0 * (g[0, 0] - g[10, 10]) / np.linalg.norm(g[0, 0] - g[10, 10])
    assert abs(distance_to_grid(corner[None], g)[0] - 2.0) < 1e-9


def test_ransac_ranks_the_common_point_first_despite_an_outlier():
    rng = np.random.default_rng(7)
    gs = [grid_of(plane_fn(Q, rng)[0], 30, 30) for _ in range(4)]
    gs.append(grid_of(plane_fn(Q + np.array([0.4, 0.4, -0.3]), rng)[0], 30, 30))
    cands = surfit_ransac(gs, None, np.random.default_rng(0))
    assert len(cands) >= 4
    assert np.abs(cands.points[0] - Q).max() < 1e-9
    # the score of Q is its distance to the outlier alone; every other candidate misses more
    assert abs(cands.scores[0] - distance_to_grid(Q[None], gs[4])[0]) < 1e-9
    far = np.linalg.norm(cands.points - Q, axis=1) > 1e-6
    assert far.any() and cands.scores[far].min() > cands.scores[0] + 0.05
    assert np.all(np.diff(cands.scores) >= 0)
    assert 4 not in cands.triples[0]
    # a caller-supplied goodness is used as given
    s = sum_distance_score(gs[:4])
    c2 = surfit_ransac(gs, lambda p: -s(p), np.random.default_rng(0), n_iters=3)
    assert len(c2) <= 3 * 2 and np.all(np.diff(c2.scores) >= 0)


def test_ransac_needs_three_manifolds():
    with pytest.raises(CalibrationError):
        surfit_ransac([np.zeros((3, 3, 3))] * 2, None, np.random.default_rng(0))


def test_broad_phase_misses_nothing_against_all_pairs_on_bumpy_grids():
    """Piecewise-linear truth: random bumpy height-field grids in three orientations meet many
    times; the hashed broad phase must give exactly the points of the all-pairs computation."""
    from sfmcal.intersect.surfit import _segment_triangle, _triangle_pair_segments

    rng = np.random.default_rng(11)
    n = 12
    u = np.linspace(-1, 1, n)
    U, V = np.meshgrid(u, u, indexing="ij")
    gs = []
    for axes in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        h = 0.5 * rng.normal(size=(n, n))
        g = np.zeros((n, n, 3))
        g[..., axes[0]], g[..., axes[1]], g[..., axes[2]] = U, V, h
        gs.append(g)
    res = mutual_intersections(*gs)
    T = [grid_triangles(g)[0] for g in gs]
    a, b = np.meshgrid(np.arange(len(T[0])), np.arange(len(T[1])), indexing="ij")
    ok, seg = _triangle_pair_segments(T[0][a.ravel()], T[1][b.ravel()])
    seg = seg[ok]
    s, c = np.meshgrid(np.arange(len(seg)), np.arange(len(T[2])), indexing="ij")
    hit, _, pts = _segment_triangle(seg[s.ravel(), 0], seg[s.ravel(), 1], T[2][c.ravel()])
    ref = pts[hit]
    assert len(res) >= 30  # (68 for this seed)
    # every reference point is found and every found point is a reference point
    D = np.linalg.norm(res.points[:, None] - ref[None], axis=-1)
    assert D.min(axis=0).max() < 1e-9 and D.min(axis=1).max() < 1e-9
    # and each lies on all three surfaces
    for g in gs:
        assert distance_to_grid(res.points, g).max() < 1e-9


def test_merging_close_points_matches_the_pairwise_rule():
    """_merge_close (k-d tree) drops every point within tol of an earlier one, as the dense rule."""
    from sfmcal.intersect.surfit import _merge_close

    rng = np.random.default_rng(3)
    centres = rng.normal(size=(40, 3))
    pts = np.concatenate([centres, centres[:25] + rng.normal(0, 1e-4, (25, 3)), rng.normal(size=(30, 3))])
    pts = pts[rng.permutation(len(pts))]
    tol = 1e-3
    D = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    dense = np.flatnonzero(~np.tril(D < tol, k=-1).any(axis=1))
    keep = _merge_close(pts, tol)
    assert np.array_equal(keep, dense) and len(keep) == 70
    assert _merge_close(np.zeros((1, 3)), tol).tolist() == [0]
