"""Measure the Table 2 test ratios on estimated matrices, to choose the classifier's tolerances.

For each motion class of Table 1, random camera pairs (``pipeline.experiments.motion_pairs``) view 200 points;
the projections get uniform noise; F comes from the normalised 8-point algorithm (H from the
normalised DLT for the homography classes); the ratios of ``sfmcal.motion.motion_ratios`` are
measured in normalised image coordinates. Prints a markdown table of quantiles.

    python -m pipeline.experiments.motion_thresholds --trials 200 --noise 0.5 1.0
"""

from __future__ import annotations

import argparse

import numpy as np

from sfmcal.epipolar import homography_dlt, normalized_eight_point
from sfmcal.motion import CLASSES, ESTIMATED_TOLERANCES, classify_motion, motion_ratios
from pipeline.experiments.motion_pairs import camera_pair

IMAGE_SIZE = (1024, 768)
K = np.array([[900.0, 0.0, 530.0], [0.0, 880.0, 371.0], [0.0, 0.0, 1.0]])


def measure(trials: int, noise: float, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for cls in CLASSES:
        ratios, labels = [], []
        for _ in range(trials):
            pair = camera_pair(rng, cls, K)
            xa, xb = pair.project(noise, rng)
            if cls in ("no motion", "unifocal"):
                M = homography_dlt(xa, xb)
                r = motion_ratios(H=M, image_size=IMAGE_SIZE)
                labels.append(classify_motion(H=M, image_size=IMAGE_SIZE, tolerances=ESTIMATED_TOLERANCES))
            else:
                M = normalized_eight_point(xa, xb)
                r = motion_ratios(F=M, image_size=IMAGE_SIZE)
                labels.append(classify_motion(F=M, image_size=IMAGE_SIZE, tolerances=ESTIMATED_TOLERANCES))
            ratios.append(r)
        keys = ratios[0].keys()
        out[cls] = {k: np.array([r[k] for r in ratios]) for k in keys}
        out[cls]["accuracy"] = float(np.mean(np.array(labels) == cls))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.5, 1.0])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    for noise in args.noise:
        res = measure(args.trials, noise, args.seed)
        print(f"\n### uniform noise +-{noise} px, {args.trials} pairs per class, 200 points, 1024x768\n")
        print("| class | ratio | min | 5 % | median | 95 % | max | accuracy with ESTIMATED_TOLERANCES |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for cls, d in res.items():
            for k, v in d.items():
                if k == "accuracy":
                    continue
                q = np.quantile(v, [0.05, 0.5, 0.95])
                print(f"| {cls} | {k} | {v.min():.2e} | {q[0]:.2e} | {q[1]:.2e} | {q[2]:.2e} | {v.max():.2e} | {d['accuracy']:.3f} |")


if __name__ == "__main__":
    main()
