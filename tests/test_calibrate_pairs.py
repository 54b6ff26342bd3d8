"""The calibrator's bounded, well-conditioned subset of manifold pairs (issue 14 item 2).

The rule (:func:`sfmcal.calibrate.select_manifold_pairs`): every pair up to
``max_manifold_pairs(n) = max(200, 5 n)``; beyond, at most that many: each view's 3 pairs of
largest parallax first, then the largest-parallax pairs until the bound.
"""

import numpy as np
import pytest

from sfmcal.calibrate import (MANIFOLD_PAIRS_PER_VIEW_MIN, calibrate_cameras, max_manifold_pairs,
                              pair_parallax, select_manifold_pairs)
from sfmcal.linalg import frobenius_error
from sfmcal.projective import projective_reconstruction
from sfmcal.synthetic import random_scene


def test_bound_is_linear_in_the_views_and_every_pair_below_it():
    assert max_manifold_pairs(10) == 200 and max_manifold_pairs(160) == 800
    pairs = [(i, j) for i in range(20) for j in range(i + 1, 20)]  # 190 <= 200: all kept, in order
    assert select_manifold_pairs(pairs, np.arange(len(pairs)), max_manifold_pairs(20)) == pairs


def test_rule_per_view_minimum_then_best_scores():
    rng = np.random.default_rng(4)
    n = 40
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    score = rng.random(len(pairs))
    score[[k for k, (i, j) in enumerate(pairs) if 7 in (i, j)]] *= 1e-3  # view 7: only poor pairs
    n_max = max_manifold_pairs(n)
    chosen = select_manifold_pairs(pairs, score, n_max)
    assert len(chosen) == n_max == 200 < len(pairs)
    assert chosen == [p for p in pairs if p in set(chosen)]  # the order of the input
    deg = np.bincount(np.array(chosen).ravel(), minlength=n)
    assert deg.min() >= MANIFOLD_PAIRS_PER_VIEW_MIN  # view 7 too, for all its poor scores
    # view 7's guaranteed pairs are its best ones
    s = dict(zip(pairs, score))
    own = sorted((p for p in pairs if 7 in p), key=lambda p: -s[p])
    assert set(own[:MANIFOLD_PAIRS_PER_VIEW_MIN]) <= set(chosen)
    # every pair left out scores below every pair taken after the per-view minimum
    guaranteed = set()
    d = {}
    for k in np.argsort(-score, kind="stable"):
        i, j = pairs[k]
        if d.get(i, 0) < MANIFOLD_PAIRS_PER_VIEW_MIN or d.get(j, 0) < MANIFOLD_PAIRS_PER_VIEW_MIN:
            guaranteed.add(pairs[k])
            d[i], d[j] = d.get(i, 0) + 1, d.get(j, 0) + 1
    rest = [s[p] for p in chosen if p not in guaranteed]
    left = [s[p] for p in pairs if p not in set(chosen)]
    assert min(rest) >= max(left)


def test_parallax_orders_pairs_by_their_angle():
    # two cameras looking at points around the origin from 10 units: the pair farther apart in
    # angle has the larger parallax
    def cam(theta):
        C = 10 * np.array([np.sin(theta), 0.0, np.cos(theta)])
        R = np.array([[np.cos(theta), 0, -np.sin(theta)], [0, 1, 0], [np.sin(theta), 0, np.cos(theta)]])
        return np.hstack([R, (-R @ C)[:, None]])
    cams = np.array([cam(0.0), cam(0.1), cam(0.5)])
    X = np.vstack([np.random.default_rng(0).normal(size=(3, 50)) * 0.5, np.ones(50)])
    p = pair_parallax(cams, X, [(0, 1), (0, 2), (1, 2)])
    assert p[1] > p[2] > p[0] > 0
    assert abs(p[0] - 0.1) < 0.02 and abs(p[1] - 0.5) < 0.05


@pytest.mark.slow
def test_noiseless_24_views_calibrated_exactly_from_the_subset():
    sc = random_scene(np.random.default_rng(7), 24, lens="wide")
    rec = projective_reconstruction(sc.tracks, rng=np.random.default_rng(0))
    r = calibrate_cameras(rec.cameras, sc.image_size, points=rec.points)
    assert len(r.pairs) == max_manifold_pairs(24) == 200 < 24 * 23 // 2
    K = r.K / r.K[2, 2]
    assert frobenius_error(K, sc.K) < 1e-6
