"""Where the per-image and per-pair work runs: in this process, a local pool, or a dask cluster.

The embarrassingly parallel stages (features per image, matching and two-view geometry per pair)
hand their tasks to an :class:`Executor` and get the results back **in task order**, whatever
ran them, so a run's result does not depend on the engine:

- :class:`SerialExecutor` (``--workers 1``, the library default): a plain loop here;
- :class:`LocalPoolExecutor` (``--workers N``, N > 1; the command line's default is every core
  this process may use): N forked worker processes of this machine;
- :class:`DaskExecutor` (``--scheduler ADDRESS``): the tasks of a ``dask.distributed`` cluster
  (``dask scheduler`` + ``dask worker ADDRESS`` on each machine; README "Running on several
  machines").

A task is ``fn(shared, item)``: ``shared`` is the data many tasks read (the descriptors of every
image for matching, the keypoints for two-view), sent once per stage (inherited by the forked
pool, scattered to the dask workers), ``item`` what one task alone needs. ``fn`` must be a
module-level function (it is pickled by reference).

Determinism: every task computes exactly what the loop would (same inputs, same code), BLAS on one
thread in every engine (:func:`_one_thread`) so no reduction is split differently, and a task
that draws random numbers gets its own stream from the run seed and the task's key
(:func:`task_rng`), never a stream shared between tasks — so the order in which workers finish
cannot change a draw. The per-stage task counts and which worker ran how many are recorded
(:attr:`Executor.record`; the run's summary gives it as ``parallel``).
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import threading
import uuid
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from pipeline.log import get_logger, progress
from pipeline.errors import UsageError
from sfmcal.tasks import Speculative, die_with_parent

log = get_logger("parallel")

#: what a stage is handed to run its tasks: ``mapper(fn, items, shared=..., stage=...) -> list``, the
#: results in item order (:meth:`Executor.map`, :meth:`pipeline.run.Context.map`)
Mapper = Callable[..., list]

#: seconds to wait for the dask scheduler before giving up (exit 2)
CONNECT_TIMEOUT_S = 10.0

#: data the forked pool's workers inherit (set just before the pool forks, cleared after)
_SHARED: dict[str, Any] = {}


def default_workers() -> int:
    """Every core this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def task_seed(seed: int, stage: str, *key: int) -> list[int]:
    """The entropy of a task's random stream: the run seed, the stage's name, the task's key."""
    return [int(seed), zlib.crc32(stage.encode())] + [int(k) for k in key]


def task_rng(seed: int, stage: str, *key: int) -> np.random.Generator:
    """A Generator of the task ``(stage, *key)`` alone, from the run's ``seed``: the same draws
    whichever worker runs the task and in whatever order the tasks run."""
    return np.random.default_rng(task_seed(seed, stage, *key))


def _one_thread(fn: Callable, shared: Any, item: Any) -> Any:
    with threadpool_limits(limits=1, user_api="blas"):
        return fn(shared, item)


#: glibc's mallopt parameters (malloc.h) and the values a pool worker sets (:func:`_keep_freed_memory`):
#: blocks below WORKER_MMAP_THRESHOLD bytes come from the heap, and up to WORKER_TRIM_THRESHOLD bytes
#: freed at its top stay there
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
WORKER_MMAP_THRESHOLD = 512 << 20
WORKER_TRIM_THRESHOLD = 1 << 30


def _keep_freed_memory() -> bool:
    """In a pool worker: keep the memory a task frees for the next task rather than hand it back to
    the kernel (glibc's ``mallopt``). OpenCV's SIFT builds each image's scale space (tens of MB)
    afresh; given back after every image, its pages were mapped and zeroed again for the next one:
    templeRing's features stage took 257 000 page faults and 0.8 s of system time in its workers, 40 000
    and 0.2 s with this, 1.4 -> 1.0 s wall (fountain-P11 2.1 -> 1.6 s; docs/BENCHMARKS.md §9). A
    worker's peak memory is what its largest task needs, as before; it lives for one stage. Returns
    whether the C library took the settings (False where it is not glibc: nothing changes)."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, WORKER_MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, WORKER_TRIM_THRESHOLD))


def _pool_child_init() -> None:
    """In each forked worker: die with the parent (a killed run leaves no worker behind), let go
    of the output folder's lock, which the fork shared (else the lock outlives a killed run and
    the next run into the folder is refused as "another run writing there"), and keep freed memory
    for the next task (:func:`_keep_freed_memory`)."""
    die_with_parent()
    if os.getppid() != _PARENT_PID.get("pid"):  # the parent died before the line above
        os._exit(1)
    _release_output_lock()
    _keep_freed_memory()


def _release_output_lock() -> None:
    """In a forked process: close its copy of the output folder's lock (:data:`pipeline.layout.LOCK_NAME`)."""
    from pipeline.layout import LOCK_NAME

    try:
        fds = os.listdir("/proc/self/fd")
    except OSError:  # pragma: no cover - no /proc
        return
    for fd in fds:
        try:
            if os.readlink(f"/proc/self/fd/{fd}").endswith("/" + LOCK_NAME):
                os.close(int(fd))
        except OSError:
            pass


_PARENT_PID: dict[str, int] = {}


def _pool_task(args):
    fn, item = args
    return _one_thread(fn, _SHARED["data"], item)


#: in each dask worker: the shared data of the stages it works on, as plain pickle rebuilt it
_WORKER_SHARED: dict[str, Any] = {}
_WORKER_LOCK = threading.Lock()


def _plain(obj: Any) -> Any:
    """``obj`` rebuilt by plain pickle (protocol 4: every array copied into memory numpy
    allocated). dask's own serialisation hands arrays over in its network buffers, whose other
    alignment can change the last bit of numpy's vectorised loops (measured: K 1.6e-12 px off a
    local run); rebuilt like this, the tasks see what a forked worker sees and K is the same bit
    for bit."""
    import pickle

    return pickle.loads(pickle.dumps(obj, protocol=4))


def _dask_task(fn: Callable, shared: Any, item: Any, shared_key: str | None = None):
    from distributed import get_worker

    if shared_key is not None:
        with _WORKER_LOCK:  # a worker may run several threads
            if shared_key not in _WORKER_SHARED:
                _WORKER_SHARED.clear()  # one stage at a time: the previous stage's data is done with
                _WORKER_SHARED[shared_key] = _plain(shared)
            shared = _WORKER_SHARED[shared_key]
    return _one_thread(fn, shared, _plain(item)), get_worker().address


class Executor:
    """Runs ``fn(shared, item)`` for every item and returns the results in item order.

    ``record``: ``{stage: {"tasks": n, "workers": {worker: n}}}`` of what ran where.
    """

    engine = "serial"
    workers = 1

    def __init__(self) -> None:
        self.record: dict[str, dict] = {}

    def map(self, fn: Callable, items: Sequence, shared: Any = None, stage: str = "tasks") -> list:
        items = list(items)
        out, where = self._map(fn, items, shared, stage)
        rec = self.record.setdefault(stage, {"tasks": 0, "workers": {}})
        rec["tasks"] += len(items)
        for w in where:
            rec["workers"][w] = rec["workers"].get(w, 0) + 1
        return out

    def _map(self, fn, items, shared, stage):
        return ([_one_thread(fn, shared, it) for it in progress(items, stage, total=len(items))],
                ["main"] * len(items))

    def describe(self) -> dict:
        return {"engine": self.engine, "workers": self.workers,
                "stages": {k: {"tasks": v["tasks"], "workers": dict(v["workers"])} for k, v in self.record.items()}}

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def background(self, fn: Callable, *args: Any) -> Speculative:
        """``fn(*args)`` to be collected later (:meth:`sfmcal.tasks.Speculative.result`): here, it
        runs in this process when collected (the serial and dask engines: ``--workers 1`` is this
        process alone, and a dask cluster's workers are for the per-image and per-pair tasks); the
        local pool's :meth:`LocalPoolExecutor.background` runs it meanwhile in a forked process."""
        return Speculative(fn, args)


class SerialExecutor(Executor):
    """Every task in this process, one after the other."""


class LocalPoolExecutor(Executor):
    """``workers`` processes forked from this one for each stage's tasks (they inherit ``shared``
    and the loaded libraries, so nothing is imported or copied to start them)."""

    engine = "local"

    def __init__(self, workers: int) -> None:
        super().__init__()
        self.workers = int(workers)

    def _map(self, fn, items, shared, stage):
        n = min(self.workers, len(items))
        if n <= 1 or "fork" not in mp.get_all_start_methods():
            return super()._map(fn, items, shared, stage)
        _SHARED["data"] = shared
        _PARENT_PID["pid"] = os.getpid()
        try:
            with ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("fork"),
                                     initializer=_pool_child_init) as pool:
                futures = [pool.submit(_pool_task, (fn, it)) for it in items]
                out = [f.result() for f in progress(futures, stage, total=len(futures))]
        finally:
            _SHARED.clear()
        return out, [f"local-{n}"] * len(items)

    def background(self, fn: Callable, *args: Any) -> Speculative:
        """``fn(*args)`` started now in a process forked from this one (it inherits ``args`` and
        the loaded libraries; :class:`sfmcal.tasks.Speculative`), on a core this process's
        single-threaded work leaves idle; collected by its ``result()``, which computes it here
        instead if the child failed or is starved. ``fn`` runs exactly as it would here, so the
        result is the same as the serial engine's."""
        if self.workers <= 1 or "fork" not in mp.get_all_start_methods():
            return super().background(fn, *args)
        return Speculative.start(fn, *args, child_init=_release_output_lock)


class DaskExecutor(Executor):
    """The tasks of a dask.distributed cluster whose scheduler listens at ``address``
    (``tcp://host:port``). ``shared`` is scattered to the workers once per stage; each task has a
    key ``sfmcal-<stage>-<k>-<run>`` (so the cluster's logs and dashboard show what it is)."""

    engine = "dask"

    def __init__(self, address: str, timeout: float | None = None) -> None:
        super().__init__()
        try:
            from distributed import Client
        except ImportError as err:  # pragma: no cover - a dependency
            raise UsageError(f"--scheduler needs dask.distributed ({err}); pip install distributed") from err
        try:
            self.client = Client(address, timeout=CONNECT_TIMEOUT_S if timeout is None else timeout,
                                 set_as_default=False)
        except (OSError, TimeoutError) as err:
            raise UsageError(f"cannot reach the dask scheduler at {address!r} ({err}); start one with "
                             "'dask scheduler' and workers with 'dask worker ADDRESS', or drop --scheduler") from err
        self.address = address
        self.run_id = uuid.uuid4().hex[:8]
        self.workers = len(self.client.scheduler_info().get("workers", {}))
        log.info(f"dask: scheduler {address}, {self.workers} workers")

    def _map(self, fn, items, shared, stage):
        if not items:
            return [], []
        # one future for the whole object (scatter would split a list into one future per entry)
        shared_f = self.client.scatter([shared], broadcast=True, hash=False)[0] if shared is not None else None
        shared_key = None if shared_f is None else f"{stage}-{self.run_id}-{shared_f.key}"
        futures = [self.client.submit(_dask_task, fn, shared_f, it, shared_key,
                                      key=f"sfmcal-{stage}-{k}-{self.run_id}", pure=False)
                   for k, it in enumerate(items)]
        try:
            done = [f.result() for f in progress(futures, stage, total=len(futures))]
        finally:
            for f in futures:
                f.release()
            if shared_f is not None:
                shared_f.release()
        # the results rebuilt by plain pickle too, so this process computes on them as on a local run's
        return [_plain(d[0]) for d in done], [d[1] for d in done]

    def describe(self) -> dict:
        return dict(super().describe(), scheduler=self.address)

    def close(self) -> None:
        self.client.close()


def make_executor(workers: int | None = 1, scheduler: str | None = None) -> Executor:
    """The executor of a run: dask when ``scheduler`` is given, else a local pool of ``workers``
    processes (None: :func:`default_workers`), else (1) this process alone."""
    if scheduler:
        return DaskExecutor(scheduler)
    n = default_workers() if workers is None else int(workers)
    if n < 1:
        raise UsageError(f"--workers must be at least 1, got {n}")
    return SerialExecutor() if n == 1 else LocalPoolExecutor(n)
