"""General-purpose manifold intersection (seed §5, Figs. 7-9, App. C.1-C.2, §7.7.2).

The algorithms intersect any parameterised manifolds, given as lattice grids
``(n1, n2, 3)`` / ``(n1, n2, n3, 5)`` (NaN where undefined) or as vectorised callables
``f(params (N, d)) -> (N, k)`` with params in [0, 1]^d:

- :mod:`~sfmcal.intersect.normalise` — PCA whitening of the search space (§7.7.2), flat fits;
- :mod:`~sfmcal.intersect.surfit` — SURFIT: all mutual intersection points of three
  piecewise-linear surfaces, RANSAC over triples (§5.1, Fig. 7, Alg. E);
- :mod:`~sfmcal.intersect.mcmc` — Metropolis search on the grids (§5.3, Fig. 9), vectorised
  over parallel chains; 2-manifolds in R^3 and 3-manifolds in R^5;
- :mod:`~sfmcal.intersect.voting` — Hough-style voting with forced-spread sampling, range
  dithering and zoom-in, finished by Eq. 11 (§5.2, Fig. 8, App. C).
"""

from sfmcal.intersect.mcmc import MCMCResult, mcmc_intersect, simplex_mutual_point
from sfmcal.intersect.normalise import apply, fit_affine_subspace, fit_normalisation, fit_plane, invert
from sfmcal.intersect.surfit import (SurfitCandidates, SurfitResult, distance_to_grid, grid_coords_to_params,
                                     grid_triangles, mutual_intersections, refine_intersection, sum_distance_score,
                                     surfit_ransac)
from sfmcal.intersect.voting import VoteParameters, VoteResult, dither, vote, vote_detailed

__all__ = [
    "MCMCResult",
    "SurfitCandidates",
    "SurfitResult",
    "VoteParameters",
    "VoteResult",
    "apply",
    "distance_to_grid",
    "dither",
    "fit_affine_subspace",
    "fit_normalisation",
    "fit_plane",
    "grid_coords_to_params",
    "grid_triangles",
    "invert",
    "mcmc_intersect",
    "mutual_intersections",
    "refine_intersection",
    "simplex_mutual_point",
    "sum_distance_score",
    "surfit_ransac",
    "vote",
    "vote_detailed",
]
