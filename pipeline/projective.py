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

from dataclasses import dataclass, field, fields

import numpy as np

from pipeline.images import ImageSet
from pipeline.layout import StageCache
from pipeline.log import get_logger
from pipeline.tracks import Tracks
from pipeline.two_view import F_THRESHOLD_PX
from sfmcal.errors import NotEnoughDataError
from sfmcal.incremental import MAX_TRACKS, MIN_PER_IMAGE, incremental_projective_reconstruction, select_tracks
from sfmcal.projective import ProjectiveReconstruction
from sfmcal.tasks import may_speculate

log = get_logger("projective")

MIN_REGISTERED = 3

__all__ = ["F_THRESHOLD_PX", "MAX_TRACKS", "MIN_PER_IMAGE", "MIN_REGISTERED", "ProjectiveResult",
           "reconstruct", "reconstruct_projective", "select_tracks"]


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
    rec = incremental_projective_reconstruction(xy[:, sel], image_size, rng, initial_threshold=F_THRESHOLD_PX,
                                                speculate=may_speculate())
    if rec.registered.sum() < MIN_REGISTERED:
        raise NotEnoughDataError(
            f"only {int(rec.registered.sum())} views could be placed in one projective reconstruction (need "
            f"{MIN_REGISTERED}); {_describe_unregistered(rec, names)}; take more overlapping photographs")
    if rec.unregistered:
        log.warning(f"{len(rec.unregistered)} of {len(rec.registered)} views could not be placed and are not used: "
                    f"{_describe_unregistered(rec, names)}")
    return rec, sel


@dataclass
class ProjectiveResult(ProjectiveReconstruction):
    """The projective stage's product: the :class:`~sfmcal.projective.ProjectiveReconstruction` of
    the selected tracks (its fields: cameras (n, 3, 4), points (4, k), inliers (n, k), ...) and
    selected: (k,) int64, the indices of those tracks among the stage's input tracks (m,)."""

    selected: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), kw_only=True)

    @classmethod
    def of(cls, rec: ProjectiveReconstruction, selected: np.ndarray) -> ProjectiveResult:
        """``rec`` (its every field) with the selected track indices (k,)."""
        return cls(**{f.name: getattr(rec, f.name) for f in fields(rec)}, selected=np.asarray(selected))


def reconstruct_projective(tracks: Tracks, images: ImageSet, cache: StageCache,
                              rng: np.random.Generator) -> ProjectiveResult:
    """The projective stage: :func:`reconstruct` of ``tracks.xy`` (from ``cache`` when it holds it),
    with ``rng`` (working pixels; images: for the size and the names)."""
    def compute() -> ProjectiveResult:
        rec, sel = reconstruct(tracks.xy, rng, images.size, [images.names[k] for k in tracks.images])
        return ProjectiveResult.of(rec, sel)

    rec = cache.fetch(compute)
    log.info(f"projective: {int(rec.registered.sum())} of {len(rec.registered)} views, {len(rec.selected)} tracks, "
             f"RMS {rec.reprojection_rms:.2f} px (grown under a guessed camera: {rec.reprojection_rms_linear:.2f} px; "
             f"noise sigma {rec.sigma:.2f} px)"
             + ("" if rec.quasi_affine else "; the frame is not quasi-affine"))
    return rec
