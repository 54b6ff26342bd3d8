"""The distortion corpus of issue 16: rendered sets through real-lens (radial) distortion, calibrated
by default (``--camera-model auto``) and measured against their ground truth.

``sfmcal experiment distortion -o DIR`` renders :data:`LENSES` (one set each) and runs the pipeline
on every set with ``PipelineConfig(mesh="none")`` — no option about distortion. Layout::

    DIR/distortion.json            meta + one result row per set (rewritten after every set)
    DIR/distortion.md              the table
    DIR/set_XX/images/view_NN.png  the distorted images
    DIR/set_XX/ground_truth.json   the sample set's format + "distortion": {k1, k2} + "spec"
    DIR/set_XX/scene_par.txt       K and poses in Middlebury form (no distortion in that format)
    DIR/set_XX/out/                the pipeline's output folder
    DIR/set_XX/pycolmap/           with ``--peer``: pycolmap's default (SIMPLE_RADIAL) on the same images

Rendering (Hartley & Zisserman §7.4's model, ``u_d = u (1 + k1 r^2 + k2 r^4)`` on normalised
coordinates): each view is ray cast as a pinhole image at the true K by the sample-scene renderer
(:func:`pipeline.sample_scene.render`) on a canvas widened by the largest displacement the lens
causes at the image border (barrel lenses pull the corners in from outside the pinhole frame), then
warped with ``cv2.remap``: every distorted pixel takes the pinhole image at its undistorted position
(:func:`sfmcal.distortion.undistort_pixels`: normalise by K, fixed-point undistortion, back to
pixels), bilinear. The poses are the sample set's sampler (:func:`pipeline.sample_scene.camera_poses`:
general motions in one octant) at a distance scaled by the focal length, so the scene fills a
similar part of every image. Rendering is cached: a set whose ground_truth.json matches its spec
and whose images are all there is not rendered again.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline import sample_scene as ss
from pipeline.experiments.corpus import (_fresh_output, check_master_seed, measure, render_into, rendered_sets, run_meta,
                                         run_recorded)
from pipeline.layout import atomic_write
from pipeline.log import get_logger
from pipeline.run import PipelineConfig
from sfmcal.distortion import undistort_pixels
from pipeline.errors import OutputError, user_message
from sfmcal.errors import SfmcalError

log = get_logger("distortion-corpus")

#: one set per entry: (image size, focal length in image widths, k1, k2); fx/fy and the principal
#: point are drawn per set (:func:`lens_spec`). Set 2 is the issue's example (fx 880, fy 900,
#: pp (480, 400) at 1024x768, k1 -0.12), given exactly.
LENSES = (
    ((1024, 768), 1.2, -0.25, 0.0),
    ((1024, 768), 0.9, -0.18, 0.0),
    ((1024, 768), None, -0.12, 0.0),
    ((800, 600), 1.5, -0.06, 0.0),
    ((1024, 768), 0.7, 0.05, 0.0),
    ((800, 600), 1.0, 0.10, 0.0),
    ((1024, 768), 1.3, 0.15, 0.0),
    ((1024, 768), 1.0, -0.15, 0.04),
    ((800, 600), 0.8, 0.08, -0.02),
    ((1024, 768), 1.1, -0.20, 0.05),
)
ISSUE_K = np.array([[880.0, 0.0, 480.0], [0.0, 900.0, 400.0], [0.0, 0.0, 1.0]])
N_VIEWS = 10
MASTER_SEED = 16
ASPECT_RANGE = (0.97, 1.03)
PP_OFFSET = 0.05
#: the sample set's distances (metres) for its focal length of 0.88 image widths
SAMPLE_DISTANCE = (2.2, 3.4)
SAMPLE_FOCAL_WIDTHS = 900.0 / 1024.0
SUPERSAMPLE = 2
RENDER_VERSION = 1
#: issue 16's acceptance limits
LIMITS = {"focal_percent": 0.1, "pp_px": 1.0, "self_focal_percent": 1.0, "self_pp_px": 5.0, "k1_percent": 5.0}


@dataclass(frozen=True)
class LensSpec:
    """One set: index (``set_XX``), texture seed, image size (w, h), K (3, 3), k1, k2, poses."""

    index: int
    seed: int
    image_size: tuple
    K: np.ndarray
    k1: float
    k2: float
    poses: tuple
    #: the corpus's master seed (:data:`MASTER_SEED` unless ``--seed`` drew another corpus)
    master_seed: int = MASTER_SEED

    @property
    def name(self) -> str:
        return f"set_{self.index:02d}"

    def ground_truth(self) -> dict:
        seed = "" if self.master_seed == MASTER_SEED else f" --seed {self.master_seed}"
        return lens_ground_truth(self, "png", f"sfmcal experiment distortion -o DIR{seed}",
                                 {"index": self.index, "master_seed": self.master_seed, "supersample": SUPERSAMPLE,
                                  "render_version": RENDER_VERSION})


def lens_ground_truth(spec, extension: str, generator: str, details: dict) -> dict:
    """The ground_truth.json of a rendered set through a radial lens (this corpus's and
    :mod:`pipeline.experiments.consumer_corpus`'s): ``spec`` has image_size, K (3, 3), k1, k2, poses
    [(R, t)] and seed; the views are ``view_XX.<extension>``; details: the ``spec`` entry."""
    w, h = spec.image_size
    return {
        "image_size": [int(w), int(h)], "K": spec.K.tolist(),
        "distortion": {"k1": spec.k1, "k2": spec.k2,
                       "model": "u_d = u (1 + k1 r^2 + k2 r^4), u = K^-1 x normalised (HZ 7.4)"},
        "images": [{"name": f"view_{i:02d}.{extension}", "R": R.tolist(), "t": t.tolist(),
                    "center": (-R.T @ t).tolist()} for i, (R, t) in enumerate(spec.poses)],
        "generator": generator,
        "seed": int(spec.seed),
        "conventions": "x_d = K [u_d, 1], u = (R X + t)[:2] / z, R world-to-camera, center = -R^T t; pixel "
                       "origin at the centre of the top-left pixel; world: box vertex at the origin, z up, metres",
        "spec": details,
    }


def lens_spec(index: int, master_seed: int = MASTER_SEED) -> LensSpec:
    """Set ``index`` of :data:`LENSES` in the corpus ``master_seed`` (deterministic:
    ``default_rng([master_seed, index])``): the lens and the size are the index's, the aspect ratio,
    principal point, poses and texture the seed's draws."""
    size, f_widths, k1, k2 = LENSES[index]
    rng = np.random.default_rng([int(master_seed), index])
    seed = int(rng.integers(2**31))
    w, h = size
    if f_widths is None:
        K = ISSUE_K.copy()
    else:
        aspect = rng.uniform(*ASPECT_RANGE)
        fx = w * f_widths
        K = np.array([[fx, 0.0, (w - 1) / 2 + w * rng.uniform(-PP_OFFSET, PP_OFFSET)],
                      [0.0, fx / aspect, (h - 1) / 2 + h * rng.uniform(-PP_OFFSET, PP_OFFSET)], [0.0, 0.0, 1.0]])
    scale = np.sqrt(K[0, 0] * K[1, 1]) / w / SAMPLE_FOCAL_WIDTHS
    poses = tuple(ss.camera_poses(rng, N_VIEWS, distance=tuple(d * scale for d in SAMPLE_DISTANCE)))
    return LensSpec(int(index), seed, tuple(size), K, float(k1), float(k2), poses, int(master_seed))


def distortion_maps(K: np.ndarray, k1: float, k2: float, size, margin) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps (h, w) float32: for every pixel of the distorted image (w, h), its position in
    the pinhole image rendered with K shifted by ``margin`` (mx, my) on a canvas widened by 2 margin."""
    w, h = size
    J, I = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    xu = undistort_pixels(np.stack([J, I], axis=-1), K, k1, k2)
    return (xu[..., 0] + margin[0]).astype(np.float32), (xu[..., 1] + margin[1]).astype(np.float32)


def _margin(K, k1, k2, size) -> tuple[int, int]:
    """The widening (mx, my) px of the pinhole canvas that holds every undistorted border pixel."""
    w, h = size
    border = np.concatenate([np.stack([np.arange(w), np.zeros(w)], 1), np.stack([np.arange(w), np.full(w, h - 1.0)], 1),
                             np.stack([np.zeros(h), np.arange(h)], 1), np.stack([np.full(h, w - 1.0), np.arange(h)], 1)])
    xu = undistort_pixels(border, K, k1, k2)
    mx = max(0.0, -xu[:, 0].min(), xu[:, 0].max() - (w - 1))
    my = max(0.0, -xu[:, 1].min(), xu[:, 1].max() - (h - 1))
    return int(np.ceil(mx)) + 2, int(np.ceil(my)) + 2


def render_distorted(scene, spec: LensSpec, R, t) -> np.ndarray:
    """One distorted view (h, w, 3) uint8 (module docstring)."""
    w, h = spec.image_size
    mx, my = _margin(spec.K, spec.k1, spec.k2, spec.image_size)
    Kw = spec.K.copy()
    Kw[0, 2] += mx
    Kw[1, 2] += my
    pinhole, _, _ = ss.render(scene, Kw, R, t, (w + 2 * mx, h + 2 * my), SUPERSAMPLE)
    map_x, map_y = distortion_maps(spec.K, spec.k1, spec.k2, spec.image_size, (mx, my))
    return cv2.remap(pinhole, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def render_set(spec: LensSpec, set_dir: Path) -> float | None:
    """Render ``spec`` into ``set_dir`` unless it is there (:func:`pipeline.experiments.corpus.render_into`);
    returns seconds or None (cached)."""
    def write_view(scene, k, path, R, t):
        ss.write_png(path, render_distorted(scene, spec, R, t))

    return render_into(spec, set_dir, write_view, "distortion corpus")


def run_set(spec: LensSpec, set_dir: Path) -> dict:
    """Run the pipeline (defaults, no mesh) on a rendered set; its result row."""
    out = Path(set_dir) / "out"
    _fresh_output(out)
    row = {"set": spec.name, "index": spec.index, "image_size": list(spec.image_size), "K_true": spec.K.tolist(),
           "k1_true": spec.k1, "k2_true": spec.k2}
    t0 = time.perf_counter()
    doc = run_recorded(Path(set_dir) / "images", out, PipelineConfig(mesh="none"), row)
    if doc is not None:
        final, selfcal = measure(doc["K"], spec.K), measure(doc["K_self_calibration"], spec.K)
        dist = doc.get("distortion") or {}
        k1 = float(dist.get("k1", doc.get("radial_k1", 0.0)))
        row.update(exit_code=0, K=doc["K"], K_self_calibration=doc["K_self_calibration"],
                   focal_error_percent=final["focal"], pp_error_px=final["pp"],
                   self_focal_error_percent=selfcal["focal"], self_pp_error_px=selfcal["pp"],
                   camera_model=doc.get("camera_model"), k1=k1, k2=float(dist.get("k2", 0.0)),
                   sigma_k1=dist.get("sigma_k1"),
                   k1_error_percent=100.0 * abs(k1 - spec.k1) / abs(spec.k1) if spec.k1 else None,
                   verified=doc.get("verified"))
    row["seconds"] = time.perf_counter() - t0
    row["within_limits"] = within_limits(row)
    return row


def within_limits(row: dict) -> bool:
    """Issue 16's acceptance on one row (:data:`LIMITS`)."""
    if row.get("exit_code") != 0:
        return False
    return (row["focal_error_percent"] <= LIMITS["focal_percent"] and row["pp_error_px"] <= LIMITS["pp_px"]
            and row["self_focal_error_percent"] <= LIMITS["self_focal_percent"]
            and row["self_pp_error_px"] <= LIMITS["self_pp_px"]
            and (row["k1_error_percent"] is None or row["k1_error_percent"] <= LIMITS["k1_percent"]))


def _peer_cell(row: dict) -> str:
    p = row.get("pycolmap")
    if p is None:
        return "not run"
    if "error" in p:
        return "failed: " + p["error"][:60]
    k = p["camera_params"][3:] if p.get("camera_model") == "SIMPLE_RADIAL" else p["camera_params"][4:]
    return (f"{p['focal_error_percent']:.2f} / {p['pp_error_px']:.1f} ({', '.join(f'{v:+.3f}' for v in k)}; "
            f"{p['registered']} reg., {p['seconds']:.0f} s)")


def meta_line(meta: dict, load_average: bool = False) -> str:
    """The first line of a corpus table: the command, machine, date, commit, (with
    ``load_average``: the load average at the start,) wall seconds."""
    la = meta.get("load_average_start")
    load = f" · load average at start {la if la is None else f'{la:.2f}'}" if load_average else ""
    return (f"Command: `{meta.get('command', '')}` · machine: {meta.get('machine', '')} · date: {meta.get('date', '')} "
            f"· commit: {(meta.get('commit') or '')[:7]}{load} · wall {meta.get('wall_seconds', 0.0):.0f} s")


def markdown(rows: list, meta: dict) -> str:
    """The table of the rows (one per set) with the command, machine, date and commit."""
    lines = [meta_line(meta), "",
             "| set | size | fx, fy, cx, cy (true) | k1, k2 (true) | model | k1 found (σ) | k1 err % | focal % | pp px "
             "| K_self focal % | K_self pp px | s | within | pycolmap default focal % / pp px (k) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in sorted(rows, key=lambda r: r["index"]):
        K = np.asarray(r["K_true"])
        head = (f"| {r['set']} | {r['image_size'][0]}x{r['image_size'][1]} | {K[0, 0]:.0f}, {K[1, 1]:.0f}, "
                f"{K[0, 2]:.0f}, {K[1, 2]:.0f} | {r['k1_true']:+.2f}, {r['k2_true']:+.2f} |")
        if r.get("exit_code") != 0:
            lines.append(head + f" exit {r.get('exit_code')}: {r.get('error', '')[:80]} | | | | | | | {r['seconds']:.0f} | no "
                         f"| {_peer_cell(r)} |")
            continue
        sk = f" ({r['sigma_k1']:.4f})" if r.get("sigma_k1") is not None else ""
        ke = f"{r['k1_error_percent']:.2f}" if r["k1_error_percent"] is not None else "—"
        lines.append(head + f" {r['camera_model']} | {r['k1']:+.4f}{sk} | {ke} | {r['focal_error_percent']:.3f} | "
                     f"{r['pp_error_px']:.2f} | {r['self_focal_error_percent']:.2f} | {r['self_pp_error_px']:.2f} | "
                     f"{r['seconds']:.0f} | {'yes' if r['within_limits'] else 'no'} | {_peer_cell(r)} |")
    n = sum(bool(r["within_limits"]) for r in rows)
    lines += ["", f"{n} of {len(rows)} sets within issue 16's limits (focal ≤ {LIMITS['focal_percent']} %, pp ≤ "
              f"{LIMITS['pp_px']} px, K_self ≤ {LIMITS['self_focal_percent']} % / {LIMITS['self_pp_px']} px, "
              f"k1 within {LIMITS['k1_percent']} %)", ""]
    return "\n".join(lines)


def peer_row(spec: LensSpec, set_dir: Path) -> dict:
    """pycolmap's default (:func:`pipeline.peer.run_peer`, SIMPLE_RADIAL, pp held at the centre) on the
    set's images: focal %, pp px, its k, seconds; or the error."""
    from pipeline.peer import run_peer

    try:
        res = run_peer(Path(set_dir) / "images", Path(set_dir) / "pycolmap", "default")
    except SfmcalError as err:
        return {"error": " ".join(user_message(err).split())}
    m = measure(res.K, spec.K)
    return {"focal_error_percent": m["focal"], "pp_error_px": m["pp"], "camera_model": res.camera_model,
            "camera_params": [float(v) for v in res.camera_params], "registered": int(res.registered),
            "seconds": float(res.seconds)}


def run_distortion_corpus(out_dir, only=None, render_only: bool = False, command: str = "", machine: str = "",
                          peer: bool = False, master_seed: int = MASTER_SEED) -> list:
    """Render (cached) and run the sets ``only`` (indices; None: all) of the corpus ``master_seed``;
    writes distortion.json/.md.
    ``peer``: run pycolmap's default on each set instead and add it to the rows of an earlier
    distortion.json (the sfmcal results are kept, not rerun)."""
    out_dir = Path(out_dir)
    todo = list(range(len(LENSES))) if only is None else list(only)
    meta = {**run_meta(command, machine), "master_seed": int(master_seed)}
    previous = {}
    if peer:
        try:
            old = json.loads((out_dir / "distortion.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise OutputError(f"--peer needs an earlier run's {out_dir / 'distortion.json'} ({err}); run "
                              f"`sfmcal experiment distortion -o {out_dir}` first")
        check_master_seed(old, out_dir / "distortion.json", master_seed, MASTER_SEED)
        previous = {r["index"]: r for r in old["sets"]}
        meta = {**old["meta"], "peer_command": command, "peer_date": meta["date"]}
    rows, t0 = [], time.perf_counter()

    def spec_of(i: int) -> LensSpec:
        return lens_spec(i, master_seed)

    for i, spec, set_dir, rs in rendered_sets(todo, spec_of, render_set, out_dir, render_only):
        if peer:
            if i not in previous:
                continue
            row = previous[i]
            row["pycolmap"] = peer_row(spec, set_dir)
            rows = [previous[k] for k in sorted(previous)]
            with atomic_write(out_dir / "distortion.json", "w") as fh:
                fh.write(json.dumps({"meta": meta, "sets": rows}, indent=2) + "\n")
            with atomic_write(out_dir / "distortion.md", "w") as fh:
                fh.write(markdown(rows, meta))
            log.info(f"distortion corpus: {spec.name}: pycolmap {row['pycolmap']}")
            continue
        row = run_set(spec, set_dir)
        row["render_seconds"] = rs
        rows.append(row)
        log.info(f"distortion corpus: {spec.name}: " + (
            f"{row['camera_model']} k1 {row['k1']:+.4f} (true {spec.k1:+.3f}), focal {row['focal_error_percent']:.3f} %, "
            f"pp {row['pp_error_px']:.2f} px, K_self {row['self_focal_error_percent']:.2f} % / "
            f"{row['self_pp_error_px']:.2f} px" if row["exit_code"] == 0 else f"exit {row['exit_code']}: {row['error']}"))
        meta["wall_seconds"] = time.perf_counter() - t0
        with atomic_write(out_dir / "distortion.json", "w") as fh:
            fh.write(json.dumps({"meta": meta, "sets": rows}, indent=2) + "\n")
        with atomic_write(out_dir / "distortion.md", "w") as fh:
            fh.write(markdown(rows, meta))
    return rows
