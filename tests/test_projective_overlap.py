"""The projective stage on two cores (issue 14): with ``speculate``, work that may be needed is
computed ahead in a forked child (:class:`sfmcal.tasks.Speculative`), and the reconstruction
is the one computed without, bit for bit, with the caller's random stream left in the same state:

- the regrowth wins (the natural case on this synthetic scene): the first growth's release,
  computed ahead, is cancelled and the winner released here;
- the first growth stays the best (the regrowth made to fail: ``_grow_under`` returns None, as when
  no pair can start under the refined K): its release is taken from the child, not computed here;
- the first initial pair leaves a view out (made to: one view unregistered): the next pair's
  growth, computed ahead during the first's, is taken from the child;
- a child that fails, or is starved while awaited (the cores busy with other work): the work is
  computed here instead (the same result);
- the restart ladder runs (grown from 3x the true focal length): the same result too;

and every child is gone afterwards (cancelled ones killed). What ran where is counted in this
process (a child's calls are its own). BLAS on one thread, as in a run (pipeline.run).
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

import sfmcal.incremental as incremental
import sfmcal.tasks as tasks
from sfmcal.tasks import may_speculate
from sfmcal.synthetic import random_scene

PARENT = os.getpid()


@pytest.fixture(scope="module")
def scene():
    return random_scene(np.random.default_rng(11), 8, lens="wide", noise=0.5, n_points=300, image_size=(1000, 1000))


@pytest.fixture(autouse=True)
def one_blas_thread():
    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture
def log(monkeypatch):
    """{"started": [fn names], "taken": [...], "cancelled": [...], "pids": [...], "here": [fn names
    computed in this process]} of the calls made in this process."""
    log = {"started": [], "taken": [], "cancelled": [], "pids": [], "here": []}
    monkeypatch.setattr(tasks, "STARVED_SHARE", 0.0)  # a child is always waited for (however busy the cores)
    start, result, cancel = tasks.Speculative.start, tasks.Speculative.result, \
        tasks.Speculative.cancel

    def started(fn, *args):
        job = start.__func__(tasks.Speculative, fn, *args)
        log["started"].append(fn.__name__)
        log["pids"].append(job.pid)
        return job

    def taken(self):
        log["taken"].append(self.fn.__name__)
        return result(self)

    def cancelled(self):
        if self.pid is not None:
            log["cancelled"].append(self.fn.__name__)
        return cancel(self)

    monkeypatch.setattr(tasks.Speculative, "start", staticmethod(started))
    monkeypatch.setattr(tasks.Speculative, "result", taken)
    monkeypatch.setattr(tasks.Speculative, "cancel", cancelled)
    for name in ("_release_growth", "_grow_from"):
        monkeypatch.setattr(incremental, name, _counted(getattr(incremental, name), log["here"]))
    return log


def _counted(fn, calls: list):
    def wrapper(*args):
        if os.getpid() == PARENT:
            calls.append(fn.__name__)
        return fn(*args)
    wrapper.__name__ = fn.__name__
    return wrapper


def _reconstruct(scene, speculate, focal=None):
    """(reconstruction, the state of its rng afterwards)."""
    rng = np.random.default_rng(0)
    rec = incremental.incremental_projective_reconstruction(scene.tracks, scene.image_size, rng, focal=focal,
                                                            speculate=speculate)
    return rec, rng.bit_generator.state


def _assert_identical(a, b):
    rec_a, state_a = a
    rec_b, state_b = b
    assert state_a == state_b  # the children drew nothing from the caller's stream
    for name in ("cameras", "points", "inliers", "registered", "triangulated", "in_front"):
        assert np.array_equal(getattr(rec_a, name), getattr(rec_b, name), equal_nan=True), name
    for name in ("reprojection_rms", "reprojection_rms_linear", "sigma", "bootstrap_focal", "initial_pair",
                 "quasi_affine", "unregistered"):
        assert getattr(rec_a, name) == getattr(rec_b, name), name


def _assert_children_gone(pids):
    for pid in pids:
        with pytest.raises(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)  # reaped: not a child of this process any more


def test_regrowth_wins_same_bits_and_the_speculative_release_is_cancelled(scene, log):
    serial = _reconstruct(scene, speculate=False)
    assert log["started"] == [] and log["here"].count("_release_growth") == 1
    log["here"].clear()
    ahead = _reconstruct(scene, speculate=True)
    _assert_identical(serial, ahead)
    # the next pair's growth (the first pair registered every view) and the first growth's release
    # (the regrowth won): both started ahead, both cancelled; the winner released here
    assert log["started"] == ["_grow_from", "_release_growth"]
    assert log["cancelled"] == ["_grow_from", "_release_growth"] and log["taken"] == []
    assert log["here"] == ["_grow_from", "_grow_from", "_release_growth"]  # the first growth, the regrowth
    _assert_children_gone(log["pids"])


def test_first_growth_stays_best_its_release_is_taken_from_the_child(scene, log, monkeypatch):
    monkeypatch.setattr(incremental, "_grow_under", lambda *args, **kwargs: None)
    serial = _reconstruct(scene, speculate=False)
    log["here"].clear()
    ahead = _reconstruct(scene, speculate=True)
    _assert_identical(serial, ahead)
    assert log["taken"] == ["_release_growth"]
    assert "_release_growth" not in log["here"]  # not computed again here
    _assert_children_gone(log["pids"])


def test_a_failing_child_is_computed_here(scene, log, monkeypatch):
    monkeypatch.setattr(incremental, "_grow_under", lambda *args, **kwargs: None)
    serial = _reconstruct(scene, speculate=False)
    release = incremental._release_growth

    here = []

    def fails_in_a_child(*args):
        if os.getpid() != PARENT:
            raise MemoryError("a child's failure")
        here.append(1)
        return release(*args)

    monkeypatch.setattr(incremental, "_release_growth", fails_in_a_child)
    _assert_identical(serial, _reconstruct(scene, speculate=True))
    assert log["taken"] == ["fails_in_a_child"] and len(here) == 1  # the child's failure, then computed here


def test_a_starved_child_is_killed_and_its_work_computed_here(scene, log, monkeypatch):
    monkeypatch.setattr(incremental, "_grow_under", lambda *args, **kwargs: None)
    serial = _reconstruct(scene, speculate=False)
    log["here"].clear()
    monkeypatch.setattr(tasks, "STARVED_SHARE", 2.0)  # no child runs on two cores: each is starved
    monkeypatch.setattr(tasks, "POLL_S", 0.02)
    monkeypatch.setattr(tasks, "STARVED_AFTER_S", 0.1)
    release = incremental._release_growth
    monkeypatch.setattr(incremental, "_release_growth", _slow_in_a_child(release))
    _assert_identical(serial, _reconstruct(scene, speculate=True))
    assert log["taken"] == ["_release_growth"] and "_release_growth" in log["cancelled"]
    assert log["here"].count("_release_growth") == 1  # computed here instead
    _assert_children_gone(log["pids"])


def _slow_in_a_child(fn):
    """``fn``, that in a child first sleeps (so the parent's result() finds it not done)."""
    def wrapper(*args):
        if os.getpid() != PARENT:
            time.sleep(5)
        return fn(*args)
    wrapper.__name__ = fn.__name__
    return wrapper


def test_next_initial_pair_grown_ahead_is_taken_when_the_first_leaves_a_view_out(scene, log, monkeypatch):
    first_pair = []
    grow_from = incremental._grow_from

    def one_view_out_from_the_first_pair(tracks, vis, K0, i0, j0, *rest):
        g = grow_from(tracks, vis, K0, i0, j0, *rest)
        if not first_pair:
            first_pair.append((i0, j0))
        if (i0, j0) == first_pair[0]:  # the pair tried first leaves its last view out
            k = int(np.flatnonzero(g.registered)[-1])
            g.registered[k], g.R[k], g.t[k], g.inliers[k] = False, np.nan, np.nan, False
            g.unregistered[k] = "left out by the test"
        return g

    one_view_out_from_the_first_pair.__name__ = "_grow_from"
    monkeypatch.setattr(incremental, "_grow_from", one_view_out_from_the_first_pair)
    serial = _reconstruct(scene, speculate=False)
    ahead = _reconstruct(scene, speculate=True)
    _assert_identical(serial, ahead)
    assert log["started"][0] == "_grow_from" and log["taken"][0] == "_grow_from"  # the 2nd pair, during the 1st
    _assert_children_gone(log["pids"])


def test_the_restart_ladder_same_bits(scene):
    f = 3 * scene.K[0, 0]  # far from the data's: the ladder runs (tests/test_incremental.py)
    _assert_identical(_reconstruct(scene, False, focal=f), _reconstruct(scene, True, focal=f))


def test_the_stage_speculates_with_a_local_pool_only(tmp_path, monkeypatch):
    """The projective stage (pipeline.projective.reconstruct) speculates when the run said it has
    cores to spare (sfmcal.tasks.use_spare_cores), which a run says with a local pool only."""
    import pipeline.run as run_mod
    from pipeline.run import PipelineConfig, run_pipeline
    from sfmcal.tasks import use_spare_cores

    assert not may_speculate()
    with use_spare_cores(True):
        assert may_speculate()
    assert not may_speculate()

    class Seen(Exception):
        pass

    def stages(ctx):
        raise Seen(may_speculate())

    # the stage hands what the run said to the reconstruction
    import pipeline.projective as projective_stage

    def reconstruction(*args, speculate, **kwargs):
        raise Seen(speculate)

    monkeypatch.setattr(projective_stage, "incremental_projective_reconstruction", reconstruction)
    xy = np.random.default_rng(0).uniform(0, 100, (3, 80, 2))
    for spare in (False, True):
        with use_spare_cores(spare), pytest.raises(Seen) as err:
            projective_stage.reconstruct(xy, np.random.default_rng(0), (100, 100))
        assert err.value.args[0] is spare

    monkeypatch.setattr(run_mod, "_run_stages", stages)
    said = {}
    for workers in (1, 2):
        with pytest.raises(Seen) as err:
            run_pipeline(tmp_path, tmp_path / f"out{workers}", PipelineConfig(workers=workers))
        said[workers] = err.value.args[0]
    assert said == {1: False, 2: True}
