"""Does ``K_std`` mean what it says? Its coverage on synthetic scenes where the truth is known.

``python -m pipeline.experiments.kstd_coverage [--trials N] [--seed S] [-o DIR]``

Each trial draws a scene, adjusts it with the pipeline's metric bundle adjustment
(:func:`sfmcal.metric.metric_bundle`: Huber loss, outliers removed, skew held) started from a K
off the truth by 1 % in fx, 0.5 % in fy and (2, -1.5) px in the principal point, computes ``K_std`` as the pipeline does
(:func:`pipeline.uncertainty.k_covariance`: σ² (JᵀJ)⁻¹, σ from the residuals) and records
z = (K_est − K_true) / σ for fx, fy, cx, cy. If the covariance is right, |z| <= 2 in 95.4 % of
trials and z has unit standard deviation. Two families of scenes:

- ``general``: the seed's §7.1 scenes (:func:`sfmcal.synthetic.random_scene`: two perpendicular
  squares, 8 views in general motion, 200 points, 1000×1000 px, medium lens, zero skew);
- ``near-critical``: a turntable (:func:`sfmcal.synthetic.turntable_scene`, 8 views over 300°,
  640×480 px, f about 800 px, principal point within 20 px of the middle) whose cameras are each turned by a random rotation of ``WOBBLE_DEG`` about their centre, so the
  rotation axes are nearly parallel but not exactly (the full K is then weakly determined, not
  undetermined).

Noise: uniform ±d px per coordinate (σ = d/√3), d = 0.5 and 1.0. The bundle adjustment is started
near the truth, so what is measured is the covariance at the optimum, not whether the
self-calibration reaches that optimum (docs/BENCHMARKS.md §K_std says so too). Writes
``DIR/kstd_coverage.csv`` (one row per trial) and prints the summary table as Markdown.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

from pipeline.errors import user_message
from pipeline.uncertainty import k_covariance
from sfmcal.metric import metric_bundle
from sfmcal.stratified import rotation_axis_spread
from sfmcal.synthetic import random_K, random_scene, turntable_scene

#: how far each near-critical camera is turned off the turntable (degrees, random axis)
WOBBLE_DEG = 3.0
KEYS = ("fx", "fy", "cx", "cy")


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis_angle).as_matrix()


def near_critical_scene(rng: np.random.Generator, K: np.ndarray, noise: float, n_views: int = 8,
                        n_points: int = 200, wobble_deg: float = WOBBLE_DEG, image_size=(640, 480)):
    """(K, R, t, points, tracks (n, m, 2)) of a turntable whose cameras are turned by wobble_deg
    about random axes through their centres; points outside an image or behind a camera are NaN."""
    sc = turntable_scene(rng, n_views, K, noise=0.0, image_size=image_size, n_points=n_points)
    C = sc.centers
    R = np.array([_rotation(np.radians(wobble_deg) * v / np.linalg.norm(v)) @ Ri
                  for v, Ri in zip(rng.normal(size=(n_views, 3)), sc.R)])
    t = -np.einsum("nij,nj->ni", R, C)
    Xc = np.einsum("nij,mj->nmi", R, sc.points) + t[:, None, :]
    x = np.einsum("ij,nmj->nmi", K, Xc)
    xy = x[..., :2] / x[..., 2:3]
    xy = xy + rng.uniform(-noise, noise, xy.shape)
    w, h = image_size
    bad = (Xc[..., 2] <= 0) | (xy[..., 0] < 0) | (xy[..., 1] < 0) | (xy[..., 0] > w - 1) | (xy[..., 1] > h - 1)
    xy[bad] = np.nan
    return K, R, t, sc.points, xy


def general_scene(rng: np.random.Generator, K: np.ndarray, noise: float, n_views: int = 8, n_points: int = 200):
    sc = random_scene(rng, n_views, noise=noise, n_points=n_points, K=K, image_size=(1000, 1000))
    return sc.K, sc.R, sc.t, sc.points, sc.tracks


def one_trial(kind: str, noise: float, seed: int) -> dict:
    """One scene, one adjustment: the row of the CSV (K_est, σ, z per key; σ px; converged)."""
    rng = np.random.default_rng(seed)
    K = random_K(rng, (1000, 1000), "medium")
    K[0, 1] = 0.0
    if kind == "near-critical":  # a templeRing-like camera (640x480, f about 800 px)
        u = rng.uniform(-1, 1, 4)
        fx = 800.0 * (1 + 0.1 * u[0])
        K = np.array([[fx, 0.0, 320 + 20 * u[2]], [0.0, fx * (1 + 0.02 * u[1]), 240 + 15 * u[3]], [0, 0, 1]])
        K, R, t, X, xy = near_critical_scene(rng, K, noise)
    else:
        K, R, t, X, xy = general_scene(rng, K, noise)
    K_start = K.copy()
    K_start[0, 0] *= 1.01
    K_start[1, 1] *= 0.995
    K_start[:2, 2] += [2.0, -1.5]
    cameras = K_start @ np.concatenate([R, t[:, :, None]], axis=2)
    ba, _ = metric_bundle(K_start, cameras, xy)
    names, cov, sigma, dof = k_covariance(ba, xy)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    est = np.array([ba.K[0, 0], ba.K[1, 1], ba.K[0, 2], ba.K[1, 2]]) / ba.K[2, 2]
    true = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    row = {"kind": kind, "noise": noise, "seed": seed, "sigma_px": sigma, "sigma_px_true": noise / np.sqrt(3),
           "converged": bool(ba.converged), "dof": dof, "axis_spread_2": float(rotation_axis_spread(R)[1])}
    for k, key in enumerate(KEYS):
        row[f"{key}_true"], row[f"{key}_est"], row[f"{key}_std"] = true[k], est[k], sd[k]
        row[f"{key}_z"] = (est[k] - true[k]) / sd[k] if sd[k] > 0 else np.nan
    return row


def summary(rows: list[dict]) -> str:
    """Markdown: per (kind, noise) the median second singular value of the rotation axes, the trials, the
    coverage of |z| <= 2 per key, the std of z per key, the median σ per key, the median of
    (σ(cx) + σ(cy)) / (σ(fx) + σ(fy)), the median σ px estimated / true."""
    out = ["| scenes | axis spread (2nd s.v., median) | noise ±px | trials | within 2σ: fx / fy / cx / cy "
           "| std of z: fx / fy / cx / cy | median σ px: fx / fy / cx / cy | σ(c)/σ(f) (median) | σ estimated / true |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    groups = sorted({(r["kind"], r["noise"]) for r in rows})
    for kind, noise in groups:
        g = [r for r in rows if r["kind"] == kind and r["noise"] == noise and np.isfinite(r["fx_z"])]
        z = np.array([[r[f"{k}_z"] for k in KEYS] for r in g])
        cov = np.mean(np.abs(z) <= 2, axis=0)
        sf = np.array([0.5 * (r["fx_std"] + r["fy_std"]) for r in g])
        scc = np.array([0.5 * (r["cx_std"] + r["cy_std"]) for r in g])
        ratio = np.median(scc / sf)
        sig = np.median([r["sigma_px"] / r["sigma_px_true"] for r in g])
        spread = np.median([r["axis_spread_2"] for r in g])
        out.append(f"| {kind} | {spread:.3f} | {noise:g} | {len(g)} | " + " / ".join(f"{100 * c:.1f} %" for c in cov)
                   + " | " + " / ".join(f"{s:.2f}" for s in z.std(axis=0)) + " | "
                   + " / ".join(f"{np.median([r[f'{k}_std'] for r in g]):.3g}" for k in KEYS)
                   + f" | {ratio:.2f} | {sig:.3f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipeline.experiments.kstd_coverage", description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=200, help="trials per family and noise level [200]")
    ap.add_argument("--seed", type=int, default=0, help="base seed [0]")
    ap.add_argument("-o", "--output", default="docs/experiments", help="folder for kstd_coverage.csv")
    args = ap.parse_args(argv)
    rows = []
    t0 = time.perf_counter()
    for kind in ("general", "near-critical"):
        for noise in (0.5, 1.0):
            for k in range(args.trials):
                try:
                    rows.append(one_trial(kind, noise, args.seed + k))
                except Exception as err:  # a scene the generator cannot make, a BA that fails: counted
                    print(f"{kind} noise {noise} seed {args.seed + k}: {type(err).__name__}: {user_message(err)}")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "kstd_coverage.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows([{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()} for r in rows])
    print(summary(rows))
    print(f"\n{len(rows)} trials in {time.perf_counter() - t0:.0f} s; rows in {out / 'kstd_coverage.csv'}")


if __name__ == "__main__":
    main()
