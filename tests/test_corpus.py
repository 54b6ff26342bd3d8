"""The robustness corpus (issue 11): scene specifications, rendering cache, table, CLI wiring."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from pipeline import sample_scene as ss
from pipeline.cli import main
from pipeline.datasets import load_ground_truth
from pipeline.experiments import corpus
from pipeline.experiments import corpus_table as table
from pipeline.errors import exit_code
from sfmcal.errors import SfmcalError

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def specs():
    return {seed: corpus.make_specs(seed, 20) for seed in SEEDS}


def _consecutive_axes(poses) -> np.ndarray:
    """World-frame unit axes (n - 1, 3) of the rotations between consecutive views."""
    out = []
    for (Ra, _), (Rb, _) in zip(poses, poses[1:]):
        D = Rb @ Ra.T
        w = np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
        out.append(Ra.T @ (w / np.linalg.norm(w)))
    return np.array(out)


def _tiny(spec, size=(64, 48), views=3):
    """The same scene at a tiny size (K rescaled in the pixel-centre convention) and 3 views."""
    s = size[0] / spec.image_size[0]
    K = spec.K.copy()
    K[:2, :2] *= s
    K[:2, 2] = (K[:2, 2] + 0.5) * s - 0.5
    return dataclasses.replace(spec, image_size=size, K=K, poses=spec.poses[:views])


def test_specs_are_deterministic_and_do_not_depend_on_the_scene_count(specs):
    again = corpus.make_specs(0, 20)
    assert [s.ground_truth() for s in again] == [s.ground_truth() for s in specs[0]]
    fewer = corpus.make_specs(0, 4)
    assert [s.ground_truth() for s in fewer] == [s.ground_truth() for s in specs[0][:4]]
    other = specs[1]
    assert all(not np.allclose(a.K, b.K) for a, b in zip(specs[0], other))
    assert len({s.seed for s in specs[0]}) == 20  # 20 texture sets


def test_specs_draw_within_the_stated_ranges(specs):
    all_specs = [s for seed in SEEDS for s in specs[seed]]
    fw, asp, dx, dy = [], [], [], []
    for s in all_specs:
        w, h = s.image_size
        K = s.K
        assert (w, h) in corpus.SIZES
        assert K[0, 1] == 0 and K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1
        fw += [K[0, 0] / w, K[1, 1] / w]
        asp.append(K[0, 0] / K[1, 1])
        dx.append((K[0, 2] - (w - 1) / 2) / w)
        dy.append((K[1, 2] - (h - 1) / 2) / h)
        assert 8 <= s.n_views <= 12
        for R, t in s.poses:
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0)
    fw, asp, dx, dy = map(np.array, (fw, asp, dx, dy))
    assert fw.min() >= 0.6 and fw.max() <= 2.0
    assert asp.min() >= 0.97 and asp.max() <= 1.03
    assert np.abs(dx).max() <= 0.05 and np.abs(dy).max() <= 0.05
    # the ranges are used, not a corner of them
    assert fw.min() < 0.75 and fw.max() > 1.85
    assert asp.min() < 0.98 and asp.max() > 1.02
    assert np.abs(dx).max() > 0.04 and np.abs(dy).max() > 0.04
    assert {s.n_views for s in all_specs} == set(range(8, 13))
    assert {s.image_size for s in all_specs} == set(corpus.SIZES)


def test_every_path_type_is_in_the_corpus_with_six_level_walkarounds(specs):
    paths = [s.path for s in specs[0]]
    assert set(paths) == {"orbit", "walkaround-level", "arc", "sideways"}
    assert paths.count("walkaround-level") == 6
    assert [s.near_critical for s in specs[0]] == [p == "walkaround-level" for p in paths]


def test_level_walkarounds_rotate_about_nearly_one_vertical_axis_and_the_others_do_not(specs):
    for seed in SEEDS:
        for s in specs[seed]:
            A = _consecutive_axes(s.poses)
            A = A * np.sign(A @ A[0])[:, None]
            second = np.linalg.svd(A / np.sqrt(len(A)), compute_uv=False)[1]
            tilt = np.degrees(np.arccos(np.abs(A[:, 2])))  # from the vertical
            if s.near_critical:
                assert second < 0.25, (seed, s.name, second)
                assert np.median(tilt) < 15, (seed, s.name, tilt)  # measured 4-13°
                # near-critical, not exactly critical (a turntable): like fountain-P11's 0.07
                assert 0.02 < s.axis_spread() < 0.15, (seed, s.name)
            else:
                assert second > 0.35, (seed, s.name, second)
                assert tilt.max() > 45, (seed, s.name, tilt)  # measured >= 54°
                assert s.axis_spread() > 0.3, (seed, s.name)
            # a level walk keeps one camera height
            heights = np.array([(-R.T @ t)[2] for R, t in s.poses])
            if s.path == "walkaround-level":
                assert np.ptp(heights) < 1e-9
            else:
                assert np.ptp(heights) > 0.1


def test_every_view_sees_the_scene_from_above_the_floor(specs):
    for s in specs[0]:
        w, h = s.image_size
        for R, t in s.poses:
            C = -R.T @ t
            assert C[2] > 0.5 and np.linalg.norm(C - ss.TARGET) > 1.2
            assert not (np.all((C[:2] > -0.05) & (C[:2] < 1.05)) and C[2] < 1.05)  # not inside the box
            x = s.K @ (R @ ss.TARGET + t)
            assert x[2] > 0
            u, v = x[:2] / x[2]
            assert 0.2 * w < u < 0.8 * w and 0.2 * h < v < 0.8 * h, (s.name, u, v)


def test_a_tiny_scene_renders_once_and_reads_back_as_ground_truth(tmp_path, specs):
    spec = _tiny(specs[0][2])
    d = tmp_path / spec.name
    assert not corpus.is_rendered(spec, d)
    seconds = corpus.render_scene(spec, d)
    assert seconds is not None and corpus.is_rendered(spec, d)
    names = sorted(p.name for p in (d / "images").iterdir())
    assert names == ["view_00.png", "view_01.png", "view_02.png"]
    gt = json.loads((d / "ground_truth.json").read_text())
    assert gt["spec"]["path"] == "arc" and gt["spec"]["render_version"] == corpus.RENDER_VERSION
    np.testing.assert_array_equal(gt["K"], spec.K)
    read = load_ground_truth(d)  # scene_par.txt, as `sfmcal bench` reads it
    assert read.source == "middlebury" and read.image_size == (64, 48)
    np.testing.assert_allclose(read.K, spec.K, rtol=1e-15)
    np.testing.assert_allclose(read.R, [R for R, _ in spec.poses], atol=1e-15)
    scene = ss.build_scene(spec.seed)
    R, t = spec.poses[1]
    png = cv2.cvtColor(cv2.imread(str(d / "images" / "view_01.png")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(png, ss.render(scene, spec.K, R, t, spec.image_size, corpus.SUPERSAMPLE)[0])
    # cached: not rendered again; another K or a missing image is
    mtime = (d / "images" / "view_00.png").stat().st_mtime_ns
    assert corpus.render_scene(spec, d) is None
    assert (d / "images" / "view_00.png").stat().st_mtime_ns == mtime
    K2 = spec.K.copy()
    K2[0, 0] += 1
    assert not corpus.is_rendered(dataclasses.replace(spec, K=K2), d)
    (d / "images" / "view_02.png").unlink()
    assert not corpus.is_rendered(spec, d)


def _row(index, near_critical, exit_code=0, focal=0.1, pp=1.0, **extra):
    row = {"scene": f"scene_{index:02d}", "index": index, "path": "walkaround-level" if near_critical else "orbit",
           "near_critical": near_critical, "K_true": [[1000.0, 0, 520.2], [0, 990.0, 380.1], [0, 0, 1]],
           "image_size": [1024, 768], "n_views": 9, "axis_spread_true": 0.05, "exit_code": exit_code,
           "seconds": 12.3}
    if exit_code == 0:
        row.update(focal_error_percent=focal, pp_error_px=pp, self_focal_error_percent=1.5, self_pp_error_px=9.0)
    else:
        row["error"] = "no plausible camera among 3 candidate planes; take more views"
    row.update(extra)
    return row


def test_limits_and_the_table_on_fake_results():
    rows = [
        _row(0, False, focal=0.5, pp=3.0),  # on the limits: pass
        _row(1, True, focal=0.2, pp=7.0),  # near-critical: 10 px allowed
        _row(2, False, focal=0.2, pp=7.0),  # 3 px only
        _row(3, False, focal=0.51, pp=0.5),
        _row(4, False, exit_code=7),
        _row(5, False, focal=0.1, pp=20.0, assumptions=["principal point at the image centre"], commit="def4567"),
    ]
    assert [table.within_limits(r) for r in rows] == [True, True, False, False, False, False]
    md = table.markdown_table(list(reversed(rows)))
    lines = md.strip().splitlines()
    assert len(lines) == 2 + len(rows)
    assert all(line.count("|") == lines[0].count("|") for line in lines)
    assert lines[2].startswith("| scene_00 |") and "**pass**" in lines[2]
    assert "| yes |" in lines[3] and "**pass**" in lines[3]
    assert lines[4].endswith("| fail | 12.3 |")
    assert "| 7 | – | – |" in lines[6]
    assert "20.00 (assumed)" in lines[7]
    assert "1000.0, 990.0, 520.2, 380.1" in lines[2]
    assert table.pass_line(rows).startswith("2 of 6 within the limits")
    doc = table.corpus_markdown(rows, {"command": "sfmcal experiment corpus -o X", "commit": "abc", "date": "d"})
    assert "2 of 6 within the limits" in doc and "scene_04: exit 7: no plausible camera" in doc
    assert "Commit: abc" in doc and "other commits: scene_05 (def4567)" in doc


def test_run_scene_records_a_pipeline_error_instead_of_raising(tmp_path, specs):
    d = tmp_path / "scene_00"
    (d / "images").mkdir(parents=True)  # no images: an input error, exit 3
    row = corpus.run_scene(specs[0][0], d)
    assert row["exit_code"] == 3 and "image" in row["error"]
    assert row["within_limits"] is False and row["scene"] == "scene_00"
    assert table.markdown_table([row]).count("| fail |") == 1


def test_run_scene_refuses_to_delete_a_folder_sfmcal_did_not_write(tmp_path, specs):
    d = tmp_path / "scene_00"
    (d / "out").mkdir(parents=True)
    (d / "out" / "notes.txt").write_text("mine")
    with pytest.raises(SfmcalError) as err:
        corpus.run_scene(specs[0][0], d)
    assert exit_code(err.value) == 4 and (d / "out" / "notes.txt").exists()


def test_parse_only():
    assert corpus.parse_only("7,3, 3", 20) == [3, 7]
    assert corpus.parse_only(None, 3) == [0, 1, 2]
    for bad in ("x", "20", "-1", ","):
        with pytest.raises(SfmcalError) as err:
            corpus.parse_only(bad, 20)
        assert exit_code(err.value) == 2


def test_the_command_renders_runs_and_keeps_earlier_rows(tmp_path, monkeypatch, capsys):
    real = corpus.scene_spec
    monkeypatch.setattr(corpus, "scene_spec", lambda seed, i: _tiny(real(seed, i), views=2))
    out = tmp_path / "c"
    with pytest.raises(SystemExit) as ex:
        main(["experiment", "corpus", "-o", str(out), "--scenes", "2", "--render-only", "-q"])
    assert ex.value.code == 0
    assert all(corpus.is_rendered(corpus.scene_spec(0, i), out / f"scene_{i:02d}") for i in range(2))
    assert not (out / "corpus.json").exists()

    def fake_run(spec, scene_dir, config=None, reuse_cache=False):
        return {**corpus.base_row(spec), "exit_code": 0, "focal_error_percent": 0.1 * (spec.index + 1),
                "pp_error_px": 1.0, "seconds": 1.0, "within_limits": True}

    monkeypatch.setattr(corpus, "run_scene", fake_run)
    for only in ("1", "0"):
        with pytest.raises(SystemExit) as ex:
            main(["experiment", "corpus", "-o", str(out), "--scenes", "2", "--only", only, "-q"])
        assert ex.value.code == 0
    doc = json.loads((out / "corpus.json").read_text())
    assert [r["scene"] for r in doc["scenes"]] == ["scene_00", "scene_01"]  # the --only 1 row was kept
    assert doc["meta"]["complete"] and doc["meta"]["command"].startswith("sfmcal experiment corpus")
    md = (out / "corpus.md").read_text()
    assert "2 of 2 within the limits" in md and "| 0.200 |" in md
    assert "2 of 2 within the limits" in capsys.readouterr().out


@pytest.mark.slow
def test_one_corpus_scene_end_to_end(tmp_path):
    """Scene 2 of the default corpus (arc, 800x600, 8 views) rendered and calibrated: a sanity
    bound, not issue 11's limit (measured at commit 5700b54: focal 0.027 %, pp 3.43 px)."""
    spec = corpus.scene_spec(corpus.DEFAULT_SEED, 2)
    d = tmp_path / spec.name
    corpus.render_scene(spec, d)
    row = corpus.run_scene(spec, d)
    assert row["exit_code"] == 0, row.get("error")
    assert row["registered"] == spec.n_views
    assert row["focal_error_percent"] < 1.0 and row["pp_error_px"] < 10.0
    assert row["self_focal_error_percent"] < 5.0
