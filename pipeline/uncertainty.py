"""``K_std``: the 1σ uncertainty of the calibration, from the metric bundle adjustment.

The covariance of the adjusted intrinsics is ``σ² (JᵀJ)⁻¹`` at the bundle adjustment's optimum,
the poses and the points marginalised by the Schur complement and the gauge of
:func:`sfmcal.bundle.bundle_adjust` held (first camera fixed, one translation component of the
second): :func:`sfmcal.metric.intrinsics_covariance` (Hartley & Zisserman §A6.3, §5.2.4). It is
mapped by :func:`sfmcal.bundle.intrinsics_map` from the parameters the adjustment moved onto
(fx, fy, cx, cy[, skew][, k1][, k2]); σ² is the inliers' residual variance, SSR over the residual
degrees of freedom. Parameters the adjustment held have no σ: skew unless ``--refine-skew``; on a
critical motion constrained by assumptions (zero skew, square pixels, centred principal point),
the principal point (and fx = fy share one σ, as they do wherever the pixel-aspect test kept square
pixels, :func:`sfmcal.metric.pixel_aspect_test`). ``K_std.robust`` gives the same σ from the cluster-
robust (by 3D point) sandwich covariance, which assumes neither one noise level nor independent
errors along a track (on the shared photographs it is 1.1-1.7x the first).

What it is worth. The covariance is first order and only as good as σ: it assumes independent
Gaussian pixel errors of one size, which SIFT tracks roughly have; correlated errors (a lens model
that does not fit, repeated texture) make it too small. Its coverage on synthetic scenes, where
the truth is known, is measured by :mod:`pipeline.experiments.kstd_coverage` (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import numpy as np

from pipeline.images import ImageSet
from pipeline.metric import MetricResult
from pipeline.tracks import Tracks
from sfmcal.bundle import intrinsics_map
from sfmcal.metric import intrinsics_covariance, intrinsics_covariances

#: the order of the full intrinsics vector of :func:`sfmcal.bundle.intrinsics_map`
FULL_ORDER = ("fx", "fy", "cx", "cy", "skew", "k1", "k2")


def _flags(refine_skew: bool, refine_k1: bool, refine_k2: bool, constrained: bool, square_pixels: bool) -> dict:
    """The :func:`sfmcal.bundle.intrinsics_map` flags of the final adjustment: a critical motion's
    assumptions (``constrained``: square pixels and the principal point held), or square pixels
    alone (the pixel-aspect test's choice)."""
    return dict(refine_skew=refine_skew, refine_k1=refine_k1, refine_k2=refine_k2,
                square_pixels=constrained or square_pixels, fix_principal_point=constrained)


def k_covariance(ba, xy: np.ndarray, *, refine_skew: bool = False, refine_k1: bool = False,
                 refine_k2: bool = False, constrained: bool = False,
                 square_pixels: bool = False) -> tuple[list[str], np.ndarray, float, int]:
    """Covariance of (fx, fy, cx, cy[, skew][, k1][, k2]) at the optimum of the bundle adjustment ``ba``
    over the tracks ``xy`` (n, m, 2), in the pixels of ``xy``.

    constrained: the critical motion's assumptions held (square pixels, the principal point);
    square_pixels: fx = fy held (the pixel-aspect test's choice; implied by ``constrained``).
    Returns (names of the entries, covariance (p, p) — rows of held parameters are 0 —, σ px (the
    residual standard deviation), residual dof). NaN covariance when JᵀJ is singular or dof <= 0.
    """
    flags = _flags(refine_skew, refine_k1, refine_k2, constrained, square_pixels)
    return _mapped(ba, *intrinsics_covariance(ba, xy, **flags), flags)


def k_covariances(ba, xy: np.ndarray, *, refine_skew: bool = False, refine_k1: bool = False,
                  refine_k2: bool = False, constrained: bool = False, square_pixels: bool = False
                  ) -> tuple[list[str], np.ndarray, float, int, np.ndarray]:
    """:func:`k_covariance`'s four and, from the same linearisation, the cluster-robust (by 3D point)
    covariance of the same entries in the same order and pixels
    (:func:`sfmcal.metric.intrinsics_covariances`): no single noise level and no independence along
    a track assumed. Arguments as for :func:`k_covariance`."""
    flags = _flags(refine_skew, refine_k1, refine_k2, constrained, square_pixels)
    cov_q, ssr, dof, robust_q = intrinsics_covariances(ba, xy, **flags)
    names, cov, sigma, dof = _mapped(ba, cov_q, ssr, dof, flags)
    A = _intrinsics_jacobian(ba, flags)
    return names, cov, sigma, dof, A @ robust_q @ A.T


def _intrinsics_jacobian(ba, flags: dict) -> np.ndarray:
    """d (fx, fy, cx, cy[, skew][, k1][, k2]) / d q of :func:`sfmcal.bundle.intrinsics_map` at ``ba``."""
    _, A, _ = intrinsics_map(np.asarray(ba.K, float), float(ba.k1), refine_skew=flags["refine_skew"],
                             refine_k1=flags["refine_k1"], square_pixels=flags["square_pixels"],
                             fix_principal_point=flags["fix_principal_point"], k2=float(ba.k2),
                             refine_k2=flags["refine_k2"])
    return A


def _mapped(ba, cov_q: np.ndarray, ssr: float, dof: int, flags: dict) -> tuple[list[str], np.ndarray, float, int]:
    """The returns of :func:`k_covariance` from ``intrinsics_covariance``'s (cov without sigma^2 over q,
    ssr, dof) under ``flags``."""
    names = ["fx", "fy", "cx", "cy"] + (["skew"] if flags["refine_skew"] else []) \
        + (["k1"] if flags["refine_k1"] else []) + (["k2"] if flags["refine_k2"] else [])
    if dof <= 0 or not np.all(np.isfinite(cov_q)):
        return names, np.full((len(names), len(names)), np.nan), float("nan"), int(dof)
    s2 = ssr / dof
    A = _intrinsics_jacobian(ba, flags)
    return names, A @ (s2 * cov_q) @ A.T, float(np.sqrt(s2)), int(dof)


def _sigmas(names: list[str], cov: np.ndarray, held: list[str]) -> dict:
    """{fx, fy, cx, cy, skew, k1, k2}: the 1 sigma of each entry ``names`` of ``cov`` (p, p), None for
    one held, not in the model, or not finite."""
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return {key: float(sd[names.index(key)]) if key in names and key not in held and np.isfinite(sd[names.index(key)])
            else None for key in FULL_ORDER}


def _to_original(names: list[str], cov: np.ndarray, scale) -> np.ndarray:
    """The covariance in the pixels of the images as given: fx, cx, skew scale by 1/sx, fy, cy by
    1/sy (``x_orig = (x_work + 0.5) / s - 0.5``); k1, k2 are on normalised coordinates."""
    sx, sy = (float(v) for v in scale)
    d = np.array([{"fx": 1 / sx, "cx": 1 / sx, "skew": 1 / sx, "fy": 1 / sy, "cy": 1 / sy}.get(n, 1.0)
                  for n in names])
    return cov * d[:, None] * d[None, :]


def k_std_document(metric: MetricResult, tracks: Tracks, images: ImageSet, refine_skew: bool) -> dict | None:
    """The ``K_std`` entry of calibration.json from a finished metric stage (its ``ba``, camera model
    and calibration's assumptions), the tracks' ``xy`` (n, m, 2) working px, the images' ``scale``
    and the ``refine_skew`` setting: ``{fx, fy, cx, cy, skew, k1, k2}`` 1σ in the original pixels (None for
    a parameter the adjustment held or the model does not have), ``sigma_px`` (the residual σ, original
    px), ``dof``, ``held`` (names), ``covariance`` ({order, matrix}) and ``pp_over_f`` (mean σ of cx, cy
    over mean σ of fx, fy; on near-critical turntables it stays near 0.8 while σ(fy) and σ(cy) grow
    together, docs/BENCHMARKS.md §7: read the four σ).
    None when the covariance cannot be computed."""
    ba = metric.ba
    cal = metric.calibration
    constrained = cal.constrained
    refine_skew = bool(refine_skew) and not constrained
    model = metric.reconstruction.camera_model
    f1, f2 = model in ("radial", "radial2"), model == "radial2"
    try:
        names, cov, sigma, dof, cov_robust = k_covariances(ba, np.asarray(tracks.xy, float), refine_skew=refine_skew,
                                                           refine_k1=f1, refine_k2=f2, constrained=constrained,
                                                           square_pixels=metric.square_pixels)
    except (ValueError, IndexError, np.linalg.LinAlgError):
        return None
    scale = tuple(images.scale)
    cov = _to_original(names, cov, scale)
    held = (["cx", "cy"] if constrained else []) + ([] if refine_skew else ["skew"])
    doc: dict = _sigmas(names, cov, held)
    s_f = [doc[k] for k in ("fx", "fy") if doc[k]]
    s_c = [doc[k] for k in ("cx", "cy") if doc[k]]
    doc.update(
        sigma_px=float(sigma / np.mean(scale)) if np.isfinite(sigma) else None, dof=int(dof), held=held,
        pp_over_f=float(np.mean(s_c) / np.mean(s_f)) if s_f and s_c else None,
        covariance={"order": names, "matrix": cov.tolist() if np.all(np.isfinite(cov)) else None},
        note=("1 sigma, original px (k on normalised coordinates): sigma^2 (J^T W^2 J)^-1 of the metric bundle "
              "adjustment, poses and points marginalised, W its observation weights (by keypoint size, see "
              "'noise'; none: all 1), sigma the residual standard deviation of a unit-weight observation; "
              "first order, assumes independent pixel errors"))
    doc["robust"] = {
        **_sigmas(names, _to_original(names, cov_robust, scale), held),
        "note": "1 sigma from the cluster sandwich over the 3D points (Liang & Zeger 1986): no single noise level "
                "and no independence along a track assumed; larger than the sigmas above when the residuals are "
                "heteroscedastic or correlated along tracks, a few tens of % low for a parameter few points "
                "determine"}
    return doc
