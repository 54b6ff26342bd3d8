"""Tracks stage: feature tracks across views from the inlier matches of the F pairs.

Every keypoint ``(image, index)`` is a node; every inlier match of a pair whose model is F
(:mod:`pipeline.two_view`; homography pairs are left out) is an edge. The connected components
of that graph (union-find, done by :func:`scipy.sparse.csgraph.connected_components`) are the
tracks. A track holding two keypoints of one image is inconsistent (some match in it is wrong)
and is dropped whole. Only the largest group of images connected by F pairs is kept (tracks
are restricted to it; tracks left with fewer than 2 views are dropped).

Output :class:`Tracks`: ``xy`` (n_views, n_points, 2) WORKING-image pixels with NaN where a view
does not see the point, the keypoint index of each observation, the images used (indices into
the run's ImageSet), and a colour per track (the mean of its keypoints' colours).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.features import Features
from pipeline.log import get_logger
from pipeline.matching import Matches
from pipeline.two_view import PairGeometry, TwoViewResult
from sfmcal.errors import NotEnoughDataError

log = get_logger("tracks")

MIN_VIEWS = 3


@dataclass
class Tracks:
    """images: (n,) int indices into the ImageSet; xy: (n, m, 2) working px, NaN unseen;
    keypoint: (n, m) int64 keypoint index, -1 unseen; colours: (m, 3) uint8 RGB;
    n_inconsistent: tracks dropped for holding two keypoints of one image;
    scale: (n, m) float64 keypoint size of each observation (working px), NaN unseen or unknown."""

    images: np.ndarray
    xy: np.ndarray
    keypoint: np.ndarray
    colours: np.ndarray
    n_inconsistent: int = 0
    scale: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.scale is None:
            self.scale = np.full(self.xy.shape[:2], np.nan)

    @property
    def lengths(self) -> np.ndarray:
        """(m,) number of views of each track."""
        return (self.keypoint >= 0).sum(axis=0)


def build_tracks(n_keypoints: list[int], pair_matches: dict) -> tuple[np.ndarray, np.ndarray, int]:
    """Union-find of matched keypoints into tracks.

    n_keypoints: keypoints per image (n_images,); pair_matches: ``{(i, j): (K, 2) int64}`` inlier
    matches (keypoint in i, keypoint in j). Returns ``(keypoint (n_images, m) int64 with -1 where
    unseen, n_inconsistent)``: one column per consistent track of >= 2 views,
    ordered by their smallest node; ``n_inconsistent`` tracks with two keypoints of one image
    were dropped.
    """
    n_img = len(n_keypoints)
    offset = np.concatenate([[0], np.cumsum(n_keypoints)]).astype(np.int64)
    edges = [np.stack([offset[i] + m[:, 0], offset[j] + m[:, 1]], axis=1)
             for (i, j), m in sorted(pair_matches.items()) if len(m)]
    N = int(offset[-1])
    if not edges or N == 0:
        return np.full((n_img, 0), -1, np.int64), 0
    e = np.concatenate(edges).astype(np.int64)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(N, N))
    _, label = connected_components(g, directed=False)
    node_image = np.repeat(np.arange(n_img), np.diff(offset))
    node_kp = np.arange(N) - offset[node_image]
    size = np.bincount(label)
    in_track = size[label] >= 2
    nodes = np.flatnonzero(in_track)
    lab = label[nodes]
    # a track is inconsistent if some (track, image) pair occurs twice
    key = lab * n_img + node_image[nodes]
    uniq, cnt = np.unique(key, return_counts=True)
    bad = np.unique(uniq[cnt > 1] // n_img)
    keep = ~np.isin(lab, bad)
    nodes, lab = nodes[keep], lab[keep]
    tracks_ids, col = np.unique(lab, return_inverse=True)
    kp = np.full((n_img, len(tracks_ids)), -1, np.int64)
    kp[node_image[nodes], col] = node_kp[nodes]
    return kp, int(len(bad))


def largest_image_group(n_images: int, pairs: list) -> np.ndarray:
    """(M,) sorted indices of the largest group of images connected by ``pairs`` [(i, j), ...]."""
    if not pairs:
        return np.zeros(0, np.int64)
    ij = np.asarray(pairs, np.int64).reshape(-1, 2)
    g = coo_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(n_images, n_images))
    _, label = connected_components(g, directed=False)
    has = np.zeros(n_images, bool)
    has[ij.ravel()] = True
    sizes = np.bincount(label[has], minlength=label.max() + 1)
    return np.flatnonzero((label == np.argmax(sizes)) & has)


def tracks_from_matches(features: list[Features], inlier_matches: dict[tuple[int, int], np.ndarray],
                        names: list[str] | None = None) -> Tracks:
    """Tracks from inlier matches ``{(i, j): (K, 2) int64}`` of the F pairs.

    features: one Features per image (keypoints (N_i, 2), colours (N_i, 3)). Keeps the largest
    group of images connected by the pairs. Raises SfmcalError (EXIT_TOO_LITTLE_DATA) when that
    group has fewer than MIN_VIEWS images.
    """
    n_img = len(features)
    group = largest_image_group(n_img, [k for k, m in inlier_matches.items() if len(m)])
    if len(group) < MIN_VIEWS:
        raise NotEnoughDataError(
            f"only {len(group)} images are linked by pairs with a reliable fundamental matrix (need "
            f"{MIN_VIEWS}); take more overlapping photographs, moving the camera sideways between shots")
    left = np.setdiff1d(np.flatnonzero([any(i in k for k in inlier_matches) for i in range(n_img)]), group)
    if len(left):
        who = [names[k] for k in left] if names else [str(k) for k in left]
        log.warning(f"{len(left)} images are not linked to the largest group and are not used: {', '.join(who[:5])}")
    sub = {k: m for k, m in inlier_matches.items() if k[0] in set(group) and k[1] in set(group)}
    kp_all, n_bad = build_tracks([len(f.keypoints) for f in features], sub)
    kp = kp_all[group]
    keep = (kp >= 0).sum(axis=0) >= 2
    kp = kp[:, keep]
    n, m = kp.shape
    xy = np.full((n, m, 2), np.nan)
    scale = np.full((n, m), np.nan)
    col = np.zeros((m, 3))
    for r, img in enumerate(group):  # a loop over images, not points
        seen = kp[r] >= 0
        xy[r, seen] = features[img].keypoints[kp[r, seen]]
        scale[r, seen] = features[img].sizes[kp[r, seen]]
        col[seen] += features[img].colours[kp[r, seen]]
    col /= np.maximum((kp >= 0).sum(axis=0), 1)[:, None]
    if n_bad:
        log.debug(f"dropped {n_bad} inconsistent tracks (two keypoints of one image)")
    return Tracks(group.astype(np.int64), xy, kp, np.clip(np.rint(col), 0, 255).astype(np.uint8), n_bad, scale)


def pair_inlier_matches(matches: dict[tuple[int, int], np.ndarray],
                        two_view: dict[tuple[int, int], PairGeometry]) -> dict[tuple[int, int], np.ndarray]:
    """``{(i, j): (K', 2)}`` inlier matches of the pairs whose model is F."""
    return {k: matches[k][g.inliers] for k, g in two_view.items() if g.model == "F" and k in matches}


def link_tracks(features: list[Features], matches: Matches, two_view: TwoViewResult, names: list[str]) -> Tracks:
    """The tracks stage: :func:`tracks_from_matches` of the inlier matches of the F pairs
    (:func:`pair_inlier_matches`). names: (n,) image names, for the messages."""
    tr = tracks_from_matches(features, pair_inlier_matches(matches.matches, two_view.pairs), names)
    L = tr.lengths
    log.info(f"tracks: {tr.xy.shape[1]} over {len(tr.images)} images (median length {np.median(L) if len(L) else 0:.0f}, "
             f"{int((L >= 3).sum())} seen 3+ times), {tr.n_inconsistent} inconsistent dropped")
    return tr
