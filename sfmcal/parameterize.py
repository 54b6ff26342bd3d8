"""The seed's parameterisations of the scenarios consistent with one fundamental matrix (§3, §6).

* Algorithm A-1 (Fig. 2, App. B.1): ``(F, kappa, theta, gamma) -> H = K R`` for general motion.
* Algorithm B-1 (Fig. 3): ``(F, kappa, theta) -> H^inf`` = A-1 steps 1-6, then Algorithm C.
* Algorithm A-2 / B-2 (Figs. 10-11, App. B.2): turntable motion.
* Algorithm A-3 / B-3 (Figs. 12-13, App. B.3): transfocal motion.
* Algorithm C (Fig. 4, App. B.4): ``(F, h3, l12, theta) -> H^inf``.
* Algorithm D (Fig. 5, App. B.5): ``H^inf_ij -> a`` for two projective cameras of one basis.

Every function is batched: parameters broadcast like numpy arrays, and the work that depends on
``kappa`` alone (A-1 steps 2-4) is done once per kappa value, not once per grid point (the
speed-up §7.3 of the seed suggests). Points where a map is undefined come out as NaN.

``kappa`` here is the *raw* seed parameter, given in the homogeneous form of
:class:`~sfmcal.conditioning.KappaConditioning` (an angle ``phi`` in (0, pi) with
``kappa = s cot(phi)``); the conditioned coordinate in [0, 1] of App. C.3 is mapped to ``phi`` by
that class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfmcal.linalg import frobenius_normalize, left_null_vector, normalize, skew, unskew


# ------------------------------------------------------------------ the split of F used everywhere
@dataclass(frozen=True)
class FundamentalSplit:
    """F and the quantities every algorithm of the seed derives from it (App. B preamble, A-1 step 1).

    F: (3,3) normalised to ||F||_F = 1.
    FA, FS: (3,3) the antisymmetric and symmetric parts, ``F = FA + FS``.
    m: (3,) with ``[m]_x = FA``.
    e: (3,) unit left epipole, ``e^T F = 0``; sign fixed (largest |component| positive).
    M: (3,3) ``-[e]_x F`` so that ``F = [e]_x M`` (A-1 step 1; see NOTES.md).
    """

    F: np.ndarray
    FA: np.ndarray
    FS: np.ndarray
    m: np.ndarray
    e: np.ndarray
    M: np.ndarray

    @staticmethod
    def of(F: np.ndarray) -> "FundamentalSplit":
        """Split a (3, 3) fundamental matrix (any scale)."""
        F = frobenius_normalize(np.asarray(F, float))
        e = left_null_vector(F)
        e = e * np.sign(e[np.argmax(np.abs(e))])
        FA = 0.5 * (F - F.T)
        FS = 0.5 * (F + F.T)
        M = -skew(e) @ F
        return FundamentalSplit(F, FA, FS, unskew(F), e, M)


def _dot(a, b):
    return np.sum(a * b, axis=-1)


def _mv(A, v):
    return np.einsum("...ij,...j->...i", A, v)


def _null_2col(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit (s1, s2) minimising ||s1 a + s2 b|| (the null vector of the 3x2 matrix [a, b]).

    Closed-form smallest eigenvector of the 2x2 Gram matrix. a, b: (..., 3) -> two (...) arrays.
    """
    p, q, r = _dot(a, a), _dot(a, b), _dot(b, b)
    # eigenvector of [[p, q], [q, r]] for the smaller eigenvalue mu
    mu = 0.5 * (p + r) - np.sqrt(0.25 * (p - r) ** 2 + q**2)
    # (q, mu - p) and (mu - r, q) are both eigenvectors; take the better-conditioned one
    v1 = np.stack([q, mu - p], axis=-1)
    v2 = np.stack([mu - r, q], axis=-1)
    use1 = np.linalg.norm(v1, axis=-1) >= np.linalg.norm(v2, axis=-1)
    v = normalize(np.where(use1[..., None], v1, v2))
    return v[..., 0], v[..., 1]


# ------------------------------------------------------------------------------ Algorithm A-1
@dataclass(frozen=True)
class A1KappaPart:
    """What A-1 steps 2-4 (and the theta-free part of step 5) give for each kappa value.

    h3u: (..., 3) unit ``h3_`` (step 2); h1u: (..., 3) unit ``h1_`` (step 3);
    sigma1, sigma2: (...) the null vector of step 4; c: (...) with ``phi = c (1 - cos theta)``
    (step 5 solved in closed form by least squares).
    """

    h3u: np.ndarray
    h1u: np.ndarray
    sigma1: np.ndarray
    sigma2: np.ndarray
    c: np.ndarray


def a1_kappa_part(split: FundamentalSplit, h3u: np.ndarray) -> A1KappaPart:
    """Algorithm A-1 steps 3-5 for given (unit) ``h3_`` directions (step 2 is the conditioning's job).

    Steps 2 and 3 normalise ``h3_`` and ``h1_`` to unit length (NOTES.md: left as computed their
    norms differ by the cube of F's scale and the step-4 null vector is lost to rounding).
    h3u: (..., 3) -> A1KappaPart with (...)-shaped fields.
    """
    FS, FA, m = split.FS, split.FA, split.m
    h3u = normalize(h3u)
    g3 = _mv(FS, h3u)  # F^S h3_
    h1u = normalize(np.cross(FS @ m, g3))  # step 3
    s1, s2 = _null_2col(_mv(FS, h1u), -_mv(FA, h3u))  # step 4
    l13u = np.cross(h1u, h3u)
    # step 5: phi F^S h3_ = sigma1 (1 - cos theta) (h1_ x h3_), least squares in phi
    with np.errstate(invalid="ignore", divide="ignore"):
        c = s1 * _dot(g3, l13u) / _dot(g3, g3)
    return A1KappaPart(h3u, h1u, s1, s2, c)


def a1_h2(split: FundamentalSplit, part: A1KappaPart, theta: np.ndarray):
    """A-1 steps 5-6: ``phi`` and ``h2`` for every (kappa, theta) (broadcast).

    Returns phi (...), h2 (..., 3).
    """
    theta = np.asarray(theta, float)
    phi = part.c * (1.0 - np.cos(theta))
    with np.errstate(invalid="ignore", divide="ignore"):
        h2 = (phi[..., None] * split.m - (part.sigma2 * np.cos(theta))[..., None] * part.h3u) / (
            phi * np.sin(theta)
        )[..., None]  # step 6
    return phi, h2


def algorithm_a1(split: FundamentalSplit, part: A1KappaPart, theta, gamma) -> np.ndarray:
    """Algorithm A-1 (Fig. 2): ``H = [h1 h2 h3] = K R`` (up to F's scale) of the scenario at
    (kappa, theta, gamma); ``kappa`` enters through ``part`` (see :func:`a1_kappa_part`).

    Step 7 reads: the step-4 null vector is ``sigma = phi (1/s1, gamma/s3)``, so ``s1 = phi/sigma1``
    and ``s3 = phi gamma / sigma2`` (NOTES.md). theta, gamma broadcast with part's shape.
    Returns H: (..., 3, 3); RQ of it (``sfmcal.linalg.rq3``) gives K and R (step 8).
    """
    gamma = np.asarray(gamma, float)
    phi, h2 = a1_h2(split, part, theta)
    with np.errstate(invalid="ignore", divide="ignore"):
        s1 = phi / part.sigma1
        s3 = phi * gamma / part.sigma2
        h1 = part.h1u / s1[..., None]
        h3 = part.h3u / s3[..., None]
    h1, h2, h3 = np.broadcast_arrays(h1, h2, h3)
    return np.stack([h1, h2, h3], axis=-1)


# ------------------------------------------------------------------------------- Algorithm C
def algorithm_c(split: FundamentalSplit, h3u: np.ndarray, l12: np.ndarray, theta,
                normalise_det: bool = True) -> np.ndarray:
    """Algorithm C (Fig. 4, App. B.4): ``H^inf`` from ``h3_``, ``l12_`` and theta.

    The printed 6x5 system for ``(lambda, lambda a, 1)`` with ``H^inf = lambda (M + e a^T)`` has
    three blocks: row 1 the trace condition ``Tr H^inf = 1 + 2 cos theta``; rows 2-4
    ``H^inf h3_ = h3_``; rows 5-6 the fixed vanishing line ``(H^inf)^T l12 ~ l12``. It is
    consistent at every (kappa, theta) (measured: median residual 1e-15), so it is solved here by
    elimination, block by block, which is exact and needs no per-point SVD:

    * rows 2-4 (kappa only): least squares ``[M h3_, e] (lambda, lambda t) = h3_`` with ``t = a.h3_``;
    * rows 5-6 as ``l12 x (q + xi a) = 0``: ``a = (mu l12 - q) / xi``, ``q = M^T l12``, ``xi = e.l12``;
    * the scalar ``mu`` by least squares from row 1 and from ``a.h3_ = t``.

    :func:`algorithm_c_printed` solves the printed system by SVD; the tests check both agree.
    h3u, l12: (..., 3); theta: (...) broadcast. Returns (..., 3, 3) with det 1 (or, with
    ``normalise_det=False``, ``M + e a^T`` as it comes), NaN where undefined.
    """
    M, e = split.M, split.e
    theta = np.asarray(theta, float)
    h3u = np.asarray(h3u, float)
    l12 = normalize(np.asarray(l12, float))
    with np.errstate(invalid="ignore", divide="ignore"):
        # rows 2-4: [M h3, e] (lam, lam t) = h3  (2x2 normal equations, per kappa)
        Mh = _mv(M, h3u)
        g11, g12, g22 = _dot(Mh, Mh), Mh @ e, 1.0
        b1, b2 = _dot(Mh, h3u), h3u @ e
        det = g11 * g22 - g12 * g12
        lam = (g22 * b1 - g12 * b2) / det
        lam_t = (g11 * b2 - g12 * b1) / det
        t = lam_t / lam
        # rows 5-6: a = (mu l12 - q) / xi
        q = _mv(M.T, l12)
        xi = l12 @ e
        # mu from row 1 (trace) and from a.h3 = t, least squares with unit-normalised equations
        d1 = (1.0 + 2.0 * np.cos(theta)) / lam - np.trace(M) + (q @ e) / xi
        c2 = _dot(l12, h3u) / xi
        d2 = t + _dot(q, h3u) / xi
        n1 = np.sqrt(1.0 + d1 * d1)
        n2 = np.sqrt(c2 * c2 + d2 * d2)
        mu = (d1 / n1**2 + c2 * d2 / n2**2) / (1.0 / n1**2 + c2 * c2 / n2**2)
        a = (mu[..., None] * l12 - q) / xi[..., None]
        Hinf = M + e[:, None] * a[..., None, :]  # step 4: H^inf ~ M + e a^T
        if normalise_det:
            Hinf = Hinf / np.cbrt(np.linalg.det(Hinf))[..., None, None]
    return Hinf


def algorithm_c_printed(split: FundamentalSplit, h3u: np.ndarray, l12: np.ndarray, theta,
                        fixed_points: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Algorithm C as printed (Fig. 4): the 6x5 system solved by SVD; det(H^inf) = 1.

    Used where the elimination of :func:`algorithm_c` degenerates: transfocal motion (``e ~ h3``,
    so rows 2-4 carry one equation, not two) and turntable motion. ``fixed_points = (x, y)``
    adds the rows ``H^inf x = y`` (x, y: (..., 3), exact relative scale) — B-2 needs them: for
    turntable motion the epipole lies on ``l12`` (``xi = e.l12 = 0``), rows 5-6 vanish and the
    printed system leaves ``a`` free along one direction (see :func:`algorithm_b2`).
    h3u, l12: (..., 3); theta: (...). Returns (..., 3, 3).
    """
    M, e = split.M, split.e
    theta = np.asarray(theta, float)
    shape = np.broadcast_shapes(np.shape(h3u)[:-1], np.shape(l12)[:-1], theta.shape)
    h3u = np.broadcast_to(h3u, shape + (3,))
    l12 = np.broadcast_to(normalize(l12), shape + (3,))
    theta = np.broadcast_to(theta, shape)
    n_rows = 6 if fixed_points is None else 9
    A = np.zeros(shape + (n_rows, 5))
    A[..., 0, 0] = np.trace(M)
    A[..., 0, 1:4] = e
    A[..., 0, 4] = -(1.0 + 2.0 * np.cos(theta))
    A[..., 1:4, 0] = _mv(M, h3u)
    A[..., 1:4, 1:4] = e[:, None] * h3u[..., None, :]
    A[..., 1:4, 4] = -h3u
    q = _mv(M.T, l12)
    xi = l12 @ e
    lx, ly, lz = l12[..., 0], l12[..., 1], l12[..., 2]
    A[..., 4, 0] = lx * q[..., 1] - ly * q[..., 0]
    A[..., 4, 1], A[..., 4, 2] = -ly * xi, lx * xi
    A[..., 5, 0] = lx * q[..., 2] - lz * q[..., 0]
    A[..., 5, 1], A[..., 5, 3] = -lz * xi, lx * xi
    if fixed_points is not None:
        x = np.broadcast_to(fixed_points[0], shape + (3,))
        y = np.broadcast_to(fixed_points[1], shape + (3,))
        A[..., 6:9, 0] = _mv(M, x)
        A[..., 6:9, 1:4] = e[:, None] * x[..., None, :]
        A[..., 6:9, 4] = -y
    # unit rows; rows that vanish up to rounding (rows 5-6 when xi = 0) are dropped, not blown up
    norms = np.linalg.norm(A, axis=-1, keepdims=True)
    keep = norms > 1e-10 * np.max(norms, axis=-2, keepdims=True)
    A = np.where(keep, A / np.where(keep, norms, 1.0), 0.0)
    bad = ~np.all(np.isfinite(A), axis=(-2, -1))
    A[bad] = 0.0
    v = np.linalg.svd(A)[2][..., -1, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        v = v / v[..., 4:5]
        a = v[..., 1:4] / v[..., 0:1]
        Hinf = M + e[:, None] * a[..., None, :]
        Hinf = Hinf / np.cbrt(np.linalg.det(Hinf))[..., None, None]
    Hinf[bad] = np.nan
    return Hinf


def algorithm_b1(split: FundamentalSplit, part: A1KappaPart, theta, normalise_det: bool = True) -> np.ndarray:
    """Algorithm B-1 (Fig. 3): ``H^inf`` at (kappa, theta): A-1 steps 1-6, then Algorithm C.

    ``l12_ = h1_ x h2`` (its scale is irrelevant to C). Returns (..., 3, 3).
    """
    _, h2 = a1_h2(split, part, theta)
    l12 = np.cross(part.h1u, h2)
    return algorithm_c(split, part.h3u, l12, theta, normalise_det)


# ---------------------------------------------------------------------- turntable: A-2 and B-2
def _rotate(v, n, angle):
    """Rotate vectors v about axes n by angle (Rodrigues, batched). (...,3),(...,3),(...) -> (...,3)"""
    n = normalize(n)
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    return v * c + np.cross(n, v) * s + n * _dot(n, v)[..., None] * (1.0 - c)


@dataclass(frozen=True)
class TurntableBasis:
    """The theta-free quantities of Algorithm A-2 for one F.

    h1n: (3,) ``(1 - cos theta) h1`` (steps 4-5; the theta dependence of h1 is this factor);
    l13: (3,) unit line ``h1 x h3`` (step 6); m: (3,).
    """

    h1n: np.ndarray
    l13: np.ndarray
    m: np.ndarray


def turntable_basis(split: FundamentalSplit) -> TurntableBasis:
    """Algorithm A-2 steps 1, 3-6 with the theta factors taken out.

    With ``h2 = m / sin theta`` (step 2) and ``l12 = -F^S m / ((1 - cos theta) sin theta)`` (step 3),
    ``h1 = (||l12|| / ||h1_ x h2||) h1_`` (step 5) is ``h1n / (1 - cos theta)`` with
    ``h1n = ||F^S m|| / ||h1_ x m|| h1_``, its sign chosen so that ``h1 x h2 = +l12``. Step 6:
    the rows of ``F^S - (1 - cos theta)[h1]_x = F^S - [h1n]_x`` are multiples of ``l13^T``.
    """
    FS, m = split.FS, split.m
    w, V = np.linalg.eigh(FS)
    h1u = V[:, np.argmin(np.abs(w))]  # step 4: null vector of F^S
    FSm = FS @ m
    h1n = np.linalg.norm(FSm) / np.linalg.norm(np.cross(h1u, m)) * h1u  # step 5
    if np.dot(np.cross(h1n, m), -FSm) < 0:  # h1 x h2 must equal l12 = -F^S m / (...)
        h1n = -h1n
    N = FS - skew(h1n)  # step 6
    rows = np.linalg.norm(N, axis=1)
    l13 = normalize(N[np.argmax(rows)])
    return TurntableBasis(h1n, l13, m)


def algorithm_a2(split: FundamentalSplit, basis: TurntableBasis, kappa, theta, gamma_p) -> np.ndarray:
    """Algorithm A-2 (Fig. 10): ``H = K R`` of the turntable scenario at (kappa, theta, gamma').

    Step 7 ``h3_ = R(l13, kappa) h1`` rotates h1 by ``2 pi kappa`` about ``l13``; step 8
    ``h3 = gamma' h3_``. kappa in [0, 1) covers every direction. Broadcast; returns (..., 3, 3).
    """
    kappa, theta, gamma_p = (np.asarray(v, float) for v in (kappa, theta, gamma_p))
    with np.errstate(invalid="ignore", divide="ignore"):
        h2 = split.m / np.sin(theta)[..., None]
        h1 = basis.h1n / (1.0 - np.cos(theta))[..., None]
        h3 = gamma_p[..., None] * _rotate(h1, basis.l13, 2.0 * np.pi * kappa)
    h1, h2, h3 = np.broadcast_arrays(h1, h2, h3)
    return np.stack([h1, h2, h3], axis=-1)


def algorithm_b2(split: FundamentalSplit, basis: TurntableBasis, kappa, theta) -> np.ndarray:
    """Algorithm B-2 (Fig. 11): turntable ``H^inf`` at (kappa, theta), det 1. (..., 3, 3)

    A-2 steps 1-7 give ``h3_`` and ``l12_``; then Algorithm C. For turntable motion the epipole
    ``e = -(1 - cos theta) h1 - sin theta h2`` (Eq. 39) lies on ``l12``, so C's rows 5-6 vanish
    and ``a`` is left free along one direction. The seed is silent on this; the missing
    constraint used here is Eq. 28: ``H^inf h1 = cos(theta) h1 - sin(theta) h2``, with
    ``h1 = h1n / (1 - cos theta)`` and ``h2 = m / sin theta`` from A-2 (both at F's scale).
    """
    kappa, theta = np.broadcast_arrays(np.asarray(kappa, float), np.asarray(theta, float))
    h3u = _rotate(np.broadcast_to(basis.h1n, kappa.shape + (3,)), basis.l13, 2.0 * np.pi * kappa)
    l12 = np.cross(basis.h1n, split.m)  # ~ h1 x h2 (scale irrelevant)
    with np.errstate(invalid="ignore", divide="ignore"):
        h1 = basis.h1n / (1.0 - np.cos(theta))[..., None]
        h2 = split.m / np.sin(theta)[..., None]
    g1 = np.cos(theta)[..., None] * h1 - np.sin(theta)[..., None] * h2
    return algorithm_c_printed(split, h3u, l12, theta, fixed_points=(h1, g1))


# --------------------------------------------------------------------- transfocal: A-3 and B-3
def transfocal_directions(split: FundamentalSplit, kappa1, kappa2):
    """Algorithm A-3 steps 1-5: unit ``h3_``, ``h1_`` and ``h2_`` for (kappa1, kappa2) (broadcast).

    Step 2 picks the line ``l13_ = (-y, x, 0)`` through ``h3_ = (x, y, z)``; steps 3 and 5 rotate
    ``h3_`` by ``2 pi kappa`` about ``l13_`` and ``l23_ = F^S h1_``. Returns three (..., 3) arrays.
    """
    kappa1, kappa2 = np.broadcast_arrays(np.asarray(kappa1, float), np.asarray(kappa2, float))
    h3u = normalize(split.m)  # step 1: [h3_]_x = F^A
    l13 = np.array([-h3u[1], h3u[0], 0.0])  # step 2
    if np.linalg.norm(l13) < 1e-12:
        l13 = np.array([0.0, -h3u[2], h3u[1]])
    h3b = np.broadcast_to(h3u, kappa1.shape + (3,))
    h1u = _rotate(h3b, l13, 2.0 * np.pi * kappa1)  # step 3
    l23 = _mv(split.FS, h1u)  # step 4
    h2u = _rotate(h3b, l23, 2.0 * np.pi * kappa2)  # step 5
    return h3b, h1u, h2u


def algorithm_a3(split: FundamentalSplit, kappa1, kappa2, theta, gamma_p) -> np.ndarray:
    """Algorithm A-3 (Fig. 12): ``H = K R`` of the transfocal scenario at (kappa1, kappa2, theta, gamma').

    Steps 6-9: ``h3 = tan(theta) h3_``, ``phi = (F^S h1_)^T (h2_ x h3) / ||h2_ x h3||^2``,
    ``h1 = gamma' h1_``, ``h2 = gamma' phi h2_``. ``h3_`` is taken with the scale of F
    (``[h3_]_x = F^A``). Broadcast; returns (..., 3, 3).
    """
    theta, gamma_p = np.asarray(theta, float), np.asarray(gamma_p, float)
    h3u, h1u, h2u = transfocal_directions(split, kappa1, kappa2)
    h3u = h3u * np.linalg.norm(split.m)  # the scale of F^A
    h3 = np.tan(theta)[..., None] * h3u  # step 6
    u1 = np.cross(h2u, h3)
    with np.errstate(invalid="ignore", divide="ignore"):
        phi = _dot(_mv(split.FS, h1u), u1) / _dot(u1, u1)  # step 7
    h1 = gamma_p[..., None] * h1u  # step 8
    h2 = (gamma_p * phi)[..., None] * h2u  # step 9
    h1, h2, h3 = np.broadcast_arrays(h1, h2, h3)
    return np.stack([h1, h2, h3], axis=-1)


def algorithm_b3(split: FundamentalSplit, kappa1, kappa2, theta) -> np.ndarray:
    """Algorithm B-3 (Fig. 13): transfocal ``H^inf`` at (kappa1, kappa2, theta) via Algorithm C."""
    h3u, h1u, h2u = transfocal_directions(split, kappa1, kappa2)
    # e ~ h3 for transfocal motion: rows 2-4 of C carry one equation, so the elimination of
    # algorithm_c degenerates; the printed system (SVD) is well posed.
    return algorithm_c_printed(split, h3u, np.cross(h1u, h2u), theta)


# ------------------------------------------------------------------------------- Algorithm D
def is_canonical(P: np.ndarray, tol: float = 1e-12) -> bool:
    """Is the 3x4 camera ``P`` proportional to ``[I | 0]``?"""
    P = np.asarray(P, float)
    s = np.trace(P[:, :3]) / 3.0
    return abs(s) > 0 and np.abs(P / s - np.eye(3, 4)).max() < tol


def algorithm_d(Hinf: np.ndarray, P_i: np.ndarray, P_j: np.ndarray) -> np.ndarray:
    """Algorithm D (Fig. 5, App. B.5): the ``a`` with ``H^inf_ij ~ H^inf_ij(a)`` of Eq. 9.

    ``P_i = [H_i | e_i]``, ``P_j = [H_j | e_j]`` are projective cameras of one basis, and the
    plane at infinity of the basis is ``(-a^T, 1)`` (Eq. 6-7). If ``P_i ~ [I | 0]`` (step 1):
    ``-sigma H^inf = H_j + e_j a^T``. Otherwise (steps 3-5) ``phi`` from the quadratic of Eq. 47
    (least squares ``phi^2 v1.v1 + phi v1.v2 + v1.v3 = 0``, the root with the smaller Eq. 47
    residual), then ``U + w a^T = 0``. Both linear solves are done in closed form (least squares
    with the known unit coefficient), so whole grids go in one call.

    Hinf: (..., 3, 3); P_i, P_j: (3, 4). Returns a: (..., 3), NaN where undefined.
    """
    Hinf = np.asarray(Hinf, float)
    Hi, ei = P_i[:, :3], P_i[:, 3]
    Hj, ej = P_j[:, :3], P_j[:, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        if is_canonical(P_i):
            Hs = Hinf * (1.0 / (np.trace(P_i[:, :3]) / 3.0))
            # sigma Hinf + Hj + ej a^T = 0: remove the ej component, solve for sigma, then a.
            Pperp = np.eye(3) - np.outer(ej, ej) / (ej @ ej)
            A = Pperp @ Hs
            B = Pperp @ Hj
            sigma = -np.sum(A * B, axis=(-2, -1)) / np.sum(A * A, axis=(-2, -1))
            R = sigma[..., None, None] * Hs + Hj
            return -np.einsum("i,...ik->...k", ej, R) / (ej @ ej)
        Q = Hinf @ Hi  # [q1 q2 q3]
        q1, q2 = Q[..., :, 0], Q[..., :, 1]
        m1, m2 = Hj[:, 0], Hj[:, 1]
        v1 = np.cross(m1, m2)
        v2 = np.cross(q1, m2) + np.cross(m1, q2)
        v3 = np.cross(q1, q2)
        A2 = v1 @ v1
        B2 = _dot(v2, v1)
        C2 = _dot(v3, v1)
        disc = np.sqrt(np.maximum(B2**2 - 4.0 * A2 * C2, 0.0))
        roots = np.stack([(-B2 + disc) / (2 * A2), (-B2 - disc) / (2 * A2)], axis=-1)
        # the root that satisfies the vector Eq. 47 (the projected quadratic has a spurious one)
        r = roots[..., None]
        res = np.linalg.norm(r * r * v1 + r * v2[..., None, :] + v3[..., None, :], axis=-1)
        phi = np.take_along_axis(roots, np.argmin(res, axis=-1)[..., None], axis=-1)[..., 0]
        U = Q + phi[..., None, None] * Hj
        w = _mv(Hinf, ei) + phi[..., None] * ej
        return -np.einsum("...i,...ik->...k", w, U) / _dot(w, w)[..., None]
