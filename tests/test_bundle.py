"""The metric bundle adjustment (sfmcal/bundle.py) and its Levenberg–Marquardt core (sfmcal/lm.py)."""

import numpy as np
import pytest

from sfmcal.bundle import bundle_adjust, project, project_with_jacobian
from sfmcal.linalg import rotation_about_axis
from sfmcal.lm import robust_cost, schur_lm
from sfmcal.synthetic import random_scene


def _scene(seed, noise=0.0, n_views=5):
    return random_scene(np.random.default_rng(seed), n_views=n_views, noise=noise)


@pytest.mark.parametrize("skew,k1,k2", [(False, False, False), (True, False, False), (True, True, False),
                                         (True, True, True), (False, True, True)])
def test_analytic_jacobian_matches_finite_differences(skew, k1, k2):
    rng = np.random.default_rng(4)
    L = 7
    K = np.array([[800.0, 3.0 if skew else 0.0, 320.0], [0, 780.0, 250.0], [0, 0, 1]])
    kk = 0.05 if k1 else 0.0
    k2v = -0.03 if k2 else 0.0
    R = np.stack([rotation_about_axis(rng.normal(size=3), rng.uniform(0, 1)) for _ in range(L)])
    t = rng.normal(size=(L, 3)) + [0, 0, 6]
    X = rng.normal(size=(L, 3))
    x, Jg, Jc, Jp = project_with_jacobian(K, kk, R, t, X, skew, k1, k2=k2v, refine_k2=k2)

    def fd(K, kk, R, t, X, with_jacobian):  # the model at the same k2 throughout
        return project_with_jacobian(K, kk, R, t, X, with_jacobian=with_jacobian, k2=k2v)
    h = 1e-6
    # intrinsics
    names = [(0, 0), (1, 1), (0, 2), (1, 2)] + ([(0, 1)] if skew else [])
    for j, ij in enumerate(names):
        K2 = K.copy()
        K2[ij] += h
        num = (fd(K2, kk, R, t, X, with_jacobian=False) - x) / h
        np.testing.assert_allclose(Jg[:, :, j], num, atol=1e-4)
    if k1:
        num = (fd(K, kk + h, R, t, X, with_jacobian=False) - x) / h
        np.testing.assert_allclose(Jg[:, :, len(names)], num, rtol=1e-4, atol=1e-3)
    if k2:  # d x / d k2 = K[:2, :2] u r^4, exactly linear in k2: forward differences are exact to rounding
        num = (project_with_jacobian(K, kk, R, t, X, with_jacobian=False, k2=k2v + h) - x) / h
        np.testing.assert_allclose(Jg[:, :, -1], num, rtol=1e-4, atol=1e-3)
    for j in range(3):  # left rotation update, translation, point
        w = np.zeros(3)
        w[j] = h
        Rw = rotation_about_axis(w, h) @ R
        np.testing.assert_allclose(Jc[:, :, j], (fd(K, kk, Rw, t, X, with_jacobian=False) - x) / h,
                                   rtol=1e-4, atol=1e-3)
        t2 = t.copy()
        t2[:, j] += h
        np.testing.assert_allclose(Jc[:, :, 3 + j], (fd(K, kk, R, t2, X, with_jacobian=False) - x) / h,
                                   rtol=1e-4, atol=1e-3)
        X2 = X.copy()
        X2[:, j] += h
        np.testing.assert_allclose(Jp[:, :, j], (fd(K, kk, R, t, X2, with_jacobian=False) - x) / h,
                                   rtol=1e-4, atol=1e-3)
    assert np.allclose(project(K, kk, R, t, X, k2=k2v)[0], x)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noiseless_adjustment_returns_the_truth(seed):
    s = _scene(seed)
    rng = np.random.default_rng(seed)
    K0 = s.K.copy()
    K0[0, 0] *= 1.03
    K0[1, 1] *= 0.98
    K0[0, 2] += 6.0
    K0[1, 2] -= 4.0
    K0[0, 1] += 2.0
    X0 = s.points + rng.normal(0.0, 0.01, s.points.shape)
    ba = bundle_adjust(K0, s.R, s.t, X0, s.tracks, refine_skew=True)
    assert ba.rms_before > 1.0
    assert ba.rms_after < 1e-6
    assert ba.converged and 0 < ba.iterations < 100
    capped = bundle_adjust(K0, s.R, s.t, X0, s.tracks, refine_skew=True, max_nfev=1)
    assert not capped.converged and capped.iterations == 1
    np.testing.assert_allclose(ba.K, s.K, atol=1e-5)
    # the gauge: the first camera does not move
    np.testing.assert_allclose(ba.R[0], s.R[0], atol=1e-12)
    np.testing.assert_allclose(ba.t[0], s.t[0], atol=1e-12)


def test_skew_is_held_unless_asked():
    s = _scene(5)
    K0 = s.K.copy()
    K0[0, 1] = 0.0
    ba = bundle_adjust(K0, s.R, s.t, s.points, s.tracks, refine_skew=False)
    assert ba.K[0, 1] == 0.0
    assert ba.rms_after > 1e-3  # the scene has a skew, so holding it at 0 leaves a residual


def test_huber_loss_and_outlier_removal_survive_gross_errors():
    s = _scene(7, noise=0.5)
    rng = np.random.default_rng(7)
    tracks = s.tracks.copy()
    bad = rng.random(tracks.shape[:2]) < 0.05
    tracks[bad] += rng.uniform(20.0, 60.0, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
    K0 = s.K.copy()
    K0[0, 0] *= 1.02
    clean = bundle_adjust(K0, s.R, s.t, s.points, s.tracks, refine_skew=True)
    ba = bundle_adjust(K0, s.R, s.t, s.points, tracks, refine_skew=True, loss="huber", f_scale=1.5,
                       outlier_threshold=4.0)
    rejected = ~ba.inliers
    assert (rejected & bad).sum() >= 0.9 * bad.sum()  # the corrupted observations are rejected
    assert (rejected & ~bad).sum() <= 0.01 * (~bad).sum()  # and hardly any good one
    err = lambda K: np.abs(K - s.K).max()
    assert err(ba.K) < 2.0 * err(clean.K) + 0.05
    plain = bundle_adjust(K0, s.R, s.t, s.points, tracks, refine_skew=True)
    assert np.abs(plain.K - s.K).max() > 10 * np.abs(ba.K - s.K).max()


@pytest.mark.parametrize("seed", [3, 7])
def test_with_an_outlier_bound_the_second_round_converges_fully(seed, monkeypatch):
    """With an outlier bound the first round stops on the chi-square rule (it only decides the
    outliers); the second round then runs even when it dropped nothing, and ends where one fully
    converged adjustment ends: within 0.005 sigma of its fx, fy, cx, cy (its covariance), where the
    first round alone is 0.026 and 0.09 sigma away on these scenes (so the check can fail)."""
    import sfmcal.bundle as bundle

    s = _scene(seed, noise=1.0)
    K0 = s.K.copy()
    K0[0, 0] *= 1.05
    K0[0, 2] += 15.0
    opts = dict(loss="huber", f_scale=3.0)
    rounds = _recording(monkeypatch, "_adjust_round", "chi2_tol")
    two = bundle_adjust(K0, s.R, s.t, s.points, s.tracks, outlier_threshold=1e6, **opts)
    assert rounds == [bundle.NEGLIGIBLE_CHI2, 0.0] and two.inliers.sum() == np.isfinite(s.tracks[..., 0]).sum()
    full = bundle_adjust(K0, s.R, s.t, s.points, s.tracks, covariance=True, **opts)
    first = bundle_adjust(K0, s.R, s.t, s.points, s.tracks, chi2_tol=bundle.NEGLIGIBLE_CHI2, **opts)
    q = lambda b: np.array([b.K[0, 0], b.K[1, 1], b.K[0, 2], b.K[1, 2]])
    sd = np.sqrt(np.diag(full.q_covariance))[:4]
    assert np.max(np.abs(q(two) - q(full)) / sd) < 0.005
    assert np.max(np.abs(q(first) - q(full)) / sd) > 0.02
    # with the caller's own chi-square rule, as before: one round when it drops nothing; without a
    # bound, one round converged fully
    rounds.clear()
    bundle_adjust(K0, s.R, s.t, s.points, s.tracks, outlier_threshold=1e6, chi2_tol=bundle.NEGLIGIBLE_CHI2, **opts)
    bundle_adjust(K0, s.R, s.t, s.points, s.tracks, **opts)
    assert rounds == [bundle.NEGLIGIBLE_CHI2, 0.0]


def test_schur_lm_solves_a_small_separable_problem():
    """Points seen by 'cameras' that are 2-D offsets, with one global scale: r = g * p + c - obs."""
    rng = np.random.default_rng(0)
    n_cams, n_pts = 4, 30
    g_true, c_true, p_true = 1.7, rng.normal(size=(n_cams, 2)), rng.normal(size=(n_pts, 3))
    ci, pj = np.meshgrid(np.arange(n_cams), np.arange(n_pts), indexing="ij")
    ci, pj = ci.ravel(), pj.ravel()
    M = rng.normal(size=(n_cams, 2, 3))  # camera c sees point p through M_c

    def model(state):
        g, c, p = state
        return g[0] * np.einsum("lij,lj->li", M[ci], p[pj]) + c[ci]

    obs = model((np.array([g_true]), c_true, p_true))

    def evaluate(state, jac):
        r = model(state) - obs
        if not jac:
            return r
        g, _, p = state
        Jg = np.einsum("lij,lj->li", M[ci], p[pj])[:, :, None]
        Jc = np.broadcast_to(np.eye(2), (len(ci), 2, 2))
        return r, Jg, Jc, g[0] * M[ci]

    def update(state, dg, dc, dp):
        return state[0] + dg, state[1] + dc, state[2] + dp

    fixed = np.zeros(1 + 2 * n_cams, bool)
    fixed[:5] = True  # the gauge: g (scale of p) and the offsets of cameras 0, 1 (a shift of p)
    c0 = c_true.copy()
    c0[2:] += 0.3
    start = (np.array([g_true]), c0, p_true + 0.2 * rng.normal(size=p_true.shape))
    out = schur_lm(evaluate, update, start, ci, pj, 1, 2, n_cams, n_pts, fixed=fixed)
    assert out.converged and out.cost < 1e-18
    np.testing.assert_allclose(out.state[1], c_true, atol=1e-9)
    np.testing.assert_allclose(out.state[2], p_true, atol=1e-9)
    assert robust_cost(np.array([[3.0, 4.0]]), "huber", 1.0) == pytest.approx(2 * 5 - 1)


@pytest.mark.parametrize("n_global", [0, 3])
def test_camera_block_is_the_normal_matrix_of_the_dense_jacobian(n_global):
    """U = J^T J of the camera-side Jacobian, by one product per camera (sfmcal.lm._Layout), for
    observations in no particular order and a camera that observes nothing: every entry within the
    rounding bound of two sums of 2L products, 2 gamma_2L (|J|^T |J|) (Higham, Accuracy and
    Stability of Numerical Algorithms, §3.1)."""
    from sfmcal.lm import _Layout

    rng = np.random.default_rng(5)
    L, n_cams, n_cam_params, n_points = 400, 6, 4, 50
    ci = rng.choice([0, 1, 2, 4, 5], size=L)  # camera 3 observes nothing
    pj = rng.integers(0, n_points, L)
    A = rng.normal(size=(L, 2, n_global + n_cam_params)) * rng.uniform(0.1, 10, size=(L, 1, 1))
    lay = _Layout(ci, pj, n_global, n_cam_params, n_cams, n_points)
    J = np.zeros((2 * L, lay.nc))
    for o in range(L):  # the dense Jacobian, one observation at a time
        J[2 * o:2 * o + 2, lay.ccols[o]] = A[o]
    bound = 2 * (2 * L * np.finfo(float).eps) / (1 - 2 * L * np.finfo(float).eps) * (np.abs(J).T @ np.abs(J))
    U = lay.camera_block(A)
    assert np.all(np.abs(U - J.T @ J) <= bound)
    assert np.all(U[:, n_global + 3 * n_cam_params:n_global + 4 * n_cam_params] == 0)


@pytest.mark.parametrize("n_global", [0, 2])
def test_schur_product_is_the_dense_w_v_inverse_w_transpose(n_global, monkeypatch):
    """sum_p W_p V_p^-1 W_p^T by camera-pair products (sfmcal.lm._Layout.schur_product) equals the
    dense (nc x 3P) matrices' G W^T, for observations in no order, points seen by one to all
    cameras and a camera that observes nothing; within 2 gamma_n (|G| |W|^T), n = 3 L the longest
    sum (Higham §3.1)."""
    from sfmcal.lm import _Layout

    rng = np.random.default_rng(6)
    n_cams, n_cam_params, n_points = 5, 3, 40
    ci, pj = [], []
    for p in range(n_points):  # point p seen by 1 + p % 4 of cameras 0, 1, 2, 4
        cams = rng.choice([0, 1, 2, 4], size=1 + p % 4, replace=False)
        ci += list(cams)
        pj += [p] * len(cams)
    shuffle = rng.permutation(len(ci))
    ci, pj = np.array(ci)[shuffle], np.array(pj)[shuffle]
    L, q = len(ci), n_global + n_cam_params
    Wo = rng.normal(size=(L, q, 3))
    M = rng.normal(size=(n_points, 3, 3))
    V = M @ np.swapaxes(M, 1, 2) + 0.1 * np.eye(3)  # symmetric positive definite, as J_p^T J_p
    G = Wo @ np.linalg.inv(V)[pj]  # W V^-1 (what makes the product symmetric)
    lay = _Layout(ci, pj, n_global, n_cam_params, n_cams, n_points)
    Gm = np.zeros((lay.nc, 3 * n_points))
    Wm = np.zeros((lay.nc, 3 * n_points))
    for o in range(L):  # the dense matrices, one observation at a time (global rows summed)
        Gm[lay.ccols[o], 3 * pj[o]:3 * pj[o] + 3] += G[o]
        Wm[lay.ccols[o], 3 * pj[o]:3 * pj[o] + 3] += Wo[o]
    eps = np.finfo(float).eps * 3 * L
    bound = 2 * eps / (1 - eps) * (np.abs(Gm) @ np.abs(Wm).T) + 1e-300
    S = lay.schur_product(G, Wo)
    assert np.all(np.abs(S - Gm @ Wm.T) <= bound)
    cam3 = slice(n_global + 3 * n_cam_params, n_global + 4 * n_cam_params)
    assert np.all(S[cam3] == 0) and np.all(S[:, cam3] == 0)
    # gathered in chunks of a few observation pairs (memory): the same products, bit for bit
    from sfmcal import lm

    monkeypatch.setattr(lm, "PAIR_CHUNK", 5)
    small = _Layout(ci, pj, n_global, n_cam_params, n_cams, n_points)
    assert len(small.pair_chunks) > len(lay.pair_chunks) and np.array_equal(small.schur_product(G, Wo), S)
    # the layout's gather buffers are reused: a second product on other data owes nothing to the first
    # (doubling is exact in binary floating point, so the product doubles bit for bit)
    assert np.array_equal(lay.schur_product(2.0 * G, Wo), 2.0 * S)
    assert np.array_equal(small.schur_product(G, 2.0 * Wo), 2.0 * S)


def test_square_pixels_and_a_held_principal_point_are_kept_and_reach_the_truth():
    """The assumptions of a critical motion (sfmcal.constrained): one focal length, (cx, cy) held."""
    s = random_scene(np.random.default_rng(11), 5, lens="wide", n_points=150,
                     K=np.array([[230.0, 0.0, 490.0], [0.0, 230.0, 515.0], [0.0, 0.0, 1.0]]))
    K0 = s.K.copy()
    K0[0, 0] *= 1.04
    K0[1, 1] *= 1.01
    ba = bundle_adjust(K0, s.R, s.t, s.points, s.tracks, square_pixels=True, fix_principal_point=True)
    assert ba.K[0, 0] == ba.K[1, 1] and ba.K[0, 1] == 0.0
    assert tuple(ba.K[:2, 2]) == (490.0, 515.0)  # held exactly
    assert ba.rms_after < 1e-6 and abs(ba.K[0, 0] - 230.0) < 1e-5  # the truth has these constraints
    # with a wrong held principal point the focal length cannot reach zero residual
    K1 = K0.copy()
    K1[0, 2] += 20.0
    off = bundle_adjust(K1, s.R, s.t, s.points, s.tracks, square_pixels=True, fix_principal_point=True)
    assert off.K[0, 2] == 510.0 and off.rms_after > 1e-2


def _heteroscedastic(seed, n_views=6, n_points=300):
    """A scene whose observations have a noise sigma_i known per observation: sizes s_i uniform in
    log between 1.8 and 16 px, sigma_i = 0.03 s_i (Gaussian, per component)."""
    s = random_scene(np.random.default_rng(seed), n_views=n_views, n_points=n_points, lens="medium")
    rng = np.random.default_rng(seed + 100)
    size = np.exp(rng.uniform(np.log(1.8), np.log(16.0), s.tracks.shape[:2]))
    sigma = 0.03 * size
    tracks = s.tracks + rng.normal(size=s.tracks.shape) * sigma[..., None]
    return s, tracks, size, sigma


def _recording(monkeypatch, name: str, key: str) -> list:
    """Wrap ``sfmcal.bundle.<name>`` so that each call appends its keyword ``key`` (None if absent)."""
    import sfmcal.bundle as bundle

    seen = []
    orig = getattr(bundle, name)

    def recorded(*args, **kwargs):
        seen.append(kwargs.get(key))
        return orig(*args, **kwargs)

    monkeypatch.setattr(bundle, name, recorded)
    return seen


def _with_gross_errors(seed):
    """:func:`_heteroscedastic` with 4 % of the observations moved by 8-30 px per coordinate, and K0 off
    the truth by 3 % and 2 %: (scene, tracks, sigma (n, m), bad (n, m), K0)."""
    s, tracks, _, sigma = _heteroscedastic(seed)
    rng = np.random.default_rng(seed)
    bad = rng.random(tracks.shape[:2]) < 0.04
    tracks[bad] += rng.uniform(8.0, 30.0, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
    return s, tracks, sigma, bad, s.K * np.array([[1.03, 1, 1], [0, 0.98, 1], [0, 0, 1]])


def test_constant_weights_change_nothing_and_a_zero_weight_removes_an_observation():
    s, tracks, _, _ = _heteroscedastic(0)
    K0 = s.K * np.array([[1.02, 1, 1], [0, 0.99, 1], [0, 0, 1]])
    plain = bundle_adjust(K0, s.R, s.t, s.points, tracks, refine_skew=True)
    scaled = bundle_adjust(K0, s.R, s.t, s.points, tracks, weights=np.full(tracks.shape[:2], 3.0), refine_skew=True)
    # the same minimiser (the cost is scaled by 9): agreement to the LM's stopping tolerance
    # (K_XTOL = 1e-6 of fx + fy per step, a few steps)
    tol = 1e-5 * (s.K[0, 0] + s.K[1, 1])
    np.testing.assert_allclose(scaled.K, plain.K, atol=tol)
    assert scaled.rms_after == pytest.approx(plain.rms_after, rel=1e-6)  # rms is unweighted
    # a gross error with a weight of 1e-9 is as good as absent
    bad = tracks.copy()
    bad[2, 5] += [300.0, -250.0]
    w = np.ones(tracks.shape[:2])
    w[2, 5] = 1e-9
    gone = tracks.copy()
    gone[2, 5] = np.nan
    a = bundle_adjust(K0, s.R, s.t, s.points, bad, weights=w, refine_skew=True)
    b = bundle_adjust(K0, s.R, s.t, s.points, gone, refine_skew=True)
    np.testing.assert_allclose(a.K, b.K, atol=tol)
    with pytest.raises(ValueError, match="weights"):
        bundle_adjust(K0, s.R, s.t, s.points, tracks, weights=-w)


def test_weighted_residual_variance_is_that_of_a_unit_weight_observation():
    """Weights sigma_ref / sigma_i whiten the noise: SSR / dof of the weighted fit estimates sigma_ref^2
    (HZ §A6.1), and intrinsics_covariance of a weighted BA is whitened by the same weights."""
    from sfmcal.metric import intrinsics_covariance

    s, tracks, size, sigma = _heteroscedastic(1)
    sigma_ref = float(np.median(sigma))
    ba = bundle_adjust(s.K, s.R, s.t, s.points, tracks, weights=sigma_ref / sigma, refine_skew=True)
    cov, ssr, dof = intrinsics_covariance(ba, tracks, refine_skew=True)
    # SSR / sigma_ref^2 ~ chi-square(dof): 5 standard deviations (sqrt(2 dof)) either side
    z = (ssr / sigma_ref**2 - dof) / np.sqrt(2 * dof)
    assert abs(z) < 5, z
    unweighted = bundle_adjust(s.K, s.R, s.t, s.points, tracks, refine_skew=True)
    _, ssr_u, _ = intrinsics_covariance(unweighted, tracks, refine_skew=True)
    # the unweighted residuals are those of the raw sigma_i, whose mean square is far above sigma_ref^2
    assert ssr_u / dof > 1.5 * sigma_ref**2
    assert np.all(np.diag(cov) > 0)


def test_a_rerun_near_the_optimum_starts_with_less_damping_and_ends_at_the_same_k():
    """The reweighted rerun of a converged adjustment (the metric stage's FGLS step) started with
    LAM0_NEAR reaches the minimiser LAM0_GUESS reaches, in no more iterations. Each run stops when
    its last step moves K by less than K_XTOL (fx + fy); LM converging linearly at a rate of 0.9 or
    better leaves at most ten such steps to go, so the two stopping points agree to 2 x 10 K_XTOL
    (fx + fy) (0.03 px here)."""
    from sfmcal.bundle import K_XTOL, LAM0_GUESS, LAM0_NEAR

    s, tracks, _, sigma = _heteroscedastic(2)
    K0 = s.K * np.array([[1.03, 1, 1], [0, 0.98, 1], [0, 0, 1]])
    first = bundle_adjust(K0, s.R, s.t, s.points, tracks, refine_skew=True, loss="huber", f_scale=1.0)
    w = float(np.median(sigma)) / sigma
    runs = {lam0: bundle_adjust(first.K, first.R, first.t, first.points, tracks, refine_skew=True, loss="huber",
                                f_scale=1.0, weights=w, lam0=lam0) for lam0 in (LAM0_GUESS, LAM0_NEAR)}
    guess, near = runs[LAM0_GUESS], runs[LAM0_NEAR]
    assert guess.converged and near.converged
    assert near.iterations <= guess.iterations
    np.testing.assert_allclose(near.K, guess.K, atol=2 * 10 * K_XTOL * (s.K[0, 0] + s.K[1, 1]))


@pytest.mark.parametrize("seed", [2, 5])
def test_a_reweighting_decides_the_outliers_at_its_start_and_adjusts_once(seed, monkeypatch):
    """``outliers_at_start``: a reweighted adjustment that starts at a robust optimum of the same
    tracks (outliers removed) decides the outliers by the errors at its start under the new weights
    and runs one round (no first round that re-admits them). It rejects the planted gross errors as
    the two-round adjustment does, and ends within a quarter sigma of it in fx, fy, cx, cy (its
    covariance), in fewer iterations. The two decide at different states (the first round's optimum
    is pulled towards the re-admitted errors), so an observation near the bound may go either way:
    measured here, 17 and 2 of ~1 730 observations decided differently, and K 0.074 and 0.014 sigma
    apart; the iterations 3 against 39 and 17."""
    import sfmcal.bundle as bundle

    s, tracks, sigma, bad, K0 = _with_gross_errors(seed)
    opts = dict(refine_skew=True, loss="huber", f_scale=1.0, outlier_threshold=3.0)
    first = bundle_adjust(K0, s.R, s.t, s.points, tracks, **opts)
    w = float(np.median(sigma)) / sigma
    nfev = _recording(monkeypatch, "_adjust_round", "max_nfev")
    start = dict(K=first.K, R=first.R, t=first.t, points=first.points, tracks=tracks, weights=w,
                 lam0=bundle.LAM0_NEAR, covariance=True, **opts)
    two = bundle_adjust(**start)
    assert nfev == [100, 100]
    nfev.clear()
    once = bundle_adjust(**start, outliers_at_start=True)
    assert nfev[0] == 0 and len(nfev) == 2 and once.converged
    for ba in (two, once):
        rejected = ~ba.inliers & np.isfinite(tracks[..., 0])
        assert (rejected & bad).sum() >= 0.9 * bad.sum()
        assert (rejected & ~bad).sum() <= 0.02 * (~bad).sum()
    q = lambda b: np.array([b.K[0, 0], b.K[1, 1], b.K[0, 2], b.K[1, 2]])
    sd = np.sqrt(np.diag(two.q_covariance))[:4]
    assert np.max(np.abs(q(once) - q(two)) / sd) < 0.25
    assert once.iterations < two.iterations


@pytest.mark.parametrize("seed", [2, 5])
def test_the_first_round_stops_once_its_outliers_settle(seed, monkeypatch):
    """With an outlier bound, the first round's LM gets the bound's decision (which weighted
    residuals exceed it) and stops once that has settled; the second round gets none and converges
    fully. On these scenes the outliers are the same as when the first round converges fully, so
    the second rounds reach the same minimum: within 0.005 sigma (fx, fy, cx, cy; the LM's
    tolerance, as in the test above), in fewer iterations (measured: 8 against 11 and 10)."""
    import sfmcal.bundle as bundle

    s, tracks, _, bad, K0 = _with_gross_errors(seed)
    opts = dict(refine_skew=True, loss="huber", f_scale=1.0, outlier_threshold=3.0)
    orig = bundle.schur_lm
    decisions = _recording(monkeypatch, "schur_lm", "decision")
    ba = bundle_adjust(K0, s.R, s.t, s.points, tracks, covariance=True, **opts)
    assert decisions[0] is not None and decisions[1] is None
    r = np.array([[2.0, 2.0], [2.0, 2.3], [0.1, 0.0]])  # norms 2.83, 3.05, 0.1 against the bound 3
    assert decisions[0](r).tolist() == [False, True, False]
    monkeypatch.setattr(bundle, "schur_lm", lambda *a, **k: orig(*a, **dict(k, decision=None)))
    slow = bundle_adjust(K0, s.R, s.t, s.points, tracks, **opts)
    assert np.array_equal(ba.inliers, slow.inliers) and (~ba.inliers & bad).sum() >= 0.9 * bad.sum()
    q = lambda b: np.array([b.K[0, 0], b.K[1, 1], b.K[0, 2], b.K[1, 2]])
    sd = np.sqrt(np.diag(ba.q_covariance))[:4]
    assert np.max(np.abs(q(ba) - q(slow)) / sd) < 0.005 and ba.iterations < slow.iterations
