"""Timing of the manifold grids and the calibrator (issues 2 and 3; the seed's §7.3 and §8.3 figures beside).

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 taskset -c 0 python -m pipeline.experiments.bench_manifolds

Reports the best and the median of ``--repeat`` runs of wall time and of the process's CPU time
(``time.process_time``: the fair "one core" figure on a shared machine). "grid" is the evaluation of
a 50x50 modulus-constraint grid on a manifold already built for its camera pair; "build" is
building that manifold (F from the cameras, its split, the kappa conditioning table of App. C.3);
"public call" is ``sfmcal.modulus_manifold`` on fresh cameras (build + grid).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import sfmcal
from sfmcal.manifolds import KruppaManifold, ModulusManifold, cell_centres
from sfmcal.synthetic import random_scene


def _time(fn, repeat):
    wall, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(wall) * 1e3, statistics.median(wall) * 1e3, min(cpu) * 1e3, statistics.median(cpu) * 1e3


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="time the manifold grids")
    ap.add_argument("--repeat", type=int, default=50)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    scene = random_scene(rng, 3, lens="wide")
    P = scene.cameras
    man = ModulusManifold(P[0], P[1])
    k, t = cell_centres(50)[:, None], cell_centres(50, 0, np.pi)[None, :]
    rows = [("modulus 50x50 grid (built manifold)", _time(lambda: man(k, t), args.repeat), "0.315 s (800 MHz PIII), 1.258 s (Sun Ultra Sparc)"),
            ("modulus manifold build (F, split, conditioning)", _time(lambda: ModulusManifold(P[0], P[1]), args.repeat), "-")]
    counter = [0]

    def public_call():
        counter[0] += 1
        Pj = P[2] * (1.0 + 1e-9 * counter[0])  # fresh cameras: defeats the cache
        sfmcal.modulus_manifold(P[0], Pj, k, t)

    rows.append(("sfmcal.modulus_manifold 50x50, fresh cameras", _time(public_call, args.repeat), "-"))
    from sfmcal.linalg import fundamental_from_cameras
    km = KruppaManifold(fundamental_from_cameras(P[0], P[1]), K0=scene.K)
    kk, tt, gg = cell_centres(30)[:, None, None], cell_centres(30, 0, np.pi)[None, :, None], np.linspace(0.02, 3.5, 30)[None, None, :]
    rows.append(("Kruppa 30x30x30 grid (built manifold)", _time(lambda: km(kk, tt, gg), max(5, args.repeat // 5)), "(not timed in the seed)"))
    # issue 3: one SURFIT triple on real modulus-constraint grids, and a whole 5-view calibrate_tracks
    from sfmcal.calibrate import calibrate_tracks
    from sfmcal.intersect.surfit import mutual_intersections
    from sfmcal.projective import projective_reconstruction
    sc5 = random_scene(np.random.default_rng(1), 5, lens="wide", noise=1.0)
    rec = projective_reconstruction(sc5.tracks)
    from sfmcal import calibrate as C
    prob = C._prepare(rec.cameras, sc5.image_size)
    region = C.feasible_region(rec.cameras, rec.points)
    grids = [C._grid(m, 50, region) for m in prob.manifolds[:3]]
    rows.append(("SURFIT one triple, 50x50 modulus grids of a 1-px scene", _time(lambda: mutual_intersections(*grids), args.repeat),
                 "0.25-0.75 s per RANSAC iteration (Sun Ultra Sparc)"))
    rows.append(("calibrate_tracks, 5 views x 100 points, 1 px (SURFIT, no metric BA)",
                 _time(lambda: calibrate_tracks(sc5.tracks, sc5.image_size, bundle_adjust=False), max(3, args.repeat // 10)),
                 "30 s - 2 min projective search + 5-15 s (4 views)"))
    rows.append(("calibrate_tracks, same, with the metric BA",
                 _time(lambda: calibrate_tracks(sc5.tracks, sc5.image_size), max(3, args.repeat // 10)), "-"))
    print("| what | wall best ms | wall median ms | CPU best ms | CPU median ms | seed |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, (best, med, cbest, cmed), seed in rows:
        print(f"| {name} | {best:.2f} | {med:.2f} | {cbest:.2f} | {cmed:.2f} | {seed} |")


if __name__ == "__main__":
    main()
