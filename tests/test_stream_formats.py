"""Streamed alignment (``align --stream``) of the other chunkable formats: binary PLY and NPY, against the
in-memory path, with correspondences and weights, bad input, and memory bounded (checked in a subprocess)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROTORREG = str(Path(sys.executable).with_name("rotorreg"))


def run(*args, ok=True):
    r = subprocess.run([ROTORREG, *map(str, args)], capture_output=True, text=True, timeout=300)
    if ok:
        assert r.returncode == 0, r.stderr
    return r


def rot(angle_deg, axis=(0.0, 0.0, 1.0)):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(angle_deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def cloud(n, seed=0, base=(512_000.0, 4_180_000.0, 120.0)):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 300, size=(n, 2))
    z = 8 * np.sin(xy[:, 0] / 37) * np.cos(xy[:, 1] / 23) + rng.uniform(0, 5, n)
    return np.column_stack([xy, z]) + base


def write_ply(path, xyz, *, fields="f8", order="<", extra=True, before=False, faces=False):
    """A binary PLY written here byte by byte: x y z of ``fields`` (interleaved with other properties when
    ``extra``), an element of fixed records before the vertices, triangles after them."""
    names = {"f8": "double", "f4": "float", "i4": "int"}
    props = [("x", fields), ("y", fields), ("z", fields)]
    if extra:
        props = [("x", fields), ("quality", "f4"), ("y", fields), ("z", fields), ("red", "u1")]
    dtype = np.dtype([(n, order + t) for n, t in props])
    v = np.zeros(len(xyz), dtype=dtype)
    for j, c in enumerate("xyz"):
        v[c] = xyz[:, j]
    if extra:
        v["quality"], v["red"] = 0.5, 7
    kinds = {"f4": "float", "f8": "double", "i4": "int", "u1": "uchar"}
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    head = ["ply", f"format {fmt} 1.0", "comment made by test_stream_formats"]
    body = b""
    if before:
        head += ["element camera 2", "property float view_px", "property float view_py"]
        body += np.zeros(2, dtype=np.dtype([("a", order + "f4"), ("b", order + "f4")])).tobytes()
    head += [f"element vertex {len(xyz)}"] + [f"property {kinds[t]} {n}" for n, t in props]
    tail = b""
    if faces:
        tri = np.arange(3 * (len(xyz) // 3)).reshape(-1, 3)
        head += [f"element face {len(tri)}", "property list uchar int vertex_indices"]
        rec = np.zeros(len(tri), dtype=np.dtype([("n", "u1"), ("i", order + "i4", (3,))]))
        rec["n"], rec["i"] = 3, tri
        tail = rec.tobytes()
    head.append("end_header")
    path.write_bytes(("\n".join(head) + "\n").encode() + body + v.tobytes() + tail)
    del names
    return path


def _pair(tmp_path, n, **kw):
    P = cloud(n)
    R, t = rot(7, (0.2, 0.3, 1.0)), np.array([3.0, -2.0, 0.5])
    Q = P @ R.T + t + np.random.default_rng(1).normal(0, 0.005, (n, 3))
    if kw.get("fields") == "f4":           # float32 far from the origin would lose the noise: nearer to it
        P, Q = P - [512_000.0, 4_180_000.0, 0], Q - [512_000.0, 4_180_000.0, 0]
    if kw.get("fields") == "i4":
        P, Q = np.round(P * 1000) / 1000 - [512_000.0, 4_180_000.0, 0], np.round(Q) - [512_000.0, 4_180_000.0, 0]
        P, Q = np.round(P), np.round(Q)
    return write_ply(tmp_path / "s.ply", P, **kw), write_ply(tmp_path / "t.ply", Q, **kw), P, Q


def _compare(a, b, offset=4.2e6):
    assert b.get("streamed") is True and "streamed" not in a
    Ma, Mb = np.array(a["matrix"]), np.array(b["matrix"])
    assert np.abs(Ma[:3, :3] - Mb[:3, :3]).max() < 1e-11
    assert np.abs(Ma[:3, 3] - Mb[:3, 3]).max() < 8 * np.spacing(offset)     # c_q − R c_p: rounded at the offset
    for k in ("rmse", "rmse_before", "max", "median"):
        assert b["metrics"][k] == pytest.approx(a["metrics"][k], rel=1e-6, abs=1e-9), k
    assert b["metrics"]["n"] == a["metrics"]["n"]


@pytest.mark.parametrize("kw", [{}, {"fields": "f4"}, {"order": ">"}, {"before": True, "faces": True},
                                {"fields": "f4", "extra": False}, {"fields": "i4", "order": ">"}])
def test_binary_ply_streamed_equals_in_memory(tmp_path, kw):
    s, t, P, Q = _pair(tmp_path, 20_011, **kw)
    a = json.loads(run("align", s, t, "--json", "--no-stream").stdout)
    b = json.loads(run("align", s, t, "--json", "--stream").stdout)
    _compare(a, b)
    assert b["source"]["format"] == "ply" and b["source"]["points"] == 20_011


def test_streamed_ply_and_npy_with_correspondences_and_weights(tmp_path):
    s, t, P, Q = _pair(tmp_path, 9000)
    np.save(tmp_path / "t.npy", Q[::-1].copy())
    rng = np.random.default_rng(2)
    idx = rng.choice(9000, 4000, replace=False)
    w = rng.uniform(0.1, 3, 4000)
    np.savetxt(tmp_path / "c.txt", np.column_stack([idx, 8999 - idx, w]), fmt=["%d", "%d", "%.17g"])
    a = json.loads(run("align", s, tmp_path / "t.npy", "-c", tmp_path / "c.txt", "--json", "--no-stream").stdout)
    b = json.loads(run("align", s, tmp_path / "t.npy", "-c", tmp_path / "c.txt", "--json", "--stream").stdout)
    _compare(a, b)
    assert b["metrics"]["n"] == 4000
    np.savetxt(tmp_path / "w.txt", rng.uniform(0, 1, 9000))
    a = json.loads(run("align", s, t, "-w", tmp_path / "w.txt", "--json", "--no-stream").stdout)
    b = json.loads(run("align", s, t, "-w", tmp_path / "w.txt", "--json", "--stream").stdout)
    _compare(a, b)


def test_ply_that_cannot_be_streamed_is_refused_or_read_in_memory(tmp_path):
    from rotorreg.io import save

    P = cloud(500)
    save(tmp_path / "a.ply", P, binary=False) if "binary" in save.__code__.co_varnames else None
    if not (tmp_path / "a.ply").exists():
        import plyfile

        v = np.zeros(500, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
        v["x"], v["y"], v["z"] = P.T
        plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], text=True).write(str(tmp_path / "a.ply"))
    assert b"format ascii" in (tmp_path / "a.ply").read_bytes()[:100]
    write_ply(tmp_path / "b.ply", P @ rot(3).T)
    r = run("align", "--stream", tmp_path / "a.ply", tmp_path / "b.ply", ok=False)
    assert r.returncode == 2 and "a.ply" in r.stderr and "ascii" in r.stderr and "Traceback" not in r.stderr
    d = json.loads(run("align", tmp_path / "a.ply", tmp_path / "b.ply", "--json").stdout)    # automatic: in memory
    assert "streamed" not in d and np.abs(np.array(d["rotation"]["matrix"]) - rot(3)).max() < 1e-9


def test_truncated_or_trailing_files_are_one_line_errors(tmp_path):
    s, t, P, Q = _pair(tmp_path, 1000)
    raw = s.read_bytes()
    (tmp_path / "short.ply").write_bytes(raw[:-10])
    r = run("align", "--stream", tmp_path / "short.ply", t, ok=False)
    assert r.returncode == 1 and "short.ply" in r.stderr and "truncated" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    np.save(tmp_path / "a.npy", P)
    np.save(tmp_path / "b.npy", Q)
    with open(tmp_path / "a.npy", "ab") as fh:
        fh.write(b"\0" * 24)
    r = run("align", "--stream", tmp_path / "a.npy", tmp_path / "b.npy", ok=False)
    assert r.returncode == 1 and "a.npy" in r.stderr and "trailing" in r.stderr


def _text_pair(tmp_path, n=40_000):
    """Text tables over several blocks: a header, comments, blank lines, CRLF, trailing commas, a PTS count."""
    P = cloud(n, seed=8)
    Q = P @ rot(4, (0.1, 0.2, 1.0)).T + [2.0, 1.0, -1.0] + np.random.default_rng(3).normal(0, 0.01, (n, 3))
    rows = [f"{x:.6f} {y:.6f} {z:.6f} 7 8" for x, y, z in P]
    rows[500] += "  # a comment"
    rows.insert(20_000, "")
    rows.insert(30_000, "# another comment")
    (tmp_path / "s.xyz").write_text("x y z r g\n" + "\n".join(rows) + "\n")
    (tmp_path / "t.csv").write_bytes(("".join(f"{x:.6f},{y:.6f},{z:.6f},\r\n" for x, y, z in Q)).encode())
    (tmp_path / "t.pts").write_text(f"{n}\n" + "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in Q))
    return tmp_path / "s.xyz", tmp_path / "t.csv", tmp_path / "t.pts"


def test_text_tables_streamed_equal_in_memory(tmp_path):
    s, t, pts = _text_pair(tmp_path)
    for target in (t, pts):
        a = json.loads(run("align", s, target, "--json", "--no-stream").stdout)
        b = json.loads(run("align", s, target, "--json", "--stream").stdout)
        _compare(a, b)
        assert b["metrics"]["n"] == 40_000 and b["source"]["points"] == 40_000


def test_text_errors_streamed_are_the_loaders_errors(tmp_path):
    s, t, pts = _text_pair(tmp_path)
    lines = s.read_text().splitlines(keepends=True)
    lines[35_000] = "1.0 2.0 x3\n"                           # in a later block: the row-by-row reader names it
    (tmp_path / "bad.xyz").write_text("".join(lines))
    (tmp_path / "bad.pts").write_text("39999\n" + pts.read_text().split("\n", 1)[1])
    lines = t.read_text().splitlines(keepends=True)
    lines[30_000] = "1.0,2.0,3.0,4.0\n"
    (tmp_path / "bad.csv").write_text("".join(lines))
    for bad, other in ((tmp_path / "bad.xyz", t), (tmp_path / "bad.pts", s), (tmp_path / "bad.csv", s)):
        a = run("align", "--no-stream", bad, other, ok=False)
        b = run("align", "--stream", bad, other, ok=False)
        assert a.returncode == b.returncode == 1, (a.stderr, b.stderr)
        assert len(b.stderr.strip().splitlines()) == 1 and bad.name in b.stderr, b.stderr
        if bad.suffix != ".pts":
            assert a.stderr == b.stderr
    tum = tmp_path / "traj.txt"
    tum.write_text("".join(f"{i} 1 2 3 0 0 0 1\n" for i in range(10)))
    r = run("align", "--stream", tum, tum, ok=False)
    assert r.returncode == 2 and "traj.txt" in r.stderr and "trajectory" in r.stderr


PUMP = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "pye57" / "pumpAVisualReferenceImage.e57"


@pytest.mark.parametrize("frame", ["world", "scan"])
def test_e57_streamed_equals_in_memory(tmp_path, frame):
    pytest.importorskip("pye57")
    if not PUMP.exists():
        pytest.skip(f"{PUMP} is absent")
    from rotorreg.io import e57 as re57
    from rotorreg.transform import Transform

    re57.write_moved(PUMP, tmp_path / "moved.e57", Transform(rot(20, (1, 1, 1)), [1.0, 2.0, 3.0]), frame=frame)
    args = ("align", PUMP, tmp_path / "moved.e57", "--json", "--e57-frame", frame)
    a = json.loads(run(*args, "--no-stream").stdout)
    b = json.loads(run(*args, "--stream").stdout)
    _compare(a, b, offset=100.0)
    if frame == "world":
        assert np.abs(np.array(b["rotation"]["matrix"]) - rot(20, (1, 1, 1))).max() < 1e-9
    with re57.E57Chunks(PUMP, frame=frame) as r:            # chunk by chunk: the loader's coordinates, bit for bit
        streamed = np.concatenate([rows for rows, _ in r.raw_chunks(10_007)])
    assert np.array_equal(streamed, re57.load_e57(PUMP, frame=frame)[0], equal_nan=True)


_PEAK_RUN = """
import sys
def peak():
    for line in open('/proc/self/status'):
        if line.startswith('VmHWM:'):
            return int(line.split()[1]) / 1024
import numpy, rotorreg.pipeline, rotorreg.stream, rotorreg.io, rotorreg.io.ply, rotorreg.recording
rotorreg.kernel.compiled()        # the library's own code and data are not the data's memory
if sys.argv[1].endswith('.e57'):
    import pye57
from rotorreg.pipeline import align_files
base = peak()
rep = align_files(sys.argv[1], sys.argv[2], stream=sys.argv[3] == 'stream')
print(rep.data['metrics']['n'], peak() - base, rep.data['rotation']['matrix'])
"""


@pytest.mark.parametrize("suffix", [".ply", ".npy", ".xyz", ".e57"])
def test_streaming_holds_neither_file(tmp_path, suffix):
    """3,000,000-point pairs (72 MB a file as float64; text: 1,000,000 rows): streamed, the peak grows by a
    fraction of one file; in memory, by more than both (measured in fresh processes, VmHWM)."""
    n = 1_000_000 if suffix == ".xyz" else 3_000_000
    P = cloud(n, seed=4)
    Q = P @ rot(5).T + [1.0, 2.0, 3.0]
    if suffix == ".e57":
        pytest.importorskip("pye57")
        from rotorreg.io import save

        save(tmp_path / "s.e57", P)
        save(tmp_path / "t.e57", Q)
    elif suffix == ".xyz":
        np.savetxt(tmp_path / "s.xyz", P, fmt="%.17g")
        np.savetxt(tmp_path / "t.xyz", Q, fmt="%.17g")
    elif suffix == ".ply":
        write_ply(tmp_path / "s.ply", P, extra=False)
        write_ply(tmp_path / "t.ply", Q, extra=False)
    else:
        np.save(tmp_path / "s.npy", P)
        np.save(tmp_path / "t.npy", Q)
    del P, Q
    file_mib = n * 24 / 2**20
    out = {}
    for mode in ("stream", "memory"):
        r = subprocess.run([sys.executable, "-c", _PEAK_RUN, str(tmp_path / f"s{suffix}"), str(tmp_path / f"t{suffix}"),
                            mode], capture_output=True, text=True, timeout=600,
                           env={"OPENBLAS_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
        assert r.returncode == 0, r.stderr
        n_out, grew, matrix = r.stdout.split(maxsplit=2)
        assert int(n_out) == n
        assert np.abs(np.array(json.loads(matrix)) - rot(5)).max() < 1e-9
        out[mode] = float(grew)
    assert out["memory"] > 2 * file_mib, f"the in-memory path grew by {out['memory']:.0f} MiB: the test proves nothing"
    # what streaming holds: the residuals for the median (8 bytes a pair up to 4M pairs) and a chunk per file
    # (text: a block of 8 MiB and what numpy's parser makes of it; E57: libE57's reader buffers, about 30 MiB)
    # plus 8 MiB of the process's own working memory, which varies between builds (53-58 MiB seen for .npy)
    held = {".xyz": 40, ".e57": file_mib}.get(suffix, 0.5 * file_mib)
    assert out["stream"] < held + 8 * n / 2**20 + 8, out
