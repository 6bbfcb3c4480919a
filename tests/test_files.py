"""Outputs never replace what they name: links are written through, devices and FIFOs are written to,
``-`` is standard output, write errors name the user's path, and signals leave nothing behind.

Device nodes are made inside the test's own folder (``os.mknod``, as root): never the real ``/dev``.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rotorreg import FileError, io
from rotorreg.files import OutputGroup, atomic_output

EXE = str(Path(sys.executable).with_name("rotorreg"))
root_only = pytest.mark.skipif(os.geteuid() != 0, reason="making device nodes needs root")


def run(*args, cwd=None, timeout=300):
    return subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout,
                          env=dict(os.environ, CI="1"))


@pytest.fixture
def pair(tmp_path):
    rng = np.random.default_rng(5)
    P = rng.normal(size=(200, 3))
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    io.save(a, P)
    io.save(b, P @ R.T + [1.0, 2.0, 3.0])
    return a, b


def _digest(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _leftovers(folder):
    return sorted(p.name for p in Path(folder).iterdir() if ".tmp" in p.name)


def _null(path):
    os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    return path


def _full(path):
    os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 7))
    return path


# --- devices, FIFOs, links, standard output --------------------------------------------------

@root_only
def test_a_null_device_is_written_to_not_replaced(pair, tmp_path):
    """Guards `-o /dev/null`: as root the old code renamed a regular file over the device."""
    dev = _null(tmp_path / "null")
    proc = run("align", *pair, "-o", dev, "--matrix-out", tmp_path / "m.txt")
    assert proc.returncode == 0, proc.stderr
    assert stat.S_ISCHR(os.stat(dev).st_mode)
    assert (tmp_path / "m.txt").is_file() and not _leftovers(tmp_path)


@root_only
def test_a_full_device_is_an_error_naming_the_path_and_nothing_else_is_written(pair, tmp_path):
    """Guards `-o /dev/full`: exit 1 naming the path (it exited 0), and the other outputs of the run
    are not committed either."""
    dev = _full(tmp_path / "full")
    keep = tmp_path / "m.txt"
    keep.write_text("keep me")
    proc = run("align", *pair, "-o", dev, "--matrix-out", keep, "--aligned", tmp_path / "al.ply")
    assert proc.returncode == 1
    assert str(dev) in proc.stderr and "No space left" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert keep.read_text() == "keep me" and not (tmp_path / "al.ply").exists()
    assert stat.S_ISCHR(os.stat(dev).st_mode) and not _leftovers(tmp_path)


def test_a_fifo_is_written_to_when_read_and_refused_without_a_reader(pair, tmp_path):
    """Guards FIFOs: written through (not replaced) when a reader is there; without one, an error at
    once instead of a hang."""
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    got = {}

    def reader():
        with open(fifo, "rb") as fh:
            got["data"] = fh.read()

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    time.sleep(0.2)
    proc = run("align", *pair, "-o", fifo)
    t.join(30)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(got["data"])["metrics"]["n"] == 200
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    proc = run("align", *pair, "-o", fifo, timeout=60)
    assert proc.returncode == 1 and "no process reads from it" in proc.stderr and str(fifo) in proc.stderr
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and not _leftovers(tmp_path)


def test_a_symlink_is_written_through_and_stays_a_link(pair, tmp_path):
    real = tmp_path / "real.json"
    real.write_text("old")
    link = tmp_path / "sym.json"
    link.symlink_to(real)
    proc = run("align", *pair, "-o", link)
    assert proc.returncode == 0, proc.stderr
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert json.loads(real.read_text())["metrics"]["n"] == 200
    assert not _leftovers(tmp_path)


def test_a_dangling_symlink_creates_its_target_or_names_the_missing_folder(pair, tmp_path):
    link = tmp_path / "dangling.json"
    link.symlink_to(tmp_path / "made.json")
    assert run("align", *pair, "-o", link).returncode == 0
    assert link.is_symlink() and (tmp_path / "made.json").is_file()
    bad = tmp_path / "bad.json"
    bad.symlink_to(tmp_path / "no" / "such" / "x.json")
    proc = run("align", *pair, "-o", bad)
    assert proc.returncode == 2
    assert str(tmp_path / "no" / "such") in proc.stderr and "where the link" in proc.stderr
    assert "'.'" not in proc.stderr


def test_dash_is_standard_output_for_output_and_matrix(pair, tmp_path):
    proc = run("align", *pair, "-o", "-")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["metrics"]["n"] == 200       # stdout holds the JSON alone
    assert "rotation" in proc.stderr                              # the summary went to stderr
    proc = run("align", *pair, "--matrix-out", "-")
    assert proc.returncode == 0
    assert np.loadtxt(proc.stdout.splitlines()).shape == (4, 4)
    assert not (tmp_path / "-").exists()
    proc = run("align", *pair, "--aligned", "-")
    assert proc.returncode == 2 and "standard output" in proc.stderr


def test_a_255_byte_output_name_works(pair, tmp_path):
    """Guards the temporary name: a legal 255-byte name failed for its longer temporary name."""
    name = "x" * 250 + ".json"
    proc = run("align", *pair, "-o", tmp_path / name)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / name).is_file() and not _leftovers(tmp_path)
    proc = run("align", *pair, "-o", tmp_path / ("y" * 256 + ".json"))
    assert proc.returncode == 2 and "longer than 255 bytes" in proc.stderr


# --- the library's group -----------------------------------------------------------------------

def test_group_failure_leaves_every_destination_untouched(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("A")
    with pytest.raises(RuntimeError):
        with OutputGroup() as group:
            group.stage(a).write_text("new A")
            group.stage(b).write_text("new B")
            raise RuntimeError("boom")
    assert a.read_text() == "A" and not b.exists() and not _leftovers(tmp_path)


def test_errors_inside_a_staged_write_name_the_users_path(tmp_path):
    target = tmp_path / "out.stl"
    with pytest.raises(FileError) as info:
        io.save(target, np.zeros((3, 3)))                   # STL without faces
    assert str(target) in str(info.value) and ".tmp" not in str(info.value)
    with pytest.raises(FileError) as info:
        with atomic_output(tmp_path / "x.bin") as tmp:
            raise FileError(tmp, "something broke")
    assert info.value.path == str(tmp_path / "x.bin")


def test_permissions_of_a_replaced_file_are_kept(tmp_path):
    target = tmp_path / "t.txt"
    target.write_text("old")
    os.chmod(target, 0o640)
    with atomic_output(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new" and stat.S_IMODE(os.stat(target).st_mode) == 0o640


# --- signals -------------------------------------------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_clean_up_like_ctrl_c(tmp_path, sig):
    """Guards SIGTERM/SIGHUP: they left ~270 MB of hidden temporary files per run. The signal arrives
    while the outputs are being written (a temporary file exists); afterwards: exit 128+n, no temporary
    file, no output, the inputs unchanged."""
    rng = np.random.default_rng(9)
    P = rng.normal(size=(400_000, 3))
    a, b = tmp_path / "a.npy", tmp_path / "b.npy"
    np.save(a, P)
    np.save(b, P + 1.0)
    sums = (_digest(a), _digest(b))
    proc = subprocess.Popen([EXE, "align", str(a), str(b), "--aligned", str(tmp_path / "al.ply"), "--rerun",
                             str(tmp_path / "r.rrd"), "-o", str(tmp_path / "t.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, CI="1"))
    deadline = time.monotonic() + 120
    while not _leftovers(tmp_path) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    if proc.poll() is not None:
        pytest.fail(f"the run ended (rc {proc.returncode}) before any output was staged")
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err
    assert f"stopped by {signal.Signals(sig).name}" in err and "Traceback" not in err
    assert not _leftovers(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "b.npy"]
    assert (_digest(a), _digest(b)) == sums


def test_a_symlink_loop_or_a_path_through_a_file_is_a_usage_error(pair, tmp_path):
    """Guards the 'internal error: OSError: Too many levels of symbolic links' of a looping output."""
    loop = tmp_path / "loop.json"
    loop.symlink_to(loop)
    proc = run("align", *pair, "-o", loop)
    assert proc.returncode == 2 and "Too many levels of symbolic links" in proc.stderr
    assert "internal error" not in proc.stderr
    proc = run("align", *pair, "-o", pair[0] / "x.json")
    assert proc.returncode == 2 and "Not a directory" in proc.stderr


# --- batch: one table of every path -------------------------------------------------------------

@pytest.mark.parametrize("clash", ["recording-is-a-weights-input", "results-hard-linked-to-a-source"])
def test_batch_outputs_outside_the_manifest_never_name_an_input(pair, tmp_path, clash):
    """Guards the batch's own outputs: a --rerun recording named like a pair's weights file overwrote it
    (exit 0); a results file hard-linked to a pair's source is refused like the source itself."""
    a, b = pair
    weights = tmp_path / "w.rrd"
    weights.write_text("1\n" * 200)
    (tmp_path / "m.csv").write_text(f"id,source,target,weights\np,{a},{b},{weights}\n")
    args = ["batch", tmp_path / "m.csv", "-o", tmp_path / "r.jsonl", "--force"]
    if clash == "recording-is-a-weights-input":
        args += ["--rerun", weights]
        words = f"--rerun {weights}: is the weights input of pair 'p' (manifest line 2)"
    else:
        os.link(a, tmp_path / "r.jsonl")
        words = "is the source input of pair 'p' (manifest line 2); the results need a file of their own"
    sums = {p.name: _digest(p) for p in tmp_path.iterdir()}
    proc = run(*args)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and words in proc.stderr, proc.stderr
    assert {p.name: _digest(p) for p in tmp_path.iterdir()} == sums and not _leftovers(tmp_path)


# --- kinds of the issue not pinned above -----------------------------------------------------------

@root_only
@pytest.mark.parametrize("option", ["--matrix-out", "--inliers-out"])
def test_a_full_device_for_the_matrix_or_inliers_is_an_error_naming_it(pair, tmp_path, option):
    """Guards disk full on --matrix-out / --inliers-out: an "internal error" that named no file."""
    dev = _full(tmp_path / "full")
    proc = run("align", *pair, "--robust", "tls", "-o", tmp_path / "t.json", option, dev)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(dev) in lines[0] and "No space left" in lines[0], proc.stderr
    assert "internal error" not in proc.stderr and not (tmp_path / "t.json").exists()
    assert stat.S_ISCHR(os.stat(dev).st_mode) and not _leftovers(tmp_path)


def test_a_link_to_the_standard_output_is_written_to_and_stays_a_link(pair, tmp_path):
    """Guards `--matrix-out /dev/stdout`: it printed nothing and replaced the link. The link here is the
    test's own (to /proc/self/fd/1, as /dev/stdout is), never the system's."""
    link = tmp_path / "stdout"
    link.symlink_to("/proc/self/fd/1")
    proc = run("align", *pair, "--matrix-out", link)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert "rotation" in proc.stdout                      # the summary printed to the same pipe is kept
    first = next(i for i, line in enumerate(lines) if line.startswith(("0.", "-0.", "1 ", "-1")))
    matrix = np.loadtxt(lines[first:first + 4])
    assert matrix.shape == (4, 4) and np.allclose(matrix[3], [0, 0, 0, 1])
    assert link.is_symlink() and os.readlink(link) == "/proc/self/fd/1" and not _leftovers(tmp_path)
    out = tmp_path / "out.txt"                            # stdout a file the shell opened: appended to, not replaced
    with open(out, "w") as fh:
        assert subprocess.run([EXE, "align", *map(str, pair), "--matrix-out", str(link)], stdout=fh,
                              stderr=subprocess.PIPE, env=dict(os.environ, CI="1"), timeout=300).returncode == 0
    text = out.read_text()
    def numbers(line):
        try:
            return len([float(v) for v in line.split()]) == 4
        except ValueError:
            return False

    assert "rotation" in text and sum(map(numbers, text.splitlines())) == 4, text


def test_sigterm_during_apply_cleans_up(tmp_path):
    """Guards SIGTERM in `apply` (the issue: align, apply and batch): exit 143, no temporary file, no output."""
    P = np.random.default_rng(2).normal(size=(600_000, 3))
    src = tmp_path / "s.npy"
    np.save(src, P)
    (tmp_path / "t.txt").write_text("0 -1 0 1\n1 0 0 2\n0 0 1 3\n0 0 0 1\n")
    sums = (_digest(src), _digest(tmp_path / "t.txt"))
    proc = subprocess.Popen([EXE, "apply", str(tmp_path / "t.txt"), str(src), str(tmp_path / "o.xyz")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, CI="1"))
    deadline = time.monotonic() + 120
    while not _leftovers(tmp_path) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    if proc.poll() is not None:
        pytest.fail(f"apply ended (rc {proc.returncode}) before its output was staged")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and "stopped by SIGTERM" in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.npy", "t.txt"] and not _leftovers(tmp_path)
    assert (_digest(src), _digest(tmp_path / "t.txt")) == sums


def test_an_existing_results_file_is_not_replaced_without_force(pair, tmp_path):
    """Guards a second batch on the same -o silently truncating the first's records."""
    a, b = pair
    (tmp_path / "m.csv").write_text(f"id,source,target\np,{a},{b}\n")
    results = tmp_path / "r.jsonl"
    results.write_text('{"id": "old", "status": "ok"}\n')
    before = _digest(results)
    proc = run("batch", tmp_path / "m.csv", "-o", results)
    assert proc.returncode == 2 and "exists and is not empty" in proc.stderr and "--force" in proc.stderr
    assert _digest(results) == before
    proc = run("batch", tmp_path / "m.csv", "-o", results, "--force")
    assert proc.returncode == 0, proc.stderr
    assert [json.loads(line)["id"] for line in results.read_text().splitlines()] == ["p"]


def test_a_fifo_or_device_as_manifest_is_refused_at_once(tmp_path):
    """Guards `batch /dev/zero` (grew to 3.7 GiB) and a FIFO as manifest (hung forever): refused, not read.
    The FIFO has no writer, so a read of it would block; the device is the test's own zero device."""
    fifo = tmp_path / "m.csv"
    os.mkfifo(fifo)
    inputs = [fifo]
    if os.geteuid() == 0:
        zero = tmp_path / "zero.csv"
        os.mknod(zero, stat.S_IFCHR | 0o666, os.makedev(1, 5))
        inputs.append(zero)
    for manifest in inputs:
        proc = run("batch", manifest, "-o", tmp_path / "r.jsonl", timeout=60)
        assert proc.returncode == 1, proc.stderr
        assert f"{manifest}: is not a regular file" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "r.jsonl").exists()
