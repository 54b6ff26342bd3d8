"""The stratified self-calibrator (seed §4.3-4.4, §5, §7.7) on synthetic §7.1 scenes."""

import numpy as np
import pytest

import sfmcal
from sfmcal.calibrate import calibrate_cameras, feasible_region, modulus_residuals
from pipeline.errors import exit_code
from sfmcal.errors import CalibrationError, DegenerateError, SfmcalError
from sfmcal.linalg import frobenius_error
from sfmcal.projective import projective_reconstruction
from sfmcal.stratified import calibration_from_plane
from sfmcal.synthetic import random_scene


k_error = frobenius_error


def true_plane(points_projective, points_metric):
    """a of the true plane at infinity in the projective basis: X_m ~ H X_p, plane (-a, 1) ~ H^T e4."""
    Xp = points_projective
    Xm = np.c_[points_metric, np.ones(len(points_metric))].T
    rows = []
    for k in range(Xp.shape[1]):
        for a in range(4):
            for b in range(a + 1, 4):
                r = np.zeros(16)
                r[a * 4:(a + 1) * 4] = Xm[b, k] * Xp[:, k]
                r[b * 4:(b + 1) * 4] = -Xm[a, k] * Xp[:, k]
                rows.append(r)
    H = np.linalg.svd(np.array(rows))[2][-1].reshape(4, 4)
    pi = H.T @ np.array([0, 0, 0, 1.0])
    return -pi[:3] / pi[3]


@pytest.fixture(scope="module")
def noiseless():
    out = []
    for s in range(3):
        sc = random_scene(np.random.default_rng(100 + s), 5, lens="wide")
        out.append((sc, projective_reconstruction(sc.tracks, rng=np.random.default_rng(0))))
    return out


@pytest.mark.parametrize("method", ["surfit", "modulus-lm"])
def test_noiseless_scenes_are_calibrated_exactly(noiseless, method):
    for sc, rec in noiseless:
        r = calibrate_cameras(rec.cameras, sc.image_size, method=method, points=rec.points)
        assert k_error(sc.K, r.K) < 1e-6
        assert np.linalg.norm(r.plane_at_infinity - true_plane(rec.points, sc.points)) < 1e-6
        assert len(r.candidates) >= 1 and r.candidates[0].goodness < 1e-2  # grid-level points
        # metric cameras reproject the tracks and have the form K [R | t]
        for i, P in enumerate(r.cameras):
            M = np.linalg.solve(r.K, P[:, :3])
            assert np.allclose(M @ M.T, np.eye(3), atol=1e-6) and np.linalg.det(M) > 0
        assert set(r.timings) >= {"manifolds", "intersection", "goodness"}


def test_surfit_finds_the_truth_among_all_candidates(noiseless):
    sc, rec = noiseless[0]
    r = calibrate_cameras(rec.cameras, sc.image_size, method="surfit", points=rec.points, refine=False)
    # without refinement the best SURFIT candidate is a 50x50 grid intersection: close, not exact
    assert 1e-12 < k_error(sc.K, r.K) < 5e-2
    gs = np.array([c.goodness for c in r.candidates])
    assert np.all(np.diff(gs) >= 0)  # best first
    assert all(c.K.shape == (3, 3) for c in r.candidates)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["mcmc", "voting"])
def test_mcmc_and_voting_on_noiseless_scenes(noiseless, method):
    for sc, rec in noiseless[:2]:
        r = calibrate_cameras(rec.cameras, sc.image_size, method=method, points=rec.points, seed=1)
        assert k_error(sc.K, r.K) < 1e-6


def test_calibrate_tracks_with_one_pixel_of_noise():
    errs = []
    for s in range(6):
        sc = random_scene(np.random.default_rng(200 + s), 5, lens="wide", noise=1.0)
        r = sfmcal.calibrate_tracks(sc.tracks, sc.image_size, refine_skew=True, bootstrap_focal=0.2 * sc.image_size[0])
        errs.append((k_error(sc.K, r.K_self_calibration), k_error(sc.K, r.K)))
        assert r.timings["projective"] > 0 and "bundle_adjustment" in r.timings
    e = np.median(np.array(errs), axis=0)
    # the robust projective path (Huber, chi-square outlier bound: issue 11) measured 1.19e-3 for the
    # self-calibration here, where the least-squares one on clean tracks reached < 1e-3; the bundle-
    # adjusted K is held to the old limit
    assert e[0] < 1.5e-3 and e[1] < 1e-3


def test_the_true_plane_satisfies_the_modulus_constraint_and_the_linear_K(noiseless):
    sc, rec = noiseless[1]
    a = true_plane(rec.points, sc.points)
    pairs = [(0, 1), (0, 2), (1, 3), (2, 4), (3, 4)]
    assert np.abs(modulus_residuals(rec.cameras, a, pairs)).max() < 1e-8
    assert np.abs(modulus_residuals(rec.cameras, a + 0.05, pairs)).max() > 1e-4
    K = calibration_from_plane(rec.cameras, a, pairs)
    assert k_error(sc.K, K) < 1e-8
    # the true plane is inside the quasi-affine feasible region
    assert np.max(feasible_region(rec.cameras, rec.points) @ a) < 1.0


def test_errors_are_reported_not_hidden(noiseless):
    sc, rec = noiseless[0]
    with pytest.raises(SfmcalError, match="at least 3 registered views"):
        calibrate_cameras(rec.cameras[:2], sc.image_size)
    with pytest.raises(SfmcalError, match="unknown self-calibration method"):
        calibrate_cameras(rec.cameras, sc.image_size, method="magic")
    with pytest.raises(SfmcalError):
        calibrate_cameras(np.zeros((4, 3, 3)), sc.image_size)
    # pure translations carry no manifold: a clear DegenerateError, exit code 6
    K = sc.K
    cams = np.stack([K @ np.c_[np.eye(3), np.array([x, 0.1 * x, 0.0])] for x in range(4)])
    cams[1:, :, 3] += np.array([0.0, 0.0, 0.3])
    with pytest.raises(DegenerateError) as e:
        calibrate_cameras(cams, sc.image_size)
    assert exit_code(e.value) == 6
    # a plane at infinity that is not a real camera: omega* not positive definite
    with pytest.raises(CalibrationError):
        calibration_from_plane(rec.cameras, np.array([5.0, -7.0, 3.0]), [(0, 1), (0, 2), (1, 2)])


def test_rotation_axis_spread_flags_turntable_sequences():
    from sfmcal.stratified import NEAR_CRITICAL_AXIS_SPREAD, rotation_axis_spread
    from truth import rotation_about
    rng = np.random.default_rng(0)
    axis = np.array([0.1, 1.0, 0.2])
    ring = np.stack([rotation_about(axis, a) for a in np.linspace(0, 2.0, 8)])
    s = rotation_axis_spread(ring)
    assert s[0] == pytest.approx(1.0, abs=1e-9) and s[1] < 1e-9
    spread = np.stack([rotation_about(rng.normal(size=3), rng.uniform(0.3, 2)) for _ in range(6)])
    assert rotation_axis_spread(spread)[1] > NEAR_CRITICAL_AXIS_SPREAD


def test_calibration_records_the_axis_spread(noiseless):
    sc, rec = noiseless[0]
    r = calibrate_cameras(rec.cameras, sc.image_size, points=rec.points)
    assert len(r.rotation_axis_spread) == 3 and r.warning is None


def test_infinite_homographies_of_a_singular_plane_are_nan_not_an_error(noiseless):
    """A batch of planes at infinity where one makes H_i + e_i a^T singular: that one is NaN (a
    batched inverse used to raise LinAlgError for the whole batch, on a turntable scene)."""
    from sfmcal.stratified import infinite_homographies
    sc, rec = noiseless[0]
    P = rec.cameras
    H0, e0 = P[0, :, :3], P[0, :, 3]
    # (H0 + e0 a^T)^T v = 0 for a = -H0^T v / (v . e0), any v with v . e0 != 0
    v = np.linalg.solve(H0.T, np.array([1.0, 0.0, 0.0]))
    a_bad = -H0.T @ v / (v @ e0)
    assert abs(np.linalg.det(H0 + np.outer(e0, a_bad))) < 1e-9 * np.abs(H0).max() ** 3
    H = infinite_homographies(P, np.stack([np.zeros(3), a_bad]), [(0, 1), (1, 2)])
    assert np.all(np.isfinite(H[0])) and np.all(np.isnan(H[1, 0])) and np.all(np.isfinite(H[1, 1]))


def test_surfit_draws_more_triples_before_giving_up():
    """A noiseless 200-point scene whose first 20 SURFIT triples give no plausible point (their
    surfaces meet too shallowly for the 50x50 grid) calibrates exactly with more RANSAC iterations."""
    from pipeline.experiments.paper import DataSet, trial_seed
    from sfmcal.calibrate import SURFIT_TRIPLES

    ds = DataSet(5, 0.0, n_points=200)
    ss = trial_seed(0, ds, 71)
    sc = random_scene(np.random.default_rng(ss), 5, lens="wide", noise=0.0, n_points=200)
    seed = int(ss.generate_state(1)[0] % (2**31))
    rec = projective_reconstruction(sc.tracks, rng=np.random.default_rng(seed))
    r = calibrate_cameras(rec.cameras, sc.image_size, points=rec.points, seed=seed)
    assert "intersection_more_triples" in r.timings and SURFIT_TRIPLES == 20
    assert k_error(sc.K, r.K) < 1e-9


def test_mcmc_searches_more_triples_before_giving_up():
    """A 1-px 200-point scene whose 10 default MCMC triples find no mutual intersection point
    calibrates after 30 more (an explicit ransac_iterations is run as asked and fails)."""
    from pipeline.experiments.paper import DataSet, trial_seed

    ds = DataSet(5, 1.0, n_points=200)
    ss = trial_seed(0, ds, 14)
    sc = random_scene(np.random.default_rng(ss), 5, lens="wide", noise=1.0, n_points=200)
    seed = int(ss.generate_state(1)[0] % (2**31))
    rec = projective_reconstruction(sc.tracks, rng=np.random.default_rng(seed))
    r = calibrate_cameras(rec.cameras, sc.image_size, method="mcmc", points=rec.points, seed=seed)
    assert "intersection_more_triples" in r.timings and k_error(sc.K, r.K) < 1e-3
    with pytest.raises(CalibrationError):
        calibrate_cameras(rec.cameras, sc.image_size, method="mcmc", points=rec.points, seed=seed,
                          ransac_iterations=10)


def test_feasible_region_keeps_the_hull_vertices_and_the_same_constraints():
    """max_k a . x_k over the scene points equals the max over the returned rows (the hull's
    vertices) for any a, to the bit; the rows are a subset of the points; a planar set is kept whole."""
    from sfmcal.calibrate import hull_vertices

    rng = np.random.default_rng(0)
    X = np.vstack([rng.normal(size=(3, 5000)), np.ones((1, 5000))])
    rows = feasible_region(None, X)
    x = X[:3].T
    assert 4 <= len(rows) < 200
    assert all(np.any(np.all(x == r, axis=1)) for r in rows)
    a = rng.normal(scale=0.5, size=(20000, 3))
    np.testing.assert_array_equal(np.max(a @ rows.T, axis=1), np.max(a @ x.T, axis=1))
    flat = np.column_stack([rng.normal(size=(50, 2)), np.zeros(50)])
    np.testing.assert_array_equal(hull_vertices(flat), flat)


def test_infinite_homographies_equal_the_per_pair_formula(noiseless):
    """Eq. 9 per pair, H = A_j A_i^-1 / cbrt(det(A_j A_i^-1)) with A = H + e a^T, computed here
    independently (solve, a determinant per pair): equal to rounding, det 1."""
    from sfmcal.stratified import infinite_homographies

    _, rec = noiseless[1]
    P = rec.cameras
    a = np.random.default_rng(2).normal(scale=0.3, size=(7, 3))
    pairs = [(0, 1), (0, 2), (1, 3), (2, 4), (3, 4), (4, 0)]
    H = infinite_homographies(P, a, pairs)
    for k in range(len(a)):
        A = P[:, :, :3] + P[:, :, 3][:, :, None] * a[k][None, None, :]
        for p, (i, j) in enumerate(pairs):
            G = np.linalg.solve(A[i].T, A[j].T).T  # A_j A_i^-1
            G = G / np.cbrt(np.linalg.det(G))
            np.testing.assert_allclose(H[k, p], G, rtol=1e-10, atol=1e-12)
            assert np.linalg.det(H[k, p]) == pytest.approx(1.0, rel=1e-10)
