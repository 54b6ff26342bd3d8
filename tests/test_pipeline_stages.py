"""The stages after matching, each on small synthetic inputs with exact truths.

two_view: F for a scene with depth, a homography for a pure rotation and for a planar scene,
DegenerateError when every pair is a homography; tracks: union-find exactness, inconsistent
tracks, largest image group; projective + calibrate + metric on a synthetic scene through the
stage functions; the original-size conversion; a CalibrationError reaching the CLI as one line.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import pipeline.calibrate as calibrate_stage
import pipeline.projective as projective_stage
import pipeline.run as run_mod
from pipeline.calibration_json import calibration_document
from pipeline.cli import main
from pipeline.features import Features
from pipeline.images import ImageSet
from pipeline.layout import OutputDir
from pipeline.projective import ProjectiveResult
from pipeline.run import PipelineConfig
from pipeline.tracks import Tracks, build_tracks, largest_image_group, pair_inlier_matches, tracks_from_matches
from pipeline.two_view import PairGeometry, check_not_degenerate, estimate_pair, gric
from pipeline.errors import EXIT_CALIBRATION_FAILED, exit_code
from sfmcal.errors import CalibrationError, DegenerateError, SfmcalError
from sfmcal.linalg import rotation_about_axis
from sfmcal.synthetic import random_scene

K_TRUE = np.array([[800.0, 0.0, 330.0], [0.0, 780.0, 235.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def project(K, R, t, X):
    Y = X @ R.T + t
    return (Y[:, :2] / Y[:, 2:]) @ K[:2, :2].T + K[:2, 2]


def with_outliers(rng, x_b, frac, size=SIZE):
    x_b = x_b.copy()
    k = rng.choice(len(x_b), int(frac * len(x_b)), replace=False)
    x_b[k] = rng.uniform([0, 0], size, (len(k), 2))
    return x_b, k


# ----------------------------------------------------------------------------- two-view


def test_gric_prefers_fewer_dimensions_for_equal_residuals():
    e = np.zeros(100)
    # same zero residuals: H (d=2, k=8) costs 100 log 4 less than F (d=3, k=7) minus log(400)
    assert gric(e, 1.0, 2, 8) == pytest.approx(gric(e, 1.0, 3, 7) - 100 * np.log(4) + np.log(400))
    # capped residuals: lambda3 (r - d) per point
    assert gric(np.full(10, 1e9), 1.0, 3, 7) == pytest.approx(10 * 2 + 30 * np.log(4) + 7 * np.log(40))


def test_scene_with_depth_is_an_F_pair_with_its_inliers():
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-1, 1, 300), rng.uniform(-1, 1, 300), rng.uniform(4, 8, 300)])
    R = rotation_about_axis(np.array([0.1, 1.0, 0.05]), np.radians(12))
    t = np.array([-0.8, 0.1, 0.2])
    xa = project(K_TRUE, np.eye(3), np.zeros(3), X) + rng.normal(0, 0.3, (300, 2))
    xb = project(K_TRUE, R, t, X) + rng.normal(0, 0.3, (300, 2))
    xb, bad = with_outliers(rng, xb, 0.2)
    g = estimate_pair(xa, xb, rng, SIZE)
    assert g.model == "F" and g.motion_class == "general"
    truth = np.ones(300, bool)
    truth[bad] = False
    assert np.sum(g.inliers & ~truth) <= 3 and np.sum(~g.inliers & truth) <= 6
    assert 0.2 <= g.sigma <= 0.45  # estimated noise, true 0.3 px
    # F is the true one: F_true = K^-T [t]x R K^-1 up to scale and sign
    Ki = np.linalg.inv(K_TRUE)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F_true = Ki.T @ tx @ R @ Ki
    F_true /= np.linalg.norm(F_true)
    F = g.F / np.linalg.norm(g.F)
    assert min(np.linalg.norm(F - F_true), np.linalg.norm(F + F_true)) < 0.02


def test_pure_rotation_is_a_homography_pair():
    rng = np.random.default_rng(2)
    X = np.column_stack([rng.uniform(-1, 1, 300), rng.uniform(-1, 1, 300), rng.uniform(3, 9, 300)])
    R = rotation_about_axis(np.array([0.3, 1.0, 0.1]), np.radians(10))
    xa = project(K_TRUE, np.eye(3), np.zeros(3), X) + rng.normal(0, 0.3, (300, 2))
    xb = project(K_TRUE, R, np.zeros(3), X) + rng.normal(0, 0.3, (300, 2))
    xb, _ = with_outliers(rng, xb, 0.15)
    g = estimate_pair(xa, xb, rng, SIZE)
    assert g.model == "H" and g.motion_class == "unifocal"
    assert g.gric_H < g.gric_F
    H_true = K_TRUE @ R @ np.linalg.inv(K_TRUE)
    H = g.H / g.H[2, 2]
    assert np.allclose(H, H_true / H_true[2, 2], atol=5e-3 * np.abs(H_true).max())


def test_planar_scene_is_a_homography_pair():
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(-1, 1, 300), rng.uniform(-1, 1, 300), np.full(300, 6.0)])
    R = rotation_about_axis(np.array([0.0, 1.0, 0.2]), np.radians(15))
    t = np.array([-1.5, 0.2, 0.3])
    xa = project(K_TRUE, np.eye(3), np.zeros(3), X) + rng.normal(0, 0.3, (300, 2))
    xb = project(K_TRUE, R, t, X) + rng.normal(0, 0.3, (300, 2))
    g = estimate_pair(xa, xb, rng, SIZE)
    assert g.model == "H"


def test_homography_inliers_needed_is_the_gric_bound():
    """An H with ``need`` exact inliers and every other match just outside the threshold (each at
    the least cost an outlier can have) reaches the F's GRIC; with one inlier fewer it cannot."""
    from pipeline.two_view import homography_inliers_needed

    for n, sigma, threshold, frac in ((300, 0.3, 1.5, 0.7), (150, 0.5, 1.5, 0.5), (500, 0.2, 1.0, 0.9)):
        g_F = gric(np.r_[np.zeros(int(frac * n)), np.full(n - int(frac * n), 9.0)], sigma, 3, 7)
        need = homography_inliers_needed(g_F, n, sigma, threshold)
        assert 0 < need <= n

        def g_H(inliers):
            return gric(np.r_[np.zeros(inliers), np.full(n - inliers, 0.5 * threshold**2 * (1 + 1e-12))], sigma, 2, 8)

        assert g_H(need) <= g_F < g_H(need - 1)
    assert homography_inliers_needed(10.0, 300, 0.3) == 301  # below an error-free H's GRIC: none can win


@pytest.mark.parametrize("scene", ["general", "rotation", "plane", "dominant plane"])
def test_the_homography_floor_does_not_change_the_model_chosen(scene, monkeypatch):
    """estimate_pair stops the H search at the inlier count an H needs to beat F's GRIC; the model
    (and for an H pair the class) is the one a full 2000-sample search chooses."""
    import pipeline.two_view as tv

    rng = np.random.default_rng(11)
    X = np.column_stack([rng.uniform(-1, 1, 300), rng.uniform(-1, 1, 300), rng.uniform(4, 8, 300)])
    if scene in ("plane", "dominant plane"):
        X[: 300 if scene == "plane" else 240, 2] = 6.0
    R = rotation_about_axis(np.array([0.1, 1.0, 0.2]), np.radians(12))
    t = np.zeros(3) if scene == "rotation" else np.array([-1.2, 0.2, 0.3])
    xa = project(K_TRUE, np.eye(3), np.zeros(3), X) + rng.normal(0, 0.3, (300, 2))
    xb, _ = with_outliers(rng, project(K_TRUE, R, t, X) + rng.normal(0, 0.3, (300, 2)), 0.2)
    fast = estimate_pair(xa, xb, np.random.default_rng(0), SIZE)
    monkeypatch.setattr(tv, "homography_inliers_needed", lambda *a, **k: 0)
    full = estimate_pair(xa, xb, np.random.default_rng(0), SIZE)
    assert (fast.model, fast.motion_class) == (full.model, full.motion_class)
    assert fast.model == ("F" if scene in ("general", "dominant plane") else "H")
    if fast.model == "H":
        assert fast.gric_H == pytest.approx(full.gric_H, rel=1e-3)


def test_two_view_class_is_chosen_by_gric_and_survives_the_cache():
    """A turntable step (sfmcal.synthetic.turntable_scene, ~7.5 degrees, 0.5 px): F, class
    "turntable" with the lowest of the four F classes' GRIC; cached and loaded back unchanged."""
    from pipeline.layout import decode_product, encode_product
    from pipeline.two_view import TwoViewResult
    from sfmcal.motion import F_CLASS_PARAMETERS
    from sfmcal.synthetic import turntable_scene

    K = np.array([[700.0, 0.0, 319.5], [0.0, 700.0, 239.5], [0.0, 0.0, 1.0]])
    sc = turntable_scene(np.random.default_rng(8), 8, K, noise=0.5, arc_deg=60.0)
    rng = np.random.default_rng(9)
    xb, _ = with_outliers(rng, sc.tracks[1], 0.15)
    g = estimate_pair(sc.tracks[0], xb, rng, SIZE)
    assert g.model == "F" and g.motion_class == "turntable"
    assert set(g.class_gric) == set(F_CLASS_PARAMETERS) and min(g.class_gric, key=g.class_gric.get) == "turntable"
    assert g.class_gric["general"] == pytest.approx(g.gric_F)  # the same criterion as the F/H choice
    back = decode_product(*encode_product(TwoViewResult({(0, 1): g}))).pairs[(0, 1)]
    assert back.motion_class == g.motion_class and back.class_gric == g.class_gric
    assert np.array_equal(back.inliers, g.inliers) and np.array_equal(back.F, g.F) and back.sigma == g.sigma


def _geom(model):
    return PairGeometry(np.eye(3), np.eye(3), np.ones(30, bool), model, "unifocal", 1.0, 0.0, 30, 30)


def test_all_homographies_is_a_degenerate_error():
    with pytest.raises(DegenerateError, match="only rotated or the scene is planar") as e:
        check_not_degenerate({(0, 1): _geom("H"), (1, 2): _geom("H")})
    assert exit_code(e.value) == 6
    check_not_degenerate({(0, 1): _geom("H"), (1, 2): _geom("F")})  # one F pair suffices here
    with pytest.raises(SfmcalError):
        check_not_degenerate({})


# ----------------------------------------------------------------------------- tracks


def test_union_find_tracks_are_exact_and_inconsistent_ones_dropped():
    # images with 5, 4, 3 keypoints
    matches = {
        (0, 1): np.array([[0, 1], [2, 3], [4, 0]]),
        (1, 2): np.array([[1, 2], [3, 0], [2, 1]]),
        (0, 2): np.array([[0, 2], [3, 1]]),  # (0,3)-(2,1)-(1,2): track {0:3, 1:2, 2:1}
    }
    # 0:0-1:1-2:2 (three views, closed by (0,2)); 0:2-1:3-2:0; 0:4-1:0 (two views);
    # and (1,2) [2,1] + (0,2) [3,1]: {0:3, 1:2, 2:1}
    kp, n_bad = build_tracks([5, 4, 3], matches)
    cols = {tuple(kp[:, c]) for c in range(kp.shape[1])}
    assert n_bad == 0
    assert cols == {(0, 1, 2), (2, 3, 0), (4, 0, -1), (3, 2, 1)}
    # an inconsistent chain: image 0 keypoints 0 and 1 end in one track through image 1
    bad = {(0, 1): np.array([[0, 0], [1, 1]]), (1, 2): np.array([[0, 0], [1, 0]]), (0, 2): np.array([[2, 1]])}
    kp, n_bad = build_tracks([3, 2, 2], bad)
    assert n_bad == 1 and kp.shape[1] == 1 and tuple(kp[:, 0]) == (2, -1, 1)


def test_largest_image_group():
    assert largest_image_group(7, [(0, 1), (1, 2), (4, 5)]).tolist() == [0, 1, 2]
    assert largest_image_group(7, [(0, 1), (3, 4), (4, 5), (5, 6)]).tolist() == [3, 4, 5, 6]


def synthetic_features(scene, rng):
    """Features whose keypoints are the scene's tracks in a random order per image."""
    feats, perms = [], []
    for i in range(len(scene.tracks)):
        p = rng.permutation(scene.tracks.shape[1])
        feats.append(Features(scene.tracks[i, p], np.zeros((len(p), 128), np.float32),
                              np.full((len(p), 3), 10 * i, np.uint8), 2.0 + i + p / len(p)))
        perms.append(np.argsort(p))  # point j is keypoint perms[i][j]
    return feats, perms


def test_tracks_from_synthetic_matches_recover_the_points():
    rng = np.random.default_rng(4)
    scene = random_scene(rng, 4, n_points=60, noise=0.0)
    feats, perms = synthetic_features(scene, rng)
    # every pair sees points; pair (0, 3) kept out as a homography pair
    matches, geoms = {}, {}
    for i in range(4):
        for j in range(i + 1, 4):
            pts = np.arange(60) if (i, j) != (1, 2) else np.arange(30)
            matches[(i, j)] = np.stack([perms[i][pts], perms[j][pts]], axis=1)
            model = "H" if (i, j) == (0, 3) else "F"
            geoms[(i, j)] = PairGeometry(np.eye(3), np.eye(3), np.ones(len(pts), bool), model, "general",
                                         0, 0, len(pts), 0)
    inl = pair_inlier_matches(matches, geoms)
    assert (0, 3) not in inl
    tr = tracks_from_matches(feats, inl)
    assert tr.images.tolist() == [0, 1, 2, 3] and tr.xy.shape == (4, 60, 2)
    # each track is one scene point: match its xy to the truth
    j = np.argmin(np.linalg.norm(tr.xy[0][:, None] - scene.tracks[0][None], axis=-1), axis=1)
    assert sorted(j.tolist()) == list(range(60))
    assert np.array_equal(tr.xy, scene.tracks[:, j])
    assert tr.colours.tolist() == [[15, 15, 15]] * 60  # mean of 0, 10, 20, 30
    # each observation carries its keypoint's size (point j is keypoint perms[i][j] of size 2 + i + p/60)
    assert np.array_equal(tr.scale, np.stack([f.sizes[tr.keypoint[i]] for i, f in enumerate(feats)]))


def test_too_few_linked_images_is_an_error():
    rng = np.random.default_rng(5)
    scene = random_scene(rng, 3, n_points=20)
    feats, perms = synthetic_features(scene, rng)
    with pytest.raises(SfmcalError, match="only 2 images") as e:
        tracks_from_matches(feats, {(0, 1): np.stack([perms[0], perms[1]], axis=1)})
    assert exit_code(e.value) == 5


# ----------------------------------------------------------------------------- projective -> metric


def replace_stages(monkeypatch, **stages):
    """Run ``run_pipeline`` with these functions ``stage(ctx) -> None`` in place of the named stages of
    :mod:`pipeline.run` (None: a stage that does nothing)."""
    for name, fn in stages.items():
        assert name in run_mod.STAGE_ORDER, name
        monkeypatch.setattr(run_mod, f"{name}_stage", fn if fn is not None else (lambda ctx: None))


def image_set(size, scale=(1.0, 1.0), n=5):
    w, h = size
    return ImageSet(names=[f"v{i}.png" for i in range(n)], colour=[], grey=[],
                    original_size=(int(round(w / scale[0])), int(round(h / scale[1]))), size=size,
                    scale=scale, file_hashes=["x"] * n)


def scene_tracks(scene) -> Tracks:
    """The Tracks of a synthetic scene: every observation of ``scene.tracks`` (n, m, 2), grey colours."""
    n, m = scene.tracks.shape[:2]
    seen = np.all(np.isfinite(scene.tracks), axis=-1)
    return Tracks(np.arange(n), scene.tracks, np.where(seen, 0, -1), np.full((m, 3), 7, np.uint8))


def fake_ctx(tmp_path, scene, scale=(1.0, 1.0), **config):
    """A run's Context after the tracks stage, on a synthetic scene (working size ``scene.image_size``,
    originals ``1 / scale`` times larger); the stages of :mod:`pipeline.run` take it from there."""
    n = len(scene.tracks)
    return run_mod.Context(image_dir=tmp_path, out=OutputDir(tmp_path / "out"), config=PipelineConfig(**config),
                           images=image_set(scene.image_size, scale, n), tracks=scene_tracks(scene),
                           timings={"x": 1.0})


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    K = np.array([[1000.0, 0.0, 520.0], [0.0, 980.0, 490.0], [0.0, 0.0, 1.0]])
    return random_scene(rng, 6, n_points=300, noise=0.5, K=K)


@pytest.fixture(scope="module")
def staged(scene, tmp_path_factory):
    ctx = fake_ctx(tmp_path_factory.mktemp("st"), scene, scale=(0.5, 0.5))
    run_mod.projective_stage(ctx)
    run_mod.calibrate_stage(ctx)
    run_mod.metric_stage(ctx)
    return ctx


def test_projective_stage_registers_every_view(staged):
    rec = staged.projective
    assert rec.registered.all() and rec.reprojection_rms < 0.6  # 0.5 px uniform noise: rms 0.29 per coord
    assert len(rec.selected) == 300


def test_select_tracks_longest_first_and_per_image_guard():
    xy = np.full((3, 5, 2), np.nan)
    xy[:, 0] = 1.0  # length 3
    xy[:2, 1] = 1.0  # length 2
    xy[1:, 2] = 1.0  # length 2
    xy[[0, 2], 3] = 1.0  # length 2
    assert projective_stage.select_tracks(xy, max_tracks=2, min_per_image=0).tolist() == [0, 1]
    # image 2 sees tracks 0, 2, 3: its two longest are 0 and 2; three add 3
    assert projective_stage.select_tracks(xy, max_tracks=2, min_per_image=2).tolist() == [0, 1, 2]
    assert projective_stage.select_tracks(xy, max_tracks=2, min_per_image=3).tolist() == [0, 1, 2, 3]


def test_calibrate_and_metric_stages_recover_K_in_original_pixels(staged, scene):
    K = scene.K  # the scene's K is in working pixels; the originals are twice the size
    Ks = staged.calibration.K
    assert abs(Ks[0, 0] / K[0, 0] - 1) < 0.03 and abs(Ks[1, 1] / K[1, 1] - 1) < 0.03
    rec = staged.metric.reconstruction
    K_work = staged.metric.K_working
    assert abs(K_work[0, 0] / K[0, 0] - 1) < 0.01 and np.hypot(*(K_work[:2, 2] - K[:2, 2])) < 5
    assert K_work[0, 1] == 0.0  # skew held
    # original size: x_orig = (x_work + 0.5) / 0.5 - 0.5
    assert np.allclose(rec.K[:2, :2], 2 * K_work[:2, :2])
    assert np.allclose(rec.K[:2, 2], 2 * K_work[:2, 2] + 0.5)
    assert rec.image_size == (2 * scene.image_size[0], 2 * scene.image_size[1])
    assert np.allclose(rec.K_self_calibration[0, 0], 2 * Ks[0, 0])
    err = rec.reprojection_errors()
    assert np.median(err) < 2 * 0.6  # original px are twice the working px
    assert rec.registered.all() and rec.n_points >= 290


def test_calibration_json_document(staged):
    staged.metric.errors = staged.metric.reconstruction.reprojection_errors()
    doc = calibration_document(staged)
    json.dumps(doc)
    assert np.allclose(doc["K"], staged.metric.reconstruction.K)
    assert doc["n_images"] == 6 and doc["points"] == staged.metric.reconstruction.n_points
    assert doc["image_size"] == list(staged.images.original_size) and doc["method"] == "surfit"
    assert doc["reprojection_error_px"]["median"] == pytest.approx(float(np.median(staged.metric.errors)))
    assert doc["radial_k1"] == 0.0 and doc["seconds"] == {"x": 1.0}
    assert doc["bundle_adjustment"] == {"converged": True, "iterations": staged.metric.ba.iterations}
    assert staged.metric.ba.iterations > 0 and not any("bundle adjustment" in w for w in doc["warnings"])
    staged.metric.ba.converged = False  # a BA stopped by its iteration cap is said so
    assert any("without converging" in w for w in calibration_document(staged)["warnings"])
    staged.metric.ba.converged = True


def test_calibration_error_reaches_the_cli_as_one_line(tmp_path, monkeypatch, capsys, scene):
    """No fallback: a CalibrationError of the calibrator ends the run with exit 7 and one line."""

    def fake_images(ctx):
        ctx.images = image_set(scene.image_size, n=len(scene.tracks))

    def fake_upstream(ctx):  # fills what calibrate reads
        n, m = scene.tracks.shape[:2]
        X = np.c_[scene.points, np.ones(m)].T
        ctx.tracks = scene_tracks(scene)
        ctx.projective = ProjectiveResult(cameras=scene.cameras, points=X, registered=np.ones(n, bool),
                                          inliers=np.all(np.isfinite(scene.tracks), axis=-1), reprojection_rms=0.3,
                                          sigma=0.4, quasi_affine=True, unregistered={}, selected=np.arange(m))

    replace_stages(monkeypatch, images=fake_images, features=None, matching=None, two_view=None, tracks=None,
                   projective=fake_upstream)

    def refuse(*a, **k):
        raise CalibrationError("no plausible camera among 3 candidate planes at infinity")

    monkeypatch.setattr(calibrate_stage, "calibrate_cameras", refuse)
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as e:
        main(["run", str(tmp_path), "-o", str(out), "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == EXIT_CALIBRATION_FAILED
    assert len(err) == 1 and err[0].startswith("sfmcal: error: no plausible camera")
    # the message names the step and the views to look at first (issue 11)
    assert "[step: self-calibration; the projective stage placed" in err[0] and "least consistent views:" in err[0]
    assert not (out / "calibration.json").exists()


def test_a_turntable_run_is_calibrated_under_stated_assumptions(tmp_path):
    """--critical-motion constrain (the default): the calibrate stage reports the assumptions,
    the metric stage keeps them, calibration.json says so; with 'fail' the run stops (exit 7)."""
    from sfmcal.constrained import ASSUMPTIONS, centred_calibration
    from sfmcal.synthetic import turntable_scene

    K = centred_calibration(700.0, (640, 480))
    scene = turntable_scene(np.random.default_rng(3), 8, K, noise=0.5)
    ctx = fake_ctx(tmp_path / "a", scene, method="modulus-lm")
    run_mod.projective_stage(ctx)
    run_mod.calibrate_stage(ctx)
    assert ctx.calibration.assumptions == list(ASSUMPTIONS)
    run_mod.metric_stage(ctx)
    rec = ctx.metric.reconstruction
    assert rec.K[0, 0] == rec.K[1, 1] and rec.K[0, 1] == 0.0
    assert np.allclose(rec.K[:2, 2], [319.5, 239.5]) and abs(rec.K[0, 0] / 700.0 - 1) < 0.01
    doc = calibration_document(ctx)
    assert doc["assumptions"] == list(ASSUMPTIONS) and any("ASSUMING" in w for w in doc["warnings"])
    assert doc["stratified_failure"] and doc["config"]["critical_motion"] == "constrain"
    strict = fake_ctx(tmp_path / "b", scene, method="modulus-lm", critical_motion="fail")
    run_mod.projective_stage(strict)
    with pytest.raises(CalibrationError):
        run_mod.calibrate_stage(strict)
    with pytest.raises(SfmcalError) as e:
        PipelineConfig(critical_motion="guess")
    assert exit_code(e.value) == 2


def test_an_unregistered_view_gives_no_runtime_warning_in_the_calibrate_stage(staged):
    """castle-P19's last 9 views (7 placed) printed numpy's "invalid value encountered in divide"
    (sfmcal.calibrate._prepare normalising the unregistered views' NaN cameras) and "Mean of empty
    slice" (pipeline.calibrate.describe_projective's per-view RMS) between the run's own lines. The
    unregistered views stay NaN, the registered ones unit-norm, and the failure message is unchanged."""
    import dataclasses
    import warnings

    from sfmcal.calibrate import _prepare

    rec = staged.projective
    cams = np.array(rec.cameras, float)
    cams[2] = np.nan
    inl = np.array(rec.inliers, bool)
    inl[2] = False
    one_out = dataclasses.replace(rec, cameras=cams, registered=np.arange(len(cams)) != 2, inliers=inl)
    xy = staged.tracks.xy[:, rec.selected]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        problem = _prepare(cams, staged.images.size)
        text = calibrate_stage.describe_projective(one_out, xy, [f"v{k}" for k in range(len(cams))])
    assert np.isnan(problem.cameras[2]).all()
    np.testing.assert_allclose(np.linalg.norm(np.delete(problem.cameras, 2, axis=0), axis=(1, 2)), 1.0, rtol=1e-12)
    assert "placed 5 of 6 views" in text and "v2 (" not in text
