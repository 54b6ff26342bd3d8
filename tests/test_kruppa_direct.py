"""Direct self-calibration from fundamental matrices by Kruppa-constraint manifolds (seed §4.1-4.2)."""

import itertools

import numpy as np
import pytest

import sfmcal
from sfmcal.errors import CalibrationError, DegenerateError, SfmcalError
from sfmcal.kruppa_direct import (fundamentals_from_tracks, kruppa_residuals, kruppa_self_calibration,
                                  refine_kruppa)
from sfmcal.linalg import frobenius_error, fundamental_from_cameras, skew
from sfmcal.motion import image_normalising_transform
from sfmcal.synthetic import random_scene


k_error = frobenius_error  # the seed's error ||K/||K|| - K'/||K'||||_F


def scene_fs(seed, n_views, noise=0.0):
    sc = random_scene(np.random.default_rng(seed), n_views, "wide", noise=noise)
    Fs = [fundamental_from_cameras(sc.cameras[i], sc.cameras[j])
          for i, j in itertools.combinations(range(n_views), 2)]
    return sc, Fs


def test_kruppa_equations_vanish_at_the_true_K_only():
    sc, Fs = scene_fs(11, 4)
    T = image_normalising_transform(sc.image_size)  # the calibrator works in normalised coordinates
    Ti = np.linalg.inv(T)
    Fn = np.asarray([Ti.T @ F @ Ti for F in Fs])
    Kn = T @ sc.K
    r = kruppa_residuals(Kn, Fn)
    assert r.shape == (6, 6)
    assert np.abs(r).max() < 1e-12
    K_off = Kn.copy()
    K_off[0, 0] *= 1.05
    assert np.sqrt(np.mean(kruppa_residuals(K_off, Fn) ** 2)) > 1e-3
    # batched K
    both = kruppa_residuals(np.stack([Kn, K_off]), Fn)
    assert both.shape == (2, 6, 6) and np.allclose(both[1], kruppa_residuals(K_off, Fn))


def test_refinement_of_the_kruppa_equations_returns_to_the_truth_from_nearby():
    sc, Fs = scene_fs(12, 4)
    K0 = sc.K + np.array([[15.0, 5.0, -20.0], [0, -10.0, 25.0], [0, 0, 0]])
    K, rms = refine_kruppa(K0, np.asarray(Fs))
    assert rms < 1e-12
    assert k_error(K, sc.K) < 1e-9


@pytest.mark.parametrize("method", ["kruppa-mcmc", "kruppa-voting"])
def test_noiseless_scenes_give_the_true_K(method):
    """Acceptance: noiseless 3-5 view scenes, err <= 1e-4 (median; here every seed)."""
    errs = []
    for seed, n_views in [(0, 4), (1, 5), (4, 3)]:
        sc, Fs = scene_fs(seed, n_views)
        K, cands = kruppa_self_calibration(Fs, sc.image_size, method, np.random.default_rng(seed))
        assert K[2, 2] == pytest.approx(1.0)
        assert cands[0].goodness < 1e-8 and np.allclose(cands[0].K, K)
        errs.append(k_error(K, sc.K))
    assert np.median(errs) <= 1e-4
    assert max(errs) <= 1e-6


def test_calibrate_cameras_kruppa_gives_plane_at_infinity_and_metric_cameras():
    sc, _ = scene_fs(5, 4)
    rng = np.random.default_rng(50)
    H = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    P = np.einsum("nij,jk->nik", sc.cameras, H)  # projective cameras, same basis
    res = sfmcal.calibrate_cameras(P, sc.image_size, method="kruppa-mcmc", seed=1)
    assert k_error(res.K, sc.K) < 1e-8
    pi = H.T @ np.array([0.0, 0.0, 0.0, 1.0])  # the plane at infinity in the projective basis
    a_true = -pi[:3] / pi[3]
    assert np.allclose(res.plane_at_infinity, a_true, atol=1e-6 * (1 + np.abs(a_true).max()))
    for Pm in res.cameras:
        R = np.linalg.solve(res.K, Pm[:, :3])
        assert np.linalg.norm(R @ R.T - np.eye(3)) < 1e-8 and np.linalg.det(R) > 0
    assert res.method == "kruppa-mcmc" and len(res.pairs) == 6
    assert set(res.motion_classes.values()) == {"general"}


def test_calibrate_tracks_kruppa_direct_noiseless():
    sc = random_scene(np.random.default_rng(7), 4, "wide")
    res = sfmcal.calibrate_tracks(sc.tracks, sc.image_size, method="kruppa-voting", seed=0,
                                  refine_skew=True)  # the seed's cameras have skew
    assert k_error(res.K_self_calibration, sc.K) < 1e-6
    assert k_error(res.K, sc.K) < 1e-6
    assert np.all(np.isfinite(res.cameras))
    assert "fundamental" in res.timings and "intersection" in res.timings


def test_fundamentals_from_tracks_skips_pairs_without_enough_common_points():
    sc = random_scene(np.random.default_rng(8), 3, "wide", n_points=40)
    tracks = sc.tracks.copy()
    tracks[2, :35] = np.nan  # view 2 shares only 5 points with the others
    pairs, Fs = fundamentals_from_tracks(tracks)
    assert pairs == [(0, 1)]
    F_true = fundamental_from_cameras(sc.cameras[0], sc.cameras[1])
    F_true = F_true / np.linalg.norm(F_true)
    assert min(np.linalg.norm(Fs[0] - F_true), np.linalg.norm(Fs[0] + F_true)) < 1e-8


# ------------------------------------------------------------------------------- failure paths
def test_fewer_than_three_fundamental_matrices_is_a_calibration_error():
    sc, Fs = scene_fs(0, 3)
    with pytest.raises(CalibrationError, match="at least 3 fundamental matrices"):
        kruppa_self_calibration(Fs[:2], sc.image_size, "kruppa-mcmc", np.random.default_rng(0))


def test_degenerate_fundamental_matrices_are_set_aside_with_a_message():
    sc, Fs = scene_fs(0, 3)
    pure_translation = skew(np.array([0.3, -0.2, 1.0]))  # F = [t]x: Theorem 1 (iii)
    rank_one = np.outer([1.0, 2.0, 3.0], [0.5, -1.0, 2.0])
    with pytest.raises(DegenerateError, match=r"only 2 of 4 .*general motion"):
        kruppa_self_calibration([Fs[0], Fs[1], pure_translation, rank_one], sc.image_size, "kruppa-mcmc",
                                np.random.default_rng(0))
    with pytest.raises(DegenerateError):
        kruppa_self_calibration([Fs[0], np.full((3, 3), np.nan), pure_translation], sc.image_size,
                                "kruppa-voting", np.random.default_rng(0))


def test_unknown_method_and_too_few_registered_views():
    sc, Fs = scene_fs(0, 3)
    with pytest.raises(SfmcalError, match="unknown Kruppa method"):
        kruppa_self_calibration(Fs, sc.image_size, "kruppa-surfit", np.random.default_rng(0))
    cams = sc.cameras.copy()
    cams[2] = np.nan
    with pytest.raises(CalibrationError, match="at least 3 registered views"):
        sfmcal.calibrate_cameras(cams, sc.image_size, method="kruppa-mcmc")


@pytest.mark.slow
@pytest.mark.parametrize("method", ["kruppa-mcmc", "kruppa-voting"])
def test_one_pixel_noise_median_error(method):
    """1 px uniform noise, 5 views: the direct method alone stays below 1e-2 (median of 6),
    and the metric bundle adjustment of calibrate_tracks brings it below 1e-3."""
    errs, errs_ba = [], []
    for seed in range(6):
        sc = random_scene(np.random.default_rng(seed), 5, "wide", noise=1.0)
        try:
            res = sfmcal.calibrate_tracks(sc.tracks, sc.image_size, method=method, seed=seed,
                                          refine_skew=True)  # the seed's cameras have skew
        except CalibrationError:
            errs.append(np.inf)
            errs_ba.append(np.inf)
            continue
        errs.append(k_error(res.K_self_calibration, sc.K))
        errs_ba.append(k_error(res.K, sc.K))
    assert np.median(errs) < 1e-2
    assert np.median(errs_ba) < 1e-3


def test_fundamental_matrices_of_different_cameras_have_no_common_K():
    """F's of two scenes with different K: no K satisfies all Kruppa equations -> CalibrationError."""
    sc_a, Fs_a = scene_fs(20, 3)
    sc_b, Fs_b = scene_fs(21, 3)
    assert k_error(sc_a.K, sc_b.K) > 0.05
    with pytest.raises(CalibrationError, match="Kruppa"):
        kruppa_self_calibration(Fs_a[:2] + Fs_b[:2], sc_a.image_size, "kruppa-mcmc", np.random.default_rng(0),
                                n_triples=2)
