"""Tests of ``rotorreg batch --scheduler``: the Dask engine on real clusters, against the local engine.

A real ``dask scheduler`` and two real ``dask worker`` processes (nannies, one thread each) on
127.0.0.1, plus a ``distributed.LocalCluster``; real PLY files; the real ``rotorreg`` executable.
Faults are real too: a worker SIGKILLed mid-run, a pair that SIGKILLs every worker that runs it
(through a worker ``--preload`` module, as a segfault or the OOM killer would), the scheduler
SIGKILLed mid-run. Nothing of Dask is mocked.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

distributed = pytest.importorskip("distributed", reason="the Dask engine needs distributed: pip install -e '.[dask]'")

from test_batch import EXE, _assert_same, _pairs_manifest, by_id, make_pair, one_error_line, read_results, run  # noqa: E402

DASK = Path(sys.executable).with_name("dask")
PAIRS = 150                   # ~30 ms each with --robust tls on 3,000 points: a run lasts a few seconds
ALIGN = ["--robust", "tls"]
# a pair whose source file has this in its name SIGKILLs the worker process that aligns it
CRASH_PRELOAD = """
import os, signal
import rotorreg.pipeline as _pipeline

# idempotent: the worker may import the preload twice
_real = _pipeline.__dict__.setdefault("_align_files_unwrapped", _pipeline.align_files)


def _align_or_die(source, target, **kw):
    if "kills-its-worker" in os.path.basename(str(source)):
        os.kill(os.getpid(), signal.SIGKILL)
    return _real(source, target, **kw)


_pipeline.align_files = _align_or_die
"""


# --------------------------------------------------------------------------------------------
# clusters of real processes


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """``dask scheduler`` + ``workers`` ``dask worker`` processes on 127.0.0.1, each in a session of its own."""

    def __init__(self, folder, workers=2, nanny=True, preload=None, scheduler_env=None):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.address = f"tcp://127.0.0.1:{_free_port()}"
        self.procs = []
        self.client = None
        try:
            self.scheduler = self._start("scheduler", [DASK, "scheduler", "--host", "127.0.0.1", "--port",
                                                       self.address.rsplit(":", 1)[1], "--no-dashboard",
                                                       "--dashboard-address", "127.0.0.1:0"],
                                         dict(os.environ, **(scheduler_env or {})))
            args = [DASK, "worker", self.address, "--host", "127.0.0.1", "--nthreads", "1", "--no-dashboard",
                    "--nanny" if nanny else "--no-nanny"]
            if preload:
                args += ["--preload", str(preload)]
            for i in range(workers):
                self._start(f"worker{i}", args + ["--name", f"w{i}"], dict(os.environ))
            self.client = distributed.Client(self.address, timeout=30, set_as_default=False)
            self.client.wait_for_workers(workers, timeout=60)
        except BaseException:
            self.close()
            raise

    def _start(self, name, args, env):
        log = open(self.folder / f"{name}.log", "wb")
        proc = subprocess.Popen([str(a) for a in args], stdout=log, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
        log.close()
        self.procs.append(proc)
        return proc

    def worker_pids(self) -> dict:
        """``{worker address: pid}`` of the worker processes (not their nannies)."""
        return self.client.run(os.getpid)

    def wait_for_workers(self, n, timeout=60):
        self.client.wait_for_workers(n, timeout=timeout)

    def close(self):
        if self.client is not None:
            try:
                self.client.close(timeout=5)
            except Exception:  # noqa: BLE001 - a scheduler killed by the test
                pass
        for proc in self.procs:            # each process group: nanny, worker, resource tracker
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        for proc in self.procs:
            proc.wait(timeout=30)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cluster")
    (folder / "crash_preload.py").write_text(CRASH_PRELOAD)
    # one retry: a task whose workers die twice is KilledWorker (Dask's default, 3, takes 4 worker deaths)
    c = Cluster(folder, workers=2, preload=folder / "crash_preload.py",
                scheduler_env={"DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1"})
    try:
        yield c
    finally:
        c.close()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A manifest of PAIRS real PLY pairs plus one bad pair, and the local engine's records for it."""
    folder = tmp_path_factory.mktemp("pairs")
    manifest, ids = _pairs_manifest(folder, PAIRS, np.random.default_rng(21), n=3000)
    with open(manifest, "a") as fh:
        fh.write("broken,k0_s.ply,nothere.ply\n")
    results = folder / "local.jsonl"
    proc = run("batch", manifest, "-o", results, "-j", "2", *ALIGN)
    assert proc.returncode == 1, proc.stderr
    local = by_id(read_results(results))
    assert set(local) == set(ids) | {"broken"} and local["broken"]["status"] == "error"
    return manifest, local


def _same_records(got, expected):
    """Each id exactly once, and the records of the local engine (records carry no timing fields)."""
    assert set(got) == set(expected)
    for pid in expected:
        _assert_same(got[pid], expected[pid], pid)


def _wait_for_lines(proc, results, count, timeout=60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if results.exists() and results.read_bytes().count(b"\n") >= count:
            return
        time.sleep(0.005)
    assert proc.poll() is None, "the batch finished before the fault; make the pairs slower"


# --------------------------------------------------------------------------------------------
# same records, same resume, same exit codes


def test_dask_cluster_gives_the_records_of_the_local_engine(tmp_path, cluster, data):
    manifest, local = data
    results = tmp_path / "r.jsonl"
    proc = run("batch", manifest, "-o", results, "--scheduler", cluster.address, *ALIGN)
    assert proc.returncode == 1, proc.stderr                     # the bad pair, as with the local engine
    assert proc.stdout.startswith(f"batch: {PAIRS} ok, 1 failed, 0 skipped"), proc.stdout
    assert proc.stderr == ""
    _same_records(by_id(read_results(results)), local)

    # resume: nothing left to do, the file unchanged, the kept error still fails the run
    before = results.read_bytes()
    proc = run("batch", manifest, "-o", results, "--scheduler", cluster.address, "--resume", *ALIGN)
    assert proc.returncode == 1, proc.stderr
    assert proc.stdout.startswith(f"batch: 0 ok, 1 failed, {PAIRS} skipped"), proc.stdout
    assert results.read_bytes() == before

    # resume after a partial results file (the local engine wrote its first half)
    lines = (manifest.parent / "local.jsonl").read_bytes().splitlines(keepends=True)
    results.write_bytes(b"".join(lines[:40]) + lines[40][:25])
    proc = run("batch", manifest, "-o", results, "--scheduler", cluster.address, "--resume", *ALIGN)
    assert proc.returncode == 1, proc.stderr
    assert "incomplete last line" in proc.stdout
    _same_records(by_id(read_results(results)), local)


def test_a_worker_killed_mid_run_loses_nothing_and_duplicates_nothing(tmp_path, cluster, data):
    manifest, local = data
    cluster.wait_for_workers(2)
    results = tmp_path / "r.jsonl"
    args = [str(EXE), "batch", str(manifest), "-o", str(results), "--scheduler", cluster.address, *ALIGN]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_lines(proc, results, 20)
        victim = sorted(cluster.worker_pids().values())[0]
        os.kill(victim, signal.SIGKILL)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 1, err
    assert out.startswith(f"batch: {PAIRS} ok, 1 failed, 0 skipped"), out
    assert victim not in cluster.worker_pids().values()
    _same_records(by_id(read_results(results)), local)


def test_a_pair_that_kills_its_workers_gets_an_error_record(tmp_path, cluster):
    rng = np.random.default_rng(22)
    manifest, ids = _pairs_manifest(tmp_path, 12, rng)
    s, t, _, _ = make_pair(tmp_path, "kills-its-worker", rng)
    with open(manifest, "a") as fh:
        fh.write(f"crash,{s},{t}\n")
    cluster.wait_for_workers(2)
    results = tmp_path / "r.jsonl"
    proc = run("batch", manifest, "-o", results, "--scheduler", cluster.address)
    assert proc.returncode == 1, proc.stderr
    assert proc.stdout.startswith("batch: 12 ok, 1 failed, 0 skipped"), proc.stdout
    recs = by_id(read_results(results))
    assert set(recs) == set(ids) | {"crash"}
    assert all(recs[i]["status"] == "ok" for i in ids)
    assert recs["crash"]["status"] == "error" and recs["crash"]["exit_code"] == 1
    assert "Dask workers died while aligning this pair" in recs["crash"]["error"], recs["crash"]
    cluster.wait_for_workers(2)                    # the nannies restarted them


def test_losing_the_scheduler_is_one_clear_error_and_resume_finishes(tmp_path, cluster, data):
    manifest, local = data
    doomed = Cluster(tmp_path / "doomed", workers=2, nanny=False)
    try:
        results = tmp_path / "r.jsonl"
        args = [str(EXE), "batch", str(manifest), "-o", str(results), "--scheduler", doomed.address, *ALIGN]
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            _wait_for_lines(proc, results, 10)
            os.killpg(doomed.scheduler.pid, signal.SIGKILL)
            out, err = proc.communicate(timeout=60)
        finally:
            proc.kill()
    finally:
        doomed.close()
    assert proc.returncode == 1, (out, err)
    assert out == ""
    msg = one_error_line(SimpleNamespace(stderr=err))
    assert doomed.address in msg and "lost the connection to the Dask scheduler" in msg and "--resume" in msg, msg
    done = by_id(read_results(results))           # every line complete, each id once
    assert 10 <= len(done) < PAIRS + 1
    for pid, rec in done.items():
        _assert_same(rec, local[pid], pid)

    # the rest, on another cluster
    proc = run("batch", manifest, "-o", results, "--scheduler", cluster.address, "--resume", *ALIGN)
    assert proc.returncode == 1, proc.stderr
    done_ok = sum(rec["status"] == "ok" for rec in done.values())
    assert proc.stdout.startswith(f"batch: {PAIRS - done_ok} ok, 1 failed, {done_ok} skipped"), proc.stdout
    _same_records(by_id(read_results(results)), local)


# --------------------------------------------------------------------------------------------
# the library API with a LocalCluster


def test_local_cluster_client_through_the_library(tmp_path, data):
    from rotorreg.batch import run as run_batch

    manifest, local = data
    calls = []
    no_dashboard = {"dashboard": False, "dashboard_address": "127.0.0.1:0"}
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  scheduler_kwargs=no_dashboard) as lc, \
            distributed.Client(lc, set_as_default=False) as client:
        summary = run_batch(manifest, tmp_path / "r.jsonl", engine="dask", client=client,
                            options={"robust": "tls"}, progress=lambda *a: calls.append(a))
        assert client.status == "running"          # a client given is left open
    assert (summary.ok, summary.failed, summary.skipped) == (PAIRS, 1, 0)
    assert summary.failed_ids == ["broken"]
    assert calls[0] == (0, PAIRS + 1, 0) and calls[-1] == (PAIRS + 1, PAIRS + 1, 1)
    _same_records(by_id(read_results(tmp_path / "r.jsonl")), local)


# --------------------------------------------------------------------------------------------
# errors before any pair runs: the results file is not touched


def test_scheduler_errors_are_one_line_and_touch_no_results(tmp_path):
    rng = np.random.default_rng(23)
    manifest, _ = _pairs_manifest(tmp_path, 2, rng)
    results = tmp_path / "r.jsonl"
    results.write_text('{"id": "id0", "status": "ok"}\n')
    env = dict(os.environ, DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT="2s")
    nobody = f"tcp://127.0.0.1:{_free_port()}"
    for args, code, fragments in (
        (["--scheduler", nobody], 1, [nobody, "cannot connect to a Dask scheduler"]),
        (["--scheduler", "localhost"], 2, ["--scheduler localhost", "not a Dask scheduler address", "tcp://HOST"]),
        (["--scheduler", nobody, "-j", "2"], 2, ["-j/--jobs", "--scheduler"]),
    ):
        proc = run("batch", manifest, "-o", results, "--force", *args, env=env)
        assert proc.returncode == code, (args, proc.stderr)
        msg = one_error_line(proc)
        for fragment in fragments:
            assert fragment in msg, msg
        assert results.read_text() == '{"id": "id0", "status": "ok"}\n'


def test_without_distributed_scheduler_says_what_to_install(tmp_path):
    rng = np.random.default_rng(24)
    manifest, _ = _pairs_manifest(tmp_path, 1, rng)
    # as where distributed is not installed: its import fails
    code = ("import sys; sys.modules['distributed'] = None\n"
            "from rotorreg_cli.main import main\n"
            f"sys.exit(main(['batch', {str(manifest)!r}, '-o', {str(tmp_path / 'r.jsonl')!r}, "
            "'--scheduler', 'tcp://127.0.0.1:8786']))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1, proc.stderr
    msg = one_error_line(proc)
    assert "--scheduler" in msg and "pip install 'rotorreg[dask]'" in msg, msg
    assert not (tmp_path / "r.jsonl").exists()


def test_batch_recording_is_the_same_for_both_engines(tmp_path, cluster, data):
    """Guards `batch --rerun`: one recording with a `pair` timeline, one step per manifest pair (the
    failed one included), made from the results: the same steps and metrics whatever the engine."""
    from test_recording import assert_verified, read_temporal

    manifest, _ = data
    got = {}
    for engine, args in (("local", ["-j", "2"]), ("dask", ["--scheduler", cluster.address])):
        rrd = tmp_path / f"{engine}.rrd"
        proc = run("batch", manifest, "-o", tmp_path / f"{engine}.jsonl", "--rerun", rrd, "--rerun-max-points", "500",
                   *args, *ALIGN)
        assert proc.returncode == 1, proc.stderr                  # the bad pair
        assert f"recording of {PAIRS + 1} pairs" in proc.stdout
        assert_verified(rrd)
        got[engine] = read_temporal(rrd)
    for engine in got:
        rmse = got[engine]["metrics/rmse"]["Scalars:scalars"]
        assert sorted(k for k, v in rmse.items() if v) == list(range(PAIRS))   # the failed pair has no metric
        assert "**failed**" in got[engine]["summary"]["TextDocument:text"][PAIRS][0]
        assert max(len(v) for v in got[engine]["scene/source"]["Points3D:positions"].values()) <= 500
    assert got["local"]["metrics/rmse"] == got["dask"]["metrics/rmse"]
