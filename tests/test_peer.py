"""The pycolmap peer runner."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.datasets import load_ground_truth
from pipeline.ground_truth_errors import compare
from pipeline.peer import CONFIGS, _options, markdown_table, run_peer
from pipeline.errors import EXIT_INPUT, exit_code
from sfmcal.errors import SfmcalError

DATASETS = (Path(__file__).resolve().parent.parent.parent / "shared" / "datasets").resolve()
TEMPLE = DATASETS / "templeRing"


def test_configs_set_the_documented_pycolmap_options():
    model, _, _, mapping = _options("default", 2)
    assert model == "SIMPLE_RADIAL" and mapping.ba_refine_principal_point is False
    model, ex, ma, mapping = _options("pinhole", 2)
    assert model == "PINHOLE" and mapping.ba_refine_principal_point is True
    assert ex.num_threads == 2 and ma.num_threads == 2 and mapping.num_threads == 2
    import pycolmap
    model, _, _, mapping = _options("global", 1)
    assert isinstance(mapping, pycolmap.GlobalPipelineOptions) and mapping.num_threads == 1
    assert CONFIGS == ("default", "pinhole", "global")


def test_unknown_config_and_empty_folder_are_refused(tmp_path):
    with pytest.raises(SfmcalError, match="unknown pycolmap config") as e:
        _options("fancy", 2)
    assert exit_code(e.value) == EXIT_INPUT
    (tmp_path / "images").mkdir()
    with pytest.raises(SfmcalError, match="no images") as e:
        run_peer(tmp_path / "images", tmp_path / "work", "default")
    assert exit_code(e.value) == EXIT_INPUT


def test_markdown_table_has_one_row_per_run():
    row = {"dataset": "d", "config": "default", "focal_error_percent": 0.1,
           "fx_error_percent": 0.05, "fy_error_percent": 0.15, "principal_point_error_px": 7.5,
           "frobenius_error": 0.005, "center_error_median": None,
           "center_error_relative_median": None, "rotation_error_median_deg": None,
           "rotation_error_max_deg": None, "registered": 3, "total": 4, "seconds": 1.25,
           "cpu_seconds": 2.0, "load": 0.5, "load_after": 1.25}
    table = markdown_table([row, {"dataset": "d", "config": "global", "error": "boom"}])
    lines = table.splitlines()
    assert len(lines) == 4
    assert "| d | default | 0.100 (0.050 / 0.150) | 7.50 | 0.00500 |" in lines[2]
    assert "| 3/4 | 1.2 | 2.0 | 0.5 → 1.2 |" in lines[2] and "failed: boom" in lines[3]
    assert all(ln.count("|") == 12 for ln in lines)


@pytest.mark.slow
@pytest.mark.skipif(not TEMPLE.is_dir(), reason="../shared/datasets not present")
def test_run_peer_on_six_temple_views(tmp_path):
    gt = load_ground_truth(TEMPLE)
    images = tmp_path / "images"
    images.mkdir()
    names = gt.image_names[:6]
    for n in names:  # links, not copies, of the shared data
        (images / n).symlink_to(TEMPLE / "images" / n)
    res = run_peer(images, tmp_path / "work", "default", num_threads=2)
    assert res.total == 6 and res.registered >= 5
    assert set(res.names) <= set(names)
    assert res.R.shape == (res.registered, 3, 3) and res.t.shape == (res.registered, 3)
    assert res.camera_model == "SIMPLE_RADIAL"
    # COLMAP's default holds the principal point at (w/2, h/2) in its corner convention:
    # in ours that is (w/2 - 0.5, h/2 - 0.5) exactly
    np.testing.assert_allclose(res.K[:2, 2], [319.5, 239.5], atol=1e-9)
    assert res.K[0, 0] == res.K[1, 1]
    assert res.seconds == pytest.approx(sum(res.timings.values()), rel=1e-6)
    assert 0 < res.cpu_seconds < 4 * res.seconds
    import pycolmap
    assert pycolmap.Reconstruction(str(res.model_dir)).num_reg_images() == res.registered
    r = compare(res, gt)
    assert r["registered"] == res.registered
    assert r["focal_error_percent"] < 15.0
    assert r["rotation_error_median_deg"] < 3.0


def test_drop_focal_prior_resets_an_exif_focal(tmp_path):
    import pycolmap

    from pipeline.peer import drop_focal_prior

    path = tmp_path / "database.db"
    db = pycolmap.Database.open(str(path))
    cam = pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=1000, height=600,
                          params=[700.0, 500.0, 300.0, 0.0])
    cam.has_prior_focal_length = True  # as if read from EXIF
    db.write_camera(cam, use_camera_id=True)
    db.close()
    assert drop_focal_prior(path) == 1
    db = pycolmap.Database.open(str(path))
    (back,) = db.read_all_cameras()
    db.close()
    assert back.has_prior_focal_length is False
    np.testing.assert_allclose(back.params, [1200.0, 500.0, 300.0, 0.0])
    assert drop_focal_prior(path) == 0
