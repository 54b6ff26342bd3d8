"""Levenberg–Marquardt for bundle adjustment: exact steps by the Schur complement.

Both bundle adjustments of sfmcal (the projective one of :mod:`sfmcal.projective` and the metric
one of :mod:`sfmcal.bundle`) minimise a sum of squared 2-vector residuals, one per observation of
point ``p`` in camera ``c``, that depends on a few *global* parameters (the shared intrinsics),
on the camera's parameters and on the point's three. The normal equations then have the
classic arrow shape (Triggs et al., *Bundle Adjustment — A Modern Synthesis*, 2000, §6;
Hartley & Zisserman §A6.3): eliminating the 3×3 point blocks leaves a small dense system in the
global + camera parameters (the reduced camera system), which is solved exactly. Exact steps
matter here: near-critical camera motions make the cost a long, flat, curved valley in which the
inexact (LSMR) trust-region steps of scipy's sparse ``least_squares`` stall far from the minimum
(measured on fountain-P11: docs/BENCHMARKS.md §3).

The robust loss is Huber on the norm of each observation's residual, by iteratively reweighted
least squares: weight ``w = min(1, f_scale / |r|)``, cost ``sum rho(|r|)`` with
``rho(s) = s^2`` for ``s <= f_scale`` and ``2 f_scale s - f_scale^2`` beyond.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits


#: observation pairs gathered at once by :meth:`_Layout.schur_product`: two (p, 3 x this) arrays,
#: 2 x 26 MB for the projective adjustment's 11 camera parameters
PAIR_CHUNK = 100_000
#: a decrease of chi-square (the cost over the residual variance) much below 1 is not statistically
#: meaningful (Press et al., *Numerical Recipes*, §15.5): the ``chi2_tol`` of :func:`schur_lm` for the
#: adjustments whose result only needs to be right to within the noise (their callers say why)
NEGLIGIBLE_CHI2 = 0.1


@dataclass
class LMResult:
    """state: the final parameters (whatever the caller's ``update`` returns); cost: final robust
    cost; iterations: Jacobian evaluations; converged: a stopping rule of :func:`schur_lm` ended it
    (not the iteration limit); residuals: (L, 2) final residuals; global_covariance: with
    ``covariance=True``, (n_global, n_global) the estimated covariance of the global parameters at
    the final state (:func:`_global_covariance`; NaN rows for held ones), else None."""

    state: object
    cost: float
    iterations: int
    converged: bool
    residuals: np.ndarray
    global_covariance: np.ndarray | None = None


def robust_cost(r: np.ndarray, loss: str, f_scale: float) -> float:
    """Sum over observations of rho(|r_o|); r: (L, 2). ``loss`` is "linear" or "huber"."""
    s2 = np.einsum("li,li->l", r, r)
    if loss == "linear":
        return float(s2.sum())
    s = np.sqrt(s2)
    return float(np.where(s <= f_scale, s2, 2.0 * f_scale * s - f_scale**2).sum())


# The per-observation products below are stacked matmuls (numpy's loop over the stack of small
# matrices) rather than broadcast products or einsum: measured on Herz-Jesus-P8, the projective
# stage's CPU 3.38 -> 3.04 s and the metric stage's 3.98 -> 3.04 s; the sums are the same to
# rounding, in another order (docs/BENCHMARKS.md §9, 2026-12-22 evening).


def _weights(r: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
    """IRLS weights (L,) of the Huber loss (all ones for "linear")."""
    if loss == "linear":
        return np.ones(len(r))
    s = np.linalg.norm(r, axis=1)
    return np.minimum(1.0, f_scale / np.maximum(s, 1e-300))


def _gram(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Per-observation ``A_l^T B_l`` for A (L, 2, a), B (L, 2, b) -> (L, a, b): one stacked matmul
    (numpy's own loop over the stack: 5x faster than two broadcast outer products for a = 12,
    b = 3, which allocate three (L, a, b) temporaries; equal to rounding)."""
    return np.matmul(A.transpose(0, 2, 1), B)


def _tvec(A: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Per-observation ``A_l^T e_l`` for A (L, 2, a), e (L, 2) -> (L, a)."""
    return A[:, 0, :] * e[:, 0, None] + A[:, 1, :] * e[:, 1, None]


def schur_layout(cam_idx: np.ndarray, pt_idx: np.ndarray, n_global: int, n_cam_params: int, n_cams: int,
                 n_points: int) -> "_Layout":
    """The index arrays of a :func:`schur_lm` problem (:class:`_Layout`): cam_idx, pt_idx (L,)
    int, the sizes as :func:`schur_lm` takes them. Depends on the observation pattern only, so
    problems with the same pattern can share one (``schur_lm(..., layout=)``)."""
    return _Layout(np.asarray(cam_idx, np.int64), np.asarray(pt_idx, np.int64), n_global, n_cam_params, n_cams,
                   n_points)


class _Layout:
    """Index arrays of one :func:`schur_lm` problem, built once (not at every iteration).

    ccols (L, q): the reduced-system column of each observation's global + camera parameters;
    order (L,): the observations sorted by camera, bounds (n_cams + 1,) each camera's slice of it;
    pair_a, pair_b (M,): every ordered pair of observations of one point whose cameras satisfy
    ``cam(a) <= cam(b)``, sorted by that camera pair, with pair_cams (S, 2) the camera pairs and
    pair_bounds (S + 1,) their slices (the blocks of the Schur complement that are not zero)."""

    def __init__(self, cam_idx: np.ndarray, pt_idx: np.ndarray, n_global: int, n_cam_params: int,
                 n_cams: int, n_points: int):
        L = len(cam_idx)
        self.n_global, self.n_cam_params, self.n_cams, self.n_points = n_global, n_cam_params, n_cams, n_points
        self.nc = n_global + n_cams * n_cam_params
        self.q = n_global + n_cam_params
        self.cam_idx, self.pt_idx = cam_idx, pt_idx
        self.ccols = np.concatenate([np.broadcast_to(np.arange(n_global), (L, n_global)),
                                     n_global + n_cam_params * cam_idx[:, None] + np.arange(n_cam_params)], axis=1)
        self.order = np.argsort(cam_idx, kind="stable")
        self.bounds = np.r_[0, np.cumsum(np.bincount(cam_idx, minlength=n_cams))]
        self.cam_cols = n_global + n_cam_params * np.arange(n_cams)[:, None] + np.arange(n_cam_params)
        self.pt_flat3 = (3 * pt_idx[:, None] + np.arange(3)).reshape(-1)
        self.pt_flat9 = (9 * pt_idx[:, None] + np.arange(9)).reshape(-1)
        # each observation's (camera, global row, camera column) in the global x camera blocks
        self.gc_flat = (cam_idx[:, None, None] * (n_global * n_cam_params)
                        + np.arange(n_global * n_cam_params).reshape(n_global, n_cam_params)).reshape(-1)
        self._pairs_of_points()
        self._buffers: tuple[np.ndarray, np.ndarray] | None = None  # schur_product's (_gather_buffers)

    def fits(self, cam_idx: np.ndarray, pt_idx: np.ndarray, n_global: int, n_cam_params: int, n_cams: int,
             n_points: int) -> bool:
        """Whether this is the layout of that problem (the same observations and sizes)."""
        return ((self.n_global, self.n_cam_params, self.n_cams, self.n_points) == (n_global, n_cam_params, n_cams,
                                                                                   n_points)
                and np.array_equal(self.cam_idx, cam_idx) and np.array_equal(self.pt_idx, pt_idx))

    def _pairs_of_points(self) -> None:
        """The observation pairs of every point (k^2 for a point seen k times), kept where the
        first camera is not after the second and grouped by camera pair."""
        by_pt = np.argsort(self.pt_idx, kind="stable")
        k = np.bincount(self.pt_idx, minlength=self.n_points)
        start = np.r_[0, np.cumsum(k)[:-1]]
        kk = k[self.pt_idx[by_pt]]  # each sorted observation's point's count
        a = np.repeat(by_pt, kk)
        first = np.repeat(start[self.pt_idx[by_pt]], kk)  # its point's first sorted position
        within = np.arange(len(a)) - np.repeat(np.cumsum(kk) - kk, kk)
        b = by_pt[first + within]
        ca, cb = self.cam_idx[a], self.cam_idx[b]
        keep = ca <= cb
        a, b, key = a[keep], b[keep], (ca * self.n_cams + cb)[keep]
        o = np.argsort(key, kind="stable")
        self.pair_a, self.pair_b, key = a[o], b[o], key[o]
        cuts = np.flatnonzero(np.diff(key)) + 1
        self.pair_bounds = np.r_[0, cuts, len(key)].tolist()
        first_keys = key[self.pair_bounds[:-1]] if len(key) else key
        self.pair_cams = np.stack([first_keys // self.n_cams, first_keys % self.n_cams], axis=1).tolist()
        # runs of camera pairs of at most PAIR_CHUNK observation pairs (one camera pair may exceed it)
        ends = self.pair_bounds[1:]
        chunks, s0 = [], 0
        while s0 < len(ends):
            s1 = max(s0 + 1, int(np.searchsorted(ends, self.pair_bounds[s0] + PAIR_CHUNK, side="right")))
            chunks.append((s0, s1))
            s0 = s1
        self.pair_chunks = chunks

    def camera_block(self, A: np.ndarray) -> np.ndarray:
        """``U = sum_l A_l^T A_l`` placed at the observations' columns, (nc, nc), for A (L, 2, q):
        one BLAS product per camera over its observations (U is block diagonal in the cameras,
        plus the global rows and columns)."""
        g, q = self.n_global, self.q
        As = A[self.order]
        M = np.zeros((self.n_cams, q, q))
        for c in range(self.n_cams):
            lo, hi = self.bounds[c], self.bounds[c + 1]
            if hi > lo:
                blk = As[lo:hi].reshape(-1, q)
                M[c] = blk.T @ blk
        U = np.zeros((self.nc, self.nc))
        U[:g, :g] = M[:, :g, :g].sum(axis=0)
        cam = self.cam_cols
        U[cam[:, :, None], cam[:, None, :]] = M[:, g:, g:]
        if g:
            U[:g, cam.reshape(-1)] = np.swapaxes(M[:, :g, g:], 0, 1).reshape(g, -1)
            U[cam.reshape(-1), :g] = M[:, g:, :g].reshape(-1, g)
        return U

    def schur_product(self, G: np.ndarray, W: np.ndarray) -> np.ndarray:
        """``sum_p W_p V_p^-1 W_p^T`` (nc, nc) from G = W V^-1 and W per observation (L, q, 3).

        Global x global and global x camera blocks from each point's sum over its observations;
        camera x camera blocks by one BLAS product per camera pair that shares points (over the
        pairs of observations of those points), mirrored below the diagonal (Triggs et al. 2000,
        §6.1: the reduced camera system is sparse in the camera pairs)."""
        g, p = self.n_global, self.n_cam_params
        S = np.zeros((self.nc, self.nc))
        # camera-side rows last: (L, 3, p), so that one gather along the first axis gives a chunk's
        # pairs as a contiguous (3 n, p) with each camera pair's rows contiguous (BLAS on views)
        Gc = np.ascontiguousarray(G[:, g:, :].transpose(0, 2, 1))
        Wc = np.ascontiguousarray(W[:, g:, :].transpose(0, 2, 1))
        bounds, cams = self.pair_bounds, self.pair_cams
        X_buf, Y_buf = self._gather_buffers(p)
        for s0, s1 in self.pair_chunks:
            lo0, hi0 = bounds[s0], bounds[s1]
            X = np.take(Gc, self.pair_a[lo0:hi0], axis=0, out=X_buf[:hi0 - lo0]).reshape(-1, p)
            Y = np.take(Wc, self.pair_b[lo0:hi0], axis=0, out=Y_buf[:hi0 - lo0]).reshape(-1, p)
            for s in range(s0, s1):
                lo, hi = 3 * (bounds[s] - lo0), 3 * (bounds[s + 1] - lo0)
                blk = X[lo:hi].T @ Y[lo:hi]
                c1, c2 = cams[s]
                r1, r2 = g + p * c1, g + p * c2
                S[r1:r1 + p, r2:r2 + p] = blk
                if c1 != c2:
                    S[r2:r2 + p, r1:r1 + p] = blk.T
        if g:
            Gg = self.point_sums(G[:, :g, :])  # (P, g, 3): sum over the point's observations
            Wg = self.point_sums(W[:, :g, :])
            S[:g, :g] = Gg.transpose(1, 0, 2).reshape(g, -1) @ Wg.transpose(1, 0, 2).reshape(g, -1).T
            # global x camera: observation l of camera c adds Gg_p W_l^T, summed per camera
            gc = np.matmul(Gg[self.pt_idx], Wc)  # (L, g, p)
            blocks = np.bincount(self.gc_flat, weights=gc.reshape(-1), minlength=self.n_cams * g * p).reshape(self.n_cams, g, p)
            cam = self.cam_cols.reshape(-1)
            S[:g, cam] = np.swapaxes(blocks, 0, 1).reshape(g, -1)
            S[cam, :g] = S[:g, cam].T
        return S

    def _gather_buffers(self, p: int) -> tuple[np.ndarray, np.ndarray]:
        """Two (largest chunk, 3, p) buffers for :meth:`schur_product`'s gathers, allocated once per
        layout (one :func:`schur_lm` run): a fresh pair of arrays of several MB at every product is
        memory the allocator takes from the kernel and the kernel zeroes again each time (measured on
        a ring of 19 cameras and 2 000 points, 28 000 observation pairs: 15 -> 7 ms per product;
        templeRing's projective stage 5.6 -> 5.0 s, docs/BENCHMARKS.md §9)."""
        if self._buffers is None:
            bounds = self.pair_bounds
            n = max((bounds[s1] - bounds[s0] for s0, s1 in self.pair_chunks), default=0)
            self._buffers = (np.empty((n, 3, p)), np.empty((n, 3, p)))
        return self._buffers

    def camera_sums(self, vals: np.ndarray) -> np.ndarray:
        """``sum_l vals_l`` placed at the observations' columns: vals (L, q) -> (nc,)."""
        return np.bincount(self.ccols.reshape(-1), weights=vals.reshape(-1), minlength=self.nc)

    def point_sums(self, vals: np.ndarray) -> np.ndarray:
        """Sums of vals (L, ...) per point -> (n_points, ...)."""
        k = vals[0].size
        flat = self.pt_flat3 if k == 3 else self.pt_flat9 if k == 9 else \
            (k * self.pt_idx[:, None] + np.arange(k)).reshape(-1)
        return np.bincount(flat, weights=vals.reshape(-1), minlength=self.n_points * k).reshape(
            (self.n_points,) + vals.shape[1:])


def schur_lm(
    evaluate: Callable,
    update: Callable,
    state,
    cam_idx: np.ndarray,
    pt_idx: np.ndarray,
    n_global: int,
    n_cam_params: int,
    n_cams: int,
    n_points: int,
    *,
    fixed: np.ndarray | None = None,
    loss: str = "linear",
    f_scale: float = 1.0,
    max_iterations: int = 100,
    ftol: float = 1e-10,
    lam0: float = 1e-3,
    global_scale: np.ndarray | None = None,
    global_xtol: float = 0.0,
    chi2_tol: float = 0.0,
    covariance: bool = False,
    decision: Callable | None = None,
    layout: "_Layout | None" = None,
) -> LMResult:
    """Minimise ``sum_o rho(|r_o|)`` by Levenberg–Marquardt with Schur-complement steps.

    evaluate(state, with_jacobian: bool) -> r (L, 2) or (r, Jg (L, 2, n_global),
        Jc (L, 2, n_cam_params), Jp (L, 2, 3)): residuals of the L observations and their
        derivatives with respect to the global, the observing camera's and the point's parameters.
    update(state, dg (n_global,), dc (n_cams, n_cam_params), dp (n_points, 3)) -> new state
        (the caller's parameterisation, e.g. a rotation update on the left).
    cam_idx, pt_idx: (L,) int camera and point of each observation.
    fixed: optional (n_global + n_cams * n_cam_params,) bool, parameters held (the gauge).
    loss: "linear" or "huber" (scale ``f_scale``, in the units of r).
    Marquardt damping: the diagonal of the normal matrix scaled by (1 + lambda); lambda from
    ``lam0``, updated by Nielsen's rule (Madsen, Nielsen & Tingleff, *Methods for Non-Linear
    Least Squares Problems*, 2004, §3.2): times ``max(1/3, 1 - (2 rho - 1)^3)`` after a step with
    gain ratio rho, times nu = 2, 4, 8, … after failed ones.
    Stops when a successful step lowers the cost by less than ``ftol`` relatively; or, given
    ``global_scale`` (n_global,) and ``global_xtol``, when it lowers it by less than 1e-5 and moves
    every global parameter by less than ``global_xtol * global_scale`` (a robust loss's
    reweighting can creep on for many iterations after the global parameters have settled);
    or, given ``chi2_tol`` > 0, when two successful steps in a row each lower chi-square by less than
    ``chi2_tol`` (:func:`_chi2_negligible`: chi-square = cost / s^2, s^2 the residual variance);
    or, given ``decision`` (r (L, 2) -> an array: what the caller decides from the residuals, e.g.
    which observations are outliers), when ``SETTLED_STEPS`` successful steps in a row leave it
    unchanged (for a run whose result only serves that decision);
    or after ``max_iterations`` Jacobian evaluations.
    covariance: also return the global parameters' covariance at the final state
    (``LMResult.global_covariance``, :func:`_global_covariance`; one more linearisation).
    layout: a :func:`schur_layout` of this very problem, shared by problems with its pattern (or None).
    BLAS runs on one thread here: the products are small (tens of parameters by thousands of
    point coordinates), and OpenBLAS's threads made them ~6x slower on a loaded 2-core machine
    (measured on Herz-Jesus-P8's projective adjustment).
    Returns an :class:`LMResult`.
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _iterate(evaluate, update, state, cam_idx, pt_idx, n_global, n_cam_params, n_cams, n_points,
                        fixed, loss, f_scale, max_iterations, ftol, lam0, global_scale, global_xtol, chi2_tol,
                        covariance, decision, layout)


def _chi2_negligible(decrease: float, cost: float, dof: int, chi2_tol: float) -> bool:
    """Whether a step's cost decrease is below ``chi2_tol`` in units of chi-square, the cost over
    the residual variance ``s^2 = cost / dof`` (dof: residual coordinates less free parameters; the
    unknown noise estimated from the fit, Numerical Recipes §15.1-15.2). A decrease of chi-square
    much below 1 is not statistically meaningful: it moves the parameters by a small fraction of
    their standard deviation along the step (Press et al., Numerical Recipes, §15.5: stop "on the
    first or second occasion that chi-square decreases by a negligible amount"); iterating on only
    walks along directions the data do not determine. False when ``chi2_tol`` <= 0 or dof <= 0."""
    if chi2_tol <= 0 or dof <= 0 or not np.isfinite(cost):
        return False
    return decrease < chi2_tol * cost / dof


#: successful LM steps in a row that leave a caller's ``decision`` unchanged before :func:`schur_lm` stops
SETTLED_STEPS = 2


class _Settled:
    """Whether the caller's decision on the residuals (:func:`schur_lm`'s ``decision``) has stopped
    changing: :meth:`after` each successful step, True once ``SETTLED_STEPS`` steps in a row left it
    as it was. Never True without a decision."""

    def __init__(self, decision, r: np.ndarray):
        self.decision, self.same = decision, 0
        self.last = decision(r) if decision is not None else None

    def after(self, r: np.ndarray) -> bool:
        if self.decision is None:
            return False
        d = self.decision(r)
        self.same = self.same + 1 if np.array_equal(d, self.last) else 0
        self.last = d
        return self.same >= SETTLED_STEPS


@dataclass
class _Normal:
    """The blocks of the Gauss–Newton normal equations at one linearisation (Triggs et al.,
    "Bundle Adjustment — A Modern Synthesis", §6.1; HZ §A6.3), the robust loss by IRLS weights.

    U: (q, q) the camera-side block (globals then cameras, q = n_global + n_cams * n_cam_params);
    gc: (q,) its gradient; V: (P, 3, 3) the point blocks; gp: (P, 3) their gradients; Wo: (L, q, 3)
    the camera-side x point cross terms of each observation (the blocks of W); dU (q,), dV (P, 3):
    the diagonals the Marquardt damping scales."""

    U: np.ndarray
    gc: np.ndarray
    V: np.ndarray
    gp: np.ndarray
    Wo: np.ndarray
    dU: np.ndarray
    dV: np.ndarray


def _normal_equations(lay: _Layout, r, Jg, Jc, Jp, loss: str, f_scale: float) -> _Normal:
    """r (L, 2), Jg (L, 2, n_global), Jc (L, 2, n_cam_params), Jp (L, 2, 3) -> the :class:`_Normal`
    blocks, each observation weighted by the square root of its IRLS weight."""
    w = np.sqrt(_weights(r, loss, f_scale))[:, None]
    A = np.concatenate([Jg, Jc], axis=2) * w[:, :, None]  # (L, 2, q)
    B = Jp * w[:, :, None]  # (L, 2, 3)
    e = r * w  # (L, 2)
    # blocks of the normal equations: U by one product per camera, the rest summed by bincount
    U = lay.camera_block(A)
    gc = lay.camera_sums(_tvec(A, e))
    V = lay.point_sums(_gram(B, B))  # (P, 3, 3)
    gp = lay.point_sums(_tvec(B, e))  # (P, 3)
    Wo = _gram(A, B)  # (L, q, 3): camera-side x point cross terms (the blocks of W)
    dU = np.diag(U).copy()
    dV = np.einsum("pii->pi", V).copy()
    return _Normal(U, gc, V, gp, Wo, dU, dV)


def _reduced_system(lay: _Layout, ne: _Normal, lam: float, pt_idx: np.ndarray, pseudo: bool = False):
    """The reduced camera system under damping lam (Triggs et al. §6.1, HZ §A6.3.1): the points
    eliminated, ``S = U - sum_p W_p V_p^-1 W_p^T`` (q, q) and ``b = -(g_c - W V^-1 g_p)`` (q,), with
    the damped point blocks inverted, Vinv (P, 3, 3); ``pseudo``: by their pseudo-inverses (undamped,
    a point seen once has a rank-2 block and tells nothing about the cameras)."""
    U, gc, V, gp, Wo, dU, dV = ne.U, ne.gc, ne.V, ne.gp, ne.Wo, ne.dU, ne.dV
    Vl = V + (lam * np.maximum(dV, 1e-12))[:, :, None] * np.eye(3)
    Vinv = np.linalg.pinv(Vl) if pseudo else np.linalg.inv(Vl)
    Vi = Vinv[pt_idx]
    G = np.matmul(Wo, Vi)  # W V^-1 per observation (L, q, 3), one stacked matmul
    S = U + np.diag(lam * np.maximum(dU, 1e-12)) - lay.schur_product(G, Wo)
    b = -(gc - lay.camera_sums(np.matmul(G, gp[pt_idx][:, :, None])[:, :, 0]))
    return S, b, Vinv


def _damped_step(lay: _Layout, ne: _Normal, lam: float, free: np.ndarray, pt_idx: np.ndarray):
    """The Levenberg–Marquardt step under damping lam by the Schur complement (Triggs et al. §6.1,
    HZ §A6.3.1): the reduced camera system ``S dcam = b`` (:func:`_reduced_system`) over the
    ``free`` (q,) parameters, then the points by back-substitution. Returns dcam (q,), dp (P, 3)."""
    S, b, Vinv = _reduced_system(lay, ne, lam, pt_idx)
    S = S[np.ix_(free, free)]
    dcf = np.linalg.solve(0.5 * (S + S.T), b[free])
    dcam = np.zeros(lay.nc)
    dcam[free] = dcf
    # back-substitution: dp = -V^-1 (g_p + W^T dcam)
    Wt_dcam = lay.point_sums(np.matmul(dcam[lay.ccols][:, None, :], ne.Wo)[:, 0, :])
    dp = -np.matmul(Vinv, (ne.gp + Wt_dcam)[:, :, None])[:, :, 0]
    return dcam, dp


def _global_covariance(lay: _Layout, ne: _Normal, free: np.ndarray, pt_idx: np.ndarray, cost: float,
                       dof: int) -> np.ndarray:
    """The covariance (n_global, n_global) of the global parameters, ``s^2 (J^T J)^-1`` restricted to
    them (the inverse of the undamped reduced camera system, :func:`_reduced_system`: the cameras and
    points marginalised, HZ §A6.3, §5.2.4), s^2 = cost / dof the residual variance (Numerical
    Recipes §15.4-15.5); the robust loss by its IRLS weights; the point blocks pseudo-inverted.
    NaN where a global is held, or all NaN when the system is singular or there is no residual dof."""
    g = lay.n_global
    cov = np.full((g, g), np.nan)
    fg = np.flatnonzero(free[:g])
    if dof <= 0 or not len(fg):
        return cov
    S, _, _ = _reduced_system(lay, ne, 0.0, pt_idx, pseudo=True)
    S = S[np.ix_(free, free)]
    try:
        inv = np.linalg.inv(0.5 * (S + S.T))
    except np.linalg.LinAlgError:
        return cov
    cov[np.ix_(fg, fg)] = cost / dof * inv[:len(fg), :len(fg)]
    return cov


def _predicted_decrease(ne: _Normal, lam: float, dcam: np.ndarray, dp: np.ndarray) -> float:
    """The decrease of the cost the damped linear model predicts for the step (dcam, dp), the
    denominator of Nielsen's gain ratio (Madsen, Nielsen & Tingleff 2004, §3.2)."""
    gc, gp, dU, dV = ne.gc, ne.gp, ne.dU, ne.dV
    return (-(gc @ dcam) - np.sum(gp * dp) + lam * (np.sum(np.maximum(dU, 1e-12) * dcam**2)
                                                    + np.sum(np.maximum(dV, 1e-12) * dp**2)))


def _iterate(evaluate, update, state, cam_idx, pt_idx, n_global, n_cam_params, n_cams, n_points,
             fixed, loss, f_scale, max_iterations, ftol, lam0, global_scale, global_xtol, chi2_tol=0.0,
             covariance=False, decision=None, layout=None) -> LMResult:
    """The iterations of :func:`schur_lm` (same arguments): linearise (:func:`_normal_equations`),
    then damped steps (:func:`_damped_step`) until one lowers the cost, lambda by Nielsen's rule."""
    cam_idx = np.asarray(cam_idx, np.int64)
    pt_idx = np.asarray(pt_idx, np.int64)
    if layout is None:
        lay = schur_layout(cam_idx, pt_idx, n_global, n_cam_params, n_cams, n_points)
    elif layout.fits(cam_idx, pt_idx, n_global, n_cam_params, n_cams, n_points):
        lay = layout
    else:
        raise ValueError("schur_lm: the layout given is not this problem's")
    nc = lay.nc
    fixed = np.zeros(nc, bool) if fixed is None else np.asarray(fixed, bool)
    free = ~fixed
    dof = 2 * len(cam_idx) - int(free.sum()) - 3 * n_points
    r = evaluate(state, False)
    cost = robust_cost(r, loss, f_scale)
    lam = lam0
    nu = 2.0
    it = 0
    negligible = 0  # successful steps in a row that lowered chi-square negligibly
    settled = _Settled(decision, r)
    converged = False
    while it < max_iterations:
        r, Jg, Jc, Jp = evaluate(state, True)
        it += 1
        ne = _normal_equations(lay, r, Jg, Jc, Jp, loss, f_scale)
        while True:
            dcam, dp = _damped_step(lay, ne, lam, free, pt_idx)
            new_state = update(state, dcam[:n_global], dcam[n_global:].reshape(n_cams, n_cam_params), dp)
            r_new = evaluate(new_state, False)
            new_cost = robust_cost(r_new, loss, f_scale)
            if np.isfinite(new_cost) and new_cost < cost:
                rel = (cost - new_cost) / max(cost, 1e-300)
                # Nielsen's damping update from the gain ratio rho = actual / predicted decrease
                pred = _predicted_decrease(ne, lam, dcam, dp)
                rho = (cost - new_cost) / pred if pred > 0 else 1.0
                negligible = negligible + 1 if _chi2_negligible(cost - new_cost, new_cost, dof, chi2_tol) else 0
                state, cost, r = new_state, new_cost, r_new
                lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 1e-12)
                nu = 2.0
                if rel < ftol or negligible >= 2 or settled.after(r) or (global_scale is not None and rel < 1e-5
                      and np.all(np.abs(dcam[:n_global]) < global_xtol * np.asarray(global_scale))):
                    converged = True
                break
            lam *= nu
            nu *= 2.0
            if lam > 1e12:  # no descent direction left: at a minimum to machine precision
                converged = True
                break
        if converged:
            break
    cov = None
    if covariance:
        rj, Jg, Jc, Jp = evaluate(state, True)
        cov = _global_covariance(lay, _normal_equations(lay, rj, Jg, Jc, Jp, loss, f_scale), free, pt_idx, cost, dof)
    return LMResult(state, cost, it, converged, r, cov)
