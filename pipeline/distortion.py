"""The lens model of a run, decided from the data, and the self-calibration redone on straight rays.

Called by the metric stage (:func:`pipeline.metric.stage`) in place of a single
:func:`sfmcal.metric.metric_bundle`:

1. ``--camera-model auto`` (the default): the pinhole metric bundle adjustment, then
   :func:`sfmcal.metric.select_camera_model` — pinhole, radial (k1), radial2 (k1, k2) by
   cluster-robust Wald tests at 99.9 % on the common observations. ``pinhole|radial|radial2``: that model.
2. If the model has distortion, one outer iteration (Hartley & Zisserman §7.4: correct the
   measurements, then treat the camera as linear): the tracks are undistorted with the k found
   (:func:`sfmcal.distortion.undistort_pixels`, working px), the projective reconstruction
   (:func:`pipeline.projective.reconstruct`) and the self-calibration
   (:func:`sfmcal.calibrate.calibrate_cameras`, the run's method, seed and critical-motion rule) run
   again on them — so ``K_self_calibration`` comes from straight rays — and the metric bundle
   adjustment with the model is started from that calibration and k on the original tracks.
   One iteration only (stated in calibration.json): the k of the first pass is within its sigma
   of the final one on the distortion corpus (docs/BENCHMARKS.md), so a second pass would
   change the undistorted tracks by a fraction of their noise.
   If the second self-calibration fails, the first one is kept and a warning says so. When the
   undistortion departs from its best affine map by less than the fit's RMS reprojection error
   everywhere, the straight-ray tracks are that affine image of the tracks to within their noise,
   and so would be the outer iteration's cameras (A P) and K_self_calibration (A K): those are
   computed instead of redone (:func:`affine_part`; calibration.json's outer iteration says so).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from pipeline.images import ImageSet
from pipeline.log import get_logger
from pipeline.parallel import task_rng
from pipeline.projective import ProjectiveResult, reconstruct
from pipeline.tracks import Tracks
from sfmcal.bundle import LAM0_NEAR, BundleResult, posed
from sfmcal.calibrate import calibrate_cameras
from sfmcal.distortion import distort_pixels, undistort_pixels
from pipeline.errors import user_message
from sfmcal.errors import SfmcalError
from sfmcal.linalg import rq3
from sfmcal.results import CalibrationResult
from sfmcal.metric import (CAMERA_MODELS, ModelSelection, intrinsics_covariances, k_block, metric_bundle,
                           reweighted_from, select_camera_model)

log = get_logger("distortion")

#: the outer iterations (undistort, projective, self-calibration, metric BA) when distortion is kept
OUTER_ITERATIONS = 1


class LensSettings(Protocol):
    """The settings the lens model and the metric stage read (:class:`pipeline.run.PipelineConfig` has them)."""

    camera_model: str
    radial: bool
    refine_skew: bool
    method: str
    seed: int
    critical_motion: str


@dataclass
class LensResult:
    """ba, reg: the final metric BA (working px) and registered views; model: the camera model;
    selection: the ModelSelection of ``auto`` (None for a fixed model); calibration, projective:
    the self-calibration and projective reconstruction the final BA started from (the straight-ray
    ones when distortion was kept); document: the ``distortion`` entry of calibration.json (with
    ``K_pinhole_working``, the pinhole adjustment's K, when auto kept a distortion, and
    ``max_displacement_px``, :func:`max_displacement` of the final lens)."""

    ba: BundleResult
    reg: np.ndarray
    model: str
    selection: ModelSelection | None
    calibration: CalibrationResult
    projective: ProjectiveResult
    document: dict = field(default_factory=dict)


def fit_lens(calibration: CalibrationResult, projective: ProjectiveResult, tracks: Tracks, images: ImageSet,
             config: LensSettings, refine_skew: bool) -> LensResult:
    """Steps 1-2 of the module docstring after the calibrate stage: its result (working px), the
    projective reconstruction it came from, the tracks (n, m) and the images; ``refine_skew`` the
    setting in force (held when the calibration made assumptions)."""
    wanted = config.camera_model
    if wanted == "auto" and bool(config.radial):
        wanted = "radial"
    cal, proj = calibration, projective
    xy = tracks.xy
    scales = tracks.scale  # keypoint sizes: the BA weights (sfmcal.metric.scale_noise)
    constrained = cal.constrained
    sigma = proj.sigma
    subset = proj.selected
    selection = None
    if wanted == "auto":
        ba, reg = metric_bundle(cal.K, cal.cameras, xy, refine_skew=refine_skew, subset=subset,
                                constrained=constrained, sigma=sigma, scales=scales)
        selection = select_camera_model(ba, xy, refine_skew=refine_skew, constrained=constrained, sigma=sigma)
        model = selection.chosen
        if model == "pinhole":
            doc = _document(model, ba, selection, None, calibration, tracks, images, config)
            return LensResult(ba, reg, model, selection, cal, proj, doc)
        fit = selection.fits[model]
        K0, k0 = fit.ba.K, fit.k
        K_pinhole = ba.K
        skip = _below_the_noise(fit.ba, images.size)
        if skip is not None:  # the straight rays are an affine image of the tracks to within their noise
            return _without_outer_iteration(model, K0, k0, K_pinhole, selection, cal, proj, tracks, images, config,
                                            refine_skew, skip)
    else:
        model = wanted
        f1, f2 = CAMERA_MODELS[model]
        ba, reg = metric_bundle(cal.K, cal.cameras, xy, refine_skew=refine_skew, refine_k1=f1, refine_k2=f2,
                                subset=subset, constrained=constrained, sigma=sigma, scales=scales)
        if model == "pinhole":
            doc = _document(model, ba, None, None, calibration, tracks, images, config)
            return LensResult(ba, reg, model, None, cal, proj, doc)
        K0, k0 = ba.K, (ba.k1, ba.k2)
    ba, reg, cal, proj, outer = _outer_iterations(ba, reg, cal, proj, model, K0, k0, tracks, images, config,
                                                  refine_skew)
    log.info(f"lens: {model}, k1 {ba.k1:.5f}, k2 {ba.k2:.5f}; self-calibration redone on the undistorted tracks "
             f"({len(outer)} outer iteration)")
    doc = _document(model, ba, selection, outer, calibration, tracks, images, config)
    if selection is not None:  # the robust pinhole adjustment the test started from, for comparison
        doc["K_pinhole_working"] = np.asarray(K_pinhole, float).tolist()
    return LensResult(ba, reg, model, selection, cal, proj, doc)


def affine_part(K: np.ndarray, k1: float, k2: float, size) -> tuple[np.ndarray, float]:
    """The undistortion of the lens (K, k1, k2; working px) over an image of ``size`` (w, h) split
    into its best affine map and the rest: ``A`` (3, 3), ``[[a, b, c], [d, e, f], [0, 0, 1]]``, the
    least-squares fit of undistorted ~ A [x, 1] over a grid of every 4th pixel and the corners, and
    the largest distance (px) of an undistorted grid point from its affine image. An affine change
    of image coordinates maps a projective reconstruction to a projective reconstruction (P -> A P,
    HZ §10.2) and K to A K, so only the rest changes what the self-calibration sees."""
    grid = _image_grid(size)
    straight = undistort_pixels(grid, K, k1, k2)
    X = np.c_[grid, np.ones(len(grid))]
    M = np.linalg.lstsq(X, straight, rcond=None)[0]  # (3, 2)
    A = np.eye(3)
    A[:2] = M.T
    return A, float(np.max(np.linalg.norm(X @ M - straight, axis=1)))


def _below_the_noise(fit: BundleResult, size) -> dict | None:
    """Why the outer iteration is replaced by an affine map, or None when it runs: the undistortion
    of the lens of ``fit`` (its K, k1, k2; working px) over an image of ``size`` (w, h) departs from
    its affine part (:func:`affine_part`) by less than the RMS reprojection error of the fit (its
    observations' noise) everywhere. The straight-ray tracks are then the affine image of the tracks
    to within their own error, and the outer iteration's projective reconstruction and self-
    calibration the affine image of the first ones: cameras A P, K_self_calibration from A K."""
    A, rest = affine_part(fit.K, fit.k1, fit.k2, size)
    if rest >= fit.rms_after:
        return None
    return {"replaced_by_affine_map": A.tolist(),
            "why": "the undistortion departs from its affine part by less than the reprojection RMS everywhere: "
                   "the outer iteration would give the affine image of the first reconstruction to within the noise",
            "non_affine_max_px": rest, "reprojection_rms_px": float(fit.rms_after),
            "max_displacement_px": max_displacement(fit.K, fit.k1, fit.k2, size)}


def _affine_image(cal: CalibrationResult, A: np.ndarray) -> CalibrationResult:
    """The self-calibration of the tracks mapped by the affine A (3, 3): cameras A P_i and K the
    upper-triangular factor of A K (RQ, HZ §6.2.4; A K R' = K' R'' with a rotation R'')."""
    Kp, _ = rq3(A @ np.asarray(cal.K, float))
    cameras = np.einsum("ij,njk->nik", A, np.asarray(cal.cameras, float))
    return replace(cal, K=Kp / Kp[2, 2], cameras=cameras)


def _without_outer_iteration(model: str, K0: np.ndarray, k0: tuple[float, float], K_pinhole: np.ndarray,
                             selection: ModelSelection, cal: CalibrationResult, proj: ProjectiveResult,
                             tracks: Tracks, images: ImageSet, config: LensSettings, refine_skew: bool,
                             skip: dict) -> LensResult:
    """The final metric adjustment with ``model`` in place of the outer iteration (:func:`_below_the_noise`
    says why, ``skip``): K_self_calibration is the self-calibration's affine image, and the adjustment
    from the model test's own fits, which are already adjustments of ``model`` on these tracks: for
    the most complex model the test's robust fit over all the tracks is the adjustment
    :func:`sfmcal.metric.metric_bundle` would reach, and only its reweighting remains
    (:func:`sfmcal.metric.reweighted_from`); for a simpler one the adjustment starts from the test's
    least-squares fit (K0 (3, 3), k0, its poses). Either way the long way from the self-calibration
    (metric_bundle's first adjustment on the projective stage's tracks) is not travelled again."""
    f1, f2 = CAMERA_MODELS[model]
    cal2 = _affine_image(cal, np.asarray(skip["replaced_by_affine_map"], float))
    flags = dict(refine_skew=refine_skew, refine_k1=f1, refine_k2=f2, constrained=cal.constrained, sigma=proj.sigma)
    top = selection.robust
    if top is not None and model == next(reversed(selection.fits)):  # the test's robust fit is this model's
        ba = reweighted_from(top, tracks.xy, scales=tracks.scale, **flags)
        reg = posed(ba.R, ba.t)
    else:  # the test's least-squares fit of the model, on all the tracks, weighted as the test was
        fit = selection.fits[model].ba
        reg = posed(fit.R, fit.t)
        start = np.where(reg[:, None, None], K0 @ np.concatenate([fit.R, fit.t[:, :, None]], axis=2), np.nan)
        ba, reg = metric_bundle(K0, start, tracks.xy, subset=None, k_start=tuple(k0), scales=tracks.scale,
                                weights=selection.fits["pinhole"].ba.weights, lam0=LAM0_NEAR, **flags)
    log.info(f"lens: {model}, k1 {ba.k1:.5f}, k2 {ba.k2:.5f}; the straight rays are an affine map of the tracks to "
             f"{skip['non_affine_max_px']:.3f} px (< RMS {skip['reprojection_rms_px']:.2f} px): K_self_calibration "
             "mapped by it, the projective reconstruction and self-calibration not redone")
    doc = _document(model, ba, selection, [skip], cal, tracks, images, config)
    doc["K_pinhole_working"] = np.asarray(K_pinhole, float).tolist()
    return LensResult(ba, reg, model, selection, cal2, proj, doc)


def _outer_iterations(ba: BundleResult, reg: np.ndarray, cal: CalibrationResult, proj: ProjectiveResult,
                      model: str, K0: np.ndarray, k0: tuple[float, float], tracks: Tracks, images: ImageSet,
                      config: LensSettings, refine_skew: bool
                      ) -> tuple[BundleResult, np.ndarray, CalibrationResult, ProjectiveResult, list[dict]]:
    """Step 2 of the module docstring, ``OUTER_ITERATIONS`` times: the tracks undistorted with (K0, k0),
    the projective reconstruction and the self-calibration redone on them, the metric adjustment with
    ``model`` started from that. Returns ``(ba, reg, cal, proj, outer)``: the last adjustment and what it
    started from (those given if the first self-calibration on straight rays failed), and the document
    of each iteration."""
    xy, scales = tracks.xy, tracks.scale
    f1, f2 = CAMERA_MODELS[model]
    outer = []
    for it in range(OUTER_ITERATIONS):
        straight = undistort_pixels(xy, K0, *k0)
        try:
            proj2, cal2 = _recalibrate(straight, tracks, images, config)
        except SfmcalError as err:
            log.warning(f"the self-calibration on the undistorted tracks failed ({user_message(err)}); K_self_calibration is "
                        "the one from the distorted tracks")
            outer.append({"iteration": it + 1, "k_undistorted_with": list(map(float, k0)), "failed": user_message(err)})
            break
        constrained2 = cal2.constrained
        ba2, reg2 = metric_bundle(cal2.K, cal2.cameras, xy, refine_skew=refine_skew, refine_k1=f1, refine_k2=f2,
                                  subset=proj2.selected, constrained=constrained2,
                                  sigma=proj2.sigma, k_start=tuple(k0), scales=scales)
        outer.append({"iteration": it + 1, "k_undistorted_with": list(map(float, k0)),
                      "K_self_calibration_working": np.asarray(cal2.K, float).tolist(),
                      "projective_rms_px": float(proj2.reprojection_rms), "k_after": [ba2.k1, ba2.k2]})
        ba, reg, cal, proj = ba2, reg2, cal2, proj2
        K0, k0 = ba.K, (ba.k1, ba.k2)
    return ba, reg, cal, proj, outer


def max_displacement(K: np.ndarray, k1: float, k2: float, size) -> float:
    """The largest shift |distorted - pinhole| (working px) the lens (K, k1, k2) makes over an image of
    ``size`` (w, h), on a grid of every 4th pixel and the corners (with k1, k2 of opposite signs the
    largest shift can lie inside the image). How much the distortion found matters, beside sigma."""
    grid = _image_grid(size)
    return float(np.max(np.linalg.norm(distort_pixels(grid, K, k1, k2) - grid, axis=1)))


def _image_grid(size) -> np.ndarray:
    """(N, 2) pixels of an image of ``size`` (w, h): every 4th pixel in x and y, and the last ones."""
    w, h = size
    xs = np.r_[np.arange(0, w, 4.0), w - 1.0]
    ys = np.r_[np.arange(0, h, 4.0), h - 1.0]
    return np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)


def _recalibrate(straight: np.ndarray, tracks: Tracks, images: ImageSet,
                 config: LensSettings) -> tuple[ProjectiveResult, CalibrationResult]:
    """The projective reconstruction and the self-calibration of the undistorted tracks ``straight``
    (n, m, 2) working px, with the run's seed (the projective stage's stream), method and
    critical-motion rule."""
    names = [images.names[k] for k in tracks.images]
    rec, sel = reconstruct(straight, task_rng(config.seed, "projective"), images.size, names)
    rec = ProjectiveResult.of(rec, sel)
    cal = calibrate_cameras(rec.cameras, images.size, method=config.method, seed=config.seed,
                            points=rec.points, critical_motion=config.critical_motion)
    log.info(f"straight rays: projective RMS {rec.reprojection_rms:.2f} px; K_self_calibration fx {cal.K[0, 0]:.1f} "
             f"fy {cal.K[1, 1]:.1f} pp ({cal.K[0, 2]:.1f}, {cal.K[1, 2]:.1f}) (working px)")
    return rec, cal


def _document(model: str, ba: BundleResult, selection: ModelSelection | None, outer: list | None,
              calibration: CalibrationResult, tracks: Tracks, images: ImageSet, config: LensSettings) -> dict:
    """The ``distortion`` entry of calibration.json: k1, k2 (normalised coordinates), their
    cluster-robust sigma, the model test's figures and the outer iterations."""
    sk = (float("nan"), float("nan"))
    if selection is not None:
        sk = selection.fits[model].sigma_k_robust
    elif model != "pinhole":  # a model asked for: sigma from the final adjustment at its optimum
        constrained = calibration.constrained
        try:
            f2 = CAMERA_MODELS[model][1]
            robust_q = intrinsics_covariances(ba, tracks.xy, refine_skew=bool(config.refine_skew) and not constrained,
                                              refine_k1=True, refine_k2=f2, square_pixels=constrained,
                                              fix_principal_point=constrained)[3]
            cov = k_block(robust_q, f2)
            sk = (float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1])))
        except (ValueError, IndexError, np.linalg.LinAlgError):
            pass
    doc = {"model": model, "k1": float(ba.k1), "k2": float(ba.k2),
           "sigma_k1": None if not np.isfinite(sk[0]) else float(sk[0]),
           "sigma_k2": None if not np.isfinite(sk[1]) else float(sk[1]),
           "test": selection.summary() if selection is not None else None,
           "outer_iterations": outer or [],
           "max_displacement_px": max_displacement(ba.K, ba.k1, ba.k2, images.size),
           "note": ("k on normalised coordinates: u_d = u (1 + k1 r^2 + k2 r^4); sigma_k is the cluster-robust "
                    "(by 3D point) sandwich standard deviation of the model test's least-squares fit, poses and "
                    "points marginalised")}
    return doc
