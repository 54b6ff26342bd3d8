"""Memory of the self-calibration at many views (issue 14), its results unchanged: SURFIT's
triples of manifolds drawn by index (sfmcal.intersect.surfit.draw_triples), never listing all
C(n, 3) of them (8.2e7 tuples, 5.9 GB, for the 790 manifolds of 158 views: the calibrate stage's
peak and the run's); the MCMC calibrators' triples (``--method mcmc``, ``kruppa-mcmc``) drawn by
index too (sfmcal.intersect.surfit.shuffled_triples), the same draw as before while few."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from sfmcal.intersect.surfit import combination_of_rank, draw_triples, shuffled_triples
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


@pytest.mark.parametrize("n, n_draws", [(5, 3), (5, 10), (5, 25), (3, 4), (40, 200)])
def test_shuffled_triples_draw_each_once_before_any_again(n, n_draws):
    """Every run of C(n, 3) consecutive draws is distinct (all of them when the run is complete),
    every triple is increasing and within range(n)."""
    got = shuffled_triples(n, n_draws, np.random.default_rng(3))
    n_all = math.comb(n, 3)
    assert len(got) == n_draws
    assert all(0 <= a < b < c < n for a, b, c in got)
    for s in range(0, n_draws, n_all):
        run = got[s:s + n_all]
        assert len(set(run)) == len(run)
        if len(run) == n_all:
            assert set(run) == set(itertools.combinations(range(n), 3))
    assert shuffled_triples(2, 5, np.random.default_rng(0)) == [] and shuffled_triples(9, 0, np.random.default_rng(0)) == []


def test_shuffled_triples_do_not_list_them():
    """10 triples of 2 000 manifolds (C = 1.3e9) take about the memory of 10 of 60: listing all
    C(n, 3) grew with C (~80 bytes a triple). The bound 4 lies between."""
    small = traced_peak(shuffled_triples, 60, 10, np.random.default_rng(0))
    large = traced_peak(shuffled_triples, 2000, 10, np.random.default_rng(0))
    assert large < 4 * max(small, 1) and large < 1e6


class _NoIntersection:
    """Stands in for sfmcal.intersect.mcmc.mcmc_intersect: records the triples of grids it is
    given (by identity) and finds no point, so a calibrator tries the next triple."""

    def __init__(self, grids):
        self.index = {id(g): k for k, g in enumerate(grids)}
        self.triples = []

    def __call__(self, grids, rng, **options):
        from sfmcal.errors import CalibrationError
        self.triples.append(tuple(self.index[id(g)] for g in grids))
        raise CalibrationError("no intersection (test stand-in)")


def test_the_mcmc_calibrators_draw_triples_without_listing_them(monkeypatch):
    """``--method mcmc`` (sfmcal.calibrate._intersect) and ``kruppa-mcmc``
    (sfmcal.kruppa_direct._candidate_points) on 300 manifolds (C(300, 3) = 4.5e6 triples, ~400 MB
    listed): the triples asked, each distinct, in under a megabyte."""
    import sfmcal.intersect.mcmc as mcmc
    from sfmcal.calibrate import _intersect
    from sfmcal.kruppa_direct import _candidate_points

    n = 300
    grids = [np.zeros((2, 2, 3)) for _ in range(n)]
    stand_in = _NoIntersection(grids)
    monkeypatch.setattr(mcmc, "mcmc_intersect", stand_in)
    peak = traced_peak(lambda: _intersect(None, grids, "mcmc", np.random.default_rng(0), ransac_iterations=7))
    assert peak < 1e6 and len(stand_in.triples) == len(set(stand_in.triples)) == 7

    units = [np.zeros((2, 2, 2, 5)) for _ in range(n)]  # each manifold's (unit-cube) grid
    fns = [lambda U, u=u: u for u in units]
    kruppa = _NoIntersection(units)
    monkeypatch.setattr(mcmc, "mcmc_intersect", kruppa)
    peak = traced_peak(lambda: _candidate_points("kruppa-mcmc", [None] * n, fns, np.random.default_rng(0), 5, 2,
                                                 lambda p: False))
    assert peak < 1e6 and len(kruppa.triples) == len(set(kruppa.triples)) == 5


@pytest.mark.parametrize("n, n_draws", [(5, 3), (5, 25), (30, 10), (100, 6)])
def test_shuffled_triples_of_few_manifolds_are_the_former_draw(n, n_draws):
    """While C(n, 3) <= PERMUTED_TRIPLES_MAX, the same triples in the same order, and the generator
    left in the same state, as the calibrators' former draw from the list of all triples (so their
    seeded results did not change)."""
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    listed = list(itertools.combinations(range(n), 3))
    order = np.concatenate([r2.permutation(len(listed)) for _ in range(-(-n_draws // len(listed)))])[:n_draws]
    assert shuffled_triples(n, n_draws, r1) == [listed[k] for k in order]
    assert r1.integers(2**62) == r2.integers(2**62)
