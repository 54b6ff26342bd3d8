"""The application's one logger and its progress bars.

Every module of :mod:`pipeline` logs through ``logging.getLogger("sfmcal")`` (or a child of it,
``get_logger("features")`` -> ``sfmcal.features``). :func:`configure` sets the verbosity chosen on
the command line:

==========  ===============  =================================================
flag        logger level     what the user sees
==========  ===============  =================================================
--quiet     WARNING          warnings and the error line only, no progress bars
(none)      INFO             one line per stage on stdout, progress bars on a terminal
--verbose   DEBUG            also per-pair / per-image details
==========  ===============  =================================================

INFO and DEBUG lines go to **stdout**; WARNING and above go to **stderr** prefixed with
``sfmcal: warning:``, so a failing run's stderr holds only its warnings and the one error line
that :func:`pipeline.cli.main` prints. Progress bars (tqdm) are drawn on stderr only when it is
a terminal and never under ``--quiet``.
"""

from __future__ import annotations

import errno
import logging
import os
import sys
import warnings
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

LOGGER_NAME = "sfmcal"
logger = logging.getLogger(LOGGER_NAME)

T = TypeVar("T")

_state = {"quiet": False, "verbose": False}


def get_logger(name: str | None = None) -> logging.Logger:
    """The application logger, or its child ``sfmcal.<name>``."""
    return logger if not name else logger.getChild(name)


class _StreamByName(logging.StreamHandler):
    """A stream handler that looks ``sys.stdout``/``sys.stderr`` up at every record.

    Looking the stream up late keeps the handler right when the stream is swapped after
    :func:`configure` ran (click's CliRunner, pytest's capsys).
    """

    def __init__(self, stream_name: str):
        super().__init__()
        self._stream_name = stream_name

    @property
    def stream(self):  # type: ignore[override]
        return getattr(sys, self._stream_name)

    @stream.setter
    def stream(self, value):  # StreamHandler.__init__ assigns it; we always look it up instead
        pass

    def handleError(self, record: logging.LogRecord) -> None:
        """A reader that went away (``sfmcal run ... | head -1``) ends the output quietly.

        The stream is pointed at the null device, so this run's later lines (and the
        interpreter's last flush) go nowhere instead of printing a logging traceback per line;
        the run itself goes on and its results and exit code are unchanged. Any other error is
        reported as :class:`logging.StreamHandler` does.
        """
        exc = sys.exc_info()[1]
        if isinstance(exc, BrokenPipeError) or (isinstance(exc, OSError) and exc.errno == errno.EPIPE):
            _silence(self._stream_name)
            return
        super().handleError(record)


def _silence(stream_name: str) -> None:
    """Point ``sys.<stream_name>`` (and its file descriptor) at the null device."""
    stream = getattr(sys, stream_name)
    try:
        fd = stream.fileno()
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, fd)
        os.close(null)
    except (OSError, ValueError, AttributeError):  # no real descriptor (a test's capture): drop the lines
        setattr(sys, stream_name, open(os.devnull, "w"))


class _BelowWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno < logging.WARNING


class _WarningFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        return f"sfmcal: {record.levelname.lower()}: {text}"


def configure(quiet: bool = False, verbose: bool = False) -> logging.Logger:
    """Set up the ``sfmcal`` logger for a command-line run; idempotent.

    ``quiet`` wins over ``verbose`` when both are given. Returns the logger.
    """
    _state["quiet"] = bool(quiet)
    _state["verbose"] = bool(verbose) and not quiet
    for h in list(logger.handlers):
        if isinstance(h, _StreamByName):
            logger.removeHandler(h)
    out = _StreamByName("stdout")
    out.addFilter(_BelowWarning())
    out.setFormatter(logging.Formatter("%(message)s"))
    err = _StreamByName("stderr")
    err.setLevel(logging.WARNING)
    err.setFormatter(_WarningFormatter("%(message)s"))
    logger.addHandler(out)
    logger.addHandler(err)
    logger.setLevel(logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO)
    # the report draws image names with matplotlib: a CJK or emoji name it has no glyph for is
    # drawn as boxes, which is all the user needs to know (not one warning per glyph)
    warnings.filterwarnings("ignore", message=r"Glyph \d+ .*missing from (current )?font", category=UserWarning)
    return logger


def is_verbose() -> bool:
    """True after ``configure(verbose=True)`` (and not quiet)."""
    return _state["verbose"]


def progress(iterable: Iterable[T], desc: str, total: int | None = None) -> Iterator[T]:
    """Wrap ``iterable`` in a tqdm bar labelled ``desc``; silent under ``--quiet``.

    The bar is drawn on stderr only when stderr is a terminal (tqdm's ``disable=None``), so
    logs, pipes and tests see nothing of it.
    """
    return iter(
        tqdm(
            iterable,
            desc=desc,
            total=total,
            disable=True if _state["quiet"] else None,
            leave=False,
            file=sys.stderr,
            dynamic_ncols=True,
        )
    )
