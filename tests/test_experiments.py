"""`sfmcal experiment seed`: the seed's experiments on our generator (pipeline/experiments/seed.py)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.experiments import seed as exp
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


def test_command_rejects_unknown_and_unrun_figures(tmp_path, capsys):
    for fig, word in (("99", "unknown figure"), ("29", "not regenerated")):
        with pytest.raises(SystemExit) as e:
            main(["experiment", "seed", "--trials", "1", "--figures", fig, "-o", str(tmp_path)])
        assert e.value.code == 2
        assert word in capsys.readouterr().err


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
