"""Shared test configuration.

Hypothesis runs derandomised (its examples come from a fixed seed), so a test run is
reproducible: CI and a developer see the same examples. Property tests still explore
40-60 random scenes each; set HYPOTHESIS_PROFILE=explore to draw fresh ones.
"""

import os
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("reproducible", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "reproducible"))


@pytest.fixture(scope="session")
def sample_run(tmp_path_factory) -> Path:
    """``sfmcal run sample_images -o OUT -q --seed 0 --undistort`` (default mesh), once per test
    session (about 45 s): the output folder read by test_outputs.py, test_run_end_to_end.py and
    test_checks.py. Read only: a test that changes files copies the folder first."""
    from pipeline.cli import main

    out = tmp_path_factory.mktemp("sample_run") / "out"
    with pytest.raises(SystemExit) as e:
        main(["run", str(Path(__file__).resolve().parents[1] / "sample_images"), "-o", str(out), "-q",
              "--seed", "0", "--undistort"])
    assert e.value.code == 0
    return out
