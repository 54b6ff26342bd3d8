"""Self-calibration of a critical (turntable) motion under stated assumptions (sfmcal.constrained).

A turntable sequence does not determine the full K (Sturm 1997; the seed's §6.1): the stratified
calibrator finds no plausible K there. With ``critical_motion="constrain"`` the focal length is
calibrated assuming zero skew, square pixels and a centred principal point, and the result says
so; when the motion is *not* critical a failure is never turned into an assumed K.
"""

import numpy as np
import pytest

from sfmcal.calibrate import calibrate_cameras, calibrate_tracks
from sfmcal.bundle import decompose_metric_cameras
from sfmcal.constrained import (ASSUMPTIONS, centred_calibration, constrained_costs, constrained_residual)
from sfmcal.errors import CalibrationError, SfmcalError
from sfmcal.motion import image_normalising_transform
from sfmcal.projective import projective_reconstruction
from sfmcal.stratified import GoodnessConfig, infinite_homographies, rotation_axis_spread
from sfmcal.synthetic import random_scene, turntable_scene

SIZE = (640, 480)
K_TRUE = centred_calibration(800.0, SIZE)


@pytest.fixture(scope="module")
def ring():
    sc = turntable_scene(np.random.default_rng(1), 6, K_TRUE, image_size=SIZE)
    return sc, projective_reconstruction(sc.tracks, rng=np.random.default_rng(0))


def test_turntable_scene_is_a_critical_motion(ring):
    sc, _ = ring
    s = rotation_axis_spread(sc.R)
    assert s[0] == pytest.approx(1.0, abs=1e-12) and s[1] < 1e-12
    assert np.allclose(sc.K, K_TRUE) and sc.tracks.shape == (6, 300, 2)


def test_full_self_calibration_of_a_turntable_fails_without_assumptions(ring):
    sc, rec = ring
    with pytest.raises(CalibrationError, match="no plausible camera"):
        calibrate_cameras(rec.cameras, SIZE, method="modulus-lm", points=rec.points)  # default: "fail"
    with pytest.raises(SfmcalError, match="critical_motion"):
        calibrate_cameras(rec.cameras, SIZE, method="modulus-lm", critical_motion="guess")


def test_constrained_calibration_of_a_noiseless_turntable_is_exact(ring):
    sc, rec = ring
    r = calibrate_cameras(rec.cameras, SIZE, method="modulus-lm", points=rec.points, critical_motion="constrain")
    assert r.method == "modulus-lm+constrained"
    assert np.allclose(r.K, K_TRUE, rtol=0, atol=1e-8)
    assert r.assumptions == list(ASSUMPTIONS) and r.constrained
    assert "ASSUMING" in r.warning and "no plausible camera" in r.stratified_failure
    assert r.rotation_axis_spread[1] < 1e-8
    # the metric cameras are the true ones up to a similarity of the world, which leaves the
    # camera-to-camera rotations R_i R_0^T unchanged
    R, _ = decompose_metric_cameras(r.cameras, r.K)
    for i in range(1, 6):
        assert np.allclose(R[i] @ R[0].T, sc.R[i] @ sc.R[0].T, atol=1e-7)


def test_a_failure_on_a_non_critical_motion_is_never_turned_into_an_assumed_k():
    sc = random_scene(np.random.default_rng(5), 5, lens="wide")
    rec = projective_reconstruction(sc.tracks, rng=np.random.default_rng(0))
    impossible = GoodnessConfig(principal=(0.0, 0.01))  # no candidate can be plausible
    with pytest.raises(CalibrationError, match="the motion is not critical"):
        calibrate_cameras(rec.cameras, sc.image_size, method="modulus-lm", points=rec.points,
                          goodness_config=impossible, critical_motion="constrain")


def test_batched_costs_equal_the_residual():
    sc = turntable_scene(np.random.default_rng(2), 4, K_TRUE, image_size=SIZE, noise=0.5)
    rec = projective_reconstruction(sc.tracks, rng=np.random.default_rng(0))
    T = image_normalising_transform(SIZE)
    cams = np.einsum("ij,njk->nik", T, rec.cameras)
    cams /= np.linalg.norm(cams, axis=(1, 2), keepdims=True)
    pairs = [(0, 1), (0, 2), (1, 3), (2, 3)]
    a = np.random.default_rng(3).normal(size=(5, 3))
    f = np.array([0.7, 2.5])
    c = constrained_costs(cams, pairs, a, f)
    assert c.shape == (5, 2)
    for i in range(5):
        for j in range(2):
            # an independent R = K^-1 H K, by solve, from Eq. 9's H^inf
            K = np.diag([f[j], f[j], 1.0])
            H = infinite_homographies(cams, a[i], pairs)
            R = np.linalg.solve(K[None], H @ K[None])
            E = R @ np.swapaxes(R, -1, -2) - np.eye(3)
            r = constrained_residual(cams, pairs, np.r_[a[i], np.log(f[j])])
            np.testing.assert_allclose(r, E.ravel(), rtol=1e-10, atol=1e-12)
            assert c[i, j] == pytest.approx(np.sum(E**2), rel=1e-10)


def test_calibrate_tracks_keeps_the_assumptions_through_the_bundle_adjustment():
    sc = turntable_scene(np.random.default_rng(4), 8, K_TRUE, image_size=SIZE, noise=0.5)
    r = calibrate_tracks(sc.tracks, SIZE, method="modulus-lm", critical_motion="constrain")
    # the stratified calibration fails on the grown reconstruction of this turntable (on the DLT
    # chain's it "succeeded" with fx 25: the next test); either way the constrained K is the result
    assert r.assumptions == list(ASSUMPTIONS)
    assert "failed" in r.stratified_failure or "set aside" in r.stratified_failure
    K = r.K
    assert K[0, 0] == K[1, 1] and K[0, 1] == 0.0  # one focal length, no skew
    assert np.allclose(K[:2, 2], [(SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2], atol=1e-9)  # held at the centre
    assert abs(K[0, 0] / 800.0 - 1) < 0.005  # 0.5 px of noise on 300 points
    assert r.metric_bundle.rms_after < 0.35  # uniform 0.5 px: 0.29 px per coordinate
    assert abs(r.K_self_calibration[0, 0] / 800.0 - 1) < 0.01


def test_a_plausible_stratified_K_on_a_critical_motion_is_set_aside():
    """On the DLT chain's reconstruction of the same turntable the stratified calibration
    "succeeds" (fx 25 px for 800, inside the plausible region): the constrained rotations show the
    motion is critical, and that K is set aside, saying so."""
    from sfmcal.calibrate import calibrate_cameras
    from sfmcal.projective import projective_reconstruction

    sc = turntable_scene(np.random.default_rng(4), 8, K_TRUE, image_size=SIZE, noise=0.5)
    rec = projective_reconstruction(sc.tracks, np.random.default_rng(4))
    r = calibrate_cameras(rec.cameras, SIZE, method="modulus-lm", points=rec.points, critical_motion="constrain")
    assert "set aside" in r.stratified_failure and r.assumptions == list(ASSUMPTIONS)
    assert abs(r.K[0, 0] / 800.0 - 1) < 0.01


def test_costs_in_blocks_are_the_costs_in_one_batch(monkeypatch):
    """constrained_costs evaluates its planes in blocks (memory): every value bit for bit as in one batch."""
    import sfmcal.constrained as constrained

    rng = np.random.default_rng(3)
    P = rng.normal(size=(6, 3, 4))
    pairs = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    a = rng.normal(size=(1000, 3)) * 0.2
    f = np.array([0.7, 1.0, 1.9])
    blocked = constrained.constrained_costs(P, pairs, a, f)
    monkeypatch.setattr(constrained, "COST_BLOCK", 10**9)
    whole = constrained.constrained_costs(P, pairs, a, f)
    assert blocked.shape == (1000, 3) and np.array_equal(blocked, whole)
    assert constrained.constrained_costs(P, pairs, np.zeros((0, 3)), f).shape == (0, 3)
    # a plane that makes a camera's H_i + e_i a^T singular (here: NaN) costs inf, not NaN
    assert np.all(constrained.constrained_costs(P, pairs, np.full((1, 3), np.nan), f) == np.inf)


def test_constrained_fit_on_a_pool_is_the_fit_of_the_loop(ring):
    """The start costs' blocks are tasks (sfmcal.tasks): with the starts in several blocks, a
    two-process pool gives the loop's fit bit for bit and ran one task per block."""
    from pipeline.parallel import LocalPoolExecutor
    from sfmcal.constrained import constrained_fit
    from sfmcal.tasks import use_mapper

    sc, rec = ring
    T = image_normalising_transform(SIZE)
    cams = np.einsum("ij,njk->nik", T, rec.cameras)
    cams /= np.linalg.norm(cams, axis=(1, 2), keepdims=True)
    pairs = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    starts = np.random.default_rng(4).normal(size=(2500, 3)) * 0.3
    loop = constrained_fit(cams, pairs, starts)
    pool = LocalPoolExecutor(2)
    with use_mapper(pool.map):
        farmed = constrained_fit(cams, pairs, starts)
    assert pool.record["constrained_starts"]["tasks"] == 3  # 2501 starts in blocks of 1024
    assert np.array_equal(loop[0], farmed[0]) and loop[1:] == farmed[1:]


def test_entries_of_the_infinite_homographies_and_the_order_of_the_starts(ring):
    """infinite_homography_entries writes Eq. 9's products out entry by entry (constrained_costs'
    speed): equal to infinite_homographies to rounding, NaN for the same (singular) planes, and the
    start planes of the constrained fit ranked in the same order as by the 3 x 3 matmuls it replaced."""
    import sfmcal.constrained as constrained

    sc, rec = ring
    T = image_normalising_transform(SIZE)
    cams = np.einsum("ij,njk->nik", T, rec.cameras)
    cams /= np.linalg.norm(cams, axis=(1, 2), keepdims=True)
    pairs = [(i, j) for i in range(len(cams)) for j in range(i + 1, len(cams))]
    rng = np.random.default_rng(4)
    a = np.vstack([rng.normal(size=(2000, 3)) * 0.5, np.full((1, 3), np.nan)])
    u = np.linalg.solve(cams[2, :, :3], cams[2, :, 3])
    a[7] = -u / (u @ u)  # det(H_2 + e_2 a^T) = det H_2 (1 + a^T H_2^-1 e_2) = 0
    H = infinite_homographies(cams, a, pairs)
    E = constrained.infinite_homography_entries(cams, a, pairs)
    # both are exact to rounding times the conditions of A_i, A_j (A_k = H_k + e_k a^T; cofactors
    # here, LU there): compared where those are below 1e6
    A = cams[None, :, :, :3] + cams[None, :, :, 3][..., None] * a[:, None, None, :]
    with np.errstate(invalid="ignore"):
        cond = np.nan_to_num(np.linalg.cond(np.nan_to_num(A)), nan=np.inf)
    good = np.maximum(cond[:, [p[0] for p in pairs]], cond[:, [p[1] for p in pairs]]) < 1e6
    assert good.mean() > 0.95
    for r in range(3):
        for c in range(3):
            assert np.array_equal(np.isnan(E[r][c]), np.isnan(H[..., r, c]))
            np.testing.assert_allclose(E[r][c][good], H[..., r, c][good], rtol=1e-9, atol=1e-12)
    with_2 = np.array([p[0] == 2 for p in pairs])  # the inverted camera (Eq. 9: A_j A_i^-1)
    assert np.all(np.isnan(E[0][0][7]) == with_2) and np.all(np.isnan(E[0][0][-1]))
    f = np.array(constrained.START_FOCALS)
    got = constrained.constrained_costs(cams, pairs, a, f)

    def matmul_entries(cameras_n, planes, pairs_):  # the 3 x 3 matmuls of infinite_homographies
        Hm = infinite_homographies(cameras_n, planes, pairs_)
        return [[Hm[..., r, c] for c in range(3)] for r in range(3)]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(constrained, "infinite_homography_entries", matmul_entries)
        want = constrained.constrained_costs(cams, pairs, a, f)
    np.testing.assert_allclose(got, want, rtol=1e-10)
    n = 4 * constrained.MAX_STARTS
    assert np.array_equal(np.argsort(got, axis=None, kind="stable")[:n], np.argsort(want, axis=None, kind="stable")[:n])


@pytest.mark.parametrize("spread", [0.005, 0.05])
def test_no_more_triples_on_a_critical_motion_and_one_constrained_fit_per_set_of_points(ring, spread, monkeypatch):
    """After a failed first ranking, SURFIT draws more triples (Alg. E step 5) unless the
    constrained solution from the points found so far is critical (axes spread < CRITICAL_AXIS_SPREAD):
    its K is then the result whatever more triples would give. The constrained fit is computed once
    per set of intersection points and that same fit is the result."""
    import sfmcal.calibrate as cal

    sc, rec = ring
    draws, fits = [], []

    def fake_intersect(problem, grids, method, rng, **options):
        draws.append(options.get("ransac_iterations"))
        return np.full((1, 3), 0.01 * len(draws)), [(0, 1, 2)]

    def fake_fit(problem, cameras, raw, timings, err):
        fits.append(raw[0].copy())
        return cal._ConstrainedFit(K_TRUE.copy(), raw[0].copy(), np.asarray(cameras, float).copy(), 0.0,
                                   np.array([1.0, spread, 0.0]))

    def no_plausible_camera(*a, **k):
        raise CalibrationError("no plausible camera among 1 candidate planes")

    monkeypatch.setattr(cal, "_intersect", fake_intersect)
    monkeypatch.setattr(cal, "_constrained_fit", fake_fit)
    monkeypatch.setattr(cal, "_stratified_result", no_plausible_camera)
    r = calibrate_cameras(rec.cameras, SIZE, method="surfit", points=rec.points, critical_motion="constrain")
    assert r.assumptions == list(ASSUMPTIONS) and "no plausible camera" in r.stratified_failure
    if spread < cal.CRITICAL_AXIS_SPREAD:
        assert draws == [None] and len(fits) == 1  # no second draw; the first fit is the result
    else:  # not confirmed critical: more triples, then the fit from the new points
        assert draws == [None, cal.SURFIT_MORE_TRIPLES] and len(fits) == 2
    np.testing.assert_array_equal(r.plane_at_infinity, fits[-1])
