"""The engines of :mod:`pipeline.parallel` give the result of a plain loop (issue 14 item 3).

- the executors return every task's result in task order, and a task's random stream depends on
  its key only (not on the order or the process it runs in);
- the forked local pool gives the loop's matches bit for bit;
- a run on a dask ``LocalCluster`` of two worker processes (``PipelineConfig(scheduler=...)``, what
  ``sfmcal run --scheduler tcp://127.0.0.1:PORT`` makes) gives the K of a run in this process bit for
  bit, with every per-image and per-pair stage (features, matching, two-view with per-pair streams)
  the same, and the workers' own logs show they ran those tasks and the calibrator's (manifold
  grids, SURFIT triples).

The input is small so the cluster test is fast: six of the sample images at 400 px, no mesh
(a local run takes about 5 s).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline import parallel as parallel_mod
from pipeline.cli import main
from pipeline.matching import match_pairs, make_pairs
from pipeline.parallel import LocalPoolExecutor, SerialExecutor, make_executor, task_rng
from pipeline.run import PipelineConfig, run_pipeline
from sfmcal.errors import SfmcalError

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_images"


def _square(shared, item):
    return shared * item * item


def _draw(shared, item):
    return task_rng(shared, "test", item).random(3)


def test_executors_keep_task_order_and_per_task_streams():
    items = list(range(7))
    serial = SerialExecutor().map(_square, items, shared=3, stage="sq")
    assert serial == [3 * k * k for k in items]
    pool = LocalPoolExecutor(2)
    assert pool.map(_square, items, shared=3, stage="sq") == serial
    assert pool.record["sq"]["tasks"] == 7 and sum(pool.record["sq"]["workers"].values()) == 7
    # a task's stream is its key's: the same in any order and any process, different between keys
    fwd = pool.map(_draw, items, shared=5)
    back = SerialExecutor().map(_draw, items[::-1], shared=5)[::-1]
    assert all(np.array_equal(a, b) for a, b in zip(fwd, back))
    assert not np.array_equal(fwd[0], fwd[1])


def test_make_executor_choices():
    assert isinstance(make_executor(1), SerialExecutor)
    assert isinstance(make_executor(2), LocalPoolExecutor)
    with pytest.raises(SfmcalError):
        make_executor(0)
    with pytest.raises(SfmcalError):
        PipelineConfig(workers=0)


def test_local_pool_matches_bit_for_bit():
    rng = np.random.default_rng(3)
    base = rng.normal(size=(300, 128)).astype(np.float32)
    descs = [base + 0.05 * rng.normal(size=base.shape).astype(np.float32) for _ in range(4)]
    descs = [d / np.linalg.norm(d, axis=1, keepdims=True) for d in descs]
    pairs = make_pairs(4)
    loop = match_pairs(descs, pairs, min_matches=20)
    pool = LocalPoolExecutor(2)
    farmed = match_pairs(descs, pairs, min_matches=20, mapper=pool.map)
    assert sorted(loop) == sorted(farmed) and len(loop) == 6
    assert all(np.array_equal(loop[k], farmed[k]) for k in loop)
    assert pool.record["matching"]["tasks"] == 6


def _pid_and(x):
    import os

    return os.getpid(), x * 2


def _fails(x):
    raise ValueError(f"bad {x}")


def _sleeps(x):
    import time

    time.sleep(x)
    return x


def _faults_of_a_second_block(shared, mb):
    """Minor page faults of allocating, filling and freeing an ``mb`` MB block, the second time."""
    import resource

    faults = []
    for _ in range(2):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        block = b"\x01" * (mb << 20)  # malloc'd and every page written (as OpenCV's buffers: numpy
        # would ask for huge pages, a few faults per block whatever malloc does)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
        del block
    return faults[1]


def test_a_pool_worker_keeps_freed_memory_for_its_next_task():
    """A task that frees a large block leaves it to the worker's next one (pipeline.parallel.
    _keep_freed_memory): the second 200 MB block costs the kernel (almost) no page faults, where this
    process takes one per page: with glibc's defaults a block that large is mapped afresh whatever
    ran before (its dynamic thresholds stop at 32 MB for mapping and 64 MB for trimming)."""
    if not hasattr(__import__("ctypes").CDLL(None), "mallopt"):
        pytest.skip("not glibc: no mallopt")
    pages = (200 << 20) // 4096
    here = _faults_of_a_second_block(None, 200)
    if here < pages // 2:
        pytest.skip(f"this process took {here} faults for {pages} pages (huge pages?): nothing to save here")
    pool = LocalPoolExecutor(2)
    in_workers = pool.map(_faults_of_a_second_block, [200, 200], stage="faults")
    assert max(in_workers) < pages // 20, (in_workers, pages)


def test_background_runs_in_a_forked_process_on_the_pool_and_here_otherwise(monkeypatch):
    import os

    import sfmcal.tasks as tasks

    monkeypatch.setattr(tasks, "STARVED_SHARE", 0.0)  # the child is waited for, however busy the cores
    pool = LocalPoolExecutor(2)
    pid, v = pool.background(_pid_and, 21).result()
    assert v == 42 and pid != os.getpid()
    # the serial engine computes it here, when collected
    pid, v = SerialExecutor().background(_pid_and, 21).result()
    assert v == 42 and pid == os.getpid()
    # an exception comes back as itself, and again on a second collection
    for ex in (pool, SerialExecutor()):
        job = ex.background(_fails, 3)
        for _ in range(2):
            with pytest.raises(ValueError, match="bad 3"):
                job.result()


def test_background_cancel_stops_the_process():
    import os

    from sfmcal.tasks import reap_killed

    job = LocalPoolExecutor(2).background(_sleeps, 60)
    pid = job.pid
    os.kill(pid, 0)  # alive
    job.cancel()
    job.cancel()  # twice is harmless
    reap_killed(block=True)
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_background_mesh_and_pictures_are_those_the_stages_would_draw(tiny_images, tmp_path, monkeypatch):
    """The mesh and the report's pictures drawn in the background while the result is checked
    (``--workers 2``, :func:`pipeline.run.start_background`) are the bytes the export and report
    stages write when they draw them themselves (nothing started in the background), and those of a
    ``--workers 1`` run; with ``--scale-distance``, so the exports' similarity is not the identity."""
    import re

    import pipeline.run as run_mod

    config = dict(max_size=400, mesh="poisson", scale_distance=("view_00.png", "view_03.png", 7.0))
    outs = {}
    for name, workers, background in (("pool", 2, True), ("inline", 2, False), ("serial", 1, True)):
        with monkeypatch.context() as m:
            if not background:
                m.setattr(run_mod, "start_background", lambda ctx: None)
            out = tmp_path / name
            run_pipeline(tiny_images, out, PipelineConfig(workers=workers, **config))
        outs[name] = out
    K = {k: json.loads((o / "calibration.json").read_text())["K"] for k, o in outs.items()}
    assert K["pool"] == K["inline"] == K["serial"]
    for f in ("mesh.ply", "mesh.obj", "sparse.ply"):
        ref = (outs["inline"] / f).read_bytes()
        assert (outs["pool"] / f).read_bytes() == ref and (outs["serial"] / f).read_bytes() == ref, f
    pics = {k: re.findall(r'src="(data:image/png[^"]+)"', (o / "report.html").read_text()) for k, o in outs.items()}
    assert len(pics["inline"]) == 3 and pics["pool"] == pics["inline"] == pics["serial"]


@pytest.fixture(scope="module")
def tiny_images(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("tiny")
    for k in range(6):
        (d / f"view_{k:02d}.png").symlink_to(SAMPLE / f"view_{k:02d}.png")
    return d


def _cache(out: Path, stage: str) -> dict:
    with np.load(out / "cache" / f"{stage}.npz") as z:
        return {k: z[k] for k in z.files}


def test_dask_local_cluster_same_k_and_workers_ran_the_tasks(tiny_images, tmp_path):
    distributed = pytest.importorskip("distributed")
    local = tmp_path / "local"
    run_pipeline(tiny_images, local, PipelineConfig(max_size=400, mesh="none", pair_streams=True, workers=1))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        remote = tmp_path / "dask"
        config = PipelineConfig(max_size=400, mesh="none", pair_streams=True, scheduler=cluster.scheduler_address)
        summary = run_pipeline(tiny_images, remote, config)
        # what each worker process says it executed (its own transition log)
        ran = client.run(lambda dask_worker: sorted({str(e[0]) for e in dask_worker.state.log
                                                     if str(e[0]).startswith("sfmcal-") and e[2] == "memory"}))
    assert len(ran) == 2
    keys = [k for ks in ran.values() for k in ks]
    n_pairs = summary["pairs_tried"]
    assert sum(k.startswith("sfmcal-features-") for k in keys) == 6
    assert sum(k.startswith("sfmcal-matching-") for k in keys) == n_pairs == 15
    assert sum(k.startswith("sfmcal-two_view-") for k in keys) == summary["pairs_matched"]
    # the calibrator's manifold grids (one per pair it uses) and SURFIT triples went there too
    assert sum(k.startswith("sfmcal-grids-") for k in keys) == summary["calibration_pairs"] > 0
    assert sum(k.startswith("sfmcal-surfit-") for k in keys) == summary["parallel"]["stages"]["surfit"]["tasks"] > 0
    assert all(ks for ks in ran.values()), f"a worker ran nothing: {ran}"
    par = summary["parallel"]
    assert par["engine"] == "dask" and par["stages"]["features"]["tasks"] == 6
    assert set(par["stages"]["matching"]["workers"]) <= set(ran)
    # the same result as the run in this process, bit for bit
    K_local = json.loads((local / "calibration.json").read_text())["K"]
    K_dask = json.loads((remote / "calibration.json").read_text())["K"]
    assert K_dask == K_local
    for stage in ("features", "matching", "two_view"):
        a, b = _cache(local, stage), _cache(remote, stage)
        assert a.keys() == b.keys()
        for k in a:
            if k == "class_gric":
                # the GRIC of the constrained-F candidates (scipy least_squares; recorded, it decides
                # no class here and never reaches K) differs at ~1e-5 relative between processes —
                # as between two runs of the version before issue 14 (measured: 3e-5 at most)
                assert np.allclose(a[k], b[k], rtol=1e-4, equal_nan=True), (stage, k)
                continue
            assert np.array_equal(a[k], b[k], equal_nan=True), (stage, k)


def test_scheduler_unreachable_is_a_usage_error(tmp_path, capsys, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(parallel_mod, "CONNECT_TIMEOUT_S", 1.0)
    with pytest.raises(SystemExit) as e:
        main(["run", str(SAMPLE), "-o", str(tmp_path / "o"), "-q", "--scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "dask scheduler" in err and len(err.strip().splitlines()) == 1


def test_two_view_pairs_do_not_depend_on_each_other_by_default():
    """Per-pair streams are the default (``PipelineConfig().pair_streams``, ``estimate_two_view``):
    each pair's geometry is the same bit for bit whatever other pairs run, in which order, in this
    process or on a pool of two, so the stage's result depends on neither the pair order nor the
    worker count. (The GRIC values of the constrained classes, which decide nothing but the
    reported class, vary at ~1e-7 relative between two calls on the same data, in one process
    too: compared to 1e-6.)"""
    from test_ring_linking import SIZE, ring_inputs

    from pipeline.two_view import estimate_two_view

    assert PipelineConfig().pair_streams
    feats, matches = ring_inputs(3, n_points=300)
    keys = sorted(matches)[:6]
    kp = [f.keypoints for f in feats]
    every = estimate_two_view(kp, {k: matches[k] for k in keys}, np.random.default_rng(0), SIZE)
    some = estimate_two_view(kp, {k: matches[k] for k in keys[:1:-1]}, np.random.default_rng(0), SIZE,
                             mapper=LocalPoolExecutor(2).map)
    assert len(every) == 6 and sorted(some) == keys[2:]
    for k, g in some.items():
        h = every[k]
        for name in ("F", "H", "inliers", "model", "motion_class", "gric_F", "gric_H", "sigma"):
            a, b = getattr(g, name), getattr(h, name)
            same = a == b if isinstance(a, str) else np.array_equal(a, b, equal_nan=np.asarray(a).dtype.kind == "f")
            assert same, (k, name)
        assert g.class_gric.keys() == h.class_gric.keys()
        assert all(np.isclose(g.class_gric[c], h.class_gric[c], rtol=1e-6, atol=0) for c in g.class_gric), k


def test_single_stream_draws_every_pair_from_one_stream_in_order():
    """``--single-stream`` (``per_pair=False``): the pairs draw from the one generator in pair order,
    so the second pair's result is what it gives on its own from the generator the first left."""
    from test_ring_linking import SIZE, ring_inputs

    from pipeline.two_view import estimate_two_view

    feats, matches = ring_inputs(3, n_points=300)
    a, b = sorted(matches)[:2]
    kp = [f.keypoints for f in feats]
    rng_both = np.random.default_rng(0)
    both = estimate_two_view(kp, {a: matches[a], b: matches[b]}, rng_both, SIZE, per_pair=False)
    rng = np.random.default_rng(0)
    first = estimate_two_view(kp, {a: matches[a]}, rng, SIZE, per_pair=False)
    then = estimate_two_view(kp, {b: matches[b]}, rng, SIZE, per_pair=False)
    for got, want in ((first[a], both[a]), (then[b], both[b])):
        assert np.array_equal(got.F, want.F) and np.array_equal(got.H, want.H, equal_nan=True)
        assert np.array_equal(got.inliers, want.inliers)
    assert rng.random() == rng_both.random()  # the same draws, in the same order, from the one stream
