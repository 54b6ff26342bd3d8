"""The calibrators' result types, below both :mod:`sfmcal.calibrate` (the stratified calibration)
and :mod:`sfmcal.kruppa_direct` (the direct one), so that neither imports the other's module to
share them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from sfmcal.motion import MotionTolerances

if TYPE_CHECKING:  # annotations only: both modules sit above this one
    from sfmcal.bundle import BundleResult
    from sfmcal.projective import ProjectiveReconstruction

#: a pair is given a special manifold (turntable) or set aside (pure translation, transfocal) only
#: when it is special to this precision; a merely close-to-special pair keeps its general
#: manifold, which still passes through the truth of its own F (the loose
#: ``ESTIMATED_TOLERANCES`` are for reporting motions, not for choosing manifolds)
CALIBRATION_MOTION_TOLERANCES = MotionTolerances(identity=1e-6, translation=1e-6, transfocal=1e-6, turntable=1e-6)


@dataclass(frozen=True)
class Candidate:
    """A mutual intersection point: ``point`` (3,) in a-space, its ``K`` (3, 3) in pixels (NaN if
    none), ``goodness`` (lower is better), and the manifolds (pair indices) it came from."""

    point: np.ndarray
    K: np.ndarray
    goodness: float
    manifolds: tuple


@dataclass
class CalibrationResult:
    """What the calibrator found.

    K: (3, 3) in pixels, ``K[2, 2] = 1`` (after the metric bundle adjustment of
    :func:`sfmcal.calibrate.calibrate_tracks`, if one ran); plane_at_infinity: (3,) the ``a`` with
    plane ``(-a^T, 1)`` in the basis of the input cameras (NaN if unknown); candidates: every
    mutual intersection point found, best first; cameras: (n, 3, 4) metric ``K [R_i | t_i]`` in
    pixels (NaN rows for unregistered views); timings: {phase: seconds}; pairs: the (i, j) of
    every manifold used; motion_classes: {(i, j): class} of every pair; method: the intersection
    algorithm (``"<method>+constrained"`` for a constrained fit); points: (4, m) projective points
    of the basis, or None; K_self_calibration: (3, 3) K from the manifolds alone (a copy of K
    when not given).

    What the calibration noticed (all optional; JSON-able except the last three):

    rotation_axis_spread: the 3 singular values, descending, of the rotation axes of the metric
        cameras (:func:`sfmcal.stratified.rotation_axis_spread`); the second is near 0 when the
        views rotate about one axis (a critical motion); None when not measured.
    warning: one line the user should read (a critical or near-critical motion), or None.
    assumptions: what was assumed rather than calibrated (:data:`sfmcal.constrained.ASSUMPTIONS`)
        when the focal length was calibrated alone on a critical motion; empty otherwise
        (:attr:`constrained`).
    stratified_failure: why the stratified K was not used for a constrained result, or None.
    bundle_adjustment_skipped: why no metric bundle adjustment ran although one was asked for, or None.
    projective: the :class:`~sfmcal.projective.ProjectiveReconstruction` of the selected tracks
        made by :func:`sfmcal.calibrate.calibrate_tracks` (``.reprojection_rms``, ``.sigma``), or None.
    selected: (m_sel,) int indices of the tracks that reconstruction used, or None.
    metric_bundle: the :class:`~sfmcal.bundle.BundleResult` of the metric bundle adjustment of
        :func:`sfmcal.calibrate.calibrate_tracks` (``.points`` (m, 3), ``.rms_before``,
        ``.rms_after`` in px, ``.inliers`` (n, m)), or None.
    """

    K: np.ndarray
    plane_at_infinity: np.ndarray
    candidates: list
    cameras: np.ndarray
    timings: dict
    pairs: list
    motion_classes: dict
    method: str
    points: np.ndarray | None = None
    K_self_calibration: np.ndarray | None = None
    rotation_axis_spread: list[float] | None = None
    warning: str | None = None
    assumptions: list[str] = field(default_factory=list)
    stratified_failure: str | None = None
    bundle_adjustment_skipped: str | None = None
    projective: ProjectiveReconstruction | None = None
    selected: np.ndarray | None = None
    metric_bundle: BundleResult | None = None

    def __post_init__(self):
        if self.K_self_calibration is None:
            self.K_self_calibration = self.K.copy()

    @property
    def constrained(self) -> bool:
        """True for a constrained fit on a critical motion (:attr:`assumptions` is not empty): the
        metric bundle adjustment then keeps the assumptions."""
        return bool(self.assumptions)
