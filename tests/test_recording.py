"""rotorreg.recording: real .rrd files, checked with `rerun rrd verify`, read back with rerun.chunk.RrdReader
(data and blueprint), and the demo rendered once in the real viewer."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from rotorreg import DependencyError, FileError, InputError, Transform, register
from rotorreg.recording import (
    ALIGNED_COLOR,
    FAILED_COLOR,
    LINE_COLOR,
    NAN_COLOR,
    OUTLIER_COLOR,
    RESIDUAL_FLOOR_FRACTION,
    RESIDUAL_RANGE_FRACTION,
    SOURCE_COLOR,
    TARGET_COLOR,
    TARGET_DIM_COLOR,
    BatchRecording,
    NullRecording,
    Recording,
    check_up,
    default_up,
    global_shift,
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
# reading recordings back
# --------------------------------------------------------------------------------------------------
def read_blueprint(path) -> dict:
    """``{entity_path: {component: last value}}`` of the recording's (single) blueprint."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.blueprints()) == 1  # the default layout travels with the file
    out: dict = {}
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        rb = chunk.to_record_batch()
        comp = {n: rb.column(n).to_pylist()[-1] for n in rb.schema.names
                if ":" in n and not n.startswith("rerun.controls")}
        out.setdefault(chunk.entity_path.lstrip("/"), {}).update(comp)
    return out


def views(path) -> dict:
    """``{display name: (class, origin, contents query)}`` of the blueprint's views."""
    bp = read_blueprint(path)
    out = {}
    for entity, comp in bp.items():
        if "ViewBlueprint:class_identifier" in comp:
            query = bp.get(entity + "/ViewContents", {}).get("ViewContents:query")
            out[comp["ViewBlueprint:display_name"][0]] = (comp["ViewBlueprint:class_identifier"][0],
                                                         comp["ViewBlueprint:space_origin"][0], query)
    return out


def read_temporal(path, timeline="pair") -> dict:
    """``{entity_path: {component: {step: value}}}`` of the rows logged on ``timeline``."""
    from rerun.chunk import RrdReader

    out: dict = {}
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.is_static:
            continue
        assert timeline in chunk.timeline_names, chunk.entity_path
        rb = chunk.to_record_batch()
        steps = rb.column(timeline).to_pylist()
        for name in rb.schema.names:
            if ":" not in name:
                continue
            for step, value in zip(steps, rb.column(name).to_pylist()):
                if value is not None:
                    out.setdefault(chunk.entity_path.lstrip("/"), {}).setdefault(name, {})[step] = value
    return out


def rgb(packed) -> tuple:
    """Rerun's packed ``0xRRGGBBAA`` colour as ``(r, g, b)``."""
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255)


SCENE = {"scene", "scene/source", "scene/target", "scene/aligned", "scene/correspondences", "scene/axes/source",
         "scene/axes/aligned", "scene/labels/before", "scene/labels/after", "residuals/bars", "residuals/labels",
         "summary"}


# --------------------------------------------------------------------------------------------------
# the scene
# --------------------------------------------------------------------------------------------------
def test_point_cloud_alignment_recording(tmp_path, known):
    T, source, target = known
    path = tmp_path / "align.rrd"
    with open_recording(path) as rec:
        assert isinstance(rec, Recording)
        info = log_alignment(rec, source, target, T, summary="- extra *note*")
    assert sorted(os.listdir(tmp_path)) == ["align.rrd"]  # no temp file left behind
    assert_verified(path)

    data = read_rrd(path)
    assert set(data) == SCENE
    for entity in ("scene/source", "scene/target", "scene/aligned"):
        assert len(data[entity]["Points3D:positions"]) == 5000
    assert [rgb(c) for c in data["scene/source"]["Points3D:colors"]] == [SOURCE_COLOR]
    assert [rgb(c) for c in data["scene/target"]["Points3D:colors"]] == [TARGET_COLOR]
    assert len(data["scene/aligned"]["Points3D:colors"]) == 5000  # one residual colour per point
    np.testing.assert_allclose(np.array(data["scene/source"]["Points3D:positions"]), source, atol=1e-5)
    np.testing.assert_allclose(np.array(data["scene/aligned"]["Points3D:positions"]), T.apply(source), atol=1e-5)
    assert info["shift"].tolist() == [0.0, 0.0, 0.0] and not info["subsampled"]
    assert data["scene"]["Transform3D:translation"] == [[0.0, 0.0, 0.0]]

    # correspondences: from the source in its own pose to the target, evenly subsampled
    strips = data["scene/correspondences"]["LineStrips3D:strips"]
    assert len(strips) == 400 and {len(s) for s in strips} == {2}
    idx = (np.arange(400) * 5000) // 400
    np.testing.assert_allclose(np.array([s[0] for s in strips]), source[idx], atol=1e-5)
    np.testing.assert_allclose(np.array([s[1] for s in strips]), target[idx], atol=1e-5)

    # the transform: the source axes at its centroid, and the same axes mapped by T, labelled
    ax, al = data["scene/axes/source"], data["scene/axes/aligned"]
    np.testing.assert_allclose(ax["Arrows3D:origins"], np.tile(source.mean(axis=0), (3, 1)), atol=1e-5)
    np.testing.assert_allclose(al["Arrows3D:origins"], np.tile(T.apply(source.mean(axis=0)), (3, 1)), atol=1e-5)
    L = np.linalg.norm(ax["Arrows3D:vectors"], axis=1)
    assert np.allclose(L, L[0]) and 0.1 * np.ptp(source, axis=0).max() < L[0] < np.ptp(source, axis=0).max()
    np.testing.assert_allclose(np.array(al["Arrows3D:vectors"]).T, T.rotation * L[0], atol=1e-5)
    assert ax["Arrows3D:labels"] == ["x", "y", "z"] and al["Arrows3D:labels"] == ["T x", "T y", "T z"]

    # legend: names in the views in the layers' colours, and in the summary table
    assert data["scene/labels/before"]["Points3D:labels"] == ["source", "target"]
    assert [rgb(c) for c in data["scene/labels/before"]["Points3D:colors"]] == [SOURCE_COLOR, TARGET_COLOR]
    assert data["scene/labels/after"]["Points3D:labels"][0].startswith("aligned")
    text = data["summary"]["TextDocument:text"][0]
    assert data["summary"]["TextDocument:media_type"] == ["text/markdown"]
    assert text.startswith("| | |\n|---|---|\n")
    for word in ("blue", "orange", "teal", "rotation", "translation", "rmse", "shift", "points logged"):
        assert word in text, word
    assert text.endswith("- extra *note*")
    assert "ViewCoordinates:xyz" in data["scene"]

    # the residual scale: numbers under the bars, the range from 1% of the target's size
    labels = data["residuals/labels"]["Points2D:labels"]
    diag = np.linalg.norm(np.ptp(target, axis=0))
    assert info["residual_range"] == pytest.approx(RESIDUAL_RANGE_FRACTION * diag)
    assert labels[:3] == ["0", "%.3g" % (info["residual_range"] / 2), "%.3g" % info["residual_range"]]
    assert str(5000) not in labels  # 0.01-noise residuals spread over several bins

    # the layout: before and after share one origin and one camera, entity tree expanded
    v = views(path)
    before = v["before: source (blue), target (orange)"]
    after = v["after: aligned (by residual) over the target (dimmed)"]
    assert before[:2] == after[:2] == ("3D", "scene")
    assert "+ $origin/source" in before[2] and "+ $origin/correspondences" in before[2]
    assert "+ $origin/source" not in after[2] and "+ $origin/aligned/**" in after[2]
    assert v["summary"][:2] == ("TextDocument", "summary")
    assert any(cls == "2D" and origin == "residuals" for cls, origin, _ in v.values())
    bp = read_blueprint(path)
    eyes = [c for e, c in bp.items() if e.endswith("/EyeControls3D")]
    assert len(eyes) == 2 and eyes[0] == eyes[1]
    assert bp["blueprint_panel"]["PanelBlueprint:state"] == [3]  # expanded
    # in *after* the target's points are dimmed and smaller than the aligned ones (UI radii are negative):
    # where they coincide the aligned colour stays visible, with the target's dot inside it
    dim = [c for e, c in bp.items() if "/overrides/scene/target/visualizers/" in e]
    assert len(dim) == 1 and rgb(dim[0]["Points3D:colors"][0]) == TARGET_DIM_COLOR[:3]
    assert -dim[0]["Points3D:radii"][0] < -data["scene/aligned"]["Points3D:radii"][0]

    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and reader.recordings()[0].application_id == "rotorreg"


def test_camera_frames_the_pair_side_by_side(tmp_path, known):
    T, source, target = known
    path = tmp_path / "eye.rrd"
    shifted = target + [40.0, 0.0, 0.0]  # the target far to +x of the source
    with open_recording(path) as rec:
        log_alignment(rec, source, shifted, T, up="z")
    eye = next(c for e, c in read_blueprint(path).items() if e.endswith("/EyeControls3D"))
    pos, look = np.array(eye["EyeControls3D:position"][0]), np.array(eye["EyeControls3D:look_target"][0])
    assert eye["EyeControls3D:eye_up"] == [[0.0, 0.0, 1.0]]
    view = look - pos
    d = shifted.mean(axis=0) - source.mean(axis=0)
    d[2] = 0.0
    assert abs(view @ d) < 1e-3 * np.linalg.norm(view) * np.linalg.norm(d)  # looks across the offset
    assert pos[2] > look[2]                                                   # from above
    assert np.cross(view, [0.0, 0.0, 1.0]) @ d > 0                            # source left, target right
    assert np.linalg.norm(view) > 20.0                  # far enough to see both


def test_mesh_alignment_recording(tmp_path):
    v, f = box()
    T = Transform(rotation([0.0, 0.0, 1.0], 0.4), [1.0, 0.0, -0.5])
    target = T.apply(v)
    path = tmp_path / "mesh.rrd"
    with open_recording(path) as rec:
        log_alignment(rec, v, target, T, source_faces=f, target_faces=f, max_lines=100, up="y")
    assert_verified(path)
    data = read_rrd(path)
    for entity in ("scene/source", "scene/target"):
        mesh = data[entity]
        assert len(mesh["Mesh3D:vertex_positions"]) == 8
        assert len(mesh["Mesh3D:triangle_indices"]) == 12
        assert len(mesh["Mesh3D:vertex_normals"]) == 8
        assert "Points3D:positions" not in mesh
    assert rgb(data["scene/source"]["Mesh3D:albedo_factor"][0]) == SOURCE_COLOR
    assert len(data["scene/aligned"]["Points3D:positions"]) == 8  # the aligned source: points over the mesh
    np.testing.assert_array_equal(np.array(data["scene/source"]["Mesh3D:triangle_indices"]), f)
    assert len(data["scene/correspondences"]["LineStrips3D:strips"]) == 8  # min(N, max_lines)
    normals = np.array(data["scene/source"]["Mesh3D:vertex_normals"])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    assert np.all(normals[0] < 0)  # the corner at the origin: its normal points out of the box, into (-, -, -)
    # in *after* the target mesh is dimmed (a per-view override), so the aligned points stay visible
    bp = read_blueprint(path)
    dims = [c["Mesh3D:albedo_factor"][0] for e, c in bp.items() if "Mesh3D:albedo_factor" in c]
    assert [rgb(c) for c in dims] == [TARGET_DIM_COLOR[:3]]
    import rerun as rr

    assert data["scene"]["ViewCoordinates:xyz"] == rr.ViewCoordinates.RIGHT_HAND_Y_UP.as_arrow_array().to_pylist()


def test_up_axis_choices_and_errors(tmp_path, known):
    import rerun as rr

    T, source, target = known
    assert default_up("glb") == default_up("ply", "npy") == default_up("npy", "obj") == "y"
    assert default_up("las") == default_up("stl") == default_up("npy") == default_up() == "z"
    assert check_up("+Y") == "y" and check_up("-z") == "-z"
    for bad in ("w", "", None, 3, "--x"):
        with pytest.raises(InputError, match=r"expected `up` to be one of x, y, z, -x, -y, -z, got"):
            check_up(bad)
    path = tmp_path / "up.rrd"
    with pytest.raises(InputError, match="`up`"):
        with open_recording(path) as rec:
            log_alignment(rec, source, target, T, up="up")
    assert not path.exists()
    with open_recording(path) as rec:
        log_alignment(rec, source, target, T, up="-x")
    expected = rr.ViewCoordinates.RIGHT_HAND_X_DOWN.as_arrow_array().to_pylist()
    assert read_rrd(path)["scene"]["ViewCoordinates:xyz"] == expected


def test_georeferenced_coordinates_keep_millimetres(tmp_path):
    rng = np.random.default_rng(5)
    local = rng.uniform(-50.0, 50.0, size=(3000, 3)) * [1.0, 1.0, 0.2]
    source = local + [352_147.123, 5_648_351.456, 241.789]
    T = Transform(rotation([0.0, 0.0, 1.0], 0.02), [0.0, 0.0, 0.0])
    centre = source.mean(axis=0)
    T = Transform(T.rotation, centre - T.rotation @ centre + [3.0, -2.0, 0.5])
    target = T.apply(source)
    path = tmp_path / "geo.rrd"
    with open_recording(path) as rec:
        info = log_alignment(rec, source, target, T)
    shift = info["shift"]
    assert shift.tolist() == [352_100.0, 5_648_400.0, 200.0]  # the bbox centre rounded to 100 (diagonal ~143)
    data = read_rrd(path)
    np.testing.assert_array_equal(data["scene"]["Transform3D:translation"][0], shift)  # exact in float32
    for entity, true in (("scene/source", source), ("scene/target", target), ("scene/aligned", T.apply(source))):
        logged = np.array(data[entity]["Points3D:positions"], dtype=np.float64) + shift
        assert np.abs(logged - true).max() < 1e-5  # float32 of the shifted values: far below a millimetre
    assert "(352100, 5648400, 200)" in data["summary"]["TextDocument:text"][0]
    # without the shift float32 would have put the points on a 0.5 m grid
    assert np.abs(source.astype(np.float32).astype(np.float64) - source).max() > 0.05
    # a given shift is used as it is; global_shift on its own agrees
    assert global_shift(source, target).tolist() == shift.tolist()
    assert global_shift(local).tolist() == [0.0, 0.0, 0.0]


def test_residual_colours_are_anchored(tmp_path, known):
    T, source, _ = known
    perfect = T.apply(source) + 1e-9 * np.random.default_rng(1).normal(size=source.shape)
    a = tmp_path / "perfect.rrd"
    with open_recording(a) as rec:
        log_alignment(rec, source, perfect, T)
    colors = {rgb(c) for c in read_rrd(a)["scene/aligned"]["Points3D:colors"]}
    assert colors == {ALIGNED_COLOR}  # a perfect fit looks uniform: no stretched noise
    bad = perfect.copy()
    bad[17] += 5.0
    b = tmp_path / "outlier.rrd"
    with open_recording(b) as rec:
        log_alignment(rec, source, bad, T)
    data = read_rrd(b)
    colors = [rgb(c) for c in data["scene/aligned"]["Points3D:colors"]]
    assert colors[17] == (253, 231, 37) and set(colors[:17] + colors[18:]) == {ALIGNED_COLOR}
    labels = data["residuals/labels"]["Points2D:labels"]
    assert labels[3] == "more" and "1" in labels and "4999" in labels  # the outlier in its own bar


def test_robust_fit_splits_inliers_and_outliers(tmp_path):
    rng = np.random.default_rng(3)
    source = rng.normal(size=(400, 3))
    T0 = Transform(rotation([0.3, 1.0, 0.2], 1.1), [0.5, -1.0, 2.0])
    target = T0.apply(source)
    target[::5] = rng.uniform(-5, 5, size=(80, 3))
    res = register(source, target, robust="tls")
    path = tmp_path / "robust.rrd"
    with open_recording(path) as rec:
        info = log_alignment(rec, source, target, res)
    data = read_rrd(path)
    assert "scene/aligned" not in data
    inl, out = data["scene/aligned/inliers"], data["scene/aligned/outliers"]
    assert len(inl["Points3D:positions"]) == int(res.inliers.sum()) and len(out["Points3D:positions"]) == 80
    assert [rgb(c) for c in out["Points3D:colors"]] == [OUTLIER_COLOR]
    line_colors = {rgb(c) for c in data["scene/correspondences"]["LineStrips3D:colors"]}
    assert line_colors == {LINE_COLOR, OUTLIER_COLOR}
    # noise-free: the threshold is at rounding level (~1e-13), the scale at its floor, the inliers uniform
    assert res.robust["threshold"] < 1e-10
    diag = float(np.linalg.norm(target.max(axis=0) - target.min(axis=0)))
    assert info["residual_range"] == pytest.approx(RESIDUAL_FLOOR_FRACTION * diag)
    assert {rgb(c) for c in inl["Points3D:colors"]} == {ALIGNED_COLOR}
    text = data["summary"]["TextDocument:text"][0]
    assert "is below the floor, 0.01% of the target's bounding-box diagonal" in text
    assert f"| inliers | {int(res.inliers.sum())} of 400 (tls" in text and "magenta" in text
    labels = data["residuals/labels"]["Points2D:labels"]
    assert labels[3] == "outliers" and labels[4:] == ["320", "80"]  # every inlier in the first bar
    assert_verified(path)


def test_robust_scale_runs_to_a_threshold_above_the_floor(tmp_path):
    rng = np.random.default_rng(4)
    source = rng.normal(size=(400, 3))
    target = source + 0.01 * rng.normal(size=source.shape)
    target[::10] += 3.0
    res = register(source, target, robust="tls")
    path = tmp_path / "noisy.rrd"
    with open_recording(path) as rec:
        info = log_alignment(rec, source, target, res)
    assert info["residual_range"] == pytest.approx(res.robust["threshold"]) and res.robust["threshold"] > 0.01
    colors = {rgb(c) for c in read_rrd(path)["scene/aligned/inliers"]["Points3D:colors"]}
    assert len(colors) > 5  # real noise, under the threshold, shows on the scale


def test_max_points_subsamples_every_layer(tmp_path, known):
    T, source, target = known
    v, f = box()
    path = tmp_path / "cap.rrd"
    with open_recording(path) as rec:
        info = log_alignment(rec, source, target, T, max_points=1000)
    data = read_rrd(path)
    idx = (np.arange(1000) * 5000) // 1000
    for entity, pts in (("scene/source", source), ("scene/target", target), ("scene/aligned", T.apply(source))):
        np.testing.assert_allclose(np.array(data[entity]["Points3D:positions"]), pts[idx], atol=1e-5)
    assert info["points_logged"] == 1000 and info["subsampled"]
    assert "| points logged | 1000 of 5000 per layer (evenly subsampled) |" in data["summary"]["TextDocument:text"][0]
    with open_recording(path) as rec:  # a subsampled mesh is shown as points
        log_alignment(rec, v, T.apply(v), T, source_faces=f, target_faces=f, max_points=4)
    data = read_rrd(path)
    assert len(data["scene/target"]["Points3D:positions"]) == 4
    assert "Mesh3D:triangle_indices" not in data["scene/target"]
    assert "meshes shown as points" in data["summary"]["TextDocument:text"][0]
    for bad in (0, -3):
        with pytest.raises(InputError, match=f"expected `max_points` >= 1, got {bad}"):
            with open_recording(tmp_path / "bad.rrd") as rec:
                log_alignment(rec, source, target, T, max_points=bad)
    assert not (tmp_path / "bad.rrd").exists()


def test_max_lines_zero_and_deterministic(tmp_path, known):
    T, source, target = known
    a, b, c = tmp_path / "a.rrd", tmp_path / "b.rrd", tmp_path / "c.rrd"
    for p in (a, b):
        with open_recording(p) as rec:
            log_alignment(rec, source[:1234], target[:1234], T, max_lines=100)
    with open_recording(c) as rec:
        log_alignment(rec, source[:10], target[:10], T, max_lines=0)
    sa, sb = (read_rrd(p)["scene/correspondences"]["LineStrips3D:strips"] for p in (a, b))
    assert len(sa) == 100 and sa == sb
    assert "scene/correspondences" not in read_rrd(c)


# --------------------------------------------------------------------------------------------------
# a batch: one recording, one step per pair
# --------------------------------------------------------------------------------------------------
def test_batch_recording_of_three_pairs(tmp_path):
    rng = np.random.default_rng(11)
    v, f = box()
    pairs = []
    src = rng.normal(size=(300, 3))
    good = Transform(rotation([0, 0, 1], 0.3), [1, 2, 3]).apply(src) + 1e-4 * rng.normal(size=src.shape)
    pairs.append(("good", src, good, {}))
    noisy = rng.normal(size=(200, 3))
    tgt = Transform(rotation([1, 0, 0], 0.5), [0, 0, 0]).apply(noisy)
    tgt[::4] = rng.uniform(-4, 4, size=(50, 3))
    pairs.append(("outliers", noisy, tgt, {"robust": "tls"}))
    pairs.append(("mesh", v, Transform(rotation([0, 1, 0], 0.2), [0.5, 0, 0]).apply(v), {"faces": f}))
    path = tmp_path / "batch.rrd"
    with BatchRecording(path, up="y") as batch:
        for step, (name, s, t, opt) in enumerate(pairs):
            res = register(s, t, robust=opt.get("robust"))
            batch.log_pair(step, name, s, t, res, source_faces=opt.get("faces"), target_faces=opt.get("faces"))
        batch.log_failure(3, "broken", "b.ply: file not found")
        assert batch.pairs == 4
    assert_verified(path)

    data = read_temporal(path)
    for metric in ("rmse", "max", "degeneracy"):   # a failed pair has none (a gap in the plots)
        assert [k for k, v in sorted(data[f"metrics/{metric}"]["Scalars:scalars"].items()) if v] == [0, 1, 2]
    assert [k for k, v in data["metrics/inlier_fraction"]["Scalars:scalars"].items() if v] == [1]
    assert data["metrics/inlier_fraction"]["Scalars:scalars"][1] == [pytest.approx(150 / 200, abs=0.02)]
    assert data["metrics/rmse"]["Scalars:scalars"][0][0] < 1e-3
    texts = data["summary"]["TextDocument:text"]
    assert "| pair | good (step 0) |" in texts[0][0] and "| pair | mesh (step 2) |" in texts[2][0]
    assert "**failed** | b.ply: file not found" in texts[3][0]
    # each step has its layers; a layer a step lacks is cleared (outliers after step 1, all after the failure)
    positions = data["scene/source"]["Points3D:positions"]
    assert len(positions[0]) == 300 and len(positions[1]) == 200 and positions[2] == []  # points, then a mesh
    assert len(data["scene/source"]["Mesh3D:vertex_positions"][2]) == 8
    outliers = data["scene/aligned/outliers"]["Points3D:positions"]
    assert len(outliers[1]) == 50 and outliers[0] == outliers[2] == outliers[3] == []
    assert data["scene/source"]["Mesh3D:vertex_positions"][3] == positions[3] == []  # the failed pair: nothing
    for view in ("before", "after"):        # but FAILED and why, in red, in both views where the camera looks
        labels = data[f"scene/labels/{view}"]
        assert labels["Points3D:labels"][3] == ["pair broken FAILED: b.ply: file not found"]
        assert [rgb(c) for c in labels["Points3D:colors"][3]] == [FAILED_COLOR]
        assert len(labels["Points3D:labels"][2]) == (2 if view == "before" else 1)    # the mesh pair's names
    assert data["residuals/labels"]["Points2D:labels"][3] == ["failed: no residuals"]
    assert data["residuals/bars"]["LineStrips2D:strips"][3] == []
    # the layout: the two views, and time series of the metrics; the time panel open to scrub
    v = views(path)
    assert {cls for cls, _, _ in v.values()} == {"3D", "2D", "TextDocument", "TimeSeries"}
    ts = {name: q for name, (cls, origin, q) in v.items() if cls == "TimeSeries"}
    assert set(ts) == {"rmse, max", "degeneracy g_H", "inlier fraction"}
    assert ts["rmse, max"] == ["+ $origin/rmse", "+ $origin/max"]
    assert read_blueprint(path)["time_panel"]["TimePanelBlueprint:state"] == [2]  # collapsed: the scrub bar


def test_batch_recording_keeps_the_shift_and_discards_on_error(tmp_path):
    rng = np.random.default_rng(2)
    T = Transform(rotation([0, 0, 1], 0.1), [0.3, 0.0, 0.0])
    path = tmp_path / "geo.rrd"
    with BatchRecording(path) as batch:
        shifts = []
        for step in range(3):
            s = rng.uniform(0, 30, size=(100, 3)) + [500_000.0 + step, 4_000_000.0, 100.0]
            shifts.append(batch.log_pair(step, f"p{step}", s, T.apply(s), T)["shift"].tolist())
    assert shifts[0] == shifts[1] == shifts[2] != [0.0, 0.0, 0.0]
    bad = tmp_path / "bad.rrd"
    with pytest.raises(InputError):
        with BatchRecording(bad) as batch:
            batch.log_pair(0, "x", np.zeros((3, 2)), np.zeros((3, 2)), T)
    assert not bad.exists() and sorted(os.listdir(tmp_path)) == ["geo.rrd"]
    with pytest.raises(InputError, match="`up`"):
        BatchRecording(tmp_path / "u.rrd", up="q")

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


def test_recording_keeps_pyarrow_from_importing_pandas(tmp_path, known):
    """pyarrow imports pandas (~0.3 s) at its first numpy array unless told otherwise; pandas still works after."""
    pytest.importorskip("pandas")
    code = (
        "import sys, numpy as np\n"
        "from rotorreg import Transform\n"
        "from rotorreg.recording import open_recording, log_alignment\n"
        "P = np.random.default_rng(0).normal(size=(50, 3))\n"
        f"with open_recording({str(tmp_path / 'a.rrd')!r}) as rec:\n"
        "    log_alignment(rec, P, P + 1.0, Transform(np.eye(3), [1.0, 1.0, 1.0]))\n"
        "assert 'pandas' not in sys.modules, 'pandas imported'\n"
        "import pandas as pd, pyarrow as pa\n"
        "assert pa.array(pd.Series([1, 2])).to_pylist() == [1, 2]\n"
        "assert pa.Table.from_pandas(pd.DataFrame({'a': [1]})).num_rows == 1\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120, env=_cli_env())
    assert_verified(tmp_path / "a.rrd")


# --------------------------------------------------------------------------------------------------
# the colour map
# --------------------------------------------------------------------------------------------------
def test_residual_colors_edge_cases():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        zero = residual_colors(np.zeros((10, 3)))
        assert zero.shape == (10, 3) and zero.dtype == np.uint8
        assert (zero == zero[0]).all() and tuple(zero[0]) == ALIGNED_COLOR  # bottom of the ramp

        r = np.array([0.0, 0.5, 1.0, np.nan, np.inf])
        c = residual_colors(r, vmax=1.0)
        assert tuple(c[0]) == ALIGNED_COLOR and tuple(c[2]) == (253, 231, 37)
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
    colors = [rgb(c) for c in read_rrd(path)["scene/aligned"]["Points3D:colors"]]
    assert len(colors) == 5000 and colors[0] == colors[7] == NAN_COLOR and colors[1] == ALIGNED_COLOR


def test_non_finite_points_are_logged_without_warnings(tmp_path):
    source = np.array([[0.0, 0.0, 0.0], [np.inf, 0.0, 1.0], [np.nan, 1.0, 0.0], [1.0, 1.0, 1.0]])
    T = Transform(rotation([1.0, 1.0, 0.0], 0.3), [0.0, 1.0, 0.0])
    path = tmp_path / "nonfinite.rrd"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with open_recording(path) as rec:
            log_alignment(rec, source, T.apply(np.nan_to_num(source, posinf=0.0)), T)
    data = read_rrd(path)
    assert len(data["scene/aligned"]["Points3D:positions"]) == 4
    assert_verified(path)


# --------------------------------------------------------------------------------------------------
# the demo in the real viewer (one end-to-end render)
# --------------------------------------------------------------------------------------------------
SCREENSHOT = Path(__file__).resolve().parents[2] / "shared" / "tools" / "rrd-screenshot.sh"


def _legend_pixels(png, color, tol=0.04, min_sum=120) -> int:
    """Pixels whose chromaticity (r, g, b)/(r + g + b) is that of ``color`` (shading only scales brightness)."""
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB"), dtype=np.float64)
    s = a.sum(axis=2)
    bright = s > min_sum
    chroma = a / np.maximum(s, 1)[..., None]
    c = np.asarray(color[:3], dtype=np.float64) / sum(color[:3])
    return int((bright & (np.abs(chroma - c).max(axis=2) < tol)).sum())


def test_demo_renders_with_the_legend_colours_in_both_views(tmp_path):
    if not SCREENSHOT.exists():
        pytest.skip(f"no screenshot script at {SCREENSHOT}")
    if not any(Path(d).glob("*.json") for d in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d")):
        pytest.skip("no Vulkan driver (apt-get install mesa-vulkan-drivers): the viewer cannot render headless")
    exe = Path(sys.executable).with_name("rotorreg")
    subprocess.run([str(exe), "demo", str(tmp_path / "demo")], check=True, capture_output=True, env=_cli_env(),
                   timeout=120)
    out = tmp_path / "demo.png"
    env = dict(_cli_env(), RERUN=str(RERUN_CLI), RRD_SHOT_VIEWS="1", RRD_SHOT_TIMEOUT="50")
    proc = subprocess.run(["bash", str(SCREENSHOT), str(tmp_path / "demo" / "alignment.rrd"), str(out), "1400x900"],
                          capture_output=True, text=True, env=env, timeout=60)
    if proc.returncode == 1 and "viewer did not start" in proc.stderr:
        pytest.skip(f"the viewer cannot start here: {proc.stderr.strip().splitlines()[-1]}")
    assert proc.returncode == 0, proc.stderr
    shots = {p.name.split("-", 2)[2]: p for p in tmp_path.glob("demo-*-*.png")}
    before = next(p for name, p in shots.items() if name.startswith("before"))
    after = next(p for name, p in shots.items() if name.startswith("after"))
    for color in (SOURCE_COLOR, TARGET_COLOR):
        assert _legend_pixels(before, color) > 2000, (before, color)
    assert _legend_pixels(after, ALIGNED_COLOR) > 2000                # the aligned points ...
    assert _legend_pixels(after, TARGET_DIM_COLOR, 0.08, 40) > 150  # ... and the dimmed target between them
    assert _legend_pixels(after, SOURCE_COLOR) < 200                  # the source is not in *after*
    assert "error" not in proc.stderr.lower(), proc.stderr


# --------------------------------------------------------------------------------------------------
# the command line options
# --------------------------------------------------------------------------------------------------
def test_align_up_and_max_points_options(tmp_path, known):
    from rotorreg import io

    T, source, target = known
    a, b = tmp_path / "a.ply", tmp_path / "b.npy"
    io.save(a, source)
    io.save(b, target)
    exe = str(Path(sys.executable).with_name("rotorreg"))
    def run(*args):
        return subprocess.run([exe, "align", str(a), str(b), *map(str, args)], capture_output=True, text=True,
                              env=_cli_env(), timeout=120)

    proc = run("--rerun", tmp_path / "r.rrd", "--up", "w")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "--up" in proc.stderr and "'w'" in proc.stderr and "'-z'" in proc.stderr
    proc = run("--rerun", tmp_path / "r.rrd", "--up", "-x", "--rerun-max-points", "700")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    data = read_rrd(tmp_path / "r.rrd")
    import rerun as rr

    assert data["scene"]["ViewCoordinates:xyz"] == rr.ViewCoordinates.RIGHT_HAND_X_DOWN.as_arrow_array().to_pylist()
    assert len(data["scene/source"]["Points3D:positions"]) == 700
    text = data["summary"]["TextDocument:text"][0]
    assert "700 of 5000 per layer" in text and "a.ply` (ply) →" in text
    proc = run("--rerun", tmp_path / "r.rrd")            # the default: the target's format (npy) has none,
    assert proc.returncode == 0                           # so the source's (PLY: Y up) decides
    assert read_rrd(tmp_path / "r.rrd")["scene"]["ViewCoordinates:xyz"] == \
        rr.ViewCoordinates.RIGHT_HAND_Y_UP.as_arrow_array().to_pylist()
    proc = run("--rerun-max-points", "0")
    assert proc.returncode == 2 and "--rerun-max-points" in proc.stderr
