"""``--refine icp`` / ``icp-plane``: a coarse alignment from four hand-picked-like landmark pairs, refined by
Open3D's ICP on all points of two partial, noisy scans (different samples, 60–80% overlap) of a real mesh.

The scans are written with Open3D's own writer; the landmark pairs are indices of the scan points nearest
to four picked surface locations, with a picking error of 0.5% of the model size (as a user clicking).
"""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import oracles as O
import pytest

import rotorreg
from rotorreg import io
from rotorreg.refine import refine_icp

EXE = str(Path(sys.executable).with_name("rotorreg"))
REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
BUNNY = REALDATA / "trimesh" / "bunny.ply"
needs_bunny = pytest.mark.skipif(not BUNNY.is_file(), reason=f"real mesh {BUNNY} is absent")

R_TRUE = O.quat_to_matrix(O.axis_angle_quat((0.2, 1.0, 0.3), 0.7))
T_TRUE = np.array([0.05, -0.02, 0.1])


@functools.lru_cache(maxsize=2)
def _scans(seed=0, n=20000):
    """Two partial noisy scans of the bunny (A in its frame, B moved by the truth) and 4 landmark pairs."""
    import trimesh

    mesh = trimesh.load(BUNNY)
    size = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    rng = np.random.default_rng(seed)
    A, _ = trimesh.sample.sample_surface(mesh, n, seed=seed + 1)
    B, _ = trimesh.sample.sample_surface(mesh, n, seed=seed + 2)
    x = mesh.vertices[:, 0]
    lo, hi = np.quantile(x, [0.2, 0.8])
    A, B = A[A[:, 0] < hi], B[B[:, 0] > lo]
    A = A + 1e-3 * size * rng.normal(size=A.shape)
    B0 = B + 1e-3 * size * rng.normal(size=B.shape)
    overlap = (float((A[:, 0] > lo).mean()), float((B0[:, 0] < hi).mean()))
    V = mesh.vertices[(x > lo + 0.1 * (hi - lo)) & (x < hi - 0.1 * (hi - lo))]
    picks = V[rng.choice(len(V), 4, replace=False)]
    clicked_a = picks + 0.005 * size * rng.normal(size=picks.shape)
    clicked_b = picks + 0.005 * size * rng.normal(size=picks.shape)
    ia = [int(np.argmin(np.linalg.norm(A - p, axis=1))) for p in clicked_a]
    ib = [int(np.argmin(np.linalg.norm(B0 - p, axis=1))) for p in clicked_b]
    return A, B0 @ R_TRUE.T + T_TRUE, np.array([ia, ib]).T, overlap


@needs_bunny
@pytest.mark.parametrize("mode", ["icp", "icp-plane"])
def test_refine_reaches_1e3_rad_from_four_landmarks(mode):
    A, B, pairs, overlap = _scans()
    assert all(0.6 <= f <= 0.8 for f in overlap)
    initial = rotorreg.register(A[pairs[:, 0]], B[pairs[:, 1]])
    err0 = O.rot_error(initial.rotation, R_TRUE)
    assert 3e-3 <= err0 <= 0.1                                # a coarse start, ~1e-2 rad
    res, info, T = refine_icp(A, B, initial, mode=mode, initial_rmse=initial.rmse)
    err = O.rot_error(res.rotation, R_TRUE)
    assert err <= 1e-3, (err0, err, info)
    # point to point the final fit is ICP's own fixpoint; point to plane the same pairs fitted point to point
    assert O.rot_error(T[:3, :3], res.rotation) <= (1e-4 if mode == "icp" else 3e-4)
    assert info["iterations"] >= len(info["stages"]) >= 2 and 0.3 <= info["fitness"] <= 0.9
    assert res.n == info["correspondences"] and res.certified


@needs_bunny
def test_cli_refine_end_to_end(tmp_path):
    import open3d as o3d

    A, B, pairs, _ = _scans(seed=1)
    o3d.io.write_point_cloud(str(tmp_path / "a.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(A)))
    o3d.io.write_point_cloud(str(tmp_path / "b.pcd"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(B)))
    np.savetxt(tmp_path / "pairs.txt", pairs, fmt="%d")
    proc = subprocess.run([EXE, "align", tmp_path / "a.ply", tmp_path / "b.pcd", "-c", tmp_path / "pairs.txt",
                           "--refine", "icp-plane", "-o", tmp_path / "t.json", "--aligned", tmp_path / "al.ply"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    d = json.loads((tmp_path / "t.json").read_text())
    R = np.array(d["rotation"]["matrix"])
    R0 = np.array(d["refine"]["initial"]["rotation"]["matrix"])
    assert O.rot_error(R, R_TRUE) <= 1e-3 < O.rot_error(R0, R_TRUE)
    ref = d["refine"]
    assert ref["mode"] == "icp-plane" and ref["iterations"] > 0 and ref["normals"].startswith("estimated")
    assert 0 < ref["fitness"] <= 1 and ref["inlier_rmse"] > 0 and ref["initial"]["metrics"]["n"] == 4
    assert d["metrics"]["n"] == ref["correspondences"] and d["diagnostics"]["certified"] is True
    assert d["uncertainty"]["rotation_deg"]["worst"] > 0
    assert "refined      icp-plane" in proc.stdout and "initial" in proc.stdout
    assert len(io.load(tmp_path / "al.ply").points) == len(A)


def _terrain(rng, n):
    xy = rng.uniform(-1, 1, size=(n, 2))
    z = 0.3 * np.sin(3 * xy[:, 0]) * np.cos(2 * xy[:, 1]) + 0.2 * xy[:, 0] ** 2
    return np.c_[xy, z]


def test_refine_on_a_synthetic_surface_and_three_pairs():
    """No shared data needed: two samples of a height field, three exact landmark pairs with 2% error."""
    rng = np.random.default_rng(3)
    A = _terrain(rng, 6000)
    B = _terrain(rng, 6000) @ R_TRUE.T + T_TRUE
    picks = _terrain(rng, 3)
    Pa = picks + 0.02 * rng.normal(size=(3, 3))
    initial = rotorreg.register(Pa, picks @ R_TRUE.T + T_TRUE)
    res, info, _ = refine_icp(A, B, initial, mode="icp-plane", initial_rmse=initial.rmse)
    assert O.rot_error(res.rotation, R_TRUE) < O.rot_error(initial.rotation, R_TRUE) / 5
    fixed, info2, _ = refine_icp(A, B, initial, mode="icp", max_distance=0.2)
    assert info2["max_distance_given"] and info2["stages"] == [0.2]


def test_refine_usage_errors(tmp_path):
    rng = np.random.default_rng(4)
    P = rng.normal(size=(30, 3))
    io.save(tmp_path / "a.xyz", P)
    io.save(tmp_path / "b.xyz", P + 1.0)
    for extra, needle in ((["--refine-max-distance", "0.1"], "--refine-max-distance needs --refine"),
                          (["--refine", "icp", "--scale"], "--scale")):
        proc = subprocess.run([EXE, "align", tmp_path / "a.xyz", tmp_path / "b.xyz", *extra],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_missing_open3d_is_a_one_line_hint(tmp_path):
    code = ("import sys; sys.modules['open3d'] = None\n"
            "import numpy as np, rotorreg\nfrom rotorreg.refine import refine_icp\n"
            "P = np.random.default_rng(0).normal(size=(10, 3))\n"
            "try:\n    refine_icp(P, P, rotorreg.register(P, P))\n"
            "except rotorreg.RotorregError as e:\n    print(type(e).__name__, e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120).stdout
    assert out.startswith("UsageError") and "pip install 'rotorreg[icp]'" in out
