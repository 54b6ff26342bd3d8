"""Projective -> affine -> metric (seed §4.3) and the goodness of a candidate (seed §7.7.1).

Given a plane at infinity ``(-a^T, 1)`` of a projective basis (the point ``a`` where the
modulus-constraint manifolds meet), Eq. 9 gives every pair's infinite homography

    H^inf_ij(a) = (H_j + e_j a^T)(H_i + e_i a^T)^-1          (P_i = [H_i | e_i]),

scaled to det 1. Each is conjugate to a rotation, ``K^-1 H^inf_ij K = R_ij`` (Eq. 20), so
``omega* = K K^T`` satisfies ``H omega* H^T = omega*``: six linear equations per pair in the six
entries of omega* (the linear method of the seed's reference [19], Hartley 1994). The upper
Cholesky factor of omega* is K; omega* that is not positive definite means the candidate is
not a real camera and raises :class:`~sfmcal.errors.CalibrationError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfmcal.errors import CalibrationError
from sfmcal.linalg import is_positive_definite, upper_cholesky

_SYM = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]

#: candidates per batched SVD of :func:`omega_from_homographies` (a critical motion can give
#: 10^5 intersection points: one batch of them with 15 pairs needed 7.7 GiB)
OMEGA_CHUNK = 2048


def infinite_homographies(cameras: np.ndarray, a: np.ndarray, pairs) -> np.ndarray:
    """Eq. 9 for the given pairs (i, j): ``H^inf_ij(a)`` with det 1.

    cameras: (n, 3, 4) one projective basis; a: (..., 3); pairs: sequence of (i, j).
    Returns (..., n_pairs, 3, 3); NaN where ``H_i + e_i a^T`` is singular.
    """
    a = np.asarray(a, float)
    A = cameras[:, :, :3] + cameras[:, :, 3][:, :, None] * a[..., None, None, :]  # (..., n, 3, 3)
    i = np.array([p[0] for p in pairs], np.int64)
    j = np.array([p[1] for p in pairs], np.int64)
    # each camera's inverse once (n of them), not once per pair (n (n - 1) / 2): LAPACK inverts
    # each matrix of a batch on its own, so the values are those of a per-pair inversion
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        scale = np.max(np.abs(A), axis=(-2, -1)) ** 3
        singular = ~(np.abs(np.linalg.det(A)) > 1e-14 * scale)  # also NaN
        Ainv = np.linalg.inv(np.where(singular[..., None, None], np.eye(3), A))  # a batched inv raises on one singular
        H = A[..., j, :, :] @ Ainv[..., i, :, :]
        d = np.linalg.det(H)
        H = H / np.cbrt(d)[..., None, None]
        singular = singular[..., i]
    return np.where(singular[..., None, None], np.nan, H)


def omega_equations(H: np.ndarray) -> np.ndarray:
    """Rows of ``H W H^T - W = 0`` in the 6 unknowns of symmetric W (order 11 12 13 22 23 33).

    H: (..., 3, 3) -> (..., 6, 6).
    """
    H = np.asarray(H, float)
    rows = []
    for r, c in _SYM:
        row = []
        for p, q in _SYM:
            # coefficient of W_pq (and W_qp) in (H W H^T)_rc
            coef = H[..., r, p] * H[..., c, q]
            if p != q:
                coef = coef + H[..., r, q] * H[..., c, p]
            if (r, c) == (p, q):
                coef = coef - 1.0
            row.append(coef)
        rows.append(np.stack(row, -1))
    return np.stack(rows, -2)


def omega_from_homographies(H: np.ndarray) -> np.ndarray:
    """Least-squares ``omega* = K K^T`` (Hartley's linear method) from det-1 H^inf's.

    H: (n_pairs, 3, 3) or (..., n_pairs, 3, 3) -> (..., 3, 3) with ``omega*[2, 2] = 1``
    (NaN if that entry vanishes).
    """
    A = omega_equations(H)
    A = A.reshape(A.shape[:-3] + (-1, 6))
    A = np.where(np.isfinite(A), A, 0.0)
    flat = A.reshape((-1,) + A.shape[-2:])
    w = np.empty(flat.shape[:1] + (6,))
    for k in range(0, len(flat), OMEGA_CHUNK):  # bounded memory for many candidates
        w[k:k + OMEGA_CHUNK] = np.linalg.svd(flat[k:k + OMEGA_CHUNK], full_matrices=False)[2][:, -1, :]
    w = w.reshape(A.shape[:-2] + (6,))
    W = np.zeros(w.shape[:-1] + (3, 3))
    for k, (p, q) in enumerate(_SYM):
        W[..., p, q] = w[..., k]
        W[..., q, p] = w[..., k]
    with np.errstate(invalid="ignore", divide="ignore"):
        return W / W[..., 2:3, 2:3]


def calibration_from_plane(cameras: np.ndarray, a: np.ndarray, pairs) -> np.ndarray:
    """K (``K[2,2] = 1``) from the plane at infinity ``a`` (3,) of ``cameras`` (n, 3, 4).

    Raises CalibrationError when omega* is not positive definite.
    """
    W = omega_from_homographies(infinite_homographies(cameras, a, pairs))
    if not np.all(np.isfinite(W)) or not is_positive_definite(W):
        raise CalibrationError(
            "the plane at infinity found gives no real camera (omega* = K K^T is not positive "
            "definite): the views are too few, too noisy, or their motion is critical")
    K = upper_cholesky(W)
    return K / K[2, 2]


def calibrations_from_planes(cameras: np.ndarray, a: np.ndarray, pairs) -> tuple[np.ndarray, np.ndarray]:
    """Batched :func:`calibration_from_plane`: a (N, 3) -> K (N, 3, 3) (NaN where invalid), ok (N,)."""
    W = omega_from_homographies(infinite_homographies(cameras, a, pairs))
    finite = np.all(np.isfinite(W), axis=(-2, -1))
    W = np.where(finite[..., None, None], W, np.eye(3))
    ok = finite & is_positive_definite(W)
    K = upper_cholesky(W)
    with np.errstate(invalid="ignore", divide="ignore"):
        K = K / K[..., 2:3, 2:3]
    K[~ok] = np.nan
    return K, ok


def metric_cameras(cameras: np.ndarray, a: np.ndarray, K: np.ndarray, reference: int = 0) -> np.ndarray:
    """Upgrade projective cameras to metric ones ``K [R_i | t_i]`` (seed §4.3, Eq. 5-7).

    With ``H_a = [[I, 0], [-a^T, 1]]`` sending the plane at infinity to ``w = 0``,
    ``M_i = H_i + e_i a^T`` (Eq. 7) and ``Q = K^-1 M_ref``, the cameras
    ``P_i H_a^-1 diag(Q^-1, 1) = [M_i M_ref^-1 K | e_i]`` are metric; each is scaled so that its
    left 3x3 block is ``K R_i`` with det R_i = +1.
    cameras: (n, 3, 4); a: (3,); K: (3, 3). Returns (n, 3, 4) and keeps NaN cameras NaN.
    """
    cameras = np.asarray(cameras, float)
    M = cameras[:, :, :3] + cameras[:, :, 3][:, :, None] * np.asarray(a, float)[None, None, :]
    left = M @ np.linalg.inv(M[reference]) @ K
    s = np.cbrt(np.linalg.det(K) / np.linalg.det(left))
    out = np.concatenate([left, cameras[:, :, 3:]], axis=2) * s[:, None, None]
    return out


# ------------------------------------------------------------------------ goodness (§7.7.1)
@dataclass(frozen=True)
class GoodnessConfig:
    """The plausibility bounds of Eq. 18-19 and the penalty for leaving them.

    aspect: bounds on ``K11 / K22`` (Eq. 18); principal: bounds on ``K13 / w`` and ``K23 / h``
    (Eq. 19); penalty: added to the rotation residual when a bound is violated.
    """

    aspect: tuple[float, float] = (0.85, 1.15)
    principal: tuple[float, float] = (0.35, 0.65)
    penalty: float = 1e3


def rotation_residual(cameras: np.ndarray, a: np.ndarray, K: np.ndarray, pairs) -> np.ndarray:
    """Eq. 20-21: ``sum_ij ||I - R_ij R_ij^T||_F`` with ``R_ij = K^-1 H^inf_ij(a) K`` (det 1).

    a: (..., 3), K: (..., 3, 3) -> (...).
    """
    H = infinite_homographies(cameras, a, pairs)
    Kb = np.asarray(K, float)[..., None, :, :]
    with np.errstate(invalid="ignore"):
        R = np.linalg.solve(Kb, H @ Kb)
        E = np.eye(3) - R @ np.swapaxes(R, -1, -2)
        return np.sum(np.linalg.norm(E, axis=(-2, -1)), axis=-1)


def plausible(K: np.ndarray, image_size, config: GoodnessConfig = GoodnessConfig()) -> np.ndarray:
    """Eq. 18-19 on K (..., 3, 3) in pixels for ``image_size = (w, h)``. -> bool (...)"""
    w, h = image_size
    K = np.asarray(K, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = K[..., 0, 0] / K[..., 1, 1]
        cx, cy = K[..., 0, 2] / w, K[..., 1, 2] / h
    lo, hi = config.aspect
    plo, phi = config.principal
    return (lo < r) & (r < hi) & (plo < cx) & (cx < phi) & (plo < cy) & (cy < phi) & (K[..., 0, 0] > 0)


def goodness(cameras: np.ndarray, a: np.ndarray, pairs, image_size, to_pixels: np.ndarray,
             config: GoodnessConfig = GoodnessConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The seed's goodness of candidate points (§7.7.1; lower is better, like an error).

    cameras: (n, 3, 4) in normalised image coordinates; a: (N, 3) candidates; to_pixels: (3, 3)
    ``T^-1`` taking normalised coordinates back to pixels (K_px = T^-1 K). Returns
    (score (N,), K in pixels (N, 3, 3), NaN where omega* is not positive definite): the rotation
    residual of Eq. 21, plus ``config.penalty`` where Eq. 18-19 fail, ``inf`` where no K exists.
    """
    a = np.atleast_2d(np.asarray(a, float))
    K, ok = calibrations_from_planes(cameras, a, pairs)
    Kpx = to_pixels @ K
    with np.errstate(invalid="ignore", divide="ignore"):
        Kpx = Kpx / Kpx[..., 2:3, 2:3]
    score = np.where(ok, rotation_residual(cameras, a, np.where(ok[:, None, None], K, np.eye(3)), pairs), np.inf)
    score = score + np.where(plausible(Kpx, image_size, config), 0.0, config.penalty)
    return score, Kpx


# -------------------------------------------------------------- how critical the motion is
#: below this second singular value of the rotation axes (unit vectors, rows scaled by
#: 1/sqrt(n)) the views rotate about nearly one axis: a critical motion for the full K
#: (Sturm 1997; the seed's §6.1 "critical motion sequences"), measured on the shared datasets:
#: fountain-P11 0.07, Herz-Jesus-P8 0.22, templeRing 0.00, the seed's random scenes > 0.3
NEAR_CRITICAL_AXIS_SPREAD = 0.1


def rotation_axis_spread(R: np.ndarray, min_angle: float = 0.05) -> np.ndarray:
    """Singular values (3,) of the matrix of the pairwise relative rotation axes (world frame,
    unit vectors, each row divided by sqrt(n_pairs)), for world-to-camera rotations R (n, 3, 3).

    (1, 0, 0) means every pair rotated about one axis (a turntable or planar motion: K is not
    determined by self-calibration alone); a large second value means well-spread axes. Pairs
    that rotated less than ``min_angle`` radians are ignored. NaN rotations are skipped.
    """
    R = np.asarray(R, float)
    R = R[np.all(np.isfinite(R), axis=(1, 2))]
    axes = []
    for i in range(len(R)):
        for j in range(i + 1, len(R)):
            D = R[j] @ R[i].T
            w = np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
            ang = np.arctan2(0.5 * np.linalg.norm(w), 0.5 * (np.trace(D) - 1.0))
            if ang > min_angle and np.linalg.norm(w) > 1e-12:
                axes.append(R[i].T @ (w / np.linalg.norm(w)))
    if len(axes) < 2:
        return np.array([1.0, 0.0, 0.0])
    A = np.asarray(axes)
    A = A * np.sign(A @ A[0])[:, None]
    return np.linalg.svd(A / np.sqrt(len(A)), compute_uv=False)
