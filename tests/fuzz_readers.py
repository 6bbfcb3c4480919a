"""Mutation fuzzing of every reader: valid seed files, mutated, must load or fail with a rotorreg error.

Every suffix of the format table, plus the transform, correspondence, weight and manifest readers, is
fed mutations of valid seed files (bytes flipped, inserted, deleted, truncated, numbers in the header
changed, lines duplicated). A reader may return a result or raise a :class:`rotorreg.RotorregError`;
anything else (another exception, a Python warning, running past the time budget of one input) fails.
Memory is bounded by the caller (``tests/test_fuzz.py`` runs this under ``RLIMIT_AS``).

Run by the test suite with a fixed seed and a short budget; for a longer run during development::

    .venv/bin/python tests/fuzz_readers.py --seconds 600 --seed 7
"""

from __future__ import annotations

import argparse
import os
import random
import re
import signal
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

_PER_INPUT_SECONDS = 10
#: Seeds not fuzzed yet, with the reason (each is a finding to fix, not a pass): mutated LAS/LAZ headers can keep
#: laspy busy past the time budget, and laszip's decoder crashed the process on a corrupt chunk (now lazrs only);
#: pye57 (libE57Format) has not been fuzzed.
_NOT_YET = (".las", ".laz", ".e57")


def _seeds(folder: Path) -> dict:
    """``{name: bytes}`` of valid files of every kind, written by rotorreg's own writers and the peers'."""
    import plyfile

    from rotorreg import io
    from rotorreg.transform import Transform

    rng = np.random.default_rng(0)
    P = rng.normal(size=(12, 3))
    faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8]])
    out = {}
    for suffix in io.SAVE_SUFFIXES:
        if suffix in _NOT_YET:
            continue
        for binary in (True, False):
            path = folder / f"seed_{'b' if binary else 'a'}{suffix}"
            try:
                io.save(path, P, None if suffix in (".xyz", ".pts", ".txt", ".csv", ".npy", ".pcd", ".xyzn",
                                                    ".xyzrgb") else faces, binary=binary)
            except Exception:   # noqa: BLE001 - a format without that variant
                continue
            out[path.name] = path.read_bytes()
    v = np.zeros(5, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1")])
    for text in (False, True):
        path = folder / f"peer_{int(text)}.ply"
        plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], text=text).write(str(path))
        out[path.name] = path.read_bytes()
    realdata = Path(__file__).resolve().parents[2] / "shared" / "realdata"
    for rel in ("pcl/bunny.pcd", "pcl/colored_cloud.pcd", "trimesh/ballA.off", "trimesh/points_agisoft.xyz",
                "trimesh/fuze.obj", "trimesh/teapot.stl"):
        p = realdata / rel
        if p.is_file() and p.stat().st_size < 2_000_000:
            out[f"real_{p.name}"] = p.read_bytes()
    T = Transform.from_matrix(np.array([[0.0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]]))
    T.save_json(folder / "t.json")
    T.save_txt(folder / "t.txt")
    out["transform.json"] = (folder / "t.json").read_bytes()
    out["transform.txt"] = (folder / "t.txt").read_bytes()
    out["pairs.corr"] = b"# source target weight\n0 1 1.0\n1 2 0.5\n2 0 2\n"
    out["weights.w"] = b"1\n2\n0.5\n" * 4
    out["manifest.csv"] = b"id,source,target\na,seed_b.ply,seed_b.ply\nb,x.ply,y.ply\n"
    out["manifest.jsonl"] = b'{"id": "a", "source": "seed_b.ply", "target": "seed_b.ply"}\n'
    return out


def _reader(name: str, folder: Path):
    """The function that reads a file of this seed's kind."""
    from rotorreg import io
    from rotorreg.batch.manifest import read_manifest
    from rotorreg.transform import Transform

    if name.startswith("transform"):
        return Transform.load
    if name.endswith(".corr"):
        return lambda p: io.load_correspondences(p, 12, 12)
    if name.endswith(".w"):
        return lambda p: io.load_weights(p, 12)
    if name.startswith("manifest"):
        return read_manifest
    return io.load


_NUMBER = re.compile(rb"-?\d+(\.\d+)?(e[-+]?\d+)?")


def _mutate(data: bytes, rnd: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rnd.choice((1, 1, 2, 3, 8))):
        kind = rnd.randrange(8)
        pos = rnd.randrange(len(b) + 1) if b else 0
        if kind == 0 and b:                                 # flip a byte
            b[min(pos, len(b) - 1)] = rnd.randrange(256)
        elif kind == 1:                                     # insert bytes
            b[pos:pos] = bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 9)))
        elif kind == 2 and b:                               # delete a run
            del b[pos:pos + rnd.randrange(1, 64)]
        elif kind == 3:                                     # truncate
            del b[pos:]
        elif kind == 4:                                     # change a number (counts in headers...)
            matches = list(_NUMBER.finditer(bytes(b[:4096])))
            if matches:
                m = rnd.choice(matches)
                new = rnd.choice([b"0", b"-1", b"1", b"3", b"99999999999", b"1e308", b"nan", b"-4", b"2147483648",
                                  str(rnd.randrange(-10, 10 ** rnd.randrange(1, 12))).encode()])
                b[m.start():m.end()] = new
        elif kind == 5 and b:                               # duplicate a line
            lines = bytes(b).split(b"\n")
            i = rnd.randrange(len(lines))
            lines.insert(i, lines[i])
            b = bytearray(b"\n".join(lines))
        elif kind == 6:                                     # append garbage
            b += bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 32)))
        elif kind == 7 and b:                               # swap two regions
            i, j = sorted(rnd.randrange(len(b)) for _ in range(2))
            b[i:j] = b[i:j][::-1]
    return bytes(b)


class _Timeout(BaseException):
    pass


def _alarm(signum, frame):
    raise _Timeout()


def fuzz(seconds: float, seed: int, folder: Path) -> list[str]:
    """Run mutations for ``seconds``; return the failures (a line each, with the input kept in ``folder``)."""
    from rotorreg import RotorregError

    rnd = random.Random(seed)
    seeds = _seeds(folder)
    names = sorted(seeds)
    failures = []
    signal.signal(signal.SIGALRM, _alarm)
    deadline = time.monotonic() + seconds
    count = 0
    while time.monotonic() < deadline and len(failures) < 5:
        name = names[count % len(names)]
        count += 1
        data = _mutate(seeds[name], rnd)
        path = folder / f"case{count}_{name}"
        path.write_bytes(data)
        read = _reader(name, folder)
        signal.alarm(_PER_INPUT_SECONDS)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                read(path)
        except RotorregError:
            pass
        except _Timeout:
            failures.append(f"{path}: no answer within {_PER_INPUT_SECONDS} s")
            continue
        except Exception as exc:  # noqa: BLE001 - what the fuzzer looks for
            tb = traceback.extract_tb(exc.__traceback__)[-1]
            failures.append(f"{path}: {type(exc).__name__}: {str(exc)[:160]} (at {tb.filename}:{tb.lineno})")
            continue
        finally:
            signal.alarm(0)
        path.unlink()
    print(f"fuzz: {count} inputs over {len(names)} seed files in {seconds:.0f} s, {len(failures)} failures")
    return failures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", help="folder for the inputs (default: a temporary folder)")
    args = parser.parse_args(argv)
    folder = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="rotorreg-fuzz-"))
    folder.mkdir(parents=True, exist_ok=True)
    os.chdir(folder)
    failures = fuzz(args.seconds, args.seed, folder)
    for line in failures:
        print(line)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
