"""Subsets of a dataset with ground truth: fewer views, wider baselines (held-out-like sets).

The project is measured on photo sets it does not have, more of the same benchmark families among
them; a subset of a shared set (every second view, the first eight) is the nearest stand-in made
from real photographs. :func:`write_subset` makes one as a dataset folder of its own (``images/``
linking the chosen images, and the ground truth of just those views, in the source's format), so
``sfmcal bench`` and ``sfmcal experiment floor`` read it like any other::

    sfmcal experiment subset /path/castle-P19 -o /tmp/sub/castle_first8 --views 0:8
    sfmcal experiment subset /path/templeRing -o /tmp/sub/temple_every2 --views 0::2

Nothing is copied: the images and Strecha's ``.camera`` files are symbolic links; a Middlebury
``*_par.txt`` is written with the chosen lines.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.datasets import _find_middlebury, load_ground_truth
from pipeline.errors import UsageError


def parse_views(spec: str, n: int) -> list[int]:
    """The view indices (into the dataset's n ground-truth image names) of ``spec``: a slice
    ``start:stop:step`` (Python's rules, any part may be empty) or a comma-separated list. Raises
    UsageError for a malformed spec, an index out of range or fewer than 2 views."""
    try:
        if ":" in spec:
            parts = [int(p) if p.strip() else None for p in spec.split(":")]
            if len(parts) > 3:
                raise ValueError(spec)
            picks = list(range(n))[slice(*parts)]
        else:
            picks = [int(p) for p in spec.split(",") if p.strip()]
    except ValueError:
        raise UsageError(f"--views {spec!r}: give start:stop:step (e.g. 0::2) or a comma-separated list of indices")
    bad = [k for k in picks if not 0 <= k < n]
    if bad or len(set(picks)) != len(picks):
        raise UsageError(f"--views {spec!r}: indices must be distinct and in 0..{n - 1}, got {picks}")
    if len(picks) < 2:
        raise UsageError(f"--views {spec!r} picks {len(picks)} view(s); a subset needs at least 2")
    return sorted(picks)


def write_subset(dataset: str | os.PathLike, out: str | os.PathLike, views: list[int]) -> list[str]:
    """Make ``out`` a dataset of the images ``views`` (indices into the ground truth's image names:
    Strecha's in file-name order, Middlebury's in the order of its ``*_par.txt``) of ``dataset`` (``images/`` + Strecha ``gt/*.camera`` or a Middlebury
    ``*_par.txt``). ``out`` must not exist or be empty. Returns the chosen image names. Raises
    UsageError for another ground-truth format or a non-empty ``out``."""
    src, dst = Path(dataset).absolute(), Path(out)
    gt = load_ground_truth(src)
    names = [gt.image_names[k] for k in views]
    if dst.exists() and any(dst.iterdir()):
        raise UsageError(f"{dst} is not empty; give a new folder for the subset")
    par = _find_middlebury(src)
    strecha = (src / "gt").is_dir() and any((src / "gt").glob("*.camera"))
    if not strecha and par is None:
        raise UsageError(f"{src}: subsets are made of Strecha (gt/*.camera) or Middlebury (*_par.txt) datasets")
    (dst / "images").mkdir(parents=True, exist_ok=True)
    for name in names:
        os.symlink(src / "images" / name, dst / "images" / name)
    if strecha:
        (dst / "gt").mkdir()
        for name in names:
            os.symlink(src / "gt" / f"{name}.camera", dst / "gt" / f"{name}.camera")
    else:
        rows = [ln for ln in par.read_text().splitlines()[1:] if ln.split() and ln.split()[0] in set(names)]
        (dst / par.name).write_text(f"{len(rows)}\n" + "\n".join(rows) + "\n")
    return names
