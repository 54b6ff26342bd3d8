"""What a run's stages share: the settings (:class:`PipelineConfig`) and the typed products
(:class:`Context`), one field per stage.

Each stage of :mod:`pipeline.run` is a function from typed inputs to a typed product; the run
keeps the products here, one field each, and nothing else travels between stages. The run's
summary, calibration.json and report.html are built at the end from these fields.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import features as features_mod
from pipeline import images as images_mod
from pipeline import matching as matching_mod
from pipeline.export import Exports
from pipeline.features import Features
from pipeline.images import ImageSet
from pipeline.layout import OutputDir, StageCache, code_fingerprint, fingerprint
from pipeline.matching import Matches
from pipeline.metric import MetricResult
from pipeline.parallel import Executor, Mapper, SerialExecutor, task_rng
from pipeline.projective import ProjectiveResult
from pipeline.tracks import Tracks
from pipeline.two_view import TwoViewResult
from pipeline.choices import MESHES
from pipeline.errors import UsageError
from sfmcal.calibrate import METHODS
from sfmcal.results import CalibrationResult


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
    of the metric bundle adjustment by cluster-robust Wald tests; :mod:`pipeline.distortion`,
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
    pair_streams: each image pair's two-view RANSAC draws from a random stream of its own (default),
    so a pair's geometry does not depend on the other pairs, their order or the engine, and the
    two-view stage runs as tasks on the executor; False (``--single-stream``): one stream for
    all pairs in pair order, in this process, the former default (other samples, so a slightly
    different K): :func:`pipeline.two_view.estimate_two_view`.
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
    pair_streams: bool = True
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


#: the stages of a run in order, each with the module whose code makes its product and the
#: product's type: the code part of its fingerprint (:func:`pipeline.layout.code_fingerprint`)
STAGES: dict[str, tuple[str, Any]] = {
    "images": ("pipeline.images", ImageSet),
    "features": ("pipeline.features", list[Features]),
    "matching": ("pipeline.matching", dict[tuple[int, int], np.ndarray]),
    "two_view": ("pipeline.two_view", TwoViewResult),
    "tracks": ("pipeline.tracks", Tracks),
    "projective": ("pipeline.projective", ProjectiveResult),
    "calibrate": ("pipeline.calibrate", CalibrationResult),
    "metric": ("pipeline.metric", MetricResult),
    "export": ("pipeline.export", Exports),
    "report": ("pipeline.report", Path),
}
STAGE_ORDER: list[str] = list(STAGES)


@dataclass
class Context:
    """A run: where it reads and writes, its settings, and the product of every stage so far.

    image_dir: the input folder; out: the output folder (:class:`OutputDir`); config: the settings.
    The products, None until their stage has run:
      images: :class:`ImageSet` (stage "images");
      features: one :class:`Features` per image (stage "features");
      matches: :class:`Matches`, the pairs tried and kept and the connected images ("matching");
      two_view: :class:`TwoViewResult`, ``{(i, j): PairGeometry}`` ("two_view");
      tracks: :class:`Tracks` ("tracks");
      projective: :class:`ProjectiveResult` ("projective");
      calibration: :class:`CalibrationResult`, working pixels ("calibrate");
      metric: :class:`MetricResult` ("metric"; its ``calibration`` and ``projective`` are those its
      final bundle adjustment started from: the straight-ray ones when distortion was kept);
      checks: the acceptance checks of :mod:`pipeline.checks`, ``[{name, value, limit, passed, ...}]``;
      k_std: calibration.json's ``K_std`` (:func:`pipeline.uncertainty.k_std_document`), None if none;
      exports: :class:`Exports` ("export"); report: the path of report.html ("report").
    Book-keeping: timings {stage: seconds}, fingerprints {stage: hex}, cached (stages loaded from
    the cache), executor (where the per-image and per-pair tasks run), parallel (its record, at the end),
    background ({name: :class:`sfmcal.tasks.Speculative`}: work for the export and report stages
    started when the metric stage ends, :func:`pipeline.run.start_background`).
    """

    image_dir: Path
    out: OutputDir
    config: PipelineConfig
    images: ImageSet | None = None
    features: list[Features] | None = None
    matches: Matches | None = None
    two_view: TwoViewResult | None = None
    tracks: Tracks | None = None
    projective: ProjectiveResult | None = None
    calibration: CalibrationResult | None = None
    metric: MetricResult | None = None
    checks: list[dict] | None = None
    k_std: dict | None = None
    exports: Exports | None = None
    report: Path | None = None
    timings: dict[str, float] = field(default_factory=dict)
    fingerprints: dict[str, str] = field(default_factory=dict)
    cached: list[str] = field(default_factory=list)
    executor: Executor | None = None
    parallel: dict | None = None
    background: dict = field(default_factory=dict)

    @property
    def map(self) -> Mapper:
        """``map(fn, items, shared=None, stage="tasks")``: ``[fn(shared, item) for item in items]``
        on the run's executor (:mod:`pipeline.parallel`; this process alone when there is none)."""
        if self.executor is None:
            self.executor = SerialExecutor()
        return self.executor.map

    def stage_rng(self, name: str) -> np.random.Generator:
        """A Generator of its own for stage ``name``, seeded by ``(config.seed, name)``
        (:func:`pipeline.parallel.task_rng`): a stage's random draws then do not depend on whether
        an earlier stage ran or came from the cache, so a rerun reproduces a fresh run."""
        return task_rng(self.config.seed, name)

    def stage_fingerprint(self, name: str, settings: Any) -> str:
        """Fingerprint of stage ``name``: the previous stage's fingerprint, ``settings`` (what of the
        configuration the stage's product depends on) and the stage's code
        (:func:`pipeline.layout.code_fingerprint` of its :data:`STAGES` entry). Stored in
        ``self.fingerprints[name]`` and returned; every stage calls it, cached or not, so that the
        keys of the stages after it see a change."""
        idx = STAGE_ORDER.index(name)
        prev = next((self.fingerprints[e] for e in reversed(STAGE_ORDER[:idx]) if e in self.fingerprints), None)
        module, product_type = STAGES[name]
        fp = fingerprint(name, prev, settings, code_fingerprint(module, product_type))
        self.fingerprints[name] = fp
        return fp

    def cache(self, name: str, settings: Any) -> StageCache:
        """The cache entry of stage ``name`` under :meth:`stage_fingerprint` (a hit is recorded in
        ``self.cached``)."""
        key = self.stage_fingerprint(name, settings)
        return StageCache(self.out, name, key, STAGES[name][1], on_hit=lambda: self.cached.append(name))
