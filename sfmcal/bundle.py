"""Metric bundle adjustment with one shared K (the step after self-calibration).

Minimises the reprojection error in pixels over the shared intrinsics (fx, fy, cx, cy and
optionally the skew and a radial k1), every registered camera's pose and every point, with a
sparse Jacobian (scipy ``least_squares``, ``trf``), an optional robust loss, and the gauge fixed
by the first camera's pose and one translation component (the largest) of the second camera.

Camera model (the same as :mod:`pipeline.reconstruction` and COLMAP's SIMPLE_RADIAL/OPENCV):
``u = (R X + t)[:2] / z``, ``u_d = u (1 + k1 |u|^2)``, ``x = K [u_d, 1]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from sfmcal.errors import EXIT_TOO_LITTLE_DATA, SfmcalError


@dataclass
class BundleResult:
    """K (3, 3); R (n, 3, 3); t (n, 3); points (m, 3); k1; rms_px before and after; inliers (n, m)."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    k1: float
    rms_before: float
    rms_after: float
    inliers: np.ndarray


def decompose_metric_cameras(cameras: np.ndarray, K: np.ndarray):
    """``K [R | t]`` cameras (n, 3, 4) -> R (n, 3, 3) orthonormalised, t (n, 3)."""
    M = np.linalg.solve(K, cameras)
    A = M[:, :, :3]
    s = np.cbrt(np.linalg.det(A))
    M = M / s[:, None, None]
    U, _, Vt = np.linalg.svd(M[:, :, :3])
    R = U @ Vt
    return R, M[:, :, 3]


def project(K, k1, R, t, X):
    """Pixels of points X (L, 3) in cameras R (L, 3, 3), t (L, 3). -> (L, 2), depth (L,)"""
    Y = np.einsum("lij,lj->li", R, X) + t
    z = Y[:, 2]
    u = Y[:, :2] / z[:, None]
    u = u * (1.0 + k1 * np.sum(u * u, axis=1))[:, None]
    x = u[:, 0] * K[0, 0] + u[:, 1] * K[0, 1] + K[0, 2]
    y = u[:, 1] * K[1, 1] + K[1, 2]
    return np.stack([x, y], axis=1), z


def bundle_adjust(K, R, t, points, tracks, *, refine_skew: bool = False, refine_k1: bool = False,
                  loss: str = "linear", f_scale: float = 1.0, max_nfev: int = 100,
                  outlier_threshold: float | None = None) -> BundleResult:
    """Metric BA with a shared K.

    K: (3, 3) initial; R: (n, 3, 3), t: (n, 3) initial poses (NaN rows = unregistered, kept out);
    points: (m, 3) initial (NaN = not triangulated, kept out); tracks: (n, m, 2) pixels, NaN
    where unseen. refine_skew / refine_k1: also adjust K[0, 1] / a radial k1.
    loss, f_scale: scipy robust loss (e.g. "huber" with f_scale in pixels).
    outlier_threshold: if given, observations with a final error above it (px) are removed and
    the adjustment is run once more.
    Raises SfmcalError (EXIT_TOO_LITTLE_DATA) with fewer than 2 cameras or 10 observations.
    """
    K = np.asarray(K, float) / K[2, 2]
    R = np.asarray(R, float).copy()
    t = np.asarray(t, float).copy()
    X = np.asarray(points, float).copy()
    tracks = np.asarray(tracks, float)
    n, m = tracks.shape[:2]
    cam_ok = np.all(np.isfinite(R), axis=(1, 2)) & np.all(np.isfinite(t), axis=1)
    pt_ok = np.all(np.isfinite(X), axis=1)
    vis = np.all(np.isfinite(tracks), axis=-1) & cam_ok[:, None] & pt_ok[None, :]
    cams = np.flatnonzero(cam_ok)
    if len(cams) < 2 or vis.sum() < 10:
        raise SfmcalError("bundle adjustment needs at least 2 registered views and 10 observations",
                          EXIT_TOO_LITTLE_DATA)
    inliers = vis.copy()

    def run(vis):
        ci, pj = np.nonzero(vis)
        obs = tracks[ci, pj]
        cam_index = {c: k for k, c in enumerate(cams)}
        cslot = np.array([cam_index[c] for c in ci])
        pts = np.flatnonzero(vis.any(axis=0))
        pt_index = -np.ones(m, int)
        pt_index[pts] = np.arange(len(pts))
        pslot = pt_index[pj]
        nc, npnt = len(cams), len(pts)
        # parameters: intrinsics | camera updates (rotvec 3, t 3) except gauge | points 3
        intr = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + ([K[0, 1]] if refine_skew else []) + ([0.0] if refine_k1 else [])
        ni = len(intr)
        ref, second = 0, 1
        # gauge: camera 0 fixed; camera 1's translation component of largest baseline fixed
        R0 = R[cams].copy()
        t0 = t[cams].copy()
        free_cam = np.ones((nc, 6), bool)
        free_cam[ref] = False
        free_cam[second, 3 + int(np.argmax(np.abs(t0[second] - t0[ref])))] = False
        ncp = int(free_cam.sum())

        def unpack(p):
            Kp = np.eye(3)
            Kp[0, 0], Kp[1, 1], Kp[0, 2], Kp[1, 2] = p[:4]
            k = 4
            if refine_skew:
                Kp[0, 1] = p[k]
                k += 1
            k1 = p[k] if refine_k1 else 0.0
            upd = np.zeros((nc, 6))
            upd[free_cam] = p[ni:ni + ncp]
            Rc = Rotation.from_rotvec(upd[:, :3]).as_matrix() @ R0
            tc = t0 + upd[:, 3:]
            Xp = p[ni + ncp:].reshape(npnt, 3)
            return Kp, k1, Rc, tc, Xp

        def residuals(p):
            Kp, k1, Rc, tc, Xp = unpack(p)
            x, _ = project(Kp, k1, Rc[cslot], tc[cslot], Xp[pslot])
            return (x - obs).ravel()

        L = len(obs)
        # sparsity: each residual pair depends on the intrinsics, its camera's free params, its point
        cam_cols = -np.ones((nc, 6), int)
        cam_cols[free_cam] = ni + np.arange(ncp)
        cols = np.concatenate([np.broadcast_to(np.arange(ni), (L, ni)), cam_cols[cslot],
                               ni + ncp + 3 * pslot[:, None] + np.arange(3)], axis=1)  # (L, ni+6+3)
        rr = np.repeat(np.arange(L), cols.shape[1])
        cc = cols.ravel()
        keep = cc >= 0
        rr, cc = rr[keep], cc[keep]
        S = sp.coo_matrix((np.ones(2 * len(rr), np.int8), (np.r_[2 * rr, 2 * rr + 1], np.r_[cc, cc])),
                          shape=(2 * L, ni + ncp + 3 * npnt))
        p0 = np.concatenate([np.asarray(intr, float), np.zeros(ncp), X[pts].ravel()])
        r0 = residuals(p0)
        res = least_squares(residuals, p0, jac_sparsity=S.tocsr(), method="trf", x_scale="jac",
                            loss=loss, f_scale=f_scale, max_nfev=max_nfev, xtol=1e-10, ftol=1e-10)
        Kp, k1, Rc, tc, Xp = unpack(res.x)
        rms0 = float(np.sqrt(np.mean(r0**2)))
        rms1 = float(np.sqrt(np.mean(res.fun**2)))
        err = np.linalg.norm(res.fun.reshape(-1, 2), axis=1)
        return Kp, k1, Rc, tc, Xp, pts, rms0, rms1, (ci, pj, err)

    Kp, k1, Rc, tc, Xp, pts, rms0, rms1, (ci, pj, err) = run(inliers)
    if outlier_threshold is not None and np.any(err > outlier_threshold):
        inliers[ci[err > outlier_threshold], pj[err > outlier_threshold]] = False
        K = Kp
        R[cams], t[cams] = Rc, tc
        X[pts] = Xp
        Kp, k1, Rc, tc, Xp, pts, _, rms1, _ = run(inliers)
    R_out, t_out, X_out = R.copy(), t.copy(), X.copy()
    R_out[cams], t_out[cams] = Rc, tc
    X_out[:] = np.nan
    X_out[pts] = Xp
    return BundleResult(Kp, R_out, t_out, X_out, float(k1), rms0, rms1, inliers)
