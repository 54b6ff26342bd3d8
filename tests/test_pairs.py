"""Pairs for unordered collections by image retrieval (issue 14 item 2).

A synthetic unordered collection: 40 views around a ring, each seeing the scene features of its
own stretch of the ring (an image shares features with the views up to 3 steps away), plus clutter
of its own, in shuffled file order. Retrieval by the set's own vocabulary must pair every image
with its true neighbours while the pair count stays at most N k; the name-order window, on the
same shuffled names, finds few of them (why it is not the default beyond 30 images).
"""

from __future__ import annotations

import numpy as np

from pipeline.matching import make_pairs, retrieval_pairs
from pipeline.run import PipelineConfig
import pytest

from sfmcal.errors import SfmcalError

N, K = 40, 10


def _ring_collection(seed: int = 0):
    rng = np.random.default_rng(seed)
    n_sites = 4 * N  # scene stretches: 4 per view step
    site_desc = np.abs(rng.normal(size=(n_sites, 60, 128)))  # 60 features per stretch
    order = rng.permutation(N)  # file k shows ring position order[k]
    descs = []
    for k in range(N):
        pos = order[k]
        sites = [(4 * pos + s) % n_sites for s in range(-6, 7)]  # +-1.5 steps of the ring
        d = np.concatenate([site_desc[s][rng.random(60) < 0.7] for s in sites])
        d = d + 0.15 * np.abs(rng.normal(size=d.shape))
        clutter = np.abs(rng.normal(size=(300, 128)))
        d = np.concatenate([d, clutter]).astype(np.float32)
        descs.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    return descs, order


def _true_neighbour_pairs(order, steps: int = 2) -> set:
    where = {int(p): k for k, p in enumerate(order)}
    out = set()
    for p in range(N):
        for s in range(1, steps + 1):
            i, j = where[p], where[(p + s) % N]
            out.add((min(i, j), max(i, j)))
    return out


def test_retrieval_finds_the_neighbours_of_a_shuffled_ring_with_n_k_pairs():
    descs, order = _ring_collection()
    pairs = retrieval_pairs(descs, K, seed=0)
    got = {tuple(map(int, p)) for p in pairs}
    assert len(pairs) <= N * K and np.all(pairs[:, 0] < pairs[:, 1])
    truth = _true_neighbour_pairs(order)
    recall = len(truth & got) / len(truth)
    assert recall >= 0.95, recall
    # the window in (shuffled) name order: the same budget finds few true neighbours
    window = {tuple(map(int, p)) for p in make_pairs(N, 0, K)}
    assert len(truth & window) / len(truth) < 0.5
    # reproducible: the same seed gives the same pairs (on a part of the set, to keep the test short)
    assert np.array_equal(retrieval_pairs(descs[:12], 4, seed=1), retrieval_pairs(descs[:12], 4, seed=1))


def test_retrieval_small_sets_and_config():
    descs, _ = _ring_collection()
    p = retrieval_pairs(descs[:4], K)
    assert {tuple(map(int, q)) for q in p} == {(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)}
    assert retrieval_pairs(descs[:1], K).shape == (0, 2)
    with pytest.raises(SfmcalError):
        PipelineConfig(pairs="bogus")
