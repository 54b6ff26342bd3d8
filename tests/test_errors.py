"""Issue 15 item 3: the library raises exception classes only (no exit codes, no CLI advice); the
application maps every class to its documented exit code and adds the advice in one place;
``CalibrationResult`` declares its fields (no ``extra`` dict)."""

import ast
import dataclasses
import inspect
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import pipeline.errors as app_errors
import sfmcal.errors as lib_errors
from pipeline.errors import (ADVICE_BY_CLASS, ADVICE_BY_REMEDY, ChecksFailedError, InputError, InternalError,
                             OutputError, OutputExistsError, OutputLockedError, UsageError, exit_code, user_message)
from sfmcal.errors import (REMEDIES, ArgumentTypeError, CalibrationError, DegenerateError, InvalidArgumentError,
                           NotEnoughDataError, SfmcalError)
from sfmcal.results import CalibrationResult

ROOT = Path(__file__).resolve().parents[1]

#: the table of README.md ("Exit codes: ...") and of pipeline/errors.py's docstring
DOCUMENTED = {
    SfmcalError: 1, InternalError: 1,
    InvalidArgumentError: 2, ArgumentTypeError: 2, UsageError: 2,
    InputError: 3,
    OutputError: 4, OutputExistsError: 4, OutputLockedError: 4,
    NotEnoughDataError: 5,
    DegenerateError: 6,
    CalibrationError: 7, ChecksFailedError: 7,
}


def _error_classes(module) -> list[type]:
    return [c for _, c in inspect.getmembers(module, inspect.isclass)
            if issubclass(c, SfmcalError) and c.__module__ == module.__name__]


def _sfmcal_modules() -> list[Path]:
    return sorted((ROOT / "sfmcal").rglob("*.py"))


def test_no_module_of_the_library_defines_or_uses_exit_codes():
    offenders = []
    for path in _sfmcal_modules():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            name = (node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute)
                    else node.arg if isinstance(node, ast.keyword) and node.arg else
                    node.name if isinstance(node, ast.alias) else None)
            if name is not None and (name.startswith("EXIT_") or name == "exit_code"):
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} {name}")
    assert offenders == []


def test_library_error_messages_name_no_command_line_option_and_give_no_photography_advice():
    offenders = []
    for path in _sfmcal_modules():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.Raise) or node.exc is None:
                continue
            message = node.exc.args if isinstance(node.exc, ast.Call) else [node.exc]  # not the remedy= key
            text = " ".join(c.value for a in message for c in ast.walk(a)
                            if isinstance(c, ast.Constant) and isinstance(c.value, str))
            if " --" in f" {text}" or "photo" in text or "shots" in text:
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} {text[:80]}")
    assert offenders == []


def test_every_error_class_maps_to_its_documented_exit_code():
    classes = _error_classes(lib_errors) + _error_classes(app_errors)
    assert set(classes) == set(DOCUMENTED)  # a new class must be documented (and mapped) here
    for cls in classes:
        assert exit_code(cls("x")) == DOCUMENTED[cls], cls.__name__
    assert exit_code(ValueError("a bug")) == 1 and exit_code(KeyError("a bug")) == 1
    assert issubclass(InvalidArgumentError, ValueError) and issubclass(ArgumentTypeError, TypeError)


def test_the_exit_codes_are_the_ones_readme_documents():
    readme = " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())
    for code, words in ((1, "internal error"), (2, "bad command-line usage"), (3, "input problem"),
                        (4, "output problem"), (5, "not enough data"), (6, "degenerate geometry"),
                        (7, "self-calibration failed")):
        assert f"{code} {words}" in readme
    assert (app_errors.EXIT_INTERNAL, app_errors.EXIT_USAGE, app_errors.EXIT_INPUT, app_errors.EXIT_OUTPUT,
            app_errors.EXIT_TOO_LITTLE_DATA, app_errors.EXIT_DEGENERATE,
            app_errors.EXIT_CALIBRATION_FAILED) == (1, 2, 3, 4, 5, 6, 7)


def test_every_remedy_has_its_advice_and_the_advice_is_added_once():
    assert set(ADVICE_BY_REMEDY) == set(REMEDIES)
    err = NotEnoughDataError("self-calibration needs at least 3 registered views, got 2", remedy="more_views")
    assert str(err) == "self-calibration needs at least 3 registered views, got 2"
    assert user_message(err) == "self-calibration needs at least 3 registered views, got 2: add images that overlap the others"
    with pytest.raises(ValueError, match="unknown remedy"):
        SfmcalError("x", remedy="buy a better camera")
    assert user_message(DegenerateError("planar")) == "planar"


def test_the_application_advice_lives_in_one_place():
    assert "--overwrite" in ADVICE_BY_CLASS[OutputExistsError] and "--accept-unverified" in ADVICE_BY_CLASS[ChecksFailedError]
    exists = OutputExistsError("output folder 'o' exists and is not empty")
    assert "--overwrite" not in str(exists)
    assert user_message(exists) == ("output folder 'o' exists and is not empty; pass --overwrite to replace sfmcal's "
                                    "own files in it (yours are kept) or choose another folder with -o")
    # a subclass takes its nearest advice, once
    assert user_message(ChecksFailedError("failed")).count("--accept-unverified") == 1


def test_calibration_result_declares_its_fields():
    fields = {f.name: f for f in dataclasses.fields(CalibrationResult)}
    assert "extra" not in fields
    assert {"rotation_axis_spread", "warning", "assumptions", "stratified_failure", "bundle_adjustment_skipped",
            "projective", "selected", "metric_bundle"} <= set(fields)
    r = CalibrationResult(np.eye(3), np.zeros(3), [], np.full((3, 3, 4), np.nan), {}, [], {}, "surfit")
    assert r.assumptions == [] and not r.constrained and r.warning is None and r.rotation_axis_spread is None
    r.assumptions = ["zero skew"]
    assert r.constrained
    # no reader of the library or the application goes through a dict of notes any more
    for path in sorted((ROOT / "sfmcal").rglob("*.py")) + sorted((ROOT / "pipeline").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr"
                    and len(node.args) > 1 and isinstance(node.args[1], ast.Constant)):
                assert node.args[1].value != "extra", f"{path.relative_to(ROOT)}:{node.lineno}"  # getattr(cal, "extra")
            if isinstance(node, ast.Attribute) and node.attr == "extra":
                base = node.value
                owner = base.id if isinstance(base, ast.Name) else base.attr if isinstance(base, ast.Attribute) else ""
                assert owner in ("ctx", "context", "good", "bad"), f"{path.relative_to(ROOT)}:{node.lineno}"


def test_the_calibrate_stage_cache_keeps_the_declared_notes(tmp_path, monkeypatch):
    """A constrained result's notes (assumptions, warning, stratified failure, axis spread) come back
    from the stage cache as they went in."""
    import pipeline.calibrate as calibrate_stage
    import pipeline.run as run_mod
    from pipeline.layout import OutputDir
    from pipeline.projective import ProjectiveResult
    from sfmcal.calibrate import calibrate_cameras
    from sfmcal.synthetic import random_scene
    from test_pipeline_stages import fake_ctx

    scene = random_scene(np.random.default_rng(7), 5, n_points=150, noise=0.0)
    n, m = scene.tracks.shape[:2]
    projective = ProjectiveResult(cameras=scene.cameras, points=np.c_[scene.points, np.ones(m)].T,
                                  reprojection_rms=0.0, registered=np.ones(n, bool), selected=np.arange(m))
    made = []

    def noted(*args, **kwargs):
        r = calibrate_cameras(*args, **kwargs)
        r.assumptions = ["zero skew", "square pixels"]
        r.warning = "the views rotate about one axis"
        r.stratified_failure = "the stratified calibration failed: no plausible camera"
        r.rotation_axis_spread = [0.9, 0.001, 0.0001]
        made.append(r)
        return r

    monkeypatch.setattr(calibrate_stage, "calibrate_cameras", noted)

    def ctx_for(folder):
        ctx = fake_ctx(folder, scene)
        ctx.out = OutputDir(tmp_path / "out", overwrite=True)
        ctx.projective = projective
        return ctx

    first = ctx_for(tmp_path / "a")
    run_mod.calibrate_stage(first)
    again = ctx_for(tmp_path / "b")
    run_mod.calibrate_stage(again)
    assert first.cached == [] and again.cached == ["calibrate"] and len(made) == 1
    for name in ("assumptions", "warning", "stratified_failure", "rotation_axis_spread"):
        assert getattr(again.calibration, name) == getattr(made[0], name), name
    assert again.calibration.constrained and np.array_equal(again.calibration.K, made[0].K)
