"""Where the data put K: a bundle adjustment started at the ground truth on the pipeline's own tracks.

For a dataset with ground truth (``images/`` and any format of :func:`pipeline.datasets.load_ground_truth`),
the stages up to the tracks run (cached under ``OUT/<name>``), every track is triangulated from the
true cameras, and :func:`sfmcal.bundle.bundle_adjust` runs from the true K and poses twice: with
the metric stage's options (Huber ``HUBER_PX``, outliers beyond ``OUTLIER_PX`` removed) and by plain
least squares. Its K is the maximum-likelihood floor of those tracks: an estimate that ends there
cannot be improved by the estimator, only by the data. Beside it, the K of a finished run's
``calibration.json`` when ``OUT_RUN`` (``--run``) is given. A rendered lens with ``"distortion": {k1, k2}`` in its
``ground_truth.json`` (:mod:`pipeline.experiments.distortion_corpus`) is adjusted with that radial
model (k started at the truth and refined; the tracks triangulated undistorted). A third row
starts from the robust one and reweights by keypoint scale as the metric stage does
(:func:`sfmcal.metric.reweight_by_scale`): the floor of the weighted estimator. Beside the table,
the tracks' error from the truth per bin of keypoint size (the noise law, measured).

    sfmcal experiment floor /tmp/corpus/scene_02 -o /tmp/floor --run /tmp/corpus/scene_02/out
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.datasets import load_ground_truth
from pipeline.experiments.projective_speed import tracks_of
from pipeline.ground_truth_errors import focal_error_percent, principal_point_error_px
from sfmcal.bundle import bundle_adjust
from sfmcal.distortion import undistort_pixels
from sfmcal.metric import HUBER_PX, MAX_NFEV, OUTLIER_PX, reweight_by_scale, triangulate_metric


def truth_floor(dataset: Path, out: Path, jackknife: bool = False) -> dict:
    """The BA-from-the-truth K errors on ``dataset``'s tracks -> {"robust": (focal %, pp px, rms px),
    "least_squares": (...), "weighted": (...), "weighted_square": (...) (square pixels held),
    "noise_by_size": [...]} in ORIGINAL pixels; with ``jackknife``, also "leave_one_view_out"
    (:func:`_leave_one_view_out`: one more weighted adjustment per view)."""
    ctx = tracks_of(Path(dataset), Path(out))
    gt = load_ground_truth(dataset)
    ims = ctx.images
    names = [ims.names[k] for k in ctx.tracks.images]
    order = [gt.image_names.index(n) for n in names]
    Kw = ims.K_to_working(gt.K)
    R, t = gt.R[order], gt.t[order]
    xy = ctx.tracks.xy
    k1, k2 = _true_distortion(Path(dataset))
    lens = dict(refine_k1=bool(k1 or k2), refine_k2=bool(k2), k1=k1, k2=k2)
    X = triangulate_metric(Kw @ np.concatenate([R, t[:, :, None]], axis=2),
                           undistort_pixels(xy, Kw, k1, k2) if (k1 or k2) else xy)
    rows = {}
    robust_opts = dict(loss="huber", f_scale=HUBER_PX, outlier_threshold=OUTLIER_PX)
    for label, opts in (("robust", robust_opts), ("least_squares", dict(loss="linear"))):
        ba = bundle_adjust(Kw, R, t, X, xy, max_nfev=2 * MAX_NFEV, **lens, **opts)
        rows[label] = _errors(ims, ba, gt)
        if label == "robust":
            robust = ba
    lens_refine = {k: v for k, v in lens.items() if k.startswith("refine")}
    weighted, _ = reweight_by_scale(robust, xy, ctx.tracks.scale, max_nfev=2 * MAX_NFEV, **lens_refine, **robust_opts)
    rows["weighted"] = _errors(ims, weighted, gt)
    # the same with square pixels held (fx = fy): where the data leave the aspect ratio loose
    square = bundle_adjust(Kw, R, t, X, xy, max_nfev=2 * MAX_NFEV, square_pixels=True, **lens, **robust_opts)
    square, _ = reweight_by_scale(square, xy, ctx.tracks.scale, max_nfev=2 * MAX_NFEV, square_pixels=True,
                                  **lens_refine, **robust_opts)
    rows["weighted_square"] = _errors(ims, square, gt)
    rows["noise_by_size"] = _error_by_size(Kw, R, t, X, xy, ctx.tracks.scale, k1, k2)
    if jackknife:
        rows["leave_one_view_out"] = _leave_one_view_out(ims, weighted, xy, ctx.tracks.scale, gt, names,
                                                         dict(lens_refine, **robust_opts))
    return rows


def _leave_one_view_out(ims, weighted, xy: np.ndarray, scales: np.ndarray, gt, names: list, opts: dict) -> dict:
    """The weighted floor again without each view in turn (its observations and pose dropped, from
    ``weighted``'s state): per view (name, K (3, 3) original px), and the delete-one jackknife's
    standard deviation of fx, fy, cx, cy (Efron & Tibshirani 1993, §11.2: sqrt((n-1)/n sum (K_(i) -
    mean)^2), the views as the sampling units, so a view whose observations pull K shows)."""
    out = []
    for k in range(xy.shape[0]):
        x2 = xy.copy()
        x2[k] = np.nan
        R2, t2 = weighted.R.copy(), weighted.t.copy()
        R2[k], t2[k] = np.nan, np.nan
        b = bundle_adjust(weighted.K, R2, t2, weighted.points, x2, k1=weighted.k1, k2=weighted.k2,
                          max_nfev=2 * MAX_NFEV, **opts)
        b, _ = reweight_by_scale(b, x2, scales, max_nfev=2 * MAX_NFEV, **opts)
        out.append((names[k], ims.K_to_original(b.K)))
    Ks = np.array([K for _, K in out])
    n = len(Ks)
    entries = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}
    sd = {e: float(np.sqrt((n - 1) / n * np.sum((Ks[:, i, j] - Ks[:, i, j].mean()) ** 2))) for e, (i, j) in entries.items()}
    return {"views": out, "jackknife_sd": sd, "truth": gt.K}


def _errors(ims, ba, gt) -> tuple[float, float, float]:
    """(focal %, pp px, rms px) of a BundleResult in working px against the truth."""
    K = ims.K_to_original(ba.K)
    return (float(focal_error_percent(K, gt.K).mean), float(principal_point_error_px(K, gt.K)), float(ba.rms_after))


def _error_by_size(K, R, t, X, xy, scales, k1, k2, bins: int = 8) -> list[tuple[float, float, float, int]]:
    """The tracks' error from the truth (the true cameras, points triangulated from them) in ``bins``
    equal-count bins of keypoint size -> [(size low, size high, median error px, count)] (errors
    beyond 5 px, stray matches, left out)."""
    from sfmcal.bundle import project

    ci, pj = np.nonzero(np.all(np.isfinite(xy), axis=-1) & np.all(np.isfinite(X), axis=1)[None, :] & np.isfinite(scales))
    x, _ = project(K, k1, R[ci], t[ci], X[pj], k2=k2)
    e = np.linalg.norm(x - xy[ci, pj], axis=1)
    s = scales[ci, pj]
    keep = e < 5.0
    e, s = e[keep], s[keep]
    out = []
    for g in np.array_split(np.argsort(s, kind="stable"), bins):
        out.append((float(s[g].min()), float(s[g].max()), float(np.median(e[g])), int(len(g))))
    return out


def _true_distortion(dataset: Path) -> tuple[float, float]:
    """(k1, k2) of a rendered lens's ground_truth.json, (0, 0) when it has none."""
    try:
        d = json.loads((dataset / "ground_truth.json").read_text(encoding="utf-8")).get("distortion") or {}
    except (OSError, ValueError):
        d = {}
    return float(d.get("k1", 0.0)), float(d.get("k2", 0.0))


def main(datasets: list[Path], out: Path, runs: list[Path] | None = None, jackknife: bool = False) -> str:
    """A Markdown table of :func:`truth_floor` per dataset, with each run's K beside it; with
    ``jackknife``, each dataset's leave-one-view-out table below it."""
    lines = ["| dataset | BA from the truth, metric-stage options: focal % / pp px | the same, least squares | "
             "the same, weighted by keypoint scale | weighted, square pixels held | sfmcal run: focal % / pp px |",
             "| --- | --- | --- | --- | --- | --- |"]
    noise = []
    runs = list(runs or [])
    for k, d in enumerate(datasets):
        rows = truth_floor(Path(d), Path(out) / Path(d).name, jackknife=jackknife)
        ours = "–"
        if k < len(runs):
            doc = json.loads((Path(runs[k]) / "calibration.json").read_text())
            gt = load_ground_truth(d)
            K = np.array(doc["K"])
            ours = f"{focal_error_percent(K, gt.K).mean:.3f} / {principal_point_error_px(K, gt.K):.2f}"
        r, q, w, sq = rows["robust"], rows["least_squares"], rows["weighted"], rows["weighted_square"]
        lines.append(f"| {Path(d).name} | {r[0]:.3f} / {r[1]:.2f} | {q[0]:.3f} / {q[1]:.2f} | {w[0]:.3f} / {w[1]:.2f} "
                     f"| {sq[0]:.3f} / {sq[1]:.2f} | {ours} |")
        by = rows["noise_by_size"]
        noise += ["", f"{Path(d).name}: median error from the truth (px) per bin of keypoint size", "",
                  "| keypoint size (px) | " + " | ".join(f"{a:.1f}–{b:.1f}" for a, b, _, _ in by) + " |",
                  "| --- |" + " --- |" * len(by),
                  "| median error (px) | " + " | ".join(f"{e:.3f}" for _, _, e, _ in by) + " |"]
        if jackknife:
            noise += _jackknife_table(Path(d).name, rows["leave_one_view_out"])
    table = "\n".join(lines + noise) + "\n"
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "truth_floor.md").write_text(table)
    return table


def _jackknife_table(name: str, loo: dict) -> list[str]:
    """Markdown lines of :func:`_leave_one_view_out`: each view left out, its K's errors from the
    truth (fx, fy in %, cx, cy in px, and the aspect fy/fx against the truth's in %), then the
    jackknife's standard deviations (original px)."""
    G = loo["truth"]
    lines = ["", f"{name}: the weighted floor without each view in turn", "",
             "| view left out | fx % | fy % | cx px | cy px | aspect % |", "| --- | --- | --- | --- | --- | --- |"]
    for view, K in loo["views"]:
        aspect = 100 * (K[1, 1] / K[0, 0] / (G[1, 1] / G[0, 0]) - 1)
        lines.append(f"| {view} | {100 * (K[0, 0] / G[0, 0] - 1):+.2f} | {100 * (K[1, 1] / G[1, 1] - 1):+.2f} | "
                     f"{K[0, 2] - G[0, 2]:+.2f} | {K[1, 2] - G[1, 2]:+.2f} | {aspect:+.2f} |")
    sd = loo["jackknife_sd"]
    lines += ["", "jackknife sd (px): " + ", ".join(f"{e} {v:.2f}" for e, v in sd.items())]
    return lines
