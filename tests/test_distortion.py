"""Issue 16: radial distortion found and calibrated without being asked.

The k2 column of the BA's Jacobian; the lens model chosen by a cluster-robust Wald test (pinhole
kept on a pinhole scene, and on one whose noise grows towards the corners, where the plain
likelihood ratio over-fits; radial found on the same scene through a k1 = -0.1 lens); the
robust covariance's influence functions against the dense normal equations; the undistort / distort
round trip; the self-calibration redone on straight rays through the pipeline's stages; and (slow)
a Strecha set, whose images are undistorted, staying pinhole.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import pipeline.run as run_mod
from pipeline.images import ImageSet
from pipeline.distortion import max_displacement
from pipeline.layout import OutputDir
from pipeline.run import PipelineConfig
from pipeline.tracks import Tracks
from sfmcal.bundle import BundleResult, project_with_jacobian
from sfmcal.results import CalibrationResult
from sfmcal.distortion import distort_normalised, distort_pixels, undistort_normalised, undistort_pixels
from sfmcal.linalg import rotation_about_axis
from sfmcal.metric import CAMERA_MODELS, MODEL_TEST_LEVEL, metric_bundle, select_camera_model
from sfmcal.synthetic import random_scene
from pipeline.errors import exit_code

#: a realistic lens for random_scene: focal 800 px on 1000x1000 (HZ §7.4's barrel at k1 < 0)
K_LENS = np.array([[800.0, 0.0, 505.0], [0.0, 790.0, 492.0], [0.0, 0.0, 1.0]])
NOISE_PX = 0.5


def test_k2_jacobian_column_matches_finite_differences():
    """x depends linearly on k2 (d x / d k2 = K[:2, :2] u r^4), so a forward difference is exact up
    to rounding: |x| ~ 1e3 px, eps 2e-16, step 1e-6 -> ~1e-7 px / 1e-6 = 1e-1 relative worst, far less
    in practice; 1e-6 relative is 30x the rounding of these magnitudes."""
    rng = np.random.default_rng(3)
    L = 9
    K = np.array([[800.0, 2.0, 320.0], [0.0, 780.0, 250.0], [0.0, 0.0, 1.0]])
    R = np.stack([rotation_about_axis(rng.normal(size=3), rng.uniform(0, 1)) for _ in range(L)])
    t = rng.normal(size=(L, 3)) + [0, 0, 3]
    X = rng.normal(size=(L, 3))
    k1, k2, h = -0.1, 0.03, 1e-3
    x, Jg, _, _ = project_with_jacobian(K, k1, R, t, X, True, True, k2=k2, refine_k2=True)
    num = (project_with_jacobian(K, k1, R, t, X, with_jacobian=False, k2=k2 + h)
           - project_with_jacobian(K, k1, R, t, X, with_jacobian=False, k2=k2 - h)) / (2 * h)
    np.testing.assert_allclose(Jg[:, :, -1], num, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("k1,k2", [(-0.25, 0.0), (0.15, 0.0), (-0.2, 0.05), (0.08, -0.02)])
def test_undistort_inverts_distort(k1, k2):
    """Within the monotone range of r (1 + k1 r^2 + k2 r^4) (|u| <= 0.8 here) the fixed point
    converges to its tolerance, 1e-12 normalised = 1e-9 px at 1000 px focal; both directions."""
    rng = np.random.default_rng(0)
    u = rng.uniform(-0.55, 0.55, (5000, 2))
    np.testing.assert_allclose(undistort_normalised(distort_normalised(u, k1, k2), k1, k2), u, atol=1e-11)
    x = rng.uniform([0, 0], [1024, 768], (5000, 2))
    K = np.array([[1000.0, 0.0, 500.0], [0.0, 990.0, 380.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(distort_pixels(undistort_pixels(x, K, k1, k2), K, k1, k2), x, atol=1e-8)
    np.testing.assert_allclose(undistort_pixels(distort_pixels(x, K, k1, k2), K, k1, k2), x, atol=1e-8)
    nan = np.full((3, 2), np.nan)
    assert np.isnan(undistort_pixels(nan, K, k1, k2)).all()


def _lens_scene(seed: int, k1: float):
    """A random §7.1 scene through the lens (K_LENS, k1), Gaussian noise NOISE_PX on each coordinate."""
    rng = np.random.default_rng(seed)
    s = random_scene(rng, 8, n_points=300, K=K_LENS, object_width=250)
    xy = distort_pixels(s.tracks_clean, K_LENS, k1) + rng.normal(0.0, NOISE_PX, s.tracks_clean.shape)
    return s, xy


def test_model_test_keeps_pinhole_on_a_pinhole_scene():
    """Under the pinhole model each statistic is chi-square with 1 or 2 dof: P(> 10.83 | 1 dof) =
    0.001, so the seeded scene stays pinhole; k1's sigma covers the k1 the radial fit finds
    (|k1| < 4 sigma: a 6e-5 two-sided chance). With independent errors of one level the robust
    Wald statistic and the likelihood ratio estimate the same thing."""
    s, xy = _lens_scene(0, 0.0)
    ba, _ = metric_bundle(K_LENS, s.cameras, xy, sigma=NOISE_PX)
    sel = select_camera_model(ba, xy, sigma=NOISE_PX)
    assert sel.chosen == "pinhole" and sel.level == MODEL_TEST_LEVEL
    assert all(not t["rejected"] and t["statistic"] < t["threshold"] for t in sel.tests)
    radial = sel.fits["radial"]
    assert abs(radial.k[0]) < 4 * radial.sigma_k[0]
    # the residual sigma estimates the noise: sqrt(SSR / dof) within 5 % of 0.5 px (~2 x 2400 residuals)
    assert abs(np.sqrt(sel.fits["pinhole"].sigma2) / NOISE_PX - 1) < 0.05


def test_model_test_finds_the_radial_lens():
    """The same scene through k1 = -0.1: the pinhole model is rejected by orders of magnitude, radial2
    does not improve on radial (k2 = 0 is true), and k1 is found within 4 sigma."""
    s, xy = _lens_scene(0, -0.1)
    ba, _ = metric_bundle(K_LENS, s.cameras, xy, sigma=NOISE_PX)
    sel = select_camera_model(ba, xy, sigma=NOISE_PX)
    assert sel.chosen == "radial"
    by = {(t["simple"], t["complex"]): t for t in sel.tests}
    assert by[("pinhole", "radial")]["statistic"] > 100 * by[("pinhole", "radial")]["threshold"]
    assert not by[("radial", "radial2")]["rejected"]
    radial = sel.fits["radial"]
    assert abs(radial.k[0] + 0.1) < 4 * radial.sigma_k[0]
    assert np.hypot(*(radial.ba.K[:2, 2] - K_LENS[:2, 2])) < 2.0  # the pinhole fit is pulled 3-10 px
    json.dumps(sel.summary())


def test_model_fits_on_a_pool_are_the_fits_of_the_loop():
    """The candidate models' fits are tasks (sfmcal.tasks): on a two-process pool they are the
    loop's, bit for bit (K, k, SSR, the robust covariance), and the pool ran one task per model."""
    from pipeline.parallel import LocalPoolExecutor
    from sfmcal.tasks import use_mapper

    s, xy = _lens_scene(0, -0.1)
    ba, _ = metric_bundle(K_LENS, s.cameras, xy, sigma=NOISE_PX)
    loop = select_camera_model(ba, xy, sigma=NOISE_PX)
    pool = LocalPoolExecutor(2)
    with use_mapper(pool.map):
        farmed = select_camera_model(ba, xy, sigma=NOISE_PX)
    assert pool.record["model_fits"]["tasks"] == len(CAMERA_MODELS)
    assert farmed.chosen == loop.chosen and farmed.tests == loop.tests
    for name in CAMERA_MODELS:
        a, b = loop.fits[name], farmed.fits[name]
        assert np.array_equal(a.ba.K, b.ba.K) and a.k == b.k and a.ssr == b.ssr
        assert np.array_equal(a.cov_k_robust, b.cov_k_robust, equal_nan=True)


def test_influence_on_k_equals_the_dense_normal_equations():
    """The robust covariance's influence functions (H^-1 J_l^T r_l)_k, computed with the points
    eliminated (Schur complement and back-substitution), against the same product from the whole
    dense J^T J of a small problem (4 views, 30 points, k1 and k2 refined, noisy so r != 0). It is an
    identity at any parameters, so the two differ by rounding only: ~cond(H) eps relative."""
    from sfmcal.metric import _covariance_problem, _influence_on_k, _reduced_camera_system

    rng = np.random.default_rng(5)
    s = random_scene(rng, 4, n_points=30, K=K_LENS, object_width=250)
    xy = s.tracks_clean + rng.normal(0.0, NOISE_PX, s.tracks_clean.shape)
    ba = BundleResult(K_LENS, s.R, s.t, s.points + rng.normal(0, 0.5, s.points.shape), -0.05, 0.0, 0.0,
                      np.ones(xy.shape[:2], bool), k2=0.02)
    flags = dict(refine_skew=False, refine_k1=True, refine_k2=True, square_pixels=False, fix_principal_point=False)
    pb = _covariance_problem(ba, xy, flags)
    red = _reduced_camera_system(pb, ba.t)
    S, nq, keep = red.S, red.nq, red.keep
    nc, L = len(pb.cams), len(pb.ci)
    g = _influence_on_k(pb, np.linalg.inv(0.5 * (S + S.T)), red, 2)
    # the dense problem: columns intrinsics, 6 per camera, 3 per point; the gauge columns dropped
    J = np.zeros((L, 2, nq + 6 * nc + 3 * pb.npt))
    rows = np.arange(L)
    J[:, :, :nq] = pb.Jq
    for j in range(6):
        J[rows, :, nq + 6 * pb.slot[pb.ci] + j] = pb.Jc[:, :, j]
    for j in range(3):
        J[rows, :, nq + 6 * nc + 3 * pb.pslot[pb.pj] + j] = pb.Jp[:, :, j]
    J = J[:, :, np.r_[keep, np.ones(3 * pb.npt, bool)]]
    H = np.einsum("lki,lkj->ij", J, J)
    dense = np.linalg.solve(H, np.einsum("lki,lk->il", J, pb.r))[nq - 2:nq].T  # (L, 2)
    tol = 100 * np.linalg.cond(H) * np.finfo(float).eps
    assert np.max(np.abs(g - dense)) <= tol * np.max(np.abs(dense))


def test_robust_sigma_of_k_estimates_the_model_sigma_under_independent_noise():
    """Independent noise of one level (the pinhole scene, 300 points): the cluster sandwich estimates
    the variance sigma^2 (J^T J)^-1 does. Its relative standard error is about sqrt(2 / 300) = 8 %
    on the variance, 4 % on sigma, so it is at most 25 % above (6 of those); below, the sandwich is
    biased low where a few points carry the leverage (Cameron & Miller 2015 §VI; k2 here: 0.77-0.91
    of the model sigma on four seeds), which is why the decision takes the smaller statistic — a
    bound of 0.6 catches a lost factor (sqrt 2, a missing half of the influence), not that bias."""
    s, xy = _lens_scene(0, 0.0)
    ba, _ = metric_bundle(K_LENS, s.cameras, xy, sigma=NOISE_PX)
    sel = select_camera_model(ba, xy, sigma=NOISE_PX)
    for name in ("radial", "radial2"):
        f = sel.fits[name]
        ratio = np.array(f.sigma_k_robust) / np.array(f.sigma_k)
        ratio = ratio[np.isfinite(ratio)]
        assert len(ratio) == CAMERA_MODELS[name][0] + CAMERA_MODELS[name][1]
        assert np.all((ratio > 0.6) & (ratio < 1.25)), (name, ratio)
    for t in sel.tests:
        assert t["statistic"] == min(t["likelihood_ratio"], t["wald_robust"])
    from pipeline.uncertainty import k_covariances

    f = sel.fits["radial"]  # K_std's robust sigmas, the same estimate for fx, fy, cx, cy, k1
    names, cov, _, _, rob = k_covariances(f.ba, np.where(sel.inliers[..., None], xy, np.nan), refine_k1=True)
    ratio = np.sqrt(np.diag(rob) / np.diag(cov))
    assert names == ["fx", "fy", "cx", "cy", "k1"] and np.all((ratio > 0.6) & (ratio < 1.25)), ratio


def _corner_noise_scene(seed: int):
    """A pinhole scene whose noise grows towards the corners, 0.1 + 3 r^4 px (r: normalised radius;
    ~0.1 px at the centre, ~2 px in the corners — blur and vignetting make real keypoints worse
    there): errors independent but not of one level, with the most noise where k has its leverage."""
    rng = np.random.default_rng(100 + seed)
    s = random_scene(rng, 8, n_points=300, K=K_LENS, object_width=250)
    u = (s.tracks_clean - K_LENS[:2, 2]) / np.diag(K_LENS)[:2]
    r2 = np.sum(u**2, axis=-1, keepdims=True)
    return s, s.tracks_clean + (0.1 + 3.0 * r2**2) * rng.normal(0.0, 1.0, s.tracks_clean.shape)


def test_model_test_keeps_pinhole_when_the_noise_grows_to_the_corners():
    """Six seeded pinhole scenes with noise growing to the corners. The robust test keeps pinhole on
    each (at 99.9 %, six true nulls: a 0.6 % chance of one false rejection). The plain likelihood
    ratio, which assumes one noise level, rejects pinhole on at least one of them — it did on two of
    these six and of twelve seeds (docs/BENCHMARKS.md §6); were it not so, these scenes would not
    exercise what the robust covariance is for."""
    lr_rejections = 0
    for seed in range(6):
        s, xy = _corner_noise_scene(seed)
        ba, _ = metric_bundle(K_LENS, s.cameras, xy, sigma=NOISE_PX)
        sel = select_camera_model(ba, xy, sigma=NOISE_PX)
        assert sel.chosen == "pinhole", (seed, sel.tests)
        lr_rejections += any(t["likelihood_ratio"] > t["threshold"] for t in sel.tests)
    assert lr_rejections >= 1


def _ctx(tmp_path, xy, size, **config):
    n = len(xy)
    images = ImageSet(names=[f"v{i}.png" for i in range(n)], colour=[], grey=[], original_size=size, size=size,
                      scale=(1.0, 1.0), file_hashes=["x"] * n)
    seen = np.all(np.isfinite(xy), axis=-1)
    tracks = Tracks(np.arange(n), xy, np.where(seen, 0, -1), np.full((xy.shape[1], 3), 7, np.uint8))
    return run_mod.Context(image_dir=tmp_path, out=OutputDir(tmp_path / "out"), config=PipelineConfig(**config),
                           images=images, tracks=tracks)


def test_outer_iteration_gives_the_self_calibration_straight_rays(tmp_path):
    """Through the projective, calibrate and metric stages on a distorted scene (k1 = -0.05; at -0.08
    and -0.1 the self-calibration of the bent rays of some seeded scenes finds no plausible K at
    all): auto keeps radial, and K_self_calibration — redone on the undistorted tracks — lands on
    the true principal point (within 3 px at 0.5 px noise, measured 0.14 px; the first pass, on bent
    rays, 14 px off), the final K within 1 px."""
    s, xy = _lens_scene(2, -0.05)
    ctx = _ctx(tmp_path, xy, s.image_size, mesh="none")
    run_mod.projective_stage(ctx)
    run_mod.calibrate_stage(ctx)
    run_mod.metric_stage(ctx)
    assert ctx.metric.camera_model == "radial"
    first = ctx.calibration.K  # the calibrate stage's, on bent rays
    K_self = ctx.metric.calibration.K  # the one the final adjustment started from
    assert ctx.metric.projective is not ctx.projective
    pp = lambda K: float(np.hypot(*(K[:2, 2] / K[2, 2] - K_LENS[:2, 2])))  # noqa: E731
    assert pp(K_self) < 3.0 and pp(K_self) < pp(first)
    assert ctx.metric.reconstruction.camera_model == "radial"
    K = ctx.metric.K_working
    assert pp(K) < 1.0 and abs(K[0, 0] / K_LENS[0, 0] - 1) < 2e-3
    doc = ctx.metric.distortion
    assert doc["model"] == "radial" and len(doc["outer_iterations"]) == 1
    assert abs(doc["k1"] + 0.05) < 4 * doc["sigma_k1"] + 1e-3


DATASETS = (Path(__file__).resolve().parent.parent.parent / "shared" / "datasets").resolve()


@pytest.mark.slow
def test_strecha_set_stays_pinhole(tmp_path):
    """fountain-P11's images are undistorted (Strecha et al. 2008): auto keeps the pinhole model, so
    K is the pinhole run's (issue 16's acceptance: K does not get worse)."""
    from pipeline.datasets import load_ground_truth
    from pipeline.ground_truth_errors import focal_error_percent, principal_point_error_px
    from pipeline.run import run_pipeline

    name = "fountain-P11"
    if not (DATASETS / name).is_dir():
        pytest.skip("../shared/datasets not present")
    gt = load_ground_truth(DATASETS / name)
    run_pipeline(DATASETS / name / "images", tmp_path / "out", PipelineConfig(mesh="none"))
    doc = json.loads((tmp_path / "out" / "calibration.json").read_text())
    assert doc["camera_model"] == "pinhole" and doc["radial_k1"] == 0.0
    K = np.array(doc["K"])
    assert focal_error_percent(K, gt.K).mean <= 0.2 and principal_point_error_px(K, gt.K) <= 3.0


def test_camera_model_option_and_radial_alias():
    """--radial is --camera-model radial; auto is the default; an unknown model is a usage error (exit 2)."""
    from pipeline.errors import EXIT_USAGE
    from sfmcal.errors import SfmcalError

    assert PipelineConfig().camera_model == "auto"
    assert PipelineConfig(radial=True).camera_model == "radial"
    assert PipelineConfig(radial=True, camera_model="radial2").camera_model == "radial2"
    with pytest.raises(SfmcalError) as e:
        PipelineConfig(camera_model="fisheye")
    assert exit_code(e.value) == EXIT_USAGE


def test_affine_part_of_the_undistortion():
    """No lens: the identity, nothing left (the fit is exact to rounding, ~1e-10 px at 1e3 px). A
    lens k1 = -0.06: the r^3 profile is far from affine — most of its shift stays (> 1/3)."""
    from pipeline.distortion import affine_part

    K = np.array([[920.0, 0.0, 510.0], [0.0, 918.0, 335.0], [0.0, 0.0, 1.0]])
    A, rest = affine_part(K, 0.0, 0.0, (1024, 683))
    np.testing.assert_allclose(A, np.eye(3), atol=1e-12)
    assert rest < 1e-9
    A, rest = affine_part(K, -0.06, 0.0, (1024, 683))
    assert rest > max_displacement(K, -0.06, 0.0, (1024, 683)) / 3


def test_outer_iteration_replaced_by_the_affine_map_only_below_the_noise():
    """A lens whose k1 and k2 nearly cancel beyond an affine map over the image (k1 -0.006, k2
    +0.012 at 920 px focal, 1024 x 683: 0.22 px left of a 0.36 px shift) is replaced by its affine
    map when the fit's RMS is above what is left, not when it is below; a k1 = -0.06 lens never is.
    The calibration mapped by A keeps metric cameras: A P_i = K' [R'_i | t'_i], K' upper triangular
    with a positive diagonal, R'_i rotations (to rounding, ~1e-15 relative)."""
    from pipeline.distortion import _affine_image, _below_the_noise, affine_part

    K = np.array([[920.0, 0.0, 510.0], [0.0, 918.0, 335.0], [0.0, 0.0, 1.0]])
    size = (1024, 683)
    _, rest = affine_part(K, -0.006, 0.012, size)
    fit = lambda k1, k2, rms: BundleResult(K, np.eye(3)[None], np.zeros((1, 3)), np.zeros((0, 3)), k1, rms, rms,  # noqa: E731
                                           np.zeros((1, 0), bool), k2=k2)
    skip = _below_the_noise(fit(-0.006, 0.012, 1.2 * rest), size)
    assert skip is not None and skip["non_affine_max_px"] == rest
    assert _below_the_noise(fit(-0.006, 0.012, 0.8 * rest), size) is None
    assert _below_the_noise(fit(-0.06, 0.0, 1.0), size) is None
    rng = np.random.default_rng(1)
    R = np.stack([rotation_about_axis(rng.normal(size=3), rng.uniform(0, 1)) for _ in range(3)])
    cams = np.concatenate([np.einsum("ij,njk->nik", K, R), (K @ rng.normal(size=(3, 3)).T).T[:, :, None]], axis=2)
    cal = CalibrationResult(K=K, plane_at_infinity=np.zeros(3), candidates=[], cameras=cams, timings={}, pairs=[],
                            motion_classes={}, method="surfit")
    A = np.asarray(skip["replaced_by_affine_map"])
    mapped = _affine_image(cal, A)
    np.testing.assert_allclose(mapped.cameras, np.einsum("ij,njk->nik", A, cams), rtol=1e-14, atol=1e-12)
    K2 = mapped.K
    assert np.allclose(np.tril(K2, -1), 0) and np.all(np.diag(K2) > 0) and K2[2, 2] == 1
    R2 = np.linalg.solve(K2, mapped.cameras[:, :, :3])
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", R2, R2), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)
    assert np.allclose(np.linalg.det(R2), 1.0)


def test_the_model_tests_robust_fit_is_the_adjustment_metric_bundle_reaches():
    """On the affine path the final adjustment of the most complex model is the model test's robust
    fit reweighted (:func:`reweighted_from`), not metric_bundle again from the self-calibration: both
    are the Huber adjustment of all the tracks with the same options, then the same reweighting by
    the keypoint sizes, so they end at the same estimate to within the reweighting's stopping rule
    (the noise law moves by < NOISE_RTOL): a tenth of K's own standard deviation."""
    from sfmcal.metric import intrinsics_covariance, reweighted_from

    s, xy = _lens_scene(1, -0.006)
    rng = np.random.default_rng(7)
    scales = np.exp(rng.uniform(np.log(1.8), np.log(16.0), xy.shape[:2]))
    xy = xy + rng.normal(size=xy.shape) * (0.03 * scales)[..., None]  # noise growing with the size
    opts = dict(sigma=NOISE_PX, scales=scales)
    ba, _ = metric_bundle(K_LENS, s.cameras, xy, **opts)
    sel = select_camera_model(ba, xy, sigma=NOISE_PX)
    assert sel.robust is not None and sel.robust.weights is ba.weights
    flags = dict(refine_k1=True, refine_k2=True)
    via = reweighted_from(sel.robust, xy, **flags, **opts)
    direct, _ = metric_bundle(K_LENS, s.cameras, xy, **flags, **opts)
    assert via.weights is not None and not np.array_equal(via.weights, ba.weights)  # reweighted
    cov, ssr, dof = intrinsics_covariance(direct, xy, **flags)
    sd = np.sqrt(np.diag(cov) * ssr / dof)  # fx, fy, cx, cy, k1, k2
    got = np.array([via.K[0, 0], via.K[1, 1], via.K[0, 2], via.K[1, 2], via.k1, via.k2])
    ref = np.array([direct.K[0, 0], direct.K[1, 1], direct.K[0, 2], direct.K[1, 2], direct.k1, direct.k2])
    assert np.all(np.abs(got - ref) < 0.1 * sd), (got - ref) / sd


def test_the_model_test_is_the_same_when_its_robust_fit_stops_on_a_negligible_chi_square(monkeypatch):
    """The robust fit of the most complex model stops once chi-square falls by < NEGLIGIBLE_CHI2 per
    step (it only picks the common observations and starts the least-squares fits, which converge
    fully): the statistics then agree with those of a fully converged robust fit to well within one
    unit of chi-square (the scale on which the test decides), and the decision is the same."""
    import sfmcal.metric as metric_mod

    s, xy = _lens_scene(2, -0.004)
    ba, _ = metric_bundle(K_LENS, s.cameras, xy, sigma=NOISE_PX)
    early = select_camera_model(ba, xy, sigma=NOISE_PX)
    monkeypatch.setattr(metric_mod, "NEGLIGIBLE_CHI2", 0.0)  # 0: the rule off, the fit converges fully
    full = select_camera_model(ba, xy, sigma=NOISE_PX)
    assert early.robust.iterations < full.robust.iterations  # the rule stopped it (4 against 5 here)
    assert early.chosen == full.chosen
    for a, b in zip(early.tests, full.tests):
        assert abs(a["likelihood_ratio"] - b["likelihood_ratio"]) < 0.5, (a, b)
        assert abs(a["wald_robust"] - b["wald_robust"]) < 0.5, (a, b)
    assert any(t["likelihood_ratio"] > 1.0 for t in full.tests)  # the statistics are not all ~0
