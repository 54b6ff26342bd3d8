"""The direct (Kruppa-manifold) calibrators on the seed's §7.1 scenes: errors and times (moved out of
the library, ``sfmcal.kruppa_direct``, where it had been ``_benchmark``; docs/bench/kruppa.md)."""

from __future__ import annotations

import time

import numpy as np

from sfmcal.errors import SfmcalError
from sfmcal.linalg import frobenius_error


def main(argv=None) -> None:
    """``python -m pipeline.experiments.kruppa_bench [--trials N] [--methods M,...]``: errors and times on §7.1 scenes
    (wide lens, 1000x1000, object width 170 px) through :func:`sfmcal.calibrate_tracks`."""
    import argparse

    from sfmcal.calibrate import calibrate_tracks
    from sfmcal.synthetic import random_scene

    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--methods", default="kruppa-mcmc,kruppa-voting")
    ap.add_argument("--cases", default="3:0,4:0,5:0,5:1")
    ap.add_argument("--lens", default="wide", choices=["wide", "medium"])
    args = ap.parse_args(argv)

    err = frobenius_error

    print(f"lens: {args.lens}")
    print("| method | views | noise px | trials | median err (direct) | err > 1e-4 | failures "
          "| median err after BA | median s | max s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for method in args.methods.split(","):
        for case in args.cases.split(","):
            nv, noise = int(case.split(":")[0]), float(case.split(":")[1])
            e, eba, ts, fails = [], [], [], 0
            for seed in range(args.trials):
                sc = random_scene(np.random.default_rng(seed), nv, args.lens, noise=noise)
                t0 = time.perf_counter()
                try:
                    r = calibrate_tracks(sc.tracks, sc.image_size, method=method, seed=seed)
                except SfmcalError:
                    fails += 1
                    e.append(np.inf)
                    eba.append(np.inf)
                    ts.append(time.perf_counter() - t0)
                    continue
                ts.append(time.perf_counter() - t0)
                e.append(err(r.K_self_calibration, sc.K))
                eba.append(err(r.K, sc.K))
            e = np.asarray(e)
            print(f"| {method} | {nv} | {noise:g} | {args.trials} | {np.median(e):.2e} | {int(np.sum(e > 1e-4))} "
                  f"| {fails} | {np.median(eba):.2e} | {np.median(ts):.2f} | {np.max(ts):.2f} |", flush=True)


if __name__ == "__main__":
    main()
