"""Where the data put K: a bundle adjustment started at the ground truth on the pipeline's own tracks.

For a dataset with ground truth (``images/`` and any format of :func:`pipeline.datasets.load_ground_truth`),
the stages up to the tracks run (cached under ``OUT/<name>``), every track is triangulated from the
true cameras, and :func:`sfmcal.bundle.bundle_adjust` runs from the true K and poses twice: with
the metric stage's options (Huber ``HUBER_PX``, outliers beyond ``OUTLIER_PX`` removed) and by plain
least squares. Its K is the maximum-likelihood floor of those tracks: an estimate that ends there
cannot be improved by the estimator, only by the data. Beside it, the K of a finished run's
``calibration.json`` when ``OUT_RUN`` (``--run``) is given. A rendered lens with ``"distortion": {k1, k2}`` in its
``ground_truth.json`` (:mod:`pipeline.experiments.distortion_corpus`) is adjusted with that radial
model (k started at the truth and refined; the tracks triangulated undistorted).

    sfmcal experiment floor /tmp/corpus/scene_02 -o /tmp/floor --run /tmp/corpus/scene_02/out
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.datasets import load_ground_truth
from pipeline.experiments.projective_speed import tracks_of
from pipeline.metrics import focal_error_percent, principal_point_error_px
from sfmcal.bundle import bundle_adjust
from sfmcal.distortion import undistort_pixels
from sfmcal.metric import HUBER_PX, MAX_NFEV, OUTLIER_PX, triangulate_metric


def truth_floor(dataset: Path, out: Path) -> dict:
    """The BA-from-the-truth K errors on ``dataset``'s tracks -> {"robust": (focal %, pp px, rms px),
    "least_squares": (...)} in ORIGINAL pixels."""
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
    for label, opts in (("robust", dict(loss="huber", f_scale=HUBER_PX, outlier_threshold=OUTLIER_PX)),
                        ("least_squares", dict(loss="linear"))):
        ba = bundle_adjust(Kw, R, t, X, xy, max_nfev=2 * MAX_NFEV, **lens, **opts)
        K = ims.K_to_original(ba.K)
        rows[label] = (float(focal_error_percent(K, gt.K).mean), float(principal_point_error_px(K, gt.K)),
                       float(ba.rms_after))
    return rows


def _true_distortion(dataset: Path) -> tuple[float, float]:
    """(k1, k2) of a rendered lens's ground_truth.json, (0, 0) when it has none."""
    try:
        d = json.loads((dataset / "ground_truth.json").read_text(encoding="utf-8")).get("distortion") or {}
    except (OSError, ValueError):
        d = {}
    return float(d.get("k1", 0.0)), float(d.get("k2", 0.0))


def main(datasets: list[Path], out: Path, runs: list[Path] | None = None) -> str:
    """A Markdown table of :func:`truth_floor` per dataset, with each run's K beside it."""
    lines = ["| dataset | BA from the truth, metric-stage options: focal % / pp px | the same, least squares | "
             "sfmcal run: focal % / pp px |", "| --- | --- | --- | --- |"]
    runs = list(runs or [])
    for k, d in enumerate(datasets):
        rows = truth_floor(Path(d), Path(out) / Path(d).name)
        ours = "–"
        if k < len(runs):
            doc = json.loads((Path(runs[k]) / "calibration.json").read_text())
            gt = load_ground_truth(d)
            K = np.array(doc["K"])
            ours = f"{focal_error_percent(K, gt.K).mean:.3f} / {principal_point_error_px(K, gt.K):.2f}"
        r, q = rows["robust"], rows["least_squares"]
        lines.append(f"| {Path(d).name} | {r[0]:.3f} / {r[1]:.2f} | {q[0]:.3f} / {q[1]:.2f} | {ours} |")
    table = "\n".join(lines) + "\n"
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "truth_floor.md").write_text(table)
    return table
