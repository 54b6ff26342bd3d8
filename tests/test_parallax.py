"""The plane + parallax test (sfmcal.epipolar.parallax_test) and the pairs it gives back to F: a
facade (a dominant plane with shallow relief) has parallax that GRIC's H hides; a pure rotation
and a planar scene have none."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.two_view import estimate_pair
from sfmcal.epipolar import PARALLAX_REPLICATES, parallax_test, plane_parallax_fundamental, sampson_distance
from sfmcal.linalg import rotation_about_axis

K = np.array([[1100.0, 0.0, 520.0], [0.0, 1090.0, 380.0], [0.0, 0.0, 1.0]])
SIZE = (1024, 768)
NOISE = 0.25  # px, per coordinate
N = 600


def _project(R, t, X):
    Y = X @ R.T + t
    return (Y[:, :2] / Y[:, 2:]) @ K[:2, :2].T + K[:2, 2]


def _pair(rng: np.random.Generator, kind: str, relief: float = 0.6, off_plane: float = 0.15, false: float = 0.15,
          noise: float = NOISE):
    """Matches of two views of a wall 6 m away (x, y in +-2.5 m): ``facade`` moves the camera
    0.5 m sideways and a share ``off_plane`` of the points stand 0.3-1 ``relief`` m in front of the
    wall (up to 10 % of the distance: 3-9 px of parallax); ``plane`` the same motion with no relief; ``rotation`` the same
    scene with the camera turned about its centre. Gaussian noise, and a share ``false`` of the
    matches replaced by random points. Returns (x_a, x_b, true x_b, which are off the plane)."""
    X = np.column_stack([rng.uniform(-2.5, 2.5, N), rng.uniform(-1.8, 1.8, N), np.full(N, 6.0)])
    off = np.zeros(N, bool)
    if kind == "facade":
        off[: int(off_plane * N)] = True
        X[off, 2] -= rng.uniform(0.3, 1.0, off.sum()) * relief
    R = rotation_about_axis(np.array([0.1, 1.0, 0.05]), np.radians(5))
    t = np.zeros(3) if kind == "rotation" else -R @ np.array([0.5, 0.05, 0.1])
    xa = _project(np.eye(3), np.zeros(3), X) + rng.normal(0, noise, (N, 2))
    xb_true = _project(R, t, X)
    xb = xb_true + rng.normal(0, noise, (N, 2))
    bad = rng.choice(N, int(false * N), replace=False)
    xb[bad] = rng.uniform([0, 0], SIZE, (len(bad), 2))
    good = np.ones(N, bool)
    good[bad] = False
    return xa, xb, xb_true, off & good, R, t


def test_a_facade_has_parallax_that_gric_gives_to_a_homography():
    """Relief of up to 10 % of the distance on 15 % of the points: GRIC prefers H (the depth of every
    match costs F more than the matches off the plane cost H), the test finds the parallax, and
    the pair is an F pair whose F is the scene's (the true correspondences on its epipolar lines
    to the noise) with the matches off the plane among its inliers."""
    rng = np.random.default_rng(4)
    xa, xb, xb_true, off, R, t = _pair(rng, "facade")
    g = estimate_pair(xa, xb, np.random.default_rng(1), SIZE)
    assert g.gric_H <= g.gric_F  # the case GRIC alone calls a homography
    assert g.parallax["significant"] and g.parallax["replicates"] == PARALLAX_REPLICATES
    assert g.model == "F"
    assert g.inliers[off].mean() > 0.9  # the parallax matches are F's inliers
    # the matches off the plane, image B's points exact, lie on F's epipolar lines to image A's
    # noise (a median Sampson distance below 3 sigma); under the wall's own F-less homography they
    # are 3-9 px off, so an F that missed the epipole would leave them there
    d = sampson_distance(g.F, xa[off], xb_true[off])
    assert np.median(d) < 3 * NOISE, np.median(d)


@pytest.mark.parametrize("kind", ["rotation", "plane"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_pure_rotation_or_a_planar_scene_has_no_parallax(kind, seed):
    """No parallax exists: the test does not find any (p > 0.005; on these fixed draws the
    sequential test stops early) and the pair stays a homography."""
    xa, xb, *_ = _pair(np.random.default_rng(100 + seed), kind)
    g = estimate_pair(xa, xb, np.random.default_rng(seed), SIZE)
    assert g.model == "H" and not g.parallax["significant"], g.parallax
    assert g.parallax["p_value"] > 1.0 / (PARALLAX_REPLICATES + 1)


def _null_p_values(n: int, noise: float) -> np.ndarray:
    """p-values of the test on ``n`` pairs without parallax (planar and rotation, alternately) under
    their true homographies, with ``noise`` px: at 0.6 px a fifth of the true matches fall beyond
    the 1.5 px threshold (short displacements), beside 10 % false matches (long ones)."""
    ps = []
    for s in range(n):
        rng = np.random.default_rng(1000 + s)
        xa, xb, _, _, R, t = _pair(rng, "rotation" if s % 2 else "plane", false=0.1, noise=noise)
        if s % 2:
            H = K @ R @ np.linalg.inv(K)  # the infinite homography of a pure rotation
        else:  # the wall's homography, H = K (R + t n^T / d) K^-1, n = (0, 0, 1), d = 6
            H = K @ (R + np.outer(t, [0.0, 0.0, 1.0]) / 6.0) @ np.linalg.inv(K)
        ps.append(parallax_test(xa, xb, H, rng).p_value)
    return np.array(ps)


def test_the_null_is_calibrated_under_no_parallax(monkeypatch):
    """Under the null (the matches off H are noise just beyond the threshold and false matches,
    neither with a preferred direction) the sequential p-value is valid: P(p <= alpha) <= alpha
    for alpha = 1/b (Besag & Clifford 1991). Over 80 planar and rotation pairs the share with
    p <= 0.2 is below 0.2 plus three binomial standard deviations. A null that gave every match
    another's endpoint (the lengths lost: noise just beyond the threshold then looks like
    parallax, since a short displacement supports a wide fan of epipoles) is not: it finds
    parallax in most of them."""
    import sfmcal.epipolar as ep

    bound = 0.2 + 3 * np.sqrt(0.2 * 0.8 / 80)
    ps = _null_p_values(80, 0.6)
    assert np.mean(ps <= 0.2) <= bound, np.mean(ps <= 0.2)
    monkeypatch.setattr(ep, "PARALLAX_SHORT", 0.0)  # every displacement counted long: endpoints shuffled
    wrong = _null_p_values(20, 0.6)
    assert np.mean(wrong <= 0.2) > bound, np.mean(wrong <= 0.2)


def test_plane_parallax_fundamental_is_the_scene_f():
    """F = [e']_x H (HZ Result 13.6) with H the wall's homography and e' = K t: every exact
    correspondence, on the wall or off it, satisfies x_b^T F x_a = 0."""
    rng = np.random.default_rng(7)
    R = rotation_about_axis(np.array([0.1, 1.0, 0.05]), np.radians(5))
    t = -R @ np.array([0.5, 0.05, 0.1])
    X = np.column_stack([rng.uniform(-2.5, 2.5, 50), rng.uniform(-1.8, 1.8, 50), rng.uniform(4.0, 6.0, 50)])
    a, b = _project(np.eye(3), np.zeros(3), X), _project(R, t, X)
    H = K @ (R + np.outer(t, [0.0, 0.0, 1.0]) / 6.0) @ np.linalg.inv(K)  # the plane z = 6
    F = plane_parallax_fundamental(H, K @ t)
    assert np.max(sampson_distance(F, a, b)) < 1e-9 * np.max(np.abs(K))
    assert np.max(sampson_distance(plane_parallax_fundamental(H, K @ t + [5.0, 0.0, 0.0]), a, b)) > 1e-2
