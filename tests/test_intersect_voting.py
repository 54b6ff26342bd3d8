"""Voting manifold intersection (seed §5.2, Fig. 8, App. C.1-C.2) on synthetic manifolds with a
known common point, in R^3 (2-manifolds) and R^5 (3-manifolds)."""

from __future__ import annotations

import numpy as np
import pytest

from sfmcal.errors import CalibrationError
from sfmcal.intersect.voting import dither, vote, vote_detailed


def bent_manifold(q, k, d, rng, curv=1.0, scale=3.0):
    """f: [0,1]^d -> R^k through q at a random u0: affine plus a quadratic bend vanishing at u0."""
    B, u0, w = rng.normal(size=(k, d)) * scale, rng.uniform(0.3, 0.7, d), rng.normal(size=k)

    def f(p):
        du = p - u0
        return q + du @ B.T + curv * (du**2).sum(axis=1)[:, None] * w

    return f


def box(k, h=2.0):
    return -h * np.ones(k), h * np.ones(k)


def test_dither_branches_are_the_seeds_80_30_5_percent():
    rng = np.random.default_rng(0)
    N = 200_000
    parents = np.full((N, 2), 0.5)
    delta = np.array([1e-4, 2e-4])
    child = dither(parents, delta, rng)
    off = np.abs(child - parents) / delta
    small = np.all(off <= 0.1, axis=1)  # r > 0.8 (20 %), plus the part of wider branches that lands there
    mid = np.all(off <= 1.0, axis=1) & ~small
    wide = np.all(off <= 10.0, axis=1) & ~small & ~mid
    fresh = ~np.all(off <= 10.0, axis=1)
    assert abs(fresh.mean() - 0.05) < 0.003  # fresh uniform draws: 5 %
    # ±0.1Δ branch: 20 %, plus ±Δ draws landing within 0.1 in both coords (50 % × 1 %), ...
    assert abs(small.mean() - (0.20 + 0.50 * 0.01 + 0.25 * 0.0001)) < 0.004
    assert abs(mid.mean() - (0.50 * 0.99 + 0.25 * (0.01 - 0.0001))) < 0.005
    assert abs(wide.mean() - 0.25 * 0.99) < 0.005
    assert np.all((child >= 0) & (child <= 1))
    # reflection at the border, wrapping on periodic axes
    c2 = dither(np.full((1000, 2), 0.999), np.array([0.01, 0.01]), rng, wrap=np.array([False, True]))
    assert np.all((c2 >= 0) & (c2 <= 1))


@pytest.mark.parametrize("k,d", [(3, 2), (5, 3)])
def test_flat_manifolds_solved_by_eq11_at_once(k, d):
    rng = np.random.default_rng(1)
    q = rng.normal(size=k) * 0.3
    fs = [bent_manifold(q, k, d, rng, curv=0.0) for _ in range(3)]
    res = vote_detailed(fs, d, box(k), np.random.default_rng(0))
    assert res.linear_solution and res.n_zooms == 0
    assert np.abs(res.point - q).max() < 1e-12


def test_curved_r3_converges_and_drops_an_outlier():
    for seed in range(3):
        rng = np.random.default_rng(100 + seed)
        q = rng.normal(size=3) * 0.3
        fs = [bent_manifold(q, 3, 2, rng) for _ in range(4)]
        fs.append(bent_manifold(q + np.array([0.9, -0.8, 0.7]), 3, 2, rng))  # misses q
        res = vote_detailed(fs, 2, box(3), np.random.default_rng(seed))
        assert np.abs(res.point - q).max() < 1e-6
        assert res.linear_solution and res.n_zooms >= 5
        assert not res.active[4] and 4 not in res.used


def test_curved_r5_converges_on_most_seeds():
    ok = 0
    for seed in range(5):
        rng = np.random.default_rng(100 + seed)
        q = rng.normal(size=5) * 0.3
        fs = [bent_manifold(q, 5, 3, rng) for _ in range(3)]
        try:
            point = vote(fs, 3, box(5), np.random.default_rng(seed))
        except CalibrationError:
            continue
        assert point.shape == (5,)
        ok += bool(np.abs(point - q).max() < 1e-6)
    assert ok >= 4  # measured 5/6 on seeds 0-5; a lost region is a clean CalibrationError


def test_manifolds_that_do_not_meet_raise():
    rng = np.random.default_rng(3)
    q = np.zeros(3)
    base = bent_manifold(q, 3, 2, rng, curv=0.0)
    fs = [lambda p, o=o: base(p) + o for o in (np.zeros(3), np.array([0, 0, 0.5]), np.array([0, 0, 1.0]))]
    with pytest.raises(CalibrationError):
        vote(fs, 2, box(3), np.random.default_rng(0), max_backtracks=1)


def test_region_missed_by_manifolds_raises():
    rng = np.random.default_rng(4)
    fs = [bent_manifold(np.zeros(3), 3, 2, rng, curv=0.0, scale=0.1) for _ in range(3)]
    with pytest.raises(CalibrationError, match="search region"):
        vote(fs, 2, (np.full(3, 5.0), np.full(3, 6.0)), np.random.default_rng(0))


def test_undefined_parts_of_a_manifold_are_skipped():
    rng = np.random.default_rng(7)
    q = rng.normal(size=3) * 0.3
    fs = [bent_manifold(q, 3, 2, rng) for _ in range(3)]
    g = fs[0]
    fs[0] = lambda p: np.where((p[:, 0] > 0.75)[:, None], np.nan, g(p))  # undefined for u > 0.75
    res = vote_detailed(fs, 2, box(3), np.random.default_rng(1))
    assert np.abs(res.point - q).max() < 1e-6 and res.linear_solution


# ------------------------------------------------------------------ noisy manifolds (noise_floor)
def test_local_intersection_is_exact_for_flats_and_skips_absent_ones():
    from sfmcal.intersect.voting import local_intersection

    rng = np.random.default_rng(11)
    q = np.array([0.2, -0.1, 0.3])
    fs = [bent_manifold(q, 3, 2, rng, curv=0.0) for _ in range(3)]
    samples = [f(rng.random((20000, 2))) for f in fs]
    # a fourth flat, parallel to the first, 0.3 away: it misses the box (its corner reaches
    # 0.2 * |n|_1 = 0.30 along the normal n here) and must not pull the point
    n0 = np.linalg.svd(samples[0] - samples[0].mean(0), full_matrices=False)[2][-1]
    samples.append(samples[0] + 0.3 * n0)
    q_hat, used = local_intersection(samples, 2, q + 0.01, radius=0.2)
    assert used == [0, 1, 2]
    assert np.abs(q_hat - q).max() < 1e-12
    # a flat 0.1 away is inside the box: least squares between it and the others
    samples[3] = samples[0] + 0.1 * n0
    q_hat, used = local_intersection(samples, 2, q, radius=0.2)
    assert used == [0, 1, 2, 3] and 0.01 < np.linalg.norm(q_hat - q) < 0.1
    assert local_intersection(samples[:2], 2, q, radius=0.2) is None  # two planes meet in a line


def test_noise_floor_stops_where_the_voxels_reach_the_scatter():
    """Eight curved manifolds that miss a common point by ~sigma (each shifted by a random
    sigma-vector) plus one outlier: with noise_floor the vote stops zooming when the voxels are
    about as fine as the scatter (measured 0.8-3.1 sigma on seeds 0-4, both sigmas) and returns
    the least-squares Eq. 11 point (measured 0.6-1.6 sigma from q); ten times the scatter stops
    about log2(10) = 3.3 zooms earlier."""
    zooms = {}
    for sigma in (1e-3, 1e-2):
        for seed in range(3):
            rng = np.random.default_rng(300 + seed)
            q = rng.normal(size=3) * 0.3
            fs = [bent_manifold(q + sigma * rng.normal(size=3), 3, 2, rng) for _ in range(8)]
            fs.append(bent_manifold(q + np.array([0.9, -0.8, 0.7]), 3, 2, rng))
            res = vote_detailed(fs, 2, box(3), np.random.default_rng(seed), noise_floor=True)
            assert not res.linear_solution and res.used == list(range(8))  # the outlier is not used
            voxel = 2 * res.half_width / 10
            assert 0.5 * sigma < voxel < 5 * sigma
            assert np.linalg.norm(res.point - q) < 3 * sigma
            zooms[sigma, seed] = res.n_zooms
    for seed in range(3):
        assert 2 <= zooms[1e-3, seed] - zooms[1e-2, seed] <= 5


def test_vote_grid_box_searches_the_box_of_the_grids():
    from sfmcal.intersect.voting import vote_grid_box

    sigma = 1e-3
    rng = np.random.default_rng(310)
    q = rng.normal(size=3) * 0.3
    fs = [bent_manifold(q + sigma * rng.normal(size=3), 3, 2, rng) for _ in range(6)]
    u = (np.arange(30) + 0.5) / 30
    uu = np.stack(np.meshgrid(u, u, indexing="ij"), axis=-1).reshape(-1, 2)
    grids = [f(uu).reshape(30, 30, 3) for f in fs]
    grids[0][:5] = np.nan  # undefined lattice points are ignored
    res = vote_grid_box(fs, grids, 2, np.random.default_rng(0))
    pts = np.concatenate([g.reshape(-1, 3) for g in grids])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    lo, hi = np.quantile(pts, 0.02, axis=0), np.quantile(pts, 0.98, axis=0)
    assert np.linalg.norm(res.point - q) < 3 * sigma and not res.linear_solution  # noise_floor is on
    assert res.n_zooms >= 5 and np.all(np.abs(res.centre - (lo + hi) / 2) <= np.max(hi - lo) / 2)
    with pytest.raises(CalibrationError, match="finite point"):
        vote_grid_box(fs, [np.full((3, 3, 3), np.nan)] * 6, 2, np.random.default_rng(0))


# ---------------------------------------------------------------- inside the calibrator at 1 px
def _calibrate_1px(seed, method, **kw):
    from sfmcal.calibrate import calibrate_tracks
    from sfmcal.synthetic import random_scene

    sc = random_scene(np.random.default_rng(seed), 5, lens="wide", object_width=170.0, noise=1.0)
    r = calibrate_tracks(sc.tracks, sc.image_size, method=method, seed=seed, bundle_adjust=False,
                         bootstrap_focal=0.2 * sc.image_size[0], **kw)
    K, K2 = sc.K / np.linalg.norm(sc.K), r.K_self_calibration / np.linalg.norm(r.K_self_calibration)
    return float(np.linalg.norm(K - K2)), r


def test_calibrator_voting_at_1px_matches_surfit():
    """Issue 3: voting succeeds on a 1-px §7.1 scene within 3x SURFIT's error (after the same
    ranking and Eq. 21 polish), in a few seconds (before the noise floor: failed after ~40 s)."""
    e_s, _ = _calibrate_1px(500, "surfit")
    e_v, r = _calibrate_1px(500, "voting")
    assert r.method == "voting" and len(r.candidates) == 1
    assert e_v < 3 * e_s and e_v < 3e-3
    assert r.timings["intersection"] < 20


@pytest.mark.slow
def test_calibrator_voting_at_1px_on_several_scenes():
    for seed in (501, 502, 503, 504):
        e_s, _ = _calibrate_1px(seed, "surfit")
        e_v, _ = _calibrate_1px(seed, "voting")
        assert e_v < 3 * e_s and e_v < 3e-3
        # the vote itself (before the polish) lands near the polished plane
        e_raw, _ = _calibrate_1px(seed, "voting", refine=False)
        assert e_raw < 0.05


def test_vote_parameters_fill_in_the_app_c1_defaults():
    from sfmcal.intersect.voting import VoteParameters

    r3 = VoteParameters().resolved(3, 2)  # 10 voting voxels, 20 fecund per side: 0.4 * 20^2 < 300
    assert (r3.n_vote_voxels, r3.com_radius, r3.sufficient_fecund_count, r3.max_fecund_count) == (10, 2, 300, 1200)
    r5 = VoteParameters().resolved(5, 3)  # 6 voting voxels, 12 fecund per side: int(0.4 * 12^3) = 691
    assert (r5.n_vote_voxels, r5.com_radius, r5.sufficient_fecund_count, r5.max_fecund_count) == (6, 1, 691, 2764)
    given = VoteParameters(n_vote_voxels=8, sufficient_fecund_count=500, max_fecund_count=700).resolved(3, 2)
    assert (given.com_radius, given.sufficient_fecund_count, given.max_fecund_count) == (1, 500, 700)


def test_parameters_dataclass_and_keyword_options_vote_alike():
    from sfmcal.intersect.voting import VoteParameters

    rng = np.random.default_rng(3)
    q = rng.normal(size=3) * 0.3
    fs = [bent_manifold(q, 3, 2, rng) for _ in range(4)]
    a = vote_detailed(fs, 2, box(3), np.random.default_rng(0), VoteParameters(n_vote_voxels=8, max_zooms=4))
    b = vote_detailed(fs, 2, box(3), np.random.default_rng(0), n_vote_voxels=8, max_zooms=4)
    c = vote_detailed(fs, 2, box(3), np.random.default_rng(0), VoteParameters(n_vote_voxels=8), max_zooms=4)
    for r in (b, c):
        assert np.array_equal(a.point, r.point) and a.n_zooms == r.n_zooms == 4
        assert a.n_evaluations == r.n_evaluations and a.linear_solution == r.linear_solution
    with pytest.raises(TypeError):
        vote_detailed(fs, 2, box(3), np.random.default_rng(0), n_voxels=8)
