"""Tests of the §7.1 synthetic scene generator."""

from __future__ import annotations

import time

import numpy as np
import pytest

from sfmcal.errors import SfmcalError
from sfmcal.synthetic import random_K, random_scene, two_squares


@pytest.mark.parametrize("lens,factor", [("wide", 0.2), ("medium", 0.6)])
def test_random_K_ranges(lens, factor):
    rng = np.random.default_rng(0)
    Ks = np.array([random_K(rng, (1000, 800), lens) for _ in range(2000)])
    fx, fy = Ks[:, 0, 0], Ks[:, 1, 1]
    # K11 = (1 +- 0.2) * factor * w ; K22 = (K11/(factor w) +- 1/20) * factor * h
    assert fx.min() >= 0.8 * factor * 1000 - 1e-9 and fx.max() <= 1.2 * factor * 1000 + 1e-9
    assert fx.max() - fx.min() > 0.35 * factor * 1000  # really spans the range
    ratio = fy / 800 - fx / 1000  # (+-1/20) * factor
    assert np.abs(ratio).max() <= factor / 20 + 1e-12
    assert np.abs(Ks[:, 0, 1]).max() <= 1000 / 25 + 1e-9
    assert np.abs(Ks[:, 0, 1]).max() > 0.9 * 1000 / 25
    assert np.all(np.abs(Ks[:, 0, 2] - 500) <= 150 + 1e-9)
    assert np.all(np.abs(Ks[:, 1, 2] - 400) <= 120 + 1e-9)
    assert np.all(Ks[:, 1, 0] == 0) and np.all(Ks[:, 2, :2] == 0) and np.all(Ks[:, 2, 2] == 1)


def test_random_K_bad_lens():
    with pytest.raises(SfmcalError):
        random_K(np.random.default_rng(0), lens="fisheye")


def test_two_squares_on_two_perpendicular_planes():
    pts = two_squares(np.random.default_rng(1), 500) + np.array([0.25, 0.5, 0.25])
    on_a = np.abs(pts[:, 2]) < 1e-12
    on_b = np.abs(pts[:, 0]) < 1e-12
    assert np.all(on_a | on_b)
    assert 150 < on_a.sum() < 350
    assert pts.min() >= 0.0 and pts.max() <= 1.0


@pytest.mark.parametrize("lens,width", [("wide", 170.0), ("medium", 240.0)])
def test_random_scene_constraints(lens, width):
    rng = np.random.default_rng(2)
    for _ in range(20):
        s = random_scene(rng, 5, lens=lens, object_width=width, noise=2.0, n_points=80)
        assert s.cameras.shape == (5, 3, 4) and s.tracks.shape == (5, 80, 2)
        # P = K [R | t], R orthonormal with det 1
        np.testing.assert_allclose(s.R @ np.swapaxes(s.R, 1, 2), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(s.R), 1.0, atol=1e-12)
        Xh = np.c_[s.points, np.ones(80)]
        proj = np.einsum("nij,mj->nmi", s.cameras, Xh)
        assert np.all(proj[..., 2] > 0)  # in front (K[2,2] = 1 so this is the depth)
        np.testing.assert_allclose(proj[..., :2] / proj[..., 2:], s.tracks_clean, atol=1e-9)
        assert np.all(s.tracks_clean >= 0) and np.all(s.tracks_clean <= 999)
        d = s.tracks_clean - s.tracks_clean.mean(axis=1, keepdims=True)
        assert np.all(np.sqrt((d**2).sum(-1).mean(-1)) >= width)
        noise = s.tracks - s.tracks_clean
        assert np.abs(noise).max() <= 2.0 and np.abs(noise).max() > 1.8
        # general motion: every pair rotates and translates
        for i in range(5):
            for j in range(i + 1, 5):
                c = (np.trace(s.R[i] @ s.R[j].T) - 1) / 2
                assert np.degrees(np.arccos(np.clip(c, -1, 1))) >= 5.0
                assert np.linalg.norm(s.centers[i] - s.centers[j]) >= 0.1


def test_random_scene_uniform_noise_rms():
    s = random_scene(np.random.default_rng(3), 10, noise=1.0, n_points=500)
    rms = np.sqrt(np.mean((s.tracks - s.tracks_clean) ** 2))
    assert abs(rms - 1 / np.sqrt(3)) < 0.01


def test_random_scene_given_K_and_reproducible():
    K = np.array([[300.0, 2.0, 480.0], [0, 310.0, 520.0], [0, 0, 1]])
    a = random_scene(np.random.default_rng(5), 3, K=K)
    b = random_scene(np.random.default_rng(5), 3, K=K)
    np.testing.assert_array_equal(a.K, K)
    np.testing.assert_array_equal(a.tracks, b.tracks)
    np.testing.assert_array_equal(a.tracks, a.tracks_clean)  # noise 0


def test_random_scene_impossible_width_raises():
    with pytest.raises(SfmcalError):
        random_scene(np.random.default_rng(0), 3, lens="medium", object_width=2000.0)


def test_random_scene_is_fast():
    rng = np.random.default_rng(7)
    t0 = time.perf_counter()
    for _ in range(50):
        random_scene(rng, 5, noise=1.0)
    assert (time.perf_counter() - t0) / 50 < 0.03  # typical is ~5 ms
