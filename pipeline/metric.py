"""Metric stage: triangulation and bundle adjustment in metric space, then the reconstruction
in ORIGINAL image pixels for the exports.

From the metric cameras of the self-calibration (``K [R_i | t_i]``, working pixels):

1. ``R_i, t_i`` by :func:`sfmcal.bundle.decompose_metric_cameras` with the self-calibrated K;
2. every track triangulated (DLT, :func:`sfmcal.projective.triangulate`) from the registered
   views; a point is kept if it lies in front of every camera that sees it and reprojects within
   ``PRE_BA_OUTLIER_PX = 10`` px in each (stray matches that the projective step never saw);
3. :func:`sfmcal.bundle.bundle_adjust` (first on the tracks of the projective stage, then —
   all tracks triangulated again with the adjusted cameras — on all of them) with the Huber loss (``HUBER_PX = 1`` px) over
   fx, fy, cx, cy, the poses and the points — skew held at 0 unless ``config.refine_skew`` — then
   observations above ``OUTLIER_PX = 2`` px are removed and the adjustment rerun (inside
   ``bundle_adjust``); then repeated as a weighted least squares, each observation weighted by
   the noise its keypoint's size predicts, the law estimated from the residuals and iterated
   (:func:`sfmcal.metric.reweight_by_scale`; the law goes to calibration.json as ``noise``); the lens model (pinhole, radial k1, radial2 k1 k2) is decided from its
   residuals by :mod:`pipeline.distortion` (``config.camera_model``, default auto), which, when
   distortion is kept, redoes the projective reconstruction and the self-calibration on the
   undistorted tracks and adjusts again (the calibration and projective reconstruction it used are then the
   straight-ray ones, ``MetricResult.calibration`` and ``.projective``);
4. K converted to the original image size (:meth:`ImageSet.K_to_original`), observations by
   :meth:`ImageSet.to_original`; poses and k1, k2 (on normalised coordinates) are unchanged by the
   resize. The result, a :class:`~pipeline.reconstruction.MetricReconstruction`, goes to
   :class:`MetricResult` for the export stage; points keep the colours of their tracks.

The self-calibration starts with skew free (the linear omega* has 5 unknowns); the adjustment
starts from that K with K[0, 1] set to 0 when skew is held.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.distortion import LensSettings, fit_lens
from pipeline.images import ImageSet
from pipeline.log import get_logger
from pipeline.projective import ProjectiveResult
from pipeline.reconstruction import MetricReconstruction
from pipeline.tracks import Tracks
from sfmcal.bundle import BundleResult
from sfmcal.results import CalibrationResult
from sfmcal.metric import (  # noqa: F401  (the stage's constants and steps live in the library)
    HUBER_PX,
    MAX_NFEV,
    OUTLIER_PX,
    PRE_BA_OUTLIER_PX,
    metric_bundle,
    scale_noise,
    triangulate_metric,
)
from sfmcal.metric import CAMERA_MODELS, pixel_aspect_test, square_pixel_refit

log = get_logger("metric")


@dataclass
class MetricResult:
    """The metric stage's product.

    reconstruction: MetricReconstruction (original pixels); K_working, K_self_working (3, 3);
    ba: the BundleResult (working pixels); errors: (L,) final reprojection errors (original px);
    camera_model: "pinhole", "radial" or "radial2"; distortion: calibration.json's ``distortion``
    (:mod:`pipeline.distortion`); noise: its ``noise`` (the law of :func:`sfmcal.metric.scale_noise`),
    None without keypoint sizes; calibration, projective: the self-calibration and projective
    reconstruction the final adjustment started from (the straight-ray ones when distortion was
    kept, else the calibrate and projective stages' own).
    """

    reconstruction: MetricReconstruction
    K_working: np.ndarray
    K_self_working: np.ndarray
    ba: BundleResult
    errors: np.ndarray
    camera_model: str
    distortion: dict
    noise: dict | None
    calibration: CalibrationResult
    projective: ProjectiveResult
    pixel_aspect: dict | None = None

    @property
    def square_pixels(self) -> bool:
        """fx = fy was held by the final adjustment: kept by the pixel-aspect test (not rejected),
        or assumed on a critical motion."""
        return bool(self.calibration.constrained or (self.pixel_aspect or {}).get("chosen") == "square")


def build_reconstruction(ba: BundleResult, reg: np.ndarray, xy: np.ndarray, images: ImageSet, image_index: np.ndarray,
                         colours: np.ndarray, K_self_working: np.ndarray,
                         camera_model: str = "pinhole") -> MetricReconstruction:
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
        radial_k1=ba.k1, radial_k2=ba.k2, camera_model=camera_model,
    )


def metric_reconstruction(calibration: CalibrationResult, projective: ProjectiveResult, tracks: Tracks,
                          images: ImageSet, config: LensSettings) -> MetricResult:
    """The metric stage (steps 1-4 of the module docstring) on the self-calibration (working px),
    the projective reconstruction it came from, the tracks (n, m) and the images; config: the run's
    settings (refine_skew, radial, camera_model, method, seed, critical_motion)."""
    refine_skew = bool(config.refine_skew)
    cal = calibration
    constrained = cal.constrained
    if constrained and refine_skew:
        log.warning("--refine-skew ignored: the motion is critical and the skew is held at 0 (an assumption "
                    "of the constrained calibration)")
    xy = tracks.xy
    lens = fit_lens(cal, projective, tracks, images, config, refine_skew)
    reg = lens.reg
    ba, aspect = _decide_pixel_aspect(lens, xy, tracks.scale, refine_skew)
    noise = scale_noise(ba, xy, tracks.scale)
    noise_doc = None if noise is None else {
        "weighted": ba.weights is not None, **noise.summary(),
        "note": "sigma of one residual coordinate (px, robust, leverage-standardised) per bin of keypoint size; "
                "the metric bundle adjustment weights each observation by sigma_ref / sigma(its size)"}
    rec = build_reconstruction(ba, reg, xy, images, tracks.images, tracks.colours, lens.calibration.K, lens.model)
    err = rec.reprojection_errors()
    K = rec.K
    log.info(f"metric: {int(reg.sum())} images, {rec.n_points} points, reprojection RMS {ba.rms_before:.2f} -> "
             f"{ba.rms_after:.2f} px (working); K fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} pp ({K[0, 2]:.1f}, {K[1, 2]:.1f})")
    return MetricResult(rec, ba.K, np.asarray(lens.calibration.K, float), ba, err, lens.model, lens.document,
                        noise_doc, lens.calibration, lens.projective, aspect)


def _decide_pixel_aspect(lens, xy: np.ndarray, scales: np.ndarray | None, refine_skew: bool):
    """Square pixels or a free aspect ratio, from the lens stage's final adjustment ``lens.ba``
    (fx, fy free) by :func:`sfmcal.metric.pixel_aspect_test`; when square pixels are not rejected, the
    adjustment made again with fx = fy (:func:`sfmcal.metric.square_pixel_refit`, the lens model's
    k's refined with it; the distortion document's k1, k2 updated to its). Not on a critical motion,
    where the calibration assumed them already. xy: (n, m, 2) the tracks; scales: (n, m) keypoint
    sizes or None. Returns (the final BundleResult, calibration.json's ``pixel_aspect`` or None).
    A test that cannot be computed (no covariance) leaves the aspect free, with a warning."""
    if lens.calibration.constrained:
        return lens.ba, None
    f1, f2 = CAMERA_MODELS[lens.model]
    flags = dict(refine_skew=refine_skew, refine_k1=f1, refine_k2=f2)
    ba = lens.ba
    try:
        test = pixel_aspect_test(lens.ba, xy, **flags)
    except (ValueError, IndexError, np.linalg.LinAlgError) as err:  # no covariance: the aspect stays as fitted
        log.warning(f"the pixel-aspect test could not be computed ({err}); the aspect ratio is left free")
        return ba, {"chosen": "free", "error": str(err)}
    K = ba.K / ba.K[2, 2]
    test["K_free_working"] = {"fx": float(K[0, 0]), "fy": float(K[1, 1])}
    test["rule"] = ("square pixels (fx = fy) unless both Wald tests of fx = fy reject them at the level: the cluster "
                    "sandwich over the 3D points against chi-square(1), over the views against F(1, views - 1)")
    if test["chosen"] == "square":
        ba = square_pixel_refit(lens.ba, xy, sigma=lens.projective.sigma, scales=scales, **flags)
        if f1:
            lens.document.update(k1=float(ba.k1), k2=float(ba.k2))
    v, p = test["views"], test["points"]
    log.info(f"pixel aspect: {test['chosen']} (fy - fx {test['fy_minus_fx_px']:.2f} px free; Wald {p['statistic']:.1f} "
             f"by point vs {p['threshold']:.1f}, {v['statistic']:.1f} by view vs {v['threshold']:.1f})")
    return ba, test
