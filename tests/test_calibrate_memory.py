"""Memory of the self-calibration at many views (issue 14), its results unchanged:

- SURFIT's triples of manifolds drawn by index (sfmcal.intersect.surfit.draw_triples), never
  listing all C(n, 3) of them (8.2e7 tuples, 5.9 GB, for the 790 manifolds of 158 views: the
  calibrate stage's peak);
- the goodness ranking of candidate planes at infinity (sfmcal.stratified.goodness, seed §7.7.1)
  scored in runs of candidates, so its working arrays do not grow with the candidates."""

from __future__ import annotations

import itertools
import math
import tracemalloc

import numpy as np
import pytest

import sfmcal.stratified as stratified
from sfmcal.intersect.surfit import combination_of_rank, draw_triples
from sfmcal.motion import image_normalising_transform
from sfmcal.synthetic import random_scene


def _traced_peak(f, *args) -> int:
    """Bytes of the largest allocation above the start while ``f(*args)`` ran (tracemalloc)."""
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        f(*args)
        return tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()


def _listed_triples(n, n_iters, max_all_triples, rng):
    """The reference: the former draw from the list of all C(n, 3) triples."""
    triples = list(itertools.combinations(range(n), 3))
    if n_iters is None:
        n_iters = len(triples) if len(triples) <= max_all_triples else 20
    if n_iters < len(triples):
        pick = rng.choice(len(triples), size=n_iters, replace=False)
        triples = [triples[i] for i in pick]
    return triples


def test_combination_of_rank_is_the_order_of_itertools():
    for n in range(1, 11):
        for k in range(1, n + 1):
            listed = list(itertools.combinations(range(n), k))
            assert [combination_of_rank(n, k, r) for r in range(math.comb(n, k))] == listed


@pytest.mark.parametrize("n, n_iters", [(3, None), (6, None), (7, 3), (30, None), (30, 120), (30, 4060),
                                        (30, 5000), (200, 120)])
def test_drawn_triples_are_those_of_the_list(n, n_iters):
    """The same triples, in the same order, and the generator left in the same state, as drawing
    from the list of all triples (every one when few or when n_iters reaches C(n, 3))."""
    r1, r2 = np.random.default_rng(1), np.random.default_rng(1)
    assert draw_triples(n, n_iters, 20, r1) == _listed_triples(n, n_iters, 20, r2)
    assert r1.integers(2**62) == r2.integers(2**62)


def test_drawing_triples_does_not_list_them():
    """120 triples of 240 manifolds (C(240, 3) = 2.3e6) take as little memory as of 60 (3.4e4):
    the listed draw grew with C(n, 3) (64x, ~160 MB at 240; measured 70x). The bound 4 lies between."""
    small = _traced_peak(draw_triples, 60, 120, 20, np.random.default_rng(0))
    large = _traced_peak(draw_triples, 240, 120, 20, np.random.default_rng(0))
    assert large < 4 * max(small, 1) and large < 1e6


def _problem(n_views: int, n_candidates: int, seed: int = 2):
    """Projective cameras (n, 3, 4) in normalised image coordinates (a random 4 x 4 transform of
    a synthetic metric scene, so the plane at infinity is a known a), all pairs, candidates
    (N, 3): the true a and perturbations of it (most give a K, some not), and T^-1 (3, 3)."""
    rng = np.random.default_rng(seed)
    scene = random_scene(rng, n_views, n_points=30)
    T = image_normalising_transform(scene.image_size)
    Hw = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    cams = np.einsum("ij,njk,kl->nil", T, scene.cameras, Hw)
    cams /= np.linalg.norm(cams, axis=(1, 2), keepdims=True)
    plane = Hw.T @ np.array([0.0, 0.0, 0.0, 1.0])  # pi^T X = 0 in the projective frame: (-a^T, 1) ~ plane
    a = -plane[:3] / plane[3]
    spread = np.geomspace(1e-4, 1.0, n_candidates)[:, None] * np.linalg.norm(a)
    candidates = np.vstack([a, a + spread[1:] * rng.normal(size=(n_candidates - 1, 3))])
    return cams, list(itertools.combinations(range(n_views), 2)), candidates, np.linalg.inv(T), scene.image_size


@pytest.mark.parametrize("per_run", [1, 2, 7, 64])
def test_goodness_in_runs_equals_all_at_once(monkeypatch, per_run):
    """Every candidate is scored on its own (batched LAPACK and matmul per matrix, sums over its
    own pairs): runs of 2 (asked for 1: a lone candidate's pairs would be summed in another
    order), 7 and 64 candidates, the last lone one of 65 joining its neighbours, give the scores
    and K of one run bit for bit."""
    cams, pairs, cand, to_px, size = _problem(10, 65)
    monkeypatch.setattr(stratified, "GOODNESS_CHUNK", 10**12)
    s_all, K_all = stratified.goodness(cams, cand, pairs, size, to_px)
    monkeypatch.setattr(stratified, "GOODNESS_CHUNK", per_run * len(pairs))
    s_run, K_run = stratified.goodness(cams, cand, pairs, size, to_px)
    assert np.array_equal(s_run, s_all) and np.array_equal(K_run, K_all, equal_nan=True)
    # the problem is not degenerate: the true plane scores best, some candidates give no K at all
    assert np.argmin(s_all) == 0 and np.isfinite(s_all).sum() > 8 and np.isinf(s_all).any()


def test_goodness_memory_does_not_grow_with_the_candidates(monkeypatch):
    """Runs of 16 candidates: 4x the candidates (64 -> 256) leave the working arrays as they are
    (only the (N,) scores and (N, 3, 3) K grow, 80 bytes a candidate against ~0.7 KB per
    candidate and pair); all at once they grow 4x. The bound 2 lies between (measured: 1.03x in runs,
    4.0x at once)."""
    cams, pairs, cand, to_px, size = _problem(12, 256)
    monkeypatch.setattr(stratified, "GOODNESS_CHUNK", 16 * len(pairs))
    small = _traced_peak(stratified.goodness, cams, cand[:64], pairs, size, to_px)
    large = _traced_peak(stratified.goodness, cams, cand, pairs, size, to_px)
    assert large / small < 2.0
