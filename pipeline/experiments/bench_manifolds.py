"""Timing of the manifold grids (issue 2's benchmark; the seed's §7.3 and §8.3 figures beside).

    OMP_NUM_THREADS=1 taskset -c 0 python -m pipeline.experiments.bench_manifolds

Reports the best and the median of ``--repeat`` runs (seconds -> ms). "grid" is the evaluation of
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
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return min(out) * 1e3, statistics.median(out) * 1e3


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
    print("| what | best ms | median ms | seed |")
    print("| --- | --- | --- | --- |")
    for name, (best, med), seed in rows:
        print(f"| {name} | {best:.2f} | {med:.2f} | {seed} |")


if __name__ == "__main__":
    main()
