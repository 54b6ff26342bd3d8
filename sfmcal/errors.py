"""The project's one exception type for errors a user can cause or must act on.

Every failure that a user can do something about (a bad path, too few images, a degenerate
motion, a self-calibration that found no valid camera) raises :class:`SfmcalError` with a
message that says what went wrong and what to do. The CLI prints ``str(err)`` on one line and
exits with ``err.exit_code``; it never shows a traceback for these.

Exit codes (documented in README.md):

====  ===========================================================================
code  meaning
====  ===========================================================================
1     unexpected internal error (a bug: please report it)
2     bad command-line usage (click's own code)
3     input problem: missing/empty folder, unreadable or mixed-size images
4     output problem: output folder exists (use --overwrite) or is not writable
5     not enough data: too few usable images, matches or registered views
6     degenerate geometry: pure rotation, planar scene, critical motion
7     self-calibration failed: no plausible K / plane at infinity was found, or the result
      failed an acceptance check (pipeline.checks; OUT/diagnosis.json holds the evidence)
====  ===========================================================================
"""

from __future__ import annotations

EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_INPUT = 3
EXIT_OUTPUT = 4
EXIT_TOO_LITTLE_DATA = 5
EXIT_DEGENERATE = 6
EXIT_CALIBRATION_FAILED = 7


class SfmcalError(Exception):
    """An error with a message meant for the user and an exit code for the CLI.

    Parameters
    ----------
    message:
        One line: what is wrong and what to do about it.
    exit_code:
        One of the ``EXIT_*`` constants of this module.
    """

    def __init__(self, message: str, exit_code: int = EXIT_INTERNAL):
        super().__init__(message)
        self.exit_code = int(exit_code)


class CalibrationError(SfmcalError):
    """Self-calibration could not produce a valid K (exit code 7)."""

    def __init__(self, message: str):
        super().__init__(message, EXIT_CALIBRATION_FAILED)


class DegenerateError(SfmcalError):
    """The geometry carries no calibration information (exit code 6)."""

    def __init__(self, message: str):
        super().__init__(message, EXIT_DEGENERATE)
