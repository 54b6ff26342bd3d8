"""Issue 3's acceptance check for voting inside the calibrator: 1-px §7.1 scenes, voting vs SURFIT.

``python -m pipeline.experiments.voting_check --trials 30 --workers 2 [--methods surfit,voting,mcmc]``

The scenes are the seed experiment's "5 views, wide lens, object width 170 px, 1 px" data set
(:mod:`pipeline.experiments.paper`: same :func:`~pipeline.experiments.paper.trial_seed`, so trial t
here is trial t of ``sfmcal experiment seed``'s summary rows). Every method runs on the same
scene and method seed through :func:`sfmcal.calibrate.calibrate_tracks` with
``bundle_adjust=False``: the error is the seed's ``||K/||K|| - K'/||K'||||_F`` of
``K_self_calibration`` (manifold intersection, goodness ranking and the Eq. 21 polish; no metric
bundle adjustment). A method written ``name:raw`` (e.g. ``voting:raw``) is run with
``refine=False``: the K of the intersection point itself, before the polish. Prints one
markdown table (trials, success rate, median / 90th percentile error, median ratio to SURFIT
on the same trial, median wall and CPU seconds per call of ``calibrate_tracks``, projective
reconstruction included) and, with ``--csv``, writes one row per trial and method.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
import os
import time

import numpy as np

from pipeline.errors import user_message
from pipeline.experiments.paper import DataSet, frobenius_error, trial_scene

DATASET = DataSet(5, 1.0)


def run_one(task: tuple) -> list[dict]:
    """One trial: (trial, seed, methods, noise px) -> one row per method (status ok / failed / error)."""
    from sfmcal.calibrate import calibrate_tracks
    from sfmcal.errors import CalibrationError, DegenerateError

    trial, seed, methods, noise = task
    ds = DataSet(DATASET.n_views, float(noise))
    _, scene, method_seed = trial_scene(ds, trial, seed)
    rows = []
    for method in methods:
        row = {"trial": trial, "method": method, "status": "ok", "error": float("nan"), "message": ""}
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            name, _, variant = method.partition(":")
            r = calibrate_tracks(scene.tracks, scene.image_size, method=name, seed=method_seed,
                                 bundle_adjust=False, grid_size=ds.n_kappa, refine=variant != "raw")
            row["error"] = frobenius_error(scene.K, r.K_self_calibration)
            row["t_intersection"] = r.timings.get("intersection", float("nan"))
        except (CalibrationError, DegenerateError) as e:
            row.update(status="failed", message=" ".join(user_message(e).split())[:160])
        except Exception as e:  # noqa: BLE001 - a bug: recorded, not hidden
            row.update(status="error", message=f"{type(e).__name__}: {user_message(e)}"[:160])
        row["seconds"] = time.perf_counter() - t0
        row["cpu_seconds"] = time.process_time() - c0
        rows.append(row)
    return rows


def summarise(rows: list[dict], methods) -> str:
    """The markdown table of the rows (one line per method)."""
    by = {(r["trial"], r["method"]): r for r in rows}
    trials = sorted({r["trial"] for r in rows})
    lines = ["| method | trials | success | median error | 90 % error | median ratio to SURFIT | median s/call (CPU) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for m in methods:
        rs = [by[(t, m)] for t in trials if (t, m) in by]
        ok = [r for r in rs if r["status"] == "ok" and np.isfinite(r["error"])]
        err = np.array([r["error"] for r in ok])
        ratios = [r["error"] / by[(r["trial"], "surfit")]["error"] for r in ok
                  if (r["trial"], "surfit") in by and by[(r["trial"], "surfit")]["status"] == "ok"]
        med = f"{np.median(err):.2e}" if len(err) else "-"
        p90 = f"{np.quantile(err, 0.9):.2e}" if len(err) else "-"
        rat = f"{np.median(ratios):.2f}" if ratios else "-"
        sec = np.median([r["seconds"] for r in rs]) if rs else float("nan")
        cpu = np.median([r["cpu_seconds"] for r in rs]) if rs else float("nan")
        lines.append(f"| {m} | {len(rs)} | {len(ok)}/{len(rs)} ({100 * len(ok) / max(len(rs), 1):.0f} %) | {med} | "
                     f"{p90} | {rat} | {sec:.1f} ({cpu:.1f}) |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--first", type=int, default=0, help="first trial index")
    ap.add_argument("--seed", type=int, default=0, help="the experiment seed (as sfmcal experiment seed --seed)")
    ap.add_argument("--methods", default="surfit,voting")
    ap.add_argument("--noise", type=float, default=1.0, help="px of uniform noise (another value: other scenes)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--csv", default=None, help="write one row per trial and method here")
    args = ap.parse_args(argv)
    methods = tuple(args.methods.split(","))
    tasks = [(t, args.seed, methods, args.noise) for t in range(args.first, args.first + args.trials)]
    rows: list[dict] = []
    t0 = time.perf_counter()
    if args.workers <= 1:
        for task in tasks:
            rows += run_one(task)
    else:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        with mp.get_context("spawn").Pool(args.workers) as pool:
            for out in pool.imap_unordered(run_one, tasks):
                rows += out
    rows.sort(key=lambda r: (r["trial"], methods.index(r["method"])))
    for r in rows:
        if r["status"] != "ok":
            print(f"trial {r['trial']} {r['method']}: {r['status']}: {r['message']}")
    print(summarise(rows, methods))
    print(f"({len(tasks)} trials at {args.noise:g} px, {time.perf_counter() - t0:.0f} s wall, {args.workers} workers)")
    if args.csv:
        keys = ["trial", "method", "status", "error", "seconds", "cpu_seconds", "t_intersection", "message"]
        tmp = args.csv + ".tmp"
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, keys, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, args.csv)


if __name__ == "__main__":
    main()
