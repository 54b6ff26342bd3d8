"""`sfmcal experiment seed`: the seed's experiments on our generator (pipeline/experiments/paper.py)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.experiments import paper as exp
from sfmcal.synthetic import random_scene


def _read(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_frobenius_error_exact():
    K = np.array([[200.0, 3.0, 500.0], [0.0, 210.0, 480.0], [0.0, 0.0, 1.0]])
    assert exp.frobenius_error(K, 7.0 * K) == pytest.approx(0.0, abs=1e-15)
    K2 = K.copy()
    K2[0, 0] += 1.0
    a, b = K / np.linalg.norm(K), K2 / np.linalg.norm(K2)
    assert exp.frobenius_error(K, K2) == pytest.approx(np.sqrt(np.sum((a - b) ** 2)), rel=1e-12)
    assert np.isnan(exp.frobenius_error(K, np.full((3, 3), np.nan)))


def test_trial_seeding_is_reproducible_and_distinct():
    ds = exp.DataSet(4, (0.0, 4.0))
    s1 = exp.trial_seed(0, ds, 3).generate_state(4)
    assert np.array_equal(s1, exp.trial_seed(0, ds, 3).generate_state(4))
    assert not np.array_equal(s1, exp.trial_seed(0, ds, 4).generate_state(4))
    assert not np.array_equal(s1, exp.trial_seed(1, ds, 3).generate_state(4))
    assert not np.array_equal(s1, exp.trial_seed(0, exp.DataSet(5, (0.0, 4.0)), 3).generate_state(4))
    # the same (data set, trial) gives the same scene, hence the same row
    r1 = exp.run_trial((exp.DataSet(3, 0.0, "medium", n_kappa=30, n_theta=20, kind="intersections"), 0, 7,
                        ("surfit",)))
    r2 = exp.run_trial((exp.DataSet(3, 0.0, "medium", n_kappa=30, n_theta=20, kind="intersections"), 0, 7,
                        ("surfit",)))
    assert r1[0]["noise"] == r2[0]["noise"] == 0.0
    assert r1[0]["n_intersections"] == r2[0]["n_intersections"]
    assert r1[0]["best_candidate_error"] == r2[0]["best_candidate_error"]


def test_noise_range_is_drawn_per_trial_and_reproducible():
    ds = exp.DataSet(3, (0.0, 4.0), n_kappa=20, n_theta=20, kind="intersections")
    noises = [exp.run_trial((ds, t, 0, ("surfit",)))[0]["noise"] for t in range(2)]
    assert all(0.0 <= n <= 4.0 for n in noises) and noises[0] != noises[1]
    assert exp.run_trial((ds, 1, 0, ("surfit",)))[0]["noise"] == noises[1]


def test_noiseless_surfit_trial_error_below_1e6():
    rows = exp.run_trial((exp.DataSet(5, 0.0), 0, 0, ("surfit",)))
    (row,) = rows
    assert row["status"] == "ok", row.get("message")
    assert row["error_K_self_calibration"] < 1e-6
    assert row["error_K"] < 1e-6
    assert row["n_candidates"] >= 1
    # the scene really is the one the seed says: K of the trial's rng
    rng = np.random.default_rng(exp.trial_seed(0, exp.DataSet(5, 0.0), 0))
    sc = random_scene(rng, 5)
    assert sc.tracks.shape == (5, 100, 2)


def test_failures_are_recorded_not_dropped(monkeypatch):
    from sfmcal.errors import CalibrationError

    def boom(*a, **k):
        raise CalibrationError("no plausible camera")

    monkeypatch.setattr("sfmcal.calibrate.calibrate_tracks", boom)
    (row,) = exp.run_trial((exp.DataSet(3, 0.5), 0, 0, ("surfit",)))
    assert row["status"] == "failed" and "no plausible camera" in row["message"]
    rows = [dict(row, series="x"), {"status": "ok", "method": "surfit", "noise": 0.5, "series": "x",
                                   "error_K_self_calibration": 1e-4}]
    assert exp.failure_fraction(rows, method="surfit") == 0.5
    # a failure counts as an infinite error in the median
    assert exp._median_fail_as_inf(rows + [dict(row)], "error_K_self_calibration", method="surfit") == np.inf


def test_command_writes_wellformed_csv_and_png(tmp_path):
    out = tmp_path / "exp"
    with pytest.raises(SystemExit) as e:
        main(["experiment", "seed", "--trials", "1", "--figures", "16,20", "-o", str(out), "--workers", "1"])
    assert e.value.code == 0
    for name in ("fig16", "fig20"):
        rows = _read(out / f"{name}.csv")
        assert list(rows[0].keys()) == list(exp.COLUMNS) + ["series"]
        png = (out / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) < 150_000
    (r16,) = _read(out / "fig16.csv")
    assert r16["figure"] == "16" and r16["n_views"] == "4" and r16["lens"] == "wide"
    assert float(r16["noise"]) == 2.0 and r16["method"] == "surfit"
    if r16["status"] == "ok":
        assert 0.0 <= float(r16["error_K_self_calibration"]) < 0.1
        assert float(r16["seconds"]) > 0
    (r20,) = _read(out / "fig20.csv")
    assert r20["n_kappa"] == "300" and r20["n_theta"] == "100" and r20["lens"] == "medium"
    assert int(r20["n_intersections"]) >= 0
    assert (out / "fig20.md").read_text().startswith("| grid |")


def test_command_rejects_unknown_figures(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["experiment", "seed", "--trials", "1", "--figures", "99", "-o", str(tmp_path)])
    assert e.value.code == 2
    assert "unknown figure" in capsys.readouterr().err


def test_mcmc_method_names_carry_table4_parameters():
    assert exp.mcmc_method(5000, 30) == "mcmc/it=5000/r=30"
    assert exp.parse_method("mcmc/it=5000/r=30") == ("mcmc", {"mcmc_iterations": 5000, "ransac_iterations": 30,
                                                             "mcmc_restarts": 0})
    assert exp.parse_method("surfit") == ("surfit", {})
    with pytest.raises(ValueError):
        exp.parse_method("mcmc/n=3")
    # Figs. 29-30 vary one parameter each on one data set (the same scenes); Table 4's values
    s29, s30 = exp.figure_series("29"), exp.figure_series("30")
    assert [exp.parse_method(s.methods[0])[1]["mcmc_iterations"] for s in s29] == [5000, 10000, 50000, 100000, 200000]
    assert [exp.parse_method(s.methods[0])[1]["ransac_iterations"] for s in s30] == [5, 10, 30, 50, 100]
    assert len({s.dataset.key for s in s29 + s30}) == 1
    # the shared setting (100000 iterations, 30 RANSAC) and Fig. 28's are run once per trial
    (task,) = exp.plan(["28", "29", "30"], 1, 0)
    assert len(task[3]) == 9 and len(set(task[3])) == 9


def test_mcmc_options_reach_the_calibrator(monkeypatch):
    """ransac_iterations = number of mcmc_intersect calls; mcmc_iterations = chains x steps."""
    import sfmcal.intersect.mcmc as mc

    calls = []
    real = mc.mcmc_intersect

    def spy(grids, rng, **kw):
        calls.append(kw)
        return real(grids, rng, **kw)

    monkeypatch.setattr(mc, "mcmc_intersect", spy)
    (row,) = exp.run_trial((exp.DataSet(4, 0.0), 2, 0, (exp.mcmc_method(4000, 7),)))  # a seeded trial that succeeds
    assert len(calls) == 7
    assert all(k["n_chains"] * k["n_steps"] == 4000 and k["max_restarts"] == 0 for k in calls)
    assert row["ransac_iterations"] == 7 and row["mcmc_iterations"] == 4000 and row["n_triples"] == 7
    assert row["status"] == "ok", row.get("message")
    assert 1 <= row["n_candidates"] <= 7
    assert row["error_K_self_calibration"] < 1e-6  # noiseless: an intersection is the truth


def test_mcmc_ransac_iterations_repeat_triples_beyond_their_number(monkeypatch):
    import sfmcal.intersect.mcmc as mc
    from sfmcal import calibrate as cal

    seen = []

    def fake(grids, rng, **kw):
        seen.append(tuple(id(g) for g in grids))
        raise cal.CalibrationError("none")

    monkeypatch.setattr(mc, "mcmc_intersect", fake)
    grids = [np.zeros((2, 2, 3)) + k for k in range(4)]  # 4 manifolds: 4 triples
    pts, src = cal._intersect(None, grids, "mcmc", np.random.default_rng(0), ransac_iterations=10)
    assert pts.shape == (0, 3) and src == []
    assert len(seen) == 10
    # every triple once in each block of 4 draws
    assert len(set(seen[:4])) == 4 and len(set(seen[4:8])) == 4
    with pytest.raises(cal.InvalidArgumentError):  # a ValueError and an SfmcalError
        cal._intersect(None, grids, "mcmc", np.random.default_rng(0), mcmc_iterations=0)


def test_mcmc_table_and_figure_29_png(tmp_path):
    rows = []
    for k, n in enumerate((5000, 100000)):
        m = exp.mcmc_method(n, 30)
        for t, (st, e) in enumerate((("ok", 1e-4 * (k + 1)), ("ok", 3e-4), ("failed", float("nan")))):
            rows.append({"series": f"{n} MCMC iterations", "method": m, "status": st, "trial": t,
                         "error_K_self_calibration": e, "error_K": e, "n_candidates": 3, "n_triples": 30,
                         "t_intersection": 2.0, "mcmc_iterations": n, "ransac_iterations": 30})
    md = exp.mcmc_table(rows).splitlines()
    assert len(md) == 4
    # 3 trials, one failed (inf): the median is the larger finite error
    assert "| 5000 MCMC iterations | mcmc/it=5000/r=30 | 3 | 33.3 % | 3.00e-04 |" in md[2]
    assert "| 66.7 % | 0.10 | 2.00 |" in md[2]
    exp.plot_figure("29", rows, tmp_path / "f.png")
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


def test_csv_round_trip_and_trial_major_plan(tmp_path):
    rows = [{"figure": "18", "dataset": "d", "trial": 3, "seed": 0, "noise": 1.25, "n_views": 5, "method": "surfit",
             "status": "ok", "error_K": 2.5e-4, "error_K_self_calibration": float("nan"), "series": "s"}]
    exp.write_csv(tmp_path / "x.csv", rows)
    (back,) = exp.load_rows(tmp_path / "x.csv")
    assert back["trial"] == 3 and back["noise"] == 1.25 and back["error_K"] == 2.5e-4
    assert np.isnan(back["error_K_self_calibration"]) and back["method"] == "surfit" and back["message"] == ""
    tasks = exp.plan(["18"], 3, 0)
    assert [t[1] for t in tasks] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert len({t[0].key for t in tasks}) == 3
    # Fig. 19 shares Fig. 18's 4-view wide data set: no extra trials
    assert len(exp.plan(["18", "19"], 3, 0)) == 9


def test_bootstrap_median_ci_brackets_the_median_and_counts_failures_as_inf():
    from pipeline.experiments.paper import bootstrap_median_ci

    rng = np.random.default_rng(0)
    x = np.arange(1.0, 102.0)  # median 51
    m, lo, hi = bootstrap_median_ci(x, rng)
    assert m == 51.0 and 40.0 < lo < 51.0 < hi < 62.0
    m, lo, hi = bootstrap_median_ci([1.0, np.nan, np.nan], rng)  # 2 of 3 failed: the median is inf
    assert m == np.inf and hi == np.inf


def test_ml_floor_trial_is_the_runners_scene_and_the_ba_reaches_it():
    from pipeline.experiments.ml_bound import ml_trial, summarise

    row0 = ml_trial((0, 0, 0.0, 30, False))  # noiseless: the BA from the truth stays at the truth
    assert row0["error_K_ml"] < 1e-10 and row0["rms_ml"] < 1e-8
    row = ml_trial((0, 0, 1.0, 100, True))
    # the same scene and seed as the summary's 1-px SURFIT trial 0 of `sfmcal experiment seed`
    (ref,) = exp.run_trial((exp.DataSet(5, 1.0), 0, 0, ("surfit",)))
    assert row["error_K_ba"] == pytest.approx(ref["error_K"], rel=1e-9)
    assert row["error_K_self_calibration"] == pytest.approx(ref["error_K_self_calibration"], rel=1e-9)
    # uniform noise in [-1, 1]: RMS 1/sqrt(3) at the truth, lower at the least-squares minimum
    assert 0.5 < row["rms_truth"] < 0.65 and row["rms_ml"] < row["rms_truth"]
    assert 1e-5 < row["error_K_ml"] < 5e-3
    # the BA from the self-calibration ends in the ML minimum: the same cost and the same K
    assert row["rms_ba"] == pytest.approx(row["rms_ml"], rel=1e-5) and row["K_ba_vs_ml"] < 1e-5
    assert "| err K, ML (BA from the truth) |" in summarise([row])


def test_points_option_and_the_points_sweep():
    """--points sets every figure's point count but the sweep's own; the sweep's table has one row
    per count with failures counted as infinite errors."""
    assert {s.dataset.n_points for s in exp.figure_series("summary")} == {100}
    assert {s.dataset.n_points for s in exp.figure_series("summary", n_points=200)} == {200}
    sweep = exp.figure_series("points", n_points=999)
    assert [s.dataset.n_points for s in sweep] == list(exp.POINTS_SWEEP)
    assert all(s.dataset.noise == exp.POINTS_SWEEP_NOISE and s.dataset.n_views == 5 for s in sweep)
    tasks = exp.plan(["summary"], 2, 0, 1, n_points=150)
    assert tasks and all(t[0].n_points == 150 and "_p150" in t[0].key for t in tasks)
    rows = [{"n_points": p, "noise": 2.4, "status": s, "error_K_self_calibration": e, "error_K": e / 2}
            for p, s, e in ((50, "ok", 2e-3), (50, "ok", 4e-3), (50, "failed", float("nan")),
                            (200, "ok", 1e-3))]
    rows += [{**rows[-1], "method": "surfit/raw", "error_K_self_calibration": 3e-3}]
    for r in rows[:4]:
        r["method"] = "surfit"
    table = exp.points_table(rows).splitlines()
    assert len(table) == 5 and table[2].startswith("| surfit | 50 | 2.4 | 3 | 33.3 % | 4.00e-03")
    assert table[3].startswith("| surfit | 200 | 2.4 | 1 | 0.0 % | 1.00e-03")
    assert table[4].startswith("| surfit/raw | 200 | 2.4 | 1 | 0.0 % | 3.00e-03")
    assert exp.parse_method("surfit/raw") == ("surfit", {"refine": False})
    assert all(s.methods == ("surfit", "surfit/raw") for s in sweep)


@pytest.mark.slow
def test_truth_floor_and_projective_speed_on_the_sample_images(tmp_path):
    """`sfmcal experiment floor` and `projective` on the rendered sample set (exact ground truth):
    a BA from the truth stays near the truth (the renderer's K is the tracks' ML point to ~1 px),
    and the projective stage places every view in a quasi-affine frame."""
    import json
    import shutil
    from pathlib import Path

    from pipeline.experiments import projective_speed, truth_floor
    from pipeline.experiments.corpus import middlebury_par

    src = Path(__file__).resolve().parent.parent / "sample_images"
    sample = tmp_path / "sample_images"  # a dataset folder: images/ and a Middlebury _par.txt
    (sample / "images").mkdir(parents=True)
    for f in src.glob("view_*.png"):
        shutil.copy(f, sample / "images" / f.name)
    (sample / "sample_par.txt").write_text(middlebury_par(json.loads((src / "ground_truth.json").read_text())))
    rows = truth_floor.truth_floor(sample, tmp_path / "floor", jackknife=True)
    focal, pp, rms = rows["robust"]
    assert focal < 0.2 and pp < 2.0 and rms < 0.5
    # the renderer's pixels are not square (fx 900, fy 880): held square, the nearest fx = fy
    # (~890) is ~1.1 % from each, far beyond the free floor's error
    assert rows["weighted_square"][0] > 0.8 > 5 * rows["weighted"][0]
    # without any one of its views the well-spread sample still fixes K: each leave-one-out floor
    # within the free floor's bounds, and the jackknife's spread a fraction of a percent of f
    loo = rows["leave_one_view_out"]
    G = loo["truth"]
    left_out = [v for v, _ in loo["views"]]
    assert sorted(left_out) == sorted(f.name for f in src.glob("view_*.png"))
    for _, K in loo["views"]:
        assert abs(K[0, 0] / G[0, 0] - 1) < 0.005 and abs(K[1, 1] / G[1, 1] - 1) < 0.005
        assert np.hypot(K[0, 2] - G[0, 2], K[1, 2] - G[1, 2]) < 3.0
    assert all(0 < v < 0.005 * G[0, 0] for v in loo["jackknife_sd"].values())
    ctx = projective_speed.tracks_of(sample, tmp_path / "speed")
    row = projective_speed.time_projective(ctx, 1)
    assert row["quasi_affine"] and row["views"] == f"{len(ctx.tracks.images)}/{len(ctx.tracks.images)}"
    assert "| sample_images |" in projective_speed.markdown({"sample_images": row})


def _strecha_files(gt: dict, folder) -> None:
    """The sample's ground truth as Strecha ``.camera`` files (K, no distortion, R camera-to-world,
    the centre C = -R^T t, the image size) in ``folder``."""
    K = np.asarray(gt["K"], float)
    folder.mkdir(parents=True)
    for im in gt["images"]:
        R, t = np.asarray(im["R"], float), np.asarray(im["t"], float)
        nums = np.concatenate([K.ravel(), np.zeros(3), R.T.ravel(), -R.T @ t, gt["image_size"]])
        (folder / f"{im['name']}.camera").write_text(" ".join(repr(float(v)) for v in nums) + "\n")


def test_a_subset_is_a_dataset_of_the_chosen_views_in_the_sources_format(tmp_path):
    """`sfmcal experiment subset`: Middlebury and Strecha sources give datasets whose ground truth
    is that of the chosen views (the same K and poses), their images linked, not copied."""
    import json
    import shutil
    from pathlib import Path

    from pipeline.datasets import load_ground_truth
    from pipeline.errors import UsageError
    from pipeline.experiments.corpus import middlebury_par
    from pipeline.experiments.subsets import parse_views, write_subset

    src = Path(__file__).resolve().parent.parent / "sample_images"
    gt = json.loads((src / "ground_truth.json").read_text())
    for fmt in ("middlebury", "strecha"):
        d = tmp_path / fmt
        (d / "images").mkdir(parents=True)
        for f in src.glob("view_*.png"):
            shutil.copy(f, d / "images" / f.name)
        if fmt == "middlebury":
            (d / "sample_par.txt").write_text(middlebury_par(gt))
        else:
            _strecha_files(gt, d / "gt")
        full = load_ground_truth(d)
        views = parse_views("1::3", len(full.image_names))
        assert views == [1, 4, 7]
        names = write_subset(d, tmp_path / f"{fmt}_sub", views)
        sub = load_ground_truth(tmp_path / f"{fmt}_sub")
        assert sub.image_names == names == [full.image_names[k] for k in views]
        np.testing.assert_allclose(sub.K, full.K)
        np.testing.assert_allclose(sub.R, full.R[views])
        np.testing.assert_allclose(sub.t, full.t[views])
        assert all((tmp_path / f"{fmt}_sub" / "images" / n).is_symlink() for n in names)
        with pytest.raises(UsageError, match="not empty"):
            write_subset(d, tmp_path / f"{fmt}_sub", views)
    for bad in ("3", "0:99:0", "a:b", "0,0,1", "0,9"):
        with pytest.raises(UsageError):
            parse_views(bad, 8)
