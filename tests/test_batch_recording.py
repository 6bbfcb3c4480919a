"""``rotorreg batch --rerun``: the recording written while the batch runs (from the drawings the workers
prepare) is the recording made from the results file by reading every pair again, whatever the shifts,
the engine's order, ``--resume`` or how often the columns are flushed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from test_batch import make_pair, rotation
from test_recording import assert_verified, read_temporal

from rotorreg import io as rio
from rotorreg.batch import read_manifest
from rotorreg.batch.recording import record_batch
from rotorreg.errors import InputError
from rotorreg.recording import BatchRecording, prepare_batch_pair
from rotorreg.transform import Transform

EXE = str(Path(sys.executable).with_name("rotorreg"))


def run(*args, cwd=None):
    return subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=120)


def _mixed_manifest(folder, rng):
    """Pairs near the origin, then far from it (the recording shifts), then near it (shifted again: the
    workers' compact drawings do not fit, the files are read again), a mesh, and a pair whose file is missing."""
    rows = []
    for i in range(12):
        if 4 <= i < 9:
            # far out (the recording shifts), then near the origin but not at it: after the far pairs the
            # recording shifts again, where the workers' compact drawings (unshifted) do not fit
            c = np.array([352_000.0 + i, 5_648_300.0, 100.0]) if i < 8 else np.array([30.0, 0.0, 0.0])
            P = rng.standard_normal((60, 3)) * (30 if i < 8 else 1) + c
            Q = (P - c) @ rotation(rng).T + c + [1.0, -2.0, 0.5]     # about the centre
            rio.save(folder / f"g{i}_s.ply", P)
            rio.save(folder / f"g{i}_t.ply", Q)
            rows.append(f"id{i},g{i}_s.ply,g{i}_t.ply")
        else:
            s, t, _, _ = make_pair(folder, f"k{i}", rng, n=50, outliers=5 if i % 3 == 0 else 0)
            rows.append(f"id{i},{s},{t}")
    box = trimesh.creation.box()
    box.export(folder / "mesh_s.ply")
    moved = box.copy()
    moved.apply_transform(trimesh.transformations.rotation_matrix(0.4, [0, 1, 0]))
    moved.export(folder / "mesh_t.ply")
    rows.insert(2, "mesh,mesh_s.ply,mesh_t.ply")
    rows.insert(5, "missing,nope.ply,k0_t.ply")
    (folder / "m.csv").write_text("id,source,target\n" + "\n".join(rows) + "\n")
    return folder / "m.csv"


@pytest.mark.parametrize("robust", [None, "tls"])
def test_the_recording_written_while_the_batch_runs_is_the_one_from_the_results(tmp_path, robust):
    manifest = _mixed_manifest(tmp_path, np.random.default_rng(21))
    extra = ["--robust", robust] if robust else []
    proc = run("batch", manifest, "-o", tmp_path / "r.jsonl", "-j", "2", "--rerun", tmp_path / "live.rrd",
               "--rerun-max-points", "40", *extra)
    assert proc.returncode == 1, proc.stderr                      # the missing file
    assert "recording of 14 pairs" in proc.stdout
    assert_verified(tmp_path / "live.rrd")
    pairs = read_manifest(manifest)
    options = {"robust": robust} if robust else {}
    assert record_batch(pairs, tmp_path / "r.jsonl", tmp_path / "files.rrd", options=options, max_points=40) == 14
    live, files = read_temporal(tmp_path / "live.rrd"), read_temporal(tmp_path / "files.rrd")
    assert live == files
    assert len({str(v) for v in live["scene"]["Transform3D:translation"].values()}) >= 3   # shifted, and back
    assert "nope.ply: file not found" in live["summary"]["TextDocument:text"][5][0]
    assert len(live["scene/source"]["Mesh3D:vertex_positions"][2]) == 8


def test_the_records_are_the_same_with_and_without_a_recording(tmp_path):
    manifest = _mixed_manifest(tmp_path, np.random.default_rng(22))
    for name, extra in (("plain", []), ("rec", ["--rerun", tmp_path / "b.rrd"])):
        proc = run("batch", manifest, "-o", tmp_path / f"{name}.jsonl", "-j", "1", *extra)
        assert proc.returncode == 1, proc.stderr
    assert (tmp_path / "plain.jsonl").read_bytes() == (tmp_path / "rec.jsonl").read_bytes()


def test_a_resumed_batch_records_the_pairs_it_kept(tmp_path):
    manifest = _mixed_manifest(tmp_path, np.random.default_rng(23))
    results = tmp_path / "r.jsonl"
    proc = run("batch", manifest, "-o", results, "-j", "2", "--rerun", tmp_path / "full.rrd")
    assert proc.returncode == 1, proc.stderr
    lines = results.read_bytes().splitlines(keepends=True)
    results.write_bytes(b"".join(lines[:6]) + lines[6][:10])        # six records and a torn line
    proc = run("batch", manifest, "-o", results, "-j", "2", "--resume", "--rerun", tmp_path / "resumed.rrd")
    assert proc.returncode == 1, proc.stderr
    assert "recording of 14 pairs" in proc.stdout
    assert read_temporal(tmp_path / "resumed.rrd") == read_temporal(tmp_path / "full.rrd")


def test_how_often_the_columns_are_flushed_does_not_change_the_recording(tmp_path):
    rng = np.random.default_rng(24)
    pairs = []
    for i in range(7):
        s = rng.standard_normal((30, 3))
        t = Transform(rotation(rng), [0.1, 0.0, 0.0]).apply(s)
        inliers = None if i < 3 else rng.random(30) > 0.2           # outliers from step 3 on: a field new mid-way
        pairs.append((s, t, inliers))
    got = []
    for rows in (1, 2, 1000):
        path = tmp_path / f"f{rows}.rrd"
        with BatchRecording(path, flush_rows=rows, max_points=20) as rec:
            for step, (s, t, inliers) in enumerate(pairs):
                rec.log_pair(step, f"p{step}", s, t, Transform.from_matrix(np.eye(4)), inliers=inliers)
        got.append(read_temporal(path))
    assert got[0] == got[1] == got[2]
    assert got[0]["scene/aligned/outliers"]["Points3D:positions"][0] == []    # written empty before step 3


def test_a_compact_prepared_pair_is_logged_only_where_the_shift_is_zero(tmp_path):
    rng = np.random.default_rng(25)
    T = Transform.from_matrix(np.eye(4))
    near = rng.standard_normal((20, 3))
    far = near + [500_000.0, 4_000_000.0, 0.0]
    with BatchRecording(tmp_path / "c.rrd") as rec:
        first, exact, compact = (prepare_batch_pair(near, near, T, compact=c) for c in (True, False, True))
        assert rec.fits(first)
        rec.log_prepared(0, "near", first)
        assert not rec.fits(first)                                      # logged: once
        rec.log_pair(1, "far", far, far, T)
        assert rec.fits(exact) and not rec.fits(compact)
        with pytest.raises(InputError):
            rec.log_prepared(2, "near", compact)
        rec.log_prepared(2, "near", exact)
        with pytest.raises(InputError, match="max_points"):
            rec.log_prepared(3, "x", prepare_batch_pair(near, near, T, max_points=5))
    steps = read_temporal(tmp_path / "c.rrd")["scene/source"]["Points3D:positions"]
    assert sorted(steps) == [0, 1, 2] and len(steps[2]) == 20



def test_pairs_coming_out_of_order_are_logged_in_manifest_order(tmp_path, monkeypatch):
    """Records arrive in any order (a pair rerun alone after a worker died comes last); beyond MAX_HELD
    waiting drawings, a pair's drawing is dropped and its files read again: the same recording."""
    import rotorreg.batch.recording as batch_recording
    from rotorreg.batch.task import align_pair

    monkeypatch.setattr(batch_recording, "MAX_HELD", 2)
    manifest = _mixed_manifest(tmp_path, np.random.default_rng(27))
    pairs = read_manifest(manifest)
    recorder = batch_recording.BatchRecorder(pairs, str(tmp_path / "live.rrd"), max_points=30)
    out = [(pair["id"],) + align_pair(pair, {}, recorder.drawing) for pair in pairs]
    assert sum(not isinstance(p, (str, type(None))) for _, _, _, p in out) == 13    # prepared in the "workers"
    (tmp_path / "r.jsonl").write_bytes(b"".join(line for _, _, line, _ in out))
    for item in reversed(out):
        recorder.add(*item)
        assert recorder._held <= 2
    assert recorder.finish() == 14
    record_batch(pairs, tmp_path / "r.jsonl", tmp_path / "files.rrd", max_points=30)
    assert read_temporal(tmp_path / "live.rrd") == read_temporal(tmp_path / "files.rrd")
