"""Two-view geometry: the fundamental matrix and the homography, linear and robust.

Convention (seed Eq. 1): ``x_b^T F x_a = 0`` for matching pixels x_a in view A and x_b in
view B; ``x_b ~ H x_a`` for a homography. The seed computes its F by "the standard,
normalized-linear method" (§7.1, its ref. [23]): Hartley's normalised 8-point algorithm,
Hartley & Zisserman (2nd ed.) Algorithm 11.1, implemented here, batched for RANSAC.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import leastsq

from sfmcal.errors import NotEnoughDataError
from sfmcal.linalg import frobenius_normalize, homogeneous, null_vector, rotation_about_axis


def normalizing_transform(x: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Hartley's isotropic normalisation T (HZ §4.4.4): centroid to the origin, mean distance sqrt 2.

    x: (..., N, 2) -> T (..., 3, 3) with ``T @ homogeneous(x)`` normalised. Points with zero
    weight (if weights (..., N) is given) do not count.
    """
    x = np.asarray(x, dtype=float)
    w = np.ones(x.shape[:-1]) if weights is None else np.broadcast_to(weights, x.shape[:-1])
    w = (w > 0).astype(float)
    sw = np.maximum(w.sum(axis=-1), 1.0)
    c = np.einsum("...n,...ni->...i", w, x) / sw[..., None]
    d = np.linalg.norm(x - c[..., None, :], axis=-1)
    mean_d = np.einsum("...n,...n->...", w, d) / sw
    s = np.sqrt(2.0) / np.where(mean_d > 0, mean_d, 1.0)
    T = np.zeros(x.shape[:-2] + (3, 3))
    T[..., 0, 0] = s
    T[..., 1, 1] = s
    T[..., 0, 2] = -s * c[..., 0]
    T[..., 1, 2] = -s * c[..., 1]
    T[..., 2, 2] = 1.0
    return T


def apply_normalization(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Apply affine 3x3 normalisations T (..., 3, 3) to points x (..., N, 2) -> (..., N, 2)."""
    return np.einsum("...ij,...nj->...ni", T[..., :2, :2], x) + T[..., None, :2, 2]


def eight_point_design_matrix(xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Rows of the 8-point design matrix A f = 0 with f = F.ravel() (row-major), HZ Eq. 11.3.

    xa, xb: (..., N, 2) -> (..., N, 9)
    """
    ua = homogeneous(xa)
    ub = homogeneous(xb)
    return (ub[..., :, None] * ua[..., None, :]).reshape(ua.shape[:-1] + (9,))


def _batch_null_vector(A: np.ndarray) -> np.ndarray:
    """Unit null vector of each (..., k, 9) design matrix.

    For a minimal sample (k = 8) the last column of the complete QR of A^T is orthogonal to
    every row: several times faster than a batched SVD. Otherwise the smallest right
    singular vector (least squares). (..., k, 9) -> (..., 9)
    """
    if A.shape[-2] == 8:
        Q, _ = np.linalg.qr(np.swapaxes(A, -1, -2), mode="complete")
        return Q[..., :, -1]
    if A.shape[-2] < A.shape[-1]:
        return null_vector(A)
    return np.linalg.svd(A, full_matrices=False)[2][..., -1, :]  # thin SVD: tall A stays cheap


def _enforce_rank2(F: np.ndarray) -> np.ndarray:
    """Closest rank-2 matrix in Frobenius norm (HZ §11.1.1). (..., 3, 3) -> (..., 3, 3)"""
    U, s, Vt = np.linalg.svd(F)
    s[..., 2] = 0.0
    return np.einsum("...ij,...j,...jk->...ik", U, s, Vt)


def _sign_normalize(F: np.ndarray) -> np.ndarray:
    """||F||_F = 1 and the largest-magnitude entry positive (a fixed representative of F up to scale)."""
    F = frobenius_normalize(F)
    flat = F.reshape(F.shape[:-2] + (9,))
    idx = np.argmax(np.abs(flat), axis=-1)
    sgn = np.sign(np.take_along_axis(flat, idx[..., None], axis=-1))[..., None]
    return F * np.where(sgn == 0, 1.0, sgn)


def _check_pairs(x_a, x_b, minimum: int, what: str):
    x_a = np.asarray(x_a, dtype=float)
    x_b = np.asarray(x_b, dtype=float)
    if x_a.ndim != 2 or x_a.shape[-1] != 2 or x_a.shape != x_b.shape:
        raise NotEnoughDataError(
            f"{what}: x_a and x_b must both be (N, 2) arrays, got {x_a.shape} and {x_b.shape}",
        )
    ok = np.all(np.isfinite(x_a), axis=1) & np.all(np.isfinite(x_b), axis=1)
    if ok.sum() < minimum:
        raise NotEnoughDataError(
            f"{what} needs at least {minimum} point matches, got {int(ok.sum())}",
            remedy="overlap_or_texture",
        )
    return x_a, x_b, ok


def normalized_eight_point(
    x_a: np.ndarray, x_b: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Normalised 8-point algorithm, HZ Algorithm 11.1 (the seed's "normalized-linear method").

    x_a, x_b: (N, 2) pixels, N >= 8 (NaN rows are ignored); weights: optional (N,) >= 0,
    minimising ``sum w_i (x_b^T F x_a)^2`` in normalised coordinates.
    Returns F (3, 3) of rank 2 with ``x_b^T F x_a = 0``, ||F||_F = 1, sign fixed so that the
    largest-magnitude entry is positive.
    """
    x_a, x_b, ok = _check_pairs(x_a, x_b, 8, "the 8-point algorithm")
    w = np.ones(len(x_a)) if weights is None else np.asarray(weights, dtype=float).copy()
    w = np.where(ok, w, 0.0)
    if (w > 0).sum() < 8:
        raise NotEnoughDataError(
            "the 8-point algorithm needs at least 8 matches with positive weight",
        )
    xa, xb = np.where(ok[:, None], x_a, 0.0), np.where(ok[:, None], x_b, 0.0)
    Ta = normalizing_transform(xa, w)
    Tb = normalizing_transform(xb, w)
    A = eight_point_design_matrix(apply_normalization(Ta, xa), apply_normalization(Tb, xb)) * np.sqrt(w)[:, None]
    Fn = _enforce_rank2(_batch_null_vector(A).reshape(3, 3))
    return _sign_normalize(Tb.T @ Fn @ Ta)


def eight_point_batch(x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Normalised 8-point on many minimal samples at once (for RANSAC).

    x_a, x_b: (B, 8, 2) (more than 8 points per sample also works: (B, N, 2)).
    Returns F (B, 3, 3), rank 2, ||F||_F = 1.
    """
    x_a = np.asarray(x_a, dtype=float)
    x_b = np.asarray(x_b, dtype=float)
    Ta = normalizing_transform(x_a)
    Tb = normalizing_transform(x_b)
    A = eight_point_design_matrix(apply_normalization(Ta, x_a), apply_normalization(Tb, x_b))
    Fn = _enforce_rank2(_batch_null_vector(A).reshape(A.shape[:-2] + (3, 3)))
    return _sign_normalize(np.swapaxes(Tb, -1, -2) @ Fn @ Ta)


def sampson_residual(F: np.ndarray, x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Signed Sampson residual ``x_b^T F x_a / sqrt((F x_a)_1^2 + (F x_a)_2^2 + (F^T x_b)_1^2 + (F^T x_b)_2^2)``.

    HZ Eq. 11.9 (its square is the Sampson error). F: (..., 3, 3); x_a, x_b: (N, 2) -> (..., N) px.
    """
    _, _, num, den = sampson_parts(F, homogeneous(x_a), homogeneous(x_b))
    with np.errstate(divide="ignore", invalid="ignore"):
        return num / np.sqrt(den)


def sampson_parts(F: np.ndarray, ua: np.ndarray, ub: np.ndarray) -> tuple:
    """The pieces of :func:`sampson_residual` from homogeneous pixels ua, ub (N, 3): the epipolar
    lines ``F x_a`` (..., N, 3) and ``F^T x_b``, the algebraic error ``x_b^T F x_a`` (..., N) and
    the squared gradient norm (the denominator of HZ Eq. 11.9), for callers that evaluate many
    F on one point set (the constrained fits of :mod:`sfmcal.motion`) or reuse them for the
    Jacobian. -> (Fa, Fb, num, den)"""
    # matmul, not einsum: ~4x faster over RANSAC's batches of hypotheses
    Fa = ua @ np.swapaxes(F, -1, -2)  # (..., N, 3) epipolar lines in B
    Fb = ub @ F  # lines in A
    num = np.sum(Fa * ub, axis=-1)
    den = Fa[..., 0] ** 2 + Fa[..., 1] ** 2 + Fb[..., 0] ** 2 + Fb[..., 1] ** 2
    return Fa, Fb, num, den


def sampson_distance(F: np.ndarray, x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """First-order geometric (Sampson) distance in px, square-rooted, HZ Eq. 11.9.

    F: (..., 3, 3); x_a, x_b: (N, 2) -> (..., N).
    """
    return np.abs(sampson_residual(F, x_a, x_b))


def _n_iterations(inlier_ratio: float, sample_size: int, confidence: float, max_iters: int) -> int:
    """RANSAC stopping number (HZ Eq. 4.18). ``log(1 - w^s)`` by ``log1p``: for w^s below the double
    precision's 1.1e-16 (a floor of 20 inliers among 5000 matches: 0.004^8 = 7e-20), ``1 - w^s``
    rounds to 1 and its log to 0, and the quotient is infinite."""
    p_good = inlier_ratio**sample_size
    if p_good <= 0:
        return max_iters
    if p_good >= 1:
        return 1
    return int(min(max_iters, np.ceil(np.log1p(-confidence) / np.log1p(-p_good))))


#: RANSAC's batches of minimal samples (fitted and scored at once): the first, doubling up to the last
FIRST_BATCH = 16
LAST_BATCH = 128


def _ransac(
    x_a, x_b, rng, threshold, confidence, max_iters, sample_size, fit_batch, fit_all, error, min_inliers=0
):
    """Shared RANSAC loop: vectorised minimal fits and scoring, then local optimisation.

    fit_batch: (B, s, 2), (B, s, 2) -> (B, 3, 3); fit_all: (k, 2), (k, 2) -> (3, 3);
    error: (..., 3, 3), (N, 2), (N, 2) -> (..., N) px. Stopping (HZ §4.7.1, Eq. 4.18): after
    ``N = log(1 - confidence) / log(1 - w^s)`` samples (at most ``max_iters``), w the inlier ratio
    of the best model so far, or ``min_inliers / n`` when that is larger — the caller has no use
    for a model with fewer inliers, and one with at least that many would have been drawn
    (an all-inlier sample) with probability ``confidence`` by then. The samples are drawn in
    batches of 16, 32, 64, then 128, never past that N: most pairs of a real set need 16-64 (a
    good pair's N is 10-40), which one batch of 128 overshot by up to 8 times.
    """
    n = len(x_a)
    best_model, best_inl, best_score = None, np.zeros(n, bool), -np.inf
    floor = min(1.0, max(0, min_inliers) / max(n, 1))
    needed, done, chunk = _n_iterations(floor, sample_size, confidence, max_iters), 0, FIRST_BATCH
    while done < min(needed, max_iters):
        b = min(chunk, needed - done, max_iters - done)
        chunk = min(2 * chunk, LAST_BATCH)
        idx = np.argpartition(rng.random((b, n)), sample_size - 1, axis=1)[:, :sample_size]
        models = fit_batch(x_a[idx], x_b[idx])
        err = error(models, x_a, x_b)
        err = np.where(np.isfinite(err), err, np.inf)
        # MSAC score (truncated quadratic), higher is better
        score = np.sum(np.maximum(threshold**2 - err**2, 0.0), axis=1)
        k = int(np.argmax(score))
        if score[k] > best_score:
            best_score, best_model, best_inl = score[k], models[k], err[k] <= threshold
            needed = _n_iterations(max(best_inl.mean(), floor), sample_size, confidence, max_iters)
        done += b
    if best_model is None or best_inl.sum() < sample_size:
        return best_model, best_inl
    # Local optimisation: refit on the inliers until the consensus stops growing.
    for _ in range(10):
        model = fit_all(x_a[best_inl], x_b[best_inl])
        err = error(model, x_a, x_b)
        inl = np.isfinite(err) & (err <= threshold)
        score = np.sum(np.maximum(threshold**2 - np.where(inl, err, threshold) ** 2, 0.0))
        if score <= best_score or inl.sum() < sample_size:
            break
        best_score, best_model, best_inl = score, model, inl
    return best_model, best_inl


def ransac_fundamental(x_a: np.ndarray, x_b: np.ndarray, rng: np.random.Generator, threshold: float = 1.0,
                      confidence: float = 0.999, max_iters: int = 2000,
                      min_inliers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Robust F by RANSAC over 8-point minimal samples (scored all at once, MSAC score),
    local optimisation (refit on the inliers, repeated), then a final 8-point refit on the inliers.

    x_a, x_b: (N, 2) pixels, N >= 8; threshold: Sampson distance (px) of an inlier.
    min_inliers: the fewest inliers an F must have to be of use to the caller (a pair with fewer is
    dropped); the sampling then stops once an F with that many would have been drawn with
    ``confidence`` (HZ Eq. 4.18 with w = min_inliers / N while no better model has been seen), as
    :func:`ransac_homography`'s does.
    Returns F (3, 3) with ``x_b^T F x_a = 0``, inliers (N,) bool.
    Raises NotEnoughDataError with fewer than 8 matches or inliers.
    """
    x_a, x_b, ok = _check_pairs(x_a, x_b, 8, "estimating a fundamental matrix")
    idx_ok = np.flatnonzero(ok)
    F, inl = _ransac(
        x_a[ok], x_b[ok], rng, threshold, confidence, max_iters, 8,
        eight_point_batch, normalized_eight_point, sampson_distance, min_inliers,
    )
    if F is None or inl.sum() < 8:
        raise NotEnoughDataError(
            f"RANSAC found fewer than 8 inlier matches for a fundamental matrix among {len(idx_ok)}: "
            "the views overlap too little or the matches are wrong",
        )
    F = normalized_eight_point(x_a[ok][inl], x_b[ok][inl])
    inliers = np.zeros(len(x_a), bool)
    inliers[idx_ok] = inl
    return F, inliers


def _rank2_from_params(U0, V0, p):
    """F = U diag(1, s, 0) V^T with U = U0 exp([a]x), V = V0 exp([b]x); p = (a, b, s) (7,)."""
    U = U0 @ rotation_about_axis(p[0:3], np.linalg.norm(p[0:3]))
    V = V0 @ rotation_about_axis(p[3:6], np.linalg.norm(p[3:6]))
    return U @ np.diag([1.0, p[6], 0.0]) @ V.T


def refine_fundamental(F: np.ndarray, x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Nonlinear least squares on the Sampson residuals (HZ §11.4.3) over rank-2 matrices.

    Rank 2 is kept by the parametrisation ``F = U diag(1, s, 0) V^T`` (7 parameters: two
    incremental rotations and s), minimised by Levenberg-Marquardt (MINPACK lmder through
    ``leastsq``) with a forward-difference Jacobian: the settings and the arithmetic of
    ``least_squares(method="lm", x_scale=1.0)`` with its '2-point' Jacobian, which it replaced
    (bit for bit, ``tests/test_epipolar.py``) without its wrappers' overhead.
    F: (3, 3) initial estimate; x_a, x_b: (N, 2) inlier pixels, N >= 8.
    Returns F (3, 3), ||F||_F = 1.
    """
    x_a, x_b, ok = _check_pairs(x_a, x_b, 8, "refining a fundamental matrix")
    x_a, x_b = x_a[ok], x_b[ok]
    # Work in normalised coordinates for conditioning; Sampson residuals scale by the
    # (isotropic) normalisation of each image, so weight them back to pixels.
    Ta = normalizing_transform(x_a)
    Tb = normalizing_transform(x_b)
    Fn = np.linalg.inv(Tb).T @ np.asarray(F, dtype=float) @ np.linalg.inv(Ta)
    U, s, Vt = np.linalg.svd(Fn)
    V = Vt.T
    U[:, 2] *= np.sign(np.linalg.det(U))  # the third columns multiply the zero singular value
    V[:, 2] *= np.sign(np.linalg.det(V))
    p0 = np.array([0, 0, 0, 0, 0, 0, s[1] / s[0]])
    ua, ub = homogeneous(x_a), homogeneous(x_b)

    def residuals(p):
        _, _, num, den = sampson_parts(Tb.T @ _rank2_from_params(U, V, p) @ Ta, ua, ub)
        with np.errstate(divide="ignore", invalid="ignore"):
            return num / np.sqrt(den)

    p, _ = lm_forward_differences(residuals, p0, unit_scaling=True)
    return _sign_normalize(Tb.T @ _rank2_from_params(U, V, p) @ Ta)


def lm_forward_differences(residuals, p0: np.ndarray, *, unit_scaling: bool = False,
                           max_nfev: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """MINPACK's lmder (Moré 1978) on ``residuals`` from p0, as scipy's
    ``least_squares(residuals, p0, method="lm", x_scale=1.0 if unit_scaling else "jac",
    max_nfev=max_nfev)`` runs it (scipy >= 1.16: ftol = xtol = gtol = 1e-8, at most max_nfev or 100
    per parameter residual evaluations, step factor 100) with its '2-point' Jacobian: column k is
    ``(r(p + h_k e_k) - r(p)) / h_k`` with ``h_k = sqrt(eps) sign(p_k) max(1, |p_k|)`` made exactly
    representable, and r(p) the residuals lmder evaluated there — the same iterations bit for bit
    (tests/test_epipolar.py), without least_squares' wrappers. -> (minimiser, residuals there)"""
    step = np.sqrt(np.finfo(float).eps)
    last: dict = {}

    def fun(p):
        last["key"], last["r"] = p.tobytes(), residuals(p)
        return last["r"]

    def jac(p):
        key = p.tobytes()
        if last.get("J_key") != key:  # leastsq's shape check and lmder's first call share one
            r0 = last["r"] if last.get("key") == key else residuals(p)
            h = step * ((p >= 0).astype(float) * 2 - 1) * np.maximum(1.0, np.abs(p))
            J = np.empty((len(r0), len(p)))
            for k in range(len(p)):
                q = np.copy(p)
                q[k] = p[k] + h[k]
                J[:, k] = (residuals(q) - r0) / ((p[k] + h[k]) - p[k])
            last["J_key"], last["J"] = key, J
        return last["J"].copy()

    return lmder(fun, jac, p0, unit_scaling=unit_scaling, max_nfev=max_nfev)


#: the stopping tolerances of :func:`lmder`: scipy ``least_squares(method="lm")``'s defaults (ftol =
#: xtol = gtol = 1e-8, at most 100 evaluations per parameter, step bound factor 100)
LM_TOLERANCE = 1e-8


def lmder(fun, jac, p0: np.ndarray, *, unit_scaling: bool = False,
          max_nfev: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """MINPACK's lmder (Moré 1978) through ``leastsq`` with ``least_squares(method="lm")``'s settings
    (:data:`LM_TOLERANCE`; ``x_scale=1.0`` with ``unit_scaling``, else scaling by the Jacobian's
    column norms; at most ``max_nfev`` or 100 per parameter evaluations), without its wrappers.
    fun: p (k,) -> residuals (N,); jac: p -> (N, k). -> (minimiser (k,), residuals there (N,))"""
    out = leastsq(fun, np.array(p0, float), Dfun=jac, full_output=True, ftol=LM_TOLERANCE, xtol=LM_TOLERANCE,
                  gtol=LM_TOLERANCE, maxfev=100 * len(p0) if max_nfev is None else int(max_nfev), factor=100.0,
                  diag=np.ones(len(p0)) if unit_scaling else None)
    return out[0], out[2]["fvec"]


def _homography_rows(xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """DLT rows (HZ Eq. 4.3, two per point) for x_b ~ H x_a. (..., N, 2) -> (..., 2N, 9)"""
    ua = homogeneous(xa)
    z = np.zeros_like(ua)
    r1 = np.concatenate([z, -ua, xb[..., 1:2] * ua], axis=-1)
    r2 = np.concatenate([ua, z, -xb[..., 0:1] * ua], axis=-1)
    return np.stack([r1, r2], axis=-2).reshape(ua.shape[:-2] + (-1, 9))


def _homography_fit(x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Normalised DLT, batched: (..., N, 2) x2 -> (..., 3, 3), ||H||_F = 1."""
    Ta = normalizing_transform(x_a)
    Tb = normalizing_transform(x_b)
    A = _homography_rows(apply_normalization(Ta, x_a), apply_normalization(Tb, x_b))
    Hn = _batch_null_vector(A).reshape(A.shape[:-2] + (3, 3))
    return _sign_normalize(np.linalg.solve(Tb, Hn @ Ta))


def homography_dlt(x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Normalised DLT for a homography ``x_b ~ H x_a``, HZ Algorithm 4.2.

    x_a, x_b: (N, 2), N >= 4 -> H (3, 3), ||H||_F = 1.
    """
    x_a, x_b, ok = _check_pairs(x_a, x_b, 4, "estimating a homography")
    return _homography_fit(x_a[ok], x_b[ok])


def transfer_distance(H: np.ndarray, x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Symmetric transfer distance (HZ Eq. 4.7, RMS of the two directions), px.

    H: (..., 3, 3); x_a, x_b: (N, 2) -> (..., N).
    """
    ua = homogeneous(x_a)
    ub = homogeneous(x_b)
    with np.errstate(divide="ignore", invalid="ignore"):
        fa = ua @ np.swapaxes(H, -1, -2)
        fa = fa[..., :2] / fa[..., 2:]
        Hinv = np.linalg.inv(H)
        fb = ub @ np.swapaxes(Hinv, -1, -2)
        fb = fb[..., :2] / fb[..., 2:]
        d2 = np.sum((fa - x_b) ** 2, axis=-1) + np.sum((fb - x_a) ** 2, axis=-1)
    return np.sqrt(0.5 * d2)


def ransac_homography(x_a: np.ndarray, x_b: np.ndarray, rng: np.random.Generator, threshold: float = 1.0,
                     confidence: float = 0.999, max_iters: int = 2000,
                     min_inliers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Robust homography ``x_b ~ H x_a``: RANSAC over 4-point DLT samples (MSAC score on the
    symmetric transfer distance), local optimisation, final DLT refit on the inliers.

    x_a, x_b: (N, 2), N >= 4. min_inliers: the fewest inliers a homography must have to be of
    use to the caller; the sampling then stops as soon as one with that many would have been
    found with ``confidence`` (HZ Eq. 4.18 with w = min_inliers / N, when no better model has
    been seen), and the best model found is returned whatever its count. Returns H (3, 3),
    inliers (N,) bool.
    Raises NotEnoughDataError with fewer than 4 matches or inliers.
    """
    x_a, x_b, ok = _check_pairs(x_a, x_b, 4, "estimating a homography")
    idx_ok = np.flatnonzero(ok)

    def error(H, a, b):
        with np.errstate(all="ignore"):
            singular = np.abs(np.linalg.det(H)) < 1e-15
        Hs = np.where(singular[..., None, None], np.eye(3), H)
        d = transfer_distance(Hs, a, b)
        return np.where(singular[..., None], np.inf, d)

    H, inl = _ransac(
        x_a[ok], x_b[ok], rng, threshold, confidence, max_iters, 4,
        _homography_fit, _homography_fit, error, min_inliers,
    )
    if H is None or inl.sum() < 4:
        raise NotEnoughDataError(
            f"RANSAC found fewer than 4 inlier matches for a homography among {len(idx_ok)}",
        )
    H = _homography_fit(x_a[ok][inl], x_b[ok][inl])
    inliers = np.zeros(len(x_a), bool)
    inliers[idx_ok] = inl
    return H, inliers


# ------------------------------------------------------------------------- plane + parallax

#: candidate epipoles of :func:`parallax_test`, each the meeting point of two parallax lines drawn
#: at random (the real matches and every null replicate draw the same number)
PARALLAX_CANDIDATES = 300
#: null replicates of :func:`parallax_test`: "no parallax" is rejected only when none of them
#: reaches the matches' own support, a Monte Carlo p-value of at most 1 / (this + 1) = 0.005
PARALLAX_REPLICATES = 199
#: a displacement off the homography shorter than this share of the points' extent is turned at
#: random by the null, a longer one (a false match) given another's endpoint (:func:`_null_replicates`)
PARALLAX_SHORT = 0.05
#: null replicates computed in one array expression (the sequential test stops between batches),
#: fewer when candidates x matches x replicates would exceed _PARALLAX_ELEMENTS (memory)
_PARALLAX_BATCH = 8
_PARALLAX_ELEMENTS = 2_000_000


@dataclass(frozen=True)
class ParallaxTest:
    """The result of :func:`parallax_test`.

    support: matches off the homography whose parallax points at the best candidate epipole;
    null_support: the largest support among the null replicates drawn; replicates: how many were
    drawn (fewer than :data:`PARALLAX_REPLICATES` when one reached ``support`` and the test
    stopped); p_value: the sequential Monte Carlo p-value (Besag & Clifford 1991: 1/b when the
    b-th replicate reached the support, else 1 / (PARALLAX_REPLICATES + 1)); epipole: (3,) the
    best epipole e' in image B, homogeneous, unit norm (NaN when there was no candidate);
    supporting: (N,) bool, the matches that support it.
    """

    support: int
    null_support: int
    replicates: int
    p_value: float
    epipole: np.ndarray
    supporting: np.ndarray

    @property
    def significant(self) -> bool:
        """No null replicate reached the support: parallax at p <= 1 / (PARALLAX_REPLICATES + 1)."""
        return self.replicates >= PARALLAX_REPLICATES and self.null_support < self.support

    def as_dict(self) -> dict:
        """The scalars, for a report (JSON)."""
        return {"support": int(self.support), "null_support": int(self.null_support),
                "replicates": int(self.replicates), "p_value": float(self.p_value),
                "significant": bool(self.significant)}


def _best_epipoles(Hx: np.ndarray, xb: np.ndarray, rng: np.random.Generator, threshold: float) -> tuple:
    """For B sets of N parallax vectors (Hx (N, 2) -> xb (B, N, 2)): the candidate epipole of the
    most support in each set, with that support. A candidate is the meeting point of two of the
    set's lines through H x_a and x_b (:data:`PARALLAX_CANDIDATES` pairs drawn from ``rng``); a
    match supports e' when x_b lies within ``threshold`` px of the line through H x_a and e' (its
    epipolar line under F = [e']_x H, HZ Result 13.6): ``|x_b . (e' x Hx)| = |e' . (Hx x x_b)|``
    (the triple product) over the norm of that line's normal.
    Returns (support (B,) int, epipole (B, 3) unit, supporting (B, N) bool)."""
    B, N = xb.shape[:2]
    L = np.cross(homogeneous(Hx)[None], homogeneous(xb))  # (B, N, 3): the parallax lines
    Lu = L / np.maximum(np.linalg.norm(L, axis=-1, keepdims=True), 1e-300)
    a = rng.integers(0, N, (B, PARALLAX_CANDIDATES))
    b = rng.integers(0, N, (B, PARALLAX_CANDIDATES))
    rows = np.arange(B)[:, None]
    E = np.cross(Lu[rows, a], Lu[rows, b])  # (B, M, 3)
    nE = np.linalg.norm(E, axis=-1)
    usable = (a != b) & (nE > 1e-9)  # two distinct lines that meet in one point
    E = E / np.where(usable, nE, 1.0)[..., None]
    num = np.abs(np.matmul(E, np.swapaxes(L, 1, 2)))  # (B, M, N): |e' . (Hx x x_b)|
    ex, ey, ew = (E[..., k, None] for k in range(3))
    # |(e' x Hx)_{1,2}|^2 with Hx = (hx, hy, 1): the normal of the line through e' and Hx
    den2 = (ey - ew * Hx[:, 1]) ** 2 + (ew * Hx[:, 0] - ex) ** 2
    inside = (num * num < threshold * threshold * den2) & usable[..., None]
    counts = inside.sum(axis=-1)  # (B, M)
    best = np.argmax(counts, axis=1)
    pick = np.arange(B)
    return counts[pick, best], E[pick, best], inside[pick, best]


def _null_replicates(Hx: np.ndarray, xb: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """``k`` null replicates (k, N, 2) of the matches off a homography, Hx (N, 2) -> xb (N, 2),
    under "no parallax": a displacement ``xb - Hx`` shorter than :data:`PARALLAX_SHORT` of the
    points' extent (noise beyond the threshold, a near miss) is turned by a uniform angle about
    Hx, which keeps its length (a short one supports a wide fan of epipoles); a longer one (a
    false match, its x_b anywhere in the image independently of x_a) takes the x_b of another
    long one at random, which keeps where in the image false matches fall (turning it would send
    it out of the image, and its line elsewhere than real false matches' lines go)."""
    v = xb - Hx
    extent = float(np.hypot(*(xb.max(axis=0) - xb.min(axis=0))))
    long = np.hypot(v[:, 0], v[:, 1]) >= PARALLAX_SHORT * extent
    th = rng.uniform(0.0, 2.0 * np.pi, (k, len(v)))
    c, sn = np.cos(th), np.sin(th)
    out = Hx + np.stack([c * v[:, 0] - sn * v[:, 1], sn * v[:, 0] + c * v[:, 1]], axis=-1)
    li = np.flatnonzero(long)
    if len(li) > 1:
        out[:, li] = xb[li][np.argsort(rng.random((k, len(li))), axis=1)]
    return out


def parallax_test(x_a: np.ndarray, x_b: np.ndarray, H: np.ndarray, rng: np.random.Generator,
                  threshold: float = 1.5) -> ParallaxTest:
    """Whether the matches a homography H (``x_b ~ H x_a``) does not explain carry parallax
    towards one epipole: then F is determined although H describes most of the matches (a
    dominant plane; Pollefeys, Verbiest & Van Gool, "Surviving dominant planes in uncalibrated
    structure and motion recovery", ECCV 2002; Chum, Werner & Matas, CVPR 2005). For a pure
    rotation or a planar scene it is not.

    Plane + parallax (HZ §13.3, Result 13.6, Algorithm 13.2): with F = [e']_x H, the line through
    H x_a and x_b of every match off the plane passes through the epipole e'. The statistic is
    the largest number of matches off H (symmetric transfer distance >= ``threshold``) whose
    x_b lies within ``threshold`` px of the line through H x_a and one candidate epipole (the
    meeting point of two such lines; :func:`_best_epipoles`). Its null distribution ("no
    parallax": every match off H is H's noise or a false match, whose displacement
    x_b - H x_a points anywhere) is drawn by the same statistic on replicates of the same
    matches with the directions destroyed and the rest kept (:func:`_null_replicates`: short
    displacements turned at random, long ones given each other's endpoints). The
    test is sequential (Besag & Clifford 1991): it stops at the first replicate that reaches the
    matches' own support; parallax is found when none of :data:`PARALLAX_REPLICATES` does
    (p <= 0.005). Assumes the displacements off H have no preferred direction under the null;
    a lens's distortion or a repeated texture gives them one, and may be read as parallax.

    x_a, x_b: (N, 2) matched pixels; H: (3, 3); rng: the draws (candidates and rotations);
    threshold: px, the pair's inlier threshold. Returns :class:`ParallaxTest`.
    """
    x_a = np.asarray(x_a, float)
    x_b = np.asarray(x_b, float)
    n = len(x_a)
    with np.errstate(all="ignore"):
        Hx = homogeneous(x_a) @ np.asarray(H, float).T
        Hx = Hx[:, :2] / Hx[:, 2:]
        off = (transfer_distance(H, x_a, x_b) >= threshold) & np.all(np.isfinite(Hx), axis=1)
    idx = np.flatnonzero(off)
    none = ParallaxTest(0, 0, 0, 1.0, np.full(3, np.nan), np.zeros(n, bool))
    if len(idx) < 3:
        return none
    Ho, xo = Hx[idx], x_b[idx]
    s, e, sup = _best_epipoles(Ho, xo[None], rng, threshold)
    support = int(s[0])
    supporting = np.zeros(n, bool)
    supporting[idx] = sup[0]
    drawn, null_max = 0, 0
    batch = int(np.clip(_PARALLAX_ELEMENTS // (PARALLAX_CANDIDATES * len(xo)), 1, _PARALLAX_BATCH))
    while drawn < PARALLAX_REPLICATES:
        k = min(batch, PARALLAX_REPLICATES - drawn)
        ns, _, _ = _best_epipoles(Ho, _null_replicates(Ho, xo, k, rng), rng, threshold)
        reached = np.flatnonzero(ns >= support)
        if len(reached):
            drawn += int(reached[0]) + 1
            null_max = max(null_max, int(ns[: reached[0] + 1].max()))
            return ParallaxTest(support, null_max, drawn, 1.0 / drawn, e[0], supporting)
        drawn += k
        null_max = max(null_max, int(ns.max()))
    return ParallaxTest(support, null_max, drawn, 1.0 / (PARALLAX_REPLICATES + 1), e[0], supporting)


def plane_parallax_fundamental(H: np.ndarray, epipole: np.ndarray) -> np.ndarray:
    """F = [e']_x H (HZ Result 13.6) for the homography H (3, 3) of a plane and the epipole e'
    (3,) in image B; (3, 3), unit Frobenius norm."""
    e = np.asarray(epipole, float)
    ex = np.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]])
    return frobenius_normalize(ex @ np.asarray(H, float))
