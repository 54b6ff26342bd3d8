"""Issue 17's consumer-camera stand-ins: the specification, a tiny render, the verdict, the CLI wiring."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from pipeline import sample_scene as ss
from pipeline.cli import main
from pipeline.datasets import load_ground_truth
from pipeline.experiments import consumer_corpus as cc


@pytest.fixture(scope="module")
def specs():
    return [cc.consumer_spec(i) for i in range(cc.N_SETS)]


def test_specs_are_deterministic_and_in_the_consumer_ranges(specs):
    again = [cc.consumer_spec(i) for i in range(cc.N_SETS)]
    assert [s.ground_truth() for s in specs] == [s.ground_truth() for s in again]
    assert len(specs) >= 8
    for s in specs:
        w, h = s.render_size
        K = s.K_render
        assert K[0, 0] == K[1, 1] and K[0, 1] == 0.0  # square pixels, no skew
        if s.index != cc.ISSUE_SET:
            assert cc.FOCAL_RANGE[0] * w <= K[0, 0] <= cc.FOCAL_RANGE[1] * w
        assert abs(K[0, 2] - (w - 1) / 2) <= cc.PP_OFFSET * w and abs(K[1, 2] - (h - 1) / 2) <= cc.PP_OFFSET * h
        assert cc.K1_RANGE[0] <= s.k1 <= cc.K1_RANGE[1]
        assert s.k2 == 0.0 or cc.K2_RANGE[0] <= s.k2 <= cc.K2_RANGE[1]
        assert cc.VIEWS_RANGE[0] <= s.n_views <= cc.VIEWS_RANGE[1]
        assert cc.CAMERA_QUALITY[0] <= s.camera_quality <= cc.CAMERA_QUALITY[1]
        if s.delivery == "downscaled":
            assert cc.JPEG_QUALITY[0] <= s.jpeg_quality <= cc.JPEG_QUALITY[1]
            assert s.image_size == (1024, 768)
        else:
            assert s.jpeg_quality is None and s.image_size == tuple(cc.RENDER_SIZE)
    # the draws cover the ranges: barrel and pincushion, wide and long, both deliveries, a near-critical path
    k1 = [s.k1 for s in specs]
    f = [s.K_render[0, 0] / s.render_size[0] for s in specs]
    assert min(k1) < -0.1 and max(k1) > 0.0 and min(f) < 0.9 and max(f) > 1.3
    assert {s.delivery for s in specs} == {"camera", "downscaled"}
    assert any(s.path in cc.NEAR_CRITICAL for s in specs) and any(s.k2 != 0 for s in specs)
    issue = specs[cc.ISSUE_SET]
    assert issue.n_views == 11 and issue.K[0, 0] == pytest.approx(1051.0)


def test_delivered_K_is_the_downscaled_render_K():
    """A downscaled view (lens, noise and vignetting off, JPEG at 100) matches the renderer's own
    2x-supersampled view at the ground truth's K; K half a pixel off (the corner convention) matches worse."""
    spec = cc.at_render_size(cc.consumer_spec(0), (256, 192))
    spec = dataclasses.replace(spec, k1=0.0, k2=0.0, noise=0.0, vignetting=0.0, camera_quality=100, jpeg_quality=100)
    assert spec.delivery == "downscaled" and spec.image_size == (128, 96)
    scene = ss.build_scene(spec.seed)
    R, t = spec.poses[0]
    got = cc.decode_jpeg(cc.render_view(scene, spec, R, t, np.random.default_rng(0))).astype(float)
    assert got.shape == (96, 128, 3)
    direct, _, _ = ss.render(scene, spec.K, R, t, spec.image_size, 2)
    shifted = spec.K.copy()
    shifted[:2, 2] += 0.5
    wrong, _, _ = ss.render(scene, shifted, R, t, spec.image_size, 2)
    err, err_wrong = np.abs(got - direct).mean(), np.abs(got - wrong).mean()
    assert err < 0.5 * err_wrong


def test_tiny_render_writes_jpegs_the_ground_truth_reader_reads(tmp_path):
    spec = cc.at_render_size(cc.consumer_spec(1), (128, 96))
    spec = dataclasses.replace(spec, poses=spec.poses[:3])
    seconds = cc.render_set(spec, tmp_path / "s")
    assert seconds is not None and cc.render_set(spec, tmp_path / "s") is None  # cached the second time
    names = sorted(p.name for p in (tmp_path / "s" / "images").iterdir())
    assert names == ["view_00.jpg", "view_01.jpg", "view_02.jpg"]
    raw = (tmp_path / "s" / "images" / "view_00.jpg").read_bytes()
    assert raw[:2] == b"\xff\xd8"  # a JPEG, not a PNG named .jpg
    assert cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR).shape == (48, 64, 3)
    gt = load_ground_truth(tmp_path / "s")
    np.testing.assert_allclose(gt.K, spec.K)
    assert gt.image_size == (64, 48) and gt.image_names == names
    doc = json.loads((tmp_path / "s" / "ground_truth.json").read_text())
    assert doc["distortion"]["k1"] == spec.k1 and doc["spec"]["jpeg_quality"] == spec.jpeg_quality


def test_the_lens_moves_the_corners_by_the_model():
    """With k1 < 0 (barrel) a delivered view differs from the pinhole view most at the corners."""
    base = cc.at_render_size(cc.consumer_spec(5), (256, 192))
    base = dataclasses.replace(base, noise=0.0, vignetting=0.0, camera_quality=100, jpeg_quality=100)
    assert base.k1 < -0.1
    scene = ss.build_scene(base.seed)
    R, t = base.poses[0]
    rng = np.random.default_rng(0)
    lens = cc.decode_jpeg(cc.render_view(scene, base, R, t, rng)).astype(float)
    pin = cc.decode_jpeg(cc.render_view(scene, dataclasses.replace(base, k1=0.0, k2=0.0), R, t, rng)).astype(float)
    d = np.abs(lens - pin).mean(axis=2)
    centre = d[36:60, 48:80].mean()
    corners = np.mean([d[:12, :16].mean(), d[:12, -16:].mean(), d[-12:, :16].mean(), d[-12:, -16:].mean()])
    assert corners > 3 * centre


def _row(code, **kw):
    return {"exit_code": code, **kw}


def test_verdict_is_issue_17s_acceptance():
    K_true = np.array([[1051.0, 0, 511.5], [0, 1051.0, 383.5], [0, 0, 1]])
    issue_K = np.array([[1582.3, 0, 489.8], [0, 1133.7, 325.0], [0, 0, 1]])  # the issue's exit-0 K
    m = cc.measure(issue_K, K_true)
    bad = _row(0, focal_error_percent=m["focal"], aspect_error_percent=cc.aspect_error_percent(issue_K))
    assert m["focal"] == pytest.approx(29.2, abs=0.1) and bad["aspect_error_percent"] > 39
    assert cc.verdict(bad) == "CONFIDENT WRONG K"
    assert cc.verdict(_row(0, focal_error_percent=2.9, aspect_error_percent=0.9)) == "calibrated"
    assert cc.verdict(_row(0, focal_error_percent=3.1, aspect_error_percent=0.1)) == "CONFIDENT WRONG K"
    assert cc.verdict(_row(0, focal_error_percent=0.1, aspect_error_percent=1.1)) == "CONFIDENT WRONG K"
    assert cc.verdict(_row(7, diagnosis={"failed": ["aspect_ratio"]})) == "refused"
    assert cc.verdict(_row(7, diagnosis=None)) == "exit 7 without diagnosis.json"
    assert cc.verdict(_row(6)) == "other exit 6"


def test_cli_lists_the_command_and_refuses_a_bad_set_number(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["experiment", "consumer", "--help"])
    assert e.value.code == 0 and "issue 17" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["experiment", "consumer", "-o", str(tmp_path / "c"), "--only", str(cc.N_SETS), "-q"])
    assert e.value.code == 2
    assert not (tmp_path / "c").exists()


@pytest.mark.slow
def test_one_full_set_gets_an_acceptable_verdict(tmp_path):
    """Set 1 at full size through `sfmcal run`: calibrated or refused, never a confident wrong K."""
    rows = cc.run_consumer_corpus(tmp_path, only=[1])
    assert rows[0]["verdict"] in ("calibrated", "refused")


def test_jitter_sets_move_K_from_shot_to_shot_about_the_nominal_one(specs):
    for s in specs:
        per_shot = s.ground_truth()["spec"].get("per_shot_K")
        if s.index not in cc.JITTER_SETS:
            assert per_shot is None and s.jitter is None
            continue
        Ks = np.array(per_shot)
        assert Ks.shape == (s.n_views, 3, 3)
        assert np.all(Ks[:, 0, 0] == Ks[:, 1, 1])  # still square pixels
        rel_f = Ks[:, 0, 0] / s.K[0, 0] - 1
        dpp = (Ks[:, :2, 2] - s.K[:2, 2]) / s.image_size[0]
        assert 0 < np.abs(rel_f).max() < 5 * cc.JITTER_F and 0 < np.abs(dpp).max() < 5 * cc.JITTER_PP


@pytest.mark.slow
def test_a_set_whose_K_moves_between_shots_is_calibrated_and_says_so(tmp_path):
    """Set 11 (8 views, f moved by focus breathing and the principal point by image stabilisation
    from shot to shot: ground_truth.json's per-shot K) was refused (exit 7, self_calibration_residual
    5.1 against 4.0) with a K 0.34 % off. Now it is calibrated, its residual check passed as the
    intrinsics varying between shots, with a warning; the estimated between-shot spread of f is of the
    size of the shots' own (truth 0.31 %, measured 0.21 %: within a factor 2.5 either way, the sd of
    8 views' focal lengths having about 25 % relative error). K_std carries the shared K's error under
    that variation (simulated): the K's true error is within its 99.9 % interval."""
    rows = cc.run_consumer_corpus(tmp_path, only=[11])
    row = rows[0]
    assert row["verdict"] == "calibrated" and row["focal_error_percent"] < 1.0, row
    doc = json.loads((tmp_path / "set_11" / "out" / "calibration.json").read_text())
    res = next(c for c in doc["checks"] if c["name"] == "self_calibration_residual")
    assert res["value"] > res["limit"] and res["detail"]["passed_as"] == "intrinsics varying between shots"
    assert any("differ between shots" in w for w in doc["warnings"])
    shots = np.array(json.loads((tmp_path / "set_11" / "ground_truth.json").read_text())["spec"]["per_shot_K"])
    true_sd = np.std(shots[:, 0, 0], ddof=1) / np.mean(shots[:, 0, 0])
    ratio = res["detail"]["between_shots"]["excess_sd"]["focal_relative"] / true_sd
    assert 0.4 < ratio < 2.5, ratio
    # K_std's noise-only sigmas (0.44 px in cx) miss the shared K's error under the variation (cx 7.8 px
    # off); with the simulated between-shot part added the error is within the 99.9 % interval
    K, K_true, std = np.array(doc["K"]), np.array(row["K_true"]), doc["K_std"]
    for name, (i, j) in {"fx": (0, 0), "cx": (0, 2), "cy": (1, 2)}.items():
        total = np.hypot(std[name], std["between_shots"][name])
        assert abs(K[i, j] - K_true[i, j]) < 3.29 * total, (name, K[i, j], K_true[i, j], std[name], total)


def test_another_master_seed_draws_another_corpus_of_the_same_families(specs):
    """``--seed`` draws sets a constant tuned on the default corpus has not seen: other draws, the
    same families (ranges, the issue's set, the jitter sets), the seed in the ground truth and in
    the command that renders it again."""
    other = [cc.consumer_spec(i, 5) for i in range(cc.N_SETS)]
    assert all(not np.allclose(a.K_render, b.K_render) for a, b in zip(specs, other) if a.index != cc.ISSUE_SET)
    for s in other:
        gt = s.ground_truth()
        assert gt["spec"]["master_seed"] == 5 and "--seed 5" in json.dumps(gt)
        if s.index != cc.ISSUE_SET:
            assert cc.FOCAL_RANGE[0] * s.render_size[0] <= s.K_render[0, 0] <= cc.FOCAL_RANGE[1] * s.render_size[0]
    assert other[cc.ISSUE_SET].n_views == cc.ISSUE_VIEWS and other[cc.ISSUE_SET].K[0, 0] == pytest.approx(1051.0)
    assert all((s.jitter is not None) == (s.index in cc.JITTER_SETS) for s in other)
    assert "--seed" not in json.dumps(specs[0].ground_truth())


def test_a_folder_of_one_seed_is_not_mixed_with_another(tmp_path):
    (tmp_path / "consumer.json").write_text(json.dumps({"meta": {"master_seed": 17}, "sets": []}))
    with pytest.raises(cc.OutputError, match="seed 17, not 5"):
        cc.run_consumer_corpus(tmp_path, only=[0], render_only=True, master_seed=5)
    with pytest.raises(SystemExit) as e:
        main(["experiment", "consumer", "-o", str(tmp_path), "--only", "0", "--seed", "5", "-q"])
    assert e.value.code != 0
