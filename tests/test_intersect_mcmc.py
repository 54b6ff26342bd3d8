"""MCMC manifold intersection (seed §5.3, Fig. 9) on synthetic manifolds with known intersections:
2-manifolds in R^3 (modulus case) and 3-manifolds in R^5 (Kruppa case)."""

from __future__ import annotations

import numpy as np
import pytest
from test_intersect_surfit import (
    P1,
    P2,
    Q,
    grid_normal,
    grid_of,
    plane_fn,
    spheres_through,
)

from sfmcal.errors import CalibrationError
from sfmcal.intersect.mcmc import (
    _chains_2d,
    _chains_general,
    _finish,
    _finish_first,
    _Lattice,
    _starts_2d,
    _sub_tables,
    _triangle_table,
    mcmc_intersect,
    simplex_mutual_point,
)
from sfmcal.intersect.surfit import grid_coords_to_params, refine_intersection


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
        pt, _, _ = refine_intersection(fs, par)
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


# ----------------------------------------------------------------- the vectorised 2-manifold kernel


def _holey_lattice(rng, wrap=(False, True)):
    gs = [rng.normal(size=(7, 5, 3)), rng.normal(size=(6, 6, 3)), rng.normal(size=(7, 6, 3))]
    gs[1][2, 3] = np.nan
    gs[2][0, :2] = np.nan
    return _Lattice(gs, wrap)


def _table_points(L, T, man, lat, sub, m):
    s1, s2 = L.shape[0] - 1, L.shape[1] - 1
    _, ab, up = _sub_tables(m)
    col = up[sub[:, 0] * m + sub[:, 1]] * 3 * s1 * s2 + (man * s1 + lat[:, 0]) * s2 + lat[:, 1]
    return (T.take(col, axis=2) * ab.take(sub[:, 0] * m + sub[:, 1], axis=1)[:, None]).sum(axis=0).T


def test_triangle_table_gives_the_lattice_positions_and_holes():
    rng = np.random.default_rng(0)
    L = _holey_lattice(rng)
    T = _triangle_table(L)
    m = 7
    man = np.repeat(np.arange(3), 400)
    lat = np.stack([rng.integers(0, L.squares[man, 0]), rng.integers(0, L.squares[man, 1])], axis=1)
    sub = rng.integers(0, m, size=(len(man), 2))
    ref = L.position(man, lat, sub, m)  # Fig. 9 weights on the two triangles
    got = _table_points(L, T, man, lat, sub, m)
    assert np.array_equal(np.isnan(got), np.isnan(ref)) and np.isnan(ref).any()
    assert np.nanmax(np.abs(got - ref)) < 1e-14


def test_starts_are_uniform_over_the_finite_states():
    rng = np.random.default_rng(1)
    L = _holey_lattice(rng)
    T = _triangle_table(L)
    m, C = 3, 60_000
    lat, sub, X = _starts_2d(L, T, np.random.default_rng(2), C, m)
    man = np.tile(np.arange(3), C)
    lat2, sub2 = lat.reshape(-1, 2), sub.reshape(-1, 2)
    assert np.all(lat2 < L.squares[man]) and np.all((sub2 >= 0) & (sub2 < m))
    assert np.all(np.isfinite(X))
    assert np.abs(X.reshape(-1, 3) - L.position(man, lat2, sub2, m)).max() < 1e-14  # the points of these states
    # every finite state of grid 2 is drawn with the same frequency (binomial, 5 sigma)
    n1, n2 = L.squares[2]
    pp, qq, xx, yy = np.meshgrid(np.arange(n1), np.arange(n2), np.arange(m), np.arange(m), indexing="ij")
    every = np.stack([pp.ravel(), qq.ravel(), xx.ravel(), yy.ravel()], axis=1)
    valid = np.all(np.isfinite(L.position(np.full(len(every), 2), every[:, :2], every[:, 2:], m)), axis=1)
    code = lambda s: ((s[:, 0] * n2 + s[:, 1]) * m + s[:, 2]) * m + s[:, 3]
    counts = np.bincount(code(np.c_[lat[:, 2], sub[:, 2]]), minlength=len(every))
    assert np.all(counts[~valid] == 0) and (~valid).sum() > 0
    expect = C / valid.sum()
    assert np.abs(counts[valid] - expect).max() < 5 * np.sqrt(expect)


def test_best_states_reproduce_their_distance_and_follow_the_general_loop():
    """The 2-manifold kernel (all chains move the same manifold per step) against the general
    loop (each chain draws its own): same starts, same Metropolis law per chain, so the same
    distribution of the chains' best distances (measured ratios of medians 0.94-1.12 at 400
    chains); the best states reproduce their reported distance exactly."""
    rng = np.random.default_rng(3)
    gs = [grid_of(plane_fn(Q, rng)[0], 30, 30) for _ in range(3)]
    gs[0][10:20, 10:20] = np.nan
    L = _Lattice(gs, None)
    T = _triangle_table(L)
    m, C = 100, 600
    lat, sub, X = _starts_2d(L, T, np.random.default_rng(4), C, m)
    D0 = sum(np.linalg.norm(X[:, a] - X[:, b], axis=1) for a, b in ((0, 1), (0, 2), (1, 2)))
    args = (500, m, 8.0, 1e-6, 0.5, 0.01)
    best_D, best_lat, best_sub = _chains_2d(L, np.random.default_rng(5), lat, sub, X, *args, T)
    general_D = _chains_general(L, np.random.default_rng(6), lat, sub, X, *args)[0]
    man = np.tile(np.arange(3), C)
    Xb = L.position(man, best_lat.reshape(-1, 2), best_sub.reshape(-1, 2), m).reshape(C, 3, 3)
    Db = sum(np.linalg.norm(Xb[:, a] - Xb[:, b], axis=1) for a, b in ((0, 1), (0, 2), (1, 2)))
    assert np.abs(Db - best_D).max() < 1e-12
    assert np.all(best_D <= D0) and np.median(best_D) < 0.7 * np.median(D0)
    for q in (0.25, 0.5, 0.75):
        assert 0.8 < np.quantile(best_D, q) / np.quantile(general_D, q) < 1.25


def test_batched_finish_returns_the_first_state_the_sequential_finish_accepts():
    rng = np.random.default_rng(9)
    fs = spheres_through(P1, P2, rng)
    gs = [grid_of(f, 40, 40, wrap2=True) for f in fs]
    L = _Lattice(gs, (False, True))
    T = _triangle_table(L)
    tol = 1e-9 * float(np.ptp(L.G[np.all(np.isfinite(L.G), axis=1)], axis=0).max())
    outcomes = []
    for seed in range(6):
        r = np.random.default_rng(seed)
        lat, sub, X = _starts_2d(L, T, r, 100, 100)
        best_D, bl, bs = _chains_2d(L, r, lat, sub, X, 150 * (1 + seed % 3), 100, 8.0, 1e-6, 0.5, 0.01, T)
        order = np.argsort(best_D)[:20]
        seq = next(((k, f) for k, c in enumerate(order) if (f := _finish(L, bl[c], bs[c], 100, 8, 1e-9, tol))), None)
        bat = _finish_first(L, bl[order], bs[order], 100, 8, 1e-9, tol)
        assert (seq is None) == (bat is None)
        if seq is not None:
            assert seq[0] == bat[0] and np.abs(seq[1][0] - bat[1][0]).max() < 1e-12
            assert np.abs(seq[1][1] - bat[1][1]).max() < 1e-9
        outcomes.append(None if seq is None else seq[0])
    assert max(outcomes) >= 1  # some runs' very best state has no mutual point: a later one is taken
    # parallel planes: no state succeeds, neither way
    g = grid_of(plane_fn(Q, rng)[0], 20, 20)
    n = grid_normal(g)
    L = _Lattice([g, g + 0.5 * n, g + n], None)
    lat, sub, X = _starts_2d(L, _triangle_table(L), np.random.default_rng(0), 20, 100)
    assert all(_finish(L, lat[c], sub[c], 100, 8, 1e-9, tol) is None for c in range(20))
    assert _finish_first(L, lat, sub, 100, 8, 1e-9, tol) is None


def test_calibrator_configuration_on_planes_with_holes():
    rng = np.random.default_rng(6)
    gs = [grid_of(plane_fn(Q, rng)[0], 50, 50) for _ in range(3)]
    for g in gs:
        g[np.hypot(*np.meshgrid(np.arange(50) - 10, np.arange(50) - 40, indexing="ij")) < 12] = np.nan
    for seed in range(3):
        res = mcmc_intersect(gs, np.random.default_rng(seed), mu=8.0)  # as calibrate._intersect calls it
        assert np.abs(res.point - Q).max() < 1e-9


def test_grid_without_a_finite_triangle_cannot_hold_chains():
    rng = np.random.default_rng(7)
    gs = [grid_of(plane_fn(Q, rng)[0], 20, 20) for _ in range(3)]
    gs[1][::2, ::2] = np.nan  # finite points, but every triangle has a hole vertex
    gs[1][1::2, 1::2] = np.nan
    with pytest.raises(CalibrationError, match="could not place"):
        mcmc_intersect(gs, np.random.default_rng(0))


@pytest.mark.slow
def test_hundred_thousand_iterations_in_well_under_a_tenth_of_a_second():
    """Issue 3 asks for <= 50 ms; this guards against a return to the ~110 ms loop with a
    margin for a loaded machine (measured ~40 ms CPU, bench --quick)."""
    import time

    rng = np.random.default_rng(8)
    gs = [grid_of(plane_fn(Q, rng)[0], 50, 50) for _ in range(3)]
    cpu = []
    for seed in range(5):
        c0 = time.process_time()
        res = mcmc_intersect(gs, np.random.default_rng(seed), mu=8.0, max_restarts=0)
        cpu.append(time.process_time() - c0)
        assert res.n_iterations == 100_000
    assert min(cpu) < 0.075
