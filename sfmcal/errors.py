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
2     bad command-line usage (click's own code); a library argument of the wrong value, shape
      or type (:class:`InvalidArgumentError`, a ValueError; :class:`ArgumentTypeError`, a TypeError)
3     input problem: missing/empty/unreadable folder, unreadable, too small or mixed-size images,
      file names with white space or not UTF-8
4     output problem: output folder exists (use --overwrite), is not writable, disk full,
      read-only, a file in the way, another run writing into it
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


class InvalidArgumentError(SfmcalError, ValueError):
    """A library function was called with an argument of the wrong value or shape (exit code 2).

    Both a :class:`ValueError` (what a Python caller expects) and a :class:`SfmcalError` (so the
    CLI would print it on one line); the message names the argument."""

    def __init__(self, message: str):
        super().__init__(message, EXIT_USAGE)


class ArgumentTypeError(SfmcalError, TypeError):
    """A library function was called with an argument of the wrong type (exit code 2); the
    message names the argument."""

    def __init__(self, message: str):
        super().__init__(message, EXIT_USAGE)


def check_array(name: str, value, shape: tuple, *, allow_nan: bool = False, min_sizes: dict | None = None):
    """``value`` as a float array of ``shape`` (None: any size on that axis), finite (or NaN
    where ``allow_nan``); else InvalidArgumentError / ArgumentTypeError naming ``name``.

    ``min_sizes``: {axis: least size} for the free axes."""
    import numpy as np

    if value is None or isinstance(value, (str, bytes, dict, set)):
        raise ArgumentTypeError(f"{name} must be an array of shape {_shape_text(shape)}, got {type(value).__name__}")
    try:
        with np.errstate(all="ignore"):
            arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError) as e:
        raise ArgumentTypeError(f"{name} must be a numeric array of shape {_shape_text(shape)} ({e})") from None
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        raise InvalidArgumentError(f"{name} must have shape {_shape_text(shape)}, got {arr.shape}")
    for axis, least in (min_sizes or {}).items():
        if arr.shape[axis] < least:
            raise InvalidArgumentError(f"{name} must have at least {least} entries on axis {axis}, got shape "
                                       f"{arr.shape}")
    bad = np.isinf(arr) if allow_nan else ~np.isfinite(arr)
    if bad.any():
        raise InvalidArgumentError(f"{name} must be finite{' (NaN marks a missing value)' if allow_nan else ''}; "
                                   f"it holds {int(bad.sum())} {'infinite' if allow_nan else 'non-finite'} values")
    return arr


def _shape_text(shape: tuple) -> str:
    return "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"


def check_image_size(image_size) -> tuple[float, float]:
    """``(width, height)``: two finite numbers > 0; else InvalidArgumentError / ArgumentTypeError."""
    import numbers

    if isinstance(image_size, (str, bytes)) or not hasattr(image_size, "__len__"):
        raise ArgumentTypeError(f"image_size must be (width, height) in pixels, got {image_size!r}")
    if len(image_size) != 2:
        raise InvalidArgumentError(f"image_size must be (width, height) in pixels, got {image_size!r}")
    for v in image_size:
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise ArgumentTypeError(f"image_size must hold two numbers (width, height), got {image_size!r}")
    import math

    if not all(math.isfinite(float(v)) and float(v) > 0 for v in image_size):
        raise InvalidArgumentError(f"image_size must be (width, height) > 0 in pixels, got {tuple(image_size)!r}")
    return float(image_size[0]), float(image_size[1])


def check_seed(seed) -> None:
    """A seed for :func:`numpy.random.default_rng`: an integer >= 0."""
    import numbers

    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise ArgumentTypeError(f"seed must be an integer >= 0, got {seed!r}")
    if seed < 0:
        raise InvalidArgumentError(f"seed must be an integer >= 0, got {seed}")


def check_choice(name: str, value, choices) -> None:
    """``value`` is one of the strings ``choices``."""
    if not isinstance(value, str):
        raise ArgumentTypeError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    if value not in choices:
        raise InvalidArgumentError(f"unknown {name} {value!r}: choose one of {', '.join(choices)}")
