"""End-to-end tests of the installed ``rotorreg`` executable on real files (issue 3).

Each test runs the real console script as a subprocess; inputs are files from ../shared/realdata or
files this test writes; outputs are read back with independent readers (numpy, plyfile, json, rerun).
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import rotorreg
from rotorreg import io

ROOT = Path(__file__).resolve().parents[1]
EXE = str(Path(sys.executable).with_name("rotorreg"))
RERUN = str(Path(sys.executable).with_name("rerun"))
REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
needs_realdata = pytest.mark.skipif(not REALDATA.is_dir(), reason=f"real data folder {REALDATA} is absent")

R_TRUE = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
T_TRUE = np.array([0.25, -3.0, 1.5])


def run(*args, cwd=None, check_rc=None):
    env = dict(os.environ, CI="1")
    env.pop("ROTORREG_DEBUG", None)
    proc = subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, cwd=cwd, env=env, timeout=300)
    if check_rc is not None:
        assert proc.returncode == check_rc, (proc.returncode, proc.stdout, proc.stderr)
    return proc


def assert_one_line_error(proc, code, *needles):
    """The failing-well contract: exit code, one stderr line 'rotorreg: error: ...', nothing on stdout."""
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("rotorreg: error: "), lines[0]
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def moved_copy(points, path, faces=None):
    """Write ``R_TRUE·p + T_TRUE`` of every point to ``path`` and return the array."""
    q = points @ R_TRUE.T + T_TRUE
    io.save(path, q, faces)
    return q


def rotation_error(R):
    return np.linalg.norm(R - R_TRUE) / np.sqrt(2.0)


# --- start-up and help ------------------------------------------------------------------------

def test_help_lists_commands_and_exit_codes():
    proc = run("--help", check_rc=0)
    for word in ("align", "batch", "apply", "synth", "demo", "Exit codes"):
        assert word in proc.stdout
    proc = run("align", "--help", check_rc=0)
    assert "Exit codes" in proc.stdout and "3  the rotation is not determined" in proc.stdout


def test_help_imports_no_numpy_and_cli_choices_come_from_the_tables():
    """Guards the instant --help: the command module loads click and rotorreg's light tables, no numpy;
    the --method and --robust choices are the library's tables, for align and batch alike."""
    code = ("import sys; import rotorreg_cli.main as m; "
            "bad = [k for k in ('numpy', 'rotorreg.registration', 'open3d', 'rerun', 'trimesh', 'click.testing') "
            "if k in sys.modules]; print(bad); "
            "print([[list(p.type.choices) for p in c.params if p.name in ('method', 'robust')] "
            "for c in (m.cli.commands['align'], m.cli.commands['batch'])])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "[]"
    from rotorreg.estimators import ESTIMATORS
    from rotorreg.robust import KERNELS
    assert out[1] == str([[list(ESTIMATORS), list(KERNELS)]] * 2)
    assert list(ESTIMATORS) == list(rotorreg.METHODS)
    from rotorreg.recording import UP_AXES
    from rotorreg_cli.main import UP_AXES as CLI_UP_AXES
    assert tuple(CLI_UP_AXES) == tuple(UP_AXES)


def test_version():
    proc = run("--version", check_rc=0)
    from rotorreg.kernel import kernel_name

    assert proc.stdout.strip() == f"rotorreg {rotorreg.__version__} (kernel: {kernel_name()})"
    proc = subprocess.run([EXE, "--version"], capture_output=True, text=True, env={**os.environ, "ROTORREG_KERNEL": "numpy"})
    assert proc.stdout.strip() == f"rotorreg {rotorreg.__version__} (kernel: numpy)"


# --- align on real files -------------------------------------------------------------------------

@needs_realdata
def test_align_bunny_all_outputs(tmp_path):
    src_path = REALDATA / "trimesh" / "bunny.ply"
    src = io.load(src_path)
    tgt = moved_copy(src.points, tmp_path / "bunny_moved.ply", src.faces)
    out, mat, aligned, rrd = (tmp_path / n for n in ("t.json", "m.txt", "aligned.ply", "run.rrd"))
    proc = run("align", src_path, tmp_path / "bunny_moved.ply", "-o", out, "--matrix-out", mat,
               "--aligned", aligned, "--rerun", rrd, check_rc=0)
    assert "rotation" in proc.stdout and "rmse" in proc.stdout and "8171 pairs" in proc.stdout
    d = json.loads(out.read_text())
    for key in ("matrix", "rotation", "translation", "scale", "centroid_source", "centroid_target", "metrics",
                "diagnostics", "method", "source", "target", "rotorreg_version"):
        assert key in d, key
    assert set(d["rotation"]) >= {"matrix", "quaternion_wxyz", "axis", "angle_deg"}
    assert set(d["metrics"]) >= {"n", "rmse_before", "rmse", "max", "median"}
    assert set(d["diagnostics"]) >= {"degeneracy", "well_determined"}
    assert d["source"] == {"path": str(src_path), "points": 8171, "format": "ply", "crs": None}
    M = np.array(d["matrix"])
    assert rotation_error(M[:3, :3]) < 1e-12
    assert np.allclose(M[:3, 3], T_TRUE, atol=1e-12)
    assert d["metrics"]["n"] == 8171 and d["metrics"]["rmse"] < 1e-12
    # target ≈ matrix · [source; 1]
    homog = np.c_[src.points, np.ones(len(src.points))] @ M.T
    assert np.abs(homog[:, :3] - tgt).max() < 1e-12
    # --matrix-out: four lines of four numbers, numpy.loadtxt reads it, full precision
    lines = mat.read_text().splitlines()
    assert len(lines) == 4 and all(len(line.split()) == 4 for line in lines)
    assert np.array_equal(np.loadtxt(mat), M)
    # --aligned: the source moved: every vertex in order, faces and other properties kept, float32 as the source
    from plyfile import PlyData

    ply = PlyData.read(str(aligned))
    source_ply = PlyData.read(str(src_path))
    assert ply["vertex"]["x"].dtype == np.float32
    for name in ("confidence", "intensity"):
        assert np.array_equal(ply["vertex"][name], source_ply["vertex"][name])
    al = io.load(aligned)
    assert np.abs(al.points - tgt).max() <= 2.0**-23 * np.abs(tgt).max()
    assert np.array_equal(al.faces, src.faces)
    # --rerun: a valid recording
    ver = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True,
                         env=dict(os.environ, CI="1"), timeout=120)
    assert ver.returncode == 0 and "1 file verified without error" in (ver.stdout + ver.stderr)


@needs_realdata
@pytest.mark.parametrize("name", [
    "trimesh/fuze.ply", "trimesh/fuze_ascii.ply", "trimesh/fuze.obj", "trimesh/suzanne.ply", "trimesh/ballA.off",
    "trimesh/teapot.stl", "trimesh/Duck.glb", "trimesh/points_ascii.ply", "trimesh/points_bin.ply",
    "trimesh/points_cloudcompare.xyz", "trimesh/points_agisoft.xyz", "pcl/bunny.pcd", "pcl/bun0.pcd",
    "pcl/colored_cloud.pcd", "pcl/milk.pcd", "trimesh/quadknot.obj",
])
def test_align_every_format_against_a_moved_copy(tmp_path, name):
    """Every input format, through the real loader, gives the known transform (order is preserved)."""
    path = REALDATA / name
    g = io.load(path)
    moved_copy(g.points, tmp_path / "moved.npy")
    proc = run("align", path, tmp_path / "moved.npy", "--json", check_rc=0)
    d = json.loads(proc.stdout)
    scale = float(np.abs(g.points).max())
    M = np.array(d["matrix"])
    tol = 1e-5 if g.points.dtype == np.float32 else 1e-9
    assert rotation_error(M[:3, :3]) < tol, name
    assert np.allclose(M[:3, 3], T_TRUE, atol=tol * max(scale, 1.0))
    assert d["metrics"]["n"] == len(g.points)


@needs_realdata
def test_nan_points_are_an_error_or_dropped(tmp_path):
    path = REALDATA / "pcl" / "table_scene_mug_stereo_textured.pcd"
    g = io.load(path)
    bad = ~np.isfinite(g.points).all(axis=1)
    assert bad.any() and len(g.points) == 640 * 480
    fin = np.where(np.isfinite(g.points), g.points, 0.0)
    moved = fin @ R_TRUE.T + T_TRUE
    np.save(tmp_path / "moved.npy", moved)
    proc = run("align", path, tmp_path / "moved.npy", "-o", tmp_path / "o.json")
    assert_one_line_error(proc, 1, str(path), f"{int(bad.sum())} of the paired points", f"point {int(np.argmax(bad))}",
                          "--drop-invalid")
    assert not (tmp_path / "o.json").exists()
    proc = run("align", path, tmp_path / "moved.npy", "--drop-invalid", "-o", tmp_path / "o.json", check_rc=0)
    assert f"dropped {int(bad.sum())}" in proc.stderr
    d = json.loads((tmp_path / "o.json").read_text())
    assert d["metrics"]["dropped"] == int(bad.sum()) and d["metrics"]["n"] == int((~bad).sum())
    assert rotation_error(np.array(d["rotation"]["matrix"])) < 1e-9


# --- options ---------------------------------------------------------------------------------------

def _cloud(n=300, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3)) * [2.0, 1.0, 0.5]


def test_invert_scale_weights_and_json_only(tmp_path):
    P = _cloud()
    np.save(tmp_path / "p.npy", P)
    np.save(tmp_path / "q.npy", 2.5 * P @ R_TRUE.T + T_TRUE)
    d = json.loads(run("align", tmp_path / "p.npy", tmp_path / "q.npy", "--scale", "--json", check_rc=0).stdout)
    assert abs(d["scale"] - 2.5) < 1e-12 and rotation_error(np.array(d["rotation"]["matrix"])) < 1e-13
    inv = json.loads(run("align", tmp_path / "p.npy", tmp_path / "q.npy", "--scale", "--invert", "--json",
                         check_rc=0).stdout)
    assert np.allclose(np.array(inv["matrix"]) @ np.array(d["matrix"]), np.eye(4), atol=1e-12)
    assert inv["direction"].startswith("T_source_target")
    np.savetxt(tmp_path / "w.txt", np.linspace(0.5, 2.0, len(P)))
    d = json.loads(run("align", tmp_path / "p.npy", tmp_path / "q.npy", "--scale", "-w", tmp_path / "w.txt",
                       "--json", check_rc=0).stdout)
    assert abs(d["scale"] - 2.5) < 1e-12


@pytest.mark.parametrize("method", rotorreg.METHODS)
def test_methods(tmp_path, method):
    P = _cloud()
    np.save(tmp_path / "p.npy", P)
    np.save(tmp_path / "q.npy", P @ R_TRUE.T + T_TRUE)
    d = json.loads(run("align", tmp_path / "p.npy", tmp_path / "q.npy", "--method", method, "--json",
                       check_rc=0).stdout)
    assert d["method"] == method
    assert rotation_error(np.array(d["rotation"]["matrix"])) < 1e-9


def test_synth_shuffled_pair_with_correspondences(tmp_path):
    out = tmp_path / "pair"
    run("synth", out, "--shape", "box", "-n", "800", "--rotation", "singular", "--shuffle", "--seed", "4",
        "--format", "ply", check_rc=0)
    truth = json.loads((out / "truth.json").read_text())
    d = json.loads(run("align", out / "source.ply", out / "target.ply", "-c", out / "correspondences.txt",
                       "--json", check_rc=0).stdout)
    assert np.allclose(d["matrix"], truth["matrix"], atol=1e-12)
    # the paper's method fails on this rotation; the default does not
    p = json.loads(run("align", out / "source.ply", out / "target.ply", "-c", out / "correspondences.txt",
                       "--method", "paper", "--json").stdout or "{}")
    if p:
        assert not np.allclose(p["matrix"], truth["matrix"], atol=1e-6)


def test_robust_tls_with_inliers_out(tmp_path):
    rng = np.random.default_rng(3)
    P = _cloud(400)
    Q = P @ R_TRUE.T + T_TRUE + 1e-3 * rng.normal(size=P.shape)
    out = rng.permutation(len(P))[:200]
    Q[out] = rng.uniform(-5, 5, size=(200, 3))
    np.save(tmp_path / "p.npy", P)
    np.save(tmp_path / "q.npy", Q)
    d = json.loads(run("align", tmp_path / "p.npy", tmp_path / "q.npy", "--robust", "tls", "--inliers-out",
                       tmp_path / "inl.txt", "--json", check_rc=0).stdout)
    assert rotation_error(np.array(d["rotation"]["matrix"])) < 1e-3
    assert d["robust"]["kernel"] == "tls" and d["robust"]["inliers"] == 200
    table = np.loadtxt(tmp_path / "inl.txt", skiprows=1, dtype=np.int64)
    assert table.shape == (400, 3)
    assert set(np.flatnonzero(table[:, 2] == 0)) == set(out.tolist())


def test_apply_json_and_text_round_trip(tmp_path):
    P = _cloud()
    np.save(tmp_path / "p.npy", P)
    np.save(tmp_path / "q.npy", P @ R_TRUE.T + T_TRUE)
    run("align", tmp_path / "p.npy", tmp_path / "q.npy", "-o", tmp_path / "t.json", "--matrix-out",
        tmp_path / "m.txt", check_rc=0)
    run("apply", tmp_path / "t.json", tmp_path / "p.npy", tmp_path / "a.npy", check_rc=0)
    assert np.abs(np.load(tmp_path / "a.npy") - (P @ R_TRUE.T + T_TRUE)).max() < 1e-12
    run("apply", tmp_path / "m.txt", tmp_path / "a.npy", tmp_path / "b.ply", "--invert", check_rc=0)
    assert np.abs(io.load(tmp_path / "b.ply").points - P).max() < 1e-12
    assert_one_line_error(run("apply", tmp_path / "p.npy", tmp_path / "p.npy", tmp_path / "c.npy"), 1, "p.npy")


def test_demo_writes_everything(tmp_path):
    proc = run("demo", tmp_path / "demo", check_rc=0)
    assert "truth" in proc.stdout and "error" in proc.stdout and "rerun" in proc.stdout
    for name in ("source.ply", "target.ply", "truth.json", "transform.json", "matrix.txt", "aligned.ply",
                 "alignment.rrd"):
        assert (tmp_path / "demo" / name).is_file(), name
    truth = json.loads((tmp_path / "demo" / "truth.json").read_text())
    got = json.loads((tmp_path / "demo" / "transform.json").read_text())
    assert np.allclose(got["matrix"], truth["matrix"], atol=1e-3)


# --- failing well ----------------------------------------------------------------------------------

@pytest.fixture
def pair(tmp_path):
    P = _cloud(50)
    np.save(tmp_path / "p.npy", P)
    np.save(tmp_path / "q.npy", P @ R_TRUE.T + T_TRUE)
    return tmp_path / "p.npy", tmp_path / "q.npy"


def test_missing_file(pair, tmp_path):
    assert_one_line_error(run("align", tmp_path / "nope.ply", pair[1]), 1, "nope.ply")


def test_unsupported_extension(pair, tmp_path):
    (tmp_path / "x.abc").write_text("1 2 3\n")
    assert_one_line_error(run("align", tmp_path / "x.abc", pair[1]), 1, "x.abc", ".ply")


@needs_realdata
@pytest.mark.parametrize("name", ["trimesh/empty.ply", "trimesh/ply_empty_header.ply"])
def test_empty_and_header_only_ply(pair, name):
    assert_one_line_error(run("align", REALDATA / name, pair[1]), 1, name.split("/")[1])


@needs_realdata
def test_truncated_ply(pair, tmp_path):
    raw = (REALDATA / "trimesh" / "bunny.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(raw[: len(raw) // 2])
    assert_one_line_error(run("align", tmp_path / "cut.ply", pair[1]), 1, "cut.ply")


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".obj", ".npy", ".stl"])
def test_garbage_bytes(pair, tmp_path, suffix):
    (tmp_path / f"junk{suffix}").write_bytes(bytes(range(256)) * 7)
    assert_one_line_error(run("align", tmp_path / f"junk{suffix}", pair[1]), 1, f"junk{suffix}")


def test_mismatched_counts(pair, tmp_path):
    np.save(tmp_path / "short.npy", _cloud(49))
    assert_one_line_error(run("align", pair[0], tmp_path / "short.npy"), 1, "50 points", "49")


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nonfinite(pair, tmp_path, bad):
    Q = np.load(pair[1])
    Q[[7, 9]] = bad
    np.save(tmp_path / "bad.npy", Q)
    assert_one_line_error(run("align", pair[0], tmp_path / "bad.npy"), 1, "bad.npy", "2 of", "point 7")


def test_correspondence_index_out_of_range(pair, tmp_path):
    (tmp_path / "c.txt").write_text("source_index target_index\n0 0\n1 1\n2 50\n")
    assert_one_line_error(run("align", *pair, "-c", tmp_path / "c.txt"), 1, "c.txt", "line 4")


def test_negative_weight(pair, tmp_path):
    w = np.ones(50)
    w[3] = -1
    np.savetxt(tmp_path / "w.txt", w)
    assert_one_line_error(run("align", *pair, "-w", tmp_path / "w.txt"), 1, "w.txt")


def test_pickled_npy_is_refused(pair, tmp_path):
    with open(tmp_path / "evil.npy", "wb") as fh:
        np.save(fh, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    assert_one_line_error(run("align", tmp_path / "evil.npy", pair[1]), 1, "evil.npy")
    assert pickle  # the stdlib module is what np.save used


def test_collinear_points_exit_3_or_allowed(tmp_path):
    t = np.linspace(-1, 1, 20)[:, None]
    P = t * [1.0, 2.0, 3.0]
    np.save(tmp_path / "p.npy", P)
    np.save(tmp_path / "q.npy", P @ R_TRUE.T + T_TRUE)
    assert_one_line_error(run("align", tmp_path / "p.npy", tmp_path / "q.npy", "-o", tmp_path / "o.json"), 3,
                          "collinear", "--allow-degenerate")
    assert not (tmp_path / "o.json").exists()
    proc = run("align", tmp_path / "p.npy", tmp_path / "q.npy", "--allow-degenerate", "--json", check_rc=0)
    d = json.loads(proc.stdout)
    assert d["diagnostics"]["degeneracy"] < 1e-10 and not d["diagnostics"]["well_determined"]
    assert d["metrics"]["rmse"] < 1e-12            # one optimal rotation
    assert "not determined" in proc.stderr


def test_output_folder_missing(pair, tmp_path):
    assert_one_line_error(run("align", *pair, "-o", tmp_path / "no" / "o.json"), 2, "--output", "does not exist")


def test_output_equal_to_an_input_is_refused_and_input_untouched(pair):
    before = pair[1].read_bytes()
    assert_one_line_error(run("align", *pair, "--aligned", pair[1]), 2, "--aligned", "input")
    assert pair[1].read_bytes() == before


def test_unknown_option_is_a_usage_error(pair):
    assert_one_line_error(run("align", *pair, "--frobnicate"), 2, "--frobnicate")


def test_failed_run_leaves_existing_outputs_untouched(tmp_path):
    t = np.linspace(-1, 1, 20)[:, None] * [1.0, 2.0, 3.0]
    np.save(tmp_path / "p.npy", t)
    np.save(tmp_path / "q.npy", t + 1)
    (tmp_path / "o.json").write_text("keep me")
    (tmp_path / "m.txt").write_text("keep me too")
    proc = run("align", tmp_path / "p.npy", tmp_path / "q.npy", "-o", tmp_path / "o.json", "--matrix-out",
               tmp_path / "m.txt", "--rerun", tmp_path / "r.rrd")
    assert proc.returncode == 3
    assert (tmp_path / "o.json").read_text() == "keep me" and (tmp_path / "m.txt").read_text() == "keep me too"
    assert not (tmp_path / "r.rrd").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.txt", "o.json", "p.npy", "q.npy"]


def test_debug_shows_traceback(pair, tmp_path):
    proc = run("--debug", "align", tmp_path / "nope.ply", pair[1])
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_everything_but_bench_works_without_open3d(pair, tmp_path):
    """Guards the promise that open3d is needed only by the benchmarks: with an open3d that fails to
    import (as on a machine without libusb), align, apply and the recording still work."""
    shadow = tmp_path / "shadow"
    shadow.mkdir()
    (shadow / "open3d.py").write_text("raise ImportError('libusb-1.0.so.0: cannot open shared object file')\n")
    env = dict(os.environ, CI="1", PYTHONPATH=str(shadow))
    proc = subprocess.run([EXE, "align", *map(str, pair), "--rerun", str(tmp_path / "r.rrd"), "-o",
                           str(tmp_path / "t.json")], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    proc = subprocess.run([sys.executable, "-c", "import open3d"], capture_output=True, text=True, env=env)
    assert "libusb" in proc.stderr                       # the shadow really is in the way
    code = "from bench import _open3d; print(_open3d())"
    bench_env = dict(env, PYTHONPATH=os.pathsep.join([str(shadow), str(ROOT / "benchmarks")]))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=bench_env, timeout=300)
    assert proc.stdout.strip() == "None" and "apt-get install libusb-1.0-0" in proc.stderr


# --- exit codes and messages as the README states them -------------------------------------------

def test_no_subcommand_prints_the_help_readably():
    """Guards `rotorreg` alone: the whole help was squashed into one 'error:' line."""
    proc = run()
    assert proc.returncode == 2
    assert proc.stdout.startswith("Usage: rotorreg") and "\n  align" in proc.stdout and "error" not in proc.stderr


@pytest.mark.parametrize("which", ["source", "correspondences", "transform"])
def test_a_directory_as_input_is_a_data_error_exit_1(pair, tmp_path, which):
    """Guards the README's exit codes: an unreadable input or a directory gave 2 (click's check)."""
    folder = tmp_path / "adir"
    folder.mkdir()
    if which == "source":
        proc = run("align", folder, pair[1])
    elif which == "correspondences":
        proc = run("align", *pair, "-c", folder)
    else:
        proc = run("apply", folder, pair[0], tmp_path / "o.ply")
    assert proc.returncode == 1, proc.stderr
    assert f"{folder}: is a directory" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0"])
def test_bad_inlier_thresholds_are_usage_errors(pair, value):
    """Guards consistency: nan gave 1 and -1 gave 2; every bad value of an option is a usage error."""
    proc = run("align", *pair, "--robust", "tls", "--inlier-threshold", value)
    assert proc.returncode == 2 and "--inlier-threshold" in proc.stderr


def test_apply_of_a_device_as_transform_is_refused_at_once(pair, tmp_path):
    """Guards unbounded reads: `rotorreg apply /dev/zero s.ply o.ply` grew to 3.7 GiB."""
    proc = run("apply", "/dev/zero", pair[0], tmp_path / "o.ply")
    assert proc.returncode == 1 and "/dev/zero: is not a regular file" in proc.stderr
    assert not (tmp_path / "o.ply").exists()


def test_values_beyond_float_range_are_reported_without_python_warnings(tmp_path):
    """Guards warning text on stderr: a PLY float of 1e39 printed numpy's multi-line cast warning, and
    `apply` of a transform to such a point another one from the matrix product."""
    ply = tmp_path / "big.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n1e39 0 0\n0 1 0\n0 0 1\n1 1 1\n")
    proc = run("align", ply, ply)
    assert proc.returncode == 1 and "NaN or Inf" in proc.stderr
    assert "Warning" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    (tmp_path / "m.txt").write_text("0 -1 0 1\n1 0 0 2\n0 0 1 3\n0 0 0 1\n")
    proc = run("apply", tmp_path / "m.txt", ply, tmp_path / "o.ply")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


# --- raw reader errors: each a file built here, through the real executable ----------------------------

def _pcd(data: str, size="4 4 4", kind="F", body=b""):
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE {size}\nTYPE {kind} {kind} {kind}\nCOUNT 1 1 1\n"
            f"WIDTH 20\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 20\nDATA {data}\n")
    return head.encode() + body


def _glb(accessors, views=None, buffer_length=240, primitive=None):
    import struct

    pos = np.random.default_rng(0).normal(size=(20, 3)).astype("<f4").tobytes()
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [primitive or {"attributes": {"POSITION": 0}, "mode": 0}]}],
           "accessors": accessors, "bufferViews": views or [{"buffer": 0, "byteLength": len(pos)}],
           "buffers": [{"byteLength": buffer_length}]}
    j = json.dumps(doc).encode()
    j += b" " * (-len(j) % 4)
    body = struct.pack("<I4s", len(j), b"JSON") + j + struct.pack("<I4s", len(pos), b"BIN\0") + pos
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


_VEC3 = {"bufferView": 0, "componentType": 5126, "count": 20, "type": "VEC3"}
RAW_READER_CASES = [
    # the three: a PCD compressed size cut off (TypeError), an unknown PCD type (KeyError), a glTF count
    ("compressed-size-missing.pcd", _pcd("binary_compressed", body=b"\x05\x00"), "compressed data block is missing"),
    ("compressed-size-beyond.pcd", _pcd("binary_compressed", body=b"\xe8\x03\x00\x00\xf0\x00\x00\x00" + b"\0" * 10),
     "expected 1000 compressed bytes"),
    ("float3.pcd", _pcd("binary", size="3 3 3", body=b"\0" * 180), "TYPE 'F' SIZE 3"),
    ("unsigned3.pcd", _pcd("ascii", size="3 3 3", kind="U", body=b"1 2 3\n" * 20), "TYPE 'U' SIZE 3"),
    ("count-beyond-view.glb", _glb([dict(_VEC3, count=200)]), "200 VEC3 items need 2400 bytes"),
    ("view-beyond-buffer.glb", _glb([_VEC3], views=[{"buffer": 0, "byteLength": 10000}], buffer_length=10000),
     "declares 10000 bytes, the file holds 240"),
    ("position-vec2.glb", _glb([dict(_VEC3, type="VEC2")]), "POSITION is a VEC2 accessor"),
    ("indices-7.glb", _glb([_VEC3, {"bufferView": 0, "componentType": 5125, "count": 7, "type": "SCALAR"}],
                           primitive={"attributes": {"POSITION": 0}, "indices": 1}), "7 triangle indices"),
    ("zeros-1e10.glb", _glb([_VEC3, {"componentType": 5126, "count": 10**10, "type": "MAT4"}]),
     "10000000000 MAT4 items without a buffer view"),
]


@pytest.mark.parametrize("name, data, words", RAW_READER_CASES, ids=[c[0] for c in RAW_READER_CASES])
def test_raw_reader_errors_become_one_line_errors_naming_the_file(tmp_path, name, data, words):
    """Guards the raw library errors of the issue: "TypeError: object of type 'NoneType' has no len()" (PCD
    compressed size), "KeyError: ('F', 3)" (PCD), "AssertionError" (glTF count), and the glTF cases found with
    them (an "internal error: ValueError" for a VEC2 POSITION; a MemoryError for 10^10 buffer-less zeros)."""
    bad = tmp_path / name
    bad.write_bytes(data)
    io.save(tmp_path / "t.ply", np.random.default_rng(0).normal(size=(20, 3)))
    proc = run("align", bad, tmp_path / "t.ply", "--json")
    assert_one_line_error(proc, 1, str(bad), words)
    for raw in ("TypeError", "KeyError", "AssertionError", "ValueError", "MemoryError", "internal error"):
        assert raw not in proc.stderr, proc.stderr
