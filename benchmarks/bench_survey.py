"""Survey scans: streamed alignment and ``apply`` of large LAS/LAZ files against laspy's own I/O, side by side.

``python benchmarks/bench_survey.py [--points 20000000] [--dir DIR] [--keep]``

Makes a source LAZ by tiling the Autzen sample (``autzen_trim.laz`` of ../shared/realdata, else a
generated georeferenced cloud) to ``--points`` points, each tile shifted and its integers jittered,
and a target LAZ that is the source moved by a known rigid transform. Then, each timed once (the
files are large; the page cache is warm for both sides alike):

* ``align``: ``rotorreg align --stream SOURCE TARGET`` (wall time, peak RSS of the process) against
  the I/O floor: laspy decompressing both files once, chunk by chunk;
* ``apply``: ``rotorreg apply`` of the source LAZ against laspy reading it and writing it again
  (chunked, LAZ) — the floor of any LAZ-to-LAZ rewrite;
* LAS (uncompressed copies of both): ``rotorreg align --stream`` against one numpy memory-mapped
  pass over both files (the X/Y/Z integers scaled to float64 and summed).

Wall and CPU time are both printed (the machine may be shared: CPU time is the steadier comparison).

Targets (issue 11): align ≤ 1.3× the floor and ≤ 300 MiB peak RSS; apply ≤ 1.5× laspy's read +
write; LAS ≤ 2× the memory-mapped pass. Nothing here asserts; the ratios are printed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
AUTZEN = ROOT.parent / "shared" / "realdata" / "laspy" / "autzen_trim.laz"
ROTORREG = str(Path(sys.executable).with_name("rotorreg"))
CHUNK = 1 << 20


def _tile_source(path: Path, n: int, rng) -> None:
    """A LAZ of ``n`` points: the Autzen tile repeated, shifted per copy, its integers jittered."""
    import laspy

    if AUTZEN.exists():
        base = laspy.read(AUTZEN)
        header = laspy.LasHeader(point_format=base.header.point_format, version=base.header.version)
        header.scales, header.offsets = base.header.scales, base.header.offsets
        header.vlrs = base.header.vlrs
        tile = base.points.array
    else:  # a generated georeferenced terrain, 100,000 points
        header = laspy.LasHeader(point_format=3, version="1.2")
        header.scales, header.offsets = np.array([0.01, 0.01, 0.01]), np.array([600000.0, 4100000.0, 0.0])
        rec = laspy.ScaleAwarePointRecord.zeros(100_000, header=header)
        xy = rng.uniform(0, 1000, size=(100_000, 2))
        rec.x, rec.y = xy[:, 0] + 600000, xy[:, 1] + 4100000
        rec.z = 50 + 10 * np.sin(xy[:, 0] / 50) + rng.normal(0, 0.1, 100_000)
        rec.intensity = rng.integers(0, 4000, 100_000)
        tile = rec.array
    span = tile["X"].max() - tile["X"].min() + 100
    side = math.ceil(math.sqrt(math.ceil(n / len(tile))))
    with laspy.open(path, mode="w", header=header, do_compress=True) as w:
        done = k = 0
        while done < n:
            m = min(len(tile), n - done)
            arr = tile[:m].copy()
            arr["X"] += int((k % side) * span) + rng.integers(-3, 4, m).astype(np.int32)
            arr["Y"] += int((k // side) * span) + rng.integers(-3, 4, m).astype(np.int32)
            arr["Z"] += rng.integers(-3, 4, m).astype(np.int32)
            w.write_points(laspy.PackedPointRecord(arr, header.point_format))
            done += m
            k += 1


def _to_las(src: Path, dst: Path) -> None:
    import laspy

    with laspy.open(src) as r, laspy.open(dst, mode="w", header=r.header, do_compress=False) as w:
        for chunk in r.chunk_iterator(CHUNK):
            w.write_points(chunk)


def _laspy_read(path: Path) -> None:
    import laspy

    with laspy.open(path) as r:
        for _ in r.chunk_iterator(CHUNK):
            pass


def _laspy_read_write(src: Path, dst: Path) -> None:
    import laspy

    with laspy.open(src) as r, laspy.open(dst, mode="w", header=r.header, do_compress=dst.suffix == ".laz") as w:
        for chunk in r.chunk_iterator(CHUNK):
            w.write_points(chunk)


def _memmap_pass(path: Path) -> float:
    import laspy

    with laspy.open(path) as r:
        h = r.header
    mm = np.memmap(path, dtype=h.point_format.dtype(), mode="r", offset=h.offset_to_point_data, shape=(h.point_count,))
    total = 0.0
    for s in range(0, len(mm), CHUNK):
        part = mm[s:s + CHUNK]
        for j, c in enumerate("XYZ"):
            total += float((part[c] * h.scales[j] + h.offsets[j]).sum())
    return total


def _timed(fn) -> tuple[float, float]:
    """Wall and CPU seconds of ``fn()`` in this process."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def _plus(a, b):
    return a[0] + b[0], a[1] + b[1]


# The children are started by a small runner process, itself started first: a child forked straight
# from this (large) process would report this process's resident pages as its own peak RSS.
_RUNNER = r"""
import json, os, subprocess, sys, time
for line in sys.stdin:
    args = json.loads(line)
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = proc.stderr.read().decode()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    print(json.dumps({"wall": wall, "cpu": usage.ru_utime + usage.ru_stime, "rss": usage.ru_maxrss / 1024,
                      "rc": os.waitstatus_to_exitcode(status), "err": err}), flush=True)
"""
_runner = None


def _run(args) -> tuple[tuple[float, float], float]:
    """``((wall, CPU) seconds, peak RSS in MiB)`` of a child process."""
    global _runner
    if _runner is None:
        _runner = subprocess.Popen([sys.executable, "-c", _RUNNER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                   text=True)
    _runner.stdin.write(json.dumps([str(a) for a in args]) + "\n")
    _runner.stdin.flush()
    out = json.loads(_runner.stdout.readline())
    if out["rc"]:
        raise SystemExit(f"{' '.join(map(str, args))} failed ({out['rc']}): {out['err']}")
    return (out["wall"], out["cpu"]), out["rss"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=20_000_000)
    ap.add_argument("--dir", type=Path, default=None, help="where to write the files (default: a temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the generated files")
    a = ap.parse_args(argv)
    import laspy

    from rotorreg.io import las
    from rotorreg.transform import Transform

    _run([sys.executable, "-c", "pass"])       # start the runner while this process is small
    # an installed package has its bytecode compiled; an editable checkout under PYTHONDONTWRITEBYTECODE has not
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(ROOT / "rotorreg"), str(ROOT / "cli")],
                   check=True, stdout=subprocess.DEVNULL)
    folder = a.dir or Path(tempfile.mkdtemp(prefix="rotorreg-survey-bench-"))
    folder.mkdir(parents=True, exist_ok=True)
    src, tgt = folder / "source.laz", folder / "target.laz"
    rng = np.random.default_rng(0)
    angle = math.radians(3.0)
    T = Transform([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]],
                  [12.5, -7.25, 1.5])
    t0 = time.perf_counter()
    if not (src.exists() and tgt.exists()):
        _tile_source(src, a.points, rng)
        las.write_moved(src, tgt, T)
    with laspy.open(src) as r:
        n = r.header.point_count
    print(f"{n:,} points per file ({src.stat().st_size / 2**20:.0f} MiB LAZ; made in "
          f"{time.perf_counter() - t0:.0f} s) in {folder}; laspy {laspy.__version__}, "
          f"LAZ backend {laspy.LazBackend.detect_available()[0].name}")
    tjson = folder / "T.json"
    tjson.write_text(json.dumps({"matrix": T.matrix.tolist()}))
    rows = []

    floor = _plus(_timed(lambda: _laspy_read(src)), _timed(lambda: _laspy_read(tgt)))
    wall, rss = _run([ROTORREG, "align", "--stream", str(src), str(tgt), "-o", str(folder / "out.json")])
    rows.append(("align LAZ (streamed)", wall, "laspy decompresses both", floor, 1.3, rss))
    out = json.loads((folder / "out.json").read_text())
    err = np.abs(np.array(out["matrix"]) - T.matrix).max()

    peer = _timed(lambda: _laspy_read_write(src, folder / "copy.laz"))
    wall, rss = _run([ROTORREG, "apply", str(tjson), str(src), str(folder / "moved.laz")])
    rows.append(("apply LAZ -> LAZ", wall, "laspy reads + writes it", peer, 1.5, rss))

    slas, tlas = folder / "source.las", folder / "target.las"
    if not (slas.exists() and tlas.exists()):
        _to_las(src, slas)
        _to_las(tgt, tlas)
    mm = _timed(lambda: (_memmap_pass(slas), _memmap_pass(tlas)))
    wall, rss = _run([ROTORREG, "align", "--stream", str(slas), str(tlas), "-o", str(folder / "out_las.json")])
    rows.append(("align LAS (streamed)", wall, "numpy memmap pass, both", mm, 2.0, rss))

    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"\nwall / CPU seconds (CPU: user + system, the child's from wait4, the peer's in this process); "
          f"load average {load} on {os.cpu_count()} cores")
    print(f"{'case':24s} {'rotorreg':>16s} {'peer':>26s} {'peer time':>16s} {'ratio wall/CPU':>15s} {'target':>7s} "
          f"{'peak RSS':>10s}")
    for name, mine, peer_name, theirs, target, mem in rows:
        print(f"{name:24s} {mine[0]:7.2f}/{mine[1]:6.2f}s {peer_name:>26s} {theirs[0]:7.2f}/{theirs[1]:6.2f}s "
              f"{mine[0] / theirs[0]:7.3f}/{mine[1] / theirs[1]:5.3f} {'≤' + str(target):>7s} {mem:7.0f} MiB")
    print(f"\nrecovered transform: max |M - M_true| = {err:.3g} (target jittered by ±3 integer steps per axis "
          "in the source only; the target is the moved source)")
    if not a.keep and a.dir is None:
        shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
