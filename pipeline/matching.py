"""Matching stage: which image pairs to match, and putative matches between descriptors.

Pairs (:func:`make_pairs`): every pair while there are at most ``EXHAUSTIVE_MAX_IMAGES = 30``
images (435 pairs; exhaustive is what COLMAP recommends for small sets and finds every overlap);
beyond that, a sequential window: each image with the next ``SEQUENTIAL_WINDOW = 10`` in name
order (photographs of a walk around an object are usually taken in order), which keeps the cost
linear in the number of images. The window is **cyclic**: the last images are also paired with
the first ones. A walk around an object ends where it began (a turntable ring's last view is
7.5 degrees from its first), and without those pairs the ring is an open chain, which one weak
spot — a few views whose pairs all fail — cuts in two, so the images past it are lost (the
tracks stage keeps only the largest linked group). Closed, it needs two cuts. For a walk that
does not close, the ``window (window + 1) / 2`` extra pairs share no features and are dropped
by the ``MIN_PAIR_MATCHES`` rule below.

Matches (:func:`match_descriptors`): exact nearest neighbours by brute force in numpy (blocks of
rows against all columns, one BLAS product per block), then

- Lowe's ratio test (IJCV 2004, §7.1): keep a → b only if ``d1 < RATIO * d2`` with d1, d2 the
  distances to the nearest and second-nearest b; ``RATIO = 0.8`` is Lowe's value, rejecting
  ~90 % of false matches and ~5 % of true ones;
- the mutual check: a's nearest b must have a as its nearest a.

A pair with fewer than ``MIN_PAIR_MATCHES = 20`` surviving matches is dropped (the 8-point
RANSAC of the next stage needs many more than 8 to find an F it can trust). If the pairs that
remain do not connect at least 3 images, :func:`check_connected` raises
SfmcalError(EXIT_TOO_LITTLE_DATA).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.features import Features
from pipeline.layout import StageCache
from pipeline.log import get_logger, progress
from pipeline.parallel import Mapper
from sfmcal.errors import NotEnoughDataError

log = get_logger("matching")

EXHAUSTIVE_MAX_IMAGES = 30
SEQUENTIAL_WINDOW = 10
RATIO = 0.8
MIN_PAIR_MATCHES = 20
MIN_CONNECTED_IMAGES = 3
_BLOCK_ROWS = 1024


def make_pairs(
    n_images: int, exhaustive_max: int = EXHAUSTIVE_MAX_IMAGES, window: int = SEQUENTIAL_WINDOW,
    cyclic: bool = True,
) -> np.ndarray:
    """Image pairs to match, (P, 2) int64 with i < j, sorted.

    All pairs if ``n_images <= exhaustive_max``, else (i, i + k) for k = 1..window, with
    ``i + k`` taken modulo ``n_images`` if ``cyclic`` (the module docstring says why), else
    only ``i + k < n_images``.
    """
    n = int(n_images)
    if n <= exhaustive_max:
        i, j = np.triu_indices(n, k=1)
    else:
        i = np.repeat(np.arange(n), window)
        j = i + np.tile(np.arange(1, window + 1), n)
        if cyclic:
            j = j % n
        keep = (j < n) & (j != i)
        ij = np.unique(np.sort(np.stack([i[keep], j[keep]], axis=1), axis=1), axis=0)
        i, j = ij[:, 0], ij[:, 1]
    return np.stack([i, j], axis=1).astype(np.int64).reshape(-1, 2)


#: the vocabulary of :func:`retrieval_pairs`: words, descriptors sampled per image to build it
VOCABULARY_WORDS = 1024
VOCABULARY_SAMPLE_PER_IMAGE = 500
KMEANS_ITERATIONS = 8
#: at most this many descriptors train the vocabulary (fewer per image in a large set)
VOCABULARY_TRAIN_MAX = 50_000
#: an image's bag of words is made of its first (strongest) BAG_FEATURES descriptors
BAG_FEATURES = 3000
#: each image is paired with its RETRIEVAL_NEIGHBOURS most similar images (``--pairs retrieval``)
RETRIEVAL_NEIGHBOURS = SEQUENTIAL_WINDOW


def retrieval_pairs(descriptors: list[np.ndarray], k: int = RETRIEVAL_NEIGHBOURS, seed: int = 0,
                    words: int = VOCABULARY_WORDS, sample: int = VOCABULARY_SAMPLE_PER_IMAGE) -> np.ndarray:
    """Pairs of an unordered collection by image retrieval: :func:`_retrieval_pairs`, BLAS on one
    thread (as in a run: docs/BENCHMARKS.md §9; with OpenBLAS's two threads tests/test_pairs.py's
    40-view set took 9.1 s instead of 5.1 s at load 5 on 2 cores)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _retrieval_pairs(descriptors, k, seed, words, sample)


def _retrieval_pairs(descriptors: list[np.ndarray], k: int, seed: int, words: int, sample: int) -> np.ndarray:
    """Pairs of an unordered collection by image retrieval, (P, 2) int64, i < j, sorted, P <= N k.

    A bag of visual words built from the set's own descriptors (Sivic & Zisserman, ICCV 2003;
    COLMAP's vocabulary-tree matching is the same idea at scale): ``words`` centres by k-means
    (Lloyd, ``KMEANS_ITERATIONS``, started from descriptors drawn with ``seed``) over at most ``sample`` descriptors of each image; every descriptor is
    assigned to its nearest word; each image becomes its tf-idf histogram (idf = log(N / images
    holding the word)), L2-normalised; each image is paired with the ``k`` images of highest cosine
    similarity. Each bag holds the image's first ``BAG_FEATURES`` descriptors (the strongest:
    :func:`pipeline.features.extract_features` sorts them so), and at most
    ``VOCABULARY_TRAIN_MAX`` descriptors train the vocabulary. The work is linear in N for the
    vocabulary and the bags, N^2 * words for the similarities (one small dense product), against
    N^2 descriptor matchings for exhaustive pairs.
    """
    n = len(descriptors)
    k = int(min(k, n - 1))
    if n < 2 or k < 1:
        return np.zeros((0, 2), np.int64)
    rng = np.random.default_rng([int(seed), 14])
    sample = max(50, min(sample, VOCABULARY_TRAIN_MAX // n))  # the vocabulary's cost stays bounded
    picks = [d[rng.choice(len(d), min(len(d), sample), replace=False)] for d in descriptors if len(d)]
    train = np.concatenate(picks).astype(np.float32)
    centres = _kmeans(train, int(min(words, max(2, len(train) // 4))), rng)
    hist = np.zeros((n, len(centres)))
    for i, d in enumerate(descriptors):
        if len(d):
            d = np.asarray(d[:BAG_FEATURES], np.float32)  # the strongest (features come strongest first)
            hist[i] = np.bincount(_nearest(d, centres), minlength=len(centres))
    df = np.count_nonzero(hist, axis=0)
    idf = np.log(n / np.maximum(df, 1))
    v = hist * idf
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
    sim = v @ v.T
    np.fill_diagonal(sim, -np.inf)
    nearest = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    ij = np.sort(np.stack([np.repeat(np.arange(n), k), nearest.reshape(-1)], axis=1), axis=1)
    return np.unique(ij, axis=0).astype(np.int64).reshape(-1, 2)


def _nearest(x: np.ndarray, centres: np.ndarray, block: int = 4096) -> np.ndarray:
    """Index of the nearest centre of each row of x (Euclidean; blocks of rows, one product each)."""
    c2 = np.einsum("ij,ij->i", centres, centres)
    return np.concatenate([np.argmin(c2[None, :] - 2.0 * (x[s:s + block] @ centres.T), axis=1)
                           for s in range(0, len(x), block)]) if len(x) else np.zeros(0, np.int64)


def _kmeans(x: np.ndarray, n_words: int, rng: np.random.Generator, iterations: int = KMEANS_ITERATIONS) -> np.ndarray:
    """Lloyd's k-means of the rows of x from ``n_words`` of them drawn by ``rng``; an emptied centre
    keeps its place. -> (n_words, D)"""
    centres = x[rng.choice(len(x), n_words, replace=False)].copy()
    for _ in range(iterations):
        w = _nearest(x, centres)
        counts = np.bincount(w, minlength=n_words)
        sums = coo_matrix((np.ones(len(x), np.float32), (w, np.arange(len(x)))), shape=(n_words, len(x))).tocsr() @ x
        full = counts > 0
        centres[full] = sums[full] / counts[full, None]
    return centres


def match_descriptors(
    desc_a: np.ndarray,
    desc_b: np.ndarray,
    ratio: float = RATIO,
    mutual: bool = True,
    block_rows: int = _BLOCK_ROWS,
) -> np.ndarray:
    """Putative matches between two descriptor sets.

    desc_a: (Na, D), desc_b: (Nb, D) float. Returns (K, 2) int64 rows ``(index in a, index in
    b)``, sorted by the index in a. Exact nearest neighbours (Euclidean), Lowe's ratio test
    ``d1 < ratio * d2`` (a needs a second neighbour, so Nb >= 2), and if ``mutual`` the check
    that a is also b's nearest neighbour.
    """
    a = np.asarray(desc_a, dtype=np.float32)
    b = np.asarray(desc_b, dtype=np.float32)
    na, nb = a.shape[0], b.shape[0]
    if na == 0 or nb < 2:
        return np.zeros((0, 2), dtype=np.int64)
    a2 = np.einsum("ij,ij->i", a, a)
    b2 = np.einsum("ij,ij->i", b, b)
    nn = np.empty(na, dtype=np.int64)
    d1 = np.empty(na, dtype=np.float32)
    d2 = np.empty(na, dtype=np.float32)
    col_min = np.full(nb, np.inf, dtype=np.float32)  # each b's distance to its nearest a
    for s in range(0, na, block_rows):  # a loop over blocks of rows, each one BLAS product
        e = min(na, s + block_rows)
        D = a[s:e] @ b.T  # (m, nb), turned in place into squared distances
        D *= -2.0
        D += a2[s:e, None]
        D += b2[None, :]
        rows = np.arange(e - s)
        j = np.argmin(D, axis=1)
        nn[s:e] = j
        d1[s:e] = D[rows, j]
        np.minimum(col_min, D.min(axis=0), out=col_min)
        D[rows, j] = np.inf
        d2[s:e] = D.min(axis=1)
    keep = np.sqrt(np.maximum(d1, 0.0)) < ratio * np.sqrt(np.maximum(d2, 0.0))  # Lowe's ratio
    if mutual:  # a is the nearest a of its nearest b (ties: the first such a, kept below)
        keep &= d1 <= col_min[nn]
    idx = np.flatnonzero(keep)
    if mutual and len(idx):
        _, first = np.unique(nn[idx], return_index=True)  # one a per b
        idx = np.sort(idx[first])
    return np.stack([idx, nn[idx]], axis=1).astype(np.int64)


def _match_task(descriptors: list, item) -> np.ndarray:
    """One pair's matches (a task of :mod:`pipeline.parallel`): item = (i, j, ratio)."""
    i, j, ratio = item
    return match_descriptors(descriptors[i], descriptors[j], ratio=ratio)


def match_pairs(
    descriptors: list[np.ndarray],
    pairs: np.ndarray,
    ratio: float = RATIO,
    min_matches: int = MIN_PAIR_MATCHES,
    names: list[str] | None = None,
    mapper=None,
) -> dict[tuple[int, int], np.ndarray]:
    """Match every pair of ``pairs`` (P, 2); keep those with at least ``min_matches``.

    descriptors: one (N_i, 128) array per image. Returns ``{(i, j): (K, 2) int64}`` with rows
    (feature index in image i, feature index in image j), K >= min_matches.
    mapper: ``mapper(fn, items, shared=, stage=)`` that runs the pairs as tasks
    (:meth:`pipeline.run.Context.map`, any engine of :mod:`pipeline.parallel`); default a loop here.
    """
    out: dict[tuple[int, int], np.ndarray] = {}
    dropped = []
    keys = [tuple(map(int, p)) for p in pairs]
    items = [(i, j, float(ratio)) for i, j in keys]
    if mapper is None:
        found = [_match_task(descriptors, it) for it in progress(items, "matching", total=len(items))]
    else:
        found = mapper(_match_task, items, shared=list(descriptors), stage="matching")
    for (i, j), m in zip(keys, found):
        label = f"{names[i]}-{names[j]}" if names else f"{i}-{j}"
        log.debug(f"pair {label}: {len(m)} matches")
        if len(m) >= min_matches:
            out[(i, j)] = m
        else:
            dropped.append(label)
    if dropped:
        log.debug(f"dropped {len(dropped)} pairs with fewer than {min_matches} matches")
    return out


def check_connected(
    n_images: int,
    matches: dict[tuple[int, int], np.ndarray],
    names: list[str] | None = None,
    min_images: int = MIN_CONNECTED_IMAGES,
) -> np.ndarray:
    """Indices (M,) of the images in the largest group linked by matched pairs.

    Raises SfmcalError(EXIT_TOO_LITTLE_DATA) if that group has fewer than ``min_images``; warns
    naming the images left out of it.
    """
    n = int(n_images)
    if matches:
        ij = np.array(list(matches.keys()), dtype=np.int64).reshape(-1, 2)
        g = coo_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(n, n))
        _, label = connected_components(g, directed=False)
        sizes = np.bincount(label)
        biggest = np.flatnonzero(label == np.argmax(sizes))
    else:
        biggest = np.zeros(0, dtype=np.int64)
    if len(biggest) < min_images:
        raise NotEnoughDataError(
            f"too few matches: only {len(matches)} image pairs share at least {MIN_PAIR_MATCHES} "
            f"features, linking {len(biggest)} images (need {min_images}); take more overlapping "
            "photographs of a textured scene",
        )
    left = np.setdiff1d(np.arange(n), biggest)
    if len(left):
        who = [names[k] for k in left] if names else [str(k) for k in left]
        log.warning(
            f"{len(left)} images share too few matches with the others and will not be used: "
            + ", ".join(who[:5])
            + (f" and {len(who) - 5} more" if len(who) > 5 else "")
        )
    return biggest


@dataclass
class Matches:
    """The matching stage's product.

    selection: how the pairs were chosen: "exhaustive", "sequential" or "retrieval";
    pairs: (P, 2) int64, the pairs that were matched (i < j);
    matches: ``{(i, j): (K, 2) int64}`` the pairs kept, rows (feature index in i, in j), K >= the
    run's ``min_pair_matches``;
    connected: (M,) int64, the images of the largest group linked by the kept pairs.
    """

    selection: str
    pairs: np.ndarray
    matches: dict[tuple[int, int], np.ndarray]
    connected: np.ndarray


def choose_pairs(descriptors: list[np.ndarray], mode: str, exhaustive_max: int, window: int,
                 seed: int) -> tuple[str, np.ndarray]:
    """Which pairs to match (``--pairs``): ``(selection, (P, 2) int64 pairs)``. descriptors: one
    (N_i, 128) array per image; mode "auto" is "exhaustive" up to ``exhaustive_max`` images, else
    "retrieval" (:func:`retrieval_pairs`, ``window`` neighbours, ``seed``); "sequential" is the cyclic
    ``window`` of :func:`make_pairs`."""
    n = len(descriptors)
    if mode == "auto":
        mode = "exhaustive" if n <= exhaustive_max else "retrieval"
    if mode == "retrieval":
        return mode, retrieval_pairs(descriptors, window, seed=seed)
    return mode, make_pairs(n, n if mode == "exhaustive" else 0, window)


def match_images(features: list[Features], names: list[str], selection: str, pairs: np.ndarray, ratio: float,
                 min_matches: int, cache: StageCache, mapper: Mapper) -> Matches:
    """The matching stage: :func:`match_pairs` of ``pairs`` (P, 2) between the images' features (from
    ``cache`` when it holds them), then :func:`check_connected` (SfmcalError EXIT_TOO_LITTLE_DATA when
    fewer than 3 images are linked). names: (n,) image names, for the messages."""
    found = cache.fetch(lambda: match_pairs([f.descriptors for f in features], pairs, ratio=ratio,
                                            min_matches=min_matches, names=names, mapper=mapper))
    connected = check_connected(len(features), found, names)
    n = [len(m) for m in found.values()]
    log.info(f"matching: {len(found)} of {len(pairs)} pairs kept, median {int(np.median(n))} matches")
    return Matches(selection, pairs, found, connected)
