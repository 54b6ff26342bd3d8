"""Metric bundle adjustment with one shared K (the step after self-calibration).

Minimises the reprojection error in pixels over the shared intrinsics (fx, fy, cx, cy and
optionally the skew and radial k1, k2), every registered camera's pose and every point, with a
Levenberg–Marquardt with an analytic Jacobian and exact Schur-complement steps
(:func:`sfmcal.lm.schur_lm`), an optional robust (Huber) loss, and the gauge fixed by the first
camera's pose and one translation component (the largest) of the second camera.

Camera model (the same as :mod:`pipeline.reconstruction` and COLMAP's SIMPLE_RADIAL/OPENCV):
``u = (R X + t)[:2] / z``, ``u_d = u (1 + k1 r^2 + k2 r^4)`` with ``r = |u|`` (the polynomial radial
model of Hartley & Zisserman §7.4, on normalised coordinates), ``x = K [u_d, 1]``. k2 = 0 is COLMAP's
SIMPLE_RADIAL / OPENCV with k1 only; k1, k2 its RADIAL / OPENCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from sfmcal.errors import NotEnoughDataError
from sfmcal.lm import NEGLIGIBLE_CHI2, schur_lm

#: stop when an LM step lowers the robust cost by less than this fraction (the Huber IRLS then
#: creeps by ~1e-7 per iteration while K moves by < 0.01 px: measured on fountain-P11)
FTOL = 1e-7
#: ... or when it moves no intrinsic by more than this fraction of fx + fy (fx, fy, cx, cy, skew;
#: k1 absolute): 2e-3 px for 1000 px focal lengths (the reweighting then creeps on by ~5e-4 px
#: per iteration for tens of iterations: measured on fountain-P11)
K_XTOL = 1e-6
#: the initial Marquardt damping (relative to the normal matrix's diagonal): from a guess, and from
#: a state already near the optimum (the rerun after outlier removal, a reweighted rerun) — the
#: two values Madsen, Nielsen & Tingleff (*Methods for Non-Linear Least Squares Problems*, 2004,
#: §3.2) advise for a poor and a good starting point. Started near the optimum at 1e-3, the damping
#: holds the steps along the ill-conditioned directions (focal length against depth) short until
#: Nielsen's rule has shrunk it (at most 3x per step): ~6 extra iterations per rerun, measured on
#: Herz-Jesus-P8's metric adjustments (11 -> 5-6 iterations after outlier removal, K the same
#: to 1e-3 px).
LAM0_GUESS = 1e-3
LAM0_NEAR = 1e-6


@dataclass
class BundleResult:
    """K (3, 3); R (n, 3, 3); t (n, 3); points (m, 3); k1; rms_px before and after; inliers (n, m);
    converged: the (last) LM run stopped by its tolerances, not by ``max_nfev``; iterations: LM
    iterations of all runs; k2: the second radial coefficient (0 unless refined); cost: the final
    LM cost (robust if the loss is; the sum of squared residuals of the inliers for "linear");
    weights: (n, m) the observation weights the adjustment used (None: all 1); q_covariance: with
    ``covariance=True``, the estimated covariance (nq, nq) of the adjusted intrinsics q of
    :func:`intrinsics_map` at the (last) result (:func:`sfmcal.lm.schur_lm`), else None."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    k1: float
    rms_before: float
    rms_after: float
    inliers: np.ndarray
    converged: bool = True
    iterations: int = 0
    k2: float = 0.0
    cost: float = float("nan")
    weights: np.ndarray | None = None
    q_covariance: np.ndarray | None = None


def posed(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Which views have a pose: R (n, 3, 3), t (n, 3) (NaN rows unregistered) -> (n,) bool."""
    return np.all(np.isfinite(R), axis=(1, 2)) & np.all(np.isfinite(t), axis=1)


def decompose_metric_cameras(cameras: np.ndarray, K: np.ndarray):
    """``K [R | t]`` cameras (n, 3, 4) -> R (n, 3, 3) orthonormalised, t (n, 3)."""
    M = np.linalg.solve(K, cameras)
    A = M[:, :, :3]
    s = np.cbrt(np.linalg.det(A))
    M = M / s[:, None, None]
    U, _, Vt = np.linalg.svd(M[:, :, :3])
    R = U @ Vt
    return R, M[:, :, 3]


def project(K, k1, R, t, X, k2: float = 0.0):
    """Pixels of points X (L, 3) in cameras R (L, 3, 3), t (L, 3). -> (L, 2), depth (L,)"""
    z = np.einsum("lj,lj->l", R[:, 2], X) + t[:, 2]
    return project_with_jacobian(K, k1, R, t, X, with_jacobian=False, k2=k2), z


def project_with_jacobian(K, k1, R, t, X, refine_skew: bool = False, refine_k1: bool = False,
                          with_jacobian: bool = True, *, k2: float = 0.0, refine_k2: bool = False):
    """Pixels of points X (L, 3) in cameras R (L, 3, 3), t (L, 3) (the model of :func:`project`)
    and, with ``with_jacobian``, the analytic derivatives:

    Jg (L, 2, ni): by (fx, fy, cx, cy[, skew][, k1][, k2]); Jc (L, 2, 6): by the camera's left rotation
    update w (``R <- exp([w]x) R``, at w = 0) and its translation; Jp (L, 2, 3): by the point.
    The 2 x 2 and 2 x 3 products per observation are written out entry by entry on (L,) arrays
    (2x faster than stacked matmuls of such small matrices at L = 10 000; equal to rounding).
    Returns x (L, 2), or (x, Jg, Jc, Jp).
    """
    RX = np.matmul(R, X[:, :, None])[:, :, 0]
    Y = RX + t
    iz = 1.0 / Y[:, 2]
    u0, u1 = Y[:, 0] * iz, Y[:, 1] * iz
    r2 = u0 * u0 + u1 * u1
    dist = 1.0 + k1 * r2 + k2 * r2 * r2
    d0, d1 = u0 * dist, u1 * dist  # the distorted normalised point ud
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    L = len(X)
    x = np.empty((L, 2))
    x[:, 0] = d0 * fx + d1 * s + K[0, 2]
    x[:, 1] = d1 * fy + K[1, 2]
    if not with_jacobian:
        return x
    # d pixel / d Y = A D E: A = [[fx, s], [0, fy]]; D = d ud / d u = dist I + c u u^T with
    # c = 2 k1 + 4 k2 r^2; E = d u / d Y = (1 / z) [[1, 0, -u0], [0, 1, -u1]]
    c = 2.0 * k1 + 4.0 * k2 * r2
    D00, D01, D11 = dist + c * u0 * u0, c * u0 * u1, dist + c * u1 * u1
    M = ((fx * D00 + s * D01, fx * D01 + s * D11), (fy * D01, fy * D11))  # A D, row by row
    JY = np.empty((L, 2, 3))
    Jc = np.empty((L, 2, 6))
    a0, a1, a2 = RX[:, 0], RX[:, 1], RX[:, 2]
    for i, (m0, m1) in enumerate(M):
        j0, j1, j2 = m0 * iz, m1 * iz, -(m0 * u0 + m1 * u1) * iz
        JY[:, i, 0], JY[:, i, 1], JY[:, i, 2] = j0, j1, j2
        # dY = w x RX = -[RX]x w: the rotation columns are -JY [RX]x
        Jc[:, i, 0], Jc[:, i, 1], Jc[:, i, 2] = j2 * a1 - j1 * a2, j0 * a2 - j2 * a0, j1 * a0 - j0 * a1
    Jc[:, :, 3:] = JY  # dY = dt
    Jp = JY @ R
    return x, _intrinsics_jacobian(d0, d1, u0, u1, r2, fx, s, fy, refine_skew, refine_k1, refine_k2), Jc, Jp


def _intrinsics_jacobian(d0, d1, u0, u1, r2, fx, s, fy, refine_skew: bool, refine_k1: bool, refine_k2: bool):
    """Jg (L, 2, ni) of :func:`project_with_jacobian` from the distorted point (d0, d1), the
    undistorted one (u0, u1) and r2 (each (L,)) and fx, skew s, fy."""
    Jg = np.zeros((len(d0), 2, 4 + int(refine_skew) + int(refine_k1) + int(refine_k2)))
    Jg[:, 0, 0], Jg[:, 1, 1], Jg[:, 0, 2], Jg[:, 1, 3] = d0, d1, 1.0, 1.0
    k = 4
    if refine_skew:
        Jg[:, 0, k] = d1
        k += 1
    for on, rp in ((refine_k1, r2), (refine_k2, r2 * r2)):  # d ud / d k1 = u r^2, d ud / d k2 = u r^4
        if on:
            e0, e1 = u0 * rp, u1 * rp
            Jg[:, 0, k], Jg[:, 1, k] = fx * e0 + s * e1, fy * e1
            k += 1
    return Jg


def intrinsics_map(K: np.ndarray, k1: float, *, refine_skew: bool = False, refine_k1: bool = False,
                   square_pixels: bool = False, fix_principal_point: bool = False, fix_focal: bool = False,
                   k2: float = 0.0, refine_k2: bool = False):
    """The intrinsics the BA adjusts, as an affine map onto the full vector
    ``(fx, fy, cx, cy[, skew][, k1][, k2])`` of :func:`project_with_jacobian`: ``full = A @ q + b``.

    square_pixels ties fx = fy (one focal length, their mean to start); fix_principal_point holds
    (cx, cy) at K's; fix_focal holds (fx, fy) at K's (a two-view start of
    :mod:`sfmcal.incremental`, where the focal length is barely determined).
    K: (3, 3), k1: float -> q0 (nq,), A (nf, nq), b (nf,).
    """
    full = ([K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + ([K[0, 1]] if refine_skew else []) + ([k1] if refine_k1 else [])
            + ([k2] if refine_k2 else []))
    nf = len(full)
    cols, q0 = [], []
    if fix_focal:
        pass
    elif square_pixels:
        cols.append(np.eye(nf)[0] + np.eye(nf)[1])
        q0.append(0.5 * (full[0] + full[1]))
    else:
        cols += [np.eye(nf)[0], np.eye(nf)[1]]
        q0 += full[:2]
    if not fix_principal_point:
        cols += [np.eye(nf)[2], np.eye(nf)[3]]
        q0 += full[2:4]
    for k in range(4, nf):
        cols.append(np.eye(nf)[k])
        q0.append(full[k])
    A = np.stack(cols, axis=1) if cols else np.zeros((nf, 0))
    b = np.zeros(nf)
    if fix_focal:
        b[:2] = full[:2]
    if fix_principal_point:
        b[2:4] = full[2:4]
    return np.asarray(q0, float), A, b


@dataclass
class _Round:
    """One adjustment round's observations and parameterisation, for :func:`sfmcal.lm.schur_lm`
    (the sparse LM of Hartley & Zisserman §A6.3 / Triggs et al., "Bundle Adjustment — A Modern
    Synthesis", §6: one camera block and one point block per observation).

    obs: (L, 2) observed px; w: (L, 1) weights; cslot, pslot: (L,) camera and point slots;
    A (nf, nq), b (nf,): :func:`intrinsics_map`'s affine map of the adjusted intrinsics q; k1, k2:
    the radial coefficients held when not refined; the refine_* flags of :func:`bundle_adjust`.
    The LM state is (q (nq,), R (c, 3, 3), t (c, 3), X (p, 3)).
    """

    obs: np.ndarray
    w: np.ndarray
    cslot: np.ndarray
    pslot: np.ndarray
    A: np.ndarray
    b: np.ndarray
    k1: float
    k2: float
    refine_skew: bool
    refine_k1: bool
    refine_k2: bool

    def kmat(self, q):
        """q (nq,) -> K (3, 3), k1, k2."""
        kv = self.A @ q + self.b
        Kp = np.eye(3)
        Kp[0, 0], Kp[1, 1], Kp[0, 2], Kp[1, 2] = kv[:4]
        if self.refine_skew:
            Kp[0, 1] = kv[4]
        return (Kp, (kv[4 + int(self.refine_skew)] if self.refine_k1 else self.k1),
                (kv[-1] if self.refine_k2 else self.k2))

    def evaluate(self, state, with_jacobian):
        """Weighted residuals r (L, 2), with the Jacobians (L, 2, nq), (L, 2, 6), (L, 2, 3)."""
        q, Rs, ts, Xs = state
        Kp, k1p, k2p = self.kmat(q)
        out = project_with_jacobian(Kp, k1p, Rs[self.cslot], ts[self.cslot], Xs[self.pslot], self.refine_skew,
                                    self.refine_k1, with_jacobian, k2=k2p, refine_k2=self.refine_k2)
        w, obs = self.w, self.obs
        if not with_jacobian:
            return w * (out - obs)
        w3 = w[:, :, None]
        return (w * (out[0] - obs), w3 * (out[1] @ self.A), w3 * out[2], w3 * out[3])

    @staticmethod
    def update(state, dg, dc, dp):
        """The LM step: q + dg, ``R <- exp([w]x) R``, t + dt, X + dp."""
        kv, Rs, ts, Xs = state
        return (kv + dg, Rotation.from_rotvec(dc[:, :3]).as_matrix() @ Rs, ts + dc[:, 3:], Xs + dp)


@dataclass
class _RoundResult:
    """The outcome of :func:`_adjust_round`: K (3, 3), k (k1, k2), R (c, 3, 3), t (c, 3), X (p, 3)
    of the points ``pts`` (p,); rms before and after (px, unweighted); ci, pj (L,) the observations
    and err (L,) their final (weighted) error norms; the LM's converged, iterations, cost; q_cov its
    covariance of q, or None."""

    K: np.ndarray
    k: tuple
    R: np.ndarray
    t: np.ndarray
    X: np.ndarray
    pts: np.ndarray
    rms_before: float
    rms_after: float
    ci: np.ndarray
    pj: np.ndarray
    err: np.ndarray
    converged: bool
    iterations: int
    cost: float
    q_cov: np.ndarray | None = None


def _prepare(K, R, t, points, tracks, weights):
    """:func:`bundle_adjust`'s inputs checked: K normalised (3, 3); copies of R (n, 3, 3), t (n, 3),
    X (m, 3); tracks (n, m, 2); vis (n, m) the usable observations; cams (c,) the registered views
    and slot (n,) their index among them (-1 elsewhere); W (n, m) the weights (all 1 if None)."""
    K = np.asarray(K, float) / K[2, 2]
    R = np.asarray(R, float).copy()
    t = np.asarray(t, float).copy()
    X = np.asarray(points, float).copy()
    tracks = np.asarray(tracks, float)
    n, m = tracks.shape[:2]
    cam_ok = posed(R, t)
    pt_ok = np.all(np.isfinite(X), axis=1)
    vis = np.all(np.isfinite(tracks), axis=-1) & cam_ok[:, None] & pt_ok[None, :]
    cams = np.flatnonzero(cam_ok)
    if len(cams) < 2 or vis.sum() < 10:
        raise NotEnoughDataError("bundle adjustment needs at least 2 registered views and 10 observations")
    slot = -np.ones(n, np.int64)
    slot[cams] = np.arange(len(cams))
    if weights is None:
        W = np.ones((n, m))
    else:
        W = np.asarray(weights, float)
        if W.shape != (n, m) or not np.all(np.isfinite(W[vis]) & (W[vis] > 0)):
            raise ValueError(f"weights must be ({n}, {m}) positive where observed, got {W.shape}")
    return K, R, t, X, tracks, vis, cams, slot, W


def _adjust_round(tracks, W, slot, n_cams: int, vis, X, K, k, Rc, tc, flags: dict, loss: str, f_scale: float,
                  max_nfev: int, chi2_tol: float = 0.0, covariance: bool = False,
                  lam0: float = LAM0_GUESS, decide_above: float | None = None) -> _RoundResult:
    """One LM adjustment (HZ §A6.3) of the observations ``vis`` (n, m) of tracks (n, m, 2) with
    weights W (n, m): intrinsics from K (3, 3) and k = (k1, k2), the registered views' poses Rc
    (c, 3, 3), tc (c, 3) (``slot`` (n,) their index), the observed points of X (m, 3).
    flags: the intrinsics options of :func:`intrinsics_map`. The gauge (7 dof): the first camera's
    pose and the largest translation component of the second's, held. chi2_tol: :func:`sfmcal.lm.schur_lm`'s
    chi-square stopping rule (0: off); covariance: also q's covariance. Returns a :class:`_RoundResult`."""
    k1, k2 = k
    m = tracks.shape[1]
    ci, pj = np.nonzero(vis)
    obs = tracks[ci, pj]
    w = W[ci, pj][:, None]
    cslot = slot[ci]
    pts = np.flatnonzero(vis.any(axis=0))
    pt_index = -np.ones(m, np.int64)
    pt_index[pts] = np.arange(len(pts))
    pslot = pt_index[pj]
    nc = n_cams
    nk = int(flags["refine_k1"]) + int(flags["refine_k2"])
    q0, A, b = intrinsics_map(K, k1, **flags, k2=k2)
    ni = len(q0)
    fixed = np.zeros(ni + 6 * nc, bool)
    fixed[ni:ni + 6] = True  # the first camera's rotation and translation
    fixed[ni + 6 + 3 + int(np.argmax(np.abs(tc[1] - tc[0])))] = True  # and the scale
    rnd = _Round(obs, w, cslot, pslot, A, b, k1, k2, flags["refine_skew"], flags["refine_k1"], flags["refine_k2"])
    state0 = (q0, Rc, tc, X[pts])
    r0 = rnd.evaluate(state0, False)
    out = schur_lm(rnd.evaluate, rnd.update, state0, cslot, pslot, ni, 6, nc, len(pts), fixed=fixed,
                   loss=loss, f_scale=f_scale, max_iterations=max_nfev, ftol=FTOL, lam0=lam0,
                   global_scale=np.r_[[abs(K[0, 0]) + abs(K[1, 1])] * (ni - nk), [1.0] * nk],
                   global_xtol=K_XTOL, chi2_tol=chi2_tol, covariance=covariance,
                   decision=None if decide_above is None else lambda r: np.einsum("li,li->l", r, r) > decide_above**2)
    kv, Rs, ts, Xs = out.state
    Kp, k1p, k2p = rnd.kmat(kv)
    rms0 = float(np.sqrt(np.mean((r0 / w)**2)))
    rms1 = float(np.sqrt(np.mean((out.residuals / w)**2)))
    err = np.linalg.norm(out.residuals, axis=1)  # weighted: in pixels of a sigma_ref observation
    return _RoundResult(Kp, (k1p, k2p), Rs, ts, Xs, pts, rms0, rms1, ci, pj, err, out.converged, out.iterations,
                        out.cost, out.global_covariance)


def bundle_adjust(K, R, t, points, tracks, *, refine_skew: bool = False, refine_k1: bool = False,
                  square_pixels: bool = False, fix_principal_point: bool = False, fix_focal: bool = False,
                  loss: str = "linear", f_scale: float = 1.0, max_nfev: int = 100,
                  outlier_threshold: float | None = None, refine_k2: bool = False, k1: float = 0.0,
                  k2: float = 0.0, weights: np.ndarray | None = None, chi2_tol: float = 0.0,
                  covariance: bool = False, lam0: float = LAM0_GUESS, outliers_at_start: bool = False) -> BundleResult:
    """Metric BA with a shared K, by Levenberg–Marquardt with exact Schur-complement steps
    (:func:`sfmcal.lm.schur_lm`) and an analytic Jacobian.

    K: (3, 3) initial; R: (n, 3, 3), t: (n, 3) initial poses (NaN rows = unregistered, kept out);
    points: (m, 3) initial (NaN = not triangulated, kept out); tracks: (n, m, 2) pixels, NaN
    where unseen. refine_skew / refine_k1 / refine_k2: also adjust K[0, 1] / the radial k1 / k2
    (k1, k2: their starting values; a coefficient not refined is held at its value).
    square_pixels: one focal length (fx = fy); fix_principal_point: hold (cx, cy) at K's — the
    assumptions a critical motion needs (:mod:`sfmcal.constrained`); fix_focal: hold fx, fy; see
    :func:`intrinsics_map`.
    loss, f_scale: "linear" or "huber" (Huber on each observation's residual norm, f_scale px).
    max_nfev: the most Jacobian evaluations (LM iterations) per adjustment.
    outlier_threshold: if given, observations with a final error above it (px) are removed and
    the adjustment is run once more; the first round then stops on the chi-square rule (below)
    or once the outliers it decides have settled (:data:`sfmcal.lm.SETTLED_STEPS` steps unchanged).
    weights: (n, m) positive, or None (all 1): each observation's residual is multiplied by its
    weight before the loss (a weighted least squares, HZ §A6.1: weight = sigma_ref / sigma of that
    observation, so residuals stay in pixels of an observation of noise sigma_ref and ``f_scale``,
    ``outlier_threshold`` keep their meaning). ``rms_before``/``rms_after`` are unweighted.
    chi2_tol: if > 0, an adjustment also stops once two steps in a row lower chi-square (the cost
    over the residual variance) by less than this (:func:`sfmcal.lm.schur_lm`; Numerical Recipes
    §15.5): for adjustments whose result only needs to be right to within the noise.
    covariance: also return the adjusted intrinsics' estimated covariance (``q_covariance``).
    lam0: the initial damping, :data:`LAM0_GUESS` (default) or :data:`LAM0_NEAR` when the start is
    an optimum of a nearby problem (the rerun after outlier removal always starts with LAM0_NEAR).
    outliers_at_start: with ``outlier_threshold``, when the start is already a robust optimum of
    these tracks with their outliers removed (a reweighting: only ``weights`` changed): the
    outliers are decided by the errors at the start under ``weights``, and one round adjusts the
    rest. The first round would only re-admit the outliers, travel to the optimum they pull towards
    and decide them there (measured on Herz-Jesus-P8: 6-7 iterations of ~12 per reweighting).
    Rotations are updated on the left, ``R <- exp([w]x) R``; the gauge (7 dof) is fixed by the
    first registered camera's pose and one translation component (the largest) of the second's.
    Raises NotEnoughDataError with fewer than 2 cameras or 10 observations.
    """
    K, R, t, X, tracks, vis, cams, slot, W = _prepare(K, R, t, points, tracks, weights)
    inliers = vis.copy()
    flags = dict(refine_skew=refine_skew, refine_k1=refine_k1, square_pixels=square_pixels,
                 fix_principal_point=fix_principal_point, fix_focal=fix_focal, refine_k2=refine_k2)
    lm = dict(loss=loss, f_scale=f_scale, max_nfev=max_nfev, chi2_tol=chi2_tol, covariance=covariance)

    def run(inl, X, K, k, Rc, tc, **kw):
        return _adjust_round(tracks, W, slot, len(cams), inl, X, K, k, Rc, tc, flags, **kw)

    rms0, its, last = _rounds(run, inliers, X, K, (k1, k2), R[cams], t[cams], lm, outlier_threshold,
                              outliers_at_start, lam0)
    R_out, t_out, X_out = R.copy(), t.copy(), X.copy()
    R_out[cams], t_out[cams] = last.R, last.t
    X_out[:] = np.nan
    X_out[last.pts] = last.X
    return BundleResult(last.K, R_out, t_out, X_out, float(last.k[0]), rms0, last.rms_after, inliers,
                        bool(last.converged), int(its), float(last.k[1]), float(last.cost),
                        None if weights is None else W, last.q_cov)


def _rounds(run, inliers, X, K, k, Rc, tc, lm: dict, outlier_threshold, outliers_at_start: bool, lam0: float):
    """The rounds of :func:`bundle_adjust` (``run``: :func:`_adjust_round` of its tracks and options):
    one; with an outlier bound, the observations above it dropped (``inliers`` (n, m) and X (m, 3)
    updated in place) and a second. Returns (RMS before, iterations, the last _RoundResult)."""
    # with an outlier bound the first round only decides the outliers and starts the second (run always, as
    # asked): it stops on a negligible chi-square decrease (NEGLIGIBLE_CHI2, Numerical Recipes §15.5)
    early = outlier_threshold is not None and lm["chi2_tol"] < NEGLIGIBLE_CHI2
    # outliers decided at the start: a round of no iterations is the start's errors under the weights
    at_start = outlier_threshold is not None and outliers_at_start
    # ... or once the outliers it decides stop changing (sfmcal.lm.SETTLED_STEPS steps in a row)
    one = run(inliers, X, K, k, Rc, tc, **dict(lm, chi2_tol=NEGLIGIBLE_CHI2 if early else lm["chi2_tol"],
                                               max_nfev=0 if at_start else lm["max_nfev"],
                                               covariance=lm["covariance"] and not at_start), lam0=lam0,
              decide_above=None if at_start else outlier_threshold)
    its, last = one.iterations, one
    if outlier_threshold is not None and (early or at_start or np.any(one.err > outlier_threshold)):
        # outlier removal: the observations above the threshold dropped, the adjustment run again
        out = one.err > outlier_threshold
        inliers[one.ci[out], one.pj[out]] = False
        X[one.pts] = one.X
        last = run(inliers, X, one.K, one.k, one.R, one.t, **lm, lam0=lam0 if at_start else LAM0_NEAR)
        its += last.iterations
    return one.rms_before, its, last
