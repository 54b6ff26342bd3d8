"""Classifying a pairwise camera motion (seed §6.1, §6.4, Table 1, Table 2, Theorem 1).

Theorem 1: for two views of one camera (theta not a multiple of pi), exactly one holds —

====================  =============================================  ==================
class                 test (Table 2)                                 needs
====================  =============================================  ==================
"no motion"           the homography between the views is I          H
"unifocal"            a homography exists and is not I               H
"pure translation"    F is antisymmetric: ``F^S = 0``                F
"transfocal"          ``F^S != 0`` and ``F^S e = 0``                 F
"turntable"           ``F^S e != 0`` and ``det F^S = 0``              F
"general"             ``det F^S != 0``                               F
====================  =============================================  ==================

with ``F^S = (F + F^T)/2`` and ``e^T F = 0``. The tests are scale-free ratios here:

* ``translation_ratio = ||F^S||_F / ||F||_F``                         (0 for pure translation)
* ``transfocal_ratio = ||F^S e|| / ||F^S||_2`` with ``||e|| = 1``      (0 for transfocal)
* ``turntable_ratio  = min|eig F^S| / max|eig F^S|``                  (0 for turntable)
* ``identity_distance = ||H/h - I||_F / sqrt(3)`` with h the real cube root of det H (0 for no motion)

Symmetry of F is preserved by a common change of image coordinates (``T^-T F T^-1``), so the
classes do not depend on the coordinates, but the ratios' numbers do; pass ``image_size`` to
measure them in normalised coordinates (centre at the origin, half the longer side = 1), as the
thresholds assume. Exact (noiseless) matrices use :data:`EXACT_TOLERANCES`; matrices estimated
from noisy matches need the larger :data:`ESTIMATED_TOLERANCES` (measured in
``docs/MOTION_CLASSES.md``; a motion close to a special class is then reported as that class,
which is what a calibrator must know: its manifold is numerically the special one).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfmcal.linalg import left_null_vector

CLASSES = ("no motion", "pure translation", "unifocal", "turntable", "transfocal", "general")


@dataclass(frozen=True)
class MotionTolerances:
    """Thresholds on the ratios of the module docstring (below the threshold = zero)."""

    identity: float
    translation: float
    transfocal: float
    turntable: float


#: For matrices computed from exact cameras (double precision).
EXACT_TOLERANCES = MotionTolerances(identity=1e-9, translation=1e-9, transfocal=1e-9, turntable=1e-9)
#: For matrices estimated from matches with about 1 px of noise (see docs/MOTION_CLASSES.md).
ESTIMATED_TOLERANCES = MotionTolerances(identity=5e-3, translation=0.025, transfocal=0.08, turntable=0.03)


def normalising_transform(image_size) -> np.ndarray:
    """T taking pixels to coordinates with the image centre at 0 and half the longer side 1. (3, 3)"""
    w, h = (float(v) for v in image_size)
    s = 2.0 / max(w, h)
    return np.array([[s, 0.0, -s * (w - 1) / 2.0], [0.0, s, -s * (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def motion_ratios(F: np.ndarray | None = None, H: np.ndarray | None = None, image_size=None) -> dict:
    """The scale-free test quantities of Table 2 for F (3, 3) or H (3, 3). Returns a dict of floats."""
    T = None if image_size is None else normalising_transform(image_size)
    if H is not None:
        H = np.asarray(H, float)
        if T is not None:
            H = T @ H @ np.linalg.inv(T)
        d = np.linalg.det(H)
        if not np.isfinite(d) or abs(d) < 1e-300:
            raise ValueError("H must be an invertible 3x3 homography")
        Hn = H / np.cbrt(d)
        return {"identity_distance": float(np.linalg.norm(Hn - np.eye(3)) / np.sqrt(3.0))}
    F = np.asarray(F, float)
    if T is not None:
        Ti = np.linalg.inv(T)
        F = Ti.T @ F @ Ti
    F = F / np.linalg.norm(F)
    FS = 0.5 * (F + F.T)
    e = left_null_vector(F)
    ev = np.abs(np.linalg.eigvalsh(FS))
    nFS = float(ev.max())
    return {
        "translation_ratio": float(np.linalg.norm(FS)),
        "transfocal_ratio": float(np.linalg.norm(FS @ e) / nFS) if nFS > 0 else 0.0,
        "turntable_ratio": float(ev.min() / nFS) if nFS > 0 else 0.0,
    }


def classify_motion(F: np.ndarray | None = None, H: np.ndarray | None = None, *,
                    image_size=None, tolerances: MotionTolerances | None = None) -> str:
    """The motion class of Theorem 1 from a fundamental matrix F or a homography H (one of them).

    F: (3, 3) with ``x_B^T F x_A = 0``; H: (3, 3) mapping view A to view B (when the views are
    related by a homography, F does not exist: Lemma 1). ``image_size = (w, h)`` measures the
    tests in normalised image coordinates. ``tolerances``: default :data:`EXACT_TOLERANCES`;
    use :data:`ESTIMATED_TOLERANCES` for matrices estimated from noisy matches.
    Returns one of ``"no motion"``, ``"pure translation"``, ``"unifocal"``, ``"turntable"``,
    ``"transfocal"``, ``"general"``.
    """
    if (F is None) == (H is None):
        raise ValueError("classify_motion takes exactly one of F or H")
    tol = EXACT_TOLERANCES if tolerances is None else tolerances
    r = motion_ratios(F=F, H=H, image_size=image_size)
    if H is not None:  # Theorem 1 (i)-(ii)
        return "no motion" if r["identity_distance"] < tol.identity else "unifocal"
    if r["translation_ratio"] < tol.translation:  # (iii)
        return "pure translation"
    if r["transfocal_ratio"] < tol.transfocal:  # (iv)
        return "transfocal"
    if r["turntable_ratio"] < tol.turntable:  # (v)
        return "turntable"
    return "general"  # (vi)
