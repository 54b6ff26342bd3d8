"""``sfmcal bench DATASET... -o OUT``: sfmcal beside pycolmap on datasets with ground truth.

Each DATASET is a folder with ``images/`` and ground truth in a format
:func:`pipeline.datasets.load_ground_truth` reads (Strecha ``gt/*.camera``, Middlebury
``*_par.txt``, a COLMAP model, ``K.txt``). For each, one after another on the same images:

- sfmcal: :func:`pipeline.run.run_pipeline` into ``OUT/<name>/sfmcal`` (its K, and its poses read
  back from the COLMAP model it exports); two rows, the final K (``sfmcal``) and the
  self-calibration alone (``sfmcal self-cal.``, K before bundle adjustment; no poses of its own);
- pycolmap: :func:`pipeline.peer.run_peer` for each ``--configs`` entry (``default``, ``pinhole``,
  ``global``) into ``OUT/<name>/pycolmap``.

Every row carries the metrics of :func:`pipeline.ground_truth_errors.compare` (focal error %, principal-point
error px, normalised Frobenius error of K, camera-centre error after a similarity alignment,
rotation error, registered images) and the wall-clock seconds. A run that fails — sfmcal's
self-calibration refusing a dataset, pycolmap registering nothing, or a bug — becomes a row with
``"error"`` (the message) and ``"exit_code"``; the bench goes on and the table shows the failure.

Writes ``OUT/bench.json`` (machine, versions, date, every row), ``OUT/bench.md`` (the markdown
table) and ``OUT/bench.png`` (bar charts), each atomically through the folder's
:class:`~pipeline.layout.OutputDir`.
"""

from __future__ import annotations

import io
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import click
import numpy as np

from pipeline import log as log_mod
from pipeline.datasets import load_ground_truth
from pipeline.export import read_colmap_model
from pipeline.layout import OutputDir
from pipeline.ground_truth_errors import compare
from pipeline.peer import CONFIGS, machine_description, run_peer
from pipeline.run import METHODS, PipelineConfig, run_pipeline
from sfmcal.errors import SfmcalError
from pipeline.errors import EXIT_INTERNAL, InternalError, UsageError, exit_code, user_message

log = log_mod.get_logger("bench")

#: stages whose seconds count toward the self-calibration alone (everything up to ``calibrate``)
SELF_CALIBRATION_STAGES = ("images", "features", "matching", "two_view", "tracks", "projective", "calibrate")


@dataclass
class SfmcalRun:
    """What one sfmcal run gave, read back from its output folder.

    K, K_self_calibration: (3, 3), the images as given; names (m,), R (m, 3, 3) world-to-camera,
    t (m, 3): the registered images' poses (None if the COLMAP export is missing); seconds: wall
    time of :func:`run_pipeline`; cpu_seconds: its CPU time, the worker processes' included (those
    that ended within it); timings: {stage: seconds}; assumptions: what K was assumed,
    not calibrated (calibration.json's ``assumptions``; [] normally)."""

    K: np.ndarray
    K_self_calibration: np.ndarray | None
    names: list | None
    R: np.ndarray | None
    t: np.ndarray | None
    seconds: float
    timings: dict = field(default_factory=dict)
    assumptions: list = field(default_factory=list)
    cpu_seconds: float = float("nan")


def run_sfmcal(images_dir: str | Path, out_dir: str | Path, config: PipelineConfig,
               overwrite: bool = False) -> SfmcalRun:
    """Run the pipeline on ``images_dir`` into ``out_dir``; read K from ``calibration.json`` and
    the poses from ``colmap/``. Raises whatever :func:`run_pipeline` raises."""
    out_dir = Path(out_dir)
    t0, c0 = time.perf_counter(), _cpu_seconds()
    summary = run_pipeline(images_dir, out_dir, config, overwrite=overwrite)
    seconds, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    cal_path = out_dir / "calibration.json"
    if not cal_path.is_file():
        raise InternalError(f"the sfmcal run wrote no {cal_path}; this is a bug, please report it")
    doc = json.loads(cal_path.read_text(encoding="utf-8"))
    K = np.asarray(doc["K"], float)
    K_self = np.asarray(doc["K_self_calibration"], float) if doc.get("K_self_calibration") is not None else None
    names = R = t = None
    if (out_dir / "colmap").is_dir():
        _, names, R, t, _ = read_colmap_model(out_dir / "colmap")
    timings = dict(summary.get("timings") or doc.get("seconds") or {})
    return SfmcalRun(K, K_self, names, R, t, seconds, timings, list(doc.get("assumptions") or []), cpu)


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its children that have been waited for."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _failure(err: BaseException) -> dict:
    if isinstance(err, SfmcalError):
        return {"error": " ".join(user_message(err).split()), "exit_code": exit_code(err)}
    return {"error": f"internal error: {type(err).__name__}: {' '.join(str(err).split())}",
            "exit_code": EXIT_INTERNAL}


def _dataset_names(datasets: list[Path]) -> list[str]:
    """Folder names, made unique with a numeric suffix."""
    names, seen = [], {}
    for d in datasets:
        base = d.resolve().name or "dataset"
        k = seen.get(base, 0)
        seen[base] = k + 1
        names.append(base if k == 0 else f"{base}-{k + 1}")
    return names


def bench_rows(datasets: list[str | Path], out: str | Path, configs: list[str] = list(CONFIGS),
               skip_peer: bool = False, config: PipelineConfig | None = None, num_threads: int = 2,
               overwrite: bool = False, progress=None) -> list[dict]:
    """Run sfmcal and the pycolmap ``configs`` on every dataset, one after another; one row per
    run (plus sfmcal's self-calibration row). Ground truth is read for every dataset first, so a
    bad folder is refused before anything runs. ``progress(row)`` is called after each row."""
    config = config or PipelineConfig()
    for c in configs:
        if c not in CONFIGS:
            raise UsageError(f"unknown pycolmap config {c!r} in --configs; use a comma-separated subset of "
                             f"{','.join(CONFIGS)}")
    paths = [Path(d) for d in datasets]
    truths = [load_ground_truth(d) for d in paths]
    rows: list[dict] = []

    def emit(row: dict) -> None:
        rows.append(row)
        if progress:
            progress(row)

    for path, name, gt in zip(paths, _dataset_names(paths), truths):
        images = path / "images"
        base = {"dataset": name, "total": len(gt.image_names)}
        label = f"sfmcal ({config.method})"
        assumed = lambda run: {"assumptions": run.assumptions} if run.assumptions else {}
        try:
            run = run_sfmcal(images, Path(out) / name / "sfmcal", config, overwrite=overwrite)
        except Exception as err:  # recorded, never hidden, never fatal to the bench
            fail = _failure(err)
            log.warning(f"{name}: sfmcal failed: {fail['error']}")
            emit({**base, "tool": "sfmcal", "config": label, **fail})
            emit({**base, "tool": "sfmcal", "config": "self-calibration", **fail})
        else:
            est = {"K": run.K, "names": run.names, "R": run.R, "t": run.t}
            emit({**base, "tool": "sfmcal", "config": label, **compare(est, gt),
                  "seconds": run.seconds, "cpu_seconds": run.cpu_seconds, "timings": run.timings, "K": run.K.tolist(), **assumed(run)})
            if run.K_self_calibration is not None:
                self_s = sum(float(v) for k, v in run.timings.items() if k in SELF_CALIBRATION_STAGES)
                row = {**base, "tool": "sfmcal", "config": "self-calibration",
                       **compare({"K": run.K_self_calibration}, gt),
                       "seconds": self_s if run.timings else None, "K": run.K_self_calibration.tolist(),
                       **assumed(run)}
                row["registered"] = None  # the self-calibration alone has no poses of its own
                emit(row)
        if skip_peer:
            continue
        for c in configs:
            try:
                res = run_peer(images, Path(out) / name / "pycolmap", c, num_threads)
            except Exception as err:
                fail = _failure(err)
                log.warning(f"{name}: pycolmap {c} failed: {fail['error']}")
                emit({**base, "tool": "pycolmap", "config": c, **fail})
            else:
                emit({**base, "tool": "pycolmap", "config": c, **compare(res, gt), "seconds": res.seconds,
                      "cpu_seconds": res.cpu_seconds, "timings": res.timings, "K": np.asarray(res.K).tolist(),
                      "camera_model": res.camera_model})
    return rows


# ---------------------------------------------------------------------------- outputs
def _f(v, spec: str) -> str:
    if v is None:
        return "–"
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "–"
    return format(v, spec) if np.isfinite(v) else "–"


def method_label(row: dict) -> str:
    """``"sfmcal (surfit)"``, ``"sfmcal self-calibration"``, ``"pycolmap default"`` …"""
    if row["tool"] == "sfmcal":
        name = "sfmcal self-calibration" if row["config"] == "self-calibration" else row["config"]
        if row.get("assumptions"):  # a critical motion: only the focal length was calibrated
            name += f", assuming {', '.join(row['assumptions'])}"
        return name
    return f"pycolmap {row['config']}"


def markdown_table(rows: list[dict]) -> str:
    """The rows as a markdown table; a failed run shows ``failed (exit N): message``. "× pycolmap"
    is a run's wall time over pycolmap default's on the same dataset (issue 14's measure: the runs
    are made one after the other on one machine)."""
    lines = ["| dataset | method | focal err % (fx / fy) | pp err px | Frobenius | "
             "centre err median (rel. to extent) | rot err ° median / max | registered | seconds | CPU s | "
             "× pycolmap default |",
             "|" + "---|" * 11]
    peer_wall = {r["dataset"]: r.get("seconds") for r in rows
                 if r["tool"] == "pycolmap" and r["config"] == "default" and "error" not in r}
    for r in rows:
        head = f"| {r['dataset']} | {method_label(r)} |"
        if "error" in r:
            msg = r["error"].replace("|", "\\|")
            lines.append(f"{head} **failed** (exit {r.get('exit_code', '?')}): {msg} | | | | | | | | |")
            continue
        reg = "–" if r.get("registered") is None else f"{r['registered']}/{r['total']}"
        centre = ("–" if r.get("center_error_median") is None else
                  f"{_f(r['center_error_median'], '.4f')} ({_f(r['center_error_relative_median'], '.2e')})")
        rot = ("–" if r.get("rotation_error_median_deg") is None else
               f"{_f(r['rotation_error_median_deg'], '.3f')} / {_f(r['rotation_error_max_deg'], '.3f')}")
        base = peer_wall.get(r["dataset"])
        ratio = r["seconds"] / base if r.get("seconds") is not None and base else None
        lines.append(f"{head} {_f(r['focal_error_percent'], '.3f')} ({_f(r['fx_error_percent'], '.3f')} / "
                     f"{_f(r['fy_error_percent'], '.3f')}) | {_f(r['principal_point_error_px'], '.2f')} | "
                     f"{_f(r['frobenius_error'], '.5f')} | {centre} | {rot} | {reg} | {_f(r.get('seconds'), '.1f')} | "
                     f"{_f(r.get('cpu_seconds'), '.1f')} | {_f(ratio, '.2f')} |")
    return "\n".join(lines) + "\n"


def chart_png(rows: list[dict]) -> bytes:
    """Bar charts (focal error %, principal-point error px, Frobenius error, seconds): one group
    per dataset, one bar per method; a failed run is an ✗ at the foot of its slot. PNG bytes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    methods = list(dict.fromkeys(method_label(r) for r in rows))
    panels = [("focal_error_percent", "focal error %"), ("principal_point_error_px", "principal point error px"),
              ("frobenius_error", "Frobenius error of K/‖K‖"), ("seconds", "seconds")]
    fig = Figure(figsize=(11, 7.5))
    FigureCanvasAgg(fig)
    cmap = ["#4c78a8", "#9ecae9", "#f58518", "#54a24b", "#e45756", "#b279a2", "#72b7b2"]
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(datasets))
    for p, (key, title) in enumerate(panels):
        ax = fig.add_subplot(2, 2, p + 1)
        for m, meth in enumerate(methods):
            vals, fails = np.full(len(datasets), np.nan), []
            for r in rows:
                if method_label(r) != meth:
                    continue
                d = datasets.index(r["dataset"])
                if "error" in r:
                    fails.append(d)
                elif r.get(key) is not None:
                    vals[d] = float(r[key])
            xs = x - 0.4 + width * (m + 0.5)
            ax.bar(xs, np.nan_to_num(vals), width, color=cmap[m % len(cmap)], label=meth)
            for d in fails:
                ax.text(xs[d], 0, "✗", ha="center", va="bottom", color="#d62728", fontsize=12, fontweight="bold")
        ax.set_xticks(x, datasets, fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        if p == 0:
            ax.legend(fontsize=7)
    fig.suptitle("sfmcal bench against the ground truth (✗ = run failed)", fontsize=11)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_bench(out: OutputDir, rows: list[dict], meta: dict) -> dict[str, Path]:
    """``bench.json``, ``bench.md``, ``bench.png`` into ``out``; returns their paths."""
    header = (f"sfmcal bench, {meta.get('date', '')}; {meta.get('machine', '')}; "
              f"pycolmap {meta.get('pycolmap', '?')}\n\n")
    paths = {"json": out.path / "bench.json", "md": out.path / "bench.md", "png": out.path / "bench.png"}
    out.write_json(paths["json"], _jsonable({**meta, "rows": rows}))
    with out.atomic_write(paths["md"], "w") as f:
        f.write(header + markdown_table(rows))
    with out.atomic_write(paths["png"], "wb") as f:
        f.write(chart_png(rows))
    return paths


@click.command("bench")
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder: bench.json, bench.md, bench.png and one folder per dataset.")
@click.option("--configs", default=",".join(CONFIGS), show_default=True,
              help="pycolmap configurations to run, comma separated.")
@click.option("--skip-peer", is_flag=True, help="Run sfmcal only, not pycolmap.")
@click.option("--method", type=click.Choice(METHODS), default="surfit", show_default=True,
              help="sfmcal's intersection algorithm.")
@click.option("--seed", default=0, show_default=True, type=int, help="sfmcal's seed.")
@click.option("--threads", default=2, show_default=True, type=click.IntRange(min=1),
              help="pycolmap's threads and sfmcal's worker processes (the same for both: each tool gets the "
                   "cores a user's run would).")
@click.option("--overwrite", is_flag=True, help="Reuse an existing output folder (only our files are replaced).")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors.")
@click.option("-v", "--verbose", is_flag=True, help="Details per stage.")
def command(datasets, out_dir, configs, skip_peer, method, seed, threads, overwrite, quiet, verbose) -> None:
    """Run sfmcal and pycolmap on each DATASET (images/ + ground truth) and compare them with the
    ground truth; write OUT/bench.json, OUT/bench.md and OUT/bench.png."""
    logger = log_mod.configure(quiet=quiet, verbose=verbose)
    out = OutputDir(out_dir, overwrite=overwrite)
    config = PipelineConfig(method=method, seed=seed, mesh="none", workers=threads)
    cfgs = [c.strip() for c in configs.split(",") if c.strip()]

    try:
        import pycolmap
        peer_version = pycolmap.__version__
    except ImportError:  # pragma: no cover
        peer_version = None
    meta = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": machine_description(),
            "pycolmap": peer_version, "datasets": [str(d) for d in datasets], "configs": cfgs,
            "skip_peer": bool(skip_peer), "sfmcal_config": {"method": method, "seed": seed, "workers": threads},
            "load_average_start": os.getloadavg()[0]}
    done: list[dict] = []

    def progress(row):
        state = f"failed: {row['error']}" if "error" in row else \
            f"focal {_f(row['focal_error_percent'], '.3f')} %, {_f(row.get('seconds'), '.1f')} s"
        logger.info(f"bench: {row['dataset']} {method_label(row)}: {state}")
        row["load_average"] = os.getloadavg()[0]
        done.append(row)
        write_bench(out, done, {**meta, "complete": False})  # what is done survives an interruption

    rows = bench_rows(datasets, out.path, cfgs, skip_peer, config, threads, overwrite, progress)
    paths = write_bench(out, rows, {**meta, "complete": True, "load_average_end": os.getloadavg()[0]})
    click.echo(markdown_table(rows), nl=False)
    failed = sum("error" in r for r in rows)
    logger.info(f"bench: {len(rows)} rows ({failed} failed) in {paths['md']}")
