"""Seeded, time-bounded mutation fuzzing of every reader (tests/fuzz_readers.py), under a memory limit.

Every format, LAS/LAZ and E57 included. Fails on any exception other than rotorreg's own errors, on a
Python warning, on an input that takes more than 10 s (a hang), on a crash of the reading process (a
signal or abort from native code: laspy's lazrs, libE57Format), on an input whose reading raises the
peak memory by more than 512 MiB, or on memory beyond the limit (MemoryError). About 40 s here; a
longer run for development (see tests/fuzz_readers.py):
``.venv/bin/python tests/fuzz_readers.py --seconds 600 --seed N [--only .las,.laz,.e57]``.

Below it, the fuzzer's findings pinned as files built here and read by the real executable.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).with_name("fuzz_readers.py")
SECONDS = float(os.environ.get("ROTORREG_FUZZ_SECONDS", "40"))
MEMORY = 3 << 30            # address space: numpy, plyfile, trimesh and the inputs, with room, and no more


def _limit():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY, MEMORY))


@pytest.mark.skipif(not hasattr(resource, "RLIMIT_AS"), reason="needs RLIMIT_AS")
def test_every_reader_survives_mutated_files(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--seconds", str(SECONDS), "--seed", "20261215",
                           "--keep", str(tmp_path)], capture_output=True, text=True, timeout=SECONDS + 120,
                          preexec_fn=_limit)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "0 failures" in proc.stdout and "inputs over" in proc.stdout
    count = int(proc.stdout.split("fuzz: ")[1].split()[0])
    assert count > 1000, proc.stdout              # the run really exercised the readers


# --- what the fuzzer found, pinned: each a file built here, read by the real executable -----------------

EXE = str(Path(sys.executable).with_name("rotorreg"))


def _run(*args, cwd):
    return subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=60,
                          env=dict(os.environ, CI="1"), preexec_fn=_limit)


def _one_line_error(proc, path, needle):
    assert proc.returncode == 1, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rotorreg: error: "), proc.stderr
    assert str(path) in lines[0] and needle in lines[0], lines[0]
    assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr


def _las_header(data: bytes):
    import struct

    header_size, offset, n_vlrs = struct.unpack_from("<HII", data, 94)
    return header_size, offset, n_vlrs


def _patch(data: bytes, offset: int, code: str, value) -> bytes:
    import struct

    b = bytearray(data)
    struct.pack_into("<" + code, b, offset, value)
    return bytes(b)


# (name, suffix, patch(data) -> data, words of the message); offsets from the LAS 1.4 R15 header (table 3)
# and the LASzip VLR (chunk size at +12, item count at +32 of its data)
LAS_CASES = [
    ("vlr-count-2^31", ".las", lambda d: _patch(d, 100, "I", 2**31 - 1), "VLRs of at least 54 bytes"),
    ("evlr-count-huge", ".las", lambda d: _patch(_patch(d, 235, "Q", len(d)), 243, "I", 101807601), "EVLRs"),
    ("point-count-beyond-file", ".las", lambda d: _patch(d, 247, "Q", 2**40), "declares 1099511627776 point"),
    ("record-length-65535", ".las", lambda d: _patch(d, 105, "H", 65535), "point records of 65535 bytes"),
    ("record-length-short", ".las", lambda d: _patch(d, 105, "H", 12), "needs at least 30"),
    ("point-format-42", ".las", lambda d: _patch(d, 104, "B", 42), "unknown point format 42"),
    ("version-1.9", ".las", lambda d: _patch(d, 25, "B", 9), "unsupported LAS version 1.9"),
    ("scale-zero", ".las", lambda d: _patch(d, 131, "d", 0.0), "scales"),
    ("offset-beyond-file", ".las", lambda d: _patch(d, 96, "I", 10**9), "offset to the point data 1000000000"),
    ("laz-chunk-size-1.6e9", ".laz", lambda d: _patch(d, _las_header(d)[0] + 54 + 12, "I", 1609337231),
     "chunk size of 1609337231"),
    ("laz-no-items", ".laz", lambda d: _patch(d, _las_header(d)[0] + 54 + 32, "H", 0), "0 items"),
    ("laz-compressor-1", ".laz", lambda d: _patch(d, _las_header(d)[0] + 54, "H", 1), "LASzip compressor 1"),
    ("laz-layer-of-3.7GB", ".laz", lambda d: _patch(d, _las_header(d)[1] + 8 + 30 + 4, "I", 3779264512),
     "chunk 0 declares 50 points in layers of"),
]


@pytest.mark.parametrize("name, suffix, patch, words", LAS_CASES, ids=[c[0] for c in LAS_CASES])
def test_corrupt_las_headers_are_one_line_errors_not_hangs_or_aborts(tmp_path, name, suffix, patch, words):
    """Guards mutated LAS/LAZ headers that kept laspy reading VLRs for minutes, made it allocate for points
    the file does not hold, or made lazrs abort the process (a chunk buffer of 54 GB, a zero item size, a
    layer size of 3.7 GB at the start of a chunk, a LAS 1.4 item read with the pointwise compressor)."""
    import numpy as np

    from rotorreg import io

    P = np.random.default_rng(3).normal(size=(50, 3))
    good = tmp_path / f"good{suffix}"
    io.save(good, P)
    bad = tmp_path / f"bad{suffix}"
    bad.write_bytes(patch(good.read_bytes()))
    io.save(tmp_path / "t.ply", P)
    proc = _run("align", bad, "t.ply", "--json", cwd=tmp_path)
    _one_line_error(proc, bad, words)
    assert io.load(good).points.shape == (50, 3)            # the check refuses the patch, not the file


def _e57_with_xml(good: bytes, edit) -> bytes:
    """An E57 file whose XML section is ``edit(xml)``, its header and page checksums made true again."""
    import struct

    sys.path.insert(0, str(SCRIPT.parent))
    from fuzz_readers import _e57_logical, _e57_physical

    logical = bytearray(_e57_logical(good))
    _, _, _, xml_phys, xml_len, _ = struct.unpack_from("<IIQQQQ", logical, 8)
    at = xml_phys - 4 * (xml_phys // 1024)
    xml = edit(bytes(logical[at:at + xml_len]).decode()).encode()
    out = bytearray(logical[:at]) + xml
    struct.pack_into("<QQQ", out, 16, ((len(out) + 1019) // 1020) * 1024, xml_phys, len(xml))
    return _e57_physical(bytes(out))


def _pose(w, x, y, z):
    rot = "".join(f'<{c} type="Float">{v!r}</{c}>' for c, v in zip("wxyz", (w, x, y, z)))
    return f'<pose type="Structure"><rotation type="Structure">{rot}</rotation></pose>'


E57_CASES = [
    ("record-count-1e12", lambda x: x.replace('recordCount="12"', 'recordCount="1000000000000"'),
     "declares 1000000000000 points"),
    ("zero-quaternion", lambda x: x.replace("<points ", _pose(0.0, 0.0, 0.0, 0.0) + "<points ", 1),
     "not a finite, non-zero quaternion"),
]


@pytest.mark.parametrize("name, edit, words", E57_CASES, ids=[c[0] for c in E57_CASES])
def test_corrupt_e57_scans_are_one_line_errors(tmp_path, name, edit, words):
    """Guards a point count that libE57 allocates buffers for (10^12 records in a 3 KiB file) and a pose whose
    quaternion cannot be normalised (numpy's RuntimeWarning on stderr, NaN points)."""
    import numpy as np

    from rotorreg import io

    P = np.random.default_rng(3).normal(size=(12, 3))
    good = tmp_path / "good.e57"
    io.save(good, P)
    bad = tmp_path / f"{name}.e57"
    bad.write_bytes(_e57_with_xml(good.read_bytes(), edit))
    io.save(tmp_path / "t.ply", P)
    _one_line_error(_run("align", bad, "t.ply", "--json", cwd=tmp_path), bad, words)


def test_an_e57_pose_of_huge_finite_entries_is_normalised_without_overflow(tmp_path):
    """A quaternion (1e308, 1e308, 0, 0) is a 90° turn about x: its norm overflows float64 unless scaled."""
    import numpy as np

    from rotorreg import io

    P = np.random.default_rng(4).normal(size=(12, 3))
    good = tmp_path / "good.e57"
    io.save(good, P)
    bad = tmp_path / "huge.e57"
    bad.write_bytes(_e57_with_xml(good.read_bytes(),
                                  lambda x: x.replace("<points ", _pose(1e308, 1e308, 0.0, 0.0) + "<points ", 1)))
    proc = subprocess.run([sys.executable, "-W", "error", "-c", "import sys, numpy as np; from rotorreg import io; "
                           "np.save(sys.argv[2], io.load(sys.argv[1]).points)", str(bad), str(tmp_path / "w.npy")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    np.testing.assert_allclose(np.load(tmp_path / "w.npy"), P @ R.T, atol=1e-12)
