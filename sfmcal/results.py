"""The calibrators' result types, below both :mod:`sfmcal.calibrate` (the stratified calibration)
and :mod:`sfmcal.kruppa_direct` (the direct one), so that neither imports the other's module to
share them."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sfmcal.motion import MotionTolerances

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

    K: (3, 3) in pixels, ``K[2, 2] = 1``; plane_at_infinity: (3,) the ``a`` with plane
    ``(-a^T, 1)`` in the basis of the input cameras; candidates: every mutual intersection
    point found, best first; cameras: (n, 3, 4) metric ``K [R_i | t_i]`` in pixels (NaN rows
    for unregistered views); timings: seconds per phase; pairs: the (i, j) of every manifold
    used; motion_classes: the class of every pair; method: the intersection algorithm.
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
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.K_self_calibration is None:
            self.K_self_calibration = self.K.copy()
