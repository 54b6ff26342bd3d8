"""Screw-transform manifolds (seed §4.1, §4.4, §6.2-6.3).

* The **modulus-constraint manifold** ``Psi_F : (kappa, theta) -> a`` (§4.4): for a pair of
  projective cameras ``P_i, P_j`` of one reconstruction, ``F_ij`` is computed from the cameras
  themselves (so all pairwise manifolds live in one a-space; NOTES.md), Algorithm B-1 gives
  ``H^inf_ij`` and Algorithm D gives ``a``. The true plane at infinity ``(-a^T, 1)`` of the
  basis lies on every pair's manifold.
* The **Kruppa-constraint manifold** ``Omega_F : (kappa, theta, gamma) -> R^5`` (§4.1): from F
  alone, Algorithm A-1 gives ``H = K R``; RQ gives K, and ``K/||K||_F`` is mapped to its first
  five upper-triangular entries ``(K11, K12, K13, K22, K23)``. The true K lies on every F's manifold.

Turntable (A-2/B-2) and transfocal (A-3/B-3) variants have the same interface with their own
parameters (see :attr:`ModulusManifold.param_names`). Kappa is the conditioned coordinate of
App. C.3 in [0, 1] (:class:`~sfmcal.conditioning.KappaConditioning`); theta is in radians;
``Psi(kappa, theta) = Psi(kappa, -theta)`` so theta in [0, pi] covers a modulus manifold.
Evaluation is vectorised: pass whole grids (numpy broadcasting), get ``(..., 3)`` or ``(..., 5)``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from sfmcal.conditioning import KappaConditioning
from sfmcal.errors import check_array
from sfmcal.linalg import fundamental_from_cameras, upper_cholesky
from sfmcal.parameterize import (
    FundamentalSplit,
    a1_kappa_part,
    algorithm_a1,
    algorithm_a2,
    algorithm_a3,
    algorithm_b1,
    algorithm_b2,
    algorithm_b3,
    algorithm_d,
    turntable_basis,
)

MOTIONS = ("general", "turntable", "transfocal")
_MODULUS_PARAMS = {"general": ("kappa", "theta"), "turntable": ("kappa", "theta"),
                   "transfocal": ("kappa1", "kappa2", "theta")}
_KRUPPA_PARAMS = {"general": ("kappa", "theta", "gamma"), "turntable": ("kappa", "theta", "gamma_p"),
                  "transfocal": ("kappa1", "kappa2", "theta", "gamma_p")}


def _check_motion(motion: str) -> None:
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {MOTIONS}, not {motion!r}")


def cell_centres(n: int, lo: float = 0.0, hi: float = 1.0) -> np.ndarray:
    """n cell-centred samples of [lo, hi] (the ends of kappa and theta are singular). (n,)"""
    return lo + (hi - lo) * (np.arange(n) + 0.5) / n


class _ScrewManifold:
    def __init__(self, F: np.ndarray, motion: str, K0: np.ndarray | None):
        _check_motion(motion)
        self.motion = motion
        self.split = FundamentalSplit.of(F)
        self.conditioning = KappaConditioning(self.split, K0) if motion == "general" else None
        self._turntable = turntable_basis(self.split) if motion == "turntable" else None

    def _a1_part(self, kappa01):
        return a1_kappa_part(self.split, self.conditioning.h3(self.conditioning.phi(kappa01)))


class ModulusManifold(_ScrewManifold):
    """``Psi_F`` of the pair of projective cameras ``(P_i, P_j)`` (§4.4; §6.2-6.3 for other motions).

    P_i, P_j: (3, 4) cameras of one projective basis (any basis whose plane at infinity does not
    pass through the basis origin; ``P_i = [I | 0]`` uses Algorithm D step 1).
    motion: "general" (B-1), "turntable" (B-2) or "transfocal" (B-3).
    K0: (3, 3) rough calibration for the kappa conditioning (default identity).

    Call with the parameters of ``param_names`` (broadcasting arrays) -> ``(..., 3)`` points a.
    """

    def __init__(self, P_i, P_j, motion: str = "general", K0=None):
        self.P_i = np.asarray(P_i, float)
        self.P_j = np.asarray(P_j, float)
        super().__init__(fundamental_from_cameras(self.P_i, self.P_j), motion, K0)
        self.param_names = _MODULUS_PARAMS[motion]

    def hinf(self, *params, normalise_det: bool = True) -> np.ndarray:
        """``H^inf_ij`` (det 1, or unscaled) at the parameters: B-1, B-2 or B-3. (..., 3, 3)"""
        if self.motion == "general":
            kappa01, theta = params
            return algorithm_b1(self.split, self._a1_part(kappa01), theta, normalise_det)
        if self.motion == "turntable":
            kappa, theta = params
            return algorithm_b2(self.split, self._turntable, kappa, theta)
        kappa1, kappa2, theta = params
        return algorithm_b3(self.split, kappa1, kappa2, theta)

    def __call__(self, *params) -> np.ndarray:
        """Points ``a = Psi_F(params)`` in a-space. (..., 3), NaN where undefined."""
        # Algorithm D is blind to the scale of H^inf (sigma, phi absorb it)
        return algorithm_d(self.hinf(*params, normalise_det=False), self.P_i, self.P_j)

    def grid(self, n_kappa: int = 50, n_theta: int = 50) -> np.ndarray:
        """The seed's §5.1 grid over cell-centred kappa in [0,1], theta in [0, pi]. (n_kappa, n_theta, 3)

        Only for 2-parameter motions (general, turntable)."""
        if len(self.param_names) != 2:
            raise ValueError("grid() is for 2-parameter manifolds; call the manifold directly")
        return self(cell_centres(n_kappa)[:, None], cell_centres(n_theta, 0.0, np.pi)[None, :])


class KruppaManifold(_ScrewManifold):
    """``Omega_F`` of one fundamental matrix (§4.1; §6.2-6.3 for other motions).

    F: (3, 3) with ``x_B^T F x_A = 0``; motion: "general" (A-1), "turntable" (A-2) or
    "transfocal" (A-3); K0: (3, 3) rough calibration for the kappa conditioning.

    Call with the parameters of ``param_names`` -> ``(..., 5)``: the first five entries
    ``(K11, K12, K13, K22, K23)`` of ``K / ||K||_F``.
    """

    def __init__(self, F, motion: str = "general", K0=None):
        super().__init__(F, motion, K0)
        self.param_names = _KRUPPA_PARAMS[motion]

    def kr(self, *params) -> np.ndarray:
        """``H = K R`` of the scenario at the parameters (A-1, A-2 or A-3). (..., 3, 3)"""
        if self.motion == "general":
            kappa01, theta, gamma = params
            return algorithm_a1(self.split, self._a1_part(kappa01), theta, gamma)
        if self.motion == "turntable":
            return algorithm_a2(self.split, self._turntable, *params)
        return algorithm_a3(self.split, *params)

    def calibration(self, *params) -> np.ndarray:
        """K (``K[2,2] = 1``) at the parameters. (..., 3, 3); NaN where undefined."""
        H = self.kr(*params)
        # RQ (step 8) needs only K here: K K^T = H H^T (upper Cholesky); NaN propagates
        K = upper_cholesky(np.einsum("...ik,...jk->...ij", H, H))
        with np.errstate(invalid="ignore", divide="ignore"):
            return K / K[..., 2:3, 2:3]

    def __call__(self, *params) -> np.ndarray:
        """Points of the manifold in R^5. (..., 5)"""
        return kruppa_vector(self.calibration(*params))


def kruppa_vector(K: np.ndarray) -> np.ndarray:
    """``K / ||K||_F`` as the 5-vector ``(K11, K12, K13, K22, K23)`` of §4.1. (..., 3, 3) -> (..., 5)"""
    Kn = K / np.linalg.norm(K, axis=(-2, -1), keepdims=True)
    return np.stack([Kn[..., 0, 0], Kn[..., 0, 1], Kn[..., 0, 2], Kn[..., 1, 1], Kn[..., 1, 2]], -1)


def calibration_from_kruppa_vector(v: np.ndarray) -> np.ndarray:
    """Inverse of :func:`kruppa_vector`: ``K33 = sqrt(1 - |v|^2)``, then ``K[2,2] = 1``. (..., 5) -> (..., 3, 3)"""
    v = np.asarray(v, float)
    k33 = np.sqrt(np.clip(1.0 - np.sum(v**2, axis=-1), 0.0, None))
    z = np.zeros_like(k33)
    K = np.stack([np.stack([v[..., 0], v[..., 1], v[..., 2]], -1),
                  np.stack([z, v[..., 3], v[..., 4]], -1),
                  np.stack([z, z, k33], -1)], -2)
    with np.errstate(divide="ignore", invalid="ignore"):
        return K / k33[..., None, None]


# ------------------------------------------------------------------ the public functions
@lru_cache(maxsize=64)
def _modulus_cached(key_i: bytes, key_j: bytes) -> ModulusManifold:
    P_i = np.frombuffer(key_i, dtype=float).reshape(3, 4)
    P_j = np.frombuffer(key_j, dtype=float).reshape(3, 4)
    return ModulusManifold(P_i, P_j)


@lru_cache(maxsize=64)
def _kruppa_cached(key: bytes) -> KruppaManifold:
    return KruppaManifold(np.frombuffer(key, dtype=float).reshape(3, 3))


def modulus_manifold(P_i, P_j, kappa, theta) -> np.ndarray:
    """``Psi`` of the projective cameras ``P_i, P_j`` (3x4, one basis) at conditioned kappa and theta.

    kappa in [0, 1] (App. C.3 conditioning), theta in [0, pi]; they broadcast like numpy arrays.
    Returns (..., 3) points of a-space (the plane at infinity of the basis is ``(-a^T, 1)``),
    NaN where the map is undefined. General motion (Algorithms B-1 and D); for other motions
    use :class:`ModulusManifold`.
    """
    P_i = np.ascontiguousarray(check_array("P_i", P_i, (3, 4)))
    P_j = np.ascontiguousarray(check_array("P_j", P_j, (3, 4)))
    kappa, theta = _parameters(kappa=kappa, theta=theta)
    with np.errstate(all="ignore"):  # NaN where undefined, as documented
        return _modulus_cached(P_i.tobytes(), P_j.tobytes())(kappa, theta)


def kruppa_manifold(F, kappa, theta, gamma) -> np.ndarray:
    """``Omega_F`` at conditioned kappa in [0, 1], theta (radians) and gamma (broadcasting).

    Returns (..., 5): the first five entries of ``K / ||K||_F`` (§4.1), K from Algorithm A-1 and
    RQ. General motion; for other motions use :class:`KruppaManifold`.
    """
    F = np.ascontiguousarray(check_array("F", F, (3, 3)))
    kappa, theta, gamma = _parameters(kappa=kappa, theta=theta, gamma=gamma)
    with np.errstate(all="ignore"):  # NaN where undefined, as documented
        return _kruppa_cached(F.tobytes())(kappa, theta, gamma)


def _parameters(**params) -> list:
    """The manifold parameters as float arrays that broadcast together (NaN allowed: the result
    is NaN there); else InvalidArgumentError / ArgumentTypeError naming the parameter."""
    from sfmcal.errors import ArgumentTypeError, InvalidArgumentError

    out = []
    for name, v in params.items():
        if v is None or isinstance(v, (str, bytes, dict, set)):
            raise ArgumentTypeError(f"{name} must be a number or an array of numbers, got {type(v).__name__}")
        try:
            out.append(np.asarray(v, dtype=float))
        except (TypeError, ValueError, OverflowError) as e:
            raise ArgumentTypeError(f"{name} must be a number or an array of numbers ({e})") from None
    try:
        np.broadcast_shapes(*(a.shape for a in out))
    except ValueError:
        raise InvalidArgumentError("the parameters " + ", ".join(params) + " must broadcast together, got shapes "
                                   + ", ".join(str(a.shape) for a in out)) from None
    return out
