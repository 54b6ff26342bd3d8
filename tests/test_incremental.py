"""The projective reconstruction grown view by view (sfmcal.incremental): every view placed,
cheirality held, wrong matches rejected, and the result independent of the bootstrap camera."""

from __future__ import annotations


import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sfmcal.incremental as incremental
from sfmcal.calibrate import calibrate_cameras, calibrate_tracks
from sfmcal.incremental import (
    _max_parallax,
    _sigma,
    _standardise,
    incremental_projective_reconstruction,
)
from sfmcal.synthetic import random_scene
from traced import traced_peak


def _rel(K, K_true):
    return np.abs(np.array([K[0, 0], K[1, 1]]) / np.array([K_true[0, 0], K_true[1, 1]]) - 1)


def _corrupt(tracks: np.ndarray, rng: np.random.Generator, fraction: float, image_size) -> np.ndarray:
    """Replace ``fraction`` of the observations by points drawn anywhere in the image (wrong matches)."""
    out = tracks.copy()
    seen = np.flatnonzero(np.all(np.isfinite(tracks), axis=-1).ravel())
    bad = rng.choice(seen, size=int(fraction * len(seen)), replace=False)
    flat = out.reshape(-1, 2)
    flat[bad] = rng.uniform([0, 0], image_size, size=(len(bad), 2))
    return out


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(11)
    return random_scene(rng, 8, lens="wide", noise=0.5, n_points=300, image_size=(1000, 1000))


def _dense_max_parallax(R, t, X, use):
    """The reference: the former (n, n, m) array of the cosines of every pair of views' rays."""
    C = -np.einsum("nji,nj->ni", np.nan_to_num(R), np.nan_to_num(t))
    d = X[None] - C[:, None]
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)
    d = np.where(use[..., None], d, np.nan)
    cos = np.einsum("amk,bmk->abm", d, d)
    with np.errstate(invalid="ignore"):
        return np.arccos(np.clip(np.nanmin(np.where(np.isnan(cos), np.inf, cos), axis=(0, 1)), -1, 1))


def _parallax_problem(rng, n, m, k):
    """Random poses R (n, 3, 3), t (n, 3) (view 0 unregistered: NaN), points X (m, 3) (every 17th
    NaN: rejected) and ``use`` (n, m) with k views per point (every 13th point none, every 11th one)."""
    R = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    t = 5.0 * rng.normal(size=(n, 3))
    R[0], t[0] = np.nan, np.nan
    X = rng.normal(size=(m, 3))
    X[::17] = np.nan
    use = np.zeros((n, m), bool)
    cols = np.argsort(rng.random((n, m)), axis=0)[:k]  # k distinct views per point
    use[cols, np.arange(m)] = True
    use[:, ::13] = False
    use[1:, 1::11] = False
    return R, t, X, use


@pytest.mark.parametrize("chunk", [7, 1000, incremental.PARALLAX_CHUNK])
def test_max_parallax_equals_the_dense_computation(monkeypatch, chunk):
    """The parallax over each point's pairs of views equals, bit for bit, the former (n, n, m)
    array's (the same products and sums, and a minimum); in runs of points (a run smaller than
    one point's pairs, 7, included) as in one."""
    monkeypatch.setattr(incremental, "PARALLAX_CHUNK", chunk)
    rng = np.random.default_rng(3)
    for n, m, k in [(2, 30, 2), (12, 400, 5), (60, 300, 40)]:
        R, t, X, use = _parallax_problem(rng, n, m, k)
        new, ref = _max_parallax(R, t, X, use), _dense_max_parallax(R, t, X, use)
        assert np.array_equal(new, ref)
        assert np.all(new[::13] == 0) and np.all(new[1::11] < 1e-7) and np.any(new > 0.1)


def test_max_parallax_memory_grows_with_the_observations_not_views_squared():
    """Twice the views and twice the points at 6 views per point: twice the observations and
    pairs, so working arrays proportional to them grow 2x; the former (n, n, m) cosines grew 8x.
    The bound 4 lies between (the test fails on the dense computation: measured 7.9x)."""
    rng = np.random.default_rng(4)
    small = _parallax_problem(rng, 40, 3000, 6)
    large = _parallax_problem(rng, 80, 6000, 6)
    ratio = traced_peak(_max_parallax, *large) / traced_peak(_max_parallax, *small)
    assert 1.5 < ratio < 4.0


def test_sigma_of_two_view_points_is_not_deflated():
    """A point fitted to its own two views absorbs 3 of their 4 coordinates' noise: the raw
    residual norms understate sigma by half; the residual variance over the residual dof does not.
    Simulated exactly: 4000 two-view points' residuals are the projection of Gaussian noise
    (sigma = 0.7) onto the 1-D orthogonal complement of the point's 3-D tangent."""
    rng = np.random.default_rng(0)
    m, sigma = 4000, 0.7
    J = rng.normal(size=(m, 4, 3))  # each point's Jacobian (4 coordinates by 3 dof)
    Q, _ = np.linalg.qr(J, mode="complete")
    n = Q[:, :, 3]  # the residual direction
    e = rng.normal(scale=sigma, size=(m, 4))
    r = np.einsum("mi,mi->m", n, e)[:, None] * n  # (m, 4)
    err = np.stack([np.linalg.norm(r[:, :2], axis=1), np.linalg.norm(r[:, 2:], axis=1)])  # (2, m)
    naive = np.sqrt(np.mean(err**2) / 2)  # RMS per coordinate, as if no dof were absorbed
    assert naive < 0.6 * sigma  # 0.5 sigma in expectation: the deflation
    # sum |r|^2 / sigma^2 is chi-square with m = 4000 dof: relative sd of the estimate 1/sqrt(2m) = 1.1 %
    assert abs(_sigma(err, np.ones((2, m), bool)) / sigma - 1) < 0.06


def test_standardised_errors_have_the_noise_scale():
    """The leverage correction: a two-view point's observation error is scaled by 2
    (sqrt(1 - 3/4) = 1/2), a 4-view one's by sqrt(8/5); unseen entries give NaN."""
    err = np.ones((4, 3))
    seen = np.array([[1, 1, 1], [1, 1, 0], [0, 1, 0], [0, 1, 0]], bool)
    s = _standardise(err, seen)
    assert np.allclose(s[:, 0], 2.0) and np.allclose(s[:, 1], np.sqrt(8 / 5)) and np.all(np.isnan(s[:, 2]))


def test_every_view_is_placed_and_the_frame_is_quasi_affine(scene):
    rec = incremental_projective_reconstruction(scene.tracks, scene.image_size, np.random.default_rng(0))
    assert rec.registered.all() and not rec.unregistered
    assert rec.quasi_affine
    # cheirality (HZ §21): every kept point has w > 0 and positive depth in every view seeing it
    assert rec.in_front[rec.triangulated].all()
    # the noise is uniform +-0.5 px per coordinate: sigma 0.29 px, RMS over both coordinates 0.29
    assert rec.reprojection_rms < 0.5


def test_wrong_matches_are_rejected_and_the_calibration_holds(scene):
    """8 % of the observations replaced by random image points: the plain DLT chain is thrown
    off; the grown reconstruction rejects them (chi-square bound) and K is still right."""
    rng = np.random.default_rng(5)
    bad_tracks = _corrupt(scene.tracks, rng, 0.08, scene.image_size)
    wrong = np.any(bad_tracks != scene.tracks, axis=-1) & np.all(np.isfinite(scene.tracks), axis=-1)
    rec = incremental_projective_reconstruction(bad_tracks, scene.image_size, np.random.default_rng(0))
    assert rec.registered.all() and rec.quasi_affine
    # an observation 3.7 sigma off is rejected; a random point is almost never that close
    assert (rec.inliers & wrong).sum() <= 0.01 * wrong.sum()
    assert (rec.inliers & ~wrong).sum() >= 0.9 * (np.all(np.isfinite(scene.tracks), axis=-1) & ~wrong).sum()
    res = calibrate_cameras(rec.cameras, scene.image_size, method="surfit", seed=0, points=rec.points)
    assert np.all(_rel(res.K, scene.K) < 0.02)


def test_the_bootstrap_focal_length_does_not_reach_K(scene):
    """Bootstraps at 0.6 and 1.6 times the default focal length release to the same projective
    reconstruction: the self-calibrated K agrees far below its noise (1e-3 relative)."""
    Ks = []
    for factor in (0.6, 1.6):
        rec = incremental_projective_reconstruction(scene.tracks, scene.image_size, np.random.default_rng(0),
                                                    focal=1.2 * 1000 * factor)
        res = calibrate_cameras(rec.cameras, scene.image_size, method="surfit", seed=0, points=rec.points)
        Ks.append(res.K / res.K[2, 2])
    assert np.abs(Ks[0] - Ks[1]).max() / Ks[0][0, 0] < 1e-3


def test_a_view_that_cannot_be_placed_is_named_with_its_reason(scene):
    tracks = scene.tracks.copy()
    tracks[3, 8:] = np.nan  # view 3 keeps 8 points: fewer than a pose needs (12)
    rec = incremental_projective_reconstruction(tracks, scene.image_size, np.random.default_rng(0))
    assert not rec.registered[3] and rec.registered.sum() == 7
    assert 3 in rec.unregistered and "pose needs" in rec.unregistered[3]


def test_calibrate_tracks_runs_the_robust_path(scene):
    """The library call and `sfmcal run` share the path: wrong matches are removed by the
    projective and metric stages of calibrate_tracks too."""
    rng = np.random.default_rng(9)
    bad_tracks = _corrupt(scene.tracks, rng, 0.05, scene.image_size)
    res = calibrate_tracks(bad_tracks, scene.image_size, refine_skew=True)
    assert res.projective.registered.all()
    wrong = np.any(bad_tracks != scene.tracks, axis=-1) & np.all(np.isfinite(scene.tracks), axis=-1)
    assert res.metric_bundle.inliers[wrong].mean() <= 0.02
    assert np.all(_rel(res.K, scene.K) < 0.01)


def _count_growths(monkeypatch) -> list:
    """Record (guess focal, refined focal, focal_sd) of every growth from here on."""
    calls = []
    grow = incremental._grow_from

    def counted(*args, **kwargs):
        g = grow(*args, **kwargs)
        calls.append((float(args[2][0, 0]), float(g.K[0, 0]), float(g.focal_sd)))
        return g

    monkeypatch.setattr(incremental, "_grow_from", counted)
    return calls


def test_a_turntable_focal_length_that_drifts_does_not_restart(monkeypatch):
    """A turntable (critical motion) with the whole K free leaves the focal length undetermined:
    the growth's focal drifts beyond RESTART_RATIO of the guess (1.7x here) but its 99.9 %
    interval contains the guess, so the restart ladder does not run (one growth and the regrowth)."""
    from sfmcal.synthetic import turntable_scene

    K = np.array([[1500.0, 0, 320], [0, 1500.0, 240], [0, 0, 1]])
    s = turntable_scene(np.random.default_rng(3), 12, K, noise=0.5, n_points=300)
    calls = _count_growths(monkeypatch)
    g = incremental.grow_reconstruction(s.tracks, s.image_size, np.random.default_rng(0))
    f0 = incremental.DEFAULT_FOCAL_FACTOR * 640
    assert g.registered.all()
    assert not (1 / incremental.RESTART_RATIO <= calls[0][1] / f0 <= incremental.RESTART_RATIO)  # drifted
    assert not incremental._held_back(g, f0) and g.focal_sd > 0.1 * g.K[0, 0]
    assert len(calls) == 2


def test_a_determined_focal_length_far_from_the_guess_restarts_and_stops_when_settled(scene, monkeypatch):
    """General motion grown from 3x the true focal length: the refined focal is determined (its
    interval far outside RESTART_RATIO of the guess), so the ladder runs; it stops once the best
    growth ends where it started, before the farther rungs (f0 / 8, f0 / 16)."""
    calls = _count_growths(monkeypatch)
    f = 3 * scene.K[0, 0]
    g = incremental.grow_reconstruction(scene.tracks, scene.image_size, np.random.default_rng(0), focal=f)
    first = incremental.Growth(K=np.diag([calls[0][1], calls[0][1], 1.0]), R=g.R, t=g.t, points=g.points,
                               inliers=g.inliers, registered=g.registered, sigma=g.sigma, initial_pair=g.initial_pair,
                               focal_sd=calls[0][2])
    assert incremental._held_back(first, f)
    assert len(calls) > 2  # the ladder ran
    assert all(guess > f / 8 * 1.01 for guess, _, _ in calls)  # and stopped before its far rungs
    assert np.all(_rel(g.K, scene.K) < 0.01) and g.focal_sd < 0.01 * g.K[0, 0]


def test_the_view_that_completes_the_growth_is_adjusted_before_the_final_adjustment(scene, monkeypatch):
    """The growth's adjustment when the registered views grow by GROWTH runs also when that growth
    registered the last view, before the re-resection and the final adjustment: left to the final
    adjustment from its PnP pose, the last view of a 5-view scene (a fifth of the cameras) cost the
    self-calibration (docs/BENCHMARKS.md §9: 3 failures in 40 scenes at 1 px against 1). So with all
    views registered there is, per growth, a growing adjustment and then the final one."""
    adjusted = []
    adjust = incremental._adjust

    def recorded(g, tracks, vis, max_nfev, fix_focal, final=False):
        adjusted.append((bool(g.registered.all()), final))
        return adjust(g, tracks, vis, max_nfev, fix_focal, final=final)

    monkeypatch.setattr(incremental, "_adjust", recorded)
    calls = _count_growths(monkeypatch)
    g = incremental.grow_reconstruction(scene.tracks, scene.image_size, np.random.default_rng(0))
    assert g.registered.all()
    n_views, counts, last = scene.tracks.shape[0], [], 2
    for k in range(3, n_views + 1):  # the registered-view counts at which the rule adjusts
        if k >= incremental.GROWTH * last:
            counts.append(k)
            last = k
    assert counts[-1] == n_views  # this scene's last view is one of them (8 views: 3, 5, 8)
    at_all = [final for every, final in adjusted if every]
    assert at_all == [False, True] * len(calls)  # per growth: the growing adjustment, then the final
    assert sum(final for _, final in adjusted) == len(calls)
