"""Memory of the self-calibration at many views (issue 14), its results unchanged: SURFIT's
triples of manifolds drawn by index (sfmcal.intersect.surfit.draw_triples), never listing all
C(n, 3) of them (8.2e7 tuples, 5.9 GB, for the 790 manifolds of 158 views: the calibrate stage's
peak and the run's)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from sfmcal.intersect.surfit import combination_of_rank, draw_triples
from traced import traced_peak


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
    small = traced_peak(draw_triples, 60, 120, 20, np.random.default_rng(0))
    large = traced_peak(draw_triples, 240, 120, 20, np.random.default_rng(0))
    assert large < 4 * max(small, 1) and large < 1e6
