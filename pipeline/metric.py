"""Metric stage: triangulation and bundle adjustment in metric space, then the reconstruction
in ORIGINAL image pixels for the exports.

From the metric cameras of the self-calibration (``K [R_i | t_i]``, working pixels):

1. ``R_i, t_i`` by :func:`sfmcal.bundle.decompose_metric_cameras` with the self-calibrated K;
2. every track triangulated (DLT, :func:`sfmcal.projective.triangulate`) from the registered
   views; a point is kept if it lies in front of every camera that sees it and reprojects within
   ``PRE_BA_OUTLIER_PX = 10`` px in each (stray matches that the projective step never saw);
3. :func:`sfmcal.bundle.bundle_adjust` (first on the tracks of the projective stage, then —
   all tracks triangulated again with the adjusted cameras — on all of them) with the Huber loss (``HUBER_PX = 1`` px) over
   fx, fy, cx, cy, the poses and the points — skew held at 0 unless ``config.refine_skew``, a
   radial k1 only with ``config.radial`` — then observations above ``OUTLIER_PX = 2`` px are
   removed and the adjustment rerun (inside ``bundle_adjust``);
4. K converted to the original image size (:meth:`ImageSet.K_to_original`), observations by
   :meth:`ImageSet.to_original`; poses and k1 (on normalised coordinates) are unchanged by the
   resize. The result, a :class:`~pipeline.reconstruction.MetricReconstruction`, goes to
   ``ctx.metric`` for the export stage; points keep the colours of their tracks.

The self-calibration starts with skew free (the linear omega* has 5 unknowns); the adjustment
starts from that K with K[0, 1] set to 0 when skew is held.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.log import get_logger
from pipeline.reconstruction import MetricReconstruction
from sfmcal.bundle import BundleResult, bundle_adjust, decompose_metric_cameras
from sfmcal.errors import EXIT_TOO_LITTLE_DATA, SfmcalError
from sfmcal.projective import triangulate

log = get_logger("metric")

PRE_BA_OUTLIER_PX = 10.0
# SIFT keypoints are good to ~0.3 px; observations 2-4 px off pulled the principal point by
# 3-4 px on Herz-Jesus-P8 (5.1 px off with 1.5 / 4 px, 2.2 px with 1 / 2 px; fountain-P11 2.5 ->
# 2.0 px): measured with metric_bundle on the cached tracks, docs/BENCHMARKS.md §3
HUBER_PX = 1.0
OUTLIER_PX = 2.0
MAX_NFEV = 100


@dataclass
class MetricResult:
    """reconstruction: MetricReconstruction (original pixels); K_working, K_self_working (3, 3);
    ba: the BundleResult (working pixels); errors: (L,) final reprojection errors (original px)."""

    reconstruction: MetricReconstruction
    K_working: np.ndarray
    K_self_working: np.ndarray
    ba: BundleResult
    errors: np.ndarray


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
                  constrained: bool = False) -> tuple[BundleResult, np.ndarray]:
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
    cost). Returns (BundleResult, reg (n,) bool).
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
    opts = dict(refine_skew=refine_skew, refine_k1=refine_k1, loss="huber", f_scale=HUBER_PX,
                max_nfev=MAX_NFEV, outlier_threshold=OUTLIER_PX, square_pixels=constrained,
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


def build_reconstruction(ba: BundleResult, reg: np.ndarray, xy: np.ndarray, images, image_index: np.ndarray,
                         colours: np.ndarray, K_self_working: np.ndarray) -> MetricReconstruction:
    """The MetricReconstruction in ORIGINAL pixels from a BundleResult in working pixels.

    xy: (n, m, 2) working px; images: the ImageSet; image_index: (n,) indices into it;
    colours: (m, 3) uint8. Points with fewer than 2 inlier observations are left out.
    """
    inl = ba.inliers & reg[:, None] & np.all(np.isfinite(ba.points), axis=1)[None, :]
    keep = inl.sum(axis=0) >= 2
    new_index = -np.ones(len(keep), np.int64)
    new_index[keep] = np.arange(keep.sum())
    inl = inl & keep[None]
    ci, pj = np.nonzero(inl)
    R = np.where(reg[:, None, None], ba.R, np.eye(3))
    t = np.where(reg[:, None], ba.t, 0.0)
    return MetricReconstruction(
        image_names=[images.names[k] for k in image_index],
        image_size=tuple(images.original_size),
        K=images.K_to_original(ba.K),
        K_self_calibration=images.K_to_original(K_self_working),
        R=R, t=t, registered=reg,
        points=ba.points[keep], colors=colours[keep],
        obs_point=new_index[pj], obs_image=ci, obs_xy=images.to_original(xy[ci, pj]),
        radial_k1=ba.k1,
    )


def stage(ctx) -> None:
    """The ``metric`` stage: fills ``ctx.metric`` (:class:`MetricResult`; its ``.reconstruction``
    is what the export stage reads)."""
    cfg = ctx.config
    refine_skew = bool(getattr(cfg, "refine_skew", False))
    radial = bool(getattr(cfg, "radial", False))
    cal = ctx.calibration
    constrained = "assumptions" in cal.extra
    ctx.stage_fingerprint("metric", {"skew": refine_skew, "radial": radial, "huber": HUBER_PX,
                                     "out": OUTLIER_PX, "constrained": constrained, "v": 4})
    if constrained and refine_skew:
        log.warning("--refine-skew ignored: the motion is critical and the skew is held at 0 (an assumption "
                    "of the constrained calibration)")
    xy = ctx.tracks.xy
    subset = getattr(ctx.projective, "selected", None)
    ba, reg = metric_bundle(cal.K, cal.cameras, xy, refine_skew=refine_skew, refine_k1=radial, subset=subset,
                            constrained=constrained)
    rec = build_reconstruction(ba, reg, xy, ctx.images, ctx.tracks.images, ctx.tracks.colours, cal.K)
    err = rec.reprojection_errors()
    ctx.metric = MetricResult(rec, ba.K, np.asarray(cal.K, float), ba, err)
    ctx.summary.update(registered_images=int(reg.sum()), points=int(rec.n_points),
                       reprojection_error_px={"mean": float(np.mean(err)), "median": float(np.median(err)),
                                              "rms": float(np.sqrt(np.mean(err**2)))})
    K = rec.K
    log.info(f"metric: {int(reg.sum())} images, {rec.n_points} points, reprojection RMS {ba.rms_before:.2f} -> "
             f"{ba.rms_after:.2f} px (working); K fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} pp ({K[0, 2]:.1f}, {K[1, 2]:.1f})")
