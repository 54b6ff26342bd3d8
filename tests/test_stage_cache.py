"""Typed stages and derived cache keys (issue 15, items 1 and 2).

- The run's Context holds typed products only (no ``Any``) and a stage's product comes back from
  the cache as it was made: the same dataclasses, values, dtypes and container types.
- The key of a cache entry is derived: editing the stage's module, a module it uses, or the
  fields of its product changes it, and the change reaches every stage after it.
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
import typing
from pathlib import Path

import numpy as np
import pytest

import pipeline.layout as layout
import pipeline.run as run_mod
from pipeline.context import STAGES, Context
from pipeline.layout import OutputDir, code_fingerprint, decode_product, encode_product
from pipeline.run import PipelineConfig
from pipeline.two_view import TwoViewResult
from test_images import write_views
from test_pipeline_stages import fake_ctx, scene  # noqa: F401  (scene: the shared 6-view fixture)


def same(a, b) -> bool:
    """``a`` and ``b`` equal in every value and every type: arrays by dtype, shape and bits (NaN
    equal to NaN), dataclasses field by field, containers element by element and of the same type."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if dataclasses.is_dataclass(a):
        return all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, float) and np.isnan(a):
        return bool(np.isnan(b))
    return a == b


def _has_any(tp) -> bool:
    return tp is typing.Any or any(_has_any(t) for t in typing.get_args(tp))


def test_context_fields_have_concrete_annotations():
    hints = typing.get_type_hints(Context, vars(sys.modules[Context.__module__]))
    assert set(hints) == {f.name for f in dataclasses.fields(Context)}
    assert not [name for name, tp in hints.items() if _has_any(tp)]
    # every stage's product has its own field, of the stage's product type
    for name, field in {"images": "images", "features": "features", "two_view": "two_view", "tracks": "tracks",
                        "projective": "projective", "calibrate": "calibration", "metric": "metric",
                        "export": "exports"}.items():
        assert typing.get_args(hints[field])[0] == STAGES[name][1], name


def test_a_product_round_trips_bit_for_bit():
    from sfmcal.results import CalibrationResult, Candidate

    cal = CalibrationResult(np.eye(3), np.array([0.1, np.nan, 3.0]), [
        Candidate(np.ones(3, np.float32), np.full((3, 3), np.nan), np.float64(0.25), ((0, 1), (np.int64(1), 2), "refined")),
        Candidate(np.arange(5.0), np.eye(3), 1e300, ())], np.zeros((2, 3, 4)), {"grids": 0.5}, [(0, 1), (1, 2)],
        {(0, 1): "general", (1, 2): "turntable"}, "surfit", None,
        warning="w", rotation_axis_spread=[0.9, float("inf"), -0.0], assumptions=["zero skew"])
    back = decode_product(*encode_product(cal))
    assert same(back, cal) and isinstance(back.candidates[0].manifolds[1][0], np.int64)
    with pytest.raises(TypeError):
        encode_product(object())  # not plain data
    with pytest.raises(TypeError):
        encode_product({"x": np.array([object()])})


def test_an_entry_naming_a_foreign_class_is_recomputed(tmp_path, caplog):
    out = OutputDir(tmp_path / "o")
    out.save_product("two_view", TwoViewResult({}), fingerprint="k")
    assert same(out.load_product("two_view", TwoViewResult, "k"), TwoViewResult({}))
    assert out.load_product("two_view", TwoViewResult, "other") is None
    npz, js = out.stage_paths("two_view")
    js.write_text(js.read_text().replace("pipeline.two_view:TwoViewResult", "os:PathLike"))
    with caplog.at_level("WARNING", logger="sfmcal"):
        assert out.load_product("two_view", TwoViewResult, "k") is None
    assert "cannot be read" in caplog.text and "recomputing the two_view stage" in caplog.text
    out.save_product("two_view", [1, 2], fingerprint="k")  # not the stage's product type
    assert out.load_product("two_view", TwoViewResult, "k") is None


def test_a_cached_rerun_gives_identical_products(tmp_path, scene):  # noqa: F811
    """features and matching of three real views, projective and calibrate of a synthetic scene:
    fresh, then from the cache, the same products bit for bit."""
    imgs = tmp_path / "imgs"
    write_views(imgs, n=3, seed=5)

    def front(out):
        ctx = Context(image_dir=imgs, out=OutputDir(out, overwrite=True), config=PipelineConfig())
        run_mod.images_stage(ctx)
        ctx.out.open()
        run_mod.features_stage(ctx)
        run_mod.matching_stage(ctx)
        return ctx

    a, b = front(tmp_path / "out"), front(tmp_path / "out")
    assert a.cached == [] and b.cached == ["features", "matching"]
    assert same(a.features, b.features) and same(a.matches, b.matches)
    assert a.fingerprints == b.fingerprints

    def back(folder):
        ctx = fake_ctx(folder, scene, scale=(0.5, 0.5))
        ctx.out = OutputDir(tmp_path / "synthetic", overwrite=True)
        run_mod.projective_stage(ctx)
        run_mod.calibrate_stage(ctx)
        return ctx

    c, d = back(tmp_path / "c"), back(tmp_path / "d")
    assert c.cached == [] and d.cached == ["projective", "calibrate"]
    assert same(c.projective, d.projective) and same(c.calibration, d.calibration)
    assert any(len(k.manifolds) for k in d.calibration.candidates)  # the manifolds are kept


def test_the_key_follows_the_stage_code_and_the_modules_it_uses(monkeypatch):
    base = code_fingerprint("pipeline.two_view", TwoViewResult)
    assert code_fingerprint("pipeline.two_view", TwoViewResult) == base  # stable
    real = layout._module_source
    for edited in ("pipeline.two_view", "sfmcal.epipolar", "sfmcal.motion"):  # the stage, what it calls
        monkeypatch.setattr(layout, "_module_source", lambda n, e=edited: real(n) + ("\n# edited" if n == e else ""))
        assert code_fingerprint("pipeline.two_view", TwoViewResult) != base, edited
    monkeypatch.setattr(layout, "_module_source", lambda n: real(n) + ("\n# edited" if n == "pipeline.mesh" else ""))
    assert code_fingerprint("pipeline.two_view", TwoViewResult) == base  # a module it does not use


def test_an_edit_upstream_changes_the_keys_downstream(tmp_path, monkeypatch):
    def keys():
        ctx = Context(image_dir=tmp_path, out=OutputDir(tmp_path / "o"), config=PipelineConfig())
        for name in ("images", "features", "matching", "two_view", "tracks", "projective", "calibrate"):
            ctx.stage_fingerprint(name, {"same": "settings"})
        return ctx.fingerprints

    before = keys()
    real = layout._module_source
    monkeypatch.setattr(layout, "_module_source", lambda n: real(n) + ("\n# edited" if n == "pipeline.tracks" else ""))
    after = keys()
    changed = [name for name in before if before[name] != after[name]]
    assert changed == ["tracks", "projective", "calibrate"]


def test_editing_a_products_fields_or_its_module_changes_the_key(tmp_path, monkeypatch):
    """A stage module written to disk, edited as a developer would: a field added to its product,
    then only a line of its code changed."""
    monkeypatch.syspath_prepend(str(tmp_path))
    path = Path(tmp_path / "stage_under_test.py")
    source = ("from dataclasses import dataclass\nimport numpy as np\n\n\n@dataclass\nclass Product:\n"
              "    xy: np.ndarray\n{extra}\n\ndef make():\n    return Product(np.zeros((2, 2))){tail}\n")

    def key(extra="", tail=""):
        path.write_text(source.format(extra=extra, tail=tail))
        layout._module_source.cache_clear()
        sys.modules.pop("stage_under_test", None)
        mod = importlib.import_module("stage_under_test")
        return code_fingerprint("stage_under_test", mod.Product)

    try:
        first = key()
        assert key() == first
        assert key(extra="    n: int = 0") != first
        assert key(tail="  # a comment: the source changed") != first
    finally:
        sys.modules.pop("stage_under_test", None)
        layout._module_source.cache_clear()
