"""Orchestration: the stage registry and :func:`run_pipeline`.

A stage is a function ``stage(ctx: Context) -> None`` that reads what earlier stages put in
``ctx`` and writes its own fields. The order is :data:`STAGE_ORDER`::

    images -> features -> matching -> two_view -> tracks -> projective -> calibrate -> metric -> export

The first three live here. Each later stage plugs in either

- by a module ``pipeline/<name>.py`` defining ``stage(ctx) -> None`` (found automatically; the
  module names are :data:`PLANNED_MODULES`), or
- by :func:`register_stage` (``register_stage("two_view", my_func)``), which wins over the module.

A stage that can reuse earlier work asks ``ctx.out.load_stage(name, fp)`` with a fingerprint of
its inputs + configuration (``ctx.stage_fingerprint(name, config_part)``) and saves with
``ctx.out.save_stage``; the chain of fingerprints (each includes the previous one) makes a
changed image or setting recompute everything downstream of it.

Until a calibration stage is available the run stops after matching with
SfmcalError(EXIT_INTERNAL) saying so — it never writes a calibration it did not compute.
"""

from __future__ import annotations

import importlib
import time
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from pipeline import features as features_mod
from pipeline import images as images_mod
from pipeline import matching as matching_mod
from pipeline.layout import OutputDir, fingerprint
from pipeline.log import get_logger
from pipeline.choices import MESHES
from pipeline.errors import InternalError, UsageError
from sfmcal.calibrate import METHODS

log = get_logger("run")


#: the choices of ``--pairs`` (the first is the default)
PAIRS = ("auto", "exhaustive", "sequential", "retrieval")

#: the choices of ``--critical-motion`` (the first is the default)
CRITICAL_MOTION = ("constrain", "fail")


@dataclass
class PipelineConfig:
    """Every setting of a run, with its default (the CLI's options map onto these).

    max_size: long side of the working images, px (``--max-size``).
    max_features: SIFT features per image (:data:`pipeline.features.DEFAULT_MAX_FEATURES`).
    ratio: Lowe's ratio (:data:`pipeline.matching.RATIO`).
    exhaustive_max: match all pairs up to this many images (:data:`pipeline.matching.EXHAUSTIVE_MAX_IMAGES`).
    window: sequential window beyond that (:data:`pipeline.matching.SEQUENTIAL_WINDOW`).
    min_pair_matches: a pair with fewer putative matches is dropped (:data:`pipeline.matching.MIN_PAIR_MATCHES`).
    method: intersection algorithm of the self-calibration (``--method``).
    mesh: surface reconstruction (``--mesh``).
    seed: seed of the run's ``numpy.random.Generator`` (``--seed``).
    refine_skew: let the metric bundle adjustment change the skew K[0, 1] (else held at 0).
    radial: refine one radial distortion coefficient k1 in the metric bundle adjustment (an alias of
    ``camera_model="radial"``; ``--radial``).
    camera_model: "pinhole", "radial" (k1), "radial2" (k1, k2) or "auto" (decided from the residuals
    of the metric bundle adjustment by likelihood-ratio tests; :mod:`pipeline.distortion`,
    ``--camera-model``).
    critical_motion: when self-calibration fails because the views rotate about one axis,
    "constrain" calibrates the focal length alone under stated assumptions (zero skew, square
    pixels, centred principal point; reported in calibration.json), "fail" stops with exit 7
    (``--critical-motion``; :func:`sfmcal.calibrate.calibrate_cameras`).
    accept_unverified: write calibration.json (``"verified": false``) even when an acceptance
    check of :mod:`pipeline.checks` fails; by default such a run writes ``diagnosis.json``
    instead and stops with exit 7 (``--accept-unverified``).
    scale_distance: ``(IMG_A, IMG_B, METRES)``, the known distance between two camera centres: the
    exports are in metres (``--scale-distance``); None: COLMAP's normalisation, arbitrary units
    (:mod:`pipeline.scale`).
    colmap_text: the COLMAP model in text rather than binary form (``--colmap-text``).
    undistort: also write undistorted images and a PINHOLE model in ``OUT/undistorted``
    (``--undistort``, :mod:`pipeline.undistort`).
    workers: processes of this machine for the per-image and per-pair work (``--workers``; 1: this
    process alone; the command line's default is every core); scheduler: the address of a
    dask.distributed scheduler that runs that work instead (``--scheduler``). Neither changes a
    result (:mod:`pipeline.parallel`), so neither enters a stage's fingerprint.
    pairs: which image pairs are matched (``--pairs``): "exhaustive" (all), "sequential" (the cyclic
    window of ``window`` in name order, for a walk or a turntable), "retrieval" (each image with its
    ``window`` most similar by a vocabulary of the set's own descriptors, for an unordered
    collection: :func:`pipeline.matching.retrieval_pairs`), "auto" (default): exhaustive up to
    ``exhaustive_max`` images, retrieval beyond.
    pair_streams: give each image pair's two-view RANSAC a random stream of its own, so the
    two-view stage runs as tasks on the executor too; off by default because it draws other
    samples than the single stream of earlier versions (K on sample_images moves by 0.04 px):
    :func:`pipeline.two_view.estimate_two_view`.
    """

    max_size: int = images_mod.DEFAULT_MAX_SIZE
    max_features: int = features_mod.DEFAULT_MAX_FEATURES
    ratio: float = matching_mod.RATIO
    exhaustive_max: int = matching_mod.EXHAUSTIVE_MAX_IMAGES
    window: int = matching_mod.SEQUENTIAL_WINDOW
    min_pair_matches: int = matching_mod.MIN_PAIR_MATCHES
    method: str = "surfit"
    mesh: str = "poisson"
    seed: int = 0
    refine_skew: bool = False
    radial: bool = False
    camera_model: str = "auto"
    critical_motion: str = "constrain"
    accept_unverified: bool = False
    scale_distance: tuple | None = None
    colmap_text: bool = False
    undistort: bool = False
    workers: int = 1
    scheduler: str | None = None
    pair_streams: bool = False
    pairs: str = "auto"

    def __post_init__(self) -> None:
        if self.radial and self.camera_model == "auto":
            self.camera_model = "radial"
        if self.camera_model not in ("pinhole", "radial", "radial2", "auto"):
            raise UsageError(f"unknown --camera-model {self.camera_model!r}; choose one of pinhole, radial, "
                             f"radial2, auto")
        if self.critical_motion not in CRITICAL_MOTION:
            raise UsageError(f"unknown --critical-motion {self.critical_motion!r}; choose one of "
                             f"{', '.join(CRITICAL_MOTION)}")
        if self.pairs not in PAIRS:
            raise UsageError(f"unknown --pairs {self.pairs!r}; choose one of {', '.join(PAIRS)}")
        if self.method not in METHODS:
            raise UsageError(f"unknown --method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.mesh not in MESHES:
            raise UsageError(f"unknown --mesh {self.mesh!r}; choose one of {', '.join(MESHES)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise UsageError(f"--seed must be a whole number >= 0, got {self.seed!r}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, (int, np.integer)) or self.workers < 1:
            raise UsageError(f"--workers must be a whole number >= 1, got {self.workers!r}")


@dataclass
class Context:
    """What the stages share. Each stage reads earlier fields and fills its own.

    Filled here:
      image_dir, out (OutputDir), config (PipelineConfig), rng (numpy Generator from
      config.seed; prefer ``stage_rng(name)``);
      images: ImageSet (stage "images");
      features: list[Features], one per image (stage "features");
      pairs: (P, 2) int64 pairs that were matched; matches: {(i, j): (K, 2) int64} kept pairs;
      connected: (M,) int64 images in the largest matched group (stage "matching").
    For the later stages (their owners fill them; any type they document):
      two_view, tracks, projective, calibration, metric, exports; and ``extra`` for anything else.
    Book-keeping: timings {stage: seconds}, fingerprints {stage: hex}, cached (stages loaded
    from the cache), summary (what run_pipeline returns, stages may add keys).
    """

    image_dir: Path
    out: OutputDir
    config: PipelineConfig
    rng: np.random.Generator
    images: Any = None
    features: Any = None
    pairs: Any = None
    matches: Any = None
    connected: Any = None
    two_view: Any = None
    tracks: Any = None
    projective: Any = None
    calibration: Any = None
    metric: Any = None
    exports: Any = None
    extra: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    fingerprints: dict = field(default_factory=dict)
    cached: list = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    executor: Any = None

    def map(self, fn: Callable, items, shared: Any = None, stage: str = "tasks") -> list:
        """``[fn(shared, item) for item in items]`` on the run's executor (:mod:`pipeline.parallel`;
        this process alone when there is none)."""
        if self.executor is None:
            from pipeline.parallel import SerialExecutor
            self.executor = SerialExecutor()
        return self.executor.map(fn, items, shared=shared, stage=stage)

    def stage_rng(self, name: str) -> np.random.Generator:
        """A Generator of its own for stage ``name``, seeded by ``(config.seed, name)``.

        Use it rather than ``rng``: a stage's random draws then do not depend on whether an
        earlier stage ran or came from the cache, so a rerun reproduces a fresh run.
        """
        return np.random.default_rng([int(self.config.seed), zlib.crc32(name.encode())])

    def stage_fingerprint(self, name: str, config_part: Any) -> str:
        """Fingerprint of stage ``name``: the previous stage's fingerprint + ``config_part``.

        Stored in ``self.fingerprints[name]`` and returned. Every stage whose result depends on
        a setting (the seed included) should call it with those settings, cached or not, so
        that the caches of the stages after it see the change.
        """
        prev = None
        idx = STAGE_ORDER.index(name) if name in STAGE_ORDER else len(STAGE_ORDER)
        for earlier in reversed(STAGE_ORDER[:idx]):
            if earlier in self.fingerprints:
                prev = self.fingerprints[earlier]
                break
        fp = fingerprint(name, prev, config_part)
        self.fingerprints[name] = fp
        return fp


StageFn = Callable[[Context], None]

# ---------------------------------------------------------------------------- the first stages


def images_stage(ctx: Context) -> None:
    """Load and downscale the images (never cached: decoding is cheap and colours are needed)."""
    ims = images_mod.load_images(ctx.image_dir, max_size=ctx.config.max_size,
                                 colmap_text=bool(getattr(ctx.config, "colmap_text", False)))
    ctx.images = ims
    from pipeline.scale import check_scale_distance
    check_scale_distance(getattr(ctx.config, "scale_distance", None), list(ims.names))  # before any work
    ctx.stage_fingerprint("images", ims.fingerprint_parts())
    ctx.summary.update(
        images=list(ims.names),
        image_size=list(ims.original_size),
        working_size=list(ims.size),
        scale=list(ims.scale),
        skipped=[{"name": n, "reason": r} for n, r in ims.skipped],
    )


def _features_task(max_features: int, item) -> features_mod.Features:
    """One image's features (a task of :mod:`pipeline.parallel`): item = (grey, colour)."""
    grey, colour = item
    return features_mod.extract_features(grey, colour, max_features=max_features)


def features_stage(ctx: Context) -> None:
    """SIFT + RootSIFT per image; cached as ``cache/features.*``."""
    fp = ctx.stage_fingerprint("features", {"max_features": ctx.config.max_features, "v": 2})
    hit = ctx.out.load_stage("features", fp)
    if hit is not None and len(hit[0]["counts"]) == len(ctx.images):
        ctx.features = features_mod.unpack_features(hit[0])
        ctx.cached.append("features")
    else:
        ims = ctx.images
        ctx.features = ctx.map(_features_task, [(ims.grey[k], ims.colour[k]) for k in range(len(ims))],
                               shared=ctx.config.max_features, stage="features")
        ctx.out.save_stage(
            "features", features_mod.pack_features(ctx.features), {"names": ims.names}, fingerprint=fp
        )
    counts = [len(f) for f in ctx.features]
    ctx.summary["features_per_image"] = counts
    log.info(f"features: {int(np.median(counts))} per image (median)")


def matching_stage(ctx: Context) -> None:
    """Pair list, ratio + mutual matching, connectivity check; cached as ``cache/matching.*``."""
    c = ctx.config
    n = len(ctx.images)
    mode = getattr(c, "pairs", "auto")
    if mode == "auto":
        mode = "exhaustive" if n <= c.exhaustive_max else "retrieval"
    if mode == "retrieval":
        ctx.pairs = matching_mod.retrieval_pairs([f.descriptors for f in ctx.features], c.window, seed=c.seed)
    else:
        ctx.pairs = matching_mod.make_pairs(n, n if mode == "exhaustive" else 0, c.window)
    ctx.summary["pair_selection"] = mode
    fp = ctx.stage_fingerprint(
        "matching",
        {"ratio": c.ratio, "exhaustive_max": c.exhaustive_max, "window": c.window,
         "min_pair_matches": c.min_pair_matches, "v": 2,
         # the pairs themselves: how they were chosen is then in the fingerprint whatever the mode
         **({} if mode == "exhaustive" else {"pairs": zlib.crc32(np.ascontiguousarray(ctx.pairs).tobytes())})},
    )
    hit = ctx.out.load_stage("matching", fp)
    if hit is not None:
        ctx.matches = matching_mod.unpack_matches(hit[0])
        ctx.cached.append("matching")
    else:
        ctx.matches = matching_mod.match_pairs(
            [f.descriptors for f in ctx.features], ctx.pairs, ratio=c.ratio,
            min_matches=c.min_pair_matches, names=ctx.images.names, mapper=ctx.map,
        )
        ctx.out.save_stage(
            "matching", matching_mod.pack_matches(ctx.matches), {"n_pairs_tried": len(ctx.pairs)},
            fingerprint=fp,
        )
    ctx.connected = matching_mod.check_connected(len(ctx.images), ctx.matches, ctx.images.names)
    n = [len(m) for m in ctx.matches.values()]
    ctx.summary.update(pairs_tried=int(len(ctx.pairs)), pairs_matched=len(ctx.matches),
                       matches_total=int(sum(n)))
    log.info(f"matching: {len(ctx.matches)} of {len(ctx.pairs)} pairs kept, median {int(np.median(n))} matches")


# ---------------------------------------------------------------------------- the registry

STAGE_ORDER: list[str] = [
    "images", "features", "matching", "two_view", "tracks", "projective", "calibrate", "metric", "export",
    "report",
]
#: The module each later stage is looked up in (it must define ``stage(ctx) -> None``).
PLANNED_MODULES: dict[str, str] = {
    "two_view": "pipeline.two_view",
    "tracks": "pipeline.tracks",
    "projective": "pipeline.projective",
    "calibrate": "pipeline.calibrate",
    "metric": "pipeline.metric",
    "export": "pipeline.export",
    "report": "pipeline.report",
}
_REGISTERED: dict[str, StageFn] = {
    "images": images_stage,
    "features": features_stage,
    "matching": matching_stage,
}


def register_stage(name: str, func: StageFn) -> None:
    """Plug ``func(ctx) -> None`` in as stage ``name`` (one of :data:`STAGE_ORDER`)."""
    if name not in STAGE_ORDER:
        raise ValueError(f"unknown stage {name!r}; stages are {STAGE_ORDER}")
    _REGISTERED[name] = func


def unregister_stage(name: str) -> None:
    """Remove a stage added by :func:`register_stage` (the first three cannot be removed)."""
    if name in ("images", "features", "matching"):
        raise ValueError(f"stage {name!r} is built in")
    _REGISTERED.pop(name, None)


def resolve_stage(name: str) -> StageFn | None:
    """The function of stage ``name``, or None if it is not available in this build."""
    if name in _REGISTERED:
        return _REGISTERED[name]
    module = PLANNED_MODULES.get(name)
    if module is None:
        return None
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:  # the module itself is missing (not one of its imports)
            return None
        raise
    fn = getattr(mod, "stage", None)
    return fn if callable(fn) else None


def verify_result(ctx: Context) -> None:
    """The acceptance checks of :mod:`pipeline.checks` on the metric result, before calibration.json.

    Stores them in ``ctx.extra["checks"]`` (calibration.json and report.html list them). If one
    fails: without ``config.accept_unverified``, writes ``OUT/diagnosis.json`` (every check) and
    raises CalibrationError (exit 7) with one line naming the failed checks; with it, logs a
    warning and lets the run write calibration.json marked ``"verified": false``.
    """
    from pipeline import checks as checks_mod
    from pipeline.errors import ChecksFailedError

    checks = checks_mod.run_checks(ctx)
    ctx.extra["checks"] = checks
    bad = checks_mod.failed(checks)
    ctx.summary["verified"] = not bad
    ctx.summary["failed_checks"] = [c["name"] for c in bad]
    for c in checks:
        log.debug(f"check {c['name']}: value {c['value']}, limit {c['limit']}, "
                  + ("passed" if c["passed"] else "FAILED"))
    if not bad:
        log.info(f"checks: all {len(checks)} passed")
        return
    if getattr(ctx.config, "accept_unverified", False):
        log.warning(f"accepted unverified (--accept-unverified): failed {', '.join(c['name'] for c in bad)}; "
                    "calibration.json is marked \"verified\": false")
        return
    path = ctx.out.write_json(ctx.out.diagnosis_json, {
        "verified": False, "failed": [c["name"] for c in bad], "checks": checks,
        "K": np.asarray(ctx.metric.reconstruction.K, float).tolist(),
        "K_self_calibration": np.asarray(ctx.metric.reconstruction.K_self_calibration, float).tolist(),
        "image_size": [int(v) for v in ctx.images.original_size],
        "assumptions": list(ctx.calibration.assumptions),
        "config": asdict(ctx.config)})
    ctx.summary["timings"] = dict(ctx.timings)
    err = ChecksFailedError(checks_mod.failure_message(bad, path))
    err.summary = ctx.summary
    raise err


def run_pipeline(
    image_dir: str | Path,
    out_dir: str | Path | OutputDir,
    config: PipelineConfig | None = None,
    overwrite: bool = False,
) -> dict:
    """Run every available stage in order; return the run's summary dict.

    ``out_dir`` may be an :class:`OutputDir` already (then ``overwrite`` is ignored). Summary keys
    include images, image_size, working_size, scale, features_per_image, pairs_tried,
    pairs_matched, matches_total, timings ({stage: seconds}), cached (stages reused).

    Raises SfmcalError for every problem a user can act on; also (EXIT_INTERNAL) when the
    calibration stages are not available in this build.
    """
    config = config or PipelineConfig()
    out = out_dir if isinstance(out_dir, OutputDir) else OutputDir(out_dir, overwrite=overwrite)
    ctx = Context(
        image_dir=Path(image_dir), out=out, config=config, rng=np.random.default_rng(config.seed)
    )
    ctx.summary["config"] = asdict(config)
    from pipeline.parallel import SerialExecutor, make_executor
    # the products go to a staging folder and replace the previous ones only when complete: an
    # interrupted or failing run leaves the previous result (the cache is written in place)
    # BLAS on one thread for the whole run: its products are small (the bundle adjustments, the
    # DLTs' SVDs, RANSAC batches), and OpenBLAS's threads made a 1000 x 12 SVD 38 ms instead of
    # 0.12 ms on this loaded 2-core machine (the same bits: docs/BENCHMARKS.md, issue 14); the
    # cores are used by the executor's tasks instead
    with make_executor(config.workers, config.scheduler) as ctx.executor, \
            threadpool_limits(limits=1, user_api="blas"):
        try:
            from sfmcal.calibrate import use_mapper
            # the calibrator's grids and SURFIT triples go to the executor too (same result)
            with out.transaction(), use_mapper(ctx.map if not isinstance(ctx.executor, SerialExecutor) else None):
                _run_stages(ctx)
        finally:
            ctx.summary["parallel"] = ctx.executor.describe()
    ctx.summary["timings"] = dict(ctx.timings)
    ctx.summary["cached"] = list(ctx.cached)
    return ctx.summary


def _run_stages(ctx: Context) -> None:
    from sfmcal.errors import CalibrationError

    out = ctx.out
    for name in STAGE_ORDER:
        fn = resolve_stage(name)
        if fn is None:
            missing = [s for s in STAGE_ORDER[STAGE_ORDER.index(name):] if resolve_stage(s) is None]
            ctx.summary["timings"] = dict(ctx.timings)
            ctx.summary["cached"] = list(ctx.cached)
            err = InternalError(
                f"the stages {', '.join(missing)} are not available in this version of sfmcal yet, "
                f"so no calibration was written; the stages before them ran and are cached in '{out.path}'",
            )
            err.summary = ctx.summary  # what was done, for callers and tests
            raise err
        t0 = time.perf_counter()
        fn(ctx)
        ctx.timings[name] = time.perf_counter() - t0
        if name == "images":
            # the inputs are valid: only now create the folder and take its lock (the previous
            # products stay until this run's are complete)
            out.open()
        log.debug(f"stage {name}: {ctx.timings[name]:.2f} s" + (" (cached)" if name in ctx.cached else ""))
        if name == "metric" and ctx.metric is not None:
            try:
                verify_result(ctx)
            except CalibrationError:
                out.commit()  # diagnosis.json is this run's complete result
                raise
        if name in ("metric", "export") and ctx.metric is not None:
            # calibration.json as soon as the calibration exists, rewritten after the export
            # with its seconds (both into the staging folder: it appears with the other products)
            from pipeline.calibration_json import write_calibration_json
            write_calibration_json(ctx)
