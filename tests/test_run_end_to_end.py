"""`sfmcal run sample_images -o OUT` end to end: K against ground_truth.json, every export loads.

Slow (about 2 CPU-minutes; 4 minutes wall on a loaded 2-core machine): marked ``slow``.
Measured (docs/bench/pipeline.md): fx 901.1 / fy 880.6 against 900 / 880 (0.13 %, 0.07 %),
principal point 1.0 px from the truth; the tolerances below are the issue's acceptance
(focal within 0.5 %, principal point within 2 px), not looser.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_images"


@pytest.fixture(scope="module")
def run_out(sample_run) -> Path:
    return sample_run  # conftest.py: `sfmcal run sample_images -o OUT -q --seed 0 --undistort`


@pytest.mark.slow
def test_calibration_json_matches_ground_truth(run_out):
    doc = json.loads((run_out / "calibration.json").read_text())
    gt = json.loads((SAMPLE / "ground_truth.json").read_text())
    K, K_gt = np.array(doc["K"]), np.array(gt["K"])
    assert doc["image_size"] == gt["image_size"] == [1024, 768]
    assert abs(K[0, 0] / K_gt[0, 0] - 1) < 0.005 and abs(K[1, 1] / K_gt[1, 1] - 1) < 0.005
    assert np.hypot(*(K[:2, 2] - K_gt[:2, 2])) < 2.0
    Ks = np.array(doc["K_self_calibration"])
    assert abs(Ks[0, 0] / K_gt[0, 0] - 1) < 0.03
    assert doc["n_images"] == 10 and len(doc["registered_images"]) == 10
    assert doc["points"] > 1000 and doc["reprojection_error_px"]["median"] < 1.0
    assert set(doc["seconds"]) >= {"images", "features", "matching", "two_view", "tracks", "projective",
                                   "calibrate", "metric", "export"}
    assert doc["method"] == "surfit" and len(doc["plane_at_infinity"]) == 3


@pytest.mark.slow
def test_every_export_exists_and_loads(run_out):
    import pycolmap
    import trimesh

    doc = json.loads((run_out / "calibration.json").read_text())
    pts = trimesh.load(run_out / "sparse.ply")
    assert len(pts.vertices) == doc["points"]
    cams = trimesh.load(run_out / "cameras.ply")
    assert len(cams.vertices) >= 5 * doc["n_images"]
    for name in ("mesh.ply", "mesh.obj"):
        mesh = trimesh.load(run_out / name, force="mesh")
        assert len(mesh.faces) > 100
    rec = pycolmap.Reconstruction(str(run_out / "colmap" / "sparse" / "0"))
    assert rec.num_reg_images() == doc["n_images"] and rec.num_points3D() > 0
    cam = next(iter(rec.cameras.values()))
    # COLMAP's pixel origin is the corner of the top-left pixel: cx_colmap = cx + 0.5
    K = np.array(doc["K"])
    assert cam.focal_length_x == pytest.approx(K[0, 0]) and cam.principal_point_x == pytest.approx(K[0, 2] + 0.5)
    manifest = json.loads((run_out / ".sfmcal-manifest.json").read_text())
    assert "calibration.json" in manifest["files"]
