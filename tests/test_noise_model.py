"""The keypoint-scale noise law (sfmcal.metric.scale_noise) and the scale-weighted metric bundle
adjustment it drives."""

import dataclasses

import numpy as np
import pytest

from sfmcal.bundle import BundleResult, bundle_adjust
from sfmcal.metric import NOISE_MIN_PER_BIN, ScaleNoise, reweight_by_scale, scale_noise
from sfmcal.synthetic import random_scene


def _fitted(seed, law, n_views=8, n_points=400):
    s = random_scene(np.random.default_rng(seed), n_views=n_views, n_points=n_points, lens="medium")
    rng = np.random.default_rng(seed + 1)
    size = np.exp(rng.uniform(np.log(1.8), np.log(20.0), s.tracks.shape[:2]))
    tracks = s.tracks + rng.normal(size=s.tracks.shape) * law(size)[..., None]
    ba = bundle_adjust(s.K, s.R, s.t, s.points, tracks, refine_skew=True)  # the §7.1 K has a skew
    return s, tracks, size, ba


@pytest.mark.parametrize("law", [lambda z: 0.02 * z, lambda z: np.hypot(0.05, 0.03 * z), lambda z: 0.2 + 0 * z])
def test_the_law_is_recovered_from_the_residuals(law):
    s, tracks, size, ba = _fitted(3, law)
    first = scale_noise(ba, tracks, size)
    _, noise = reweight_by_scale(ba, tracks, size, refine_skew=True)
    assert noise is not None and first is not None and len(noise.sizes) == 8 and np.all(np.diff(noise.sizes) > 0)
    # each bin's MAD from N = 2 x 400 components has a relative sd of about 0.78 / sqrt(N); the bin
    # mixes sizes over its width, so compare with the law's median over the bin's own sizes;
    # the residuals are standardised by each point's leverage; the cameras' share is left
    n = noise.observations
    order = np.argsort(size.ravel())
    expected = np.array([np.median(law(size.ravel()[g])) for g in np.array_split(order, len(n))])
    shrink = np.sqrt(1 - (6 * 8 - 7 + 5) / (2 * size.size))  # the cameras' leverage; the points' is removed
    rel = noise.sigma / (expected * shrink) - 1
    # five relative sds, plus the bin-width effect on the median of a mixture (a few % for the widest bins)
    assert np.all(np.abs(rel) < 5 * 0.78 / np.sqrt(2 * n) + 0.05), rel
    if law(np.array([20.0]))[0] > 2 * law(np.array([1.8]))[0]:
        # the unweighted fit's law is too flat: its finest bin is far above the truth
        assert first.sigma[0] / (expected[0] * shrink) > 1.3
    assert noise.sigma_of(np.array([np.nan]))[0] == noise.sigma_ref
    w = noise.weights(size)
    assert np.all(w > 0) and np.median(w) == pytest.approx(1.0, rel=0.05)


def test_too_few_observations_give_no_law():
    s, tracks, size, ba = _fitted(4, lambda z: 0.02 * z, n_views=3, n_points=60)
    assert 3 * 60 < 2 * NOISE_MIN_PER_BIN
    assert scale_noise(ba, tracks, size) is None
    assert scale_noise(ba, tracks, np.full(size.shape, np.nan)) is None


def test_weighting_by_scale_brings_K_closer_to_the_truth_on_average():
    """Under noise proportional to the keypoint size, the iterated weighted least squares (the ML
    estimate) has a smaller K error than the unweighted one: over 12 scenes its mean square error is
    below half the unweighted one (for the simplest such estimate, a mean, the ratio of the two
    variances is 1 / (E[s^2] E[s^-2]) = 0.19 for a size s log-uniform on [1.8, 20]), and it is the smaller in at least 9 of them (a sign
    test: 9 or more of 12 has probability 7 % if neither were better)."""
    ew, eu = [], []
    for seed in range(12):
        s, tracks, size, ba = _fitted(20 + seed, lambda z: 0.04 * z, n_views=6, n_points=200)
        wba, _ = reweight_by_scale(ba, tracks, size, refine_skew=True)
        e = lambda K: np.linalg.norm((K / K[2, 2] - s.K)[:2])
        ew.append(e(wba.K))
        eu.append(e(ba.K))
    ew, eu = np.array(ew), np.array(eu)
    assert np.mean(ew**2) < 0.5 * np.mean(eu**2), (ew, eu)
    assert (ew < eu).sum() >= 9, (ew, eu)


def test_scale_noise_summary_is_json_ready():
    import json

    law = ScaleNoise(np.array([2.0, 4.0]), np.array([0.1, 0.3]), np.array([200, 200]), 0.2)
    assert law.sigma_of(np.array([1.0, 3.0, 8.0])) == pytest.approx([0.1, 0.1 + 0.2 * np.log(1.5) / np.log(2), 0.3])
    json.dumps(law.summary())


def test_points_carried_behind_a_camera_are_dropped():
    from sfmcal.metric import drop_points_behind

    s = random_scene(np.random.default_rng(9), n_views=4, n_points=50, lens="medium")
    ba = bundle_adjust(s.K, s.R, s.t, s.points, s.tracks, refine_skew=True)
    assert drop_points_behind(ba) is ba  # all in front: unchanged
    X = ba.points.copy()
    C = -np.einsum("ji,j->i", ba.R[2], ba.t[2])  # camera 2's centre
    X[7] = C + (C - X[7]) * 5.0  # mirrored through camera 2's centre: behind it
    from dataclasses import replace
    out = drop_points_behind(replace(ba, points=X))
    assert np.isnan(out.points[7]).all() and not out.inliers[:, 7].any()
    assert np.isfinite(np.delete(out.points, 7, axis=0)).all()
    assert np.array_equal(np.delete(out.inliers, 7, axis=1), np.delete(ba.inliers, 7, axis=1))


def test_a_view_with_a_rotation_but_no_translation_is_left_out_of_the_law():
    """A view has a pose only when R and t are both finite (sfmcal.bundle.posed): one whose t alone
    is NaN is left out exactly as one with neither, not projected with NaN (which made the law's
    leverage SVD fail)."""
    s, tracks, size, ba = _fitted(3, lambda z: 0.02 * z)
    t = ba.t.copy()
    t[2] = np.nan
    R = ba.R.copy()
    R[2] = np.nan
    t_only = scale_noise(dataclasses.replace(ba, t=t), tracks, size)
    neither = scale_noise(dataclasses.replace(ba, t=t, R=R), tracks, size)
    assert t_only is not None and neither is not None
    np.testing.assert_array_equal(t_only.sigma, neither.sigma)
    assert np.all(np.isfinite(t_only.sigma))
