"""Small batched linear-algebra helpers shared by the whole library.

Every function takes stacks of vectors/matrices: a leading ``...`` batch shape is allowed
everywhere and broadcast like numpy. Nothing here knows about cameras; the geometry lives in
:mod:`sfmcal.screw`, :mod:`sfmcal.parameterize` and friends.
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]x`` such that ``skew(v) @ u == cross(v, u)``.

    v: (..., 3) -> (..., 3, 3)
    """
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))  # filled in place: a tenth of nested np.stack's time
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def unskew(A: np.ndarray) -> np.ndarray:
    """The vector ``m`` of the antisymmetric part of A: ``[m]x = (A - A^T)/2``.

    A: (..., 3, 3) -> (..., 3)
    """
    A = np.asarray(A, dtype=float)
    S = 0.5 * (A - np.swapaxes(A, -1, -2))
    return np.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], axis=-1)


def normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """v / ||v|| along ``axis`` (zeros stay zero). (..., n) -> (..., n)"""
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def frobenius_normalize(A: np.ndarray) -> np.ndarray:
    """A / ||A||_F over the last two axes. (..., m, n) -> (..., m, n)"""
    A = np.asarray(A, dtype=float)
    n = np.linalg.norm(A, axis=(-2, -1), keepdims=True)
    return A / n


def null_vector(A: np.ndarray) -> np.ndarray:
    """Unit right null vector (smallest right singular vector) of A.

    A: (..., m, n) -> (..., n). Sign is arbitrary.
    """
    _, _, vt = np.linalg.svd(np.asarray(A, dtype=float))
    return vt[..., -1, :]


def left_null_vector(A: np.ndarray) -> np.ndarray:
    """Unit left null vector e with ``e^T A = 0``. (..., m, n) -> (..., m)"""
    return null_vector(np.swapaxes(np.asarray(A, dtype=float), -1, -2))


def rq3(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RQ decomposition ``H = K @ R`` of 3x3 matrices, K upper triangular with positive diagonal.

    H: (..., 3, 3) -> K (..., 3, 3), R (..., 3, 3) with R orthogonal (det R = sign det H).
    K is not normalised; divide by ``K[..., 2, 2]`` for the ``K[2,2] = 1`` convention.
    Closed form through ``K K^T = H H^T`` (upper Cholesky), so whole grids go in one call.
    """
    H = np.asarray(H, dtype=float)
    K = upper_cholesky(H @ np.swapaxes(H, -1, -2))
    R = np.linalg.solve(K, H)
    return K, R


def upper_cholesky(W: np.ndarray) -> np.ndarray:
    """Upper-triangular K with positive diagonal and ``K K^T = W`` for symmetric PD 3x3 W.

    W: (..., 3, 3) -> (..., 3, 3). Non-PD input gives NaN entries (never an exception), so a
    grid containing invalid points is evaluated in one call; use :func:`is_positive_definite`
    to test first where a clear failure is wanted.
    """
    W = np.asarray(W, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        k33 = np.sqrt(W[..., 2, 2])
        k23 = W[..., 1, 2] / k33
        k13 = W[..., 0, 2] / k33
        k22 = np.sqrt(W[..., 1, 1] - k23**2)
        k12 = (W[..., 0, 1] - k13 * k23) / k22
        k11 = np.sqrt(W[..., 0, 0] - k12**2 - k13**2)
    z = np.zeros_like(k33)
    return np.stack(
        [
            np.stack([k11, k12, k13], axis=-1),
            np.stack([z, k22, k23], axis=-1),
            np.stack([z, z, k33], axis=-1),
        ],
        axis=-2,
    )


def is_positive_definite(W: np.ndarray) -> np.ndarray:
    """Boolean (...,) : is the symmetric part of W positive definite?"""
    W = np.asarray(W, dtype=float)
    Ws = 0.5 * (W + np.swapaxes(W, -1, -2))
    return np.all(np.linalg.eigvalsh(Ws) > 0, axis=-1)


def camera_center(P: np.ndarray) -> np.ndarray:
    """Homogeneous centre C (4,) with ``P C = 0`` of 3x4 camera(s). (..., 3, 4) -> (..., 4)"""
    return null_vector(P)


def fundamental_from_cameras(P_a: np.ndarray, P_b: np.ndarray) -> np.ndarray:
    """F with ``x_b^T F x_a = 0`` for two 3x4 cameras (any projective basis), ||F||_F = 1.

    Hartley & Zisserman (2nd ed.) Eq. 9.1: ``F = [e_b]x P_b P_a^+`` with ``e_b = P_b C_a``.
    P_a, P_b: (..., 3, 4) -> (..., 3, 3).
    """
    P_a = np.asarray(P_a, dtype=float)
    P_b = np.asarray(P_b, dtype=float)
    C_a = camera_center(P_a)
    e_b = np.einsum("...ij,...j->...i", P_b, C_a)
    F = skew(e_b) @ P_b @ np.linalg.pinv(P_a)
    return frobenius_normalize(F)


def homogeneous(x: np.ndarray) -> np.ndarray:
    """Append a 1: (..., n) -> (..., n+1)."""
    x = np.asarray(x, dtype=float)
    return np.concatenate([x, np.ones_like(x[..., :1])], axis=-1)


def rotation_about_axis(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues rotation matrix about ``axis`` (any length) by ``angle`` radians.

    axis: (..., 3), angle: (...) -> (..., 3, 3); broadcasts.
    """
    n = normalize(axis)
    angle = np.asarray(angle, dtype=float)
    Kx = skew(n)
    s = np.sin(angle)[..., None, None]
    c = np.cos(angle)[..., None, None]
    return np.eye(3) + s * Kx + (1.0 - c) * (Kx @ Kx)


def rotation_z(theta: np.ndarray) -> np.ndarray:
    """Rotation by ``theta`` about the z axis. (...) -> (..., 3, 3)"""
    theta = np.asarray(theta, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(theta), np.ones_like(theta)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def frobenius_error(K: np.ndarray, K2: np.ndarray) -> float:
    """The seed's error of a calibration (§7.1): ``frob(K/frob(K) - K2/frob(K2))`` with frob the
    Frobenius norm, so the scale of either K does not count. K, K2: (3, 3) -> float; NaN if K2 is
    not finite (a failed calibration). The one K error of the project: the seed's figures, the
    benchmarks (:mod:`pipeline.ground_truth_errors`) and the tests use it."""
    K = np.asarray(K, float)
    K2 = np.asarray(K2, float)
    if not np.all(np.isfinite(K2)):
        return float("nan")
    return float(np.linalg.norm(K / np.linalg.norm(K) - K2 / np.linalg.norm(K2)))
