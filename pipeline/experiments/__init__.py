"""Experiments that regenerate the project's measured figures (``sfmcal experiment ...``)."""
