"""Tests of ``rotorreg batch``: the real executable on real files.

Manifests (CSV and JSON Lines, relative paths, ids), per-pair outputs, error records that never stop
the other pairs, manifest errors before any pair runs, results that survive ``kill -9`` and
``--resume``, and the same records with ``-j 2`` as with ``-j 1``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rotorreg import io as rio

EXE = Path(sys.executable).with_name("rotorreg")


# --------------------------------------------------------------------------------------------
# helpers


def rotation(rng):
    from scipy.spatial.transform import Rotation

    return Rotation.random(random_state=rng).as_matrix()


def make_pair(folder, name, rng, n=40, noise=1e-4, outliers=0):
    """Write ``<name>_s.ply`` and ``<name>_t.ply``; return (source name, target name, R, t)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    P = rng.standard_normal((n, 3)) * [2.0, 1.0, 0.5]
    R, t = rotation(rng), rng.uniform(-3, 3, 3)
    Q = P @ R.T + t + noise * rng.standard_normal((n, 3))
    if outliers:
        Q[:outliers] = rng.uniform(-20, 20, (outliers, 3))
    rio.save(folder / f"{name}_s.ply", P)
    rio.save(folder / f"{name}_t.ply", Q)
    return f"{name}_s.ply", f"{name}_t.ply", R, t


def run(*args, cwd=None, env=None, timeout=120):
    return subprocess.run([str(EXE), *map(str, args)], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def read_results(path):
    raw = Path(path).read_bytes()
    assert raw == b"" or raw.endswith(b"\n"), "the last line is incomplete"
    return [json.loads(line) for line in raw.decode().splitlines()]


def by_id(records):
    out = {}
    for rec in records:
        assert rec["id"] not in out, f"id {rec['id']} appears twice"
        out[rec["id"]] = rec
    return out


def write_csv(path, header, rows):
    Path(path).write_text(",".join(header) + "\n" + "".join(",".join(r) + "\n" for r in rows))


def write_jsonl(path, objects, blank_lines=()):
    lines = []
    for i, obj in enumerate(objects):
        if i in blank_lines:
            lines.append("")
        lines.append(json.dumps(obj))
    Path(path).write_text("\n".join(lines) + "\n")


def one_error_line(proc):
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("rotorreg: error: "), proc.stderr
    return lines[0]


# --------------------------------------------------------------------------------------------
# manifests, outputs, records


def test_csv_manifest_relative_paths_and_per_pair_outputs(tmp_path):
    rng = np.random.default_rng(1)
    data = tmp_path / "data"
    truth = {}
    rows = []
    for i in range(3):
        s, t, R, tr = make_pair(data / "scans", f"p{i}", rng)
        truth[f"pair-{i}"] = (R, tr)
        # columns in an unusual order, paths relative to the manifest's folder
        rows.append([f"scans/{t}", f"out/p{i}.json", f"pair-{i}", f"scans/{s}", f"out/p{i}.txt", f"out/p{i}_al.ply"])
    (data / "out").mkdir()
    write_csv(data / "manifest.csv", ["target", "output", "id", "source", "matrix_out", "aligned"], rows)
    results = tmp_path / "results.jsonl"

    proc = run("batch", "data/manifest.csv", "-o", "results.jsonl", "-j", "1", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("batch: 3 ok, 0 failed, 0 skipped in "), proc.stdout
    assert "results.jsonl" in proc.stdout
    recs = by_id(read_results(results))
    assert set(recs) == set(truth)
    for pid, rec in recs.items():
        assert rec["status"] == "ok" and rec["warnings"] == []
        R, tr = truth[pid]
        M = np.array(rec["matrix"])
        np.testing.assert_allclose(M[:3, :3], R, atol=1e-3)
        np.testing.assert_allclose(M[:3, 3], tr, atol=1e-3)
        i = pid.split("-")[1]
        # per-pair outputs land beside the manifest
        written = json.loads((data / "out" / f"p{i}.json").read_text())
        assert written == {k: v for k, v in rec.items() if k not in ("id", "status", "warnings")}
        assert len((data / "out" / f"p{i}.txt").read_text().splitlines()) == 4
        aligned = rio.load(data / "out" / f"p{i}_al.ply").points
        target = rio.load(data / "scans" / f"p{i}_t.ply").points
        np.testing.assert_allclose(aligned, target, atol=1e-3)

    # the record is exactly what `rotorreg align --json` prints for the same pair (records name files by
    # absolute path, whatever the working directory)
    single = run("align", data / "scans" / "p0_s.ply", data / "scans" / "p0_t.ply", "--json", cwd=tmp_path)
    assert single.returncode == 0, single.stderr
    expected = json.loads(single.stdout)
    rec = recs["pair-0"]
    assert rec["source"]["path"] == str(data / "scans" / "p0_s.ply")   # the manifest was given relative
    assert {k: v for k, v in rec.items() if k not in ("id", "status", "warnings")} == expected


def test_jsonl_manifest_sniffed_default_ids_are_line_numbers(tmp_path):
    rng = np.random.default_rng(2)
    objs = []
    for i in range(3):
        s, t, _, _ = make_pair(tmp_path / "d", f"q{i}", rng)
        objs.append({"source": f"d/{s}", "target": f"d/{t}"})
    manifest = tmp_path / "pairs.list"           # no telling suffix: sniffed from the first '{'
    write_jsonl(manifest, objs, blank_lines=(1,))  # a blank line before the second object
    proc = run("batch", manifest, "-o", tmp_path / "r.jsonl", "-j", "1")
    assert proc.returncode == 0, proc.stderr
    recs = by_id(read_results(tmp_path / "r.jsonl"))
    assert set(recs) == {"1", "3", "4"}
    assert recs["3"]["source"]["path"] == str(tmp_path / "d" / "q1_s.ply")

    # .jsonl suffix, explicit (integer and string) ids, null optional fields
    objs[0]["id"], objs[1]["id"], objs[2]["id"] = 7, "b", "c"
    objs[2]["weights"] = None
    write_jsonl(tmp_path / "m.jsonl", objs)
    proc = run("batch", tmp_path / "m.jsonl", "-o", tmp_path / "r2.jsonl", "-j", "1")
    assert proc.returncode == 0, proc.stderr
    assert set(by_id(read_results(tmp_path / "r2.jsonl"))) == {"7", "b", "c"}


def test_bad_pairs_become_error_records_and_the_others_run(tmp_path):
    rng = np.random.default_rng(3)
    rows = []
    s, t, _, _ = make_pair(tmp_path, "good1", rng)
    rows.append(["good1", s, t, ""])
    rows.append(["missing", s, "nothere.ply", ""])
    s2, _, _, _ = make_pair(tmp_path, "short", rng, n=41)
    rows.append(["counts", s2, t, ""])                       # 41 vs 40 points, no correspondences
    (tmp_path / "garbage.ply").write_bytes(b"this is not a ply file\n")
    rows.append(["corrupt", s, "garbage.ply", ""])
    line = np.zeros((20, 3))
    line[:, 0] = np.arange(20)
    rio.save(tmp_path / "line_s.ply", line)
    rio.save(tmp_path / "line_t.ply", line + 1)
    rows.append(["collinear", "line_s.ply", "line_t.ply", ""])  # rotation not determined: exit code 3
    rows.append(["usage", s, t, "inl.txt"])                  # --inliers-out without --robust: exit code 2
    s3, t3, _, _ = make_pair(tmp_path, "good2", rng)
    rows.append(["good2", s3, t3, ""])
    write_csv(tmp_path / "m.csv", ["id", "source", "target", "inliers_out"], rows)

    proc = run("batch", tmp_path / "m.csv", "-o", tmp_path / "r.jsonl", "-j", "2")
    assert proc.returncode == 1, (proc.stdout, proc.stderr)
    assert proc.stdout.startswith("batch: 2 ok, 5 failed, 0 skipped"), proc.stdout
    recs = by_id(read_results(tmp_path / "r.jsonl"))
    assert len(recs) == 7
    assert recs["good1"]["status"] == recs["good2"]["status"] == "ok"
    expected_codes = {"missing": 1, "counts": 1, "corrupt": 1, "collinear": 3, "usage": 2}
    for pid, code in expected_codes.items():
        rec = recs[pid]
        assert set(rec) == {"id", "status", "error", "exit_code", "source", "target"}, rec
        assert rec["status"] == "error" and rec["exit_code"] == code, rec
        assert "\n" not in rec["error"] and rec["error"]
    assert "nothere.ply" in recs["missing"]["error"]
    assert "41" in recs["counts"]["error"] and "40" in recs["counts"]["error"]
    assert recs["missing"]["target"] == str(tmp_path / "nothere.ply")
    assert not (tmp_path / "inl.txt").exists()


def test_robust_tls_passes_through(tmp_path):
    rng = np.random.default_rng(4)
    s, t, R, _ = make_pair(tmp_path, "o", rng, n=200, outliers=30)
    write_csv(tmp_path / "m.csv", ["source", "target", "inliers_out"], [[s, t, "inliers.txt"]])
    proc = run("batch", tmp_path / "m.csv", "-o", tmp_path / "r.jsonl", "--robust", "tls", "-j", "1")
    assert proc.returncode == 0, proc.stderr
    (rec,) = read_results(tmp_path / "r.jsonl")
    assert rec["robust"]["kernel"] == "tls"
    assert rec["robust"]["inliers"] <= 200 - 25
    np.testing.assert_allclose(np.array(rec["matrix"])[:3, :3], R, atol=1e-3)
    lines = (tmp_path / "inliers.txt").read_text().splitlines()
    assert lines[0] == "source_index target_index inlier" and len(lines) == 201

    # shared options (here --scale, --invert) reach every pair too
    proc = run("batch", tmp_path / "m.csv", "-o", tmp_path / "r2.jsonl", "--robust", "tls", "--invert", "-j", "1")
    assert proc.returncode == 0, proc.stderr
    (rec,) = read_results(tmp_path / "r2.jsonl")
    assert rec["direction"].startswith("T_source_target")


# --------------------------------------------------------------------------------------------
# manifest errors: exit 1 before any pair runs, naming the manifest and the line


@pytest.mark.parametrize("name, content, line, fragments", [
    ("m.csv", "id,source\n1,a.ply\n", 1, ["target"]),
    ("m.csv", "source,target,sorce\na.ply,b.ply,x\n", 1, ["'sorce'", "did you mean 'source'"]),
    ("m.csv", "source,target\na.ply,b.ply\nc.ply\n", 3, ["1 value,", "2 columns"]),
    ("m.csv", "source,target\na.ply,b.ply\n,b.ply\n", 3, ["empty 'source'"]),
    ("m.jsonl", '{"source": "a.ply", "target": "b.ply"}\n\n{"source": "a.ply", "target": \n', 3, ["not valid JSON"]),
    ("m.jsonl", '{"source": "a.ply", "target": "b.ply", "weight": "w.txt"}\n', 1, ["'weight'", "'weights'"]),
    ("m.jsonl", '["a.ply", "b.ply"]\n', 1, ["JSON object"]),
    ("m.jsonl", '{"id": "x", "source": "a.ply", "target": "b.ply"}\n{"source": "c.ply", "target": "d.ply"}\n'
                '{"id": "x", "source": "e.ply", "target": "f.ply"}\n', 3, ["duplicate id 'x'", "line 1"]),
    ("m.csv", "id,source,target\n3,a.ply,b.ply\n,c.ply,d.ply\n", 3, ["duplicate id '3'", "line number"]),
    ("m.csv", "source,target,output\na.ply,b.ply,o.json\nc.ply,d.ply,o.json\n", 3, ["o.json", "line 2"]),
])
def test_manifest_errors_exit_1_naming_the_line(tmp_path, name, content, line, fragments):
    manifest = tmp_path / name
    manifest.write_text(content)
    results = tmp_path / "r.jsonl"
    proc = run("batch", manifest, "-o", results)
    assert proc.returncode == 1, (proc.stdout, proc.stderr)
    msg = one_error_line(proc)
    assert str(manifest) in msg and f"line {line}:" in msg, msg
    for fragment in fragments:
        assert fragment in msg, msg
    assert proc.stdout == ""
    assert not results.exists()


@pytest.mark.parametrize("content", ["", "\n\n", "source,target\n", "source,target\n\n"])
def test_empty_manifest_is_an_error(tmp_path, content):
    manifest = tmp_path / "m.csv"
    manifest.write_text(content)
    proc = run("batch", manifest, "-o", tmp_path / "r.jsonl")
    assert proc.returncode == 1
    msg = one_error_line(proc)
    assert str(manifest) in msg and "empty manifest" in msg, msg


def test_missing_manifest_is_an_error(tmp_path):
    proc = run("batch", tmp_path / "nope.csv", "-o", tmp_path / "r.jsonl")
    assert proc.returncode == 1
    msg = one_error_line(proc)
    assert str(tmp_path / "nope.csv") in msg, msg


def test_results_path_naming_an_input_is_a_usage_error(tmp_path):
    rng = np.random.default_rng(5)
    s, t, _, _ = make_pair(tmp_path, "a", rng)
    write_csv(tmp_path / "m.csv", ["source", "target"], [[s, t]])
    before = (tmp_path / s).read_bytes()
    for results in (tmp_path / "m.csv", tmp_path / s, tmp_path / "nofolder" / "r.jsonl", tmp_path):
        proc = run("batch", tmp_path / "m.csv", "-o", results)
        assert proc.returncode == 2, (results, proc.stderr)
        one_error_line(proc)
    assert (tmp_path / s).read_bytes() == before
    assert (tmp_path / "m.csv").read_text().startswith("source,target")


# --------------------------------------------------------------------------------------------
# nothing lost: resume, kill -9


def _pairs_manifest(folder, count, rng, n=40):
    rows = []
    for i in range(count):
        s, t, _, _ = make_pair(folder, f"k{i}", rng, n=n)
        rows.append([f"id{i}", s, t])
    write_csv(folder / "m.csv", ["id", "source", "target"], rows)
    return folder / "m.csv", [f"id{i}" for i in range(count)]


def test_resume_after_a_partial_results_file(tmp_path):
    rng = np.random.default_rng(6)
    manifest, ids = _pairs_manifest(tmp_path, 8, rng)
    results = tmp_path / "r.jsonl"
    proc = run("batch", manifest, "-o", results, "-j", "1")
    assert proc.returncode == 0, proc.stderr
    full = by_id(read_results(results))
    lines = results.read_bytes().splitlines(keepends=True)

    # 3 complete lines and half of the 4th, as after a crash mid-write
    results.write_bytes(b"".join(lines[:3]) + lines[3][: len(lines[3]) // 2])
    proc = run("batch", manifest, "-o", results, "-j", "1", "--resume")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("batch: 5 ok, 0 failed, 3 skipped"), proc.stdout
    assert "incomplete last line" in proc.stdout
    recs = by_id(read_results(results))
    assert set(recs) == set(ids)
    assert recs == full

    # nothing left to do: everything skipped, the file unchanged
    before = results.read_bytes()
    proc = run("batch", manifest, "-o", results, "-j", "2", "--resume")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("batch: 0 ok, 0 failed, 8 skipped"), proc.stdout
    assert results.read_bytes() == before

    # without --resume an existing file is refused; with --force it is replaced, not appended to
    results.write_text('{"id": "stale", "status": "ok"}\n')
    proc = run("batch", manifest, "-o", results, "-j", "1")
    assert proc.returncode == 2 and "--force replaces it" in proc.stderr
    assert results.read_text() == '{"id": "stale", "status": "ok"}\n'
    proc = run("batch", manifest, "-o", results, "-j", "1", "--force")
    assert proc.returncode == 0
    assert set(by_id(read_results(results))) == set(ids)


def test_resume_keeps_earlier_error_records_and_still_fails(tmp_path):
    rng = np.random.default_rng(7)
    s, t, _, _ = make_pair(tmp_path, "a", rng)
    write_csv(tmp_path / "m.csv", ["id", "source", "target"], [["ok", s, t], ["bad", s, "missing.ply"]])
    results = tmp_path / "r.jsonl"
    proc = run("batch", tmp_path / "m.csv", "-o", results, "-j", "1")
    assert proc.returncode == 1
    proc = run("batch", tmp_path / "m.csv", "-o", results, "-j", "1", "--resume")
    # the error record is kept (not retried), and the run still reports the pair as failed
    assert proc.returncode == 1, proc.stdout
    assert proc.stdout.startswith("batch: 0 ok, 1 failed, 1 skipped"), proc.stdout
    assert len(read_results(results)) == 2

    # a results file that is not one is refused rather than appended to
    results.write_text("hello\n")
    proc = run("batch", tmp_path / "m.csv", "-o", results, "--resume")
    assert proc.returncode == 1
    assert "line 1" in one_error_line(proc)


def _processes_mentioning(text):
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if text.encode() in cmd:
            found.append(int(entry.name))
    return found


def test_kill_9_then_resume_loses_nothing_and_duplicates_nothing(tmp_path):
    rng = np.random.default_rng(8)
    count = 200
    manifest, ids = _pairs_manifest(tmp_path, count, rng, n=3000)
    results = tmp_path / "r.jsonl"
    args = [str(EXE), "batch", str(manifest), "-o", str(results), "-j", "2", "--robust", "tls"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if results.exists() and results.read_bytes().count(b"\n") >= 20:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the batch finished before it could be killed; make the pairs slower"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    raw = results.read_bytes()
    done = by_id([json.loads(line) for line in raw.decode().splitlines() if line.endswith("}")])
    assert 20 <= len(done) < count

    # the workers of the killed run do not linger
    if Path("/proc/self").exists():
        t_end = time.monotonic() + 10
        while _processes_mentioning(str(manifest)) and time.monotonic() < t_end:
            time.sleep(0.1)
        assert _processes_mentioning(str(manifest)) == []

    proc = run("batch", manifest, "-o", results, "-j", "2", "--robust", "tls", "--resume")
    assert proc.returncode == 0, proc.stderr
    assert f"{count - len(done)} ok, 0 failed, {len(done)} skipped" in proc.stdout, proc.stdout
    recs = read_results(results)
    assert sorted(r["id"] for r in recs) == sorted(ids)      # each id exactly once
    assert all(r["status"] == "ok" for r in recs)


def test_ctrl_c_records_what_is_done_and_exits_130(tmp_path):
    rng = np.random.default_rng(11)
    count = 150
    manifest, ids = _pairs_manifest(tmp_path, count, rng, n=3000)
    results = tmp_path / "r.jsonl"
    args = [str(EXE), "batch", str(manifest), "-o", str(results), "-j", "2", "--robust", "tls"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if results.exists() and results.read_bytes().count(b"\n") >= 10:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the batch finished before it could be interrupted; make the pairs slower"
    os.killpg(proc.pid, signal.SIGINT)          # as a terminal's Ctrl-C: the whole process group
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (out, err)
    assert "--resume" in err and "Traceback" not in err, err
    done = by_id(read_results(results))         # every line complete
    assert 10 <= len(done) < count

    proc = run("batch", manifest, "-o", results, "-j", "2", "--robust", "tls", "--resume")
    assert proc.returncode == 0, proc.stderr
    assert sorted(r["id"] for r in read_results(results)) == sorted(ids)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forks workers from the test process")
def test_a_pair_that_kills_its_worker_gets_an_error_record(tmp_path, monkeypatch):
    import rotorreg.pipeline as align_module
    from rotorreg import batch
    from rotorreg.batch import local

    rng = np.random.default_rng(12)
    manifest, ids = _pairs_manifest(tmp_path, 20, rng)
    with open(manifest, "a") as fh:
        fh.write("crash,k0_s.ply,k1_t.ply\n")
    real = align_module.align_files
    crash_source = str(tmp_path / "k0_s.ply")
    crash_target = str(tmp_path / "k1_t.ply")

    def align_or_die(source, target, **kw):
        if (source, target) == (crash_source, crash_target):
            os.kill(os.getpid(), signal.SIGKILL)  # as a segfault or the OOM killer would
        return real(source, target, **kw)

    # fork, so that the workers inherit the patched function
    monkeypatch.setattr(align_module, "align_files", align_or_die)
    monkeypatch.setattr(local, "START_METHOD", "fork")
    summary = batch.run(manifest, tmp_path / "r.jsonl", jobs=2)
    assert (summary.ok, summary.failed) == (20, 1)
    recs = by_id(read_results(tmp_path / "r.jsonl"))
    assert set(recs) == set(ids) | {"crash"}
    assert recs["crash"]["status"] == "error" and recs["crash"]["exit_code"] == 1
    assert "worker process died" in recs["crash"]["error"]


# --------------------------------------------------------------------------------------------
# parallel


def _assert_same(a, b, path="record"):
    if isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-14), (path, a, b)
    elif isinstance(a, dict) and isinstance(b, dict):
        assert set(a) == set(b), path
        for k in a:
            _assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{path}[{i}]")
    else:
        assert a == b, (path, a, b)


def test_jobs_2_gives_the_same_records_as_jobs_1(tmp_path):
    rng = np.random.default_rng(9)
    manifest, ids = _pairs_manifest(tmp_path, 30, rng, n=500)
    with open(manifest, "a") as fh:
        fh.write("broken,k0_s.ply,nothere.ply\n")
    runs = {}
    env_fs = dict(os.environ, ROTORREG_BATCH_START_METHOD="forkserver")
    for label, jobs, env in (("j1", "1", None), ("j2", "2", None), ("j2-forkserver", "2", env_fs)):
        results = tmp_path / f"r-{label}.jsonl"
        proc = run("batch", manifest, "-o", results, "-j", jobs, env=env)
        assert proc.returncode == 1, proc.stderr
        assert proc.stdout.startswith("batch: 30 ok, 1 failed, 0 skipped"), proc.stdout
        runs[label] = by_id(read_results(results))   # records carry no timing
    assert set(runs["j1"]) == set(ids) | {"broken"}
    for label in ("j2", "j2-forkserver"):
        assert set(runs[label]) == set(runs["j1"])
        for pid in runs["j1"]:
            _assert_same(runs[label][pid], runs["j1"][pid], f"{label}:{pid}")


# --------------------------------------------------------------------------------------------
# in-process: the progress bar and the summary object


def test_progress_callback_bar_and_summary_in_process(tmp_path, capsys):
    from rotorreg.batch import run
    from rotorreg_cli.progress import ProgressBar

    rng = np.random.default_rng(10)
    manifest, ids = _pairs_manifest(tmp_path, 5, rng)
    with open(manifest, "a") as fh:
        fh.write("broken,k0_s.ply,nothere.ply\n")
    calls = []
    summary = run(manifest, tmp_path / "r.jsonl", jobs=1, progress=lambda *a: calls.append(a))
    assert (summary.ok, summary.failed, summary.skipped) == (5, 1, 0)
    assert summary.text.startswith("batch: 5 ok, 1 failed, 0 skipped in ")
    # once at the start, then once per record: (done, total, failed)
    assert calls[0] == (0, 6, 0) and calls[-1] == (6, 6, 1) and len(calls) == 7
    assert [c[0] for c in calls] == list(range(7))
    assert capsys.readouterr() == ("", "")          # the library itself prints nothing

    # the command line's bar draws from the same callback
    bar = ProgressBar()
    summary = run(manifest, tmp_path / "r.jsonl", jobs=1, progress=bar, force=True)
    bar.close()
    err = capsys.readouterr().err
    assert "\r[" in err and "6/6, 1 failed" in err and err.endswith("\n")

    summary = run(manifest, tmp_path / "r.jsonl", jobs=1, resume=True)
    assert (summary.ok, summary.failed, summary.skipped) == (0, 1, 5)
    assert capsys.readouterr() == ("", "")


def test_each_id_is_written_once_whatever_an_engine_delivers_twice(tmp_path):
    from rotorreg.batch.results import ResultsWriter, Tally

    writer = ResultsWriter(str(tmp_path / "r.jsonl"), truncate=True)
    tally = Tally(writer, 2)
    pair = {"id": "a", "source": "s.ply", "target": "t.ply"}
    assert tally.record("a", "ok", b'{"id": "a", "status": "ok"}\n')
    assert not tally.record("a", "ok", b'{"id": "a", "status": "ok"}\n')     # e.g. a rerun task
    assert not tally.record_error(pair, "late duplicate")
    assert tally.record_error(dict(pair, id="b"), "bad")
    writer.close()
    assert [r["id"] for r in read_results(tmp_path / "r.jsonl")] == ["a", "b"]
    assert (tally.ok, tally.failed, tally.failed_ids) == (1, 1, ["b"])


def test_contradicting_engine_arguments_are_usage_errors(tmp_path):
    from rotorreg.batch import run
    from rotorreg.errors import UsageError

    rng = np.random.default_rng(13)
    manifest, _ = _pairs_manifest(tmp_path, 1, rng)
    results = tmp_path / "r.jsonl"
    for kwargs, fragment in (({"engine": "spark"}, "'local', 'dask'"),
                             ({"scheduler": "tcp://127.0.0.1:1"}, "engine='dask'"),
                             ({"engine": "dask"}, "scheduler address"),
                             ({"engine": "dask", "scheduler": "tcp://127.0.0.1:1", "jobs": 2}, "-j/--jobs")):
        with pytest.raises(UsageError, match=fragment):
            run(manifest, results, **kwargs)
    assert not results.exists()


_NO_NUMPY = """
import sys, types, importlib.util
from pathlib import Path
{bypass}
import rotorreg.batch
assert 'numpy' not in sys.modules, 'import rotorreg.batch loaded numpy'
{run}
"""

# rotorreg/__init__ bypassed: a bare package object, so that only rotorreg.batch's own imports count
_BYPASS = """
spec = importlib.util.find_spec('rotorreg')
pkg = types.ModuleType('rotorreg')
pkg.__path__ = list(spec.submodule_search_locations)
pkg.__version__ = '0'
sys.modules['rotorreg'] = pkg
"""

_RUN_LOCAL = """
summary = rotorreg.batch.run(sys.argv[1], sys.argv[2], jobs=2)
assert (summary.ok, summary.failed) == (4, 0), summary
assert 'numpy' not in sys.modules, 'the local engine loaded numpy in the parent'
assert 'dask' not in sys.modules and 'distributed' not in sys.modules
"""


def test_the_batch_package_and_the_local_parent_load_no_numpy(tmp_path):
    rng = np.random.default_rng(14)
    manifest, _ = _pairs_manifest(tmp_path, 4, rng)
    code = _NO_NUMPY.format(bypass=_BYPASS, run=_RUN_LOCAL)
    env = dict(os.environ, ROTORREG_BATCH_START_METHOD="forkserver")   # workers import the real rotorreg
    proc = subprocess.run([sys.executable, "-c", code, str(manifest), str(tmp_path / "r.jsonl")], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert len(read_results(tmp_path / "r.jsonl")) == 4


def test_batch_recording_path_is_checked_before_any_pair_runs(tmp_path):
    rng = np.random.default_rng(13)
    manifest, _ = _pairs_manifest(tmp_path, 2, rng)
    for rrd, words in ((manifest, "expected a .rrd"), (tmp_path / "no" / "b.rrd", "does not exist")):
        proc = run("batch", manifest, "-o", tmp_path / "r.jsonl", "--rerun", rrd)
        assert proc.returncode == 2 and words in proc.stderr, proc.stderr
        assert not (tmp_path / "r.jsonl").exists()


# --------------------------------------------------------------------------------------------
# hardening: outputs never overwrite inputs, resume never deletes what is not ours, one run per file


def _digests(folder):
    import hashlib

    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in Path(folder).iterdir() if p.is_file()}


@pytest.mark.parametrize("clash", ["aligned-onto-next-source", "output-is-manifest", "two-outputs-one-file",
                                   "matrix-onto-weights"])
def test_manifest_output_clashes_are_refused_before_any_pair_runs(tmp_path, clash):
    """Guards batch outputs overwriting batch inputs: pair a's --aligned onto pair b's source changed b's
    input (exit 0), and a pair whose output was the manifest replaced it."""
    rng = np.random.default_rng(31)
    a = make_pair(tmp_path, "a", rng)
    b = make_pair(tmp_path, "b", rng)
    (tmp_path / "w.txt").write_text("\n".join(["1"] * 40) + "\n")
    header = ["id", "source", "target", "weights", "output", "matrix_out", "aligned"]
    row_a = ["a", a[0], a[1], "", "", "", ""]
    row_b = ["b", b[0], b[1], "w.txt", "", "", ""]
    if clash == "aligned-onto-next-source":
        row_a[6] = b[0]
    elif clash == "output-is-manifest":
        row_b[4] = "m.csv"
    elif clash == "two-outputs-one-file":
        row_a[4] = row_b[4] = "same.json"
    else:
        row_a[5] = "w.txt"
    write_csv(tmp_path / "m.csv", header, [row_a, row_b])
    before = _digests(tmp_path)
    proc = run("batch", tmp_path / "m.csv", "-o", tmp_path / "r.jsonl")
    msg = proc.stderr.strip()
    assert len(msg.splitlines()) == 1, msg
    if clash == "two-outputs-one-file":          # the manifest reader's own check: a bad manifest, exit 1
        assert proc.returncode == 1 and "line 3" in msg and "give each output its own file" in msg
    else:
        assert proc.returncode == 2 and "manifest line" in msg and "never writes over an input" in msg, msg
    assert _digests(tmp_path) == before and not (tmp_path / "r.jsonl").exists()


def test_resume_refuses_a_file_that_is_not_ours_and_leaves_it_alone(tmp_path):
    """Guards `--resume` on a text file without a final newline: it was erased (taken for a torn line)."""
    rng = np.random.default_rng(32)
    manifest, _ = _pairs_manifest(tmp_path, 2, rng)
    for content in (b"my notes, no final newline", b'{"id": "x", "status": "ok"}\nnot json\n', b"\n\npartial"):
        results = tmp_path / "notes.txt"
        results.write_bytes(content)
        proc = run("batch", manifest, "-o", results, "--resume")
        assert proc.returncode == 1, proc.stderr
        assert "not a results file of rotorreg" in proc.stderr or "not a rotorreg batch record" in proc.stderr
        assert results.read_bytes() == content
    link = tmp_path / "zero.jsonl"
    link.symlink_to("/dev/zero")
    proc = run("batch", manifest, "-o", link, "--resume", timeout=60)
    assert proc.returncode == 1 and "not a regular file" in proc.stderr


def test_a_second_run_on_the_same_results_is_refused_while_the_first_runs(tmp_path):
    """Guards two runs on one results file: the second truncated the first's records. The first holds
    an exclusive lock for its whole run; the second is refused and the first completes every record."""
    rng = np.random.default_rng(33)
    manifest, ids = _pairs_manifest(tmp_path, 120, rng, n=2000)
    results = tmp_path / "r.jsonl"
    first = subprocess.Popen([str(EXE), "batch", str(manifest), "-o", str(results), "-j", "1", "--robust", "tls"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while (not results.exists() or results.stat().st_size == 0) and time.monotonic() < deadline:
        time.sleep(0.01)
    second = run("batch", manifest, "-o", results, "--resume")
    out, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert second.returncode == 1 and "locked" in second.stderr, second.stderr
    assert sorted(r["id"] for r in read_results(results)) == sorted(ids)


def test_sigterm_to_the_whole_batch_leaves_no_temporary_file_and_resume_finishes(tmp_path):
    """Guards SIGTERM/SIGHUP in batch (workers too): they left hidden temporary files. The signal goes
    to the whole process group, as a service manager or `timeout` sends it, while outputs are written."""
    import signal

    rng = np.random.default_rng(34)
    rows = []
    for i in range(150):
        s, t, _, _ = make_pair(tmp_path, f"g{i}", rng, n=2000)
        rows.append([f"id{i}", s, t, f"out{i}.ply"])
    write_csv(tmp_path / "m.csv", ["id", "source", "target", "aligned"], rows)
    results = tmp_path / "r.jsonl"
    proc = subprocess.Popen([str(EXE), "batch", str(tmp_path / "m.csv"), "-o", str(results), "-j", "2",
                             "--robust", "tls"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 60
    while (not results.exists() or results.stat().st_size == 0) and time.monotonic() < deadline:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert not [p.name for p in tmp_path.iterdir() if ".tmp" in p.name]
    done = by_id(read_results(results))
    assert 0 < len(done) < 150
    assert all((tmp_path / f"out{k[2:]}.ply").is_file() for k in done)     # every record's output is whole
    proc = run("batch", tmp_path / "m.csv", "-o", results, "-j", "2", "--robust", "tls", "--resume")
    assert proc.returncode == 0, proc.stderr
    assert len(by_id(read_results(results))) == 150
