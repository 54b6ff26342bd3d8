"""The chi-square stopping rule of sfmcal.lm.schur_lm (Numerical Recipes §15.5: a decrease of
chi-square much below 1 is not statistically meaningful) and its covariance of the globals."""

from __future__ import annotations

import numpy as np

from sfmcal.lm import _chi2_negligible, schur_lm


def _valley(eps: float):
    """A small separable problem (4 'cameras' that are 2-D offsets, 30 points seen through random
    2x3 maps, unit Gaussian noise) plus one residual ``eps [10 (b - a^2), 1 - a]`` in two global
    parameters (a, b): Rosenbrock's curved valley, from (-1.2, 1). eps sets how well the data
    determine (a, b): at 0.1 the whole valley is worth < 1 of chi-square and LM creeps along it.
    Returns schur_lm's arguments (evaluate, update, start, ci, pj, n_cams, n_pts, fixed)."""
    rng = np.random.default_rng(0)
    n_cams, n_pts = 4, 30
    c_true, p_true = rng.normal(size=(n_cams, 2)), rng.normal(size=(n_pts, 3))
    ci, pj = np.meshgrid(np.arange(n_cams), np.arange(n_pts), indexing="ij")
    ci, pj = np.r_[ci.ravel(), 0], np.r_[pj.ravel(), 0]
    M = rng.normal(size=(n_cams, 2, 3))
    obs = np.einsum("lij,lj->li", M[ci], p_true[pj]) + c_true[ci] + rng.normal(size=(len(ci), 2))
    last = len(ci) - 1

    def evaluate(state, jac):
        (a, b), c, p = state
        r = np.einsum("lij,lj->li", M[ci], p[pj]) + c[ci] - obs
        r[last] = eps * np.array([10 * (b - a * a), 1 - a])
        if not jac:
            return r
        Jg = np.zeros((len(ci), 2, 2))
        Jg[last] = eps * np.array([[-20 * a, 10], [-1, 0]])
        Jc = np.broadcast_to(np.eye(2), (len(ci), 2, 2)).copy()
        Jc[last] = 0
        Jp = M[ci].copy()
        Jp[last] = 0
        return r, Jg, Jc, Jp

    def update(state, dg, dc, dp):
        return state[0] + dg, state[1] + dc, state[2] + dp

    fixed = np.zeros(2 + 2 * n_cams, bool)
    fixed[2:6] = True  # the gauge: the offsets of cameras 0 and 1 (a shift of every point)
    return evaluate, update, (np.array([-1.2, 1.0]), c_true.copy(), p_true.copy()), ci, pj, n_cams, n_pts, fixed


def _run(eps: float, chi2_tol: float):
    ev, up, start, ci, pj, n_cams, n_pts, fixed = _valley(eps)
    return schur_lm(ev, up, start, ci, pj, 2, 2, n_cams, n_pts, fixed=fixed, max_iterations=1000, ftol=1e-12,
                    chi2_tol=chi2_tol, covariance=True)


def test_a_decrease_is_negligible_in_units_of_the_residual_variance():
    # cost 200 over 100 dof: s^2 = 2, so 0.1 of chi-square is 0.2 of cost
    assert _chi2_negligible(0.19, 200.0, 100, 0.1)
    assert not _chi2_negligible(0.21, 200.0, 100, 0.1)
    assert not _chi2_negligible(1e-9, 200.0, 100, 0.0)  # off
    assert not _chi2_negligible(1e-9, 200.0, 0, 0.1)  # no residual dof: no variance to compare with


def test_the_rule_stops_a_creeping_valley_within_the_noise():
    """eps = 0.1: LM creeps 30+ iterations along a valley the data do not determine (sigma_a ~ 10);
    the rule stops it in a few, within 1 of chi-square and 1 sigma of the optimum."""
    full, cut = _run(0.1, 0.0), _run(0.1, 0.1)
    dof = 2 * 121 - 6 - 90
    s2 = full.cost / dof
    assert full.iterations >= 20 and cut.iterations <= full.iterations / 3
    assert cut.converged and cut.cost - full.cost < 1.0 * s2
    sd = np.sqrt(np.diag(cut.global_covariance))
    assert np.all(np.abs(cut.state[0] - full.state[0]) < sd)


def test_the_rule_does_not_stop_while_chi_square_falls_significantly():
    """eps = 10: the valley is worth ~2400 of chi-square; the rule lets LM descend all of it and
    stops within 0.01 sigma of the optimum."""
    full, cut = _run(10.0, 0.0), _run(10.0, 0.1)
    sd = np.sqrt(np.diag(cut.global_covariance))
    np.testing.assert_allclose(full.state[0], [1.0, 1.0], atol=1e-6)
    assert np.all(np.abs(cut.state[0] - full.state[0]) < 0.01 * sd)
    assert cut.iterations >= full.iterations / 2


def test_global_covariance_is_s2_times_the_inverse_normal_matrix():
    """The globals' block of s^2 (J^T J)^-1 over every free parameter, J the dense Jacobian by
    central differences (HZ §5.2.4, §A6.3), s^2 = cost / dof."""
    ev, up, start, ci, pj, n_cams, n_pts, fixed = _valley(10.0)
    out = _run(10.0, 0.0)
    g0, c0, p0 = out.state
    x0 = np.r_[g0, c0.ravel(), p0.ravel()]
    free = np.r_[~fixed, np.ones(p0.size, bool)]

    def resid(x):
        return ev((x[:2], x[2:2 + c0.size].reshape(c0.shape), x[2 + c0.size:].reshape(p0.shape)), False).ravel()

    cols = []
    for k in np.flatnonzero(free):
        h = np.zeros_like(x0)
        h[k] = 1e-6
        cols.append((resid(x0 + h) - resid(x0 - h)) / 2e-6)
    J = np.stack(cols, axis=1)
    dof = J.shape[0] - J.shape[1]
    dense = out.cost / dof * np.linalg.inv(J.T @ J)[:2, :2]
    np.testing.assert_allclose(out.global_covariance, dense, rtol=1e-5)


def test_global_covariance_ignores_a_point_seen_once():
    """A point seen by one observation has a rank-2 block (the adjustment's damping hides it): the
    covariance pseudo-inverts it and equals the covariance without that point and observation."""
    ev, up, start, ci, pj, n_cams, n_pts, fixed = _valley(10.0)
    out = _run(10.0, 0.0)

    def ev_lone(state, jac):
        g, c, p = state
        res = ev((g, c, p[:-1]), jac)
        extra = np.array([[p[-1, 0] - 0.3, p[-1, 1] + p[-1, 2]]])  # rank 2 in the point's 3 coordinates
        if not jac:
            return np.concatenate([res, extra])
        r, Jg, Jc, Jp = res
        return (np.concatenate([r, extra]), np.concatenate([Jg, np.zeros((1, 2, 2))]),
                np.concatenate([Jc, np.zeros((1, 2, 2))]), np.concatenate([Jp, [[[1.0, 0, 0], [0, 1.0, 1.0]]]]))

    g, c, p = out.state
    state = (g, c, np.concatenate([p, [[0.3, 0.0, 0.0]]]))
    lone = schur_lm(ev_lone, up, state, np.r_[ci, 2], np.r_[pj, n_pts], 2, 2, n_cams, n_pts + 1, fixed=fixed,
                    max_iterations=1, covariance=True)
    assert np.all(np.isfinite(lone.global_covariance))
    # the same (J^T J)^-1; s^2 = cost / dof with the same cost and dof less by 1 (2 residuals, 3 parameters)
    dof, dof_lone = 2 * 121 - 6 - 90, 2 * 122 - 6 - 93
    np.testing.assert_allclose(lone.global_covariance * dof_lone, out.global_covariance * dof, rtol=1e-6)


def test_a_run_for_a_decision_stops_once_the_decision_settles():
    """``decision``: the run stops after SETTLED_STEPS successful steps in a row leave the caller's
    decision on the residuals unchanged, and not before; the same run without it creeps on."""
    from sfmcal.lm import SETTLED_STEPS

    ev, up, start, ci, pj, n_cams, n_pts, fixed = _valley(1.0)
    seen = []

    def decide(r):  # which observations are beyond 1.5 (unit noise): settles within a few steps
        d = np.einsum("li,li->l", r, r) > 1.5**2
        seen.append(d)
        return d

    args = (ev, up, start, ci, pj, 2, 2, n_cams, n_pts)
    full = schur_lm(*args, fixed=fixed, max_iterations=1000, ftol=1e-12)
    fast = schur_lm(*args, fixed=fixed, max_iterations=1000, ftol=1e-12, decision=decide)
    assert fast.converged and fast.iterations < full.iterations
    # seen[0] is the start's decision, then one per successful step: the last SETTLED_STEPS + 1 agree,
    # and the one before them differs (else it would have stopped a step earlier)
    assert len(seen) == fast.iterations + 1
    assert all(np.array_equal(d, seen[-1]) for d in seen[-SETTLED_STEPS - 1:])
    assert len(seen) == SETTLED_STEPS + 1 or not np.array_equal(seen[-SETTLED_STEPS - 2], seen[-1])
