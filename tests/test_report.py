"""report.html: one self-contained page; parsed back and checked for its numbers and pictures."""

from __future__ import annotations

import base64
import types
from html.parser import HTMLParser

import numpy as np
import pytest

from pipeline.layout import OutputDir
from pipeline.reconstruction import MetricReconstruction
from pipeline.report import clip_quads, intrinsics, manifold_grids, per_image_errors, write_report, write_run_report
from sfmcal.calibrate import calibrate_cameras
from sfmcal.projective import projective_reconstruction
from sfmcal.synthetic import random_scene

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class _Page(HTMLParser):
    """Collects tables (list of rows of cell texts), img srcs, and every href/src attribute."""

    def __init__(self):
        super().__init__()
        self.tables, self.imgs, self.links = [], [], []
        self._row = self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = []
        elif tag == "img":
            self.imgs.append(a.get("src", ""))
        for k in ("href", "src"):
            if k in a:
                self.links.append(a[k])

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[-1].append(self._row)
            self._row = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


@pytest.fixture(scope="module")
def scene():
    """Six noisy synthetic views: a real projective reconstruction and self-calibration; the
    'bundle-adjusted' reconstruction is the truth, with view 5 left unregistered."""
    sc = random_scene(np.random.default_rng(3), 6, noise=0.5, n_points=200)
    pr = projective_reconstruction(sc.tracks, rng=np.random.default_rng(0))
    cal = calibrate_cameras(pr.cameras, sc.image_size, "surfit", 0, points=pr.points)
    n = len(sc.R)
    reg = np.ones(n, bool)
    reg[5] = False
    vi, pi = np.nonzero(np.isfinite(sc.tracks[..., 0]) & reg[:, None])
    cols = (255 * (sc.points - sc.points.min(0)) / np.ptp(sc.points, 0)).astype(np.uint8)
    rec = MetricReconstruction([f"v{i}.png" for i in range(n)], sc.image_size, sc.K, cal.K, sc.R, sc.t,
                               reg, sc.points, cols, pi, vi, sc.tracks[vi, pi], radial_k1=0.0)
    return sc, pr, cal, rec


def _parse(path):
    p = _Page()
    p.feed(path.read_text(encoding="utf-8"))
    p.close()
    return p


def test_report_parses_has_K_images_and_one_row_per_registered_image(tmp_path, scene):
    sc, pr, cal, rec = scene
    out = write_report(tmp_path / "report.html", rec, cal, {"features": 1.25, "calibrate": 0.5}, pr.cameras)
    page = _parse(out)
    # self-contained: every src is an embedded PNG that decodes; no external asset
    assert len(page.imgs) == 3  # reprojection bars, manifolds, cloud
    assert all(s.startswith("data:image/png;base64,") for s in page.links)
    for s in page.imgs:
        assert base64.b64decode(s.split(",", 1)[1]).startswith(PNG_MAGIC)
    k_table, per_image, timing, cands = page.tables
    # K before / after bundle adjustment, with their difference
    rows = {r[0]: r[1:] for r in k_table[1:]}
    before, after = intrinsics(cal.K_self_calibration), intrinsics(rec.K)
    for key in ("fx", "fy", "cx", "cy", "skew"):
        assert rows[key][0] == f"{before[key]:.2f}"
        assert rows[key][1] == f"{after[key]:.2f}"
        assert rows[key][2].split()[0] == f"{after[key] - before[key]:+.2f}"
    # per-image table: header + one row per REGISTERED image, mean error as computed
    assert len(per_image) - 1 == int(rec.registered.sum()) == 5
    names, err, count = per_image_errors(rec)
    assert [r[0] for r in per_image[1:]] == names == [f"v{i}.png" for i in range(5)]
    assert [float(r[2]) for r in per_image[1:]] == pytest.approx(list(err), abs=5e-4)
    assert [int(r[1]) for r in per_image[1:]] == [200] * 5
    # uniform noise in [-0.5, 0.5] per coordinate: mean distance is about 0.38 px
    assert 0.3 < float(np.mean(err)) < 0.45
    # timings with the total
    assert timing[1] == ["features", "1.25", "71.4"] and timing[-1][1] == "1.75"
    # candidates: as many rows as candidates, best goodness first
    assert len(cands) - 1 == min(len(cal.candidates), 25)
    assert float(cands[1][1]) == pytest.approx(cal.candidates[0].goodness, rel=1e-3)


def test_manifolds_of_the_triple_pass_through_the_plane_found(scene):
    """The three manifolds drawn are those of the pairs the best candidate came from, in the
    basis of the plane found: sampled finely, each passes within 1e-2 of it (the 40x40 grid of
    the picture is coarser: its nearest vertex is only within a cell, about 0.1, of it)."""
    sc, pr, cal, rec = scene
    pairs = [p for p in cal.candidates[0].manifolds if len(p) == 2]
    assert len(pairs) == 3
    grids = manifold_grids(pr.cameras, pairs, sc.image_size)
    assert [g.shape for g in grids] == [(40, 40, 3)] * 3
    a = cal.plane_at_infinity
    fine = manifold_grids(pr.cameras, pairs, sc.image_size, n=400)
    for g in fine:
        d = np.linalg.norm(g.reshape(-1, 3) - a, axis=1)
        assert np.nanmin(d) < 1e-2
    # the same pairs in the metric frame (the fallback when no projective cameras are given):
    # there the plane at infinity is a = 0, and the projective basis's a is off the manifold
    for g in manifold_grids(rec.camera_matrices(), pairs, sc.image_size, n=400):
        pts = g.reshape(-1, 3)
        assert np.nanmin(np.linalg.norm(pts, axis=1)) < 2e-2
        assert np.nanmin(np.linalg.norm(pts - a, axis=1)) > 4e-2


def test_clip_quads_keeps_only_cells_inside_the_box():
    u, v = np.meshgrid(np.arange(5.0), np.arange(4.0), indexing="ij")
    grid = np.stack([u, v, np.zeros_like(u)], axis=-1)  # (5, 4, 3)
    grid[0, 0] = np.nan
    assert clip_quads(grid, np.zeros(3), 100.0).shape == (4 * 3 - 1, 4, 3)
    q = clip_quads(grid, np.array([2.0, 1.5, 0.0]), 1.0)  # x in [1, 3], y in [0.5, 2.5]
    assert q.shape == (2, 4, 3)
    assert q[..., 0].min() == 1 and q[..., 0].max() == 3 and q[..., 1].min() == 1 and q[..., 1].max() == 2


def run_context(out, rec, cal, cameras, k_std=None, units=None, motion_classes=None):
    """What :func:`write_run_report` reads of a run's Context, for a reconstruction ``rec`` made
    without a run: the metric stage's result (its calibration ``cal`` and projective ``cameras``),
    the exports' units, the two-view motion classes, K_std, the timings."""
    ns = types.SimpleNamespace
    return ns(out=out, metric=ns(reconstruction=rec, calibration=cal, projective=ns(cameras=cameras)),
              exports=None if units is None else ns(units=units, reconstruction=rec),
              two_view=None if motion_classes is None else ns(motion_classes=motion_classes),
              images=ns(K_to_original=None), checks=None, k_std=k_std, timings={"images": 0.1})


def test_stage_writes_report_into_the_output_folder(tmp_path, scene):
    sc, pr, cal, rec = scene
    out = OutputDir(tmp_path / "out")
    ctx = run_context(out, rec, cal, pr.cameras)
    path = write_run_report(ctx)
    assert out.owns(out.report_html) and path == out.report_html
    page = _parse(out.report_html)
    # tables: K, the motion (the calibration's rotation-axis spread), the per-image errors, ...
    assert len(page.imgs) == 3 and page.tables[1][1][0].startswith("rotation axis spread")
    assert len(page.tables[2]) - 1 == 5


def test_without_projective_cameras_the_manifolds_are_drawn_in_the_metric_frame(tmp_path, scene):
    sc, pr, cal, rec = scene
    text = write_report(tmp_path / "r.html", rec, cal, {}, None).read_text()
    assert "the metric frame" in text and "a = (0, 0, 0)" in text
    assert text.count("data:image/png;base64,") == 3


def test_viewing_frame_puts_the_cameras_up_on_z():
    """Cameras whose image y axis is world +y (so 'up' is world −y) and image x axis world +x:
    the display frame maps −y to +z and keeps x."""
    R = np.stack([np.eye(3), np.eye(3)])
    rec = MetricReconstruction(["a", "b"], (10, 10), np.eye(3), None, R, np.zeros((2, 3)),
                               np.ones(2, bool), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    from pipeline.report import viewing_frame
    M = viewing_frame(rec)
    assert M @ np.array([0.0, -1.0, 0.0]) == pytest.approx([0, 0, 1])
    assert M @ np.array([1.0, 0.0, 0.0]) == pytest.approx([1, 0, 0])
    assert np.linalg.det(M) == pytest.approx(1.0)


def test_assumptions_and_warnings_of_the_calibration_are_shown_at_the_top(tmp_path, scene):
    import copy
    sc, pr, cal, rec = scene
    plain = (tmp_path / "a.html")
    write_report(plain, rec, cal, {}, pr.cameras)
    assert "Assumed, not calibrated" not in plain.read_text(encoding="utf-8")
    c2 = copy.copy(cal)
    c2.warning, c2.assumptions = "the views rotate about one axis", ["zero skew", "square pixels"]
    text = write_report(tmp_path / "b.html", rec, c2, {}, pr.cameras).read_text(encoding="utf-8")
    top = text.split("<h2>", 1)[0]
    assert "Assumed, not calibrated:</b> zero skew, square pixels." in top
    assert "the views rotate about one axis" in top


def test_report_shows_sigma_motion_scale_bar_and_links_every_file(tmp_path, scene):
    """The stage with what a run leaves in ctx: K ± σ, the rotation-axis spread and motion
    classes, a scale bar in the exports' units, and a link to every file of the run."""
    import copy

    from pipeline.report import scale_bar_length

    sc, pr, cal, rec = scene
    out = OutputDir(tmp_path / "out")
    for name in ("calibration.json", "sparse.ply", "colmap/sparse/0/cameras.bin", "colmap/images/v0.png",
                 "colmap/images/v1.png", "cache/features.npz"):
        with out.atomic_write(out.path / name, "wb") as f:
            f.write(b"x")
    c2 = copy.copy(cal)
    c2.rotation_axis_spread = [0.8, 0.05, 0.01]
    k_std = {"fx": 0.19, "fy": 0.17, "cx": 0.15, "cy": 0.17, "skew": None, "k1": None, "k2": None,
             "sigma_px": 0.32, "pp_over_f": 0.89}
    units = {"units": "metres", "description": "metres: the distance between the camera centres of v0.png and "
                                               "v1.png was given as 2 m"}
    ctx = run_context(out, rec, c2, pr.cameras, k_std=k_std, units=units,
                      motion_classes={"general": 9, "pure rotation": 1})
    write_run_report(ctx)
    text = out.report_html.read_text(encoding="utf-8")
    page = _parse(out.report_html)
    k_table = page.tables[0]
    assert k_table[0][-1] == "±1σ"
    rows = {r[0]: r for r in k_table[1:]}
    assert rows["fx"][-1] == "±0.190" and rows["cy"][-1] == "±0.170" and rows["skew"][-1] == "held"
    motion = {r[0]: r[1:] for r in page.tables[1][1:]}
    assert motion["rotation axis spread (singular values)"][0] == "0.800, 0.050, 0.010"
    assert "near-critical" in motion["rotation axis spread (singular values)"][1]
    assert motion["pairs in motion class general"][0] == "9"
    # links: every file of the manifest but the cache, and the report itself; each one exists
    hrefs = [h for h in page.links if not h.startswith("data:")]
    assert sorted(hrefs) == sorted(["calibration.json", "sparse.ply", "colmap/sparse/0/cameras.bin",
                                    "colmap/images/v0.png", "colmap/images/v1.png", "report.html"])
    assert all((out.path / h).exists() for h in hrefs)
    # the scale bar: a round length in metres, named in the note and drawn
    assert "The black bar is" in text and " m long" in text and "Units of the poses" in text
    assert scale_bar_length(10.0) == 2.0 and scale_bar_length(0.7) == 0.2 and scale_bar_length(3.4e-3) == 1e-3
