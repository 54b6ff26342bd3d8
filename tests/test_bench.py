"""sfmcal bench with fake runners: hand-made estimates against a hand-made ground truth."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import pipeline.bench as bench
from pipeline.cli import cli
from pipeline.export import write_colmap_text
from pipeline.peer import PeerResult
from pipeline.reconstruction import MetricReconstruction
from pipeline.errors import exit_code
from sfmcal.errors import CalibrationError

W, H = 1000, 800
K_GT = np.array([[1000.0, 0.0, 500.0], [0.0, 1000.0, 400.0], [0.0, 0.0, 1.0]])
#: sfmcal's fake answer: fx +1 %, fy −1 %, principal point (+3, +4) px off: 5 px
K_EST = np.array([[1010.0, 0.0, 503.0], [0.0, 990.0, 404.0], [0.0, 0.0, 1.0]])
#: its fake self-calibration: fx, fy +2 %, principal point exact
K_SELF = np.array([[1020.0, 0.0, 500.0], [0.0, 1020.0, 400.0], [0.0, 0.0, 1.0]])
NAMES = [f"im{i}.png" for i in range(5)]


def _rot(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, float) * np.radians(deg) / np.linalg.norm(axis))[0]


def _gt_poses():
    R = np.stack([_rot([0.1, 1, 0.2 * i], 8 * i + 1) for i in range(5)])
    C = np.array([[0, 0, -5], [1, 0, -5], [2, 0.5, -4.5], [3, 1, -4], [1, 2, -5.5]], float)
    t = -np.einsum("nij,nj->ni", R, C)
    return R, t, C


@pytest.fixture
def dataset(tmp_path):
    """A Middlebury-format dataset: 5 tiny-content images of W x H and their K, R, t."""
    d = tmp_path / "toy"
    (d / "images").mkdir(parents=True)
    for n in NAMES:
        cv2.imwrite(str(d / "images" / n), np.zeros((H, W), np.uint8))
    R, t, _ = _gt_poses()
    lines = [str(len(NAMES))] + [" ".join([n, *(f"{v:.17g}" for v in np.concatenate(
        [K_GT.ravel(), R[i].ravel(), t[i]]))]) for i, n in enumerate(NAMES)]
    (d / "toy_par.txt").write_text("\n".join(lines) + "\n")
    return d


def _estimate_poses():
    """The ground truth seen through a similarity (scale 2.5, a rotation, a shift), with image
    im3's rotation turned by 3° about its own optical axis (its centre unchanged): after the
    alignment every centre error is 0, rotation errors are 0, 0, 0, 3, 0 degrees."""
    R, t, C = _gt_poses()
    s, Q, u = 2.5, _rot([1, 2, 3], 40), np.array([3.0, -1.0, 7.0])
    C_e = s * C @ Q.T + u                  # x_est = s Q x_gt + u
    R_e = R @ Q.T                          # world-to-camera in the estimate's world
    R_e[3] = _rot([0, 0, 1], 3.0) @ R_e[3]
    t_e = -np.einsum("nij,nj->ni", R_e, C_e)
    return R_e, t_e


def fake_run_pipeline(images_dir, out_dir, config, overwrite=False):
    """Writes what a real run leaves for the bench: calibration.json and colmap/."""
    out_dir.mkdir(parents=True, exist_ok=True)
    R, t = _estimate_poses()
    pts = np.array([[0.0, 0.0, 10.0], [1.0, 1.0, 12.0], [-1.0, 0.5, 11.0]])
    rec = MetricReconstruction(NAMES, (W, H), K_EST, K_SELF, R, t, np.ones(5, bool), pts,
                               np.full((3, 3), 128, np.uint8), np.array([0, 1, 2]), np.array([0, 0, 1]),
                               np.array([[500.0, 400.0], [510.0, 420.0], [480.0, 410.0]]))
    write_colmap_text(out_dir / "colmap", rec)
    doc = {"K": K_EST.tolist(), "K_self_calibration": K_SELF.tolist(), "image_size": [W, H]}
    (out_dir / "calibration.json").write_text(json.dumps(doc))
    return {"timings": {"images": 1.0, "features": 2.0, "calibrate": 0.5, "metric": 4.0, "export": 0.5}}


def fake_run_peer(images_dir, work_dir, config="default", num_threads=2):
    R, t, _ = _gt_poses()
    K = K_GT.copy()
    K[0, 0] = K[1, 1] = 1005.0  # +0.5 %
    return PeerResult(config, K, NAMES[:4], R[:4], t[:4], 4, 5, 12.5 if config == "default" else 20.0)


def failing_run_pipeline(images_dir, out_dir, config, overwrite=False):
    raise CalibrationError("no plausible camera among 3 candidate planes at infinity")


def _hand_frobenius(A, B):
    a, b = A / np.sqrt((A ** 2).sum()), B / np.sqrt((B ** 2).sum())
    return float(np.sqrt(((a - b) ** 2).sum()))


def test_bench_rows_have_the_hand_made_numbers(dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "run_pipeline", fake_run_pipeline)
    monkeypatch.setattr(bench, "run_peer", fake_run_peer)
    rows = bench.bench_rows([dataset], tmp_path / "out", ["default", "global"])
    assert [bench.method_label(r) for r in rows] == ["sfmcal (surfit)", "sfmcal self-calibration",
                                                    "pycolmap default", "pycolmap global"]
    final, selfcal, peer, _ = rows
    assert final["fx_error_percent"] == pytest.approx(1.0) and final["fy_error_percent"] == pytest.approx(1.0)
    assert final["focal_error_percent"] == pytest.approx(1.0)
    assert final["principal_point_error_px"] == pytest.approx(5.0)
    assert final["frobenius_error"] == pytest.approx(_hand_frobenius(K_EST, K_GT), rel=1e-9)
    assert final["registered"] == 5 and final["total"] == 5
    assert final["center_error_max"] == pytest.approx(0.0, abs=1e-6)
    assert final["similarity_scale"] == pytest.approx(1 / 2.5, rel=1e-6)
    assert final["rotation_error_median_deg"] == pytest.approx(0.0, abs=1e-5)
    assert final["rotation_error_max_deg"] == pytest.approx(3.0, abs=1e-5)
    assert final["seconds"] >= 0
    assert selfcal["focal_error_percent"] == pytest.approx(2.0) and selfcal["principal_point_error_px"] == 0
    assert selfcal["seconds"] == pytest.approx(3.5)  # images + features + calibrate
    assert selfcal["registered"] is None and selfcal["center_error_median"] is None
    assert peer["focal_error_percent"] == pytest.approx(0.5) and peer["registered"] == 4
    assert peer["seconds"] == 12.5 and peer["center_error_max"] == pytest.approx(0.0, abs=1e-9)
    assert final["cpu_seconds"] >= 0
    # the last column: each run's wall time over pycolmap default's on the same dataset
    ratios = [ln.rstrip(" |").rsplit("|", 1)[1].strip() for ln in bench.markdown_table(rows).splitlines()[2:]]
    assert ratios == [f"{final['seconds'] / 12.5:.2f}", f"{3.5 / 12.5:.2f}", "1.00", "1.60"]


def test_cli_writes_json_md_png_and_records_a_failed_run(dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "run_pipeline", failing_run_pipeline)
    monkeypatch.setattr(bench, "run_peer", fake_run_peer)
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["bench", str(dataset), "-o", str(out), "--configs", "default", "-q"])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "bench.json").read_text())
    assert doc["complete"] is True and doc["configs"] == ["default"] and "cores" in doc["machine"]
    rows = doc["rows"]
    assert [r["config"] for r in rows] == ["sfmcal (surfit)", "self-calibration", "default"]
    assert rows[0]["error"] == "no plausible camera among 3 candidate planes at infinity"
    assert rows[0]["exit_code"] == exit_code(CalibrationError("x"))
    assert rows[2]["focal_error_percent"] == pytest.approx(0.5)
    md = (out / "bench.md").read_text()
    table = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert len(table) == 2 + 3 and all(ln.count("|") == 12 for ln in table)
    assert "**failed** (exit" in table[2] and "no plausible camera" in table[2]
    assert "| toy | pycolmap default | 0.500 (0.500 / 0.500) | 0.00 |" in table[4]
    assert "4/5" in table[4] and "12.5" in table[4]
    png = (out / "bench.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[0] > 400 and img.shape[1] > 600
    # the table went to stdout too
    assert "no plausible camera" in res.output


def test_a_bug_in_one_run_does_not_stop_the_bench(dataset, tmp_path, monkeypatch):
    def broken(*a, **k):
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(bench, "run_pipeline", fake_run_pipeline)
    monkeypatch.setattr(bench, "run_peer", broken)
    rows = bench.bench_rows([dataset, dataset], tmp_path / "o", ["pinhole"])
    assert [r["dataset"] for r in rows] == ["toy", "toy", "toy", "toy-2", "toy-2", "toy-2"]
    assert rows[2]["error"] == "internal error: ZeroDivisionError: division by zero"
    assert "error" not in rows[3] and rows[3]["focal_error_percent"] == pytest.approx(1.0)


def test_skip_peer_and_bad_dataset(dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "run_pipeline", fake_run_pipeline)
    monkeypatch.setattr(bench, "run_peer", lambda *a, **k: pytest.fail("the peer ran under --skip-peer"))
    rows = bench.bench_rows([dataset], tmp_path / "o", skip_peer=True)
    assert len(rows) == 2
    # a folder without ground truth is refused before anything runs
    (tmp_path / "empty" / "images").mkdir(parents=True)
    res = CliRunner().invoke(cli, ["bench", str(dataset), str(tmp_path / "empty"), "-o", str(tmp_path / "x")])
    assert res.exit_code != 0 and "no ground truth recognised" in str(res.exception)
    assert not (tmp_path / "x" / "bench.json").exists()


def test_a_run_under_assumptions_is_labelled_with_them():
    row = {"tool": "sfmcal", "config": "sfmcal (surfit)", "assumptions": ["zero skew", "square pixels"]}
    assert bench.method_label(row) == "sfmcal (surfit), assuming zero skew, square pixels"
    assert bench.method_label({**row, "config": "self-calibration"}).startswith("sfmcal self-calibration, assuming")
    assert bench.method_label({"tool": "sfmcal", "config": "sfmcal (surfit)"}) == "sfmcal (surfit)"
