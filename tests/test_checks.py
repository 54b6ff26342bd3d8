"""The acceptance checks of pipeline.checks (issue 17): each trips on data made to fail exactly it;
a failing check ends the run with exit 7, one line, diagnosis.json and no calibration.json;
--accept-unverified writes calibration.json marked "verified": false; a good synthetic run and
the sample images pass every check."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import pipeline.checks as checks_mod
import pipeline.run as run_mod
from pipeline.calibration_json import calibration_document
from pipeline.cli import main
from pipeline.report import render_report
from pipeline.errors import EXIT_CALIBRATION_FAILED
from sfmcal.motion import normalised_cameras
from test_pipeline_stages import fake_ctx, replace_stages, scene  # noqa: F401  (scene: the shared 6-view fixture)

ROOT = Path(__file__).resolve().parents[1]
ALL = {"self_calibration_residual", "observations_kept", "bundle_adjustment_converged", "aspect_ratio", "skew",
       "principal_point", "focal_length", "self_calibration_agrees"}


@pytest.fixture(scope="module")
def good(scene, tmp_path_factory):
    """A synthetic run through the projective, calibrate and metric stages (6 views, 0.5 px)."""
    ctx = fake_ctx(tmp_path_factory.mktemp("chk"), scene, scale=(0.5, 0.5))
    run_mod.projective_stage(ctx)
    run_mod.calibrate_stage(ctx)
    run_mod.metric_stage(ctx)
    return ctx


def variant(ctx, **fields):
    """A shallow copy of ctx whose metric (reconstruction, ba, the calibration it started from) may
    be changed."""
    new = copy.copy(ctx)
    new.metric = copy.copy(ctx.metric)
    new.metric.reconstruction = copy.copy(ctx.metric.reconstruction)
    new.metric.ba = dataclasses.replace(ctx.metric.ba)
    new.metric.calibration = copy.copy(ctx.metric.calibration)
    new.config = dataclasses.replace(ctx.config, **fields)
    return new


def failed_names(ctx) -> set[str]:
    checks = checks_mod.run_checks(ctx)
    assert {c["name"] for c in checks} == ALL
    for c in checks:
        json.dumps(c)
        assert set(c) >= {"name", "value", "limit", "passed", "what_to_do"}
    return {c["name"] for c in checks if not c["passed"]}


@pytest.fixture
def imprecise(monkeypatch):
    """The BA's covariance of K made wide (5 % of the focal length in every entry): the data then do
    not measure K precisely, so a K outside the plausibility windows must fail."""
    def wide(ba, *a, **k):
        f = 0.5 * (ba.K[0, 0] + ba.K[1, 1])
        return np.diag([(0.05 * f) ** 2] * 5)
    monkeypatch.setattr(checks_mod, "intrinsics_covariance", wide)


def test_a_good_synthetic_run_passes_every_check(good):
    checks = checks_mod.run_checks(good)
    assert [c["name"] for c in checks if not c["passed"]] == []
    by = {c["name"]: c for c in checks}
    assert 0.3 < by["self_calibration_residual"]["value"] < 3.0  # the noise bootstrap predicts the residual
    assert by["observations_kept"]["value"] > 0.95


def test_residual_check_trips_on_a_wrong_self_calibration(good):
    bad = variant(good)
    K = bad.metric.calibration.K.copy()
    K[:2, :2] *= 1.25  # the plane at infinity kept, K 25 % off: the H^inf are no longer rotations
    bad.metric.calibration.K = K
    assert failed_names(bad) == {"self_calibration_residual"}


def test_observations_kept_trips_when_the_metric_step_loses_most_tracks(good):
    bad = variant(good)
    inl = bad.metric.ba.inliers.copy()
    inl[:, : int(0.7 * inl.shape[1])] = False  # 70 % of the tracks gone
    bad.metric.ba.inliers = inl
    assert failed_names(bad) == {"observations_kept"}


def test_converged_check_trips_on_a_capped_bundle_adjustment(good):
    bad = variant(good)
    bad.metric.ba.converged = False
    assert failed_names(bad) == {"bundle_adjustment_converged"}


def _with_K(ctx, change):
    """K (original px) of the reconstruction changed by ``change(K)``, the self-calibration's with it
    (so the agreement check sees the same focal length)."""
    bad = variant(ctx)
    rec = bad.metric.reconstruction
    rec.K = change(rec.K.copy())
    rec.K_self_calibration = change(rec.K_self_calibration.copy())
    return bad


def test_aspect_check_trips_on_an_implausible_imprecise_aspect(good, imprecise):
    def stretch(K):
        K[0, 0] *= 0.83  # fy / fx = 1.2 * 0.98, outside 0.87-1.18
        K[1, 1] *= 1.0
        return K
    assert failed_names(_with_K(good, stretch)) == {"aspect_ratio"}


def test_aspect_outside_the_window_passes_when_measured_precisely(good):
    def stretch(K):
        K[0, 0] *= 0.83
        return K
    checks = checks_mod.run_checks(_with_K(good, stretch))
    aspect = next(c for c in checks if c["name"] == "aspect_ratio")
    assert aspect["passed"] and aspect["detail"]["precise"] and aspect["value"] > aspect["limit"][1]


def test_skew_check_trips_on_a_large_refined_skew(good, imprecise):
    def skew(K):
        K[0, 1] = 0.05 * K[0, 0]
        return K
    bad = _with_K(good, skew)
    bad.config = dataclasses.replace(bad.config, refine_skew=True)
    assert failed_names(bad) == {"skew"}
    bad.config = dataclasses.replace(bad.config, refine_skew=False)  # held at 0: not measured, not checked
    assert failed_names(bad) == set()


def test_principal_point_check_trips_outside_the_central_region(good, imprecise):
    def shift(K):
        K[0, 2] = 0.8 * good.images.original_size[0]
        return K
    assert failed_names(_with_K(good, shift)) == {"principal_point"}


def test_principal_point_assumed_on_a_critical_motion_is_not_checked(good, imprecise):
    def shift(K):
        K[0, 2] = 0.8 * good.images.original_size[0]
        return K
    bad = _with_K(good, shift)
    bad.metric.calibration.assumptions = ["zero skew", "square pixels", "principal point at the image centre"]
    by = {c["name"]: c for c in checks_mod.run_checks(bad)}
    assert by["principal_point"]["passed"] and by["principal_point"]["limit"] == "assumed"
    assert by["aspect_ratio"]["limit"] == "assumed"


def test_focal_check_trips_beyond_a_pinhole_field_of_view(good, imprecise):
    def fisheye(K):
        K[:2, :2] *= 0.05 * good.images.original_size[0] / K[0, 0]  # f = 0.05 w: a 169 degree field
        return K
    assert failed_names(_with_K(good, fisheye)) == {"focal_length"}


def test_agreement_check_trips_when_self_calibration_and_ba_disagree(good):
    bad = variant(good)
    rec = bad.metric.reconstruction
    Ks = rec.K_self_calibration.copy()
    Ks[:2, :2] *= 1.10
    rec.K_self_calibration = Ks
    assert failed_names(bad) == {"self_calibration_agrees"}


def test_covariance_of_K_matches_the_scatter_of_repeated_noise(scene):
    """The BA covariance (JtJ inverse) predicts the focal length's spread over noise draws within a factor 2."""
    from sfmcal.bundle import bundle_adjust

    R, t, X, x0 = scene.R, scene.t, scene.points, scene.tracks_clean
    rng = np.random.default_rng(1)
    fs, sds = [], []
    for _ in range(12):
        xy = x0 + rng.normal(0, 0.5, x0.shape)
        ba = bundle_adjust(scene.K, R, t, X, xy, max_nfev=50)
        fs.append(ba.K[0, 0])
        sds.append(np.sqrt(checks_mod.intrinsics_covariance(ba, xy)[0, 0]))
    ratio = np.std(fs, ddof=1) / np.mean(sds)
    assert 0.5 < ratio < 2.0, ratio


# ------------------------------------------------------------------------ through the pipeline
def _fake_run(monkeypatch, good, converged: bool):
    """Stages in place of run_pipeline's that hand it ``good``'s results (the metric one with its BA
    marked converged or not); export and report do nothing."""
    def images(ctx):
        ctx.images = good.images

    def upstream(ctx):
        ctx.tracks = good.tracks

    def projective(ctx):
        ctx.projective = good.projective

    def calibrate(ctx):
        ctx.calibration = good.calibration

    def metric(ctx):
        ctx.metric = copy.copy(good.metric)
        ctx.metric.ba = dataclasses.replace(good.metric.ba, converged=converged)

    replace_stages(monkeypatch, images=images, features=None, matching=None, two_view=None, tracks=upstream,
                   projective=projective, calibrate=calibrate, metric=metric, export=None, report=None)


def test_a_failing_check_exits_7_with_one_line_and_a_diagnosis(tmp_path, monkeypatch, capsys, good):
    _fake_run(monkeypatch, good, converged=False)
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as e:
        main(["run", str(tmp_path), "-o", str(out), "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == EXIT_CALIBRATION_FAILED
    assert len(err) == 1 and err[0].startswith("sfmcal: error: the calibration failed its acceptance checks")
    assert "bundle_adjustment_converged" in err[0] and "--accept-unverified" in err[0]
    assert not (out / "calibration.json").exists()
    diag = json.loads((out / "diagnosis.json").read_text())
    assert diag["verified"] is False and diag["failed"] == ["bundle_adjustment_converged"]
    assert {c["name"] for c in diag["checks"]} == ALL
    assert "diagnosis.json" in json.loads((out / ".sfmcal-manifest.json").read_text())["files"]


def test_accept_unverified_writes_calibration_marked_unverified(tmp_path, monkeypatch, capsys, good):
    _fake_run(monkeypatch, good, converged=False)
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as e:
        main(["run", str(tmp_path), "-o", str(out), "-q", "--accept-unverified"])
    assert e.value.code == 0
    doc = json.loads((out / "calibration.json").read_text())
    assert doc["verified"] is False and doc["failed_checks"] == ["bundle_adjustment_converged"]
    assert {c["name"] for c in doc["checks"]} == ALL and not (out / "diagnosis.json").exists()


def test_a_verified_result_lists_its_checks_in_calibration_json_and_the_report(tmp_path, monkeypatch, good):
    _fake_run(monkeypatch, good, converged=True)
    out = tmp_path / "o"
    run_mod.run_pipeline(tmp_path, out, run_mod.PipelineConfig(mesh="none"))
    doc = json.loads((out / "calibration.json").read_text())
    assert doc["verified"] is True and "failed_checks" not in doc
    assert [c["passed"] for c in doc["checks"]] == [True] * len(ALL)
    page = render_report(good.metric.reconstruction, good.calibration, checks=doc["checks"])
    assert "Acceptance checks" in page and "observations_kept" in page and "FAILED" not in page
    failing = [dict(c, passed=False) if c["name"] == "skew" else c for c in doc["checks"]]
    assert "FAILED" in render_report(good.metric.reconstruction, good.calibration, checks=failing)
    good.checks = doc["checks"]
    assert calibration_document(good)["verified"] is True


@pytest.mark.slow
def test_the_sample_images_pass_every_check(sample_run):
    """`sfmcal run sample_images` (conftest.py's run, shared): verified, every check passed."""
    doc = json.loads((sample_run / "calibration.json").read_text())
    assert doc["verified"] is True, [c for c in doc["checks"] if not c["passed"]]
    assert {c["name"] for c in doc["checks"]} == ALL


def test_the_noise_bootstrap_leaves_out_a_view_with_a_rotation_but_no_translation(good):
    """A view whose t alone is NaN has no pose (sfmcal.bundle.posed): the bootstrap leaves it out
    exactly as a view with neither R nor t. Projected with its NaN t it made every replicate's
    resection fail, so the residual check had no bootstrap and passed whatever the residual."""
    ba = good.metric.ba
    use = np.asarray(ba.inliers, bool)
    xy = np.asarray(good.tracks.xy, float)
    t, R = ba.t.copy(), ba.R.copy()
    t[1] = np.nan
    R[1] = np.nan
    kw = dict(sigma=0.5, image_size=good.images.size, replicates=4, refit=False)
    t_only = checks_mod.noise_bootstrap(dataclasses.replace(ba, t=t), xy, use, **kw).residual
    neither = checks_mod.noise_bootstrap(dataclasses.replace(ba, t=t, R=R), xy, use, **kw).residual
    assert np.all(np.isfinite(t_only))
    np.testing.assert_array_equal(t_only, neither)


def test_the_noise_bootstrap_leaves_out_a_view_too_weak_to_resect(good):
    """A registered view with fewer inlier observations than the DLT needs (6, HZ §7.1) is left out
    of the bootstrap, as if unregistered; before, its resection failed in every replicate, so the
    bootstrap had none and the residual check passed unmeasured."""
    ba = good.metric.ba
    use = np.asarray(ba.inliers, bool).copy()
    keep = np.flatnonzero(use[1])[:4]
    use[1] = False
    use[1, keep] = True
    xy = np.asarray(good.tracks.xy, float)
    R, t = ba.R.copy(), ba.t.copy()
    R[1], t[1] = np.nan, np.nan
    kw = dict(sigma=0.5, image_size=good.images.size, replicates=4, refit=False)
    weak = checks_mod.noise_bootstrap(ba, xy, use, **kw).residual
    without = checks_mod.noise_bootstrap(dataclasses.replace(ba, R=R, t=t), xy, use, **kw).residual
    assert np.all(np.isfinite(weak))
    np.testing.assert_array_equal(weak, without)


def test_unregistered_views_are_normalised_to_nan_without_a_runtime_warning():
    """A run with unregistered views printed numpy's "invalid value encountered in divide" from the
    residual check (castle-P19's every second view, 8 of 10 registered): the NaN rows are now left
    NaN without the division (sfmcal.motion.normalised_cameras, which the checks and the calibrator
    share)."""
    import warnings

    P = np.random.default_rng(0).normal(size=(3, 3, 4))
    P[1] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cams, _ = normalised_cameras(P, (640, 480))
    assert np.isnan(cams[1]).all()
    np.testing.assert_allclose(np.linalg.norm(cams[[0, 2]], axis=(1, 2)), 1.0, rtol=1e-12)


def _plane_fitted_residual(cameras: np.ndarray, image_size) -> float:
    """Eq. 21 at the plane the self-calibration's polish would fit to ``cameras`` (c, 3, 4), K from
    its linear omega*: the statistic of the residual check, on a projective stage's cameras."""
    import itertools

    from scipy.optimize import least_squares

    from sfmcal.linalg import upper_cholesky
    from sfmcal.stratified import infinite_homographies, omega_from_homographies, rotation_residual

    cams, _ = normalised_cameras(cameras, image_size)
    pairs = list(itertools.combinations(range(len(cams)), 2))
    a = least_squares(lambda a: checks_mod._residual_vector(cams, a, pairs), np.zeros(3), method="lm").x
    K = upper_cholesky(omega_from_homographies(infinite_homographies(cams, a, pairs)))
    return float(rotation_residual(cams, a, K, pairs))


def test_the_noise_bootstrap_predicts_the_projective_stages_residual_on_short_tracks():
    """castle-P19's every second view was refused with a K 0.13 % off: its projective cameras' Eq. 21
    residual was 19.6 times the bootstrap's, which resected each camera by a DLT from points
    triangulated by the TRUE cameras. Where views share few, short tracks the projective adjustment
    moves the points with the cameras, and the cameras are far less certain than that: the
    bootstrap now adjusts them as the projective stage does (sfmcal.projective.adjusted_near).

    A scene of 8 views and 1200 points, each seen in 2 or 3 consecutive views, Gaussian noise 0.4 px:
    the projective stage itself (pipeline.projective.reconstruct, 5 draws) against the bootstrap's
    prediction (16 replicates). Measured 1.0 (the DLT's was 5.9). The bound: the statistic's spread
    is 40 % of its mean, so the ratio of a 5-draw mean to a 16-replicate mean has a relative
    sd of about 0.2; a factor of 2 either way is over 3 sd."""
    from types import SimpleNamespace

    from pipeline.projective import reconstruct
    from sfmcal.synthetic import random_scene

    rng = np.random.default_rng(1)
    K = np.array([[900.0, 0.0, 512.0], [0.0, 900.0, 384.0], [0.0, 0.0, 1.0]])
    size, n, m, sigma = (1024, 768), 8, 1200, 0.4
    sc = random_scene(rng, n, n_points=m, noise=0.0, K=K, image_size=size)
    seen = np.zeros((n, m), bool)
    for j in range(m):
        length = rng.integers(2, 4)
        start = rng.integers(0, n - length + 1)
        seen[start:start + length, j] = True
    clean = np.where(seen[..., None], sc.tracks_clean, np.nan)
    truth = SimpleNamespace(K=K, R=sc.R, t=sc.t, points=sc.points)
    boot = checks_mod.noise_bootstrap(truth, clean, seen, sigma, size).residual
    actual = []
    for d in range(5):
        rec, _ = reconstruct(clean + rng.normal(0.0, sigma, clean.shape), np.random.default_rng(d), size)
        assert rec.registered.all()
        actual.append(_plane_fitted_residual(rec.cameras, size))
    ratio = np.mean(actual) / np.mean(boot)
    assert 0.5 < ratio < 2.0, (actual, boot)


def test_the_noise_bootstrap_predicts_the_constrained_self_calibrations_spread(tmp_path):
    """On a critical motion the self-calibration fits one focal length with the plane (the principal
    point at the centre, sfmcal.constrained). The bootstrap now fits it as well, so the agreement
    check weighs the gap between it and the final K by its spread (temple's first 7 views were
    refused by a flat 5 % bound at 7.1 %, with a final K 0.35 % off), not by a stated bound.

    A turntable of 8 views (300 points, 0.5 px Gaussian): the spread of the constrained focal length
    over 8 noise draws through the projective and calibrate stages against the bootstrap's (16
    replicates). Measured 0.81. The bound: the log of a ratio of sds from 7 and 15 dof has an sd of
    about 0.32; 0.4 to 2.5 is about 2.9 sd either way."""
    from types import SimpleNamespace

    from sfmcal.constrained import ASSUMPTIONS, centred_calibration
    from sfmcal.synthetic import turntable_scene

    K = centred_calibration(700.0, (640, 480))
    sc = turntable_scene(np.random.default_rng(3), 8, K, noise=0.0)
    seen = np.all(np.isfinite(sc.tracks_clean), axis=-1)
    truth = SimpleNamespace(K=K, R=sc.R, t=sc.t, points=sc.points)
    boot_K = checks_mod.noise_bootstrap(truth, sc.tracks_clean, seen, 0.5, sc.image_size, refit=False).K
    assert np.all(np.isfinite(boot_K)) and np.all(boot_K[:, 0] == boot_K[:, 1])
    np.testing.assert_allclose(boot_K[:, 2:4], [[319.5, 239.5]] * len(boot_K), atol=1e-9)
    rng = np.random.default_rng(11)
    fs = []
    for d in range(8):
        noisy = dataclasses.replace(sc, tracks=sc.tracks_clean + rng.normal(0.0, 0.5, sc.tracks_clean.shape))
        ctx = fake_ctx(tmp_path / str(d), noisy, method="modulus-lm")
        run_mod.projective_stage(ctx)
        run_mod.calibrate_stage(ctx)
        assert ctx.calibration.assumptions == list(ASSUMPTIONS)
        fs.append(ctx.calibration.K[0, 0])
    ratio = np.std(fs, ddof=1) / np.std(boot_K[:, 0], ddof=1)
    assert 0.4 < ratio < 2.5, (fs, boot_K[:, 0])


def _bootstrap_with(boot, residual_scale: float):
    """``boot`` with its residuals scaled (the noise-only size made smaller than the measured)."""
    return checks_mod.Bootstrap(boot.residual * residual_scale, boot.K, boot.spread)


def test_the_residual_check_passes_intrinsics_that_differ_between_shots_within_the_targets(good):
    """Focus breathing and image stabilisation move a consumer camera's K a little between shots
    (the consumer stand-ins' sets 11-12: f by 0.3 %, the principal point by about 3 px). The Eq. 21
    residual then exceeds the noise's, and the check refused a K 0.3 % off. Beyond its limit it now
    passes when the views' own intrinsics in the upgrade differ by no more than the noise makes
    them (their excess standard deviations within the accuracy targets over Z999), and says so in
    calibration.json's warnings. A self-calibration 3 % off, plane kept, makes them differ by
    about 2 % and still fails: so does the residual beyond its limit with no bootstrap spread."""
    m = good.metric
    size = tuple(good.images.size)
    use = np.zeros(np.asarray(m.ba.inliers).shape, bool)
    use[:, m.projective.selected] = m.projective.inliers
    boot = checks_mod.noise_bootstrap(m.ba, good.tracks.xy, use, float(m.projective.sigma), size)
    as_run = checks_mod.check_rotation_residual(m.projective, m.calibration, size, boot)
    assert as_run["passed"] and as_run["detail"]["passed_as"] == "noise"
    small = _bootstrap_with(boot, as_run["value"] / (4 * as_run["limit"]))  # measured = 4 x the limit
    shots = checks_mod.check_rotation_residual(m.projective, m.calibration, size, small)
    assert shots["value"] > shots["limit"]
    assert shots["passed"] and shots["detail"]["passed_as"] == "intrinsics varying between shots"
    assert checks_mod.warnings_of([shots]) and not checks_mod.warnings_of([as_run])
    wrong = copy.copy(m.calibration)
    wrong.K = m.calibration.K.copy()
    wrong.K[:2, :2] *= 1.03
    bad = checks_mod.check_rotation_residual(m.projective, wrong, size, small)
    excess = bad["detail"]["between_shots"]["excess_sd"]
    assert not bad["passed"] and excess["focal_relative"] > checks_mod.PRECISE_FOCAL / checks_mod.Z999
    none = checks_mod.Bootstrap(small.residual, small.K, np.full_like(small.spread, np.nan))
    assert not checks_mod.check_rotation_residual(m.projective, m.calibration, size, none)["passed"]
    # the report's banner says so too, as calibration.json's warnings do
    page = render_report(m.reconstruction, good.calibration, checks=[shots])
    assert "differ between shots" in page and "differ between shots" not in render_report(
        m.reconstruction, good.calibration, checks=[as_run])


def test_view_intrinsics_spread_reads_each_views_K_without_its_references_crosstalk():
    """Noiseless metric cameras K_i [R_i | t_i] (plane at infinity a = 0, K their mean): with one K
    every view's K_i is K (spreads 0 to rounding); with the focal length alone moved between views
    (sd 0.7 %), the focal spread is the views' own and the aspect's and principal point's stay under
    a tenth of it (measured 0.02 and 0.06: the least spread reference's own focal length still
    differs from the mean a little). Anchored on view 0 instead, a view's own focal length showed
    as a principal-point spread of up to 0.7 times the focal one (a synthetic 10-view scene)."""
    from sfmcal.linalg import rotation_about_axis
    from sfmcal.motion import image_normalising_transform

    rng = np.random.default_rng(4)
    size, n = (1000, 800), 10
    K = np.array([[1000.0, 0.0, 500.0], [0.0, 1000.0, 400.0], [0.0, 0.0, 1.0]])
    R = np.stack([rotation_about_axis(rng.normal(size=3), rng.uniform(0.2, 0.6)) for _ in range(n)])
    t = rng.normal(size=(n, 3))
    T = image_normalising_transform(size)

    def spread(Ks):
        cams = np.einsum("ij,njk->nik", T, Ks @ np.concatenate([R, t[:, :, None]], axis=2))
        Kn = T @ np.mean(Ks, axis=0)
        return checks_mod.view_intrinsics_spread(cams, np.zeros(3), Kn / Kn[2, 2], size)

    np.testing.assert_allclose(spread(np.repeat(K[None], n, axis=0)), 0.0, atol=1e-9)
    Ks = np.repeat(K[None], n, axis=0)
    Ks[:, :2, :2] *= (1.0 + 0.007 * rng.normal(size=n))[:, None, None]
    f_sd, aspect_sd, pp_sd = spread(Ks)
    true_sd = np.std(Ks[:, 0, 0], ddof=1) / np.mean(Ks[:, 0, 0])
    assert abs(f_sd / true_sd - 1) < 0.3 and aspect_sd < 0.1 * true_sd and pp_sd < 0.1 * true_sd, (f_sd, true_sd, pp_sd)


def test_the_between_shots_simulation_is_the_noise_without_variation_and_grows_with_it(good):
    """between_shots_K_error adjusts one K to shots whose own K differ by the given spreads. With no
    spread its RMS error is the noise's: within a factor 2 of K_std's sigma (16 replicates: the
    RMS has a relative sd of about 18 %). With the focal length moved 1 % and the principal point
    0.5 % of the width between shots, fx's error grows beyond the noise's by more than the shots'
    own sd over sqrt(views) (their mean is all a shared K could recover)."""
    m = good.metric
    ba = m.ba
    w = good.images.size[0]
    kw = dict(square_pixels=m.square_pixels, fix_principal_point=False)
    none = checks_mod.between_shots_K_error(ba, {"focal_relative": 0.0, "principal_point_width_fraction": 0.0},
                                            0.5, w, **kw)
    sd = np.sqrt(np.diag(checks_mod.intrinsics_covariance(ba, good.tracks.xy, square_pixels=m.square_pixels)))[:4]
    ratio = none / sd
    assert np.all((0.5 < ratio) & (ratio < 2.0)), (none, sd)
    moved = checks_mod.between_shots_K_error(ba, {"focal_relative": 0.01, "principal_point_width_fraction": 0.005},
                                             0.5, w, **kw)
    n = int(np.sum(np.all(np.isfinite(ba.t), axis=1)))
    assert moved[0] > np.hypot(none[0], 0.01 * ba.K[0, 0] / np.sqrt(n)), (moved, none)
    assert np.all(moved[2:] > none[2:])


def test_the_between_shots_simulation_survives_failing_adjustments(good, monkeypatch):
    """A replicate whose adjustment fails is left out; with none left the simulation says NaN, and the
    warning and K_std then carry no simulated error (no traceback from the checks)."""
    def singular(*a, **k):
        raise np.linalg.LinAlgError("singular")

    monkeypatch.setattr(checks_mod, "bundle_adjust", singular)  # the name the checks call
    m = good.metric
    rms = checks_mod.between_shots_K_error(m.ba, {"focal_relative": 0.003, "principal_point_width_fraction": 0.003},
                                           0.5, good.images.size[0], square_pixels=m.square_pixels,
                                           fix_principal_point=False)
    assert np.all(np.isnan(rms))
    check = {"name": "self_calibration_residual", "detail": {"passed_as": "intrinsics varying between shots",
             "between_shots": {"excess_sd": {"focal_relative": 0.003, "aspect": 0.0,
                                             "principal_point_width_fraction": 0.003}, "K_error_rms_px": None}}}
    assert checks_mod.warnings_of([check]) and checks_mod.k_std_between_shots([check]) == {}
