"""Every image of a turntable ring that shares matches with the others is linked (issue 11, item 3).

The inputs are built without rendering: the cameras of :func:`sfmcal.synthetic.turntable_scene`
(48 views, 640x480, 7.5 degrees per step, looking down 25 degrees), points on a blob with outward
normals, a point matched between two views when both face it (within 60 degrees) and the views
see it from directions less than 26 degrees apart (SIFT's viewpoint limit; each view then matches
its 3-4 nearest neighbours on each side, ~150 pairs, like a real 48-view ring), uniform noise and
20 % wrong matches. They go through the real pair list (:func:`pipeline.matching.make_pairs`), the
two-view stage and the tracks stage.

A weak spot — the matches of every pair across one place of the ring lost (a change of lighting,
a skipped view) — cuts an open chain of views in two; the tracks stage keeps the larger part. The
cyclic window of :func:`make_pairs` closes the ring, so one weak spot loses nothing.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.features import Features
from pipeline.matching import MIN_PAIR_MATCHES, make_pairs
from pipeline.tracks import pair_inlier_matches, tracks_from_matches
from pipeline.two_view import PairGeometry, estimate_two_view, motion_class_counts
from sfmcal.linalg import normalize
from sfmcal.synthetic import turntable_scene

SIZE = (640, 480)
N_VIEWS = 48


def ring_inputs(seed: int, n_points: int = 1000, noise: float = 0.5, outliers: float = 0.2,
                f: float = 1500.0, cyclic: bool = True, cut: int | None = None):
    """(features, matches {(i, j): (K, 2)}) of a 48-view ring; ``cut = c``: no pair across
    views c | c + 1 of the chain 0..47 keeps its matches (the wrap-around pairs do)."""
    rng = np.random.default_rng(seed)
    K = np.array([[f, 0.0, 319.5], [0.0, f, 239.5], [0.0, 0.0, 1.0]])
    cams = turntable_scene(rng, N_VIEWS, K, arc_deg=360.0, n_points=8)
    normal = normalize(rng.normal(size=(n_points, 3)))
    X = normal * rng.uniform(0.3, 0.5, n_points)[:, None]
    C = -np.einsum("nji,nj->ni", cams.R, cams.t)  # camera centres (n, 3)
    view = normalize(C[:, None, :] - X[None])  # (n, m, 3) point-to-camera directions
    facing = np.einsum("nmi,mi->nm", view, normal) > np.cos(np.radians(60.0))
    Y = np.einsum("nij,mj->nmi", cams.R, X) + cams.t[:, None]
    x = (Y[..., :2] / Y[..., 2:]) @ K[:2, :2].T + K[:2, 2] + rng.uniform(-noise, noise, (N_VIEWS, n_points, 2))
    feats, index = [], []
    for i in range(N_VIEWS):  # keypoints in a random order per image
        p = rng.permutation(n_points)
        feats.append(Features(x[i, p], np.zeros((n_points, 1), np.float32), np.zeros((n_points, 3), np.uint8)))
        index.append(np.argsort(p))  # point j is keypoint index[i][j]
    matches = {}
    for i, j in make_pairs(N_VIEWS, cyclic=cyclic):
        if cut is not None and i <= cut < j and j - i <= N_VIEWS // 2:
            continue
        change = np.degrees(np.arccos(np.clip(np.einsum("mi,mi->m", view[i], view[j]), -1.0, 1.0)))
        both = np.flatnonzero(facing[i] & facing[j] & (change < 26.0))
        if len(both) < MIN_PAIR_MATCHES:
            continue
        m = np.stack([index[i][both], index[j][both]], axis=1)
        wrong = rng.choice(len(m), int(outliers * len(m)), replace=False)
        m[wrong, 1] = rng.integers(0, n_points, len(wrong))
        matches[(int(i), int(j))] = m
    return feats, matches


def all_F(matches: dict) -> dict:
    return {k: PairGeometry(np.eye(3), np.eye(3), np.ones(len(m), bool), "F", "general", 0.0, 1.0, len(m), 0)
            for k, m in matches.items()}


def test_make_pairs_closes_the_ring():
    p = make_pairs(N_VIEWS)
    assert len(p) == N_VIEWS * 10 and len({tuple(x) for x in p}) == len(p)
    d = p[:, 1] - p[:, 0]
    assert np.all(np.minimum(d, N_VIEWS - d) <= 10)  # every pair at most 10 apart around the ring
    assert [0, 47] in p.tolist() and [0, 38] in p.tolist() and [0, 37] not in p.tolist()
    open_chain = make_pairs(N_VIEWS, cyclic=False)
    assert len(open_chain) == N_VIEWS * 10 - 55 and [0, 47] not in open_chain.tolist()


def test_one_weak_spot_cuts_an_open_chain_but_not_a_ring():
    """The tracks stage links images through the pairs: with the old open window a weak spot
    between views 40 and 41 leaves views 41-47 (7 of 48) out; the cyclic window links all 48."""
    feats, open_matches = ring_inputs(1, n_points=600, cyclic=False, cut=40)
    tr = tracks_from_matches(feats, pair_inlier_matches(open_matches, all_F(open_matches)))
    assert tr.images.tolist() == list(range(41))
    feats, ring_matches = ring_inputs(1, n_points=600, cyclic=True, cut=40)
    tr = tracks_from_matches(feats, pair_inlier_matches(ring_matches, all_F(ring_matches)))
    assert tr.images.tolist() == list(range(N_VIEWS))


@pytest.mark.slow
def test_a_48_view_ring_through_two_view_and_tracks_links_every_image():
    """~150 matched pairs through the real two-view stage (F/H and class by GRIC) and tracks: all
    48 images linked (issue 11 asks >= 44), with and without a weak spot; no neighbouring pair
    (7.5 +- 6 degrees apart) is a pure translation; the classes are turntable or general."""
    for cut in (None, 40):
        feats, matches = ring_inputs(2, cut=cut)
        geoms = estimate_two_view([f.keypoints for f in feats], matches, np.random.default_rng(0), SIZE)
        tr = tracks_from_matches(feats, pair_inlier_matches(matches, geoms))
        assert len(tr.images) >= 44 and tr.images.tolist() == list(range(N_VIEWS)), (cut, tr.images)
        neighbours = [g for (i, j), g in geoms.items() if (j - i) % N_VIEWS in (1, N_VIEWS - 1)]
        assert len(neighbours) >= N_VIEWS - 2
        assert not any(g.motion_class == "pure translation" for g in neighbours)
        counts = motion_class_counts(geoms)
        assert counts.get("turntable", 0) + counts.get("general", 0) >= 0.95 * len(geoms), counts
