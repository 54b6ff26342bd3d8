"""The forward model of the seed (§2, §6.2-6.3, Appendix A) against camera matrices."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import sfmcal
from sfmcal import screw
from sfmcal.linalg import fundamental_from_cameras, frobenius_normalize

from truth import random_K, random_rotation, rotation_about, same_up_to_scale

seeds = st.integers(min_value=0, max_value=2**32 - 1)




@settings(max_examples=60, deadline=None)
@given(seeds)
def test_eq1_is_the_fundamental_matrix_of_the_two_cameras(seed):
    rng = np.random.default_rng(seed)
    K, R = random_K(rng, normalised=False), random_rotation(rng)
    theta, gamma = rng.uniform(0.05, np.pi - 0.05), rng.uniform(-3, 3)
    P_A, P_B = screw.scenario_cameras(K, R, theta, gamma)
    F = sfmcal.fundamental_from_screw(K, R, theta, gamma)
    assert same_up_to_scale(F, fundamental_from_cameras(P_A, P_B)) < 1e-9
    # x_B^T F x_A = 0 for projected points (orientation of Eq. 1)
    X = np.c_[rng.normal(size=(20, 3)) * 3, np.ones(20)]
    xa, xb = X @ P_A.T, X @ P_B.T
    r = np.einsum("ni,ij,nj->n", xb, frobenius_normalize(F), xa)
    assert np.abs(r).max() / (np.linalg.norm(xa, axis=1) * np.linalg.norm(xb, axis=1)).max() < 1e-12


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_epipoles_and_identities_of_appendix_a3(seed):
    rng = np.random.default_rng(seed)
    K, R = random_K(rng), random_rotation(rng)
    theta, gamma = rng.uniform(0.05, np.pi - 0.05), rng.uniform(-3, 3)
    FA, FS = screw.fundamental_parts(K, R, theta, gamma)
    F = FA + FS
    H = K @ R
    h1, h2, h3 = H.T
    e_A, e_B = screw.epipoles(K, R, theta, gamma)
    assert np.linalg.norm(F @ e_A) < 1e-12 * np.linalg.norm(F) * np.linalg.norm(e_A)  # Eq. 38
    assert np.linalg.norm(e_B @ F) < 1e-12 * np.linalg.norm(F) * np.linalg.norm(e_B)  # Eq. 39
    c, s = np.cos(theta), np.sin(theta)
    assert np.allclose(FS @ h1, gamma * s * np.cross(h2, h3), atol=1e-12)  # Eq. 34
    assert np.allclose(FS @ h3, (1 - c) * np.cross(h1, h3), atol=1e-12)  # Eq. 36
    m = s * h2 + gamma * c * h3
    assert np.allclose(FS @ m, -(1 - c) * (s * np.cross(h1, h2) + gamma * np.cross(h1, h3)), atol=1e-12)  # Eq. 37
    # hin(S) maps vanishing points of A to those of B and has det 1
    P_A, P_B = screw.scenario_cameras(K, R, theta, gamma)
    Hinf = screw.hin(K, R, theta)
    d = rng.normal(size=3)
    assert same_up_to_scale(Hinf @ (P_A[:, :3] @ d), P_B[:, :3] @ d) < 1e-12
    assert np.linalg.det(Hinf) == pytest.approx(1.0, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_screw_decomposition_turns_any_camera_pair_into_a_scenario(seed):
    rng = np.random.default_rng(seed)
    K = random_K(rng, normalised=False)
    R_a, R_b = random_rotation(rng), random_rotation(rng)
    t_a, t_b = rng.normal(size=3) * 2, rng.normal(size=3) * 2
    d = screw.screw_decomposition(K, R_a, t_a, R_b, t_b)
    assert d.motion_class == "general" and 0 <= d.theta <= np.pi
    P_a, P_b = K @ np.c_[R_a, t_a], K @ np.c_[R_b, t_b]
    S_A, S_B = screw.scenario_cameras(d.K, d.R, d.theta, d.gamma)
    assert same_up_to_scale(P_a @ d.frame, S_A) < 1e-9
    assert same_up_to_scale(P_b @ d.frame, S_B) < 1e-9
    assert same_up_to_scale(screw.fundamental_from_screw(d.K, d.R, d.theta, d.gamma),
                            fundamental_from_cameras(P_a, P_b)) < 1e-9
    assert np.allclose(d.R @ d.R.T, np.eye(3), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_turntable_and_transfocal_forward_models(seed):
    rng = np.random.default_rng(seed)
    K, R_a = random_K(rng), random_rotation(rng)
    C_a = rng.normal(size=3)
    t_a = -R_a @ C_a
    w = rng.normal(size=3)
    w /= np.linalg.norm(w)
    Rd = rotation_about(w, rng.uniform(0.2, 2.8))
    # turntable: rotation about an axis that misses C_a, no slide along it (Eq. 12-14)
    p = C_a + rng.normal(size=3)
    td = (np.eye(3) - Rd) @ p
    R_b, t_b = R_a @ Rd, R_a @ td + t_a
    d = screw.screw_decomposition(K, R_a, t_a, R_b, t_b)
    assert d.motion_class == "turntable" and abs(d.gamma) < 1e-9
    assert same_up_to_scale(screw.fundamental_turntable(d.K, d.R, d.theta),
                            fundamental_from_cameras(K @ np.c_[R_a, t_a], K @ np.c_[R_b, t_b])) < 1e-9
    # transfocal: the axis passes through C_a (Eq. 15-17, frame of §6.3)
    td = (np.eye(3) - Rd) @ C_a + rng.uniform(0.3, 2.0) * w
    R_b, t_b = R_a @ Rd, R_a @ td + t_a
    d = screw.screw_decomposition(K, R_a, t_a, R_b, t_b)
    assert d.motion_class == "transfocal"
    P_a, P_b = K @ np.c_[R_a, t_a], K @ np.c_[R_b, t_b]
    T_A, T_B = screw.transfocal_cameras(d.K, d.R, d.theta)
    assert same_up_to_scale(P_a @ d.frame, T_A) < 1e-9 and same_up_to_scale(P_b @ d.frame, T_B) < 1e-9
    assert same_up_to_scale(screw.fundamental_transfocal(d.K, d.R, d.theta), fundamental_from_cameras(P_a, P_b)) < 1e-9


def test_degenerate_pairs_are_named():
    K = random_K(np.random.default_rng(0))
    R = random_rotation(np.random.default_rng(1))
    t = np.array([0.3, -0.2, 1.0])
    assert screw.screw_decomposition(K, R, t, R, t).motion_class == "no motion"
    assert screw.screw_decomposition(K, R, t, R, t + [1.0, 0.5, 0.0]).motion_class == "pure translation"
    Rd = rotation_about([0.2, 1.0, 0.1], 0.7)  # rotation about the optical centre
    C = -R.T @ t
    R_b = R @ Rd
    assert screw.screw_decomposition(K, R, t, R_b, -R_b @ C).motion_class == "unifocal"
