"""Self-calibration under stated assumptions, for critical motions (seed §6.1, §7.7.1).

When every view rotates about one axis (a turntable, a camera walked around an object at one
height: Sturm's critical motion sequences, the seed's §6.1), the images do not determine the
full K: the stratified calibrator's candidates then fall outside the plausible region of
Eq. 18-19, and a bundle adjustment started at the true K walks off along a flat valley (on
templeRing, from the ground truth: fx 15 % and cx 200 px away at an unchanged 0.262 px RMS).
What the images do determine, once the usual assumptions are *made* — zero skew, square pixels
and the principal point at the image centre — is the focal length.

This module makes those assumptions explicitly and says so. It minimises the seed's own goodness,
the rotation residual of Eq. 20-21,

    sum_ij ||R_ij R_ij^T - I||^2,   R_ij = K(f)^-1 H^inf_ij(a) K(f)   (Eq. 9 for H^inf_ij),

over the plane at infinity ``a`` (3) and the one focal length ``f`` of
``K(f) = [[f, 0, cx0], [0, f, cy0], [0, 0, 1]]`` with ``(cx0, cy0)`` the image centre, by
Levenberg-Marquardt from the stratified calibrator's manifold intersection points (the modulus
constraints still place the plane at infinity; only K's free directions are fixed here) and a
few focal lengths each. It is used by :func:`sfmcal.calibrate.calibrate_cameras` with
``critical_motion="constrain"`` only when the constrained solution's rotations confirm the
motion is critical: the stratified calibration failed and their axes spread < 0.1, or it
succeeded but they spread < 0.02 (its K then being one of a family the images cannot tell
apart). The result carries the assumptions and a warning (``CalibrationResult.assumptions``, ``.warning``).
"""

from __future__ import annotations

import numpy as np
from sfmcal.epipolar import lm_forward_differences
from sfmcal.errors import CalibrationError
from sfmcal.stratified import infinite_homographies, metric_cameras
from sfmcal.tasks import map_tasks

#: the assumptions the constrained calibration makes (reported in results and calibration.json)
ASSUMPTIONS = ("zero skew", "square pixels", "principal point at the image centre")

#: starting focal lengths, in units of half the longer image side (the normalised coordinates
#: of :func:`sfmcal.motion.image_normalising_transform`): 0.5 is a 127 degree lens, 8 a 14 degree one
START_FOCALS = (0.5, 1.0, 2.0, 4.0, 8.0)


def centred_calibration(f_px: float, image_size) -> np.ndarray:
    """``K(f)`` (3, 3): focal length ``f_px`` in pixels, zero skew, square pixels, principal point
    at the image centre ``((w - 1) / 2, (h - 1) / 2)`` (pixel origin at the top-left pixel's centre)."""
    w, h = (float(v) for v in image_size)
    return np.array([[f_px, 0.0, (w - 1) / 2.0], [0.0, f_px, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def rotation_errors(cameras_n: np.ndarray, pairs, a: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Eq. 20-21 under the assumptions, batched: ``R R^T - I`` of every pair for every plane
    ``a`` (N, 3) x focal ``f`` (F,), ``R = K^-1 H^inf(a) K`` with ``K = diag(f, f, 1)`` in
    normalised coordinates (image centre at 0, half the longer side 1).

    cameras_n: (n, 3, 4) normalised projective cameras; pairs: (i, j) sequence.
    -> (N, F, n_pairs, 3, 3), NaN where H^inf is undefined."""
    H = infinite_homographies(cameras_n, np.asarray(a, float).reshape(-1, 3), pairs)  # (N, P, 3, 3)
    f = np.asarray(f, float).reshape(-1)
    S = np.stack([f, f, np.ones_like(f)], axis=-1)  # K = diag(S): (K^-1 H K)_rc = H_rc S_c / S_r
    with np.errstate(invalid="ignore", over="ignore"):
        R = H[:, None] * S[None, :, None, None, :] / S[None, :, None, :, None]
        return R @ np.swapaxes(R, -1, -2) - np.eye(3)


def constrained_residual(cameras_n: np.ndarray, pairs, x: np.ndarray) -> np.ndarray:
    """:func:`rotation_errors` of one (a, f) as the residual vector of the LM: x (4,) = (a (3),
    log f) -> (9 n_pairs,) (1e3 where H^inf is undefined)."""
    r = rotation_errors(cameras_n, pairs, x[:3], np.exp(x[3:4])).ravel()
    return np.where(np.isfinite(r), r, 1e3)


#: Levenberg-Marquardt runs of :func:`constrained_fit`: the best (plane, focal) pairs of the
#: start grid (a critical motion can give 10^5 manifold intersection points)
MAX_STARTS = 12


#: planes per block of :func:`constrained_costs`: the (block, F, pairs, 3, 3) intermediates stay
#: in cache (templeRing's 20 000 start planes x 5 focals x 171 pairs were 1.2 GB at once)
COST_BLOCK = 256


def constrained_costs(cameras_n: np.ndarray, pairs, a: np.ndarray, f: np.ndarray) -> np.ndarray:
    """:func:`constrained_residual`'s sum of squares for every plane a (N, 3) x focal f (F,).
    -> (N, F) (inf where undefined).

    With ``D = diag(f, f, 1)``, ``R R^T = D^-1 H D^2 H^T D^-1`` and ``H D^2 H^T = f^2 P + Q``,
    where ``P = H_:2 H_:2^T`` (the first two columns) and ``Q = h_3 h_3^T`` do not depend on f:
    the six distinct entries of P and Q are formed once per (plane, pair) and every focal length
    costs a few multiplications, not a 3 x 3 product (:func:`rotation_errors` per focal length,
    5 times the work; the two agree to rounding: ``tests/test_constrained.py``). Evaluated in
    blocks of ``COST_BLOCK`` planes so the intermediates stay in cache."""
    a = np.asarray(a, float).reshape(-1, 3)
    f = np.asarray(f, float).reshape(-1)
    if not len(a):
        return np.zeros((0, len(f)))
    c = np.concatenate([_block_costs(cameras_n, pairs, a[k:k + COST_BLOCK], f)
                        for k in range(0, len(a), COST_BLOCK)])
    return np.where(np.isfinite(c), c, np.inf)


def infinite_homography_entries(cameras_n: np.ndarray, a: np.ndarray, pairs) -> list:
    """:func:`sfmcal.stratified.infinite_homographies` (Eq. 9, det 1) of many planes a (N, 3) as
    its nine entries, ``[[H_00, H_01, H_02], ...]`` each (N, n_pairs) (NaN where undefined).

    Every entry is an array over (plane, pair) or (plane, camera): the cameras' ``A = H_k + e_k
    a^T``, their determinants and adjugates by cofactors (``A^-1 = adj A / det A``), and
    ``H = A_j adj(A_i) / (det A_i cbrt(det A_j / det A_i))`` written out, instead of one LAPACK
    inversion per (plane, camera) and one 3 x 3 BLAS matmul per (plane, pair) (3.4 million calls
    for templeRing's 20 000 start planes and 171 pairs: 1.8 s, a tenth of that now). Equal to
    rounding; the start planes it ranks keep their order (``tests/test_constrained.py``; the
    constrained K of the four shared sets is unchanged bit for bit)."""
    a = np.asarray(a, float).reshape(-1, 3)
    P = np.moveaxis(np.asarray(cameras_n, float), 0, -1)  # (3, 4, n)
    A = [[P[r, c][None, :] + P[r, 3][None, :] * a[:, c, None] for c in range(3)] for r in range(3)]  # (N, n)
    cof = [[A[(r + 1) % 3][(c + 1) % 3] * A[(r + 2) % 3][(c + 2) % 3]
            - A[(r + 1) % 3][(c + 2) % 3] * A[(r + 2) % 3][(c + 1) % 3] for c in range(3)] for r in range(3)]
    i = np.array([p[0] for p in pairs], np.int64)
    j = np.array([p[1] for p in pairs], np.int64)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        det = A[0][0] * cof[0][0] + A[0][1] * cof[0][1] + A[0][2] * cof[0][2]
        scale = np.max(np.abs(np.stack([x for row in A for x in row])), axis=0) ** 3
        singular = ~(np.abs(det) > 1e-14 * scale)  # also NaN
        d = np.where(singular, np.nan, det)[:, i]
        s = d * np.cbrt(det[:, j] / d)  # det A_i cbrt(det A_j / det A_i): NaN for a singular A_i
        Aj = [[A[r][k][:, j] for k in range(3)] for r in range(3)]
        adj = [[cof[c][k][:, i] for c in range(3)] for k in range(3)]  # adj(A_i)_kc = cofactor_ck
        return [[(Aj[r][0] * adj[0][c] + Aj[r][1] * adj[1][c] + Aj[r][2] * adj[2][c]) / s for c in range(3)]
                for r in range(3)]


def _block_costs(cameras_n: np.ndarray, pairs, a: np.ndarray, f: np.ndarray) -> np.ndarray:
    """:func:`constrained_costs` of one block: a (N, 3), f (F,) -> (N, F) (NaN where undefined)."""
    col = infinite_homography_entries(cameras_n, a, pairs)  # (N, P) each

    def pq(r: int, c: int) -> tuple[np.ndarray, np.ndarray]:
        """Entry (r, c) of P and of Q, (N, 1, P) for broadcasting against the focal axis."""
        return ((col[r][0] * col[c][0] + col[r][1] * col[c][1])[:, None],
                (col[r][2] * col[c][2])[:, None])

    f2 = (f * f)[None, :, None]  # (1, F, 1), broadcast against (N, 1, P)
    fs = np.abs(f)[None, :, None]
    with np.errstate(invalid="ignore", over="ignore"):
        # the 2 x 2 block: P + Q / f^2 - I; the (r, 3) entries: (f^2 P + Q) / f, twice each; (3, 3)
        per_pair = 0.0
        for (r, c), weight in (((0, 0), 1.0), ((1, 1), 1.0), ((0, 1), 2.0)):
            p, q = pq(r, c)
            per_pair = per_pair + weight * (p + q / f2 - float(r == c)) ** 2
        for r in (0, 1):
            p, q = pq(r, 2)
            per_pair = per_pair + 2.0 * ((f2 * p + q) / fs) ** 2
        p, q = pq(2, 2)
        per_pair = per_pair + (f2 * p + q - 1.0) ** 2  # (N, F, P)
        return per_pair.sum(axis=-1)


def _costs_task(shared, a: np.ndarray) -> np.ndarray:
    """:func:`constrained_costs` of the planes a (N, 3) as a task: shared is (cameras_n, pairs, f)."""
    cameras_n, pairs, f = shared
    return constrained_costs(cameras_n, pairs, a, f)


def constrained_fit(cameras_n: np.ndarray, pairs, starts: np.ndarray, halfspace: np.ndarray | None = None,
                    start_focals=START_FOCALS, max_starts: int = MAX_STARTS) -> tuple[np.ndarray, float, float]:
    """The best (a, f) of :func:`constrained_residual`, by LM from the ``max_starts`` best
    (plane, focal) pairs of start planes x start focals (:func:`constrained_costs`).

    cameras_n: (n, 3, 4) normalised; starts: (N, 3) planes at infinity (e.g. manifold intersection
    points; the origin is always added); halfspace: optional (k, 3) rows ``c`` with ``c . a < 1``
    for a plane at infinity that does not cut the scene (:func:`sfmcal.calibrate.feasible_region`).
    Returns a (3,), f (normalised units), cost (half the sum of squared residuals).
    Raises CalibrationError when no start converges to a feasible plane.
    """
    starts = np.vstack([np.zeros(3), np.asarray(starts, float).reshape(-1, 3)])
    starts = starts[np.all(np.isfinite(starts), axis=1)]
    focals = np.asarray(start_focals, float)
    # the blocks of start planes are independent: tasks (sfmcal.tasks; the same costs on any engine)
    cost = np.concatenate(map_tasks(_costs_task, [starts[k:k + 1024] for k in range(0, len(starts), 1024)],
                                    shared=(cameras_n, pairs, focals), stage="constrained_starts"))
    # the best starts first; an LM run that ends outside the feasible region does not count, and the
    # next starts are tried until max_starts runs ended feasible (or 4 max_starts were tried: a
    # rounded frame can put the cheapest starts in the basin of an infeasible minimum)
    order = np.argsort(cost, axis=None, kind="stable")[:4 * max_starts]
    best, n_feasible = None, 0
    for k in order:
        if n_feasible >= max_starts:
            break
        a0, f0 = starts[k // len(focals)], focals[k % len(focals)]
        # least_squares(method="lm", max_nfev=200), as lmder runs it there (bit for bit)
        x, f = lm_forward_differences(lambda x: constrained_residual(cameras_n, pairs, x), np.r_[a0, np.log(f0)],
                                      max_nfev=200)
        if not np.all(np.isfinite(x)):
            continue
        if halfspace is not None and len(halfspace) and not np.max(halfspace @ x[:3]) < 1.0:
            continue
        n_feasible += 1
        cost = 0.5 * np.dot(f, f)
        if best is None or cost < best[1]:
            best = (x, cost)
    if best is None:
        raise CalibrationError("the constrained self-calibration (zero skew, square pixels, centred principal "
                               "point) found no plane at infinity that leaves the scene whole")
    return best[0][:3], float(np.exp(best[0][3])), float(best[1])


def constrained_calibration(cameras: np.ndarray, cameras_n: np.ndarray, T: np.ndarray, image_size, pairs,
                            starts: np.ndarray, registered: np.ndarray,
                            halfspace: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """K, a and metric cameras under :data:`ASSUMPTIONS`.

    cameras: (n, 3, 4) in pixels (NaN rows unregistered); cameras_n: the same in normalised
    coordinates ``T @ P`` (each scaled to unit norm); T: (3, 3) pixels -> normalised; pairs: the
    (i, j) used; starts: (N, 3); registered: (n,) bool.
    Returns K (3, 3) pixels, a (3,), metric cameras (n, 3, 4) pixels, cost.
    """
    a, f_n, cost = constrained_fit(cameras_n, pairs, starts, halfspace)
    K = centred_calibration(f_n / T[0, 0], image_size)
    metric = np.full(np.shape(cameras), np.nan)
    metric[registered] = metric_cameras(np.asarray(cameras)[registered], a, K)
    return K, a, metric, cost
