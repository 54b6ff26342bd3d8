"""All cameras in one projective basis from point tracks (the input of the seed's §4).

Pipeline of :func:`projective_reconstruction`:

1. the initial pair: the most common points and the best-conditioned F (normalised 8-point,
   :mod:`sfmcal.epipolar`); canonical cameras ``P1 = [I | 0]``, ``P2 = [[e']x F | e']``
   (Hartley & Zisserman 2nd ed., Result 9.14);
2. linear triangulation (DLT, HZ §12.2), resection of the other views (DLT, HZ §7.1),
   retriangulation;
3. projective bundle adjustment of the reprojection error in pixels (HZ §18.1), cameras and
   points updated in charts orthogonal to their current value, analytic sparse Jacobian;
4. a quasi-affine frame (HZ ch. 21 "Cheirality", quasi-affine reconstruction by linear programming —
   sign flips so that ``P_i X_j = w_ij x_ij`` with w_ij > 0, then a plane mapped to infinity
   that separates neither points nor camera centres, found by a linear program);
5. the "rounded" frame of the seed §4.4 / §5.2: "the standard deviation of the position of
   each scene point from the centroid of the scene in the direction of each principal
   component is about 1" — the point centroid moves to the origin and the cloud is whitened.

Cameras stay in the PIXEL coordinates of the tracks. Unseen entries of the tracks are NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linprog

from sfmcal.epipolar import (
    apply_normalization,
    eight_point_design_matrix,
    normalized_eight_point,
    normalizing_transform,
    ransac_fundamental,
)
from sfmcal.errors import NotEnoughDataError
from sfmcal.linalg import (
    frobenius_normalize,
    left_null_vector,
    normalize,
    null_vector,
    skew,
)
from sfmcal.lm import schur_layout, schur_lm

#: fewest points for a DLT resection (11 dof, 2 equations per point: 6 points)
MIN_RESECTION_POINTS = 6
#: the projective BA stops when an LM step lowers the cost by less than this fraction
BA_FTOL = 1e-10
#: with outlier removal, the first BA round only has to expose the gross errors: with them in,
#: the robust loss's reweighting converges slowly (~180 iterations on fountain-P11), without
#: them the next round converges in tens
FIRST_ROUND_ITERATIONS = 40


def _view_normalizations(tracks: np.ndarray, vis: np.ndarray) -> np.ndarray:
    """Hartley normalisation T_i (n, 3, 3) of each view from its observed points."""
    return normalizing_transform(np.where(vis[..., None], tracks, 0.0), vis.astype(float))


def triangulate(cameras: np.ndarray, tracks: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of every point from all views that see it, HZ §12.2.

    cameras: (n, 3, 4) in the coordinates of the tracks; tracks: (n, m, 2) with NaN where a
    view does not see a point (a view whose camera contains NaN counts as not seeing).
    Returns X (4, m), columns of unit norm; NaN for points seen in fewer than 2 views.
    Each view is conditioned by its own Hartley normalisation, batched over all points.
    """
    cameras = np.asarray(cameras, dtype=float)
    tracks = np.asarray(tracks, dtype=float)
    vis = np.all(np.isfinite(tracks), axis=-1) & np.all(np.isfinite(cameras), axis=(1, 2))[:, None]
    T = _view_normalizations(tracks, vis)
    good_cam = np.all(np.isfinite(cameras), axis=(1, 2))
    Pn = np.where(good_cam[:, None, None], T @ np.nan_to_num(cameras), 0.0)
    Pn = Pn / np.maximum(np.linalg.norm(Pn, axis=(1, 2), keepdims=True), 1e-300)
    xn = apply_normalization(T, np.where(vis[..., None], tracks, 0.0))  # (n, m, 2)
    # rows x P3 - P1 and y P3 - P2 for every (view, point): (m, 2n, 4)
    r1 = xn[..., 0:1] * Pn[:, None, 2, :] - Pn[:, None, 0, :]
    r2 = xn[..., 1:2] * Pn[:, None, 2, :] - Pn[:, None, 1, :]
    A = np.stack([r1, r2], axis=1) * vis[:, None, :, None]  # (n, 2, m, 4)
    A = np.transpose(A, (2, 0, 1, 3)).reshape(tracks.shape[1], -1, 4)
    if A.shape[1] < 4:
        A = np.concatenate([A, np.zeros((A.shape[0], 4 - A.shape[1], 4))], axis=1)
    X = np.linalg.svd(A, full_matrices=False)[2][:, -1, :].T  # (4, m)
    X[:, vis.sum(axis=0) < 2] = np.nan
    return X


def _point_normalization(X: np.ndarray) -> np.ndarray:
    """4x4 conditioning U for homogeneous points (4, m): centroid to 0, mean distance sqrt 3
    when all points are finite; identity when some lie (near) the plane at infinity."""
    w = X[3]
    if np.all(np.abs(w) > 1e-6 * np.linalg.norm(X, axis=0)):
        Y = X[:3] / w
        c = Y.mean(axis=1)
        d = np.linalg.norm(Y - c[:, None], axis=0).mean()
        s = np.sqrt(3.0) / d if d > 0 else 1.0
        U = np.diag([s, s, s, 1.0])
        U[:3, 3] = -s * c
        return U
    return np.eye(4)


def resection(X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Camera P (3, 4) with ``x ~ P X`` by the normalised DLT, HZ §7.1 (Algorithm 7.1 linear part).

    X: (4, m) homogeneous points; x: (m, 2) pixels; NaN entries in either are ignored; needs
    at least 6 usable points. Returns P (3, 4), ||P||_F = 1, in the coordinates of x.
    """
    X = np.asarray(X, dtype=float)
    x = np.asarray(x, dtype=float)
    ok = np.all(np.isfinite(X), axis=0) & np.all(np.isfinite(x), axis=1)
    if ok.sum() < MIN_RESECTION_POINTS:
        raise NotEnoughDataError(
            f"resection needs at least {MIN_RESECTION_POINTS} points seen in the view, got "
            f"{int(ok.sum())}: the view shares too few tracks with the others",
        )
    Xo = normalize(X[:, ok].T).T
    T = normalizing_transform(x[ok])
    U = _point_normalization(Xo)
    Xn = (U @ Xo).T  # (k, 4)
    xn = apply_normalization(T, x[ok])
    z = np.zeros_like(Xn)
    r1 = np.concatenate([Xn, z, -xn[:, 0:1] * Xn], axis=1)
    r2 = np.concatenate([z, Xn, -xn[:, 1:2] * Xn], axis=1)
    A = np.concatenate([r1, r2], axis=0)
    p = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 4)
    return frobenius_normalize(np.linalg.solve(T, p @ U))


@dataclass
class ProjectiveReconstruction:
    """Cameras and points in one projective, quasi-affine, "rounded" basis.

    cameras: (n, 3, 4) pixel cameras, ||P_i||_F = 1, NaN rows for unregistered views;
    points: (4, m) with points[3] = 1 (finite: the frame is quasi-affine), NaN for
    untriangulated points; reprojection_rms: RMS over all observed coordinates (px);
    registered: (n,) bool; triangulated: (m,) bool; in_front: (m,) bool, True where the
    point has w > 0 and positive depth in every view that sees it (HZ §21), False for a
    point that could not be made consistent; quasi_affine: did the plane at infinity end up
    separating neither points nor camera centres; initial_pair: the two views that
    started the reconstruction; reprojection_rms_linear: RMS before bundle adjustment (px);
    centres_ambiguous: the camera centres can be separated from the points by a plane, so two
    frames are quasi-affine for the points (HZ §21, Hartley 1998); the one with the larger
    margin was kept, and in the other the true plane at infinity passes between the cameras
    and the scene (never through the scene); inliers: (n, m) bool, the observations used
    in the final bundle adjustment; unregistered: {view: reason} for the views left out;
    sigma: the reprojection noise estimated from the final residuals (px);
    bootstrap_focal: the refined focal length of the metric bootstrap of
    :mod:`sfmcal.incremental` (px; it chose the basin, it does not enter K).
    """

    cameras: np.ndarray
    points: np.ndarray
    reprojection_rms: float
    registered: np.ndarray
    triangulated: np.ndarray = field(default=None)
    in_front: np.ndarray = field(default=None)
    quasi_affine: bool = True
    initial_pair: tuple[int, int] = (0, 1)
    reprojection_rms_linear: float = float("nan")
    centres_ambiguous: bool = False
    inliers: np.ndarray = field(default=None)
    unregistered: dict = field(default_factory=dict)
    sigma: float = float("nan")
    bootstrap_focal: float = float("nan")


def reprojection_residuals(cameras: np.ndarray, points: np.ndarray, tracks: np.ndarray) -> np.ndarray:
    """Reprojection residuals ``proj(P_i X_j) - x_ij`` (n, m, 2); NaN where unseen/unknown.

    cameras: (n, 3, 4); points: (4, m); tracks: (n, m, 2).
    """
    u = np.einsum("nij,jm->nmi", cameras, points)
    with np.errstate(divide="ignore", invalid="ignore"):
        return u[..., :2] / u[..., 2:] - tracks


def _rms(cameras, points, tracks) -> float:
    r = reprojection_residuals(cameras, points, tracks)
    r = r[np.all(np.isfinite(r), axis=-1)]
    return float(np.sqrt(np.mean(r**2))) if r.size else float("nan")


#: initial pairs tried (best conditioned first) while the reconstruction ends non-quasi-affine
MAX_INITIAL_PAIRS = 3


def _rank_initial_pairs(xn: np.ndarray, vis: np.ndarray) -> list[tuple[int, int]]:
    """Candidate initial pairs, best first: of the (at most 10) pairs with nearly the most common
    points, by the conditioning of their 8-point system.

    Conditioning: sigma_8 / sigma_1 of the normalised design matrix (HZ §11.2): a large gap
    above the smallest singular value means F is well determined (small for too little
    baseline / parallax, zero for pure rotation or a plane in the noiseless limit).
    """
    n = vis.shape[0]
    common = vis.astype(float) @ vis.T.astype(float)
    iu = np.triu_indices(n, 1)
    counts = common[iu]
    if counts.max(initial=0) < 8:
        raise NotEnoughDataError(
            "no two views share 8 tracked points", remedy="more_overlap",
        )
    order = np.argsort(-counts, kind="stable")
    cand = [k for k in order[:10] if counts[k] >= max(8, 0.7 * counts[order[0]])]
    scored = []
    for k in cand:
        i, j = iu[0][k], iu[1][k]
        both = vis[i] & vis[j]
        xa, xb = xn[i, both], xn[j, both]
        A = eight_point_design_matrix(
            apply_normalization(normalizing_transform(xa), xa), apply_normalization(normalizing_transform(xb), xb)
        )
        s = np.linalg.svd(A, compute_uv=False)
        scored.append((-(s[7] / s[0]), len(scored), (int(i), int(j))))
    return [pair for _, _, pair in sorted(scored)]


def _complement_bases(V: np.ndarray) -> np.ndarray:
    """Orthonormal bases (k, d, d-1) of the orthogonal complements of unit vectors V (k, d)."""
    Q, _ = np.linalg.qr(V[:, :, None], mode="complete")
    return Q[:, :, 1:]


@dataclass
class _ProjectiveModel:
    """The projective bundle adjustment's model for :func:`sfmcal.lm.schur_lm` (HZ §18.1, §A6.3):
    c cameras, observations of camera cam_idx (K,) of point pt_idx (K,) at obs (K, 2). The state is
    (P (c, 12) unit rows, X (p, 4) unit rows, their chart bases BP (c, 12, 11), BX (p, 4, 3))."""

    c: int
    cam_idx: np.ndarray
    pt_idx: np.ndarray
    obs: np.ndarray

    def chart(self, Pn, Xn):
        """The state at P (c, 12), X (p, 4): the bases of the charts orthogonal to them, the second
        camera's ordered with its 4 gauge directions last (see :func:`_bundle_adjust`)."""
        BP = _complement_bases(Pn)
        if self.c > 1:  # the second camera's basis: 7 free directions, then the 4 gauge directions
            C0 = null_vector(Pn[0].reshape(3, 4))
            e = Pn[1].reshape(3, 4) @ C0
            G = np.einsum("i,kj->kij", e, np.eye(4)).reshape(4, 12)  # e u_k^T
            G = G - np.outer(G @ Pn[1], Pn[1])  # within the chart (orthogonal to P1)
            Q, _ = np.linalg.qr(np.concatenate([Pn[1][:, None], G.T], axis=1), mode="complete")
            BP[1] = np.concatenate([Q[:, 5:], Q[:, 1:5]], axis=1)
        return Pn, Xn, BP, _complement_bases(Xn)

    def evaluate(self, state, with_jacobian):
        """Residuals r (K, 2) in the units of obs, or (r, (K, 2, 0), Jc (K, 2, 11), Jx (K, 2, 3))."""
        cam_idx, pt_idx, obs = self.cam_idx, self.pt_idx, self.obs
        Pn, Xn, BP, BX = state
        Pk, Xk = Pn[cam_idx].reshape(-1, 3, 4), Xn[pt_idx]
        u = np.einsum("kij,kj->ki", Pk, Xk)
        iw = 1.0 / u[:, 2]
        r = u[:, :2] * iw[:, None] - obs
        if not with_jacobian:
            return r
        D = np.zeros((len(u), 2, 3))
        D[:, 0, 0] = iw
        D[:, 1, 1] = iw
        D[:, :, 2] = -u[:, :2] * (iw**2)[:, None]
        # d proj / d vec(P) = D kron(I3, X^T): entry (r, 4a + b) = D[r, a] X[b]
        dP = (D[:, :, :, None] * Xk[:, None, None, :]).reshape(len(u), 2, 12)
        Jc = dP @ BP[cam_idx]  # (K, 2, 11)
        Jx = (D @ Pk) @ BX[pt_idx]  # (K, 2, 3)
        return r, np.zeros((len(u), 2, 0)), Jc, Jx

    def update(self, state, dg, dc, dp):
        """The step in the charts, then renormalised: a new state."""
        Pn, Xn, BP, BX = state
        return self.chart(normalize(Pn + np.einsum("cij,cj->ci", BP, dc)),
                          normalize(Xn + np.einsum("pij,pj->pi", BX, dp)))


def _bundle_adjust(
    P: np.ndarray, X: np.ndarray, cam_idx, pt_idx, obs, loss: str = "linear", f_scale: float = 1.0,
    max_iterations: int = 200, chi2_tol: float = 0.0, lam0: float = 1e-3, layout=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Projective bundle adjustment (HZ §18.1) of cameras P (c, 3, 4) and points X (4, p).

    Observations: camera index cam_idx (K,), point index pt_idx (K,), coordinates obs (K, 2).
    Levenberg–Marquardt with exact Schur-complement steps (:func:`sfmcal.lm.schur_lm`) and an
    analytic Jacobian. At every step each camera moves in the affine chart ``P0 + sum_k d_k B_k``
    orthogonal to its current P0 (11 dof) and each point in ``X0 + N e`` orthogonal to X0 (3 dof),
    then both are renormalised, so scale drops out. The 15-dof projective gauge is fixed: the
    first camera is held, and the second camera does not move along ``e w^T`` (w in R^4, e its
    image of the first camera's centre), the action on it of the transformations ``I + C w^T``
    that leave the first camera in place (its last 4 chart directions, held). Without this the
    reduced system is singular up to the damping and LM crawls (measured on Herz-Jesus-P8: 50
    iterations without converging). loss: "linear" or "huber", f_scale in the units of obs.
    chi2_tol: :func:`sfmcal.lm.schur_lm`'s chi-square stopping rule (0: off, converge to BA_FTOL).
    lam0: the initial Marquardt damping (1e-12: Gauss–Newton steps, from a start known to be near).
    layout: :func:`sfmcal.lm.schur_layout` of (cam_idx, pt_idx, 0, 11, c, points), when shared.
    Returns the refined P, X (unit norms).
    """
    c = P.shape[0]
    model = _ProjectiveModel(c, np.asarray(cam_idx, np.int64), np.asarray(pt_idx, np.int64), obs)
    state = model.chart(frobenius_normalize(P).reshape(c, 12), normalize(X.T))
    fixed = np.zeros(11 * c, bool)
    fixed[:11] = True
    if c > 1:
        fixed[11 + 7:22] = True
    out = schur_lm(model.evaluate, model.update, state, model.cam_idx, model.pt_idx, 0, 11, c, X.shape[1],
                   fixed=fixed, loss=loss, f_scale=f_scale, max_iterations=max_iterations, ftol=BA_FTOL,
                   chi2_tol=chi2_tol, lam0=lam0, layout=layout)
    Pn, Xn, _, _ = out.state
    return Pn.reshape(c, 3, 4), Xn.T


#: Gauss–Newton steps of :func:`adjusted_near`: from the truth, the first is the linearised
#: maximum-likelihood estimate, the second and third take in the curvature (castle-P19's every
#: second view and Herz-Jesus-P8: the self-calibration's Eq. 21 residual within 1 % of the
#: converged adjustment's after 3 steps, within 5 % after 2)
NEAR_ITERATIONS = 3


#: the last :func:`adjusted_near` layout of this process (one entry: one problem's index arrays)
_NEAR_LAYOUT: list = [None]


def _near_layout(ci: np.ndarray, pj: np.ndarray, shape: tuple):
    """The Schur layout of :func:`adjusted_near`'s observations (camera ci, point pj, of a (c, m)
    pattern), kept for the next call with the same pattern: a bootstrap's replicates all have
    their data's (docs/BENCHMARKS.md §9: rebuilt per replicate it cost 15 of 130 s at 160 views)."""
    lay = _NEAR_LAYOUT[0]
    if lay is None or not lay.fits(ci, pj, 0, 11, shape[0], shape[1]):
        _NEAR_LAYOUT[0] = None  # free the old one before building the new
        lay = _NEAR_LAYOUT[0] = schur_layout(ci, pj, 0, 11, shape[0], shape[1])
    return lay


def adjusted_near(cameras: np.ndarray, points: np.ndarray, tracks: np.ndarray) -> np.ndarray:
    """The projective bundle adjustment (HZ §18.1, all 11 dof per camera, the gauge of
    :func:`_bundle_adjust`) of ``tracks`` started from a reconstruction known to be near its
    optimum — a parametric bootstrap's replicate, noisy observations of these very cameras and
    points: ``NEAR_ITERATIONS`` Gauss–Newton steps (undamped LM), in the coordinates normalised by
    one similarity of the observations (HZ §4.4.4), a linear loss (the Gaussian likelihood).

    The bootstrap's cameras are then what the projective stage's estimator makes of such data,
    the points estimated with them; a DLT resection from points triangulated by the true cameras
    leaves out their coupling, and was ten times too optimistic where views share few, short
    tracks (docs/CHECKS.md (a)).

    cameras: (c, 3, 4) px; points: (4, m) homogeneous; tracks: (c, m, 2) px, NaN where unseen
    (every point seen at least twice, every camera at least ``MIN_RESECTION_POINTS`` times).
    Returns the adjusted cameras (c, 3, 4) in px, unit Frobenius norm.
    """
    seen = np.all(np.isfinite(tracks), axis=-1)
    T = normalizing_transform(np.where(seen[..., None], tracks, 0.0).reshape(-1, 2), seen.ravel())
    xn = apply_normalization(T, tracks)
    ci, pj = np.nonzero(seen)
    P, _ = _bundle_adjust(T @ np.asarray(cameras, float), np.asarray(points, float), ci, pj, xn[ci, pj],
                          max_iterations=NEAR_ITERATIONS, lam0=1e-12, layout=_near_layout(ci, pj, seen.shape))
    return frobenius_normalize(np.linalg.solve(T[None], P))


def _oriented_centers(P: np.ndarray) -> np.ndarray:
    """Oriented camera centres (c, 4): C_k = (-1)^(k+1) det(P without column k) (HZ §21)."""
    cols = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    dets = np.linalg.det(P[:, :, cols].transpose(0, 2, 1, 3))  # (c, 4)
    return dets * np.array([1.0, -1.0, 1.0, -1.0])


def _orient_signs(w: np.ndarray, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signs s (c,), sigma (p,) making s_i sigma_j w_ij > 0 for the seen (i, j) (majority votes).

    w: (c, p) third coordinates of P_i X_j; seen: (c, p) bool.
    """
    sw = np.where(seen, np.sign(w), 0.0)
    # Propagate from the camera seeing most points (fixed to +1): points it sees take their
    # sign from it, cameras then vote with the points already signed, and so on. Starting
    # with all signs +1 instead could tie (e.g. half of the cameras flipped) and stall.
    ref = int(np.argmax(seen.sum(axis=1)))
    s = np.zeros(w.shape[0])
    s[ref] = 1.0
    for _ in range(w.shape[0] + 2):
        sigma = np.sign(s @ sw)
        s_new = np.sign(sw @ sigma)
        s_new[ref] = 1.0
        if np.array_equal(s_new, s):
            break
        s = s_new
    s = np.where(s == 0, 1.0, s)
    sigma = np.where(s @ sw >= 0, 1.0, -1.0)
    return s, sigma


def _separating_plane(Xu: np.ndarray, Cu: np.ndarray, prefer: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Plane v (4,) with v.X_j > 0 for all points and delta v.C_i > 0 (one delta) for all
    centres, maximising the margin (HZ ch. 21, as a linear program).

    Xu: (p, 4), Cu: (c, 4) unit rows. Returns (v, margin, n_feasible); margin <= 0 means
    none exists. Both signs delta are tried: when the centres can be separated from the
    points by a plane, both are feasible (Hartley, "Cheirality", IJCV 1998: the orientation is
    then not fixed by the images) and only one puts the true plane at infinity outside
    both; the larger margin is kept (in our synthetic trials it was the right one), and
    ``n_feasible == 2`` tells the caller. prefer: (4,) a plane known to be the plane at infinity
    approximately (the metric bootstrap's, :mod:`sfmcal.incremental`): when both signs are
    feasible, the sign of the centres on its side is kept, not the larger margin (a turntable's
    centres and points are separable, and the larger margin can be the wrong frame).
    """
    best_v, best_t, n_feasible = None, -np.inf, 0
    preferred = None
    if prefer is not None:
        side = np.sign(np.sum(np.sign(Cu @ prefer))) * np.sign(np.sum(np.sign(Xu @ prefer)))
        preferred = float(side) if side != 0 else None
    found = {}
    for delta in (1.0, -1.0):
        A = np.concatenate([-Xu, -delta * Cu], axis=0)
        A_ub = np.concatenate([A, np.ones((len(A), 1))], axis=1)
        res = linprog(
            c=np.r_[0, 0, 0, 0, -1.0], A_ub=A_ub, b_ub=np.zeros(len(A)),
            bounds=[(-1, 1)] * 4 + [(None, 1)], method="highs",
        )
        if res.status == 0 and -res.fun > 1e-9:
            n_feasible += 1
            found[delta] = (res.x[:4], -res.fun)
        if res.status == 0 and -res.fun > best_t:
            best_v, best_t = res.x[:4], -res.fun
    if n_feasible == 2 and preferred in found:
        best_v, best_t = found[preferred]
    return best_v, best_t, n_feasible


def _quasi_affine_rounded(P: np.ndarray, X: np.ndarray, seen: np.ndarray, prefer: np.ndarray | None = None):
    """Make the frame quasi-affine (HZ §21) and rounded (seed §4.4, §5.2).

    P: (c, 3, 4), X: (4, p) with seen (c, p). Returns P' (c, 3, 4) unit Frobenius norm,
    X' (4, p) with X'[3] = 1, in_front (p,) bool, quasi_affine bool. prefer: (4,) an approximate
    plane at infinity that settles the orientation when two frames are feasible (:func:`_separating_plane`).
    """
    w = np.einsum("cj,jp->cp", P[:, 2, :], X)
    s, sigma = _orient_signs(w, seen)
    P = P * s[:, None, None]
    X = X * sigma[None, :]
    w = w * s[:, None] * sigma[None, :]
    consistent = ~np.any(seen & (w <= 0), axis=0)
    Xu = normalize(X.T)
    Cu = normalize(_oriented_centers(P))
    v, margin, n_feasible = _separating_plane(Xu[consistent], Cu, prefer)
    quasi_affine = v is not None and margin > 1e-9
    if quasi_affine:
        v = v / np.linalg.norm(v)
        B = _complement_bases(v[None])[0]  # (4, 3)
        H = np.concatenate([B.T, v[None]], axis=0)  # new 4th coordinate = v.X > 0
        X = H @ X
        P = P @ np.linalg.inv(H)
    # All depths share one sign now (HZ ch. 21): sign(det M_i) since w_ij > 0 and X_4 > 0.
    detM = np.linalg.det(P[:, :, :3])
    if np.sum(detM < 0) > np.sum(detM > 0):  # a mirror image: reflect
        Refl = np.diag([1.0, 1.0, -1.0, 1.0])
        X = Refl @ X
        P = P @ Refl
        detM = -detM
    in_front = consistent & (X[3] > 0) & ~np.any(seen & (detM[:, None] <= 0), axis=0)
    # Rounded frame: the centroid to the origin and unit std along every principal axis.
    good = in_front if in_front.sum() >= 4 else np.ones(X.shape[1], bool)
    Y = X[:3, good] / X[3, good]
    c = Y.mean(axis=1)
    U, sv, _ = np.linalg.svd(Y - c[:, None], full_matrices=False)
    U[:, 2] *= np.sign(np.linalg.det(U))  # a rotation: no reflection
    std = np.maximum(sv / np.sqrt(Y.shape[1]), 1e-12 * sv[0])
    G = np.eye(4)
    G[:3, :3] = (U / std).T
    G[:3, 3] = -G[:3, :3] @ c
    X = G @ X
    P = frobenius_normalize(P @ np.linalg.inv(G))
    with np.errstate(divide="ignore", invalid="ignore"):
        X = X / X[3]
    return P, X, in_front, bool(quasi_affine), n_feasible == 2


def projective_reconstruction(
    tracks: np.ndarray,
    rng: np.random.Generator | None = None,
    bundle_adjust: bool = True,
    loss: str = "linear",
    loss_scale: float = 2.0,
    outlier_threshold: float | None = None,
) -> ProjectiveReconstruction:
    """Projective cameras and points for all views from point tracks, quasi-affine and rounded,
    by the DLT chain (no RANSAC in the resection, no cheirality while growing). Kept for exact
    synthetic experiments (the seed's figures, the manifold benchmarks); ``sfmcal run`` and
    :func:`sfmcal.calibrate_tracks` use :func:`sfmcal.incremental.incremental_projective_reconstruction`,
    which holds on real photographs where this one ends non-quasi-affine (castle-P19: exit 7).

    tracks: (n, m, 2) pixels, NaN where a view does not see a point; n >= 2.
    rng: Generator for the RANSAC of the initial pair's F (stray bad tracks do not spoil the
    start); default ``numpy.random.default_rng(0)``. bundle_adjust: run the projective BA.
    loss: the BA's loss, "linear" (least squares, the default) or "huber" (on each observation's
    residual norm, :mod:`sfmcal.lm`) for tracks with stray bad observations;
    loss_scale: its inlier scale in px. outlier_threshold: if given (px), observations whose
    reprojection error after the BA exceeds it are dropped and the BA rerun (up to 3 times);
    a robust loss makes the first round far better at exposing them. The observations kept
    are ``inliers``; ``reprojection_rms`` is over those.
    Returns a :class:`ProjectiveReconstruction` (cameras (n, 3, 4) in pixel coordinates,
    points (4, m)). Views that share fewer than 6 triangulated points stay unregistered (NaN).
    Raises NotEnoughDataError when no two views share 8 points.
    """
    tracks = np.asarray(tracks, dtype=float)
    if tracks.ndim != 3 or tracks.shape[-1] != 2 or tracks.shape[0] < 2:
        raise NotEnoughDataError(
            f"tracks must be an (n_views >= 2, n_points, 2) array, got shape {tracks.shape}",
            remedy="two_images",
        )
    rng = np.random.default_rng(0) if rng is None else rng
    n, m, _ = tracks.shape
    vis = np.all(np.isfinite(tracks), axis=-1)
    # One similarity for all views: the BA cost in these units is the pixel cost times a constant.
    T = normalizing_transform(np.where(vis[..., None], tracks, 0.0).reshape(-1, 2), vis.ravel())
    xn = apply_normalization(T, np.where(vis[..., None], tracks, np.nan))

    # a start whose linear reconstruction lands in a wrong basin ends non-quasi-affine after the
    # BA (templeRing's tracks with --seed 1: pair (0, 1), linear RMS 570 px, BA 0.53 px, no
    # plane at infinity separating the scene); the next-best pairs are tried before giving it back
    best = None
    for i0, j0 in _rank_initial_pairs(xn, vis)[:MAX_INITIAL_PAIRS]:
        rec = _reconstruct_from(tracks, xn, vis, T, i0, j0, rng, bundle_adjust, loss, loss_scale,
                                outlier_threshold)
        if rec.quasi_affine:
            return rec
        if best is None or rec.reprojection_rms < best.reprojection_rms:
            best = rec
    return best


def _initial_cameras(xn, vis, T, i0: int, j0: int, rng) -> np.ndarray:
    """Step 1, the initial pair: F by RANSAC then the normalised 8-point algorithm (HZ §11.2) on
    its inliers, and the canonical cameras ``P_i0 = [I | 0]``, ``P_j0 = [[e']x F | e']`` (HZ
    Result 9.14). xn (n, m, 2) normalised by T (3, 3); vis (n, m). Returns cams (n, 3, 4), NaN
    but for i0, j0."""
    n = xn.shape[0]
    both = vis[i0] & vis[j0]
    _, inl = ransac_fundamental(xn[i0, both], xn[j0, both], rng, threshold=3.0 * T[0, 0])
    F = normalized_eight_point(xn[i0, both][inl], xn[j0, both][inl])
    e = left_null_vector(F)  # F^T e' = 0
    cams = np.full((n, 3, 4), np.nan)
    cams[i0] = np.eye(3, 4)
    cams[j0] = frobenius_normalize(np.concatenate([skew(e) @ F, e[:, None]], axis=1))
    return cams


def _resect_and_triangulate(cams, registered, xn, vis):
    """Step 2, the DLT chain: triangulate (HZ §12.2) from the registered views, then resect (HZ
    §7.1) the view seeing most triangulated points and triangulate the new points, while a view sees
    ``MIN_RESECTION_POINTS``; retriangulate with every registered view. cams (n, 3, 4) and
    registered (n,) are updated in place. Returns X (4, m), tri (m,) bool."""
    X = triangulate(cams, np.where(registered[:, None, None], xn, np.nan))
    tri = np.all(np.isfinite(X), axis=0)
    while True:  # resect the view seeing most triangulated points, triangulate new points
        counts = np.where(registered, -1, (vis & tri[None]).sum(axis=1))
        k = int(np.argmax(counts))
        if counts[k] < MIN_RESECTION_POINTS:
            break
        cams[k] = resection(np.where(tri[None], X, np.nan), xn[k])
        registered[k] = True
        new = ~tri & ((vis & registered[:, None]).sum(axis=0) >= 2)
        if new.any():
            X[:, new] = triangulate(cams, np.where(registered[:, None, None], xn[:, new], np.nan))
            tri |= new
    if registered.sum() > 2:  # once more with every registered view
        X = triangulate(cams, np.where(registered[:, None, None], xn, np.nan))
        tri = np.all(np.isfinite(X), axis=0)
    return X, tri


def _adjust_dropping_outliers(Pr, Xr, obs_mask, xs, tri, T, loss: str, loss_scale: float, outlier_threshold):
    """Step 3, the projective bundle adjustment (HZ §18.1), with ``outlier_threshold`` (px) up to 4
    rounds: the observations above it dropped, points left with < 2 dropped (``tri`` (m,) updated
    in place), the adjustment rerun. Pr (c, 3, 4), Xr (4, p), obs_mask (c, p), xs (c, p, 2)
    normalised. Returns Pr, Xr, xs, obs_mask (the kept points' columns)."""
    scale = 1.0 / T[0, 0]  # normalised units -> px
    for _round in range(4):
        ci, pj = np.nonzero(obs_mask)
        first = _round == 0 and outlier_threshold is not None
        Pr, Xr = _bundle_adjust(
            Pr, Xr, ci, pj, xs[ci, pj], loss=loss, f_scale=loss_scale * T[0, 0],
            max_iterations=FIRST_ROUND_ITERATIONS if first else 200,
        )
        if outlier_threshold is None:
            break
        # drop observations whose reprojection error exceeds the threshold, then refit
        d = np.linalg.norm(reprojection_residuals(Pr, Xr, xs), axis=-1) * scale
        drop = obs_mask & (d > outlier_threshold)
        if not drop.any():
            break
        obs_mask &= ~drop
        keep = obs_mask.sum(axis=0) >= 2
        obs_mask &= keep[None]
        if not keep.all():
            Xr = Xr.copy()
            Xr[:, ~keep] = np.nan
            sub = np.flatnonzero(tri)
            tri[sub[~keep]] = False
            Xr, xs, obs_mask = Xr[:, keep], xs[:, keep], obs_mask[:, keep]
    return Pr, Xr, xs, obs_mask


def _reconstruct_from(tracks, xn, vis, T, i0: int, j0: int, rng, bundle_adjust: bool, loss: str,
                      loss_scale: float, outlier_threshold) -> ProjectiveReconstruction:
    """:func:`projective_reconstruction` from the initial pair (i0, j0): F by RANSAC, canonical
    cameras, resection and triangulation, the projective BA, quasi-affine rounding (module
    docstring, steps 1-5). tracks (n, m, 2) px; xn the same normalised by T (3, 3); vis (n, m)."""
    n, m, _ = tracks.shape
    cams = _initial_cameras(xn, vis, T, i0, j0, rng)
    registered = np.zeros(n, bool)
    registered[[i0, j0]] = True
    X, tri = _resect_and_triangulate(cams, registered, xn, vis)

    seen = vis & registered[:, None] & tri[None]
    scale = 1.0 / T[0, 0]  # normalised units -> px
    rms_linear = _rms(cams[registered], X[:, tri], xn[registered][:, tri]) * scale
    Pr, Xr = cams[registered], X[:, tri]
    obs_mask = seen[registered][:, tri]  # (c, p) observations used
    xs = xn[registered][:, tri]
    if bundle_adjust:
        Pr, Xr, xs, obs_mask = _adjust_dropping_outliers(Pr, Xr, obs_mask, xs, tri, T, loss, loss_scale,
                                                         outlier_threshold)
    # steps 4-5: the quasi-affine frame (HZ ch. 21), rounded (seed §4.4)
    Pr, Xr, front_t, quasi_affine, ambiguous = _quasi_affine_rounded(Pr, Xr, obs_mask)
    cams[registered] = frobenius_normalize(np.linalg.inv(T) @ Pr)  # back to pixels
    points = np.full((4, m), np.nan)
    points[:, tri] = Xr
    in_front = np.zeros(m, bool)
    in_front[tri] = front_t
    inliers = np.zeros((n, m), bool)
    inliers[np.ix_(registered, tri)] = obs_mask
    return ProjectiveReconstruction(
        cameras=cams,
        points=points,
        reprojection_rms=_rms(cams, points, np.where(inliers[..., None], tracks, np.nan)),
        registered=registered,
        triangulated=tri,
        in_front=in_front,
        quasi_affine=quasi_affine,
        initial_pair=(i0, j0),
        reprojection_rms_linear=rms_linear,
        centres_ambiguous=ambiguous,
        inliers=inliers,
    )


def canonical_first_camera(
    cameras: np.ndarray, points: np.ndarray, index: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Re-express a reconstruction in the affine basis where camera ``index`` is ``[I | 0]``.

    cameras: (n, 3, 4) with camera ``index`` finite (M = P[:, :3] invertible, true in the
    quasi-affine frame of :func:`projective_reconstruction`); points: (4, m).
    With ``P_index = s [M | p]`` the transform is the affine ``A = [[M, p], [0, 1]]``:
    cameras ``P_i A^-1`` (unit Frobenius norm; P_index = [I | 0] / sqrt 3), points ``A X``
    (last coordinate kept, so a quasi-affine frame stays quasi-affine). The other cameras
    become ``[H_j | e_j]`` as in the seed's ``F_1j = [e_j]x H_j`` (NOTES, §4.3).
    Returns (cameras' (n, 3, 4), points' (4, m), A (4, 4)).
    """
    P0 = np.asarray(cameras[index], dtype=float)
    M = P0[:, :3]
    if not np.all(np.isfinite(P0)) or abs(np.linalg.det(M)) < 1e-12 * np.linalg.norm(M) ** 3:
        raise NotEnoughDataError(
            f"camera {index} has its centre at infinity or is not registered: choose another view",
        )
    sgn = np.sign(np.linalg.det(M))  # keep orientation: A has positive determinant
    A = np.eye(4)
    A[:3, :] = sgn * P0
    cams = frobenius_normalize(np.asarray(cameras, dtype=float) @ np.linalg.inv(A))
    cams = cams * sgn
    return cams, A @ np.asarray(points, dtype=float), A
