"""Shared test configuration.

Hypothesis runs derandomised (its examples come from a fixed seed), so a test run is
reproducible: CI and a developer see the same examples. Property tests still explore
40-60 random scenes each; set HYPOTHESIS_PROFILE=explore to draw fresh ones.
"""

import os

from hypothesis import settings

settings.register_profile("reproducible", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "reproducible"))
