"""Bad input, faults and a fresh machine (issue 12): every promise of the README holds.

Each test is named after the item of issue 12 it pins. The README's promises — one line on
stderr, the exit codes, "nothing half-written", "only sfmcal's own files are replaced" — are
checked on the installed ``sfmcal`` console script run as a subprocess (:func:`sfmcal_cmd`); the
inputs are tiny (three 640x480 views that end at the two-view stage, exit 6, in ~3 s) so the
tier stays fast. docs/RELIABILITY.md lists every case with the command that reproduces it.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

import pipeline.run as run_mod
from pipeline.cli import main
from pipeline.layout import LOCK_NAME, MANIFEST_NAME, OutputDir
from pipeline.errors import EXIT_DEGENERATE, EXIT_INPUT, EXIT_OUTPUT, EXIT_TOO_LITTLE_DATA, EXIT_USAGE, exit_code
from sfmcal.errors import SfmcalError
from test_cli import LATER, cli, stages, stub_stages  # noqa: F401  (fixtures)
from test_images import write_views

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- helpers


def sfmcal_cmd() -> list[str]:
    """The installed console script (beside this Python), else ``python -m pipeline.cli``."""
    exe = Path(sys.executable).with_name("sfmcal")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "pipeline.cli"]


def sfmcal_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def run_sfmcal(*args, timeout=240, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(sfmcal_cmd() + [str(a) for a in args], capture_output=True, text=True,
                          timeout=timeout, env=sfmcal_env(), **kw)


def one_error_line(stderr: str) -> str:
    """The one ``sfmcal: error:`` line of a failed run; no traceback, nothing else but warnings."""
    lines = stderr.strip().splitlines()
    assert "Traceback" not in stderr and "Logging error" not in stderr, stderr
    errors = [ln for ln in lines if ln.startswith("sfmcal: error: ")]
    assert len(errors) == 1 and all(ln.startswith("sfmcal: ") for ln in lines), stderr
    return errors[0]


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> Path:
    """Three views related by homographies: the run ends at the two-view stage with exit 6,
    after the output folder was opened and the features and matching were cached."""
    folder = tmp_path_factory.mktemp("rel") / "views"
    write_views(folder, n=3, seed=11)
    return folder


def previous_result(out: Path) -> dict[str, str]:
    """A folder holding the products of a previous run of ours (written through OutputDir, so
    recorded in the manifest exactly as a run records them). Returns {relative path: content}."""
    od = OutputDir(out, overwrite=True)
    files = {"calibration.json": '{"K": "previous"}\n', "sparse.ply": "ply previous\n",
             "colmap/cameras.txt": "# previous\n"}
    for rel, text in files.items():
        with od.atomic_write(out / rel, "w") as f:
            f.write(text)
    return files


def no_leftovers(out: Path) -> bool:
    return not [p for p in out.rglob("*") if ".tmp-" in p.name or p.name.startswith(".sfmcal-staging-")
                or p.name == LOCK_NAME]


# ----------------------------------------------------------------------------- item 2: confinement


def _forged_manifest(tmp_path: Path) -> tuple[Path, list[Path]]:
    """An output folder whose manifest lists files outside it (../, absolute, through a symlink)."""
    out = tmp_path / "out"
    outside = tmp_path / "outside"
    outside.mkdir()
    victims = [tmp_path / "victim.txt", outside / "abs.txt", outside / "cameras.txt", outside / "linked.txt"]
    for v in victims:
        v.write_text("not sfmcal's")
    out.mkdir()
    (out / "colmap").symlink_to(outside, target_is_directory=True)  # colmap/cameras.txt leads out
    (out / "linked.txt").symlink_to(outside / "linked.txt")
    (out / "ours.json").write_text("a previous product")
    entries = ["../victim.txt", str(outside / "abs.txt"), "colmap/cameras.txt", "linked.txt",
               "cache/../../victim.txt", "./ours.json/..", "ours.json"]
    (out / MANIFEST_NAME).write_text(json.dumps({"tool": "sfmcal", "format": 1, "files": entries}))
    return out, victims


def test_item2_overwrite_never_removes_files_outside_the_folder(tmp_path):
    out, victims = _forged_manifest(tmp_path)
    od = OutputDir(out, overwrite=True)
    assert od.owned_files == ["colmap/cameras.txt", "linked.txt", "ours.json"]  # plain relative names only
    od.open()  # the direct (non-transaction) use removes previous products at once
    assert all(v.read_text() == "not sfmcal's" for v in victims)
    assert (out / "linked.txt").is_symlink()  # a link is not a file sfmcal wrote: kept
    assert not (out / "ours.json").exists()   # the one real product of ours is removed


def test_item2_commit_of_a_run_never_removes_files_outside_the_folder(tmp_path):
    out, victims = _forged_manifest(tmp_path)
    od = OutputDir(out, overwrite=True)
    with od.transaction():
        od.write_json(od.calibration_json, {"new": True})
    assert all(v.read_text() == "not sfmcal's" for v in victims)
    assert json.loads(od.calibration_json.read_text()) == {"new": True} and not (out / "ours.json").exists()
    # writing through a symlink that leads out of the folder is refused, not done
    with pytest.raises(SfmcalError) as e:
        with od.atomic_write(out / "colmap" / "images.txt", "w") as f:
            f.write("x")
    assert exit_code(e.value) == EXIT_OUTPUT and not (tmp_path / "outside" / "images.txt").exists()


def test_item2_subprocess_overwrite_keeps_files_outside_and_the_users(tmp_path, views):
    out, victims = _forged_manifest(tmp_path)
    (out / "thesis.tex").write_text("mine")
    r = run_sfmcal("run", views, "-o", out, "--overwrite", "-q")
    assert r.returncode == EXIT_DEGENERATE and "homograph" in one_error_line(r.stderr)
    assert all(v.read_text() == "not sfmcal's" for v in victims) and (out / "thesis.tex").read_text() == "mine"


# ----------------------------------------------------------------------------- item 3: kruppa through the CLI's stage


@pytest.mark.parametrize("method", ["kruppa-voting"])
def test_item3_kruppa_candidates_survive_the_calibrate_stage_cache(tmp_path, method):
    """The calibrate stage caches 5-D Kruppa candidates (was: reshape(-1, 3) -> ValueError, exit 1),
    and the whole result comes back from the cache as it was made: the candidates with their
    manifolds (the cache once dropped them), the timings, the pairs, the motion classes."""
    import pipeline.run as run_mod
    from pipeline.projective import ProjectiveResult
    from test_pipeline_stages import fake_ctx
    from sfmcal.synthetic import random_scene

    scene = random_scene(np.random.default_rng(7), 5, n_points=150, noise=0.0)
    n, m = scene.tracks.shape[:2]
    projective = ProjectiveResult(cameras=scene.cameras, points=np.c_[scene.points, np.ones(m)].T,
                                  reprojection_rms=0.0, registered=np.ones(n, bool), selected=np.arange(m))

    def ctx_for(folder):
        ctx = fake_ctx(folder, scene, method=method)
        ctx.out = OutputDir(tmp_path / "out", overwrite=True)
        ctx.projective = projective
        return ctx

    first = ctx_for(tmp_path / "a")
    run_mod.calibrate_stage(first)
    assert first.cached == [] and len(first.calibration.candidates) > 0
    assert np.asarray(first.calibration.candidates[0].point).shape == (5,)
    again = ctx_for(tmp_path / "b")
    run_mod.calibrate_stage(again)  # from the cache
    assert again.cached == ["calibrate"]
    a, b = again.calibration, first.calibration
    assert np.array_equal(a.K, b.K) and np.array_equal(a.cameras, b.cameras, equal_nan=True)
    assert [np.asarray(c.point).tolist() for c in a.candidates] == [np.asarray(c.point).tolist() for c in b.candidates]
    assert [c.manifolds for c in a.candidates] == [c.manifolds for c in b.candidates]
    assert any(len(c.manifolds) for c in a.candidates)
    assert (a.timings, a.pairs, a.motion_classes, a.method) == (b.timings, b.pairs, b.motion_classes, b.method)


def test_item3_candidate_points_of_every_dimension():
    from pipeline.layout import decode_product, encode_product
    from sfmcal.calibrate import Candidate

    c3 = [Candidate(np.arange(3.0), np.eye(3), 0.1, ((0, 1), (1, 2))), Candidate(np.ones(3), np.eye(3), 0.2, ())]
    c5 = [Candidate(np.arange(5.0), np.eye(3), 0.1, ("refined", (0, 2)))]
    for cands in (c3, c5, []):
        back = decode_product(*encode_product(cands))
        assert [(c.point.tolist(), c.K.tolist(), c.goodness, c.manifolds) for c in back] == \
            [(c.point.tolist(), c.K.tolist(), c.goodness, c.manifolds) for c in cands]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["kruppa-voting", "kruppa-mcmc"])
def test_item3_kruppa_methods_through_the_installed_cli(tmp_path, method):
    """Both Kruppa methods end a whole run on the sample images (about 40 s each)."""
    r = run_sfmcal("run", ROOT / "sample_images", "-o", tmp_path / "o", "--method", method, "--mesh", "none",
                   "-q", "--accept-unverified", timeout=900)
    assert "internal error" not in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "o" / "calibration.json").read_text())
    assert doc["method"] == method


# ----------------------------------------------------------------------------- item 4: corrupt cache


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _flip_bit(p: Path) -> None:
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0x10
    p.write_bytes(bytes(b))


@pytest.mark.parametrize("damage", [_truncate, _flip_bit, lambda p: p.write_bytes(b"")],
                         ids=["truncated", "bit-flipped", "empty"])
def test_item4_corrupt_cache_entry_is_recomputed_with_one_warning(tmp_path, capsys, stub_stages, views, damage):
    out = tmp_path / "out"
    assert cli(capsys, "run", views, "-o", out)[0] == 0
    npz = out / "cache" / "features.npz"
    with np.load(npz) as z:
        good = {k: z[k] for k in z.files}
    damage(npz)
    rc, _, err = cli(capsys, "run", views, "-o", out, "--overwrite")
    warned = [ln for ln in err.strip().splitlines() if "cache/features.npz" in ln]
    assert rc == 0 and len(err.strip().splitlines()) == 1 and len(warned) == 1, err
    assert warned[0].startswith("sfmcal: warning: ") and "recomputing" in warned[0]
    with np.load(npz) as z:  # the entry was rewritten, the same
        assert sorted(z.files) == sorted(good) and all(np.array_equal(z[k], good[k]) for k in good)
    rc, _, err = cli(capsys, "run", views, "-o", out, "--overwrite")
    assert rc == 0 and err == ""  # and is used again


def test_item4_subprocess_truncated_cache_is_not_fatal(tmp_path, views):
    out = tmp_path / "out"
    assert run_sfmcal("run", views, "-o", out, "-q").returncode == EXIT_DEGENERATE
    _truncate(out / "cache" / "matching.npz")
    r = run_sfmcal("run", views, "-o", out, "-q", "--overwrite")
    assert r.returncode == EXIT_DEGENERATE, r.stderr
    assert "homograph" in one_error_line(r.stderr)
    assert sum("cache/matching.npz" in ln and "recomputing" in ln for ln in r.stderr.splitlines()) == 1


# ----------------------------------------------------------------------------- item 5: staging


def test_item5_failing_rerun_keeps_the_previous_result(tmp_path, views):
    """--overwrite into a folder with a previous result, and a rerun that fails (exit 6): the
    previous products are all still there, unchanged (was: deleted 0.5 s into the rerun)."""
    out = tmp_path / "out"
    files = previous_result(out)
    (out / "notes.txt").write_text("mine")
    r = run_sfmcal("run", views, "-o", out, "--overwrite", "-q")
    assert r.returncode == EXIT_DEGENERATE
    one_error_line(r.stderr)
    assert {rel: (out / rel).read_text() for rel in files} == files
    assert (out / "notes.txt").read_text() == "mine" and no_leftovers(out)
    assert (out / "cache" / "features.npz").is_file()  # the cache is kept, for the next run


def test_item5_products_replace_the_old_ones_only_when_complete(tmp_path, capsys, stub_stages, stages, views):
    out = tmp_path / "out"
    files = previous_result(out)
    seen = {}

    def metric(ctx):  # midway through the rerun the previous products are still in place
        seen["mid"] = {rel: (out / rel).read_text() for rel in files}

    def export(ctx):
        ctx.out.write_json(ctx.out.calibration_json, {"run": 2})
        with ctx.out.atomic_write(ctx.out.sparse_ply, "w") as f:
            f.write("ply new\n")
        seen["after writing"] = (out / "calibration.json").read_text()

    stages["metric"], stages["export"] = metric, export
    assert cli(capsys, "run", views, "-o", out, "--overwrite")[0] == 0
    assert seen["mid"] == files and seen["after writing"] == files["calibration.json"]
    # complete: the new products are in, the previous one this run did not write is gone
    assert json.loads((out / "calibration.json").read_text()) == {"run": 2}
    assert (out / "sparse.ply").read_text() == "ply new\n" and not (out / "colmap").exists()
    assert json.loads((out / MANIFEST_NAME).read_text())["files"] == [
        "cache/features.json", "cache/features.npz", "cache/matching.json", "cache/matching.npz",
        "calibration.json", "sparse.ply"]
    assert no_leftovers(out)


def test_item5_diagnosis_of_a_failed_check_is_kept(tmp_path, capsys, stub_stages, stages, views, monkeypatch):
    """A run that fails an acceptance check commits its diagnosis.json (and drops the previous
    calibration.json, which is no longer this folder's result)."""
    from sfmcal.errors import CalibrationError

    out = tmp_path / "out"
    previous_result(out)

    def metric(ctx):
        ctx.metric = object()

    def failing_checks(ctx):
        ctx.out.write_json(ctx.out.diagnosis_json, {"verified": False})
        raise CalibrationError("the result failed the check 'x'")

    stages["metric"] = metric
    monkeypatch.setattr(run_mod, "verify_result", failing_checks)
    rc, _, err = cli(capsys, "run", views, "-o", out, "--overwrite")
    assert rc == 7 and "failed the check" in err
    assert json.loads((out / "diagnosis.json").read_text()) == {"verified": False}
    assert not (out / "calibration.json").exists() and no_leftovers(out)


# ----------------------------------------------------------------------------- item 6: output-side OS errors


def test_item6_parent_is_a_file_broken_symlink_and_a_users_cache_file(tmp_path, views):
    (tmp_path / "afile").write_text("x")
    r = run_sfmcal("run", views, "-o", tmp_path / "afile" / "out")
    assert r.returncode == EXIT_OUTPUT and "is a file" in one_error_line(r.stderr)
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    r = run_sfmcal("run", views, "-o", tmp_path / "dangling")
    assert r.returncode == EXIT_OUTPUT and "broken symbolic link" in one_error_line(r.stderr)
    out = tmp_path / "out"
    out.mkdir()
    (out / "cache").write_text("the user's file called cache")
    r = run_sfmcal("run", views, "-o", out, "--overwrite")
    assert r.returncode == EXIT_OUTPUT and "cache" in one_error_line(r.stderr)
    assert (out / "cache").read_text() == "the user's file called cache"
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.parametrize("code, words", [(errno.ENOSPC, "disk is full"), (errno.EROFS, "read-only"),
                                         (errno.EACCES, "permission denied"), (errno.EDQUOT, "quota")])
def test_item6_os_error_at_a_cache_write_is_exit_4(tmp_path, capsys, stages, views, monkeypatch, code, words):
    def failing_savez(*a, **k):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(np, "savez", failing_savez)
    rc, _, err = cli(capsys, "run", views, "-o", tmp_path / "out")
    assert rc == EXIT_OUTPUT and words in one_error_line(err) and "internal error" not in err
    assert no_leftovers(tmp_path / "out")


def test_item6_read_only_output_folder_is_exit_4(tmp_path, capsys, stages, views, monkeypatch):
    real_mkdir = Path.mkdir

    def ro_mkdir(self, *a, **k):
        if str(self).startswith(str(tmp_path / "ro")):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(Path, "mkdir", ro_mkdir)
    rc, _, err = cli(capsys, "run", views, "-o", tmp_path / "ro" / "out")
    assert rc == EXIT_OUTPUT and "read-only" in one_error_line(err)


def _as_other_user() -> dict:
    """subprocess arguments that run the command as an unprivileged user: root ignores file
    permissions, so the permission cases are only real for someone else."""
    if os.geteuid() != 0:
        return {}
    try:
        import pwd

        pwd.getpwnam("nobody")
    except (ImportError, KeyError):
        pytest.skip("running as root and there is no user 'nobody' to test permissions with")
    return {"user": "nobody", "group": "nogroup" if _group_exists("nogroup") else None}


def _group_exists(name: str) -> bool:
    import grp

    try:
        grp.getgrnam(name)
        return True
    except KeyError:
        return False


@pytest.fixture
def shared_tmp():
    """A temporary folder any user can enter (pytest's tmp_path is private to the owner)."""
    d = Path(tempfile.mkdtemp(prefix="sfmcal-rel-"))
    os.chmod(d, 0o777)
    yield d
    for p in [d, *d.rglob("*")]:
        if p.is_dir() and not p.is_symlink():
            os.chmod(p, 0o777)
    shutil.rmtree(d, ignore_errors=True)


def _readable_copy(views: Path, dest: Path) -> Path:
    shutil.copytree(views, dest)
    os.chmod(dest, 0o755)
    for p in dest.iterdir():
        os.chmod(p, 0o644)
    return dest


def test_item6_item8_permissions_exit_4_and_3(shared_tmp, views):
    kw = _as_other_user()
    kw = {k: v for k, v in kw.items() if v is not None}
    imgs = _readable_copy(views, shared_tmp / "views")
    locked = shared_tmp / "locked"
    locked.mkdir()
    os.chmod(locked, 0o555)  # EACCES inside the output folder's parent
    try:
        r = run_sfmcal("run", imgs, "-o", locked / "out", **kw)
    except PermissionError as e:  # pragma: no cover - a system that cannot switch users
        pytest.skip(f"cannot run as another user: {e}")
    assert r.returncode == EXIT_OUTPUT and "permission denied" in one_error_line(r.stderr)
    os.chmod(imgs, 0o644)  # the image folder without x: its files cannot be opened
    r = run_sfmcal("run", imgs, "-o", shared_tmp / "out2", **kw)
    assert r.returncode == EXIT_INPUT and "permission" in one_error_line(r.stderr)
    os.chmod(imgs, 0o755)


def test_item8_image_folder_without_x_permission_is_exit_3(tmp_path, capsys, monkeypatch):
    """What a folder without the x permission does to a non-root user (stat of its files:
    EACCES), simulated so that it also runs as root (which ignores permissions)."""
    imgs = tmp_path / "imgs"
    write_views(imgs, n=3, seed=2)
    real_stat = Path.stat

    def no_x(self, *a, **k):
        if self.parent == imgs:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
        return real_stat(self, *a, **k)

    monkeypatch.setattr(Path, "stat", no_x)
    rc, _, err = cli(capsys, "run", imgs, "-o", tmp_path / "out")
    line = one_error_line(err)
    assert rc == EXIT_INPUT and "permission denied" in line and "chmod" in line


# ----------------------------------------------------------------------------- item 7: white space


def test_item7_names_with_white_space_refused_before_any_work_with_colmap_text(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    write_views(imgs, n=3, seed=2)
    (imgs / "view1.png").rename(imgs / "my photo.png")
    rc, _, err = cli(capsys, "run", imgs, "-o", tmp_path / "out", "--colmap-text")
    line = one_error_line(err)
    assert rc == EXIT_INPUT and "'my photo.png'" in line and "white space" in line
    assert not (tmp_path / "out").exists()  # no half output: nothing at all


def test_item7_names_with_white_space_are_read_and_carried_by_the_binary_model(tmp_path):
    """By default (binary COLMAP model) a name with white space is used as it is: the images stage
    reads it, and the model written by pycolmap gives it back whole."""
    from pipeline.export import write_colmap_model
    from pipeline.images import load_images
    from dataclasses import replace

    from test_export import make_rec

    imgs = tmp_path / "imgs"
    write_views(imgs, n=3, seed=2)
    (imgs / "view1.png").rename(imgs / "my photo.png")
    assert "my photo.png" in load_images(imgs).names
    pycolmap = pytest.importorskip("pycolmap")
    rec = make_rec()
    spaced = [f"my photo {i}.png" if i % 2 else n for i, n in enumerate(rec.image_names)]
    write_colmap_model(tmp_path / "model", replace(rec, image_names=spaced))
    names = {im.name for im in pycolmap.Reconstruction(str(tmp_path / "model")).images.values()}
    assert names == {n for n, r in zip(spaced, rec.registered) if r} and any(" " in n for n in names)


def test_item7_colmap_text_cannot_carry_white_space(tmp_path):
    """Why the names are refused: COLMAP's text reader ends a name at the first space."""
    pycolmap = pytest.importorskip("pycolmap")
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 320 240\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 my photo.png\n\n")
    (tmp_path / "points3D.txt").write_text("")
    names = [im.name for im in pycolmap.Reconstruction(str(tmp_path)).images.values()]
    assert names == ["my"]


def test_scale_distance_with_an_unknown_image_is_refused_before_any_work(tmp_path, capsys):
    """--scale-distance names are checked against the image set at the images stage: a typo costs
    no calibration (it used to surface at the export, after the whole run)."""
    imgs = tmp_path / "imgs"
    write_views(imgs, n=3, seed=2)
    names = sorted(p.name for p in imgs.iterdir())
    for args, what in (([names[0], "nope.png", "1.5"], "'nope.png' is not one of the images"),
                       ([names[0], names[0], "1.5"], "two different images"),
                       ([names[0], names[1], "-2"], "positive distance")):
        rc, _, err = cli(capsys, "run", imgs, "-o", tmp_path / "out", "--scale-distance", *args)
        line = one_error_line(err)
        assert rc == EXIT_USAGE and what in line, (args, line)
        assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- item 8: the smaller ones


def test_item8_negative_seed_is_a_usage_error(tmp_path, capsys):
    rc, _, err = cli(capsys, "run", tmp_path, "-o", tmp_path / "o", "--seed", "-1")
    assert rc == EXIT_USAGE and "--seed" in err and "Traceback" not in err


def test_item8_negative_seed_refused_by_the_config_too():
    from pipeline.run import PipelineConfig

    for seed in (-1, 1.5, "0"):
        with pytest.raises(SfmcalError) as e:
            PipelineConfig(seed=seed)
        assert exit_code(e.value) == EXIT_USAGE and "--seed" in str(e.value)
    assert PipelineConfig(seed=np.int64(3)).seed == 3


def test_item8_closed_pipe_ends_quietly(tmp_path, views):
    """``sfmcal run ... | head -1``: the reader leaves after one line; no logging tracebacks."""
    p = subprocess.Popen(sfmcal_cmd() + ["run", str(views), "-o", str(tmp_path / "o")], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=sfmcal_env())
    first = p.stdout.readline()
    p.stdout.close()  # what head -1 does
    err = p.stderr.read().decode()
    rc = p.wait(timeout=240)
    assert first.startswith(b"images: 3 of 640x480")
    assert rc == EXIT_DEGENERATE and "homograph" in one_error_line(err)
    assert len(err.strip().splitlines()) == 1, err


def test_item8_non_utf8_file_name_is_an_input_error(tmp_path):
    imgs = tmp_path / "imgs"
    write_views(imgs, n=3, seed=2)
    os.rename(bytes(imgs / "view1.png"), bytes(imgs) + b"/caf\xe9.png")
    r = run_sfmcal("run", imgs, "-o", tmp_path / "out")
    line = one_error_line(r.stderr)
    assert r.returncode == EXIT_INPUT and "UTF-8" in line and "caf\\xe9.png" in line
    assert not (tmp_path / "out").exists()


def test_item8_ignored_picture_formats_are_named_when_too_few_remain(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    write_views(imgs, n=2, seed=2)
    img = cv2.imread(str(imgs / "view0.png"))
    cv2.imwrite(str(imgs / "a.webp"), img)
    cv2.imwrite(str(imgs / "b.bmp"), img)
    rc, _, err = cli(capsys, "run", imgs, "-o", tmp_path / "out")
    line = one_error_line(err)
    assert rc == EXIT_TOO_LITTLE_DATA and "a.webp" in line and "b.bmp" in line and "convert" in line


def test_item8_tiny_images_are_too_small_not_unreadable(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for k in range(3):
        cv2.imwrite(str(imgs / f"px{k}.png"), np.full((1, 1, 3), 40 * k, np.uint8))
    rc, _, err = cli(capsys, "run", imgs, "-o", tmp_path / "out")
    line = one_error_line(err)
    assert rc == EXIT_TOO_LITTLE_DATA and "too small" in line and "could not be read" not in line


def test_item8_missing_glyph_warnings_are_silenced():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline import log as log_mod

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log_mod.configure(quiet=True)
        fig = plt.figure()
        fig.text(0.1, 0.5, "写真 \U0001F600.png")
        fig.canvas.draw()
        plt.close(fig)
        warnings.warn("an unrelated warning still shows", UserWarning)
    texts = [str(w.message) for w in caught]
    assert not [t for t in texts if "Glyph" in t], texts
    assert "an unrelated warning still shows" in texts


def test_item8_ctrl_c_during_start_up_prints_one_line(tmp_path):
    """SIGINT while the libraries load. The interpreter's own start-up (before any of our code runs:
    a Ctrl-C there is Python's "Fatal Python error: init_import_site") is waited out: the signal is
    sent once OpenCV is mapped into the process (a heavy import well after the CLI's handler: CI
    once saw a run signalled as numpy appeared end without a word),
    then 0, 0.1 and 0.3 s later, while OpenCV, open3d and pycolmap still load. The run is given real
    images: with a missing folder the lighter start-up ended the run within 0.3 s, so the signal came
    after the exit (CI saw exit 3 three times); a run of the sample images is still going."""
    results = []
    for delay in (0.0, 0.1, 0.3):
        # the child gets Ctrl-C's default disposition, as from a terminal: a test run started in the
        # background by a non-interactive shell ignores SIGINT, and the child would inherit that
        p = subprocess.Popen(sfmcal_cmd() + ["run", str(ROOT / "sample_images"), "-o", str(tmp_path / f"o{delay}"),
                                             "--mesh", "none"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=sfmcal_env(),
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        deadline = time.monotonic() + 60
        maps = Path(f"/proc/{p.pid}/maps")
        while time.monotonic() < deadline and p.poll() is None:
            try:
                if "cv2" in maps.read_text():
                    break
            except OSError:
                break
            time.sleep(0.005)
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
        results.append((delay, p.returncode, err))
    for delay, rc, err in results:
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, (delay, rc, err)
        assert rc == 130, (delay, rc, err)  # interrupted: a run of the sample images takes seconds


def test_item8_stale_temporary_files_are_removed_by_a_rerun(tmp_path, views):
    out = tmp_path / "out"
    assert run_sfmcal("run", views, "-o", out, "-q").returncode == EXIT_DEGENERATE
    stale = [out / "cache" / ".features.tmp-4242-0badcafe.npz", out / ".calibration.tmp-4242-deadbeef.json",
             out / ".sfmcal-staging-4242-0123abcd" / "sparse.ply"]
    for p in stale:
        p.parent.mkdir(exist_ok=True)
        p.write_bytes(b"\0" * 1000)
    keep = [out / "cache" / "my.tmp-notes.txt", out / ".tmp-mine"]
    for p in keep:
        p.write_text("the user's")
    r = run_sfmcal("run", views, "-o", out, "-q", "--overwrite")
    assert r.returncode == EXIT_DEGENERATE
    one_error_line(r.stderr)
    assert not any(p.exists() for p in stale) and not (out / ".sfmcal-staging-4242-0123abcd").exists()
    assert all(p.read_text() == "the user's" for p in keep)


def test_item8_second_run_into_the_same_folder_is_refused(tmp_path, views):
    out = tmp_path / "out"
    files = previous_result(out)
    holder = OutputDir(out, overwrite=True)
    with holder.transaction():  # a run of ours holds the folder
        holder.open()
        r = run_sfmcal("run", views, "-o", out, "--overwrite")
        assert r.returncode == EXIT_OUTPUT
        line = one_error_line(r.stderr)
        assert "another sfmcal run" in line and str(os.getpid()) in line
        assert {rel: (out / rel).read_text() for rel in files} == files
    # released: the next run goes ahead
    r = run_sfmcal("run", views, "-o", out, "--overwrite", "-q")
    assert r.returncode == EXIT_DEGENERATE and no_leftovers(out)


# ----------------------------------------------------------------------------- README promises, end to end


def test_readme_nothing_half_written_after_sigkill(tmp_path, views):
    """A run killed with SIGKILL at any moment leaves complete files or none; the next run
    cleans up after it and succeeds in the same way."""
    out = tmp_path / "out"
    files = previous_result(out)
    for delay in (0.8, 1.6):
        p = subprocess.Popen(sfmcal_cmd() + ["run", str(views), "-o", str(out), "--overwrite", "-q"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=sfmcal_env())
        time.sleep(delay)
        p.kill()
        p.wait(timeout=60)
        assert {rel: (out / rel).read_text() for rel in files} == files
        for npz in (out / "cache").glob("*.npz") if (out / "cache").is_dir() else []:
            np.load(npz)  # complete, or a .tmp- name
    r = run_sfmcal("run", views, "-o", out, "--overwrite", "-q")
    assert r.returncode == EXIT_DEGENERATE and no_leftovers(out)
    one_error_line(r.stderr)


def test_readme_exit_codes_and_one_line(tmp_path, views):
    """The documented exit codes, each with one line on stderr, from the installed command."""
    (tmp_path / "empty").mkdir()
    cases = [
        (["run", tmp_path / "missing", "-o", tmp_path / "o1"], EXIT_INPUT),
        (["run", tmp_path / "empty", "-o", tmp_path / "o2"], EXIT_INPUT),
        (["run", views, "-o", tmp_path / "o3"], EXIT_DEGENERATE),
        (["run", views, "-o", views], EXIT_OUTPUT),  # exists, not empty, no --overwrite
    ]
    for args, code in cases:
        r = run_sfmcal(*args)
        assert r.returncode == code, (args, r.stderr)
        one_error_line(r.stderr)
    r = run_sfmcal("run", views, "-o", tmp_path / "o4", "--method", "magic")
    assert r.returncode == EXIT_USAGE and "Traceback" not in r.stderr
