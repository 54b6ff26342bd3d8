"""The motion classifier of Theorem 1 / Table 2 (seed §6.4) on exact and estimated matrices."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import sfmcal
from sfmcal.epipolar import homography_dlt, normalized_eight_point
from sfmcal.linalg import fundamental_from_cameras
from sfmcal.motion import CLASSES, ESTIMATED_TOLERANCES, motion_ratios
from pipeline.experiments.motion_pairs import camera_pair
from sfmcal import screw

SIZE = (1024, 768)
K = np.array([[900.0, 2.0, 530.0], [0.0, 880.0, 371.0], [0.0, 0.0, 1.0]])
F_CLASSES = ["pure translation", "turntable", "transfocal", "general"]


def exact_matrix(pair, cls):
    P_a, P_b = pair.cameras
    if cls in ("no motion", "unifocal"):
        return {"H": K @ pair.R_b @ pair.R_a.T @ np.linalg.inv(K) * 3.7}
    return {"F": fundamental_from_cameras(P_a, P_b) * -2.1}


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(CLASSES))
def test_every_class_is_recognised_from_exact_matrices(seed, cls):
    rng = np.random.default_rng(seed)
    pair = camera_pair(rng, cls, K, angle_range=(0.05, 2.5))
    assert screw.screw_decomposition(K, pair.R_a, pair.t_a, pair.R_b, pair.t_b).motion_class == cls
    assert sfmcal.classify_motion(**exact_matrix(pair, cls), image_size=SIZE) == cls


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(F_CLASSES))
def test_classes_from_the_forward_model_in_pixel_coordinates(seed, cls):
    """Scenarios straight from Eq. 1, 12 and 15 (pixel K, no image normalisation)."""
    rng = np.random.default_rng(seed)
    from truth import random_K, random_rotation
    Kp, R = random_K(rng, normalised=False), random_rotation(rng)
    theta = rng.uniform(0.1, np.pi - 0.1)
    if cls == "pure translation":
        F = np.cross(np.eye(3), Kp @ R @ rng.normal(size=3))  # [e]_x
    elif cls == "turntable":
        F = screw.fundamental_turntable(Kp, R, theta)
    elif cls == "transfocal":
        F = screw.fundamental_transfocal(Kp, R, theta)
    else:
        F = screw.fundamental_from_screw(Kp, R, theta, rng.choice([-1, 1]) * rng.uniform(0.2, 5))
    assert sfmcal.classify_motion(F=F) == cls


@pytest.mark.parametrize("cls", CLASSES)
def test_classes_from_estimated_matrices_at_one_pixel_of_noise(cls):
    """Tolerances chosen from the measurements of docs/MOTION_CLASSES.md; 40 pairs per class."""
    rng = np.random.default_rng(1234)
    hits = 0
    for _ in range(40):
        pair = camera_pair(rng, cls, K)
        xa, xb = pair.project(1.0, rng)
        if cls in ("no motion", "unifocal"):
            got = sfmcal.classify_motion(H=homography_dlt(xa, xb), image_size=SIZE, tolerances=ESTIMATED_TOLERANCES)
        else:
            got = sfmcal.classify_motion(F=normalized_eight_point(xa, xb), image_size=SIZE,
                                         tolerances=ESTIMATED_TOLERANCES)
        hits += got == cls
    assert hits >= 38


def test_exact_tolerances_reject_noisy_special_motions():
    """Without the estimated tolerances a noisy turntable F looks general: the tolerance is the point."""
    rng = np.random.default_rng(5)
    pair = camera_pair(rng, "turntable", K)
    xa, xb = pair.project(1.0, rng)
    F = normalized_eight_point(xa, xb)
    assert sfmcal.classify_motion(F=F, image_size=SIZE) == "general"
    assert sfmcal.classify_motion(F=F, image_size=SIZE, tolerances=ESTIMATED_TOLERANCES) == "turntable"
    assert motion_ratios(F=F, image_size=SIZE)["turntable_ratio"] > 0


def test_bad_arguments():
    with pytest.raises(ValueError):
        sfmcal.classify_motion()
    with pytest.raises(ValueError):
        sfmcal.classify_motion(F=np.eye(3), H=np.eye(3))
    with pytest.raises(ValueError):
        sfmcal.classify_motion(H=np.zeros((3, 3)))
