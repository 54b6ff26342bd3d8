"""Normalising the search space before intersecting manifolds (seed §7.7.2).

The seed samples the lattice points of all manifold grids, takes the principal components of
that cloud and maps the space so that (1) the centroid goes to the origin, (2) the principal
axes go to the unit axes and (3) the standard deviation along each axis is 1. The map is the
affine whitening ``y = A (x - c)``; it is applied to the grids before SURFIT/MCMC and the
found points are mapped back with :func:`invert`.

Also here: the least-squares affine-subspace fit (a plane for a 2-manifold in R^3, a
3-flat for a 3-manifold in R^5) used by §7.7.2's plane fit and by Eq. 11 of the voting
algorithm.
"""

from __future__ import annotations

import numpy as np

from sfmcal.errors import CalibrationError

__all__ = ["finite_points", "fit_normalisation", "apply", "invert", "fit_affine_subspace", "fit_plane"]


def finite_points(grid: np.ndarray) -> np.ndarray:
    """All lattice points of a grid whose coordinates are all finite.

    grid: (..., k) -> (M, k)
    """
    g = np.asarray(grid, dtype=float)
    pts = g.reshape(-1, g.shape[-1])
    return pts[np.all(np.isfinite(pts), axis=1)]


def fit_normalisation(grids: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """PCA whitening of the cloud of all finite lattice points of ``grids`` (seed §7.7.2).

    grids: list of (..., k) arrays (NaN where the manifold is undefined)
    returns A (k, k), c (k,) such that ``apply(x, A, c) = (x - c) @ A.T`` has zero mean,
    its principal axes along the unit axes and unit standard deviation along each.
    Each grid contributes all its finite lattice points (the seed's "uniform sampling of the
    lattice points"). Raises CalibrationError if the cloud is degenerate (fewer than k+1
    points or a zero-variance direction).
    """
    clouds = [finite_points(g) for g in grids]
    if not clouds:
        raise CalibrationError("no manifold grids were given to normalise; supply at least one grid")
    pts = np.concatenate(clouds, axis=0)
    k = pts.shape[1]
    if pts.shape[0] < k + 1:
        raise CalibrationError("manifold grids have too few finite points to normalise; sample a finer grid")
    c = pts.mean(axis=0)
    cov = np.cov((pts - c).T, bias=True).reshape(k, k)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    evals, evecs = evals[order], evecs[:, order]
    if evals[-1] <= 1e-14 * max(evals[0], 1e-300):
        raise CalibrationError("manifold grids span a degenerate (flat) cloud; cannot normalise the search space")
    A = evecs.T / np.sqrt(evals)[:, None]
    return A, c


def apply(points: np.ndarray, A: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Map points into the normalised space: ``(x - c) @ A.T``. (..., k) -> (..., k); NaN stays NaN."""
    return (np.asarray(points, dtype=float) - c) @ np.asarray(A).T


def invert(points: np.ndarray, A: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Map normalised points back to the original space. (..., k) -> (..., k)"""
    return np.linalg.solve(np.asarray(A), np.asarray(points, dtype=float).reshape(-1, len(c)).T).T.reshape(
        np.shape(points)
    ) + c


def fit_affine_subspace(points: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Least-squares affine subspace of dimension ``dim`` through a point cloud (principal axes).

    points: (N, k) finite, N >= dim + 1
    returns centroid (k,), tangent basis (dim, k), normal basis (k - dim, k) (orthonormal rows),
    rms distance of the points from the subspace (float).
    """
    pts = np.asarray(points, dtype=float)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] < dim + 1:
        raise CalibrationError(f"need at least {dim + 1} points to fit a {dim}-flat; sample more points")
    c = pts.mean(axis=0)
    X = pts - c
    evals, evecs = np.linalg.eigh(X.T @ X)  # ascending; = squared singular values of X
    evals, evecs = evals[::-1], evecs[:, ::-1]
    # the distances themselves, not sqrt of the small eigenvalues: those carry the rounding of
    # X^T X (eps |X|^2), i.e. sqrt(eps) |X| ~ 1e-8 |X| for points exactly on the flat
    d = X @ evecs[:, dim:]
    resid = float(np.sqrt(np.sum(d**2) / pts.shape[0]))
    return c, evecs[:, :dim].T, evecs[:, dim:].T, resid


def fit_plane(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares hyperplane through the finite lattice points of a grid (seed §7.7.2).

    grid: (..., k) -> centroid (k,), unit normal (k,), rms distance (float).
    For a 2-manifold grid (n1, n2, 3) this is the seed's plane fit.
    """
    pts = finite_points(grid)
    c, _, normals, resid = fit_affine_subspace(pts, pts.shape[1] - 1)
    return c, normals[0], resid
