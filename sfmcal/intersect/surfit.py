"""SURFIT: mutual intersection of piecewise-linear surfaces, with RANSAC (seed §5.1, Fig. 7, Alg. E).

A 2-manifold in R^3 is given as a grid ``(n1, n2, 3)`` of lattice points (NaN where the map is
undefined). Each grid square becomes the seed's two triangles
``{g[i,j], g[i+1,j], g[i,j+1]}`` and ``{g[i+1,j+1], g[i+1,j], g[i,j+1]}``; a triangle with a
NaN vertex is skipped. The seed's two-stage loop (all intersecting triangle pairs of surfaces
1 and 2, then each pair against every triangle of surface 3) is done in batches:

1. axis-aligned boxes of the triangles of surfaces 1 and 2 are joined through a uniform spatial
   hash (cell = median box extent; a box that would cover too many cells is tested against all
   boxes instead), then checked exactly for overlap;
2. each overlapping pair gets its exact intersection segment: the 3 edges of each triangle are
   cut with the other triangle (batched Möller–Trumbore); the two hits farthest apart are the
   segment's ends;
3. the segments' boxes are joined with the boxes of surface 3 the same way and each segment is
   cut with the triangle (Möller–Trumbore again), giving the mutual intersection points;
4. points found more than once (on a shared edge or vertex) are merged.

For each point the fractional grid coordinates ``(i, j)`` on all three grids are returned
(barycentric coordinates times the vertices' lattice indices) so that a caller can refine in
parameter space (:func:`refine_intersection`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from sfmcal.errors import CalibrationError

__all__ = [
    "SurfitResult",
    "SurfitCandidates",
    "grid_triangles",
    "mutual_intersections",
    "distance_to_grid",
    "sum_distance_score",
    "surfit_ransac",
    "grid_coords_to_params",
    "refine_intersection",
]

_BARY_EPS = 1e-9  # inclusive tolerance on barycentric / segment coordinates (dimensionless)


@dataclass
class SurfitResult:
    """Mutual intersection points of three surfaces.

    points: (P, 3); grid_coords: (P, 3, 2) fractional (i, j) of each point on grids 1, 2, 3;
    triangles: (P, 3) index of the triangle hit on each surface (into :func:`grid_triangles`'
    order, after NaN triangles were dropped).
    """

    points: np.ndarray
    grid_coords: np.ndarray
    triangles: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


@dataclass
class SurfitCandidates:
    """Candidates of :func:`surfit_ransac`, best (lowest score) first.

    points: (P, 3); scores: (P,); triples: (P, 3) indices of the grids whose mutual
    intersection produced each point; grid_coords: (P, 3, 2) fractional grid coordinates of
    the point on each grid of its triple.
    """

    points: np.ndarray
    scores: np.ndarray
    triples: np.ndarray
    grid_coords: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


# --------------------------------------------------------------------------------------------
# triangulation of a grid


def grid_triangles(grid: np.ndarray, wrap: tuple[bool, bool] = (False, False)) -> tuple[np.ndarray, np.ndarray]:
    """The seed's two triangles per grid square (§5.1), NaN triangles dropped.

    grid: (n1, n2, k); wrap: per grid axis, whether the last row/column joins the first
    (a periodic parameter such as θ sampled on [0, 1) at i/n1).
    returns tris (T, 3, k) vertex positions and coords (T, 3, 2) their lattice indices (i, j)
    (on a wrapped axis the index n1 stands for 0; reduce modulo n1 when needed).
    Order: all lower triangles {g[i,j], g[i+1,j], g[i,j+1]} (row-major over squares) then all
    upper triangles {g[i+1,j+1], g[i+1,j], g[i,j+1]}.
    """
    g = np.asarray(grid, dtype=float)
    if g.ndim != 3:
        raise ValueError(f"grid must be (n1, n2, k), got shape {g.shape}")
    n1, n2 = g.shape[:2]
    ii, jj = np.meshgrid(np.arange(n1 + 1), np.arange(n2 + 1), indexing="ij")
    if wrap[0]:
        g = np.concatenate([g, g[:1]], axis=0)
    if wrap[1]:
        g = np.concatenate([g, g[:, :1]], axis=1)
    m1, m2 = g.shape[0], g.shape[1]
    ii, jj = ii[:m1, :m2], jj[:m1, :m2]
    c = np.stack([ii, jj], axis=-1).astype(float)
    v00, v10, v01, v11 = g[:-1, :-1], g[1:, :-1], g[:-1, 1:], g[1:, 1:]
    c00, c10, c01, c11 = c[:-1, :-1], c[1:, :-1], c[:-1, 1:], c[1:, 1:]
    k = g.shape[-1]
    lower = np.stack([v00, v10, v01], axis=2).reshape(-1, 3, k)
    upper = np.stack([v11, v10, v01], axis=2).reshape(-1, 3, k)
    clow = np.stack([c00, c10, c01], axis=2).reshape(-1, 3, 2)
    cup = np.stack([c11, c10, c01], axis=2).reshape(-1, 3, 2)
    tris = np.concatenate([lower, upper], axis=0)
    coords = np.concatenate([clow, cup], axis=0)
    ok = _all_last(np.isfinite(tris).reshape(len(tris), -1))
    return tris[ok], coords[ok]


# --------------------------------------------------------------------------------------------
# broad phase: boxes joined through a uniform spatial hash

_HASH = np.array([73856093, 19349663, 83492791, 2654435761, 97531], dtype=np.int64)
_BRUTE = 40_000  # box pairs tested directly below this many


def _all_last(x: np.ndarray) -> np.ndarray:
    """np.all(x, axis=-1) for a short last axis (numpy's reduce over a tiny axis is slow)."""
    out = x[..., 0].copy()
    for d in range(1, x.shape[-1]):
        out &= x[..., d]
    return out


def _overlap(lo1, hi1, lo2, hi2):
    """Boxes overlap (broadcast). (..., k) -> (...)"""
    out = (lo1[..., 0] <= hi2[..., 0]) & (lo2[..., 0] <= hi1[..., 0])
    for d in range(1, lo1.shape[-1]):
        out &= (lo1[..., d] <= hi2[..., d]) & (lo2[..., d] <= hi1[..., d])
    return out


def _simplex_boxes(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned boxes of simplices/segments. T: (N, v, k) -> lo (N, k), hi (N, k)"""
    lo, hi = T[:, 0].copy(), T[:, 0].copy()
    for v in range(1, T.shape[1]):
        np.minimum(lo, T[:, v], out=lo)
        np.maximum(hi, T[:, v], out=hi)
    return lo, hi


def _brute_pairs(lo1, hi1, lo2, hi2):
    """All overlapping pairs by direct test, in chunks. -> (i1, i2)"""
    out1, out2 = [], []
    chunk = max(1, 2_000_000 // max(len(lo2), 1))
    for s in range(0, len(lo1), chunk):
        ok = _overlap(lo1[s : s + chunk, None], hi1[s : s + chunk, None], lo2[None], hi2[None])
        i, j = np.nonzero(ok)
        out1.append(i + s)
        out2.append(j)
    return np.concatenate(out1).astype(np.int64), np.concatenate(out2).astype(np.int64)


def _hash_cells(lo: np.ndarray, hi: np.ndarray, origin: np.ndarray, h: float):
    """The spatial-hash cells (side h from ``origin``) of boxes lo, hi (N, k) covering at most 3
    cells per axis. returns (box index (E,), cell hash code (E,)) one entry per box and cell,
    and the indices of the larger boxes."""
    k = lo.shape[1]
    off = np.array(np.meshgrid(*([np.arange(3)] * k), indexing="ij")).reshape(k, -1).T  # (3^k, k)
    hk = _HASH[np.arange(k) % len(_HASH)]
    a = np.floor((lo - origin) / h).astype(np.int64)
    size = np.floor((hi - origin) / h).astype(np.int64) - a + 1
    fits = _all_last(size <= 3)
    small = np.flatnonzero(fits)
    use = _all_last(off[None] < size[small, None, :])  # (S, 3^k)
    r, o = np.nonzero(use)
    cc = (a[small[r]] + off[o]) * hk
    code = cc[:, 0].copy()
    for d in range(1, k):
        code ^= cc[:, d]
    return small[r], code, np.flatnonzero(~fits)


def _shared_cell_pairs(idx1: np.ndarray, code1: np.ndarray, idx2: np.ndarray, code2: np.ndarray):
    """Every pair (idx1[a], idx2[b]) of entries with the same cell code (a sort-merge join).
    returns (p1 (P,), p2 (P,))."""
    o1 = np.argsort(code1, kind="stable")
    o2 = np.argsort(code2, kind="stable")
    code1, idx1 = code1[o1], idx1[o1]
    code2s, idx2s = code2[o2], idx2[o2]
    left = np.searchsorted(code2s, code1, "left")
    cnt = np.searchsorted(code2s, code1, "right") - left
    p1 = np.repeat(idx1, cnt)
    starts = np.repeat(left - (np.cumsum(cnt) - cnt), cnt)
    return p1, idx2s[np.arange(p1.size) + starts]


def _box_pairs(
    lo1: np.ndarray, hi1: np.ndarray, lo2: np.ndarray, hi2: np.ndarray, depth: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i1, i2) of overlapping axis-aligned boxes. lo/hi: (N, k) -> (M,), (M,).

    Uniform spatial hash: the cell is the larger of the two sets' median box extents; a box covering
    at most 3 cells per axis is entered in every cell it covers, the pairs sharing a cell are
    candidates; larger boxes are handled by a recursive call (coarser cells), and tiny
    problems by direct testing. Candidates are deduplicated and tested exactly.
    """
    n1, n2 = len(lo1), len(lo2)
    if n1 == 0 or n2 == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if n1 * n2 <= _BRUTE or depth > 6:
        return _brute_pairs(lo1, hi1, lo2, hi2)
    h = max(float(np.median((hi1 - lo1).max(axis=1))), float(np.median((hi2 - lo2).max(axis=1))))
    if not h > 0:
        h = float(max((hi1 - lo1).max(), (hi2 - lo2).max(), 1e-300))
    origin = np.minimum(lo1.min(axis=0), lo2.min(axis=0))
    idx1, code1, big1 = _hash_cells(lo1, hi1, origin, h)
    idx2, code2, big2 = _hash_cells(lo2, hi2, origin, h)
    p1, p2 = _shared_cell_pairs(idx1, code1, idx2, code2)
    parts1, parts2 = [p1], [p2]
    if big1.size:
        q1, q2 = _box_pairs(lo1[big1], hi1[big1], lo2, hi2, depth + 1)
        parts1.append(big1[q1])
        parts2.append(q2)
    if big2.size:
        small1 = np.setdiff1d(np.arange(n1), big1)
        q1, q2 = _box_pairs(lo1[small1], hi1[small1], lo2[big2], hi2[big2], depth + 1)
        parts1.append(small1[q1])
        parts2.append(big2[q2])
    p1 = np.concatenate(parts1)
    p2 = np.concatenate(parts2)
    ok = _overlap(lo1[p1], hi1[p1], lo2[p2], hi2[p2])  # the exact test first: fewer keys to sort
    key = np.unique(p1[ok] * n2 + p2[ok])
    return key // n2, key % n2


# --------------------------------------------------------------------------------------------
# narrow phase


def _segment_triangle(p0: np.ndarray, p1: np.ndarray, tri: np.ndarray, eps: float = _BARY_EPS):
    """Möller–Trumbore cut of segments with triangles (batched, inclusive within eps).

    p0, p1: (M, 3); tri: (M, 3, 3) -> hit (M,) bool, t (M,) segment parameter, point (M, 3)
    """
    v0 = tri[:, 0]
    e1 = tri[:, 1] - v0
    e2 = tri[:, 2] - v0
    d = p1 - p0
    h = np.cross(d, e2)
    a = np.einsum("ij,ij->i", e1, h)
    scale = np.linalg.norm(d, axis=1) * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    good = np.abs(a) > 1e-13 * np.maximum(scale, 1e-300)
    f = np.divide(1.0, a, out=np.zeros_like(a), where=good)
    s = p0 - v0
    u = f * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    v = f * np.einsum("ij,ij->i", d, q)
    t = f * np.einsum("ij,ij->i", e2, q)
    hit = good & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (t >= -eps) & (t <= 1 + eps)
    return hit, t, p0 + t[:, None] * d


def _triangle_pair_segments(A: np.ndarray, B: np.ndarray):
    """Intersection segments of triangle pairs. A, B: (M, 3, 3) -> ok (M,), seg (M, 2, 3).

    The ends of the segment A∩B are where edges of A cross B or edges of B cross A; all six
    edge-triangle cuts are made and the two hits farthest apart kept (coplanar pairs, a
    measure-zero case, are reported as not intersecting).
    """
    M = len(A)
    e_from = np.concatenate([A, B], axis=1)  # (M, 6, 3)
    e_to = np.concatenate([A[:, [1, 2, 0]], B[:, [1, 2, 0]]], axis=1)
    other = np.concatenate([np.repeat(B[:, None], 3, 1), np.repeat(A[:, None], 3, 1)], axis=1)  # (M, 6, 3, 3)
    hit, _, pts = _segment_triangle(e_from.reshape(-1, 3), e_to.reshape(-1, 3), other.reshape(-1, 3, 3))
    hit = hit.reshape(M, 6)
    pts = pts.reshape(M, 6, 3)
    D = np.linalg.norm(pts[:, :, None] - pts[:, None, :], axis=-1)
    both = hit[:, :, None] & hit[:, None, :]
    D = np.where(both, D, -1.0)
    flat = D.reshape(M, 36).argmax(axis=1)
    ia, ib = flat // 6, flat % 6
    ok = hit.any(axis=1)
    r = np.arange(M)
    seg = np.stack([pts[r, ia], pts[r, ib]], axis=1)
    return ok, seg


def _barycentric(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of points projected on their triangles' planes.

    points: (M, k); tri: (M, 3, k) -> (M, 3)
    """
    v0 = tri[:, 0]
    e1 = tri[:, 1] - v0
    e2 = tri[:, 2] - v0
    w = points - v0
    d11 = np.einsum("ij,ij->i", e1, e1)
    d12 = np.einsum("ij,ij->i", e1, e2)
    d22 = np.einsum("ij,ij->i", e2, e2)
    dw1 = np.einsum("ij,ij->i", w, e1)
    dw2 = np.einsum("ij,ij->i", w, e2)
    den = d11 * d22 - d12 * d12
    den = np.where(den == 0, np.inf, den)
    b1 = (d22 * dw1 - d12 * dw2) / den
    b2 = (d11 * dw2 - d12 * dw1) / den
    return np.stack([1 - b1 - b2, b1, b2], axis=1)


def _merge_close(points: np.ndarray, tol: float) -> np.ndarray:
    """Indices of points kept after dropping any point within tol of an earlier one.

    By a k-d tree (O(P log P) memory and time): manifolds of a critical motion share whole
    curves, and a noiseless turntable triple gives tens of thousands of "intersection points"
    (23 000 in one 6-view scene, where a dense P x P distance matrix needed 12 GiB)."""
    if len(points) <= 1:
        return np.arange(len(points))
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(tol, output_type="ndarray")  # rows (i, j), i < j
    drop = np.zeros(len(points), bool)
    drop[pairs[:, 1]] = True
    return np.flatnonzero(~drop)


def mutual_intersections(
    grid1: np.ndarray,
    grid2: np.ndarray,
    grid3: np.ndarray,
    wrap: tuple[bool, bool] = (False, False),
    merge_tol: float | None = None,
) -> SurfitResult:
    """All mutual intersection points of three piecewise-linear surfaces (seed §5.1, Alg. E step 3).

    grid1, grid2, grid3: (n1, n2, 3) lattice points (grids may differ in size; NaN = hole);
    wrap: per grid axis, whether that axis is periodic (applied to all three grids);
    merge_tol: points closer than this are one point (default 1e-9 × the extent of the data).
    returns :class:`SurfitResult` (possibly empty): points (P, 3), grid_coords (P, 3, 2),
    triangles (P, 3).
    """
    T1, C1 = grid_triangles(grid1, wrap)
    T2, C2 = grid_triangles(grid2, wrap)
    T3, C3 = grid_triangles(grid3, wrap)
    empty = SurfitResult(np.zeros((0, 3)), np.zeros((0, 3, 2)), np.zeros((0, 3), np.int64))
    if min(len(T1), len(T2), len(T3)) == 0:
        return empty
    if T1.shape[-1] != 3:
        raise ValueError("SURFIT intersects 2-manifolds in R^3: grids must be (n1, n2, 3)")
    # stage 1: triangle pairs of surfaces 1 and 2 with their intersection segments
    B1, B2, B3 = _simplex_boxes(T1), _simplex_boxes(T2), _simplex_boxes(T3)
    a, b = _box_pairs(*B1, *B2)
    if a.size == 0:
        return empty
    ok, seg = _triangle_pair_segments(T1[a], T2[b])
    a, b, seg = a[ok], b[ok], seg[ok]
    if a.size == 0:
        return empty
    # stage 2: the segments against surface 3
    s, c = _box_pairs(*_simplex_boxes(seg), *B3)
    if s.size == 0:
        return empty
    hit, _, pts = _segment_triangle(seg[s, 0], seg[s, 1], T3[c])
    s, c, pts = s[hit], c[hit], pts[hit]
    if len(pts) == 0:
        return empty
    ia, ib = a[s], b[s]
    bary = [_barycentric(pts, T[i]) for T, i in ((T1, ia), (T2, ib), (T3, c))]
    inside = np.all([_all_last(bb >= -1e-6) for bb in bary], axis=0)
    pts, ia, ib, c = pts[inside], ia[inside], ib[inside], c[inside]
    bary = [bb[inside] for bb in bary]
    coords = np.stack(
        [np.einsum("mv,mvd->md", bb, C[i]) for bb, C, i in zip(bary, (C1, C2, C3), (ia, ib, c))], axis=1
    )
    if merge_tol is None:
        span = max(float((B[1].max(axis=0) - B[0].min(axis=0)).max()) for B in (B1, B2, B3))
        merge_tol = 1e-9 * max(span, 1e-300)
    keep = _merge_close(pts, merge_tol)
    return SurfitResult(pts[keep], coords[keep], np.stack([ia, ib, c], axis=1)[keep])


# --------------------------------------------------------------------------------------------
# distances, scores, RANSAC


def _point_segment_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """p: (P, 1, 3); a, b: (1, T, 3) -> (P, T)"""
    ab = b - a
    t = np.einsum("ptk,ptk->pt", p - a, np.broadcast_to(ab, (p.shape[0],) + ab.shape[1:]))
    den = np.einsum("tk,tk->t", ab[0], ab[0])
    t = np.clip(t / np.where(den > 0, den, 1.0)[None], 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def distance_to_grid(points: np.ndarray, grid: np.ndarray, wrap: tuple[bool, bool] = (False, False)) -> np.ndarray:
    """Unsigned distance from each point to the piecewise-linear surface of a grid.

    points: (P, 3); grid: (n1, n2, 3) -> (P,) (inf if the grid has no finite triangle).
    Exact point-triangle distance to every triangle (interior projection or nearest edge),
    minimised over triangles; processed in chunks of points.
    """
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    T, _ = grid_triangles(grid, wrap)
    out = np.full(len(pts), np.inf)
    if len(T) == 0 or len(pts) == 0:
        return out
    v0, v1, v2 = T[:, 0], T[:, 1], T[:, 2]
    n = np.cross(v1 - v0, v2 - v0)
    nn = np.linalg.norm(n, axis=1)
    n = n / np.where(nn > 0, nn, 1.0)[:, None]
    chunk = max(1, 2_000_000 // len(T))
    for s in range(0, len(pts), chunk):
        p = pts[s : s + chunk, None, :]  # (P, 1, 3)
        h = np.einsum("ptk,tk->pt", p - v0[None], n)
        proj = p - h[..., None] * n[None]
        bary = _barycentric(proj.reshape(-1, 3), np.broadcast_to(T[None], (p.shape[0],) + T.shape).reshape(-1, 3, 3))
        inside = np.all(bary.reshape(p.shape[0], len(T), 3) >= 0, axis=-1) & (nn[None] > 0)
        de = np.minimum(
            np.minimum(_point_segment_dist(p, v0[None], v1[None]), _point_segment_dist(p, v1[None], v2[None])),
            _point_segment_dist(p, v2[None], v0[None]),
        )
        d = np.where(inside, np.abs(h), de)
        out[s : s + chunk] = d.min(axis=1)
    return out


def sum_distance_score(grids: Sequence[np.ndarray], wrap: tuple[bool, bool] = (False, False)) -> Callable:
    """A default goodness for :func:`surfit_ransac`: point (3,) -> sum of its distances to all grids.

    (The three grids that produced the point contribute ~0, so this is the sum of distances to
    the other surfaces, Alg. E step 4.) Lower is better.
    """
    gs = [np.asarray(g, dtype=float) for g in grids]

    def score(point: np.ndarray) -> float:
        p = np.asarray(point, dtype=float).reshape(1, 3)
        return float(sum(distance_to_grid(p, g, wrap)[0] for g in gs))

    return score


def _triple_task(shared, t) -> SurfitResult:
    """The mutual intersections of one triple ``t`` of ``shared = (grids, wrap)`` (a task)."""
    grids, wrap = shared
    return mutual_intersections(grids[t[0]], grids[t[1]], grids[t[2]], wrap)


def combination_of_rank(n: int, k: int, r: int) -> tuple[int, ...]:
    """The ``r``-th (from 0) k-subset of range(n) in lexicographic order, the order of
    ``itertools.combinations(range(n), k)``, without listing the others (the combinatorial number
    system: C(n - 1 - x, k - 1) subsets start with x after the smaller first elements; Knuth,
    TAOCP 7.2.1.3). 0 <= r < C(n, k). O(n k) integer arithmetic, no memory."""
    out, x = [], 0
    for left in range(k, 0, -1):
        while math.comb(n - 1 - x, left - 1) <= r:
            r -= math.comb(n - 1 - x, left - 1)
            x += 1
        out.append(x)
        x += 1
    return tuple(out)


def draw_triples(n: int, n_iters: int | None, max_all_triples: int, rng: np.random.Generator) -> list:
    """The triples of manifolds [(i, j, k), ...] :func:`surfit_ransac` tries: all C(n, 3) in order
    when ``n_iters`` (None: all if at most ``max_all_triples``, else 20) is not below C(n, 3), else
    ``n_iters`` distinct ones drawn by ``rng.choice(C(n, 3), n_iters, replace=False)``, each index
    turned into its triple by :func:`combination_of_rank`: the list of all triples is never built
    (C(790, 3) = 8.2e7 tuples were 5.9 GB at 158 views), the same draw and triples as from it."""
    n_all = math.comb(n, 3)
    if n_iters is None:
        n_iters = n_all if n_all <= max_all_triples else 20
    if n_iters < n_all:
        pick = rng.choice(n_all, size=n_iters, replace=False)
        return [combination_of_rank(n, 3, int(i)) for i in pick]
    return list(itertools.combinations(range(n), 3))


#: the most triples :func:`shuffled_triples` orders by a permutation of all their indices (8 MB of
#: int64); beyond, distinct ones are sampled (Floyd's algorithm) in memory of the draws alone
PERMUTED_TRIPLES_MAX = 2**20


def shuffled_triples(n: int, n_draws: int, rng: np.random.Generator) -> list[tuple[int, int, int]]:
    """``n_draws`` triples of range(n) [(i, j, k), ...] in random order, each of the C(n, 3) drawn
    once before any is drawn again (the RANSAC over triples of manifolds of the MCMC calibrators,
    seed §5.3 and §8.5: a stochastic search per triple, rerun on the same triples only when more are
    asked than exist): the first ``n_draws`` of random permutations of the C(n, 3) indices,
    repeated, while C(n, 3) <= ``PERMUTED_TRIPLES_MAX`` or n_draws >= C(n, 3) (the draw these
    calibrators always made); else ``rng.choice(C(n, 3), n_draws, replace=False)``, whose memory is
    the draws' alone. Each index is its triple in lexicographic order (``itertools.combinations``):
    by :func:`combination_of_rank` while fewer are drawn than exist, so the list of all C(n, 3) is
    never built for a few draws (C(12 720, 3) = 3.4e11 for the Kruppa manifolds of every pair of
    160 views); from the listed triples once the draws outnumber them (the list is then no larger
    than the draws, and O(1) a triple). Empty when n < 3 or n_draws < 1."""
    n_all = math.comb(n, 3)
    if n_all == 0 or n_draws < 1:
        return []
    if n_draws < n_all and n_all > PERMUTED_TRIPLES_MAX:
        pick = rng.choice(n_all, size=n_draws, replace=False)
    else:
        pick = np.concatenate([rng.permutation(n_all) for _ in range(-(-n_draws // n_all))])[:n_draws]
    if n_draws >= n_all:
        listed = list(itertools.combinations(range(n), 3))
        return [listed[r] for r in pick]
    return [combination_of_rank(n, 3, int(r)) for r in pick]


def surfit_ransac(
    grids: Sequence[np.ndarray],
    score: Callable[[np.ndarray], float] | None,
    rng: np.random.Generator,
    n_iters: int | None = None,
    wrap: tuple[bool, bool] = (False, False),
    max_all_triples: int = 20,
    mapper: Callable | None = None,
) -> SurfitCandidates:
    """RANSAC over triples of manifolds, every mutual intersection point scored (seed Fig. 7, Alg. E).

    grids: list of >= 3 (n1, n2, 3) grids; score: point (3,) -> float, lower is better
    (None: :func:`sum_distance_score` over all grids); rng: the Generator drawing triples;
    n_iters: number of random triples (None: all C(n,3) triples if there are at most
    ``max_all_triples`` of them, otherwise 20); a triple is never drawn twice.
    returns :class:`SurfitCandidates` with all points of all triples tried, sorted by score
    (empty if no triple intersects; the caller decides whether that is a failure).
    mapper: optional ``mapper(fn, items, shared=, stage=)`` returning ``[fn(shared, item) ...]`` in
    item order (e.g. a pool or a dask cluster: :mod:`pipeline.parallel`); the triples' intersections
    are then computed as tasks, with the same result (the triples are drawn before, here).
    """
    n = len(grids)
    if n < 3:
        raise CalibrationError(f"need at least 3 manifolds to intersect, got {n}; use more image pairs")
    if score is None:
        score = sum_distance_score(grids, wrap)
    triples = draw_triples(n, n_iters, max_all_triples, rng)
    pts, scs, tri, gcs = [], [], [], []
    if mapper is None:
        found = [_triple_task((grids, wrap), t) for t in triples]
    else:
        found = mapper(_triple_task, triples, shared=(list(grids), wrap), stage="surfit")
    for t, res in zip(triples, found):
        for p, gc in zip(res.points, res.grid_coords):
            pts.append(p)
            scs.append(float(score(p)))
            tri.append(t)
            gcs.append(gc)
    if not pts:
        return SurfitCandidates(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3), np.int64), np.zeros((0, 3, 2)))
    scs = np.asarray(scs)
    order = np.argsort(scs, kind="stable")
    return SurfitCandidates(np.asarray(pts)[order], scs[order], np.asarray(tri)[order], np.asarray(gcs)[order])


# --------------------------------------------------------------------------------------------
# refinement in parameter space


def grid_coords_to_params(
    coords: np.ndarray, shape: Sequence[int], wrap: Sequence[bool] | None = None
) -> np.ndarray:
    """Fractional lattice coordinates -> manifold parameters in [0, 1].

    coords: (..., d); shape: the grid's lattice shape (n1, ..., nd). A non-wrapped axis is
    assumed sampled at i/(n-1) (the seed's ``grid[i] = f(i/m)``, i = 0..m); a wrapped axis at
    i/n (period 1). -> (..., d)
    """
    coords = np.asarray(coords, dtype=float)
    shape = np.asarray(shape, dtype=float)
    wrap = np.zeros(len(shape), bool) if wrap is None else np.asarray(wrap, bool)
    div = np.where(wrap, shape, shape - 1)
    out = coords / div
    return np.where(wrap, np.mod(out, 1.0), out)


def refine_intersection(
    manifolds: Sequence[Callable[[np.ndarray], np.ndarray]],
    params0: np.ndarray,
    step: float = 1e-7,
    max_nfev: int = 100,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Refine a mutual intersection in parameter space (Gauss–Newton on f_a(u_a) = f_b(u_b)).

    manifolds: three vectorised callables f(params (N, d)) -> (N, k); params0: (3, d) start
    (e.g. from :func:`grid_coords_to_params`). Minimises the pairwise differences
    ``f1(u1)-f2(u2), f1(u1)-f3(u3), f2(u2)-f3(u3)`` over u in [0, 1]^d (scipy least_squares,
    forward-difference Jacobian evaluated in one batched call per manifold).
    returns point (k,) (mean of the three), params (3, d), rms of the pairwise differences.
    """
    from scipy.optimize import least_squares

    p0 = np.asarray(params0, dtype=float)
    m, d = p0.shape
    eye = np.eye(d) * step

    def evals(x):
        u = x.reshape(m, d)
        vals, jacs = [], []
        for i, f in enumerate(manifolds):
            ui = u[i]
            sign = np.where(ui + step > 1.0, -1.0, 1.0)
            batch = np.vstack([ui[None], ui[None] + eye * sign[None, :]])
            y = np.asarray(f(batch), dtype=float)
            vals.append(y[0])
            jacs.append(((y[1:] - y[0]) / (step * sign)[:, None]).T)  # (k, d)
        return vals, jacs

    pairs = [(i, j) for i in range(m) for j in range(i + 1, m)]

    def fun(x):
        vals, _ = evals(x)
        return np.concatenate([vals[i] - vals[j] for i, j in pairs])

    def jac(x):
        _, jacs = evals(x)
        k = jacs[0].shape[0]
        J = np.zeros((len(pairs) * k, m * d))
        for r, (i, j) in enumerate(pairs):
            J[r * k : (r + 1) * k, i * d : (i + 1) * d] = jacs[i]
            J[r * k : (r + 1) * k, j * d : (j + 1) * d] = -jacs[j]
        return J

    res = least_squares(fun, np.clip(p0.ravel(), 0, 1), jac=jac, bounds=(0.0, 1.0), xtol=1e-15, ftol=1e-15,
                        gtol=1e-15, max_nfev=max_nfev)
    u = res.x.reshape(m, d)
    vals, _ = evals(res.x)
    point = np.mean(vals, axis=0)
    return point, u, float(np.sqrt(np.mean(res.fun**2)))
