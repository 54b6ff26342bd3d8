"""Two-view geometry stage: per matched pair, F or a homography, and the pair's motion class.

For every matched pair ``(i, j)`` (putative matches of :mod:`pipeline.matching`):

1. **F** by :func:`sfmcal.epipolar.ransac_fundamental` (normalised 8-point inside LO-RANSAC,
   Sampson distance) with an inlier threshold of ``F_THRESHOLD_PX = 1.5`` px on the WORKING
   image (SIFT keypoints are good to about 0.5 px; 1.5 px is ~3 sigma), then
   :func:`sfmcal.epipolar.refine_fundamental` (Sampson least squares over rank-2 matrices) on
   those inliers; the inliers are then re-selected with the refined F.
2. **H** by :func:`sfmcal.epipolar.ransac_homography` with the same threshold on the symmetric
   transfer distance.
3. **Model selection** by Torr's GRIC (Torr, "An assessment of information criteria for motion
   model selection", CVPR 1997; Torr 1998)::

       GRIC = sum_i min(e_i^2 / sigma^2, lambda3 (r - d)) + lambda1 d n + lambda2 k

   with r = 4 (two image points), lambda1 = log r, lambda2 = log(r n), lambda3 = 2; F: d = 3,
   k = 7, e^2 = the Sampson error; H: d = 2, k = 8, e^2 = half the squared symmetric transfer
   distance (first-order 4-D geometric error when H is near a similarity). sigma is the pair's
   own noise, estimated robustly from the refined F's inliers, ``1.4826 median |Sampson
   residual|`` (the residual is ~N(0, sigma^2) per match), clipped to
   ``[GRIC_SIGMA_MIN_PX, GRIC_SIGMA_MAX_PX] = [0.2, 1.0]`` px. The model of lower GRIC wins: a pair explained as well by H as by F is
   a pure rotation ("unifocal", Theorem 1 (ii)), no motion, or a planar scene — its F is not
   determined and such a pair poisons a projective reconstruction, so it is kept out of the
   tracks. If every pair is a homography the stage raises DegenerateError (exit 6).
   But GRIC also gives H to a pair whose scene is **a dominant plane with some relief** (a
   facade): F charges every match for its depth (d = 3 against 2), so a few hundred matches
   off the plane lose to the thousand on it. Such a pair's F is determined by the matches off
   the plane. So a pair GRIC gives to H is tested for parallax
   (:func:`sfmcal.epipolar.parallax_test`, plane + parallax, HZ §13.3: the lines through H x
   and x' of the matches off the plane meet in the epipole; against the same statistic with
   the displacements' directions destroyed — short ones turned at random, long ones given each
   other's endpoints —, a sequential Monte Carlo p-value <= 0.005); when it has
   parallax it is an F pair, its F the better of RANSAC's and [e']_x H refined (Pollefeys et
   al., ECCV 2002, "Surviving dominant planes"; Chum et al., CVPR 2005). A pure rotation or a
   planar scene has none (``tests/test_parallax.py``).
4. The **motion class** of Theorem 1 within the chosen model, by GRIC again
   (:func:`sfmcal.motion.select_motion_class`, same sigma): for an F pair, each constrained F
   (pure translation k = 2, transfocal k = 5, turntable k = 6) is fitted to the F inliers by
   Sampson least squares and competes with the general F (k = 7), all with d = 3; for an H pair,
   "no motion" (H = I, k = 0) competes with the homography (k = 8, "unifocal"). A special class
   wins only when its extra squared error is below ``log(4 n) sigma^2`` per parameter saved —
   no fixed thresholds on matrix entries. Recorded per pair with every candidate's GRIC
   (reported in calibration.json; the calibrator re-classifies from the projective cameras with
   its own strict tolerances). The class does not decide which pairs make tracks: the model does.

A pair whose RANSAC finds fewer than ``MIN_INLIERS = 20`` F inliers is dropped, so F's RANSAC
samples until an F with that many would have been found with its confidence, not longer (HZ
§4.7.1's adaptive stopping with that floor on the inlier ratio: a pair of 30 matches of which 12
agree took 2000 samples for nothing, 128 now). Results are cached
in ``cache/two_view.*``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.features import Features
from pipeline.images import ImageSet
from pipeline.layout import StageCache
from pipeline.log import get_logger, progress
from pipeline.matching import Matches
from pipeline.parallel import Mapper
from sfmcal.epipolar import (
    parallax_test,
    plane_parallax_fundamental,
    ransac_fundamental,
    ransac_homography,
    refine_fundamental,
    sampson_distance,
    transfer_distance,
)
from pipeline.errors import user_message
from sfmcal.errors import DegenerateError, NotEnoughDataError, SfmcalError
from sfmcal.motion import GRIC_LAMBDA3, GRIC_R, gric, select_motion_class

log = get_logger("two_view")

F_THRESHOLD_PX = 1.5
GRIC_SIGMA_MIN_PX = 0.2
GRIC_SIGMA_MAX_PX = 1.0
MIN_INLIERS = 20


@dataclass
class PairGeometry:
    """Two-view geometry of one pair (working-image pixels).

    F: (3, 3), ``x_j^T F x_i = 0``; H: (3, 3) ``x_j ~ H x_i`` (NaN if none was found);
    inliers: (K,) bool over the pair's putative matches, inliers of the chosen model;
    model: "F" or "H"; motion_class: one of :data:`sfmcal.motion.CLASSES`;
    gric_F, gric_H: the two criteria; n_F, n_H: inlier counts of the two models;
    sigma: the noise (px) GRIC used; class_gric: ``{class: GRIC}`` of the classes that competed
    for ``motion_class`` (step 4 of the module docstring); parallax: the plane + parallax test
    of step 3 (empty when GRIC chose F).
    """

    F: np.ndarray
    H: np.ndarray
    inliers: np.ndarray
    model: str
    motion_class: str
    gric_F: float
    gric_H: float
    n_F: int
    n_H: int
    sigma: float = float("nan")
    class_gric: dict = field(default_factory=dict)
    #: the plane + parallax test of a pair GRIC gave to H (:meth:`sfmcal.epipolar.ParallaxTest.as_dict`;
    #: empty when GRIC chose F): when it is significant the pair is an F pair (step 3)
    parallax: dict = field(default_factory=dict)


def estimate_pair(x_a: np.ndarray, x_b: np.ndarray, rng: np.random.Generator, image_size,
                  threshold: float = F_THRESHOLD_PX, sigma: float | None = None) -> PairGeometry:
    """F, H, model choice (GRIC) and motion class of one pair.

    x_a, x_b: (K, 2) matched working-image pixels; image_size: (width, height), kept for the
    callers (the GRIC decisions need no image normalisation); sigma: the
    noise (px) for GRIC, default estimated from the F inliers (module docstring).
    Raises SfmcalError (EXIT_TOO_LITTLE_DATA) when F has fewer than MIN_INLIERS inliers.
    """
    x_a = np.asarray(x_a, float)
    x_b = np.asarray(x_b, float)
    F, inl = ransac_fundamental(x_a, x_b, rng, threshold=threshold, min_inliers=MIN_INLIERS)
    if inl.sum() < MIN_INLIERS:
        raise NotEnoughDataError(f"only {int(inl.sum())} F inliers")
    F = refine_fundamental(F, x_a[inl], x_b[inl])
    dF = sampson_distance(F, x_a, x_b)
    inl_F = dF < threshold
    if sigma is None:
        sigma = float(np.clip(1.4826 * np.median(dF[inl_F]), GRIC_SIGMA_MIN_PX, GRIC_SIGMA_MAX_PX))
    g_F = gric(dF**2, sigma, 3, 7)
    need = homography_inliers_needed(g_F, len(x_a), sigma, threshold)
    try:
        if need > len(x_a):
            raise NotEnoughDataError("no homography can have a lower GRIC than F")
        H, _ = ransac_homography(x_a, x_b, rng, threshold=threshold, min_inliers=need)
        dH = transfer_distance(H, x_a, x_b)
        inl_H = dH < threshold
    except SfmcalError:
        H = np.full((3, 3), np.nan)
        dH = np.full(len(x_a), np.inf)
        inl_H = np.zeros(len(x_a), bool)
    g_H = gric(0.5 * dH**2, sigma, 2, 8) if np.all(np.isfinite(H)) else np.inf
    parallax: dict = {}
    homography = g_H <= g_F
    if homography:
        test = parallax_test(x_a, x_b, H, rng, threshold)
        parallax = test.as_dict()
        if test.significant:  # a dominant plane, and parallax off it: F is determined (step 3)
            F, inl_F = _dominant_plane_fundamental(x_a, x_b, F, inl_F, H, inl_H, test, threshold)
            homography = False
    if homography:
        model, inliers = "H", inl_H
        sel = select_motion_class(x_a, x_b, sigma, H=H)
    else:
        model, inliers = "F", inl_F
        sel = select_motion_class(x_a, x_b, sigma, F=F, inliers=inl_F)
    return PairGeometry(F, H, inliers, model, sel.motion_class, g_F, g_H, int(inl_F.sum()), int(inl_H.sum()),
                        sigma, sel.gric, parallax)


def _dominant_plane_fundamental(x_a, x_b, F, inl_F, H, inl_H, test, threshold: float) -> tuple:
    """The F of a pair whose matches are mostly on one plane (H) but carry parallax off it
    (``test``, :func:`sfmcal.epipolar.parallax_test`): F = [e']_x H from the test's epipole
    (HZ Result 13.6), refined on the Sampson error over H's inliers and the parallax matches,
    or RANSAC's F when that has more inliers (RANSAC's 8-point samples, mostly on the plane,
    may have missed the epipole: Chum, Werner & Matas 2005). Returns (F (3, 3), inliers (K,))."""
    if not np.all(np.isfinite(test.epipole)):
        return F, inl_F
    use = inl_H | test.supporting
    F2 = refine_fundamental(plane_parallax_fundamental(H, test.epipole), x_a[use], x_b[use])
    inl2 = sampson_distance(F2, x_a, x_b) < threshold
    return (F2, inl2) if inl2.sum() > inl_F.sum() else (F, inl_F)


def homography_inliers_needed(gric_F: float, n: int, sigma: float, threshold: float = F_THRESHOLD_PX) -> int:
    """The fewest inliers (transfer distance <= ``threshold`` px) a homography of ``n`` matches must
    have for its GRIC to reach ``gric_F`` (step 3 of the module docstring), so that it could win;
    ``n + 1`` when none can.

    ``GRIC_H = sum_i rho_i + 2 n log 4 + 8 log(4 n)`` with ``rho_i = min(d_i^2 / (2 sigma^2), 4)``
    (d = 2, k = 8; Torr 1997). A match outside the threshold costs at least
    ``c = min(threshold^2 / (2 sigma^2), 4)``, the rest at least 0, so ``GRIC_H <= gric_F`` needs at
    most ``floor((gric_F - 2 n log 4 - 8 log(4 n)) / c)`` outliers. RANSAC then need not look for
    homographies with fewer inliers (:func:`sfmcal.epipolar.ransac_homography`'s ``min_inliers``):
    the H of a pair that F wins is not used, only the decision. n: matches; sigma: px."""
    budget = gric_F - gric(np.zeros(n), sigma, 2, 8)  # the GRIC of an H with no error at all
    if not budget >= 0:
        return n + 1
    cost = min(threshold**2 / (2.0 * sigma**2), GRIC_LAMBDA3 * (GRIC_R - 2))
    return max(0, n - int(np.floor(budget / cost)))


def pair_rng(base_seed: int, i: int, j: int) -> np.random.Generator:
    """The random stream of pair (i, j) alone: its RANSAC draws do not depend on which pairs ran
    before it, in this process or on another worker (:mod:`pipeline.parallel`)."""
    return np.random.default_rng([int(base_seed), int(i), int(j)])


def _pair_task(shared, item):
    """One pair's geometry (a task of :mod:`pipeline.parallel`): PairGeometry, or the reason
    (str) it was dropped. shared = (keypoints, image_size, threshold, base_seed), item = (i, j, m)."""
    keypoints, image_size, threshold, base_seed = shared
    i, j, m = item
    rng = pair_rng(base_seed, i, j) if isinstance(base_seed, (int, np.integer)) else base_seed
    try:
        return estimate_pair(keypoints[i][m[:, 0]], keypoints[j][m[:, 1]], rng, image_size, threshold)
    except SfmcalError as e:
        return user_message(e)


def estimate_two_view(keypoints: list, matches: dict, rng: np.random.Generator, image_size,
                      images: np.ndarray | None = None, names: list | None = None,
                      threshold: float = F_THRESHOLD_PX, mapper=None, per_pair: bool = True) -> dict:
    """Run :func:`estimate_pair` on every pair of ``matches``.

    keypoints: one (N_i, 2) array per image; matches: ``{(i, j): (K, 2) int64}``; images: the
    image indices to use (default all).
    per_pair True (default): ``rng`` draws one base seed and each pair has a stream of its own
    (:func:`pair_rng`), so a pair's result does not depend on the other pairs, their order or
    where it ran: the pairs are independent tasks, run by ``mapper(fn, items, shared=, stage=)``
    (:meth:`pipeline.run.Context.map`, any engine of :mod:`pipeline.parallel`; a loop here without
    one); False (``--single-stream``, the former default): the pairs run one after the
    other here, drawing from ``rng`` in turn (each pair's draws depend on how many the pairs
    before it took). The two modes draw different RANSAC samples, so K differs within its noise
    (docs/BENCHMARKS.md, "Per-pair streams by default").
    Returns ``{(i, j): PairGeometry}`` (dropped pairs left out).
    """
    use = None if images is None else set(int(k) for k in images)
    out = {}
    keys = [k for k in sorted(matches) if use is None or (k[0] in use and k[1] in use)]
    items = [(i, j, matches[(i, j)]) for i, j in keys]
    if per_pair:
        shared = (list(keypoints), tuple(image_size), float(threshold), int(rng.integers(0, 2**63 - 1)))
        if mapper is None:
            found = [_pair_task(shared, it) for it in progress(items, "two-view", total=len(items))]
        else:
            found = mapper(_pair_task, items, shared=shared, stage="two_view")
    else:
        shared = (keypoints, image_size, threshold, rng)  # one stream, in pair order, in this process
        found = [_pair_task(shared, it) for it in progress(items, "two-view", total=len(items))]
    for (i, j), g in zip(keys, found):
        label = f"{names[i]}-{names[j]}" if names else f"{i}-{j}"
        if isinstance(g, str):
            log.debug(f"pair {label} dropped: {g}")
            continue
        log.debug(f"pair {label}: {g.model} ({g.motion_class}), F inliers {g.n_F}, H inliers {g.n_H}, "
                  f"GRIC F {g.gric_F:.0f} H {g.gric_H:.0f} (sigma {g.sigma:.2f} px)")
        out[(i, j)] = g
    return out


def check_not_degenerate(geoms: dict) -> None:
    """Raise DegenerateError when no pair has an F (all homographies or none at all)."""
    if not any(g.model == "F" for g in geoms.values()):
        if geoms:
            raise DegenerateError(
                f"all {len(geoms)} image pairs are related by a homography: the camera only rotated or "
                "the scene is planar; move the camera sideways between shots and photograph a scene with depth")
        raise NotEnoughDataError("no image pair has a reliable two-view geometry (too few consistent matches); "
                                 "take more overlapping photographs of a textured scene")


def motion_class_counts(geoms: dict) -> dict:
    """``{class: number of pairs}`` over the pairs of ``geoms``."""
    out: dict = {}
    for g in geoms.values():
        out[g.motion_class] = out.get(g.motion_class, 0) + 1
    return out


@dataclass
class TwoViewResult:
    """The two-view stage's product: pairs ``{(i, j): PairGeometry}`` of the matched pairs whose
    RANSAC found at least ``MIN_INLIERS`` F inliers (working-image pixels)."""

    pairs: dict[tuple[int, int], PairGeometry]

    @property
    def motion_classes(self) -> dict[str, int]:
        """``{class: number of pairs}`` (:func:`motion_class_counts`)."""
        return motion_class_counts(self.pairs)

    @property
    def n_homography(self) -> int:
        """The number of pairs whose model is a homography."""
        return int(sum(g.model == "H" for g in self.pairs.values()))


def two_view_geometry(features: list[Features], matches: Matches, images: ImageSet, pair_streams: bool,
                      cache: StageCache, rng: np.random.Generator, mapper: Mapper) -> TwoViewResult:
    """The two-view stage: :func:`estimate_two_view` on the pairs of ``matches`` between its connected
    images (from ``cache`` when it holds them), RANSAC drawing from ``rng`` (``pair_streams``, the
    default: one stream per pair, the pairs as tasks on ``mapper``; else one stream in pair order). Raises DegenerateError (exit 6) when no pair
    has an F (:func:`check_not_degenerate`)."""
    result = cache.fetch(lambda: TwoViewResult(estimate_two_view(
        [f.keypoints for f in features], matches.matches, rng, images.size, images=matches.connected,
        names=images.names, mapper=mapper, per_pair=pair_streams)))
    n_h = result.n_homography
    log.info(f"two-view: {len(result.pairs) - n_h} pairs with F, {n_h} homographies; classes {result.motion_classes}")
    check_not_degenerate(result.pairs)
    return result
