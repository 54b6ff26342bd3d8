"""The seed paper's synthetic experiments (Manning & Dyer 2003, §7-8, Tables 3-4) on our own generator.

(The module is named after the paper; the CLI command keeps its name, ``sfmcal experiment seed``.)

``sfmcal experiment seed --trials N --figures 16,18,20,summary -o docs/experiments`` runs, for each
figure, the data sets of the seed's signature (Table 3 / Table 4: views, noise, grid, object
width, lens) with ``ntrials = N`` on :func:`sfmcal.synthetic.random_scene`, writes one CSV per
figure (one row per trial and method) and a PNG in the style of the seed's figure.

Every trial is seeded from ``(--seed, data set, trial)`` (:func:`trial_seed`): a data set is the
part of a signature that makes the scene (views, noise, lens, object width, points), so two
figures that share a data set (Fig. 18 and Fig. 19, the summary's 1-px SURFIT and voting/MCMC
rows) run the *same* scenes, and a rerun gives the same numbers. Trials that raise
:class:`~sfmcal.errors.CalibrationError` (or DegenerateError) are kept as ``status=failed``;
any other exception as ``status=error`` with its message; nothing is dropped.

Error measure (seed §7.1): ``err(K, K') = ||K/||K||_F - K'/||K'||_F||_F``.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
import os
import time
import zlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline.errors import user_message
from sfmcal.linalg import frobenius_error  # the seed's §7.1 K error (also this module's name for it)

#: every column of a figure's CSV, in order
COLUMNS = (
    "figure", "dataset", "trial", "seed", "noise", "n_views", "lens", "object_width", "n_points",
    "n_kappa", "n_theta", "method", "status", "message", "error_K", "error_K_self_calibration",
    "n_candidates", "n_intersections", "n_plausible", "best_candidate_error", "seconds",
    "t_scene", "t_projective", "t_manifolds", "t_grids", "t_intersection", "t_goodness",
    "t_refinement", "t_metric", "t_bundle_adjustment", "n_triples", "mcmc_iterations", "ransac_iterations",
)
ALL_FIGURES = ("summary", "points", "16", "17", "18", "19", "20", "21", "25", "26", "27", "28", "29", "30")
#: figures of the seed we do not regenerate, and why (none left)
NOT_RUN: dict = {}


def mcmc_method(iterations: int, ransac: int) -> str:
    """The method name of MCMC with the seed's Table 4 parameters: ``mcmc/it=<mcmc iterations per
    RANSAC iteration>/r=<RANSAC iterations>``, one search per RANSAC iteration (no reruns)."""
    return f"mcmc/it={int(iterations)}/r={int(ransac)}"


def parse_method(method: str) -> tuple[str, dict]:
    """``"mcmc/it=5000/r=30"`` -> ``("mcmc", {"mcmc_iterations": 5000, "ransac_iterations": 30,
    "mcmc_restarts": 0})``; ``"surfit/raw"`` -> ``("surfit", {"refine": False})`` (the seed's own
    estimate: the triple's grid intersection point, no Eq. 21 polish); a plain name -> (name, {})."""
    base, *opts = method.split("/")
    if not opts:
        return base, {}
    if opts == ["raw"]:
        return base, {"refine": False}
    names = {"it": "mcmc_iterations", "r": "ransac_iterations"}
    kw = {"mcmc_restarts": 0}
    for o in opts:
        k, _, v = o.partition("=")
        if k not in names or not v.isdigit():
            raise ValueError(f"bad method option {o!r} in {method!r}")
        kw[names[k]] = int(v)
    return base, kw


@dataclass(frozen=True)
class DataSet:
    """One signature of Table 3/4: the scene part (views, noise, lens, width, points) and the
    grid; ``noise`` is a float (fixed radius) or a (lo, hi) range drawn per trial (§7.1)."""

    n_views: int
    noise: float | tuple
    lens: str = "wide"
    object_width: float = 170.0
    n_kappa: int = 50
    n_theta: int = 50
    n_points: int = 100
    kind: str = "calibrate"  # or "intersections" (Figs. 20-21)

    @property
    def key(self) -> str:
        """The scene-making part of the signature (same key = same scenes)."""
        noise = f"{self.noise[0]:g}-{self.noise[1]:g}" if isinstance(self.noise, tuple) else f"{self.noise:g}"
        k = f"v{self.n_views}_n{noise}_{self.lens}_w{self.object_width:g}_p{self.n_points}"
        if self.kind == "intersections":
            k += f"_g{self.n_kappa}x{self.n_theta}"
        return k


@dataclass(frozen=True)
class Series:
    """A line/histogram of a figure: a data set, the methods run on it, a label, and an
    optional cap on the number of trials (slow methods)."""

    label: str
    dataset: DataSet
    methods: tuple = ("surfit",)
    max_trials: int | None = None


def kruppa_available() -> bool:
    """Whether the direct (Kruppa) methods can be imported (``sfmcal.kruppa_direct``)."""
    try:
        import sfmcal.kruppa_direct  # noqa: F401
    except ImportError:
        return False
    return True


#: the point counts of the ``points`` sweep, and its noise: the radius at which the seed's Fig. 18
#: (5 views, wide lens) crosses 1e-3 ("almost 2.4 pixels", §7.2)
POINTS_SWEEP = (50, 100, 150, 200, 300)
POINTS_SWEEP_NOISE = 2.4


def figure_series(figure: str, slow_trials: int | None = None, n_points: int | None = None) -> list[Series]:
    """The data sets of a figure (Tables 3-4 with our generator); ``slow_trials`` caps voting
    (~1-2 s a trial since its noise floor) and Kruppa-voting (100-200 s a trial) in the summary,
    and Kruppa-MCMC at 5x that (~8 s a trial). ``n_points`` (default: the DataSet default, 100)
    sets the feature points per scene of every figure but ``points``, whose series *are* point
    counts (:data:`POINTS_SWEEP`, 5 views, wide lens, noise :data:`POINTS_SWEEP_NOISE`): the seed
    does not give its point count, and the sweep measures which count makes our self-calibration
    cross 1e-3 where the seed's Fig. 18 does."""
    if figure == "points":  # ours, and the seed's own estimate (no polish) on the same scenes
        return [Series(f"{p} points", DataSet(5, POINTS_SWEEP_NOISE, n_points=p), ("surfit", "surfit/raw"))
                for p in POINTS_SWEEP]
    series = _figure_series(figure, slow_trials)
    if n_points is not None:
        series = [replace(s, dataset=replace(s.dataset, n_points=int(n_points))) for s in series]
    return series


def _figure_series(figure: str, slow_trials: int | None) -> list[Series]:
    W4 = DataSet(4, (0.0, 4.0))
    if figure == "summary":
        out = []
        for noise in (0.0, 1.0, 2.0, 3.0):
            out.append(Series(f"SURFIT, modulus-LM, {noise:g} px", DataSet(5, noise), ("surfit", "modulus-lm")))
        out.append(Series("MCMC, 1 px", DataSet(5, 1.0), ("mcmc",)))
        out.append(Series("voting, 1 px", DataSet(5, 1.0), ("voting",), slow_trials))
        if kruppa_available():
            out.append(Series("Kruppa-MCMC, 0 px", DataSet(5, 0.0), ("kruppa-mcmc",),
                              None if slow_trials is None else 5 * slow_trials))
            out.append(Series("Kruppa-voting, 0 px", DataSet(5, 0.0), ("kruppa-voting",), slow_trials))
        return out
    if figure == "16":
        return [Series("4 views, wide lens, width 170", DataSet(4, 2.0))]
    if figure == "17":
        return [Series("4 views, wide lens, width 170", DataSet(4, (0.0, 2.0))),
                Series("4 views, medium lens, width 240", DataSet(4, (0.0, 2.0), "medium", 240.0)),
                Series("5 views, wide lens, width 170", DataSet(5, (0.0, 2.0)))]
    if figure == "18":
        return [Series("4 views, wide lens, width 170", W4),
                Series("4 views, medium lens, width 240", DataSet(4, (0.0, 4.0), "medium", 240.0)),
                Series("5 views, wide lens, width 170", DataSet(5, (0.0, 4.0)))]
    if figure == "19":
        return [Series("4 views, wide lens, width 170", W4)]
    if figure == "20":
        return [Series("300 ka x 100 th", DataSet(3, 0.0, "medium", n_kappa=300, n_theta=100, kind="intersections"))]
    if figure == "21":
        return [Series(f"{a} ka x {b} th", DataSet(3, 0.0, "medium", n_kappa=a, n_theta=b, kind="intersections"))
                for a, b in ((300, 100), (20, 100), (100, 10))]
    # Table 4: MCMC with 100000 iterations per RANSAC iteration, 50 or 100 RANSAC iterations
    if figure == "25":
        return [Series(f"{v} views", DataSet(v, (0.0, 4.0)), (mcmc_method(100_000, 50),)) for v in (3, 4, 5, 6)]
    if figure == "26":
        return [Series("4 views", W4, (mcmc_method(100_000, 50), "surfit"))]
    if figure == "27":
        return [Series("3 views, noiseless", DataSet(3, 0.0), (mcmc_method(100_000, 100),))]
    if figure == "28":
        return [Series("4 views, noiseless", DataSet(4, 0.0), (mcmc_method(100_000, 100),))]
    if figure == "29":  # MCMC iterations per RANSAC iteration, 30 RANSAC iterations; the same scenes
        return [Series(f"{n} MCMC iterations", DataSet(4, 0.0), (mcmc_method(n, 30),))
                for n in (5_000, 10_000, 50_000, 100_000, 200_000)]
    if figure == "30":  # RANSAC iterations, 100000 MCMC iterations each; the same scenes as Fig. 29
        return [Series(f"{r} RANSAC iterations", DataSet(4, 0.0), (mcmc_method(100_000, r),))
                for r in (5, 10, 30, 50, 100)]
    raise ValueError(f"unknown figure {figure!r}")


def trial_seed(seed: int, dataset: DataSet, trial: int) -> np.random.SeedSequence:
    """The SeedSequence of one trial: from (--seed, the data set's key, trial index)."""
    return np.random.SeedSequence([int(seed), zlib.crc32(dataset.key.encode()), int(trial)])


# ------------------------------------------------------------------------------------ trials
def _base_row(dataset: DataSet, trial: int, seed: int, noise: float) -> dict:
    return {"dataset": dataset.key, "trial": trial, "seed": seed, "noise": noise, "n_views": dataset.n_views,
            "lens": dataset.lens, "object_width": dataset.object_width, "n_points": dataset.n_points,
            "n_kappa": dataset.n_kappa, "n_theta": dataset.n_theta}


def _calibrate_row(scene, method: str, seed: int, grid: int, lens: str = "wide") -> dict:
    from sfmcal.calibrate import calibrate_tracks
    from sfmcal.errors import CalibrationError, DegenerateError
    from sfmcal.synthetic import LENS_WIDTH_FACTOR

    row = {"method": method}
    base, options = parse_method(method)
    row["mcmc_iterations"] = options.get("mcmc_iterations", "")
    row["ransac_iterations"] = row["n_triples"] = options.get("ransac_iterations", "")
    t0 = time.perf_counter()
    try:
        # the metric BA is measured on SURFIT (and the slow methods); modulus-LM is reported
        # from its self-calibration alone (its BA would start from the same basin)
        ba = base != "modulus-lm"
        # the seed's lenses (f = 0.2 w "wide": a 136 degree field) lie outside the basin of the
        # default bootstrap guess; the lens class's nominal focal length is the guess (not K)
        r = calibrate_tracks(scene.tracks, scene.image_size, method=base, seed=seed, bundle_adjust=ba, refine_skew=True,
                             bootstrap_focal=LENS_WIDTH_FACTOR[lens] * scene.image_size[0],
                             grid_size=grid, **options)
    except (CalibrationError, DegenerateError) as e:
        row.update(status="failed", message=" ".join(user_message(e).split())[:200], seconds=time.perf_counter() - t0)
        return row
    except Exception as e:  # a bug elsewhere: recorded, not hidden
        row.update(status="error", message=f"{type(e).__name__}: {' '.join(user_message(e).split())}"[:200],
                   seconds=time.perf_counter() - t0)
        return row
    row["seconds"] = time.perf_counter() - t0
    row["status"] = "ok"
    row["error_K"] = frobenius_error(scene.K, r.K) if ba else float("nan")
    row["error_K_self_calibration"] = frobenius_error(scene.K, r.K_self_calibration)
    row["n_candidates"] = len(r.candidates)
    for k, v in r.timings.items():
        row[f"t_{k}"] = v
    n3 = math.comb(len(r.pairs), 3)
    row["n_triples"] = options.get("ransac_iterations", min(n3, 10) if base == "mcmc" else n3)
    return row


def _intersections_row(scene, dataset: DataSet, rng: np.random.Generator) -> dict:
    """Fig. 20-21: mutual intersection points of the three manifolds of a 3-view scene."""
    from sfmcal.calibrate import SEARCH_RADIUS, _prepare, _score, feasible_region
    from sfmcal.intersect.surfit import mutual_intersections
    from sfmcal.projective import projective_reconstruction
    from sfmcal.stratified import GoodnessConfig

    row = {"method": "surfit-intersections"}
    t0 = time.perf_counter()
    try:
        rec = projective_reconstruction(scene.tracks, rng)
        problem = _prepare(rec.cameras, scene.image_size)
        half = feasible_region(rec.cameras, rec.points)
        grids = []
        for man in problem.manifolds[:3]:
            g = man.grid(dataset.n_kappa, dataset.n_theta)
            with np.errstate(invalid="ignore"):
                bad = ~(np.linalg.norm(g, axis=-1) < SEARCH_RADIUS) | ~(np.max(g @ half.T, axis=-1) < 1.0)
            g[bad] = np.nan
            grids.append(g)
        pts = mutual_intersections(*grids).points
    except Exception as e:
        row.update(status="failed", message=f"{type(e).__name__}: {' '.join(str(e).split())}"[:200],
                   seconds=time.perf_counter() - t0)
        return row
    row.update(status="ok", n_intersections=len(pts), seconds=time.perf_counter() - t0)
    if len(pts):
        cfg = GoodnessConfig()
        score, Ks = _score(problem, pts, cfg)
        row["n_plausible"] = int(np.sum(np.isfinite(score) & (score < cfg.penalty)))
        errs = [frobenius_error(scene.K, Kc) for Kc in Ks]
        errs = [e for e in errs if np.isfinite(e)]
        row["best_candidate_error"] = min(errs) if errs else float("nan")
    else:
        row["n_plausible"] = 0
    return row


def trial_scene(dataset: DataSet, trial: int, seed: int):
    """The §7.1 scene of trial ``trial`` of ``dataset`` under the base seed ``seed``
    (:func:`trial_seed`), the same for every experiment that runs that trial: returns (noise px,
    :class:`~sfmcal.synthetic.SyntheticScene`, the seed of the trial's methods). A noise range
    (lo, hi) is drawn first from the trial's Generator, which then makes the scene."""
    from sfmcal.synthetic import random_scene

    ss = trial_seed(seed, dataset, trial)
    rng = np.random.default_rng(ss)
    noise = float(rng.uniform(*dataset.noise)) if isinstance(dataset.noise, tuple) else float(dataset.noise)
    scene = random_scene(rng, dataset.n_views, lens=dataset.lens, object_width=dataset.object_width,
                         noise=noise, n_points=dataset.n_points)
    return noise, scene, int(ss.generate_state(1)[0] % (2**31))


def run_trial(task: tuple) -> list[dict]:
    """One trial: (dataset, trial, seed, methods) -> rows (one per method). Pure function of its task."""
    dataset, trial, seed, methods = task
    t0 = time.perf_counter()
    noise, scene, method_seed = trial_scene(dataset, trial, seed)
    t_scene = time.perf_counter() - t0
    base = _base_row(dataset, trial, seed, noise)
    rows = []
    for method in methods:
        if dataset.kind == "intersections":
            row = _intersections_row(scene, dataset, np.random.default_rng(method_seed))
        else:
            row = _calibrate_row(scene, method, method_seed, dataset.n_kappa, dataset.lens)
        rows.append({**base, "t_scene": t_scene, **row})
    return rows


def _init_worker():
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def plan(figures, trials: int, seed: int, slow_trials: int | None = None,
         n_points: int | None = None) -> list[tuple]:
    """The de-duplicated tasks of the figures: one per (data set, trial) with the union of methods,
    trial-major (all data sets' trial 0, then trial 1, ...)."""
    want: dict = {}
    for fig in figures:
        for s in figure_series(fig, slow_trials, n_points):
            n = trials if s.max_trials is None else min(trials, s.max_trials)
            for t in range(n):
                want.setdefault((s.dataset, t), [])
                for m in s.methods:
                    if m not in want[(s.dataset, t)]:
                        want[(s.dataset, t)].append(m)
    # trial-major order: a run cut short still has every data set at about the same count
    tasks = [(ds, t, seed, tuple(ms)) for (ds, t), ms in want.items()]
    return sorted(tasks, key=lambda task: task[1])


def run_tasks(tasks: list[tuple], workers: int = 2, progress=None, sink=None) -> list[dict]:
    """Run tasks on ``workers`` processes (spawned, one BLAS thread each); rows in task order.
    ``sink(rows)`` (optional) gets each trial's rows as soon as they are done (a partial log)."""
    results: dict = {}
    if workers <= 1:
        for k, task in enumerate(tasks):
            results[k] = run_trial(task)
            if sink:
                sink(results[k])
            if progress:
                progress(1)
    else:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker) as pool:
            it = pool.imap_unordered(_indexed_trial, list(enumerate(tasks)), chunksize=1)
            for k, rows in it:
                results[k] = rows
                if sink:
                    sink(rows)
                if progress:
                    progress(1)
    return [r for k in sorted(results) for r in results[k]]


def _indexed_trial(item):
    k, task = item
    return k, run_trial(task)


# ------------------------------------------------------------------------------------ outputs
def rows_for(figure: str, rows: list[dict], slow_trials: int | None = None,
             n_points: int | None = None) -> list[dict]:
    """The rows of a figure (its data sets and methods), tagged with the figure."""
    out = []
    for s in figure_series(figure, slow_trials, n_points):
        for r in rows:
            if r["dataset"] == s.dataset.key and (r["method"] in s.methods or s.dataset.kind == "intersections"):
                if s.max_trials is not None and r["trial"] >= s.max_trials:
                    continue
                out.append({**r, "figure": figure, "series": s.label})
    return out


def write_csv(path: Path, rows: list[dict]) -> None:
    """One CSV, the :data:`COLUMNS` plus ``series``; empty cells for missing values. Atomic."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    cols = list(COLUMNS) + ["series"]
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: _fmt(r.get(c, "")) for c in cols})
    os.replace(tmp, path)


def _fmt(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return v


def _vals(rows, key, **where):
    out = []
    for r in rows:
        if all(r.get(k) == v for k, v in where.items()):
            x = r.get(key, "")
            out.append(float(x) if x not in ("", None) else float("nan"))
    return np.array(out, float)


def failure_fraction(rows: list[dict], **where) -> float:
    """Fraction of rows (matching ``where``) whose status is not ok; NaN if none match."""
    sel = [r for r in rows if all(r.get(k) == v for k, v in where.items())]
    return float(np.mean([r["status"] != "ok" for r in sel])) if sel else float("nan")


def _median_fail_as_inf(rows, key, **where):
    """Median error over all trials, a failed trial counting as an infinitely large error."""
    e = _vals(rows, key, **where)
    if len(e) == 0:
        return float("nan")
    e = np.where(np.isfinite(e), e, np.inf)
    return float(np.median(e))


#: the two K errors every figure plots: (row key, line style)
_ERROR_KEYS = (("error_K_self_calibration", "-"), ("error_K", "--"))


def _stage(key: str) -> str:
    """The legend's name of an error key: before or after the bundle adjustment."""
    return "self-cal." if key == "error_K_self_calibration" else "after BA"


def _plot_error_histograms(ax, rows: list[dict], series: list[Series]) -> None:
    """Figs. 16, 17, 27, 28: the distribution of the K error (bins of 0.0005 up to 0.01)."""
    bins = np.linspace(0, 0.01, 21)
    for s in series:
        for m in s.methods:
            for key, ls in _ERROR_KEYS:
                e = _vals(rows, key, series=s.label, method=m)
                if len(e) == 0 or not np.any(np.isfinite(e)):
                    continue
                n = len(e)
                h, _ = np.histogram(np.clip(e[np.isfinite(e)], 0, bins[-1] - 1e-12), bins)
                ax.step(bins[:-1], h / n, where="post", ls=ls, label=f"{s.label}, {m}, {_stage(key)}")
    ax.set_xlabel("error (Frobenius); last bin: >= 0.0095; failures not shown")
    ax.set_ylabel("fraction of trials")


def _plot_summary(ax, rows: list[dict], series: list[Series]) -> None:
    """The acceptance summary: median K error (a failure = inf) per method against the noise."""
    for m in dict.fromkeys(r["method"] for r in rows):
        for key, ls in _ERROR_KEYS:
            sel = [r for r in rows if r["method"] == m]
            x = np.array([float(r["noise"]) for r in sel])
            e = np.array([float(r.get(key, np.nan)) if r.get(key, "") != "" else np.nan for r in sel])
            if not np.any(np.isfinite(e)):
                continue
            e = np.where(np.array([r["status"] == "ok" for r in sel]) & np.isfinite(e), e, np.inf)
            xs = sorted(set(x.tolist()))
            med = [np.median(e[x == v]) for v in xs]
            ax.plot(xs, med, ls=ls, marker="o", ms=4, label=f"{m}, {_stage(key)}")
    ax.axhline(1e-3, color="gray", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("noise radius (px); failed methods (median = inf) not drawn")
    ax.set_ylabel("median error (Frobenius)")


def _plot_points(ax, rows: list[dict], series: list[Series]) -> None:
    """The point-count sweep: median K error against the feature points per scene."""
    for method in dict.fromkeys(r["method"] for r in rows):
        mrows = [r for r in rows if r["method"] == method]
        for key, ls in _ERROR_KEYS:
            xs = sorted({int(r["n_points"]) for r in mrows})
            med = [_median_fail_as_inf([r for r in mrows if int(r["n_points"]) == p], key) for p in xs]
            name = "seed's estimate (grid point, no polish)" if method == "surfit/raw" else "SURFIT + Eq. 21 polish"
            ax.plot(xs, med, ls=ls, marker="o", ms=4, label=f"{name}, {_stage(key)}")
    ax.axhline(1e-3, color="gray", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("feature points per scene")
    ax.set_ylabel("median error (Frobenius)")


def _plot_noise_bins(ax, rows: list[dict], series: list[Series]) -> None:
    """Figs. 18, 25, 26: median K error (a failure = inf) in 0.5 px bins of the noise radius."""
    edges = np.arange(0, 4.01, 0.5)
    for s in series:
        for m in s.methods:
            for key, ls in _ERROR_KEYS:
                x = _vals(rows, "noise", series=s.label, method=m)
                e = _vals(rows, key, series=s.label, method=m)
                if len(e) == 0 or not np.any(np.isfinite(e)):
                    continue
                stat = [r for r in rows if r.get("series") == s.label and r.get("method") == m]
                ok = np.array([r["status"] == "ok" for r in stat])
                e = np.where(ok, e, np.inf)
                mids, med = [], []
                for lo, hi in zip(edges[:-1], edges[1:]):
                    sel = (x >= lo) & (x < hi) if hi < 4.0 else (x >= lo) & (x <= hi)
                    if np.any(sel):
                        mids.append(0.5 * (lo + hi))
                        med.append(np.median(e[sel]))
                ax.plot(mids, med, ls=ls, marker="o", ms=3, label=f"{s.label}, {m}, {_stage(key)}")
    ax.axhline(1e-3, color="gray", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("noise radius (px), 0.5 px bins")
    ax.set_ylabel("median error (Frobenius)")


def _plot_iterations(ax, rows: list[dict], series: list[Series], key_x: str) -> None:
    """Figs. 29 (``key_x`` "mcmc_iterations") and 30 ("ransac_iterations"): median K error, and
    on the right axis the failed trials and the RANSAC iterations that found a point."""
    for key, ls in _ERROR_KEYS:
        xs, med = [], []
        for s in series:
            sel = [r for r in rows if r.get("series") == s.label]
            if not sel:
                continue
            xs.append(float(sel[0][key_x]))
            med.append(_median_fail_as_inf(sel, key))
        if any(np.isfinite(med)):
            ax.plot(xs, med, ls=ls, marker="o", ms=4, label=f"MCMC, {_stage(key)}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("MCMC iterations per RANSAC iteration (30 RANSAC it.)" if key_x == "mcmc_iterations" else
                  "RANSAC iterations (100000 MCMC it. each)")
    ax.set_ylabel("median error (Frobenius; a failure = inf)")
    # noiseless data: the median error is ~1e-16 wherever most trials succeed, so the
    # failures (right axis) are what these two figures measure
    ax2 = ax.twinx()
    xs, fail, share = [], [], []
    for s in series:
        sel = [r for r in rows if r.get("series") == s.label]
        if sel:
            xs.append(float(sel[0][key_x]))
            fail.append(100 * failure_fraction(sel))
            ok = [r for r in sel if r["status"] == "ok"]
            share.append(100 * float(np.median(_vals(ok, "n_candidates") / _vals(ok, "n_triples"))) if ok
                         else 0.0)
    ax2.plot(xs, fail, color="C3", marker="s", ms=4, label="failed trials (%)")
    ax2.plot(xs, share, color="C2", marker="^", ms=4, ls=":", label="RANSAC iterations with a point (%, median)")
    ax2.set_ylim(0, 100)
    ax2.set_ylabel("%")
    ax2.legend(fontsize=6, loc="center right")


def _plot_timings(ax, rows: list[dict], series: list[Series]) -> None:
    """Fig. 19: SURFIT's seconds per RANSAC triple and the whole calibration's seconds."""
    for s in series:
        t = _vals(rows, "t_intersection", series=s.label, method="surfit")
        n3 = _vals(rows, "n_triples", series=s.label, method="surfit")
        per = t / np.maximum(n3, 1)
        per = per[np.isfinite(per)]
        if len(per):
            ax.hist(per, bins=30, weights=np.full(len(per), 1 / len(per)), histtype="step",
                    label=f"{s.label}: SURFIT seconds per RANSAC triple")
        tot = _vals(rows, "seconds", series=s.label, method="surfit")
        tot = tot[np.isfinite(tot)]
        if len(tot):
            ax.hist(tot, bins=30, weights=np.full(len(tot), 1 / len(tot)), histtype="step",
                    label=f"{s.label}: whole calibrate_tracks")
    ax.set_xscale("log")
    ax.set_xlabel("seconds")
    ax.set_ylabel("fraction of trials")


def _plot_intersection_counts(ax, rows: list[dict], series: list[Series]) -> None:
    """Figs. 20, 21: the distribution of the number of mutual intersection points (8 or more: 8)."""
    for s in series:
        n = _vals(rows, "n_intersections", series=s.label)
        total = len(n)
        n = n[np.isfinite(n)]
        if total == 0:
            continue
        ks = np.arange(0, 9)
        frac = [np.sum(np.minimum(n, 8) == k) / total for k in ks]
        ax.plot(ks, frac, marker="o", label=f"{s.label} ({total} trials)")
    ax.set_xlabel("number of mutual intersection points (8 = 8 or more)")
    ax.set_ylabel("fraction of trials")


#: figure -> its plotter (ax, rows, series)
_PLOTTERS = {
    **dict.fromkeys(("16", "17", "27", "28"), _plot_error_histograms),
    "summary": _plot_summary,
    "points": _plot_points,
    **dict.fromkeys(("18", "25", "26"), _plot_noise_bins),
    "29": lambda ax, rows, series: _plot_iterations(ax, rows, series, "mcmc_iterations"),
    "30": lambda ax, rows, series: _plot_iterations(ax, rows, series, "ransac_iterations"),
    "19": _plot_timings,
    **dict.fromkeys(("20", "21"), _plot_intersection_counts),
}


def plot_figure(figure: str, rows: list[dict], path: Path, slow_trials: int | None = None,
                n_points: int | None = None) -> None:
    """A PNG in the style of the seed's figure (matplotlib, Agg), about 100 dpi.

    figure: one of :data:`ALL_FIGURES`; rows: the figure's trial rows (:func:`rows_for`);
    path: the PNG to write. The plot of each figure is its function in :data:`_PLOTTERS`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=90)
    series = figure_series(figure, slow_trials, n_points)
    npts = series[0].dataset.n_points if series else 100
    title = f"Fig. {figure} (ours)" if figure != "summary" else f"Summary: 5 views, wide, width 170, {npts} points"
    if figure == "points":
        title = f"Points per scene: 5 views, wide, width 170, noise {POINTS_SWEEP_NOISE:g} px"
    if figure in _PLOTTERS:
        _PLOTTERS[figure](ax, rows, series)
    ax.set_title(title, fontsize=10)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


#: what the seed's text says of Fig. 18 (5 views, wide lens); the plot itself is not in our copy
SEED_SUMMARY = {
    ("surfit", 0.0): "-> 0 as noise -> 0 (§7.2)", ("surfit", 1.0): "< 1e-3 (Fig. 18)",
    ("surfit", 2.0): "< 1e-3 (Fig. 18: under 1e-3 to ~2.4 px)", ("surfit", 3.0): "> 1e-3 (Fig. 18: above past ~2.4 px)",
}


def summary_table(rows: list[dict]) -> str:
    """The acceptance table (markdown): medians over the trials, failures counted as infinite error."""
    lines = ["| method | noise (px) | trials | failed | median err K self-cal. | median err K after metric BA | seed |",
             "|---|---|---|---|---|---|---|"]
    methods = []
    for r in rows:
        if (r["method"], r["noise"]) not in methods:
            methods.append((r["method"], r["noise"]))
    for m, noise in sorted(methods, key=lambda p: (p[1], p[0])):
        sel = dict(method=m, noise=noise)
        n = len([r for r in rows if r["method"] == m and r["noise"] == noise])
        f = failure_fraction(rows, **sel)
        e_self = _median_fail_as_inf(rows, "error_K_self_calibration", **sel)
        e_ba = _median_fail_as_inf(rows, "error_K", **sel) if m != "modulus-lm" else float("nan")
        fmt = lambda v: "—" if math.isnan(v) else ("fail" if math.isinf(v) else f"{v:.2e}")
        lines.append(f"| {m} | {noise:g} | {n} | {100 * f:.1f} % | {fmt(e_self)} | {fmt(e_ba)} | "
                     f"{SEED_SUMMARY.get((m, noise), '')} |")
    if not kruppa_available():
        lines.append("| kruppa-voting, kruppa-mcmc | 0 | — | — | not available (no sfmcal.kruppa_direct) | — | — |")
    return "\n".join(lines) + "\n"


def bootstrap_median_ci(x, rng: np.random.Generator, n_boot: int = 2000, level: float = 0.95):
    """Median of x (n,) and its percentile-bootstrap interval: -> (median, lo, hi).

    Non-finite values (failed trials) count as +inf, as in the experiment tables."""
    x = np.asarray(x, float)
    x = np.where(np.isfinite(x), x, np.inf)
    if len(x) == 0:
        return float("nan"), float("nan"), float("nan")
    idx = rng.integers(0, len(x), size=(n_boot, len(x)))
    meds = np.median(x[idx], axis=1)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(meds, [a, 1.0 - a], method="inverted_cdf")  # no interpolation (inf-safe)
    return float(np.median(x)), float(lo), float(hi)


def points_table(rows: list[dict]) -> str:
    """The ``points`` sweep in numbers (markdown): per point count, trials, failures, the median
    error of K_self_calibration and of K after BA (percentile-bootstrap 95 %, failures infinite)."""
    lines = ["| method | points | noise (px) | trials | failed | median err K self-cal. (95 %) | "
             "median err K after BA (95 %) |", "|---|---|---|---|---|---|---|"]
    fmt = lambda m, lo, hi: "fail" if math.isinf(m) else f"{m:.2e} ({lo:.2e} - {hi:.2e})"
    for method in dict.fromkeys(r.get("method", "surfit") for r in rows):
        for p in sorted({int(r["n_points"]) for r in rows if r.get("method", "surfit") == method}):
            sel = [r for r in rows if int(r["n_points"]) == p and r.get("method", "surfit") == method]
            ok = np.array([r["status"] == "ok" for r in sel])
            cells = []
            for key in ("error_K_self_calibration", "error_K"):
                e = np.where(ok, _vals(sel, key), np.inf)
                cells.append(fmt(*bootstrap_median_ci(e, np.random.default_rng(p))))
            lines.append(f"| {method} | {p} | {float(sel[0]['noise']):g} | {len(sel)} | {100 * np.mean(~ok):.1f} % | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def intersection_table(rows: list[dict]) -> str:
    """Fig. 20-21 in numbers (markdown): fraction of trials with 0, 1, 2, 3, >= 4 points."""
    lines = ["| grid | trials | failed | 0 | 1 | 2 | 3 | >= 4 | 1 or 2 | median plausible |", "|---|---|---|---|---|---|---|---|---|---|"]
    for label in dict.fromkeys(r["series"] for r in rows):
        sel = [r for r in rows if r["series"] == label]
        n = np.array([r.get("n_intersections", np.nan) if r["status"] == "ok" else np.nan for r in sel], float)
        tot = len(sel)
        fr = lambda m: f"{100 * np.sum(m) / tot:.1f} %"
        npl = np.array([r.get("n_plausible", np.nan) for r in sel if r["status"] == "ok"], float)
        lines.append(f"| {label} | {tot} | {fr(~np.isfinite(n))} | {fr(n == 0)} | {fr(n == 1)} | {fr(n == 2)} | "
                     f"{fr(n == 3)} | {fr(n >= 4)} | {fr((n == 1) | (n == 2))} | "
                     f"{np.nanmedian(npl) if len(npl) else float('nan'):g} |")
    return "\n".join(lines) + "\n"


def noise_bin_table(rows: list[dict]) -> str:
    """Figs. 18/25/26 in numbers (markdown): per series and method, the median error (self-cal. /
    after BA) of the trials in each 0.5-px noise bin, failures counted as infinite."""
    edges = np.arange(0.0, 4.01, 0.5)
    head = " | ".join(f"{lo:g}-{hi:g}" for lo, hi in zip(edges[:-1], edges[1:]))
    lines = [f"| series | method | K | {head} | failed |", "|---|---|---|" + "---|" * (len(edges) - 1) + "---|"]
    for label in dict.fromkeys(r["series"] for r in rows):
        for m in dict.fromkeys(r["method"] for r in rows if r["series"] == label):
            sel = [r for r in rows if r["series"] == label and r["method"] == m]
            x = np.array([float(r["noise"]) for r in sel])
            ok = np.array([r["status"] == "ok" for r in sel])
            for key, what in (("error_K_self_calibration", "self-cal."), ("error_K", "after BA")):
                e = np.array([float(r[key]) if r.get(key) not in ("", None) else np.nan for r in sel])
                if not np.any(np.isfinite(e)):
                    continue
                e = np.where(ok & np.isfinite(e), e, np.inf)
                cells = []
                for lo, hi in zip(edges[:-1], edges[1:]):
                    b = (x >= lo) & ((x < hi) | (hi >= 4.0))
                    cells.append(f"{np.median(e[b]):.1e} ({b.sum()})" if b.any() else "—")
                lines.append(f"| {label} | {m} | {what} | " + " | ".join(cells) + f" | {100 * np.mean(~ok):.1f} % |")
    return "\n".join(lines) + "\n"


def mcmc_table(rows: list[dict]) -> str:
    """Figs. 27-30 in numbers (markdown): per series, trials, failures, the median errors (failures
    infinite), the fraction of trials under 1e-3 (self-cal.), the median share of RANSAC
    iterations whose MCMC search found a point, and the median intersection time."""
    head = ("| series | method | trials | failed | median err self-cal. | median err after BA | "
            "self-cal. < 1e-3 | RANSAC iterations with a point | median s intersection |")
    lines = [head, "|---|---|---|---|---|---|---|---|---|"]
    fmt = lambda v: "fail" if math.isinf(v) else ("—" if math.isnan(v) else f"{v:.2e}")
    for label in dict.fromkeys(r["series"] for r in rows):
        for m in dict.fromkeys(r["method"] for r in rows if r["series"] == label):
            sel = [r for r in rows if r["series"] == label and r["method"] == m]
            ok = np.array([r["status"] == "ok" for r in sel])
            e = np.where(ok, _vals(sel, "error_K_self_calibration"), np.inf)
            share = _vals(sel, "n_candidates") / _vals(sel, "n_triples")
            share = share[ok & np.isfinite(share)]
            t = _vals(sel, "t_intersection")
            t = t[np.isfinite(t)]
            lines.append(f"| {label} | {m} | {len(sel)} | {100 * np.mean(~ok):.1f} % | "
                         f"{fmt(_median_fail_as_inf(sel, 'error_K_self_calibration'))} | "
                         f"{fmt(_median_fail_as_inf(sel, 'error_K'))} | {100 * np.mean(e < 1e-3):.1f} % | "
                         f"{np.median(share) if len(share) else float('nan'):.2f} | "
                         f"{np.median(t) if len(t) else float('nan'):.2f} |")
    return "\n".join(lines) + "\n"


def run_experiments(figures, trials: int, out_dir: Path, workers: int = 2, seed: int = 0,
                    slow_trials: int | None = None, progress=None, n_points: int | None = None) -> dict:
    """Run the figures and write ``fig<N>.csv``/``fig<N>.png`` (and ``summary.md``) to out_dir.
    Returns {figure: rows}."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = plan(figures, trials, seed, slow_trials, n_points)
    partial = out_dir / "partial_rows.jsonl"  # every finished trial, in case the run is cut short
    with open(partial, "w") as log:
        def sink(rows):
            for r in rows:
                log.write(json.dumps({k: (None if isinstance(v, float) and math.isnan(v) else v)
                                      for k, v in r.items()}) + "\n")
            log.flush()

        rows = run_tasks(tasks, workers, progress, sink)
    partial.unlink()
    return {fig: render(fig, rows, out_dir, slow_trials, n_points) for fig in figures}


def render(fig: str, rows: list[dict], out_dir: Path, slow_trials: int | None = None,
           n_points: int | None = None) -> list[dict]:
    """Write a figure's CSV, PNG and (summary, points, 18/25/26, 20/21) markdown table from its rows."""
    out_dir = Path(out_dir)
    frows = rows_for(fig, rows, slow_trials, n_points)
    name = fig if fig in ("summary", "points") else f"fig{fig}"
    write_csv(out_dir / f"{name}.csv", frows)
    plot_figure(fig, frows, out_dir / f"{name}.png", slow_trials, n_points)
    if fig == "summary":
        (out_dir / "summary.md").write_text(summary_table(frows))
    if fig == "points":
        (out_dir / "points.md").write_text(points_table(frows))
    if fig in ("18", "25", "26"):
        (out_dir / f"{name}.md").write_text(noise_bin_table(frows))
    if fig in ("20", "21"):
        (out_dir / f"{name}.md").write_text(intersection_table(frows))
    if fig in ("27", "28", "29", "30"):
        (out_dir / f"{name}.md").write_text(mcmc_table(frows))
    return frows


_INT = ("trial", "seed", "n_views", "n_points", "n_kappa", "n_theta", "n_candidates", "n_intersections",
        "n_plausible", "n_triples", "mcmc_iterations", "ransac_iterations")
_STR = ("figure", "dataset", "lens", "method", "status", "message", "series")


def load_rows(path: Path) -> list[dict]:
    """Rows back from a figure's CSV or a ``partial_rows.jsonl`` (numbers as numbers, NaN for empty)."""
    path = Path(path)
    if path.suffix == ".jsonl":
        raw = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    else:
        with open(path, newline="") as f:
            raw = list(csv.DictReader(f))
    rows = []
    for r in raw:
        r = {**{c: "" for c in COLUMNS}, **r}
        row = {}
        for k, v in r.items():
            if k in _STR or v is None or v == "":
                row[k] = v if v is not None and (k in _STR or v != "") else ("" if k in _STR else float("nan"))
            elif k in _INT:
                row[k] = int(float(v))
            else:
                row[k] = float(v)
        rows.append(row)
    return rows
