"""``report.html``: one self-contained page a person would rather look at than read JSON.

:func:`write_report` writes a single HTML file (no external assets: every picture is a base64
PNG drawn with matplotlib's Agg canvas, the style sheet is inline) with, in this order:

1. the camera found: K from the self-calibration alone (before bundle adjustment) beside the
   final, bundle-adjusted K — fx, fy, cx, cy, skew, k1 — their difference and the final K's 1σ
   (calibration.json's ``K_std``); then the motion: the rotation axes' spread and the two-view
   motion classes;
2. the per-image reprojection errors (mean px over each registered image's observations), as a
   table and a bar chart;
3. three modulus-constraint manifolds ``Psi_ij`` (seed §4.4) of three views meeting at the plane
   at infinity, like the seed's Fig. 6: each surface is the 40×40 grid of
   :meth:`sfmcal.manifolds.ModulusManifold.grid`, clipped to a box around the point found;
4. the sparse cloud (point colours) with the camera frusta (:func:`pipeline.export.camera_frusta`)
   and a scale bar in the exports' units;
5. seconds per stage;
6. the candidate planes at infinity with their goodness (seed §7.7.1, lower is better);
7. links to every file of the run (the stage's list: the output folder's manifest, cache left out).

:func:`write_run_report` is the pipeline's report stage: it writes ``OUT/report.html`` from a run's products.
"""

from __future__ import annotations

import base64
import html
import io
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

from pipeline import checks as checks_mod
from pipeline.context import Context
from pipeline.writers import Opener, atomic_open, camera_frusta
from pipeline.log import get_logger
from pipeline.reconstruction import MetricReconstruction
from sfmcal.results import CalibrationResult
from sfmcal.manifolds import ModulusManifold
from sfmcal.motion import image_normalising_transform

log = get_logger("report")

#: grid of each manifold in the Fig. 6 picture (kappa × theta), as the brief of the report asks
MANIFOLD_GRID = 40
#: the clipping box around the found point holds at least this fraction of the grid points of
#: the manifold that is sparsest near it (so every surface shows a patch, not a speck)
CLIP_FRACTION = 0.12
#: at most this many points are drawn in the cloud picture (a random, seeded subsample beyond)
MAX_CLOUD_POINTS = 6000
#: at most this many candidate rows in the table
MAX_CANDIDATE_ROWS = 25
DPI = 100

_STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px auto;
max-width:1100px;color:#1d2330;background:#fff;line-height:1.4}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #d8dde6;
padding-bottom:.2em}p.meta{color:#5a6475;margin-top:0}
table{border-collapse:collapse;margin:.5em 0;font-size:.92em}
th,td{border:1px solid #d8dde6;padding:3px 9px;text-align:right}th{background:#f1f4f8}
td.l,th.l{text-align:left}tr.best td{background:#eef7ee}
img{max-width:100%;height:auto;display:block;margin:.4em 0}
.row{display:flex;gap:24px;flex-wrap:wrap;align-items:flex-start}.row>div{flex:1 1 420px}
.note{color:#5a6475;font-size:.9em}.warn{color:#9a3b00}
"""


# ------------------------------------------------------------------------------ small helpers
def _esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(v: Any, spec: str = ".3f") -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return "–"
    return "–" if not np.isfinite(f) else format(f, spec)


def _png_data_uri(fig: Figure) -> str:
    """Render ``fig`` with the Agg canvas and return a ``data:image/png;base64,...`` URI."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _img(fig: Figure, alt: str) -> str:
    return f'<img alt="{_esc(alt)}" src="{_png_data_uri(fig)}">'


def _table(head: list[str], rows: list[list[str]], left: int = 1, row_class=None) -> str:
    """An HTML table; the first ``left`` columns are left-aligned; cells are already escaped."""
    th = "".join(f'<th class="l">{h}</th>' if k < left else f"<th>{h}</th>" for k, h in enumerate(head))
    body = []
    for r, row in enumerate(rows):
        cls = f' class="{row_class(r)}"' if row_class and row_class(r) else ""
        tds = "".join(f'<td class="l">{c}</td>' if k < left else f"<td>{c}</td>" for k, c in enumerate(row))
        body.append(f"<tr{cls}>{tds}</tr>")
    return f"<table><thead><tr>{th}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def intrinsics(K: np.ndarray | None, k1: float = 0.0) -> dict[str, float]:
    """``{fx, fy, cx, cy, skew, k1}`` of a ``(3, 3)`` K (normalised to ``K[2, 2] = 1``); NaN if None."""
    if K is None:
        return dict.fromkeys(("fx", "fy", "cx", "cy", "skew", "k1"), float("nan"))
    K = np.asarray(K, float) / K[2, 2]
    return {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "skew": K[0, 1], "k1": float(k1)}


# ------------------------------------------------------------------------------ sections
def _k_section(rec: MetricReconstruction, calibration: CalibrationResult, k_std: dict | None = None) -> str:
    # the reconstruction's copy is in the pixels of the images as given; the calibrator's may be
    # in those of the downscaled working images
    K_self = rec.K_self_calibration
    if K_self is None:
        K_self = calibration.K_self_calibration
    before = intrinsics(K_self, 0.0)          # the self-calibration has no distortion term
    after = intrinsics(rec.K, rec.radial_k1)
    rows = []
    for key in ("fx", "fy", "cx", "cy", "skew", "k1"):
        spec = ".6f" if key == "k1" else ".2f"
        d = after[key] - before[key]
        rel = (f" ({100 * d / abs(before[key]):+.2f} %)" if key in ("fx", "fy") and np.isfinite(d)
               and before[key] else "")
        row = [key, _num(before[key], spec), _num(after[key], spec), _num(d, "+" + spec) + rel]
        if k_std is not None:
            sd = k_std.get(key)
            row.append("±" + _num(sd, ".2g" if key == "k1" else ".3f") if sd is not None else "held")
        rows.append(row)
    method = calibration.method
    sigma_note = ""
    if k_std is not None:
        sigma_note = (f" <b>±1σ</b>: from the metric bundle adjustment's covariance (poses and points marginalised), "
                      f"the pixel noise estimated from its residuals, σ = {_num(k_std.get('sigma_px'), '.3f')} px; "
                      "first order, and only as good as that noise estimate (its coverage on synthetic scenes: "
                      "docs/BENCHMARKS.md). <i>held</i>: not adjusted, so no σ.")
        if k_std.get("pp_over_f") is not None:
            sigma_note += (f" Mean σ of the principal point over that of the focal lengths: "
                           f"{_num(k_std['pp_over_f'], '.2g')}. Near-critical rotations inflate the σ of the "
                           "parameters along their common axis (fy and cy for a vertical one, measured in "
                           "docs/BENCHMARKS.md §7), so read the four σ, not that ratio.")
    w, h = rec.image_size
    return (
        "<h2>The camera found</h2>"
        f'<p class="note">Pixels of the images as given ({w}×{h}), origin at the centre of the '
        "top-left pixel. <b>Self-calibration</b>: the plane at infinity where the modulus-constraint "
        f"manifolds meet ({_esc(method) or 'method not recorded'}), then ω* = KKᵀ and Cholesky (seed "
        "§4.3), nothing known of the lens. <b>Bundle adjusted</b>: the metric bundle adjustment "
        f"started from it.{sigma_note}</p>"
        + _table(["", "self-calibration", "bundle adjusted", "difference"] + (["±1σ"] if k_std is not None else []),
                 rows)
    )


def _motion_section(motion: dict | None) -> str:
    """How the views rotate: the singular values of the rotation axes and the two-view motion classes."""
    if not motion:
        return ""
    spread = motion.get("rotation_axis_spread")
    classes = motion.get("motion_classes") or {}
    rows = []
    if spread is not None:
        sv = [float(v) for v in spread]
        near = len(sv) > 1 and sv[1] < 0.1
        rows.append(["rotation axis spread (singular values)", ", ".join(_num(v, ".3f") for v in sv),
                     "near-critical: the views turn about nearly one axis" if near else
                     "the rotation axes are varied"])
    for name, count in sorted(classes.items()):
        rows.append([f"pairs in motion class <i>{_esc(name)}</i>", str(int(count)), ""])
    if not rows:
        return ""
    return ("<h2>Motion</h2>"
            '<p class="note">The rotation axes of the view pairs, as unit vectors: their singular values (second '
            "below 0.1: near-critical, the intrinsics along the common axis are then poorly determined, as "
            "the ±1σ above shows); the two-view motion classes (docs/MOTION_CLASSES.md).</p>"
            + _table(["", "value", "meaning"], rows))


def _files_section(files: list[str] | None, units: dict | None) -> str:
    """Links (relative to the report) to every file of the run, folders of images folded."""
    if not files:
        return ""
    groups: dict[str, list[str]] = {}
    plain = []
    for f in sorted(files):
        folder = f.rsplit("/", 1)[0] if "/" in f else ""
        if folder.endswith("images"):
            groups.setdefault(folder, []).append(f)
        else:
            plain.append(f)
    items = [f'<li><a href="{_esc(f)}">{_esc(f)}</a></li>' for f in plain]
    for folder, fs in groups.items():
        links = " ".join(f'<a href="{_esc(f)}">{_esc(f.rsplit("/", 1)[1])}</a>' for f in fs)
        items.append(f"<li><details><summary>{_esc(folder)}/ ({len(fs)} images)</summary>{links}</details></li>")
    unit = ""
    if units and units.get("description"):
        unit = f'<p class="note">Units of the poses, points and meshes: {_esc(units["description"])}.</p>'
    return "<h2>Files of this run</h2>" + unit + "<ul>" + "".join(items) + "</ul>"


def per_image_errors(rec: MetricReconstruction) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Names, mean reprojection error (px) and observation count of every REGISTERED image.

    Returns ``(names (r,), errors (r,), counts (r,))`` for the r registered images."""
    err = rec.per_image_reprojection_error()
    count = np.bincount(rec.obs_image, minlength=rec.n_images)
    idx = np.flatnonzero(rec.registered)
    return [rec.image_names[i] for i in idx], err[idx], count[idx]


def _reprojection_section(rec: MetricReconstruction) -> str:
    names, err, count = per_image_errors(rec)
    all_err = rec.reprojection_errors()
    rows = [[_esc(n), str(int(c)), _num(e, ".3f")] for n, e, c in zip(names, err, count)]
    fig = Figure(figsize=(5.6, max(2.2, 0.24 * len(names) + 1.0)))
    ax = fig.add_subplot()
    y = np.arange(len(names))
    ax.barh(y, np.nan_to_num(err), color="#4c78a8")
    ax.set_yticks(y, names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("mean reprojection error (px)")
    if len(all_err):
        ax.axvline(float(np.median(all_err)), color="#e45756", lw=1, ls="--", label="median of all")
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    summary = (f"{len(all_err)} observations of {rec.n_points} points in {len(names)} registered "
               f"of {rec.n_images} images; median {_num(np.median(all_err) if len(all_err) else np.nan)} px, "
               f"RMS {_num(np.sqrt(np.mean(all_err ** 2)) if len(all_err) else np.nan)} px.")
    unreg = [n for n, r in zip(rec.image_names, rec.registered) if not r]
    if unreg:
        summary += f' <span class="warn">Not registered: {_esc(", ".join(unreg))}.</span>'
    return ("<h2>Reprojection error per image</h2>"
            f'<p class="note">{summary}</p><div class="row"><div>'
            + _table(["image", "observations", "mean error px"], rows)
            + "</div><div>" + _img(fig, "bar chart of the per-image reprojection errors")
            + "</div></div>")


def _pair_triple(calibration: CalibrationResult, n_views: int, registered: np.ndarray) -> list[tuple[int, int]]:
    """Three pairs of three views: those of the best candidate when it came from a triple of
    pairwise manifolds that span three views, else the first three registered views."""
    cands = calibration.candidates
    for c in cands[:1]:
        pairs = [tuple(int(v) for v in p) for p in c.manifolds
                 if isinstance(p, tuple) and len(p) == 2 and all(isinstance(v, (int, np.integer)) for v in p)]
        if len(pairs) == 3:
            return pairs
    views = np.flatnonzero(registered)[:3]
    if len(views) < 3:
        return []
    i, j, k = (int(v) for v in views)
    return [(i, j), (i, k), (j, k)]


def clip_quads(grid: np.ndarray, center: np.ndarray, half: float) -> np.ndarray:
    """Quadrilaterals of an ``(n, m, 3)`` grid whose four corners are finite and inside the box
    ``|x - center|_inf <= half``. Returns ``(q, 4, 3)``."""
    c = np.stack([grid[:-1, :-1], grid[1:, :-1], grid[1:, 1:], grid[:-1, 1:]], axis=2)  # (n-1, m-1, 4, 3)
    c = c.reshape(-1, 4, 3)
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(c), axis=(1, 2)) & np.all(np.abs(c - center) <= half, axis=(1, 2))
    return c[ok]


def manifold_grids(cameras: np.ndarray, pairs: list[tuple[int, int]], image_size,
                   n: int = MANIFOLD_GRID) -> list[np.ndarray]:
    """``ModulusManifold(P_i, P_j).grid(n, n)`` of each pair, shape ``(n, n, 3)`` each.

    ``cameras (v, 3, 4)`` projective, one basis, in pixels; they are first moved to normalised
    image coordinates (:func:`sfmcal.motion.image_normalising_transform`), as the calibrator does —
    that changes only the image side, so the a-space (and the plane at infinity) is the same."""
    T = image_normalising_transform(image_size)
    P = T[None] @ np.asarray(cameras, float)
    return [ModulusManifold(P[i], P[j]).grid(n, n) for i, j in pairs]


def _manifold_section(rec: MetricReconstruction, calibration: CalibrationResult,
                      projective_cameras: np.ndarray | None) -> str:
    if projective_cameras is not None:
        cams = np.asarray(projective_cameras, float)
        point = np.asarray(calibration.plane_at_infinity, float)
        frame = "the projective basis of the reconstruction"
    else:  # the metric frame is a projective basis too, with the plane at infinity at a = 0
        cams = rec.camera_matrices()
        point = np.zeros(3)
        frame = ("the metric frame of the final reconstruction (the projective cameras were not "
                 "given), where the plane at infinity is a = 0")
    reg = np.all(np.isfinite(cams), axis=(1, 2)) & (rec.registered if len(cams) == rec.n_images
                                                    else np.ones(len(cams), bool))
    pairs = _pair_triple(calibration, len(cams), reg)
    head = "<h2>Three modulus-constraint manifolds meeting at the plane at infinity</h2>"
    if not pairs or not np.all(np.isfinite(point)):
        return head + '<p class="warn">Not drawn: fewer than three registered views or no plane at infinity.</p>'
    try:
        grids = manifold_grids(cams, pairs, rec.image_size)
    except Exception as err:  # a picture must not sink the report
        log.warning(f"report: manifold picture skipped ({err})")
        return head + f'<p class="warn">Not drawn: {_esc(err)}</p>'
    # box half-width: large enough that the sparsest manifold has CLIP_FRACTION of its grid inside
    dists = [np.max(np.abs(g.reshape(-1, 3) - point), axis=1) for g in grids]
    dists = [d[np.isfinite(d)] for d in dists]
    if any(len(d) == 0 for d in dists):
        return head + '<p class="warn">Not drawn: a manifold is undefined on its whole grid.</p>'
    half = max(float(np.quantile(d, CLIP_FRACTION)) for d in dists)
    half = half if half > 0 else 1.0
    nearest = [float(np.min(np.linalg.norm(g.reshape(-1, 3) - point, axis=1)[np.isfinite(g.reshape(-1, 3)).all(1)]))
               for g in grids]
    fig = Figure(figsize=(7.2, 6.0))
    ax = fig.add_subplot(projection="3d")
    colours = ["#4c78a8", "#f58518", "#54a24b"]
    for g, (i, j), col in zip(grids, pairs, colours):
        quads = clip_quads(g, point, half)
        if len(quads):
            ax.add_collection3d(Poly3DCollection(quads, facecolor=col, edgecolor=col, linewidth=0.15,
                                                 alpha=0.45))
        ax.plot([], [], color=col, lw=6, label=f"Ψ of views {rec.image_names[i] if i < rec.n_images else i}"
                f" – {rec.image_names[j] if j < rec.n_images else j}")
    ax.scatter(*point, color="#d62728", s=60, depthshade=False, label="plane at infinity found", zorder=10)
    lo, hi = point - half, point + half
    ax.set_xlim(lo[0], hi[0]); ax.set_ylim(lo[1], hi[1]); ax.set_zlim(lo[2], hi[2])
    ax.set_xlabel("a₁"); ax.set_ylabel("a₂"); ax.set_zlabel("a₃")
    ax.view_init(elev=22, azim=-58)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    a = ", ".join(_num(v, ".4g") for v in point)
    return (head + f'<p class="note">Each surface is the set of planes at infinity a (plane (−aᵀ, 1)) '
            "compatible with one pair of views (seed §4.4, Algorithm D), sampled on a "
            f"{MANIFOLD_GRID}×{MANIFOLD_GRID} (κ, θ) grid and clipped to a box of half-width "
            f"{_num(half, '.3g')} around the point found, a = ({a}), in {frame}. Nearest grid point of "
            f"each surface to it: {', '.join(_num(d, '.2g') for d in nearest)} (grid spacing, not error: "
            "the point is refined off the grid).</p>"
            + _img(fig, "three modulus-constraint manifolds meeting at the plane at infinity"))


def viewing_frame(rec: MetricReconstruction) -> np.ndarray:
    """A rotation ``(3, 3)`` from the world to a display frame whose z axis is the cameras' mean
    "up" (minus their image y axis, which points down) and whose x axis is their mean image x
    axis made orthogonal to it, so that "from above" and "oblique" mean what they say whatever
    frame the reconstruction happens to be in. Identity when no camera is registered."""
    R = rec.R[rec.registered]
    if len(R) == 0:
        return np.eye(3)
    up = -R[:, 1, :].mean(axis=0)            # rows of R are the camera axes in the world
    right = R[:, 0, :].mean(axis=0)
    if np.linalg.norm(up) < 1e-9:
        return np.eye(3)
    z = up / np.linalg.norm(up)
    x = right - (right @ z) * z
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def scale_bar_length(width: float) -> float:
    """A round length (1, 2 or 5 × 10^k) of at most 30 % of ``width`` (> 0) for a scale bar."""
    target = 0.3 * float(width)
    k = np.floor(np.log10(target))
    return float(max(m * 10.0 ** k for m in (1.0, 2.0, 5.0) if m * 10.0 ** k <= target))


def _cloud_section(rec: MetricReconstruction, units: dict | None = None) -> str:
    head = "<h2>Sparse cloud and cameras</h2>"
    pts, col = rec.points, rec.colors
    if len(pts) > MAX_CLOUD_POINTS:
        pick = np.random.default_rng(0).choice(len(pts), MAX_CLOUD_POINTS, replace=False)
        pts, col = pts[pick], col[pick]
    verts, vcol, _, edges = camera_frusta(rec)
    M = viewing_frame(rec)
    pts, verts = pts @ M.T, verts @ M.T
    if len(pts) + len(verts) == 0:
        return head + '<p class="warn">Nothing to draw: no points and no registered cameras.</p>'
    # the box: the middle 96 % of the points (stray points would shrink the scene to a dot) and
    # every frustum
    boxp = [np.percentile(pts, [2, 98], axis=0)] if len(pts) else []
    if len(verts):
        boxp.append(np.stack([verts.min(0), verts.max(0)]))
    boxp = np.concatenate(boxp)
    lo, hi = boxp.min(0), boxp.max(0)
    mid, rad = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-12) * 1.05
    inside = np.all(np.abs(pts - mid) <= rad, axis=1) if len(pts) else np.zeros(0, bool)
    pts, col = pts[inside], col[inside]
    view = (M @ rec.R[rec.registered][:, 2, :].mean(axis=0)) if rec.registered.any() else np.array([1.0, 0, 0])
    azim = float(np.degrees(np.arctan2(-view[1], -view[0])))  # stand behind the cameras
    bar = scale_bar_length(2 * rad)
    unit = "m" if (units or {}).get("units") == "metres" else "units"
    bar_from = np.array([mid[0] - 0.9 * rad, mid[1] - 0.9 * rad, mid[2] - rad])
    fig = Figure(figsize=(10.5, 5.0))
    views = [(azim + 35.0, 28, "oblique, from behind the cameras"), (-90, 90, "from above (plan)")]
    for k, (az, elev, title) in enumerate(views):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        if len(pts):
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=col / 255.0, s=1.5, depthshade=False, linewidths=0)
        if len(edges):
            segs = verts[edges]                     # (e, 2, 3)
            ax.add_collection3d(Line3DCollection(segs, colors=vcol[edges[:, 0]] / 255.0, linewidths=1.0))
        ax.set_xlim(mid[0] - rad, mid[0] + rad); ax.set_ylim(mid[1] - rad, mid[1] + rad)
        ax.set_zlim(mid[2] - rad, mid[2] + rad)
        ax.set_proj_type("ortho")  # so the scale bar is true to length in the plan
        ax.plot([bar_from[0], bar_from[0] + bar], [bar_from[1]] * 2, [bar_from[2]] * 2, color="#111", lw=3)
        ax.text(bar_from[0] + bar / 2, bar_from[1] + 0.04 * rad, bar_from[2], f"{bar:g} {unit}", fontsize=8,
                ha="center")
        ax.view_init(elev=elev, azim=az)
        ax.set_title(title, fontsize=9)
        ax.set_xticklabels([]); ax.set_yticklabels([]); ax.set_zticklabels([])
    fig.tight_layout()
    hidden = int((~inside).sum())
    return (head + f'<p class="note">{rec.n_points} points in their image colours'
            + (f" (a random {MAX_CLOUD_POINTS} drawn)" if rec.n_points > MAX_CLOUD_POINTS else "")
            + (f"; {hidden} stray points outside the middle 96 % not shown" if hidden else "")
            + f"; {int(rec.registered.sum())} camera frusta (apex at the centre, image rectangle at 5 % "
            f"of the scene size). Up is the cameras' mean up direction. The black bar is {bar:g} {unit} long "
            "(orthographic views). The same data are in sparse.ply and cameras.ply.</p>"
            + _img(fig, "sparse point cloud with camera frusta"))


def _timing_section(timings: dict) -> str:
    items = [(str(k), float(v)) for k, v in (timings or {}).items()
             if isinstance(v, (int, float, np.floating)) and np.isfinite(v)]
    total = sum(v for _, v in items)
    rows = [[_esc(k), _num(v, ".2f"), _num(100 * v / total if total else np.nan, ".1f")] for k, v in items]
    rows.append(["<b>total</b>", f"<b>{_num(total, '.2f')}</b>", ""])
    return "<h2>Seconds per stage</h2>" + _table(["stage", "seconds", "%"], rows)


def _fmt_check_value(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_fmt_check_value(x) for x in v) + "]"
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return _esc(v)
    return _esc(f"{v:.4g}")


def _checks_section(checks: list | None) -> str:
    """The acceptance checks of :mod:`pipeline.checks` (name, value, limit, passed) as a table."""
    if not checks:
        return ""
    rows = [[_esc(c["name"]), _fmt_check_value(c["value"]), _fmt_check_value(c["limit"]),
             "passed" if c["passed"] else "<b>FAILED</b>"] for c in checks]
    ok = all(c["passed"] for c in checks)
    note = ("<p>Every check passed: calibration.json is marked <code>\"verified\": true</code>.</p>" if ok else
            '<p class="warn"><b>Not verified:</b> the result failed a check and was written only because of '
            "<code>--accept-unverified</code> (<code>\"verified\": false</code>).</p>")
    return ("<h2>Acceptance checks</h2>" + note
            + _table(["check", "value", "limit", "result"], rows,
                     row_class=lambda r: "" if checks[r]["passed"] else "warn")
            + "<p>How each limit is derived: docs/CHECKS.md.</p>")


def _candidates_section(calibration: CalibrationResult,
                        K_to_original: Callable[[np.ndarray], np.ndarray] | None = None) -> str:
    cands = list(calibration.candidates)
    head = "<h2>Candidate planes at infinity</h2>"
    if not cands:
        return head + '<p class="note">No candidates recorded.</p>'
    rows = []
    for c in cands[:MAX_CANDIDATE_ROWS]:
        p = np.asarray(c.point, float).reshape(-1)
        k = intrinsics(K_to_original(c.K) if K_to_original is not None and np.all(np.isfinite(c.K)) else c.K)
        src = ", ".join(f"{m[0]}–{m[1]}" if isinstance(m, tuple) and len(m) == 2 else str(m)
                        for m in c.manifolds)
        rows.append(["(" + ", ".join(_num(v, ".4g") for v in p) + ")", _num(c.goodness, ".4g"),
                     _num(k["fx"], ".1f"), _num(k["fy"], ".1f"), _num(k["cx"], ".1f"), _num(k["cy"], ".1f"),
                     _esc(src)])
    more = (f'<p class="note">… and {len(cands) - MAX_CANDIDATE_ROWS} more.</p>'
            if len(cands) > MAX_CANDIDATE_ROWS else "")
    return (head + f'<p class="note">{len(cands)} mutual intersection points of the manifolds, best '
            "first; goodness of seed §7.7.1 (plausibility of K, Eq. 18–19, plus the rotation residual, "
            "Eq. 20–21; lower is better). The first was refined against all manifolds.</p>"
            + _table(["a", "goodness", "fx", "fy", "cx", "cy", "from pairs"], rows,
                     row_class=lambda r: "best" if r == 0 else "") + more)


# ------------------------------------------------------------------------------ public
def figure_sections(rec: MetricReconstruction, calibration: CalibrationResult,
                    projective_cameras: np.ndarray | None = None, units: dict | None = None) -> dict[str, str]:
    """The sections of the page that hold pictures, as HTML: ``{"reprojection", "manifold",
    "cloud"}`` (sections 2-4 of the module docstring; the arguments as :func:`render_report`'s).
    Drawing them is most of the report's time, so a run draws them while it checks and exports
    (:func:`figures_of_run`)."""
    return {"reprojection": _reprojection_section(rec),
            "manifold": _manifold_section(rec, calibration, projective_cameras),
            "cloud": _cloud_section(rec, units)}


def figures_of_run(metric_rec: MetricReconstruction, calibration: CalibrationResult, projective_cameras: np.ndarray,
                   scale_distance: tuple | None) -> dict[str, str]:
    """:func:`figure_sections` of a run's report before its export: the metric stage's
    reconstruction moved and scaled as the export will (:func:`pipeline.scale.normalise`, the same
    function on the same inputs), the projective cameras the calibrator saw (None when they are
    of another set of views). What :func:`write_run_report` would draw from the run's products."""
    from pipeline.scale import normalise

    rec, units = normalise(metric_rec, scale_distance)
    return figure_sections(rec, calibration, _cameras_of(projective_cameras, rec), units)


def _cameras_of(projective_cameras: np.ndarray, rec: MetricReconstruction) -> np.ndarray | None:
    """The calibrator's projective cameras (n, 3, 4) for the manifold picture, or None when they are
    of another set of views than ``rec``'s (the picture is then drawn in the metric frame)."""
    cams = np.asarray(projective_cameras, float)
    return cams if len(cams) == rec.n_images else None


def render_report(rec: MetricReconstruction, calibration: CalibrationResult, timings: dict | None = None,
                  projective_cameras: np.ndarray | None = None, title: str = "sfmcal report",
                  K_to_original: Callable[[np.ndarray], np.ndarray] | None = None, checks: list | None = None,
                  k_std: dict | None = None,
                  motion: dict | None = None, files: list[str] | None = None, units: dict | None = None,
                  figures: dict[str, str] | None = None) -> str:
    """The report page as one HTML string (see the module docstring for its sections).

    rec: the final reconstruction; calibration: a :class:`sfmcal.calibrate.CalibrationResult`
    (``K_self_calibration``, ``plane_at_infinity`` (3,), ``candidates``, ``method``);
    timings: ``{stage: seconds}``; projective_cameras: ``(n, 3, 4)`` cameras of the projective
    reconstruction the calibrator saw (its plane at infinity is in their basis), or None to draw
    the manifolds in the metric frame; K_to_original: a function ``(3, 3) -> (3, 3)`` taking the
    candidates' K (in the pixels the calibrator saw) to the images as given, None if the same;
    checks: the acceptance checks (:func:`pipeline.checks.run_checks`), shown as a table;
    k_std: calibration.json's ``K_std`` (a ±1σ column); motion: ``{rotation_axis_spread,
    motion_classes}``; files: the run's files, relative to the report's folder (linked); units:
    calibration.json's ``units`` (the scale bar's unit); figures: the sections with pictures as
    :func:`figure_sections` renders them from the same arguments (drawn here when None).
    """
    pictures = figures if figures is not None else figure_sections(rec, calibration, projective_cameras, units)
    parts = [
        _k_section(rec, calibration, k_std),
        _motion_section(motion),
        _checks_section(checks),
        pictures["reprojection"],
        pictures["manifold"],
        pictures["cloud"],
        _timing_section(timings or {}),
        _candidates_section(calibration, K_to_original),
        _files_section(files, units),
    ]
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    w, h = rec.image_size
    meta = (f"{int(rec.registered.sum())} of {rec.n_images} images registered, {rec.n_points} points, "
            f"{w}×{h} px; written {stamp}")
    warnings = [calibration.warning] + checks_mod.warnings_of(checks)
    banner = "".join(f'<p class="warn"><b>Warning:</b> {_esc(w)}</p>' for w in warnings if w)
    if calibration.assumptions:
        banner += ('<p class="warn"><b>Assumed, not calibrated:</b> '
                   f'{_esc(", ".join(calibration.assumptions))}.</p>')
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{_esc(title)}</title><style>{_STYLE}</style></head><body>"
            f"<h1>{_esc(title)}</h1><p class=\"meta\">{meta}</p>" + banner + "".join(parts)
            + "</body></html>\n")


def write_report(path: str | os.PathLike, rec: MetricReconstruction, calibration: CalibrationResult, timings: dict,
                 projective_cameras: np.ndarray | None = None, opener: Opener | None = None,
                 K_to_original: Callable[[np.ndarray], np.ndarray] | None = None, checks: list | None = None,
                 **sections: Any) -> Path:
    """Write :func:`render_report` to ``path`` atomically (``opener``: see
    :data:`pipeline.export.Opener`; default a temporary file renamed into place); ``sections``: the
    keyword arguments k_std, motion, files, units, figures of :func:`render_report`. Returns the path."""
    path = Path(path)
    page = render_report(rec, calibration, timings, projective_cameras, K_to_original=K_to_original, checks=checks,
                         **sections)
    with atomic_open(path, "wb", opener) as fh:
        fh.write(page.encode("utf-8"))
    return path


def write_run_report(ctx: Context, figures: dict[str, str] | None = None) -> Path:
    """The ``report`` stage: ``OUT/report.html`` (recorded in the output folder's manifest) from the
    run's products: the reconstruction as exported (``ctx.exports``; before the export, the metric
    stage's), the calibration and the projective cameras the final adjustment started from
    (``ctx.metric``), the acceptance checks, ``K_std``, the motion, the timings and the run's files.
    figures: the picture sections drawn already (:func:`figures_of_run`), or None to draw them."""
    rec = ctx.exports.reconstruction if ctx.exports is not None else ctx.metric.reconstruction
    calibration = ctx.metric.calibration
    cams = _cameras_of(ctx.metric.projective.cameras, rec)
    motion = {"rotation_axis_spread": calibration.rotation_axis_spread,
              "motion_classes": ctx.two_view.motion_classes if ctx.two_view is not None else None}
    files = sorted(set(ctx.out.run_files) | {"report.html"})
    path = write_report(ctx.out.report_html, rec, calibration, dict(ctx.timings), cams,
                        opener=ctx.out.atomic_write, K_to_original=ctx.images.K_to_original,
                        checks=ctx.checks, k_std=ctx.k_std, motion=motion, files=files,
                        units=ctx.exports.units if ctx.exports is not None else None, figures=figures)
    log.info(f"report: {path}")
    return path
