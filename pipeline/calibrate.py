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

from pipeline.log import get_logger
from sfmcal.calibrate import Candidate, CalibrationResult, calibrate_cameras
from pipeline.errors import user_message
from sfmcal.errors import SfmcalError
from sfmcal.projective import reprojection_residuals

log = get_logger("calibrate")

#: the fields of :class:`CalibrationResult` kept in the stage cache's meta data (and read by later stages)
EXTRA_KEYS = ("rotation_axis_spread", "warning", "assumptions", "stratified_failure")


def describe_projective(rec, xy: np.ndarray, names: list[str], worst: int = 3) -> str:
    """What the projective stage gave the calibrator, for a failure's message: the views placed,
    the fit, the quasi-affinity, and the ``worst`` views by their reprojection RMS over their inlier
    observations (the least consistent, where to look first). xy: (n, m, 2) the tracks ``rec`` was
    built from; names: (n,) image names."""
    reg = np.asarray(rec.registered, bool)
    r = reprojection_residuals(np.nan_to_num(rec.cameras), np.nan_to_num(rec.points), xy)
    use = np.asarray(rec.inliers, bool) if rec.inliers is not None else np.all(np.isfinite(xy), axis=-1)
    with np.errstate(invalid="ignore"):
        per_view = np.sqrt(np.nanmean(np.where(use[..., None], r, np.nan) ** 2, axis=(1, 2)))
    order = [k for k in np.argsort(-np.nan_to_num(per_view, nan=-1.0)) if reg[k]][:worst]
    parts = [f"the projective stage placed {int(reg.sum())} of {len(reg)} views (RMS {rec.reprojection_rms:.2f} px"
             + (f", noise sigma {rec.sigma:.2f} px" if np.isfinite(getattr(rec, "sigma", np.nan)) else "")
             + ("" if rec.quasi_affine else ", NOT quasi-affine") + ")",
             "least consistent views: " + ", ".join(f"{names[k]} ({per_view[k]:.2f} px)" for k in order)]
    if getattr(rec, "unregistered", None):
        parts.append("not placed: " + ", ".join(names[k] for k in sorted(rec.unregistered)))
    return "; ".join(parts)


def _candidate_points(candidates) -> np.ndarray:
    """(c, d) the candidates' points for the cache: d = 3 (a plane at infinity, the modulus
    methods) or 5 (a Kruppa vector, ``--method kruppa-*``); (0, 3) when there are none."""
    if not candidates:
        return np.zeros((0, 3))
    return np.array([np.ravel(c.point) for c in candidates], float).reshape(len(candidates), -1)


def stage(ctx) -> None:
    """The ``calibrate`` stage: fills ``ctx.calibration`` (CalibrationResult, working pixels)."""
    rec = ctx.projective
    critical = getattr(ctx.config, "critical_motion", default_critical_motion())
    fp = ctx.stage_fingerprint("calibrate", {"method": ctx.config.method, "seed": ctx.config.seed,
                                             "critical": critical, "v": 3})
    hit = ctx.out.load_stage("calibrate", fp)
    if hit is not None:
        a, meta = hit
        cands = [Candidate(a["cand_points"][k], a["cand_K"][k], float(a["cand_goodness"][k]), ())
                 for k in range(len(a["cand_goodness"]))]
        res = CalibrationResult(a["K"], a["plane"], cands, a["cameras"], meta["timings"],
                                [tuple(p) for p in meta["pairs"]],
                                {tuple(int(v) for v in k.split("-")): c for k, c in meta["classes"].items()},
                                meta["method"], rec.points,
                                **{k: v for k, v in meta.get("extra", {}).items() if k in EXTRA_KEYS})
        ctx.cached.append("calibrate")
    else:
        try:
            res = calibrate_cameras(rec.cameras, ctx.images.size, method=ctx.config.method, seed=ctx.config.seed,
                                    points=rec.points, critical_motion=critical)
        except SfmcalError as err:
            names = [ctx.images.names[k] for k in ctx.tracks.images]
            xy = ctx.tracks.xy[:, getattr(rec, "selected", slice(None))]
            msg = f"{user_message(err)} [step: self-calibration; {describe_projective(rec, xy, names)}]"
            raise type(err)(msg) from err
        ctx.out.save_stage(
            "calibrate",
            {"K": res.K, "plane": np.asarray(res.plane_at_infinity, float), "cameras": res.cameras,
             "cand_points": _candidate_points(res.candidates),
             "cand_K": np.array([c.K for c in res.candidates], float).reshape(-1, 3, 3),
             "cand_goodness": np.array([c.goodness for c in res.candidates], float)},
            {"timings": {k: float(v) for k, v in res.timings.items()},
             "pairs": [[int(i), int(j)] for i, j in res.pairs],
             "classes": {f"{int(k[0])}-{int(k[1])}": str(v) for k, v in res.motion_classes.items()},
             "method": res.method,
             "extra": {k: getattr(res, k) for k in EXTRA_KEYS if getattr(res, k) not in (None, [])}},
            fingerprint=fp)
    ctx.calibration = res
    g = [c.goodness for c in res.candidates[:3]]
    ctx.summary.update(self_calibration_candidates=len(res.candidates), calibration_pairs=len(res.pairs))
    log.info(f"self-calibration ({res.method}): fx {res.K[0, 0]:.1f} fy {res.K[1, 1]:.1f} "
             f"pp ({res.K[0, 2]:.1f}, {res.K[1, 2]:.1f}) working px; {len(res.candidates)} candidates, "
             f"best goodness {', '.join(f'{v:.3g}' for v in g)}")
    if res.warning is not None:
        log.warning(res.warning)


def default_critical_motion() -> str:
    """The run's default ``critical_motion`` (:class:`pipeline.run.PipelineConfig`'s), for a context
    without a config field of that name (the library's own default is "fail")."""
    from pipeline.run import PipelineConfig

    return PipelineConfig.critical_motion
