"""Comparison metrics against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.datasets import GroundTruth
from pipeline.ground_truth_errors import (align_similarity, camera_center_errors, compare, focal_error_percent,
                              frobenius_error, principal_point_error_px, rotation_angle_deg,
                              rotation_errors_deg, scene_extent)
from sfmcal.linalg import rotation_about_axis

K_GT = np.array([[1000.0, 0, 500], [0, 800, 400], [0, 0, 1]])


def test_focal_error_percent_by_hand():
    K = np.array([[1010.0, 0, 500], [0, 784, 400], [0, 0, 1]])   # +1 % and -2 %
    fe = focal_error_percent(K, K_GT)
    assert fe.fx == pytest.approx(1.0, abs=1e-12)
    assert fe.fy == pytest.approx(2.0, abs=1e-12)
    assert fe.mean == pytest.approx(1.5, abs=1e-12)
    # K given up to scale (K[2,2] != 1) is normalised first
    assert focal_error_percent(3 * K, K_GT).mean == pytest.approx(1.5, abs=1e-12)


def test_principal_point_error_is_euclidean():
    K = K_GT.copy()
    K[0, 2] += 3
    K[1, 2] -= 4
    assert principal_point_error_px(K, K_GT) == pytest.approx(5.0, abs=1e-12)
    assert principal_point_error_px(K_GT, K_GT) == 0.0


def test_frobenius_error_by_hand():
    I = np.eye(3)
    D = np.diag([2.0, 2.0, 1.0])
    a, b = 2 / 3 - 1 / np.sqrt(3), 1 / 3 - 1 / np.sqrt(3)
    assert frobenius_error(D, I) == pytest.approx(np.sqrt(2 * a * a + b * b), abs=1e-15)
    assert frobenius_error(5 * K_GT, K_GT) == pytest.approx(0.0, abs=1e-15)
    # a principal point 8 px off at f ≈ 900 (the peer's default): the README's ≈ 0.0055
    K0 = np.array([[920.0, 0, 506.6], [0, 921.8, 335.4], [0, 0, 1]])
    K1 = K0.copy()
    K1[:2, 2] = [511.5, 341.0]
    assert 0.003 < frobenius_error(K1, K0) < 0.008


def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.mark.parametrize("seed", range(5))
def test_align_similarity_recovers_a_known_similarity(seed):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(12, 3))
    s, R, t = 10 ** rng.uniform(-2, 2), _random_rotation(rng), rng.normal(size=3) * 5
    Y = s * X @ R.T + t
    s2, R2, t2 = align_similarity(X, Y)
    assert s2 == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9 * max(1, s))
    assert np.linalg.det(R2) == pytest.approx(1.0, abs=1e-12)


def test_align_similarity_never_returns_a_reflection():
    rng = np.random.default_rng(7)
    X = rng.normal(size=(10, 3))
    Y = X * np.array([1, 1, -1])   # a mirror image: best proper rotation, det +1
    _, R, _ = align_similarity(X, Y)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_camera_center_errors_after_alignment():
    rng = np.random.default_rng(3)
    C_gt = rng.normal(size=(6, 3)) * 4
    s, R = 0.3, _random_rotation(rng)
    C_est = ((C_gt - 1.0) @ R) / s        # C_gt = s R C_est + 1
    ce = camera_center_errors(C_est, C_gt)
    np.testing.assert_allclose(ce.errors, 0, atol=1e-9)
    # perturb one estimated centre: with 6 points the error is seen at that camera most
    C_bad = C_est.copy()
    C_bad[2] += np.array([1.0, 0, 0]) / s * 0.01
    ce = camera_center_errors(C_bad, C_gt)
    assert ce.errors.argmax() == 2 and 0.004 < ce.errors[2] < 0.01
    assert ce.extent == pytest.approx(scene_extent(C_gt))
    np.testing.assert_allclose(ce.relative, ce.errors / ce.extent)


def test_scene_extent_is_the_largest_pairwise_distance():
    C = np.array([[0, 0, 0], [3, 4, 0], [1, 1, 1.0]])
    assert scene_extent(C) == pytest.approx(5.0)


def test_rotation_angle_and_errors():
    axis = np.array([1.0, 2.0, 2.0]) / 3
    for ang in (0.0, 1e-7, 0.3, 3.0):
        assert rotation_angle_deg(rotation_about_axis(axis, ang)) == pytest.approx(
            np.degrees(ang), abs=1e-9)
    rng = np.random.default_rng(0)
    R_gt = np.stack([_random_rotation(rng) for _ in range(4)])
    Ra = _random_rotation(rng)
    R_est = R_gt @ Ra                      # the estimate's world is rotated by Ra
    np.testing.assert_allclose(rotation_errors_deg(R_est, R_gt, Ra), 0, atol=1e-9)
    assert rotation_errors_deg(R_est, R_gt).min() > 1e-3   # without the alignment: not 0
    d = rotation_about_axis(axis, np.radians(2.0))
    np.testing.assert_allclose(rotation_errors_deg(d @ R_est, R_gt, Ra), 2.0, atol=1e-9)


def _gt(n=6, seed=0):
    rng = np.random.default_rng(seed)
    R = np.stack([_random_rotation(rng) for _ in range(n)])
    C = rng.normal(size=(n, 3)) * 3
    t = -np.einsum("nij,nj->ni", R, C)
    return GroundTruth([f"{i:04d}.jpg" for i in range(n)], (1000, 800), K_GT.copy(), R, t, C,
                       "synthetic")


def test_compare_matches_by_name_and_undoes_the_similarity():
    gt = _gt()
    rng = np.random.default_rng(5)
    s, Ra, ta = 2.5, _random_rotation(rng), np.array([1.0, -2, 3])
    # estimate in another world: x_gt = s Ra x_est + ta; cameras 4, 0, 2, 1, 5 (3 missing)
    order = [4, 0, 2, 1, 5]
    C_est = (gt.centers[order] - ta) @ Ra / s
    R_est = gt.R[order] @ Ra
    t_est = -np.einsum("nij,nj->ni", R_est, C_est)
    K = K_GT.copy()
    K[0, 0] *= 1.02
    est = {"K": K, "names": [f"sub/{gt.image_names[i]}" for i in order] + ["other.jpg"],
           "R": np.concatenate([R_est, np.eye(3)[None]]),
           "t": np.concatenate([t_est, np.zeros((1, 3))])}
    r = compare(est, gt)
    assert r["registered"] == 5 and r["total"] == 6
    assert r["fx_error_percent"] == pytest.approx(2.0) and r["fy_error_percent"] == pytest.approx(0)
    assert r["focal_error_percent"] == pytest.approx(1.0)
    assert r["principal_point_error_px"] == 0.0
    assert r["center_error_max"] < 1e-9 and r["rotation_error_max_deg"] < 1e-7
    assert r["similarity_scale"] == pytest.approx(s)


def test_compare_without_poses_gives_intrinsic_errors_only():
    gt = _gt()
    r = compare({"K": K_GT, "names": gt.image_names[:2], "R": None, "t": None}, gt)
    assert r["registered"] == 2 and r["frobenius_error"] == 0.0
    assert r["center_error_median"] is None and r["rotation_error_median_deg"] is None
