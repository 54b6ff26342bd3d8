"""MCMC (Metropolis) search for the mutual intersection of three gridded manifolds (seed §5.3, Fig. 9).

A state holds one position per manifold: a lattice position (p, q) and a sub-lattice position
(x, y) with x, y in [0, m-1] (Fig. 9; (p, q, r, x, y, z) for 3-manifolds, the Kruppa case).
(p, q) is the lower corner of a lattice square, so p runs over 0..n1-2 for an n1-point axis
(0..n1-1 on a wrapped axis, whose last square joins the first); moves are modulo that count.
The sub-lattice position ``s = (x + 1/2) / m`` selects a point of one of the simplices of the
lattice square/cube:

- 2-manifolds in R^3: the seed's two triangles, ``{g[p,q], g[p+1,q], g[p,q+1]}`` when
  ``s_x + s_y <= 1`` and ``{g[p+1,q+1], g[p+1,q], g[p,q+1]}`` otherwise (Fig. 9);
- 3-manifolds in R^5: the cube split into 6 tetrahedra by the order of (s_x, s_y, s_z)
  (Freudenthal/Kuhn split: the tetrahedron ``g[c], g[c+e_a], g[c+e_a+e_b], g[c+1]`` for
  s_a >= s_b >= s_c), so the position is exact piecewise-linear interpolation.

Likelihood ``like(s) = 1 / (d12 + d13 + d23 + eps)^mu``. Metropolis moves (seed pseudocode):
a random manifold i, with probability ``p_coarse`` (seed: 0.5) a coarse move (lattice
coordinate ±1 along one random axis, modulo the lattice size), else a fine move (sub-lattice
coordinate ±1 modulo m); with probability ``p_jump`` the position of manifold i is instead
redrawn uniformly (the seed's occasional random state, applied to one manifold so that it
can be accepted; it keeps the chain's state space connected).

Departures from the seed, measured: (1) the finish walks up to ``n_walk`` simplices from a best
state towards the least-squares point of its three simplices before giving up (``n_walk=0`` is
the seed's plain test; with it the 200 x 500 layout found the point in 0 of 10 seeds, on planes
and on spheres, because no chain ends in exactly the right three triangles); (2) for 3-manifolds the best of several near-meeting finishes is kept. Note also
that the stationary density 1/D^mu only concentrates at the intersection when mu exceeds the
state's parameter dimension (3d = 6 or 9): with the seed's mu = 1 the chains wander and the
walk does the finishing; mu = 11 works well in the Kruppa case.

Vectorisation: a Python loop cannot do 100 000 Metropolis iterations in 50 ms, so
``n_chains`` independent chains run side by side as numpy arrays, each for ``n_steps``
steps. **One iteration = one proposal in one chain**; the total is ``n_chains * n_steps``
(default 200 × 500 = 100 000, the seed's count). The best state of every chain is kept; at the
end the best states (lowest mutual distance first) are finished by the exact mutual point of
their three simplices (:func:`simplex_mutual_point`); if none of the best ``n_check`` has one,
the search restarts with new random chains (seed: "restart with a new random state").

Speed (2-manifolds, the calibrator's case; :func:`_chains_2d`): at each step all chains propose
a move of the *same* randomly drawn manifold i. Each chain's own sequence of proposals still has
exactly the law above (manifold uniform per step, move type, axis, sign and jump drawn per chain),
only the draws of i are shared between chains; manifold i's state in every chain is then one
contiguous row, so a step is about 20 numpy calls on rows of n_chains values with no scatter:
a state is two flat indices per manifold (lattice square, sub-lattice point), a proposal is one
lookup in a neighbour table, its point one lookup in a table of every triangle (B + a E1 + b E2)
and each chain keeps its three pairwise distances, so a proposal needs two new ones. Starting
states are drawn directly from the finite triangles (:func:`_starts_2d`, the law of drawing
uniform states and redrawing those on holes, without the redraw loop that cost up to 40 ms on
the calibrator's holey grids), and the best states' finishing walks run side by side
(:func:`_finish_first`, the first success in order, as one after the other). 100 000 iterations
(200 × 500, ``mu=8``) take about 40 ms CPU on one core instead of 110 ms, finish included
(``python -m pipeline.experiments.intersect_bench --quick``). 3-manifolds (Kruppa) run the general loop
:func:`_chains_general` (each chain draws its own manifold; positions by
:meth:`_Lattice.position`) and the sequential finish, unchanged (bit-identical results).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from sfmcal.errors import CalibrationError

__all__ = ["MCMCResult", "mcmc_intersect", "simplex_mutual_point"]


@dataclass
class MCMCResult:
    """Outcome of :func:`mcmc_intersect`.

    point: (k,) the mutual intersection point; grid_coords: (3, d) its fractional lattice
    coordinates on each grid; residual: rms of the pairwise distances between the three
    simplex points (0 for an exact triangle intersection); best_distance: d12+d13+d23 of the
    best MCMC state used; n_iterations: total Metropolis proposals (chains × steps × runs);
    n_restarts: how many times the chains were restarted.
    """

    point: np.ndarray
    grid_coords: np.ndarray
    residual: float
    best_distance: float
    n_iterations: int
    n_restarts: int


def simplex_mutual_point(simplices: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The point minimising the mutual distances of three simplices' affine hulls.

    simplices: (3, d+1, k) vertices (triangles in R^3: d=2, k=3; tetrahedra in R^5: d=3, k=5).
    Solves min sum_{i<j} ||X_i - X_j||^2 with X_i = V_i0 + E_i w_i over affine coordinates w_i
    (linear least squares). For three triangles in R^3 whose planes meet in one point this is
    that point exactly.
    returns point (k,) = mean of the X_i, barycentric coordinates (3, d+1), rms pairwise
    distance (float). The caller checks the barycentrics to see whether the point lies inside
    all three simplices.
    """
    S = np.asarray(simplices, dtype=float)
    n, v, k = S.shape
    d = v - 1
    V0 = S[:, 0]
    E = np.transpose(S[:, 1:] - V0[:, None], (0, 2, 1))  # (3, k, d)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    A = np.zeros((len(pairs) * k, n * d))
    b = np.zeros(len(pairs) * k)
    for r, (i, j) in enumerate(pairs):
        A[r * k : (r + 1) * k, i * d : (i + 1) * d] = E[i]
        A[r * k : (r + 1) * k, j * d : (j + 1) * d] = -E[j]
        b[r * k : (r + 1) * k] = V0[j] - V0[i]
    w, *_ = np.linalg.lstsq(A, b, rcond=None)
    w = w.reshape(n, d)
    X = V0 + np.einsum("nkd,nd->nk", E, w)
    bary = np.concatenate([1 - w.sum(axis=1, keepdims=True), w], axis=1)
    rms = float(np.sqrt(np.mean([np.sum((X[i] - X[j]) ** 2) for i, j in pairs])))
    return X.mean(axis=0), bary, rms


class _Lattice:
    """The stacked, NaN-padded grids of the manifolds with simplex lookup (internal)."""

    def __init__(self, grids: Sequence[np.ndarray], wrap: Sequence[bool] | None):
        gs = [np.asarray(g, dtype=float) for g in grids]
        d = gs[0].ndim - 1
        if any(g.ndim != d + 1 for g in gs):
            raise ValueError("all grids must have the same number of lattice axes")
        if d not in (2, 3):
            raise ValueError(f"MCMC supports 2- and 3-manifolds (grids (n1,n2,k) or (n1,n2,n3,k)), got d={d}")
        wrap = np.zeros(d, bool) if wrap is None else np.asarray(wrap, bool)
        padded, squares = [], []
        for g in gs:
            for ax in range(d):
                if wrap[ax]:
                    g = np.concatenate([g, np.take(g, [0], axis=ax)], axis=ax)
            padded.append(g)
            squares.append([g.shape[ax] - 1 for ax in range(d)])
        self.d, self.k = d, gs[0].shape[-1]
        shape = np.max([g.shape[:-1] for g in padded], axis=0)
        G = np.full((len(gs),) + tuple(shape) + (self.k,), np.nan)
        for i, g in enumerate(padded):
            G[(i,) + tuple(slice(0, s) for s in g.shape[:-1])] = g
        self.shape = shape
        self.G = G.reshape(-1, self.k)
        self.squares = np.asarray(squares, dtype=np.int64)  # (M, d)
        if np.any(self.squares < 1):
            raise ValueError("every grid needs at least 2 lattice points along each axis")
        self.strides = np.array([int(np.prod(shape[a + 1 :])) for a in range(d)], dtype=np.int64)
        self.block = int(np.prod(shape))

    def simplex(self, sub: np.ndarray):
        """Vertex lattice offsets (C, d+1, d) and weights (C, d+1) for sub-lattice s in [0,1)^d."""
        C, d = sub.shape
        if d == 2:
            s, t = sub[:, 0], sub[:, 1]
            up = s + t > 1
            off = np.empty((C, 3, 2), np.int64)
            off[:, 1] = (1, 0)
            off[:, 2] = (0, 1)
            off[:, 0] = 0
            off[up, 0] = (1, 1)
            w = np.where(up[:, None], np.stack([s + t - 1, 1 - t, 1 - s], 1), np.stack([1 - s - t, s, t], 1))
            return off, w
        order = np.argsort(-sub, axis=1, kind="stable")
        c = np.take_along_axis(sub, order, axis=1)
        off = np.zeros((C, d + 1, d), np.int64)
        r = np.arange(C)
        for v in range(1, d + 1):
            off[:, v] = off[:, v - 1]
            off[r, v, order[:, v - 1]] = 1
        w = np.empty((C, d + 1))
        w[:, 0] = 1 - c[:, 0]
        for v in range(1, d):
            w[:, v] = c[:, v - 1] - c[:, v]
        w[:, d] = c[:, d - 1]
        return off, w

    def vertices(self, man: np.ndarray, lat: np.ndarray, off: np.ndarray) -> np.ndarray:
        """Vertex positions (C, d+1, k) of the simplices. man (C,), lat (C, d), off (C, d+1, d)."""
        idx = (lat[:, None, :] + off) @ self.strides + (man * self.block)[:, None]
        return self.G[idx]

    def position(self, man, lat, sub_int, m):
        """Point (C, k) of the state (NaN if its simplex touches a hole)."""
        off, w = self.simplex((sub_int + 0.5) / m)
        V = self.vertices(man, lat, off)
        return np.einsum("cv,cvk->ck", w, V)

    def random_state(self, rng, man, m):
        lat = np.floor(rng.random((len(man), self.d)) * self.squares[man]).astype(np.int64)
        sub = rng.integers(0, m, size=(len(man), self.d))
        return lat, sub


def _finish(L: _Lattice, lat: np.ndarray, sub: np.ndarray, m: int, n_walk: int, bary_tol: float, dist_tol: float):
    """Mutual point of the three simplices of a state, walking towards it if it lies outside.

    lat, sub: (3, d). The least-squares point of the simplices' affine hulls has (extrapolated)
    lattice coordinates on each grid; if it lies outside a simplex, the state moves to the
    simplex containing those coordinates and tries again, at most n_walk times (n_walk=0: the
    seed's single test). -> (point (k,), coords (3, d), rms) or None.
    """
    lat, sub = lat.copy(), sub.copy()
    man = np.arange(3)
    for _ in range(n_walk + 1):
        off, _ = L.simplex((sub + 0.5) / m)
        V = L.vertices(man, lat, off)
        if not np.all(np.isfinite(V)):
            return None
        point, bary, rms = simplex_mutual_point(V)
        coords = lat + np.einsum("nv,nvd->nd", bary, off.astype(float))
        if np.all(bary >= -bary_tol) and rms <= dist_tol:
            return point, coords, rms
        if not np.all(np.isfinite(coords)):
            return None
        sq = L.squares[man]
        coords = np.clip(coords, 0.0, sq - 1e-9)
        new_lat = np.minimum(np.floor(coords).astype(np.int64), sq - 1)
        new_sub = np.clip(np.floor((coords - new_lat) * m).astype(np.int64), 0, m - 1)
        if np.array_equal(new_lat, lat) and np.array_equal(new_sub, sub):
            return None
        lat, sub = new_lat, new_sub
    return None


def _mutual_points(S: np.ndarray):
    """:func:`simplex_mutual_point` for a batch: S (B, 3, d+1, k) -> points (B, k), barycentric
    coordinates (B, 3, d+1), rms pairwise distances (B,). The least-squares problem is solved by
    the pseudo-inverse with lstsq's cut-off (eps * max(3k, 3d))."""
    B, n, v, k = S.shape
    d = v - 1
    V0 = S[:, :, 0]  # (B, 3, k)
    E = np.swapaxes(S[:, :, 1:] - V0[:, :, None], 2, 3)  # (B, 3, k, d)
    pairs = ((0, 1), (0, 2), (1, 2))
    A = np.zeros((B, 3 * k, 3 * d))
    b = np.empty((B, 3 * k))
    for r, (i, j) in enumerate(pairs):
        A[:, r * k : (r + 1) * k, i * d : (i + 1) * d] = E[:, i]
        A[:, r * k : (r + 1) * k, j * d : (j + 1) * d] = -E[:, j]
        b[:, r * k : (r + 1) * k] = V0[:, j] - V0[:, i]
    w = np.einsum("bij,bj->bi", np.linalg.pinv(A, rcond=np.finfo(float).eps * 3 * max(k, d)), b).reshape(B, n, d)
    X = V0 + np.einsum("bnkd,bnd->bnk", E, w)
    bary = np.concatenate([1 - w.sum(axis=2, keepdims=True), w], axis=2)
    rms = np.sqrt(np.mean([np.sum((X[:, i] - X[:, j]) ** 2, axis=1) for i, j in pairs], axis=0))
    return X.mean(axis=1), bary, rms


def _finish_first(L: _Lattice, lat: np.ndarray, sub: np.ndarray, m: int, n_walk: int, bary_tol: float,
                  dist_tol: float):
    """:func:`_finish` of B states side by side; the first state (in the given order) that succeeds.

    lat, sub: (B, 3, d). The walks are independent, so this is what finishing the states one
    after the other and stopping at the first success gives (up to the rounding of the batched
    least squares). -> (index into B, (point (k,), coords (3, d), rms)) or None.
    """
    lat, sub = lat.copy(), sub.copy()
    B, d = lat.shape[0], L.d
    man = np.tile(np.arange(3), B)
    sq = L.squares[man].reshape(B, 3, d)
    alive = np.ones(B, bool)  # still walking
    found = {}
    for _ in range(n_walk + 1):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        off, _ = L.simplex((sub[idx].reshape(-1, d) + 0.5) / m)
        V = L.vertices(man[: 3 * idx.size], lat[idx].reshape(-1, d), off).reshape(idx.size, 3, d + 1, L.k)
        off = off.reshape(idx.size, 3, d + 1, d)
        finite = np.all(np.isfinite(V), axis=(1, 2, 3))
        alive[idx[~finite]] = False
        idx, V, off = idx[finite], V[finite], off[finite]
        if idx.size == 0:
            break
        point, bary, rms = _mutual_points(V)
        coords = lat[idx] + np.einsum("bnv,bnvd->bnd", bary, off.astype(float))
        ok = np.all(bary >= -bary_tol, axis=(1, 2)) & (rms <= dist_tol)
        for r in np.flatnonzero(ok):
            found[int(idx[r])] = (point[r], coords[r], float(rms[r]))
        alive[idx[ok]] = False
        if found and not alive[: min(found)].any():
            break  # no state ahead of the first success is still walking
        # the others move to the simplices containing their least-squares point's coordinates
        walk = ~ok & np.all(np.isfinite(coords), axis=(1, 2))
        alive[idx[~ok & ~walk]] = False
        idx, coords = idx[walk], coords[walk]
        c = np.clip(coords, 0.0, sq[idx] - 1e-9)
        new_lat = np.minimum(np.floor(c).astype(np.int64), sq[idx] - 1)
        new_sub = np.clip(np.floor((c - new_lat) * m).astype(np.int64), 0, m - 1)
        same = np.all(new_lat == lat[idx], axis=(1, 2)) & np.all(new_sub == sub[idx], axis=(1, 2))
        alive[idx[same]] = False
        lat[idx], sub[idx] = new_lat, new_sub
    if not found:
        return None
    first = min(found)
    return first, found[first]


@functools.lru_cache(maxsize=8)
def _sub_tables(m: int):
    """Tables of the m x m sub-lattice positions (Fig. 9), flat index s = x m + y (cached per m).

    returns nbs (5 m^2,): at dir m^2 + s the neighbour of s in direction dir (0: x-1, 1: x+1,
    2: y-1, 3: y+1, modulo m; 4: s itself); ab (3, m^2): the coefficients (1, a, b) of the point
    B + a E1 + b E2 of the square's triangle (:func:`_triangle_table`); up (m^2,) int: 0 for the
    lower triangle (s_x + s_y <= 1), 1 for the upper one.
    """
    x, y = np.divmod(np.arange(m * m), m)
    nbs = np.concatenate([((x - 1) % m) * m + y, ((x + 1) % m) * m + y, x * m + (y - 1) % m, x * m + (y + 1) % m,
                          x * m + y])
    s, t = (x + 0.5) / m, (y + 0.5) / m
    up = s + t > 1
    ab = np.stack([np.ones(m * m), np.where(up, 1 - s, s), np.where(up, 1 - t, t)])
    for a in (nbs, ab, up):
        a.flags.writeable = False
    return nbs, ab, up.astype(np.int64)


def _triangle_table(L: _Lattice) -> np.ndarray:
    """Every triangle of every 2-manifold grid as (B, E1, E2): (3, k, 2 * n_sq).

    Column ``h * n_sq + (i * s1 + p) * s2 + q`` (s1 x s2 squares of the padded lattice, n_sq =
    3 s1 s2) is the lower (h = 0) or upper (h = 1) triangle of square (p, q) of grid i; a
    sub-lattice point with coefficients (1, a, b) of :func:`_sub_tables` is B + a E1 + b E2,
    i.e. weights (1 - s - t, s, t) on (g00, g10, g01) below the diagonal and (s + t - 1, 1 - t,
    1 - s) on (g11, g10, g01) above it, as in :meth:`_Lattice.simplex`. NaN where a hole is.
    """
    G = np.moveaxis(L.G.reshape((-1,) + tuple(L.shape) + (L.k,)), -1, 0)  # (k, 3, n1, n2)
    g00, g10, g01, g11 = G[:, :, :-1, :-1], G[:, :, 1:, :-1], G[:, :, :-1, 1:], G[:, :, 1:, 1:]
    T = np.empty((3, 2) + g00.shape)  # (B/E1/E2, half, k, 3, s1, s2)
    T[0, 0] = g00
    np.subtract(g10, g00, out=T[1, 0])
    np.subtract(g01, g00, out=T[2, 0])
    T[0, 1] = g11
    np.subtract(g01, g11, out=T[1, 1])
    np.subtract(g10, g11, out=T[2, 1])
    return np.ascontiguousarray(T.transpose(0, 2, 1, 3, 4, 5)).reshape(3, L.k, -1)


def _starts_2d(L: _Lattice, T: np.ndarray, rng: np.random.Generator, C: int, m: int):
    """C random starting states on three 2-manifold grids, uniform over the states whose point
    is finite (what drawing uniform states and redrawing those on a hole gives), drawn directly.

    T: :func:`_triangle_table`. returns lat (C, 3, 2), sub (C, 3, 2) int and their points
    X (C, 3, k). Raises CalibrationError when a grid has no finite triangle.
    """
    M = 3
    s1, s2 = int(L.shape[0]) - 1, int(L.shape[1]) - 1
    n_sq = M * s1 * s2
    _, ab, up = _sub_tables(m)
    in_half = np.argsort(up, kind="stable")  # the sub-lattice points of the lower, then the upper triangle
    count = np.bincount(up, minlength=2)
    first = np.array([0, count[0]])
    ok = np.all(np.isfinite(T), axis=(0, 1)).reshape(2, M, s1 * s2)
    # weight of (half, square): its number of sub-lattice points if the triangle is finite
    w = ok * count[:, None, None]
    lat = np.empty((C, M, 2), np.int64)
    sub = np.empty((C, M, 2), np.int64)
    X = np.empty((C, M, L.k))
    for i in range(M):
        cw = np.cumsum(w[:, i].ravel())
        if cw[-1] == 0:
            raise CalibrationError("could not place MCMC chains on the manifold grids (almost all NaN)")
        pick = np.searchsorted(cw, rng.random(C) * cw[-1], side="right")  # (C,) index h * s1 s2 + square
        h, sq = np.divmod(pick, s1 * s2)
        s = in_half.take(first[h] + np.floor(rng.random(C) * count[h]).astype(np.int64))  # uniform in the half
        lat[:, i] = np.stack(np.divmod(sq, s2), axis=1)
        sub[:, i] = np.stack(np.divmod(s, m), axis=1)
        X[:, i] = (T.take(h * n_sq + i * s1 * s2 + sq, axis=2) * ab.take(s, axis=1)[:, None]).sum(axis=0).T
    return lat, sub, X


def _neighbour_table_2d(L: _Lattice, m: int) -> np.ndarray:
    """The neighbour table of the 2-manifold chains' states: entries 0-4 n_sq of the squares of
    every grid (axis 0 -/+, axis 1 -/+, stay; moves modulo the grid's own square count), then
    those of the sub-lattice points (:func:`_sub_tables`). One lookup gives the proposed square
    and sub-lattice point. returns (5 n_sq + 5 m^2,) int."""
    M = 3
    s1, s2 = int(L.shape[0]) - 1, int(L.shape[1]) - 1
    n_sq = M * s1 * s2
    nbs, _, _ = _sub_tables(m)
    man, p, q = np.unravel_index(np.arange(n_sq), (M, s1, s2))
    n_p, n_q = L.squares[man, 0], L.squares[man, 1]
    base = man * s1 * s2
    nbl = np.concatenate([base + ((p - 1) % n_p) * s2 + q, base + ((p + 1) % n_p) * s2 + q,
                          base + p * s2 + (q - 1) % n_q, base + p * s2 + (q + 1) % n_q, base + p * s2 + q])
    return np.concatenate([nbl, nbs])


class _Moves2d(NamedTuple):
    """All random numbers of a 2-manifold run (seed Fig. 9's proposals and tests), drawn at once.

    I: (n_steps,) the manifold of each step; off: (n_steps, 2, C) added to (square, point) to
    index the neighbour table; jump: (n_steps, C) bool, to: (n_steps, 2, C) the uniform redraws
    and their states; any_jump: per step; U, E: (n_steps, C) the acceptance test
    ``D_T < D_S U + E``.
    """

    I: np.ndarray
    off: np.ndarray
    jump: np.ndarray
    to: np.ndarray
    any_jump: list
    U: np.ndarray
    E: np.ndarray


def _moves_2d(L: _Lattice, rng: np.random.Generator, C: int, n_steps: int, m: int, mu: float, eps: float,
              p_coarse: float, p_jump: float) -> _Moves2d:
    """Fig. 9's proposals for C chains and n_steps steps: per chain and step a move code 0-3
    (axis 0 -/+, axis 1 -/+) on the lattice (coarse, probability p_coarse) or, + 4, on the
    sub-lattice; jumps (probability p_jump each) at positions drawn by geometric gaps, to a
    uniform square of manifold I[t] and a uniform sub-lattice point; U = exp(e / mu), e ~ Exp(1)."""
    M, s1, s2 = 3, int(L.shape[0]) - 1, int(L.shape[1]) - 1
    n_sq, mm = M * s1 * s2, m * m
    I = rng.integers(0, M, size=n_steps)
    code = rng.integers(0, 4, size=(n_steps, C))
    code += (rng.random((n_steps, C), dtype=np.float32) >= p_coarse) * 4
    off = np.empty((n_steps, 2, C), np.int64)  # added to (square, point) to index nb
    off[:, 0] = (np.array([0, 1, 2, 3, 4, 4, 4, 4]) * n_sq).take(code)
    off[:, 1] = (5 * n_sq + np.array([4, 4, 4, 4, 0, 1, 2, 3]) * mm).take(code)
    n_all = n_steps * C
    flat = np.zeros(0, np.int64)
    if p_jump > 0:
        gaps = rng.geometric(p_jump, size=int(n_all * p_jump + 8 * np.sqrt(n_all * p_jump) + 16))
        flat = np.cumsum(gaps) - 1
        while flat[-1] < n_all:  # (practically never) not enough gaps drawn
            flat = np.concatenate([flat, flat[-1] + np.cumsum(rng.geometric(p_jump, size=len(gaps)))])
        flat = flat[flat < n_all]
    jt, jc = np.divmod(flat, C)
    jump = np.zeros((n_steps, C), bool)
    jump[jt, jc] = True
    jman = I[jt]
    to = np.zeros((n_steps, 2, C), np.int64)
    jp = np.floor(rng.random(len(jt)) * L.squares[jman, 0]).astype(np.int64)
    jq = np.floor(rng.random(len(jt)) * L.squares[jman, 1]).astype(np.int64)
    to[jt, 0, jc] = (jman * s1 + jp) * s2 + jq
    to[jt, 1, jc] = rng.integers(0, mm, size=len(jt))
    any_jump = jump.any(axis=1).tolist()
    with np.errstate(over="ignore"):
        U = np.exp(rng.standard_exponential((n_steps, C), dtype=np.float32) * np.float32(1.0 / mu)).astype(float)
    np.minimum(U, 1e300, out=U)  # (a tiny mu: "accept", without inf * 0 at D = 0)
    E = eps * (U - 1.0)  # D_T + eps < (D_S + eps) U  <=>  D_T < D_S U + E
    return _Moves2d(I, off, jump, to, any_jump, U, E)


def _state_2d(L: _Lattice, lat: np.ndarray, sub: np.ndarray, X: np.ndarray, m: int):
    """The 2-manifold chains' states as flat indices: state (3, 2, C), row i = (square,
    sub-lattice point) of manifold i in every chain; Xs (3, k, C) their points; P (3, C), P[i]
    the distance of the pair without i; D (C,) = d12 + d13 + d23."""
    C, M = len(lat), 3
    s1, s2 = int(L.shape[0]) - 1, int(L.shape[1]) - 1
    state = np.empty((M, 2, C), np.int64)
    state[:, 0] = (np.arange(M)[:, None] * s1 + lat[:, :, 0].T) * s2 + lat[:, :, 1].T
    state[:, 1] = sub[:, :, 0].T * m + sub[:, :, 1].T
    Xs = np.ascontiguousarray(np.transpose(X, (1, 2, 0)))  # (M, k, C)
    P = np.stack([np.linalg.norm(Xs[1] - Xs[2], axis=0), np.linalg.norm(Xs[0] - Xs[2], axis=0),
                  np.linalg.norm(Xs[0] - Xs[1], axis=0)])  # P[i]: distance of the pair without i
    return state, Xs, P, P.sum(axis=0)


def _chains_2d(L: _Lattice, rng, lat, sub, X, n_steps, m, mu, eps, p_coarse, p_jump, T):
    """Run C Metropolis chains side by side on three 2-manifold grids (seed §5.3, Fig. 9).

    lat, sub: (C, 3, 2) int starting lattice / sub-lattice positions; X: (C, 3, k) their points;
    T: :func:`_triangle_table`. At each step every chain makes one proposal for the same
    manifold i (drawn uniformly per step: a chain's own sequence of proposals has exactly the
    seed's law, and manifold i's state in all chains is then one contiguous row): with
    probability p_coarse a coarse move (±1 on a random lattice axis), else a fine one (±1 on a
    random sub-lattice axis), both modulo the axis length; with probability p_jump a uniform
    redraw instead (:func:`_moves_2d`). A state is two flat indices
    per manifold (square, sub-lattice point); a proposal is one lookup in a neighbour table
    (:func:`_neighbour_table_2d`), its
    point one lookup in the triangle table. Each chain keeps its three pairwise distances, so a
    proposal costs two new distances. Test: accept when ``D_T + eps < (D_S + eps) U``, U =
    exp(e / mu) with e ~ Exp(1), which is the seed's ``u like(S) < like(T)`` with u = exp(-e)
    uniform and like = 1/(D + eps)^mu; a NaN D_T (a hole) is never accepted.
    returns best_D (C,), best_lat (C, 3, 2), best_sub (C, 3, 2): each chain's lowest
    d12 + d13 + d23 and the state where it was reached.
    """
    M = 3
    s1, s2 = int(L.shape[0]) - 1, int(L.shape[1]) - 1
    nb = _neighbour_table_2d(L, m)
    _, ab, up = _sub_tables(m)
    up_col = up * (M * s1 * s2)
    state, Xs, P, D = _state_2d(L, lat, sub, X, m)
    best_D, best_state = D.copy(), state.copy()
    mv = _moves_2d(L, rng, len(lat), n_steps, m, mu, eps, p_coarse, p_jump)
    U, E, off, jump, to, any_jump = mv.U, mv.E, mv.off, mv.jump, mv.to, mv.any_jump

    rows = [(state[i], Xs[i], P[i], P[j], P[l], j, l) for i, (j, l) in enumerate([(1, 2), (2, 0), (0, 1)])]
    for t, i in enumerate(mv.I.tolist()):
        st, Xi, Pi, Pj, Pl, j, l = rows[i]
        new = nb.take(st + off[t])  # (2, C): proposed square and sub-lattice point
        if any_jump[t]:
            np.copyto(new, to[t], where=jump[t])
        s = new[1]
        pos = (T.take(new[0] + up_col.take(s), axis=2) * ab.take(s, axis=1)[:, None]).sum(axis=0)  # (k, C)
        dist = Xs - pos  # (M, k, C)
        dist *= dist
        dist = dist.sum(axis=1)
        np.sqrt(dist, out=dist)  # (M, C): distances of the proposed point to the three current points
        dj, dl = dist[j], dist[l]
        Dn = Pi + dj
        Dn += dl
        acc = Dn < D * U[t] + E[t]
        np.copyto(st, new, where=acc)
        np.copyto(Xi, pos, where=acc)
        np.copyto(Pj, dl, where=acc)
        np.copyto(Pl, dj, where=acc)
        np.copyto(D, Dn, where=acc)
        better = D < best_D
        np.copyto(best_D, D, where=better)
        np.copyto(best_state, state, where=better)

    sq_local = best_state[:, 0] - (np.arange(M) * s1 * s2)[:, None]
    best_lat = np.stack(np.divmod(sq_local, s2), axis=-1).transpose(1, 0, 2)
    best_sub = np.stack(np.divmod(best_state[:, 1], m), axis=-1).transpose(1, 0, 2)
    return best_D, best_lat, best_sub


def _starts_general(L: _Lattice, rng: np.random.Generator, C: int, m: int):
    """C random starting states (any d): uniform states, those on a hole redrawn (up to 200 times).
    returns lat (C, 3, d), sub (C, 3, d) int and their points X (C, 3, k)."""
    d, k = L.d, L.k
    man_all = np.tile(np.arange(3), C)
    lat = np.zeros((C, 3, d), np.int64)
    sub = np.zeros((C, 3, d), np.int64)
    X = np.full((C, 3, k), np.nan)
    todo = np.arange(C * 3)
    for _ in range(200):
        if todo.size == 0:
            break
        man = man_all[todo]
        la, su = L.random_state(rng, man, m)
        pos = L.position(man, la, su, m)
        ok = np.all(np.isfinite(pos), axis=1)
        c, i = todo[ok] // 3, todo[ok] % 3
        lat[c, i], sub[c, i], X[c, i] = la[ok], su[ok], pos[ok]
        todo = todo[~ok]
    if todo.size:
        raise CalibrationError("could not place MCMC chains on the manifold grids (almost all NaN)")
    return lat, sub, X


def _chains_general(L: _Lattice, rng, lat, sub, X, n_steps, m, mu, eps, p_coarse, p_jump):
    """Run C Metropolis chains side by side on grids of any dimension d (used for d = 3).

    Same moves and test as :func:`_chains_2d`, but each chain draws its own manifold per step,
    a state is (lattice, sub-lattice) integer coordinates and the point is computed by
    :meth:`_Lattice.position` (Freudenthal tetrahedra). lat, sub: (C, 3, d); X: (C, 3, k).
    returns best_D (C,), best_lat (C, 3, d), best_sub (C, 3, d).
    """
    C, d, k = lat.shape[0], L.d, L.k
    ar = np.arange(C)
    D = (np.linalg.norm(X[:, 0] - X[:, 1], axis=1) + np.linalg.norm(X[:, 0] - X[:, 2], axis=1)
         + np.linalg.norm(X[:, 1] - X[:, 2], axis=1))
    # one int state row per (chain, manifold): lattice (d) then sub-lattice (d); row c*3+i
    state = np.concatenate([lat, sub], axis=2).reshape(C * 3, 2 * d)
    Xf = X.reshape(C * 3, k).copy()
    best_D, best_state = D.copy(), state.reshape(C, 3, 2 * d).copy()
    # a move adds DEL to manifold i's state row modulo MOD (lattice size for the lattice axes, m
    # for the sub-lattice ones): coarse/fine = ±1 on one axis, jump = a uniform offset on every
    # axis (which makes the new position uniform, since (a + U) mod n is uniform for U uniform)
    I = rng.integers(0, 3, size=(n_steps, C))
    coarse = rng.random((n_steps, C)) < p_coarse
    axis = rng.integers(0, d, size=(n_steps, C)) + np.where(coarse, 0, d)
    sign = np.where(rng.random((n_steps, C)) < 0.5, -1, 1)
    MOD = np.concatenate([L.squares[I], np.full((n_steps, C, d), m)], axis=2)  # (n_steps, C, 2d)
    DEL = np.zeros((n_steps, C, 2 * d), np.int64)
    np.put_along_axis(DEL, axis[..., None], sign[..., None], axis=2)
    jump = rng.random((n_steps, C)) < p_jump
    if jump.any():
        DEL[jump] = np.floor(rng.random((int(jump.sum()), 2 * d)) * MOD[jump]).astype(np.int64)
    # accept T when u * like(S) < like(T)  <=>  D_T + eps < (D_S + eps) * u^(-1/mu)
    uinv = (rng.random((n_steps, C)) + 1e-300) ** (-1.0 / mu)
    rows = (ar * 3)[None, :] + I  # (n_steps, C)
    X3 = Xf.reshape(C, 3, k)
    for t in range(n_steps):
        r = rows[t]
        cur = state.take(r, axis=0)
        st = np.mod(cur + DEL[t], MOD[t])
        pos = L.position(I[t], st[:, :d], st[:, d:], m)
        old = Xf.take(r, axis=0)
        both = np.stack([pos, old])  # (2, C, k): proposed and current point of i
        sq = X3[None] - both[:, :, None, :]  # (2, C, 3, k)
        sq *= sq
        ss = sq[..., 0]
        for kk in range(1, k):
            ss = ss + sq[..., kk]
        ss = np.sqrt(ss)  # (2, C, 3) distances of the new / old point of i to the three points
        tot = ss[:, :, 0] + ss[:, :, 1] + ss[:, :, 2]
        # new D = D - (old row sum) + (new row sum without the new-to-old own entry)
        Dn = D - tot[1] + tot[0] - ss[0].reshape(-1).take(r)
        acc = (Dn + eps) < (D + eps) * uinv[t]  # NaN (a hole) is never accepted
        acc1 = acc[:, None]
        state[r] = np.where(acc1, st, cur)
        Xf[r] = np.where(acc1, pos, old)
        D = np.where(acc, Dn, D)
        better = D < best_D
        if better.any():
            best_D[better] = D[better]
            best_state[better] = state.reshape(C, 3, 2 * d)[better]
    return best_D, best_state[..., :d], best_state[..., d:]


def _run_chains(L: _Lattice, T: np.ndarray | None, rng: np.random.Generator, C: int, n_steps: int, m: int,
                mu: float, eps: float, p_coarse: float, p_jump: float):
    """One run of Fig. 9: C chains from random starts, n_steps steps each (:func:`_chains_2d`
    with the triangle table T for 2-manifolds, else :func:`_chains_general`).
    returns best_D (C,), best_lat (C, 3, d), best_sub (C, 3, d)."""
    if L.d == 2:
        lat, sub, X = _starts_2d(L, T, rng, C, m)
        return _chains_2d(L, rng, lat, sub, X, n_steps, m, mu, eps, p_coarse, p_jump, T)
    lat, sub, X = _starts_general(L, rng, C, m)
    return _chains_general(L, rng, lat, sub, X, n_steps, m, mu, eps, p_coarse, p_jump)


def _success_tolerances(L: _Lattice, grids: Sequence[np.ndarray], bary_tol: float | None,
                        dist_tol: float | None) -> tuple[float, float]:
    """The success test of a finished simplex point (see :func:`mcmc_intersect`), defaults
    filled in: 2-manifolds 1e-9 and 1e-9 x the data extent, 3-manifolds 0.1 and 0.05 x the
    median lattice edge of the first grid. returns (bary_tol, dist_tol)."""
    d = L.d
    finite = L.G[np.all(np.isfinite(L.G), axis=1)]
    if len(finite) == 0:
        raise CalibrationError("manifold grids contain no finite points; check the manifold sampling")
    if bary_tol is None:
        bary_tol = 1e-9 if d == 2 else 0.1
    if dist_tol is None:
        if d == 2:
            dist_tol = 1e-9 * float(np.ptp(finite, axis=0).max())
        else:
            g0 = np.asarray(grids[0], dtype=float)
            edge = np.linalg.norm(np.diff(g0, axis=0), axis=-1)
            dist_tol = 0.05 * float(np.nanmedian(edge))
    return bary_tol, dist_tol


def _finish_best(L: _Lattice, order: np.ndarray, best_lat: np.ndarray, best_sub: np.ndarray, m: int, n_walk: int,
                 bary_tol: float, dist_tol: float) -> tuple[int, tuple] | None:
    """Finish the best states of a 3-manifold run (``order``: chains by best D) one by one
    (:func:`_finish`, each distinct state once); of those that pass, the one with the smallest
    residual (an exact one ends the search). returns (chain, (point, coords, rms)) or None."""
    tried = set()
    found_all = []
    for c in order:
        key = (tuple(best_lat[c].ravel()), tuple(best_sub[c].ravel()))
        if key in tried:
            continue
        tried.add(key)
        found = _finish(L, best_lat[c], best_sub[c], m, n_walk, bary_tol, dist_tol)
        if found is not None:
            found_all.append((found[2], int(c), found))
            if found[2] <= 1e-12 * max(dist_tol, 1e-300):
                break  # an exact intersection cannot be improved on
    if not found_all:
        return None
    _, c, found = min(found_all, key=lambda t: t[0])
    return c, found


def mcmc_intersect(
    grids: Sequence[np.ndarray],
    rng: np.random.Generator,
    n_chains: int = 200,
    n_steps: int = 500,
    m: int = 100,
    mu: float = 1.0,
    eps: float = 1e-6,
    p_coarse: float = 0.5,
    p_jump: float = 0.01,
    wrap: Sequence[bool] | None = None,
    n_check: int = 20,
    bary_tol: float | None = None,
    dist_tol: float | None = None,
    max_restarts: int = 3,
    n_walk: int = 8,
) -> MCMCResult:
    """Mutual intersection point of three gridded manifolds by Metropolis search (seed §5.3).

    grids: three (n1, n2, 3) grids (modulus case) or three (n1, n2, n3, 5) grids (Kruppa case);
    NaN marks holes (states touching them have likelihood 0). rng: the Generator.
    n_chains × n_steps: Metropolis iterations per run (see module doc); m: sub-lattice
    resolution (seed 100); mu, eps: likelihood 1/(d12+d13+d23+eps)^mu (seed mu=1, eps=1e-6);
    p_coarse: share of coarse moves (seed 0.5); p_jump: chance of a random position jump;
    wrap: per lattice axis, whether it is periodic; n_check: best states finished per run;
    bary_tol / dist_tol: success test of the final simplex point (inside each simplex within
    bary_tol in barycentric terms and rms pairwise distance <= dist_tol). Defaults: 2-manifolds
    1e-9 and 1e-9 × data extent (exact triangle intersection; the first success is returned);
    3-manifolds 0.1 and 0.05 × the median lattice edge (tetrahedra of curved manifolds only
    nearly meet; of all best states that pass, the one with the smallest residual is returned). n_walk: steps of the
    finishing walk from a best state's simplices towards their least-squares mutual point
    (0 = the seed's plain test of the best simplices).
    returns :class:`MCMCResult`. Raises CalibrationError if no run succeeds.
    """
    if len(grids) != 3:
        raise ValueError(f"mcmc_intersect intersects exactly 3 manifolds, got {len(grids)}")
    L = _Lattice(grids, wrap)
    bary_tol, dist_tol = _success_tolerances(L, grids, bary_tol, dist_tol)
    C = int(n_chains)
    T = _triangle_table(L) if L.d == 2 else None
    total = 0
    for attempt in range(max_restarts + 1):
        best_D, best_lat, best_sub = _run_chains(L, T, rng, C, int(n_steps), m, mu, eps, p_coarse, p_jump)
        total += C * n_steps
        # finish the best states: exact mutual point of their three simplices (with a short walk)
        order = np.argsort(best_D)[: max(1, n_check)]
        if L.d == 2:  # the first success is returned: all walks side by side
            first = _finish_first(L, best_lat[order], best_sub[order], m, n_walk, bary_tol, dist_tol)
            found = None if first is None else (int(order[first[0]]), first[1])
        else:
            found = _finish_best(L, order, best_lat, best_sub, m, n_walk, bary_tol, dist_tol)
        if found is not None:
            c, (point, coords, rms) = found
            return MCMCResult(point, coords, rms, float(best_D[c]), total, attempt)
    raise CalibrationError(
        f"MCMC found no mutual intersection of the three manifolds in {max_restarts + 1} runs of "
        f"{n_chains}x{n_steps} iterations; the manifolds may not intersect (check the inputs or use more iterations)"
    )
