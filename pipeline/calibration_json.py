"""``OUT/calibration.json``: the calibration a run found, written atomically through ``ctx.out``.

Keys (every K and pixel quantity for the ORIGINAL image size, the images as given)::

    K                    (3, 3) final, after the metric bundle adjustment
    K_self_calibration   (3, 3) the stratified self-calibration alone, before bundle adjustment
    K_std                1 sigma of K from the metric bundle adjustment's covariance
                         (:mod:`pipeline.uncertainty`): {fx, fy, cx, cy, skew, k1, k2} (None where held
                         or not in the model), sigma_px, dof, held, pp_over_f, covariance {order, matrix},
                         robust {the same sigmas from the cluster-robust (by 3D point) covariance}
    units                the units of the exported poses and points (:mod:`pipeline.scale`):
                         {units: "arbitrary" (COLMAP's normalisation: camera centres' 10-90 % box 10 units
                         across) or "metres" (--scale-distance), description, scale, origin, camera_extent,
                         median_point_depth}; {units: null, ...} until the export stage has run
    image_size           [width, height] of the original images
    working_size         [width, height] the features were found on
    method               the intersection algorithm (--method)
    plane_at_infinity    (3,) a with plane (-a^T, 1) in the projective basis of the cameras
    registered_images    names of the images with a pose
    n_images             number of registered images
    images_used          names of the images in the largest connected group (tracks)
    points               number of 3D points after bundle adjustment
    reprojection_error_px  {"mean", "median", "rms"} after bundle adjustment, original px
    radial_k1            k1 on normalised coordinates (0 for the pinhole model)
    camera_model         "pinhole", "radial" (k1) or "radial2" (k1, k2): --camera-model, or by auto the
                         simplest model a cluster-robust Wald test does not reject (:mod:`pipeline.distortion`)
    distortion           {model, k1, k2, sigma_k1, sigma_k2, test: the test's figures (per model SSR,
                         dof, sigma, k, robust sigma_k; each Wald statistic, threshold, rejected, and the likelihood
                         ratio beside it), outer_iterations: the
                         self-calibration redone on the undistorted tracks (one iteration)}
    pixel_aspect         {chosen: "square" (fx = fy held) or "free", fy_minus_fx_px (the free fit's), the
                         Wald test of fx = fy by point and by view (statistic, threshold, sigma_px,
                         clusters, rejects_square), K_free_working, rule} (:func:`sfmcal.metric.
                         pixel_aspect_test`); null on a critical motion (square pixels assumed)
    assumptions          what K was NOT calibrated but assumed: [] normally; on a critical motion
                         with --critical-motion constrain, ["zero skew", "square pixels",
                         "principal point at the image centre"] (only the focal length is measured)
    stratified_failure   why the full self-calibration failed (only when assumptions were made)
    rotation_axis_spread singular values of the rotation axes (second < 0.1: near-critical)
    warnings             what the user should know: near-critical motion, assumptions, BA capped
    bundle_adjustment    {"converged", "iterations"} of the metric bundle adjustment
    motion_classes       {class: pairs} from the two-view stage (pairs with a homography included)
    seconds              {stage: seconds} of this run (cached stages take ~0)
    cached               stages reused from the cache
    verified             every acceptance check passed (:mod:`pipeline.checks`); false only under
                         --accept-unverified (otherwise a failing result writes diagnosis.json instead)
    checks               [{name, value, limit, passed, what_to_do, detail}] the acceptance checks
    failed_checks        names of the checks that failed (only when not verified)
    seed, config         the run's settings
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np

from pipeline import checks as checks_mod
from pipeline.context import Context


def _list(a) -> list:
    return np.asarray(a, float).tolist()


def calibration_document(ctx: Context) -> dict:
    """The JSON-serialisable dict of the module docstring from a Context after the metric stage
    (its metric result, the acceptance checks and ``K_std`` if computed, the exports' units once
    exported, the two-view motion classes, the timings)."""
    m = ctx.metric
    rec = m.reconstruction
    cal = m.calibration
    err = m.errors
    reg_names = [n for n, r in zip(rec.image_names, rec.registered) if r]
    checks = ctx.checks
    verified = {} if checks is None else {
        "verified": all(c["passed"] for c in checks), "checks": checks,
        **({"failed_checks": [c["name"] for c in checks if not c["passed"]]}
           if not all(c["passed"] for c in checks) else {})}
    two_view = ctx.two_view
    return {
        "K": _list(rec.K),
        "K_self_calibration": _list(rec.K_self_calibration),
        "K_std": ctx.k_std,
        "units": (ctx.exports.units if ctx.exports is not None else None) or {
            "units": None, "description": "not exported yet: the export stage scales the reconstruction"},
        "image_size": [int(v) for v in ctx.images.original_size],
        "working_size": [int(v) for v in ctx.images.size],
        "method": ctx.config.method,
        "plane_at_infinity": _list(cal.plane_at_infinity),
        "registered_images": reg_names,
        "n_images": len(reg_names),
        "images_used": list(rec.image_names),
        "points": int(rec.n_points),
        "reprojection_error_px": {
            "mean": float(np.mean(err)) if len(err) else None,
            "median": float(np.median(err)) if len(err) else None,
            "rms": float(np.sqrt(np.mean(err**2))) if len(err) else None,
        },
        "radial_k1": float(rec.radial_k1),
        "camera_model": rec.camera_model,
        "distortion": m.distortion,
        "pixel_aspect": m.pixel_aspect,
        "noise": m.noise,
        "assumptions": list(cal.assumptions),
        **({"stratified_failure": cal.stratified_failure} if cal.stratified_failure is not None else {}),
        "rotation_axis_spread": cal.rotation_axis_spread,
        "warnings": ([cal.warning] if cal.warning is not None else [])
        + ([] if m.ba.converged else [(f"the metric bundle adjustment stopped after {m.ba.iterations} "
                                       "iterations without converging")])
        + checks_mod.warnings_of(checks),
        "bundle_adjustment": {"converged": bool(m.ba.converged), "iterations": int(m.ba.iterations)},
        **verified,
        "motion_classes": dict(two_view.motion_classes) if two_view is not None else {},
        "homography_pairs": two_view.n_homography if two_view is not None else 0,
        "seconds": {k: round(float(v), 3) for k, v in ctx.timings.items()},
        "cached": list(ctx.cached),
        "seed": int(ctx.config.seed),
        "config": asdict(ctx.config),
    }


def write_calibration_json(ctx: Context) -> Path:
    """Write ``calibration.json`` into the run's output folder (atomic, in its manifest)."""
    return ctx.out.write_json(ctx.out.calibration_json, calibration_document(ctx))
