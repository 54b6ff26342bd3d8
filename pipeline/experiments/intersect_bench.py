"""Timing and success-rate benchmark of the intersection algorithms on synthetic manifolds.

Run ``python -m pipeline.experiments.intersect_bench`` (``--quick`` for fewer repetitions). Prints one line
per case: wall-clock and CPU seconds (min and median over repetitions) and, where the
algorithm is stochastic, how many seeds recovered the known point. Figures are recorded in
docs/bench/intersect.md.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import time

import numpy as np

from sfmcal.errors import CalibrationError
from sfmcal.intersect.mcmc import mcmc_intersect
from sfmcal.intersect.surfit import mutual_intersections
from sfmcal.intersect.voting import vote_detailed as vote


def _plane_grid(q, rng, n=50):
    B = np.linalg.qr(rng.normal(size=(3, 3)))[0][:, :2] * 3
    u0 = rng.uniform(0.2, 0.8, 2)
    u = np.linspace(0, 1, n)
    U, V = np.meshgrid(u, u, indexing="ij")
    return q + (U - u0[0])[..., None] * B[:, 0] + (V - u0[1])[..., None] * B[:, 1]


def _sphere_grids(P1, P2, rng, n=50):
    mid, a = (P1 + P2) / 2, (P2 - P1) / np.linalg.norm(P2 - P1)
    u = np.linspace(0, np.pi, n)[:, None]
    v = (np.arange(n) / n * 2 * np.pi)[None, :]
    unit = np.stack(np.broadcast_arrays(np.sin(u) * np.cos(v), np.sin(u) * np.sin(v), np.cos(u)), axis=-1)
    out = []
    for _ in range(3):
        w = rng.normal(size=3)
        w -= (w @ a) * a
        c = mid + w / np.linalg.norm(w) * rng.uniform(0.5, 1.5)
        out.append(c + np.linalg.norm(c - P1) * unit)
    return out


def _bent(q, k, d, rng, curv=1.0):
    B, u0, w = rng.normal(size=(k, d)) * 3, rng.uniform(0.3, 0.7, d), rng.normal(size=k)
    return lambda p: q + (p - u0) @ B.T + curv * ((p - u0) ** 2).sum(axis=1)[:, None] * w


def _calibrator_triples(seed: int, n_views: int = 5, grid_size: int = 50, n_triples: int = 10):
    """The grid triples the calibrator's MCMC intersects (``calibrate._intersect``, method "mcmc"):
    the modulus manifolds of a noiseless §7.1 scene on grid_size² grids with the quasi-affine
    feasible region's holes (NaN), as ``calibrate_cameras`` builds them. -> list of 3-lists of
    (grid_size, grid_size, 3) grids (at most n_triples)."""
    from sfmcal.calibrate import _grid, _prepare, _validate_cameras, feasible_region
    from sfmcal.projective import projective_reconstruction
    from sfmcal.synthetic import random_scene

    sc = random_scene(np.random.default_rng(seed), n_views, lens="wide")
    rec = projective_reconstruction(sc.tracks, rng=np.random.default_rng(0))
    cameras = _validate_cameras(rec.cameras)
    problem = _prepare(cameras, sc.image_size)
    half = feasible_region(cameras, rec.points)
    grids = [_grid(m, grid_size, half) for m in problem.manifolds]
    triples = list(itertools.combinations(range(len(grids)), 3))[:n_triples]
    return [[grids[i] for i in t] for t in triples]


def _time(fn, reps):
    wall, cpu, out = [], [], None
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return np.array(wall), np.array(cpu), out


def _line(name, wall, cpu, extra=""):
    print(
        f"{name:48s} wall min {wall.min() * 1e3:8.1f} ms  med {np.median(wall) * 1e3:8.1f} ms | "
        f"cpu min {cpu.min() * 1e3:8.1f} ms  med {np.median(cpu) * 1e3:8.1f} ms {extra}"
    )


def _timed_trials(trials) -> tuple[np.ndarray, np.ndarray, int]:
    """Wall-clock and CPU seconds (n,) of each trial and how many succeeded. trials: zero-argument
    callables returning whether they found the point (a CalibrationError counts as a failure);
    whatever a trial needs is made before it is called, outside its time."""
    walls, cpus, ok = [], [], 0
    for trial in trials:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            ok += trial()
        except CalibrationError:
            pass
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return np.array(walls), np.array(cpus), ok


def _bench_surfit(reps: int, q: np.ndarray, P1: np.ndarray, P2: np.ndarray) -> tuple[list, list]:
    """SURFIT (seed §5.1) on three planes through q and three spheres through P1 and P2 (50x50
    grids); returns the grids (planes, spheres) for the MCMC rows."""
    rng = np.random.default_rng(0)
    planes = [_plane_grid(q, rng) for _ in range(3)]
    w, c, res = _time(lambda: mutual_intersections(*planes), reps)
    _line("SURFIT 3 planes 50x50", w, c, f"points={len(res)} err={np.abs(res.points - q).max():.1e}")
    spheres = _sphere_grids(P1, P2, np.random.default_rng(5))
    w, c, res = _time(lambda: mutual_intersections(*spheres, wrap=(False, True)), reps)
    _line("SURFIT 3 spheres 50x50 (wrapped)", w, c, f"points={len(res)}")
    return planes, spheres


def _bench_mcmc_synthetic(seeds: int, planes: list, spheres: list, truths: tuple) -> None:
    """MCMC (seed §5.3) on the planes and spheres, mu = 1 and 8, one run per seed."""
    for name, grids, wrap, truth in (
        ("planes", planes, None, truths[0]),
        ("spheres", spheres, (False, True), truths[1]),
    ):
        for mu in (1.0, 8.0):
            def trial(s, grids=grids, wrap=wrap, truth=truth, mu=mu):
                r = mcmc_intersect(grids, np.random.default_rng(s), mu=mu, wrap=wrap, max_restarts=0)
                return min(np.linalg.norm(r.point - t) for t in truth) < 0.03

            walls, cpus, ok = _timed_trials(functools.partial(trial, s) for s in range(seeds))
            _line(f"MCMC {name} 200 chains x 500 steps (mu={mu:g})", walls, cpus,
                  f"one run found the point: {ok}/{seeds}")


def _bench_mcmc_calibrator(n_scenes: int) -> None:
    """The calibrator's configuration: its own grids (holes included) and its call, mu = 8 and the
    default 200 x 500 chains; one run per call (max_restarts=0), so each time is 100 000 iterations."""
    def trial(triple, s):
        return mcmc_intersect(triple, np.random.default_rng(s), mu=8.0, max_restarts=0).n_iterations == 100_000

    trials = (functools.partial(trial, triple, s) for scene in range(n_scenes)
              for s, triple in enumerate(_calibrator_triples(300 + scene)))
    walls, cpus, ok = _timed_trials(trials)
    _line("MCMC calibrator grids 50x50 200x500 (mu=8)", walls, cpus, f"one run found a point: {ok}/{len(walls)}")


def _bench_mcmc_kruppa(seeds: int) -> None:
    """The Kruppa case: three bent 3-manifolds in R^5 on 16^3 grids, mu = 11."""
    rng = np.random.default_rng(1)
    q5 = rng.normal(size=5) * 0.3
    u = np.linspace(0, 1, 16)
    U = np.stack(np.meshgrid(u, u, u, indexing="ij"), axis=-1).reshape(-1, 3)
    g5 = [_bent(q5, 5, 3, rng, curv=0.3)(U).reshape(16, 16, 16, 5) / 3 for _ in range(3)]
    q5 = q5 / 3

    def trial(s):
        return np.abs(mcmc_intersect(g5, np.random.default_rng(s), mu=11.0, max_restarts=0).point - q5).max() < 0.01

    walls, cpus, ok = _timed_trials(functools.partial(trial, s) for s in range(seeds))
    _line("MCMC Kruppa R^5 16^3 200x500 (mu=11)", walls, cpus, f"found: {ok}/{seeds}")


def _bench_voting(seeds: int) -> None:
    """Voting (seed §5.2) on bent manifolds: 4 + 1 outlier in R^3, 3 in R^5."""
    for k, d, outlier in ((3, 2, True), (5, 3, False)):
        evals = []

        def trials(k=k, d=d, outlier=outlier):
            for s in range(seeds):
                rng = np.random.default_rng(100 + s)
                qq = rng.normal(size=k) * 0.3
                fs = [_bent(qq, k, d, rng) for _ in range(4 if outlier else 3)]
                if outlier:
                    fs.append(_bent(qq + np.array([0.9, -0.8, 0.7, 0.5, 0.5])[:k], k, d, rng))
                yield functools.partial(_vote_trial, fs, d, k, qq, s, evals)

        walls, cpus, ok = _timed_trials(trials())
        name = f"voting R^{k} bent {'4+1 outlier' if outlier else '3'} manifolds"
        _line(name, walls, cpus, f"converged (1e-6): {ok}/{seeds}, median evals {int(np.median(evals)) if evals else 0}")


def _vote_trial(fs: list, d: int, k: int, q: np.ndarray, s: int, evals: list) -> bool:
    """One vote in the box [-2, 2]^k; its evaluations appended to ``evals``; whether it met q."""
    r = vote(fs, d, (-2 * np.ones(k), 2 * np.ones(k)), np.random.default_rng(s))
    ok = np.abs(r.point - q).max() < 1e-6
    evals.append(r.n_evaluations)
    return ok


def main(argv=None) -> None:
    """Print the benchmark's lines (``--quick``: 5 repetitions and 4 seeds instead of 20 and 10)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args(argv)
    reps = 5 if args.quick else 20
    seeds = 4 if args.quick else 10
    q = np.array([0.3, -0.2, 0.1])
    P1, P2 = np.array([0.2, 0.1, -0.3]), np.array([-0.4, 0.5, 0.2])
    planes, spheres = _bench_surfit(reps, q, P1, P2)
    _bench_mcmc_synthetic(seeds, planes, spheres, ([q], [P1, P2]))
    _bench_mcmc_calibrator(2 if args.quick else 4)
    _bench_mcmc_kruppa(seeds)
    _bench_voting(seeds)


if __name__ == "__main__":
    main()
