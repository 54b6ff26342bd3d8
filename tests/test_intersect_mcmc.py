"""MCMC manifold intersection (seed §5.3, Fig. 9) on synthetic manifolds with known intersections:
2-manifolds in R^3 (modulus case) and 3-manifolds in R^5 (Kruppa case)."""

from __future__ import annotations

import numpy as np
import pytest

from sfmcal.errors import CalibrationError
from sfmcal.intersect.mcmc import mcmc_intersect, simplex_mutual_point
from sfmcal.intersect.surfit import grid_coords_to_params, refine_intersection
from test_intersect_surfit import P1, P2, Q, grid_normal, grid_of, plane_fn, spheres_through


def flat_grid5(q, rng, n, curv=0.0):
    """A 3-manifold [0,1]^3 -> R^5 through q (affine plus a quadratic bend vanishing at u0)."""
    B, u0, w = rng.normal(size=(5, 3)), rng.uniform(0.25, 0.75, 3), rng.normal(size=5)

    def f(p):
        du = p - u0
        return q + du @ B.T + curv * (du**2).sum(axis=1)[:, None] * w

    u = np.linspace(0, 1, n)
    U = np.stack(np.meshgrid(u, u, u, indexing="ij"), axis=-1).reshape(-1, 3)
    return f(U).reshape(n, n, n, 5), f


def test_simplex_mutual_point_of_three_triangles_is_exact():
    rng = np.random.default_rng(0)
    tris = []
    for _ in range(3):
        B = rng.normal(size=(3, 2))
        bary = rng.dirichlet(np.ones(3))
        local = np.array([[0, 0], [1, 0], [0, 1]], float)
        V = Q + (local - bary @ local) @ B.T  # Q at barycentric `bary`
        tris.append(V)
    point, bary, rms = simplex_mutual_point(np.stack(tris))
    assert np.abs(point - Q).max() < 1e-12 and rms < 1e-12
    assert np.allclose(bary.sum(axis=1), 1)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_three_planes_found_exactly(seed):
    rng = np.random.default_rng(10 + seed)
    gs = [grid_of(plane_fn(Q, rng)[0], 50, 50) for _ in range(3)]
    res = mcmc_intersect(gs, np.random.default_rng(seed))
    assert np.abs(res.point - Q).max() < 1e-9
    assert res.n_iterations % 100_000 == 0
    for g, c in zip(gs, res.grid_coords):  # grid coordinates point at Q on every grid
        i, j = np.floor(c).astype(int)
        assert np.linalg.norm(g[i, j] - Q) < 0.2


def test_spheres_with_holes_find_one_of_the_two_points_on_most_seeds():
    rng = np.random.default_rng(5)
    fs = spheres_through(P1, P2, rng)
    gs = [grid_of(f, 50, 50, wrap2=True) for f in fs]
    gs[1][40:, :] = np.nan  # a hole far from both points (near the pole u=1)
    hits = 0
    for seed in range(5):
        try:
            res = mcmc_intersect(gs, np.random.default_rng(seed), wrap=(False, True))
        except CalibrationError:
            continue
        d = min(np.linalg.norm(res.point - P1), np.linalg.norm(res.point - P2))
        assert d < 0.03  # the piecewise-linear bound of a 50x50 sphere grid
        par = grid_coords_to_params(res.grid_coords, (50, 50), (False, True))
        pt, _, _ = refine_intersection(fs, par)
        hits += min(np.linalg.norm(pt - P1), np.linalg.norm(pt - P2)) < 1e-9
    assert hits >= 4


def test_no_intersection_raises():
    rng = np.random.default_rng(4)
    g = grid_of(plane_fn(Q, rng)[0], 20, 20)
    n = grid_normal(g)
    with pytest.raises(CalibrationError):
        mcmc_intersect([g, g + 0.5 * n, g + n], np.random.default_rng(0), n_chains=50, n_steps=100, max_restarts=1)


def test_kruppa_case_flats_in_r5():
    rng = np.random.default_rng(1)
    q = rng.normal(size=5) * 0.3
    gs = [flat_grid5(q, rng, 12)[0] for _ in range(3)]
    res = mcmc_intersect(gs, np.random.default_rng(0))
    assert np.abs(res.point - q).max() < 1e-9
    assert res.grid_coords.shape == (3, 3)


def test_kruppa_case_curved_in_r5_then_refined():
    rng = np.random.default_rng(2)
    q = rng.normal(size=5) * 0.3
    made = [flat_grid5(q, rng, 16, curv=0.3) for _ in range(3)]
    gs, fs = [m[0] for m in made], [m[1] for m in made]
    ok = 0
    for seed in range(3):
        res = mcmc_intersect(gs, np.random.default_rng(seed), mu=11)
        assert np.abs(res.point - q).max() < 0.01  # nearly-meeting tetrahedra, tolerance-checked
        par = grid_coords_to_params(res.grid_coords, (16, 16, 16))
        pt, _, rms = refine_intersection(fs, par)
        ok += np.abs(pt - q).max() < 1e-8
    assert ok == 3


def test_grids_of_different_sizes_agree_with_surfit():
    from sfmcal.intersect.surfit import mutual_intersections

    rng = np.random.default_rng(3)
    gs = [grid_of(plane_fn(Q, rng)[0], n1, n2) for n1, n2 in [(50, 40), (30, 60), (45, 45)]]
    gs[2][:5] = np.nan
    res = mcmc_intersect(gs, np.random.default_rng(0))
    ref = mutual_intersections(*gs)
    assert len(ref) == 1
    assert np.abs(res.point - Q).max() < 1e-9
    assert np.abs(res.grid_coords - ref.grid_coords[0]).max() < 1e-6
