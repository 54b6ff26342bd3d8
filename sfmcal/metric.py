"""The robust metric bundle adjustment after self-calibration, shared by :func:`sfmcal.calibrate_tracks`
and the pipeline's metric stage (one path from tracks to K).

From the metric cameras of the self-calibration (``K [R_i | t_i]``):

1. ``R_i, t_i`` by :func:`sfmcal.bundle.decompose_metric_cameras` with the self-calibrated K;
2. every track triangulated (DLT, :func:`sfmcal.projective.triangulate`) from the registered
   views; a point is kept if it lies in front of every camera that sees it and reprojects within
   ``PRE_BA_OUTLIER_PX = 10`` px in each (stray matches that the projective step never saw);
3. :func:`sfmcal.bundle.bundle_adjust` (first on the tracks of the projective stage, then —
   all tracks triangulated again with the adjusted cameras — on all of them) with the Huber loss
   (``HUBER_PX = 1`` px) over fx, fy, cx, cy, the poses and the points — skew held at 0 unless
   ``refine_skew``, a radial k1 only with ``refine_k1`` — then observations above ``OUTLIER_PX = 2``
   px are removed and the adjustment rerun (inside ``bundle_adjust``).
"""

from __future__ import annotations

import logging

import numpy as np

from sfmcal.bundle import BundleResult, bundle_adjust, decompose_metric_cameras
from sfmcal.errors import EXIT_TOO_LITTLE_DATA, SfmcalError
from sfmcal.projective import triangulate

log = logging.getLogger("sfmcal.metric")

PRE_BA_OUTLIER_PX = 10.0
# SIFT keypoints are good to ~0.3 px; observations 2-4 px off pulled the principal point by
# 3-4 px on Herz-Jesus-P8 (5.1 px off with 1.5 / 4 px, 2.2 px with 1 / 2 px; fountain-P11 2.5 ->
# 2.0 px): measured with metric_bundle on the cached tracks, docs/BENCHMARKS.md §3
HUBER_PX = 1.0
OUTLIER_PX = 2.0
MAX_NFEV = 100


def triangulate_metric(cameras: np.ndarray, xy: np.ndarray, max_error: float = PRE_BA_OUTLIER_PX) -> np.ndarray:
    """Euclidean points (m, 3), NaN where a track cannot be triangulated in front of its cameras
    within ``max_error`` px. cameras: (n, 3, 4) metric (NaN = unregistered); xy: (n, m, 2)."""
    X = triangulate(cameras, xy)
    with np.errstate(invalid="ignore", divide="ignore"):
        Xe = (X[:3] / X[3]).T
    reg = np.all(np.isfinite(cameras), axis=(1, 2))
    vis = np.all(np.isfinite(xy), axis=-1) & reg[:, None]
    u = np.einsum("nij,mj->nmi", np.nan_to_num(cameras), np.concatenate([np.nan_to_num(Xe), np.ones((len(Xe), 1))], 1))
    with np.errstate(invalid="ignore", divide="ignore"):
        err = np.linalg.norm(u[..., :2] / u[..., 2:] - xy, axis=-1)
        ok = np.all(~vis | ((u[..., 2] > 0) & (err < max_error)), axis=0) & np.all(np.isfinite(Xe), axis=1)
    Xe[~ok] = np.nan
    return Xe


def _cameras(K: np.ndarray, R: np.ndarray, t: np.ndarray, reg: np.ndarray) -> np.ndarray:
    """``K [R_i | t_i]`` (n, 3, 4), NaN rows where not ``reg``."""
    P = K @ np.concatenate([R, t[:, :, None]], axis=2)
    return np.where(reg[:, None, None], P, np.nan)


def metric_bundle(K: np.ndarray, cameras: np.ndarray, xy: np.ndarray, *, refine_skew: bool = False,
                  refine_k1: bool = False, subset: np.ndarray | None = None,
                  constrained: bool = False, sigma: float | None = None) -> tuple[BundleResult, np.ndarray]:
    """Decompose, triangulate and bundle-adjust (steps 1-3 of the module docstring).

    K: (3, 3) self-calibration; cameras: (n, 3, 4) metric ``K [R | t]`` (NaN rows unregistered);
    xy: (n, m, 2) working px; subset: optional (k,) track indices for a first adjustment of K and
    the poses (the tracks of the projective stage): K and the poses travel the long way from the
    self-calibration on that subset (tens of iterations when the motion is near-critical), every
    track is then triangulated again with those cameras, and the final adjustment over all
    tracks starts close to its optimum. constrained: the self-calibration made the assumptions
    of :data:`sfmcal.constrained.ASSUMPTIONS` (a critical motion); the adjustment keeps them (one
    focal length, the principal point held at K's, no skew), since the images do not determine
    those directions (on templeRing, started at the truth, a free K walks 15 % away at the same
    cost). sigma: the tracks' noise (px, the projective stage's estimate): the Huber scale and the
    outlier bound, ``HUBER_PX`` and ``OUTLIER_PX``, were measured on SIFT tracks, whose sigma sits at
    the projective stage's floor (``INITIAL_F_THRESHOLD_PX / CHI2_BOUND`` = 0.40 px); noisier
    tracks widen both in proportion to sigma (:mod:`sfmcal.incremental`). Returns (BundleResult, reg (n,) bool).
    """
    reg = np.all(np.isfinite(cameras), axis=(1, 2))
    n = len(cameras)
    R = np.full((n, 3, 3), np.nan)
    t = np.full((n, 3), np.nan)
    R[reg], t[reg] = decompose_metric_cameras(cameras[reg], K)
    Kb = np.asarray(K, float) / K[2, 2]
    if constrained:
        refine_skew = False
    if not refine_skew:
        Kb = Kb.copy()
        Kb[0, 1] = 0.0
    # the robust scales: those measured on SIFT tracks, or wider when the tracks are noisier (the
    # projective stage's sigma: Huber at its 90 % quantile, outliers beyond the chi-square bound)
    from sfmcal.incremental import CHI2_BOUND, INITIAL_F_THRESHOLD_PX
    s = 0.0 if sigma is None or not np.isfinite(sigma) else float(sigma)
    wider = max(1.0, s / (INITIAL_F_THRESHOLD_PX / CHI2_BOUND))  # the noise over SIFT's (the floor of sigma)
    opts = dict(refine_skew=refine_skew, refine_k1=refine_k1, loss="huber", f_scale=HUBER_PX * wider,
                max_nfev=MAX_NFEV, outlier_threshold=OUTLIER_PX * wider, square_pixels=constrained,
                fix_principal_point=constrained)
    if subset is not None and 0 < len(subset) < xy.shape[1]:
        xs = xy[:, subset]
        Xs = triangulate_metric(_cameras(Kb, R, t, reg), xs)
        if np.isfinite(Xs).all(axis=1).sum() >= 10:
            first = bundle_adjust(Kb, R, t, Xs, xs, **opts)
            Kb, R, t = first.K / first.K[2, 2], first.R, first.t
            log.debug(f"metric BA on {len(subset)} tracks: RMS {first.rms_before:.2f} -> {first.rms_after:.2f} px")
    X = triangulate_metric(_cameras(Kb, R, t, reg), xy)
    if np.isfinite(X).all(axis=1).sum() < 10:
        raise SfmcalError("fewer than 10 points triangulate in front of the self-calibrated cameras; the "
                          "calibration is wrong or the views overlap too little: take more overlapping photographs",
                          EXIT_TOO_LITTLE_DATA)
    ba = bundle_adjust(Kb, R, t, X, xy, **opts)
    if not ba.converged:
        log.warning(f"the metric bundle adjustment stopped after {ba.iterations} iterations without converging "
                    f"(RMS {ba.rms_after:.2f} px): K may still be moving; the calibration is reported as it stands")
    return ba, reg


