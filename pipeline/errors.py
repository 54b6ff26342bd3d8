"""The application's errors, their exit codes and the advice the user is given, in one place.

The library (:mod:`sfmcal.errors`) raises exception classes that say what went wrong; the
application adds its own classes for what only it can get wrong (the image folder, the output
folder, command-line options) and, here, maps every class to the exit code of the ``sfmcal``
command and adds the advice (command-line options, photography) to the message.
:func:`pipeline.cli.main` prints :func:`user_message` on one line and exits :func:`exit_code`.

Exit codes (documented in README.md):

====  ===========================================================================
code  meaning
====  ===========================================================================
1     unexpected internal error (a bug: please report it): :class:`InternalError`, any other
      exception
2     bad command-line usage (click's own code, :class:`UsageError`); a library argument of the
      wrong value, shape or type (:class:`sfmcal.errors.InvalidArgumentError`, a ValueError;
      :class:`sfmcal.errors.ArgumentTypeError`, a TypeError)
3     input problem (:class:`InputError`): missing/empty/unreadable folder, unreadable, too
      small or mixed-size images, file names with white space or not UTF-8
4     output problem (:class:`OutputError`): output folder exists (:class:`OutputExistsError`:
      use --overwrite), is not writable, disk full, read-only, a file in the way, another run
      writing into it (:class:`OutputLockedError`)
5     not enough data (:class:`sfmcal.errors.NotEnoughDataError`): too few usable images,
      matches or registered views
6     degenerate geometry (:class:`sfmcal.errors.DegenerateError`): pure rotation, planar
      scene, critical motion
7     self-calibration failed (:class:`sfmcal.errors.CalibrationError`): no plausible K / plane
      at infinity was found, or the result failed an acceptance check
      (:class:`ChecksFailedError`; pipeline.checks; OUT/diagnosis.json holds the evidence)
====  ===========================================================================
"""

from __future__ import annotations

from sfmcal.errors import (ArgumentTypeError, CalibrationError, DegenerateError, InvalidArgumentError,
                           NotEnoughDataError, SfmcalError)

EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_INPUT = 3
EXIT_OUTPUT = 4
EXIT_TOO_LITTLE_DATA = 5
EXIT_DEGENERATE = 6
EXIT_CALIBRATION_FAILED = 7


class InternalError(SfmcalError):
    """Something that cannot happen did (a bug); the message says so."""


class UsageError(SfmcalError):
    """A command-line option (or a setting of :class:`pipeline.run.PipelineConfig`) of a wrong value."""


class InputError(SfmcalError):
    """The input cannot be used: a missing or unreadable image folder, unusable images or names,
    a dataset or model that cannot be read."""


class OutputError(SfmcalError):
    """The output folder cannot be written as asked (not writable, full, a file in the way)."""


class OutputExistsError(OutputError):
    """The output folder exists and is not empty, and the run was not told to reuse it."""


class OutputLockedError(OutputError):
    """Another sfmcal run is writing into the output folder."""


class ChecksFailedError(CalibrationError):
    """The calibration failed an acceptance check (:mod:`pipeline.checks`); ``OUT/diagnosis.json``
    holds every check's value."""


#: the exit code of each class; an error takes the code of the first of its classes (its own,
#: then its bases in method resolution order) found here
EXIT_CODES: dict[type, int] = {
    SfmcalError: EXIT_INTERNAL,
    InternalError: EXIT_INTERNAL,
    UsageError: EXIT_USAGE,
    InvalidArgumentError: EXIT_USAGE,
    ArgumentTypeError: EXIT_USAGE,
    InputError: EXIT_INPUT,
    OutputError: EXIT_OUTPUT,
    NotEnoughDataError: EXIT_TOO_LITTLE_DATA,
    DegenerateError: EXIT_DEGENERATE,
    CalibrationError: EXIT_CALIBRATION_FAILED,
}

#: what the user is told to do, appended to the message of an error of that class
ADVICE_BY_CLASS: dict[type, str] = {
    OutputExistsError: "; pass --overwrite to replace sfmcal's own files in it (yours are kept) or choose another "
                       "folder with -o",
    OutputLockedError: "; wait for it to finish or choose another output folder with -o",
    ChecksFailedError: "; --accept-unverified writes the result anyway, marked \"verified\": false",
}

#: the words for each :data:`sfmcal.errors.REMEDIES` a library error names, appended to its message
ADVICE_BY_REMEDY: dict[str, str] = {
    "more_views": ": add images that overlap the others",
    "more_overlap": ": add images with more overlap",
    "overlap_or_texture": ": use images with more overlap or more texture",
    "two_images": ": use at least two images",
    "move_between_shots": "; move the camera between shots",
    "more_overlapping_photographs": ": take more overlapping photographs",
    "varied_viewpoints": ": take photos from more varied positions and angles",
    "varied_views": ": add views from more varied positions and angles",
}


def exit_code(err: BaseException) -> int:
    """The ``sfmcal`` command's exit code for ``err`` (:data:`EXIT_CODES`; 1 for anything that is
    not an :class:`~sfmcal.errors.SfmcalError`)."""
    for cls in type(err).__mro__:
        if cls in EXIT_CODES:
            return EXIT_CODES[cls]
    return EXIT_INTERNAL


def user_message(err: BaseException) -> str:
    """``str(err)`` with the advice for its class (:data:`ADVICE_BY_CLASS`) and for its remedy
    (:data:`ADVICE_BY_REMEDY`) appended: the text the user is shown."""
    text = str(err)
    for cls in type(err).__mro__:
        if cls in ADVICE_BY_CLASS:
            text += ADVICE_BY_CLASS[cls]
            break
    remedy = getattr(err, "remedy", None)
    if remedy is not None:
        text += ADVICE_BY_REMEDY[remedy]
    return text
