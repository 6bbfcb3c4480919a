"""``rotorreg batch`` against a shell loop of ``rotorreg align``, measured side by side in one run.

Targets (issue): on 1,000 pairs of 10,000-point binary float64 PLY files, ``rotorreg batch -j 1`` at
least 5x faster than a shell loop calling ``rotorreg align`` once per pair, and ``-j 2`` at least
1.6x faster than ``-j 1`` on two cores. The shell loop is timed on a subset and extrapolated (its
cost per pair is one process start, which does not depend on the pair). Wall times of the real
executable; the batch runs are the best of three, interleaved (one with ``quick``). Nothing here asserts.
"""

from __future__ import annotations

import json
import os
import shlex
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


def _count(results):
    ok = failed = 0
    with open(results, encoding="utf-8") as fh:
        for line in fh:
            if json.loads(line)["status"] == "ok":
                ok += 1
            else:
                failed += 1
    return ok, failed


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

        times = {1: None, 2: None}
        checks = {}
        for _ in range(repeat):          # interleaved, so that a busy spell on the machine hits both
            for jobs in (1, 2):
                results = tmp / f"results-j{jobs}.jsonl"
                t, proc = _wall([exe, "batch", str(manifest), "-o", str(results), "-j", str(jobs)])
                times[jobs] = t if times[jobs] is None else min(times[jobs], t)
                checks[jobs] = (proc.returncode, _count(results), proc.stderr.strip())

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
    for jobs, (rc, (ok, failed), err) in checks.items():
        if rc != 0 or ok != count:
            echo(f"    warning: -j {jobs} exited {rc} with {ok} ok, {failed} failed records: {err[:200]}")
    echo("")
    return {"loop_per_pair": per_loop, "j1": t1, "j2": t2, "pairs": count}


if __name__ == "__main__":  # pragma: no cover
    bench_batch_files(print, quick="--quick" in sys.argv)
