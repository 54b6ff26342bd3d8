"""How far an estimated calibration and reconstruction lie from the ground truth.

Intrinsics: focal error in percent, principal-point error in pixels, and the seed's normalised
Frobenius error of §7.1, ``‖K/‖K‖ − K'/‖K'‖‖_F``. Poses: the estimated camera centres are
aligned to the ground truth by the least-squares similarity of Umeyama (IEEE PAMI 13(4), 1991,
Eq. 40–42), then the centre errors and the rotation errors (after applying the similarity's
rotation) are reported. :func:`compare` does all of it for one estimate against one
:class:`~pipeline.datasets.GroundTruth`, matching images by file name.
"""

from __future__ import annotations

from pathlib import PurePath
from typing import Any, NamedTuple

import numpy as np

from sfmcal.linalg import frobenius_error  # the seed's §7.1 K error (also this module's name for it)


class FocalError(NamedTuple):
    """Relative focal errors in percent: ``mean`` of the two, and each of ``fx``, ``fy``."""

    mean: float
    fx: float
    fy: float


def focal_error_percent(K_est: np.ndarray, K_gt: np.ndarray) -> FocalError:
    """``100·|fx − fx'|/fx'`` and the same for fy, and their mean; ``K (3, 3)`` each."""
    K_est = np.asarray(K_est, float) / K_est[2, 2]
    K_gt = np.asarray(K_gt, float) / K_gt[2, 2]
    ex = 100.0 * abs(K_est[0, 0] - K_gt[0, 0]) / abs(K_gt[0, 0])
    ey = 100.0 * abs(K_est[1, 1] - K_gt[1, 1]) / abs(K_gt[1, 1])
    return FocalError(0.5 * (ex + ey), ex, ey)


def principal_point_error_px(K_est: np.ndarray, K_gt: np.ndarray) -> float:
    """Euclidean distance in pixels between the principal points of two ``(3, 3)`` K's."""
    K_est = np.asarray(K_est, float) / K_est[2, 2]
    K_gt = np.asarray(K_gt, float) / K_gt[2, 2]
    return float(np.hypot(K_est[0, 2] - K_gt[0, 2], K_est[1, 2] - K_gt[1, 2]))


def align_similarity(centers_est: np.ndarray, centers_gt: np.ndarray
                     ) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``x_gt ≈ s·R·x_est + t`` (Umeyama 1991, Eq. 40–42).

    Parameters
    ----------
    centers_est, centers_gt:
        ``(n, 3)`` corresponding points, ``n ≥ 3`` and not collinear.

    Returns
    -------
    s : float, R : (3, 3) rotation (det +1), t : (3,)
    """
    X = np.asarray(centers_est, float)
    Y = np.asarray(centers_gt, float)
    if X.shape != Y.shape or X.ndim != 2 or X.shape[1] != 3 or X.shape[0] < 3:
        raise ValueError(f"need two (n, 3) arrays with n >= 3, got {X.shape} and {Y.shape}")
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    var_x = (Xc ** 2).sum() / len(X)
    Sigma = Yc.T @ Xc / len(X)                     # Eq. 38: cross-covariance
    U, D, Vt = np.linalg.svd(Sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:   # Eq. 39: keep a proper rotation
        S[2, 2] = -1.0
    R = U @ S @ Vt                                 # Eq. 40
    s = float(np.trace(np.diag(D) @ S) / var_x)    # Eq. 42
    t = my - s * R @ mx                            # Eq. 41
    return s, R, t


class CenterErrors(NamedTuple):
    """Camera-centre errors after the similarity alignment.

    ``errors (n,)`` absolute, in the ground truth's units; ``relative (n,)`` divided by
    ``extent``, the largest distance between two ground-truth camera centres.
    """

    errors: np.ndarray
    relative: np.ndarray
    extent: float
    similarity: tuple[float, np.ndarray, np.ndarray]


def scene_extent(centers_gt: np.ndarray) -> float:
    """Largest distance between two of the ``(n, 3)`` ground-truth camera centres."""
    C = np.asarray(centers_gt, float)
    d = np.linalg.norm(C[:, None, :] - C[None, :, :], axis=-1)
    return float(d.max())


def camera_center_errors(centers_est: np.ndarray, centers_gt: np.ndarray) -> CenterErrors:
    """Distances ``‖s·R·c_est + t − c_gt‖`` for ``(n, 3)`` centres after :func:`align_similarity`."""
    s, R, t = align_similarity(centers_est, centers_gt)
    aligned = s * np.asarray(centers_est, float) @ R.T + t
    err = np.linalg.norm(aligned - np.asarray(centers_gt, float), axis=1)
    ext = scene_extent(centers_gt)
    return CenterErrors(err, err / ext if ext > 0 else np.full_like(err, np.nan), ext, (s, R, t))


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles in degrees of ``(..., 3, 3)`` rotation matrices, robust near 0 and π."""
    R = np.asarray(R, float)
    # angle from the axis-vector norm and the trace, via atan2 (no arccos loss of precision)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    sin2 = np.linalg.norm(v, axis=-1)
    cos2 = np.trace(R, axis1=-2, axis2=-1) - 1.0
    return np.degrees(np.arctan2(sin2, cos2))


def rotation_errors_deg(R_est: np.ndarray, R_gt: np.ndarray,
                        R_align: np.ndarray | None = None) -> np.ndarray:
    """Angles of ``R_est · R_alignᵀ · R_gtᵀ`` in degrees, ``(n,)``.

    ``R_est, R_gt (n, 3, 3)`` world-to-camera rotations. ``R_align (3, 3)`` is the rotation of
    the similarity that maps the estimate's world into the ground truth's
    (:func:`align_similarity`); with ``x_gt = s R_align x_est + t`` the estimate's
    world-to-camera rotation in the ground-truth world is ``R_est R_alignᵀ``. ``None`` means
    identity.
    """
    R_est = np.asarray(R_est, float)
    if R_align is not None:
        R_est = R_est @ np.asarray(R_align, float).T
    D = R_est @ np.transpose(np.asarray(R_gt, float), (0, 2, 1))
    return rotation_angle_deg(D)


def _get(est: Any, key: str):
    if isinstance(est, dict):
        return est.get(key)
    return getattr(est, key, None)


_POSE_KEYS = ("center_error_median", "center_error_max", "center_error_relative_median",
              "rotation_error_median_deg", "rotation_error_max_deg", "similarity_scale")


def _intrinsic_errors(K: np.ndarray, K_gt: np.ndarray) -> dict:
    """Focal (mean, fx, fy; percent), principal-point (px) and §7.1 Frobenius errors of K (3, 3)."""
    fe = focal_error_percent(K, K_gt)
    return {
        "focal_error_percent": fe.mean,
        "fx_error_percent": fe.fx,
        "fy_error_percent": fe.fy,
        "principal_point_error_px": principal_point_error_px(K, K_gt),
        "frobenius_error": frobenius_error(K, K_gt),
    }


def _common_images(names, gt_names) -> list[tuple[int, int]]:
    """(estimate index, ground-truth index) of the images both name (base names matched)."""
    names = [PurePath(str(n)).name for n in (names or [])]
    gt_index = {PurePath(n).name: i for i, n in enumerate(gt_names)}
    return [(j, gt_index[n]) for j, n in enumerate(names) if n in gt_index]


def _pose_errors(R_est: np.ndarray, t_est: np.ndarray, common: list[tuple[int, int]], gt) -> dict:
    """Centre and rotation errors of the common images after the Umeyama similarity.
    R_est (m, 3, 3), t_est (m, 3): the estimate's poses; common: from :func:`_common_images`."""
    je = np.array([j for j, _ in common])
    jg = np.array([i for _, i in common])
    R_e = R_est[je]
    t_e = t_est[je]
    C_e = -np.einsum("nji,nj->ni", R_e, t_e)
    ce = camera_center_errors(C_e, gt.centers[jg])
    rot = rotation_errors_deg(R_e, gt.R[jg], ce.similarity[1])
    return {
        "center_error_median": float(np.median(ce.errors)),
        "center_error_max": float(ce.errors.max()),
        "center_error_relative_median": float(np.median(ce.relative)),
        "rotation_error_median_deg": float(np.median(rot)),
        "rotation_error_max_deg": float(rot.max()),
        "similarity_scale": ce.similarity[0],
    }


def compare(est: Any, gt) -> dict:
    """All metrics of one estimate against a :class:`~pipeline.datasets.GroundTruth`.

    Parameters
    ----------
    est:
        dict or object with ``K (3, 3)`` (our pixel convention, for the images as given),
        ``names`` (``m`` image names; only the base name is matched), ``R (m, 3, 3)``
        world-to-camera and ``t (m, 3)``; poses may be absent (``None``).
    gt:
        the ground truth.

    Returns
    -------
    dict with ``focal_error_percent`` (mean), ``fx_error_percent``, ``fy_error_percent``,
    ``principal_point_error_px``, ``frobenius_error``, ``registered`` (estimated images that
    are in the ground truth), ``total`` (ground-truth images), and, when both sides have poses
    for ≥ 3 common images, ``center_error_median`` / ``center_error_max`` (ground-truth units),
    ``center_error_relative_median`` (÷ the extent of the ground-truth cameras),
    ``rotation_error_median_deg``, ``rotation_error_max_deg``, ``similarity_scale``;
    otherwise those are ``None``.
    """
    out = {**_intrinsic_errors(np.asarray(_get(est, "K"), float), gt.K), "total": len(gt.image_names),
           **dict.fromkeys(_POSE_KEYS)}
    common = _common_images(_get(est, "names"), gt.image_names)
    out["registered"] = len({i for _, i in common})
    R_est, t_est = _get(est, "R"), _get(est, "t")
    if R_est is None or t_est is None or not gt.has_poses or len(common) < 3:
        return out
    out.update(_pose_errors(np.asarray(R_est, float), np.asarray(t_est, float), common, gt))
    return out
