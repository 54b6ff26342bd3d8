"""Experiments that regenerate the project's measured figures (``sfmcal experiment ...``).

``sfmcal experiment seed`` regenerates the seed's §7-8 synthetic experiments
(:mod:`pipeline.experiments.paper`); see docs/EXPERIMENTS.md. ``sfmcal experiment corpus -o DIR``
renders and calibrates issue 11's robustness corpus (:mod:`pipeline.experiments.corpus`);
``sfmcal experiment projective DATASET... -o DIR`` times the projective stage
(:mod:`pipeline.experiments.projective_speed`); ``sfmcal experiment distortion -o DIR`` renders and
calibrates issue 16's distortion corpus (:mod:`pipeline.experiments.distortion_corpus`); ``sfmcal experiment
consumer -o DIR`` renders and runs issue 17's consumer-camera stand-ins
(:mod:`pipeline.experiments.consumer_corpus`); ``sfmcal experiment facade -o DIR`` renders and
calibrates walls with shallow relief (:mod:`pipeline.experiments.facade_corpus`); ``sfmcal experiment subset DATASET -o DIR --views
0::2`` makes a dataset of some of a dataset's views (:mod:`pipeline.experiments.subsets`); see
docs/BENCHMARKS.md.
"""

from __future__ import annotations

from pathlib import Path

import click


@click.group("experiment")
def command() -> None:
    """Regenerate measured experiments (the seed's synthetic figures, the robustness corpus)."""


@command.command("seed")
@click.option("--trials", default=200, show_default=True, type=click.IntRange(min=1),
              help="Trials per data set (the seed used 204-1700).")
@click.option("--figures", default="summary,16,17,18,19,20,21,25,26,27,28,29,30", show_default=True,
              help="Comma-separated: summary, points (the point-count sweep) and/or seed figure numbers 16-21, 25-30.")
@click.option("-o", "--output", "out_dir", default="docs/experiments", show_default=True,
              type=click.Path(path_type=Path), help="Folder for figN.csv / figN.png / summary.md.")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=1), help="Processes.")
@click.option("--seed", default=0, show_default=True, type=int, help="Base seed of every trial.")
@click.option("--slow-trials", default=None, type=click.IntRange(min=1),
              help="Cap on trials of the slow voting and Kruppa-voting rows of the summary (Kruppa-MCMC: 5x; default: --trials).")
@click.option("--points", "n_points", default=None, type=click.IntRange(min=8),
              help="Feature points per scene for every figure but 'points' (the seed does not give its count). [default: 100]")
def seed_command(trials, figures, out_dir, workers, seed, slow_trials, n_points) -> None:
    """The seed's experiments (Figs. 16-21, 25-30 and the acceptance summary) on our generator."""
    from tqdm import tqdm

    from pipeline.experiments import paper as seed_mod
    from pipeline.errors import UsageError

    figs = [f.strip() for f in figures.split(",") if f.strip()]
    for f in figs:
        if f in seed_mod.NOT_RUN:
            raise UsageError(f"figure {f} is not regenerated: {seed_mod.NOT_RUN[f]}; choose from "
                             f"{', '.join(seed_mod.ALL_FIGURES)}")
        if f not in seed_mod.ALL_FIGURES:
            raise UsageError(f"unknown figure {f!r}: choose from {', '.join(seed_mod.ALL_FIGURES)}")
    tasks = seed_mod.plan(figs, trials, seed, slow_trials, n_points)
    with tqdm(total=len(tasks), desc="trials", unit="trial") as bar:
        out = seed_mod.run_experiments(figs, trials, out_dir, workers, seed, slow_trials, bar.update,
                                       n_points)
    for f, rows in out.items():
        failed = sum(r["status"] != "ok" for r in rows)
        click.echo(f"{'summary' if f == 'summary' else 'Fig. ' + f}: {len(rows)} rows, {failed} failed "
                   f"({100 * failed / max(len(rows), 1):.1f} %) -> {out_dir}")
    if "summary" in out:
        click.echo(seed_mod.summary_table(out["summary"]))


@command.command("corpus")
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Folder for scene_XX/ (images, ground truth, the run) and corpus.json / corpus.md.")
@click.option("--scenes", "n_scenes", default=20, show_default=True, type=click.IntRange(min=1),
              help="Number of scenes (scene i is the same whatever the number).")
@click.option("--seed", default=0, show_default=True, type=int, help="Master seed of the scene specifications.")
@click.option("--only", default=None, help="Comma-separated scene numbers to render and run, e.g. 3,7 (default: all).")
@click.option("--render-only", is_flag=True, help="Render the scenes (cached) and stop.")
@click.option("--reuse-cache", is_flag=True,
              help="Keep each scene's previous pipeline output and its stage cache (default: a fresh run).")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors.")
def corpus_command(out_dir, n_scenes, seed, only, render_only, reuse_cache, quiet) -> None:
    """The robustness corpus (issue 11): rendered scenes with varied K and camera paths, calibrated
    end to end and measured against their ground truth; writes OUT/corpus.json and OUT/corpus.md."""
    import shlex

    from pipeline import log as log_mod
    from pipeline.experiments import corpus as corpus_mod
    from pipeline.experiments.corpus_table import markdown_table, pass_line
    from pipeline.peer import machine_description

    log_mod.configure(quiet=quiet)
    indices = corpus_mod.parse_only(only, n_scenes)
    cmd = (f"sfmcal experiment corpus -o {shlex.quote(str(out_dir))} --scenes {n_scenes} --seed {seed}"
           + (f" --only {','.join(map(str, indices))}" if only else "")
           + (" --render-only" if render_only else "") + (" --reuse-cache" if reuse_cache else ""))
    rows = corpus_mod.run_corpus(out_dir, n_scenes, seed, indices, render_only, reuse_cache, command=cmd,
                                 machine=machine_description())
    if render_only:
        click.echo(f"rendered {len(indices)} scenes into {out_dir}")
        return
    click.echo(markdown_table(rows), nl=False)
    click.echo(pass_line(rows))


@command.command("projective")
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Folder for each dataset's stage cache and projective_speed.md.")
@click.option("--repeat", default=3, show_default=True, type=click.IntRange(min=1), help="Timed runs per dataset.")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors.")
def projective_command(datasets, out_dir, repeat, quiet) -> None:
    """The projective stage's time on each DATASET (images/ inside): the stages before it run once
    (cached), the stage itself `--repeat` times; writes OUT/projective_speed.md (issue 11's target)."""
    from pipeline import log as log_mod
    from pipeline.experiments import projective_speed

    log_mod.configure(quiet=quiet)
    click.echo(projective_speed.main(list(datasets), out_dir, repeat), nl=False)


@command.command("scaling")
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Folder of the scenes, the runs (kept: a measured N is not run again), scaling.md and .png.")
@click.option("--views", default="10,20,40,80", show_default=True, help="Comma-separated numbers of views.")
@click.option("--size", default="640x480", show_default=True, help="Rendered image size WIDTHxHEIGHT.")
def scaling_command(out_dir, views, size) -> None:
    """sfmcal and pycolmap timed on rendered scenes of N views, one after the other: wall, CPU,
    peak memory, seconds per stage and their fitted exponents (issue 14, item 4)."""
    from pipeline.experiments import scaling

    try:
        counts = [int(v) for v in views.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"not a list of numbers: {views!r}", param_hint="--views") from None
    click.echo(scaling.main(out_dir, counts, size), nl=False)


@command.command("floor")
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Folder for each dataset's stage cache and truth_floor.md.")
@click.option("--run", "runs", multiple=True, type=click.Path(path_type=Path, exists=True, file_okay=False),
              help="A finished run's output folder (calibration.json), one per DATASET in order.")
@click.option("--jackknife", is_flag=True,
              help="Also the floor without each view in turn, and the jackknife's standard deviations of K.")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors.")
def floor_command(datasets, out_dir, runs, jackknife, quiet) -> None:
    """The maximum-likelihood floor of each DATASET's tracks: a bundle adjustment started at the
    ground truth (:mod:`pipeline.experiments.truth_floor`); writes OUT/truth_floor.md."""
    from pipeline import log as log_mod
    from pipeline.experiments import truth_floor

    log_mod.configure(quiet=quiet)
    click.echo(truth_floor.main(list(datasets), out_dir, list(runs), jackknife=jackknife), nl=False)


def _rendered_corpus_options(folder_help: str, only_example: str, peer_help: str):
    """The options of a rendered-corpus command (distortion, consumer): -o, --only, --render-only,
    --peer, -q."""
    options = [
        click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=Path), help=folder_help),
        click.option("--only", default=None, help=f"Comma-separated set numbers, e.g. {only_example} (default: all)."),
        click.option("--render-only", is_flag=True, help="Render the sets (cached) and stop."),
        click.option("--peer", is_flag=True, help=peer_help),
        click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors."),
    ]

    def decorate(f):
        for option in reversed(options):
            f = option(f)
        return f

    return decorate


def _run_rendered_corpus(name: str, run, n_sets: int, out_dir: Path, only: str | None, render_only: bool,
                         peer: bool, quiet: bool, seed: int | None = None) -> None:
    """What a rendered-corpus command does: ``run`` (``run_distortion_corpus`` or
    ``run_consumer_corpus``) on the sets ``only`` (of n_sets), recording the command that
    reproduces it, then prints OUT/<name>.md (or where the sets were rendered). ``seed``: the
    corpus's master seed, passed on as ``master_seed`` (None: the corpus's own default)."""
    import shlex

    from pipeline import log as log_mod
    from pipeline.experiments.corpus import parse_only
    from pipeline.peer import machine_description

    log_mod.configure(quiet=quiet)
    indices = parse_only(only, n_sets) if only else None
    cmd = (f"sfmcal experiment {name} -o {shlex.quote(str(out_dir))}" + (f" --only {only}" if only else "")
           + (" --render-only" if render_only else "") + (" --peer" if peer else "")
           + (f" --seed {seed}" if seed is not None else ""))
    extra = {} if seed is None else {"master_seed": seed}
    rows = run(out_dir, indices, render_only, command=cmd, machine=machine_description(), peer=peer, **extra)
    if render_only:
        click.echo(f"rendered into {out_dir}")
        return
    click.echo((Path(out_dir) / f"{name}.md").read_text(encoding="utf-8") if rows else "", nl=False)


@command.command("facade")
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Folder for facade_XX/ (images, ground truth, the run) and facade.json / facade.md.")
@click.option("--only", default=None, help="Comma-separated set numbers, e.g. 0,3 (default: all).")
@click.option("--seed", type=click.IntRange(min=0), default=21, show_default=True,
              help="Master seed of the sets: another seed draws another corpus of the same families.")
@click.option("--render-only", is_flag=True, help="Render the sets (cached) and stop.")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors.")
def facade_command(out_dir, only, seed, render_only, quiet) -> None:
    """Facades: rendered walls with shallow relief (a dominant plane, 1-8 % of the distance in
    front of it), calibrated end to end and measured against the truth; writes OUT/facade.md."""
    import shlex

    from pipeline import log as log_mod
    from pipeline.experiments import facade_corpus as fc
    from pipeline.experiments.corpus import parse_only
    from pipeline.peer import machine_description

    log_mod.configure(quiet=quiet)
    indices = parse_only(only, fc.N_SETS) if only else None
    cmd = (f"sfmcal experiment facade -o {shlex.quote(str(out_dir))}" + (f" --only {only}" if only else "")
           + (f" --seed {seed}" if seed != fc.MASTER_SEED else "") + (" --render-only" if render_only else ""))
    rows = fc.run_facade_corpus(out_dir, indices, render_only, command=cmd, machine=machine_description(),
                                master_seed=seed)
    if render_only:
        click.echo(f"rendered into {out_dir}")
        return
    click.echo((Path(out_dir) / "facade.md").read_text(encoding="utf-8") if rows else "", nl=False)


@command.command("subset")
@click.argument("dataset", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=Path),
              help="The new dataset folder (images/ links and the chosen views' ground truth).")
@click.option("--views", required=True,
              help="start:stop:step (e.g. 0::2, 0:8) or a comma-separated list of view indices.")
def subset_command(dataset, out_dir, views) -> None:
    """A dataset of some of DATASET's views (:mod:`pipeline.experiments.subsets`): fewer views and
    wider baselines from the same photographs, for ``sfmcal bench`` and ``experiment floor``."""
    from pipeline.datasets import load_ground_truth
    from pipeline.experiments.subsets import parse_views, write_subset

    names = write_subset(dataset, out_dir, parse_views(views, len(load_ground_truth(dataset).image_names)))
    click.echo(f"{out_dir}: {len(names)} views ({', '.join(names)})")


@command.command("distortion")
@_rendered_corpus_options(
    "Folder for set_XX/ (distorted images, ground truth, the run) and distortion.json / .md.", "0,7",
    "Run pycolmap's default on each set and add it to an earlier run's distortion.json (sfmcal not rerun).")
@click.option("--seed", type=click.IntRange(min=0), default=16, show_default=True,
              help="Master seed of the sets' K, poses and textures (the lenses are fixed): another seed draws "
                   "another corpus.")
def distortion_command(out_dir, only, render_only, peer, quiet, seed) -> None:
    """The distortion corpus (issue 16): rendered sets through radial lenses (k1 -0.25..+0.15, some
    k1 + k2), calibrated with the defaults and measured against the truth; writes OUT/distortion.md."""
    from pipeline.experiments import distortion_corpus as dc

    _run_rendered_corpus("distortion", dc.run_distortion_corpus, len(dc.LENSES), out_dir, only, render_only, peer,
                         quiet, None if seed == dc.MASTER_SEED else seed)


@command.command("consumer")
@_rendered_corpus_options(
    "Folder for set_XX/ (JPEGs, ground truth, the run, run.log) and consumer.json / consumer.md.", "0,10",
    "Run pycolmap's default on the sets and add it to an earlier run's consumer.json (sfmcal not rerun).")
@click.option("--seed", type=click.IntRange(min=0), default=17, show_default=True,
              help="Master seed of the sets: another seed draws another corpus of the same families.")
def consumer_command(out_dir, only, render_only, peer, quiet, seed) -> None:
    """Consumer-camera stand-ins (issue 17): rendered JPEG sets of a square-pixel zoom camera with
    lens distortion, run through `sfmcal run` (defaults, --mesh none) and judged by issue 17's
    acceptance (within 3 % focal and 1 % aspect, or exit 7 with diagnosis.json); writes OUT/consumer.md."""
    from pipeline.experiments import consumer_corpus as cc

    _run_rendered_corpus("consumer", cc.run_consumer_corpus, cc.N_SETS, out_dir, only, render_only, peer, quiet,
                         None if seed == cc.MASTER_SEED else seed)
