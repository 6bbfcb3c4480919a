"""Batch alignment: align every pair of a manifest, one JSON Lines record per pair, nothing lost.

:func:`run` is the one entry point, for both engines: ``"local"`` (this process or a pool of worker
processes, :mod:`rotorreg.batch.local`) and ``"dask"`` (the workers of a Dask distributed cluster,
:mod:`rotorreg.batch.dask`). Whatever the engine, this process reads the manifest
(:mod:`rotorreg.batch.manifest`), is the only writer of the results (:mod:`rotorreg.batch.results`),
writes each id once, and gives the same records (they carry no timing); the workers run
:mod:`rotorreg.batch.task`. Nothing in this package imports numpy or dask when imported, and
the local engine's parent never loads numpy (its workers do), except to write the ``rerun``
recording (in a thread started once the workers run).

Results
    One JSON object per line: the ``rotorreg align --json`` object plus ``id``, ``status: "ok"`` and
    ``warnings``; or ``{"id", "status": "error", "error", "exit_code", "source", "target"}``.
"""

from __future__ import annotations

import os
import time
from contextlib import nullcontext

from ..errors import RotorregError, UsageError
from .manifest import FIELDS, REQUIRED_FIELDS, read_manifest
from .results import (
    BatchInterrupted,
    BatchSummary,
    ResultsWriter,
    Tally,
    check_batch_paths,
    check_results_path,
    read_done,
)

__all__ = ["run", "ENGINES", "BatchSummary", "BatchInterrupted", "read_manifest", "FIELDS", "REQUIRED_FIELDS"]

#: The engines :func:`run` knows.
ENGINES = ("local", "dask")


def _engine(engine, jobs, scheduler, client):
    if engine == "local":
        if scheduler is not None or client is not None:
            raise UsageError("scheduler= and client= need engine='dask' (the local engine runs worker processes "
                             "on this machine)")
        from .local import LocalEngine

        return LocalEngine(jobs)
    if engine == "dask":
        if jobs is not None:
            raise UsageError("-j/--jobs with --scheduler: the Dask workers set the parallelism; give one of them")
        if (scheduler is None) == (client is None):
            raise UsageError("the dask engine needs a scheduler address (--scheduler tcp://HOST:8786) or a "
                             "distributed.Client, exactly one of them")
        from .dask import DaskEngine

        return DaskEngine(scheduler=scheduler, client=client)
    raise UsageError(f"engine {engine!r}: expected one of {', '.join(map(repr, ENGINES))}")


def _check_recording_path(rrd, manifest, results):
    from ..files import check_output, same_file

    if not rrd.lower().endswith(".rrd"):
        raise UsageError(f"--rerun {rrd}: expected a .rrd file name")
    try:
        check_output(rrd, f"--rerun {rrd}")
    except RotorregError as exc:
        raise UsageError(str(exc)) from None
    for name, path in (("the manifest", manifest), ("the results file", results)):
        if same_file(rrd, path):
            raise UsageError(f"--rerun {rrd}: is {name}; give the recording its own file")


def run(manifest, results, *, engine="local", jobs=None, scheduler=None, client=None, resume=False, options=None,
        progress=None, rerun=None, rerun_up=None, rerun_max_points=None, force=False) -> BatchSummary:
    """Align every pair of ``manifest``, appending one JSON record per pair to ``results``.

    Parameters
    ----------
    manifest : str or os.PathLike
        CSV (with a header) or JSON Lines manifest; see :mod:`rotorreg.batch.manifest`.
    results : str or os.PathLike
        The JSON Lines results file (replaced, or appended to with ``resume``).
    engine : {"local", "dask"}
        Where the pairs run: worker processes on this machine, or the workers of a Dask cluster
        (which read the pairs' paths themselves: they need the files at the same absolute paths).
    jobs : int, optional
        Local engine: worker processes (default: one per core; 1 runs in this process).
    scheduler : str, optional
        Dask engine: the scheduler's address, e.g. ``"tcp://10.0.0.5:8786"``.
    client : distributed.Client, optional
        Dask engine: an existing client instead of ``scheduler`` (left open).
    resume : bool
        Keep the records already in ``results`` and run only the pairs without one.
    force : bool
        Without ``resume``, replace an existing non-empty ``results`` (otherwise a usage error).
    options : dict, optional
        Keyword arguments of :func:`rotorreg.pipeline.align_files` shared by all pairs (method,
        scale, robust, inlier_threshold, invert, drop_invalid, allow_degenerate).
    progress : callable, optional
        ``progress(done, total, failed)``, called in this process at the start and after each record.
    rerun : str or os.PathLike, optional
        Also write one Rerun recording of the batch: a ``pair`` timeline with one step per manifest
        pair and the per-pair metrics plotted over it (:class:`rotorreg.batch.recording.BatchRecorder`),
        written while the pairs run from the drawings the workers prepare (the pairs kept by ``resume``
        are read again here).
    rerun_up, rerun_max_points
        The recording's up axis (default by file format) and points per layer and pair.

    Returns
    -------
    BatchSummary
        Counts, failed ids and notes.

    Raises
    ------
    FileError
        A bad manifest or an unusable results file (exit 1), before any pair runs.
    UsageError
        A results path that names an input, or contradicting arguments (exit 2), before any pair runs.
    RotorregError
        The Dask engine cannot reach its scheduler, or lost it (the records so far are kept: resume).
    BatchInterrupted
        Ctrl-C: the records finished so far are flushed; resume does the rest.
    """
    t0 = time.perf_counter()
    manifest, results = os.fspath(manifest), os.fspath(results)
    options = dict(options or {})
    runner = _engine(engine, jobs, scheduler, client)
    check_results_path(results, manifest)
    if rerun is not None:
        _check_recording_path(os.fspath(rerun), manifest, results)
    pairs = read_manifest(manifest)
    check_batch_paths(pairs, manifest, results, None if rerun is None else os.fspath(rerun))
    if not resume and not force and os.path.isfile(results) and os.path.getsize(results) > 0:
        raise UsageError(f"--output {results}: exists and is not empty; --resume continues it, --force replaces it")

    notes = []
    done, dropped = read_done(results) if resume else ({}, False)
    if dropped:
        notes.append("an incomplete last line of the results (an interrupted write) was dropped")
    order = {p["id"]: i for i, p in enumerate(pairs)}
    todo = [p for p in pairs if p["id"] not in done]
    skipped = [p for p in pairs if p["id"] in done]
    failed_before = [p["id"] for p in skipped if done[p["id"]] == "error"]
    if failed_before:
        notes.append(f"{len(failed_before)} of the failures are error records kept from an earlier run "
                     f"(--resume skips them; run without --resume to retry)")

    recorder = None
    if rerun is not None:
        from .recording import BatchRecorder, _records

        recorder = BatchRecorder(pairs, os.fspath(rerun), options=options, up=rerun_up, max_points=rerun_max_points,
                                 earlier=_records(results) if skipped else None)
    # the dask engine connects on entering: an unreachable scheduler fails before the results are touched
    try:
        with runner if todo else nullcontext():
            writer = ResultsWriter(results, truncate=not resume)
            tally = Tally(writer, len(todo), progress, recorder)
            try:
                if todo:
                    runner.run(todo, options, tally)
                    notes += runner.notes
            except KeyboardInterrupt as exc:
                writer.close()
                raise BatchInterrupted(tally.done, len(todo), results) from exc
            finally:
                writer.close()
        if recorder is not None:
            logged = recorder.finish()
            notes.append(f"recording of {logged} pairs in {os.fspath(rerun)}")
    except BaseException:
        if recorder is not None:
            recorder.discard()
        raise
    return BatchSummary(ok=tally.ok, failed=tally.failed + len(failed_before),
                        skipped=len(skipped) - len(failed_before), seconds=time.perf_counter() - t0,
                        results=results, failed_before=len(failed_before),
                        failed_ids=sorted(failed_before + tally.failed_ids, key=order.__getitem__), notes=notes)
