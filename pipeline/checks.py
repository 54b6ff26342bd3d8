"""Acceptance checks: a result checks itself before ``calibration.json`` is written (issue 17).

:func:`run_checks` computes, from a finished metric stage, a list of named checks, each a dict
``{name, value, limit, passed, what_to_do}`` (plus ``detail`` where a number needs context).
``pipeline.run.run_pipeline`` runs them after the metric stage; if one fails, calibration.json is
not written, ``OUT/diagnosis.json`` holds every check and the run exits 7 (unless
``--accept-unverified``). The limits come from the measured noise and counts, not from the
shared datasets:

``self_calibration_residual`` (the seed's goodness, §7.7.1)
    The seed's goodness is the Eq. 21 rotation residual ``sum_ij ||I - R_ij R_ij^T||_F`` *plus*
    a penalty of 1e3 for each candidate outside the Eq. 18-19 plausibility window; the penalty
    makes it incomparable across runs (castle-P19's raw candidates score ~1e3: all carry the
    penalty, while the polished plane that is used has none), and the residual itself grows with
    the number of pairs, the noise and the lens. So the Eq. 21 residual is recomputed at the chosen
    plane at infinity and K_self over every pair of registered views, and divided by its size
    under noise alone, measured by a parametric bootstrap (:func:`noise_bootstrap`): the metric
    BA's cameras and points (exact rotations: Eq. 21 is 0 there) observed at the projective
    stage's observations with Gaussian noise of the measured sigma, adjusted projectively from
    there (:func:`sfmcal.projective.adjusted_near`, the points with the cameras: a DLT resection
    from points triangulated by the true cameras was 6-20 times too optimistic on short tracks),
    Eq. 21 taken at each replicate's plane fitted as the self-calibration fits it; ``BOOTSTRAP =
    16`` replicates. The value is measured / bootstrap mean; the limit ``MODEL_SLACK = 3`` times
    the bootstrap's own 99.9 % quantile over its mean (``1 + 3.29 sd / mean``, normal
    approximation). The slack covers what the bootstrap leaves out (non-Gaussian tails of real
    keypoints, a sigma that is estimated). A plane at infinity or a K that is wrong leaves a
    residual that does not shrink with the noise. Beyond the limit the check still passes when
    the views' own intrinsics in the upgrade differ beyond the noise's by less than the accuracy
    targets over Z999 (:func:`between_shots`: a K that moves a little between shots, whose mean
    is then right for every shot), with a warning (:func:`warnings_of`). (A first-order model,
    ``d_i = sigma / (rho_i sqrt(N_i))`` per camera block, was tried first: it predicted 0.020 on
    fountain-P11 where the residual is 0.133 and the bootstrap 0.134.)
``observations_kept``
    The share of the projective stage's inlier observations (its selected tracks) that the metric
    reconstruction keeps as inliers. Both reject beyond a chi-square bound at the noise: the
    projective at ``CHI2_BOUND = 3.72 sigma`` (99.9 %), the metric BA at ``b = OUTLIER_PX *
    max(1, sigma / 0.40)`` (about 5 sigma). Under a right model the metric residuals have the
    projective noise (the metric model has fewer dof: a little more residual, not a different
    distribution), so it loses ``exp(-b^2 / 2 sigma^2)`` of them (<< 1 %). The limit is the loss
    if the metric residuals were ``KAPPA = 3`` times the noise (a model error of ``sqrt(8)
    sigma``): kept >= ``1 - exp(-b^2 / (2 (KAPPA sigma)^2))`` (75 % at b = 5 sigma), less a
    binomial 3.29-sigma allowance for few observations. The failing consumer set kept 24 points
    of 4575 tracks.
``bundle_adjustment_converged``
    :attr:`sfmcal.bundle.BundleResult.converged`: the last LM run stopped by its tolerances, not
    by its iteration cap (K may still be moving otherwise).
``aspect_ratio``, ``skew``, ``principal_point``, ``focal_length`` (K plausible)
    Plausibility windows: fx/fy in the seed's Eq. 18 window (``GoodnessConfig.aspect`` 0.85-1.15),
    the principal point in its Eq. 19 central region (``GoodnessConfig.principal``: 35-65 % of
    the width and the height), ``|skew| / fx <= SKEW_MAX = 0.01`` (0.6 degrees from square: pixel
    arrays are orthogonal, HZ §6.2.4), the focal length within the fields of view a pinhole lens
    has, 5 to 150 degrees across the image width (wider is a fisheye, outside the model; narrower
    carries no projective distortion to self-calibrate from). A value outside its window still
    passes when the data measure it precisely: its 99.9 % half-interval (3.29 standard deviations
    of the covariance of the metric bundle adjustment, JtJ inverse at the optimum by the Schur
    complement, scaled by its residual variance) below the issue's accuracy target: 1 % for the
    aspect ratio, 3 % for the focal length, 1 % of the image width for the principal point.
    What a run assumed (``assumptions``: zero skew, square pixels, the principal point at the
    centre on a critical motion) is set, not measured: those checks pass with ``"assumed"``.
``self_calibration_agrees``
    The focal length of the self-calibration against the final one: ``|f_self - f| /
    sqrt(var_self + var)``. var is the BA's (above). var_self is the spread of the bootstrap's
    self-calibrations (each replicate's plane at infinity refitted by the polish of the seed's
    goodness, Eq. 21 by LM, and K from its linear omega*; on a critical motion the plane and the
    one focal length of the constrained calibration), its standard deviation multiplied by
    the residual ratio of ``self_calibration_residual`` when that exceeds 1 (the Birge ratio: a
    fit worse than its noise has errors larger than the noise predicts). The limit is the
    two-sided 99.9 % quantile of Student's t with (replicates - 1) dof (4.07 for 16: the
    variance is estimated from them). Where the bootstrap has fewer than 4 replicates the stated
    bound is ``AGREE_RELATIVE = 5 %`` relative.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import numpy as np

from pipeline.context import Context
from sfmcal.bundle import LAM0_NEAR, bundle_adjust, intrinsics_map, posed
from sfmcal.constrained import constrained_residual
from sfmcal.errors import SfmcalError
from sfmcal.incremental import CHI2_BOUND, INITIAL_F_THRESHOLD_PX
from sfmcal.linalg import upper_cholesky
from sfmcal.metric import OUTLIER_PX
from sfmcal.metric import intrinsics_covariance as metric_intrinsics_covariance
from sfmcal.motion import image_normalising_transform, normalised_cameras
from sfmcal.projective import adjusted_near
from sfmcal.tasks import map_tasks
from sfmcal.stratified import (GoodnessConfig, infinite_homographies, metric_cameras, omega_from_homographies,
                               rotation_residual)

#: two-sided 99.9 % quantile of a normal, in standard deviations
Z999 = 3.2905
#: factor for what the first-order model of the Eq. 21 residual leaves out (module docstring)
MODEL_SLACK = 3.0
#: the metric residuals' inflation over the noise at which the observations-kept limit is set
KAPPA = 3.0
#: |skew| / fx bound (0.6 degrees from square)
SKEW_MAX = 0.01
#: fields of view (degrees, across the image width) of a pinhole lens
FOV_RANGE_DEG = (5.0, 150.0)
#: "small uncertainty": the 99.9 % half-interval below the issue's accuracy targets
PRECISE_ASPECT = 0.01
PRECISE_FOCAL = 0.03
PRECISE_PP_FRACTION = 0.01
#: replicates of the noise bootstrap (:func:`noise_bootstrap`)
BOOTSTRAP = 16
#: stated bound on the self-calibration's focal length when it has no covariance
AGREE_RELATIVE = 0.05
#: the residual check's ``passed_as`` when it passed by :func:`between_shots`
BETWEEN_SHOTS = "intrinsics varying between shots"


def _check(name: str, value, limit, passed: bool, what_to_do: str, **detail) -> dict:
    d = {"name": name, "value": _plain(value), "limit": _plain(limit), "passed": bool(passed),
         "what_to_do": what_to_do}
    if detail:
        d["detail"] = {k: _plain(v) for k, v in detail.items()}
    return d


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return None if not math.isfinite(v) else round(v, 6 if abs(v) < 1e3 else 3)
    return v


# ------------------------------------------------------------------------- (a) Eq. 21 residual
def _residual_vector(cams: np.ndarray, a: np.ndarray, pairs, K: np.ndarray | None = None) -> np.ndarray:
    """Eq. 21's entries (upper triangles of ``R R^T - I`` of every pair, ``R = K^-1 H^inf(a) K``), K from
    the linear omega* of ``a`` when not given (the polish of :func:`sfmcal.calibrate.polish_point`)."""
    H = infinite_homographies(cams, a, pairs)
    if K is None:
        K = upper_cholesky(omega_from_homographies(H))
    R = np.linalg.solve(K[None], H @ K[None])
    E = R @ np.swapaxes(R, -1, -2) - np.eye(3)
    iu = np.triu_indices(3)
    return np.nan_to_num(E[:, iu[0], iu[1]].ravel(), nan=1e3)


def _resectable(views: np.ndarray, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The views a replicate of :func:`noise_bootstrap` can adjust: of ``views`` (n,) bool, those
    that keep ``MIN_RESECTION_POINTS`` observations ``seen`` (n, m) (a camera's 11 dof, HZ §7.1) of
    points seen in two such views (dropping a view can drop another's points: to the fixed point).
    Returns (their indices (c,), their observations (c, m) of points seen twice)."""
    from sfmcal.projective import MIN_RESECTION_POINTS

    views = np.asarray(views, bool)
    while True:
        ok = seen & views[:, None]
        ok &= (ok.sum(axis=0) >= 2)[None, :]
        enough = views & (ok.sum(axis=1) >= MIN_RESECTION_POINTS)
        if np.array_equal(enough, views):
            idx = np.flatnonzero(views)
            return idx, ok[idx]
        views = enough


def view_intrinsics_spread(cams: np.ndarray, a: np.ndarray, K: np.ndarray, image_size) -> np.ndarray:
    """How much the views' own intrinsics differ in the metric upgrade at plane ``a`` and ``K``
    (seed §4.3, Eq. 5-7, as :func:`sfmcal.stratified.metric_cameras`): with view r given K, view i's
    left 3x3 block is ``M_i M_r^-1 K = K_i R_i``, K_i the upper Cholesky factor of its
    ``K_i R_i (K_i R_i)^T``. With one K for every view and no noise, every K_i is K.

    The reference r is the view whose K_i are the least spread (their standard deviations below,
    summed over the accuracy targets of (d)): a reference whose own K differs from K shows in every
    other view, a focal length as a principal-point spread too (on a synthetic 10-view scene with
    a 0.7 % focal-length jitter alone: principal-point spread 0.5 % of the width from view 0,
    0.06 % from the least spread reference). The same choice is made in every replicate of
    :func:`noise_bootstrap`, whose spreads are the noise's.

    cams: (c, 3, 4) and K (3, 3) in the coordinates of ``image_normalising_transform(image_size)``;
    a: (3,). Returns (3,): the views' standard deviations of the focal length (mean of fx and fy)
    over its mean, of the aspect fx/fy, and of the principal point (RMS over x and y) as a
    fraction of the image width; NaN where no reference gives positive-definite K_i."""
    M = cams[:, :, :3] + cams[:, :, 3][:, :, None] * np.asarray(a, float)[None, None, :]
    with np.errstate(all="ignore"):
        left = M[None, :] @ np.linalg.pinv(M)[:, None] @ np.asarray(K, float)  # (reference, view, 3, 3)
        Ki = upper_cholesky(left @ np.swapaxes(left, -1, -2))
        Ki = Ki / Ki[..., 2:3, 2:3]
        f = 0.5 * (Ki[..., 0, 0] + Ki[..., 1, 1])
        pp = np.sqrt(np.mean(np.var(Ki[..., :2, 2], axis=1, ddof=1), axis=-1)) * max(image_size) / 2.0 / image_size[0]
        spread = np.stack([np.std(f, axis=1, ddof=1) / np.mean(f, axis=1),
                           np.std(Ki[..., 0, 0] / Ki[..., 1, 1], axis=1, ddof=1), pp], axis=1)  # (reference, 3)
    score = np.sum(spread / np.array([PRECISE_FOCAL, PRECISE_ASPECT, PRECISE_PP_FRACTION]), axis=1)
    if not np.any(np.isfinite(score)):
        return np.full(3, np.nan)
    return spread[int(np.nanargmin(score))]


class Bootstrap(NamedTuple):
    """The replicates of :func:`noise_bootstrap`: residual (B,) Eq. 21 at each replicate's fitted
    plane and K; K (B, 5) that K in px (fx, fy, cx, cy, skew); spread (B, 3) its
    :func:`view_intrinsics_spread`. NaN rows for replicates whose adjustment failed."""

    residual: np.ndarray
    K: np.ndarray
    spread: np.ndarray


def noise_bootstrap(ba, xy: np.ndarray, use: np.ndarray, sigma: float, image_size, *, replicates: int = BOOTSTRAP,
                    refit: bool = True, seed: int = 0) -> Bootstrap:
    """The self-calibration's Eq. 21 residual, K and views' intrinsics spread under noise alone, by a
    parametric bootstrap.

    The metric BA's cameras ``K [R_i | t_i]`` and points are taken as the truth (their rotations
    are exact: Eq. 21 is 0 there, with the plane at infinity at a = 0); their projections at the
    observations ``use`` (n, m) (the projective stage's inliers) get Gaussian noise ``sigma`` px per
    coordinate, and the projective bundle adjustment is run on them from the truth
    (:func:`sfmcal.projective.adjusted_near`: all 11 dof per camera, the points with them), as the
    projective stage estimates such data. A view with fewer observations than a camera's 11 dof
    need is left out (:func:`_resectable`), rather than failing every replicate (a bootstrap of
    none, so the residual check unmeasured). Each replicate's plane is then fitted as the
    self-calibration's polish fits it (LM on Eq. 21), and the residual taken there, as the
    measured one is taken at the self-calibration's own plane: with K from the plane's linear
    omega* (``refit``, the stratified calibration), or with the one focal length of the
    constrained calibration fitted with it (:func:`sfmcal.constrained.constrained_residual`, the
    principal point at the centre). Both are invariant to the replicate's projective frame (the
    H^inf of a pair depend on the plane only). Each replicate's noise is drawn from the seed
    ``(seed, b)``, so the replicates may run anywhere (:func:`sfmcal.tasks.map_tasks`).
    Returns a :class:`Bootstrap` of ``replicates`` rows.
    """
    X = np.asarray(ba.points, float)
    idx, ok = _resectable(posed(ba.R, ba.t), np.asarray(use, bool) & np.all(np.isfinite(X), axis=1)[None, :])
    K = np.asarray(ba.K, float)
    P = K @ np.concatenate([ba.R[idx], ba.t[idx][:, :, None]], axis=2)
    cols = np.flatnonzero(ok.any(axis=0))
    Xh = np.concatenate([X[cols], np.ones((len(cols), 1))], axis=1).T
    Kn = image_normalising_transform(image_size) @ K
    shared = _Replicates(P, Xh, ok[:, cols], tuple(image_size), Kn / Kn[2, 2], bool(refit), float(sigma), int(seed))
    # the replicates are independent: on the run's pool when there is one (the same draws either way)
    out = map_tasks(_replicate, range(replicates), shared=shared, stage="checks")
    return Bootstrap(np.array([r for r, _, _ in out], float).reshape(replicates),
                     np.array([k for _, k, _ in out], float).reshape(replicates, 5),
                     np.array([v for _, _, v in out], float).reshape(replicates, 3))


class _Replicates(NamedTuple):
    """What every replicate of :func:`noise_bootstrap` shares: the true cameras P (c, 3, 4) px and
    points Xh (4, m), the observations ok (c, m), the image size, the true K normalised by
    ``image_normalising_transform``, refit, sigma px and the seed."""

    P: np.ndarray
    Xh: np.ndarray
    ok: np.ndarray
    image_size: tuple
    Kn: np.ndarray
    refit: bool
    sigma: float
    seed: int


def _replicate(shared: _Replicates, b: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Replicate ``b`` of :func:`noise_bootstrap` (its noise drawn from the seed ``(seed, b)``):
    (Eq. 21 at its fitted plane and K, that K (5,) in px: fx, fy, cx, cy, skew, its views'
    intrinsics spread (3,))."""
    from scipy.optimize import least_squares

    P, Xh, ok = shared.P, shared.Xh, shared.ok
    u = np.einsum("nij,jm->nmi", P, Xh)
    x0 = u[..., :2] / u[..., 2:]
    rng = np.random.default_rng([shared.seed, b])
    xn = np.where(ok[..., None], x0 + rng.normal(0.0, shared.sigma, x0.shape), np.nan)
    try:
        cams, T = normalised_cameras(adjusted_near(P, Xh, xn), shared.image_size)
    except (np.linalg.LinAlgError, SfmcalError):  # a singular adjustment: no replicate
        return float("nan"), np.full(5, np.nan), np.full(3, np.nan)
    pairs = list(itertools.combinations(range(len(P)), 2))
    if shared.refit:  # the stratified calibration's polish: the plane, K from its omega*
        a = least_squares(lambda a: _residual_vector(cams, a, pairs), np.zeros(3), method="lm", max_nfev=200).x
        Kb = upper_cholesky(omega_from_homographies(infinite_homographies(cams, a, pairs)))
    else:  # the constrained calibration's fit (sfmcal.constrained): the plane and one focal length
        x = least_squares(lambda x: constrained_residual(cams, pairs, x), np.r_[0.0, 0.0, 0.0, np.log(shared.Kn[0, 0])],
                          method="lm", max_nfev=200).x
        a, Kb = x[:3], np.diag([np.exp(x[3]), np.exp(x[3]), 1.0])
    residual = float(rotation_residual(cams, a, Kb, pairs))
    spread = view_intrinsics_spread(cams, a, Kb, shared.image_size)
    Kb = np.linalg.solve(T, Kb)
    Kb = Kb / Kb[2, 2]
    return residual, np.array([Kb[0, 0], Kb[1, 1], Kb[0, 2], Kb[1, 2], Kb[0, 1]]), spread


def check_rotation_residual(projective, calibration, image_size, boot: Bootstrap) -> dict:
    """(a): the Eq. 21 residual at the chosen plane and K_self over its size under noise alone
    (the bootstrap's mean, :func:`noise_bootstrap`). Beyond its limit it still passes when the
    excess is the views' intrinsics differing a little between shots (focus breathing, image
    stabilisation: :func:`between_shots`)."""
    reg = np.asarray(projective.registered, bool)
    pairs = list(itertools.combinations(np.flatnonzero(reg).tolist(), 2))
    cams, T = normalised_cameras(np.asarray(projective.cameras, float), image_size)
    Kn = T @ np.asarray(calibration.K, float)
    Kn = Kn / Kn[2, 2]
    a = np.asarray(calibration.plane_at_infinity, float)
    measured = float(rotation_residual(cams, a, Kn, pairs))
    res = np.asarray(boot.residual, float)
    res = res[np.isfinite(res)]
    expected = float(np.mean(res)) if len(res) else float("nan")
    ratio = measured / expected if expected > 0 else float("nan")
    # the 99.9 % quantile of the noise-only residual over its mean (normal approximation), times the slack
    limit = MODEL_SLACK * (1.0 + Z999 * float(np.std(res, ddof=1)) / expected) if len(res) > 1 else float("nan")
    within = bool(ratio <= limit) if np.isfinite(ratio) and np.isfinite(limit) else True
    shots = between_shots(view_intrinsics_spread(cams[reg], a, Kn, image_size), boot.spread)
    passed = within or shots["within_targets"]
    return _check("self_calibration_residual", ratio, limit, passed,
                  "the self-calibration's rotations are inconsistent beyond the noise: the plane at infinity or K is "
                  "wrong; check the images come from one camera with fixed zoom and little distortion (try --radial), "
                  "and add views with varied rotations", residual=measured, expected_from_noise=expected,
                  bootstrap_spread=float(np.std(res)) if len(res) else None, pairs=len(pairs),
                  sigma_px=float(projective.sigma),
                  passed_as="noise" if within else (BETWEEN_SHOTS if passed else None),
                  between_shots=shots)


def between_shots(measured: np.ndarray, boot_spread: np.ndarray) -> dict:
    """How much the views' own intrinsics differ beyond what the noise makes them differ:
    ``sqrt(max(0, s^2 - E[s_noise^2]))`` for each of :func:`view_intrinsics_spread`'s standard
    deviations, the noise's from the bootstrap's replicates. Within the targets when the 99.9 %
    half-interval of a shot around the mean (``Z999`` of them) is below the accuracy targets of
    ``PRECISE_FOCAL``, ``PRECISE_ASPECT`` and ``PRECISE_PP_FRACTION``: then the one K written
    (their mean) describes every shot to the accuracy a run promises, whatever makes them differ.
    measured: (3,); boot_spread: (B, 3). Returns a JSON-ready dict."""
    b = np.asarray(boot_spread, float)
    b = b[np.all(np.isfinite(b), axis=1)]
    noise = np.sqrt(np.mean(b**2, axis=0)) if len(b) else np.full(3, np.nan)
    excess = np.sqrt(np.maximum(np.asarray(measured, float) ** 2 - noise**2, 0.0))
    targets = np.array([PRECISE_FOCAL, PRECISE_ASPECT, PRECISE_PP_FRACTION]) / Z999
    ok = bool(len(b) > 1 and np.all(np.isfinite(excess)) and np.all(excess <= targets))
    names = ("focal_relative", "aspect", "principal_point_width_fraction")
    return {"measured_sd": dict(zip(names, np.asarray(measured, float).tolist())),
            "noise_sd": dict(zip(names, noise.tolist())), "excess_sd": dict(zip(names, excess.tolist())),
            "limit_sd": dict(zip(names, targets.tolist())), "within_targets": ok}


# ---------------------------------------------------------------------- (b) observations kept
def check_observations_kept(projective, ba, selected, sigma: float) -> dict:
    """(b): the share of the projective inlier observations kept by the metric reconstruction."""
    p_inl = np.asarray(projective.inliers, bool)
    sel = np.arange(p_inl.shape[1]) if selected is None else np.asarray(selected)
    m_inl = np.asarray(ba.inliers, bool)[:, sel] & np.all(np.isfinite(ba.points[sel]), axis=1)[None, :]
    m_inl &= (m_inl.sum(axis=0) >= 2)[None, :]
    total = int(p_inl.sum())
    kept = int((p_inl & m_inl).sum())
    share = kept / total if total else 0.0
    s = max(float(sigma) if np.isfinite(sigma) else 0.0, 1e-9)
    b = OUTLIER_PX * max(1.0, s / (INITIAL_F_THRESHOLD_PX / CHI2_BOUND))
    lost = math.exp(-(b / s) ** 2 / (2.0 * KAPPA**2))
    limit = max(0.0, 1.0 - lost - Z999 * math.sqrt(lost * (1.0 - lost) / max(total, 1)))
    return _check("observations_kept", share, limit, share >= limit,
                  "the metric reconstruction lost most of the observations the projective one explained: the "
                  "self-calibrated K is wrong (or the lens distorts: try --radial); take more overlapping photographs",
                  kept=kept, projective_inliers=total, metric_points=int(np.all(np.isfinite(ba.points), axis=1).sum()),
                  outlier_bound_sigmas=b / s)


# -------------------------------------------------------------------- (c) BA converged
def check_converged(ba) -> dict:
    return _check("bundle_adjustment_converged", bool(ba.converged), True, bool(ba.converged),
                  "the metric bundle adjustment hit its iteration cap while K was still moving: the self-calibration "
                  "started it far from a minimum; take more photographs with varied viewpoints",
                  iterations=int(ba.iterations), rms_px=float(ba.rms_after))


# --------------------------------------------------------- covariance of K from the BA Jacobian
def intrinsics_covariance(ba, xy: np.ndarray, *, refine_skew: bool = False, refine_k1: bool = False,
                          constrained: bool = False, refine_k2: bool = False, square_pixels: bool = False
                          ) -> np.ndarray:
    """Covariance (5, 5) of (fx, fy, cx, cy, skew) of the metric BA at its optimum (working px):
    ``sigma^2 (J^T J)^-1`` of :func:`sfmcal.metric.intrinsics_covariance` (poses and points
    marginalised, the BA's gauge held) mapped from the adjusted parameters onto (fx, fy, cx, cy,
    skew) by :func:`sfmcal.bundle.intrinsics_map`; sigma^2 the inliers' residual variance over the
    residual dof. Entries the BA held (skew unless refined; on a constrained run the principal point
    and fx = fy; fx = fy too where the pixel-aspect test kept ``square_pixels``) carry what the
    held parametrisation gives (0 for a held one). NaN if singular."""
    square = constrained or square_pixels
    cov_q, ssr, dof = metric_intrinsics_covariance(ba, xy, refine_skew=refine_skew, refine_k1=refine_k1,
                                                   refine_k2=refine_k2, square_pixels=square,
                                                   fix_principal_point=constrained)
    if not np.all(np.isfinite(cov_q)) or dof <= 0:
        return np.full((5, 5), np.nan)
    _, A, _ = intrinsics_map(np.asarray(ba.K, float), float(ba.k1), refine_skew=refine_skew, refine_k1=refine_k1,
                             square_pixels=square, fix_principal_point=constrained,
                             k2=float(ba.k2), refine_k2=refine_k2)
    cov_full = A @ ((ssr / dof) * cov_q) @ A.T  # (fx, fy, cx, cy[, skew][, k1][, k2])
    out = np.zeros((5, 5))
    out[:4, :4] = cov_full[:4, :4]
    if refine_skew:
        out[4, :4] = out[:4, 4] = cov_full[4, :4]
        out[4, 4] = cov_full[4, 4]
    return out


# ----------------------------------------------------------------------------- (d) K plausible
def check_plausible(K: np.ndarray, cov: np.ndarray, size, assumptions, refine_skew: bool,
                    config: GoodnessConfig = GoodnessConfig(), square_pixels: bool = False) -> list[dict]:
    """(d): aspect ratio, skew, principal point, focal length of K (3, 3) with covariance cov (5, 5)
    of (fx, fy, cx, cy, skew), both in the pixels of ``size = (w, h)``; ``square_pixels``: fx = fy
    was held (the pixel-aspect test kept it), so the aspect ratio is not a measurement to check."""
    w, h = (float(v) for v in size)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0)) if np.all(np.isfinite(cov)) else np.full(5, np.nan)
    assumed = set(assumptions or ())
    out = []
    # aspect fy / fx (Eq. 18 bounds fx / fy: the same window inverted)
    r = fy / fx
    lo, hi = 1.0 / config.aspect[1], 1.0 / config.aspect[0]
    g = np.array([-fy / fx**2, 1.0 / fx])
    sd_r = float(np.sqrt(max(g @ cov[:2, :2] @ g, 0.0))) if np.isfinite(sd[0]) else float("nan")
    precise = bool(np.isfinite(sd_r) and Z999 * sd_r < PRECISE_ASPECT * r)
    if "square pixels" in assumed:
        out.append(_check("aspect_ratio", r, "assumed", True, "", assumed=True))
    elif square_pixels:
        out.append(_check("aspect_ratio", r, "held at 1 (square pixels not rejected)", True, ""))
    else:
        out.append(_check("aspect_ratio", r, [lo, hi], (lo <= r <= hi) or precise,
                          "the pixel aspect ratio is implausible and not well measured: check the images are not "
                          "resampled anisotropically; take views with more varied rotations (tilt and roll the camera)",
                          std=sd_r, precise=precise))
    # skew
    if "zero skew" in assumed or not refine_skew:
        out.append(_check("skew", s / fx, "held at 0" if not refine_skew else "assumed", True, "", assumed=True))
    else:
        sd_s = sd[4] / fx
        precise = bool(np.isfinite(sd_s) and Z999 * sd_s < SKEW_MAX)
        out.append(_check("skew", s / fx, SKEW_MAX, abs(s / fx) <= SKEW_MAX or precise,
                          "the skew is implausible: rerun without --refine-skew", std=sd_s))
    # principal point
    u, v = cx / w, cy / h
    plo, phi = config.principal
    if "principal point at the image centre" in assumed:
        out.append(_check("principal_point", [u, v], "assumed", True, "", assumed=True))
    else:
        sd_pp = float(max(sd[2], sd[3]))
        precise = bool(np.isfinite(sd_pp) and Z999 * sd_pp < PRECISE_PP_FRACTION * w)
        inside = plo <= u <= phi and plo <= v <= phi
        out.append(_check("principal_point", [u, v], [plo, phi], inside or precise,
                          "the principal point lies outside the image's central region and is not well measured: "
                          "take views with more varied rotations (tilt and roll the camera); cropped images move it",
                          std_px=[sd[2], sd[3]], precise=precise))
    # focal length from the fields of view of a pinhole lens
    f = 0.5 * (fx + fy)
    f_lo = 0.5 * w / math.tan(math.radians(FOV_RANGE_DEG[1]) / 2)
    f_hi = 0.5 * w / math.tan(math.radians(FOV_RANGE_DEG[0]) / 2)
    sd_f = 0.5 * math.sqrt(max(cov[0, 0] + cov[1, 1] + 2 * cov[0, 1], 0.0)) if np.isfinite(sd[0]) else float("nan")
    precise = bool(np.isfinite(sd_f) and Z999 * sd_f < PRECISE_FOCAL * f)
    fov = 2 * math.degrees(math.atan(0.5 * w / f)) if f > 0 else float("nan")
    out.append(_check("focal_length", f, [f_lo, f_hi], (f_lo <= f <= f_hi) or (f > 0 and precise),
                      "the focal length is outside what a pinhole lens gives (a field of view of 5-150 degrees): a "
                      "fisheye lens is outside the model; otherwise the calibration failed", fov_deg=fov, std=sd_f))
    return out


# ---------------------------------------------------------------------- (e) agreement
def check_agreement(K_self: np.ndarray, cov_self: np.ndarray, K: np.ndarray, cov: np.ndarray,
                    inflate: float = 1.0, replicates: int = BOOTSTRAP) -> dict:
    """(e): the focal length of the self-calibration against the final one. cov_self: the noise
    bootstrap's covariance of K_self, its standard deviation multiplied by ``inflate`` (the Eq. 21
    residual over its noise-only size when above 1, the Birge ratio); the limit the two-sided 99.9 %
    quantile of Student's t with ``replicates - 1`` dof (the variance is estimated from them)."""
    from scipy.stats import t as student_t

    f_s = 0.5 * (K_self[0, 0] + K_self[1, 1])
    f = 0.5 * (K[0, 0] + K[1, 1])
    var = lambda c: 0.25 * (c[0, 0] + c[1, 1] + 2 * c[0, 1])
    what = ("the self-calibration and the bundle adjustment disagree on the focal length beyond their uncertainties: "
            "one of them is wrong; take more photographs with varied rotations, check for lens distortion (--radial)")
    rel = abs(f_s - f) / f
    if np.all(np.isfinite(cov_self)) and np.all(np.isfinite(cov)):
        v_s = var(cov_self) * max(1.0, float(inflate)) ** 2
        sd = math.sqrt(max(v_s + var(cov), 1e-300))
        z = abs(f_s - f) / sd
        limit = float(student_t.ppf(1.0 - 0.0005, max(int(replicates) - 1, 1)))
        return _check("self_calibration_agrees", z, limit, z <= limit, what, f_self=f_s, f_final=f, relative=rel,
                      std_self=math.sqrt(max(v_s, 0.0)), std_final=math.sqrt(max(var(cov), 0.0)),
                      inflate=max(1.0, float(inflate)), units="standard deviations")
    return _check("self_calibration_agrees", rel, AGREE_RELATIVE, rel <= AGREE_RELATIVE, what, f_self=f_s,
                  f_final=f, units="relative (no covariance of the self-calibration)")


# ------------------------------------------------------------------------------- all of them
def _to_original_cov(cov: np.ndarray, scale) -> np.ndarray:
    sx, sy = (float(v) for v in scale)
    d = np.array([1 / sx, 1 / sy, 1 / sx, 1 / sy, 1 / sx])
    return cov * d[:, None] * d[None, :]


def run_checks(ctx: Context) -> list[dict]:
    """Every check of the module docstring on a Context after the metric stage (ctx.metric, with the
    projective reconstruction and the calibration its final adjustment started from; ctx.tracks,
    ctx.images, ctx.config). Quantities in pixels are in the ORIGINAL images (as calibration.json).
    Returns the list of check dicts."""
    m = ctx.metric
    proj, cal = m.projective, m.calibration
    ba = m.ba
    cfg = ctx.config
    sel = proj.selected
    xy = np.asarray(ctx.tracks.xy, float)
    size_w = tuple(ctx.images.size)
    size_o = tuple(ctx.images.original_size)
    scale = tuple(ctx.images.scale)
    assumptions = list(cal.assumptions)
    constrained = bool(assumptions)
    refine_skew = bool(cfg.refine_skew) and not constrained
    sigma = float(proj.sigma)
    # the bootstrap's observations: those the projective stage adjusted (its inliers, of the tracks
    # it selected), where the metric reconstruction kept the point
    use = np.zeros(np.asarray(ba.inliers).shape, bool)
    cols = np.arange(use.shape[1]) if sel is None else np.asarray(sel)
    use[:, cols] = np.asarray(proj.inliers, bool)
    boot = noise_bootstrap(ba, xy, use, sigma, size_w, refit=not constrained, seed=int(cfg.seed))
    boot_K = boot.K
    checks = [check_rotation_residual(proj, cal, size_w, boot),
              check_observations_kept(proj, ba, sel, sigma),
              check_converged(ba)]
    try:
        cov_w = intrinsics_covariance(ba, xy, refine_skew=refine_skew,
                                      refine_k1=bool(cfg.radial) or float(ba.k1) != 0.0,
                                      refine_k2=float(ba.k2) != 0.0, constrained=constrained,
                                      square_pixels=m.square_pixels)
    except (ValueError, IndexError, np.linalg.LinAlgError):
        cov_w = np.full((5, 5), np.nan)
    good = np.all(np.isfinite(boot_K), axis=1)
    cov_self_w = np.cov(boot_K[good].T) if good.sum() >= 4 else np.full((5, 5), np.nan)
    K = np.asarray(m.reconstruction.K, float)
    K_self = np.asarray(m.reconstruction.K_self_calibration, float)
    cov = _to_original_cov(cov_w, scale)
    cov_self = _to_original_cov(cov_self_w, scale)
    shots = _passed_between_shots(checks)
    if shots is not None:
        rms = between_shots_K_error(ba, shots["excess_sd"], sigma, size_w[0],
                                    square_pixels=m.square_pixels, fix_principal_point=constrained, seed=int(cfg.seed))
        shots["K_error_rms_px"] = ({k: _plain(v / s) for k, v, s in zip(("fx", "fy", "cx", "cy"), rms,
                                                                        (scale[0], scale[1]) * 2)}
                                   if np.all(np.isfinite(rms)) else None)
    checks += check_plausible(K, cov, size_o, assumptions, refine_skew, square_pixels=m.square_pixels)
    ratio = checks[0]["value"]
    checks.append(check_agreement(K_self, cov_self, K, cov, inflate=ratio if ratio is not None else 1.0,
                                  replicates=int(good.sum())))
    return checks


#: replicates of :func:`between_shots_K_error` (only run when the intrinsics differ between shots)
SHOT_REPLICATES = 16


class _Shots(NamedTuple):
    """What every replicate of :func:`between_shots_K_error` shares: the final adjustment ``ba``,
    its observations ``seen`` (n, m), the per-shot standard deviations (focal length relative,
    principal point px), the noise sigma px, the pixel model and the seed."""

    ba: object
    seen: np.ndarray
    f_sd: float
    pp_sd: float
    sigma: float
    square_pixels: bool
    fix_principal_point: bool
    seed: int


def _shot_replicate(shared: _Shots, b: int) -> np.ndarray:
    """Replicate ``b`` of :func:`between_shots_K_error`: (fx, fy, cx, cy) of the adjustment minus the truth's."""
    ba, seen = shared.ba, shared.seen
    rng = np.random.default_rng([shared.seed, b])
    n = len(ba.R)
    Ki = np.repeat(np.asarray(ba.K, float)[None], n, axis=0)
    df = 1.0 + shared.f_sd * rng.normal(size=n)
    Ki[:, 0, 0] *= df
    Ki[:, 1, 1] *= df
    Ki[:, :2, 2] += shared.pp_sd * rng.normal(size=(n, 2))
    X = np.asarray(ba.points, float)
    Xh = np.concatenate([np.nan_to_num(X), np.ones((len(X), 1))], axis=1)
    R, t = np.nan_to_num(ba.R), np.nan_to_num(ba.t)
    u = np.einsum("nij,njk,mk->nmi", Ki, np.concatenate([R, t[:, :, None]], axis=2), Xh)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(seen[..., None], u[..., :2] / u[..., 2:] + rng.normal(0.0, shared.sigma, u[..., :2].shape), np.nan)
    try:
        fit = bundle_adjust(ba.K, ba.R, ba.t, np.where(seen.any(axis=0)[:, None], X, np.nan), x,
                            square_pixels=shared.square_pixels, fix_principal_point=shared.fix_principal_point,
                            lam0=LAM0_NEAR, max_nfev=50)
    except (np.linalg.LinAlgError, ValueError, SfmcalError):  # a singular adjustment: no replicate
        return np.full(4, np.nan)
    d = np.asarray(fit.K, float) - np.asarray(ba.K, float)
    return np.array([d[0, 0], d[1, 1], d[0, 2], d[1, 2]])


def between_shots_K_error(ba, excess: dict, sigma: float, image_width: float, *, square_pixels: bool,
                          fix_principal_point: bool, seed: int = 0, replicates: int = SHOT_REPLICATES) -> np.ndarray:
    """How far the one K of the final adjustment falls from the shots' mean when the shots' own K
    differ by the measured excess spreads (:func:`between_shots`): a parametric bootstrap. The
    final adjustment's poses and points are the truth; each replicate draws every view's focal
    length and principal point about ``ba.K`` with those standard deviations, projects the points
    at the adjustment's inlier observations with Gaussian noise ``sigma`` px, and adjusts one
    shared K from the truth (the run's pixel model; pinhole: the lens is left out). The shared K
    does not simply average the shots: the poses absorb them unevenly (the consumer stand-ins' set
    11, 8 views on an arc: principal point 7.8 px off with K_std's sigma 0.44 px, simulated here
    as 3.8 px RMS). Returns (4,) the RMS error of fx, fy, cx, cy (working px) over the replicates
    whose adjustment did not fail; NaN when fewer than two did."""
    X = np.asarray(ba.points, float)
    seen = (np.asarray(ba.inliers, bool) & np.all(np.isfinite(X), axis=1)[None, :] & posed(ba.R, ba.t)[:, None])
    shared = _Shots(ba, seen, float(excess["focal_relative"]),
                    float(excess["principal_point_width_fraction"]) * float(image_width), float(sigma),
                    bool(square_pixels), bool(fix_principal_point), int(seed))
    d = np.array(map_tasks(_shot_replicate, range(replicates), shared=shared, stage="checks"), float)
    d = d[np.all(np.isfinite(d), axis=1)]
    return np.sqrt(np.mean(d**2, axis=0)) if len(d) > 1 else np.full(4, np.nan)


def _passed_between_shots(checks: list[dict] | None) -> dict | None:
    """The residual check's ``between_shots`` detail (:func:`between_shots`) when it passed by it
    (``passed_as`` is ``BETWEEN_SHOTS``), else None. checks: :func:`run_checks`'s list, or None."""
    for c in checks or []:
        detail = c.get("detail") or {}
        if c["name"] == "self_calibration_residual" and detail.get("passed_as") == BETWEEN_SHOTS:
            return detail["between_shots"]
    return None


def warnings_of(checks: list[dict] | None) -> list[str]:
    """What a passed check tells the user: the intrinsics differing between shots (a residual check
    passed by :func:`between_shots`). checks: :func:`run_checks`'s list, or None."""
    shots = _passed_between_shots(checks)
    if shots is None:
        return []
    e = shots["excess_sd"]
    k = shots.get("K_error_rms_px") or {}
    cost = (f"; that makes K uncertain by about fx {k['fx']:.1f}, cx {k['cx']:.1f}, cy {k['cy']:.1f} px "
            "(simulated; K_std.between_shots), beyond K_std's noise-only sigmas") if k else ""
    return [f"the views' intrinsics differ between shots beyond the noise (focal length sd "
            f"{100 * e['focal_relative']:.2f} %, principal point sd "
            f"{100 * e['principal_point_width_fraction']:.2f} % of the width: focus breathing, image "
            "stabilisation or zoom); K is one K for all of them" + cost]


def k_std_between_shots(checks: list[dict] | None) -> dict:
    """calibration.json's ``K_std`` addition when the intrinsics differ between shots: ``{"between_shots":
    {fx, fy, cx, cy (RMS px, original), note}}`` from the residual check's simulation
    (:func:`between_shots_K_error`), else {}."""
    k = (_passed_between_shots(checks) or {}).get("K_error_rms_px")
    if not k:
        return {}
    return {"between_shots": {**k, "note": "RMS error of K (original px) that the measured variation of the "
                              "intrinsics between shots causes, simulated (docs/CHECKS.md (a)); not in the "
                              "sigmas above, which are the noise's alone: add in quadrature"}}


def failed(checks: list[dict]) -> list[dict]:
    return [c for c in checks if not c["passed"]]


def failure_message(bad: list[dict], out_path) -> str:
    """One line naming the failed checks, what to do, and where the evidence is (the CLI adds
    the --accept-unverified advice: pipeline.errors.ChecksFailedError)."""
    def fmt(v):
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return f"{v:.4g}" if isinstance(v, float) else str(v)
    parts = [f"{c['name']} {fmt(c['value'])} (limit {fmt(c['limit'])})" for c in bad]
    todo = bad[0]["what_to_do"]
    return (f"the calibration failed its acceptance checks: {'; '.join(parts)}. {todo[:1].upper() + todo[1:]}. "
            f"No calibration.json was written; every check's value is in {out_path}")
