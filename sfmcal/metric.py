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
   px are removed and the adjustment rerun (inside ``bundle_adjust``);
4. given the keypoint sizes, the adjustment repeated as a weighted least squares under the noise
   law of the sizes, estimated from its own residuals and iterated (:func:`reweight_by_scale`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from sfmcal.bundle import (LAM0_GUESS, LAM0_NEAR, BundleResult, bundle_adjust, decompose_metric_cameras, intrinsics_map,
                           posed, project_with_jacobian)
from sfmcal.distortion import undistort_pixels
from sfmcal.errors import NotEnoughDataError
from sfmcal.lm import NEGLIGIBLE_CHI2
from sfmcal.projective import triangulate
from sfmcal.tasks import map_tasks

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


def robust_widening(sigma: float | None) -> float:
    """The factor on ``HUBER_PX`` and ``OUTLIER_PX``: 1 for SIFT tracks, wider when the tracks are
    noisier (the projective stage's sigma over the floor of sigma, ``INITIAL_F_THRESHOLD_PX / CHI2_BOUND``)."""
    from sfmcal.incremental import CHI2_BOUND, INITIAL_F_THRESHOLD_PX
    s = 0.0 if sigma is None or not np.isfinite(sigma) else float(sigma)
    return max(1.0, s / (INITIAL_F_THRESHOLD_PX / CHI2_BOUND))


# ------------------------------------------------------------------ noise by keypoint scale
#: a SIFT keypoint's location error grows with the scale it was detected at (the DoG extremum is
#: interpolated on that octave's grid: Zeisl, Georgel, Schweiger, Steinbach & Navab, "Estimation of
#: location uncertainty for scale invariant feature points", BMVC 2009). Measured on the rendered
#: corpus (docs/BENCHMARKS.md §4): the median error from the truth grows five-fold from the finest
#: keypoints (size 2 px) to the coarsest eighth (size > 7 px). The law is estimated per run from the
#: adjustment's own residuals, in quantile bins of scale: at most NOISE_BINS bins of at least
#: NOISE_MIN_PER_BIN observations each (the relative error of a MAD from N samples is about
#: 0.8 / sqrt(N): 6 % at 200).
NOISE_BINS = 8
NOISE_MIN_PER_BIN = 200
NOISE_RTOL = 0.8 / np.sqrt(2 * NOISE_MIN_PER_BIN)
NOISE_ITERATIONS = 4


@dataclass
class ScaleNoise:
    """The tracks' noise as a function of keypoint scale.

    sizes: (b,) median keypoint size (px, OpenCV's ``KeyPoint.size``) of each bin, increasing;
    sigma: (b,) px, robust sigma of one residual component per bin (1.4826 x the median absolute
    component); observations: (b,) per bin; sigma_ref: px, the median of sigma over the observations."""

    sizes: np.ndarray
    sigma: np.ndarray
    observations: np.ndarray
    sigma_ref: float

    def sigma_of(self, scales: np.ndarray) -> np.ndarray:
        """sigma (px) of observations of keypoint size ``scales`` (any shape; NaN -> sigma_ref):
        linear in log size between the bins' medians, constant beyond them."""
        s = np.asarray(scales, float)
        out = np.full(s.shape, self.sigma_ref)
        ok = np.isfinite(s) & (s > 0)
        out[ok] = np.interp(np.log(s[ok]), np.log(self.sizes), self.sigma)
        return out

    def weights(self, scales: np.ndarray) -> np.ndarray:
        """sigma_ref / sigma (the weights of :func:`sfmcal.bundle.bundle_adjust`), shape of ``scales``."""
        return self.sigma_ref / self.sigma_of(scales)

    def summary(self) -> dict:
        """JSON-ready: the bins and sigma_ref."""
        return {"keypoint_size_px": self.sizes.tolist(), "sigma_px": self.sigma.tolist(),
                "observations": self.observations.tolist(), "sigma_ref_px": self.sigma_ref}


def scale_noise(ba: BundleResult, xy: np.ndarray, scales: np.ndarray) -> ScaleNoise | None:
    """The noise law of :class:`ScaleNoise` from the residuals (unweighted, px, standardised by their
    leverage) of ``ba``'s inlier observations. xy: (n, m, 2) the BA's tracks; scales: (n, m) keypoint sizes (NaN unknown).
    None when fewer than 2 bins of ``NOISE_MIN_PER_BIN`` observations with a known size exist, or
    when a bin's sigma is not positive."""
    X = np.asarray(ba.points, float)
    sc = np.asarray(scales, float)
    vis = (np.asarray(ba.inliers, bool) & np.all(np.isfinite(X), axis=1)[None, :]
           & np.all(np.isfinite(xy), axis=-1) & np.isfinite(sc) & (sc > 0))
    vis &= posed(ba.R, ba.t)[:, None]
    ci, pj = np.nonzero(vis)
    b = min(NOISE_BINS, len(ci) // NOISE_MIN_PER_BIN)
    if b < 2:
        return None
    x, _, _, Jp = project_with_jacobian(ba.K, ba.k1, ba.R[ci], ba.t[ci], X[pj], k2=ba.k2)
    # a point fitted to its own observations absorbs part of their noise, the heavily weighted
    # ones most: standardise each residual by sqrt(1 - h), h its leverage in its point's
    # weighted least squares (HZ §A6.1; the shared cameras' leverage, ~(6 n + 4) / L, is ignored)
    w2 = (np.ones(len(ci)) if ba.weights is None else np.asarray(ba.weights, float)[ci, pj]) ** 2
    JtJ = np.einsum("lki,lkj->lij", Jp, Jp)
    V = np.zeros((X.shape[0], 3, 3))
    np.add.at(V, pj, w2[:, None, None] * JtJ)
    with np.errstate(all="ignore"):
        Vinv = np.linalg.pinv(V)
    h = 0.5 * w2 * np.einsum("lij,lji->l", Vinv[pj], JtJ)
    comp = np.abs(x - xy[ci, pj]) / np.sqrt(np.clip(1.0 - h, 1e-6, 1.0))[:, None]  # (L, 2)
    s = sc[ci, pj]
    order = np.argsort(s, kind="stable")
    groups = np.array_split(order, b)  # equal-count bins of increasing size
    sizes = np.array([np.median(s[g]) for g in groups])
    sigma = np.array([1.4826 * np.median(comp[g]) for g in groups])
    if not np.all(sigma > 0) or np.any(np.diff(sizes) <= 0):
        return None
    per_obs = np.interp(np.log(s), np.log(sizes), sigma)
    return ScaleNoise(sizes, sigma, np.array([len(g) for g in groups]), float(np.median(per_obs)))


def reweight_by_scale(ba: BundleResult, xy: np.ndarray, scales: np.ndarray, **opts) -> tuple[BundleResult, ScaleNoise | None]:
    """Feasible generalised least squares (Carroll & Ruppert, *Transformation and Weighting in
    Regression*, 1988, §2): the noise law from ``ba``'s residuals, the adjustment repeated with its
    weights, the law estimated again from the weighted fit's residuals, ... An unweighted fit's
    residuals understate the law (the noisy observations pull the points, and the precise ones
    then carry their share of the error: measured 2x too high on the finest bin in
    ``tests/test_noise_model.py``), so the law is iterated until no bin's sigma moves by more than
    ``NOISE_RTOL`` (the relative sd of a MAD of NOISE_MIN_PER_BIN observations), at most
    ``NOISE_ITERATIONS`` times. Each reweighted adjustment starts at the last one's optimum (outliers
    removed) and decides its outliers there, under the new weights (``outliers_at_start``).
    xy: (n, m, 2); scales: (n, m); opts: :func:`bundle_adjust`'s options.
    Returns (the last weighted BundleResult, its law), or (ba, None) when there is no law."""
    noise = scale_noise(ba, xy, scales)
    for _ in range(NOISE_ITERATIONS):
        if noise is None:
            break
        ba = bundle_adjust(ba.K, ba.R, ba.t, ba.points, xy, k1=ba.k1, k2=ba.k2, weights=noise.weights(scales),
                           lam0=LAM0_NEAR, outliers_at_start=True, **opts)
        new = scale_noise(ba, xy, scales)
        if new is None or len(new.sigma) != len(noise.sigma):
            break
        moved = float(np.max(np.abs(new.sigma / noise.sigma - 1)))
        noise = new
        if moved < NOISE_RTOL:
            break
    return ba, noise


def drop_points_behind(ba: BundleResult) -> BundleResult:
    """``ba`` without the points that lie behind a camera observing them (cheirality, HZ §21.1):
    the adjustment does not constrain depth signs, and a point seen along nearly parallel rays
    can be carried through infinity (two of castle-P19's 4 992 points, at 1e6 scene units).
    Those points become NaN and their observations leave ``inliers``; everything else is ``ba``'s."""
    X = np.asarray(ba.points, float)
    reg = posed(ba.R, ba.t)
    vis = np.asarray(ba.inliers, bool) & reg[:, None] & np.all(np.isfinite(X), axis=1)[None, :]
    R = np.where(reg[:, None, None], ba.R, 0.0)
    t = np.where(reg[:, None], ba.t, 0.0)
    z = np.einsum("nj,mj->nm", R[:, 2], np.nan_to_num(X)) + t[:, 2:3]
    behind = np.any(vis & ~(z > 0), axis=0)
    if not behind.any():
        return ba
    log.debug(f"{int(behind.sum())} points behind a camera that sees them removed after the bundle adjustment")
    X = X.copy()
    X[behind] = np.nan
    inliers = np.asarray(ba.inliers, bool) & ~behind[None, :]
    return replace(ba, points=X, inliers=inliers)


def _cameras(K: np.ndarray, R: np.ndarray, t: np.ndarray, reg: np.ndarray) -> np.ndarray:
    """``K [R_i | t_i]`` (n, 3, 4), NaN rows where not ``reg``."""
    P = K @ np.concatenate([R, t[:, :, None]], axis=2)
    return np.where(reg[:, None, None], P, np.nan)


def _decomposed_poses(K: np.ndarray, cameras: np.ndarray, refine_skew: bool):
    """Step 1: the poses of the registered views from ``K [R | t]`` cameras (n, 3, 4) and the K to
    start from (normalised, skew zeroed unless refined). Returns reg (n,), R (n, 3, 3), t (n, 3)
    (NaN rows unregistered), Kb (3, 3)."""
    reg = np.all(np.isfinite(cameras), axis=(1, 2))
    n = len(cameras)
    R = np.full((n, 3, 3), np.nan)
    t = np.full((n, 3), np.nan)
    R[reg], t[reg] = decompose_metric_cameras(cameras[reg], K)
    Kb = np.asarray(K, float) / K[2, 2]
    if not refine_skew:
        Kb = Kb.copy()
        Kb[0, 1] = 0.0
    return reg, R, t, Kb


def _straight(x, K, k):
    """The tracks x (n, m, 2) a pinhole camera K would have seen (x itself without distortion k = (k1, k2))."""
    return x if k == (0.0, 0.0) else undistort_pixels(x, K, *k)


def _adjust_on_subset(Kb, R, t, reg, xy, subset, k, opts: dict):
    """Step 3's first adjustment, on the tracks ``subset`` (k,) of xy (n, m, 2) when it has >= 10
    points in front (the long way from the self-calibration). Returns Kb (3, 3), R, t, k (k1, k2)."""
    xs = xy[:, subset]
    Xs = triangulate_metric(_cameras(Kb, R, t, reg), _straight(xs, Kb, k))
    if np.isfinite(Xs).all(axis=1).sum() >= 10:
        first = bundle_adjust(Kb, R, t, Xs, xs, k1=k[0], k2=k[1], **opts)
        Kb, R, t = first.K / first.K[2, 2], first.R, first.t
        k = (first.k1, first.k2)
        log.debug(f"metric BA on {len(subset)} tracks: RMS {first.rms_before:.2f} -> {first.rms_after:.2f} px")
    return Kb, R, t, k


def _reweighted_and_checked(ba: BundleResult, xy, scales, opts: dict) -> BundleResult:
    """Step 4 (given the keypoint sizes scales (n, m)): the adjustment reweighted by the noise law
    of the sizes (:func:`reweight_by_scale`); then the points behind a camera dropped, and a warning
    when the adjustment did not converge."""
    noise = None
    if scales is not None:
        ba, noise = reweight_by_scale(ba, xy, scales, **opts)
    if noise is not None:
        log.debug("metric BA weighted by keypoint scale: sigma " + ", ".join(
            f"{v:.2f}" for v in noise.sigma) + " px at sizes " + ", ".join(f"{v:.1f}" for v in noise.sizes))
    ba = drop_points_behind(ba)
    if not ba.converged:
        log.warning(f"the metric bundle adjustment stopped after {ba.iterations} iterations without converging "
                    f"(RMS {ba.rms_after:.2f} px): K may still be moving; the calibration is reported as it stands")
    return ba


def _options(refine_skew: bool, refine_k1: bool, refine_k2: bool, constrained: bool, sigma: float | None,
             square_pixels: bool = False) -> dict:
    """The :func:`bundle_adjust` options of the metric adjustments (Huber scale and outlier bound
    widened by the tracks' sigma, :func:`robust_widening`; a critical motion's assumptions kept;
    ``square_pixels``: fx = fy, as :func:`pixel_aspect_test` decides)."""
    wider = robust_widening(sigma)
    return dict(refine_skew=refine_skew and not constrained, refine_k1=refine_k1, refine_k2=refine_k2, loss="huber",
                f_scale=HUBER_PX * wider, max_nfev=MAX_NFEV, outlier_threshold=OUTLIER_PX * wider,
                square_pixels=constrained or square_pixels, fix_principal_point=constrained)


def reweighted_from(ba: BundleResult, xy: np.ndarray, *, refine_skew: bool = False, refine_k1: bool = False,
                    refine_k2: bool = False, constrained: bool = False, sigma: float | None = None,
                    scales: np.ndarray | None = None, square_pixels: bool = False) -> BundleResult:
    """Step 4 of :func:`metric_bundle` (the reweighting by keypoint scale, the points behind a camera
    dropped) from ``ba``, an adjustment of the tracks xy (n, m, 2) already made with the options
    :func:`metric_bundle` would use for these flags (:attr:`ModelSelection.robust`), in place of
    steps 1-3 that would reach the same optimum again. scales: (n, m) or None. Returns the BundleResult."""
    return _reweighted_and_checked(ba, xy, scales, _options(refine_skew, refine_k1, refine_k2, constrained, sigma,
                                                            square_pixels))


def square_pixel_refit(ba: BundleResult, xy: np.ndarray, *, refine_skew: bool = False, refine_k1: bool = False,
                       refine_k2: bool = False, sigma: float | None = None,
                       scales: np.ndarray | None = None) -> BundleResult:
    """The metric adjustment ``ba`` (free aspect, the lens model's k's refined by ``refine_k1``,
    ``refine_k2``) again with square pixels (fx = fy, started at their mean): the robust adjustment
    with :func:`metric_bundle`'s options from ``ba``'s state and weights, then step 4 (the
    reweighting by keypoint scale ``scales`` (n, m) or None, the points behind dropped). xy: (n, m, 2)
    the tracks. Returns the BundleResult."""
    opts = _options(refine_skew, refine_k1, refine_k2, False, sigma, square_pixels=True)
    robust = bundle_adjust(ba.K, ba.R, ba.t, ba.points, xy, k1=ba.k1, k2=ba.k2, weights=ba.weights, lam0=LAM0_NEAR,
                           **opts)
    return _reweighted_and_checked(robust, xy, scales, opts)


def _wald(d: float, g: np.ndarray, cov: np.ndarray) -> float:
    """``d^2 / (g^T cov g)``: the Wald statistic of a linear contrast ``d = g^T theta`` (NaN when its
    variance is not positive)."""
    v = float(g @ cov @ g)
    return d * d / v if np.isfinite(v) and v > 0 else float("nan")


def pixel_aspect_test(ba: BundleResult, xy: np.ndarray, *, refine_skew: bool = False, refine_k1: bool = False,
                      refine_k2: bool = False, level: float | None = None) -> dict:
    """Whether the metric adjustment ``ba`` (fx, fy free; xy (n, m, 2) its tracks) shows non-square
    pixels: a Wald test of fx = fy (HZ §6.1's aspect ratio alpha_y / alpha_x, 1 for nearly every digital camera)
    against two covariances of its intrinsics, each robust to what the other is not:

    - the cluster sandwich over the 3D points (:func:`intrinsics_covariances`: errors correlated
      along a track, of several levels), the statistic chi-square(1) under fx = fy;
    - the cluster sandwich over the views (the same influences summed per view, Liang & Zeger
      1986; Cameron, Gelbach & Miller 2011 for clustering on either of two dimensions): errors
      shared by one photograph (its own focus or stabiliser shift, a lens residue of its own), the
      statistic against F(1, C - 1) with C the views (the small-sample reference of a sandwich of
      C clusters: Bell & McCaffrey 2002, Cameron & Miller 2015 §VI).

    Square pixels are rejected only when both statistics exceed their ``level`` quantiles: the
    evidence for a non-square aspect holds under either error model, as the lens test asks of its
    own (:func:`select_camera_model`). Where the motion leaves the aspect loose, one view can pull
    fy by several times the first covariance's sigma (docs/BENCHMARKS.md §8, castle-P19's first 8
    views), and the views' sandwich sees that. Returns a dict: ``chosen`` ("square" or "free"),
    ``fy_minus_fx_px``, ``level`` (None: :data:`MODEL_TEST_LEVEL`), and per covariance (``points``,
    ``views``) the statistic, threshold, sigma of fy - fx (px), clusters and whether it rejects.
    """
    from scipy.stats import chi2, f as f_dist

    level = MODEL_TEST_LEVEL if level is None else float(level)
    flags = dict(refine_skew=refine_skew, refine_k1=refine_k1, refine_k2=refine_k2, square_pixels=False,
                 fix_principal_point=False)
    pb, red, Sinv = _normal_system(ba, xy, flags)
    infl = _influence_on_k(pb, Sinv, red, red.nq)
    _, A, _ = intrinsics_map(np.asarray(ba.K, float), float(ba.k1), k2=float(ba.k2), **flags)
    g = A[1] - A[0]  # d(fy - fx) / dq, full = A q + b
    d = float(ba.K[1, 1] - ba.K[0, 0])
    out = {"fy_minus_fx_px": d, "level": level}
    for name, keys in (("points", pb.pslot[pb.pj]), ("views", pb.slot[pb.ci])):
        c = int(keys.max()) + 1 if keys.size else 0
        cov = _cluster_sandwich(infl, keys, c)
        thr = float(chi2.ppf(level, 1)) if name == "points" else float(f_dist.ppf(level, 1, max(c - 1, 1)))
        stat = _wald(d, g, cov)
        out[name] = {"statistic": stat, "threshold": thr, "sigma_px": float(np.sqrt(max(g @ cov @ g, 0.0))),
                     "clusters": c, "rejects_square": bool(stat > thr)}
    out["chosen"] = "free" if out["points"]["rejects_square"] and out["views"]["rejects_square"] else "square"
    return out


def metric_bundle(K: np.ndarray, cameras: np.ndarray, xy: np.ndarray, *, refine_skew: bool = False,
                  refine_k1: bool = False, subset: np.ndarray | None = None,
                  constrained: bool = False, sigma: float | None = None,
                  refine_k2: bool = False, k_start: tuple[float, float] = (0.0, 0.0),
                  scales: np.ndarray | None = None, weights: np.ndarray | None = None,
                  lam0: float = LAM0_GUESS) -> tuple[BundleResult, np.ndarray]:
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
    tracks widen both in proportion to sigma (:mod:`sfmcal.incremental`). refine_k2: also a second radial
    coefficient (with refine_k1: the radial2 model of :func:`select_camera_model`). k_start: (k1, k2)
    to start from (a distortion found before); the tracks are triangulated undistorted by it
    (:func:`sfmcal.distortion.undistort_pixels`: the pinhole cameras of the self-calibration then
    reproject them within the pre-BA bound even in the bent corners).
    scales: (n, m) the keypoint size of each observation (NaN unknown), or None: the adjustment
    is then repeated as a weighted least squares, each observation weighted by
    ``sigma_ref / sigma(size)`` of the noise law :func:`scale_noise` estimates from the
    adjustment's residuals, iterated (:func:`reweight_by_scale`; HZ §A6.1: the ML estimate under
    heteroscedastic Gaussian noise);
    the returned BundleResult's ``weights`` hold them.
    weights: (n, m) or None: the weights of a noise law estimated before on these tracks (the
    ``weights`` of an earlier adjustment of them): the adjustment over all tracks is then weighted
    by them, so the reweighting starts from a weighted fit (one step further along its iteration).
    lam0: that adjustment's initial damping (:data:`sfmcal.bundle.LAM0_NEAR` when K and the
    cameras are an optimum of these tracks already).
    Returns (BundleResult, reg (n,) bool).
    """
    if constrained:
        refine_skew = False
    reg, R, t, Kb = _decomposed_poses(K, cameras, refine_skew)
    opts = _options(refine_skew, refine_k1, refine_k2, constrained, sigma)
    k = tuple(float(v) for v in k_start)
    if subset is not None and 0 < len(subset) < xy.shape[1]:
        Kb, R, t, k = _adjust_on_subset(Kb, R, t, reg, xy, subset, k, opts)
    # step 2: every track triangulated with the (adjusted) cameras; step 3: the adjustment over all
    X = triangulate_metric(_cameras(Kb, R, t, reg), _straight(xy, Kb, k))
    if np.isfinite(X).all(axis=1).sum() < 10:
        raise NotEnoughDataError("fewer than 10 points triangulate in front of the self-calibrated cameras; the "
                                 "calibration is wrong or the views overlap too little",
                                 remedy="more_overlapping_photographs")
    ba = bundle_adjust(Kb, R, t, X, xy, k1=k[0], k2=k[1], weights=weights, lam0=lam0, **opts)
    return _reweighted_and_checked(ba, xy, scales, opts), reg




# ------------------------------------------------------------------ camera model selection
#: the camera models of :func:`select_camera_model`, simplest first: (refine_k1, refine_k2)
CAMERA_MODELS = {"pinhole": (False, False), "radial": (True, False), "radial2": (True, True)}
#: a simpler model is rejected when both the likelihood ratio and the robust Wald statistic of the
#: coefficients a more complex one adds exceed the chi-square quantile at this level (10.83 for one
#: added parameter, 13.82 for two)
MODEL_TEST_LEVEL = 0.999


@dataclass
class ModelFit:
    """One camera model fitted by least squares on the common observations.

    name: a key of :data:`CAMERA_MODELS`; ba: its BundleResult; ssr: sum of squared residuals (px^2)
    over the ``observations`` (each a 2-vector); n_params: all adjusted parameters after the gauge
    (intrinsics, 6 per camera minus 7, 3 per point); dof = 2 observations - n_params;
    sigma2 = ssr / dof (px^2); k: (k1, k2); sigma_k: their standard deviations under independent errors
    of one level, ``sigma2 (J^T J)^-1`` (NaN if not refined); cov_k_robust: (2, 2) their cluster-robust
    covariance (:func:`intrinsics_covariances`, :func:`k_block`; NaN where not refined)."""

    name: str
    ba: BundleResult
    ssr: float
    observations: int
    n_params: int
    dof: int
    sigma2: float
    k: tuple[float, float]
    sigma_k: tuple[float, float]
    cov_k_robust: np.ndarray

    @property
    def sigma_k_robust(self) -> tuple[float, float]:
        """The cluster-robust standard deviations of (k1, k2) (NaN where not refined)."""
        d = np.sqrt(np.diag(self.cov_k_robust))
        return float(d[0]), float(d[1])


@dataclass
class ModelSelection:
    """chosen: the simplest model no more complex one rejects; fits: name -> ModelFit; tests: one
    dict per (simpler, more complex) pair: ``likelihood_ratio`` = (ssr_simple - ssr_complex) /
    sigma2_complex, ``wald_robust`` (the added coefficients against their cluster-robust covariance),
    ``statistic`` the smaller, ``dof`` (added parameters), ``threshold`` (chi-square quantile at
    ``level``), ``rejected``; inliers: (n, m) the common observations (those of the robust radial2 fit);
    robust: that robust fit of the most complex model over all the tracks (None when not kept), the
    adjustment :func:`metric_bundle` makes of that model before its reweighting."""

    chosen: str
    fits: dict
    tests: list
    level: float
    inliers: np.ndarray
    robust: BundleResult | None = None

    def summary(self) -> dict:
        """JSON-ready figures of the test: per model SSR, dof, sigma, k, sigma_k (independent errors) and
        sigma_k_robust (clustered by point); the tests."""
        return {"rule": f"statistic = min(likelihood ratio (SSR_simple - SSR_complex) / sigma^2_complex, robust Wald "
                        f"k_added^T Cov(k_added)^-1 k_added with Cov the cluster-robust (by 3D point) sandwich "
                        f"covariance), each ~ chi-square(added parameters) under the simpler model; a model is kept "
                        f"if no more complex one rejects it at the {100 * self.level:g} % level; the simplest kept "
                        f"model is chosen",
                "level": self.level, "chosen": self.chosen,
                "observations": int(next(iter(self.fits.values())).observations),
                "models": {name: {"ssr_px2": f.ssr, "dof": f.dof, "sigma_px": float(np.sqrt(f.sigma2)),
                                  "k1": f.k[0], "k2": f.k[1], "sigma_k1": _finite(f.sigma_k[0]),
                                  "sigma_k2": _finite(f.sigma_k[1]),
                                  "sigma_k1_robust": _finite(f.sigma_k_robust[0]),
                                  "sigma_k2_robust": _finite(f.sigma_k_robust[1])}
                           for name, f in self.fits.items()},
                "tests": self.tests}


def _finite(v: float) -> float | None:
    """v, or None (JSON null) when NaN: a coefficient the model does not have."""
    return float(v) if np.isfinite(v) else None


@dataclass
class _CovarianceProblem:
    """The observations :func:`intrinsics_covariance` linearises at: ci, pj (L,) camera and point of
    each; cams (c,) the registered views, slot (n,) their index (-1 elsewhere); pslot (m,) the index
    of each used point (-1 elsewhere), npt of them; r (L, 2) the (whitened) residuals; Jq (L, 2, nq),
    Jc (L, 2, 6), Jp (L, 2, 3) the (whitened) Jacobians by the adjusted intrinsics q, the observing
    camera's pose and the point (:func:`sfmcal.bundle.project_with_jacobian`)."""

    ci: np.ndarray
    pj: np.ndarray
    cams: np.ndarray
    slot: np.ndarray
    pslot: np.ndarray
    npt: int
    r: np.ndarray
    Jq: np.ndarray
    Jc: np.ndarray
    Jp: np.ndarray


def _covariance_problem(ba: BundleResult, xy: np.ndarray, flags: dict) -> _CovarianceProblem:
    """The inliers of ``ba`` of the points with >= 2 of them, and the residuals and Jacobians there,
    whitened by ``ba.weights`` when the BA was weighted (HZ §A6.1). flags: refine_skew, refine_k1,
    refine_k2, square_pixels, fix_principal_point of :func:`sfmcal.bundle.intrinsics_map`."""
    X = np.asarray(ba.points, float)
    reg = posed(ba.R, ba.t)
    vis = (np.asarray(ba.inliers, bool) & reg[:, None] & np.all(np.isfinite(X), axis=1)[None, :]
           & np.all(np.isfinite(xy), axis=-1))
    vis &= (vis.sum(axis=0) >= 2)[None, :]
    ci, pj = np.nonzero(vis)
    cams = np.flatnonzero(reg)
    slot = -np.ones(len(reg), np.int64)
    slot[cams] = np.arange(len(cams))
    pts = np.unique(pj)
    pslot = -np.ones(X.shape[0], np.int64)
    pslot[pts] = np.arange(len(pts))
    K = np.asarray(ba.K, float)
    _, A, _ = intrinsics_map(K, ba.k1, refine_skew=flags["refine_skew"], refine_k1=flags["refine_k1"],
                             square_pixels=flags["square_pixels"], fix_principal_point=flags["fix_principal_point"],
                             k2=ba.k2, refine_k2=flags["refine_k2"])
    x, Jg, Jc, Jp = project_with_jacobian(K, ba.k1, ba.R[ci], ba.t[ci], X[pj], flags["refine_skew"],
                                          flags["refine_k1"], k2=ba.k2, refine_k2=flags["refine_k2"])
    r = x - xy[ci, pj]
    Jq = Jg @ A
    if ba.weights is not None:  # the weighted least squares the BA solved (its whitened residuals)
        w = np.asarray(ba.weights, float)[ci, pj][:, None]
        r, Jq, Jc, Jp = w * r, w[:, :, None] * Jq, w[:, :, None] * Jc, w[:, :, None] * Jp
    return _CovarianceProblem(ci, pj, cams, slot, pslot, len(pts), r, Jq, Jc, Jp)


def _gauge_kept(nq: int, nc: int, t: np.ndarray, cams: np.ndarray) -> np.ndarray:
    """(nq + 6 nc,) bool: the camera-side columns (intrinsics, then 6 per registered camera) that are
    adjusted, the gauge of :func:`sfmcal.bundle.bundle_adjust` dropped: the first camera's six and
    the second's largest translation component (t (n, 3), cams (nc,) the registered views)."""
    t1 = t[cams[1]] - t[cams[0]]
    keep = np.ones(nq + 6 * nc, bool)
    keep[nq:nq + 6] = False
    keep[nq + 6 + 3 + int(np.argmax(np.abs(t1)))] = False
    return keep


def _camera_side_columns(pb: _CovarianceProblem) -> np.ndarray:
    """(L, nq + 6) int: the camera-side column (in the numbering of :func:`_gauge_kept`'s mask, before
    the gauge is dropped) of each entry of ``[Jq, Jc]`` of each observation."""
    nq, L = pb.Jq.shape[2], len(pb.ci)
    return np.concatenate([np.broadcast_to(np.arange(nq), (L, nq)), nq + 6 * pb.slot[pb.ci][:, None] + np.arange(6)],
                          1)


class _Reduced(NamedTuple):
    """S (ncs, ncs): the reduced camera system; nq: adjusted intrinsics; dof: the residual dof;
    keep (nq + 6 nc,): the camera-side columns kept (:func:`_gauge_kept`); Vinv (npt, 3, 3): the
    points' blocks inverted (pseudo-inverse)."""

    S: np.ndarray
    nq: int
    dof: int
    keep: np.ndarray
    Vinv: np.ndarray


def _reduced_camera_system(pb: _CovarianceProblem, t: np.ndarray) -> _Reduced:
    """The normal matrix of the camera side (intrinsics, then 6 per camera, the gauge columns of
    :func:`sfmcal.bundle.bundle_adjust` dropped: the first camera, the second's largest translation
    component, by t (n, 3)) with the points eliminated: ``S = U - W V^+ W^T`` (HZ §A6.3, Triggs et
    al. §6.1), with the residual dof ``2 L - camera-side - 3 points``, the kept columns and V^+."""
    Jq, Jc, Jp, ci, pj, cams, slot, pslot, npt = pb.Jq, pb.Jc, pb.Jp, pb.ci, pb.pj, pb.cams, pb.slot, pb.pslot, pb.npt
    nq, nc, L = Jq.shape[2], len(cams), len(ci)
    ncs = nq + 6 * nc
    keep = _gauge_kept(nq, nc, t, cams)
    B = np.concatenate([Jq, Jc], axis=2)  # (L, 2, nq + 6)
    cols = _camera_side_columns(pb)
    rows = np.arange(2 * L).reshape(L, 2)
    Jcs = sp.csc_matrix((B.reshape(-1), (np.repeat(rows, nq + 6, axis=1).reshape(-1),
                                         np.repeat(cols[:, None, :], 2, axis=1).reshape(-1))), shape=(2 * L, ncs))
    Jcs = Jcs[:, np.flatnonzero(keep)]
    Jps = sp.csc_matrix((Jp.reshape(-1), (np.repeat(rows, 3, axis=1).reshape(-1),
                                          np.repeat((3 * pslot[pj][:, None] + np.arange(3))[:, None, :], 2,
                                                    axis=1).reshape(-1))), shape=(2 * L, 3 * npt))
    U = (Jcs.T @ Jcs).toarray()
    W = (Jcs.T @ Jps).tocsr()
    V = np.zeros((npt, 3, 3))
    np.add.at(V, pslot[pj], np.einsum("lki,lkj->lij", Jp, Jp))
    with np.errstate(all="ignore"):
        Vinv = np.linalg.pinv(V)
    # V^+ as a block-diagonal CSR matrix, built from the blocks at once (scipy's block_diag converts
    # them one by one: a quarter of the lens test's time on Herz-Jesus-P8; the same matrix entry for entry)
    Vd = sp.bsr_matrix((Vinv, np.arange(npt), np.arange(npt + 1)), shape=(3 * npt, 3 * npt)).tocsr()
    S = U - (W @ Vd @ W.T).toarray()
    dof = 2 * L - int(keep.sum()) - 3 * npt
    return _Reduced(S, nq, dof, keep, Vinv)


def intrinsics_covariance(ba: BundleResult, xy: np.ndarray, *, refine_skew: bool = False, refine_k1: bool = False,
                          refine_k2: bool = False, square_pixels: bool = False,
                          fix_principal_point: bool = False) -> tuple[np.ndarray, float, int]:
    """``(J^T J)^-1`` of the adjusted intrinsics (nq, nq) at the BA's optimum, the poses and the points
    marginalised (Hartley & Zisserman §A6.3, §5.2.4: the covariance is sigma^2 times the inverse of
    the normal matrix; the points eliminated by the Schur complement, the gauge of
    :func:`sfmcal.bundle.bundle_adjust` held). Over ``ba.inliers`` of the points with >= 2 of them.
    xy: (n, m, 2) the tracks the BA saw. A weighted BA (``ba.weights``) is whitened by its weights:
    sigma^2 is then that of an observation of weight 1. Returns (cov without sigma^2 (nq, nq) over
    :func:`sfmcal.bundle.intrinsics_map`'s q, ssr px^2 (weighted), residual dof). NaN if singular."""
    pb, red, Sinv = _normal_system(ba, xy, dict(refine_skew=refine_skew, refine_k1=refine_k1, refine_k2=refine_k2,
                                                square_pixels=square_pixels, fix_principal_point=fix_principal_point))
    return Sinv[:red.nq, :red.nq], float(np.sum(pb.r**2)), red.dof


def _normal_system(ba: BundleResult, xy: np.ndarray, flags: dict) -> tuple[_CovarianceProblem, _Reduced, np.ndarray]:
    """The linearised problem of ``ba`` over ``xy`` (n, m, 2) (:func:`_covariance_problem`, flags as
    there), its reduced camera system and that system's inverse."""
    pb = _covariance_problem(ba, xy, flags)
    red = _reduced_camera_system(pb, ba.t)
    return pb, red, _inverse(red.S)


def _inverse(S: np.ndarray) -> np.ndarray:
    """The inverse of the symmetrised normal matrix S (k, k), all NaN if it is singular."""
    try:
        return np.linalg.inv(0.5 * (S + S.T))
    except np.linalg.LinAlgError:
        return np.full(S.shape, np.nan)


def _influence_on_k(pb: _CovarianceProblem, Sinv: np.ndarray, red: _Reduced, nk: int) -> np.ndarray:
    """(L, nk): each observation's first-order influence on the last ``nk`` adjusted intrinsics (nk =
    nq: all of them), ``(H^-1 J_l^T r_l)_k`` with H = J^T J of the whitened problem: the
    camera side from the rows of S^-1 (Sinv (ncs, ncs), the inverse of ``red.S`` over the columns
    ``red.keep``), the point side by back-substitution, ``-V_p^-1 W_p^T`` times those rows (HZ
    §A6.3: the inverse of the partitioned normal matrix)."""
    nq, keep = pb.Jq.shape[2], red.keep
    Y = Sinv[:, nq - nk:nq]  # (ncs, nk): the camera side of H^-1's rows for k (the gauge drops no intrinsic)
    kept = np.cumsum(keep) - 1
    kept[~keep] = -1
    cm = kept[_camera_side_columns(pb)]  # (L, nq + 6), -1 at the gauge columns
    Yl = np.where((cm >= 0)[..., None], Y[np.maximum(cm, 0)], 0.0)  # (L, nq + 6, nk)
    B = np.concatenate([pb.Jq, pb.Jc], axis=2)  # (L, 2, nq + 6)
    g = np.einsum("li,lij->lj", np.einsum("lki,lk->li", B, pb.r), Yl)
    ps = pb.pslot[pb.pj]
    WtY = np.zeros((pb.npt, 3, nk))
    np.add.at(WtY, ps, np.einsum("lka,lkj->laj", pb.Jp, np.einsum("lki,lij->lkj", B, Yl)))
    y_points = -red.Vinv @ WtY  # (npt, 3, nk)
    return g + np.einsum("la,laj->lj", np.einsum("lka,lk->la", pb.Jp, pb.r), y_points[ps])


def intrinsics_covariances(ba: BundleResult, xy: np.ndarray, *, refine_skew: bool = False, refine_k1: bool = False,
                           refine_k2: bool = False, square_pixels: bool = False,
                           fix_principal_point: bool = False) -> tuple[np.ndarray, float, int, np.ndarray]:
    """:func:`intrinsics_covariance`'s ``(cov without sigma^2, ssr, dof)`` and, from the same reduced
    system, the covariance (nq, nq) of the adjusted intrinsics q of
    :func:`sfmcal.bundle.intrinsics_map` robust to errors that are heteroscedastic or correlated
    along a track: the cluster sandwich ``C / (C - 1) sum_c G_c G_c^T`` over the C 3D points, G_c
    the summed influence of point c's observations on q (:func:`_influence_on_k`; Huber 1967, White
    1980, Liang & Zeger 1986). Unlike ``sigma^2 (J^T J)^-1`` it assumes neither one noise level nor
    independent observations; it is biased low by a few tens of % for a parameter whose leverage a
    few points carry. Arguments as for :func:`intrinsics_covariance`. All NaN if singular."""
    pb, red, Sinv = _normal_system(ba, xy, dict(refine_skew=refine_skew, refine_k1=refine_k1, refine_k2=refine_k2,
                                                square_pixels=square_pixels, fix_principal_point=fix_principal_point))
    robust = _cluster_sandwich(_influence_on_k(pb, Sinv, red, red.nq), pb.pslot[pb.pj], pb.npt)
    return Sinv[:red.nq, :red.nq], float(np.sum(pb.r**2)), red.dof, robust


def _cluster_sandwich(influence: np.ndarray, keys: np.ndarray, clusters: int) -> np.ndarray:
    """The cluster sandwich ``C / (C - 1) sum_c G_c G_c^T`` (nq, nq) of the observations'
    influences (L, nq) (:func:`_influence_on_k`), G_c the sum over the observations whose ``keys``
    (L,) int is c, C = ``clusters`` (Liang & Zeger 1986)."""
    G = np.zeros((clusters, influence.shape[1]))
    np.add.at(G, keys, influence)
    return clusters / max(clusters - 1, 1) * (G.T @ G)


def k_block(cov_q: np.ndarray, refine_k2: bool) -> np.ndarray:
    """The distortion coefficients' block of a covariance (nq, nq) over q of a BA that refined k1 (and
    k2 with ``refine_k2``; they are q's last entries): (2, 2) over (k1, k2), NaN for k2 not refined."""
    nk = 2 if refine_k2 else 1
    cov = np.full((2, 2), np.nan)
    cov[:nk, :nk] = cov_q[-nk:, -nk:]
    return cov


def _common_observations(ba: BundleResult, xy: np.ndarray, opts: dict):
    """Step 1: the most complex model adjusted robustly from ``ba`` with ``opts``, :func:`_options` of
    that model (Huber, outliers removed, as :func:`metric_bundle` adjusts it), weighted as ``ba``; its inliers of the points with >= 2 of them are the common observations. It stops once chi-square
    stops falling significantly (:data:`sfmcal.lm.NEGLIGIBLE_CHI2`): it only decides which
    observations are common (by the outlier bound) and starts the least-squares fits, which converge
    fully (and, on the affine path, the reweighting that converges fully too); on a narrow lens's
    turntable (templeRing) k1, k2 and the focal length otherwise crept on for ~90 iterations. Returns the robust
    BundleResult, inl (n, m) and xs (n, m, 2) the tracks there (NaN elsewhere)."""
    robust = bundle_adjust(ba.K, ba.R, ba.t, ba.points, xy, k1=ba.k1, k2=ba.k2, weights=ba.weights,
                           lam0=LAM0_NEAR, chi2_tol=NEGLIGIBLE_CHI2, **opts)
    inl = robust.inliers & np.all(np.isfinite(robust.points), axis=1)[None, :]
    inl &= (inl.sum(axis=0) >= 2)[None, :]
    xs = np.where(inl[..., None], xy, np.nan)
    return robust, inl, xs


def _fit_model(name: str, start: BundleResult, xs: np.ndarray, common: dict, constrained: bool) -> ModelFit:
    """Step 2: the model ``name`` adjusted by plain least squares on the common observations xs
    (n, m, 2) from ``start``, its SSR, dof and k's standard deviations (:func:`intrinsics_covariance`)."""
    f1, f2 = CAMERA_MODELS[name]
    fit = bundle_adjust(start.K, start.R, start.t, start.points, xs, refine_k1=f1, refine_k2=f2,
                        k1=start.k1 if f1 else 0.0, k2=start.k2 if f2 else 0.0, loss="linear", lam0=LAM0_NEAR,
                        **common)
    flags = dict(refine_skew=common["refine_skew"], refine_k1=f1, refine_k2=f2, square_pixels=constrained,
                 fix_principal_point=constrained)
    if f1:  # the robust covariance of k from the same reduced system
        cov, ssr, dof, cov_robust = intrinsics_covariances(fit, xs, **flags)
    else:
        cov, ssr, dof = intrinsics_covariance(fit, xs, **flags)
    s2 = ssr / dof if dof > 0 else float("nan")
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0) * s2)
    nk = int(f1) + int(f2)
    sk = (float(sd[len(sd) - nk]) if f1 else float("nan"), float(sd[-1]) if f2 else float("nan"))
    L = int(np.all(np.isfinite(xs), axis=-1).sum())
    robust = k_block(cov_robust, f2) if f1 else np.full((2, 2), np.nan)
    return ModelFit(name, fit, ssr, L, 2 * L - dof, dof, s2, (fit.k1, fit.k2), sk, robust)


def _fit_task(shared, name: str) -> ModelFit:
    """:func:`_fit_model` of the model ``name`` as a task of :func:`select_camera_model`: shared is
    (the pinhole start, the robust start of the models with distortion, xs, common, constrained)."""
    ba, robust, xs, common, constrained = shared
    f1, f2 = CAMERA_MODELS[name]
    return _fit_model(name, robust if (f1 or f2) else ba, xs, common, constrained)


def _model_tests(fits: dict, models: tuple[str, ...], level: float) -> tuple[list, str]:
    """Steps 3-4 of :func:`select_camera_model`: every (simpler s, more complex c) pair tested, and
    the simplest model no more complex one rejects. Two statistics of the coefficients k_a that c
    adds, each chi-square with d = len(a) dof under s: Wilks' likelihood ratio ``(SSR_s - SSR_c) /
    sigma2_c`` (valid for independent errors of one level) and the Wald statistic ``k_a^T
    Cov_robust(k_a)^-1 k_a`` (valid without either, the sandwich's variance biased low by a few
    tens of % where few points carry the leverage); s is rejected when the smaller of the two
    exceeds ``chi2.ppf(level, d)``, i.e. only when the evidence holds under both. Returns (tests, chosen)."""
    from scipy.stats import chi2

    tests, rejected = [], set()
    for i, s_name in enumerate(models):
        for c_name in models[i + 1:]:
            s, c = fits[s_name], fits[c_name]
            added = [j for j in range(2) if CAMERA_MODELS[c_name][j] and not CAMERA_MODELS[s_name][j]]
            k = np.asarray(c.k, float)[added]
            try:
                wald = float(k @ np.linalg.solve(c.cov_k_robust[np.ix_(added, added)], k))
            except np.linalg.LinAlgError:
                wald = float("nan")
            lr = float((s.ssr - c.ssr) / c.sigma2)
            stat = min(wald, lr) if np.isfinite(wald) else float("nan")  # NaN: a singular covariance
            thr = float(chi2.ppf(level, len(added)))
            rej = bool(stat > thr)  # NaN compares False: the simpler model is kept
            tests.append({"simple": s_name, "complex": c_name, "statistic": stat, "dof": len(added),
                          "threshold": thr, "rejected": rej, "likelihood_ratio": lr, "wald_robust": wald})
            if rej:
                rejected.add(s_name)
    chosen = next((m for m in models if m not in rejected), models[-1])
    return tests, chosen


def select_camera_model(ba: BundleResult, xy: np.ndarray, *, refine_skew: bool = False, constrained: bool = False,
                        sigma: float | None = None, level: float = MODEL_TEST_LEVEL,
                        models: tuple[str, ...] = tuple(CAMERA_MODELS)) -> ModelSelection:
    """Pinhole, radial (k1) or radial2 (k1, k2) — HZ §7.4's polynomial model — decided from the
    residuals of the metric bundle adjustment by likelihood-ratio and cluster-robust Wald tests.

    ba: the robust metric BA (any model, normally the pinhole one of :func:`metric_bundle`);
    xy: (n, m, 2) its tracks (working px). Steps:

    1. the most complex model is adjusted robustly from ``ba`` (Huber, outliers removed as in
       :func:`metric_bundle`); its inliers are the common observations of every model (the most
       complex model's, so a distortion is not hidden by calling the bent corners outliers);
    2. every model is adjusted by plain least squares on those observations;
    3. for a simpler model s and a more complex c that adds the coefficients k_a (d of them), under
       s (k_a = 0) both the likelihood ratio ``(SSR_s - SSR_c) / (SSR_c / dof_c)`` (Wilks; nested
       least squares, Seber & Wild §5.3) and the Wald statistic ``k_a^T Cov(k_a)^-1 k_a``, Cov the
       cluster-robust covariance of c's fit (:func:`intrinsics_covariances`), are chi-square with
       d dof. The first assumes independent errors of one level — real residuals have neither, and
       it then rejects a true simpler model far more often than ``1 - level`` (docs/BENCHMARKS.md
       §6) —, the second assumes neither but its sandwich variance is biased low where a few points
       carry the leverage (k2, in the corners); s is rejected when the smaller statistic exceeds
       ``chi2.ppf(level, d)`` (:func:`_model_tests`);
    4. the simplest model that no more complex one rejects is chosen.

    k's sigma: ``sqrt(sigma2 diag((J^T J)^-1))`` of each model's fit, the poses and points
    marginalised (:func:`intrinsics_covariance`), and the robust one. Returns a :class:`ModelSelection`.
    """
    # the robust fit's options are metric_bundle's for the most complex model (so that it is the
    # adjustment reweighted_from continues); the least-squares fits share its intrinsics options
    opts = _options(refine_skew, *CAMERA_MODELS[models[-1]], constrained, sigma)
    common = {key: opts[key] for key in ("refine_skew", "square_pixels", "fix_principal_point", "max_nfev")}
    common["weights"] = ba.weights  # the weighted least squares of a scale-weighted ba (metric_bundle's scales)
    robust, inl, xs = _common_observations(ba, xy, opts)
    # step 2: the fits do not depend on each other, so they are tasks (sfmcal.tasks: a pool's
    # workers when the application installed one, else a loop here; the same fits either way)
    fits = dict(zip(models, map_tasks(_fit_task, models, shared=(ba, robust, xs, common, constrained),
                                      stage="model_fits")))
    tests, chosen = _model_tests(fits, models, level)
    log.info("camera model: " + "; ".join(f"{t['simple']} vs {t['complex']}: {t['statistic']:.1f} "
                                          f"({'rejected' if t['rejected'] else 'kept'} at {t['threshold']:.2f})"
                                          for t in tests) + f" -> {chosen}")
    return ModelSelection(chosen, fits, tests, level, inl, robust)
