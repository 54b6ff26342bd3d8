"""Exact ground truth for the manifold tests: random metric scenes, their projective frames, and
where each scenario sits in the coordinates of the seed's parameterisations."""

from __future__ import annotations

import numpy as np

from sfmcal import screw
from sfmcal.linalg import frobenius_normalize, normalize, skew
from sfmcal.manifolds import KruppaManifold, ModulusManifold


def same_up_to_scale(A, B) -> float:
    """max |A/||A|| -+ B/||B|||, with the better sign (arrays of any shape)."""
    A = np.ravel(A) / np.linalg.norm(A)
    B = np.ravel(B) / np.linalg.norm(B)
    return float(min(np.abs(A - B).max(), np.abs(A + B).max()))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = normalize(rng.normal(size=4))
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotation_about(axis, angle) -> np.ndarray:
    n = normalize(np.asarray(axis, float))
    Kx = skew(n)
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def random_K(rng: np.random.Generator, normalised: bool = True) -> np.ndarray:
    """A plausible K: in normalised image units (f ~ 1) or in pixels of a 1000x1000 image."""
    f = 1.0 + 0.2 * rng.uniform(-1, 1)
    K = np.array([[f, 0.04 * rng.uniform(-1, 1), 0.15 * rng.uniform(-1, 1)],
                  [0.0, f + 0.05 * rng.uniform(-1, 1), 0.15 * rng.uniform(-1, 1)],
                  [0.0, 0.0, 1.0]])
    if not normalised:
        K = np.diag([500.0, 500.0, 1.0]) @ K @ np.diag([1.0, 1.0, 1.0])
        K[:2, 2] += 500.0
    return K


def projective_frame(K, Rs, ts, a_hat):
    """Metric cameras ``K [R_i | t_i]`` (R_1 = I, t_1 = 0) moved into a projective frame by
    ``Gamma = [[K^-1, 0], [-a_hat^T, 1]]`` (seed Eq. 5-6): ``P_1 = [I | 0]``. (n, 3, 4)"""
    G = np.zeros((4, 4))
    G[:3, :3] = np.linalg.inv(K)
    G[3, :3] = -a_hat
    G[3, 3] = 1.0
    return np.stack([K @ np.c_[R, t] @ G for R, t in zip(Rs, ts)])


def random_metric_views(rng, n_views, K=None):
    """n metric views, R_1 = I, t_1 = 0, every pair in well-conditioned general motion: screw
    rotation in [0.25, pi - 0.25] (Theorem 1 excludes multiples of pi) and |gamma| in [0.1, 10]
    (away from turntable and transfocal motion). Returns K, Rs, ts."""
    K = random_K(rng) if K is None else K
    while True:
        Rs = [np.eye(3)] + [rotation_about(rng.normal(size=3), rng.uniform(0.3, 2.6)) for _ in range(n_views - 1)]
        ts = [np.zeros(3)] + [rng.normal(size=3) for _ in range(n_views - 1)]
        ok = True
        for i in range(n_views):
            for j in range(i + 1, n_views):
                d = screw.screw_decomposition(K, Rs[i], ts[i], Rs[j], ts[j])
                ok &= 0.25 < d.theta < np.pi - 0.25 and 0.1 < abs(d.gamma) < 10
        if ok:
            return K, Rs, ts


def kappa_of(split, conditioning, Hinf_true):
    """Conditioned kappa of the true H^inf: the seed's kappa is the scale lambda in
    ``lambda H^inf = M + e a^T`` (NOTES.md), ``lambda = <F, [e]x H^inf> / ||[e]x H^inf||^2``."""
    Ex = skew(split.e) @ Hinf_true
    lam = np.sum(split.F * Ex) / np.sum(Ex * Ex)
    return float(conditioning.kappa01_of_raw(lam))


def general_truth(man, K, R_i, t_i, R_j, t_j):
    """(kappa01, theta, gamma) of the true scenario on a general-motion manifold of the pair."""
    d = screw.screw_decomposition(K, R_i, t_i, R_j, t_j)
    Hinf = K @ R_j @ R_i.T @ np.linalg.inv(K)
    return kappa_of(man.split, man.conditioning, Hinf), d.theta, abs(d.gamma)


def scale_of(F_model, F_used):
    """c with ``F_used = c F_model``."""
    return float(np.sum(F_used * F_model) / np.sum(F_model * F_model))


def _angle_in_plane(n, x_vec, target):
    n = normalize(n)
    x = normalize(x_vec)
    y = np.cross(n, x)
    return np.arctan2(target @ y, target @ x)


def turntable_truth(man, d):
    """(kappa, theta, gamma') of a turntable scenario ``d`` on a turntable manifold (A-2 coordinates)."""
    K, R, theta = d.K, d.R, d.theta
    H = K @ R
    c = scale_of(screw.fundamental_turntable(K, R, theta), man.split.F)
    basis = man._turntable
    h1 = basis.h1n / (1 - np.cos(theta))
    target = c * H[:, 2]
    ang = _angle_in_plane(basis.l13, h1, target)
    kappa = (ang / (2 * np.pi)) % 1.0
    gamma_p = np.linalg.norm(target) / np.linalg.norm(h1)
    return kappa, theta, gamma_p


def transfocal_truth(man, d):
    """(kappa1, kappa2, theta, gamma') of a transfocal scenario on a transfocal manifold (A-3)."""
    from sfmcal.parameterize import transfocal_directions
    K, R, theta = d.K, d.R, d.theta
    H = K @ R
    c = scale_of(screw.fundamental_transfocal(K, R, theta), man.split.F)
    h1, h2, h3 = (c * H[:, k] for k in range(3))
    m = man.split.m
    h3u = normalize(m)
    l13 = np.array([-h3u[1], h3u[0], 0.0])
    beta = np.arctan2(-(l13 @ h1), l13 @ h2)  # rotate the frame about the axis: h1' on l13_
    h1p = np.cos(beta) * h1 + np.sin(beta) * h2
    h2p = -np.sin(beta) * h1 + np.cos(beta) * h2
    k1 = (_angle_in_plane(l13, h3u, h1p) / (2 * np.pi)) % 1.0
    _, h1u, _ = transfocal_directions(man.split, k1, 0.0)
    l23 = man.split.FS @ h1u
    k2 = (_angle_in_plane(l23, h3u, h2p) / (2 * np.pi)) % 1.0
    gamma_p = np.linalg.norm(h1p)  # h1_ is a unit vector
    return k1, k2, theta, gamma_p


def plane_at_infinity_after(G, a_hat):
    """The a of the plane at infinity after the change of basis ``P -> P G`` (points ``G^-1 X``)."""
    pi = np.r_[-a_hat, 1.0] @ G  # planes transform as pi^T G
    return -pi[:3] / pi[3]


__all__ = [
    "same_up_to_scale", "random_rotation", "rotation_about", "random_K", "projective_frame", "random_metric_views",
    "kappa_of", "general_truth", "turntable_truth", "transfocal_truth", "scale_of",
    "plane_at_infinity_after", "ModulusManifold", "KruppaManifold", "frobenius_normalize",
]
