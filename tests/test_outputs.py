"""The outputs of ``sfmcal run sample_images -o OUT --undistort`` opened by the tools that come next
(issue 13's acceptance, on the sample images): the COLMAP project with pycolmap, transforms.json as
nerfstudio reads it, camera.yaml with OpenCV's FileStorage, the scale, K_std, the undistorted project.

One run (about 45 s, conftest.py's ``sample_run``, shared with test_run_end_to_end.py and
test_checks.py) serves the whole module; the two-run mesh determinism is in the slow tier (a
second run, from the first's cache) — the same determinism across processes is tested fast on a
synthetic scene in test_export.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.export import COLMAP_PIXEL_OFFSET

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_images"


@pytest.fixture(scope="module")
def run_out(sample_run) -> Path:
    return sample_run  # conftest.py: one run of sample_images with --undistort for the session


@pytest.fixture(scope="module")
def doc(run_out) -> dict:
    return json.loads((run_out / "calibration.json").read_text())


@pytest.fixture(scope="module")
def model(run_out):
    import pycolmap

    return pycolmap.Reconstruction(str(run_out / "colmap" / "sparse" / "0"))


def test_colmap_project_opens_with_the_calibration_and_every_image(run_out, doc, model):
    import cv2

    assert {"cameras.bin", "images.bin", "points3D.bin"} <= {p.name for p in (run_out / "colmap/sparse/0").iterdir()}
    assert model.num_cameras() == 1 and model.num_reg_images() == doc["n_images"] == 10
    assert model.num_points3D() == doc["points"]
    cam = model.cameras[1]
    K = np.array(doc["K"])
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == tuple(doc["image_size"])
    Kc = np.asarray(cam.calibration_matrix())
    np.testing.assert_array_equal(Kc[:2, :2], K[:2, :2])
    np.testing.assert_allclose(Kc[:2, 2], K[:2, 2] + COLMAP_PIXEL_OFFSET, rtol=0, atol=1e-12)
    names = sorted(im.name for im in model.images.values())
    assert names == sorted(doc["registered_images"])
    images = run_out / "colmap" / "images"
    assert sorted(p.name for p in images.iterdir()) == names
    for name in names:  # each is the input image (a link, or a copy)
        assert (images / name).read_bytes() == (SAMPLE / name).read_bytes()
        assert cv2.imread(str(images / name)).shape[:2] == (cam.height, cam.width)


def test_transforms_json_poses_reproject_the_points_to_their_observations(run_out, doc, model):
    """Every observation of the model, through transforms.json's camera and poses (as nerfstudio
    reads them): the same pixels as COLMAP's own projection and the errors of calibration.json; within
    1 px of the observations in RMS and for 95 % of them (measured: RMS 0.35 px, 99th percentile
    1.3 px: the bundle adjustment keeps observations up to 2 px, so not every one is within 1 px)."""
    from pipeline.interop import world_to_camera_from_opengl

    t = json.loads((run_out / "transforms.json").read_text())
    assert t["camera_model"] == "PINHOLE" and (t["w"], t["h"]) == tuple(doc["image_size"])
    assert len(t["frames"]) == 10 and (run_out / t["ply_file_path"]).is_file()
    by_name = {im.name: im for im in model.images.values()}
    cam = model.cameras[1]
    errs, n = [], 0
    for f in t["frames"]:
        assert (run_out / f["file_path"]).is_file()  # relative to OUT
        im = by_name[Path(f["file_path"]).name]
        R, tr = world_to_camera_from_opengl(np.array(f["transform_matrix"]))
        obs = [(p.xy, p.point3D_id) for p in im.points2D if p.has_point3D()]
        xy = np.array([o[0] for o in obs])
        X = np.array([model.points3D[o[1]].xyz for o in obs])
        Xc = X @ R.T + tr
        x = np.stack([t["fl_x"] * Xc[:, 0] / Xc[:, 2] + t["cx"], t["fl_y"] * Xc[:, 1] / Xc[:, 2] + t["cy"]], 1)
        np.testing.assert_allclose(x, cam.img_from_cam(im.cam_from_world() * X), atol=1e-6)
        errs.append(np.linalg.norm(x - xy, axis=1))
        n += len(xy)
    errs = np.concatenate(errs)
    assert n == sum(im.num_points3D for im in model.images.values()) > 10000
    assert errs.mean() == pytest.approx(doc["reprojection_error_px"]["mean"], rel=1e-6)
    assert np.sqrt(np.mean(errs ** 2)) < 1.0 and np.quantile(errs, 0.95) < 1.0, np.quantile(errs, 0.95)


def test_the_scale_is_one_tools_accept(run_out, doc, model):
    from pipeline.interop import world_to_camera_from_opengl

    units = doc["units"]
    assert units["units"] == "arbitrary" and 5 < units["camera_extent"] < 20
    assert 1 < units["median_point_depth"] < 100
    # measured from the files, not from the document: median depth of the observed points
    t = json.loads((run_out / "transforms.json").read_text())
    by_name = {im.name: im for im in model.images.values()}
    depths = []
    for f in t["frames"]:
        R, tr = world_to_camera_from_opengl(np.array(f["transform_matrix"]))
        ids = [p.point3D_id for p in by_name[Path(f["file_path"]).name].points2D if p.has_point3D()]
        depths.append(np.array([model.points3D[i].xyz for i in ids]) @ R[2] + tr[2])
    med = float(np.median(np.concatenate(depths)))
    assert 1 < med < 100 and med == pytest.approx(units["median_point_depth"], rel=1e-6)


def test_camera_yaml_reads_back_to_K(run_out, doc):
    import cv2

    fs = cv2.FileStorage(str(run_out / "camera.yaml"), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    np.testing.assert_array_equal(fs.getNode("camera_matrix").mat(), np.array(doc["K"]))
    np.testing.assert_array_equal(fs.getNode("distortion_coefficients").mat().ravel(),
                                  [doc["radial_k1"], doc["distortion"]["k2"], 0, 0, 0])
    assert [int(fs.getNode(k).real()) for k in ("image_width", "image_height")] == doc["image_size"]
    fs.release()


def test_K_std_is_positive_and_small(doc):
    s = doc["K_std"]
    K = np.array(doc["K"])
    for key in ("fx", "fy", "cx", "cy"):
        assert 0 < s[key] < 0.01 * K[0, 0], (key, s[key])
    assert s["skew"] is None and "skew" in s["held"] and s["sigma_px"] > 0
    cov = np.array(s["covariance"]["matrix"])
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [s["fx"], s["fy"], s["cx"], s["cy"]], rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # the cluster-robust sigmas: rendered images' errors are close to independent, so the sandwich
    # (sampling error a few % over thousands of points, leverage bias tens of %) lies within a factor
    # 2 of sigma^2 (J^T J)^-1 — a lost factor, a wrong mapping or scale would not
    r = s["robust"]
    for key in ("fx", "fy", "cx", "cy"):
        assert 0.5 < r[key] / s[key] < 2.0, (key, r[key], s[key])
    assert r["skew"] is None


def test_undistorted_project_is_pinhole_with_every_image(run_out, doc):
    import pycolmap

    u = pycolmap.Reconstruction(str(run_out / "undistorted" / "sparse" / "0"))
    cam = u.cameras[1]
    assert cam.model_name == "PINHOLE" and u.num_reg_images() == 10
    assert sorted(p.name for p in (run_out / "undistorted" / "images").iterdir()) == sorted(doc["registered_images"])
    # a pinhole run: nothing to undistort, the camera is K (COLMAP's convention)
    K = np.array(doc["K"])
    np.testing.assert_allclose(np.asarray(cam.calibration_matrix())[:2, :2], K[:2, :2], rtol=1e-9)
    assert u.compute_mean_reprojection_error() < 1.0


def test_the_report_links_every_output_file(run_out):
    import re

    text = (run_out / "report.html").read_text(encoding="utf-8")
    hrefs = set(re.findall(r'href="([^"]+)"', text))
    manifest = json.loads((run_out / ".sfmcal-manifest.json").read_text())["files"]
    expect = {f for f in manifest if not f.startswith("cache/")} | {"report.html"}
    assert hrefs == expect
    assert {"transforms.json", "camera.yaml", "mesh.ply", "colmap/sparse/0/images.bin"} <= hrefs
    assert all((run_out / h).exists() for h in hrefs)
    assert "±1σ" in text and "rotation axis spread" in text and "The black bar is" in text


@pytest.mark.slow
def test_two_runs_with_the_same_seed_write_byte_identical_meshes(run_out, tmp_path):
    """A second run (its own process, reusing the first's cached stages; the metric stage and the
    export are recomputed) writes the same mesh bytes."""
    first = {n: (run_out / n).read_bytes() for n in ("mesh.ply", "mesh.obj")}
    again = tmp_path / "again"
    subprocess.run(["cp", "-r", str(run_out), str(again)], check=True)
    subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(SAMPLE), "-o", str(again), "-q",
                    "--seed", "0", "--overwrite"], check=True, timeout=900)
    for n, data in first.items():
        assert len(data) > 100000 and (again / n).read_bytes() == data


def test_no_two_points_share_an_observation_pixel(model):
    """Issue 13 item 6: OpenCV repeats a keypoint per dominant orientation; one keypoint per location is
    kept (pipeline.features.unique_locations), so fewer than 1 % of the model's observations may
    share their pixel with an observation of another 3D point in the same image (9 959 of 28 121 did)."""
    rows = []
    for image_id, im in model.images.items():
        for p in im.points2D:
            if p.has_point3D():
                rows.append((image_id, p.xy[0], p.xy[1], p.point3D_id))
    a = np.array(rows)
    assert len(a) > 10000
    _, inverse, counts = np.unique(a[:, :3], axis=0, return_inverse=True, return_counts=True)
    shared = counts[inverse.ravel()] > 1
    assert shared.sum() < 0.01 * len(a), shared.sum()
