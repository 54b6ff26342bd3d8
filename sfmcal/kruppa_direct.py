"""Direct self-calibration from fundamental matrices alone: Kruppa-constraint manifolds (seed §4.1-4.2).

Every pairwise ``F`` of a camera with fixed K gives a Kruppa-constraint manifold
``Omega_F : (kappa, theta, gamma) -> R^5`` (:class:`~sfmcal.manifolds.KruppaManifold`) that passes
through ``K / ||K||_F`` (§4.2); K is their mutual intersection point, found here without any
projective reconstruction:

1. image coordinates are normalised (:func:`~sfmcal.motion.image_normalising_transform`: centre 0, half
   the longer side 1), ``F_n = T^-T F T^-1``; pairs whose motion is not general to the precision of
   :data:`~sfmcal.calibrate.CALIBRATION_MOTION_TOLERANCES` (Theorem 1) or whose F is not of rank 2
   are set aside;
2. each manifold is a map of the unit cube ``u in [0, 1]^3``: ``kappa01 = u1`` (the conditioned kappa
   of App. C.3), ``theta = pi u2`` and ``gamma = GAMMA_SCALE u3 / (1 - u3)`` (covers ``[0, inf)``;
   ``gamma >= 0`` suffices since ``Omega(k, t, g) = Omega(k, t, -g)``);
3. the manifolds are intersected by voting in R^5 (§5.2, App. C.1-C.2: ``method="kruppa-voting"``,
   all manifolds at once) or by MCMC over ``GRID_SIZE^3`` grids of three manifolds (§5.3,
   ``method="kruppa-mcmc"``, a few random triples, RANSAC-like);
4. every intersection point is refined by least squares on the Kruppa equations of *all* pairs,
   ``F w F^T ~ [e_B]_x w [e_B]_x^T`` with ``w = K K^T`` (§4.1; each side scaled to unit norm; both
   are positive semi-definite so no sign is lost) over the five entries of K (beyond the seed,
   which keeps the intersection point);
5. candidates are ranked by that rms residual plus the plausibility penalty of Eq. 18-19
   (:func:`~sfmcal.stratified.plausible`); the best gives K, mapped back to pixels.

With projective cameras (``calibrate_kruppa``) or after a projective reconstruction of the tracks
(``calibrate_kruppa_tracks``, done *after* the direct calibration and only to return cameras), the
plane at infinity and the metric cameras follow linearly from K: the absolute dual quadric ``Q*``
with ``P_i Q* P_i^T = lambda_i K K^T`` (:func:`upgrade_with_calibration`).
"""

from __future__ import annotations

import itertools
import time

import numpy as np
from scipy.optimize import least_squares

from sfmcal.errors import CalibrationError, DegenerateError, InvalidArgumentError, NotEnoughDataError, SfmcalError
from sfmcal.linalg import fundamental_from_cameras, left_null_vector, skew
from sfmcal.manifolds import KruppaManifold, calibration_from_kruppa_vector, cell_centres, kruppa_vector
from sfmcal.motion import classify_motion, image_normalising_transform
from sfmcal.stratified import GoodnessConfig, plausible

__all__ = ["GAMMA_SCALE", "GRID_SIZE", "kruppa_residuals", "refine_kruppa", "unit_cube_manifold",
           "kruppa_self_calibration", "upgrade_with_calibration", "calibrate_kruppa",
           "calibrate_kruppa_tracks", "fundamentals_from_tracks"]

#: gamma = GAMMA_SCALE * u / (1 - u): half of the unit interval covers gamma <= 0.25, where the
#: seed's wide-lens scenes put it (measured: 0.002-0.3 in normalised coordinates)
GAMMA_SCALE = 0.25
#: lattice points per axis of the MCMC grids (§5.1: 20-30 is the "bare minimum")
GRID_SIZE = 20
#: rough calibration of normalised image coordinates for the kappa conditioning (App. C.3)
K0_NORMALISED = np.diag([0.5, 0.5, 1.0])
#: the MCMC finish accepts near-meeting tetrahedra this loosely (the Kruppa refinement of every
#: pair does the rest; with the defaults 0.1 / 0.05 edge, 3 of 6 3-view scenes found no point)
MCMC_BARY_TOL = 0.5
MCMC_DIST_TOL = 0.05
#: two refined points closer than this (in K/||K||) are one solution: the search stops there
CONSENSUS_TOL = 1e-6
#: ... and only when their Kruppa rms residual is below this (1 px noise gives 1e-3 - 3e-3; two
#: triples can refine to one local minimum, measured 0.0125 on a medium-lens scene)
CONSENSUS_MAX_RESIDUAL = 5e-3
#: options of :func:`~sfmcal.intersect.voting.vote` in R^5
#: (coarse voxels, half the manifolds to zoom, bounded fecund counts, at most 4 zoom-ins: the region
#: centre is then close enough for the Kruppa refinement; with the defaults a vote took 25-100 s
#: and most failed while zooming in)
VOTING_OPTIONS = dict(vote_fraction=0.5, n_vote_voxels=4, linear_tol=1e-3, sufficient_fecund_count=300,
                      max_fecund_count=600, max_backtracks=1, max_zooms=4)
#: a Kruppa rms residual above this after refinement means the point is no intersection (1 px
#: noise: 1e-3 - 3e-3; a wrong local minimum of a medium-lens scene: 0.0125)
MAX_RESIDUAL = 0.01


# --------------------------------------------------------------------------- Kruppa equations
def _params_to_K(p: np.ndarray) -> np.ndarray:
    """(..., 5) ``(K11, K12, K13, K22, K23)`` with K33 = 1 -> (..., 3, 3)."""
    p = np.asarray(p, float)
    z, o = np.zeros_like(p[..., 0]), np.ones_like(p[..., 0])
    return np.stack([np.stack([p[..., 0], p[..., 1], p[..., 2]], -1),
                     np.stack([z, p[..., 3], p[..., 4]], -1),
                     np.stack([z, z, o], -1)], -2)


def kruppa_residuals(K: np.ndarray, Fs: np.ndarray) -> np.ndarray:
    """Residuals of the Kruppa equations (§4.1) ``F w F^T ~ [e_B]_x w [e_B]_x^T``, ``w = K K^T``.

    K: (..., 3, 3); Fs: (n, 3, 3) with ``x_B^T F x_A = 0``. Each side is scaled to unit Frobenius
    norm (both are positive semi-definite, so the scale is positive); the six upper entries of
    the difference per pair. Returns (..., n, 6); zero for every pair at the true K.
    """
    Fs = np.asarray(Fs, float)
    e = np.stack([left_null_vector(F) for F in Fs])  # F^T e_B = 0
    E = np.stack([skew(v) for v in e])
    w = np.asarray(K, float) @ np.swapaxes(np.asarray(K, float), -1, -2)
    w = w[..., None, :, :]
    A = Fs @ w @ np.swapaxes(Fs, -1, -2)
    B = E @ w @ np.swapaxes(E, -1, -2)
    with np.errstate(invalid="ignore", divide="ignore"):
        A = A / np.linalg.norm(A, axis=(-2, -1), keepdims=True)
        B = B / np.linalg.norm(B, axis=(-2, -1), keepdims=True)
    iu = np.triu_indices(3)
    return (A - B)[..., iu[0], iu[1]]


def refine_kruppa(K0: np.ndarray, Fs: np.ndarray, max_nfev: int = 200) -> tuple[np.ndarray, float]:
    """Least squares on the Kruppa equations of all pairs over the five entries of K.

    K0: (3, 3) start (K[2,2] is scaled to 1); Fs: (n, 3, 3). Returns (K (3, 3), rms residual).
    """
    K0 = np.asarray(K0, float) / K0[2, 2]
    p0 = K0[np.triu_indices(3)][:5]
    if not np.all(np.isfinite(p0)):
        return np.full((3, 3), np.nan), np.inf
    res = least_squares(lambda p: kruppa_residuals(_params_to_K(p), Fs).ravel(), p0, method="lm",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=max_nfev)
    K = _params_to_K(res.x)
    if K[0, 0] < 0:  # K and diag(-1, -1, 1) K give the same w
        K[:2] = -K[:2]
    if K[1, 1] < 0:
        K[1] = -K[1]
        K[0, 1] = -K[0, 1]
    return K, float(np.sqrt(np.mean(res.fun**2)))


# ------------------------------------------------------------------------------- the manifolds
def unit_cube_manifold(man: KruppaManifold, gamma_scale: float = GAMMA_SCALE):
    """The manifold as a callable on the unit cube: ``f(u (N, 3)) -> (N, 5)`` (module doc, step 2)."""

    def f(u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            g = gamma_scale * u[..., 2] / (1.0 - u[..., 2])
            return man(u[..., 0], np.pi * u[..., 1], g)

    return f


def _unit_grid(f, n: int) -> np.ndarray:
    """(n, n, n, 5) grid of a unit-cube manifold at cell centres."""
    c = cell_centres(n)
    U = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return f(U)


def _prepare_fs(Fs, image_size, tolerances=None):
    """Normalised F's of general motion and their manifolds; raises when fewer than 3 remain."""
    from sfmcal.results import CALIBRATION_MOTION_TOLERANCES

    tol = CALIBRATION_MOTION_TOLERANCES if tolerances is None else tolerances
    Fs = [np.asarray(F, float) for F in Fs]
    if len(Fs) < 3:
        raise CalibrationError(f"direct (Kruppa) self-calibration needs at least 3 fundamental matrices, "
                               f"got {len(Fs)}: use at least 3 views that overlap pairwise")
    T = image_normalising_transform(image_size)
    Ti = np.linalg.inv(T)
    used, Fn, mans, classes = [], [], [], {}
    for k, F in enumerate(Fs):
        if F.shape != (3, 3) or not np.all(np.isfinite(F)):
            classes[k] = "invalid"
            continue
        G = Ti.T @ F @ Ti
        nrm = np.linalg.norm(G)
        s = np.linalg.svd(G, compute_uv=False) if nrm > 0 else np.zeros(3)
        if nrm == 0 or s[1] < 1e-8 * s[0]:
            classes[k] = "rank < 2"
            continue
        G = G / nrm
        cls = classify_motion(F=G, tolerances=tol)
        classes[k] = cls
        if cls != "general":
            continue
        try:
            man = KruppaManifold(G, K0=K0_NORMALISED)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            classes[k] = "degenerate"
            continue
        used.append(k)
        Fn.append(G)
        mans.append(man)
    if len(mans) < 3:
        counts = {c: list(classes.values()).count(c) for c in set(classes.values())}
        raise DegenerateError(
            f"only {len(mans)} of {len(Fs)} fundamental matrices come from general motion "
            f"(need 3; {counts})", remedy="varied_viewpoints")
    return T, used, np.asarray(Fn), mans, classes


# ------------------------------------------------------------------------------ the calibrator
def _candidate_points(method, mans, fns, rng, n_triples, grid_size, accept):
    """Intersection points (5-vectors) with the manifold indices they came from.

    accept(point) -> bool: stop early once a point is good enough (RANSAC-style)."""
    from sfmcal.intersect.mcmc import mcmc_intersect
    from sfmcal.intersect.surfit import shuffled_triples
    from sfmcal.intersect.voting import vote

    pts, src = [], []
    if method == "kruppa-voting":
        # the plausible part of the unit hypercube of §5.2: K11, K22 > 0 (normalised coordinates)
        region = (np.array([0.0, -0.5, -0.5, 0.0, -0.5]), np.array([1.0, 0.5, 0.5, 1.0, 0.5]))
        for _ in range(n_triples):
            try:
                pts.append(vote(fns, 3, region, rng, **VOTING_OPTIONS))
            except CalibrationError:
                continue
            src.append(tuple(range(len(fns))))
            if accept(pts[-1]):
                break
        return pts, src
    # a random order of the triples, repeated when there are fewer triples than attempts; drawn by
    # index, never listing all C(n, 3) (the manifolds are every pair's: 3.4e11 triples at 160 views)
    grids = {}
    for t in shuffled_triples(len(mans), n_triples, rng):
        for i in t:
            if i not in grids:
                grids[i] = _unit_grid(fns[i], grid_size)
        try:
            r = mcmc_intersect([grids[i] for i in t], rng, mu=11.0, bary_tol=MCMC_BARY_TOL,
                               dist_tol=MCMC_DIST_TOL, max_restarts=1)
        except CalibrationError:
            continue
        pts.append(r.point)
        src.append(t)
        if accept(r.point):
            break
    return pts, src


def kruppa_self_calibration(Fs, image_size, method: str = "kruppa-mcmc", rng: np.random.Generator | None = None,
                            *, n_triples: int = 6, grid_size: int = GRID_SIZE, accept_residual: float = 1e-4,
                            goodness_config: GoodnessConfig = GoodnessConfig(), details: dict | None = None):
    """K from fundamental matrices alone by intersecting Kruppa-constraint manifolds (§4.2).

    Fs: list of (3, 3) with ``x_B^T F x_A = 0`` in pixels (at least 3, general motion);
    image_size: (width, height); method: "kruppa-mcmc" (MCMC over grids of ``n_triples`` random
    triples) or "kruppa-voting" (voting over all manifolds, retried up to ``n_triples`` times);
    rng: Generator. The search stops at the first refined point with Kruppa rms residual below
    ``accept_residual`` (and plausible), or when two attempts refine to the same plausible K
    (within :data:`CONSENSUS_TOL`, residual below :data:`CONSENSUS_MAX_RESIDUAL`); otherwise
    every attempt is made and the least residual wins. details: optional dict filled with timings, used F indices and motion classes.
    Returns (K (3, 3) in pixels with K[2,2] = 1, candidates: list of
    :class:`~sfmcal.calibrate.Candidate` best first, ``point`` the refined 5-vector of
    ``K/||K||`` in normalised coordinates, ``goodness`` the Kruppa rms residual (+ penalty if
    Eq. 18-19 fail), ``manifolds`` the indices into Fs). Raises CalibrationError / DegenerateError.
    """
    if method not in ("kruppa-mcmc", "kruppa-voting"):
        raise InvalidArgumentError(f"method: unknown Kruppa method {method!r}: use 'kruppa-mcmc' or 'kruppa-voting'")
    rng = np.random.default_rng(0) if rng is None else rng
    timings = {}
    t0 = time.perf_counter()
    T, used, Fn, mans, classes = _prepare_fs(Fs, image_size)  # steps 1-2: normalised F's, their manifolds
    fns = [unit_cube_manifold(m) for m in mans]
    timings["manifolds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    refiner = _KruppaRefiner(Fn, np.linalg.inv(T), image_size, goodness_config, accept_residual)
    pts, src = _candidate_points(method, mans, fns, rng, n_triples, grid_size, refiner)  # step 3 (+ 4 inside)
    timings["intersection"] = time.perf_counter() - t0 - refiner.seconds
    timings["refinement"] = refiner.seconds
    if not pts:
        raise CalibrationError(f"the {len(mans)} Kruppa-constraint manifolds have no mutual intersection "
                               f"({method}); the fundamental matrices may be too noisy or the motion critical")
    cands = _ranked_candidates(pts, src, refiner.refined, used)  # step 5
    if details is not None:
        details.update(timings=timings, used=used, classes=classes)
    _check_best(cands, goodness_config)
    return cands[0].K, cands


class _KruppaRefiner:
    """Step 4 of the module's algorithm, as the ``accept`` of :func:`_candidate_points`: refine an
    intersection point ``q`` (5-vector of ``K/||K||``) by least squares on the Kruppa equations of
    all pairs (:func:`refine_kruppa`), score it (rms residual + the Eq. 18-19 penalty) and tell
    the search whether to stop (RANSAC-style: good enough, or the consensus of an earlier point).

    Fn: (m, 3, 3) normalised F's; Tinv: (3, 3) normalised -> pixels. ``refined`` holds
    ``{id(q): (K normalised, K pixels, score)}``; ``seconds`` the time spent refining."""

    def __init__(self, Fn, Tinv: np.ndarray, image_size, goodness_config: GoodnessConfig, accept_residual: float):
        self.Fn, self.Tinv, self.image_size = Fn, Tinv, image_size
        self.goodness_config, self.accept_residual = goodness_config, accept_residual
        self.refined: dict = {}
        self.seconds = 0.0

    def __call__(self, q) -> bool:
        t1 = time.perf_counter()
        penalty = self.goodness_config.penalty
        K, rms = refine_kruppa(calibration_from_kruppa_vector(q), self.Fn)
        Kpx = self.Tinv @ K
        Kpx = Kpx / Kpx[2, 2]
        score = rms if np.isfinite(rms) else np.inf
        if not bool(plausible(Kpx, self.image_size, self.goodness_config)):
            score += penalty
        v = kruppa_vector(K)
        # RANSAC consensus: an earlier triple refined to the same plausible K
        agree = score < CONSENSUS_MAX_RESIDUAL and any(
            s_ < penalty and np.linalg.norm(v - kruppa_vector(K_)) < CONSENSUS_TOL
            for K_, _, s_ in self.refined.values())
        self.refined[id(q)] = (K, Kpx, float(score))
        self.seconds += time.perf_counter() - t1
        return score < self.accept_residual or agree


def _ranked_candidates(pts: list, src: list, refined: dict, used) -> list:
    """Step 5: the refined intersection points as :class:`~sfmcal.results.Candidate`, best (least
    score) first; ``manifolds`` the indices into the caller's F's (``used`` maps manifold -> F)."""
    from sfmcal.results import Candidate

    cands = []
    for q, s in zip(pts, src):
        K, Kpx, score = refined[id(q)]
        cands.append(Candidate(kruppa_vector(K), Kpx, score, tuple(used[i] for i in s)))
    cands.sort(key=lambda c: c.goodness)
    return cands


def _check_best(cands: list, goodness_config: GoodnessConfig) -> None:
    """CalibrationError unless the best candidate is plausible (Eq. 18-19) and satisfies the Kruppa
    equations (rms residual below :data:`MAX_RESIDUAL`)."""
    best = cands[0]
    if not np.isfinite(best.goodness) or best.goodness >= goodness_config.penalty:
        raise CalibrationError(
            f"no plausible camera among {len(cands)} Kruppa intersection points (the principal point must "
            "lie in the middle 30 % of the image and the pixel aspect within 15 % of square)",
            remedy="varied_views")
    if best.goodness >= MAX_RESIDUAL:
        raise CalibrationError(
            f"the best of {len(cands)} Kruppa intersection points leaves the Kruppa equations unsatisfied "
            f"(rms residual {best.goodness:.3g} > {MAX_RESIDUAL:g}): the fundamental matrices are too noisy "
            "or the search missed the intersection; add views or use the stratified methods")


# ------------------------------------------------------------------------- metric cameras
def upgrade_with_calibration(cameras: np.ndarray, K: np.ndarray,
                             points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Plane at infinity and metric cameras of projective cameras once K is known (linear).

    cameras: (n, 3, 4) projective, one basis, n >= 3; K: (3, 3) in the cameras' image coordinates.
    Solves ``P_i Q* P_i^T = lambda_i K K^T`` for the absolute dual quadric ``Q*`` (4x4 symmetric,
    rank 3) by least squares, then ``Q* = H diag(1,1,1,0) H^T``. Returns (a (3,) with plane at
    infinity ``(-a^T, 1)`` (NaN if it passes through the origin of the basis), metric cameras
    ``P_i H`` (n, 3, 4) scaled so that ``P = K [R | t]`` with det R = +1).
    points: optional (4, m) projective points of the same basis: ``Q*`` fixes H only up to a
    reflection, and with det R = +1 imposed a reflected upgrade puts the scene behind the cameras;
    the reflection in which most points are in front is kept (HZ §21.1). Without points the
    frame is the linear solution's, which may be either.
    """
    P = np.asarray(cameras, float)
    P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
    H, a = _rectifying_homography(_absolute_dual_quadric(P, K))
    Kinv = np.linalg.inv(K)
    out = _metric_cameras(P, H, K, Kinv)
    if points is not None:
        X = np.asarray(points, float)
        X = X[:, np.all(np.isfinite(X), axis=0)]
        H_ref = H @ np.diag([1.0, 1.0, -1.0, 1.0])
        out_ref = _metric_cameras(P, H_ref, K, Kinv)
        if _points_in_front(out_ref, H_ref, X) > _points_in_front(out, H, X):
            out = out_ref
    # the world frame of camera 0 (rotation only), so the frame does not depend on the basis
    R0 = np.linalg.solve(K, out[0, :, :3])
    U, _, Vt = np.linalg.svd(R0)
    R0 = U @ Vt
    G = np.eye(4)
    G[:3, :3] = R0.T
    return a, out @ G


def _absolute_dual_quadric(P: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The absolute dual quadric ``Q*`` (4, 4) symmetric of the cameras P (n, 3, 4), unit Frobenius
    norm each: ``P_i Q* P_i^T = lambda_i K K^T`` solved linearly (HZ §19.3) for the 10 entries of
    ``Q*`` and the n scales, by the null vector of the stacked system; its sign makes the sum of
    the ``lambda_i`` positive."""
    w = K @ K.T
    w = w / np.linalg.norm(w)
    n = len(P)
    iq = np.triu_indices(4)
    iu = np.triu_indices(3)
    # basis of symmetric 4x4 matrices
    basis = np.zeros((10, 4, 4))
    for k, (a, b) in enumerate(zip(*iq)):
        basis[k, a, b] = basis[k, b, a] = 1.0
    rows = []
    for i in range(n):
        M = np.einsum("ab,kbc,dc->kad", P[i], basis, P[i])[:, iu[0], iu[1]]  # (10, 6)
        lam = np.zeros((n, 6))
        lam[i] = -w[iu]
        rows.append(np.concatenate([M.T, lam.T], axis=1))
    A = np.concatenate(rows)
    x = np.linalg.svd(A)[2][-1]
    Q = np.einsum("k,kab->ab", x[:10], basis)
    if np.sum(x[10:]) < 0:
        Q = -Q
    return Q


def _rectifying_homography(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Q* = H diag(1, 1, 1, 0) H^T`` from the eigen-decomposition of Q (4, 4): returns (H (4, 4),
    a (3,)) with the plane at infinity ``(-a^T, 1)`` the null vector of Q (NaN if it passes
    through the origin of the basis)."""
    vals, vecs = np.linalg.eigh(Q)
    order = np.argsort(vals)[::-1]
    vals, vecs = vals[order], vecs[:, order]
    H = np.zeros((4, 4))
    H[:, :3] = vecs[:, :3] * np.sqrt(np.clip(vals[:3], 0.0, None))
    H[:, 3] = vecs[:, 3]
    pi = vecs[:, 3]  # the plane at infinity: Q* pi = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        a = -pi[:3] / pi[3] if abs(pi[3]) > 1e-12 * np.linalg.norm(pi) else np.full(3, np.nan)
    return H, a


def _metric_cameras(P: np.ndarray, Hm: np.ndarray, K: np.ndarray, Kinv: np.ndarray) -> np.ndarray:
    """``P_i Hm`` (n, 3, 4) scaled so that each is ``K [R_i | t_i]`` with det R_i = +1."""
    metric = P @ Hm
    out = np.empty_like(metric)
    for i in range(len(P)):
        M = Kinv @ metric[i]
        s = np.cbrt(np.linalg.det(M[:, :3]))
        out[i] = K @ (M / s)
    return out


def _points_in_front(out: np.ndarray, Hm: np.ndarray, X: np.ndarray) -> int:
    """How many (camera, point) pairs of the metric cameras ``out`` (n, 3, 4) of the upgrade Hm and
    the projective points X (4, m) have the point in front of the camera (HZ §21.1)."""
    Xm = np.linalg.solve(Hm, X)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.einsum("nj,jm->nm", out[:, 2, :], Xm) / Xm[3]
    return int(np.sum(depth > 0))


# ------------------------------------------------------------------------------- the API
def _result(K, cands, details, method, cameras=None, n_views=None, extra_timings=None, points=None):
    from sfmcal.results import CalibrationResult

    timings = dict(details.get("timings", {}))
    if extra_timings:
        timings = {**extra_timings, **timings}
    pairs = details["pairs"]
    used_pairs = [pairs[k] for k in details["used"]]
    classes = {pairs[k]: c for k, c in details["classes"].items()}
    a = np.full(3, np.nan)
    metric = np.full((n_views, 3, 4), np.nan)
    if cameras is not None:
        t0 = time.perf_counter()
        reg = np.all(np.isfinite(cameras), axis=(1, 2))
        try:
            a, metric[reg] = upgrade_with_calibration(cameras[reg], K, points)
        except np.linalg.LinAlgError:
            pass
        timings["metric"] = time.perf_counter() - t0
    return CalibrationResult(K, a, cands, metric, timings, used_pairs, classes, method)


def calibrate_kruppa(cameras, image_size, method: str = "kruppa-mcmc", seed: int = 0, points=None):
    """Direct self-calibration of projective cameras: their pairwise F's only (§4.2).

    cameras: (n, 3, 4) projective, pixels (NaN rows: unregistered); image_size: (width, height);
    method: "kruppa-mcmc" | "kruppa-voting"; seed: for the Generator; points: optional (4, m)
    points of the basis, which choose the reflection of the metric upgrade that puts the scene in
    front of the cameras (:func:`upgrade_with_calibration`; K does not depend on them).
    Returns :class:`~sfmcal.calibrate.CalibrationResult` with K, candidates, and the plane at
    infinity and metric cameras computed afterwards from K (:func:`upgrade_with_calibration`).
    """
    cameras = np.asarray(cameras, float)
    if cameras.ndim != 3 or cameras.shape[1:] != (3, 4):
        raise NotEnoughDataError(f"cameras must be an (n, 3, 4) array, got shape {cameras.shape}")
    reg = np.flatnonzero(np.all(np.isfinite(cameras), axis=(1, 2)))
    if len(reg) < 3:
        raise CalibrationError(f"direct self-calibration needs at least 3 registered views, got {len(reg)}",
                               remedy="more_views")
    pairs = list(itertools.combinations(reg.tolist(), 2))
    Fs = [fundamental_from_cameras(cameras[i], cameras[j]) for i, j in pairs]
    details = {}
    K, cands = kruppa_self_calibration(Fs, image_size, method, np.random.default_rng(seed), details=details)
    details["pairs"] = pairs
    return _result(K, cands, details, method, cameras=cameras, n_views=len(cameras), points=points)


def fundamentals_from_tracks(tracks: np.ndarray, min_common: int = 8):
    """Normalised 8-point F of every pair of views with at least ``min_common`` common points.

    tracks: (n_views, n_points, 2) pixels, NaN where unseen. Returns (pairs [(i, j)], Fs [(3, 3)]).
    """
    from sfmcal.epipolar import normalized_eight_point

    seen = np.all(np.isfinite(tracks), axis=2)
    pairs, Fs = [], []
    for i, j in itertools.combinations(range(len(tracks)), 2):
        both = seen[i] & seen[j]
        if both.sum() < min_common:
            continue
        pairs.append((i, j))
        Fs.append(normalized_eight_point(tracks[i, both], tracks[j, both]))
    return pairs, Fs


def calibrate_kruppa_tracks(tracks, image_size, method: str = "kruppa-mcmc", seed: int = 0):
    """Direct self-calibration from point tracks: pairwise F (normalised 8-point), then §4.2.

    tracks: (n_views, n_points, 2) pixels, NaN where unseen; image_size: (width, height).
    No projective reconstruction is used for K; one is made afterwards, by the same path as the
    stratified methods (:func:`sfmcal.incremental.incremental_projective_reconstruction` of the
    selected tracks, grown under the Kruppa K's focal length as its bootstrap guess), only to
    return the plane at infinity and metric cameras. Returns :class:`~sfmcal.calibrate.CalibrationResult`.
    """
    tracks = np.asarray(tracks, float)
    if tracks.ndim != 3 or tracks.shape[-1] != 2:
        raise NotEnoughDataError(f"tracks must be an (n_views, n_points, 2) array, got shape {tracks.shape}")
    t0 = time.perf_counter()
    pairs, Fs = fundamentals_from_tracks(tracks)
    t_f = time.perf_counter() - t0
    details = {}
    K, cands = kruppa_self_calibration(Fs, image_size, method, np.random.default_rng(seed), details=details)
    details["pairs"] = pairs
    cameras = None
    early_timings = {"fundamental": t_f}
    try:
        from sfmcal.incremental import incremental_projective_reconstruction, select_tracks

        t0 = time.perf_counter()
        sel = select_tracks(tracks)
        f = float(np.sqrt(abs(K[0, 0] * K[1, 1]))) if np.all(np.isfinite(K)) else None
        rec = incremental_projective_reconstruction(tracks[:, sel], image_size, rng=np.random.default_rng(seed),
                                                    focal=f)
        early_timings["projective"] = time.perf_counter() - t0
        cameras = rec.cameras
    except SfmcalError:
        pass
    result = _result(K, cands, details, method, cameras=cameras, n_views=len(tracks), extra_timings=early_timings,
                     points=rec.points if cameras is not None else None)
    if cameras is not None:
        result.points = np.full((4, tracks.shape[1]), np.nan)
        result.points[:, sel] = rec.points
        result.projective = rec
        result.selected = sel
    return result
