"""Facades: rendered scenes of a dominant plane with shallow relief, calibrated end to end.

Every other rendered set of the project shows the sample scene (:mod:`pipeline.sample_scene`:
the inside of a box corner with objects in it), a scene far from planar. A user who photographs
a building shows a wall: most features on one plane, the rest on pillars, a balcony, a ledge
standing a few per cent of the distance in front of it. There Torr's GRIC gives most pairs to a
homography (:mod:`pipeline.two_view`, step 3), and until the plane + parallax test the run ended
in exit 6, "the scene is planar". ``sfmcal experiment facade -o DIR`` renders :data:`N_SETS` such
scenes (cached) and runs the pipeline on each (:func:`pipeline.experiments.corpus.run_scene`,
``--mesh none``), judged by the robustness corpus's limits. Layout::

    DIR/facade.json, DIR/facade.md     meta + one row per set (rewritten after every set)
    DIR/facade_XX/images/view_NN.png   the views; ground_truth.json, scene_par.txt; out/ the run

What a set draws (:func:`facade_spec`, ``default_rng([master_seed, index])``):

- a wall :data:`WALL_SIZE` (the plane y = 0, facing -y) with :data:`N_BOXES` boxes on it (pillars,
  a balcony, ledges: :data:`BOXES`), each standing out by 0.4-1 times the set's relief, and for
  half the sets the ground in front of it (z = 0, a second plane);
- the relief, log-uniform in :data:`RELIEF_RANGE` of the camera distance;
- K by the robustness corpus's :func:`pipeline.experiments.corpus.draw_K` (its sizes and ranges);
- the path (:data:`PATHS`, by the index): ``varied`` — a walk along the wall, the camera's height
  0.6-2.6 m and its roll ±15° varying from shot to shot; ``walkby`` — the same walk with the
  camera level at eye height (rotations nearly about one vertical axis; a set whose true axes
  spread less than sfmcal's near-critical bound is judged by the corpus's near-critical limit);
- the distance :data:`DISTANCE_PER_FOCAL` times the focal length in image widths (the wall fills
  most of the view), 8-12 views along 3.2 m of the wall.

The textures are the sample scene's (:func:`pipeline.sample_scene.make_texture`, a palette per
face), at :data:`DENSITY` texels per metre.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import sample_scene as ss
from pipeline.experiments.corpus import (
    SIZES,
    SUPERSAMPLE,
    NumberedSet,
    check_master_seed,
    draw_K,
    git_commit,
    render_into,
    run_scene,
)
from pipeline.experiments.corpus_table import FOCAL_LIMIT_PERCENT, pass_line, pp_limit
from pipeline.layout import atomic_write
from pipeline.log import get_logger
from sfmcal.calibrate import NEAR_CRITICAL_AXIS_SPREAD
from sfmcal.stratified import rotation_axis_spread

log = get_logger("facade-corpus")

N_SETS = 10
MASTER_SEED = 21
RENDER_VERSION = 1
#: the wall, metres (x from -w/2 to w/2, z from 0 to h)
WALL_SIZE = (5.0, 3.0)
#: boxes on the wall: (x0, width, z0, height) metres; they stand out towards the camera
BOXES = ((-2.0, 0.3, 0.0, 3.0), (-0.9, 0.3, 0.0, 3.0), (0.6, 0.3, 0.0, 3.0), (1.7, 0.3, 0.0, 3.0),
         (-0.5, 1.2, 1.4, 0.25), (0.9, 0.6, 0.3, 0.8))
N_BOXES = len(BOXES)
#: relief (the boxes' largest depth) over the camera distance, log-uniform
RELIEF_RANGE = (0.01, 0.08)
PATHS = ("varied", "varied", "walkby")
VIEWS_RANGE = (8, 12)
#: camera distance (m) per focal length in image widths: the wall fills most of the view
DISTANCE_PER_FOCAL = 4.2
#: the walk along the wall, metres (x of the first and last view)
WALK = (-1.6, 1.6)
DENSITY = 260.0  # texels per metre of wall
GROUND_DENSITY = 120.0
#: the fewest texels on a side of a face's texture (a box side of 1 % relief is a few texels wide)
MIN_TEXELS = 64


@dataclass(frozen=True)
class FacadeSpec(NumberedSet):
    """One facade set: index (``facade_XX``), the corpus's master seed, the texture and geometry
    seed, relief (m), whether the ground is in view, path, image_size (w, h), K (3, 3), distance
    (m), poses (R world-to-camera (3, 3), t (3,))."""

    index: int
    master_seed: int
    seed: int
    relief: float
    ground: bool
    path: str
    image_size: tuple
    K: np.ndarray
    distance: float
    poses: tuple
    PREFIX = "facade"

    @property
    def near_critical(self) -> bool:
        """The true rotations' axes spread below sfmcal's near-critical bound (then the principal
        point is poorly determined, and the corpus's looser limit applies)."""
        return self.axis_spread() < NEAR_CRITICAL_AXIS_SPREAD

    def axis_spread(self) -> float:
        """Second singular value of the true rotation axes (:func:`sfmcal.stratified.rotation_axis_spread`)."""
        return float(rotation_axis_spread(np.array([R for R, _ in self.poses]))[1])

    def ground_truth(self) -> dict:
        w, h = self.image_size
        seed = "" if self.master_seed == MASTER_SEED else f" --seed {self.master_seed}"
        return {
            "image_size": [int(w), int(h)], "K": self.K.tolist(),
            "images": [{"name": f"view_{i:02d}.png", "R": R.tolist(), "t": t.tolist(), "center": (-R.T @ t).tolist()}
                       for i, (R, t) in enumerate(self.poses)],
            "generator": f"sfmcal experiment facade -o DIR --only {self.index}{seed}",
            "seed": int(self.seed),
            "conventions": "x ~ K [R | t] X, R world-to-camera, center = -R^T t; pixel origin at the centre of "
                           "the top-left pixel; world: the wall in the plane y = 0 facing -y, z up, metres",
            "spec": {"index": self.index, "master_seed": self.master_seed, "relief": self.relief,
                     "relief_over_distance": self.relief / self.distance, "ground": self.ground, "path": self.path,
                     "near_critical": self.near_critical, "n_views": self.n_views, "distance": self.distance,
                     "rotation_axis_spread": self.axis_spread(), "supersample": SUPERSAMPLE,
                     "render_version": RENDER_VERSION},
        }


def facade_poses(rng: np.random.Generator, path: str, n_views: int, distance: float) -> list:
    """``n_views`` poses along the wall (module docstring), [(R (3, 3), t (3,))]."""
    poses = []
    for x in np.linspace(*WALK, n_views) + rng.uniform(-0.15, 0.15, n_views):
        if path == "walkby":
            C = np.array([x, -distance * rng.uniform(0.95, 1.05), 1.6 + rng.uniform(-0.05, 0.05)])
            target = np.array([0.35 * x, 0.0, 1.5])
            roll = np.deg2rad(rng.uniform(-2.0, 2.0))
        else:
            C = np.array([x, -distance * rng.uniform(0.8, 1.15), rng.uniform(0.6, 2.6)])
            target = np.array([0.35 * x + rng.uniform(-0.3, 0.3), 0.0, 1.5 + rng.uniform(-0.3, 0.3)])
            roll = np.deg2rad(rng.uniform(-15.0, 15.0))
        R = ss.look_at(C, target, roll)
        poses.append((R, -R @ C))
    return poses


def facade_spec(index: int, master_seed: int = MASTER_SEED) -> FacadeSpec:
    """Set ``index`` of the corpus ``master_seed`` (deterministic; module docstring)."""
    rng = np.random.default_rng([int(master_seed), int(index)])
    seed = int(rng.integers(2**31))
    size = SIZES[int(rng.integers(len(SIZES)))]
    K = draw_K(rng, size)
    f_widths = np.sqrt(K[0, 0] * K[1, 1]) / size[0]
    distance = float(DISTANCE_PER_FOCAL * f_widths)
    relief = float(distance * np.exp(rng.uniform(*np.log(RELIEF_RANGE))))
    ground = bool(rng.random() < 0.5)
    path = PATHS[index % len(PATHS)]
    n_views = int(rng.integers(VIEWS_RANGE[0], VIEWS_RANGE[1] + 1))
    poses = tuple(facade_poses(rng, path, n_views, distance))
    return FacadeSpec(int(index), int(master_seed), seed, relief, ground, path, size, K, distance, poses)


def _rect(name: str, points, density: float) -> ss.Face:
    return ss.face_from_points(name, np.asarray(points, float), density)


def facade_faces(spec: FacadeSpec) -> list:
    """The faces (list of :class:`pipeline.sample_scene.Face`): the wall, the boxes' visible faces
    (each box's depth 0.4-1 times the relief, drawn from the set's seed), the ground if any."""
    rng = np.random.default_rng([spec.seed, 1])
    w, h = WALL_SIZE
    faces = [_rect("wall", [[-w / 2, 0, 0], [w / 2, 0, 0], [w / 2, 0, h], [-w / 2, 0, h]], DENSITY)]
    for k, (x0, wd, z0, hz) in enumerate(BOXES):
        r = spec.relief * rng.uniform(0.4, 1.0)
        x1, z1 = x0 + wd, z0 + hz
        faces.append(_rect(f"box{k}_front", [[x0, -r, z0], [x1, -r, z0], [x1, -r, z1], [x0, -r, z1]], DENSITY))
        faces.append(_rect(f"box{k}_left", [[x0, 0, z0], [x0, -r, z0], [x0, -r, z1], [x0, 0, z1]], DENSITY))
        faces.append(_rect(f"box{k}_right", [[x1, -r, z0], [x1, 0, z0], [x1, 0, z1], [x1, -r, z1]], DENSITY))
        faces.append(_rect(f"box{k}_top", [[x0, -r, z1], [x1, -r, z1], [x1, 0, z1], [x0, 0, z1]], DENSITY))
        if z0 > 0:
            faces.append(_rect(f"box{k}_bottom", [[x0, 0, z0], [x1, 0, z0], [x1, -r, z0], [x0, -r, z0]], DENSITY))
    if spec.ground:
        faces.append(_rect("ground", [[-6, -9, 0], [6, -9, 0], [6, 0, 0], [-6, 0, 0]], GROUND_DENSITY))
    return faces


def build_facade(spec: FacadeSpec) -> ss.Scene:
    """The textured scene of ``spec`` (textures as :func:`pipeline.sample_scene.build_scene`'s; a
    box's narrow sides at least :data:`MIN_TEXELS` on a side, so that they still get shapes)."""
    return ss.textured_scene(facade_faces(spec), spec.seed, MIN_TEXELS)


def render_set(spec: FacadeSpec, set_dir: Path) -> float | None:
    """Render ``spec`` into ``set_dir`` unless it is there (:func:`pipeline.experiments.corpus.render_into`)."""
    def write_view(scene, k, path, R, t):
        image, _, _ = ss.render(scene, spec.K, R, t, spec.image_size, SUPERSAMPLE)
        ss.write_png(path, image)

    return render_into(spec, set_dir, write_view, f"facade corpus ({spec.n_views} views, {spec.path})",
                       build=lambda seed: build_facade(spec))


def markdown(rows: list, meta: dict) -> str:
    """facade.md: what was run, the table, the pass count."""
    out = [f"# Facades\n", f"Command: `{meta.get('command', '')}` · commit {meta.get('commit')} · "
           f"{meta.get('machine', '')} · {meta.get('date', '')} · wall {meta.get('wall_seconds', 0):.0f} s\n",
           "Relief: the boxes' largest depth over the camera distance. Limits: the robustness corpus's "
           f"(focal ≤ {FOCAL_LIMIT_PERCENT} %, principal point ≤ {pp_limit(False):g} px, ≤ {pp_limit(True):g} px "
           "on near-critical motions).\n",
           "| set | path | relief % | ground | size | views | K true (fx, fy, cx, cy) | exit | focal % | pp px "
           "| self-cal focal % | homography pairs | within limits | s |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        K = r["K_true"]
        ok = r["exit_code"] == 0

        def f(key, spec):
            return format(r[key], spec) if r.get(key) is not None else "–"

        out.append(f"| {r['scene']} | {r['path']} | {100 * r['relief_over_distance']:.1f} | "
                   f"{'yes' if r['ground'] else 'no'} | {r['image_size'][0]}x{r['image_size'][1]} | {r['n_views']} | "
                   f"{K[0][0]:.1f}, {K[1][1]:.1f}, {K[0][2]:.1f}, {K[1][2]:.1f} | {r['exit_code']} | "
                   f"{f('focal_error_percent', '.3f') if ok else '–'} | {f('pp_error_px', '.2f') if ok else '–'} | "
                   f"{f('self_focal_error_percent', '.3f') if ok else '–'} | {f('homography_pairs', 'd')} | "
                   f"{'**pass**' if r['within_limits'] else 'fail'} | {r['seconds']:.0f} |")
    errors = [f"- {r['scene']}: exit {r['exit_code']}: {r['error']}" for r in rows if r["exit_code"] != 0]
    return "\n".join(out + ["", pass_line(rows)] + ([""] + errors if errors else [])) + "\n"


def run_facade_corpus(out_dir, only=None, render_only: bool = False, command: str = "", machine: str = "",
                      master_seed: int = MASTER_SEED) -> list:
    """Render (cached) and run the sets ``only`` (indices; None: all) of the corpus ``master_seed``;
    writes facade.json and facade.md after every set (rows of sets not rerun are kept from an
    earlier facade.json of the same seed). Returns all rows (none with ``render_only``)."""
    out_dir = Path(out_dir)
    todo = list(range(N_SETS)) if only is None else list(only)
    rows: dict = {}
    try:
        old = json.loads((out_dir / "facade.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        old = None
    if old is not None:
        check_master_seed(old, out_dir / "facade.json", master_seed, MASTER_SEED)
        rows = {r["index"]: r for r in old.get("sets", [])}
    meta = {"command": command, "commit": git_commit(), "machine": machine, "master_seed": int(master_seed),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "load_average_start": os.getloadavg()[0]}
    t0 = time.perf_counter()
    for i in todo:
        spec = facade_spec(i, master_seed)
        set_dir = out_dir / spec.name
        seconds = render_set(spec, set_dir)
        if render_only:
            continue
        row = run_scene(spec, set_dir)
        row.update(render_seconds=seconds, relief=spec.relief, relief_over_distance=spec.relief / spec.distance,
                   ground=spec.ground)
        rows[i] = row
        log.info(f"facade corpus: {spec.name} (relief {100 * spec.relief / spec.distance:.1f} %): exit "
                 f"{row['exit_code']}, {'pass' if row['within_limits'] else 'FAIL'}")
        ordered = [rows[k] for k in sorted(rows)]
        meta.update(wall_seconds=time.perf_counter() - t0, load_average_end=os.getloadavg()[0])
        with atomic_write(out_dir / "facade.json", "w") as fh:
            fh.write(json.dumps({"meta": meta, "sets": ordered}, indent=2) + "\n")
        with atomic_write(out_dir / "facade.md", "w") as fh:
            fh.write(markdown(ordered, meta))
    return [] if render_only else [rows[k] for k in sorted(rows)]
