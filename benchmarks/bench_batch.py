"""``rotorreg batch`` against a shell loop of ``rotorreg align``, and its engines, measured side by side in one run.

Targets (issue): on 1,000 pairs of 10,000-point binary float64 PLY files, ``rotorreg batch -j 1`` at
least 5x faster than a shell loop calling ``rotorreg align`` once per pair, ``-j 2`` at least 1.6x
faster than ``-j 1`` on two cores, and ``--scheduler`` on a local Dask cluster of two single-threaded
worker processes (``dask scheduler`` + 2 ``dask worker --nthreads 1`` on 127.0.0.1, started before the
clock) at most 1.5x the time of ``-j 2``. The shell loop is timed on a subset and extrapolated (its
cost per pair is one process start, which does not depend on the pair). Wall times of the real
executable; the batch runs are the best of three, interleaved (one with ``quick``). Nothing here asserts.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _rotation(rng):
    from rotorreg.transform import quaternion_to_matrix

    q = rng.standard_normal(4)
    return quaternion_to_matrix(q / np.linalg.norm(q))


def make_pairs(folder, count, n=10_000, seed=0):
    """Write ``count`` pairs ``a<i>.ply``/``b<i>.ply`` (binary float64 PLY, random rotation and translation,
    noise 1e-3) and ``manifest.csv`` to ``folder``; returns the manifest path."""
    from rotorreg import io

    rng = np.random.default_rng(seed)
    folder = Path(folder)
    rows = ["id,source,target"]
    for i in range(count):
        P = rng.standard_normal((n, 3)) * [2.0, 1.0, 0.5]
        Q = P @ _rotation(rng).T + rng.uniform(-5, 5, 3) + 1e-3 * rng.standard_normal((n, 3))
        io.save(folder / f"a{i}.ply", P)
        io.save(folder / f"b{i}.ply", Q)
        rows.append(f"p{i},a{i}.ply,b{i}.ply")
    manifest = folder / "manifest.csv"
    manifest.write_text("\n".join(rows) + "\n")
    return manifest


def _wall(args, **kw):
    t0 = time.perf_counter()
    proc = subprocess.run(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, **kw)
    return time.perf_counter() - t0, proc


def _wall_cpu(args, **kw):
    """``(wall seconds, CPU seconds of the process and every child it waited for, CompletedProcess)``."""
    import resource

    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t, proc = _wall(args, **kw)
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return t, (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime), proc


def _count(results):
    ok = failed = 0
    with open(results, encoding="utf-8") as fh:
        for line in fh:
            if json.loads(line)["status"] == "ok":
                ok += 1
            else:
                failed += 1
    return ok, failed


class _DaskCluster:
    """``dask scheduler`` and ``workers`` single-threaded ``dask worker`` processes on 127.0.0.1 (a context)."""

    def __init__(self, workers=2):
        self.workers = workers
        self.procs = []

    def __enter__(self):
        import distributed

        dask = str(Path(sys.executable).with_name("dask"))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.address = f"tcp://127.0.0.1:{port}"
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "start_new_session": True}
        try:
            self.procs.append(subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                                "--no-dashboard", "--dashboard-address", "127.0.0.1:0"], **quiet))
            for i in range(self.workers):
                self.procs.append(subprocess.Popen([dask, "worker", self.address, "--host", "127.0.0.1", "--nthreads",
                                                    "1", "--no-dashboard", "--name", f"bench{i}"], **quiet))
            with distributed.Client(self.address, timeout=30, set_as_default=False) as client:
                client.wait_for_workers(self.workers, timeout=60)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc):
        for proc in self.procs:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for proc in self.procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        return False


def _dask_available():
    try:
        import distributed  # noqa: F401
    except ImportError as exc:
        return f"distributed cannot be imported ({exc}): pip install -e '.[dask]'"
    return None


def bench_batch_files(echo, quick=False):
    """Print the times of a shell loop of ``rotorreg align``, ``rotorreg batch -j 1`` and ``-j 2`` and their ratios."""
    exe = str(Path(sys.executable).with_name("rotorreg"))
    count = 200 if quick else 1000
    subset = 20 if quick else 50
    repeat = 1 if quick else 3
    n = 10_000
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory(prefix="rotorreg-bench-batch-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        manifest = make_pairs(tmp, count, n=n)
        t_gen = time.perf_counter() - t0

        # the shell loop: one `rotorreg align --json` process per pair, on the first `subset` pairs
        (tmp / "loop").mkdir()
        loop_sh = tmp / "loop.sh"
        loop_sh.write_text(f"set -u\nfor i in $(seq 0 {subset - 1}); do\n"
                           f"  {shlex.quote(exe)} align a$i.ply b$i.ply --json > loop/p$i.json || echo failed p$i >&2\n"
                           f"done\n")
        t_loop, proc = _wall(["bash", str(loop_sh)], cwd=tmp)
        loop_errors = proc.stderr.strip()
        per_loop = t_loop / subset

        no_dask = _dask_available()
        runs = {1: ["-j", "1"], 2: ["-j", "2"]}
        times = {1: None, 2: None, "dask": None}
        checks = {}
        with (_DaskCluster(workers=2) if no_dask is None else _Nothing()) as cluster:
            if no_dask is None:
                runs["dask"] = ["--scheduler", cluster.address]
            for _ in range(repeat):          # interleaved, so that a busy spell on the machine hits all
                for label, args in runs.items():
                    results = tmp / f"results-{label}.jsonl"
                    t, proc = _wall([exe, "batch", str(manifest), "-o", str(results), *args])
                    times[label] = t if times[label] is None else min(times[label], t)
                    checks[label] = (proc.returncode, _count(results), proc.stderr.strip())

    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    echo(f"rotorreg batch: {count} pairs of {n}-point binary float64 PLY files ({cores} cores, load average "
         f"{load} at the end; generated in {t_gen:.1f} s; wall times, batch runs best of {repeat}, interleaved)")
    echo(f"  shell loop of rotorreg align  {subset} pairs in {t_loop:.2f} s = {per_loop * 1e3:.1f} ms/pair"
         f" -> {per_loop * count:.1f} s for {count} pairs (extrapolated from the {subset}-pair subset)")
    if loop_errors:
        echo(f"    (the loop reported errors: {loop_errors.splitlines()[0]})")
    t1, t2 = times[1], times[2]
    echo(f"  rotorreg batch -j 1           {t1:.2f} s = {t1 / count * 1e3:.2f} ms/pair   "
         f"speed-up over the shell loop = {per_loop * count / t1:.1f}x (target >= 5)")
    echo(f"  rotorreg batch -j 2           {t2:.2f} s = {t2 / count * 1e3:.2f} ms/pair   "
         f"speed-up over -j 1 = {t1 / t2:.2f}x (target >= 1.6 on two cores"
         + (f"; this machine has {cores}" if cores < 2 else "") + ")")
    td = times["dask"]
    if td is None:
        echo(f"  rotorreg batch --scheduler    not measured: {no_dask}")
    else:
        echo(f"  rotorreg batch --scheduler    {td:.2f} s = {td / count * 1e3:.2f} ms/pair   "
             f"time / -j 2 = {td / t2:.2f}x (target <= 1.5; a local Dask cluster of 2 single-threaded workers)")
    for label, (rc, (ok, failed), err) in checks.items():
        if rc != 0 or ok != count:
            echo(f"    warning: {' '.join(runs[label])} exited {rc} with {ok} ok, {failed} failed records: {err[:200]}")
    echo("")
    return {"loop_per_pair": per_loop, "j1": t1, "j2": t2, "dask": td, "pairs": count}


def bench_batch_recording(echo, quick=False):
    """Print the time ``rotorreg batch --rerun`` adds to a batch of small pairs, with each engine.

    Target (issue 8): on 1,000 pairs of 1,000-point binary PLY files, recording the batch (``--rerun
    b.rrd``) adds at most 20% to the time of the same batch without it, with ``-j 2`` and with
    ``--scheduler`` (a local Dask cluster of 2 single-threaded workers, started before the clock).
    Wall times of the real executable, best of three, interleaved (one with ``quick``), and CPU times (the
    batch process and the processes it waited for: with ``-j 2`` its workers; a Dask cluster's workers are
    not its children, so there it is the batch process alone), less noisy on a shared machine.
    """
    exe = str(Path(sys.executable).with_name("rotorreg"))
    count = 200 if quick else 1000
    repeat = 1 if quick else 3
    n = 1_000
    with tempfile.TemporaryDirectory(prefix="rotorreg-bench-batch-rerun-") as tmp:
        tmp = Path(tmp)
        manifest = make_pairs(tmp, count, n=n, seed=1)
        no_dask = _dask_available()
        engines = {"-j 2": ["-j", "2"]}
        times, cpus, checks = {}, {}, {}
        with (_DaskCluster(workers=2) if no_dask is None else _Nothing()) as cluster:
            if no_dask is None:
                engines["--scheduler"] = ["--scheduler", cluster.address]
            for _ in range(repeat):
                for label, args in engines.items():
                    for rec in (False, True):
                        results = tmp / f"results-{len(times)}.jsonl"
                        extra = ["--rerun", str(tmp / "b.rrd")] if rec else []
                        t, cpu, proc = _wall_cpu([exe, "batch", str(manifest), "-o", str(results), *args, *extra])
                        key = (label, rec)
                        times[key] = min(times.get(key, t), t)
                        cpus[key] = min(cpus.get(key, cpu), cpu)
                        checks[key] = (proc.returncode, _count(results), proc.stderr.strip())
                        results.unlink()
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    echo(f"rotorreg batch --rerun: {count} pairs of {n}-point binary float64 PLY files ({os.cpu_count()} cores, load "
         f"average {load} at the end; wall times, best of {repeat}, interleaved)")
    for label in engines:
        plain, rec = times[(label, False)], times[(label, True)]
        c0, c1 = cpus[(label, False)], cpus[(label, True)]
        whose = "batch process only" if label == "--scheduler" else "with the workers"
        echo(f"  {label:<12} without {plain:.2f} s, with --rerun {rec:.2f} s   recording adds "
             f"{(rec / plain - 1) * 100:.0f}% (target <= 20%); CPU {c0:.2f} s -> {c1:.2f} s "
             f"(+{(c1 / c0 - 1) * 100:.0f}%, {whose})")
    if no_dask is not None:
        echo(f"  --scheduler  not measured: {no_dask}")
    for key, (rc, (ok, failed), err) in checks.items():
        if rc != 0 or ok != count:
            echo(f"    warning: {key[0]}{' --rerun' if key[1] else ''} exited {rc} with {ok} ok, {failed} failed: "
                 f"{err[:200]}")
    echo("")
    return {f"{label}{' --rerun' if rec else ''}": t for (label, rec), t in times.items()}


class _Nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


if __name__ == "__main__":  # pragma: no cover
    if "--rerun" in sys.argv:
        bench_batch_recording(print, quick="--quick" in sys.argv)
    else:
        bench_batch_files(print, quick="--quick" in sys.argv)
