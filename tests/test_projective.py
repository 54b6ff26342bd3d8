"""Tests of triangulation, resection and the projective reconstruction on §7.1 scenes."""

from __future__ import annotations

import time

import numpy as np
import pytest

from pipeline.errors import EXIT_TOO_LITTLE_DATA, exit_code
from sfmcal.errors import SfmcalError
from sfmcal.projective import (
    canonical_first_camera,
    projective_reconstruction,
    reprojection_residuals,
    resection,
    triangulate,
)
from sfmcal.synthetic import random_scene

from truth import same_up_to_scale




def _solve_point_homography(X_from: np.ndarray, Y_to: np.ndarray) -> np.ndarray:
    """4x4 H with H X_j ~ Y_j for homogeneous X (4, m), Y (4, m): linear, 3 equations per point."""
    rows = []
    for X, Y in zip(X_from.T, Y_to.T):
        Q, _ = np.linalg.qr(Y[:, None] / np.linalg.norm(Y), mode="complete")
        B = Q[:, 1:]  # (4, 3), orthogonal to Y
        rows.append(B.T @ np.kron(np.eye(4), X[None, :]))
    A = np.concatenate(rows)
    return np.linalg.svd(A)[2][-1].reshape(4, 4)


def _true_homogeneous(scene):
    return np.c_[scene.points, np.ones(len(scene.points))].T


def test_triangulate_and_resect_exact():
    s = random_scene(np.random.default_rng(0), 4, n_points=50)
    Y = _true_homogeneous(s)
    X = triangulate(s.cameras, s.tracks)
    assert X.shape == (4, 50)
    np.testing.assert_allclose(np.linalg.norm(X, axis=0), 1.0, atol=1e-12)
    for j in range(50):
        assert same_up_to_scale(X[:, j], Y[:, j]) < 1e-9
    P = resection(Y, s.tracks[2])
    assert same_up_to_scale(P, s.cameras[2]) < 1e-9
    # NaN entries: points seen by < 2 views are NaN, the rest are still exact
    tr = s.tracks.copy()
    tr[1:, 0] = np.nan
    tr[2:, 1] = np.nan
    X2 = triangulate(s.cameras, tr)
    assert np.all(np.isnan(X2[:, 0])) and same_up_to_scale(X2[:, 1], Y[:, 1]) < 1e-9
    with pytest.raises(SfmcalError) as err:
        resection(Y[:, :5], s.tracks[0, :5])
    assert exit_code(err.value) == EXIT_TOO_LITTLE_DATA


@pytest.mark.parametrize("seed", range(4))
def test_noiseless_equals_metric_up_to_one_transform(seed):
    s = random_scene(np.random.default_rng(seed), 5, n_points=60)
    r = projective_reconstruction(s.tracks)
    assert r.registered.all() and r.triangulated.all() and r.in_front.all() and r.quasi_affine
    assert r.reprojection_rms < 1e-6
    assert np.nanmax(np.abs(reprojection_residuals(r.cameras, r.points, s.tracks))) < 1e-6
    Y = _true_homogeneous(s)
    H = _solve_point_homography(r.points, Y)  # Y ~ H X
    for j in range(60):
        assert same_up_to_scale(H @ r.points[:, j], Y[:, j]) < 1e-8
    for i in range(5):  # x = P_true Y = P_true H X  =>  P_proj ~ P_true H
        assert same_up_to_scale(r.cameras[i], s.cameras[i] @ H) < 1e-8


def test_rounded_quasi_affine_frame():
    s = random_scene(np.random.default_rng(10), 5, noise=1.0, n_points=100)
    r = projective_reconstruction(s.tracks)
    X = r.points
    np.testing.assert_allclose(X[3], 1.0)
    np.testing.assert_allclose(X[:3].mean(axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cov(X[:3], bias=True), np.eye(3), atol=1e-10)
    # HZ §21: every point has w > 0 and positive depth in every camera
    w = np.einsum("nj,jm->nm", r.cameras[:, 2, :], X)
    assert np.all(w > 0)
    assert np.all(np.linalg.det(r.cameras[:, :, :3]) > 0)
    np.testing.assert_allclose(np.linalg.norm(r.cameras, axis=(1, 2)), 1.0)


@pytest.mark.parametrize("seed", range(3))
def test_noisy_bundle_adjustment_reaches_noise_level(seed):
    s = random_scene(np.random.default_rng(100 + seed), 5, noise=1.0, n_points=100)
    r = projective_reconstruction(s.tracks)
    r0 = projective_reconstruction(s.tracks, bundle_adjust=False)
    # uniform +-1 px has RMS 1/sqrt(3) = 0.577 per coordinate; a fit with 11*5 + 3*100 - 15
    # parameters on 1000 coordinates leaves sqrt(1 - 340/1000) of it: about 0.47.
    expected = np.sqrt(1 / 3) * np.sqrt(1 - 340 / 1000)
    assert abs(r.reprojection_rms - expected) < 0.05
    assert r.reprojection_rms < r0.reprojection_rms
    assert r0.reprojection_rms == pytest.approx(r.reprojection_rms_linear, rel=1e-6)
    # the BA optimum is at least as good as the true cameras and points
    true_rms = np.sqrt(np.mean((s.tracks - s.tracks_clean) ** 2))
    assert r.reprojection_rms <= true_rms + 1e-9


def test_missing_observations_and_unregistered_view():
    rng = np.random.default_rng(20)
    s = random_scene(rng, 6, noise=0.5, n_points=120)
    tr = s.tracks.copy()
    tr[rng.random(tr.shape[:2]) < 0.2] = np.nan
    tr[5, 4:] = np.nan  # view 5 sees only 4 points: cannot be resected
    r = projective_reconstruction(tr, rng=np.random.default_rng(1))
    assert r.registered.tolist() == [True] * 5 + [False]
    assert np.all(np.isnan(r.cameras[5]))
    n_seen = np.sum(np.all(np.isfinite(tr[:5]), axis=-1), axis=0)
    np.testing.assert_array_equal(r.triangulated, n_seen >= 2)
    assert r.reprojection_rms < 0.5 / np.sqrt(3)
    # reconstruction agrees with the clean geometry: reprojection of the clean tracks
    res = reprojection_residuals(r.cameras[:5], r.points, s.tracks_clean[:5])
    ok = np.isfinite(res).all(axis=-1) & np.isfinite(tr[:5]).all(axis=-1)
    assert np.sqrt(np.mean(res[ok] ** 2)) < 0.3


def test_speed_5_views_100_points():
    s = random_scene(np.random.default_rng(30), 5, noise=1.0, n_points=100)
    projective_reconstruction(s.tracks)
    t0 = time.perf_counter()
    for _ in range(5):
        projective_reconstruction(s.tracks)
    assert (time.perf_counter() - t0) / 5 < 0.6  # ~0.05-0.2 s; slack for a loaded machine


def test_error_paths():
    s = random_scene(np.random.default_rng(40), 3, n_points=30)
    with pytest.raises(SfmcalError) as err:
        projective_reconstruction(s.tracks[:1])
    assert exit_code(err.value) == EXIT_TOO_LITTLE_DATA
    with pytest.raises(SfmcalError):
        projective_reconstruction(s.tracks[..., 0])
    tr = s.tracks.copy()
    tr[0, 7:] = np.nan  # views share at most 7 points
    tr[1, :7] = np.nan
    tr[2, :] = np.nan
    with pytest.raises(SfmcalError, match="8 tracked points") as err:
        projective_reconstruction(tr)
    assert exit_code(err.value) == EXIT_TOO_LITTLE_DATA


def test_orientation_signs_when_half_the_cameras_are_flipped():
    from sfmcal.projective import _orient_signs

    rng = np.random.default_rng(50)
    w_true = rng.uniform(0.5, 2.0, (4, 100))
    s_true = np.array([1.0, -1.0, 1.0, -1.0])  # a tie for a vote started from all +1
    sigma_true = np.where(rng.random(100) < 0.5, 1.0, -1.0)
    w = w_true * s_true[:, None] * sigma_true[None, :]
    s, sigma = _orient_signs(w, np.ones_like(w, bool))
    assert np.all(w * s[:, None] * sigma[None, :] > 0)


def _truly_quasi_affine(r, s) -> bool:
    """Does the true plane at infinity, seen in the reconstruction's frame, leave all points and
    all camera centres on one side (noiseless scenes only)?"""
    H = _solve_point_homography(r.points, _true_homogeneous(s))  # Y ~ H X
    C = np.linalg.svd(r.cameras)[2][:, -1, :]
    C = C / C[:, 3:]  # the centres are finite in a quasi-affine frame; points have X[3] = 1
    sides = np.sign(np.r_[H[3] @ r.points, C @ H[3]])
    return bool(np.all(sides == sides[0]))


def test_many_scenes_are_quasi_affine_and_in_front():
    rng = np.random.default_rng(60)
    n_ambiguous = 0
    for k in range(30):
        lens = "wide" if k % 2 else "medium"
        s = random_scene(rng, 2 + k % 4, lens=lens, object_width=170.0, noise=float(k % 3))
        r = projective_reconstruction(s.tracks)
        assert r.registered.all() and r.quasi_affine and r.in_front.all(), k
        w = np.einsum("nj,jm->nm", r.cameras[:, 2, :], r.points)
        assert np.all(w > 0) and np.all(np.linalg.det(r.cameras[:, :, :3]) > 0), k
        if k % 3 == 0:  # noiseless: check against the truth, also when two frames were possible
            assert _truly_quasi_affine(r, s), k
            n_ambiguous += r.centres_ambiguous
    assert n_ambiguous >= 1  # the ambiguous case (centres separable from the points) is covered


def test_two_views_and_eight_points():
    s = random_scene(np.random.default_rng(70), 2, noise=0.5, n_points=50)
    r = projective_reconstruction(s.tracks)
    assert r.registered.all() and r.in_front.all() and 0 < r.reprojection_rms < 0.5 / np.sqrt(3)
    s = random_scene(np.random.default_rng(71), 3, n_points=8)
    r = projective_reconstruction(s.tracks)
    assert r.registered.all() and r.reprojection_rms < 1e-6


def test_canonical_first_camera_keeps_images_and_orientation():
    s = random_scene(np.random.default_rng(80), 4, noise=1.0, n_points=60)
    r = projective_reconstruction(s.tracks)
    cams, X, A = canonical_first_camera(r.cameras, r.points, index=2)
    np.testing.assert_allclose(cams[2] * np.sqrt(3), np.eye(3, 4), atol=1e-12)
    np.testing.assert_allclose(A[3], [0, 0, 0, 1])
    np.testing.assert_allclose(X[3], 1.0)
    assert np.linalg.det(A) > 0
    res0 = reprojection_residuals(r.cameras, r.points, s.tracks)
    res1 = reprojection_residuals(cams, X, s.tracks)
    np.testing.assert_allclose(res1, res0, atol=1e-8)
    w = np.einsum("nj,jm->nm", cams[:, 2, :], X)
    assert np.all(w > 0) and np.all(np.linalg.det(cams[:, :, :3]) > 0)
    bad = r.cameras.copy()
    bad[1] = np.nan
    with pytest.raises(SfmcalError):
        canonical_first_camera(bad, r.points, index=1)


def test_robust_loss_and_outlier_rejection():
    rng = np.random.default_rng(90)
    s = random_scene(rng, 5, noise=1.0, n_points=150)
    tr = s.tracks.copy()
    bad = rng.random(tr.shape[:2]) < 0.03
    tr[bad] += rng.choice([-1, 1], size=(bad.sum(), 2)) * rng.uniform(10, 40, (bad.sum(), 2))
    plain = projective_reconstruction(tr)
    r = projective_reconstruction(tr, loss="huber", outlier_threshold=4.0)
    assert np.all(~r.inliers[bad])  # every gross error is dropped ...
    assert (~r.inliers & ~bad).sum() <= 0.02 * (~bad).sum()  # ... and few good ones
    assert 0.4 < r.reprojection_rms < 0.577
    res = reprojection_residuals(r.cameras, r.points, s.tracks_clean)
    res_plain = reprojection_residuals(plain.cameras, plain.points, s.tracks_clean)
    assert np.sqrt(np.nanmean(res**2)) < 0.6 < np.sqrt(np.nanmean(res_plain**2))
    assert plain.inliers.sum() == np.isfinite(tr[..., 0]).sum()  # nothing dropped by default


def test_a_non_quasi_affine_start_is_retried_from_the_next_initial_pair(monkeypatch):
    """The reconstruction from the best-conditioned pair may end in a wrong basin (not quasi-
    affine: templeRing with --seed 1); the next pairs are tried, and if none is quasi-affine the
    one with the lowest reprojection RMS is returned (still flagged)."""
    import sfmcal.projective as proj
    from sfmcal.synthetic import random_scene

    sc = random_scene(np.random.default_rng(2), 5, noise=0.5)
    real = proj._reconstruct_from
    tried = []

    def first_fails(tracks, xn, vis, T, i0, j0, *rest):
        rec = real(tracks, xn, vis, T, i0, j0, *rest)
        tried.append((i0, j0))
        if len(tried) == 1:
            rec.quasi_affine = False
        return rec

    monkeypatch.setattr(proj, "_reconstruct_from", first_fails)
    rec = proj.projective_reconstruction(sc.tracks, rng=np.random.default_rng(0))
    assert len(tried) == 2 and tried[0] != tried[1] and rec.quasi_affine and rec.initial_pair == tried[1]

    rms = iter([3.0, 1.0, 2.0])

    def all_fail(*args):
        rec = real(*args)
        rec.quasi_affine, rec.reprojection_rms = False, next(rms)
        return rec

    monkeypatch.setattr(proj, "_reconstruct_from", all_fail)
    rec = proj.projective_reconstruction(sc.tracks, rng=np.random.default_rng(0))
    assert not rec.quasi_affine and rec.reprojection_rms == 1.0 and proj.MAX_INITIAL_PAIRS == 3


def test_adjusted_near_builds_one_layout_for_replicates_of_one_pattern(monkeypatch):
    """A bootstrap's replicates share their observation pattern: adjusted_near builds the Schur
    layout once for them, and each replicate's cameras are bit for bit those of a layout built
    afresh; another pattern builds another."""
    import sfmcal.lm as lm
    import sfmcal.projective as pr

    s = random_scene(np.random.default_rng(5), 5, noise=0.0, n_points=60)
    Xh = np.c_[s.points, np.ones(len(s.points))].T
    tracks = s.tracks_clean.copy()
    tracks[0, :7] = np.nan  # a pattern with holes
    built = []
    real = lm._Layout.__init__

    def counting(self, *a, **k):
        built.append(1)
        real(self, *a, **k)

    monkeypatch.setattr(lm._Layout, "__init__", counting)
    pr._NEAR_LAYOUT[0] = None
    rng = np.random.default_rng(0)
    noisy = [tracks + rng.normal(0, 0.5, tracks.shape) for _ in range(3)]
    shared = [pr.adjusted_near(s.cameras, Xh, x) for x in noisy]
    assert len(built) == 1
    for x, P in zip(noisy, shared):
        pr._NEAR_LAYOUT[0] = None
        assert np.array_equal(pr.adjusted_near(s.cameras, Xh, x), P)
    other = tracks.copy()
    other[1, :5] = np.nan
    n = len(built)
    pr.adjusted_near(s.cameras, Xh, other)
    assert len(built) == n + 1


def test_schur_lm_refuses_another_problems_layout():
    import sfmcal.lm as lm

    lay = lm.schur_layout(np.array([0, 1, 0, 1]), np.array([0, 0, 1, 1]), 0, 11, 2, 2)
    with pytest.raises(ValueError, match="not this problem's"):
        lm.schur_lm(lambda st, j: None, lambda *a: None, None, np.array([0, 1, 1, 0]), np.array([0, 0, 1, 1]), 0, 11,
                    2, 2, layout=lay)
