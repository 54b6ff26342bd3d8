"""The robustness corpus of issue 11: rendered scenes with exact ground truth, calibrated end to end.

``sfmcal experiment corpus -o DIR`` draws :data:`DEFAULT_SCENES` scene specifications from one
master seed (:func:`make_specs`), renders each with the sample-scene ray caster
(:mod:`pipeline.sample_scene`: the same calibration box, other textures, other cameras) and runs
the whole pipeline on it (``PipelineConfig(mesh="none")``, the matches as SIFT gives them), then
measures the final K and ``K_self_calibration`` against the truth. Layout::

    DIR/corpus.json               meta + one result row per scene (rewritten after every scene)
    DIR/corpus.md                 the table (pipeline.experiments.corpus_table) and the pass count
    DIR/scene_XX/images/view_NN.png
    DIR/scene_XX/ground_truth.json  the sample set's format + "spec" (what was drawn)
    DIR/scene_XX/scene_par.txt    the same in Middlebury form: ``sfmcal bench DIR/scene_XX`` reads it
    DIR/scene_XX/out/             the pipeline's output folder

What a scene draws (:func:`scene_spec`, from ``numpy.random.default_rng([master_seed, index])``,
so scene i does not depend on how many scenes are asked for):

- the texture seed (``pipeline.sample_scene.build_scene(seed)``);
- the image size, 800x600 or 1024x768;
- K: fx/fy uniform in [0.97, 1.03] and fx, fy both in [0.6, 2] x the width; the principal
  point off the image centre ((w - 1) / 2, (h - 1) / 2) by up to 5 % of the width and of the
  height (uniform); zero skew;
- the camera path type, fixed by the scene's index (:data:`PATH_CYCLE`: 3 orbit, 3 level
  walk-arounds, 2 arc, 2 sideways in every 10), and its poses
  (:mod:`pipeline.experiments.camera_paths`) at a distance of 2.7 focal lengths (in image widths)
  in metres ±10 %, within [1.8, 5.5] m, so the scene fills a similar part of every image;
- 8-12 views.

Rendering is cached: a scene whose ``ground_truth.json`` equals the one this spec gives and whose
images are all there is not rendered again, so a rerun only reruns the pipeline.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import sample_scene as ss
from pipeline.experiments.camera_paths import NEAR_CRITICAL, camera_path
from pipeline.experiments.corpus_table import corpus_markdown, within_limits
from pipeline.layout import MANIFEST_NAME, atomic_write, fingerprint
from pipeline.log import get_logger
from pipeline.ground_truth_errors import focal_error_percent, principal_point_error_px
from pipeline.run import PipelineConfig, run_pipeline
from pipeline.errors import EXIT_INTERNAL, OutputError, UsageError, exit_code, user_message
from sfmcal.errors import SfmcalError
from sfmcal.stratified import rotation_axis_spread

log = get_logger("corpus")

DEFAULT_SCENES = 20
DEFAULT_SEED = 0
#: Path type of scene i: PATH_CYCLE[i % 10].
PATH_CYCLE = ("orbit", "walkaround-level", "arc", "walkaround-level", "sideways",
              "orbit", "walkaround-level", "arc", "orbit", "sideways")
SIZES = ((800, 600), (1024, 768))
FOCAL_RANGE = (0.6, 2.0)  # fx and fy, in image widths
ASPECT_RANGE = (0.97, 1.03)  # fx / fy
PP_OFFSET = 0.05  # of the width (cx) and of the height (cy)
VIEWS_RANGE = (8, 12)  # inclusive
DISTANCE_PER_FOCAL = 2.7  # metres per focal length in image widths
DISTANCE_RANGE = (1.8, 5.5)
SUPERSAMPLE = 2
#: Bump when the renderer or the ground-truth format changes: every scene is rendered again.
RENDER_VERSION = 1


class NumberedSet:
    """``name`` (``<PREFIX>_XX`` from ``index``) and ``n_views`` (the number of ``poses``) of a
    corpus's scene or set specification."""

    PREFIX = "scene"

    @property
    def name(self) -> str:
        return f"{self.PREFIX}_{self.index:02d}"

    @property
    def n_views(self) -> int:
        return len(self.poses)


@dataclass(frozen=True)
class SceneSpec(NumberedSet):
    """One scene of the corpus.

    index: position in the corpus (``scene_XX``); master_seed: the corpus's seed; seed: texture
    seed; path: camera path type; image_size: (w, h); K: (3, 3); distance: metres from the
    target; poses: n_views pairs (R (3, 3) world-to-camera, t (3,)).
    """

    index: int
    master_seed: int
    seed: int
    path: str
    image_size: tuple
    K: np.ndarray
    distance: float
    poses: tuple

    @property
    def near_critical(self) -> bool:
        return self.path in NEAR_CRITICAL

    def axis_spread(self) -> float:
        """Second singular value of the true rotation axes (:func:`sfmcal.stratified.rotation_axis_spread`)."""
        return float(rotation_axis_spread(np.array([R for R, _ in self.poses]))[1])

    def ground_truth(self) -> dict:
        """The scene's ground_truth.json (the sample set's keys plus ``spec``)."""
        w, h = self.image_size
        return {
            "image_size": [int(w), int(h)],
            "K": self.K.tolist(),
            "images": [{"name": f"view_{i:02d}.png", "R": R.tolist(), "t": t.tolist(), "center": (-R.T @ t).tolist()}
                       for i, (R, t) in enumerate(self.poses)],
            "generator": f"sfmcal experiment corpus -o DIR --seed {self.master_seed} --only {self.index}"
            + (f" --scenes {self.index + 1}" if self.index >= DEFAULT_SCENES else ""),
            "seed": int(self.seed),
            "conventions": "x ~ K [R | t] X, R world-to-camera, center = -R^T t; pixel origin at the "
            "centre of the top-left pixel; world: box vertex at the origin, z up, metres",
            "spec": {"index": self.index, "master_seed": self.master_seed, "path": self.path,
                     "near_critical": self.near_critical, "n_views": self.n_views, "distance": self.distance,
                     "rotation_axis_spread": self.axis_spread(), "supersample": SUPERSAMPLE,
                     "render_version": RENDER_VERSION},
        }


def draw_K(rng: np.random.Generator, size) -> np.ndarray:
    """K (3, 3) for an image of ``size`` (w, h) in the corpus's ranges (module docstring)."""
    w, h = size
    aspect = rng.uniform(*ASPECT_RANGE)  # fx / fy
    lo, hi = FOCAL_RANGE
    fx = w * rng.uniform(max(lo, lo * aspect), min(hi, hi * aspect))  # so that fy is in range too
    fy = fx / aspect
    cx = (w - 1) / 2 + w * rng.uniform(-PP_OFFSET, PP_OFFSET)
    cy = (h - 1) / 2 + h * rng.uniform(-PP_OFFSET, PP_OFFSET)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scene_spec(master_seed: int, index: int) -> SceneSpec:
    """Scene ``index`` of the corpus of ``master_seed`` (deterministic)."""
    rng = np.random.default_rng([int(master_seed), int(index)])
    seed = int(rng.integers(2**31))
    size = SIZES[int(rng.integers(len(SIZES)))]
    K = draw_K(rng, size)
    n_views = int(rng.integers(VIEWS_RANGE[0], VIEWS_RANGE[1] + 1))
    f_widths = np.sqrt(K[0, 0] * K[1, 1]) / size[0]
    distance = float(np.clip(DISTANCE_PER_FOCAL * f_widths * rng.uniform(0.9, 1.1), *DISTANCE_RANGE))
    path = PATH_CYCLE[index % len(PATH_CYCLE)]
    poses = tuple(camera_path(path, rng, n_views, distance))
    return SceneSpec(int(index), int(master_seed), seed, path, size, K, distance, poses)


def make_specs(master_seed: int = DEFAULT_SEED, n_scenes: int = DEFAULT_SCENES) -> list:
    """The corpus: ``n_scenes`` :class:`SceneSpec`, scene i = ``scene_spec(master_seed, i)``."""
    return [scene_spec(master_seed, i) for i in range(n_scenes)]


# ------------------------------------------------------------------------------- rendering


def _jsonable(doc: dict) -> dict:
    return json.loads(json.dumps(doc))


def is_rendered(spec: SceneSpec, scene_dir: Path) -> bool:
    """Whether ``scene_dir`` holds this spec's ground truth and all its images."""
    gt_path = Path(scene_dir) / "ground_truth.json"
    try:
        gt = json.loads(gt_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if gt != _jsonable(spec.ground_truth()):
        return False
    return all((Path(scene_dir) / "images" / im["name"]).is_file() for im in gt["images"])


def middlebury_par(gt: dict) -> str:
    """The ground truth as a Middlebury ``_par.txt`` (``pipeline.datasets.read_middlebury``)."""
    K = np.asarray(gt["K"]).ravel()
    lines = [str(len(gt["images"]))]
    for im in gt["images"]:
        nums = np.concatenate([K, np.asarray(im["R"]).ravel(), np.asarray(im["t"])])
        lines.append(im["name"] + " " + " ".join(repr(float(v)) for v in nums))
    return "\n".join(lines) + "\n"


def write_ground_truth(scene_dir: Path, gt: dict) -> None:
    """``scene_dir/scene_par.txt`` (Middlebury, for ``sfmcal bench``) and ``ground_truth.json``
    (the sample set's format), each written atomically; the latter last, as it marks the render done."""
    with atomic_write(Path(scene_dir) / "scene_par.txt", "w") as fh:
        fh.write(middlebury_par(gt))
    with atomic_write(Path(scene_dir) / "ground_truth.json", "w") as fh:
        fh.write(json.dumps(gt, indent=2) + "\n")


def render_into(spec, set_dir: Path, write_view, what: str, force: bool = False,
                build=ss.build_scene) -> float | None:
    """Render a set of any corpus into ``set_dir`` (images/, ground_truth.json, scene_par.txt),
    unless it is there (:func:`is_rendered`) or ``force``.

    spec: a spec with ``seed``, ``poses``, ``name`` and ``ground_truth()``; write_view(scene, k,
    path, R, t): renders view k (of ``build(spec.seed)``, by default the sample scene
    :func:`pipeline.sample_scene.build_scene`) and writes it to path, atomically; what: the log line's words. The images are written first and the ground truth
    last, so an interrupted render is redone. Returns the seconds it took, or None (cached).
    """
    set_dir = Path(set_dir)
    if not force and is_rendered(spec, set_dir):
        return None
    t0 = time.perf_counter()
    images = set_dir / "images"
    try:
        images.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"cannot create {images}: {err}; choose another -o")
    scene = build(spec.seed)
    gt = spec.ground_truth()
    for k, (im, (R, t)) in enumerate(zip(gt["images"], spec.poses)):
        write_view(scene, k, images / im["name"], R, t)
    write_ground_truth(set_dir, gt)
    seconds = time.perf_counter() - t0
    log.info(f"{what}: {spec.name} rendered in {seconds:.1f} s")
    return seconds


def render_scene(spec: SceneSpec, scene_dir: Path, force: bool = False) -> float | None:
    """Render ``spec`` into ``scene_dir`` by :func:`render_into` (the pinhole renderer at K)."""
    def write_view(scene, k, path, R, t):
        image, _, _ = ss.render(scene, spec.K, R, t, spec.image_size, SUPERSAMPLE)
        ss.write_png(path, image)

    return render_into(spec, scene_dir, write_view, f"corpus ({spec.n_views} views, {spec.path})", force)


# ------------------------------------------------------------------------------- running


def _fresh_output(out: Path) -> None:
    """Remove a previous pipeline output folder (only if sfmcal wrote it: it has the manifest)."""
    if not out.exists():
        return
    if not (out / MANIFEST_NAME).is_file() and any(out.iterdir()):
        raise OutputError(f"{out} exists and was not written by sfmcal; move it away and rerun")
    shutil.rmtree(out)


def measure(K_est, K_true) -> dict:
    """Focal error % (mean, fx, fy) and principal-point error px of a (3, 3) K against the truth."""
    fe = focal_error_percent(np.asarray(K_est, float), np.asarray(K_true, float))
    return {"focal": fe.mean, "fx": fe.fx, "fy": fe.fy,
            "pp": principal_point_error_px(np.asarray(K_est, float), np.asarray(K_true, float))}


def base_row(spec: SceneSpec) -> dict:
    """The result row's description of the scene (no result yet)."""
    return {"scene": spec.name, "index": spec.index, "seed": spec.seed, "path": spec.path,
            "near_critical": spec.near_critical, "image_size": list(spec.image_size), "n_views": spec.n_views,
            "K_true": spec.K.tolist(), "axis_spread_true": spec.axis_spread(),
            "spec_fingerprint": fingerprint(_jsonable(spec.ground_truth()))}


def run_recorded(images: Path, out: Path, config: PipelineConfig, row: dict) -> dict | None:
    """Run the pipeline on ``images`` into ``out``; its calibration.json, or None with the failure
    recorded in ``row`` (``exit_code``, ``error``): a :class:`SfmcalError`, or any other exception
    as an internal error (exit code 1); KeyboardInterrupt is not caught."""
    try:
        run_pipeline(images, out, config, overwrite=True)
        return json.loads((out / "calibration.json").read_text(encoding="utf-8"))
    except SfmcalError as err:
        row.update(exit_code=exit_code(err), error=" ".join(user_message(err).split()))
    except Exception as err:  # a bug: recorded, the corpus goes on
        row.update(exit_code=EXIT_INTERNAL, error=f"internal error: {type(err).__name__}: {' '.join(str(err).split())}")
    return None


def run_scene(spec: SceneSpec, scene_dir: Path, config: PipelineConfig | None = None,
              reuse_cache: bool = False) -> dict:
    """Run the pipeline on a rendered scene; return its result row.

    ``scene_dir/out`` is removed first (a fresh run: honest seconds, no stale stage cache) unless
    ``reuse_cache``. A :class:`SfmcalError` is recorded (``exit_code``, ``error``), as is any other
    exception (exit code 1, an internal error); KeyboardInterrupt is not caught.
    """
    config = config or PipelineConfig(mesh="none")
    scene_dir = Path(scene_dir)
    out = scene_dir / "out"
    if not reuse_cache:
        _fresh_output(out)
    row = base_row(spec)
    t0 = time.perf_counter()
    doc = run_recorded(scene_dir / "images", out, config, row)
    if doc is not None:
        final = measure(doc["K"], spec.K)
        row.update(exit_code=0, K=doc["K"], K_self_calibration=doc.get("K_self_calibration"),
                   focal_error_percent=final["focal"], fx_error_percent=final["fx"], fy_error_percent=final["fy"],
                   pp_error_px=final["pp"], assumptions=list(doc.get("assumptions") or []),
                   registered=int(doc.get("n_images", 0)), points=doc.get("points"),
                   axis_spread_estimated=(doc.get("rotation_axis_spread") or [None, None])[1],
                   warnings=list(doc.get("warnings") or []), homography_pairs=doc.get("homography_pairs"))
        if doc.get("K_self_calibration") is not None:
            selfcal = measure(doc["K_self_calibration"], spec.K)
            row.update(self_focal_error_percent=selfcal["focal"], self_pp_error_px=selfcal["pp"])
    row["seconds"] = time.perf_counter() - t0
    row["within_limits"] = within_limits(row)
    return row


# ------------------------------------------------------------------------------- the corpus


def git_commit() -> str | None:
    """``git rev-parse HEAD`` of the project's checkout, or None."""
    try:
        res = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if res.returncode != 0:
        return None
    return res.stdout.strip() or None


def run_meta(command: str, machine: str) -> dict:
    """The start of a corpus document's meta: the command, commit, machine, date (UTC) and load
    average at the start."""
    return {"command": command, "commit": git_commit(), "machine": machine,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "load_average_start": os.getloadavg()[0]}


def check_master_seed(doc: dict, path: Path, master_seed: int, default: int) -> None:
    """Raise OutputError unless the corpus document ``doc`` (read from ``path``) is of the corpus
    ``master_seed`` (a document without one is of ``default``): the rows of two corpora are not
    mixed in one folder."""
    meta = doc.get("meta") if isinstance(doc, dict) else None
    seed = meta.get("master_seed", default) if isinstance(meta, dict) else default
    if seed != master_seed:
        raise OutputError(f"{path} holds the corpus of seed {seed}, not {master_seed}; choose another -o")


def rendered_sets(todo: list, spec_of, render, out_dir: Path, render_only: bool):
    """Render (cached) the sets ``todo`` (indices) in order: ``spec_of(i)`` the spec, ``render(spec,
    folder)`` its renderer (returns seconds). Yields (index, spec, folder, render seconds) of each
    set once rendered, to be run (nothing when ``render_only``)."""
    for i in todo:
        spec = spec_of(i)
        set_dir = out_dir / spec.name
        rs = render(spec, set_dir)
        if not render_only:
            yield i, spec, set_dir, rs


def parse_only(text: str | None, n_scenes: int) -> list:
    """``"3,7"`` -> [3, 7] (scene indices, each < n_scenes); None or '' -> all."""
    if not text:
        return list(range(n_scenes))
    try:
        idx = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise UsageError(f"bad --only {text!r}: give comma-separated scene numbers, e.g. 3,7")
    bad = [i for i in idx if not 0 <= i < n_scenes]
    if bad or not idx:
        raise UsageError(f"--only {text!r}: scene numbers must be 0-{n_scenes - 1}")
    return idx


def _previous_rows(corpus_json: Path, specs: list) -> dict:
    """Rows of an earlier corpus.json whose scene spec is unchanged, by index."""
    try:
        rows = json.loads(corpus_json.read_text(encoding="utf-8"))["scenes"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    fps = {s.index: fingerprint(_jsonable(s.ground_truth())) for s in specs}
    return {r["index"]: r for r in rows if fps.get(r.get("index")) == r.get("spec_fingerprint")}


def write_results(out_dir: Path, rows: list, meta: dict) -> None:
    """DIR/corpus.json and DIR/corpus.md (atomic)."""
    rows = sorted(rows, key=lambda r: r["index"])
    with atomic_write(out_dir / "corpus.json", "w") as fh:
        fh.write(json.dumps({"meta": meta, "scenes": rows}, indent=2) + "\n")
    with atomic_write(out_dir / "corpus.md", "w") as fh:
        fh.write(corpus_markdown(rows, meta))


def run_corpus(out_dir, n_scenes: int = DEFAULT_SCENES, master_seed: int = DEFAULT_SEED, only=None,
               render_only: bool = False, reuse_cache: bool = False, command: str = "",
               machine: str = "") -> list:
    """Render (cached) and run the scenes ``only`` (indices; None: all) of the corpus.

    Rows of scenes not run now are kept from an earlier DIR/corpus.json when their spec is
    unchanged. corpus.json and corpus.md are rewritten after every scene. Returns all rows
    (none with ``render_only``).
    """
    out_dir = Path(out_dir)
    specs = make_specs(master_seed, n_scenes)
    todo = list(range(n_scenes)) if only is None else list(only)
    rows = {} if render_only else _previous_rows(out_dir / "corpus.json", specs)
    meta = {"command": command, "commit": git_commit(), "machine": machine, "master_seed": int(master_seed),
            "n_scenes": int(n_scenes), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "load_average_start": os.getloadavg()[0], "complete": False}
    t0 = time.perf_counter()
    for i in todo:
        spec = specs[i]
        scene_dir = out_dir / spec.name
        render_seconds = render_scene(spec, scene_dir)
        if render_only:
            continue
        row = run_scene(spec, scene_dir, reuse_cache=reuse_cache)
        row.update(render_seconds=render_seconds, commit=meta["commit"])
        rows[i] = row
        state = (f"focal {row['focal_error_percent']:.3f} %, pp {row['pp_error_px']:.2f} px" if row["exit_code"] == 0
                 else f"exit {row['exit_code']}: {row['error']}")
        log.info(f"corpus: {spec.name} ({spec.path}): {state}, {'pass' if row['within_limits'] else 'FAIL'}, "
                 f"{row['seconds']:.1f} s")
        write_results(out_dir, list(rows.values()), {**meta, "wall_seconds": time.perf_counter() - t0})
    if render_only:
        return []
    meta.update(complete=True, wall_seconds=time.perf_counter() - t0, load_average_end=os.getloadavg()[0])
    write_results(out_dir, list(rows.values()), meta)
    return sorted(rows.values(), key=lambda r: r["index"])
