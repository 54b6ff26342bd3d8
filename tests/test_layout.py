"""Output folder: atomic writes, refusal / --overwrite with the manifest, the stage cache."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.layout import MANIFEST_NAME, OutputDir, atomic_write, fingerprint
from pipeline.errors import EXIT_OUTPUT, exit_code, user_message
from sfmcal.errors import SfmcalError


def _no_temp_files(folder) -> bool:
    return not [p for p in folder.rglob("*") if ".tmp-" in p.name]


def test_atomic_write_replaces_on_success(tmp_path):
    target = tmp_path / "a.json"
    target.write_text("old")
    with atomic_write(target, "w") as f:
        f.write("new")
        assert target.read_text() == "old"  # nothing visible until the context ends
    assert target.read_text() == "new"
    with atomic_write(tmp_path / "b.npz") as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".npz"
        np.savez(tmp, x=np.arange(3))
    assert np.array_equal(np.load(tmp_path / "b.npz")["x"], [0, 1, 2])
    assert _no_temp_files(tmp_path)


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
@pytest.mark.parametrize("mode", ["w", "wb", None])
def test_atomic_write_interrupted_leaves_old_file(tmp_path, exc, mode):
    target = tmp_path / "calibration.json"
    target.write_text("old content")
    with pytest.raises(exc):
        with atomic_write(target, mode) as handle:
            if mode is None:
                handle.write_text("half")
            elif mode == "w":
                handle.write("half")
            else:
                handle.write(b"half")
            raise exc()
    assert target.read_text() == "old content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.json"]


def test_atomic_write_new_file_interrupted_leaves_nothing(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with atomic_write(tmp_path / "sparse.ply", "wb") as f:
            f.write(b"ply\n")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_refuses_non_empty_folder_without_overwrite(tmp_path):
    (tmp_path / "mine.txt").write_text("user data")
    with pytest.raises(SfmcalError) as e:
        OutputDir(tmp_path)
    assert exit_code(e.value) == EXIT_OUTPUT and "--overwrite" in user_message(e.value)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SfmcalError) as e:
        OutputDir(f, overwrite=True)
    assert exit_code(e.value) == EXIT_OUTPUT
    # an empty existing folder, or a new one, is fine; nothing is created before the first write
    empty = tmp_path / "empty"
    empty.mkdir()
    OutputDir(empty)
    new = OutputDir(tmp_path / "new" / "deeper")
    assert not new.path.exists()
    new.write_json(new.calibration_json, {"K": 1})
    assert json.loads(new.calibration_json.read_text()) == {"K": 1}
    assert new.owned_files == ["calibration.json"]


def test_overwrite_replaces_only_our_files(tmp_path):
    out = OutputDir(tmp_path / "out")
    out.write_json(out.calibration_json, {"run": 1})
    with out.atomic_write(out.colmap_dir / "cameras.txt", "w") as f:
        f.write("# cameras\n")
    out.save_stage("features", {"x": np.ones(3)}, {}, fingerprint="fp1")
    user_file = out.path / "my_notes.txt"
    user_file.write_text("precious")
    user_in_colmap = out.colmap_dir / "README.user"
    user_in_colmap.write_text("mine too")

    with pytest.raises(SfmcalError):
        OutputDir(out.path)
    again = OutputDir(out.path, overwrite=True)
    assert again.owns(again.calibration_json) and not again.owns(user_file)
    again.write_json(again.report_html.with_suffix(".json"), {"run": 2})
    # our previous products are gone, the cache stays, the user's files are untouched
    assert not again.calibration_json.exists()
    assert not (again.colmap_dir / "cameras.txt").exists()
    assert user_file.read_text() == "precious" and user_in_colmap.read_text() == "mine too"
    assert again.load_stage("features", "fp1") is not None
    manifest = json.loads((out.path / MANIFEST_NAME).read_text())
    assert "my_notes.txt" not in manifest["files"] and "report.json" in manifest["files"]
    # a user's file with one of our names is never overwritten
    foreign = again.sparse_ply
    foreign.write_text("user's own cloud")
    with pytest.raises(SfmcalError) as e:
        with again.atomic_write(foreign, "w") as f:
            f.write("ours")
    assert exit_code(e.value) == EXIT_OUTPUT and foreign.read_text() == "user's own cloud"
    assert _no_temp_files(out.path)


def test_stage_cache_roundtrip_and_invalidation(tmp_path):
    out = OutputDir(tmp_path / "o")
    arrays = {"kp": np.arange(12.0).reshape(6, 2), "counts": np.array([2, 4])}
    out.save_stage("features", arrays, {"names": ["a", "b"]}, fingerprint="abc")
    hit = out.load_stage("features", "abc")
    assert hit is not None
    got, meta = hit
    assert meta == {"names": ["a", "b"]} and set(got) == {"kp", "counts"}
    assert np.array_equal(got["kp"], arrays["kp"]) and got["counts"].dtype == arrays["counts"].dtype
    assert out.load_stage("features", "other") is None
    assert out.load_stage("matching", "abc") is None
    npz, js = out.stage_paths("features")
    npz.write_bytes(b"corrupt")
    assert out.load_stage("features", "abc") is None
    with pytest.raises(TypeError):
        out.save_stage("bad", {"o": np.array([object()])}, {}, fingerprint="x")


def test_fingerprint_is_stable_and_sensitive():
    a = np.arange(5, dtype=np.float64)
    fp = fingerprint("features", {"max": 8000, "ratio": 0.8}, a)
    assert fp == fingerprint("features", {"ratio": 0.8, "max": 8000}, a.copy())
    assert fp != fingerprint("features", {"max": 8001, "ratio": 0.8}, a)
    assert fp != fingerprint("features", {"max": 8000, "ratio": 0.8}, a.astype(np.float32))
    b = a.copy()
    b[3] += 1e-12
    assert fp != fingerprint("features", {"max": 8000, "ratio": 0.8}, b)
    assert len(fp) == 64


def test_relative_output_folder_is_not_nested(tmp_path, monkeypatch):
    """`sfmcal run IMAGES -o out` from the current directory writes out/calibration.json, not out/out/..."""
    from pipeline.layout import OutputDir

    monkeypatch.chdir(tmp_path)
    out = OutputDir("out")
    out.open()
    out.write_json(out.calibration_json, {"K": 1})
    assert (tmp_path / "out" / "calibration.json").is_file()
    assert not (tmp_path / "out" / "out").exists()
    assert out.owns(out.calibration_json) and out.owns("calibration.json")


def test_links_are_staged_products_and_a_rerun_removes_only_the_link(tmp_path):
    """OutputDir.link (colmap/images/ of the COLMAP project): staged like any product, readable at
    OutputDir.location until the commit, listed in run_files; a later run that does not make it
    again removes the link and never its target."""
    src = tmp_path / "input.png"
    src.write_bytes(b"image bytes")
    out_path = tmp_path / "out"
    od = OutputDir(out_path, overwrite=True)
    with od.transaction():
        od.open()
        assert od.link("colmap/images/input.png", src) == "symlink"
        assert not (out_path / "colmap" / "images" / "input.png").exists()  # not before the commit
        staged = od.location("colmap/images")
        assert staged != out_path / "colmap" / "images" and (staged / "input.png").read_bytes() == b"image bytes"
        assert "colmap/images/input.png" in od.run_files
    final = out_path / "colmap" / "images" / "input.png"
    assert final.is_symlink() and final.read_bytes() == b"image bytes"
    assert od.location("colmap/images") == out_path / "colmap" / "images"
    # the same link again: ours, so replaced without complaint
    od2 = OutputDir(out_path, overwrite=True)
    with od2.transaction():
        od2.open()
        od2.link("colmap/images/input.png", src)
    assert final.is_symlink()
    # a run that does not link it: the link goes, the input stays
    od3 = OutputDir(out_path, overwrite=True)
    with od3.transaction():
        od3.open()
        od3.write_json("calibration.json", {})
    assert not final.is_symlink() and not final.exists()
    assert src.read_bytes() == b"image bytes"
