"""The polynomial radial lens distortion of :mod:`sfmcal.bundle`, applied and removed.

Model (Hartley & Zisserman §7.4, on normalised coordinates ``u = K^-1 x``):
``u_d = u (1 + k1 r^2 + k2 r^4)``, ``r = |u|``; the pixel is ``x_d = K [u_d, 1]``. Distorting is the
polynomial; undistorting has no closed form and is done by the fixed-point iteration
``u <- u_d / (1 + k1 |u|^2 + k2 |u|^4)`` from ``u = u_d`` (the classic OpenCV ``undistortPoints``
scheme), vectorised over all points. It converges where the model is monotone in r,
``d(r (1 + k1 r^2 + k2 r^4)) / dr > 0``, which holds over the image for the lenses a pinhole-with-
radial model describes (k1 down to -0.25 at the corners of a 0.6x-width focal length).
"""

from __future__ import annotations

import numpy as np

#: the fixed-point iteration stops when no point moves by more than this (normalised units:
#: 1e-12 of a focal length, far below a pixel's 1e-3)
UNDISTORT_TOL = 1e-12
UNDISTORT_MAX_ITERATIONS = 200


def distort_normalised(u: np.ndarray, k1: float, k2: float = 0.0) -> np.ndarray:
    """``u_d = u (1 + k1 r^2 + k2 r^4)`` for u (..., 2) normalised coordinates -> (..., 2)."""
    r2 = np.sum(u * u, axis=-1, keepdims=True)
    return u * (1.0 + k1 * r2 + k2 * r2 * r2)


def undistort_normalised(ud: np.ndarray, k1: float, k2: float = 0.0) -> np.ndarray:
    """The u with ``distort_normalised(u) = ud`` for ud (..., 2), by fixed-point iterations
    (module docstring); NaN stays NaN. -> (..., 2)"""
    ud = np.asarray(ud, float)
    u = ud.copy()
    if k1 == 0.0 and k2 == 0.0:
        return u
    for _ in range(UNDISTORT_MAX_ITERATIONS):
        r2 = np.sum(u * u, axis=-1, keepdims=True)
        new = ud / (1.0 + k1 * r2 + k2 * r2 * r2)
        step = np.nanmax(np.abs(new - u)) if np.isfinite(new).any() else 0.0
        u = new
        if step < UNDISTORT_TOL:
            break
    return u


def _normalise(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Normalised coordinates K^-1 [x, 1] (first two) of pixels x (..., 2)."""
    K = np.asarray(K, float) / K[2, 2]
    v = (x[..., 1] - K[1, 2]) / K[1, 1]
    u = (x[..., 0] - K[0, 2] - K[0, 1] * v) / K[0, 0]
    return np.stack([u, v], axis=-1)


def _to_pixels(u: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels K [u, 1] (first two) of normalised u (..., 2)."""
    K = np.asarray(K, float) / K[2, 2]
    return np.stack([K[0, 0] * u[..., 0] + K[0, 1] * u[..., 1] + K[0, 2], K[1, 1] * u[..., 1] + K[1, 2]], axis=-1)


def undistort_pixels(x: np.ndarray, K: np.ndarray, k1: float, k2: float = 0.0) -> np.ndarray:
    """Distorted pixels x (..., 2) -> the pixels a pinhole camera K would have seen (..., 2):
    normalise by K, undistort (:func:`undistort_normalised`), back to pixels by K. NaN stays NaN."""
    return _to_pixels(undistort_normalised(_normalise(np.asarray(x, float), K), k1, k2), K)


def distort_pixels(x: np.ndarray, K: np.ndarray, k1: float, k2: float = 0.0) -> np.ndarray:
    """Pinhole pixels x (..., 2) -> the distorted pixels of the lens (K, k1, k2) (..., 2)."""
    return _to_pixels(distort_normalised(_normalise(np.asarray(x, float), K), k1, k2), K)
