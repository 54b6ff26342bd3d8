"""Screw-transform manifolds pass through the truth (seed §3, §4.1, §4.4, §6.2-6.3, App. B-C.3)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.optimize import least_squares

import sfmcal
from sfmcal import screw
from sfmcal.conditioning import condition_fig31
from sfmcal.linalg import normalize
from sfmcal.manifolds import KruppaManifold, ModulusManifold, cell_centres, kruppa_vector
from sfmcal.parameterize import FundamentalSplit, a1_h2, algorithm_c, algorithm_c_printed

from truth import (general_truth, plane_at_infinity_after, projective_frame, random_metric_views,
                   rotation_about, transfocal_truth, turntable_truth)

seeds = st.integers(min_value=0, max_value=2**32 - 1)
PAIRS = [(0, 1), (0, 2), (1, 2)]


def three_view_scene(seed):
    rng = np.random.default_rng(seed)
    K, Rs, ts = random_metric_views(rng, 3)
    a_hat = rng.normal(size=3) * 0.5
    return rng, K, Rs, ts, a_hat, projective_frame(K, Rs, ts, a_hat)


def local_search(f, x0, target, lower, upper):
    """Least-squares polish of a grid point: min ||f(x) - target||."""
    res = least_squares(lambda x: f(*x) - target, x0, bounds=(lower, upper), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return res.x, np.linalg.norm(f(*res.x) - target)


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_modulus_manifold_of_every_pair_passes_through_the_plane_at_infinity(seed):
    _, K, Rs, ts, a_hat, P = three_view_scene(seed)
    for i, j in PAIRS:
        man = ModulusManifold(P[i], P[j])
        kappa, theta, _ = general_truth(man, K, Rs[i], ts[i], Rs[j], ts[j])
        # exactly on the manifold at the true (kappa, theta) ...
        assert np.linalg.norm(man(kappa, theta) - a_hat) < 1e-9 * max(1.0, np.linalg.norm(a_hat))
        # ... and found from the seed's 50x50 grid by a local search from the best grid point
        grid = man.grid(50, 50)
        dist = np.linalg.norm(grid - a_hat, axis=-1)
        ik, it = np.unravel_index(np.nanargmin(dist), dist.shape)
        x0 = [cell_centres(50)[ik], cell_centres(50, 0, np.pi)[it]]
        _, err = local_search(man, x0, a_hat, [0, 1e-6], [1, np.pi - 1e-6])
        assert err < 1e-6 * np.linalg.norm(a_hat)


def test_public_modulus_manifold_broadcasts_and_matches_the_class():
    _, K, Rs, ts, a_hat, P = three_view_scene(7)
    kappa = np.linspace(0.05, 0.95, 7)[:, None]
    theta = np.linspace(0.1, 3.0, 5)[None, :]
    pts = sfmcal.modulus_manifold(P[1], P[2], kappa, theta)
    assert pts.shape == (7, 5, 3)
    assert np.allclose(pts, ModulusManifold(P[1], P[2])(kappa, theta))
    # theta = 0 is outside the map: NaN, never an exception
    assert np.isnan(sfmcal.modulus_manifold(P[0], P[1], 0.5, 0.0)).all()
    # Psi(kappa, theta) = Psi(kappa, -theta) (NOTES.md)
    assert np.allclose(sfmcal.modulus_manifold(P[0], P[1], kappa, -theta), pts * 0 + sfmcal.modulus_manifold(P[0], P[1], kappa, theta))


@settings(max_examples=15, deadline=None)
@given(seeds)
def test_modulus_manifold_in_an_arbitrary_projective_basis(seed):
    """Algorithm D's general branch (i > 1 form) in a basis where no camera is [I | 0]."""
    rng, K, Rs, ts, a_hat, P = three_view_scene(seed)
    G = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    Pg = P @ G
    a_new = plane_at_infinity_after(G, a_hat)
    for i, j in PAIRS:
        man = ModulusManifold(Pg[i], Pg[j])
        kappa, theta, _ = general_truth(man, K, Rs[i], ts[i], Rs[j], ts[j])
        assert np.linalg.norm(man(kappa, theta) - a_new) < 1e-8 * max(1.0, np.linalg.norm(a_new))


def pixel_K(K):
    K_px = np.diag([600.0, 600.0, 1.0]) @ K
    K_px[:2, 2] += [500.0, 480.0]
    return K_px


K0_PX = np.array([[600.0, 0, 500], [0, 600.0, 500], [0, 0, 1]])


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_kruppa_manifold_passes_through_the_true_K(seed):
    rng, K, Rs, ts, a_hat, P = three_view_scene(seed)
    K_px = pixel_K(K)
    for i, j in PAIRS:
        d = screw.screw_decomposition(K_px, Rs[i], ts[i], Rs[j], ts[j])
        F = screw.fundamental_from_screw(d.K, d.R, d.theta, d.gamma) * rng.uniform(-5, 5)
        man = KruppaManifold(F, K0=K0_PX)
        kappa, theta, gamma = general_truth(man, K_px, Rs[i], ts[i], Rs[j], ts[j])
        assert np.allclose(man.calibration(kappa, theta, gamma), K_px, rtol=1e-9, atol=1e-9 * 600)
        assert np.allclose(man(kappa, theta, gamma), kruppa_vector(K_px), atol=1e-12)
        # the public function is the class: equal, NaN included (without K0 this point can sit on
        # the default chart's singular set: seed 3996 gives NaN from both on an Intel Xeon's BLAS)
        assert np.allclose(sfmcal.kruppa_manifold(F, kappa, theta, gamma),
                           KruppaManifold(F)(kappa, theta, gamma), atol=1e-12, equal_nan=True)


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_kruppa_manifold_true_K_is_found_from_a_30_cube_grid(seed):
    """The grid of §5.1 samples the manifold finely enough that local searches from its best
    points reach K (the 3-manifold folds near K in R^5: several starts are needed)."""
    rng, K, Rs, ts, a_hat, P = three_view_scene(seed)
    K_px = pixel_K(K)
    target = kruppa_vector(K_px)
    for i, j in PAIRS:
        d = screw.screw_decomposition(K_px, Rs[i], ts[i], Rs[j], ts[j])
        man = KruppaManifold(screw.fundamental_from_screw(d.K, d.R, d.theta, d.gamma), K0=K0_PX)
        k, t, g = cell_centres(30), cell_centres(30, 0, np.pi), np.linspace(0.02, 3.5, 30)
        grid = man(k[:, None, None], t[None, :, None], g[None, None, :])
        dist = np.linalg.norm(grid - target, axis=-1).ravel()
        best = np.argsort(np.where(np.isfinite(dist), dist, np.inf))[:20]
        errs = []
        for flat in best:
            idx = np.unravel_index(flat, grid.shape[:-1])
            x0 = [k[idx[0]], t[idx[1]], g[idx[2]]]
            errs.append(local_search(man, x0, target, [0, 1e-6, 1e-6], [1, np.pi - 1e-6, 50])[1])
            if errs[-1] < 1e-6:
                break
        assert min(errs) < 1e-6


def test_public_kruppa_manifold_shape_and_symmetry():
    _, K, Rs, ts, _, _ = three_view_scene(3)
    d = screw.screw_decomposition(K, Rs[0], ts[0], Rs[1], ts[1])
    F = screw.fundamental_from_screw(d.K, d.R, d.theta, d.gamma)
    k = np.linspace(0.1, 0.9, 4)[:, None, None]
    t = np.linspace(0.2, 3.0, 3)[None, :, None]
    g = np.linspace(-2, 2, 5)[None, None, :]
    out = sfmcal.kruppa_manifold(F, k, t, g)
    assert out.shape == (4, 3, 5, 5)
    # sign flips of theta and gamma flip columns of H = K R, not K (so theta in [0, pi], gamma >= 0 suffice)
    assert np.allclose(sfmcal.kruppa_manifold(F, k, -t, -g), out, equal_nan=True)
    # first five entries of K/||K|| with K33 >= 0 recovering a unit-norm K
    finite = np.isfinite(out).all(-1)
    assert np.all(np.sum(out[finite] ** 2, axis=-1) < 1.0)


@settings(max_examples=20, deadline=None)
@given(seeds)
def test_turntable_and_transfocal_manifolds_pass_through_the_truth(seed):
    rng = np.random.default_rng(seed)
    K, Rs, ts = random_metric_views(rng, 3)
    w = normalize(rng.normal(size=3))
    Rd = rotation_about(w, rng.uniform(0.4, 2.6))
    Rs[1], ts[1] = Rd, (np.eye(3) - Rd) @ rng.normal(size=3)  # pair (0,1): turntable
    w2 = normalize(rng.normal(size=3))
    Rd2 = rotation_about(w2, rng.uniform(0.4, 2.6))
    Rs[2], ts[2] = Rd2, rng.uniform(0.3, 2.0) * w2  # pair (0,2): transfocal (axis through C_0 = 0)
    a_hat = rng.normal(size=3) * 0.5
    P = projective_frame(K, Rs, ts, a_hat)

    d = screw.screw_decomposition(K, Rs[0], ts[0], Rs[1], ts[1])
    assert d.motion_class == "turntable"
    man = ModulusManifold(P[0], P[1], motion="turntable")
    kappa, theta, gamma_p = turntable_truth(man, d)
    assert np.linalg.norm(man(kappa, theta) - a_hat) < 1e-8
    kman = KruppaManifold(screw.fundamental_turntable(d.K, d.R, d.theta) * 3.0, motion="turntable")
    kappa, theta, gamma_p = turntable_truth(kman, d)
    assert np.allclose(kman.calibration(kappa, theta, gamma_p), K, atol=1e-9)

    d = screw.screw_decomposition(K, Rs[0], ts[0], Rs[2], ts[2])
    assert d.motion_class == "transfocal"
    man = ModulusManifold(P[0], P[2], motion="transfocal")
    k1, k2, theta, gamma_p = transfocal_truth(man, d)
    assert np.linalg.norm(man(k1, k2, theta) - a_hat) < 1e-8
    kman = KruppaManifold(screw.fundamental_transfocal(d.K, d.R, d.theta) * -0.7, motion="transfocal")
    k1, k2, theta, gamma_p = transfocal_truth(kman, d)
    assert np.allclose(kman.calibration(k1, k2, theta, gamma_p), K, atol=1e-9)


@settings(max_examples=20, deadline=None)
@given(seeds)
def test_algorithm_c_by_elimination_equals_the_printed_system(seed):
    _, K, Rs, ts, a_hat, P = three_view_scene(seed)
    man = ModulusManifold(P[1], P[2])
    kappa = np.linspace(0.02, 0.98, 9)[:, None]
    theta = np.linspace(0.1, 3.0, 9)[None, :]
    part = man._a1_part(kappa)
    _, h2 = a1_h2(man.split, part, theta)
    l12 = np.cross(part.h1u, h2)
    fast = algorithm_c(man.split, part.h3u, l12, theta)
    ref = algorithm_c_printed(man.split, part.h3u, l12, theta)
    scale = np.linalg.norm(ref, axis=(-2, -1), keepdims=True)
    rel = np.abs(fast - ref) / scale
    # both solve the same consistent system; near-degenerate grid points (a nearly singular
    # 6x5 system) lose digits in the SVD of the printed form
    assert np.nanmedian(rel) < 1e-10 and np.nanmax(rel) < 1e-5
    # every H^inf of the manifold is conjugate to a rotation by theta (the modulus constraint)
    ev = np.abs(np.linalg.eigvals(fast))
    assert np.nanmedian(ev.max(-1) - ev.min(-1)) < 1e-9
    assert np.allclose(np.trace(fast, axis1=-2, axis2=-1), 1 + 2 * np.cos(theta), atol=1e-6)


def test_kappa_conditioning_spaces_h3_evenly_and_inverts():
    _, K, Rs, ts, a_hat, P = three_view_scene(11)
    man = ModulusManifold(P[0], P[1])
    cond = man.conditioning
    gaps = cond.spacing(50)
    assert gaps.std() / gaps.mean() < 0.02  # Fig. 31's goal: evenly spaced h3_
    u = np.linspace(0.01, 0.99, 33)
    assert np.allclose(cond.kappa01_of_raw(cond.raw_kappa(u)), u, atol=1e-9)
    # the raw parameterisation of Eq. 40 is far from even: the conditioning is doing work
    split = cond.split
    raw = np.linspace(-20, 20, 50)
    h3 = normalize(np.stack([np.linalg.solve(k * np.eye(3) - split.M, split.e) for k in raw]))
    d_raw = np.minimum(np.linalg.norm(np.diff(h3, axis=0), axis=1), np.linalg.norm(h3[1:] + h3[:-1], axis=1))
    assert d_raw.std() / d_raw.mean() > 0.5
    # Eq. 40 and the conic form of the conditioning give the same h3_ directions
    assert np.allclose(np.abs(np.einsum("ij,ij->i", h3, cond.h3(np.arctan2(cond.scale, raw)))), 1.0, atol=1e-9)


def test_fig31_conditioning_algorithm_evens_the_spacing():
    _, K, Rs, ts, a_hat, P = three_view_scene(12)
    split = FundamentalSplit.of(ModulusManifold(P[0], P[1]).split.F)
    def f(k):  # sign-free embedding u u^T of the projective h3_ direction (Eq. 40)
        u = normalize(np.stack([np.linalg.solve(x * np.eye(3) - split.M, split.e) for x in k]))
        return np.einsum("ni,nj->nij", u, u).reshape(len(k), 9)

    k0 = np.linspace(-10, 10, 20)
    k = condition_fig31(f, -10.0, 10.0, n=20, iterations=3000, rng=np.random.default_rng(0))
    spread = lambda kk: (lambda d: d.std() / d.mean())(np.linalg.norm(np.diff(f(kk), axis=0), axis=1))
    assert k[0] == -10 and k[-1] == 10 and np.all(np.diff(k) > 0)
    assert spread(k) < 0.5 * spread(k0)
