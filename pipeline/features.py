"""Features stage: SIFT keypoints with RootSIFT descriptors (OpenCV).

SIFT (Lowe, IJCV 2004) from ``cv2.SIFT_create`` with OpenCV's default detector thresholds and
``enable_precise_upscale=True``: OpenCV's default doubling of the image for the first octave maps
pixel x to 2x + 0.5, which biases every keypoint of that octave by +0.25 px in x and y (measured
by ``tests/test_features_matching.py::test_keypoints_are_unbiased``); the precise upscale maps x
to 2x and removes the bias — it would otherwise shift the principal point. The
descriptors are turned into RootSIFT (Arandjelović & Zisserman, CVPR 2012): L1-normalise each
128-vector, then take the element-wise square root, so that the Euclidean distance between
RootSIFT vectors equals the Hellinger distance between the SIFT histograms. RootSIFT vectors
have unit L2 norm.

The number of features per image is capped at ``DEFAULT_MAX_FEATURES = 8000`` (the strongest by
detector response, OpenCV's ``nfeatures``): about what COLMAP extracts by default (8192), enough
for the ~1000 inliers per pair a good F needs on 1–2 MP images, and it bounds the brute-force
matching cost (quadratic in this number).

Keypoints are in working-image pixels with the origin at the centre of the top-left pixel
(OpenCV's convention already). Each keeps its size (OpenCV's ``KeyPoint.size``, the diameter of
its neighbourhood, proportional to the detection scale): the metric bundle adjustment weights an
observation by the noise its scale predicts (:func:`sfmcal.metric.scale_noise`).

OpenCV's SIFT returns one keypoint per dominant orientation, so a location with two or three
orientations comes back two or three times at the same pixel (9 959 of the 28 121 observations of
the sample images' model shared their pixel with another point's). Only the strongest keypoint of
each location is kept (:func:`unique_locations`): two 3D points never share an observation, and
no pixel is counted twice in a bundle adjustment.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.images import ImageSet
from pipeline.parallel import Mapper

DEFAULT_MAX_FEATURES = 8000


@dataclass
class Features:
    """The features of one image.

    keypoints: (N, 2) float64, (x, y) working-image pixels.
    descriptors: (N, 128) float32 RootSIFT, unit L2 norm.
    colours: (N, 3) uint8 RGB of the pixel under each keypoint.
    sizes: (N,) float64 keypoint size in working px (OpenCV's ``KeyPoint.size``), NaN if unknown.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    colours: np.ndarray
    sizes: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.sizes is None:
            self.sizes = np.full(len(self.keypoints), np.nan)

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


def rootsift(descriptors: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """SIFT descriptors (N, 128) -> RootSIFT (N, 128) float32: L1-normalise, then sqrt."""
    d = np.asarray(descriptors, dtype=np.float32)
    d = np.maximum(d, 0.0)
    d = d / np.maximum(d.sum(axis=1, keepdims=True), eps)
    return np.sqrt(d).astype(np.float32)


def sample_colours(colour: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """RGB (N, 3) uint8 of ``colour`` (h, w, 3) at the nearest pixel of each keypoint (N, 2)."""
    h, w = colour.shape[:2]
    xi = np.clip(np.rint(keypoints[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.rint(keypoints[:, 1]).astype(int), 0, h - 1)
    return colour[yi, xi].astype(np.uint8)


def unique_locations(xy: np.ndarray) -> np.ndarray:
    """(k,) sorted indices of the first keypoint at each distinct location of ``xy`` (N, 2)
    (bit-identical coordinates: OpenCV gives the orientations of one extremum the same position)."""
    if len(xy) == 0:
        return np.zeros(0, np.int64)
    _, first = np.unique(np.ascontiguousarray(xy), axis=0, return_index=True)
    return np.sort(first)


def extract_features(
    grey: np.ndarray, colour: np.ndarray | None = None, max_features: int = DEFAULT_MAX_FEATURES
) -> Features:
    """SIFT + RootSIFT of one image.

    grey: (h, w) uint8; colour: (h, w, 3) uint8 RGB or None (grey is used for the colours).
    Returns the strongest of the ``max_features`` strongest keypoints at each location (at most
    ``max_features``), strongest first.
    """
    if grey.ndim != 2 or grey.dtype != np.uint8:
        raise ValueError(f"grey image must be (h, w) uint8, got {grey.shape} {grey.dtype}")
    sift = cv2.SIFT_create(nfeatures=int(max_features), enable_precise_upscale=True)
    kps, desc = sift.detectAndCompute(grey, None)
    if desc is None or len(kps) == 0:
        return Features(
            np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0)
        )
    xy = cv2.KeyPoint_convert(kps).astype(np.float64).reshape(-1, 2)
    response = np.fromiter((k.response for k in kps), dtype=np.float64, count=len(kps))
    size = np.fromiter((k.size for k in kps), dtype=np.float64, count=len(kps))
    order = np.argsort(-response, kind="stable")[: int(max_features)]
    order = order[unique_locations(xy[order])]  # the strongest orientation of each location
    xy = xy[order]
    desc = rootsift(desc[order])
    if colour is None:
        colour = np.repeat(grey[:, :, None], 3, axis=2)
    return Features(xy, desc, sample_colours(colour, xy), size[order])


def _features_task(max_features: int, item: tuple[np.ndarray, np.ndarray]) -> Features:
    """One image's features (a task of :mod:`pipeline.parallel`): item = (grey (h, w), colour (h, w, 3))."""
    grey, colour = item
    return extract_features(grey, colour, max_features=max_features)


def detect_features(images: ImageSet, max_features: int, mapper: Mapper) -> list[Features]:
    """The features stage: :func:`extract_features` of every image of ``images``, one task per image
    on ``mapper`` (:meth:`pipeline.run.Context.map`). Returns one Features per image, in order."""
    return mapper(_features_task, [(images.grey[k], images.colour[k]) for k in range(len(images))],
                  shared=max_features, stage="features")
