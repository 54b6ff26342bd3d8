"""The library's exception classes: what went wrong, in the library's own terms.

Every failure a caller can do something about (too few views or matches, a degenerate motion, a
self-calibration that found no valid camera, an argument of the wrong value or type) raises a
subclass of :class:`SfmcalError`. The message says what is wrong; it names no command-line
option and gives no photography advice. Where a user could do something about the data, the
error names that as a ``remedy`` (one of :data:`REMEDIES`), which the application phrases
(``pipeline/errors.py`` maps every class to its exit code and every remedy to its advice).

- :class:`SfmcalError`: the base of them all;
- :class:`NotEnoughDataError`: too few views, matches, inliers, points or observations;
- :class:`DegenerateError`: the geometry carries no calibration information (pure rotation, a
  planar scene, too few generally moving pairs);
- :class:`CalibrationError`: self-calibration found no plausible K / plane at infinity;
- :class:`InvalidArgumentError`: an argument of the wrong value or shape (also a ValueError);
- :class:`ArgumentTypeError`: an argument of the wrong type (also a TypeError).
"""

from __future__ import annotations

#: what a user could change about the data, named by a library error (``SfmcalError.remedy``):
#: ``more_views`` add views that overlap the others; ``more_overlap`` views that overlap more;
#: ``overlap_or_texture`` views with more overlap or more texture; ``two_images`` at least two
#: views; ``move_between_shots`` move the camera (not only rotate it) between views;
#: ``more_overlapping_photographs`` more overlapping views; ``varied_viewpoints`` (new views) and
#: ``varied_views`` (more views) from more varied positions and angles
REMEDIES = ("more_views", "more_overlap", "overlap_or_texture", "two_images", "move_between_shots",
            "more_overlapping_photographs", "varied_viewpoints", "varied_views")


class SfmcalError(Exception):
    """The base of the library's errors (and of the application's, ``pipeline/errors.py``).

    Parameters
    ----------
    message:
        One line: what is wrong (``str(err)``).
    remedy:
        None, or one of :data:`REMEDIES`: what the user could change about the data; the
        application adds its own words for it.
    """

    def __init__(self, message: str, *, remedy: str | None = None):
        super().__init__(message)
        if remedy is not None and remedy not in REMEDIES:
            raise ValueError(f"unknown remedy {remedy!r}; use one of {', '.join(REMEDIES)}")
        self.remedy = remedy


class NotEnoughDataError(SfmcalError):
    """Too few views, matches, inliers, tracked points or observations for the step."""


class DegenerateError(SfmcalError):
    """The geometry carries no calibration information (pure rotation, a planar scene, too few
    pairs that move generally)."""


class CalibrationError(SfmcalError):
    """Self-calibration could not produce a valid K (no plausible camera, no intersection)."""


class InvalidArgumentError(SfmcalError, ValueError):
    """A library function was called with an argument of the wrong value or shape.

    Both a :class:`ValueError` (what a Python caller expects) and a :class:`SfmcalError`; the
    message names the argument."""


class ArgumentTypeError(SfmcalError, TypeError):
    """A library function was called with an argument of the wrong type (also a
    :class:`TypeError`); the message names the argument."""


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
