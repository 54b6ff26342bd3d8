"""Issue 16's distortion corpus: the specification of its sets and another master seed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.experiments import distortion_corpus as dc
from pipeline.experiments.corpus import check_master_seed
from pipeline.errors import OutputError


def test_another_master_seed_keeps_the_lenses_and_draws_other_cameras():
    """The lens and size of set i are the corpus's (LENSES[i]); K's aspect and principal point, the
    poses and the texture are the seed's draws, written in the ground truth with the command that
    renders them again. Each is deterministic."""
    base = [dc.lens_spec(i) for i in range(len(dc.LENSES))]
    other = [dc.lens_spec(i, 3) for i in range(len(dc.LENSES))]
    again = [dc.lens_spec(i, 3) for i in range(len(dc.LENSES))]
    assert [s.ground_truth() for s in other] == [s.ground_truth() for s in again]
    for a, b in zip(base, other):
        size, f_widths, k1, k2 = dc.LENSES[a.index]
        assert (b.image_size, b.k1, b.k2) == (tuple(size), k1, k2) == (a.image_size, a.k1, a.k2)
        assert b.seed != a.seed and not np.allclose(b.poses[0][1], a.poses[0][1])
        if f_widths is not None:
            assert b.K[0, 0] == a.K[0, 0] == pytest.approx(size[0] * f_widths)
            assert not np.allclose(b.K, a.K)
            w, h = size
            assert abs(b.K[0, 2] - (w - 1) / 2) <= dc.PP_OFFSET * w and abs(b.K[1, 2] - (h - 1) / 2) <= dc.PP_OFFSET * h
        gt = b.ground_truth()
        assert gt["spec"]["master_seed"] == 3 and gt["generator"].endswith("--seed 3")
        assert a.ground_truth()["spec"]["master_seed"] == dc.MASTER_SEED and "--seed" not in a.ground_truth()["generator"]


def test_the_rows_of_two_corpora_are_not_mixed(tmp_path):
    check_master_seed({"meta": {"master_seed": 3}}, tmp_path / "x.json", 3, 16)
    check_master_seed({"meta": {}}, tmp_path / "x.json", 16, 16)  # older documents: the default seed
    with pytest.raises(OutputError, match="seed 16, not 3"):
        check_master_seed({"meta": {}}, tmp_path / "x.json", 3, 16)
    (tmp_path / "distortion.json").write_text(json.dumps({"meta": {"master_seed": 16}, "sets": []}))
    with pytest.raises(SystemExit) as e:
        main(["experiment", "distortion", "-o", str(tmp_path), "--peer", "--seed", "3", "-q"])
    assert e.value.code not in (0, None)
