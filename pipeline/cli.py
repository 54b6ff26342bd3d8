"""The command line: ``sfmcal run IMAGE_DIR -o OUT`` (console script ``sfmcal`` = :func:`main`).

Failures a user can act on (:class:`sfmcal.errors.SfmcalError` and its subclasses, the
library's and the application's) print one line, ``sfmcal: error: <what is wrong and what to
do>``, on stderr and exit with the code of the error's class; both the codes and the advice
("what to do": --overwrite, --accept-unverified, photography) come from :mod:`pipeline.errors`
(:func:`~pipeline.errors.exit_code`, :func:`~pipeline.errors.user_message`): 2 usage or a library
argument, 3 input, 4 output folder, 5 too little data, 6 degenerate geometry, 7 calibration
failed or failed an acceptance check; click's own usage errors exit 2 too.
Ctrl-C prints one line and exits 130;
every file is written atomically, so nothing half-written is left. Any other exception is a bug:
one line and exit 1, the traceback only with ``--verbose``.
"""

from __future__ import annotations

import os
import signal
import sys


def _interrupted_during_start_up(signum, frame):
    # os._exit, not SystemExit: an import that catches everything would swallow the exception
    # and the run would go on; nothing is open or written yet, so there is nothing to clean up
    sys.stderr.write("sfmcal: interrupted during start-up; nothing was written\n")
    sys.stderr.flush()
    os._exit(130)


# Ctrl-C while the libraries load (about 0.5 s) ends with one line, not an import traceback; only
# when started as the command (`sfmcal`, `python -m pipeline.cli`), never for a program importing us
_START_UP_SIGINT = (
    signal.signal(signal.SIGINT, _interrupted_during_start_up)
    if (__name__ == "__main__" or os.path.basename(sys.argv[0] if sys.argv else "") == "sfmcal")
    and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    else None
)

import importlib  # noqa: E402
import traceback  # noqa: E402
from pathlib import Path  # noqa: E402

import click

from pipeline import log as log_mod
from pipeline.images import DEFAULT_MAX_SIZE
from pipeline.run import CRITICAL_MOTION, MESHES, METHODS, PAIRS, PipelineConfig, run_pipeline
from pipeline.errors import EXIT_INTERNAL, exit_code, user_message
from sfmcal.errors import SfmcalError

if _START_UP_SIGINT is not None:  # loaded: Ctrl-C is main()'s again (one line, exit 130)
    signal.signal(signal.SIGINT, _START_UP_SIGINT)

EXIT_INTERRUPTED = 130

#: Subcommands that live in other modules: ``name -> "module:attribute"`` (a click.Command).
#: A command appears once its module exists; nothing here has to change when it lands.
PLUGIN_COMMANDS: dict[str, str] = {
    "bench": "pipeline.bench:command",
    "experiment": "pipeline.experiments:command",
}


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _load_plugin(name: str) -> click.Command | None:
    target = PLUGIN_COMMANDS.get(name)
    if target is None:
        return None
    module, _, attr = target.partition(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:  # the module itself is not there (yet)
            return None
        raise
    cmd = getattr(mod, attr, None)
    return cmd if isinstance(cmd, click.Command) else None


class _PluginGroup(click.Group):
    """A click group that also offers the :data:`PLUGIN_COMMANDS` whose modules exist."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        extra = [n for n in PLUGIN_COMMANDS if n not in self.commands and _load_plugin(n) is not None]
        return sorted(set(super().list_commands(ctx)) | set(extra))

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        return super().get_command(ctx, name) or _load_plugin(name)


@click.group(cls=_PluginGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="sfmcal", prog_name="sfmcal")
def cli() -> None:
    """sfmcal: structure from motion that calibrates the camera (full K) from the photographs alone."""


@cli.command("run")
@click.argument("image_dir", type=click.Path(path_type=Path, file_okay=True, dir_okay=True))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder (created; refused if not empty unless --overwrite).")
@click.option("--max-size", default=DEFAULT_MAX_SIZE, show_default=True, type=click.IntRange(min=16),
              help="Downscale so the long side is at most this many pixels (K is reported for the originals).")
@click.option("--method", type=click.Choice(METHODS), default="surfit", show_default=True,
              help="How the screw-transform manifolds are intersected.")
@click.option("--mesh", type=click.Choice(MESHES), default="poisson", show_default=True,
              help="Surface reconstruction for mesh.ply / mesh.obj.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0),
              help="Seed of every random choice (a whole number >= 0).")
@click.option("--refine-skew", is_flag=True, help="Let the bundle adjustment refine the skew K[0,1] (held at 0 by default).")
@click.option("--radial", is_flag=True, help="Alias of --camera-model radial.")
@click.option("--camera-model", type=click.Choice(("auto", "pinhole", "radial", "radial2")), default="auto",
              show_default=True,
              help="Lens model: pinhole, radial (k1), radial2 (k1, k2), or auto: the simplest one the residuals "
                   "of the bundle adjustment do not reject (robust Wald test at 99.9 %).")
@click.option("--critical-motion", type=click.Choice(CRITICAL_MOTION), default=CRITICAL_MOTION[0], show_default=True,
              help="If the views rotate about one axis (a turntable: the full K cannot be self-calibrated): "
                   "'constrain' calibrates the focal length ASSUMING zero skew, square pixels and a centred "
                   "principal point, and says so; 'fail' stops with exit 7.")
@click.option("--accept-unverified", is_flag=True,
              help="Write calibration.json even when an acceptance check fails (marked \"verified\": false); "
                   "by default such a run writes diagnosis.json and exits 7.")
@click.option("--scale-distance", nargs=3, type=(str, str, float), default=None, metavar="IMG_A IMG_B METRES",
              help="The distance in metres between the camera centres of two images: the exports are then in "
                   "metres (otherwise arbitrary units, scaled as COLMAP normalises).")
@click.option("--colmap-text", is_flag=True, help="Write the COLMAP model (colmap/sparse/0) as text, not binary.")
@click.option("--undistort", is_flag=True,
              help="Also write undistorted images and a PINHOLE COLMAP model in OUT/undistorted (for tools that "
                   "accept pinhole cameras only, such as gaussian-splatting).")
@click.option("--overwrite", is_flag=True,
              help="Reuse an existing output folder: replace sfmcal's own files, keep everything else.")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors; no progress bars.")
@click.option("-v", "--verbose", is_flag=True, help="Details per stage; tracebacks of internal errors.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Processes of this machine for the per-image and per-pair work (default: every core; "
                   "1: this process alone). The result is the same for every value.")
@click.option("--scheduler", metavar="ADDRESS", default=None,
              help="Run the per-image and per-pair work on the dask.distributed cluster whose scheduler "
                   "listens at ADDRESS (tcp://host:port; README, 'Running on several machines'). "
                   "The result is the same as without it.")
@click.option("--pairs", "pairs", type=click.Choice(PAIRS), default=PAIRS[0], show_default=True,
              help="Which image pairs to match: all (exhaustive), each with the next 10 in name order "
                   "(sequential, cyclic), each with its 10 most similar by a vocabulary of the set's own "
                   "SIFT descriptors (retrieval, for unordered collections); auto: exhaustive up to 30 "
                   "images, retrieval beyond.")
@click.option("--pair-streams/--single-stream", "pair_streams", default=True, show_default=True,
              help="--pair-streams (default): each image pair's two-view RANSAC draws from a random stream of "
                   "its own, so the pairs run on the workers (--workers, --scheduler) and none depends on "
                   "another. --single-stream: one stream for all pairs in order, in this process, the former "
                   "default (other samples: K differs slightly).")
@click.option("--profile", "profile_path", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Write a cProfile (pstats) file of the run to this path (this process only: use "
                   "--workers 1 to see the per-image and per-pair work in it).")
def run_command(image_dir, out_dir, max_size, method, mesh, seed, refine_skew, radial, camera_model, critical_motion,
                accept_unverified, scale_distance, colmap_text, undistort, overwrite, quiet, verbose, workers,
                scheduler, pairs, pair_streams, profile_path) -> None:
    """Calibrate the camera of the photographs in IMAGE_DIR and write the results to -o OUT."""
    logger = log_mod.configure(quiet=quiet, verbose=verbose)
    from pipeline.parallel import default_workers
    config = PipelineConfig(max_size=max_size, method=method, mesh=mesh, seed=seed, refine_skew=refine_skew,
                            radial=radial, camera_model=camera_model, critical_motion=critical_motion,
                            accept_unverified=accept_unverified, scale_distance=scale_distance or None,
                            colmap_text=colmap_text, undistort=undistort,
                            workers=default_workers() if workers is None else workers, scheduler=scheduler,
                            pairs=pairs, pair_streams=pair_streams)
    if profile_path is None:
        summary = run_pipeline(image_dir, out_dir, config, overwrite=overwrite)
    else:
        import cProfile
        profiler = cProfile.Profile()
        try:
            summary = profiler.runcall(run_pipeline, image_dir, out_dir, config, overwrite=overwrite)
        finally:  # a failing run's profile is written too: where it spent its time is the point
            profiler.dump_stats(str(profile_path))
        logger.info(f"profile written to {profile_path} (python -m pstats {profile_path})")
    total = sum(summary.get("timings", {}).values())
    logger.info(f"done in {total:.1f} s; results in {out_dir}")


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point; exits the process with the run's code."""
    args = list(sys.argv[1:] if argv is None else argv)
    verbose = any(a in ("-v", "--verbose") for a in args)
    try:
        rv = cli.main(args=args, prog_name="sfmcal", standalone_mode=False)
    except SfmcalError as e:
        click.echo(f"sfmcal: error: {_one_line(user_message(e))}", err=True)
        sys.exit(exit_code(e))
    except (KeyboardInterrupt, click.exceptions.Abort):
        click.echo("sfmcal: interrupted; files already written are complete, nothing is half-written", err=True)
        sys.exit(EXIT_INTERRUPTED)
    except click.exceptions.ClickException as e:  # usage errors: click's own message, exit 2
        e.show()
        sys.exit(e.exit_code)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)
    except Exception as e:  # a bug
        if verbose or log_mod.is_verbose():
            traceback.print_exc()
        msg = _one_line(f"{type(e).__name__}: {e}")
        click.echo(f"sfmcal: error: internal error ({msg}); run with --verbose for the traceback", err=True)
        sys.exit(EXIT_INTERNAL)
    sys.exit(rv if isinstance(rv, int) else 0)


if __name__ == "__main__":  # pragma: no cover
    main()
