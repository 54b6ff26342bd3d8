"""The facade corpus (pipeline.experiments.facade_corpus): walls with shallow relief."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.experiments import facade_corpus as fc
from pipeline.experiments.corpus import is_rendered


def test_specs_are_deterministic_and_in_their_ranges():
    specs = [fc.facade_spec(i) for i in range(fc.N_SETS)]
    assert [s.ground_truth() for s in specs] == [fc.facade_spec(i).ground_truth() for i in range(fc.N_SETS)]
    for s in specs:
        ratio = s.relief / s.distance
        assert fc.RELIEF_RANGE[0] <= ratio <= fc.RELIEF_RANGE[1]
        assert fc.VIEWS_RANGE[0] <= s.n_views <= fc.VIEWS_RANGE[1]
        C = np.array([-R.T @ t for R, t in s.poses])
        assert np.all(C[:, 1] < -0.7 * s.distance)  # every camera in front of the wall
        assert s.ground_truth()["spec"]["master_seed"] == fc.MASTER_SEED
    assert {s.path for s in specs} == set(fc.PATHS) and {s.ground for s in specs} == {True, False}
    other = fc.facade_spec(0, 3)
    assert other.seed != specs[0].seed and other.ground_truth()["generator"].endswith("--seed 3")


def test_the_boxes_stand_out_of_the_wall_by_at_most_the_relief():
    """Every face but the wall and the ground lies within [-relief, 0] in y (in front of the wall),
    the box fronts at 0.4-1 relief."""
    spec = fc.facade_spec(1)
    faces = fc.facade_faces(spec)
    for f in faces:
        if f.name in ("wall", "ground"):
            continue
        y = f.origin[1] + f.polygon[:, 0] * f.e1[1] + f.polygon[:, 1] * f.e2[1]
        assert np.all(y <= 1e-12) and np.all(y >= -spec.relief - 1e-12), f.name
        if f.name.endswith("_front"):
            assert -spec.relief - 1e-12 <= y[0] <= -0.4 * spec.relief + 1e-12
    assert (faces[-1].name == "ground") == spec.ground


def test_a_small_render_is_cached_with_its_ground_truth(tmp_path):
    import dataclasses

    spec = fc.facade_spec(4)
    s = 0.125
    K = spec.K.copy()
    K[:2] *= s
    small = dataclasses.replace(spec, image_size=(int(spec.image_size[0] * s), int(spec.image_size[1] * s)), K=K,
                                poses=spec.poses[:2])
    assert fc.render_set(small, tmp_path / small.name) is not None
    assert is_rendered(small, tmp_path / small.name)
    assert fc.render_set(small, tmp_path / small.name) is None  # cached
    gt = json.loads((tmp_path / small.name / "ground_truth.json").read_text())
    assert len(gt["images"]) == 2 and gt["spec"]["relief"] == pytest.approx(spec.relief)


@pytest.mark.slow
def test_a_facade_is_calibrated_not_called_planar(tmp_path):
    """Set 1 (a wall, its boxes up to 6.6 % of the distance in front, the ground in view): GRIC
    alone gave every pair to a homography and the run ended in exit 6 ("the scene is planar"); with
    the plane + parallax test it calibrates within the robustness corpus's limits."""
    rows = fc.run_facade_corpus(tmp_path, only=[1])
    row = rows[0]
    assert row["exit_code"] == 0 and row["within_limits"], row
