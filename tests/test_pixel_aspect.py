"""The pixel aspect decided from the data (sfmcal.metric.pixel_aspect_test, square_pixel_refit, and
the metric stage's use of them): square pixels unless the Wald tests of fx = fy clustered by point
and by view both reject them."""

from __future__ import annotations

import numpy as np
import pytest

from sfmcal.bundle import bundle_adjust, project_with_jacobian
from sfmcal.metric import pixel_aspect_test, square_pixel_refit
from sfmcal.synthetic import random_scene


def _scene(fy: float, seed: int = 3, n_views: int = 8):
    K = np.array([[1000.0, 0.0, 500.0], [0.0, fy, 500.0], [0.0, 0.0, 1.0]])
    return random_scene(np.random.default_rng(seed), n_views, n_points=300, noise=0.5, K=K)


def _adjusted(s, tracks):
    return bundle_adjust(s.K, s.R, s.t, s.points, tracks)


def test_square_pixels_are_kept_on_a_square_camera_and_rejected_on_another():
    """fx = fy: both statistics are chi-square / F under the null, below their 99.9 % quantiles (a
    false rejection needs both, < 0.1 %); fy 2 % below fx: both far above them."""
    s = _scene(1000.0)
    square = pixel_aspect_test(_adjusted(s, s.tracks), s.tracks)
    assert square["chosen"] == "square"
    assert square["points"]["clusters"] == 300 and square["views"]["clusters"] == 8
    s = _scene(980.0)
    free = pixel_aspect_test(_adjusted(s, s.tracks), s.tracks)
    assert free["chosen"] == "free" and free["fy_minus_fx_px"] == pytest.approx(-20.0, abs=2.0)
    for k in ("points", "views"):
        assert free[k]["rejects_square"] and free[k]["statistic"] > 10 * free[k]["threshold"]


def test_one_view_with_a_focal_length_of_its_own_does_not_make_the_pixels_non_square():
    """A square camera whose one view was taken at fy 3 % longer (its own focus, a stabiliser): the
    free fit's fy - fx is many of its independent-error sigmas (the points' sandwich rejects square
    pixels), but it rests on that one view, which the views' sandwich sees: square pixels are kept,
    and the refit's K is nearer the truth than the free fit's."""
    s = _scene(1000.0, seed=5)
    tracks = s.tracks.copy()
    k = 2
    K_k = s.K.copy()
    K_k[1, 1] *= 1.03
    x, *_ = project_with_jacobian(K_k, 0.0, s.R[[k] * len(s.points)], s.t[[k] * len(s.points)], s.points)
    tracks[k] = x + (s.tracks[k] - _clean(s, k))  # the same noise, the view's own K
    ba = _adjusted(s, tracks)
    test = pixel_aspect_test(ba, tracks)
    assert test["points"]["rejects_square"] and not test["views"]["rejects_square"]
    assert test["chosen"] == "square"
    refit = square_pixel_refit(ba, tracks)
    assert refit.K[0, 0] == refit.K[1, 1]
    err = lambda K: np.abs(np.diag(K)[:2] / np.diag(s.K)[:2] - 1).max()  # noqa: E731
    assert err(refit.K) < err(ba.K)


def _clean(s, k: int) -> np.ndarray:
    """View k's noiseless projections (m, 2) of the scene's points."""
    x, *_ = project_with_jacobian(s.K, 0.0, s.R[[k] * len(s.points)], s.t[[k] * len(s.points)], s.points)
    return x


@pytest.mark.parametrize("fy", [1000.0, 980.0])
def test_the_metric_stage_holds_square_pixels_only_when_the_data_do_not_reject_them(tmp_path, fy):
    """Through the stages (6 views, 0.5 px): a square camera ends with fx = fy exactly, the choice
    and both tests in calibration.json's ``pixel_aspect``, the aspect check "held at 1" and
    K_std's fx and fy one sigma; a camera 2 % from square keeps its own fx and fy."""
    import json

    import pipeline.checks as checks_mod
    import pipeline.run as run_mod
    from pipeline.calibration_json import calibration_document
    from pipeline.uncertainty import k_std_document
    from test_pipeline_stages import fake_ctx

    K = np.array([[1000.0, 0.0, 520.0], [0.0, fy, 490.0], [0.0, 0.0, 1.0]])
    s = random_scene(np.random.default_rng(7), 6, n_points=300, noise=0.5, K=K)
    ctx = fake_ctx(tmp_path, s, scale=(0.5, 0.5))
    run_mod.projective_stage(ctx)
    run_mod.calibrate_stage(ctx)
    run_mod.metric_stage(ctx)
    ctx.checks = checks_mod.run_checks(ctx)
    ctx.k_std = k_std_document(ctx.metric, ctx.tracks, ctx.images, ctx.config.refine_skew)
    doc = json.loads(json.dumps(calibration_document(ctx)))
    aspect = next(c for c in ctx.checks if c["name"] == "aspect_ratio")
    Kf = np.asarray(doc["K"])
    if fy == 1000.0:
        assert doc["pixel_aspect"]["chosen"] == "square" and Kf[0, 0] == Kf[1, 1]
        assert aspect["limit"].startswith("held at 1") and aspect["passed"]
        assert abs(Kf[0, 0] / 2000.0 - 1) < 0.005  # the originals are twice the working size
        assert doc["K_std"]["fx"] == doc["K_std"]["fy"] > 0
    else:
        assert doc["pixel_aspect"]["chosen"] == "free"
        assert doc["pixel_aspect"]["points"]["rejects_square"] and doc["pixel_aspect"]["views"]["rejects_square"]
        assert Kf[1, 1] / Kf[0, 0] == pytest.approx(0.98, abs=0.002) and isinstance(aspect["limit"], list)
        assert doc["K_std"]["fx"] != doc["K_std"]["fy"]


def test_a_test_that_cannot_be_computed_leaves_the_aspect_free_with_a_warning(monkeypatch, caplog):
    """No covariance (here a failing linear algebra): the adjustment is kept as fitted, free, and the
    run says so, rather than ending in a traceback."""
    import pipeline.metric as metric_mod

    s = _scene(1000.0)
    ba = _adjusted(s, s.tracks)

    def broken(*a, **k):
        raise np.linalg.LinAlgError("singular")

    monkeypatch.setattr(metric_mod, "pixel_aspect_test", broken)
    lens = type("Lens", (), {"ba": ba, "model": "pinhole", "document": {},
                             "calibration": type("Cal", (), {"constrained": False})()})()
    with caplog.at_level("WARNING"):
        out, doc = metric_mod._decide_pixel_aspect(lens, s.tracks, None, False)
    assert out is ba and doc["chosen"] == "free" and "singular" in doc["error"]
    assert any("pixel-aspect test could not be computed" in r.getMessage() for r in caplog.records)
