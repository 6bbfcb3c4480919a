"""The ``rotorreg`` command: click commands that parse, call one library function, and report.

Only click is imported at start-up; numpy, rotorreg and the heavy libraries load inside the commands,
so ``rotorreg --help`` is instant. Errors become one line on stderr and an exit code, here and only here.
"""

from __future__ import annotations

import os
import sys

import click

# The tables of estimators and robust kernels import no numpy: --help stays instant.
from rotorreg.estimators import ESTIMATORS
from rotorreg.robust import KERNELS

UP_AXES = ("x", "y", "z", "-x", "-y", "-z")  # rotorreg.recording.UP_AXES (a test checks)

EXIT_CODES = """\b
Exit codes:
  0  success
  1  input or data error (missing, unreadable or invalid file, NaN, bad weights...)
  2  usage error (bad option, output folder missing, output path equal to an input)
  3  the rotation is not determined by the data (collinear points, N <= 2, ...)
     unless --allow-degenerate
"""


def _debug_requested(argv) -> bool:
    return "--debug" in argv or os.environ.get("ROTORREG_DEBUG", "") not in ("", "0")


def _version(ctx, value):
    if not value or ctx.resilient_parsing:
        return
    from rotorreg import __version__
    from rotorreg.kernel import kernel_name

    click.echo(f"rotorreg {__version__} (kernel: {kernel_name()})")
    ctx.exit()


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
             epilog=EXIT_CODES)
@click.option("--version", is_flag=True, expose_value=False, is_eager=True, callback=lambda c, p, v: _version(c, v),
              help="Show the version and the estimator's kernel (compiled or numpy), then exit.")
@click.option("--debug", is_flag=True, help="Show the full traceback on errors.")
def cli(debug):
    """Rigidly align two scans whose points correspond, with the rotor estimator.

    \b
    rotorreg align SOURCE TARGET -o transform.json --rerun alignment.rrd
    rotorreg demo                 # synthesise a pair, align it, show the result
    """


#: Input files are checked by the library (exit 1, README), not by click (which would exit 2).
INPUT_PATH = click.Path(path_type=str)


def _finite(ctx, param, value):
    if value is not None and not value < float("inf"):
        raise click.BadParameter(f"expected a finite number, got {value}")
    return value


def _scan_option(ctx, param, value):
    """``--scan N`` (both files) or ``--scan S:T`` (source, target; an empty side is the file's only scan)."""
    if value is None:
        return None
    parts = value.split(":")
    if len(parts) > 2 or not all(p.strip().isdigit() or p.strip() == "" for p in parts) or value.strip() in ("", ":"):
        raise click.BadParameter(f"expected N or S:T with non-negative integers, got {value!r}")
    numbers = tuple(int(p) if p.strip() else None for p in parts)
    return numbers[0] if len(numbers) == 1 else numbers


def _choices(table) -> str:
    return "; ".join(f"{name}: {entry.summary}" for name, entry in table.items())


#: The estimation options of `align` and `batch`, declared once: (param_decls, click attrs).
ESTIMATION_OPTIONS = [
    (("--scale",), dict(is_flag=True, help="Also estimate a uniform scale (similarity transform).")),
    (("--method",), dict(type=click.Choice(list(ESTIMATORS)), default="rotor", show_default=True,
                         help=f"Rotation estimator ({_choices(ESTIMATORS)}).")),
    (("--invert",), dict(is_flag=True, help="Write T_source_target (maps target into source) instead.")),
    (("--drop-invalid",), dict(is_flag=True, help="Drop pairs with NaN or Inf coordinates (and report how many).")),
    (("--allow-degenerate",), dict(is_flag=True, help="When the rotation is not determined by the data, "
                                                      "return one optimal rotation (exit 0).")),
    (("--robust",), dict(type=click.Choice(list(KERNELS)),
                         help=f"Outlier-robust IRLS with this kernel ({_choices(KERNELS)}).")),
    (("--inlier-threshold",), dict(type=click.FloatRange(min=0, min_open=True), callback=_finite,
                                   help="Residual above which a pair is an outlier, in the data's units "
                                        "(default: estimated).")),
    (("--format", "file_format"), dict(metavar="FORMAT",
                                       help="Read both inputs as this format whatever their suffix: ply, obj, pcd, "
                                            "xyz (x y z then any columns), tum, kitti, euroc, ... [default: by "
                                            "suffix; .txt/.csv/no suffix by shape]")),
    (("--t-max-diff",), dict(type=click.FloatRange(min=0), default=0.01, show_default=True, callback=_finite,
                             help="Trajectories: the largest timestamp difference (s) of an associated pair, "
                                  "as evo's --t_max_diff.")),
    (("--t-offset",), dict(type=float, default=0.0, show_default=True, callback=_finite,
                           help="Trajectories: seconds added to the source's timestamps before association.")),
    (("--precision",), dict(type=click.Choice(["float32", "float64"]),
                            help="Coordinate type of --aligned [default: the source's].")),
    (("--ignore-crs",), dict(is_flag=True, help="Align files that declare different coordinate reference "
                                                "systems (LAS/LAZ, E57) anyway.")),
]


def estimation_options(fn):
    """Add the shared estimation options to a command (in the order of ESTIMATION_OPTIONS)."""
    for decls, attrs in reversed(ESTIMATION_OPTIONS):
        fn = click.option(*decls, **attrs)(fn)
    return fn


@cli.command(epilog=EXIT_CODES)
@click.argument("source", type=INPUT_PATH)
@click.argument("target", type=INPUT_PATH)
@click.option("-o", "--output", type=click.Path(dir_okay=False, allow_dash=True),
              help="Write the transform and metrics as JSON ('-': standard output).")
@click.option("--json", "as_json", is_flag=True, help="Print the JSON object to stdout (and nothing else there).")
@click.option("--matrix-out", type=click.Path(dir_okay=False, allow_dash=True),
              help="Write the 4x4 matrix as text (4 lines of 4 numbers, %.17g; '-': standard output).")
@click.option("--aligned", type=click.Path(dir_okay=False),
              help="Write the source geometry mapped into the target frame (format by extension).")
@click.option("--rerun", "rerun_path", type=click.Path(dir_okay=False),
              help="Log source, target, aligned source and correspondences to a Rerun .rrd file.")
@click.option("--up", "rerun_up", type=click.Choice(UP_AXES),
              help="With --rerun: the up axis [default: by format: y for glTF, PLY, OBJ, OFF; z otherwise].")
@click.option("--rerun-max-points", type=click.IntRange(min=1), default=1_000_000, show_default=True,
              help="With --rerun: log at most this many points per layer (evenly subsampled).")
@click.option("-c", "--correspondences", type=INPUT_PATH,
              help="Pairs 'source_index target_index [weight]' (0-based; text or .npy). "
                   "Default: pair by index.")
@click.option("-w", "--weights", type=INPUT_PATH, help="One non-negative weight per pair.")
@estimation_options
@click.option("--inliers-out", type=click.Path(dir_okay=False),
              help="With --robust: write 'source_index target_index inlier' per pair.")
@click.option("--stream/--no-stream", default=None,
              help="Read the files in chunks, never holding either in memory (LAS/LAZ, E57, NPY, binary PLY, text "
                   "points; not with --robust) [default: automatic from 5,000,000 points in a file's header].")
@click.option("--scan", callback=_scan_option, metavar="N|S:T",
              help="E57: the scan to read (0-based), N for both files or S:T for source and target "
                   "(either side may be empty) [default: the only one].")
@click.option("--e57-frame", type=click.Choice(["world", "scan"]), default="world", show_default=True,
              help="E57: points with the scan's pose applied (world) or in the scan's own frame.")
@click.option("--refine", type=click.Choice(["icp", "icp-plane"]),
              help="Refine the alignment of the pairs by ICP on all points of both files (Open3D: "
                   "point-to-point, or point-to-plane with normals from the target mesh or estimated); "
                   "needs rotorreg[icp].")
@click.option("--refine-max-distance", type=click.FloatRange(min=0, min_open=True), callback=_finite,
              help="With --refine: ICP correspondence distance in the data's units (default: coarse to fine "
                   "from max(3 x the pairs' rmse, 1% of the target's size)).")
def align(source, target, output, as_json, matrix_out, aligned, rerun_path, rerun_up, rerun_max_points,
          correspondences, weights, inliers_out, stream, scan, e57_frame, refine, refine_max_distance, **estimation):
    """Align SOURCE onto TARGET: estimate T_target_source with target = R*source + t.

    Points pair by index (same vertex order and count) unless --correspondences is given.
    Meshes contribute their vertices; faces are kept for --aligned and --rerun.
    """
    from rotorreg.pipeline import align_files

    from .summary import format_summary

    estimation["format"] = estimation.pop("file_format")
    report = align_files(
        source,
        target,
        output=output,
        matrix_out=matrix_out,
        aligned=aligned,
        rerun=rerun_path,
        correspondences=correspondences,
        weights=weights,
        inliers_out=inliers_out,
        **estimation,
        rerun_up=rerun_up,
        rerun_max_points=rerun_max_points,
        stream=stream,
        scan=scan,
        e57_frame=e57_frame,
        refine=refine,
        refine_max_distance=refine_max_distance,
    )
    for line in report.warnings:
        click.echo(f"rotorreg: warning: {line}", err=True)
    if as_json:
        import json

        click.echo(json.dumps(report.data, indent=2, allow_nan=False))
    else:   # with `-o -` or `--matrix-out -` standard output holds that file, so the summary goes to stderr
        click.echo(format_summary(report), err="-" in (output, matrix_out))


BATCH_EXIT_CODES = EXIT_CODES.replace(
    "  0  success", "  0  every pair succeeded\n  1  at least one pair failed (see its error record)")


@cli.command(epilog=BATCH_EXIT_CODES)
@click.argument("manifest", type=INPUT_PATH)
@click.option("-o", "--output", "results", required=True, type=click.Path(dir_okay=False),
              help="Results file: one JSON object per pair (JSON Lines), written line by line.")
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=None,
              help="Parallel worker processes on this machine [default: the number of cores].")
@click.option("--scheduler", metavar="ADDRESS",
              help="Run the pairs on the workers of this Dask scheduler (tcp://HOST:8786) instead; needs "
                   "rotorreg[dask], and every worker must see the files at the same paths.")
@click.option("--resume", is_flag=True, help="Skip pairs whose result is already in the results file.")
@click.option("--force", is_flag=True, help="Replace a results file that exists and is not empty (without --resume).")
@click.option("--rerun", "rerun_path", type=click.Path(dir_okay=False),
              help="Write one Rerun recording of the whole batch: a 'pair' timeline, one step per pair, "
                   "with per-pair metrics plotted.")
@click.option("--up", "rerun_up", type=click.Choice(UP_AXES), help="With --rerun: the up axis [default: by format].")
@click.option("--rerun-max-points", type=click.IntRange(min=1), default=None,
              help="With --rerun: points per layer and pair [default: 50000].")
@estimation_options
@click.pass_context
def batch(ctx, manifest, results, jobs, scheduler, resume, force, rerun_path, rerun_up, rerun_max_points,
          **estimation):
    """Align every pair listed in MANIFEST (CSV with a header, or JSON Lines).

    \b
    Columns/keys: source, target (required); id (default: the manifest line number), correspondences,
    weights, output, matrix_out, aligned, rerun, inliers_out (optional). Relative paths are
    relative to the manifest's folder. One bad pair never stops the others: it gets an error record
    with the message and the exit code align would have given. --resume keeps earlier records
    (errors included) and runs only the pairs that have none.
    """
    from rotorreg.batch import BatchInterrupted, run

    from .progress import ProgressBar, interrupt_notice

    if scheduler is not None and not _debug_requested(sys.argv):
        import logging

        # distributed logs to stderr unless the root logger has a handler; errors reach us as exceptions
        logging.getLogger().addHandler(logging.NullHandler())
        logging.captureWarnings(True)
    estimation["format"] = estimation.pop("file_format")
    bar = ProgressBar()
    try:
        with interrupt_notice(bar):
            summary = run(
                manifest,
                results,
                engine="local" if scheduler is None else "dask",
                jobs=jobs,
                scheduler=scheduler,
                resume=resume,
                force=force,
                options=estimation,
                progress=bar if sys.stderr.isatty() else None,
                rerun=rerun_path,
                rerun_up=rerun_up,
                rerun_max_points=rerun_max_points,
            )
    except BatchInterrupted as exc:
        bar.close()
        click.echo(f"rotorreg: {exc}", err=True)
        raise
    finally:
        bar.close()
    click.echo(summary.text)
    if summary.failed:
        ctx.exit(1)


@cli.command(epilog=EXIT_CODES)
@click.argument("transform", type=INPUT_PATH)
@click.argument("input_path", metavar="INPUT", type=INPUT_PATH)
@click.argument("output", type=click.Path(dir_okay=False))
@click.option("--invert", is_flag=True, help="Apply the inverse transform.")
@click.option("--format", "file_format", metavar="FORMAT", help="Read INPUT as this format (as align's --format).")
@click.option("--precision", type=click.Choice(["float32", "float64"]),
              help="Coordinate type of OUTPUT [default: the input's].")
def apply(transform, input_path, output, invert, file_format, precision):
    """Apply a saved TRANSFORM (rotorreg JSON or a 4x4 text matrix) to the mesh, point cloud or trajectory INPUT.

    OUTPUT in INPUT's own format is INPUT moved: every attribute, element, comment and face kept, normals
    rotated, the same point order; in another format, coordinates and faces only. Written atomically.
    """
    from rotorreg.pipeline import apply_file

    click.echo(apply_file(transform, input_path, output, invert=invert, format=file_format, precision=precision))


@cli.command()
@click.argument("outdir", type=click.Path(file_okay=False))
@click.option("--shape", default="torus", show_default=True, help="Shape to sample (see rotorreg_synth.SHAPES).")
@click.option("-n", "--points", "n", type=click.IntRange(min=1, max=50_000_000), default=2000, show_default=True,
              help="Number of points (meshes: about this many vertices).")
@click.option("--rotation", default="random", show_default=True,
              help="random, identity, half-turn, singular (the paper's failing family) or singular-near.")
@click.option("--angle", "angle_deg", type=float, help="Rotation angle in degrees (with --axis).")
@click.option("--axis", nargs=3, type=float, help="Rotation axis x y z (with --angle).")
@click.option("--translation", nargs=3, type=float, help="Translation x y z (default: random).")
@click.option("--scale", type=float, default=1.0, show_default=True, help="Uniform scale of the target.")
@click.option("--noise", type=float, default=0.0, show_default=True,
              help="Gaussian noise sigma, relative to the scan's RMS radius.")
@click.option("--outliers", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Fraction of target points replaced by random points.")
@click.option("--shuffle", is_flag=True, help="Shuffle the target order and write correspondences.txt.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--format", "fmt", default="ply", show_default=True, help="File format of the scans (suffix).")
@click.option("--force", is_flag=True, help="Replace the files of an earlier pair in OUTDIR.")
def synth(outdir, shape, n, rotation, angle_deg, axis, translation, scale, noise, outliers, shuffle, seed, fmt,
          force):
    """Write a synthetic scan pair with known ground truth (truth.json) to OUTDIR."""
    from .synth import synth_command

    click.echo(synth_command(outdir, shape=shape, n=n, rotation=rotation, angle_deg=angle_deg,
                             axis=axis or None, translation=translation or None, scale=scale, noise=noise,
                             outliers=outliers, shuffle=shuffle, seed=seed, fmt=fmt, force=force))


@cli.command()
@click.argument("outdir", required=False, default="rotorreg-demo", type=click.Path(file_okay=False))
def demo(outdir):
    """Synthesise a scan pair, align it, write the transform and a Rerun recording to OUTDIR.

    Prints the recovered transform next to the true one and where the files are.
    """
    from .synth import demo_command

    click.echo(demo_command(outdir))


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    click.echo(f"rotorreg: warning: {category.__name__}: {_one_line(message)}", err=True)


class _Signalled(BaseException):
    """SIGTERM or SIGHUP, raised in the main thread so that every output in progress is cleaned up."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _raise_signalled(signum, frame):
    raise _Signalled(signum)


def main(argv=None) -> int:
    """Console entry point: run the command and map every error to one stderr line and an exit code.

    SIGTERM and SIGHUP are handled like Ctrl-C: temporary files are removed, nothing is half written,
    and the exit code is 128 + the signal number.
    """
    import signal

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = _debug_requested(argv)
    if not debug:   # a library's Python warning, should one slip through, is one line like ours, not a block
        import warnings

        warnings.showwarning = _one_line_warning
    for sig in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(sig) in (signal.SIG_DFL, None):
            signal.signal(sig, _raise_signalled)
    try:
        # without standalone mode click returns ctx.exit()'s code instead of raising
        rc = cli.main(args=argv, prog_name="rotorreg", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.exceptions.NoArgsIsHelpError as exc:     # `rotorreg` alone: the help, readable
        click.echo(exc.ctx.get_help())
        return exc.exit_code
    except click.exceptions.Abort:
        click.echo("rotorreg: error: aborted", err=True)
        return 130
    except click.ClickException as exc:      # usage errors (exit 2) raised by click itself
        if debug:
            raise
        hint = ""
        ctx = getattr(exc, "ctx", None)
        if ctx is not None:
            hint = f" (see '{ctx.command_path} --help')"
        click.echo(f"rotorreg: error: {_one_line(exc.format_message())}{hint}", err=True)
        return exc.exit_code
    except Exception as exc:  # noqa: BLE001 - the one boundary that turns errors into exit codes
        from rotorreg.errors import RotorregError

        if debug:
            raise
        if isinstance(exc, RotorregError):
            click.echo(f"rotorreg: error: {_one_line(exc)}", err=True)
            return exc.exit_code
        if isinstance(exc, (KeyboardInterrupt,)):
            return 130
        click.echo(f"rotorreg: error: internal error: {type(exc).__name__}: {_one_line(exc)} "
                   f"(run with --debug for the traceback)", err=True)
        return 1
    except KeyboardInterrupt:
        click.echo("rotorreg: error: interrupted", err=True)
        return 130
    except _Signalled as exc:
        click.echo(f"rotorreg: error: stopped by {signal.Signals(exc.signum).name}", err=True)
        return 128 + exc.signum
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
