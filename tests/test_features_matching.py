"""Features (SIFT + RootSIFT) and matching (pairs, ratio test, mutual check, connectivity)."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.features import extract_features, rootsift
from pipeline.images import load_images
from pipeline.layout import decode_product, encode_product
from pipeline.matching import (
    check_connected,
    make_pairs,
    match_descriptors,
    match_pairs,
)
from pipeline.errors import EXIT_TOO_LITTLE_DATA, exit_code
from sfmcal.errors import SfmcalError
from test_images import copy_dataset_images, write_views


def _apply_h(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.c_[xy, np.ones(len(xy))] @ H.T
    return p[:, :2] / p[:, 2:]


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    folder = tmp_path_factory.mktemp("views")
    hs = write_views(folder, n=3, seed=7)
    ims = load_images(folder)
    feats = [extract_features(ims.grey[k], ims.colour[k], max_features=3000) for k in range(3)]
    return ims, feats, hs


def test_rootsift_is_sqrt_of_l1_normalised():
    rng = np.random.default_rng(0)
    d = rng.integers(0, 200, size=(50, 128)).astype(np.float32)
    r = rootsift(d)
    assert r.dtype == np.float32 and r.shape == (50, 128)
    assert np.allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-6)
    assert np.allclose(r**2 * d.sum(axis=1, keepdims=True), d, rtol=1e-4, atol=1e-3)


def test_keypoints_are_unbiased():
    """Gaussian blobs at known sub-pixel centres are found there (pixel-centre convention)."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(40, 360, (60, 2))
    yy, xx = np.mgrid[0:400, 0:400]
    img = np.exp(-((xx[..., None] - pts[:, 0]) ** 2 + (yy[..., None] - pts[:, 1]) ** 2) / 8.0).sum(-1)
    img = (255 * img / img.max()).astype(np.uint8)
    f = extract_features(img)
    d = np.linalg.norm(f.keypoints[:, None] - pts[None], axis=2)
    near = d.min(axis=1) < 1.5
    assert near.sum() > 40  # of the 60 blobs (one keypoint per location: pipeline.features.unique_locations)
    bias = np.median(f.keypoints[near] - pts[d.argmin(axis=1)[near]], axis=0)
    assert np.abs(bias).max() < 0.03  # OpenCV's default upscale gives +0.25 px here


def test_features_shapes_cap_and_colours(views):
    ims, feats, _ = views
    f = feats[0]
    assert f.keypoints.shape[1] == 2 and f.keypoints.dtype == np.float64
    assert f.descriptors.shape == (len(f), 128) and f.descriptors.dtype == np.float32
    assert 500 < len(f) <= 3000
    capped = extract_features(ims.grey[0], ims.colour[0], max_features=200)
    assert 100 < len(capped) <= 200  # the 200 strongest, one per location
    xi, yi = np.rint(f.keypoints).astype(int).T
    assert np.array_equal(f.colours, ims.colour[0][yi, xi])
    back = decode_product(*encode_product(feats))  # as the stage cache keeps them
    assert [len(b) for b in back] == [len(x) for x in feats]
    assert np.array_equal(back[2].descriptors, feats[2].descriptors) and back[2].descriptors.dtype == np.float32


def test_matches_follow_the_known_warp(views):
    _, feats, hs = views
    for k in (1, 2):
        m = match_descriptors(feats[0].descriptors, feats[k].descriptors)
        assert m.shape[1] == 2 and m.dtype == np.int64 and len(m) > 300
        err = np.linalg.norm(_apply_h(hs[k], feats[0].keypoints[m[:, 0]]) - feats[k].keypoints[m[:, 1]], axis=1)
        assert np.median(err) < 1.0
        assert np.mean(err < 3.0) > 0.9
        # matches are one-to-one
        assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)


def test_ratio_and_mutual_checks_reject_exactly_the_ambiguous():
    rng = np.random.default_rng(1)
    b = rootsift(rng.random((20, 128)))
    a = rootsift(b + 0.01 * rng.random((20, 128)))  # a[k] ~ b[k]
    assert len(match_descriptors(a, b)) == 20
    # an almost identical copy of b[0] makes a[0] ambiguous: the ratio test drops it
    b_amb = np.vstack([b, b[:1] + 1e-4 * rng.normal(size=(1, 128))])
    m = match_descriptors(a, b_amb)
    assert len(m) == 19 and 0 not in m[:, 0]
    assert len(match_descriptors(a, b_amb, ratio=1.01)) >= 20
    # a second a, a bit farther from b[5] than a[5]: clear forward match, but not mutual
    a_extra = np.vstack([a, b[5:6] + 0.02 * rng.normal(size=(1, 128))])
    assert np.linalg.norm(a_extra[20] - b[5]) > np.linalg.norm(a[5] - b[5])
    m = match_descriptors(a_extra, b)
    assert len(m) == 20 and 20 not in m[:, 0]
    m_nomutual = match_descriptors(a_extra, b, mutual=False)
    assert len(m_nomutual) == 21 and 20 in m_nomutual[:, 0]
    # exact duplicates in a: only one of them keeps b[3]
    a_dup = np.vstack([a, a[3:4]])
    m = match_descriptors(a_dup, b)
    assert len(m) == 20 and np.sum(m[:, 1] == 3) == 1


def test_blocks_do_not_change_the_result():
    rng = np.random.default_rng(2)
    b = rootsift(rng.random((300, 128)))
    a = rootsift(np.vstack([b[:150] + 0.02 * rng.random((150, 128)), rng.random((100, 128))]))
    m1 = match_descriptors(a, b, block_rows=7)
    m2 = match_descriptors(a, b, block_rows=10_000)
    assert np.array_equal(m1, m2) and len(m1) == 150
    assert np.array_equal(m1[:, 0], m1[:, 1])


def test_pairs_exhaustive_then_sequential():
    p = make_pairs(5)
    assert p.shape == (10, 2) and np.all(p[:, 0] < p[:, 1])
    assert len(make_pairs(30)) == 435
    p = make_pairs(40, exhaustive_max=30, window=10, cyclic=False)
    assert len(p) == 10 * 30 + sum(range(10))
    assert np.all((p[:, 1] - p[:, 0] >= 1) & (p[:, 1] - p[:, 0] <= 10)) and p.max() == 39
    assert len({tuple(x) for x in p}) == len(p)
    # cyclic (the default): the last 10 images are also paired with the first ones
    p = make_pairs(40, exhaustive_max=30, window=10)
    d = p[:, 1] - p[:, 0]
    assert len(p) == 40 * 10 and len({tuple(x) for x in p}) == len(p) and np.all(p[:, 0] < p[:, 1])
    assert np.all(np.minimum(d, 40 - d) <= 10) and [0, 39] in p.tolist()


def test_too_few_matches_dropped_and_connectivity(views, caplog):
    _, feats, _ = views
    rng = np.random.default_rng(3)
    unrelated = rootsift(rng.random((500, 128)))
    descs = [f.descriptors for f in feats] + [unrelated]
    matches = match_pairs(descs, make_pairs(4), min_matches=20)
    assert set(matches) == {(0, 1), (0, 2), (1, 2)}
    with caplog.at_level(logging.WARNING, logger="sfmcal"):
        kept = check_connected(4, matches, names=["a", "b", "c", "junk"])
    assert list(kept) == [0, 1, 2] and "junk" in caplog.text
    with pytest.raises(SfmcalError) as e:
        check_connected(4, {(0, 1): matches[(0, 1)]})
    assert exit_code(e.value) == EXIT_TOO_LITTLE_DATA and "too few matches" in str(e.value)
    back = decode_product(*encode_product(matches))  # as the stage cache keeps them
    assert list(back) == list(matches) and all(np.array_equal(back[k], matches[k]) for k in matches)
    assert decode_product(*encode_product({})) == {}


@pytest.mark.slow
def test_fountain_three_views_match(tmp_path):
    ims = load_images(copy_dataset_images("fountain-P11", ("0004.jpg", "0005.jpg", "0006.jpg"), tmp_path))
    feats = [extract_features(ims.grey[k], ims.colour[k]) for k in range(3)]
    assert all(len(f) > 1000 for f in feats)
    matches = match_pairs([f.descriptors for f in feats], make_pairs(3))
    assert set(matches) == {(0, 1), (0, 2), (1, 2)}
    assert len(matches[(0, 1)]) > 500
    # the matches of a real pair obey one epipolar geometry: most are RANSAC-F inliers
    m = matches[(0, 1)]
    xa, xb = feats[0].keypoints[m[:, 0]], feats[1].keypoints[m[:, 1]]
    F, mask = cv2.findFundamentalMat(xa, xb, cv2.FM_RANSAC, 1.0, 0.999)
    assert F is not None and mask.mean() > 0.8


def test_one_keypoint_per_location_with_its_size():
    """OpenCV's SIFT gives one keypoint per dominant orientation, several at one pixel; only the
    strongest of each location is kept, with its size. A track holds one keypoint per image
    (pipeline.tracks), so no two 3D points can then share an observation pixel."""
    ims = load_images(Path(__file__).resolve().parents[1] / "sample_images")
    grey = ims.grey[0]
    raw = cv2.SIFT_create(nfeatures=8000, enable_precise_upscale=True).detect(grey, None)
    raw_xy = cv2.KeyPoint_convert(raw)
    assert len(np.unique(raw_xy, axis=0)) < 0.95 * len(raw_xy)  # the detector repeats locations
    f = extract_features(grey, ims.colour[0])
    assert len(np.unique(f.keypoints, axis=0)) == len(f)
    assert f.sizes.shape == (len(f),) and np.all(np.isfinite(f.sizes)) and np.all(f.sizes > 0)
    # the size is the detector's at that location (the strongest orientation's)
    by_xy = {tuple(p): k.size for p, k in zip(raw_xy.astype(np.float64), raw)}
    assert all(by_xy[tuple(p)] == s for p, s in zip(f.keypoints[:200], f.sizes[:200]))
    back = decode_product(*encode_product([f, f]))
    assert np.array_equal(back[1].sizes, f.sizes)
