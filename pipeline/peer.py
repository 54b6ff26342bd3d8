"""The peer: pycolmap (4.2.1) on the same images, in three configurations, timed.

=========  ==================================================================================
config     what runs (every one: ``extract_features`` → ``match_exhaustive`` → mapping, one
           shared camera, ``CameraMode.SINGLE``, no EXIF or focal prior — the prior focal is
           COLMAP's default ``1.2 · max(w, h)``)
=========  ==================================================================================
default    ``incremental_mapping``, SIMPLE_RADIAL camera (COLMAP's default), principal point
           held at the image centre (``ba_refine_principal_point = False``, the default)
pinhole    ``incremental_mapping``, PINHOLE camera (fx, fy, cx, cy), principal point refined:
           ``IncrementalPipelineOptions.ba_refine_principal_point = True``
global     ``global_mapping`` (GLOMAP, built into pycolmap 4.x), SIMPLE_RADIAL, defaults
=========  ==================================================================================

The seconds are wall-clock time of the three stages together, measured with
``time.perf_counter``. K is returned in this project's pixel convention (origin at the centre of
the top-left pixel): ``cx_ours = cx_colmap − 0.5``. Of several models, the largest (most
registered images) is returned.

``python -m pipeline.peer DATASET…`` runs every config on every dataset one after another and
prints the markdown table of :func:`pipeline.ground_truth_errors.compare` against the ground truth.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.datasets import colmap_K_to_ours, list_images, load_ground_truth
from pipeline.ground_truth_errors import compare
from pipeline.errors import InputError, exit_code, user_message
from sfmcal.errors import NotEnoughDataError, SfmcalError

CONFIGS = ("default", "pinhole", "global")


@dataclass
class PeerResult:
    """One pycolmap run.

    ``K (3, 3)`` ours convention; ``names`` (m registered image names); ``R (m, 3, 3)``
    world-to-camera; ``t (m, 3)``; ``registered``/``total`` images; ``seconds`` wall time of
    extraction + matching + mapping (``timings`` per stage); ``cpu_seconds`` the process's CPU
    time over the same span (all threads; less sensitive to other load); ``camera_model`` and
    ``camera_params`` as COLMAP reports them; ``num_points`` of the largest model;
    ``num_models`` found; ``model_dir`` the largest model's folder under ``work_dir`` (COLMAP
    binary format, readable by ``pycolmap.Reconstruction``), ``None`` if it was not written.
    """

    config: str
    K: np.ndarray
    names: list[str]
    R: np.ndarray
    t: np.ndarray
    registered: int
    total: int
    seconds: float
    cpu_seconds: float = float("nan")
    timings: dict = field(default_factory=dict)
    camera_model: str = ""
    camera_params: list = field(default_factory=list)
    num_points: int = 0
    num_models: int = 0
    model_dir: Path | None = None


def _options(config: str, num_threads: int):
    """pycolmap option objects for ``config``: (camera_model, extraction, matching, mapping)."""
    import pycolmap

    if config not in CONFIGS:
        raise InputError(f"unknown pycolmap config {config!r}; use one of {', '.join(CONFIGS)}")
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.use_gpu = False
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.use_gpu = False
    if config == "global":
        mapping = pycolmap.GlobalPipelineOptions()
        mapping.num_threads = num_threads
        mapping.mapper.num_threads = num_threads
        mapping.random_seed = 0
        mapping.mapper.random_seed = 0
        camera_model = "SIMPLE_RADIAL"
    else:
        mapping = pycolmap.IncrementalPipelineOptions()
        mapping.num_threads = num_threads
        mapping.random_seed = 0
        camera_model = "SIMPLE_RADIAL"
        if config == "pinhole":
            camera_model = "PINHOLE"
            mapping.ba_refine_principal_point = True
    return camera_model, extraction, matching, mapping


def drop_focal_prior(database_path: str | Path) -> int:
    """Forget any EXIF focal length the feature extractor put in a COLMAP database.

    Every camera with ``has_prior_focal_length`` gets COLMAP's no-EXIF default instead (focal
    ``1.2 · max(w, h)``, ``ImageReaderOptions.default_focal_length_factor``) and the flag cleared,
    so the peer, like sfmcal, knows nothing of the lens. Returns how many cameras were changed.
    """
    import pycolmap

    db = pycolmap.Database.open(str(database_path))
    changed = 0
    try:
        for cam in db.read_all_cameras():
            if cam.has_prior_focal_length:
                f = pycolmap.ImageReaderOptions().default_focal_length_factor * max(cam.width,
                                                                                   cam.height)
                params = np.array(cam.params, dtype=float)
                params[list(cam.focal_length_idxs())] = f
                cam.params = params
                cam.has_prior_focal_length = False
                db.update_camera(cam)
                changed += 1
    finally:
        db.close()
    return changed


def run_peer(images_dir: str | Path, work_dir: str | Path, config: str = "default",
             num_threads: int = 2) -> PeerResult:
    """Run pycolmap ``config`` (``"default"``, ``"pinhole"``, ``"global"``) on ``images_dir``.

    ``work_dir`` receives ``<config>/database.db`` and ``<config>/sparse/`` (created; an
    existing ``<config>`` folder there is replaced). Raises :class:`SfmcalError` when the folder
    has no images or pycolmap registers nothing.
    """
    import pycolmap

    images_dir = Path(images_dir)
    names_all = list_images(images_dir) if images_dir.is_dir() else []
    if not names_all:
        raise InputError(f"no images in {images_dir}; give a folder of jpg/png/tif images")
    camera_model, extraction, matching, mapping = _options(config, num_threads)
    out = Path(work_dir) / config
    if out.exists():
        shutil.rmtree(out)
    (out / "sparse").mkdir(parents=True)
    db = out / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model

    c0 = time.process_time()
    t0 = time.perf_counter()
    pycolmap.extract_features(db, images_dir, image_names=names_all,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    drop_focal_prior(db)  # no EXIF prior, even for images that carry one
    t1 = time.perf_counter()
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    if config == "global":
        models = pycolmap.global_mapping(db, images_dir, out / "sparse", options=mapping)
    else:
        models = pycolmap.incremental_mapping(db, images_dir, out / "sparse", options=mapping)
    t3 = time.perf_counter()
    cpu = time.process_time() - c0
    timings = {"extract": t1 - t0, "match": t2 - t1, "map": t3 - t2}
    if not models:
        raise NotEnoughDataError(f"pycolmap ({config}) registered no images of {images_dir}")
    best = max(models, key=lambda k: models[k].num_reg_images())
    rec = models[best]
    model_dir = out / "sparse" / str(best)
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    cam = rec.cameras[images[0].camera_id]
    R = np.stack([im.cam_from_world().rotation.matrix() for im in images])
    t = np.stack([np.asarray(im.cam_from_world().translation) for im in images])
    return PeerResult(
        config=config, K=colmap_K_to_ours(cam.calibration_matrix()),
        names=[im.name for im in images], R=R, t=t, registered=len(images),
        total=len(names_all), seconds=t3 - t0, cpu_seconds=cpu, timings=timings,
        camera_model=cam.model_name, camera_params=[float(p) for p in cam.params],
        num_points=rec.num_points3D(), num_models=len(models),
        model_dir=model_dir if model_dir.is_dir() else None)


# --------------------------------------------------------------------------------------------
# the benchmark table

def machine_description() -> str:
    """``nproc`` and the CPU model line of ``lscpu``, as one line."""
    model = platform.processor() or "unknown CPU"
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    return f"{os.cpu_count()} cores (nproc), {model}"


def _fmt(v, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def markdown_table(rows: list[dict]) -> str:
    """Rows of ``{"dataset", "config", **compare(...), "seconds", "cpu_seconds", "load",
    "load_after"}`` as a markdown table (load: the 1-minute load average before → after the run;
    a row with ``"error"`` shows the failure)."""
    head = ("| dataset | pycolmap config | focal err % (fx / fy) | pp err px | Frobenius | "
            "centre err (median, rel. to extent) | rot err ° (median / max) | registered | wall s | "
            "CPU s | load |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['dataset']} | {r['config']} | failed: {r['error']} "
                         "| | | | | | | | |")
            continue
        lines.append(
            f"| {r['dataset']} | {r['config']} | {r['focal_error_percent']:.3f} "
            f"({r['fx_error_percent']:.3f} / {r['fy_error_percent']:.3f}) | "
            f"{r['principal_point_error_px']:.2f} | {r['frobenius_error']:.5f} | "
            f"{_fmt(r['center_error_median'], '.4f')}, "
            f"{_fmt(r['center_error_relative_median'], '.2e')} | "
            f"{_fmt(r['rotation_error_median_deg'], '.3f')} / "
            f"{_fmt(r['rotation_error_max_deg'], '.3f')} | "
            f"{r['registered']}/{r['total']} | {r['seconds']:.1f} | "
            f"{_fmt(r.get('cpu_seconds'), '.1f')} | {r['load']:.1f}"
            + (f" → {r['load_after']:.1f}" if "load_after" in r else "") + " |")
    return "\n".join(lines)


def bench(datasets: list[str], configs: list[str], num_threads: int = 2,
          work_dir: str | None = None, progress=None) -> list[dict]:
    """Run every config on every dataset, one at a time; one row dict per run."""
    rows = []
    tmp = None
    if work_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="sfmcal-peer-")
        work_dir = tmp.name
    try:
        for ds in datasets:
            gt = load_ground_truth(ds)
            name = Path(ds).resolve().name
            for config in configs:
                load = os.getloadavg()[0]
                row = {"dataset": name, "config": config, "load": load}
                try:
                    res = run_peer(Path(ds) / "images", Path(work_dir) / name, config, num_threads)
                except SfmcalError as err:
                    row["error"] = str(err)
                else:
                    row.update(compare(res, gt))
                    row.update(seconds=res.seconds, cpu_seconds=res.cpu_seconds,
                               timings=res.timings,
                               camera_model=res.camera_model, camera_params=res.camera_params,
                               K=res.K.tolist(), num_points=res.num_points,
                               num_models=res.num_models)
                row["load_after"] = os.getloadavg()[0]
                rows.append(row)
                if progress:
                    progress(row)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return rows


def main(argv: list[str] | None = None) -> None:
    """``python -m pipeline.peer DATASET… [--configs default,pinhole,global] [--threads 2]``."""
    ap = argparse.ArgumentParser(prog="python -m pipeline.peer",
                                 description="pycolmap against the ground truth of datasets")
    ap.add_argument("datasets", nargs="+", help="folders with images/ and ground truth")
    ap.add_argument("--configs", default=",".join(CONFIGS),
                    help="comma-separated subset of " + ",".join(CONFIGS))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work-dir", default=None, help="keep pycolmap's databases and models here")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    try:
        rows = bench(args.datasets, configs, args.threads, args.work_dir,
                     progress=lambda r: print(f"# {r['dataset']} {r['config']}: "
                                              f"{r.get('seconds', float('nan')):.1f} s",
                                              file=sys.stderr, flush=True))
    except SfmcalError as err:
        print(f"error: {user_message(err)}", file=sys.stderr)
        raise SystemExit(exit_code(err))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    print(f"pycolmap {__import__('pycolmap').__version__}, {machine_description()}, "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, --threads {args.threads}\n")
    print(markdown_table(rows))


if __name__ == "__main__":
    main()
