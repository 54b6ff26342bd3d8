"""The maximum-likelihood floor of the K error on the seed's synthetic scenes (issue 3).

For the *same* seeded scenes as ``sfmcal experiment seed`` (5 views, wide lens, object width 170,
uniform noise of ``--noise`` px; :func:`pipeline.experiments.paper.trial_seed`), this runs the
metric bundle adjustment of :mod:`sfmcal.bundle` with the options :func:`sfmcal.calibrate_tracks`
gives it (one shared K with skew, linear loss, ``max_nfev=100``) **started at the true K, poses
and points**. Under the §7.1 noise model every coordinate is displaced independently by the same
zero-mean distribution, so the least-squares reprojection error is the (Gaussian-)ML cost, and
its local minimum nearest the truth is the ML estimate an ideal estimator would return. Its median
K error (seed §7.1: ``||K/||K|| - K'/||K'|| ||_F``) is the floor no estimator of K from these
tracks beats in the median by more than chance.

With ``--selfcal`` (default) each trial also runs ``calibrate_tracks(method="surfit")`` with the
seed the experiment runner gives the trial (so its row equals the summary's 1-px SURFIT row) and
compares: the K errors, the final reprojection RMS of both adjustments (same observations, so the
same cost function: equal RMS = the same minimum) and the distance between the two K's.

``python -m pipeline.experiments.ml_bound --trials 200 --noise 1 --points 100 -o docs/experiments``
writes ``ml_bound_n<noise>_p<points>.csv`` (one row per trial) and prints a markdown summary with
bootstrap 95 % intervals of the medians (:func:`bootstrap_median_ci`).
"""

from __future__ import annotations

import argparse
import csv
import math
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

from sfmcal.synthetic import LENS_WIDTH_FACTOR

from pipeline.errors import user_message
from pipeline.experiments.paper import DataSet, bootstrap_median_ci, frobenius_error, trial_scene

FIELDS = ("trial", "noise", "n_points", "error_K_ml", "rms_ml", "rms_truth", "error_K_self_calibration",
          "error_K_ba", "rms_ba", "K_ba_vs_ml", "status", "message", "t_ml", "t_selfcal")


def ml_trial(task: tuple) -> dict:
    """One scene: (trial, seed, noise, n_points, selfcal) -> row of :data:`FIELDS`.

    The scene, and the seed of calibrate_tracks, are exactly those of
    ``pipeline.experiments.paper.run_trial`` for ``DataSet(5, noise, n_points=n_points)``."""
    from sfmcal.bundle import bundle_adjust, project
    from sfmcal.calibrate import calibrate_tracks

    trial, seed, noise, n_points, selfcal = task
    ds = DataSet(5, float(noise), n_points=n_points)
    _, sc, method_seed = trial_scene(ds, trial, seed)
    row = {"trial": trial, "noise": float(noise), "n_points": n_points, "status": "ok", "message": ""}
    t0 = time.perf_counter()
    # the ML estimate nearest the truth: the calibrator's metric BA, started at the truth
    ml = bundle_adjust(sc.K, sc.R, sc.t, sc.points, sc.tracks, refine_skew=True)
    row["t_ml"] = time.perf_counter() - t0
    row["error_K_ml"] = frobenius_error(sc.K, ml.K)
    row["rms_ml"] = ml.rms_after
    n = len(sc.R)
    x, _ = project(sc.K, 0.0, np.repeat(sc.R, len(sc.points), 0), np.repeat(sc.t, len(sc.points), 0),
                   np.tile(sc.points, (n, 1)))
    row["rms_truth"] = float(np.sqrt(np.mean((x - sc.tracks.reshape(-1, 2)) ** 2)))
    if selfcal:
        t0 = time.perf_counter()
        try:
            r = calibrate_tracks(sc.tracks, sc.image_size, method="surfit", seed=method_seed, bundle_adjust=True,
                                     refine_skew=True, bootstrap_focal=LENS_WIDTH_FACTOR[ds.lens] * sc.image_size[0])
        except Exception as e:  # recorded, counted as an infinite error
            row.update(status="failed", message=f"{type(e).__name__}: {' '.join(user_message(e).split())}"[:200])
        else:
            row["error_K_self_calibration"] = frobenius_error(sc.K, r.K_self_calibration)
            row["error_K_ba"] = frobenius_error(sc.K, r.K)
            row["rms_ba"] = r.metric_bundle.rms_after
            row["K_ba_vs_ml"] = frobenius_error(ml.K, r.K)
        row["t_selfcal"] = time.perf_counter() - t0
    return row


def run(trials: int, noise: float, n_points: int, seed: int = 0, selfcal: bool = True, workers: int = 1,
        first: int = 0) -> list[dict]:
    """Rows of trials ``first .. first+trials-1`` (in order)."""
    tasks = [(t, seed, noise, n_points, selfcal) for t in range(first, first + trials)]
    if workers <= 1:
        return [ml_trial(t) for t in tasks]
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    with mp.get_context("spawn").Pool(workers) as pool:
        return list(pool.imap(ml_trial, tasks, chunksize=1))


def _col(rows, key):
    return np.array([float(r[key]) if r.get(key, "") not in ("", None) else np.nan for r in rows], float)


def summarise(rows: list[dict], seed: int = 0) -> str:
    """Markdown: medians with bootstrap 95 % intervals, and the cost comparison."""
    rng = np.random.default_rng(seed)
    noise, n_points = float(rows[0]["noise"]), int(float(rows[0]["n_points"]))
    out = [f"trials: {len(rows)}, noise {noise:g} px, {n_points} points, 5 views, wide, width 170",
           "", "| quantity | median | bootstrap 95 % |", "|---|---|---|"]

    def line(name, x):
        m, lo, hi = bootstrap_median_ci(x, rng)
        out.append(f"| {name} | {m:.3g} | {lo:.3g} - {hi:.3g} |")

    line("err K, ML (BA from the truth)", _col(rows, "error_K_ml"))
    out.append(f"| fraction of trials with ML err <= 3e-4 | {np.mean(_col(rows, 'error_K_ml') <= 3e-4):.2f} | |")
    if any(r.get("error_K_ba", "") not in ("", None) or r["status"] != "ok" for r in rows):
        ba = np.where([r["status"] == "ok" for r in rows], _col(rows, "error_K_ba"), np.inf)
        sc = np.where([r["status"] == "ok" for r in rows], _col(rows, "error_K_self_calibration"), np.inf)
        line("err K, calibrate_tracks self-cal.", sc)
        line("err K, calibrate_tracks after BA", ba)
        ok = np.isfinite(ba)
        rms_ml, rms_ba = _col(rows, "rms_ml"), _col(rows, "rms_ba")
        rel = (rms_ba - rms_ml) / rms_ml
        line("err(K_BA, K_ML): the two minima's K apart", _col(rows, "K_ba_vs_ml"))
        out.append(f"| failed calibrate_tracks | {np.sum(~ok)} | |")
        same = ok & (np.abs(rel) < 1e-6)
        out.append(f"| trials where BA from self-cal. ends at the ML cost (rel. RMS diff < 1e-6) | "
                   f"{np.sum(same)} / {len(rows)} | |")
        worse = ok & (rel >= 1e-6)
        out.append(f"| trials where it ends at a higher cost | {np.sum(worse)} (median rel. RMS excess "
                   f"{np.median(rel[worse]) if worse.any() else 0.0:.2g}) | |")
        lower = ok & (rel <= -1e-6)
        out.append(f"| trials where it ends at a lower cost than the ML start | {np.sum(lower)} | |")
    line("reprojection RMS at the ML estimate (px)", _col(rows, "rms_ml"))
    line("reprojection RMS at the truth (px)", _col(rows, "rms_truth"))
    return "\n".join(out) + "\n"


def write_csv(path: Path, rows: list[dict]) -> None:
    """Rows to CSV (atomic)."""
    path = Path(path)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.12g}" if isinstance(v, float) and not math.isnan(v) else
                            ("" if isinstance(v, float) else v)) for k, v in ((k, r.get(k, "")) for k in FIELDS)})
    os.replace(tmp, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--trials", type=int, default=200)
    p.add_argument("--noise", type=float, default=1.0)
    p.add_argument("--points", type=int, default=100, help="feature points per scene (generator default 100)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--no-selfcal", dest="selfcal", action="store_false",
                   help="only the ML floor (no calibrate_tracks)")
    p.add_argument("-o", "--output", type=Path, default=None, help="folder for the CSV and the .md summary")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    rows = run(a.trials, a.noise, a.points, a.seed, a.selfcal, a.workers)
    text = summarise(rows, a.seed) + f"\nwall time {time.perf_counter() - t0:.0f} s\n"
    if a.output is not None:
        a.output.mkdir(parents=True, exist_ok=True)
        name = f"ml_bound_n{a.noise:g}_p{a.points}"
        write_csv(a.output / f"{name}.csv", rows)
        (a.output / f"{name}.md").write_text(text)
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
