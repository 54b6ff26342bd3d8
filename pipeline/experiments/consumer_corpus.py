"""Consumer-camera stand-ins (issue 17): rendered sets that imitate a consumer zoom camera's JPEGs,
run through ``sfmcal run`` with its defaults and judged by issue 17's acceptance.

Issue 17's real set (11 photos, 2832x2128 downscaled to 1024 wide, f ~ 1051 px at that size, a
zoom lens with some distortion, JPEG) is not available; the project is measured on held-out
consumer-camera sets. This corpus is the closest stand-in we can make. ``sfmcal experiment
consumer -o DIR`` renders :data:`N_SETS` sets (cached) and runs ``sfmcal run IMAGES -o OUT
--mesh none -v`` on each in a subprocess (the command's own exit code and log; ``--mesh none``
does not change K). Layout::

    DIR/consumer.json              meta + one result row per set (rewritten after every set)
    DIR/consumer.md                the table and the verdicts
    DIR/set_XX/images/view_NN.jpg  the JPEGs
    DIR/set_XX/ground_truth.json   the corpus's format (K, poses of the saved images) + "distortion",
                                   "spec" (everything drawn); scene_par.txt: K and poses, Middlebury
    DIR/set_XX/out/                the run's output folder (calibration.json or diagnosis.json)
    DIR/set_XX/run.log             the run's stderr (``-v``)

What a set draws (:func:`consumer_spec`, ``numpy.random.default_rng([MASTER_SEED, index])``):

- the texture seed of the sample scene (:func:`pipeline.sample_scene.build_scene`);
- the camera: a 4:3 sensor rendered at :data:`RENDER_SIZE` (2048x1536: 2832x2128 was 2x slower
  per view with the numpy ray caster, and the image is downscaled to 1024 anyway); square pixels
  (fx = fy, as consumer cameras); a zoom setting: the focal length uniform in
  :data:`FOCAL_RANGE` image widths; the principal point off the centre by up to
  :data:`PP_OFFSET` of the width and of the height; zero skew;
- the lens: k1 uniform in :data:`K1_RANGE`, and for half the sets a k2 in :data:`K2_RANGE`
  (HZ §7.4's ``u_d = u (1 + k1 r^2 + k2 r^4)``, u normalised);
- the sensor: vignetting (the brightness times ``1 - v rho^2``, rho the distance from the centre
  over the half diagonal, v in :data:`VIGNETTING_RANGE`) and Gaussian noise of
  :data:`NOISE_RANGE` grey levels at the full resolution, then the camera's JPEG
  (:data:`CAMERA_QUALITY`);
- the delivery (:data:`DELIVERY`, by the set's index): ``downscaled`` — the camera JPEG decoded,
  downscaled to 1024 wide (``cv2.INTER_AREA``) and saved again as JPEG at a quality in
  :data:`JPEG_QUALITY` (what the issue's user did); ``camera`` — the camera JPEG itself at
  2048x1536, which ``sfmcal run`` downscales by its own ``--max-size`` (1600) path;
- the hand-held path, fixed by the index (:data:`PATH_CYCLE`; the level walk-arounds are
  near-critical), its poses by :func:`pipeline.experiments.camera_paths.camera_path` at the
  robustness corpus's distance for the focal length; 8-14 views.

Set :data:`ISSUE_SET` is given like the issue's: 11 views, f = 1051 px at 1024 wide, a hand-held
level walk-around (how a user photographs an object); its lens and sensor are drawn as above.
The sets :data:`JITTER_SETS` add what a hand-held consumer camera does between shots: f moves by
focus breathing (sd :data:`JITTER_F` relative) and the principal point by optical image
stabilisation (sd :data:`JITTER_PP` of the width); they are judged against the nominal K.

The pinhole image is ray cast by the sample-scene renderer (supersample 1 at 2048 wide: the
downscale to 1024 averages 2x2) on a canvas widened by the lens's largest border displacement and
warped through the lens with the distortion corpus's maps
(:func:`pipeline.experiments.distortion_corpus.distortion_maps`). The ground truth is K of the
saved images: for ``downscaled`` sets the render's K mapped by the pixel-centre convention of
:mod:`pipeline.images` (``x' = (x + 0.5) s - 0.5``); k1, k2 are unchanged (normalised coordinates).

The verdict per set (:func:`verdict`) is issue 17's acceptance: ``calibrated`` (exit 0, focal
error — the mean of the fx and fy errors, as the issue's 29 % — within :data:`FOCAL_LIMIT_PERCENT`
and the aspect ratio fx/fy within :data:`ASPECT_LIMIT_PERCENT` of 1), ``refused`` (exit 7 with
diagnosis.json), ``CONFIDENT WRONG K`` (exit 0 outside the limits: what must never happen), or
``other exit N`` (another failure, not the acceptance's).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline import sample_scene as ss
from pipeline.experiments.camera_paths import NEAR_CRITICAL, camera_path
from pipeline.experiments.corpus import (
    DISTANCE_PER_FOCAL,
    DISTANCE_RANGE,
    NumberedSet,
    _fresh_output,
    check_master_seed,
    measure,
    render_into,
    rendered_sets,
    run_meta,
)
from pipeline.experiments.distortion_corpus import (_margin, _peer_cell, distortion_maps, lens_ground_truth, meta_line,
                                                    peer_row)
from pipeline.layout import atomic_write
from pipeline.log import get_logger
from pipeline.errors import OutputError

log = get_logger("consumer-corpus")

N_SETS = 13
MASTER_SEED = 17
#: the set given like issue 17's: 11 views, f = 1051 px at 1024 wide, a hand-held level walk-around
ISSUE_SET = 10
ISSUE_F_WIDTHS = 1051.0 / 1024.0
ISSUE_VIEWS = 11
#: sets whose K moves a little from shot to shot, as a hand-held consumer camera's does: focus
#: breathing (f) and optical image stabilisation (the principal point); the ground truth's K is
#: the nominal one, the per-shot K are in its "spec"
JITTER_SETS = frozenset({11, 12})
JITTER_F = 0.003  # standard deviation of f / f
JITTER_PP = 0.003  # standard deviation of the principal point, in image widths
RENDER_SIZE = (2048, 1536)
#: a ``downscaled`` set's images over the render (2048 -> 1024 wide)
DELIVERED_SCALE = 0.5
FOCAL_RANGE = (0.7, 1.6)  # image widths (a 2.3x zoom)
PP_OFFSET = 0.03  # of the width (cx) and of the height (cy)
K1_RANGE = (-0.15, 0.05)
K2_RANGE = (-0.02, 0.04)
VIEWS_RANGE = (8, 14)  # inclusive
VIGNETTING_RANGE = (0.0, 0.35)
NOISE_RANGE = (0.5, 2.5)  # grey levels (of 255), per pixel of the full-resolution image
CAMERA_QUALITY = (85, 95)
JPEG_QUALITY = (60, 95)
#: path type of set i: PATH_CYCLE[i % len]
PATH_CYCLE = ("orbit", "arc", "walkaround-level", "sideways", "orbit", "arc", "walkaround-level", "orbit",
              "sideways", "arc")
#: delivery of set i: "camera" for these indices, "downscaled" otherwise
CAMERA_DELIVERY = frozenset({3, 8})
RENDER_VERSION = 1
#: issue 17's acceptance
FOCAL_LIMIT_PERCENT = 3.0
ASPECT_LIMIT_PERCENT = 1.0


@dataclass(frozen=True)
class ConsumerSpec(NumberedSet):
    """One set: index, texture seed, path, delivery, the render's K (at ``render_size``), k1, k2,
    the sensor (vignetting, noise), the JPEG qualities (camera, delivered; None for ``camera``),
    poses; ``render_size`` is :data:`RENDER_SIZE` (tests render smaller: :func:`at_render_size`)."""

    index: int
    seed: int
    path: str
    delivery: str
    K_render: np.ndarray
    k1: float
    k2: float
    vignetting: float
    noise: float
    camera_quality: int
    jpeg_quality: int | None
    distance: float
    poses: tuple
    render_size: tuple = RENDER_SIZE
    #: per-shot multipliers and shifts (n_views, 3): f (1 + df), cx + dx w, cy + dy w; None: none
    jitter: np.ndarray | None = None
    #: the corpus's master seed (:data:`MASTER_SEED` unless ``--seed`` drew another corpus)
    master_seed: int = MASTER_SEED
    PREFIX = "set"

    @property
    def scale(self) -> float:
        """Delivered over rendered size (1 for ``camera``)."""
        return DELIVERED_SCALE if self.delivery == "downscaled" else 1.0

    @property
    def image_size(self) -> tuple:
        """(w, h) of the saved images."""
        return tuple(int(round(v * self.scale)) for v in self.render_size)

    @property
    def K(self) -> np.ndarray:
        """K of the saved images (pixel-centre convention of :mod:`pipeline.images`)."""
        return _rescale(self.K_render, self.scale)

    def view_K_render(self, k: int) -> np.ndarray:
        """K of shot ``k`` at the render size (the nominal K unless the set has :data:`JITTER_SETS`' jitter)."""
        K = self.K_render.copy()
        if self.jitter is not None:
            df, dx, dy = self.jitter[k]
            K[0, 0] *= 1 + df
            K[1, 1] *= 1 + df
            K[0, 2] += dx * self.render_size[0]
            K[1, 2] += dy * self.render_size[0]
        return K

    def ground_truth(self) -> dict:
        details = {"index": self.index, "master_seed": self.master_seed, "path": self.path,
                   "near_critical": self.path in NEAR_CRITICAL, "delivery": self.delivery,
                   "render_size": list(self.render_size), "K_render": self.K_render.tolist(),
                   "vignetting": self.vignetting, "noise_grey_levels": self.noise,
                   "camera_jpeg_quality": self.camera_quality, "jpeg_quality": self.jpeg_quality,
                   "distance": self.distance, "n_views": self.n_views, "render_version": RENDER_VERSION}
        if self.jitter is not None:
            details["per_shot_K"] = [_rescale(self.view_K_render(k), self.scale).tolist() for k in range(self.n_views)]
        seed = "" if self.master_seed == MASTER_SEED else f" --seed {self.master_seed}"
        return lens_ground_truth(self, "jpg", f"sfmcal experiment consumer -o DIR --only {self.index}{seed}", details)


def _rescale(K: np.ndarray, s: float) -> np.ndarray:
    """K of an image resized by ``s``: ``x' = (x + 0.5) s - 0.5`` (:meth:`pipeline.images.ImageSet._affine`)."""
    A = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5], [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, float)


def at_render_size(spec: "ConsumerSpec", size) -> "ConsumerSpec":
    """The same set rendered at ``size`` (w, h) of the same aspect (K_render rescaled): for tests."""
    return dataclasses.replace(spec, K_render=_rescale(spec.K_render, size[0] / spec.render_size[0]),
                               render_size=tuple(size))


def consumer_spec(index: int, master_seed: int = MASTER_SEED) -> ConsumerSpec:
    """Set ``index`` of the corpus ``master_seed`` (deterministic: ``default_rng([master_seed, index])``;
    module docstring). Another master seed draws another corpus of the same families: the sets a
    constant tuned on the default one has not seen."""
    rng = np.random.default_rng([int(master_seed), int(index)])
    seed = int(rng.integers(2**31))
    w, h = RENDER_SIZE
    f_widths = float(rng.uniform(*FOCAL_RANGE))
    if index == ISSUE_SET:
        f_widths = ISSUE_F_WIDTHS
    f = f_widths * w
    K = np.array([[f, 0.0, (w - 1) / 2 + w * rng.uniform(-PP_OFFSET, PP_OFFSET)],
                  [0.0, f, (h - 1) / 2 + h * rng.uniform(-PP_OFFSET, PP_OFFSET)], [0.0, 0.0, 1.0]])
    k1 = float(rng.uniform(*K1_RANGE))
    k2 = float(rng.uniform(*K2_RANGE)) if rng.random() < 0.5 else 0.0
    vignetting = float(rng.uniform(*VIGNETTING_RANGE))
    noise = float(rng.uniform(*NOISE_RANGE))
    camera_quality = int(rng.integers(CAMERA_QUALITY[0], CAMERA_QUALITY[1] + 1))
    jpeg_quality = int(rng.integers(JPEG_QUALITY[0], JPEG_QUALITY[1] + 1))
    n_views = int(rng.integers(VIEWS_RANGE[0], VIEWS_RANGE[1] + 1))
    if index == ISSUE_SET:
        n_views = ISSUE_VIEWS
    distance = float(np.clip(DISTANCE_PER_FOCAL * f_widths * rng.uniform(0.9, 1.1), *DISTANCE_RANGE))
    path = "walkaround-level" if index == ISSUE_SET else PATH_CYCLE[index % len(PATH_CYCLE)]
    poses = tuple(camera_path(path, rng, n_views, distance))
    delivery = "camera" if index in CAMERA_DELIVERY else "downscaled"
    jitter = None
    if index in JITTER_SETS:
        jitter = rng.normal(0.0, 1.0, (n_views, 3)) * np.array([JITTER_F, JITTER_PP, JITTER_PP])
    return ConsumerSpec(int(index), seed, path, delivery, K, k1, k2, vignetting, noise, camera_quality,
                        jpeg_quality if delivery == "downscaled" else None, distance, poses, jitter=jitter,
                        master_seed=int(master_seed))


# ------------------------------------------------------------------------------- rendering


def _vignette(size, amount: float) -> np.ndarray:
    """(h, w) gain ``1 - amount rho^2``, rho the distance from the image centre over the half diagonal."""
    w, h = size
    J, I = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rho2 = ((J - (w - 1) / 2) ** 2 + (I - (h - 1) / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    return 1.0 - amount * rho2


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """(h, w, 3) uint8 RGB -> JPEG bytes (OpenCV, ``IMWRITE_JPEG_QUALITY``)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover
        raise OutputError("could not encode a JPEG")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def render_view(scene, spec: ConsumerSpec, R, t, rng: np.random.Generator, K_render=None) -> bytes:
    """One delivered view as JPEG bytes: pinhole render at ``K_render`` (default: the set's), lens,
    vignetting, noise, camera JPEG, then (``downscaled``) INTER_AREA to the delivered size and JPEG again."""
    size = spec.render_size
    w, h = size
    K = spec.K_render if K_render is None else np.asarray(K_render, float)
    mx, my = _margin(K, spec.k1, spec.k2, size)
    Kw = K.copy()
    Kw[0, 2] += mx
    Kw[1, 2] += my
    pinhole, _, _ = ss.render(scene, Kw, R, t, (w + 2 * mx, h + 2 * my), 1)
    map_x, map_y = distortion_maps(K, spec.k1, spec.k2, size, (mx, my))
    img = cv2.remap(pinhole, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    img = img.astype(float) * _vignette(size, spec.vignetting)[..., None]
    img = img + rng.normal(0.0, spec.noise, img.shape)
    data = encode_jpeg(np.clip(np.round(img), 0, 255).astype(np.uint8), spec.camera_quality)
    if spec.delivery == "camera":
        return data
    small = cv2.resize(decode_jpeg(data), spec.image_size, interpolation=cv2.INTER_AREA)
    return encode_jpeg(small, spec.jpeg_quality)


def render_set(spec: ConsumerSpec, set_dir: Path) -> float | None:
    """Render ``spec`` into ``set_dir`` unless it is there (:func:`pipeline.experiments.corpus.render_into`);
    returns seconds or None (cached)."""
    rng = np.random.default_rng([spec.master_seed, spec.index, 1])  # the sensor noise, drawn view after view

    def write_view(scene, k, path, R, t):
        ss._write_atomic(path, render_view(scene, spec, R, t, rng, spec.view_K_render(k)))

    return render_into(spec, set_dir, write_view, f"consumer corpus ({spec.n_views} views, {spec.path})")


# ------------------------------------------------------------------------------- running


def sfmcal_command(images: Path, out: Path) -> list:
    """``sfmcal run IMAGES -o OUT --mesh none -v`` (defaults otherwise) as a subprocess argv."""
    return [sys.executable, "-m", "pipeline.cli", "run", str(images), "-o", str(out), "--mesh", "none", "-v"]


def _first(lines, word):
    return next((ln.strip() for ln in lines if word in ln), None)


def verdict(row: dict) -> str:
    """Issue 17's acceptance on one row (module docstring)."""
    code = row.get("exit_code")
    if code == 0:
        ok = (row["focal_error_percent"] <= FOCAL_LIMIT_PERCENT
              and row["aspect_error_percent"] <= ASPECT_LIMIT_PERCENT)
        return "calibrated" if ok else "CONFIDENT WRONG K"
    if code == 7:
        return "refused" if row.get("diagnosis") is not None else "exit 7 without diagnosis.json"
    return f"other exit {code}"


def aspect_error_percent(K) -> float:
    """|fx / fy - 1| in % (the truth is 1: square pixels)."""
    K = np.asarray(K, float)
    return 100.0 * abs(K[0, 0] / K[1, 1] - 1.0)


def run_set(spec: ConsumerSpec, set_dir: Path) -> dict:
    """Run ``sfmcal run`` on a rendered set (subprocess, fresh output); its result row."""
    set_dir = Path(set_dir)
    out = set_dir / "out"
    _fresh_output(out)
    row = {"set": spec.name, "index": spec.index, "path": spec.path, "delivery": spec.delivery,
           "image_size": list(spec.image_size), "n_views": spec.n_views, "K_true": spec.K.tolist(),
           "k1_true": spec.k1, "k2_true": spec.k2, "jpeg_quality": spec.jpeg_quality,
           "camera_quality": spec.camera_quality, "vignetting": spec.vignetting, "noise": spec.noise}
    argv = sfmcal_command(set_dir / "images", out)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    t0 = time.perf_counter()
    res = subprocess.run(argv, capture_output=True, text=True, env=env)
    row["seconds"] = time.perf_counter() - t0
    (set_dir / "run.log").write_text(res.stderr, encoding="utf-8")
    lines = res.stderr.splitlines()
    row.update(exit_code=int(res.returncode), command="sfmcal " + " ".join(shlex.quote(a) for a in argv[3:]),
               error=_first(lines, "sfmcal: error:"), selfcal_line=_first(lines, "self-calibration ("),
               metric_line=_first(lines, "metric: "))
    diag = out / "diagnosis.json"
    calib = out / "calibration.json"
    doc = None
    if calib.is_file():
        doc = json.loads(calib.read_text(encoding="utf-8"))
    row["diagnosis"] = None
    if diag.is_file():
        d = json.loads(diag.read_text(encoding="utf-8"))
        m = measure(d["K"], spec.K)
        row["diagnosis"] = {"failed": d["failed"], "K": d["K"], "focal_error_percent": m["focal"],
                            "aspect_error_percent": aspect_error_percent(d["K"]), "pp_error_px": m["pp"],
                            "checks": [{k: c.get(k) for k in ("name", "value", "limit", "passed")}
                                       for c in d["checks"]]}
    if res.returncode == 0 and doc is not None:
        m, ms = measure(doc["K"], spec.K), measure(doc["K_self_calibration"], spec.K)
        dist = doc.get("distortion") or {}
        row.update(K=doc["K"], focal_error_percent=m["focal"], fx_error_percent=m["fx"], fy_error_percent=m["fy"],
                   aspect_error_percent=aspect_error_percent(doc["K"]), pp_error_px=m["pp"],
                   self_focal_error_percent=ms["focal"], camera_model=doc.get("camera_model"),
                   k1=float(dist.get("k1", 0.0) or 0.0), k2=float(dist.get("k2", 0.0) or 0.0),
                   registered=doc.get("n_images"), points=doc.get("points"), verified=doc.get("verified"),
                   checks=[{k: c.get(k) for k in ("name", "value", "limit", "passed")}
                           for c in doc.get("checks") or []],
                   warnings=list(doc.get("warnings") or []))
    elif res.returncode == 0:
        row["error"] = "exit 0 without calibration.json"
    row["verdict"] = verdict(row) if "focal_error_percent" in row or res.returncode != 0 else "exit 0, no K"
    return row


# ------------------------------------------------------------------------------- the table


def _checks_cell(checks) -> str:
    if not checks:
        return "—"
    bad = [c for c in checks if not c["passed"]]
    if not bad:
        return f"all {len(checks)} pass"
    return "; ".join(f"**{c['name']}** {_short(c['value'])} (limit {_short(c['limit'])})" for c in bad)


def _short(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, float)):
        return f"{v:.3g}"
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(_short(x) for x in v) + ")"
    return str(v)


def markdown(rows: list, meta: dict) -> str:
    """The table (one row per set) with the command, machine, date, commit and load."""
    lines = [meta_line(meta, load_average=True), "",
             "| set | path | delivered (JPEG q) | views | f, cx, cy (true) | k1, k2 (true) | exit | focal % | aspect % "
             "| pp px | model | k1 found | checks / diagnosis | s | verdict | pycolmap default focal % / pp px (k) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in sorted(rows, key=lambda r: r["index"]):
        K = np.asarray(r["K_true"])
        q = f"q {r['camera_quality']}" if r["jpeg_quality"] is None else f"q {r['camera_quality']} → {r['jpeg_quality']}"
        head = (f"| {r['set']} | {r['path']} | {r['image_size'][0]}x{r['image_size'][1]} ({q}) | {r['n_views']} "
                f"| {K[0, 0]:.0f}, {K[0, 2]:.0f}, {K[1, 2]:.0f} | {r['k1_true']:+.3f}, {r['k2_true']:+.3f} "
                f"| {r['exit_code']} |")
        if "focal_error_percent" in r:
            lines.append(head + f" {r['focal_error_percent']:.2f} | {r['aspect_error_percent']:.2f} | "
                         f"{r['pp_error_px']:.1f} | {r['camera_model']} | {r['k1']:+.3f} | {_checks_cell(r['checks'])} "
                         f"| {r['seconds']:.0f} | {r['verdict']} | {_peer_cell(r)} |")
        elif r.get("diagnosis"):
            d = r["diagnosis"]
            lines.append(head + f" ({d['focal_error_percent']:.2f}) | ({d['aspect_error_percent']:.2f}) | "
                         f"({d['pp_error_px']:.1f}) | — | — | diagnosis: {_checks_cell(d['checks'])} "
                         f"| {r['seconds']:.0f} | {r['verdict']} | {_peer_cell(r)} |")
        else:
            lines.append(head + f" | | | | | {(r.get('error') or '')[:100]} | {r['seconds']:.0f} | {r['verdict']} | {_peer_cell(r)} |")
    counts = {}
    for r in rows:
        key = r["verdict"] if not r["verdict"].startswith("other exit") else "other exit"
        counts[key] = counts.get(key, 0) + 1
    lines += ["", "Verdicts: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + f" (of {len(rows)}). "
              f"Focal % is the mean of the fx and fy errors; aspect % is |fx/fy − 1|; in parentheses: the K a "
              f"refused run rejected (diagnosis.json).", ""]
    return "\n".join(lines)


def _write(out_dir: Path, rows: dict, meta: dict) -> None:
    ordered = [rows[k] for k in sorted(rows)]
    with atomic_write(out_dir / "consumer.json", "w") as fh:
        fh.write(json.dumps({"meta": meta, "sets": ordered}, indent=2) + "\n")
    with atomic_write(out_dir / "consumer.md", "w") as fh:
        fh.write(markdown(ordered, meta))


def run_consumer_corpus(out_dir, only=None, render_only: bool = False, command: str = "", machine: str = "",
                        peer: bool = False, master_seed: int = MASTER_SEED) -> list:
    """Render (cached) and run the sets ``only`` (indices; None: all) of the corpus ``master_seed``;
    writes consumer.json/.md.
    Rows of sets not rerun are kept from an earlier consumer.json. ``peer``: instead, run
    pycolmap's default (:func:`pipeline.experiments.distortion_corpus.peer_row`) on those sets and
    add it to their rows of the earlier consumer.json (sfmcal is not rerun)."""
    out_dir = Path(out_dir)
    todo = list(range(N_SETS)) if only is None else list(only)
    meta = {**run_meta(command, machine), "master_seed": int(master_seed)}
    rows = {}
    try:
        old = json.loads((out_dir / "consumer.json").read_text(encoding="utf-8"))
        rows = {r["index"]: r for r in old["sets"]}
    except (OSError, ValueError, KeyError, TypeError):
        old = None
    if old is not None:
        check_master_seed(old, out_dir / "consumer.json", master_seed, MASTER_SEED)
    if peer:
        if old is None:
            raise OutputError(f"--peer needs an earlier run's {out_dir / 'consumer.json'}; run "
                              f"`sfmcal experiment consumer -o {out_dir}` first")
        meta = {**old["meta"], "peer_command": command, "peer_date": meta["date"],
                "peer_load_average_start": meta["load_average_start"]}
    t0 = time.perf_counter()
    def spec_of(i: int) -> ConsumerSpec:
        return consumer_spec(i, master_seed)

    for i, spec, set_dir, rs in rendered_sets(todo, spec_of, render_set, out_dir, render_only):
        if peer:
            if i in rows:
                rows[i]["pycolmap"] = peer_row(spec, set_dir)
                log.info(f"consumer corpus: {spec.name}: pycolmap {rows[i]['pycolmap']}")
                _write(out_dir, rows, meta)
            continue
        row = run_set(spec, set_dir)
        row.update(render_seconds=rs, commit=meta["commit"], date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                   load_average=os.getloadavg()[0])
        rows[i] = row
        log.info(f"consumer corpus: {spec.name}: exit {row['exit_code']}, {row['verdict']}"
                 + (f", focal {row['focal_error_percent']:.2f} %, aspect {row['aspect_error_percent']:.2f} %"
                    if "focal_error_percent" in row else "") + f", {row['seconds']:.0f} s")
        meta.update(wall_seconds=time.perf_counter() - t0, load_average_end=os.getloadavg()[0])
        _write(out_dir, rows, meta)
    return [rows[k] for k in sorted(rows)] if not render_only else []
