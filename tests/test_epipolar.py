"""Tests of the normalised 8-point algorithm, Sampson distance, RANSAC and homographies."""

from __future__ import annotations

import numpy as np
import pytest

from sfmcal.epipolar import (
    eight_point_batch,
    homography_dlt,
    normalized_eight_point,
    ransac_fundamental,
    ransac_homography,
    refine_fundamental,
    sampson_distance,
    transfer_distance,
)
from pipeline.errors import EXIT_TOO_LITTLE_DATA, exit_code
from sfmcal.errors import SfmcalError
from sfmcal.linalg import fundamental_from_cameras, homogeneous
from sfmcal.synthetic import random_scene

from truth import same_up_to_scale




def _epipolar(F, xa, xb):
    return np.einsum("ni,ij,nj->n", homogeneous(xb), F, homogeneous(xa))


@pytest.mark.parametrize("seed", range(5))
def test_eight_point_noiseless_is_exact(seed):
    s = random_scene(np.random.default_rng(seed), 2, n_points=60)
    F = normalized_eight_point(s.tracks[0], s.tracks[1])
    assert np.abs(_epipolar(F, s.tracks[0], s.tracks[1])).max() < 1e-9
    assert same_up_to_scale(F, fundamental_from_cameras(s.cameras[0], s.cameras[1])) < 1e-9
    assert abs(np.linalg.norm(F) - 1) < 1e-12
    assert np.linalg.svd(F, compute_uv=False)[2] < 1e-12  # rank 2
    assert sampson_distance(F, s.tracks[0], s.tracks[1]).max() < 1e-7


def test_eight_point_exactly_eight_and_batch_agree():
    s = random_scene(np.random.default_rng(11), 2, n_points=80)
    xa = s.tracks[0].reshape(10, 8, 2)
    xb = s.tracks[1].reshape(10, 8, 2)
    Fb = eight_point_batch(xa, xb)
    Ft = fundamental_from_cameras(s.cameras[0], s.cameras[1])
    assert Fb.shape == (10, 3, 3)
    for k in range(10):
        assert same_up_to_scale(Fb[k], Ft) < 1e-7
        assert same_up_to_scale(Fb[k], normalized_eight_point(xa[k], xb[k])) < 1e-7


def test_weights_zero_ignore_outliers():
    rng = np.random.default_rng(3)
    s = random_scene(rng, 2, n_points=50)
    xb = s.tracks[1].copy()
    xb[:10] += rng.normal(scale=50, size=(10, 2))
    w = np.ones(50)
    w[:10] = 0
    F = normalized_eight_point(s.tracks[0], xb, weights=w)
    assert same_up_to_scale(F, fundamental_from_cameras(s.cameras[0], s.cameras[1])) < 1e-8


def test_sampson_distance_of_known_offset():
    # F of a pure x-translation: epipolar lines are horizontal rows y_b = y_a, and the
    # Sampson distance of a vertical offset d shared between the two images is d / sqrt(2).
    F = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    xa = np.array([[10.0, 20.0], [5.0, -3.0]])
    xb = xa + np.array([[7.0, 3.0], [1.0, -2.0]])
    d = sampson_distance(F, xa, xb)
    np.testing.assert_allclose(d, [3 / np.sqrt(2), 2 / np.sqrt(2)], rtol=1e-12)
    assert sampson_distance(np.stack([F, 2 * F]), xa, xb).shape == (2, 2)


def test_ransac_with_30_percent_outliers():
    rng = np.random.default_rng(4)
    s = random_scene(rng, 2, n_points=300, noise=0.5)
    xa, xb = s.tracks[0], s.tracks[1].copy()
    out = rng.random(300) < 0.3
    xb[out] = rng.uniform(0, 1000, (out.sum(), 2))
    F, inl = ransac_fundamental(xa, xb, rng, threshold=1.5)
    good = ~out
    assert (inl & good).sum() >= 0.97 * good.sum()
    # an outlier can lie on its epipolar line by chance: allow a few
    assert (inl & out).sum() <= 0.05 * out.sum()
    Ft = fundamental_from_cameras(s.cameras[0], s.cameras[1])
    clean = sampson_distance(F, s.tracks_clean[0][good], s.tracks_clean[1][good])
    assert np.sqrt(np.mean(clean**2)) < 0.5  # close to the true geometry
    assert np.sqrt(np.mean(sampson_distance(Ft, xa[good], xb[good]) ** 2)) < 0.5


def test_refine_lowers_sampson_error_and_keeps_rank2():
    rng = np.random.default_rng(5)
    s = random_scene(rng, 2, n_points=100, noise=1.0)
    xa, xb = s.tracks[0], s.tracks[1]
    F0 = normalized_eight_point(xa, xb)
    F1 = refine_fundamental(F0, xa, xb)
    e0 = np.sum(sampson_distance(F0, xa, xb) ** 2)
    e1 = np.sum(sampson_distance(F1, xa, xb) ** 2)
    assert e1 < e0
    # the optimum is at least as good as the true F on these noisy points
    assert e1 <= np.sum(sampson_distance(fundamental_from_cameras(*s.cameras), xa, xb) ** 2)
    sv = np.linalg.svd(F1, compute_uv=False)
    assert sv[2] < 1e-12 * sv[0]


def test_refine_on_noiseless_stays_exact():
    s = random_scene(np.random.default_rng(6), 2, n_points=40)
    F0 = normalized_eight_point(s.tracks[0], s.tracks[1])
    F1 = refine_fundamental(F0, s.tracks[0], s.tracks[1])
    assert same_up_to_scale(F1, F0) < 1e-8


def test_homography_dlt_and_ransac():
    rng = np.random.default_rng(7)
    H = np.array([[1.1, 0.05, 20.0], [-0.03, 0.95, -10.0], [1e-4, -5e-5, 1.0]])
    xa = rng.uniform(0, 1000, (200, 2))
    hb = homogeneous(xa) @ H.T
    xb = hb[:, :2] / hb[:, 2:]
    He = homography_dlt(xa, xb)
    assert same_up_to_scale(He, H) < 1e-9
    assert transfer_distance(He, xa, xb).max() < 1e-6
    xb_noisy = xb + rng.uniform(-0.5, 0.5, xb.shape)
    out = rng.random(200) < 0.3
    xb_noisy[out] = rng.uniform(0, 1000, (out.sum(), 2))
    Hr, inl = ransac_homography(xa, xb_noisy, rng, threshold=1.5)
    assert (inl & ~out).sum() >= 0.97 * (~out).sum() and (inl & out).sum() <= 2
    assert transfer_distance(Hr, xa[~out], xb[~out]).max() < 1.0


def test_error_paths():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 100, (7, 2))
    for call in (
        lambda: normalized_eight_point(x, x),
        lambda: ransac_fundamental(x, x, rng),
        lambda: refine_fundamental(np.eye(3), x, x),
        lambda: homography_dlt(x[:3], x[:3]),
        lambda: ransac_homography(x[:3], x[:3], rng),
        lambda: normalized_eight_point(x, x[:5]),
    ):
        with pytest.raises(SfmcalError) as err:
            call()
        assert exit_code(err.value) == EXIT_TOO_LITTLE_DATA
    # NaN rows do not count as matches
    y = rng.uniform(0, 100, (10, 2))
    y[:3] = np.nan
    with pytest.raises(SfmcalError, match="at least 8"):
        normalized_eight_point(y, y)
    # pure noise: no consensus
    a = rng.uniform(0, 1000, (40, 2))
    b = rng.uniform(0, 1000, (40, 2))
    with pytest.raises(SfmcalError):
        ransac_fundamental(a, b, rng, threshold=1e-6, max_iters=50)


def test_ransac_minimal_point_counts():
    rng = np.random.default_rng(8)
    s = random_scene(rng, 2, n_points=8)
    F, inl = ransac_fundamental(s.tracks[0], s.tracks[1], rng)
    assert inl.all()  # (8 points on two planes may not fix F uniquely: check the constraint)
    assert sampson_distance(F, s.tracks[0], s.tracks[1]).max() < 1e-6
    H, inl = ransac_homography(s.tracks[0, :4], s.tracks[1, :4], rng)
    assert inl.all() and transfer_distance(H, s.tracks[0, :4], s.tracks[1, :4]).max() < 1e-6


def _counting_homography_fit(monkeypatch):
    """Wrap the DLT RANSAC draws from: returns the list of batch sizes (hypotheses) it was given."""
    import sfmcal.epipolar as ep

    sizes, fit = [], ep._homography_fit

    def counted(a, b):
        if a.ndim == 3:  # a batch of minimal samples, not the local optimisation's refit
            sizes.append(len(a))
        return fit(a, b)

    monkeypatch.setattr(ep, "_homography_fit", counted)
    return sizes


def _plane_and_outliers(rng, n, inlier_ratio):
    """n matches of which round(inlier_ratio n) obey a homography exactly, the rest uniform."""
    H = np.array([[1.1, 0.05, 20.0], [-0.03, 0.95, -10.0], [1e-4, -5e-5, 1.0]])
    xa = rng.uniform(0, 1000, (n, 2))
    hb = homogeneous(xa) @ H.T
    xb = hb[:, :2] / hb[:, 2:]
    k = int(round(inlier_ratio * n))
    xb[k:] = rng.uniform(0, 1000, (n - k, 2))
    return xa, xb, k


def test_adaptive_ransac_stops_early_when_all_match_and_runs_the_formula_at_30_percent(monkeypatch):
    """HZ Eq. 4.18: N = log(1 - p) / log(1 - w^s), w the best inlier ratio so far, at most max_iters.
    All inliers: the first batch already gives w = 1 (N = 1), so one batch of 16 is drawn. 30 %
    inliers: N = log(0.001) / log(1 - 0.3^4) = 850; drawn in batches of 16, 32, 64, 128..., the
    last cut at N, so 850 (or fewer than 128 more if the ratio was lower when a batch began)."""
    from sfmcal.epipolar import _n_iterations

    sizes = _counting_homography_fit(monkeypatch)
    xa, xb, _ = _plane_and_outliers(np.random.default_rng(1), 300, 1.0)
    _, inl = ransac_homography(xa, xb, np.random.default_rng(2), threshold=1.0)
    assert inl.all() and sizes == [16]
    sizes.clear()
    xa, xb, k = _plane_and_outliers(np.random.default_rng(3), 300, 0.3)
    _, inl = ransac_homography(xa, xb, np.random.default_rng(4), threshold=1.0, max_iters=2000)
    assert inl[:k].all() and inl.sum() < k + 5
    n = _n_iterations(inl.mean(), 4, 0.999, 2000)
    assert n == int(np.ceil(np.log(0.001) / np.log(1 - inl.mean() ** 4)))
    assert n <= sum(sizes) < n + 128
    sizes.clear()
    ransac_homography(xa, xb, np.random.default_rng(4), threshold=1.0, max_iters=500)
    assert sum(sizes) == 500  # the cap


def test_ransac_min_inliers_stops_at_the_floor_and_keeps_a_better_model(monkeypatch):
    """A caller that needs at least 70 % inliers: on a 30 % problem the search stops after
    N(0.7) = log(0.001) / log(1 - 0.7^4) = 26 samples (batches of 16 and 10) and returns the best it saw;
    on an 80 % problem the floor is below what is found, and the best model is found as without it."""
    sizes = _counting_homography_fit(monkeypatch)
    xa, xb, k = _plane_and_outliers(np.random.default_rng(3), 300, 0.3)
    ransac_homography(xa, xb, np.random.default_rng(4), threshold=1.0, min_inliers=210)
    assert sizes == [16, 10]
    sizes.clear()
    xa, xb, k = _plane_and_outliers(np.random.default_rng(5), 300, 0.8)
    H, inl = ransac_homography(xa, xb, np.random.default_rng(6), threshold=1.0, min_inliers=210)
    assert inl[:k].all() and transfer_distance(H, xa[:k], xb[:k]).max() < 1e-6


def test_ransac_fundamental_min_inliers_stops_at_the_floor(monkeypatch):
    """The two-view stage drops a pair with fewer than MIN_INLIERS = 20 F inliers and tells F's
    RANSAC so (``min_inliers``). On random matches (no F has 20 inliers) the floor w = 20 / n then
    sets the stopping number (HZ Eq. 4.18): 25 matches, at most N(0.8) = log(0.001) / log(1 - 0.8^8)
    = 39 samples; 40 matches, at most N(0.5) = 1765; without the floor, the 2000 of max_iters. A pair with many inliers finds the same F either way (the same draws)."""
    import sfmcal.epipolar as ep
    from pipeline.two_view import MIN_INLIERS

    sizes = []
    fit = ep.eight_point_batch
    monkeypatch.setattr(ep, "eight_point_batch", lambda a, b: (sizes.append(len(a)), fit(a, b))[1])
    rng = np.random.default_rng(8)
    for n, floor_samples in ((25, 39), (40, 1765)):
        xa, xb = rng.uniform(0, 600, (n, 2)), rng.uniform(0, 600, (n, 2))
        for min_inliers, want in ((0, 2000), (MIN_INLIERS, floor_samples)):
            sizes.clear()
            try:
                ep.ransac_fundamental(xa, xb, np.random.default_rng(9), threshold=1.0, min_inliers=min_inliers)
            except SfmcalError:
                pass
            # at most N(floor): fewer if a model above the floor turned up
            assert sum(sizes) == want if min_inliers == 0 else 16 <= sum(sizes) <= want, (n, min_inliers, sizes)
    s = random_scene(np.random.default_rng(10), 2, n_points=200, noise=0.5)
    with_floor = ep.ransac_fundamental(s.tracks[0], s.tracks[1], np.random.default_rng(11), threshold=1.5,
                                       min_inliers=MIN_INLIERS)
    without = ep.ransac_fundamental(s.tracks[0], s.tracks[1], np.random.default_rng(11), threshold=1.5)
    assert np.array_equal(with_floor[0], without[0]) and np.array_equal(with_floor[1], without[1])


def test_refine_is_least_squares_bit_for_bit():
    """refine_fundamental calls MINPACK's lmder through leastsq with a forward-difference Jacobian
    written to be least_squares(method="lm", x_scale=1.0)'s '2-point' one: the refined F is the one
    least_squares gave (the code it replaced), bit for bit (measured also on the 294 F pairs of the
    four shared sets)."""
    from scipy.optimize import least_squares

    import sfmcal.epipolar as ep

    def reference(F, x_a, x_b):
        Ta, Tb = ep.normalizing_transform(x_a), ep.normalizing_transform(x_b)
        U, s, Vt = np.linalg.svd(np.linalg.inv(Tb).T @ F @ np.linalg.inv(Ta))
        V = Vt.T
        U[:, 2] *= np.sign(np.linalg.det(U))
        V[:, 2] *= np.sign(np.linalg.det(V))
        res = least_squares(lambda p: ep.sampson_residual(Tb.T @ ep._rank2_from_params(U, V, p) @ Ta, x_a, x_b),
                            np.array([0, 0, 0, 0, 0, 0, s[1] / s[0]]), method="lm", x_scale=1.0)
        return ep._sign_normalize(Tb.T @ ep._rank2_from_params(U, V, res.x) @ Ta)

    for seed in range(6):
        s = random_scene(np.random.default_rng(seed), 2, n_points=150, noise=0.7)
        F0 = normalized_eight_point(s.tracks[0], s.tracks[1])
        assert np.array_equal(refine_fundamental(F0, s.tracks[0], s.tracks[1]), reference(F0, s.tracks[0], s.tracks[1]))


def test_lm_forward_differences_is_least_squares_lm_bit_for_bit():
    """lm_forward_differences runs MINPACK's lmder as least_squares(method="lm") does, with either
    scaling (x_scale 1 or "jac", scipy's default since 1.16) and an evaluation cap: the same
    minimiser and residuals, bit for bit (the constrained fit's LM, sfmcal.constrained)."""
    from scipy.optimize import least_squares

    from sfmcal.epipolar import lm_forward_differences

    t = np.linspace(0.0, 3.0, 40)
    y = 2.5 * np.exp(-1.3 * t) + 0.4 * np.sin(3.0 * t) + np.random.default_rng(0).normal(0, 0.01, t.size)

    def residuals(p):
        return p[0] * np.exp(-p[1] * t) + p[2] * np.sin(p[3] * t) - y

    for unit, cap in ((False, None), (True, None), (False, 7)):
        x, f = lm_forward_differences(residuals, np.array([1.0, 1.0, 0.1, 2.5]), unit_scaling=unit, max_nfev=cap)
        r = least_squares(residuals, np.array([1.0, 1.0, 0.1, 2.5]), method="lm", x_scale=1.0 if unit else "jac",
                          max_nfev=cap)
        assert np.array_equal(x, r.x) and np.array_equal(f, r.fun), (unit, cap)


def test_stopping_number_of_a_floor_far_below_double_precision():
    """HZ Eq. 4.18 with w^s under 1.1e-16 (20 inliers among 5000 matches, 8-point samples: w^s =
    7e-20): 1 - w^s rounds to 1 in double precision, so log(1 - w^s) would be 0 and N infinite (the
    distortion corpus's dense pairs crashed with an OverflowError); by log1p, N = 1e20, so the cap."""
    from sfmcal.epipolar import _n_iterations

    assert _n_iterations(20 / 5000, 8, 0.999, 2000) == 2000
    assert _n_iterations(1e-300, 8, 0.999, 2000) == 2000  # w^s underflows to 0
    # where 1 - w^s is representable, log1p gives HZ's N: w = 0.5, s = 8 -> 1765 samples at 99.9 %
    assert _n_iterations(0.5, 8, 0.999, 5000) == int(np.ceil(np.log(0.001) / np.log(1 - 0.5**8)))
