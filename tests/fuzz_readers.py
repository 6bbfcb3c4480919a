"""Mutation fuzzing of every reader: valid seed files, mutated, must load or fail with a rotorreg error.

Every suffix of the format table (LAS, LAZ and E57 included), plus the transform, correspondence, weight
and manifest readers, is fed mutations of valid seed files (bytes flipped, inserted, deleted, truncated,
numbers in the header changed, lines duplicated; for LAS/LAZ the binary header and VLR fields set to
hostile values; for E57 the XML's numbers changed and the page checksums repaired after every mutation,
so that libE57Format's parser, not only its checksum test, sees the damage). A reader may return a result
or raise a :class:`rotorreg.RotorregError`; anything else fails: another exception, a Python warning, an
input that takes more than ``_PER_INPUT_SECONDS`` of CPU time (a loop) or six times that of wall-clock time
(a blocking read), a peak memory more than ``_MEMORY_GROWTH_MIB`` above the worker's before the input, and a
crash of the process (a signal from native code). The reads run in a worker process, restarted after a
crash or a hang and every ``_WORKER_INPUTS`` inputs. Memory is bounded by the caller too
(``tests/test_fuzz.py`` runs this under ``RLIMIT_AS``; the worker inherits the limit).

Run by the test suite with a fixed seed and a short budget; for a longer run during development (60 to 250
inputs a second on one core, by format and load; ``--only .e57`` or ``--only .las,.laz`` to fuzz a few
formats; the failing inputs stay in ``--keep DIR``)::

    .venv/bin/python tests/fuzz_readers.py --seconds 600 --seed 7
"""

from __future__ import annotations

import argparse
import os
import random
import re
import select
import struct
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

_PER_INPUT_SECONDS = 10
#: Seconds a new worker may take to import the readers' libraries (a loaded machine is slow to start one).
_START_SECONDS = 300
#: Peak memory reading a single input may add to the worker's resident memory (the seeds are a few KiB to
#: 2 MB; the largest arrays a reader may make from them are a few MB). A higher peak is a failure: a header
#: that makes a reader allocate for data the file does not hold.
_MEMORY_GROWTH_MIB = 512
#: Inputs one worker reads before a fresh one takes over (reading mutated E57 files grew a process by about
#: 0.3 MB a file, 1500 files measured; the source is not isolated).
_WORKER_INPUTS = 2000
_REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"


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
        for binary in (True, False):
            path = folder / f"seed_{'b' if binary else 'a'}{suffix}"
            try:
                io.save(path, P, None if suffix in (".xyz", ".pts", ".txt", ".csv", ".npy", ".pcd", ".xyzn",
                                                    ".xyzrgb", ".las", ".laz", ".e57") else faces, binary=binary)
            except Exception:   # noqa: BLE001 - a format without that variant
                continue
            data = path.read_bytes()
            if data not in out.values():
                out[path.name] = data
    v = np.zeros(5, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1")])
    for text in (False, True):
        path = folder / f"peer_{int(text)}.ply"
        plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], text=text).write(str(path))
        out[path.name] = path.read_bytes()
    for rel in ("pcl/bunny.pcd", "pcl/colored_cloud.pcd", "trimesh/ballA.off", "trimesh/points_agisoft.xyz",
                "trimesh/fuze.obj", "trimesh/teapot.stl", "laspy/simple.las", "laspy/simple.laz",
                "laspy/1_4_w_evlr.las", "laspy/1_4_w_evlr.laz", "laspy/extrabytes.las",
                "pye57/testWithNormals.e57", "pye57/translationWithoutRotation.e57"):
        p = _REALDATA / rel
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


def _reader(name: str):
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
    if name.endswith(".e57"):
        return lambda p: io.load(p, scan=0)
    return io.load


_NUMBER = re.compile(rb"-?\d+(\.\d+)?(e[-+]?\d+)?")
_HOSTILE = (b"0", b"-1", b"1", b"3", b"99999999999", b"1e308", b"nan", b"-4", b"2147483648")


def _mutate(data: bytes, rnd: random.Random, numbers_in: tuple = (0, 4096)) -> bytes:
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
            lo, hi = numbers_in
            matches = list(_NUMBER.finditer(bytes(b[lo:hi])))
            if matches:
                m = rnd.choice(matches)
                new = rnd.choice(_HOSTILE + (str(rnd.randrange(-10, 10 ** rnd.randrange(1, 12))).encode(),))
                b[lo + m.start():lo + m.end()] = new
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


# ------------------------------------------------------------------------------------------------
# LAS/LAZ: the binary header's fields (ASPRS LAS 1.4 R15, table 3) and the VLR/EVLR headers

_LAS_FIELDS = ((24, "B"), (25, "B"), (94, "H"), (96, "I"), (100, "I"), (104, "B"), (105, "H"), (107, "I"),
               (111, "I"), (131, "d"), (139, "d"), (155, "d"), (179, "d"), (187, "d"), (227, "Q"), (235, "Q"),
               (243, "I"), (247, "Q"), (255, "Q"))


def _las_fields(data: bytes) -> list:
    """``[(offset, struct code)]`` of the public header's fields and of every VLR's/EVLR's length and id."""
    fields = [f for f in _LAS_FIELDS if f[0] + struct.calcsize(f[1]) <= len(data)]
    if len(data) < 235:
        return fields
    header_size, _, count = struct.unpack_from("<HII", data, 94)
    pos = header_size
    for _ in range(min(count, 64)):
        if pos + 54 > len(data):
            break
        fields += [(pos + 18, "H"), (pos + 20, "H")]
        if data[pos + 2:pos + 16].rstrip(b"\0") == b"laszip encoded":       # compressor, chunk size, items
            fields += [(pos + 54, "H"), (pos + 54 + 2, "H"), (pos + 54 + 12, "I"), (pos + 54 + 32, "H")]
            fields += [(pos + 54 + 34 + 6 * k + j, "H") for k in range(4) for j in (0, 2)]
        pos += 54 + struct.unpack_from("<H", data, pos + 20)[0]
    if len(data) >= 247 and data[25] >= 4:
        evlr, n = struct.unpack_from("<QI", data, 235)
        for _ in range(min(n, 16)):
            if evlr + 60 > len(data):
                break
            fields += [(evlr + 18, "H"), (evlr + 20, "Q")]
            evlr += 60 + struct.unpack_from("<Q", data, evlr + 20)[0]
    return fields


def _mutate_las(data: bytes, rnd: random.Random) -> bytes:
    if rnd.random() < 0.3:
        return _mutate(data, rnd)
    b = bytearray(data)
    fields = _las_fields(data)
    for _ in range(rnd.choice((1, 1, 2, 3))):
        if not fields:
            break
        off, code = rnd.choice(fields)
        size = struct.calcsize(code)
        if code == "d":
            value = rnd.choice((0.0, -1.0, 1e-300, 1e300, float("nan"), float("inf"), 1e-9, 123456.0))
        else:
            old = struct.unpack_from("<" + code, b, off)[0]
            top = (1 << 8 * size) - 1
            value = rnd.choice((0, 1, top, top >> 1, old + 1, max(old - 1, 0), old * 2, old * 1000, len(b),
                                len(b) - off, rnd.randrange(top + 1), rnd.randrange(256))) & top
        struct.pack_into("<" + code, b, off, value)
    if rnd.random() < 0.3:
        b = bytearray(_mutate(bytes(b), rnd))
    return bytes(b)


# ------------------------------------------------------------------------------------------------
# E57: pages of 1020 bytes of data plus a CRC-32C (ASTM E2807 §7.3.2), the XML section at the end

def _crc32c_table():
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_CRC_TABLE = _crc32c_table()


def _crc32c(data: bytes) -> int:
    c = 0xFFFFFFFF
    t = _CRC_TABLE
    for x in data:
        c = t[(c ^ x) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def _e57_logical(data: bytes) -> bytes:
    """The data of an E57 file's pages without their checksums."""
    return b"".join(data[i:i + 1020] for i in range(0, len(data), 1024))


def _e57_physical(logical: bytes) -> bytes:
    """Pages of 1020 bytes (the last padded with zeros), each followed by its big-endian CRC-32C."""
    pad = (-len(logical)) % 1020
    logical += b"\0" * pad
    return b"".join(logical[i:i + 1020] + struct.pack(">I", _crc32c(logical[i:i + 1020]))
                    for i in range(0, len(logical), 1020))


def _mutate_e57(data: bytes, rnd: random.Random) -> bytes:
    """A mutation of an E57 file; most with valid page checksums, some without (the checksum test itself)."""
    if rnd.random() < 0.1:
        return _mutate(data, rnd)
    logical = bytearray(_e57_logical(data))
    if len(logical) < 48 or logical[:8] != b"ASTM-E57":
        return _mutate(data, rnd)
    _, _, phys_len, xml_phys, xml_len, _ = struct.unpack_from("<IIQQQQ", logical, 8)
    xml_at = xml_phys - 4 * (xml_phys // 1024)
    body, xml = logical[:xml_at], bytes(logical[xml_at:xml_at + xml_len])
    choice = rnd.random()
    if choice < 0.5:                          # the XML: its numbers (record counts, offsets, limits) and text
        xml = _mutate(xml, rnd, numbers_in=(0, len(xml)))
    elif choice < 0.8:                        # the binary sections (points, images), same length
        b = bytearray(body)
        for _ in range(rnd.choice((1, 2, 8))):
            if len(b) > 48:
                b[rnd.randrange(48, len(b))] = rnd.randrange(256)
        body = b
    else:                                     # the file header
        b = bytearray(body)
        off = rnd.choice((8, 12, 16, 24, 32, 40))
        value = rnd.choice((0, 1, 1024, 1 << 31, len(data), 2 ** 63))
        struct.pack_into("<Q" if off >= 16 else "<I", b, off, value & (2 ** 64 - 1 if off >= 16 else 2 ** 32 - 1))
        return _e57_physical(bytes(b) + xml)
    # keep the header's XML length and file length true to the mutated XML
    logical = bytearray(body) + xml
    physical_len = ((len(logical) + 1019) // 1020) * 1024
    struct.pack_into("<QQQ", logical, 16, physical_len, xml_phys, len(xml))
    return _e57_physical(bytes(logical))


def _mutator(name: str):
    if name.endswith((".las", ".laz")):
        return _mutate_las
    if name.endswith(".e57"):
        return _mutate_e57
    return _mutate


# ------------------------------------------------------------------------------------------------
# the worker: reads the files it is sent, one a line, and answers each with one line


def _memory_mib() -> tuple:
    """``(resident, peak resident)`` memory of the worker (``VmRSS``, ``VmHWM``), in MiB."""
    found = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS:", "VmHWM:")):
                found[line[:5]] = int(line.split()[1]) / 1024
    return found.get("VmRSS", 0.0), found.get("VmHWM", 0.0)


def _reset_peak() -> None:
    """Start a new peak: ``VmHWM`` set back to the current resident size (Linux 4.0+, ``clear_refs`` 5)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def _worker() -> int:
    from rotorreg import RotorregError

    warnings.simplefilter("error")
    out = sys.stdout
    for name in ("plyfile", "trimesh", "pypcd4", "laspy", "lazrs", "pye57"):    # before the clock runs
        try:
            __import__(name)
        except ImportError:
            pass
    out.write("ready\n")
    out.flush()
    for line in sys.stdin:
        name, path = line.rstrip("\n").split("\t")
        _reset_peak()
        base = _memory_mib()[0]
        try:
            _reader(name)(path)
            answer = "read"
        except RotorregError:
            answer = "refused"
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001 - what the fuzzer looks for (a Rust panic is a BaseException)
            tb = traceback.extract_tb(exc.__traceback__)[-1]
            text = " ".join(str(exc).split())[:160]
            answer = f"fail\t{type(exc).__name__}: {text} (at {tb.filename}:{tb.lineno})"
        peak = _memory_mib()[1]
        if peak > base + _MEMORY_GROWTH_MIB and answer in ("read", "refused"):
            answer = f"fail\tpeak memory {peak - base:.0f} MiB above the worker's before this input (allowed: " \
                     f"{_MEMORY_GROWTH_MIB})"
        out.write(answer + "\n")
        out.flush()
    return 0


class _Worker:
    """A worker process; restarted after a crash or a hang."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.proc = None

    def start(self):
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker"], cwd=self.folder, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1)
        ready, _, _ = select.select([self.proc.stdout], [], [], _START_SECONDS)
        if not ready or self.proc.stdout.readline() != "ready\n":
            self.stop()
            raise RuntimeError(f"the fuzz worker did not start within {_START_SECONDS} s")

    def _cpu(self) -> float:
        """CPU seconds the worker has used (``/proc/PID/stat`` utime + stime)."""
        try:
            with open(f"/proc/{self.proc.pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            return 0.0

    def _wait(self) -> bool:
        """Wait for an answer: False once the worker has spent ``_PER_INPUT_SECONDS`` of CPU on this input (a
        loop) or six times that of wall-clock time (a blocking read); CPU time, so a loaded machine is no hang."""
        t0, c0 = time.monotonic(), self._cpu()
        while True:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.5)
            if ready:
                return True
            if self._cpu() - c0 > _PER_INPUT_SECONDS or time.monotonic() - t0 > 6 * _PER_INPUT_SECONDS:
                return False

    def read(self, name: str, path: Path) -> tuple:
        """``(True, None)`` when the file was read, ``(False, None)`` when refused with a rotorreg error,
        else ``(False, what went wrong)``."""
        if self.proc is None:
            self.start()
        try:
            self.proc.stdin.write(f"{name}\t{path}\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            return False, self._died()
        if not self._wait():
            self.stop()
            return False, f"no answer within {_PER_INPUT_SECONDS} s of CPU time or {6 * _PER_INPUT_SECONDS} s"
        line = self.proc.stdout.readline()
        if not line:
            return False, self._died()
        if line in ("read\n", "refused\n"):
            return line == "read\n", None
        return False, line.rstrip("\n").split("\t", 1)[1]

    def _died(self) -> str:
        code = self.proc.wait()
        self.proc = None
        how = f"signal {-code}" if code < 0 else f"exit {code}"
        return f"the reading process crashed ({how})"

    def stop(self):
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.proc = None


def fuzz(seconds: float, seed: int, folder: Path, only: tuple = ()) -> list[str]:
    """Run mutations for ``seconds``; return the failures (a line each, with the input kept in ``folder``)."""
    rnd = random.Random(seed)
    seeds = _seeds(folder)
    names = sorted(n for n in seeds if not only or n.lower().endswith(only))
    failures, counts = [], {}
    worker = _Worker(folder)
    worker.start()
    deadline = time.monotonic() + seconds
    count = 0
    try:
        while time.monotonic() < deadline and len(failures) < 5:
            name = names[count % len(names)]
            count += 1
            suffix = Path(name).suffix
            data = _mutator(name)(seeds[name], rnd)
            path = folder / f"case{count}_{name}"
            path.write_bytes(data)
            if count % _WORKER_INPUTS == 0:
                worker.stop()           # a fresh worker: what the libraries leak does not pile up to the limit
            read, problem = worker.read(name, path)
            tally = counts.setdefault(suffix, [0, 0])
            tally[0] += 1
            tally[1] += read
            if problem is not None:
                failures.append(f"{path}: {problem}")
                continue
            path.unlink()
    finally:
        worker.stop()
    print(f"fuzz: {count} inputs over {len(names)} seed files in {seconds:.0f} s, {len(failures)} failures")
    tallies = ", ".join(f"{k} {n}/{r}" for k, (n, r) in sorted(counts.items()))
    print(f"per suffix (inputs/read without error): {tallies}")
    return failures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", help="folder for the inputs (default: a temporary folder)")
    parser.add_argument("--only", default="", help="comma-separated suffixes to fuzz (default: all), e.g. .las,.laz")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return _worker()
    folder = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="rotorreg-fuzz-"))
    folder.mkdir(parents=True, exist_ok=True)
    os.chdir(folder)
    only = tuple(s.strip().lower() for s in args.only.split(",") if s.strip())
    failures = fuzz(args.seconds, args.seed, folder, only)
    for line in failures:
        print(line)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
