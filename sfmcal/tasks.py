"""Where the library's independent pieces of work run: a loop here, the application's mapper, or
a forked child computing ahead what may be needed.

The calibrator (the manifold grids per pair, the SURFIT triples) and the lens-model test (one fit
per candidate model) hand work whose pieces do not depend on each other to :func:`map_tasks`.
Within :func:`use_mapper` (the application installs its pool or dask cluster,
:mod:`pipeline.parallel`) the pieces go to ``mapper(fn, items, shared=, stage=)``, which must
return ``[fn(shared, item) for item in items]`` in order; otherwise they run in a loop here. Each
piece computes exactly what the loop would, so the result is the same either way.

Work that may or may not be needed, independent of the work under way (the projective stage's
speculation, :mod:`sfmcal.incremental`; the application's mesh and report pictures while it
checks a result), is computed ahead in a forked child (:class:`Speculative`) when the caller has a
core to spare (:func:`use_spare_cores`, :func:`may_speculate`); the child computes what this process
would, and whatever it does its value is the one computed here.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import pickle
import select
import signal
import time
from collections.abc import Callable, Sequence
from typing import Any

#: the ``mapper(fn, items, shared=, stage=)`` of the block (:func:`use_mapper`); None: a loop here
_MAPPER: contextvars.ContextVar = contextvars.ContextVar("sfmcal_calibrate_mapper", default=None)
#: whether this process has cores to spare for speculative children (:func:`use_spare_cores`)
_SPARE: contextvars.ContextVar = contextvars.ContextVar("sfmcal_spare_cores", default=False)


@contextlib.contextmanager
def use_mapper(mapper: Callable[..., list] | None):
    """Within the block, the library's independent work goes to ``mapper(fn, items, shared=,
    stage=)`` (which must return ``[fn(shared, item) for item in items]``, in order — a pool or a
    dask cluster: :mod:`pipeline.parallel`); None: a loop here. The result is the same as without it."""
    token = _MAPPER.set(mapper)
    try:
        yield
    finally:
        _MAPPER.reset(token)


def current_mapper() -> Callable[..., list] | None:
    """The mapper installed by the enclosing :func:`use_mapper`, or None."""
    return _MAPPER.get()


def map_tasks(fn: Callable[[Any, Any], Any], items: Sequence, shared: Any = None, stage: str = "tasks") -> list:
    """``[fn(shared, item) for item in items]``, on the installed mapper when there is one and more
    than one item (``fn`` a module-level function: it may be pickled by reference)."""
    mapper = _MAPPER.get()
    items = list(items)
    if mapper is None or len(items) < 2:
        return [fn(shared, it) for it in items]
    return mapper(fn, items, shared=shared, stage=stage)


@contextlib.contextmanager
def use_spare_cores(spare: bool):
    """Within the block, :func:`may_speculate` says ``spare``: whether this process may fork
    speculative children (:class:`Speculative`) onto cores of this machine it does not use (the
    application's local pool: ``--workers`` > 1; not a dask client, whose threads a fork would not copy)."""
    token = _SPARE.set(bool(spare))
    try:
        yield
    finally:
        _SPARE.reset(token)


def may_speculate() -> bool:
    """What the enclosing :func:`use_spare_cores` said (False outside one)."""
    return _SPARE.get()


#: the speculative child's niceness (the lowest priority): it takes only a core that no other process
#: wants, so it never slows the work that is needed (this process's, or another program's)
SPECULATIVE_NICE = 19
#: while this process waits for a speculative child, it checks every POLL_S seconds that the child
#: runs: once it has waited STARVED_AFTER_S, a child that got less than STARVED_SHARE of a core
#: over the wait is starved (every core taken by other programs' work at a higher priority: a
#: child sharing a core fairly gets 1/2), and the work is computed here, at this process's priority
POLL_S = 0.1
STARVED_AFTER_S = 0.3
STARVED_SHARE = 0.25


class Speculative:
    """``fn(*args)`` computed ahead in a forked child process while this one goes on, for work that
    may turn out to be needed (issue 14: the second core of a run with workers). :meth:`result`
    waits for it; :meth:`cancel` kills the child (the work was not needed: nothing is waited for).

    The child is a copy of this process (the same arrays, BLAS settings and code), so it computes
    what this process would, bit for bit; the value comes back by pickle (plain arrays). It runs
    at the lowest priority (``SPECULATIVE_NICE``): on a core another process needs it waits. When
    the child fails (an exception, killed) or is starved while its value is awaited (less than
    ``STARVED_SHARE`` of a core), :meth:`result` computes ``fn(*args)`` here: the same value, or the same
    exception, as without speculation. The child dies with this process (Linux
    ``PR_SET_PDEATHSIG``). Without ``os.fork`` (not POSIX), it is computed here, on demand.
    Made with ``Speculative(fn, args)`` (no child), :meth:`result` computes it here when called.
    """

    def __init__(self, fn: Callable, args: tuple) -> None:
        self.fn, self.args, self.pid, self.fd = fn, args, None, None

    @classmethod
    def start(cls, fn: Callable, *args: Any, child_init: Callable[[], None] | None = None) -> Speculative:
        """Fork the child computing ``fn(*args)`` now; ``child_init()`` runs first in the child
        (e.g. the application letting go of a file lock the fork shared)."""
        job = cls(fn, args)
        if not hasattr(os, "fork"):  # pragma: no cover - not POSIX
            return job
        reap_killed(block=False)
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: compute, send, and leave without running any of the parent's exit code
            try:
                os.close(r)
                die_with_parent()
                os.nice(SPECULATIVE_NICE)
                if child_init is not None:
                    child_init()
                try:
                    payload = pickle.dumps((True, fn(*args)), protocol=pickle.HIGHEST_PROTOCOL)
                except BaseException:  # noqa: BLE001 - any failure: the parent computes it itself
                    payload = pickle.dumps((False, None))
                with os.fdopen(w, "wb") as out:
                    out.write(payload)
            finally:
                os._exit(0)
        os.close(w)
        job.pid, job.fd = pid, r
        return job

    def result(self):
        """``fn(*args)``: the child's value, or computed here when the child failed or is starved."""
        if self.fd is None:
            return self.fn(*self.args)
        t0, cpu0 = time.perf_counter(), self._cpu_seconds()
        while not select.select([self.fd], [], [], POLL_S)[0]:
            waited, cpu = time.perf_counter() - t0, self._cpu_seconds()
            if waited >= STARVED_AFTER_S and None not in (cpu0, cpu) and cpu - cpu0 < STARVED_SHARE * waited:
                self.cancel()  # every core is busy with others' work: this process's priority is needed
                return self.fn(*self.args)
        with os.fdopen(self.fd, "rb") as src:
            data = src.read()
        self.fd = None
        os.waitpid(self.pid, 0)
        self.pid = None
        ok, value = pickle.loads(data) if data else (False, None)
        return value if ok else self.fn(*self.args)

    def _cpu_seconds(self) -> float | None:
        """The child's CPU time so far (s; Linux /proc), None when unknown (then it is waited for)."""
        try:
            with open(f"/proc/{self.pid}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
        except (OSError, ValueError, IndexError):
            return None

    def cancel(self) -> None:
        """Kill the child (if any) and forget it; it is reaped later (:func:`reap_killed`: its exit, the
        release of its memory, takes up to ~0.1 s that this process need not wait for). Returns None."""
        if self.pid is not None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:  # pragma: no cover - already gone
                pass
            _KILLED.append(self.pid)
            self.pid = None
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


#: the speculative children killed and not yet reaped (:meth:`Speculative.cancel`)
_KILLED: list[int] = []


def reap_killed(block: bool) -> None:
    """Reap the killed speculative children (:data:`_KILLED`): those already gone, or (``block``) all."""
    for pid in list(_KILLED):
        try:
            done, _ = os.waitpid(pid, 0 if block else os.WNOHANG)
        except ChildProcessError:  # pragma: no cover - reaped elsewhere
            done = pid
        if done:
            _KILLED.remove(pid)


def die_with_parent() -> None:
    """In a forked child: be killed when the parent dies (Linux; elsewhere nothing)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
