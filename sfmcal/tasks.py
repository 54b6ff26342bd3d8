"""Where the library's independent pieces of work run: a loop here, or the application's mapper.

The calibrator (the manifold grids per pair, the SURFIT triples) and the lens-model test (one fit
per candidate model) hand work whose pieces do not depend on each other to :func:`map_tasks`.
Within :func:`use_mapper` (the application installs its pool or dask cluster,
:mod:`pipeline.parallel`) the pieces go to ``mapper(fn, items, shared=, stage=)``, which must
return ``[fn(shared, item) for item in items]`` in order; otherwise they run in a loop here. Each
piece computes exactly what the loop would, so the result is the same either way.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Callable, Sequence
from typing import Any

#: the ``mapper(fn, items, shared=, stage=)`` of the block (:func:`use_mapper`); None: a loop here
_MAPPER: contextvars.ContextVar = contextvars.ContextVar("sfmcal_calibrate_mapper", default=None)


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
