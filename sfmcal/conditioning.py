"""Conditioning the kappa coordinate of ``h3_`` (seed Appendix C.3, Fig. 31).

A-1 step 2 is ``h3_ = (kappa I - M)^-1 e`` (Eq. 40). By Cayley-Hamilton,
``(kappa I - M)^-1 ~ adj(kappa I - M) = kappa^2 I + kappa (M - tr(M) I) + (M^2 - tr(M) M + c2 I)``
with ``c2 = (tr(M)^2 - tr(M^2))/2``, so ``h3_`` runs along a conic of the image plane (the
cone ``F^S`` of App. C.3) as a *quadratic* in kappa, with no singularity at the eigenvalues of M.
Writing ``kappa = s cot(phi)``, ``phi`` in (0, pi),

    h3_(phi) ~ cos^2(phi) e + cos(phi) sin(phi) b / s + sin^2(phi) c / s^2,
    b = (M - tr(M) I) e,  c = (M^2 - tr(M) M + c2 I) e,

a closed loop that starts and ends at ``e`` (``kappa -> +-infinity``). This covers the whole of
R (the seed caps kappa at ``[-mu, mu]``; no cap is needed here).

Fig. 31's goal is a map from [0, 1] to kappa under which ``h3_`` is evenly spaced, with distances
measured "in approximate metric space" (directions ``K0^-1 h3_``, ``K0`` a rough calibration).
:class:`KappaConditioning` reaches that goal directly: it samples the loop densely, measures the
cumulative arc length of the unit directions (sign-free: ``h3_`` is projective), and inverts it
by linear interpolation — the same interpolation between guides the seed uses, with a dense
table instead of 50 guides refined by 10 000 random moves. :func:`condition_fig31` is the seed's
iterative algorithm itself, kept for comparison and tested to reach the same spacing.
"""

from __future__ import annotations

import numpy as np

from sfmcal.linalg import normalize
from sfmcal.parameterize import FundamentalSplit


def _projective_step(u: np.ndarray) -> np.ndarray:
    """Sign-free distances between consecutive unit vectors. (N, 3) -> (N-1,)"""
    d_plus = np.linalg.norm(u[1:] - u[:-1], axis=-1)
    d_minus = np.linalg.norm(u[1:] + u[:-1], axis=-1)
    return np.minimum(d_plus, d_minus)


class KappaConditioning:
    """The conditioned kappa coordinate of one fundamental matrix (App. C.3).

    Parameters
    ----------
    split: the :class:`~sfmcal.parameterize.FundamentalSplit` of F.
    K0: (3, 3) rough calibration that makes distances between ``h3_`` directions "metric"
        (default identity: image coordinates already normalised to about unit focal length).
    n_table: size of the dense table (the seed's guides; it used 50).

    ``phi(kappa01)`` maps conditioned kappa in [0, 1] to the homogeneous angle, ``h3(phi)`` gives
    unit ``h3_`` directions, ``raw_kappa(kappa01)`` the seed's kappa, and ``kappa01_of_raw`` the
    inverse map (used to locate a known scenario on the grid).
    """

    def __init__(self, split: FundamentalSplit, K0: np.ndarray | None = None, n_table: int = 1025):
        M, e = split.M, split.e
        trM = np.trace(M)
        c2 = 0.5 * (trM**2 - np.trace(M @ M))
        self.split = split
        self.scale = float(np.linalg.norm(M, 2))  # s in kappa = s cot(phi)
        self._e = e
        self._b = (M - trM * np.eye(3)) @ e / self.scale
        self._c = (M @ M - trM * M + c2 * np.eye(3)) @ e / self.scale**2
        self._K0inv = np.eye(3) if K0 is None else np.linalg.inv(np.asarray(K0, float))
        # dense table: phi on a uniform grid over (0, pi), arc length of K0^-1 h3_ directions
        phi = np.linspace(0.0, np.pi, 4 * n_table + 1)
        u = normalize(self.h3(phi) @ self._K0inv.T)
        s = np.concatenate([[0.0], np.cumsum(_projective_step(u))])
        s /= s[-1]
        self._table_t = np.linspace(0.0, 1.0, n_table)
        self._table_phi = np.interp(self._table_t, s, phi)
        self._table_phi[0], self._table_phi[-1] = 0.0, np.pi

    def h3(self, phi: np.ndarray) -> np.ndarray:
        """Unit ``h3_`` at homogeneous angle(s) phi (Eq. 40 in the form above). (...) -> (..., 3)"""
        phi = np.asarray(phi, float)[..., None]
        c, s = np.cos(phi), np.sin(phi)
        return normalize(c * c * self._e + c * s * self._b + s * s * self._c)

    def phi(self, kappa01: np.ndarray) -> np.ndarray:
        """Conditioned kappa in [0, 1] -> homogeneous angle in [0, pi]. (...) -> (...)"""
        return np.interp(np.asarray(kappa01, float), self._table_t, self._table_phi)

    def raw_kappa(self, kappa01: np.ndarray) -> np.ndarray:
        """Conditioned kappa -> the seed's kappa of Eq. 40 (for the scale of ``split.M``)."""
        with np.errstate(divide="ignore"):
            return self.scale / np.tan(self.phi(kappa01))

    def kappa01_of_raw(self, kappa_raw: np.ndarray) -> np.ndarray:
        """The seed's kappa -> conditioned kappa in [0, 1] (inverse of :meth:`raw_kappa`)."""
        phi = np.arctan2(self.scale, np.asarray(kappa_raw, float))
        return np.interp(phi, self._table_phi, self._table_t)

    def spacing(self, n: int = 50) -> np.ndarray:
        """Distances between the metric ``h3_`` directions of n evenly spaced kappa01 values. (n-1,)"""
        u = normalize(self.h3(self.phi(np.linspace(0, 1, n))) @ self._K0inv.T)
        return _projective_step(u)


def condition_fig31(f, a: float, b: float, n: int = 50, iterations: int = 10000, rng=None) -> np.ndarray:
    """The seed's conditioning algorithm (Fig. 31), as printed.

    Finds ``k_1 = a < k_2 < ... < k_n = b`` with ``||f(k_i) - f(k_{i+1})||`` about equal by
    repeatedly moving a random interior ``k_j`` a tenth of the way towards the neighbour whose
    image is farther. ``f`` maps (N,) -> (N, d) (vectorised; it is called once per iteration on
    three values). ``rng`` is a numpy Generator. Returns (n,) guides.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    k = a + (b - a) * np.arange(n) / (n - 1)  # step 1
    img = np.asarray(f(k), float)
    js = rng.integers(1, n - 1, size=iterations)  # step 2
    for j in js:
        d0 = np.linalg.norm(img[j] - img[j - 1])  # step 3
        d1 = np.linalg.norm(img[j] - img[j + 1])
        if d0 < d1:  # step 4
            k[j] = k[j] + (k[j + 1] - k[j]) / 10.0
        else:
            k[j] = k[j] + (k[j - 1] - k[j]) / 10.0
        img[j] = np.asarray(f(k[j : j + 1]), float)[0]
    return k
