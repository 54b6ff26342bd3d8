"""The summary :func:`pipeline.run.run_pipeline` returns, built at the end from the run's typed
products (:class:`pipeline.context.Context`); no stage writes into it.

Keys, each present once its stage has run: config; images, image_size, working_size, scale,
skipped (images); features_per_image; pair_selection, pairs_tried, pairs_matched, matches_total
(matching); two_view_pairs, homography_pairs, motion_classes (two_view); tracks, track_images,
tracks_inconsistent (tracks); projective_rms_px, projective_tracks, projective_registered,
quasi_affine (projective); self_calibration_candidates, calibration_pairs (calibrate); camera_model,
distortion {k1, k2}, registered_images, points, reprojection_error_px {mean, median, rms} (metric);
verified, failed_checks (the acceptance checks); exports, units (export); report; parallel (the
executor's record); timings {stage: seconds}; cached (stages reused from the cache).
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np

from pipeline.context import Context


def run_summary(ctx: Context) -> dict[str, Any]:
    """The summary of the module docstring from ``ctx``'s fields (JSON-serialisable values)."""
    s: dict[str, Any] = {"config": asdict(ctx.config)}
    if ctx.images is not None:
        ims = ctx.images
        s.update(images=list(ims.names), image_size=list(ims.original_size), working_size=list(ims.size),
                 scale=list(ims.scale), skipped=[{"name": n, "reason": r} for n, r in ims.skipped])
    if ctx.features is not None:
        s["features_per_image"] = [len(f) for f in ctx.features]
    if ctx.matches is not None:
        m = ctx.matches
        s.update(pair_selection=m.selection, pairs_tried=int(len(m.pairs)), pairs_matched=len(m.matches),
                 matches_total=int(sum(len(v) for v in m.matches.values())))
    if ctx.two_view is not None:
        tv = ctx.two_view
        s.update(two_view_pairs=len(tv.pairs), homography_pairs=tv.n_homography, motion_classes=tv.motion_classes)
    if ctx.tracks is not None:
        tr = ctx.tracks
        s.update(tracks=int(tr.xy.shape[1]), track_images=len(tr.images), tracks_inconsistent=tr.n_inconsistent)
    if ctx.projective is not None:
        p = ctx.projective
        s.update(projective_rms_px=float(p.reprojection_rms), projective_tracks=int(len(p.selected)),
                 projective_registered=int(p.registered.sum()), quasi_affine=bool(p.quasi_affine))
    if ctx.calibration is not None:
        s.update(self_calibration_candidates=len(ctx.calibration.candidates),
                 calibration_pairs=len(ctx.calibration.pairs))
    if ctx.metric is not None:
        mr, ba = ctx.metric.reconstruction, ctx.metric.ba
        err = ctx.metric.errors
        s.update(camera_model=ctx.metric.camera_model, distortion={"k1": ba.k1, "k2": ba.k2},
                 registered_images=int(mr.registered.sum()), points=int(mr.n_points),
                 reprojection_error_px={"mean": float(np.mean(err)), "median": float(np.median(err)),
                                        "rms": float(np.sqrt(np.mean(err**2)))})
    if ctx.checks is not None:
        s.update(verified=all(c["passed"] for c in ctx.checks),
                 failed_checks=[c["name"] for c in ctx.checks if not c["passed"]])
    if ctx.exports is not None:
        s.update(exports=dict(ctx.exports.files), units=ctx.exports.units["units"])
    if ctx.report is not None:
        s["report"] = ctx.report.name
    if ctx.parallel is not None:
        s["parallel"] = ctx.parallel
    s.update(timings=dict(ctx.timings), cached=list(ctx.cached))
    return s
