"""Projective stage: all cameras in one projective, quasi-affine, "rounded" basis (seed §4.4).

Calls :func:`sfmcal.incremental.incremental_projective_reconstruction` on the tracks of
:mod:`pipeline.tracks`, in WORKING-image pixels: the reconstruction is grown view by view with
cheirality at every step under a guessed camera, then released into one projective basis by the
projective bundle adjustment (all 11 dof per camera), its inliers decided by its own residuals;
the least inlier bound is the two-view stage's F threshold (``F_THRESHOLD_PX``), under which
the tracks were verified. Views that cannot be placed are named in the log with the reason.

Subsampling (documented choice): the self-calibration needs well-conditioned cameras, not every
point, and the projective BA's cost grows with the points; so only the ``MAX_TRACKS = 2000``
longest tracks (ties: the order of the tracks) are used here — with a guard that every image
keeps at least ``MIN_PER_IMAGE = 60`` of its own longest tracks when it has them
(:func:`sfmcal.incremental.select_tracks`). All tracks are triangulated again, metrically, in
:mod:`pipeline.metric`.
"""

from __future__ import annotations

import numpy as np

from pipeline.log import get_logger
from pipeline.two_view import F_THRESHOLD_PX
from sfmcal.errors import NotEnoughDataError
from sfmcal.incremental import MAX_TRACKS, MIN_PER_IMAGE, incremental_projective_reconstruction, select_tracks
from sfmcal.projective import ProjectiveReconstruction

log = get_logger("projective")

MIN_REGISTERED = 3

__all__ = ["MAX_TRACKS", "MIN_PER_IMAGE", "MIN_REGISTERED", "reconstruct", "select_tracks", "stage"]


def _describe_unregistered(rec: ProjectiveReconstruction, names: list[str] | None) -> str:
    """One clause per view left out: its name and why (``rec.unregistered``)."""
    def name(k):
        return names[k] if names is not None else f"view {k}"
    return "; ".join(f"{name(k)}: {why}" for k, why in sorted(rec.unregistered.items()))


def reconstruct(xy: np.ndarray, rng: np.random.Generator, image_size,
                names: list[str] | None = None) -> tuple[ProjectiveReconstruction, np.ndarray]:
    """Projective reconstruction of the selected tracks of ``xy`` (n, m, 2); image_size (w, h).

    Returns (reconstruction over the selected tracks, selected track indices (k,)).
    Raises SfmcalError (EXIT_TOO_LITTLE_DATA) when fewer than MIN_REGISTERED views register,
    naming the views left out and why.
    """
    sel = select_tracks(xy)
    rec = incremental_projective_reconstruction(xy[:, sel], image_size, rng, initial_threshold=F_THRESHOLD_PX)
    if rec.registered.sum() < MIN_REGISTERED:
        raise NotEnoughDataError(
            f"only {int(rec.registered.sum())} views could be placed in one projective reconstruction (need "
            f"{MIN_REGISTERED}); {_describe_unregistered(rec, names)}; take more overlapping photographs")
    if rec.unregistered:
        log.warning(f"{len(rec.unregistered)} of {len(rec.registered)} views could not be placed and are not used: "
                    f"{_describe_unregistered(rec, names)}")
    return rec, sel


def stage(ctx) -> None:
    """The ``projective`` stage: fills ``ctx.projective`` (ProjectiveReconstruction, with
    ``.selected`` the track indices it was built from); cached in ``cache/projective.*``."""
    fp = ctx.stage_fingerprint("projective", {"max": MAX_TRACKS, "min_img": MIN_PER_IMAGE,
                                              "threshold": F_THRESHOLD_PX, "seed": ctx.config.seed,
                                              "v": 6})
    hit = ctx.out.load_stage("projective", fp)
    if hit is not None:
        a, meta = hit
        rec = ProjectiveReconstruction(
            cameras=a["cameras"], points=a["points"], reprojection_rms=float(meta["rms"]),
            registered=a["registered"].astype(bool), triangulated=a["triangulated"].astype(bool),
            in_front=a["in_front"].astype(bool), quasi_affine=bool(meta["quasi_affine"]),
            initial_pair=tuple(meta["initial_pair"]), reprojection_rms_linear=float(meta["rms_linear"]),
            centres_ambiguous=bool(meta["ambiguous"]), inliers=a["inliers"].astype(bool),
            unregistered={int(k): v for k, v in meta.get("unregistered", {}).items()},
            sigma=float(meta.get("sigma", "nan")), bootstrap_focal=float(meta.get("bootstrap_focal", "nan")))
        sel = a["selected"]
        ctx.cached.append("projective")
    else:
        names = [ctx.images.names[k] for k in ctx.tracks.images]
        rec, sel = reconstruct(ctx.tracks.xy, ctx.stage_rng("projective"), ctx.images.size, names)
        ctx.out.save_stage(
            "projective",
            {"cameras": rec.cameras, "points": rec.points, "registered": rec.registered,
             "triangulated": rec.triangulated, "in_front": rec.in_front, "inliers": rec.inliers,
             "selected": sel},
            {"rms": rec.reprojection_rms, "quasi_affine": bool(rec.quasi_affine),
             "initial_pair": [int(v) for v in rec.initial_pair], "rms_linear": rec.reprojection_rms_linear,
             "ambiguous": bool(rec.centres_ambiguous),
             "unregistered": {str(k): v for k, v in rec.unregistered.items()}, "sigma": float(rec.sigma),
             "bootstrap_focal": float(rec.bootstrap_focal)},
            fingerprint=fp)
    rec.selected = sel
    ctx.projective = rec
    ctx.summary.update(projective_rms_px=float(rec.reprojection_rms), projective_tracks=int(len(sel)),
                       projective_registered=int(rec.registered.sum()), quasi_affine=bool(rec.quasi_affine))
    log.info(f"projective: {int(rec.registered.sum())} of {len(rec.registered)} views, {len(sel)} tracks, "
             f"RMS {rec.reprojection_rms:.2f} px (grown under a guessed camera: {rec.reprojection_rms_linear:.2f} px; "
             f"noise sigma {rec.sigma:.2f} px)"
             + ("" if rec.quasi_affine else "; the frame is not quasi-affine"))
