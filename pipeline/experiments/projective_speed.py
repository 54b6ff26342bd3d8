"""The projective stage's speed on real photographs (issue 11: castle-P19 within 10 s on 2 cores).

For each dataset folder (``images/`` inside), the stages up to the tracks run (or come from their
cache in ``OUT/<name>/cache``), then :func:`pipeline.projective.reconstruct` — the projective
stage itself: track selection, :func:`sfmcal.incremental.incremental_projective_reconstruction` —
is timed ``repeat`` times (wall and CPU seconds, the minimum and median), with the registered
views, the quasi-affine flag and the bootstrap's refined focal length.

    sfmcal experiment projective ../shared/datasets/castle-P19 -o /tmp/projective_speed --repeat 3
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from pipeline.layout import OutputDir
from pipeline.run import Context, PipelineConfig, run_through_tracks


def tracks_of(dataset: Path, out: Path) -> Context:
    """The pipeline's Context after its tracks stage on ``dataset/images`` (cached under ``out``)."""
    od = OutputDir(out, overwrite=True)
    ctx = Context(image_dir=Path(dataset) / "images", out=od, config=PipelineConfig(mesh="none"))
    run_through_tracks(ctx)
    return ctx


def time_projective(ctx: Context, repeat: int) -> dict:
    """Time the projective stage's work ``repeat`` times on ``ctx``'s tracks -> a result row."""
    from pipeline.projective import reconstruct

    wall, cpu = [], []
    rec = None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        rec, sel = reconstruct(ctx.tracks.xy, ctx.stage_rng("projective"), ctx.images.size)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"views": f"{int(rec.registered.sum())}/{len(rec.registered)}", "tracks": int(len(sel)),
            "quasi_affine": bool(rec.quasi_affine), "rms_px": float(rec.reprojection_rms),
            "bootstrap_focal": float(rec.bootstrap_focal), "wall_min": min(wall), "wall_median": float(np.median(wall)),
            "cpu_median": float(np.median(cpu))}


def markdown(rows: dict) -> str:
    """The rows {dataset: row} as a Markdown table."""
    out = ["| dataset | views | tracks | quasi-affine | RMS px | bootstrap focal px | wall s (min / median) | CPU s (median) |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in rows.items():
        out.append(f"| {name} | {r['views']} | {r['tracks']} | {'yes' if r['quasi_affine'] else 'no'} | "
                   f"{r['rms_px']:.3f} | {r['bootstrap_focal']:.1f} | {r['wall_min']:.2f} / {r['wall_median']:.2f} | "
                   f"{r['cpu_median']:.2f} |")
    return "\n".join(out) + "\n"


def main(datasets: list[Path], out: Path, repeat: int = 3) -> str:
    """Time every dataset; write ``out/projective_speed.md`` and return its table."""
    rows = {}
    for d in datasets:
        ctx = tracks_of(Path(d), Path(out) / Path(d).name)
        rows[Path(d).name] = time_projective(ctx, repeat)
    table = markdown(rows)
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "projective_speed.md").write_text(table)
    return table
