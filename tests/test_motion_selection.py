"""Motion classes of estimated matrices decided by model selection on the matches (GRIC).

:func:`sfmcal.motion.select_motion_class` fits each class of Theorem 1 as a model of the matches
and keeps the one of lowest GRIC. The tolerances below come from that criterion's arithmetic:
with n matches each parameter costs ``log(4 n)`` (6.7 at n = 200), and a true special class of
k parameters loses to the general F (7) only when the general F's extra 7 - k parameters buy a
drop of the squared Sampson error above ``(7 - k) log(4 n) sigma^2``. At the true class that
drop is chi-square with 7 - k dof (the fitted models are nested in the general F), so

=================  =====  ==============================  ===================
true class         7 - k  P(chi2_{7-k} > (7 - k) 6.68)     P(any miss of 30)
=================  =====  ==============================  ===================
pure translation   5      3.1e-6                           9e-5
transfocal         2      1.3e-3                           0.037
turntable          1      9.7e-3                           0.25
=================  =====  ==============================  ===================

(the larger special classes that contain pure translation also pay 3 and 4 more parameters
for a chi-square 3 and 4 gain: 1.7e-4, 2.2e-5), and "no motion" against a homography pays 8
parameters for a chi-square-8 gain (8.7e-9). So 28 of 30 right is a bound that fails only if
the classifier is wrong (P(>= 3 turntable misses of 30) = 3.1e-3; uniform noise, whose tails
are lighter than Gaussian, only lowers these).
"""

from __future__ import annotations

import numpy as np
import pytest

from sfmcal.epipolar import (
    homography_dlt,
    normalized_eight_point,
    refine_fundamental,
    sampson_distance,
    transfer_distance,
)
from sfmcal.linalg import fundamental_from_cameras
from sfmcal.motion import (
    CLASSES,
    F_CLASS_PARAMETERS,
    fit_constrained_fundamental,
    select_motion_class,
)
from pipeline.experiments.motion_pairs import camera_pair
from sfmcal.synthetic import turntable_scene

K = np.array([[900.0, 2.0, 530.0], [0.0, 880.0, 371.0], [0.0, 0.0, 1.0]])
SPECIAL_F = ("pure translation", "transfocal", "turntable")


def robust_sigma(F, xa, xb):
    """The pipeline's noise estimate: 1.4826 median |Sampson residual| (px)."""
    return 1.4826 * float(np.median(sampson_distance(F, xa, xb)))


def selected(cls, xa, xb):
    """select_motion_class as the pipeline calls it: H by the DLT for the homography classes,
    else F by the 8-point algorithm refined on the Sampson error; sigma from the residuals."""
    if cls in ("no motion", "unifocal"):
        H = homography_dlt(xa, xb)
        # e^2 = half the squared transfer distance ~ sigma^2 chi2_2, whose median is 2 ln 2 sigma^2
        sigma = np.sqrt(np.median(0.5 * transfer_distance(H, xa, xb) ** 2) / (2 * np.log(2)))
        return select_motion_class(xa, xb, sigma, H=H)
    F = refine_fundamental(normalized_eight_point(xa, xb), xa, xb)
    return select_motion_class(xa, xb, robust_sigma(F, xa, xb), F=F)


@pytest.mark.parametrize("noise", [0.5, 1.0])
@pytest.mark.parametrize("cls", CLASSES)
def test_every_class_is_recovered_from_noisy_matches(cls, noise):
    """camera_pair of each class, 200 points, uniform noise +-noise px: 28 of 30 right (module docstring)."""
    rng = np.random.default_rng(2024 + CLASSES.index(cls) + int(10 * noise))
    got = []
    for _ in range(30):
        pair = camera_pair(rng, cls, K)
        got.append(selected(cls, *pair.project(noise, rng)).motion_class)
    assert sum(g == cls for g in got) >= 28, got


@pytest.mark.parametrize("cls", SPECIAL_F)
def test_constrained_fits_satisfy_their_constraints_and_reach_the_noise(cls):
    """Each fitted F lies exactly in its class (Table 2's test is zero to rounding), and at the true
    class its squared Sampson error exceeds the general F's by about (7 - k) sigma^2 (chi-square mean)."""
    rng = np.random.default_rng(7)
    sigma, extra = 0.7, []
    for _ in range(40):
        pair = camera_pair(rng, cls, K)
        xa, xb = pair.project()
        xa, xb = xa + rng.normal(0, sigma, xa.shape), xb + rng.normal(0, sigma, xb.shape)
        F = refine_fundamental(normalized_eight_point(xa, xb), xa, xb)
        Fc = fit_constrained_fundamental(cls, xa, xb, F0=F)
        assert abs(np.linalg.det(Fc)) < 1e-12
        S = 0.5 * (Fc + Fc.T)
        e = np.linalg.svd(Fc.T)[2][-1]
        if cls == "pure translation":
            assert np.linalg.norm(S) < 1e-12
        elif cls == "transfocal":
            assert np.linalg.norm(Fc @ e) < 1e-12
        else:
            assert abs(np.linalg.det(S)) < 1e-12 * np.linalg.norm(S) ** 3 + 1e-15
        extra.append((np.sum(sampson_distance(Fc, xa, xb) ** 2) - np.sum(sampson_distance(F, xa, xb) ** 2)) / sigma**2)
    dof = 7 - F_CLASS_PARAMETERS[cls]
    # the mean of 40 chi-square(dof) draws: sd sqrt(2 dof / 40); 4 sd either side
    assert abs(np.mean(extra) - dof) < 4 * np.sqrt(2 * dof / 40)
    assert min(extra) > -1e-6  # the general F (a superset) is never worse


def test_exact_matrices_are_their_class_with_fits_to_rounding():
    """Noiseless matches of the general motion of a camera_pair: every constrained fit leaves a
    residual and the general F wins; of a turntable: the turntable fit is exact."""
    rng = np.random.default_rng(3)
    for cls in ("general", "turntable"):
        pair = camera_pair(rng, cls, K)
        xa, xb = pair.project()
        F = fundamental_from_cameras(*pair.cameras)
        sel = select_motion_class(xa, xb, 0.5, F=F)
        assert sel.motion_class == cls
        assert np.max(sampson_distance(sel.F[cls], xa, xb)) < 1e-6


@pytest.mark.parametrize("noise", [0.5, 1.0])
def test_small_turntable_steps_are_turntable_not_pure_translation(noise):
    """Neighbours of a turntable ring 5-10 degrees apart (turntable_scene: one rotation axis, the
    cameras looking down 25 degrees) are turntables, never pure translations."""
    K_ring = np.array([[1500.0, 0.0, 319.5], [0.0, 1500.0, 239.5], [0.0, 0.0, 1.0]])
    sc = turntable_scene(np.random.default_rng(11), 24, K_ring, noise=noise, arc_deg=24 * 7.5)
    n_checked = 0
    for i in range(len(sc.R) - 1):
        angle = np.degrees(np.arccos(np.clip((np.trace(sc.R[i] @ sc.R[i + 1].T) - 1) / 2, -1, 1)))
        if not 5.0 <= angle <= 10.0:
            continue
        n_checked += 1
        sel = selected("turntable", sc.tracks[i], sc.tracks[i + 1])
        assert sel.motion_class == "turntable", (i, angle, sel.gric)
        assert sel.gric["pure translation"] > sel.gric["general"]
    assert n_checked >= 12


def test_pure_translation_at_one_pixel_is_pure_translation():
    """A sideways slide of a camera (no rotation) at uniform +-1 px noise."""
    rng = np.random.default_rng(12)
    for _ in range(5):
        pair = camera_pair(rng, "pure translation", K)
        sel = selected("pure translation", *pair.project(1.0, rng))
        assert sel.motion_class == "pure translation"
        assert min(sel.gric, key=sel.gric.get) == "pure translation"


@pytest.mark.parametrize("cls", SPECIAL_F)
def test_forward_differences_of_a_stack_equal_the_one_at_a_time_ones(cls):
    """The constrained fits' dF/dp evaluates the parametrisation on all the shifted parameter
    vectors at once (``_fit``); every model gives, bit for bit, the matrices it gives one vector
    at a time (the loop it replaced), so the Jacobians, and the fits, are the loop's."""
    from sfmcal.motion import _transfocal_F, _translation_F, _turntable_F

    rng = np.random.default_rng(5)
    U0 = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    model, n = {"pure translation": (_translation_F, 3), "transfocal": (lambda p: _transfocal_F(p, U0), 7),
                "turntable": (_turntable_F, 9)}[cls]
    for _ in range(50):
        p = rng.normal(size=n) * rng.uniform(0.01, 10.0)
        P = p + 1e-7 * max(1.0, float(np.linalg.norm(p))) * np.eye(n)
        assert np.array_equal(model(P), np.stack([model(q) for q in P]))


def test_finite_is_nan_to_num():
    """``_finite`` (the fits' residual guard) equals np.nan_to_num bit for bit, infinities included."""
    from sfmcal.motion import _finite

    x = np.array([1.5, -0.0, np.nan, np.inf, -np.inf, 1e308, -3e-310, np.nan])
    for nan in (0.0, 1e6):
        got, want = _finite(x, nan), np.nan_to_num(x, nan=nan)
        assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))
    assert np.isnan(x[2])  # the input is not modified


@pytest.mark.parametrize("cls", SPECIAL_F)
def test_constrained_fit_reaches_the_least_squares_minimum(cls):
    """``_fit`` hands MINPACK's lmder the least_squares(method="lm") settings (sfmcal.epipolar.LM_TOLERANCE)
    through leastsq; on noisy pairs of the class (and of a general motion) it reaches the same minimum as
    least_squares itself from the same start with the same Jacobian (F to 1e-6, the cost to 1e-8
    relative, its ftol; they are not bit-identical, and least_squares' own result varied at ~1e-6
    between calls on copies of the data, measured on templeRing's pairs)."""
    from scipy.optimize import least_squares

    import sfmcal.motion as motion
    from sfmcal.epipolar import sampson_parts, sampson_residual
    from sfmcal.linalg import frobenius_normalize, homogeneous

    def reference_fit(model, p0, T, x_a, x_b):  # the fit as it was: least_squares, one F_of per column
        ua, ub = homogeneous(x_a), homogeneous(x_b)
        scale = np.linalg.norm(model(p0))
        F_of = lambda p: T.T @ (model(p) / scale) @ T  # noqa: E731

        def jacobian(p):
            F0, h = F_of(p), 1e-7 * max(1.0, float(np.linalg.norm(p)))
            dF = np.stack([(F_of(p + h * np.eye(len(p))[k]) - F0).ravel() / h for k in range(len(p))], axis=1)
            return np.nan_to_num(motion._sampson_jacobian(sampson_parts(F0, ua, ub), ua, ub) @ dF)

        r = least_squares(lambda p: np.nan_to_num(sampson_residual(F_of(p), x_a, x_b), nan=1e6), p0,
                          jac=jacobian, method="lm")
        return frobenius_normalize(F_of(r.x))

    rng = np.random.default_rng(21)
    for truth in (cls, "general"):
        for _ in range(4):
            xa, xb = camera_pair(rng, truth, K).project(0.7, rng)
            F = refine_fundamental(normalized_eight_point(xa, xb), xa, xb)
            got = fit_constrained_fundamental(cls, xa, xb, F0=F)
            fit, motion._fit = motion._fit, reference_fit
            try:
                want = fit_constrained_fundamental(cls, xa, xb, F0=F)
            finally:
                motion._fit = fit
            sign = np.sign(np.sum(got * want))
            cost = [np.sum(sampson_distance(G, xa, xb) ** 2) for G in (got, want)]
            assert np.max(np.abs(got - sign * want)) < 1e-6 and abs(cost[0] - cost[1]) <= 1e-8 * cost[1], (truth, cost)


def test_select_motion_class_arguments():
    x = np.zeros((20, 2))
    with pytest.raises(ValueError):
        select_motion_class(x, x, 1.0)
    with pytest.raises(ValueError):
        select_motion_class(x, x, 1.0, F=np.eye(3), H=np.eye(3))
    with pytest.raises(ValueError):
        fit_constrained_fundamental("turntable", x, x)
    few = np.random.default_rng(0).uniform(0, 500, (8, 2))  # 8 matches, 9 turntable parameters
    with pytest.raises(ValueError):
        fit_constrained_fundamental("turntable", few, few + 3.0, F0=np.array([[0, 0, 1], [0, 0, 2], [-1, -2, 0.5]]))


if __name__ == "__main__":  # the accuracy table of docs/MOTION_CLASSES.md
    import sys

    trials = int(sys.argv[1]) if len(sys.argv) > 1 else 100
    print(f"| class | " + " | ".join(f"+-{d} px" for d in (0.5, 1.0, 2.0)) + " | wrong classes at 2 px |")
    print("| --- | --- | --- | --- | --- |")
    for cls in CLASSES:
        row, wrong = [], {}
        for d in (0.5, 1.0, 2.0):
            rng = np.random.default_rng([CLASSES.index(cls), int(10 * d)])
            got = [selected(cls, *camera_pair(rng, cls, K).project(d, rng)).motion_class for _ in range(trials)]
            row.append(f"{np.mean([g == cls for g in got]):.3f}")
            if d == 2.0:
                wrong = {g: got.count(g) for g in set(got) if g != cls}
        print(f"| {cls} | " + " | ".join(row) + f" | {wrong or '-'} |")
