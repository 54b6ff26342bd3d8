"""Issue 4's acceptance on the real photographs: `sfmcal run` on fountain-P11 and Herz-Jesus-P8
registers every image and lands within 0.2 % in focal length and 3 px in principal point of the
ground truth after bundle adjustment, and within 3 % in focal length from self-calibration alone;
on the turntable templeRing (a critical motion) within 1.5 % in focal length, calibrated under
the assumptions calibration.json states.

Slow (~20-40 s a dataset): `python -m pytest -m slow tests/test_real_datasets.py`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.datasets import load_ground_truth
from pipeline.ground_truth_errors import focal_error_percent, principal_point_error_px
from pipeline.run import PipelineConfig, run_pipeline
from pipeline.errors import exit_code
from sfmcal.errors import CalibrationError

DATASETS = (Path(__file__).resolve().parent.parent.parent / "shared" / "datasets").resolve()


def _run(name: str, out: Path):
    """The default run on a shared dataset (skipped when absent): -> (ground truth, calibration.json);
    every image must be registered."""
    if not (DATASETS / name).is_dir():
        pytest.skip("../shared/datasets not present")
    gt = load_ground_truth(DATASETS / name)
    run_pipeline(DATASETS / name / "images", out, PipelineConfig(mesh="none"))
    doc = json.loads((out / "calibration.json").read_text())
    assert len(doc["registered_images"]) == doc["n_images"] == len(gt.image_names)
    return gt, doc


@pytest.mark.slow
@pytest.mark.parametrize("name", ["fountain-P11", "Herz-Jesus-P8"])
def test_strecha_dataset_meets_issue_4(name, tmp_path):
    gt, doc = _run(name, tmp_path / "out")
    assert doc["assumptions"] == []
    K, K_self = np.array(doc["K"]), np.array(doc["K_self_calibration"])
    assert focal_error_percent(K, gt.K).mean <= 0.2
    assert principal_point_error_px(K, gt.K) <= 3.0
    assert focal_error_percent(K_self, gt.K).mean <= 3.0


@pytest.mark.slow
def test_templering_turntable_meets_issue_4_under_stated_assumptions(tmp_path):
    name = "templeRing"
    gt, doc = _run(name, tmp_path / "out")
    assert doc["assumptions"] == ["zero skew", "square pixels", "principal point at the image centre"]
    assert doc["rotation_axis_spread"][1] < 0.02 and any("ASSUMING" in w for w in doc["warnings"])
    K = np.array(doc["K"])
    assert focal_error_percent(K, gt.K).mean <= 1.0  # issue 11's limit
    with pytest.raises(CalibrationError) as e:  # without the assumptions the run refuses (exit 7)
        run_pipeline(DATASETS / name / "images", tmp_path / "strict",
                     PipelineConfig(mesh="none", critical_motion="fail"))
    assert exit_code(e.value) == 7


@pytest.mark.slow
def test_castle_calibrates_every_image(tmp_path):
    """Issue 11: castle-P19 (the courtyard on which the DLT-chain reconstruction ended non-quasi-affine,
    exit 7) registers all 19 images within 0.3 % in focal length and 4 px in principal point."""
    gt, doc = _run("castle-P19", tmp_path / "out")
    assert doc["assumptions"] == []
    K, K_self = np.array(doc["K"]), np.array(doc["K_self_calibration"])
    assert focal_error_percent(K, gt.K).mean <= 0.3
    assert principal_point_error_px(K, gt.K) <= 4.0
    assert focal_error_percent(K_self, gt.K).mean <= 3.0


@pytest.mark.slow
def test_castle_K_does_not_depend_on_the_bootstrap_focal_length(tmp_path):
    """Issue 11: the projective reconstruction is grown under a guessed focal length and then
    released; bootstraps at 0.6 and 1.6 times the default give the same K (1e-3 relative)."""
    if not (DATASETS / "castle-P19").is_dir():
        pytest.skip("../shared/datasets not present")
    from pipeline.layout import OutputDir
    from pipeline.run import Context, run_through_tracks
    from sfmcal.calibrate import calibrate_tracks
    from sfmcal.incremental import DEFAULT_FOCAL_FACTOR

    out = OutputDir(tmp_path / "stages", overwrite=True)
    ctx = Context(image_dir=DATASETS / "castle-P19" / "images", out=out, config=PipelineConfig(mesh="none"))
    run_through_tracks(ctx)
    size = ctx.images.size
    Ks = [calibrate_tracks(ctx.tracks.xy, size, bootstrap_focal=f * DEFAULT_FOCAL_FACTOR * max(size),
                           critical_motion="constrain").K for f in (0.6, 1.6)]
    rel = np.abs(Ks[0] - Ks[1]).max() / Ks[0][0, 0]
    assert rel <= 1e-3, (Ks, rel)
