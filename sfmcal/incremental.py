"""A projective reconstruction grown view by view, cheirality held at every step.

Why (the robustness issue): resecting every view by a plain DLT on every triangulated point and
then running one projective bundle adjustment throws cameras far off on real photographs (a few
wrong matches; linear starts 57 to 50 166 px RMS) and the adjustment converges in a frame that
no real scene produces (no plane separates the points from the camera centres, HZ §21.4).

Here the reconstruction is grown like an incremental mapper (Schönberger & Frahm, "Structure-
from-Motion Revisited", CVPR 2016), in the Euclidean frame of a GUESSED camera: one focal length
``f0`` (default ``1.2 max(w, h)``, any value within a factor of ~2 works: the test bootstraps with
0.6 f0 and 1.6 f0) refined on the way, the principal point held at the image centre, no skew.
Then that metric structure is RELEASED: every camera gets its 11 projective degrees of freedom
in the projective bundle adjustment of :func:`sfmcal.projective._bundle_adjust`, which converges
to the projective maximum-likelihood estimate — the same for any bootstrap in its basin, so the
calibrated K does not depend on the guess (``tests/test_incremental.py`` and the slow castle-P19
test measure it). The guess only chooses the basin; K is decided by the seed's self-calibration.

Steps (:func:`grow_reconstruction`):

1. **initial pair**: of the pairs sharing the most tracks, one whose matches are not explained by
   a homography (Torr's GRIC, :func:`sfmcal.motion.gric`: real parallax), F by the normalised
   8-point algorithm in RANSAC (:func:`sfmcal.epipolar.ransac_fundamental`), ``E = K0^T F K0``
   and the one of its four (R, t) with the points in front of both cameras (HZ §9.6.3,
   Result 9.19, ``cv2.recoverPose``);
2. **next view**: the unregistered view that sees the most triangulated points, resected by
   RANSAC around a minimal pose solver (P3P, ``cv2.solvePnPRansac``) then refined (LM) on its
   inliers; a view with fewer than ``MIN_RESECTION_INLIERS`` inliers waits until more of its
   points are triangulated;
3. **new points**: tracks seen by two registered views are triangulated (DLT, HZ §12.2) and
   kept only with positive depth in every view that sees them (the cheirality of HZ §21.1) and a
   parallax above what the noise could produce;
4. **bundle adjustment** (:func:`sfmcal.bundle.bundle_adjust`, Huber) of the poses, the points and
   K (held with two views, the whole K free from three on) each time the model has grown by
   ``GROWTH`` (the growth that registers the last view too), and at the end, each until
   chi-square stops falling significantly (``NEGLIGIBLE_CHI2``);
5. **outliers**: an observation is an inlier while its reprojection error, standardised for the
   point's leverage (:func:`_standardise`), is below the 99.9 % chi-square bound at the noise
   ``sigma`` (2 dof: ``sqrt(-2 ln 0.001) sigma = 3.72 sigma``); sigma is re-estimated after every
   adjustment from the inliers' residuals (:func:`_sigma`), never below the bound the tracks
   were verified under (SIFT's noise grows with the keypoint's scale). Inlier sets are recomputed
   from the current state each time, so an observation rejected under an early focal length
   comes back once the model is right.

:func:`incremental_projective_reconstruction` then releases (projective BA, the same chi-square
outlier test) and makes the frame quasi-affine and rounded (:func:`sfmcal.projective._quasi_affine_rounded`,
HZ §21.4, seed §4.4). Every point kept has positive depth in every camera that sees it and the
plane at infinity of the bootstrap separates the points from the centres, so the linear program
finds a plane by construction.

Two cores (issue 14): some of the work may or may not be needed, and is independent of the work
under way: the first growth's release (needed when that growth stays the best) while it is grown
again from its refined K; the second initial pair's growth (needed when the first leaves a view
out: castle-P19) while the first grows. With ``speculate``
(:func:`incremental_projective_reconstruction`) that work is computed ahead in a forked child
process (:class:`Speculative`) and taken when needed, the child killed as soon as it is not:
the best growth is chosen exactly as without, nothing is waited for that the result does not
need, and without ``speculate`` nothing is computed that it does not need. The children compute
what this process would (no random draws: the pairs' F are drawn here, once; the P3P RANSAC is
seeded), so the result is the same bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.stats import norm

from sfmcal.bundle import bundle_adjust, posed
from sfmcal.lm import NEGLIGIBLE_CHI2
from sfmcal.epipolar import (
    apply_normalization,
    normalizing_transform,
    parallax_test,
    ransac_fundamental,
    ransac_homography,
    sampson_distance,
    transfer_distance,
)
from sfmcal.errors import NotEnoughDataError, SfmcalError
from sfmcal.motion import gric
from sfmcal.tasks import Speculative, reap_killed
from sfmcal.projective import (
    ProjectiveReconstruction,
    _bundle_adjust,
    _complement_bases,
    _quasi_affine_rounded,
    _rms,
    reprojection_residuals,
    triangulate,
)

#: the bootstrap focal length as a multiple of the long image side (COLMAP's default prior)
DEFAULT_FOCAL_FACTOR = 1.2
#: chi-square 99.9 % bound of a 2-D Gaussian error's norm, in sigmas: sqrt(-2 ln 0.001)
CHI2_BOUND = float(np.sqrt(-2.0 * np.log(1e-3)))
#: median of a 2-D Gaussian error's norm, in sigmas (Rayleigh): sqrt(2 ln 2)
RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))
#: the Huber loss turns linear at the 99 % quantile of the inliers' error norm, sqrt(-2 ln 0.01) sigma:
#: the chi-square bound already removes the gross errors, so the loss is least squares for almost
#: every inlier (a 90 % knee cost the 1-px synthetic self-calibration ~25 % of its accuracy)
HUBER_SIGMAS = float(np.sqrt(-2.0 * np.log(0.01)))
#: a global bundle adjustment each time the registered views have grown by this factor (every view
#: is also resected again after each: a pose placed under a poorer model is replaced)
GROWTH = 1.5
#: fewest resection inliers: four times the 3 points a pose needs, so the pose is overdetermined
MIN_RESECTION_INLIERS = 12
#: initial pairs tried (most shared tracks first) before the best grown model is kept
MAX_INITIAL_PAIRS = 3
#: the growth is repeated from its refined focal length, and from a ladder of guesses on that side,
#: when that ends beyond this factor of the guess, significantly (FOCAL_Z; up to MAX_RESTARTS more
#: growths, until the best ends within this factor of its own guess): castle-P19
#: grown from 0.6x and 1.6x the default ends at the same focal length (docs/BENCHMARKS.md §5), and the
#: seed's 136-degree synthetic lenses (f = 0.2 w, 6x below the default) need the ladder
RESTART_RATIO = 1.5
MAX_RESTARTS = 4
#: candidate initial pairs examined (F, H and GRIC each)
INITIAL_CANDIDATES = 8
#: iterations of the adjustments while growing (they start near their optimum) and at the end
GROWING_ITERATIONS = 15
FINAL_ITERATIONS = 50
# Each of them stops once two steps in a row lower chi-square (the cost over the residual
# variance) by less than this: a decrease of chi-square much below 1 is not statistically meaningful
# (Press et al., Numerical Recipes, §15.5). The growth's adjustments only decide the inliers, place
# the next views and start the release's projective adjustment (which converges on its own, to the
# same optimum from any start in its basin); on a turntable (a critical motion: the whole K free from
# three views on is not determined) they otherwise crept on to their iteration caps, K walking along
# the undetermined directions by < 0.1 px^2 of cost per iteration (templeRing). The release's rounds
# stop on the same rule until their inliers settle (the next round re-adjusts); the last converges
# (:data:`sfmcal.lm.NEGLIGIBLE_CHI2`, 0.1)

#: the restarts need the refined focal length beyond RESTART_RATIO of the guess at this two-sided
#: confidence, 99.9 % as the inlier bound (a normal quantile, 3.29 standard deviations): under a
#: critical motion the focal length is not determined and its drift is no evidence of a poor guess
FOCAL_Z = float(norm.isf(0.0005))
#: the inlier threshold of the initial pair's F in px (as the two-view stage, ~3 sigma of SIFT)
INITIAL_F_THRESHOLD_PX = 1.5


#: tracks used by the projective reconstruction: the longest MAX_TRACKS, and each view's
#: MIN_PER_IMAGE longest (the self-calibration needs well-conditioned cameras, not every point)
MAX_TRACKS = 2000
MIN_PER_IMAGE = 60
#: pairs of rays compared at once by :func:`_max_parallax` (~100 bytes of working arrays each: ~20 MB)
PARALLAX_CHUNK = 200_000


def select_tracks(xy: np.ndarray, max_tracks: int = MAX_TRACKS, min_per_image: int = MIN_PER_IMAGE) -> np.ndarray:
    """Indices (k,) sorted of the tracks used: the ``max_tracks`` longest, plus each image's
    ``min_per_image`` longest. xy: (n, m, 2) with NaN where unseen."""
    vis = np.all(np.isfinite(xy), axis=-1)
    L = vis.sum(axis=0)
    order = np.argsort(-L, kind="stable")
    chosen = np.zeros(len(L), bool)
    chosen[order[:max_tracks]] = True
    for r in range(vis.shape[0]):  # a loop over images
        own = order[vis[r, order]][:min_per_image]
        chosen[own] = True
    return np.flatnonzero(chosen)


@dataclass
class Growth:
    """A Euclidean reconstruction under the bootstrap camera (working pixels).

    K: (3, 3) bootstrap K with its refined focal length; R: (n, 3, 3), t: (n, 3) world-to-camera,
    NaN for unregistered views; points: (m, 3), NaN for untriangulated tracks; inliers: (n, m)
    bool, the observations in use; registered: (n,) bool; sigma: the noise estimate (px);
    initial_pair: (i, j); rms: reprojection RMS over the inliers (px); unregistered: {view:
    reason} for the views left out; adjustments: how many bundle adjustments ran;
    sigma_floor: the least sigma (px), the tracks' own inlier bound over ``CHI2_BOUND``;
    guess_focal: the focal length (px) of the K it was grown under; focal_sd: the standard deviation
    (px) of the refined focal length (the mean of fx, fy) by its final adjustment (NaN if held).
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    inliers: np.ndarray
    registered: np.ndarray
    sigma: float
    initial_pair: tuple[int, int]
    rms: float = float("nan")
    unregistered: dict = field(default_factory=dict)
    adjustments: int = 0
    sigma_floor: float = 0.0
    guess_focal: float = float("nan")
    focal_sd: float = float("nan")


def _sigma(err: np.ndarray, inliers: np.ndarray) -> float:
    """Noise sigma (px) from the reprojection error norms (n, m) of the ``inliers`` (n, m): the
    unbiased residual variance ``sum |r|^2 / (2 L - 3 p)`` over the points p seen by >= 2 inliers
    (L observations; each point absorbs 3 of its 2k coordinates' noise, HZ §A6.1; the cameras'
    few dof are neglected). A median would be robust but the norm of a point's residual is not
    Rayleigh-distributed when the point has few views (a two-view point leaves one dof), and the
    outliers are already out (the chi-square bound). NaN with no residual dof."""
    k = inliers.sum(axis=0)
    use = inliers & (k >= 2)[None, :]
    dof = 2 * use.sum() - 3 * int((k >= 2).sum())
    e = err[use]
    return float(np.sqrt(np.sum(e**2) / dof)) if dof > 0 and np.all(np.isfinite(e)) else float("nan")


def _standardise(err: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Error norms (n, m) divided by ``sqrt(1 - 3 / (2 k_j))``, k_j the views of point j in ``seen``.

    A point fitted to its own k observations absorbs 3 of their 2k coordinates' noise (the mean
    leverage of a least-squares fit is p / N, HZ §A6.1): a two-view point's residual is half the
    noise. Undeflated, the median would estimate sigma too small, the chi-square bound would
    reject good observations, and sigma would shrink again. Views with k < 2 get NaN.
    """
    k = seen.sum(axis=0).astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(k >= 2, np.sqrt(np.maximum(1.0 - 1.5 / k, 1e-12)), np.nan)
    return err / f[None, :]


def _classify(err: np.ndarray, z: np.ndarray, seen: np.ndarray, sigma: float) -> np.ndarray:
    """Inlier observations (n, m) bool: seen, in front (z > 0) and within the chi-square bound at
    ``sigma`` once standardised (:func:`_standardise`) over the point's candidate inliers (the
    observations within the bound before standardising: a superset, standardising only enlarges)."""
    bound = CHI2_BOUND * sigma
    cand = seen & (err < bound)
    with np.errstate(invalid="ignore"):
        return cand & (_standardise(err, cand) < bound) & (z > 0)


def _project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n, m, 2) and depths (n, m) of points X (m, 3) in cameras K [R_i | t_i] (n views)."""
    Y = np.einsum("nij,mj->nmi", R, X) + t[:, None, :]
    z = Y[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = Y[..., :2] / z[..., None]
    x = np.einsum("ij,nmj->nmi", K[:2, :2], u) + K[:2, 2]
    return x, z


def _errors(K, R, t, X, tracks) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection error norms (n, m) (NaN where unseen / unknown) and depths (n, m)."""
    x, z = _project(K, np.nan_to_num(R), np.nan_to_num(t), np.nan_to_num(X))
    err = np.linalg.norm(x - tracks, axis=-1)
    bad = ~posed(R, t)
    err[bad] = np.nan
    err[:, ~np.all(np.isfinite(X), axis=1)] = np.nan
    return err, z


def _cameras(K, R, t, reg) -> np.ndarray:
    """``K [R_i | t_i]`` (n, 3, 4), NaN rows where not ``reg``."""
    P = K @ np.concatenate([np.nan_to_num(R), np.nan_to_num(t)[:, :, None]], axis=2)
    return np.where(reg[:, None, None], P, np.nan)


def _pair_runs(k: np.ndarray, chunk: int) -> list[tuple[int, int]]:
    """Runs [p0, p1) of consecutive points whose pairs of views number at most ``chunk`` together
    (one point with more is a run of its own). k: (m,) views per point; a point of k views has
    k (k + 1) / 2 pairs (itself included)."""
    ends = np.cumsum(k * (k + 1) // 2)
    runs, p0 = [], 0
    while p0 < len(k):
        base = ends[p0 - 1] if p0 else 0
        p1 = max(p0 + 1, int(np.searchsorted(ends, base + chunk, side="right")))
        runs.append((p0, p1))
        p0 = p1
    return runs


def _view_pairs(k: np.ndarray, first: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every pair (a, b), a <= b, of observations of one point: indices (P,) into observations
    stored point after point, point j's k_j (k: (m,)) starting at ``first`` (m,), in the order of
    (point, a, b); P = sum_j k_j (k_j + 1) / 2."""
    obs = np.repeat(first, k) + (np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k))  # (L,)
    left = np.repeat(first + k, k) - obs  # the observations at or after each one in its point
    a = np.repeat(obs, left)
    b = a + (np.arange(left.sum()) - np.repeat(np.cumsum(left) - left, left))
    return a, b


def _max_parallax(R, t, X, use) -> np.ndarray:
    """Largest angle (m,) rad between the rays to each point X (m, 3) from the views ``use`` (n, m)
    (0 for a point seen by one view or none, or not finite): arccos of the least cosine over
    each point's pairs of unit rays (HZ §12.6: the depth of a point is known to within the noise
    over its parallax). R (n, 3, 3), t (n, 3) world to camera.

    Only the observations ``use`` and their pairs (sum_j k_j (k_j + 1) / 2 for k_j views, a ray
    with itself included), in runs of points of at most ``PARALLAX_CHUNK`` pairs: memory and work
    grow with the data, not with n^2 m (an (n, n, m) array of cosines was 2.4 GB at 160 views)."""
    C = -np.einsum("nji,nj->ni", np.nan_to_num(R), np.nan_to_num(t))  # centres (n, 3)
    pt, view = np.nonzero(use.T)  # the observations, point after point
    d = X[pt] - C[view]
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)  # (L, 3) unit rays
    k = np.bincount(pt, minlength=len(X))
    first = np.cumsum(k) - k
    least = np.full(len(X), np.inf)
    for p0, p1 in _pair_runs(k, PARALLAX_CHUNK):
        kr = k[p0:p1]
        a, b = _view_pairs(kr, first[p0:p1])
        cos = np.einsum("pk,pk->p", d[a], d[b])
        cos = np.where(np.isnan(cos), np.inf, cos)
        has = kr > 0
        starts = np.cumsum(kr * (kr + 1) // 2) - kr * (kr + 1) // 2
        least[p0:p1][has] = np.minimum.reduceat(cos, starts[has]) if len(cos) else np.inf
    return np.arccos(np.clip(least, -1, 1))


def _triangulate_checked(K, R, t, reg, tracks, cols, sigma, min_parallax):
    """Triangulate tracks ``cols`` (k,) from the registered views; keep those in front of every
    view that sees them, within the chi-square bound at ``sigma`` (:func:`_classify`), with
    parallax above ``min_parallax`` rad.

    Returns X (k, 3) with NaN rows for the rejected tracks. Observations beyond the bound are left
    out and the point triangulated once more from the rest (a wrong match in a long track).
    """
    sub = np.where(reg[:, None, None], tracks[:, cols], np.nan)
    cams = _cameras(K, R, t, reg)
    seen = np.all(np.isfinite(sub), axis=-1)
    use = seen
    for _pass in range(2):
        Xh = triangulate(cams, np.where(use[..., None], sub, np.nan))
        with np.errstate(divide="ignore", invalid="ignore"):
            X = (Xh[:3] / Xh[3]).T
        err, z = _errors(K, R, t, X, sub)
        good = _classify(err, z, seen, sigma)
        if np.array_equal(good, use):
            break
        use = good
    use = good  # the inliers of the last X
    in_front = np.all(~(seen & (err < CHI2_BOUND * sigma)) | (z > 0), axis=0)
    ok = (use.sum(axis=0) >= 2) & in_front & np.all(np.isfinite(X), axis=1)
    ok &= _max_parallax(R, t, X, use) > min_parallax
    X[~ok] = np.nan
    return X


def _pair_geometry(tracks: np.ndarray, vis: np.ndarray, i: int, j: int, rng: np.random.Generator, threshold: float):
    """The K-free part of a candidate initial pair (i, j): F by RANSAC and its inliers (m_ij,) over
    the tracks both see, or None when the pair shares too few tracks, F fails, or GRIC explains the
    matches better by a homography (Torr's GRIC, :func:`sfmcal.motion.gric`) and they carry no
    parallax off it (:func:`sfmcal.epipolar.parallax_test`: a dominant plane with relief does):
    no parallax to start from."""
    both = vis[i] & vis[j]
    if both.sum() < 2 * MIN_RESECTION_INLIERS:
        return None
    xa, xb = tracks[i, both], tracks[j, both]
    try:
        F, inl = ransac_fundamental(xa, xb, rng, threshold=threshold)
    except SfmcalError:
        return None
    dF = sampson_distance(F, xa, xb)
    sigma = max(1.4826 * float(np.median(dF[inl])), 1e-3)
    try:
        H, _ = ransac_homography(xa, xb, rng, threshold=threshold)
        g_H = gric(0.5 * transfer_distance(H, xa, xb) ** 2, sigma, 2, 8)
    except SfmcalError:
        g_H = np.inf
    g_F = gric(dF**2, sigma, 3, 7)
    if g_H <= g_F and not parallax_test(xa, xb, H, rng, threshold).significant:
        return None  # no parallax off the homography (a dominant plane with relief has some)
    return F, inl


def _initial_candidates(tracks: np.ndarray, vis: np.ndarray, K0: np.ndarray, rng: np.random.Generator,
                        threshold: float, geometry: dict | None = None) -> list:
    """Candidate initial pairs, best first: ``[(i, j, R, t), ...]`` with (R, t) of view j
    relative to view i (unit baseline), for the pairs (of the ``INITIAL_CANDIDATES`` sharing the
    most tracks) whose matches GRIC explains better by F than by a homography, ordered by the
    depth information of their points, (F inliers in front of both cameras) x (median parallax)^2.
    geometry: {(i, j): :func:`_pair_geometry`'s result}, filled and reused (F does not depend on
    K0: the growths under other K's of one reconstruction need not draw it again)."""
    n = vis.shape[0]
    geometry = {} if geometry is None else geometry
    common = vis.astype(float) @ vis.T.astype(float)
    iu = np.triu_indices(n, 1)
    order = np.argsort(-common[iu], kind="stable")
    out = []
    for k in order[:INITIAL_CANDIDATES]:
        i, j = int(iu[0][k]), int(iu[1][k])
        if (i, j) not in geometry:
            geometry[(i, j)] = _pair_geometry(tracks, vis, i, j, rng, threshold)
        if geometry[(i, j)] is None:
            continue
        F, inl = geometry[(i, j)]
        both = vis[i] & vis[j]
        xa, xb = tracks[i, both], tracks[j, both]
        E = K0.T @ F @ K0
        Kinv = np.linalg.inv(K0)  # normalised coordinates: OpenCV's camera has no skew, K0 may have one
        na = np.concatenate([xa[inl], np.ones((int(inl.sum()), 1))], axis=1) @ Kinv.T
        nb = np.concatenate([xb[inl], np.ones((int(inl.sum()), 1))], axis=1) @ Kinv.T
        pa = np.ascontiguousarray(na[:, :2] / na[:, 2:], dtype=np.float64)
        pb = np.ascontiguousarray(nb[:, :2] / nb[:, 2:], dtype=np.float64)
        n_front, R, t, front, Xh = cv2.recoverPose(E, pa, pb, np.eye(3), distanceThresh=1e6)
        t = t.ravel() / max(np.linalg.norm(t), 1e-300)
        # parallax: the angle at each point in front between the rays from the two centres
        X = (Xh[:3] / Xh[3]).T[front.ravel() > 0]
        r1 = X / np.linalg.norm(X, axis=1, keepdims=True)
        r2 = X + R.T @ t  # X - C2, C2 = -R^T t
        r2 = r2 / np.linalg.norm(r2, axis=1, keepdims=True)
        angle = float(np.median(np.arccos(np.clip(np.sum(r1 * r2, axis=1), -1, 1)))) if len(X) else 0.0
        # a start's structure is as good as the depth information of its points: n angle^2 (each
        # point's depth is known to sigma / (f angle), HZ §12.6)
        out.append((int(n_front) * angle**2, i, j, R, t))
    out.sort(key=lambda c: -c[0])
    return [c[1:] for c in out]


def _resect(K, X, x, mask, thr, seed: int):
    """Pose (R (3, 3), t (3,)) of a view from points X (m, 3) and its pixels x (m, 2) where
    ``mask`` (m,), by P3P in RANSAC then LM on the inliers; None with too few inliers."""
    idx = np.flatnonzero(mask)
    if len(idx) < MIN_RESECTION_INLIERS:
        return None
    obj = np.ascontiguousarray(X[idx], dtype=np.float64)
    # in normalised coordinates K^-1 x: OpenCV's camera has no skew, K here may have one
    xh = np.concatenate([x[idx], np.ones((len(idx), 1))], axis=1) @ np.linalg.inv(K).T
    img = np.ascontiguousarray(xh[:, :2] / xh[:, 2:], dtype=np.float64)
    f = np.sqrt(abs(K[0, 0] * K[1, 1]))
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, np.eye(3), None, iterationsCount=1000,
                                             reprojectionError=thr / f, confidence=0.9999, flags=cv2.SOLVEPNP_AP3P)
    if not ok or inl is None or len(inl) < MIN_RESECTION_INLIERS:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], np.eye(3), None, rvec, tvec)
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def _reresect(g: Growth, tracks: np.ndarray, vis: np.ndarray, seed: int) -> None:
    """Resect every registered view again against the current points and keep the new pose where
    more observations agree with it: a view placed early under a poor K keeps a wrong pose that
    the adjustment cannot leave (its observations are outliers of that pose)."""
    tri = np.all(np.isfinite(g.points), axis=1)
    bound = CHI2_BOUND * g.sigma
    changed = False
    for k in np.flatnonzero(g.registered):
        pose = _resect(g.K, g.points, tracks[k], vis[k] & tri, bound, seed + int(k))
        if pose is None:
            continue
        e_old, z_old = _errors(g.K, g.R[k:k + 1], g.t[k:k + 1], g.points, tracks[k:k + 1])
        e_new, z_new = _errors(g.K, pose[0][None], pose[1][None], g.points, tracks[k:k + 1])
        if ((e_new < bound) & (z_new > 0)).sum() > ((e_old < bound) & (z_old > 0)).sum():
            g.R[k], g.t[k] = pose
            changed = True
    if changed:
        _triangulate_new(g, tracks, vis)


def _adjust(g: Growth, tracks: np.ndarray, vis: np.ndarray, max_nfev: int, fix_focal: bool,
            final: bool = False) -> None:
    """Bundle-adjust ``g`` in place (poses, points, the whole K unless ``fix_focal``), then
    re-estimate sigma and recompute the inliers and the points from the adjusted state. The
    ``final`` adjustment also sets ``g.focal_sd``, the focal length's standard deviation (from the
    adjustment's covariance of K: HZ §5.2.4, §A6.3; NaN when held)."""
    obs = np.where(g.inliers[..., None], tracks, np.nan)
    R = np.where(g.registered[:, None, None], g.R, np.nan)
    t = np.where(g.registered[:, None], g.t, np.nan)
    # from three views on, the whole K (focal lengths, principal point, skew) is free, so the bootstrap
    # can fit any pinhole camera and its residuals are the noise, not a wrong model
    ba = bundle_adjust(g.K, R, t, g.points, obs, refine_skew=not fix_focal, square_pixels=fix_focal,
                       fix_principal_point=fix_focal, fix_focal=fix_focal,
                       loss="huber", f_scale=HUBER_SIGMAS * g.sigma, max_nfev=max_nfev, chi2_tol=NEGLIGIBLE_CHI2,
                       covariance=final and not fix_focal)
    if final:  # q = (fx, fy, cx, cy, skew): the mean focal length's variance
        w = np.array([0.5, 0.5, 0.0, 0.0, 0.0])
        g.focal_sd = float("nan") if fix_focal else float(np.sqrt(max(w @ ba.q_covariance @ w, 0.0)))
    g.K = ba.K / ba.K[2, 2]
    g.R = np.where(g.registered[:, None, None], ba.R, np.nan)
    g.t = np.where(g.registered[:, None], ba.t, np.nan)
    keep = np.all(np.isfinite(g.points), axis=1) & np.all(np.isfinite(ba.points), axis=1)
    g.points = np.where(keep[:, None], ba.points, np.nan)
    g.adjustments += 1
    _refilter(g, tracks, vis)


def _refilter(g: Growth, tracks: np.ndarray, vis: np.ndarray) -> None:
    """Re-estimate sigma from every observation of the triangulated points, then take as inliers
    the observations within the chi-square bound and in front; drop points left with < 2."""
    err, z = _errors(g.K, g.R, g.t, g.points, tracks)
    seen = vis & g.registered[:, None] & np.all(np.isfinite(g.points), axis=1)[None]
    # sigma from the inliers' residual dof, unless most of ALL the observations of the model's points
    # disagree more than that (their median, standardised, Rayleigh): then the model is what is
    # wrong (views placed under a K far from the data's), not the majority of the observations, and
    # the bound widens so that the adjustment sees them (breakdown point 50 %)
    prev = g.inliers & seen
    s_med = float(np.nanmedian(_standardise(err, seen)[seen]) / RAYLEIGH_MEDIAN) if seen.any() else 0.0
    g.sigma = max(_sigma(err, prev), s_med, g.sigma_floor)
    g.inliers = _classify(err, z, seen, g.sigma)
    # a point with a depth of the wrong sign in a view that sees it is not a point of the scene
    behind = np.any(seen & (err < CHI2_BOUND * g.sigma) & (z <= 0), axis=0)
    bad = (g.inliers.sum(axis=0) < 2) | behind
    g.points[bad] = np.nan
    g.inliers[:, bad] = False
    g.rms = float(np.sqrt(np.mean(err[g.inliers] ** 2))) if g.inliers.any() else float("nan")


def _min_parallax(g: Growth) -> float:
    """The smallest parallax (rad) a new point must have: the angle the chi-square bound of the
    noise subtends in two views (sqrt 2 sigma / f each way), so its depth has a certain sign."""
    if not np.isfinite(g.sigma):  # the first points, before any noise estimate: cheirality only
        return 0.0
    return CHI2_BOUND * np.sqrt(2.0) * g.sigma / g.K[0, 0]


def _triangulate_new(g: Growth, tracks: np.ndarray, vis: np.ndarray) -> None:
    """Triangulate (checked) every untriangulated track seen by two registered views."""
    tri = np.all(np.isfinite(g.points), axis=1)
    cand = np.flatnonzero(~tri & ((vis & g.registered[:, None]).sum(axis=0) >= 2))
    if len(cand):
        g.points[cand] = _triangulate_checked(g.K, g.R, g.t, g.registered, tracks, cand, g.sigma,
                                              _min_parallax(g))
    err, z = _errors(g.K, g.R, g.t, g.points, tracks)
    seen = vis & g.registered[:, None] & np.all(np.isfinite(g.points), axis=1)[None]
    g.inliers = _classify(err, z, seen, g.sigma)


def _start_pair(tracks, vis, K0, i0, j0, R01, t01, pnp_threshold: float) -> Growth:
    """Step 1's reconstruction: views i0 (``[I | 0]``) and j0 (R01 (3, 3), t01 (3,)) under K0 (3, 3),
    their points triangulated under cheirality only, then sigma estimated and the inliers taken."""
    n, m, _ = tracks.shape
    g = Growth(K=K0.copy(), R=np.full((n, 3, 3), np.nan), t=np.full((n, 3), np.nan),
               points=np.full((m, 3), np.nan), inliers=np.zeros((n, m), bool), registered=np.zeros(n, bool),
               sigma=np.inf, initial_pair=(i0, j0), sigma_floor=pnp_threshold / CHI2_BOUND,
               guess_focal=float(K0[0, 0]))
    g.R[i0], g.t[i0] = np.eye(3), np.zeros(3)
    g.R[j0], g.t[j0] = R01, t01
    g.registered[[i0, j0]] = True
    # the first points: cheirality only. Under a guessed K the two views cannot fit F exactly (5 dof
    # of a calibrated pair against F's 7), so their errors are larger than the noise; sigma is
    # then estimated from those errors and shrinks as the focal length is refined
    g.sigma = np.inf
    _triangulate_new(g, tracks, vis)
    _refilter(g, tracks, vis)
    return g


def _register_views(g: Growth, tracks, vis, seed: int) -> None:
    """Steps 2-4 in place: the next view (most triangulated points seen) resected, its new points
    triangulated; a bundle adjustment with re-resection each time the registered views grow by
    ``GROWTH``; a view whose resection fails waits until it sees more triangulated points."""
    last_ba = 2
    waiting: dict[int, int] = {}  # view -> triangulated points it saw when its resection failed
    while True:
        tri = np.all(np.isfinite(g.points), axis=1)
        counts = np.where(g.registered, -1, (vis & tri[None]).sum(axis=1))
        order = [int(k) for k in np.argsort(-counts, kind="stable")
                 if counts[k] >= MIN_RESECTION_INLIERS and counts[k] > waiting.get(int(k), -1)]
        if not order:
            break
        k = order[0]
        pose = _resect(g.K, g.points, tracks[k], vis[k] & tri, CHI2_BOUND * g.sigma, seed + k)
        if pose is None:
            waiting[k] = int(counts[k])
            continue
        g.R[k], g.t[k] = pose
        g.registered[k] = True
        waiting.clear()  # the model changed: every waiting view may now resect
        _triangulate_new(g, tracks, vis)
        # the view that completes the model is adjusted like any other before the re-resection and
        # the final adjustment: skipping it (2843fa1, reverted) saved Herz-Jesus-P8 15 iterations but
        # left the last view of a 5-view scene, a fifth of the cameras, to the final adjustment from
        # its PnP pose; 40 scenes of 1 px (docs/BENCHMARKS.md §9): 3 self-calibration failures, not 1
        if g.registered.sum() >= GROWTH * last_ba:
            _adjust(g, tracks, vis, GROWING_ITERATIONS, fix_focal=False)
            _reresect(g, tracks, vis, seed)
            _triangulate_new(g, tracks, vis)
            last_ba = int(g.registered.sum())


def _drop_weak_views(g: Growth, tracks, vis) -> np.ndarray:
    """Unregister (in place) the views left with fewer inliers than a pose needs (their cameras would
    be guesses), with their reasons in ``g.unregistered``. Returns weak (n,) bool."""
    weak = g.registered & (g.inliers.sum(axis=1) < MIN_RESECTION_INLIERS)
    for k in np.flatnonzero(weak):
        g.unregistered[int(k)] = (f"only {int(g.inliers[k].sum())} of its observations agree with the model "
                                  f"(a pose needs {MIN_RESECTION_INLIERS})")
    if weak.any():
        g.registered &= ~weak
        g.R[weak], g.t[weak] = np.nan, np.nan
        g.inliers[weak] = False
        _refilter(g, tracks, vis)
    return weak


def _grow_from(tracks, vis, K0, i0, j0, R01, t01, seed: int, pnp_threshold: float) -> Growth:
    """Grow a reconstruction from the initial pair (i0, j0) with view j0's pose (R01, t01) (module
    docstring, steps 1-5): the pair (:func:`_start_pair`), the views one by one
    (:func:`_register_views`), the final adjustment, the weak views dropped (:func:`_drop_weak_views`)."""
    n = tracks.shape[0]
    g = _start_pair(tracks, vis, K0, i0, j0, R01, t01, pnp_threshold)
    if np.all(np.isfinite(g.points), axis=1).sum() < MIN_RESECTION_INLIERS:
        g.unregistered = {k: "the initial pair triangulated too few points" for k in range(n) if not g.registered[k]}
        return g
    _adjust(g, tracks, vis, GROWING_ITERATIONS, fix_focal=True)
    _register_views(g, tracks, vis, seed)
    _reresect(g, tracks, vis, seed)
    _adjust(g, tracks, vis, FINAL_ITERATIONS, fix_focal=g.registered.sum() < 3, final=True)
    _triangulate_new(g, tracks, vis)
    _refilter(g, tracks, vis)
    weak = _drop_weak_views(g, tracks, vis)
    tri = np.all(np.isfinite(g.points), axis=1)
    for k in np.flatnonzero(~g.registered & ~weak):
        seen = int((vis[k] & tri).sum())
        g.unregistered[int(k)] = (f"resection failed: fewer than {MIN_RESECTION_INLIERS} of its {seen} "
                                  "triangulated points agree with one pose" if seen >= MIN_RESECTION_INLIERS else
                                  f"it sees {seen} triangulated points (a pose needs {MIN_RESECTION_INLIERS})")
    return g


def _score(g: Growth | None) -> tuple[int, int]:
    """How good a growth is: (registered views, inlier observations); (-1, -1) for None."""
    return (int(g.registered.sum()), int(g.inliers.sum())) if g is not None else (-1, -1)


def _grow_under(tracks, vis, K, rng, initial_threshold: float, seed: int, geometry: dict | None = None) -> Growth | None:
    """The growth from the best initial pair under K (3, 3), or None when no pair can start;
    geometry: the pairs' F (:func:`_initial_candidates`)."""
    c = _initial_candidates(tracks, vis, K, rng, initial_threshold, geometry)
    return _grow_from(tracks, vis, K, *c[0], seed, initial_threshold) if c else None


def _focal_interval(g: Growth) -> tuple[float, float]:
    """The ``FOCAL_Z`` (99.9 %) confidence interval (px) of the growth's refined focal length, the
    mean of fx and fy: ``f -+ FOCAL_Z g.focal_sd``. Unbounded when that is unknown (NaN: the focal
    length was held, with fewer than three views)."""
    f = 0.5 * (g.K[0, 0] + g.K[1, 1])
    half = FOCAL_Z * g.focal_sd if np.isfinite(g.focal_sd) else np.inf
    return f - half, f + half


def _held_back(g: Growth, guess: float) -> bool:
    """Whether the growth's focal length ended beyond ``RESTART_RATIO`` of ``guess`` (px) with its
    whole confidence interval (:func:`_focal_interval`): evidence that the guess held it back."""
    lo, hi = _focal_interval(g)
    return bool(hi < guess / RESTART_RATIO or lo > guess * RESTART_RATIO)


def _restart_ladder(best: Growth, K0, tracks, vis, rng, initial_threshold: float, seed: int,
                    geometry: dict | None = None) -> Growth:
    """The restarts of step 5: when the focal length refined on the way ends beyond
    ``RESTART_RATIO`` of the guess K0's (3, 3) (significantly: :func:`_held_back`), regrown from it
    and from a ladder of guesses on that side (factors of 2, up to ``MAX_RESTARTS``); the growth
    that scores best is returned. The ladder stops once the best growth so far ended where it was
    started (not :func:`_held_back` from its own guess): no start nearer the data's focal length is
    then indicated. geometry: the pairs' F (:func:`_initial_candidates`)."""
    f0 = K0[0, 0]
    ratio = best.K[0, 0] / K0[0, 0]
    if not (np.isfinite(ratio) and ratio > 0 and _held_back(best, f0)):
        return best
    side = 0.5 if ratio < 1 else 2.0
    guesses = [best.K[0, 0]] + [f0 * side**k for k in range(1, MAX_RESTARTS + 1)]
    tried = [f0]
    for f in guesses:
        if any(1.0 / RESTART_RATIO <= f / t <= RESTART_RATIO for t in tried):
            continue
        if np.isfinite(best.guess_focal) and best.guess_focal != f0 and not _held_back(best, best.guess_focal):
            break
        tried.append(f)
        Kf = K0.copy()
        Kf[0, 0] = Kf[1, 1] = f
        g = _grow_under(tracks, vis, Kf, rng, initial_threshold, seed, geometry)
        if _score(g) > _score(best):
            best = g
    return best


def grow_reconstruction(tracks: np.ndarray, image_size, rng: np.random.Generator | None = None,
                        focal: float | None = None,
                        initial_threshold: float = INITIAL_F_THRESHOLD_PX) -> Growth:
    """Grow a Euclidean reconstruction under a guessed camera (module docstring, steps 1-5).

    tracks: (n, m, 2) pixels, NaN where unseen; image_size: (width, height); focal: the
    bootstrap focal length in px (default ``DEFAULT_FOCAL_FACTOR * max(w, h)``); rng: for the
    initial pair's RANSAC (default ``default_rng(0)``). Up to ``MAX_INITIAL_PAIRS`` initial
    pairs are tried while some view stays unregistered; the model with the most views wins
    (then the most inlier observations). Returns a :class:`Growth`.
    Raises NotEnoughDataError when no pair can start a reconstruction.
    """
    return _grown(tracks, image_size, rng, focal, initial_threshold)[0]


def _grown(tracks, image_size, rng, focal, initial_threshold: float, speculate: bool = False,
           release: bool = False):
    """:func:`grow_reconstruction`; with ``speculate``, the work that may be needed next computed
    ahead in a child process (:class:`Speculative`: module docstring, "Two cores"); with
    ``release`` too, the first growth's release (:func:`_release_growth`) among that work.
    Returns (the best Growth, its release when computed ahead, else None)."""
    tracks = np.asarray(tracks, float)
    rng = np.random.default_rng(0) if rng is None else rng
    w, h = image_size
    f0 = float(focal) if focal is not None else DEFAULT_FOCAL_FACTOR * max(w, h)
    K0 = np.array([[f0, 0.0, (w - 1) / 2.0], [0.0, f0, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    vis = np.all(np.isfinite(tracks), axis=-1)
    geometry: dict = {}  # each candidate pair's F, drawn once for every growth (it does not depend on K)
    cands = _initial_candidates(tracks, vis, K0, rng, initial_threshold, geometry)
    if not cands:
        raise NotEnoughDataError(
            "no pair of views can start the reconstruction: every pair sharing many tracks is explained by a "
            "homography (a pure rotation or a planar scene) or shares too few tracks",
            remedy="move_between_shots")
    seed = int(rng.integers(2**31 - 1))
    first = _first_growth(tracks, vis, K0, cands[:MAX_INITIAL_PAIRS], seed, initial_threshold, speculate)
    ahead = Speculative.start(_release_growth, first, tracks, vis) if speculate and release else None
    try:
        # grown once more from its own refined K (focal lengths, principal point, skew): views and points
        # placed early under the guess (a principal point 0.6 f off centre in the seed's synthetic
        # cameras) are placed again under a K near the data's, so the model depends on the guess only
        # through the first growth's K; the one that explains more observations is kept
        g = _grow_under(tracks, vis, first.K.copy(), rng, initial_threshold, seed, geometry)
        best = first
        if _score(g) > _score(best):
            best = g
            if ahead is not None:  # the first growth can no longer win (the ladder only replaces a better one)
                ahead.cancel()
        # the guess chooses the basin: when the focal length refined on the way ends far from the
        # guess (beyond RESTART_RATIO either way, by more than its 99.9 % confidence interval), the growth
        # may have been held back by a poor start (views placed under a K several times off); it is
        # grown again from the refined focal length and from a ladder of guesses on that side (factors
        # of 2) until the best growth ends where it started, and the model that explains the most
        # observations is kept
        best = _restart_ladder(best, K0, tracks, vis, rng, initial_threshold, seed, geometry)
        return best, (ahead.result() if ahead is not None and best is first else None)
    finally:
        if ahead is not None:
            ahead.cancel()


def _first_growth(tracks, vis, K0, cands: list, seed: int, initial_threshold: float, speculate: bool) -> Growth:
    """The growth under K0 (3, 3) from the candidate initial pairs ``cands`` (:func:`_initial_candidates`)
    in order, until one registers every view; the best (:func:`_score`). With ``speculate``, the
    second candidate's growth is computed ahead in a child process while the first grows (taken if
    the first leaves a view out, else cancelled: :class:`Speculative`); a third, rarer, is grown
    here when needed (ahead of nothing: this process would only wait)."""
    ahead = (Speculative.start(_grow_from, tracks, vis, K0, *cands[1], seed, initial_threshold)
             if speculate and len(cands) > 1 else None)
    first = None
    try:
        for k, cand in enumerate(cands):
            g = ahead.result() if k == 1 and ahead is not None else \
                _grow_from(tracks, vis, K0, *cand, seed, initial_threshold)
            if _score(g) > _score(first):
                first = g
            if first.registered.all():
                break
    finally:
        if ahead is not None:
            ahead.cancel()
    return first


def _norm_errors(P: np.ndarray, X: np.ndarray, xn: np.ndarray, seen: np.ndarray, scale: float) -> np.ndarray:
    """Reprojection error norms (c, m) in px of points X (4, m) in cameras P (c, 3, 4), both in
    the normalised coordinates of xn (c, m, 2); NaN where not ``seen``."""
    return np.linalg.norm(reprojection_residuals(P, X, np.where(seen[..., None], xn, np.nan)), axis=-1) * scale


def _refine_points(P: np.ndarray, X: np.ndarray, xn: np.ndarray, use: np.ndarray, iterations: int = 5) -> np.ndarray:
    """Gauss–Newton on each point's reprojection error (the geometric triangulation of HZ §12.3,
    started at the DLT, which minimises an algebraic error that a skewed projective frame makes
    a poor proxy), all points at once. P: (c, 3, 4); X: (4, m); xn: (c, m, 2); use: (c, m) bool.
    Each step moves X in the chart orthogonal to it (3 dof). Returns X (4, m), unit columns."""
    X = X / np.maximum(np.linalg.norm(X, axis=0), 1e-300)
    for _ in range(iterations):
        u = np.einsum("cij,jm->cmi", P, X)
        with np.errstate(divide="ignore", invalid="ignore"):
            iw = 1.0 / u[..., 2]
            r = u[..., :2] * iw[..., None] - xn
        ok = use & np.isfinite(r).all(axis=-1)
        r = np.where(ok[..., None], r, 0.0)
        D = np.zeros(u.shape[:2] + (2, 3))
        D[..., 0, 0] = D[..., 1, 1] = np.where(ok, iw, 0.0)
        D[..., :, 2] = np.where(ok[..., None], -u[..., :2] * (iw**2)[..., None], 0.0)
        N = _complement_bases(X.T)  # (m, 4, 3)
        J = np.einsum("cmab,cbk,mkl->cmal", D, P, N)  # (c, m, 2, 3)
        A = np.einsum("cmai,cmaj->mij", J, J) + 1e-12 * np.eye(3)
        b = np.einsum("cmai,cma->mi", J, r)
        step = -np.linalg.solve(A, b[..., None])[..., 0]
        X = X + np.einsum("mkl,ml->km", N, step)
        X = X / np.maximum(np.linalg.norm(X, axis=0), 1e-300)
    return X


def _robust_triangulate(P: np.ndarray, xn: np.ndarray, seen: np.ndarray, bound: float) -> np.ndarray:
    """Each track's point from the views that agree on it: the DLT of all its views refined
    (:func:`_refine_points`); where fewer than two views then lie within ``bound`` (a wrong
    match in the track), the best pair of views (most views within the bound: a RANSAC over the
    track's view pairs, all tracks at once per pair); then refined on the views within the bound.
    P: (c, 3, 4); xn: (c, m, 2); seen: (c, m); bound in the units of xn. Returns X (4, m)."""
    def within(X):
        d = np.linalg.norm(reprojection_residuals(P, X, np.where(seen[..., None], xn, np.nan)), axis=-1)
        return seen & (d < bound)

    X = _refine_points(P, triangulate(P, np.where(seen[..., None], xn, np.nan)), xn, seen)
    near = within(X)
    bad = np.flatnonzero(near.sum(axis=0) < 2)
    if len(bad):
        best = near[:, bad].sum(axis=0)
        c = P.shape[0]
        for a in range(c):  # the view pairs (c^2 / 2 small DLTs over the failing tracks)
            for b in range(a + 1, c):
                has = seen[a, bad] & seen[b, bad]
                if not has.any():
                    continue
                cols = bad[has]
                two = np.zeros_like(seen[:, cols])
                two[[a, b]] = True
                Xp = triangulate(P, np.where(two[..., None], xn[:, cols], np.nan))
                d = np.linalg.norm(reprojection_residuals(P, Xp, np.where(seen[:, cols, None], xn[:, cols], np.nan)),
                                   axis=-1)
                cnt = (seen[:, cols] & (d < bound)).sum(axis=0)
                better = cnt > best[has]
                X[:, cols[better]] = Xp[:, better]
                best[np.flatnonzero(has)[better]] = cnt[better]
        near = within(X)
    again = near.sum(axis=0) >= 2
    X[:, again] = _refine_points(P, X[:, again], xn[:, again], near[:, again])
    return X


def _release(P: np.ndarray, X: np.ndarray, xn: np.ndarray, seen: np.ndarray, mask: np.ndarray, scale: float,
             sigma_floor: float, max_rounds: int = 4):
    """The projective bundle adjustment of the grown model, its inliers decided by its own residuals.

    P: (c, 3, 4) cameras, X: (4, m) points (any values where ``mask`` has < 2 entries), in the
    normalised coordinates of xn (c, m, 2); seen: (c, m) the observations; mask: (c, m) the
    growth's inliers; scale: px per normalised unit; sigma_floor: the least sigma (px).
    Each round adjusts (Huber, all 11 dof per camera: HZ §18.1) on the current inliers, then
    re-triangulates every track seen twice (DLT) and takes as inliers the observations within the
    chi-square bound (standardised) whose depth sign agrees with the track's (the sign
    conditions ``P_i X_j = w_ij x_ij``, w_ij > 0, of HZ §21.1); until the inliers stop changing.
    So the final set is a function of the projective solution, not of the bootstrap that led
    there (the same observations from any start in the basin: the same K). The rounds stop on a
    negligible chi-square decrease (``NEGLIGIBLE_CHI2``) until the inliers settle; from then on,
    and in the last allowed round (``max_rounds``), they converge fully (``BA_FTOL``).
    Returns (P, X (4, m), mask (c, m), sigma px, rounds).
    """
    sigma = sigma_floor
    polish = False  # the inliers settled: converge fully
    for rounds in range(1, max_rounds + 1):
        polish = polish or rounds == max_rounds
        tri = mask.sum(axis=0) >= 2
        ci, pj = np.nonzero(mask[:, tri])
        P, Xt = _bundle_adjust(P, X[:, tri], ci, pj, xn[:, tri][ci, pj], loss="huber",
                               f_scale=HUBER_SIGMAS * sigma / scale, max_iterations=200,
                               chi2_tol=0.0 if polish else NEGLIGIBLE_CHI2)
        X = X.copy()
        X[:, tri] = Xt
        d = _norm_errors(P, X, xn, seen, scale)
        sigma = max(_sigma(d, mask), sigma_floor)
        # every other track seen twice: triangulated from all its views, then again from those
        # within the bound (a wrong match in a long track), whatever the growth made of it
        new = ~tri & (seen.sum(axis=0) >= 2)
        if new.any():
            Xn = _robust_triangulate(P, xn[:, new], seen[:, new], CHI2_BOUND * sigma / scale)
            X[:, new] = Xn
            d[:, new] = _norm_errors(P, Xn, xn[:, new], seen[:, new], scale)
        # cheirality (HZ §21.1): the growth's plane at infinity (0, 0, 0, 1) separated its points
        # (X_4 = 1) from its cameras (all in front: w_ij > 0); the adjustment moves the frame only
        # as far as the data need, so a point of the scene keeps X_4 > 0 and w_ij > 0 in every
        # view that sees it. A track that needs X_4 < 0 lies beyond the plane at infinity of the
        # scene (a wrong track that is consistent only projectively) and has no inliers.
        X = X * np.where(X[3] < 0, -1.0, 1.0)[None, :]
        w = np.einsum("cj,jm->cm", P[:, 2, :], X)
        cand = seen & (d < CHI2_BOUND * sigma)
        with np.errstate(invalid="ignore"):
            new_mask = cand & (_standardise(d, cand) < CHI2_BOUND * sigma) & (w > 0)
        new_mask &= (new_mask.sum(axis=0) >= 2)[None, :]
        if np.array_equal(new_mask, mask):
            if polish:
                break
            polish = True
        mask = new_mask
    return P, X, mask, sigma, rounds


def _release_growth(g: Growth, tracks: np.ndarray, vis: np.ndarray):
    """The release (:func:`_release`) of growth ``g``: its registered cameras ``K [R_i | t_i]`` and
    points into the projective bundle adjustment, in the coordinates normalised by one similarity
    of all tracks (HZ §4.4.4). tracks: (n, m, 2) px; vis: (n, m). Returns (T (3, 3) the
    normalisation, P (c, 3, 4) normalised cameras of the c registered views, X (4, m), mask (c, m)
    the inliers, sigma px)."""
    m = tracks.shape[1]
    reg = g.registered
    T = normalizing_transform(np.where(vis[..., None], tracks, 0.0).reshape(-1, 2), vis.ravel())
    xn = apply_normalization(T, np.where(vis[..., None], tracks, np.nan))
    scale = 1.0 / T[0, 0]
    tri0 = np.all(np.isfinite(g.points), axis=1)
    X0 = np.concatenate([np.nan_to_num(g.points), np.ones((m, 1))], axis=1).T
    mask0 = g.inliers[reg] & tri0[None]
    P, X, mask, sigma, _ = _release(T @ _cameras(g.K, g.R, g.t, reg)[reg], X0, xn[reg], vis[reg], mask0, scale,
                                    g.sigma_floor)
    return T, P, X, mask, sigma


def incremental_projective_reconstruction(
    tracks: np.ndarray, image_size, rng: np.random.Generator | None = None, focal: float | None = None,
    initial_threshold: float = INITIAL_F_THRESHOLD_PX, speculate: bool = False,
) -> ProjectiveReconstruction:
    """All views in one projective, quasi-affine, rounded basis, grown with cheirality at every step.

    tracks: (n, m, 2) pixels, NaN where unseen; image_size: (width, height); focal: the bootstrap
    focal length (px; it chooses the basin, not the result); rng: default ``default_rng(0)``;
    initial_threshold: the inlier bound (px) the tracks were verified under (the two-view stage's
    F threshold): the least chi-square bound used, since SIFT's noise grows with the keypoint's
    scale and a median-based sigma describes only the finest keypoints.
    :func:`grow_reconstruction`, then the release (:func:`_release`): the cameras ``K [R_i | t_i]``
    and the points go into the projective bundle adjustment, all 11 dof per camera, in the
    coordinates normalised by one similarity of all tracks, the inliers re-decided from its own
    residuals; then the quasi-affine rounded frame (HZ §21.4, seed §4.4).
    speculate: compute ahead, in a forked child process, the work that may be needed next (the
    first growth's release during its regrowth, the second initial pair's growth: module docstring,
    "Two cores"); for a caller with a core to spare (``--workers`` > 1). The result is the same
    bit for bit with or without it.
    Returns a :class:`~sfmcal.projective.ProjectiveReconstruction` (cameras in pixel
    coordinates; ``unregistered`` says why each missing view is missing).
    Raises NotEnoughDataError when no pair can start a reconstruction.
    """
    tracks = np.asarray(tracks, float)
    if tracks.ndim != 3 or tracks.shape[-1] != 2 or tracks.shape[0] < 2:
        raise NotEnoughDataError(f"tracks must be an (n_views >= 2, n_points, 2) array, got shape {tracks.shape}",
                                 remedy="two_images")
    n, m, _ = tracks.shape
    vis = np.all(np.isfinite(tracks), axis=-1)
    try:
        # speculating, the first growth's release runs beside its regrowth (same result: :func:`_grown`)
        g, released = _grown(tracks, image_size, rng, focal, initial_threshold, speculate, release=True)
        T, P, X, mask, sigma = released if released is not None else _release_growth(g, tracks, vis)
    finally:
        reap_killed(block=True)  # the speculative children killed on the way (gone by now)
    reg = g.registered
    tri = mask.sum(axis=0) >= 2
    # the bootstrap's plane at infinity (0, 0, 0, 1), with its points and cameras in front, settles the
    # orientation where the images leave two quasi-affine frames (HZ §21, Hartley 1998)
    Pr, Xr, front_t, quasi_affine, ambiguous = _quasi_affine_rounded(P, X[:, tri], mask[:, tri],
                                                                     prefer=np.array([0.0, 0.0, 0.0, 1.0]))
    cams = np.full((n, 3, 4), np.nan)
    cams[reg] = np.linalg.inv(T) @ Pr
    cams[reg] /= np.linalg.norm(cams[reg], axis=(1, 2), keepdims=True)
    points = np.full((4, m), np.nan)
    points[:, tri] = Xr
    in_front = np.zeros(m, bool)
    in_front[tri] = front_t
    inliers = np.zeros((n, m), bool)
    inliers[np.ix_(reg, tri)] = mask[:, tri]
    return ProjectiveReconstruction(
        cameras=cams, points=points,
        reprojection_rms=_rms(cams, points, np.where(inliers[..., None], tracks, np.nan)),
        registered=reg.copy(), triangulated=tri, in_front=in_front, quasi_affine=quasi_affine,
        initial_pair=g.initial_pair, reprojection_rms_linear=g.rms, centres_ambiguous=ambiguous,
        inliers=inliers, unregistered=dict(g.unregistered), sigma=float(sigma), bootstrap_focal=float(g.K[0, 0]),
    )
