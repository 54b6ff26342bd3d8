"""Projective stage: all cameras in one projective, quasi-affine, "rounded" basis (seed §4.4).

Calls :func:`sfmcal.projective.projective_reconstruction` (initial pair, triangulation,
resection, projective bundle adjustment by Schur-complement Levenberg–Marquardt, quasi-affine +
rounded frame) on the tracks of :mod:`pipeline.tracks`, in WORKING-image pixels, with the robust
loss ``huber`` (inlier scale ``LOSS_SCALE_PX = 1.5`` px) and observations with a reprojection
error above ``OUTLIER_PX = 4`` px dropped and the adjustment rerun.

Subsampling (documented choice): the self-calibration needs well-conditioned cameras, not every
point, and the projective BA's cost grows with the points; so only the ``MAX_TRACKS = 2000``
longest tracks (ties: the order of the tracks) are used here — with a guard that every image
keeps at least ``MIN_PER_IMAGE = 60`` of its own longest tracks when it has them. All tracks
are triangulated again, metrically, in :mod:`pipeline.metric`.
"""

from __future__ import annotations

import numpy as np

from pipeline.log import get_logger
from sfmcal.errors import EXIT_TOO_LITTLE_DATA, SfmcalError
from sfmcal.projective import ProjectiveReconstruction, projective_reconstruction

log = get_logger("projective")

MAX_TRACKS = 2000
MIN_PER_IMAGE = 60
LOSS_SCALE_PX = 1.5
OUTLIER_PX = 4.0
MIN_REGISTERED = 3


def select_tracks(xy: np.ndarray, max_tracks: int = MAX_TRACKS, min_per_image: int = MIN_PER_IMAGE) -> np.ndarray:
    """Indices (k,) sorted of the tracks used: the ``max_tracks`` longest, plus each image's
    ``min_per_image`` longest. xy: (n, m, 2) with NaN where unseen."""
    vis = np.all(np.isfinite(xy), axis=-1)
    L = vis.sum(axis=0)
    order = np.argsort(-L, kind="stable")
    chosen = np.zeros(len(L), bool)
    chosen[order[:max_tracks]] = True
    for r in range(vis.shape[0]):  # a loop over images
        own = order[vis[r, order]][:min_per_image]
        chosen[own] = True
    return np.flatnonzero(chosen)


def reconstruct(xy: np.ndarray, rng: np.random.Generator) -> tuple[ProjectiveReconstruction, np.ndarray]:
    """Projective reconstruction of the selected tracks of ``xy`` (n, m, 2).

    Returns (reconstruction over the selected tracks, selected track indices (k,)).
    Raises SfmcalError (EXIT_TOO_LITTLE_DATA) when fewer than MIN_REGISTERED views register.
    """
    sel = select_tracks(xy)
    rec = projective_reconstruction(xy[:, sel], rng, loss="huber", loss_scale=LOSS_SCALE_PX,
                                    outlier_threshold=OUTLIER_PX)
    if rec.registered.sum() < MIN_REGISTERED:
        raise SfmcalError(
            f"only {int(rec.registered.sum())} views could be placed in one projective reconstruction (need "
            f"{MIN_REGISTERED}); take more overlapping photographs", EXIT_TOO_LITTLE_DATA)
    return rec, sel


def stage(ctx) -> None:
    """The ``projective`` stage: fills ``ctx.projective`` (ProjectiveReconstruction, with
    ``.selected`` the track indices it was built from); cached in ``cache/projective.*``."""
    fp = ctx.stage_fingerprint("projective", {"max": MAX_TRACKS, "min_img": MIN_PER_IMAGE,
                                              "loss": LOSS_SCALE_PX, "out": OUTLIER_PX,
                                              "seed": ctx.config.seed, "v": 5})
    hit = ctx.out.load_stage("projective", fp)
    if hit is not None:
        a, meta = hit
        rec = ProjectiveReconstruction(
            cameras=a["cameras"], points=a["points"], reprojection_rms=float(meta["rms"]),
            registered=a["registered"].astype(bool), triangulated=a["triangulated"].astype(bool),
            in_front=a["in_front"].astype(bool), quasi_affine=bool(meta["quasi_affine"]),
            initial_pair=tuple(meta["initial_pair"]), reprojection_rms_linear=float(meta["rms_linear"]),
            centres_ambiguous=bool(meta["ambiguous"]), inliers=a["inliers"].astype(bool))
        sel = a["selected"]
        ctx.cached.append("projective")
    else:
        rec, sel = reconstruct(ctx.tracks.xy, ctx.stage_rng("projective"))
        ctx.out.save_stage(
            "projective",
            {"cameras": rec.cameras, "points": rec.points, "registered": rec.registered,
             "triangulated": rec.triangulated, "in_front": rec.in_front, "inliers": rec.inliers,
             "selected": sel},
            {"rms": rec.reprojection_rms, "quasi_affine": bool(rec.quasi_affine),
             "initial_pair": [int(v) for v in rec.initial_pair], "rms_linear": rec.reprojection_rms_linear,
             "ambiguous": bool(rec.centres_ambiguous)},
            fingerprint=fp)
    rec.selected = sel
    ctx.projective = rec
    ctx.summary.update(projective_rms_px=float(rec.reprojection_rms), projective_tracks=int(len(sel)),
                       projective_registered=int(rec.registered.sum()), quasi_affine=bool(rec.quasi_affine))
    log.info(f"projective: {int(rec.registered.sum())} of {len(rec.registered)} views, {len(sel)} tracks, "
             f"RMS {rec.reprojection_rms:.2f} px (linear {rec.reprojection_rms_linear:.2f} px)"
             + ("" if rec.quasi_affine else "; the frame is not quasi-affine"))
