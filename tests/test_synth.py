"""rotorreg_synth: synthetic pairs have exactly the advertised ground truth, and write_pair round-trips."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

import rotorreg
from rotorreg import InputError, Transform, UsageError
from rotorreg.transform import matrix_to_quaternion
from rotorreg_synth import (
    MESH_SHAPES,
    POINT_SHAPES,
    ROTATION_PRESETS,
    SHAPES,
    Pair,
    make_pair,
    singular_angle_deg,
    singular_residual,
    truth_dict,
    write_pair,
)

HAVE_IO = importlib.util.find_spec("rotorreg.io") is not None
needs_io = pytest.mark.skipif(not HAVE_IO, reason="rotorreg.io is not written yet (write_pair saves through it)")

SEEDS = (0, 1, 2, 3, 4)


def _rel_err(a, b) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _rot_angle(R1, R2) -> float:
    """Angle (rad) of R1ᵀR2, accurate for small angles (from the quaternion, not the trace)."""
    q = matrix_to_quaternion(R1.T @ R2)
    return 2.0 * math.atan2(float(np.linalg.norm(q[1:])), float(q[0]))


def _assert_rotation(R):
    assert R.shape == (3, 3)
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-15 * 8
    assert abs(np.linalg.det(R) - 1.0) < 1e-14


# --------------------------------------------------------------------------------------------------
# API, determinism
# --------------------------------------------------------------------------------------------------
def test_advertised_names():
    assert SHAPES == MESH_SHAPES + POINT_SHAPES
    assert set(SHAPES) >= {"torus", "box", "sphere", "knot", "blob", "plane", "line"}
    assert ROTATION_PRESETS == ("random", "identity", "half-turn", "singular", "singular-near")


@pytest.mark.parametrize("shape", SHAPES)
def test_deterministic_given_seed(shape):
    kw = dict(n=300, noise=0.01, outliers=0.1, shuffle=True, scale=1.5)
    a, b = make_pair(shape, seed=7, **kw), make_pair(shape, seed=7, **kw)
    for name in ("source", "target", "faces", "target_faces", "correspondences", "inliers"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None and y is None) or np.array_equal(x, y), name
    assert np.array_equal(a.transform.matrix, b.transform.matrix)
    assert a.params == b.params
    c = make_pair(shape, seed=8, **kw)
    assert not np.array_equal(a.target, c.target)
    assert not np.array_equal(a.transform.matrix, c.transform.matrix)


def test_random_streams_are_independent():
    """Adding noise, outliers or a shuffle changes nothing else for the same seed."""
    base = make_pair("blob", n=200, seed=11)
    other = make_pair("blob", n=200, seed=11, noise=0.05, outliers=0.2, shuffle=True)
    assert np.array_equal(base.source, other.source)
    assert np.array_equal(base.transform.matrix, other.transform.matrix)
    # singular-near is a tiny step away from the singular rotation of the same seed
    s, near = make_pair("box", rotation="singular", seed=5), make_pair("box", rotation="singular-near", seed=5)
    assert near.params["singular_base_wxyz"] == s.transform.quaternion.tolist()


def test_types_and_params_are_json_ready():
    p = make_pair("torus", n=500, noise=0.01, outliers=0.05, shuffle=True, seed=3)
    assert isinstance(p, Pair)
    assert p.source.dtype == np.float64 and p.target.dtype == np.float64
    assert p.source.shape == p.target.shape == (p.n, 3)
    assert p.faces.dtype == np.int64 and p.target_faces.dtype == np.int64
    assert p.correspondences.dtype == np.int64 and p.correspondences.shape == (p.n, 2)
    assert p.inliers.dtype == bool and p.inliers.shape == (p.n,)
    assert json.loads(json.dumps(p.params, allow_nan=False)) == p.params
    for key in ("shape", "n", "n_points", "rotation", "angle_deg", "axis", "translation", "scale",
                "noise", "noise_sigma", "outliers", "n_outliers", "shuffle", "seed"):
        assert key in p.params, key
    assert p.params["n_points"] == p.n and p.params["n"] == 500 and p.params["seed"] == 3


# --------------------------------------------------------------------------------------------------
# shapes
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 7, 500, 2000])
@pytest.mark.parametrize("shape", POINT_SHAPES)
def test_point_shapes_have_exactly_n_points(shape, n):
    p = make_pair(shape, n=n, seed=1)
    assert p.source.shape == (n, 3) and p.faces is None and p.target_faces is None
    assert np.isfinite(p.source).all()


def test_plane_and_line_are_exactly_degenerate():
    plane, line = make_pair("plane", n=400).source, make_pair("line", n=400).source
    assert np.all(plane[:, 2] == 0.0) and np.ptp(plane[:, 0]) > 1 and np.ptp(plane[:, 1]) > 0.5
    assert np.all(line[:, 1:] == 0.0) and np.ptp(line[:, 0]) > 1


@pytest.mark.parametrize("n", [100, 2000])
@pytest.mark.parametrize("shape", MESH_SHAPES)
def test_mesh_shapes_are_closed_meshes_of_about_n_vertices(shape, n):
    trimesh = pytest.importorskip("trimesh")
    p = make_pair(shape, n=n)
    assert abs(p.n - n) <= 0.1 * n and p.params["n_points"] == p.n
    assert p.faces.min() == 0 and p.faces.max() == p.n - 1
    assert len(np.unique(p.faces)) == p.n                  # every vertex is used
    assert len(np.unique(p.source, axis=0)) == p.n        # no duplicated vertices
    mesh = trimesh.Trimesh(p.source, p.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0                                  # outward normals
    assert mesh.area_faces.min() > 1e-8
    assert np.array_equal(make_pair(shape, n=n, seed=99).source, p.source)  # meshes ignore the seed


def test_mesh_resolution_is_clamped_for_tiny_n():
    for shape in MESH_SHAPES:
        p = make_pair(shape, n=1)
        assert p.n >= 8 and p.faces is not None


# --------------------------------------------------------------------------------------------------
# rotation presets
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("preset", ROTATION_PRESETS)
def test_presets_give_the_advertised_rotation(preset, seed):
    T = make_pair("blob", n=50, rotation=preset, seed=seed).transform
    R = T.rotation
    _assert_rotation(R)
    q_stored, q_matrix = T.quaternion, matrix_to_quaternion(R)
    assert np.abs(np.abs(q_stored @ q_matrix) - 1.0) < 1e-15 * 4   # quaternion and matrix agree
    _, angle = T.axis_angle
    if preset == "identity":
        assert np.array_equal(R, np.eye(3)) and angle == 0.0
    elif preset == "half-turn":
        assert abs(float(angle) - math.pi) < 1e-15
        assert abs(float(Transform(R, [0, 0, 0]).axis_angle[1]) - math.pi) < 1e-7  # from the matrix too
        assert np.abs(R @ R - np.eye(3)).max() < 1e-15 * 8
    elif preset == "singular":
        assert abs(singular_residual(q_stored)) < 1e-12
        assert abs(singular_residual(q_matrix)) < 1e-12      # what a consumer of the matrix sees
    elif preset == "singular-near":
        base = np.array(make_pair("blob", n=50, rotation="singular", seed=seed).transform.rotation)
        offset = _rot_angle(base, R)
        assert 0 < offset <= 1e-6
        assert offset == pytest.approx(make_pair("blob", n=50, rotation=preset, seed=seed).params["singular_offset_rad"], rel=1e-6)
        assert 1e-10 < abs(singular_residual(q_matrix)) <= 1e-6
    else:
        assert 0.0 < float(angle) <= math.pi


def test_random_rotations_cover_the_sphere():
    qs = np.array([make_pair("line", n=3, seed=s).transform.quaternion for s in range(200)])
    assert np.abs(qs[:, 1:].mean(axis=0)).max() < 0.1       # no preferred axis
    assert np.unique(np.round(qs, 6), axis=0).shape[0] == 200


def test_singular_with_axis_or_angle():
    T = make_pair("box", rotation="singular", axis=[1, 1, 1]).transform
    axis, angle = T.axis_angle
    assert math.degrees(angle) == pytest.approx(120.0, abs=1e-12)
    assert np.allclose(axis, np.ones(3) / math.sqrt(3), atol=1e-14)
    assert singular_angle_deg([1, 0, 0]) == pytest.approx(90.0, abs=1e-12)
    assert singular_angle_deg([1, -1, 1]) == pytest.approx(60.0, abs=1e-12)
    for seed in range(5):
        T = make_pair("box", rotation="singular", angle_deg=100.0, seed=seed).transform
        assert math.degrees(T.axis_angle[1]) == pytest.approx(100.0, abs=1e-10)
        assert abs(singular_residual(T.quaternion)) < 1e-12
    with pytest.raises(InputError, match="singular"):
        make_pair("box", rotation="singular", angle_deg=30.0)
    with pytest.raises(UsageError):
        make_pair("box", rotation="singular", angle_deg=90.0, axis=[1, 0, 0])


def test_random_preset_with_angle_and_axis():
    T = make_pair("box", angle_deg=30.0, axis=[0, 0, 2]).transform
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    assert np.allclose(T.rotation, [[c, -s, 0], [s, c, 0], [0, 0, 1]], rtol=0, atol=1e-15)
    T = make_pair("box", angle_deg=45.0, seed=4).transform
    assert math.degrees(T.axis_angle[1]) == pytest.approx(45.0, abs=1e-12)
    T = make_pair("box", rotation="half-turn", axis=[0, 1, 0]).transform
    assert np.allclose(T.rotation, np.diag([-1.0, 1.0, -1.0]), rtol=0, atol=1e-15)
    with pytest.raises(UsageError):
        make_pair("box", rotation="identity", angle_deg=10.0)
    with pytest.raises(UsageError):
        make_pair("box", rotation="half-turn", angle_deg=90.0)


# --------------------------------------------------------------------------------------------------
# the target
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("preset", ROTATION_PRESETS)
def test_noise_free_target_is_the_transformed_source(shape, preset):
    p = make_pair(shape, n=300, rotation=preset, scale=2.5, seed=2)
    T = p.transform
    expected = 2.5 * p.source @ T.rotation.T + T.translation
    assert _rel_err(p.target, expected) < 1e-12
    assert _rel_err(p.target, T.apply(p.source)) < 1e-12
    assert T.scale == 2.5
    assert np.array_equal(p.faces, p.target_faces) if p.faces is not None else p.target_faces is None
    assert p.inliers.all() and p.correspondences is None and p.params["noise_sigma"] == 0.0


def test_translation_given_and_default_size():
    p = make_pair("sphere", n=200, translation=[1.0, -2.0, 3.5])
    assert p.transform.translation.tolist() == [1.0, -2.0, 3.5]
    assert p.params["translation"] == [1.0, -2.0, 3.5]
    for seed in range(10):
        q = make_pair("sphere", n=200, seed=seed)
        size = q.params["rms_radius_source"]
        assert 0.5 * size - 1e-12 <= np.linalg.norm(q.transform.translation) <= 2.0 * size + 1e-12
        assert q.params["translation"] is None


def test_noise_has_the_requested_sigma():
    p = make_pair("blob", n=20000, noise=0.02, scale=3.0, seed=5)
    clean = p.transform.apply(p.source)
    c = clean - clean.mean(axis=0)
    sigma = 0.02 * math.sqrt((c * c).sum() / len(c))
    assert p.params["noise_sigma"] == pytest.approx(sigma, rel=1e-12)
    d = p.target - clean
    assert d.std(axis=0) == pytest.approx([sigma] * 3, rel=0.05)
    assert np.abs(d.mean(axis=0)).max() < 5 * sigma / math.sqrt(len(d))


@pytest.mark.parametrize("shape", ["knot", "blob"])
def test_shuffle_correspondences_reconstruct_the_pairs(shape):
    p = make_pair(shape, n=400, shuffle=True, seed=9)
    corr = p.correspondences
    assert np.array_equal(corr[:, 0], np.arange(p.n))
    assert np.array_equal(np.sort(corr[:, 1]), np.arange(p.n))       # a permutation
    assert not np.array_equal(corr[:, 1], np.arange(p.n))
    assert _rel_err(p.target[corr[:, 1]], p.transform.apply(p.source[corr[:, 0]])) < 1e-12
    assert np.array_equal(p.matched_target(), p.target[corr[:, 1]])
    unshuffled = make_pair(shape, n=400, seed=9)
    assert np.array_equal(p.matched_target(), unshuffled.target)
    if p.faces is not None:   # the same triangles, in target indices
        assert _rel_err(p.target[p.target_faces], p.transform.apply(p.source[p.faces])) < 1e-12


@pytest.mark.parametrize("fraction", [0.0, 0.013, 0.1, 0.5, 1.0])
@pytest.mark.parametrize("shuffle", [False, True])
def test_outlier_fraction_is_honoured(fraction, shuffle):
    n = 1000
    p = make_pair("box", n=n, outliers=fraction, shuffle=shuffle, seed=4)
    k = int(math.floor(fraction * p.n + 0.5))
    assert (~p.inliers).sum() == k == p.params["n_outliers"]
    clean = p.transform.apply(p.source)
    matched = p.matched_target()
    assert np.array_equal(matched[p.inliers], clean[p.inliers])
    lo, hi = clean.min(axis=0), clean.max(axis=0)
    centre, half = (lo + hi) / 2, 0.75 * (hi - lo)
    out = matched[~p.inliers]
    assert np.all(np.abs(out - centre) <= half * (1 + 1e-12))
    if k >= 10:   # replaced, not left in place, and spread over the inflated box
        assert np.linalg.norm(out - clean[~p.inliers], axis=1).min() > 0
        assert np.all(np.ptp(out, axis=0) > 0.8 * (hi - lo))
    np.testing.assert_array_equal(p.outlier_indices, np.flatnonzero(~p.inliers))


@pytest.mark.parametrize(
    "kwargs, error",
    [
        (dict(shape="cube"), InputError),
        (dict(rotation="spin"), InputError),
        (dict(n=0), InputError),
        (dict(n=2.5), InputError),
        (dict(seed=-1), InputError),
        (dict(scale=0.0), InputError),
        (dict(scale=float("nan")), InputError),
        (dict(noise=-0.1), InputError),
        (dict(outliers=1.5), InputError),
        (dict(translation=[1, 2]), InputError),
        (dict(axis=[0, 0, 0]), InputError),
        (dict(shuffle="yes"), InputError),
        (dict(rotation="identity", axis=[1, 0, 0]), UsageError),
    ],
)
def test_bad_options_raise(kwargs, error):
    with pytest.raises(error):
        make_pair(**kwargs)


def test_register_recovers_the_truth():
    """Contract with the library: the truth is T_target_source in rotorreg's own convention."""
    for preset in ROTATION_PRESETS:
        p = make_pair("knot", n=500, rotation=preset, scale=0.7, shuffle=True, seed=1)
        res = rotorreg.register(p.source, p.matched_target(), scale=True)
        assert _rel_err(res.matrix, p.transform.matrix) < 1e-12, preset


# --------------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------------
def test_truth_dict_schema_without_files():
    p = make_pair("blob", n=100, outliers=0.1, shuffle=True, seed=2)
    d = truth_dict(p, {"source": "s.ply", "target": "t.ply", "correspondences": "c.txt"})
    assert set(p.transform.to_dict()) <= set(d)
    assert d["source"] == {"path": "s.ply", "points": 100} and d["target"] == {"path": "t.ply", "points": 100}
    assert d["correspondences"] == "c.txt" and d["rotorreg_version"] == rotorreg.__version__
    assert d["generator"] == p.params and d["generator"]["rotation"] == "random"
    assert d["outliers"]["count"] == 10 and d["outliers"]["source_indices"] == p.outlier_indices.tolist()
    tgt = sorted(int(j) for j in p.correspondences[~p.inliers, 1])
    assert d["outliers"]["target_indices"] == tgt
    back = json.loads(json.dumps(d, allow_nan=False))
    assert back["matrix"] == p.transform.matrix.tolist()      # full float precision
    # from_matrix divides the block by cbrt(det) even when it rounds the scale to 1: a few ulps
    assert np.abs(Transform.from_dict(back).matrix - p.transform.matrix).max() <= 1e-15


@needs_io
@pytest.mark.parametrize("shuffle", [False, True])
@pytest.mark.parametrize("fmt", ["ply", "npy", "xyz", "obj", "off"])
def test_write_pair_round_trips(tmp_path, fmt, shuffle):
    from rotorreg import io as rio

    p = make_pair("torus", n=300, rotation="singular", noise=0.01, outliers=0.05, shuffle=shuffle,
                  scale=1.25, seed=6)
    paths = write_pair(p, tmp_path / "out", fmt=fmt, prefix="t1_")
    assert paths["source"].endswith(f"t1_source.{fmt}") and paths["truth"].endswith("t1_truth.json")
    src, tgt = rio.load(paths["source"]), rio.load(paths["target"])
    assert np.array_equal(src.points, p.source) and np.array_equal(tgt.points, p.target)
    if fmt in ("ply", "obj", "off"):
        assert np.array_equal(src.faces, p.faces) and np.array_equal(tgt.faces, p.target_faces)
    else:
        assert src.faces is None
    with open(paths["truth"], encoding="utf-8") as f:
        truth = json.load(f)
    T = Transform.from_dict(truth)
    assert np.abs(T.matrix - p.transform.matrix).max() <= 1e-15
    assert truth["scale"] == 1.25 and T.scale == pytest.approx(1.25, rel=1e-15)
    assert truth["matrix"] == p.transform.matrix.tolist()
    assert truth["rotation"]["quaternion_wxyz"] == p.transform.quaternion.tolist()
    assert abs(singular_residual(np.array(truth["rotation"]["quaternion_wxyz"]))) < 1e-12
    assert truth["source"] == {"path": paths["source"], "points": p.n}
    assert truth["target"] == {"path": paths["target"], "points": p.n}
    assert truth["generator"]["shuffle"] is shuffle and truth["generator"]["seed"] == 6
    assert truth["outliers"]["count"] == (~p.inliers).sum()
    if shuffle:
        assert truth["correspondences"] == paths["correspondences"]
        with open(paths["correspondences"], encoding="utf-8") as f:
            assert f.readline() == "source_index target_index\n"
        table = np.loadtxt(paths["correspondences"], dtype=np.int64, skiprows=1)
        assert np.array_equal(table, p.correspondences)
        si, ti, w = rio.load_correspondences(paths["correspondences"], p.n, p.n)
        assert np.array_equal(si, p.correspondences[:, 0]) and np.array_equal(ti, p.correspondences[:, 1])
        assert w is None
    else:
        assert paths["correspondences"] is None and truth["correspondences"] is None
        assert not (tmp_path / "out" / "t1_correspondences.txt").exists()


@needs_io
def test_write_pair_point_cloud_and_bad_format(tmp_path):
    from rotorreg import io as rio

    p = make_pair("plane", n=50, seed=1)
    paths = write_pair(p, tmp_path, fmt="ply")
    g = rio.load(paths["target"])
    assert g.faces is None and np.array_equal(g.points, p.target)
    with pytest.raises(InputError, match="fmt"):
        write_pair(p, tmp_path, fmt="vtk")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["source.ply", "target.ply", "truth.json"]


# --- the command's failures: option names, nothing left behind, nothing replaced -------------------

def _run_cli(*args):
    import os
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).with_name("rotorreg"))
    return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, CI="1"))


@pytest.mark.parametrize("args,words", [
    (["--format", "foo"], "--format"), (["--angle", "30", "--axis", "0", "0", "0"], "--axis"),
    (["-n", "1000000000"], "--points"),
])
def test_synth_errors_name_the_option_and_leave_no_folder(tmp_path, args, words):
    """Guards `synth` messages naming internal parameters (`fmt`, `angle_deg`) and the empty OUTDIR a
    failed run left behind."""
    out = tmp_path / "out"
    proc = _run_cli("synth", out, *args)
    assert proc.returncode == 2 and words in proc.stderr and "`" not in proc.stderr, proc.stderr
    assert not out.exists()


def test_synth_does_not_replace_an_earlier_pair_without_force(tmp_path):
    out = tmp_path / "out"
    assert _run_cli("synth", out, "-n", "50").returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    proc = _run_cli("synth", out, "-n", "60")
    assert proc.returncode == 2 and "--force" in proc.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert _run_cli("synth", out, "-n", "60", "--force").returncode == 0
    assert {p.name: p.read_bytes() for p in out.iterdir()} != before
