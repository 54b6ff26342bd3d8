"""The projective stage on two cores (issue 14): with a mapper, the first growth's release runs beside
its regrowth (:func:`sfmcal.incremental._overlapped`), and the reconstruction is the one computed
without a mapper, bit for bit, with the caller's random stream left in the same state:

- the regrowth wins (the natural case on a synthetic scene): the speculative release is wasted and
  the winner released as before (two releases with a mapper, one without);
- the first growth stays the best (the regrowth made to fail: ``_grow_under`` returns None, as when
  no pair can start under the refined K): its release, computed beside the regrowth, is used (one
  release in all, run as a task);
- the restart ladder runs (grown from 3x the true focal length): the same result too;

each against a forked pool of two workers (:class:`pipeline.parallel.LocalPoolExecutor`) and an
in-process mapper that counts what it is handed. BLAS on one thread, as in a run.
"""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

import sfmcal.incremental as incremental
from pipeline.parallel import LocalPoolExecutor
from sfmcal.synthetic import random_scene


@pytest.fixture(scope="module")
def scene():
    return random_scene(np.random.default_rng(11), 8, lens="wide", noise=0.5, n_points=300, image_size=(1000, 1000))


@pytest.fixture(autouse=True)
def one_blas_thread():
    with threadpool_limits(limits=1, user_api="blas"):
        yield


class CountingMapper:
    """``mapper(fn, items, shared=, stage=)`` run here, recording the kinds of the items it was handed."""

    def __init__(self):
        self.kinds = []

    def __call__(self, fn, items, shared=None, stage="tasks"):
        self.kinds += [(stage, it[0]) for it in items]
        return [fn(shared, it) for it in items]


def _count_releases(monkeypatch) -> list:
    calls = []
    original = incremental._release_growth

    def counted(*args):
        calls.append(1)
        return original(*args)

    monkeypatch.setattr(incremental, "_release_growth", counted)
    return calls


def _reconstruct(scene, mapper=None, focal=None):
    """(reconstruction, the state of its rng afterwards)."""
    rng = np.random.default_rng(0)
    rec = incremental.incremental_projective_reconstruction(scene.tracks, scene.image_size, rng, focal=focal,
                                                            mapper=mapper)
    return rec, rng.bit_generator.state


def _assert_identical(a, b):
    rec_a, state_a = a
    rec_b, state_b = b
    assert state_a == state_b  # the tasks drew nothing from the caller's stream
    for name in ("cameras", "points", "inliers", "registered", "triangulated", "in_front"):
        assert np.array_equal(getattr(rec_a, name), getattr(rec_b, name), equal_nan=True), name
    for name in ("reprojection_rms", "reprojection_rms_linear", "sigma", "bootstrap_focal", "initial_pair",
                 "quasi_affine", "unregistered"):
        assert getattr(rec_a, name) == getattr(rec_b, name), name


def test_regrowth_wins_same_bits_and_the_winner_is_released(scene, monkeypatch):
    calls = _count_releases(monkeypatch)
    serial = _reconstruct(scene)
    assert len(calls) == 1  # no mapper: nothing speculative
    counting = CountingMapper()
    here = _reconstruct(scene, counting)
    assert counting.kinds == [("projective", "regrow"), ("projective", "release")]
    assert len(calls) == 3  # the speculative release (wasted) and the regrowth's
    pool = LocalPoolExecutor(2)
    _assert_identical(serial, here)
    _assert_identical(serial, _reconstruct(scene, pool.map))
    assert pool.record["projective"]["tasks"] == 2


def test_first_growth_stays_best_its_overlapped_release_is_used(scene, monkeypatch):
    monkeypatch.setattr(incremental, "_grow_under", lambda *args, **kwargs: None)  # the forked workers inherit it
    calls = _count_releases(monkeypatch)
    serial = _reconstruct(scene)
    assert len(calls) == 1
    counting = CountingMapper()
    here = _reconstruct(scene, counting)
    assert counting.kinds == [("projective", "regrow"), ("projective", "release")]
    assert len(calls) == 2  # the task's release, reused: not computed again
    _assert_identical(serial, here)
    _assert_identical(serial, _reconstruct(scene, LocalPoolExecutor(2).map))


def test_the_restart_ladder_with_a_mapper_same_bits(scene):
    f = 3 * scene.K[0, 0]  # far from the data's: the ladder runs (tests/test_incremental.py)
    _assert_identical(_reconstruct(scene, focal=f), _reconstruct(scene, LocalPoolExecutor(2).map, focal=f))
