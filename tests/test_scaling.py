"""The scaling study's arithmetic and measurement (pipeline/experiments/scaling.py; issue 14 item 4)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from pipeline.experiments import scaling


def test_exponent_recovers_a_power_law_from_twenty_views_on():
    v = np.array([10, 20, 40, 80, 160])
    t = 3.0 * v**1.25
    t[0] = 1e6  # below FIT_FROM_VIEWS: not fitted
    assert scaling.exponent(v, t) == pytest.approx(1.25, abs=1e-12)
    assert np.isnan(scaling.exponent(v[:2], t[:2]))  # one run of >= 20 views: no fit


def test_measure_counts_the_childs_cpu_and_memory():
    """A child that allocates and touches 200 MB and spins ~0.3 s of CPU."""
    m = scaling.measure([sys.executable, "-c", "import numpy as np, time\n"
                         "a = np.ones(25_000_000)\nt = time.process_time()\n"
                         "while time.process_time() - t < 0.3: a.sum()"])
    assert m.exit_code == 0
    assert m.peak_rss > 200e6 and m.cpu >= 0.3 and m.wall >= 0.3
    assert scaling.measure([sys.executable, "-c", "raise SystemExit(3)"]).exit_code == 3


def _record(views: int, k: float, size: str = "64x48", b: float = 1.1) -> dict:
    stages = {s: k * views**b for s in scaling.STAGES}
    run = {"wall": 2 * k * views, "cpu": k * views, "peak_rss": 10**8, "exit_code": 0,
           "load_before": 1.0, "load_after": 1.5}
    return {"views": views, "size": size,
            "sfmcal": {**run, "stages": stages, "frobenius": 1e-4, "frobenius_self": 2e-4},
            "pycolmap": {**run, "stages": {}, "registered": views, "frobenius": 2e-2}}


def test_table_and_plot(tmp_path):
    records = [_record(n, 0.5) for n in (10, 20, 40)]
    text = scaling.table(records)
    rows = [ln for ln in text.splitlines() if ln.startswith("| 10 ") or ln.startswith("| 20 ") or ln.startswith("| 40 ")]
    assert len(rows) == 3 and "1.0e-04 (2.0e-04)" in rows[0]
    fits = text.strip().splitlines()[-1].strip("| ").split(" | ")
    assert fits[:len(scaling.STAGES)] == ["1.10"] * len(scaling.STAGES) and fits[-1] == "1.00"
    scaling.plot(records, tmp_path / "s.png")
    assert (tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_exponents_are_fitted_per_image_size():
    """A size's runs are one series: a 160-view run at another size does not enter the fit."""
    records = [_record(n, 0.5) for n in (20, 40)] + [_record(160, 2.0, "128x96", 1.3), _record(80, 2.0, "128x96", 1.3)]
    text = scaling.table(records)
    assert "at 64x48" in text and "at 128x96" in text
    fit_rows = [ln for ln in text.splitlines() if ln.startswith("| 1.")]
    assert [row.split(" | ")[0].strip("| ") for row in fit_rows] == ["1.30", "1.10"]  # sorted by size name
