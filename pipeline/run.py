"""Orchestration: :func:`run_pipeline`, the stages in their fixed order on one :class:`Context`::

    images -> features -> matching -> two_view -> tracks -> projective -> calibrate -> metric
           -> [acceptance checks, calibration.json] -> export -> report

Each stage is a function of its module from typed inputs to a typed product
(:mod:`pipeline.context` lists them); the ``*_stage`` functions here hand it the fields of the
context it reads and keep its product in the field of its name, nothing else. A stage that can
reuse earlier work is handed ``ctx.cache(name, settings)`` (:class:`pipeline.layout.StageCache`):
its key chains the previous stage's, the settings it depends on and its code, so a changed image,
setting or source file recomputes everything downstream of it.

Once the metric stage has its result, the mesh and the report's pictures, which depend on nothing
else, are started (:func:`start_background`): on a local pool in forked processes while this one
checks the result, so the single-threaded checks do not leave the other cores idle; the export and
report stages collect them (the same bytes as drawing them there: ``tests/test_parallel.py``).
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from pipeline import calibrate, checks, export, features, images, matching, metric, projective, report
from pipeline import tracks, two_view
from pipeline.calibration_json import write_calibration_json
from pipeline.context import (  # noqa: F401  (re-exported: the run's settings and its choices)
    CRITICAL_MOTION,
    MESHES,
    METHODS,
    PAIRS,
    STAGE_ORDER,
    STAGES,
    Context,
    PipelineConfig,
)
from pipeline.layout import OutputDir
from pipeline.log import get_logger
from pipeline.errors import ChecksFailedError
from pipeline.parallel import LocalPoolExecutor, SerialExecutor, make_executor
from pipeline.scale import check_scale_distance
from pipeline.summary import run_summary
from pipeline.uncertainty import k_std_document
from sfmcal.tasks import reap_killed, use_mapper, use_spare_cores
from sfmcal.errors import CalibrationError

log = get_logger("run")


# ---------------------------------------------------------------------------- the stages


def images_stage(ctx: Context) -> None:
    """Load and downscale the images (never cached: decoding is cheap and colours are needed);
    refuse a ``--scale-distance`` naming images that are not there, before any work."""
    ims = images.load_images(ctx.image_dir, max_size=ctx.config.max_size, colmap_text=ctx.config.colmap_text)
    check_scale_distance(ctx.config.scale_distance, list(ims.names))
    ctx.stage_fingerprint("images", ims.fingerprint_parts())
    ctx.images = ims


def features_stage(ctx: Context) -> None:
    """SIFT + RootSIFT per image; cached as ``cache/features.*``."""
    n = len(ctx.images)
    ctx.features = ctx.cache("features", {"max_features": ctx.config.max_features}).fetch(
        lambda: features.detect_features(ctx.images, ctx.config.max_features, ctx.map),
        valid=lambda found: len(found) == n)
    log.info(f"features: {int(np.median([len(f) for f in ctx.features]))} per image (median)")


def matching_stage(ctx: Context) -> None:
    """Pair list, ratio + mutual matching, connectivity check; cached as ``cache/matching.*``."""
    c = ctx.config
    selection, pairs = matching.choose_pairs([f.descriptors for f in ctx.features], c.pairs, c.exhaustive_max,
                                             c.window, c.seed)
    settings = {"ratio": c.ratio, "exhaustive_max": c.exhaustive_max, "window": c.window,
                "min_pair_matches": c.min_pair_matches,
                # the pairs themselves: how they were chosen is then in the fingerprint whatever the mode
                **({} if selection == "exhaustive" else {"pairs": zlib.crc32(np.ascontiguousarray(pairs).tobytes())})}
    ctx.matches = matching.match_images(ctx.features, ctx.images.names, selection, pairs, c.ratio,
                                        c.min_pair_matches, ctx.cache("matching", settings), ctx.map)


def two_view_stage(ctx: Context) -> None:
    """F or H per matched pair, with its motion class; cached as ``cache/two_view.*`` (the streams
    in the key: a single-stream product is not a per-pair one)."""
    streams = bool(ctx.config.pair_streams)
    ctx.two_view = two_view.two_view_geometry(
        ctx.features, ctx.matches, ctx.images, streams,
        ctx.cache("two_view", {"pair_streams": streams}), ctx.stage_rng("two_view"), ctx.map)


def tracks_stage(ctx: Context) -> None:
    """Tracks from the inlier matches of the F pairs (cheap, not cached)."""
    ctx.stage_fingerprint("tracks", {"min_views": tracks.MIN_VIEWS})
    ctx.tracks = tracks.link_tracks(ctx.features, ctx.matches, ctx.two_view, ctx.images.names)


def projective_stage(ctx: Context) -> None:
    """All cameras in one projective basis; cached as ``cache/projective.*``."""
    settings = {"max": projective.MAX_TRACKS, "min_img": projective.MIN_PER_IMAGE,
                "threshold": projective.F_THRESHOLD_PX, "seed": ctx.config.seed}
    ctx.projective = projective.reconstruct_projective(ctx.tracks, ctx.images, ctx.cache("projective", settings),
                                                       ctx.stage_rng("projective"))


def calibrate_stage(ctx: Context) -> None:
    """The stratified self-calibration of the projective cameras; cached as ``cache/calibrate.*``."""
    c = ctx.config
    cache = ctx.cache("calibrate", {"method": c.method, "seed": c.seed, "critical": c.critical_motion})
    ctx.calibration = calibrate.self_calibrate(ctx.projective, ctx.tracks, ctx.images, c.method, c.seed,
                                               c.critical_motion, cache)


def metric_stage(ctx: Context) -> None:
    """Metric bundle adjustment and the lens model (not cached). ``ctx.metric.calibration`` and
    ``.projective`` are the self-calibration and projective reconstruction its final adjustment
    started from: the straight-ray ones when distortion was kept, else ``ctx.calibration`` and
    ``ctx.projective``."""
    c = ctx.config
    ctx.stage_fingerprint("metric", {"skew": c.refine_skew, "radial": c.radial, "huber": metric.HUBER_PX,
                                     "out": metric.OUTLIER_PX, "constrained": ctx.calibration.constrained,
                                     "camera_model": c.camera_model,
                                     "sigma": round(float(ctx.projective.sigma), 6)})
    ctx.metric = metric.metric_reconstruction(ctx.calibration, ctx.projective, ctx.tracks, ctx.images, c)


def export_stage(ctx: Context) -> None:
    """The exports (PLY, COLMAP, transforms.json, camera.yaml, mesh, undistorted images), scaled."""
    ctx.stage_fingerprint("export", {})
    c = ctx.config
    ctx.exports = export.export_reconstruction(ctx.out, ctx.metric.reconstruction, ctx.images.folder or ctx.image_dir,
                                               mesh=c.mesh, scale_distance=c.scale_distance,
                                               colmap_text=c.colmap_text, undistort=c.undistort,
                                               built_mesh=ctx.background.get("mesh"))


def report_stage(ctx: Context) -> None:
    """``report.html`` from every product of the run."""
    ctx.stage_fingerprint("report", {})
    figures = ctx.background.get("figures")
    ctx.report = report.write_run_report(ctx, figures.result() if figures is not None else None)


def start_background(ctx: Context) -> None:
    """When the metric stage has its result, the work of the export and report stages that
    depends on nothing else is started (``ctx.background``): the mesh
    (:func:`pipeline.export.mesh_of_run`) and the report's pictures
    (:func:`pipeline.report.figures_of_run`). On a local pool (``--workers`` > 1) each runs in a
    forked process on a core the checks (single-threaded) leave idle; otherwise (``--workers 1``,
    a dask cluster) each is computed in this process when its stage collects it. Either way the
    stage gets what it would have computed itself, so the products do not change."""
    c = ctx.config
    ex = ctx.executor or SerialExecutor()
    if c.mesh != "none":
        ctx.background["mesh"] = ex.background(_mesh_of, ctx.metric, c.mesh, c.scale_distance)
    ctx.background["figures"] = ex.background(_figures_of, ctx.metric, c.scale_distance)


def _mesh_of(m, method: str, scale_distance):
    """:func:`pipeline.export.mesh_of_run` of the metric stage's result ``m`` (a MetricResult)."""
    return export.mesh_of_run(m.reconstruction, method, scale_distance)


def _figures_of(m, scale_distance) -> dict[str, str]:
    """:func:`pipeline.report.figures_of_run` of the metric stage's result ``m`` (a MetricResult)."""
    return report.figures_of_run(m.reconstruction, m.calibration, m.projective.cameras, scale_distance)


def stop_background(ctx: Context) -> None:
    """Stop whatever :func:`start_background` started and no stage collected (the run failed)."""
    for pending in ctx.background.values():
        pending.cancel()
    ctx.background.clear()
    reap_killed(block=True)


# ---------------------------------------------------------------------------- the run


def verify_result(ctx: Context) -> None:
    """The acceptance checks of :mod:`pipeline.checks` on the metric result, before calibration.json.

    Stores them in ``ctx.checks`` (calibration.json and report.html list them). If one fails:
    without ``config.accept_unverified``, writes ``OUT/diagnosis.json`` (every check) and raises
    CalibrationError (exit 7) with one line naming the failed checks; with it, logs a warning and
    lets the run write calibration.json marked ``"verified": false``.
    """
    found = checks.run_checks(ctx)
    ctx.checks = found
    bad = checks.failed(found)
    for c in found:
        log.debug(f"check {c['name']}: value {c['value']}, limit {c['limit']}, "
                  + ("passed" if c["passed"] else "FAILED"))
    for w in checks.warnings_of(found):
        log.warning(w)
    if not bad:
        log.info(f"checks: all {len(found)} passed")
        return
    if ctx.config.accept_unverified:
        log.warning(f"accepted unverified (--accept-unverified): failed {', '.join(c['name'] for c in bad)}; "
                    "calibration.json is marked \"verified\": false")
        return
    path = ctx.out.write_json(ctx.out.diagnosis_json, {
        "verified": False, "failed": [c["name"] for c in bad], "checks": found,
        "K": np.asarray(ctx.metric.reconstruction.K, float).tolist(),
        "K_self_calibration": np.asarray(ctx.metric.reconstruction.K_self_calibration, float).tolist(),
        "image_size": [int(v) for v in ctx.images.original_size],
        "assumptions": list(ctx.metric.calibration.assumptions),
        "config": asdict(ctx.config)})
    err = ChecksFailedError(checks.failure_message(bad, path))
    err.summary = run_summary(ctx)
    raise err


def run_pipeline(
    image_dir: str | Path,
    out_dir: str | Path | OutputDir,
    config: PipelineConfig | None = None,
    overwrite: bool = False,
) -> dict:
    """Run every stage in order; return the run's summary (:func:`pipeline.summary.run_summary`).

    ``out_dir`` may be an :class:`OutputDir` already (then ``overwrite`` is ignored). Summary keys
    include images, image_size, working_size, scale, features_per_image, pairs_tried,
    pairs_matched, matches_total, timings ({stage: seconds}), cached (stages reused).

    Raises SfmcalError for every problem a user can act on.
    """
    config = config or PipelineConfig()
    out = out_dir if isinstance(out_dir, OutputDir) else OutputDir(out_dir, overwrite=overwrite)
    ctx = Context(image_dir=Path(image_dir), out=out, config=config)
    # the products go to a staging folder and replace the previous ones only when complete: an
    # interrupted or failing run leaves the previous result (the cache is written in place)
    # BLAS on one thread for the whole run: its products are small (the bundle adjustments, the
    # DLTs' SVDs, RANSAC batches), and OpenBLAS's threads made a 1000 x 12 SVD 38 ms instead of
    # 0.12 ms on this loaded 2-core machine (the same bits: docs/BENCHMARKS.md, issue 14); the
    # cores are used by the executor's tasks instead
    with make_executor(config.workers, config.scheduler) as ctx.executor, \
            threadpool_limits(limits=1, user_api="blas"):
        try:
            # the calibrator's grids and SURFIT triples go to the executor too (same result)
            # and, on a local pool only, speculative work to forked children (the projective stage's,
            # sfmcal.tasks.may_speculate): not with dask, whose workers are the cluster's and whose
            # client threads a fork would not copy; not through the mapper, which cannot cancel
            with out.transaction(), use_mapper(ctx.map if not isinstance(ctx.executor, SerialExecutor) else None), \
                    use_spare_cores(isinstance(ctx.executor, LocalPoolExecutor) and ctx.executor.workers > 1):
                _run_stages(ctx)
        finally:
            ctx.parallel = ctx.executor.describe()
    return run_summary(ctx)


def _timed(ctx: Context, name: str, stage: Callable[[Context], None]) -> None:
    t0 = time.perf_counter()
    stage(ctx)
    ctx.timings[name] = time.perf_counter() - t0
    log.debug(f"stage {name}: {ctx.timings[name]:.2f} s" + (" (cached)" if name in ctx.cached else ""))


def run_through_tracks(ctx: Context) -> None:
    """The stages images, features, matching, two_view and tracks on ``ctx`` (each timed into
    ``ctx.timings``); the output folder is opened once the images are known to be valid. The start
    of every run, and all an experiment on the tracks of a set needs."""
    _timed(ctx, "images", images_stage)
    # the inputs are valid: only now create the folder and take its lock (the previous products
    # stay until this run's are complete)
    ctx.out.open()
    _timed(ctx, "features", features_stage)
    _timed(ctx, "matching", matching_stage)
    _timed(ctx, "two_view", two_view_stage)
    _timed(ctx, "tracks", tracks_stage)


def _run_stages(ctx: Context) -> None:
    """The stages in order (the module docstring); the acceptance checks and calibration.json
    after the metric stage, calibration.json again after the export (with its seconds)."""
    run_through_tracks(ctx)
    _timed(ctx, "projective", projective_stage)
    _timed(ctx, "calibrate", calibrate_stage)
    _timed(ctx, "metric", metric_stage)
    try:
        if ctx.metric is not None:
            start_background(ctx)  # the mesh and the report's pictures, while the result is checked
            try:
                verify_result(ctx)
            except CalibrationError:
                ctx.out.commit()  # diagnosis.json is this run's complete result
                raise
            ctx.k_std = k_std_document(ctx.metric, ctx.tracks, ctx.images, ctx.config.refine_skew)
            if ctx.k_std is not None:
                ctx.k_std.update(checks.k_std_between_shots(ctx.checks))
            # calibration.json as soon as the calibration exists, rewritten after the export with its
            # seconds (both into the staging folder: it appears with the other products)
            write_calibration_json(ctx)
        _timed(ctx, "export", export_stage)
        if ctx.metric is not None:
            write_calibration_json(ctx)
        _timed(ctx, "report", report_stage)
    finally:
        stop_background(ctx)
