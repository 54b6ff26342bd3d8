"""Calibrate stage: the seed's stratified self-calibration of the projective cameras.

Calls :func:`sfmcal.calibrate.calibrate_cameras` (pairwise modulus-constraint manifolds,
intersected by ``--method``, candidates ranked by the goodness of §7.7.1, then the linear
``omega*`` and the metric upgrade, §4.3) on the registered cameras of :mod:`pipeline.projective`,
with the WORKING image size and the run's seed. Its K is the pure self-calibration
(``K_self_calibration`` in calibration.json). A CalibrationError (exit 7) or DegenerateError
(exit 6) reaches the user — a guessed K is never substituted. The one exception is stated, not
silent: with ``--critical-motion constrain`` (the default), when the stratified calibration
fails and the views are confirmed to rotate about one axis (a critical motion), the focal length
is calibrated under the assumptions of :data:`sfmcal.constrained.ASSUMPTIONS`; the result
carries them (``assumptions`` and a warning in calibration.json, a WARNING in the log) and the
metric stage keeps them.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import user_message
from pipeline.images import ImageSet
from pipeline.layout import StageCache
from pipeline.log import get_logger
from pipeline.projective import ProjectiveResult
from pipeline.tracks import Tracks
from sfmcal.calibrate import CalibrationResult, calibrate_cameras
from sfmcal.errors import SfmcalError
from sfmcal.projective import ProjectiveReconstruction, reprojection_residuals

log = get_logger("calibrate")


def describe_projective(rec: ProjectiveReconstruction, xy: np.ndarray, names: list[str], worst: int = 3) -> str:
    """What the projective stage gave the calibrator, for a failure's message: the views placed,
    the fit, the quasi-affinity, and the ``worst`` views by their reprojection RMS over their inlier
    observations (the least consistent, where to look first). xy: (n, m, 2) the tracks ``rec`` was
    built from; names: (n,) image names."""
    reg = np.asarray(rec.registered, bool)
    r = reprojection_residuals(np.nan_to_num(rec.cameras), np.nan_to_num(rec.points), xy)
    use = np.asarray(rec.inliers, bool) if rec.inliers is not None else np.all(np.isfinite(xy), axis=-1)
    # the RMS over each view's inlier observations, NaN for a view with none (an unregistered one)
    # without numpy's "Mean of empty slice" warning on the user's terminal
    ok = use[..., None] & np.isfinite(r)
    count = ok.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        per_view = np.sqrt((np.where(ok, r, 0.0) ** 2).sum(axis=(1, 2)) / np.where(count > 0, count, np.nan))
    order = [k for k in np.argsort(-np.nan_to_num(per_view, nan=-1.0)) if reg[k]][:worst]
    parts = [f"the projective stage placed {int(reg.sum())} of {len(reg)} views (RMS {rec.reprojection_rms:.2f} px"
             + (f", noise sigma {rec.sigma:.2f} px" if np.isfinite(rec.sigma) else "")
             + ("" if rec.quasi_affine else ", NOT quasi-affine") + ")",
             "least consistent views: " + ", ".join(f"{names[k]} ({per_view[k]:.2f} px)" for k in order)]
    if rec.unregistered:
        parts.append("not placed: " + ", ".join(names[k] for k in sorted(rec.unregistered)))
    return "; ".join(parts)


def self_calibrate(projective: ProjectiveResult, tracks: Tracks, images: ImageSet, method: str, seed: int,
                   critical_motion: str, cache: StageCache) -> CalibrationResult:
    """The calibrate stage: :func:`sfmcal.calibrate.calibrate_cameras` of the projective cameras
    (n, 3, 4) and points (4, k), working pixels, ``method``, ``seed``, ``critical_motion`` (from
    ``cache`` when it holds the result). A failure's message names the step and the views to look at
    first (:func:`describe_projective`)."""
    rec = projective

    def compute() -> CalibrationResult:
        try:
            return calibrate_cameras(rec.cameras, images.size, method=method, seed=seed,
                                     points=rec.points, critical_motion=critical_motion)
        except SfmcalError as err:
            names = [images.names[k] for k in tracks.images]
            xy = tracks.xy[:, rec.selected]
            msg = f"{user_message(err)} [step: self-calibration; {describe_projective(rec, xy, names)}]"
            raise type(err)(msg) from err

    res = cache.fetch(compute)
    g = [c.goodness for c in res.candidates[:3]]
    log.info(f"self-calibration ({res.method}): fx {res.K[0, 0]:.1f} fy {res.K[1, 1]:.1f} "
             f"pp ({res.K[0, 2]:.1f}, {res.K[1, 2]:.1f}) working px; {len(res.candidates)} candidates, "
             f"best goodness {', '.join(f'{v:.3g}' for v in g)}")
    if res.warning is not None:
        log.warning(res.warning)
    return res
