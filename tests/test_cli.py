"""The CLI and the orchestration: one-line errors with exit codes, no fake success, the cache."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import pipeline.features as features_mod
import pipeline.run as run_mod
from pipeline.cli import main
from pipeline.run import STAGE_ORDER, PipelineConfig, run_pipeline
from pipeline.errors import EXIT_CALIBRATION_FAILED, EXIT_INPUT, EXIT_OUTPUT, EXIT_TOO_LITTLE_DATA, exit_code
from sfmcal.errors import CalibrationError, SfmcalError
from test_images import copy_dataset_images, make_texture, write_views

ROOT = Path(__file__).resolve().parents[1]
LATER = STAGE_ORDER[3:]


@pytest.fixture(scope="module")
def views_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("views")
    write_views(folder, n=3, seed=11)
    return folder


class StageTable:
    """The stages of :mod:`pipeline.run`, replaced by name for one test: ``stages["metric"] = fn``
    runs ``fn(ctx)`` in place of ``run_mod.metric_stage``."""

    def __init__(self, monkeypatch):
        self.monkeypatch = monkeypatch

    def __setitem__(self, name, fn):
        assert name in STAGE_ORDER, name
        self.monkeypatch.setattr(run_mod, f"{name}_stage", fn)


@pytest.fixture
def stages(monkeypatch):
    """The run's stages, the real ones unless a test replaces one (:class:`StageTable`)."""
    return StageTable(monkeypatch)


def refuse_to_calibrate(ctx):
    raise CalibrationError("no plausible camera (a stand-in calibrate stage)")


@pytest.fixture
def stub_stages(stages):
    """Every later stage present as a stub that counts its calls."""
    calls = {s: 0 for s in LATER}

    def make(name):
        def stage(ctx):
            calls[name] += 1
            if name == "export":
                ctx.out.write_json(ctx.out.calibration_json, {"stub": True})

        return stage

    for s in LATER:
        stages[s] = make(s)
    return calls


def cli(capsys, *args):
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return e.value.code, out, err


def assert_one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("sfmcal: error: ") and "Traceback" not in err
    return lines[0]


# ----------------------------------------------------------------------------- bad input via the CLI


def _two_good_and_corrupt(folder: Path) -> None:
    write_views(folder, n=2)
    (folder / "broken.jpg").write_bytes(b"not a jpeg")


def _mixed_sizes(folder: Path) -> None:
    write_views(folder, n=3)
    cv2.imwrite(str(folder / "small.png"), make_texture(np.random.default_rng(1), 320, 240))


def _duplicates(folder: Path) -> None:
    write_views(folder, n=2)
    shutil.copy(folder / "view0.png", folder / "copy.png")


def _unrelated(folder: Path) -> None:
    folder.mkdir()
    for k in range(3):
        cv2.imwrite(str(folder / f"u{k}.png"), make_texture(np.random.default_rng(100 + k)))


@pytest.mark.parametrize(
    "make, code, words",
    [
        (None, EXIT_INPUT, "does not exist"),
        (lambda f: f.mkdir(), EXIT_INPUT, "no images"),
        (lambda f: write_views(f, n=2), EXIT_TOO_LITTLE_DATA, "at least 3"),
        (_two_good_and_corrupt, EXIT_TOO_LITTLE_DATA, "broken.jpg"),
        (_mixed_sizes, EXIT_INPUT, "small.png"),
        (_duplicates, EXIT_TOO_LITTLE_DATA, "copy.png"),
        (_unrelated, EXIT_TOO_LITTLE_DATA, "too few matches"),
    ],
    ids=["missing", "empty", "two-images", "corrupt", "sizes", "duplicates", "no-matches"],
)
def test_bad_input_one_line_and_exit_code(tmp_path, capsys, stages, make, code, words):
    folder = tmp_path / "imgs"
    if make is not None:
        make(folder)
    rc, out, err = cli(capsys, "run", folder, "-o", tmp_path / "out")
    line = assert_one_error_line(err)
    assert rc == code and words in line
    if words != "too few matches":  # bad images: nothing is created in the output folder
        assert not (tmp_path / "out").exists()


def test_existing_output_folder_refused_and_kept(tmp_path, capsys, views_dir, stages):
    out = tmp_path / "out"
    out.mkdir()
    (out / "thesis.tex").write_text("do not lose me")
    rc, _, err = cli(capsys, "run", views_dir, "-o", out)
    assert rc == EXIT_OUTPUT and "--overwrite" in assert_one_error_line(err)
    assert [p.name for p in out.iterdir()] == ["thesis.tex"]


def test_usage_errors_exit_2(tmp_path, capsys):
    rc, _, err = cli(capsys, "run", tmp_path, "-o", tmp_path / "o", "--method", "magic")
    assert rc == 2 and "magic" in err and "Traceback" not in err
    rc, _, err = cli(capsys, "run", tmp_path)
    assert rc == 2 and "-o" in err


# ----------------------------------------------------------------------------- no pretended success


def test_a_run_that_cannot_calibrate_writes_no_calibration(tmp_path, capsys, views_dir, stub_stages, stages):
    """A calibrate stage that fails: exit 7 with one line, no calibration.json, the earlier stages'
    cache kept for the next run; --quiet prints nothing but the error."""
    stages["calibrate"] = refuse_to_calibrate
    out = tmp_path / "out"
    rc, stdout, err = cli(capsys, "run", views_dir, "-o", out)
    line = assert_one_error_line(err)
    assert rc == EXIT_CALIBRATION_FAILED and "no plausible camera" in line
    assert not (out / "calibration.json").exists()
    assert (out / "cache" / "features.npz").is_file() and (out / "cache" / "matching.json").is_file()
    assert "matching: 3 of 3 pairs kept" in stdout
    rc, stdout, err = cli(capsys, "run", views_dir, "-o", out, "--overwrite", "--quiet")
    assert rc == EXIT_CALIBRATION_FAILED and stdout == "" and len(err.strip().splitlines()) == 1


def test_all_stages_present_exit_0(tmp_path, capsys, views_dir, stub_stages):
    rc, stdout, err = cli(capsys, "run", views_dir, "-o", tmp_path / "out", "--seed", "3")
    assert rc == 0 and err == "" and "done in" in stdout
    assert all(v == 1 for v in stub_stages.values())
    assert json.loads((tmp_path / "out" / "calibration.json").read_text()) == {"stub": True}


def test_internal_error_one_line_traceback_only_verbose(tmp_path, capsys, views_dir, stub_stages, stages):
    def boom(ctx):
        raise ValueError("bug in a stage")

    stages["two_view"] = boom
    rc, _, err = cli(capsys, "run", views_dir, "-o", tmp_path / "a")
    line = assert_one_error_line(err)
    assert rc == 1 and "bug in a stage" in line and "--verbose" in line
    rc, _, err = cli(capsys, "run", views_dir, "-o", tmp_path / "b", "--verbose")
    assert rc == 1 and "Traceback" in err and err.strip().splitlines()[-1].startswith("sfmcal: error:")


def test_interrupt_exit_130_nothing_half_written(tmp_path, capsys, views_dir, stub_stages, stages):
    out = tmp_path / "out"
    rc, _, _ = cli(capsys, "run", views_dir, "-o", out)
    assert rc == 0
    before = (out / "calibration.json").read_text()

    def interrupted_export(ctx):
        ctx.out.open()
        with ctx.out.atomic_write(ctx.out.sparse_ply, "wb") as f:
            f.write(b"ply\nformat binary_little_endian 1.0\n")
            raise KeyboardInterrupt

    stages["export"] = interrupted_export
    rc, _, err = cli(capsys, "run", views_dir, "-o", out, "--overwrite")
    assert rc == 130 and len(err.strip().splitlines()) == 1 and "interrupted" in err
    assert not (out / "sparse.ply").exists()
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name or ".sfmcal-staging-" in p.name]
    assert before == '{\n  "stub": true\n}\n' and (out / "calibration.json").read_text() == before


def test_overwrite_keeps_user_file(tmp_path, capsys, views_dir, stub_stages, stages):
    out = tmp_path / "out"
    assert cli(capsys, "run", views_dir, "-o", out)[0] == 0
    (out / "my_notes.txt").write_text("mine")
    assert cli(capsys, "run", views_dir, "-o", out, "--overwrite")[0] == 0
    assert (out / "my_notes.txt").read_text() == "mine"
    assert (out / "calibration.json").is_file()
    # a rerun that stops early keeps the previous result whole (issue 12 item 5: the new products
    # replace the old ones only when complete), and still keeps the user's file
    previous = (out / "calibration.json").read_text()
    stages["calibrate"] = refuse_to_calibrate
    rc, _, err = cli(capsys, "run", views_dir, "-o", out, "--overwrite")
    assert rc == EXIT_CALIBRATION_FAILED and "no plausible camera" in err
    assert (out / "calibration.json").read_text() == previous and (out / "my_notes.txt").read_text() == "mine"


# ----------------------------------------------------------------------------- the stage cache


def test_cache_skips_finished_stages_and_recomputes_on_change(tmp_path, monkeypatch, stub_stages):
    calls = {"n": 0}
    real = features_mod.extract_features

    def counting(*a, **k):
        calls["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(features_mod, "extract_features", counting)
    imgs = tmp_path / "imgs"
    write_views(imgs, n=3, seed=5)
    out = tmp_path / "out"

    s1 = run_pipeline(imgs, out, PipelineConfig())
    assert calls["n"] == 3 and s1["cached"] == []
    s2 = run_pipeline(imgs, out, PipelineConfig(), overwrite=True)
    assert calls["n"] == 3 and s2["cached"] == ["features", "matching"]
    assert s2["matches_total"] == s1["matches_total"] and s2["features_per_image"] == s1["features_per_image"]
    # a changed setting of matching recomputes matching only
    s3 = run_pipeline(imgs, out, PipelineConfig(ratio=0.7), overwrite=True)
    assert calls["n"] == 3 and s3["cached"] == ["features"] and s3["matches_total"] < s1["matches_total"]
    # a changed image recomputes everything from the features on
    img = cv2.imread(str(imgs / "view1.png"))
    cv2.imwrite(str(imgs / "view1.png"), np.clip(img.astype(int) + 8, 0, 255).astype(np.uint8))
    s4 = run_pipeline(imgs, out, PipelineConfig(), overwrite=True)
    assert calls["n"] == 6 and s4["cached"] == []
    assert set(s4["timings"]) == set(STAGE_ORDER)


def test_summary_of_the_stages_that_ran(tmp_path, views_dir, stub_stages):
    s = run_pipeline(views_dir, tmp_path / "o")
    assert s["images"] == ["view0.png", "view1.png", "view2.png"] and s["image_size"] == [640, 480]
    assert s["pairs_matched"] == 3 and set(s["timings"]) == set(STAGE_ORDER)
    assert s["pair_selection"] == "exhaustive" and len(s["features_per_image"]) == 3
    assert "tracks" not in s and "points" not in s  # the stand-in stages made no tracks, no metric result


def test_console_script_subprocess(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "run", str(tmp_path / "missing"), "-o", str(tmp_path / "o")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == EXIT_INPUT
    assert r.stderr.strip().startswith("sfmcal: error: ") and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_fountain_three_images_through_matching(tmp_path, stub_stages):
    imgs = copy_dataset_images("fountain-P11", ("0000.jpg", "0001.jpg", "0002.jpg"), tmp_path / "imgs")
    s = run_pipeline(imgs, tmp_path / "out", PipelineConfig(max_size=1024))
    assert s["image_size"] == [1024, 683] and s["pairs_matched"] == 3 and s["matches_total"] > 1000


def test_plugin_subcommand_appears_when_its_module_exists(capsys, monkeypatch):
    import types

    import click

    import pipeline.cli as cli_mod

    mod = types.ModuleType("sfmcal_test_plugin")
    mod.command = click.Command("hello", callback=lambda: click.echo("hello from a plugin"))
    monkeypatch.setitem(sys.modules, "sfmcal_test_plugin", mod)
    monkeypatch.setitem(cli_mod.PLUGIN_COMMANDS, "hello", "sfmcal_test_plugin:command")
    monkeypatch.setitem(cli_mod.PLUGIN_COMMANDS, "absent", "pipeline._no_such_module:command")
    rc, out, _ = cli(capsys, "hello")
    assert rc == 0 and out == "hello from a plugin\n"
    rc, out, _ = cli(capsys, "--help")
    assert rc == 0 and "hello" in out and "absent" not in out and "run" in out


def test_config_rejects_unknown_method_and_mesh():
    from pipeline.errors import EXIT_USAGE

    for kw in ({"method": "magic"}, {"mesh": "lego"}):
        with pytest.raises(SfmcalError) as e:
            PipelineConfig(**kw)
        assert exit_code(e.value) == EXIT_USAGE and list(kw.values())[0] in str(e.value)


def test_stage_rng_is_per_stage_and_reproducible(tmp_path):
    from pipeline.layout import OutputDir

    ctx = run_mod.Context(tmp_path, OutputDir(tmp_path / "o"), PipelineConfig(seed=4))
    a = ctx.stage_rng("calibrate").random(3)
    assert np.array_equal(a, ctx.stage_rng("calibrate").random(3))
    assert not np.array_equal(a, ctx.stage_rng("metric").random(3))
    ctx5 = run_mod.Context(tmp_path, OutputDir(tmp_path / "o"), PipelineConfig(seed=5))
    assert not np.array_equal(a, ctx5.stage_rng("calibrate").random(3))
