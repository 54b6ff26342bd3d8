"""The self-calibrator: projective cameras (or tracks) in, K and metric cameras out.

Stratified self-calibration by modulus-constraint manifolds (seed §4.3-4.4, §5, §7.7):

1. image coordinates are normalised (centre 0, half the longer side 1) so that K is O(1);
2. every pair (i, j) of the projective reconstruction gives ``F_ij`` from the cameras, its
   motion class (Theorem 1; pure translations and transfocal pairs carry no 2-manifold and are
   set aside, turntable pairs use the B-2 manifold) and its manifold ``Psi_ij`` (§4.4);
3. the manifolds are intersected: SURFIT + RANSAC over triples (§5.1, Fig. 7), voting (§5.2),
   or MCMC (§5.3); every mutual intersection point is a candidate plane at infinity;
4. each candidate's goodness (§7.7.1: Eq. 18-19 plausibility, Eq. 20-21 rotation residual)
   ranks them; the best is polished by minimising the seed's own goodness measure (the Eq. 21
   rotation residual of all pairs) with Levenberg-Marquardt — beyond the seed, which keeps the
   triple's grid intersection (a joint least-squares point nearest to all manifolds was also
   tried as the polish's start: same result, 0.16 s more CPU per call);
5. K from the chosen plane by the linear method for ``omega* = K K^T`` and Cholesky; metric
   cameras ``K [R_i | t_i]``.

``method="modulus-lm"`` is the classical baseline: Eq. 10 minimised directly by multi-start
Levenberg-Marquardt, ranked by the same goodness. Every failure raises
:class:`~sfmcal.errors.CalibrationError` (or :class:`~sfmcal.errors.DegenerateError`) with the
reason; nothing falls back silently. SURFIT draws 120 triples instead of 20 before it gives up.
A critical motion (every view rotating about one axis) cannot give the full K: with
``critical_motion="constrain"`` the focal length is calibrated under stated assumptions
(:mod:`sfmcal.constrained`), and the result carries them (``CalibrationResult.assumptions``).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.optimize import least_squares

from sfmcal.errors import (ArgumentTypeError, CalibrationError, DegenerateError, InvalidArgumentError, NotEnoughDataError,
                           check_array, check_choice, check_image_size, check_seed)
from sfmcal.linalg import fundamental_from_cameras
from sfmcal.manifolds import ModulusManifold
from sfmcal.motion import classify_motion, normalised_cameras
from sfmcal.results import CALIBRATION_MOTION_TOLERANCES, CalibrationResult, Candidate  # noqa: F401  (their home is below the calibrators)
from sfmcal.stratified import (NEAR_CRITICAL_AXIS_SPREAD, GoodnessConfig, calibration_from_plane, goodness,
                               infinite_homographies, metric_cameras, rotation_axis_spread)
from sfmcal.tasks import current_mapper, map_tasks

METHODS = ("surfit", "voting", "mcmc", "kruppa-voting", "kruppa-mcmc", "modulus-lm")
#: points of a modulus-constraint grid farther than this from the origin of a rounded basis are
#: dropped (the seed searches ``[-eta, eta]^3`` with eta = 20, §5.2)
SEARCH_RADIUS = 20.0
# ------------------------------------------------------------------------------ preparation
@dataclass
class _Problem:
    cameras: np.ndarray  # (n, 3, 4) normalised image coordinates
    T: np.ndarray  # pixels -> normalised
    image_size: tuple
    registered: np.ndarray
    all_pairs: list
    pairs: list  # pairs with a 2-manifold
    classes: dict
    manifolds: list
    halfspace: np.ndarray | None = None  # (m, 3): the plane at infinity has a.x < 1 for each row
    # the pairs of the constrained fit: all pairs, or the bounded subset when one was taken
    fit_pairs: list | None = None


def feasible_region(cameras: np.ndarray, points: np.ndarray | None) -> np.ndarray:
    """Rows x of the constraints ``a . x < 1`` on the plane at infinity ``(-a^T, 1)``.

    In a quasi-affine basis (HZ §21, Theorem 21.7: what
    :func:`sfmcal.projective.projective_reconstruction` returns) the true plane at infinity
    separates none of the scene points, so ``1 - a . x_k`` keeps the sign it has at the basis
    origin for every dehomogenised point ``x_k``. With the points centred (a rounded basis) this
    bounds a-space to a small convex polytope around the origin, where the seed's §5.2 can only
    say "a small eta". Without points, the camera centres are used.
    ``max_k a . x_k`` is the maximum of a linear function over the points, which is attained at a
    vertex of their convex hull, so only the hull's vertices are returned (:func:`hull_vertices`):
    the same constraints, tens of rows instead of one per scene point (every grid point of every
    manifold is tested against them).
    cameras: (n, 3, 4); points: (4, m) or None. Returns (k, 3).
    """
    if points is not None:
        X = np.asarray(points, float)
        X = X[:, np.all(np.isfinite(X), axis=0) & (np.abs(X[3]) > 1e-12)]
        x = (X[:3] / X[3]).T
    else:
        from sfmcal.linalg import camera_center
        C = camera_center(cameras[np.all(np.isfinite(cameras), axis=(1, 2))])
        C = C[np.abs(C[:, 3]) > 1e-12]
        x = C[:, :3] / C[:, 3:]
    return hull_vertices(x)


def hull_vertices(x: np.ndarray) -> np.ndarray:
    """The rows of x (k, 3) that are vertices of its convex hull (qhull), in their order; all of x
    when the hull is not full-dimensional (fewer than 4 points, or all on a plane)."""
    from scipy.spatial import ConvexHull, QhullError

    x = np.asarray(x, float)
    if len(x) <= 4:
        return x
    try:
        return x[np.sort(ConvexHull(x).vertices)]
    except (QhullError, ValueError):
        return x


def _validate_cameras(cameras) -> np.ndarray:
    """(n, 3, 4) projective cameras; a camera with a NaN counts as unregistered; no infinities."""
    return check_array("cameras", cameras, (None, 3, 4), allow_nan=True)


def _validate_common(image_size, method, seed) -> None:
    """The arguments every public entry point shares (InvalidArgumentError / ArgumentTypeError)."""
    check_image_size(image_size)
    check_choice("self-calibration method", method, METHODS)
    check_seed(seed)


def _grid_task(shared, manifold) -> np.ndarray:
    """One manifold's grid (a task): shared = (grid size, halfspace)."""
    n, halfspace = shared
    return _grid(manifold, n, halfspace)


#: the manifolds of at most ``max(MANIFOLD_PAIRS_MIN, MANIFOLD_PAIRS_PER_VIEW * n)`` pairs are built:
#: all of them up to 20 views (190 pairs, every set measured before issue 14), then a number
#: linear in the views instead of n (n - 1) / 2 (780 at 40 views): :func:`select_manifold_pairs`;
#: when the subset is taken, the constrained (critical-motion) fit uses it too. The goodness
#: ranking and the polish keep every pair (their cost is per candidate, small)
MANIFOLD_PAIRS_MIN = 200
MANIFOLD_PAIRS_PER_VIEW = 5
#: every view keeps at least this many of its best pairs in the subset
MANIFOLD_PAIRS_PER_VIEW_MIN = 3


def max_manifold_pairs(n_views: int) -> int:
    """The bound on the manifold pairs of ``n_views`` registered views."""
    return max(MANIFOLD_PAIRS_MIN, MANIFOLD_PAIRS_PER_VIEW * int(n_views))


def pair_parallax(cameras: np.ndarray, points: np.ndarray | None, pairs) -> np.ndarray:
    """The median angle (radians) at the scene points between the rays to the two camera centres of
    each pair, in the (quasi-affine, rounded) frame of the cameras (n, 3, 4) and points (4, m):
    the conditioning score of :func:`select_manifold_pairs` — a pair whose views barely turn about
    the scene gives a modulus manifold nearly through every plane (the seed's small-rotation
    degeneracy). Without finite points, the distance between the centres. -> (len(pairs),)"""
    from sfmcal.linalg import camera_center

    C = np.array([camera_center(P) if np.all(np.isfinite(P)) else np.full(4, np.nan) for P in cameras])
    with np.errstate(divide="ignore", invalid="ignore"):
        C = C[:, :3] / C[:, 3:]
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    X = None
    if points is not None:
        X = np.asarray(points, float)
        finite = np.all(np.isfinite(X), axis=0) & (np.abs(X[3]) > 1e-12)
        X = X[:3, finite] / X[3, finite]
        if X.shape[1] > 500:  # an even subsample is plenty for a median
            X = X[:, :: -(-X.shape[1] // 500)]
    if X is None or X.shape[1] == 0:
        return np.linalg.norm(C[pairs[:, 0]] - C[pairs[:, 1]], axis=1)
    a = C[pairs[:, 0], :, None] - X[None]  # (P, 3, m)
    b = C[pairs[:, 1], :, None] - X[None]
    cos = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    return np.nan_to_num(np.median(np.arccos(np.clip(cos, -1.0, 1.0)), axis=1), nan=0.0)


def select_manifold_pairs(pairs, score: np.ndarray, n_max: int,
                          per_view_min: int = MANIFOLD_PAIRS_PER_VIEW_MIN) -> list:
    """The bounded, well-conditioned subset of ``pairs`` whose manifolds are built.

    The rule (checked by tests/test_calibrate_pairs.py): all pairs when there are at most
    ``n_max``; else at most ``n_max`` of them: first each view's ``per_view_min`` pairs of highest
    ``score`` (every view keeps constraints of its own), then the remaining pairs of highest score
    until ``n_max``. Ties by the pair order; the result is in the order of ``pairs``."""
    pairs = [tuple(p) for p in pairs]
    if len(pairs) <= n_max:
        return pairs
    score = np.asarray(score, float)
    order = np.argsort(-score, kind="stable")
    keep = np.zeros(len(pairs), bool)
    degree: dict = {}
    for k in order:  # each view's best pairs first
        i, j = pairs[k]
        if degree.get(i, 0) < per_view_min or degree.get(j, 0) < per_view_min:
            keep[k] = True
            degree[i] = degree.get(i, 0) + 1
            degree[j] = degree.get(j, 0) + 1
    for k in order:
        if keep.sum() >= n_max:
            break
        keep[k] = True
    return [p for p, kept in zip(pairs, keep) if kept]


def _prepare(cameras: np.ndarray, image_size, motion_tolerances=CALIBRATION_MOTION_TOLERANCES,
             points: np.ndarray | None = None) -> _Problem:
    registered = np.all(np.isfinite(cameras), axis=(1, 2))
    idx = np.flatnonzero(registered)
    if len(idx) < 3:
        raise NotEnoughDataError(f"self-calibration needs at least 3 registered views, got {len(idx)}",
                                 remedy="more_views")
    cams, T = normalised_cameras(cameras, image_size)  # unregistered views stay NaN, without a warning
    all_pairs = list(itertools.combinations(idx.tolist(), 2))
    classes, pairs, manifolds = {}, [], []
    for i, j in all_pairs:
        F = fundamental_from_cameras(cams[i], cams[j])
        cls = classify_motion(F=F, tolerances=motion_tolerances)
        classes[(i, j)] = cls
        if cls in ("general", "turntable"):
            pairs.append((i, j))
    n_max = max_manifold_pairs(len(idx))
    fit_pairs = all_pairs
    if len(pairs) > n_max:  # a bounded subset (issue 14); up to the bound every pair, as before
        pairs = select_manifold_pairs(pairs, pair_parallax(cameras, points, pairs), n_max)
        # the constrained fit scores 20 000 start planes on its pairs: on the subset too (at 40
        # views it was 110 s of the stage on all 780 pairs)
        fit_pairs = list(pairs)
    manifolds = [ModulusManifold(cams[i], cams[j], motion=classes[(i, j)]) for i, j in pairs]
    if len(manifolds) < 3:
        counts = {c: list(classes.values()).count(c) for c in set(classes.values())}
        raise DegenerateError(
            f"only {len(manifolds)} view pairs move generally enough for self-calibration "
            f"(need 3; pair motions: {counts})", remedy="varied_viewpoints")
    return _Problem(cams, T, tuple(image_size), registered, all_pairs, pairs, classes, manifolds,
                    fit_pairs=fit_pairs)


def _grid(man: ModulusManifold, n: int, halfspace: np.ndarray | None = None) -> np.ndarray:
    g = man.grid(n, n)
    bad = ~(np.linalg.norm(g, axis=-1) < SEARCH_RADIUS)
    if halfspace is not None and len(halfspace):
        with np.errstate(invalid="ignore"):
            bad |= ~(np.max(g @ halfspace.T, axis=-1) < 1.0)
    g[bad] = np.nan
    return g


def _score(problem: _Problem, points: np.ndarray, config: GoodnessConfig):
    return goodness(problem.cameras, points, problem.all_pairs, problem.image_size, np.linalg.inv(problem.T), config)


# ---------------------------------------------------------------------------- refinement
def rotation_residual_vector(problem: _Problem, a: np.ndarray) -> np.ndarray:
    """Eq. 20-21 as a residual vector: the entries of ``R_ij R_ij^T - I`` for every pair, with
    ``R_ij = K^-1 H^inf_ij(a) K`` and K from the linear omega* of ``a`` itself. (9 n_pairs,)"""
    from sfmcal.linalg import upper_cholesky
    from sfmcal.stratified import omega_from_homographies

    H = infinite_homographies(problem.cameras, a, problem.all_pairs)
    K = upper_cholesky(omega_from_homographies(H))
    if not np.all(np.isfinite(K)):
        return np.full(9 * len(problem.all_pairs), 1e3)
    R = np.linalg.solve(K[None], H @ K[None])
    r = (R @ np.swapaxes(R, -1, -2) - np.eye(3)).ravel()
    return np.where(np.isfinite(r), r, 1e3)


def polish_point(problem: _Problem, a0: np.ndarray) -> np.ndarray:
    """Polish a plane at infinity by minimising the seed's own goodness (Eq. 21, as the residual
    vector of :func:`rotation_residual_vector`) with Levenberg-Marquardt. The intersection of
    noisy manifolds is a compromise between surfaces that meet at shallow angles; the rotation
    residual weighs every pair's H^inf directly (measured on 5-view wide-lens scenes: median K
    error at 1 px 8.5e-4 -> 3.1e-4, at 3 px 2.7e-3 -> 9.5e-4, 10 trials each). (3,) -> (3,)"""
    res = least_squares(lambda a: rotation_residual_vector(problem, a), np.asarray(a0, float), method="lm",
                        max_nfev=200)
    return res.x


# --------------------------------------------------------------------- the modulus constraint
def modulus_residuals(cameras: np.ndarray, a: np.ndarray, pairs) -> np.ndarray:
    """The modulus constraint (Eq. 10) for each pair, scale-free: for ``H = H^inf_ij(a)`` with
    det 1 the characteristic polynomial of a matrix conjugate to a rotation is
    ``l^3 - t l^2 + t l - 1``, so ``tr(H) - (tr(H)^2 - tr(H^2))/2`` vanishes. a: (..., 3) -> (..., n_pairs)"""
    H = infinite_homographies(cameras, a, pairs)
    tr = np.trace(H, axis1=-2, axis2=-1)
    c1 = 0.5 * (tr**2 - np.trace(H @ H, axis1=-2, axis2=-1))
    return tr - c1


def _modulus_lm(problem: _Problem, rng: np.random.Generator, n_starts: int = 30) -> list:
    """Classical baseline: Eq. 10 by Levenberg-Marquardt from the origin and random starts."""
    starts = np.vstack([np.zeros(3), rng.uniform(-3.0, 3.0, size=(n_starts - 1, 3))])
    out = []
    for s in starts:
        f = lambda a: np.nan_to_num(modulus_residuals(problem.cameras, a, problem.all_pairs), nan=1e3)
        try:
            res = least_squares(f, s, method="lm", max_nfev=200)
        except ValueError:
            continue
        out.append(res.x)
    return out


# ------------------------------------------------------------------------------- public API
def calibrate_cameras(cameras, image_size, method: str = "surfit", seed: int = 0, *, points=None,
                      grid_size: int = 50, refine: bool = True,
                      goodness_config: GoodnessConfig = GoodnessConfig(), mcmc_iterations: int | None = None,
                      ransac_iterations: int | None = None, mcmc_restarts: int | None = None,
                      critical_motion: str = "fail") -> CalibrationResult:
    """Self-calibrate from projective cameras of one basis (stratified, seed §4.3-4.4, §5).

    cameras: (n, 3, 4) projective cameras in pixel coordinates, one basis, preferably "rounded"
    (seed §5.2: points centred and whitened; :func:`sfmcal.projective.projective_reconstruction`
    gives such a basis); NaN cameras count as unregistered. image_size: (width, height).
    method: one of :data:`METHODS` (the Kruppa methods need F's only: use
    :func:`calibrate_tracks` or :func:`sfmcal.kruppa_direct`). seed: for RANSAC/MCMC/voting.
    points: optional (4, m) points of the basis, returned with the result.
    mcmc_iterations, ransac_iterations, mcmc_restarts (``method="mcmc"`` only; seed §5.3, §8.5,
    Table 4): Metropolis iterations per RANSAC iteration (200 chains x ``mcmc_iterations / 200``
    steps), the number of RANSAC iterations (random triples of manifolds; None: every triple at
    most once, at most 10), and the reruns of a triple's search when it finds no point; None
    for the iterations or the reruns: the defaults of :func:`sfmcal.intersect.mcmc.mcmc_intersect`.
    critical_motion: what to do with a critical motion (the views rotate about one axis, so the
    images cannot determine the full K). ``"fail"`` (default): a failure is raised, a success
    is returned with a warning if the axes are nearly one. ``"constrain"``: the focal length is
    also calibrated alone under :data:`sfmcal.constrained.ASSUMPTIONS`, and that result is
    returned (``assumptions``, ``warning`` and ``stratified_failure`` saying so) when the
    stratified calibration failed and the constrained rotations' axes spread less than
    :data:`sfmcal.stratified.NEAR_CRITICAL_AXIS_SPREAD`, or when it succeeded but they spread
    less than :data:`CRITICAL_AXIS_SPREAD` (its K is then one of a family the images cannot tell
    apart). A failure on a motion that is not critical is raised. (The Kruppa methods ignore it.)
    Returns :class:`CalibrationResult`. Raises CalibrationError when no plausible K is found.
    """
    check_choice("critical_motion", critical_motion, ("fail", "constrain"))
    _validate_common(image_size, method, seed)
    cameras = _validate_cameras(cameras)
    if points is not None:
        points = check_array("points", points, (4, None), allow_nan=True)
    if method.startswith("kruppa"):
        from sfmcal.kruppa_direct import calibrate_kruppa
        return calibrate_kruppa(cameras, image_size, method, seed, points=points)
    rng = np.random.default_rng(seed)
    timings = {}
    t0 = time.perf_counter()
    problem = _prepare(cameras, image_size, points=points)  # §4.4: one manifold Psi_ij per pair
    problem.halfspace = feasible_region(cameras, points)
    timings["manifolds"] = time.perf_counter() - t0
    options = {"mcmc_iterations": mcmc_iterations, "ransac_iterations": ransac_iterations,
               "mcmc_restarts": mcmc_restarts}
    found = _find_intersections(problem, method, rng, grid_size, timings, options)
    fit = _ConstrainedOnce(problem, cameras, timings) if critical_motion == "constrain" else None
    try:
        result = _rank_drawing_more_triples(problem, cameras, found, method, rng, points, timings, refine,
                                            goodness_config, options,
                                            critical=None if fit is None else lambda: fit.critical(found))
    except CalibrationError as err:
        if fit is None:
            raise
        return _constrained_after_failure(problem, method, found, points, timings, err, fit)
    if fit is not None:
        return _set_aside_if_critical(problem, method, found, points, timings, result, fit)
    return result


@dataclass
class _Intersections:
    """The mutual intersection points found so far: ``raw`` (N, 3) planes at infinity (normalised
    a-space), ``sources`` the manifold indices of each (``("lm",)`` for modulus-lm), ``grids`` the
    manifolds' grids (seed Alg. E step 1; empty for modulus-lm)."""

    raw: object
    sources: list
    grids: list


def _find_intersections(problem: _Problem, method: str, rng: np.random.Generator, grid_size: int, timings: dict,
                        options: dict) -> _Intersections:
    """Seed Alg. E step 1 (§5.1: sketch every manifold as a ``grid_size`` x ``grid_size`` grid) and
    the intersection (Alg. E steps 2-5, Alg. F or §5.3: :func:`_intersect` with ``options``); for
    modulus-lm, Eq. 10 by Levenberg-Marquardt instead."""
    t0 = time.perf_counter()
    grids = []
    if method == "modulus-lm":
        raw = _modulus_lm(problem, rng)
        sources = [("lm",)] * len(raw)
    else:
        # one task per manifold (sfmcal.tasks: the run's pool or cluster, else a loop here)
        grids = map_tasks(_grid_task, problem.manifolds, shared=(grid_size, problem.halfspace), stage="grids")
        timings["grids"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        raw, sources = _intersect(problem, grids, method, rng, **options)
    timings["intersection"] = time.perf_counter() - t0
    return _Intersections(raw, sources, grids)


def _rank_drawing_more_triples(problem: _Problem, cameras: np.ndarray, found: _Intersections, method: str,
                               rng: np.random.Generator, points, timings: dict, refine: bool,
                               goodness_config: GoodnessConfig, options: dict, critical=None) -> CalibrationResult:
    """§7.7.1: rank ``found`` by goodness, polish the best and upgrade (:func:`_stratified_result`).
    When none is a plausible camera, more RANSAC iterations (Alg. E step 5, §8.5) before giving up:
    the first triples' surfaces can meet too shallowly for a 50x50 grid to catch the point (1 % of
    noiseless 200-point scenes; with 120 SURFIT triples both such scenes calibrate exactly); an
    explicit MCMC ransac_iterations (Table 4's 50 or 100) is run as asked. ``found`` is updated
    with the new points. ``critical``: None, or a callable that says the motion is critical (the
    constrained solution's axes spread below ``CRITICAL_AXIS_SPREAD``, :class:`_ConstrainedOnce`):
    then no more triples are drawn, since whatever they gave, the constrained K would be the result
    (a failure: ``_constrained_after_failure``; a plausible K: set aside by ``_set_aside_if_critical``).
    Raises CalibrationError."""
    def rank():
        return _stratified_result(problem, cameras, found.raw, found.sources, method, points, timings, refine,
                                  goodness_config)

    try:
        return rank()
    except CalibrationError:
        n_all = math.comb(len(found.grids), 3)
        more = {"surfit": SURFIT_MORE_TRIPLES,
                "mcmc": MCMC_MORE_TRIPLES if options["ransac_iterations"] is None else 0}
        first = {"surfit": SURFIT_TRIPLES, "mcmc": MCMC_TRIPLES}
        if n_all <= first.get(method, n_all) or not more.get(method) or (critical is not None and critical()):
            raise
    t0 = time.perf_counter()
    new, new_sources = _intersect(problem, found.grids, method, rng,
                                  **dict(options, ransac_iterations=min(n_all, more[method])))
    if method == "surfit":  # a fresh draw of 120 over all triples replaces the first 20's points
        found.raw, found.sources = new, new_sources
    else:  # MCMC's points of the first triples are kept beside the new ones
        found.raw = np.concatenate([np.asarray(found.raw, float).reshape(-1, 3), np.asarray(new, float).reshape(-1, 3)])
        found.sources = list(found.sources) + list(new_sources)
    timings["intersection_more_triples"] = time.perf_counter() - t0
    return rank()


class _ConstrainedOnce:
    """The constrained fit (:func:`_constrained_fit`) from the intersection points found so far
    (``_Intersections``), computed once per set of points and shared by the three places that ask
    for it: whether to draw more triples (:func:`_rank_drawing_more_triples`), the result after a
    failure, the set-aside check after a success."""

    def __init__(self, problem: _Problem, cameras: np.ndarray, timings: dict) -> None:
        self.problem, self.cameras, self.timings = problem, cameras, timings
        self._raw, self._out = None, None

    def fit(self, found: _Intersections, err: CalibrationError | None = None) -> _ConstrainedFit:
        """The fit from ``found``'s points; its failure is raised, joined to ``err`` if given."""
        if self._out is None or self._raw is not found.raw:
            try:
                self._out = _constrained_fit(self.problem, self.cameras, _constrained_starts(found.raw, found.grids),
                                             self.timings, None)
            except CalibrationError as e:
                self._out = e
            self._raw = found.raw
        if isinstance(self._out, CalibrationError):
            if err is None:
                raise CalibrationError(str(self._out)) from self._out
            raise CalibrationError(f"{err}; {self._out}") from err
        return self._out

    def critical(self, found: _Intersections) -> bool:
        """The fit's rotation axes spread below ``CRITICAL_AXIS_SPREAD`` (False if it fails)."""
        try:
            return bool(self.fit(found).spread[1] < CRITICAL_AXIS_SPREAD)
        except CalibrationError:
            return False


def _constrained_after_failure(problem: _Problem, method: str, found: _Intersections, points, timings: dict,
                               err: CalibrationError, once: _ConstrainedOnce) -> CalibrationResult:
    """The stratified calibration failed with ``err`` and ``critical_motion="constrain"``: the focal
    length alone under the assumptions (``once.fit``, seed §6.1's critical motions).
    Its result when the rotations' axes are nearly one (the failure is the motion's); else ``err``
    is raised, saying that the motion is not critical."""
    fit = once.fit(found, err)
    if not fit.spread[1] < NEAR_CRITICAL_AXIS_SPREAD:
        raise CalibrationError(
            f"{err} (the motion is not critical: under the assumptions of zero skew, square pixels and a "
            f"centred principal point the rotation axes spread {fit.spread[1]:.2f} >= {NEAR_CRITICAL_AXIS_SPREAD}, "
            "so the failure is not the motion's; the projective reconstruction may be wrong)") from err
    return _constrained_result(problem, method, points, timings, fit, f"the stratified calibration failed: {err}")


def _set_aside_if_critical(problem: _Problem, method: str, found: _Intersections, points, timings: dict,
                           result: CalibrationResult, once: _ConstrainedOnce) -> CalibrationResult:
    """The stratified calibration succeeded and ``critical_motion="constrain"``: a critical motion
    does not determine the full K, so a stratified K found there is one of a family, however
    plausible (on an 8-view synthetic turntable at 0.5 px: fx 25 px for 800, its rotations' axes
    spread 0.64); decide by the rotations of the constrained solution (``once.fit``). Returns
    ``result`` or the constrained result that sets it aside."""
    try:
        fit = once.fit(found)
    except CalibrationError:
        return result
    if fit.spread[1] < CRITICAL_AXIS_SPREAD:
        Ks = result.K
        return _constrained_result(
            problem, method, points, timings, fit,
            f"its stratified K (fx {Ks[0, 0]:.1f}, fy {Ks[1, 1]:.1f}, pp ({Ks[0, 2]:.1f}, {Ks[1, 2]:.1f})) "
            "is one of a family the images cannot tell apart and was set aside")
    return result


#: SURFIT's RANSAC iterations (triples of manifolds; all if there are at most this many), and
#: how many are drawn when none of their points is a plausible camera
SURFIT_TRIPLES = 20
SURFIT_MORE_TRIPLES = 120
#: MCMC's default RANSAC iterations (each a Metropolis search on a triple), and how many more
#: triples are searched when none of their points is a plausible camera
MCMC_TRIPLES = 10
MCMC_MORE_TRIPLES = 30


#: below this second singular value of the rotation axes of the constrained solution, the motion
#: is taken as critical even when the stratified calibration found a plausible K (measured: the
#: turntable templeRing 0.006, synthetic turntables at 0.5 px 0.0005-0.001; the near-critical but
#: self-calibrating fountain-P11 0.07, Herz-Jesus-P8 0.22)
CRITICAL_AXIS_SPREAD = 0.02


#: manifold grid points offered as starts of the constrained fit (beside the intersection points)
CONSTRAINED_GRID_STARTS = 20000


def _constrained_starts(raw, grids: list) -> np.ndarray:
    """Start planes for the constrained fit: the intersection points ``raw`` (N, 3) and, evenly
    subsampled, at most :data:`CONSTRAINED_GRID_STARTS` finite grid points of the manifolds (the
    true plane lies on every manifold even when no intersection point was found: templeRing with
    ``--seed 1`` gave none)."""
    raw = np.asarray(raw, float).reshape(-1, 3)
    pts = np.concatenate([g.reshape(-1, 3) for g in grids]) if grids else np.zeros((0, 3))
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    step = max(1, -(-len(pts) // CONSTRAINED_GRID_STARTS))
    return np.concatenate([raw, pts[::step]])


class _ConstrainedFit(NamedTuple):
    K: np.ndarray  # (3, 3) pixels, under sfmcal.constrained.ASSUMPTIONS
    a: np.ndarray  # (3,) plane at infinity
    cameras: np.ndarray  # (n, 3, 4) metric, pixels
    cost: float  # half the sum of squares of the Eq. 21 entries
    spread: np.ndarray  # (3,) rotation_axis_spread of the metric cameras


def _constrained_fit(problem: _Problem, cameras: np.ndarray, raw, timings: dict,
                     err: CalibrationError | None) -> _ConstrainedFit:
    """:func:`sfmcal.constrained.constrained_calibration` from the start planes ``raw`` (N, 3) and
    the axis spread of its rotations. A failure of the constrained fit is raised, joined to
    ``err`` (the stratified failure) if there is one."""
    from sfmcal.bundle import decompose_metric_cameras
    from sfmcal.constrained import constrained_calibration

    t0 = time.perf_counter()
    try:
        K, a, metric, cost = constrained_calibration(cameras, problem.cameras, problem.T, problem.image_size,
                                                     problem.fit_pairs or problem.all_pairs,
                                                     np.asarray(raw, float).reshape(-1, 3),
                                                     problem.registered, problem.halfspace)
    except CalibrationError as err2:
        if err is None:
            raise
        raise CalibrationError(f"{err}; {err2}") from err
    R, _ = decompose_metric_cameras(metric[problem.registered], K)
    timings["constrained"] = time.perf_counter() - t0
    return _ConstrainedFit(K, a, metric, cost, rotation_axis_spread(R))


def _constrained_result(problem: _Problem, method: str, points, timings: dict, fit: _ConstrainedFit,
                        why: str) -> CalibrationResult:
    """The CalibrationResult of a constrained fit (:func:`_constrained_fit`) on a critical motion,
    carrying its assumptions and a warning that says ``why`` the stratified K was not used."""
    from sfmcal.constrained import ASSUMPTIONS

    K, a, metric, cost, spread = fit
    cand = Candidate(a, K, float(2.0 * cost), ("constrained",))  # goodness: the sum of squares of Eq. 21's entries
    result = CalibrationResult(K, a, [cand], metric, timings, problem.pairs, problem.classes, f"{method}+constrained",
                               points)
    result.rotation_axis_spread = spread.tolist()
    result.assumptions = list(ASSUMPTIONS)
    result.stratified_failure = " ".join(why.split())
    result.warning = (
        f"the views rotate about one axis (axis spread {spread[1]:.3f}): a critical motion, from which the full K "
        f"cannot be self-calibrated ({' '.join(why.split())}). Calibrated the focal length alone, ASSUMING "
        f"{', '.join(ASSUMPTIONS)}; to calibrate the full K add views taken with the camera tilted or rolled")
    return result


def _stratified_result(problem: _Problem, cameras: np.ndarray, raw, sources, method: str, points, timings: dict,
                       refine: bool, goodness_config: GoodnessConfig) -> CalibrationResult:
    """Rank the intersection points ``raw`` (N, 3) by goodness, polish the best and upgrade (§4.3,
    §7.7.1). Raises CalibrationError when there is none or none is plausible."""
    if len(raw) == 0:
        raise CalibrationError(
            f"the {len(problem.manifolds)} modulus-constraint manifolds have no mutual intersection "
            f"({method}); the projective reconstruction may be too noisy or the motion critical")

    t0 = time.perf_counter()
    raw = np.asarray(raw, float)
    score, Ks = _score(problem, raw, goodness_config)
    order = np.argsort(score, kind="stable")
    candidates = [Candidate(raw[k], Ks[k], float(score[k]), tuple(problem.pairs[m] for m in sources[k])
                            if sources[k] != ("lm",) else ("lm",)) for k in order]
    timings["goodness"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    best = candidates[0]
    if refine and method != "modulus-lm" and np.isfinite(best.goodness):
        # (modulus-lm is the classical baseline of Eq. 10 and is measured as it is: polishing it
        # by the rotation residual too makes it converge to the same K as the manifolds)
        polished = polish_point(problem, best.point)
        rs, rK = _score(problem, polished[None], goodness_config)
        if np.isfinite(rs[0]):
            best = Candidate(polished, rK[0], float(rs[0]), ("refined",) + best.manifolds)
        timings["refinement"] = time.perf_counter() - t0
    if not np.isfinite(best.goodness) or best.goodness >= goodness_config.penalty:
        raise CalibrationError(
            f"no plausible camera among {len(candidates)} candidate planes at infinity "
            f"(best goodness {best.goodness:.3g}; the principal point must lie in the middle 30 % of the "
            "image and the pixel aspect within 15 % of square)")
    t0 = time.perf_counter()
    K_n = calibration_from_plane(problem.cameras, best.point, problem.all_pairs)
    K = np.linalg.inv(problem.T) @ K_n
    K = K / K[2, 2]
    metric = np.full(cameras.shape, np.nan)
    reg = problem.registered
    metric[reg] = metric_cameras(cameras[reg], best.point, K)
    timings["metric"] = time.perf_counter() - t0
    result = CalibrationResult(K, best.point, candidates, metric, timings, problem.pairs, problem.classes,
                               method, points)
    note_criticality(result)
    return result


def note_criticality(result: CalibrationResult) -> None:
    """Record in ``result.rotation_axis_spread`` how spread the rotation axes of the metric cameras are and,
    when they are nearly one axis, a ``warning``: the motion is (close to) critical and the
    principal point and aspect ratio are then poorly determined by self-calibration."""
    from sfmcal.bundle import decompose_metric_cameras
    from sfmcal.stratified import NEAR_CRITICAL_AXIS_SPREAD, rotation_axis_spread

    reg = np.all(np.isfinite(result.cameras), axis=(1, 2))
    if reg.sum() < 3:
        return
    R, _ = decompose_metric_cameras(result.cameras[reg], result.K)
    spread = rotation_axis_spread(R)
    result.rotation_axis_spread = spread.tolist()
    if spread[1] < NEAR_CRITICAL_AXIS_SPREAD:
        result.warning = (
            f"the views rotate about nearly one axis (axis spread {spread[1]:.3f} < "
            f"{NEAR_CRITICAL_AXIS_SPREAD}): a near-critical motion, so the principal point and the "
            "aspect ratio are poorly determined; add views taken with the camera tilted or rolled")


def _intersect(problem: _Problem, grids: list, method: str, rng: np.random.Generator, *,
               mcmc_iterations: int | None = None, ransac_iterations: int | None = None,
               mcmc_restarts: int | None = None):
    """Run an intersection algorithm; returns (points (N, 3), sources: tuples of manifold indices).
    The mcmc_* and ransac_iterations options are those of :func:`calibrate_cameras`."""
    if method == "surfit":  # ransac_iterations: None for the default (all triples if few, else 20)
        from sfmcal.intersect.surfit import surfit_ransac
        cands = surfit_ransac(grids, score=lambda p: 0.0, rng=rng, n_iters=ransac_iterations,
                              max_all_triples=SURFIT_TRIPLES, mapper=current_mapper())
        return cands.points, [tuple(t) for t in cands.triples]
    if method == "mcmc":
        from sfmcal.intersect.mcmc import mcmc_intersect
        from sfmcal.intersect.surfit import shuffled_triples
        if any(v is not None and v < low for v, low in ((mcmc_iterations, 1), (ransac_iterations, 1),
                                                          (mcmc_restarts, 0))):
            raise InvalidArgumentError(f"MCMC needs mcmc_iterations >= 1, ransac_iterations >= 1 and mcmc_restarts >= 0, "
                                       f"got {mcmc_iterations}, {ransac_iterations}, {mcmc_restarts}")
        options = {} if mcmc_restarts is None else {"max_restarts": int(mcmc_restarts)}
        if mcmc_iterations is not None:
            options["n_chains"] = min(200, int(mcmc_iterations))
            options["n_steps"] = max(1, int(round(mcmc_iterations / options["n_chains"])))
        pts, src = [], []
        n_ransac = min(math.comb(len(grids), 3), MCMC_TRIPLES) if ransac_iterations is None else int(ransac_iterations)
        # §8.5: each RANSAC iteration draws three manifolds at random; here every triple is drawn
        # once (random order) before any is drawn again, so few iterations cover distinct triples
        # and more iterations than triples rerun the (stochastic) search on the same ones; drawn by
        # index, never listing all C(n, 3) (8.2e7 of the 790 manifolds of 158 views)
        for t in shuffled_triples(len(grids), n_ransac, rng):
            try:  # §5.3: one point (or none) per RANSAC triple; mu = 8 (mu = 1 wanders, see intersect/mcmc.py)
                res = mcmc_intersect([grids[t[0]], grids[t[1]], grids[t[2]]], rng=rng, mu=8.0, **options)
            except CalibrationError:
                continue
            pts.append(res.point)
            src.append(t)
        return np.asarray(pts).reshape(-1, 3), src
    if method == "voting":
        # §5.2 voting in the box of the (quasi-affinely feasible) grid points; it stops zooming
        # where the voxels become finer than the noisy manifolds' scatter and finishes by a
        # least-squares Eq. 11 (intersect/voting.py: noise_floor); the point is then ranked
        # and polished (Eq. 21) like every other method's candidates
        from sfmcal.intersect.voting import vote_grid_box
        fns = [(lambda u, m=m: m(u[:, 0], np.pi * u[:, 1])) for m in problem.manifolds]
        try:
            res = vote_grid_box(fns, grids, 2, rng)
        except CalibrationError:
            return np.zeros((0, 3)), []
        return np.asarray(res.point).reshape(-1, 3), [tuple(range(len(grids)))]
    raise InvalidArgumentError(f"method: unknown method {method!r}")


def calibrate_tracks(tracks, image_size, method: str = "surfit", seed: int = 0, *,
                     bundle_adjust: bool = True, refine_skew: bool = False, refine_k1: bool = False,
                     initial_threshold: float | None = None, bootstrap_focal: float | None = None,
                     scales=None, **kwargs) -> CalibrationResult:
    """Self-calibrate from point tracks by the same path as ``sfmcal run`` after its tracks stage.

    1. the projective reconstruction of the selected tracks (:func:`sfmcal.incremental.select_tracks`),
       grown view by view with cheirality at every step and released into one projective basis
       (:func:`sfmcal.incremental.incremental_projective_reconstruction`);
    2. :func:`calibrate_cameras` (the seed's stratified self-calibration);
    3. with ``bundle_adjust``, the robust metric bundle adjustment of :func:`sfmcal.metric.metric_bundle`
       (Huber, outliers removed, first on the selected tracks, then on all of them), skew held at 0
       unless ``refine_skew`` (the seed's synthetic cameras have skew: its experiments pass True),
       a radial k1 with ``refine_k1``; with ``scales``, weighted by the noise law of the keypoint
       scales (:func:`sfmcal.metric.reweight_by_scale`).

    tracks: (n_views, n_points, 2) pixels, NaN where unseen; image_size: (width, height);
    scales: optional (n_views, n_points) keypoint size of each observation (px, e.g. OpenCV's
    ``KeyPoint.size``; NaN unknown);
    initial_threshold: the inlier bound (px) the tracks were verified under (default
    :data:`sfmcal.incremental.INITIAL_F_THRESHOLD_PX`, the two-view stage's F threshold).
    bootstrap_focal: the guessed focal length (px) the projective reconstruction is grown under
    (default ``1.2 max(w, h)``); it chooses the basin, not K, and matters only for lenses far
    outside the default's basin (the seed's synthetic "wide" lens: f = 0.2 w, a 136 degree field).
    kwargs: passed to :func:`calibrate_cameras` (e.g. ``critical_motion="constrain"``; a
    constrained result is then bundle-adjusted under the same assumptions: one focal length,
    the principal point held at the centre, no skew).
    Returns :class:`CalibrationResult`: ``K`` final, ``K_self_calibration`` from the manifolds
    alone, ``cameras`` metric, ``points`` (4, m) projective; ``timings`` per phase;
    ``projective`` the :class:`~sfmcal.projective.ProjectiveReconstruction` (over the selected
    tracks ``selected``); ``metric_bundle`` the bundle adjustment's
    :class:`~sfmcal.bundle.BundleResult` (or ``bundle_adjustment_skipped`` saying why there is none).
    """
    _validate_common(image_size, method, seed)
    tracks = check_array("tracks", tracks, (None, None, 2), allow_nan=True)
    for name, v in (("initial_threshold", initial_threshold), ("bootstrap_focal", bootstrap_focal)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float, np.number))):
            raise ArgumentTypeError(f"{name} must be a number > 0 or None, got {v!r}")
        if v is not None and not (np.isfinite(v) and v > 0):
            raise InvalidArgumentError(f"{name} must be a finite number > 0 or None, got {v!r}")
    if "critical_motion" in kwargs:
        check_choice("critical_motion", kwargs["critical_motion"], ("fail", "constrain"))
    if method.startswith("kruppa"):
        from sfmcal.kruppa_direct import calibrate_kruppa_tracks
        result = calibrate_kruppa_tracks(tracks, image_size, method, seed)
    else:
        result = _projective_then_stratified(tracks, image_size, method, seed, initial_threshold, bootstrap_focal,
                                             kwargs)
    if bundle_adjust:
        _metric_bundle_adjustment(result, tracks, refine_skew, refine_k1, scales)
    return result


def _projective_then_stratified(tracks: np.ndarray, image_size, method: str, seed: int,
                                initial_threshold: float | None, bootstrap_focal: float | None,
                                kwargs: dict) -> CalibrationResult:
    """Step 1 and 2 of :func:`calibrate_tracks`: the projective reconstruction of the selected
    tracks (seed §4.3's first stratum, the common projective basis of Eq. 5), then the stratified
    self-calibration of its cameras (:func:`calibrate_cameras` with ``kwargs``)."""
    from sfmcal.incremental import INITIAL_F_THRESHOLD_PX, incremental_projective_reconstruction, select_tracks

    t0 = time.perf_counter()
    sel = select_tracks(tracks)
    rec = incremental_projective_reconstruction(
        tracks[:, sel], image_size, rng=np.random.default_rng(seed), focal=bootstrap_focal,
        initial_threshold=INITIAL_F_THRESHOLD_PX if initial_threshold is None else initial_threshold)
    t_proj = time.perf_counter() - t0
    result = calibrate_cameras(rec.cameras, image_size, method, seed, points=rec.points, **kwargs)
    result.timings = {"projective": t_proj, **result.timings}
    result.projective = rec
    result.selected = sel
    return result


def _metric_bundle_adjustment(result: CalibrationResult, tracks: np.ndarray, refine_skew: bool, refine_k1: bool,
                              scales) -> None:
    """Step 3 of :func:`calibrate_tracks`, in place: the robust metric bundle adjustment of
    ``result``'s K and metric cameras over ``tracks`` (:func:`sfmcal.metric.metric_bundle`; a
    constrained result keeps its assumptions). Fewer than 2 metric cameras (a direct, Kruppa, K
    without a projective reconstruction): K is kept and ``bundle_adjustment_skipped`` says why."""
    reg = np.all(np.isfinite(result.cameras), axis=(1, 2))
    if reg.sum() < 2:
        result.bundle_adjustment_skipped = f"skipped: only {int(reg.sum())} metric cameras"
        return
    from sfmcal.metric import metric_bundle

    t0 = time.perf_counter()
    ba, reg = metric_bundle(result.K, result.cameras, tracks, refine_skew=refine_skew, refine_k1=refine_k1,
                            subset=result.selected, constrained=result.constrained,
                            sigma=result.projective.sigma if result.projective is not None else None,
                            scales=None if scales is None else np.asarray(scales, float))
    result.K = ba.K / ba.K[2, 2]
    result.cameras = np.where(reg[:, None, None], result.K @ np.concatenate([ba.R, ba.t[:, :, None]], axis=2),
                              np.nan)
    result.metric_bundle = ba
    result.timings["bundle_adjustment"] = time.perf_counter() - t0
