"""rotorreg.recording: real .rrd files, checked with the `rerun` CLI and read back with rerun.chunk."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from rotorreg import DependencyError, FileError, InputError, Transform
from rotorreg.recording import (
    NAN_COLOR,
    NullRecording,
    Recording,
    log_alignment,
    open_recording,
    residual_colors,
)
from rotorreg.transform import quaternion_to_matrix

pytest.importorskip("rerun")

RERUN_CLI = Path(sys.executable).parent / "rerun"


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------
def _cli_env() -> dict:
    env = dict(os.environ)
    env["CI"] = "1"  # the rerun CLI does not send analytics on CI
    env["TELEMETRY_ENABLED"] = "false"
    env.pop("RERUN", None)
    return env


def rrd_verify(path) -> subprocess.CompletedProcess:
    """``rerun rrd verify PATH`` (footers checked by default).

    Its exit code alone is not enough: on an empty or non-RRD file rerun 0.41 exits 0 with
    "0 files verified without error.", so callers also check the count it reports on stderr.
    """
    if not RERUN_CLI.exists():
        pytest.skip(f"no rerun executable at {RERUN_CLI}")
    return subprocess.run([str(RERUN_CLI), "rrd", "verify", str(path)], env=_cli_env(),
                          capture_output=True, text=True, timeout=60)


def assert_verified(path) -> None:
    res = rrd_verify(path)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 file verified without error" in res.stdout + res.stderr, res.stdout + res.stderr


def read_rrd(path) -> dict:
    """``{entity_path: {component: value of the (single, static) row}}`` of the data recording."""
    from rerun.chunk import RrdReader

    out: dict = {}
    for chunk in RrdReader(path).stream().to_chunks():
        rows = chunk.to_record_batch().to_pylist()
        assert chunk.is_static and len(rows) == 1, chunk.entity_path
        comp = {k: v for k, v in rows[0].items() if not k.startswith("rerun.controls")}
        out.setdefault(chunk.entity_path.lstrip("/"), {}).update(comp)
    out.pop("__properties", None)
    return out


def rotation(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return quaternion_to_matrix(np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis])


@pytest.fixture(scope="module")
def known():
    T = Transform(rotation([1.0, -2.0, 0.5], 0.7), [0.3, -1.2, 2.5])
    rng = np.random.default_rng(42)
    source = rng.normal(size=(5000, 3))
    target = T.apply(source) + 0.01 * rng.normal(size=source.shape)
    return T, source, target


def box():
    v = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 2.0) for z in (0.0, 0.5)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


# --------------------------------------------------------------------------------------------------
# real recordings
# --------------------------------------------------------------------------------------------------
def test_point_cloud_alignment_recording(tmp_path, known):
    T, source, target = known
    path = tmp_path / "align.rrd"
    with open_recording(path) as rec:
        assert isinstance(rec, Recording)
        log_alignment(rec, source, target, T, summary="# Alignment\n\nRMSE **0.017**")
    assert sorted(os.listdir(tmp_path)) == ["align.rrd"]  # no temp file left behind

    assert_verified(path)

    data = read_rrd(path)
    assert set(data) == {"world", "world/source", "world/target", "world/aligned",
                         "world/correspondences", "world/transform", "summary"}
    for entity in ("world/source", "world/target", "world/aligned"):
        assert len(data[entity]["Points3D:positions"]) == 5000
    assert len(data["world/aligned"]["Points3D:colors"]) == 5000  # one residual colour per point
    np.testing.assert_allclose(np.array(data["world/source"]["Points3D:positions"]), source, atol=1e-5)
    np.testing.assert_allclose(np.array(data["world/aligned"]["Points3D:positions"]), T.apply(source), atol=1e-5)

    strips = data["world/correspondences"]["LineStrips3D:strips"]
    assert len(strips) == min(5000, 2000)
    assert {len(s) for s in strips} == {2}
    idx = (np.arange(2000) * 5000) // 2000  # evenly spread, starting at point 0
    np.testing.assert_allclose(np.array([s[0] for s in strips]), T.apply(source)[idx], atol=1e-5)
    np.testing.assert_allclose(np.array([s[1] for s in strips]), target[idx], atol=1e-5)

    tf = data["world/transform"]
    np.testing.assert_allclose(tf["Transform3D:translation"][0], T.translation, atol=1e-6)
    w, x, y, z = T.quaternion
    np.testing.assert_allclose(tf["Transform3D:quaternion"][0], [x, y, z, w], atol=1e-6)  # rerun: xyzw
    assert tf["TransformAxes3D:axis_length"][0] > 0

    assert data["summary"]["TextDocument:text"] == ["# Alignment\n\nRMSE **0.017**"]
    assert data["summary"]["TextDocument:media_type"] == ["text/markdown"]
    assert "ViewCoordinates:xyz" in data["world"]

    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and reader.recordings()[0].application_id == "rotorreg"
    assert len(reader.blueprints()) == 1  # the default layout travels with the file


def test_mesh_alignment_recording(tmp_path):
    v, f = box()
    T = Transform(rotation([0.0, 0.0, 1.0], 0.4), [1.0, 0.0, -0.5])
    target = T.apply(v)
    path = tmp_path / "mesh.rrd"
    with open_recording(path) as rec:
        log_alignment(rec, v, target, T, source_faces=f, target_faces=f, max_lines=100)

    assert_verified(path)

    data = read_rrd(path)
    assert "summary" not in data
    for entity in ("world/source", "world/target", "world/aligned"):
        mesh = data[entity]
        assert len(mesh["Mesh3D:vertex_positions"]) == 8
        assert len(mesh["Mesh3D:triangle_indices"]) == 12
        assert len(mesh["Mesh3D:vertex_normals"]) == 8
        assert "Points3D:positions" not in mesh
    assert len(data["world/aligned"]["Mesh3D:vertex_colors"]) == 8
    assert "Mesh3D:albedo_factor" in data["world/source"]
    np.testing.assert_array_equal(np.array(data["world/source"]["Mesh3D:triangle_indices"]), f)
    assert len(data["world/correspondences"]["LineStrips3D:strips"]) == 8  # min(N, max_lines)
    normals = np.array(data["world/source"]["Mesh3D:vertex_normals"])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    # the box corner at the origin has its normal pointing out of the box, into (-, -, -)
    assert np.all(normals[0] < 0)


def test_rrd_verify_rejects_a_truncated_recording(tmp_path, known):
    T, source, target = known
    path = tmp_path / "full.rrd"
    with open_recording(path) as rec:
        log_alignment(rec, source, target, T)
    broken = tmp_path / "broken.rrd"
    broken.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert rrd_verify(broken).returncode != 0


def test_recording_methods_directly(tmp_path):
    path = tmp_path / "direct.rrd"
    with open_recording(path) as rec:
        rec.log_points("a/points", np.zeros((7, 3)), colors=[0.0, 1.0, 0.0], radii=0.1)
        rec.log_points("a/rgba", np.ones((3, 3)), colors=np.full((3, 4), 200, dtype=np.uint8), radii=[1, 2, 3])
        rec.log_lines("a/lines", np.zeros((4, 3)), np.ones((4, 3)))
        rec.log_mesh("a/mesh", *box())
        rec.log_transform("a/tf", Transform(np.eye(3), [1, 2, 3], scale=2.0))
        rec.log_text("a/text", "*hello*")
    assert_verified(path)
    data = read_rrd(path)
    assert len(data["a/points"]["Points3D:positions"]) == 7
    assert data["a/rgba"]["Points3D:radii"] == [1.0, 2.0, 3.0]
    assert len(data["a/lines"]["LineStrips3D:strips"]) == 4
    assert data["a/tf"]["Transform3D:scale"] == [[2.0, 2.0, 2.0]]
    assert "TransformAxes3D:axis_length" not in data["a/tf"]
    assert data["a/text"]["TextDocument:text"] == ["*hello*"]


def test_max_lines_zero_and_deterministic(tmp_path, known):
    T, source, target = known
    a, b, c = tmp_path / "a.rrd", tmp_path / "b.rrd", tmp_path / "c.rrd"
    for p in (a, b):
        with open_recording(p) as rec:
            log_alignment(rec, source[:1234], target[:1234], T, max_lines=100)
    with open_recording(c) as rec:
        log_alignment(rec, source[:10], target[:10], T, max_lines=0)
    sa, sb = (read_rrd(p)["world/correspondences"]["LineStrips3D:strips"] for p in (a, b))
    assert len(sa) == 100 and sa == sb
    assert "world/correspondences" not in read_rrd(c)


# --------------------------------------------------------------------------------------------------
# the null object and failures
# --------------------------------------------------------------------------------------------------
def test_null_recording_does_nothing(tmp_path, known, monkeypatch):
    monkeypatch.chdir(tmp_path)
    T, source, target = known
    rec = open_recording(None)
    assert isinstance(rec, NullRecording) and not rec.enabled
    with rec as r:
        assert r is rec
        assert r.log_points("p", source) is None
        assert r.log_mesh("m", *box()) is None
        assert r.log_lines("l", source, target) is None
        assert r.log_transform("t", T) is None
        assert r.log_text("s", "text") is None
        assert log_alignment(r, source, target, T, summary="x") is None
    rec.close()
    assert os.listdir(tmp_path) == []


def test_failure_leaves_no_file(tmp_path, known):
    T, source, target = known
    path = tmp_path / "fail.rrd"
    with pytest.raises(RuntimeError, match="boom"):
        with open_recording(path) as rec:
            log_alignment(rec, source, target, T)
            assert len(os.listdir(tmp_path)) == 1  # the temp file, not `path`
            assert not path.exists()
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []


def test_failure_leaves_existing_file_untouched(tmp_path, known):
    T, source, target = known
    path = tmp_path / "old.rrd"
    path.write_bytes(b"previous recording")
    with pytest.raises(KeyError):
        with open_recording(path) as rec:
            log_alignment(rec, source, target, T)
            raise KeyError("boom")
    assert path.read_bytes() == b"previous recording"
    assert os.listdir(tmp_path) == ["old.rrd"]
    # ... and a successful run replaces it
    with open_recording(path) as rec:
        rec.log_text("summary", "new")
    assert read_rrd(path)["summary"]["TextDocument:text"] == ["new"]
    assert os.listdir(tmp_path) == ["old.rrd"]


def test_bad_input_inside_with_discards(tmp_path):
    path = tmp_path / "bad.rrd"
    with pytest.raises(InputError, match=r"shape \(N, 3\)"):
        with open_recording(path) as rec:
            rec.log_points("p", np.zeros((5, 2)))
    with pytest.raises(InputError, match="index the 8 vertices"):
        with open_recording(path) as rec:
            rec.log_mesh("m", box()[0], [[0, 1, 8]])
    with pytest.raises(InputError, match="same shape"):
        with open_recording(path) as rec:
            log_alignment(rec, np.zeros((5, 3)), np.zeros((4, 3)), Transform(np.eye(3), np.zeros(3)))
    assert os.listdir(tmp_path) == []


def test_close_is_idempotent_and_closed_recording_refuses_logging(tmp_path):
    path = tmp_path / "closed.rrd"
    rec = Recording(path)
    rec.log_text("summary", "x")
    rec.close()
    rec.close()
    assert rec.closed and path.exists()
    with pytest.raises(ValueError, match="closed"):
        rec.log_text("summary", "y")
    rec.discard()  # after a successful close this must not remove the finished file
    assert path.exists()


def test_unclosed_recording_cleans_up_its_temp_file(tmp_path):
    rec = Recording(tmp_path / "never.rrd")
    rec.log_text("summary", "x")
    assert len(os.listdir(tmp_path)) == 1
    del rec
    gc.collect()
    assert os.listdir(tmp_path) == []


def test_unwritable_path_is_a_file_error(tmp_path):
    with pytest.raises(FileError, match="missing_dir"):
        open_recording(tmp_path / "missing_dir" / "x.rrd")
    with pytest.raises(FileError, match="is a directory"):
        open_recording(tmp_path)
    assert os.listdir(tmp_path) == []


def test_rerun_disabled_by_environment_is_a_file_error(tmp_path, monkeypatch):
    monkeypatch.setenv("RERUN", "off")
    with pytest.raises(FileError, match="RERUN"):
        open_recording(tmp_path / "x.rrd")
    assert os.listdir(tmp_path) == []


def test_missing_rerun_is_a_dependency_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # makes `import rerun` raise ImportError
    with pytest.raises(DependencyError, match="pip install"):
        open_recording(tmp_path / "x.rrd")
    assert isinstance(open_recording(None), NullRecording)


def test_import_is_cheap():
    code = "import sys, rotorreg.recording; assert 'rerun' not in sys.modules, 'rerun imported eagerly'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# --------------------------------------------------------------------------------------------------
# the colour map
# --------------------------------------------------------------------------------------------------
def test_residual_colors_edge_cases():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        zero = residual_colors(np.zeros((10, 3)))
        assert zero.shape == (10, 3) and zero.dtype == np.uint8
        assert (zero == zero[0]).all() and tuple(zero[0]) == (68, 1, 84)  # bottom of the ramp

        r = np.array([0.0, 0.5, 1.0, np.nan, np.inf])
        c = residual_colors(r, vmax=1.0)
        assert tuple(c[0]) == (68, 1, 84) and tuple(c[2]) == (253, 231, 37)
        assert tuple(c[3]) == NAN_COLOR and tuple(c[4]) == (253, 231, 37)

        assert (residual_colors(np.full(4, np.nan)) == NAN_COLOR).all()
        assert residual_colors(np.zeros((0, 3))).shape == (0, 3)
        ramp = residual_colors(np.linspace(0.0, 1.0, 50), vmax=1.0).astype(int)
        lum = ramp @ np.array([0.2126, 0.7152, 0.0722])
        assert np.all(np.diff(lum) > 0)  # brightness increases monotonically with the residual

    with pytest.raises(InputError):
        residual_colors(np.zeros((3, 2)))


def test_nan_residuals_in_a_recording(tmp_path, known):
    T, source, target = known
    res = np.zeros(len(source))
    res[::7] = np.nan
    path = tmp_path / "nan.rrd"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with open_recording(path) as rec:
            log_alignment(rec, source, target, T, residuals=res)
    colors = read_rrd(path)["world/aligned"]["Points3D:colors"]
    assert len(colors) == 5000


def test_non_finite_points_are_logged_without_warnings(tmp_path):
    source = np.array([[0.0, 0.0, 0.0], [np.inf, 0.0, 1.0], [np.nan, 1.0, 0.0], [1.0, 1.0, 1.0]])
    T = Transform(rotation([1.0, 1.0, 0.0], 0.3), [0.0, 1.0, 0.0])
    path = tmp_path / "nonfinite.rrd"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with open_recording(path) as rec:
            log_alignment(rec, source, T.apply(np.nan_to_num(source, posinf=0.0)), T)
    data = read_rrd(path)
    assert len(data["world/aligned"]["Points3D:positions"]) == 4
    assert_verified(path)
