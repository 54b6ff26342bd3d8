"""Voting (a Hough transform) for a mutual intersection point of manifolds (seed §5.2, Fig. 8, App. C).

Each manifold is a vectorised callable ``f(params (N, d)) -> (N, k)`` with params in [0, 1]^d
(NaN where undefined): 2-manifolds in R^3 (d=2, k=3, modulus case) or 3-manifolds in R^5
(d=3, k=5, Kruppa case). The search region is a hypercube (centre, half-width).

Algorithm F with the forced-spread sampling of App. C.1 and the range dithering of App. C.2:

- seed the manifolds with random samples in the region (C.1 step 3; batched: all of a batch
  that land inside are kept);
- the ``n_allowed_to_reproduce`` most recent *fecund* samples of each manifold produce
  offspring by range dithering (C.2: 20 % within ±0.1Δ, 50 % within ±Δ, 25 % within ±10Δ,
  5 % a fresh uniform draw; Δ = parameter range of the manifold's samples in the region / 10);
  an offspring in a fecund voxel (``fecund_factor`` × finer than the voting voxels) that has
  no fecund sample of that manifold yet becomes fecund (C.1 steps 5.1–5.3);
- a manifold votes once for every voting voxel holding one of its samples; votes are counted
  with ``np.unique`` on integer voxel codes (no dense arrays in R^5);
- manifolds are balanced by ``minimum_fecund_count`` (C.1 steps 5–8: start 50, +50 until
  ``sufficient_fecund_count``, then +50 while the best voxel lacks ``vote_fraction`` of the
  active manifolds' votes; failure past ``max_fecund_count``);
- zoom in (C.1 step 10): the new region is half as wide, centred on the centre of mass of the
  votes within 2 voxels of the winner (counting only voxels that themselves reach the zoom
  threshold: with every vote counted, the centre drifts towards where the sheets fan out and,
  measured, leaves the intersection behind after a few zooms); samples outside are discarded, fecund lists rebuilt;
  a manifold with no sample left in the region is dropped (Fig. 8 step 5);
- when at least ``min_manifolds`` of the manifolds that voted near the winner are linear in
  the region (rms distance of their samples from a fitted d-flat below ``linear_tol`` × the
  region width), their flats are intersected by Eq. 11 (least squares) and the point returned
  if the system is well posed (smallest/largest singular value > 1e-6) and the point lies
  within 10 × linear_tol × width of every flat; otherwise zooming goes on.

Manifolds from noisy data (``noise_floor=True``; :func:`vote_grid_box`, used by the calibrator)
only nearly meet: at 1 px on the seed's §7.1 scenes (5 views, wide lens) the true plane at
infinity lies 1e-4 - 3e-3 (a-space, rounded basis) from most of the ten manifolds and up to
0.13 from one or two; the search box holds it (30 of 30 scenes). Zooming on, the voxels became
as fine as that scatter, no voxel kept 75 % of the votes, and the vote backtracked until it
failed (measured: 3 of 3 scenes failed after 43-56 s, at voxels of 6e-4 - 3e-3). So the scatter
is the floor: the first zoomed region whose vote fails ends the search (once two zooms have
succeeded; before that a failure backtracks, as a coarse winner may be a crowd of sheets
elsewhere), and the previous region's winner neighbourhood gives the point, by a least-squares Eq. 11 over the local flats
of the manifolds that voted there (:func:`local_intersection`), or else its centre of votes.
Measured on 30 such scenes: final voxels 1.7 x (median) the 75 %-quantile distance of the truth
from the manifolds, the truth inside the final region in 29, the point 1.8e-3 (median, max
1.1e-2) from it, 1.1 s CPU (median, max 3.2 s). The point is approximate; the calibrator ranks
and polishes it like every other method's candidates.

Deviations, on purpose: a manifold that cannot make new fecund samples for
``max_barren_rounds`` rounds stops sampling in the current region but keeps its votes (the
seed marks it inactive; here a manifold saturating a small region is not an outlier); it is
dropped only when it leaves the region. Δ is recomputed every round, not only after a zoom.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import NoReturn

import numpy as np

from sfmcal.errors import CalibrationError
from sfmcal.intersect.normalise import fit_affine_subspace

__all__ = ["VoteParameters", "VoteResult", "dither", "local_intersection", "vote", "vote_detailed", "vote_grid_box"]


@dataclass
class VoteResult:
    """Outcome of :func:`vote_detailed`.

    point: (k,); centre, half_width: the final search region (hypercube); n_zooms: zoom-in
    steps made; active: (n,) bool, manifolds still considered at the end; used: indices of the
    manifolds whose flats gave the Eq. 11 solution (empty if the region centre was returned);
    linear_solution: whether Eq. 11 gave the point (else the point is the final region's
    centre of votes); n_evaluations: manifold points evaluated in total.
    """

    point: np.ndarray
    centre: np.ndarray
    half_width: float
    n_zooms: int
    active: np.ndarray
    used: list = field(default_factory=list)
    linear_solution: bool = False
    n_evaluations: int = 0


def dither(params: np.ndarray, delta: np.ndarray, rng: np.random.Generator, wrap: np.ndarray | None = None) -> np.ndarray:
    """Range dithering of App. C.2: offspring coordinates near their parents'.

    params: (N, d) parents in [0, 1]^d; delta: (d,) the Δ of each coordinate.
    With r uniform in [0, 1]: r > 0.80 -> ±0.1Δ; 0.30 < r <= 0.80 -> ±Δ; 0.05 < r <= 0.30 ->
    ±10Δ; otherwise a fresh uniform draw of every coordinate (the seed's ``newTh = randNP()·π``
    covers θ's whole range; in [0, 1] coordinates that is a uniform draw). Offsets are
    ``randNP()`` ∈ [-1, 1] times the scale, independently per coordinate. Coordinates leaving
    [0, 1] are reflected back (wrapped for the axes where ``wrap`` is True).
    returns (N, d)
    """
    N, d = params.shape
    r = rng.random(N)
    scale = np.where(r > 0.80, 0.1, np.where(r > 0.30, 1.0, 10.0))
    out = params + rng.uniform(-1.0, 1.0, size=(N, d)) * (scale[:, None] * delta[None, :])
    fresh = r <= 0.05
    out[fresh] = rng.random((int(fresh.sum()), d))
    wrap = np.zeros(d, bool) if wrap is None else np.asarray(wrap, bool)
    wrapped = np.mod(out, 1.0)
    reflected = np.abs(np.mod(out + 1.0, 2.0) - 1.0)
    return np.where(wrap[None, :], wrapped, reflected)


class _Manifold:
    """Samples of one manifold in the current region (internal)."""

    def __init__(self, f: Callable, d: int):
        self.f = f
        self.d = d
        self.params = np.zeros((0, d))
        self.points = None
        self.fecund_params = np.zeros((0, d))
        self.fecund_codes = np.zeros(0, np.int64)
        self.active = True
        self.exhausted = False
        self.barren = 0


def _evaluate(f: Callable, params: np.ndarray, k: int | None) -> np.ndarray:
    pts = np.asarray(f(params), dtype=float)
    if pts.ndim != 2 or pts.shape[0] != params.shape[0] or (k is not None and pts.shape[1] != k):
        raise ValueError(f"manifold callable returned shape {pts.shape}, expected ({params.shape[0]}, k)")
    return pts


def local_intersection(
    samples: Sequence[np.ndarray], d: int, centre: np.ndarray, radius: float, min_manifolds: int = 3
) -> tuple[np.ndarray, list] | None:
    """Least-squares mutual point of manifolds that are flat near ``centre`` (Eq. 11 with noise).

    samples: one (N_j, k) array of sample points per manifold; d: the manifolds' dimension;
    centre: (k,); radius: half-side of the box around ``centre`` whose samples are used.
    Each manifold with at least 4 (d + 1) samples in the box gets a least-squares d-flat
    (:func:`~sfmcal.intersect.normalise.fit_affine_subspace`); the flats' normal equations are
    stacked and solved in least squares (Eq. 11, which for exactly meeting flats is exact; for
    flats that only nearly meet, the point nearest to all of them). No outlier is rejected here:
    the caller passes the manifolds that voted near the winner.
    returns (point (k,), indices into ``samples`` of the flats used), or None when fewer than
    ``min_manifolds`` flats are usable, the system is ill-posed (smallest / largest singular
    value <= 1e-6) or its solution lies outside the box (flats meeting at shallow angles, whose
    least-squares point slides along their common direction: measured 0.095 from the truth on
    a 1-px scene where the centre of votes was 1e-3 from it).
    """
    centre = np.asarray(centre, float)
    k = centre.size
    flats = []
    for j, pts in enumerate(samples):
        pts = np.asarray(pts, float).reshape(-1, k)
        pts = pts[np.all(np.abs(pts - centre) <= radius, axis=1)]
        if len(pts) >= 4 * (d + 1):
            c0, _, normals, _ = fit_affine_subspace(pts, d)
            flats.append((j, c0, normals))
    if len(flats) < min_manifolds or len(flats) * (k - d) < k:
        return None
    A = np.concatenate([nm for _, _, nm in flats])
    b = np.concatenate([nm @ c0 for _, c0, nm in flats])
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[-1] <= 1e-6 * sv[0]:
        return None
    q = np.linalg.lstsq(A, b, rcond=None)[0]
    if np.any(np.abs(q - centre) > radius):  # nearly parallel flats: the point slid out of the box
        return None
    return q, [j for j, _, _ in flats]


def vote(
    manifolds: Sequence[Callable[[np.ndarray], np.ndarray]],
    param_dim: int,
    region: tuple[np.ndarray, np.ndarray],
    rng: np.random.Generator,
    **options,
) -> np.ndarray:
    """A mutual intersection point (k,) of n >= 3 manifolds by voting (seed Fig. 8, App. C).

    Same arguments as :func:`vote_detailed` (manifolds: callables f(params (N, d)) -> (N, k);
    param_dim: d; region: (lo (k,), hi (k,)); rng: Generator; keyword options); returns only
    the point (k,). Raises CalibrationError when voting fails.
    """
    return vote_detailed(manifolds, param_dim, region, rng, **options).point


@dataclass(frozen=True)
class VoteParameters:
    """The tunables of :func:`vote_detailed` (seed App. C.1-C.2 names; None: the default below).

    Sampling (C.1 steps 3-7): n_vote_voxels voting voxels per side (None: 10 in R^3, 6 in R^5),
    fecund voxels fecund_factor times finer; the n_allowed_to_reproduce most recent fecund
    samples each make n_offspring offspring per round; minimum/sufficient/max_fecund_count and
    minimum_fecund_increment as in C.1 (None: sufficient = max(300, 0.4 x fecund voxels per
    side ^ d), so that no vote is decided before each manifold has spread over a good part of
    the region; max = 4 x sufficient); n_seed samples per seeding draw (C.1 step 3); a manifold
    that makes no new fecund sample for max_barren_rounds rounds stops sampling in the region.
    wrap: (d,) periodic parameters.
    Decision (C.1 step 8): a zoom needs a voxel with ceil(vote_fraction x active manifolds)
    votes (and at least min_manifolds); max_backtracks: how often a failed zoomed region may
    return to the previous one with the voxels around the failed winner barred.
    Zoom (C.1 step 10): the centre of mass of the votes within com_radius voxels of the winner
    (None: 2 as in C.1 step 10.1.1 with >= 10 voxels per side, else 1: Fig. 8's "immediate
    neighbours"); at most max_zooms zoom-ins.
    Finish (C.1 step 9): Eq. 11 once min_manifolds of the manifolds near the winner are linear to
    linear_tol (rms residual / region width). noise_floor, min_noise_zooms: see
    :func:`vote_detailed`.
    """

    n_vote_voxels: int | None = None
    fecund_factor: int = 2
    n_allowed_to_reproduce: int = 20
    n_offspring: int = 10
    minimum_fecund_count: int = 50
    minimum_fecund_increment: int = 50
    sufficient_fecund_count: int | None = None
    max_fecund_count: int | None = None
    vote_fraction: float = 0.75
    min_manifolds: int = 3
    linear_tol: float = 1e-5
    max_zooms: int = 60
    n_seed: int = 4000
    max_barren_rounds: int = 20
    wrap: Sequence[bool] | None = None
    max_backtracks: int = 5
    com_radius: int | None = None
    noise_floor: bool = False
    min_noise_zooms: int = 2

    def resolved(self, k: int, d: int) -> VoteParameters:
        """These parameters with every None replaced by its default for d-manifolds in R^k."""
        n_vote_voxels = (10 if k <= 3 else 6) if self.n_vote_voxels is None else self.n_vote_voxels
        nf_side = int(n_vote_voxels) * int(self.fecund_factor)
        com_radius = self.com_radius
        if com_radius is None:  # C.1 step 10.1.1 uses 2 voxels; with 6 voxels per side that is the whole region
            com_radius = 2 if n_vote_voxels >= 10 else 1
        sufficient = self.sufficient_fecund_count
        if sufficient is None:  # about 40 % of the fecund voxels a d-manifold crosses
            sufficient = max(300, int(0.4 * nf_side**d))
        max_count = 4 * int(sufficient) if self.max_fecund_count is None else self.max_fecund_count
        return replace(self, n_vote_voxels=n_vote_voxels, com_radius=com_radius,
                       sufficient_fecund_count=sufficient, max_fecund_count=max_count)


@dataclass
class _Region:
    """The current search hypercube V_i: centre (k,), half-side ``half``."""

    centre: np.ndarray
    half: float

    def inside(self, pts: np.ndarray) -> np.ndarray:
        """(N,) bool: finite points (N, k) inside the region."""
        return np.all(np.isfinite(pts), axis=1) & np.all(np.abs(pts - self.centre) <= self.half, axis=1)

    def codes(self, pts: np.ndarray, per_side: int) -> np.ndarray:
        """(N,) int64 codes of the voxels (``per_side`` per side) holding the points (N, k)."""
        idx = np.floor((pts - (self.centre - self.half)) / (2 * self.half) * per_side).astype(np.int64)
        idx = np.clip(idx, 0, per_side - 1)
        return idx @ (per_side ** np.arange(self.centre.size, dtype=np.int64))


@dataclass
class _Search:
    """The manifolds' samples and what every step needs: p (resolved), k, d, voxel counts."""

    mans: list
    p: VoteParameters
    k: int
    d: int
    wrap: np.ndarray
    rng: np.random.Generator
    n_eval: int = 0

    @property
    def nv(self) -> int:
        return int(self.p.n_vote_voxels)

    @property
    def nf(self) -> int:
        return int(self.p.n_vote_voxels) * int(self.p.fecund_factor)

    def n_active(self) -> int:
        return sum(m.active for m in self.mans)

    def active(self) -> np.ndarray:
        return np.array([m.active for m in self.mans])


@dataclass(frozen=True)
class _Votes:
    """C.1 step 8 in one region: voxel codes (V,) with their scores (V,) (votes, 0 where barred)
    and indices (V, k); each vote's owner (index among the active manifolds) and voxel code;
    ``best``, the voxel with the highest score; ``threshold``, the votes a winner needs."""

    vox: np.ndarray
    score: np.ndarray
    vidx: np.ndarray
    owners: np.ndarray
    allc: np.ndarray
    best: int
    threshold: int


@dataclass(frozen=True)
class _Failure:
    """A region whose vote failed: ``lost`` (fewer than min_manifolds manifolds left in it, with
    n_active of n) or no voxel with ``threshold`` votes (best_score, after n_zooms zoom-ins)."""

    lost: bool
    n_active: int = 0
    n: int = 0
    threshold: int = 0
    best_score: int = 0
    n_zooms: int = 0


@dataclass
class _Zooms:
    """The zoom-in sequence (C.1 step 10) with its backtracking (C.1 step 8's alternative).

    region: the current one; barred: points whose voxels (and neighbours) may not win in it;
    history: (centre, half, samples, barred) of the regions zoomed from; prev_com: the centres
    zoomed to from them; last_fit: (point, manifolds used, (centre, half)) of the last region
    that had a winner (``noise_floor``).
    """

    region: _Region
    barred: list = field(default_factory=list)
    history: list = field(default_factory=list)
    prev_com: list = field(default_factory=list)
    n_zooms: int = 0
    n_backtracks: int = 0
    last_fit: tuple | None = None


def _add_samples(search: _Search, man: _Manifold, region: _Region, params: np.ndarray, pts: np.ndarray) -> int:
    """C.1 steps 5.2-5.3: keep samples in the region, make new fecund samples; returns how many."""
    ok = region.inside(pts)
    params, pts = params[ok], pts[ok]
    if man.points is None:
        man.points = np.zeros((0, search.k))
    man.params = np.concatenate([man.params, params])
    man.points = np.concatenate([man.points, pts])
    if len(pts) == 0:
        return 0
    fc = region.codes(pts, search.nf)
    uc, first = np.unique(fc, return_index=True)
    fresh = ~np.isin(uc, man.fecund_codes, assume_unique=True)
    new = np.sort(first[fresh])
    if new.size:
        man.fecund_codes = np.union1d(man.fecund_codes, uc[fresh])
        man.fecund_params = np.concatenate([man.fecund_params, params[new]])
    return int(new.size)


def _reset_region(search: _Search, region: _Region) -> None:
    """C.1 steps 10.3-10.5: keep samples inside, rebuild fecund lists; drop absent manifolds."""
    d, k = search.d, search.k
    for man in search.mans:
        if not man.active:
            continue
        params, pts = man.params, man.points
        man.params = np.zeros((0, d))
        man.points = np.zeros((0, k))
        man.fecund_params = np.zeros((0, d))
        man.fecund_codes = np.zeros(0, np.int64)
        man.exhausted, man.barren = False, 0
        if pts is not None and len(pts):
            _add_samples(search, man, region, params, pts)
        if len(man.points) == 0:
            man.active = False


def _seed_samples(search: _Search, region: _Region) -> None:
    """C.1 step 3: seed every manifold with samples inside V_0 (at most 10 draws of n_seed)."""
    n_seed = search.p.n_seed
    for man in search.mans:
        for _ in range(10):
            p = search.rng.random((n_seed, search.d))
            pts = _evaluate(man.f, p, search.k)
            search.n_eval += n_seed
            _add_samples(search, man, region, p, pts)
            if len(man.points):
                break
        if len(man.points) == 0:
            man.active = False


def _sample_until_fecund(search: _Search, region: _Region, min_fecund: int) -> None:
    """C.1 steps 5-6: offspring by range dithering (C.2) until every active manifold has
    ``min_fecund`` fecund samples or is exhausted (C.1 step 5.4)."""
    p = search.p
    while True:
        hungry = [m for m in search.mans if m.active and not m.exhausted and len(m.fecund_params) < min_fecund]
        if not hungry:
            return
        for man in hungry:
            par = man.fecund_params[-p.n_allowed_to_reproduce:]
            span = man.params.max(axis=0) - man.params.min(axis=0)
            delta = np.maximum(span / 10.0, 1e-12)
            child = dither(np.repeat(par, p.n_offspring, axis=0), delta, search.rng, search.wrap)
            pts = _evaluate(man.f, child, search.k)
            search.n_eval += len(child)
            if _add_samples(search, man, region, child, pts) == 0:
                man.barren += 1
                if man.barren >= p.max_barren_rounds:
                    man.exhausted = True  # C.1 step 5.4 (kept for voting, see module doc)
            else:
                man.barren = 0


def _unravel(c: np.ndarray, nv: int, k: int) -> np.ndarray:
    """(V, k) voxel indices of the voxel codes c (V,)."""
    return (c[:, None] // (nv ** np.arange(k, dtype=np.int64))[None]) % nv


def _count_votes(search: _Search, region: _Region, barred: list, threshold: int) -> _Votes:
    """C.1 step 8: one vote per manifold per voting voxel; voxels near ``barred`` points score 0."""
    nv = search.nv
    per = [np.unique(region.codes(m.points, nv)) for m in search.mans if m.active]
    owners = np.concatenate([np.full(len(c), j) for j, c in enumerate(per)])
    allc = np.concatenate(per)
    vox, cnt = np.unique(allc, return_counts=True)
    vidx = _unravel(vox, nv, search.k)
    score = cnt.copy()
    for bp in barred:  # voxels barred after a failed zoom from this region
        bidx = np.floor((bp - (region.centre - region.half)) / (2 * region.half) * nv)
        score[np.max(np.abs(vidx - bidx), axis=1) <= 1] = 0
    return _Votes(vox, score, vidx, owners, allc, int(np.argmax(score)), threshold)


def _vote_in_region(search: _Search, region: _Region, barred: list, n_zooms: int) -> _Votes | _Failure:
    """C.1 steps 5-8 in one region: sample (steps 5-7, the fecund count growing from
    ``minimum_fecund_count``) until a voxel has the votes of ``vote_fraction`` of the active
    manifolds; a :class:`_Failure` when too few manifolds are left or the count passes its cap."""
    p = search.p
    if search.n_active() < p.min_manifolds:
        return _Failure(True, n_active=search.n_active(), n=len(search.mans))
    min_fecund = int(p.minimum_fecund_count)
    threshold = max(int(p.min_manifolds), int(np.ceil(p.vote_fraction * search.n_active())))
    while True:
        _sample_until_fecund(search, region, min_fecund)
        if min_fecund < p.sufficient_fecund_count:  # C.1 step 7
            min_fecund += p.minimum_fecund_increment
            continue
        votes = _count_votes(search, region, barred, threshold)
        if votes.score[votes.best] >= threshold:
            return votes
        min_fecund += p.minimum_fecund_increment
        all_done = all(m.exhausted for m in search.mans if m.active)
        at_floor = p.noise_floor and n_zooms - 1 >= p.min_noise_zooms  # a failure here finishes
        cap = p.sufficient_fecund_count if at_floor else p.max_fecund_count
        if min_fecund > cap or all_done:
            return _Failure(False, threshold=threshold, best_score=votes.score[votes.best], n_zooms=n_zooms)


def _raise_failure(failure: _Failure) -> NoReturn:
    """End a failed vote (no backtrack and no noise-floor finish left) with its CalibrationError."""
    if failure.lost:
        raise CalibrationError(
            f"voting kept only {failure.n_active} of {failure.n} manifolds in the search region; "
            "the manifolds do not meet there (enlarge the region or check the inputs)"
        )
    raise CalibrationError(
        f"voting found no voxel shared by {failure.threshold} manifolds (best: {failure.best_score}) after "
        f"{failure.n_zooms} zoom-ins; the manifolds may not intersect in the search region"
    )


def _winner_neighbourhood(search: _Search, region: _Region, votes: _Votes) -> tuple[np.ndarray, float, list]:
    """C.1 step 10.1.1: the winner (most votes, ties broken by the votes of its 3^k
    neighbourhood) and the centre of mass of the heavy votes within ``com_radius`` voxels of it.
    returns (centre of votes (k,), voxel size, sorted indices of the manifolds that voted there)."""
    cnt, vidx, best = votes.score, votes.vidx, votes.best
    tied = np.flatnonzero(cnt == cnt[best])
    if tied.size > 1:
        cheb = np.max(np.abs(vidx[tied][:, None, :] - vidx[None, :, :]), axis=2)  # (T, V)
        best = int(tied[np.argmax((cheb <= 1) @ cnt)])
    widx = vidx[best]
    near = np.max(np.abs(vidx - widx), axis=1) <= search.p.com_radius
    heavy = near & (cnt >= votes.threshold)
    vsize = 2 * region.half / search.nv
    vcent = region.centre - region.half + (vidx[heavy] + 0.5) * vsize
    com = (cnt[heavy, None] * vcent).sum(axis=0) / cnt[heavy].sum()
    act = [j for j, m in enumerate(search.mans) if m.active]
    near_codes = votes.vox[near]
    voters = sorted({act[o] for o in np.unique(votes.owners[np.isin(votes.allc, near_codes)])})
    return com, vsize, voters


def _linear_finish(search: _Search, region: _Region, voters: list) -> tuple[np.ndarray, list] | None:
    """C.1 step 9: the point (k,) where the flats of the voters that are linear in the region
    meet (Eq. 11, least squares), with the flats' manifolds; None while too few are linear, the
    system is ill-posed or the point misses a flat or the region."""
    p, d, k, centre, half = search.p, search.d, search.k, region.centre, region.half
    flats = []
    for j in voters:
        man = search.mans[j]
        if len(man.points) < 4 * (d + 1):
            continue
        c0, _, normals, resid = fit_affine_subspace(man.points, d)
        if resid <= p.linear_tol * 2 * half:
            flats.append((j, c0, normals))
    # with noise_floor, more flats than determine a point (else three noisy flats always
    # "meet", measured 0.095 from the truth on a 1-px scene, and the miss test is void)
    enough = len(flats) * (k - d) > k if p.noise_floor else len(flats) * (k - d) >= k
    if len(flats) < p.min_manifolds or not enough:
        return None
    A = np.concatenate([nm for _, _, nm in flats])
    b = np.concatenate([nm @ c0 for _, c0, nm in flats])
    q, *_ = np.linalg.lstsq(A, b, rcond=None)
    sv = np.linalg.svd(A, compute_uv=False)
    miss = max(float(np.max(np.abs(nm @ q - nm @ c0))) for _, c0, nm in flats)
    well_posed = sv[-1] > 1e-6 * sv[0] and miss <= 10 * p.linear_tol * 2 * half + 1e-12 * (1 + np.abs(q).max())
    if well_posed and np.all(np.abs(q - centre) <= 2 * half):
        return q, [j for j, _, _ in flats]
    return None


def _noise_floor_fallback(search: _Search, region: _Region, voters: list, com: np.ndarray, vsize: float) -> tuple:
    """The point this region gives should the next, finer one find no winner (``noise_floor``):
    :func:`local_intersection` of the voters near the centre of votes, else that centre.
    returns (point (k,), manifolds used, (centre (k,), half))."""
    fit = local_intersection([search.mans[j].points for j in voters], search.d, com,
                             (search.p.com_radius + 1) * vsize, search.p.min_manifolds)
    return ((com.copy(), []) if fit is None else (fit[0], [voters[i] for i in fit[1]])) + (
        (region.centre.copy(), region.half),)


def _zoom_in(search: _Search, zooms: _Zooms, com: np.ndarray) -> None:
    """C.1 step 10: half as wide, centred on the centre of votes; the region left is remembered."""
    snap = [(m.params.copy(), None if m.points is None else m.points.copy(), m.active) for m in search.mans]
    zooms.history.append((zooms.region.centre.copy(), zooms.region.half, snap, zooms.barred))
    zooms.prev_com.append(com.copy())
    zooms.barred = []
    zooms.region = _Region(com, zooms.region.half / 2)
    zooms.n_zooms += 1
    _reset_region(search, zooms.region)


def _backtrack(search: _Search, zooms: _Zooms) -> None:
    """C.1 step 8's alternative: back to the previous, larger region, the voxel that led to the
    failed one barred, its samples restored."""
    centre, half, snap, barred = zooms.history.pop()
    zooms.region = _Region(centre, half)
    zooms.barred = barred + [zooms.prev_com.pop()]
    for m, (p, x, act) in zip(search.mans, snap):
        m.params, m.points, m.active = p.copy(), None if x is None else x.copy(), act
    _reset_region(search, zooms.region)
    zooms.n_zooms -= 1
    zooms.n_backtracks += 1


def _start(manifolds: Sequence[Callable], param_dim: int, region: tuple, rng: np.random.Generator,
           parameters: VoteParameters) -> tuple[_Search, _Region]:
    """Check the inputs, resolve the defaults and seed the manifolds in V_0 (C.1 steps 1-3)."""
    d = int(param_dim)
    lo, hi = (np.asarray(x, dtype=float) for x in region)
    k = lo.size
    if d >= k:
        raise ValueError(f"param_dim must be smaller than the space dimension {k}")
    n = len(manifolds)
    min_manifolds = parameters.min_manifolds
    if n < min_manifolds:
        raise CalibrationError(f"voting needs at least {min_manifolds} manifolds, got {n}; use more image pairs")
    wrap = parameters.wrap
    wrap_a = np.zeros(d, bool) if wrap is None else np.asarray(wrap, bool)
    search = _Search([_Manifold(f, d) for f in manifolds], parameters.resolved(k, d), k, d, wrap_a, rng)
    v0 = _Region((lo + hi) / 2, float(np.max(hi - lo) / 2))
    _seed_samples(search, v0)
    return search, v0


def vote_detailed(
    manifolds: Sequence[Callable[[np.ndarray], np.ndarray]],
    param_dim: int,
    region: tuple[np.ndarray, np.ndarray],
    rng: np.random.Generator,
    parameters: VoteParameters | None = None,
    **options,
) -> VoteResult:
    """A mutual intersection point of n >= 3 manifolds by voting (seed Fig. 8 with App. C.1–C.2).

    manifolds: callables f(params (N, d)) -> (N, k), params in [0, 1]^d, NaN where undefined;
    param_dim: d; region: (lo (k,), hi (k,)) the initial search box (its centre and the larger
    half-side define the hypercube V_0); rng: the Generator for all sampling; parameters:
    :class:`VoteParameters` (default: its defaults), each keyword option (a field of
    :class:`VoteParameters`) replacing its field.
    The steps: seed (C.1 step 3, :func:`_seed_samples`); in each region sample and vote
    (C.1 steps 5-8, :func:`_vote_in_region`); finish by Eq. 11 (C.1 step 9,
    :func:`_linear_finish`) or zoom in (C.1 step 10, :func:`_zoom_in`). When voting fails in a
    zoomed region, return to the previous region with the voxels around the failed winner
    barred (C.1 step 8's alternative, :func:`_backtrack`), at most ``max_backtracks`` times.
    noise_floor: for manifolds that only nearly meet (made from noisy data): when a zoomed
    region finds no voxel with enough votes (its voxels have become smaller than the manifolds'
    mutual scatter) or loses too many manifolds, do not backtrack but stop and return the
    least-squares Eq. 11 point of the previous region (see :func:`local_intersection`; its
    centre of votes when that has no solution in the winner's neighbourhood), with
    ``linear_solution`` False (a failure in the first ``min_noise_zooms`` zoomed regions, whose
    voxels are still coarse, is rather a spurious winner of crowded sheets and backtracks as
    usual: measured on a 1-px scene whose first winner was 0.42 from the truth); a region whose
    failure finishes has its sampling capped at the sufficient count (the others grow it as
    usual: capped, a correct coarse winner was lost on another 1-px scene),
    and the exact Eq. 11 finish needs more flats than determine a point (so that its miss test
    can reject flats that only nearly meet).
    returns :class:`VoteResult`. Raises CalibrationError when fewer than min_manifolds
    manifolds reach the region or voting finds no voxel with enough votes.
    """
    parameters = replace(parameters or VoteParameters(), **options)
    search, v0 = _start(manifolds, param_dim, region, rng, parameters)
    p, zooms = search.p, _Zooms(v0)
    while True:
        votes = _vote_in_region(search, zooms.region, zooms.barred, zooms.n_zooms)
        if isinstance(votes, _Failure):
            if p.noise_floor and zooms.last_fit is not None and zooms.n_zooms - 1 >= p.min_noise_zooms:
                # the voxels are finer than the manifolds' scatter: finish in the previous region
                q, used, (c_prev, h_prev) = zooms.last_fit
                return VoteResult(q, c_prev, h_prev, zooms.n_zooms - 1, search.active(), used, False, search.n_eval)
            if not zooms.history or zooms.n_backtracks >= p.max_backtracks:
                _raise_failure(votes)
            _backtrack(search, zooms)
            continue
        com, vsize, voters = _winner_neighbourhood(search, zooms.region, votes)
        if p.noise_floor:  # the fallback of this region, should the next one find no winner
            zooms.last_fit = _noise_floor_fallback(search, zooms.region, voters, com, vsize)
        finish = _linear_finish(search, zooms.region, voters)
        if finish is not None:
            return VoteResult(finish[0], zooms.region.centre, zooms.region.half, zooms.n_zooms, search.active(),
                              finish[1], True, search.n_eval)
        if zooms.n_zooms >= p.max_zooms:
            return VoteResult(com, zooms.region.centre, zooms.region.half, zooms.n_zooms, search.active(), [], False,
                              search.n_eval)
        _zoom_in(search, zooms, com)


def vote_grid_box(
    manifolds: Sequence[Callable[[np.ndarray], np.ndarray]],
    grids: Sequence[np.ndarray],
    param_dim: int,
    rng: np.random.Generator,
    quantiles: tuple[float, float] = (0.02, 0.98),
    **options,
) -> VoteResult:
    """Voting (:func:`vote_detailed`) for manifolds made from noisy data, in the search box of
    their sampled grids (seed §5.2).

    manifolds: callables f(params (N, d)) -> (N, k) as for :func:`vote_detailed`; grids: one
    (..., k) array of lattice points per manifold (NaN where undefined or infeasible), used only
    for the box: from the ``quantiles`` of all finite lattice points along each axis; param_dim: d;
    rng: Generator. ``noise_floor`` defaults to True here (the manifolds only nearly meet);
    other options go to :func:`vote_detailed`. returns :class:`VoteResult`; raises
    CalibrationError when voting fails.
    """
    finite = np.concatenate([np.asarray(g, float).reshape(-1, np.shape(g)[-1]) for g in grids])
    finite = finite[np.all(np.isfinite(finite), axis=1)]
    if len(finite) == 0:
        raise CalibrationError("no manifold grid has a finite point in the search space; check the cameras")
    lo, hi = np.quantile(finite, quantiles[0], axis=0), np.quantile(finite, quantiles[1], axis=0)
    options.setdefault("noise_floor", True)
    return vote_detailed(manifolds, param_dim, (lo, hi), rng, **options)
