"""K_std's coverage experiment (pipeline.experiments.kstd_coverage) on a few trials: the z-scores of
the bundle adjustment's K against the truth have about unit spread, so the covariance is neither
many times too small nor too large (the full measurement, 800 trials, is in docs/BENCHMARKS.md)."""

from __future__ import annotations

import numpy as np

from pipeline.experiments.kstd_coverage import KEYS, one_trial, summary


def test_z_scores_have_about_unit_spread_and_the_summary_reads_them():
    rows = [one_trial("general", 0.5, seed) for seed in range(40)]
    rows = [r for r in rows if np.isfinite(r["fx_z"])]
    assert len(rows) >= 30
    z = np.array([[r[f"{k}_z"] for k in KEYS] for r in rows])
    spread = z.std(axis=0)
    # with ~35 trials the sample std of a unit normal lies in [0.75, 1.25] with >99 % probability
    assert np.all((spread > 0.7) & (spread < 1.35)), spread
    # sigma estimated from the residuals: the uniform noise's sigma = d / sqrt(3)
    ratio = np.array([r["sigma_px"] / r["sigma_px_true"] for r in rows])
    assert np.all(np.abs(ratio - 1) < 0.05), ratio
    table = summary(rows)
    assert "| general |" in table and table.count("\n") == 2


def test_near_critical_scenes_are_near_critical_and_their_focal_sigma_grows():
    general = [one_trial("general", 0.5, s) for s in range(6)]
    near = [one_trial("near-critical", 0.5, s) for s in range(6)]
    assert all(r["axis_spread_2"] < 0.1 for r in near) and all(r["axis_spread_2"] > 0.2 for r in general)
    # the same noise, the same K_std machinery: fy and cy (the turntable's vertical) much less determined
    med = lambda rows, k: np.median([r[f"{k}_std"] for r in rows])  # noqa: E731
    assert med(near, "fy") > 5 * med(general, "fy") and med(near, "cy") > 5 * med(general, "cy")
