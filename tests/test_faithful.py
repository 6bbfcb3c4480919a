"""Faithful files: outputs are the source moved (every attribute kept, normals rotated), read back by the peers
(Open3D, trimesh, plyfile, pypcd4, CloudCompare); nothing is misread; trajectories agree with evo.

Files are written with the peers' own writers at test time; the real files of ../shared/realdata are used
where present.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import rotorreg
from rotorreg import io

ROTORREG = Path(sys.executable).with_name("rotorreg")
REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
needs_realdata = pytest.mark.skipif(not REALDATA.is_dir(), reason=f"real files not found at {REALDATA}")

ANGLES = (0.3, -0.4, 1.1)


def rotation(angles=ANGLES) -> np.ndarray:
    a, b, c = angles
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


R = rotation()
T = np.eye(4)
T[:3, :3], T[:3, 3] = R, [0.5, -1.25, 2.0]


def moved(points, matrix=T):
    with np.errstate(invalid="ignore"):
        return np.asarray(points, dtype=np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


def run(*args, check_rc=None):
    proc = subprocess.run([str(ROTORREG), *map(str, args)], capture_output=True, text=True, timeout=120)
    if check_rc is not None:
        assert proc.returncode == check_rc, proc.stderr
    return proc


def apply(tmp_path, src, out_name, *extra, matrix=T):
    mat = tmp_path / "T.txt"
    np.savetxt(mat, matrix, fmt="%.17g")
    out = tmp_path / out_name
    run("apply", mat, src, out, *extra, check_rc=0)
    return out


def sample_cloud(n=300, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    rgb = rng.random((n, 3))
    return pts, nrm, rgb


def o3d_cloud(pts, nrm, rgb):
    o3d = pytest.importorskip("open3d")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.normals = o3d.utility.Vector3dVector(nrm)
    pc.colors = o3d.utility.Vector3dVector(rgb)
    return pc


# --- PLY ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ascii_", [False, True])
def test_ply_from_open3d_keeps_normals_and_colours(tmp_path, ascii_):
    o3d = pytest.importorskip("open3d")
    pts, nrm, rgb = sample_cloud()
    src = tmp_path / "a.ply"
    o3d.io.write_point_cloud(str(src), o3d_cloud(pts, nrm, rgb), write_ascii=ascii_)
    base = o3d.io.read_point_cloud(str(src))
    out = apply(tmp_path, src, "b.ply")
    back = o3d.io.read_point_cloud(str(out))
    assert np.abs(np.asarray(back.points) - moved(np.asarray(base.points))).max() < 1e-14
    assert np.abs(np.asarray(back.normals) - np.asarray(base.normals) @ R.T).max() < 1e-14
    assert np.array_equal(np.asarray(back.colors), np.asarray(base.colors))
    # the header is the source's, byte for byte
    assert out.read_bytes().split(b"end_header")[0] == src.read_bytes().split(b"end_header")[0]


def test_ply_from_plyfile_keeps_every_element_and_type(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    pts, nrm, rgb = sample_cloud(50)
    vdt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
           ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("quality", "<f8")]
    v = np.empty(50, dtype=vdt)
    for j, c in enumerate("xyz"):
        v[c], v["n" + c] = pts[:, j], nrm[:, j]
    v["red"], v["green"], v["blue"] = (rgb * 255).astype("u1").T
    v["quality"] = np.arange(50) / 7
    faces = np.empty(3, dtype=[("vertex_indices", "O")])
    faces["vertex_indices"] = [np.array([0, 1, 2]), np.array([3, 4, 5, 6]), np.array([7, 8, 9, 10, 11])]
    camera = np.array([(1.0, 2.0)], dtype=[("a", "<f8"), ("b", "<f8")])
    for byte_order in ("<", ">"):
        src = tmp_path / f"p{byte_order == '>'}.ply"
        plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex"), plyfile.PlyElement.describe(faces, "face"),
                         plyfile.PlyElement.describe(camera, "camera")], byte_order=byte_order,
                        comments=["made by plyfile"], obj_info=["info"]).write(str(src))
        out = apply(tmp_path, src, f"o{byte_order == '>'}.ply")
        a, b = plyfile.PlyData.read(str(src)), plyfile.PlyData.read(str(out))
        assert [e.name for e in b.elements] == ["vertex", "face", "camera"]
        assert b.comments == ["made by plyfile"] and b.obj_info == ["info"] and b.byte_order == byte_order
        assert b["vertex"].data.dtype == a["vertex"].data.dtype          # float32 stays float32
        xyz = np.stack([a["vertex"][c] for c in "xyz"], 1)
        got = np.stack([b["vertex"][c] for c in "xyz"], 1)
        assert np.abs(got - moved(xyz)).max() <= 2.0**-24 * np.abs(moved(xyz)).max()   # float32 rounding
        n_got = np.stack([b["vertex"]["n" + c] for c in "xyz"], 1)
        n_src = np.stack([a["vertex"]["n" + c] for c in "xyz"], 1).astype(np.float64)
        assert np.abs(n_got - n_src @ R.T).max() <= 2.0**-24
        for name in ("red", "green", "blue", "quality"):
            assert np.array_equal(b["vertex"][name], a["vertex"][name])
        assert [list(f) for f in b["face"]["vertex_indices"]] == [list(f) for f in a["face"]["vertex_indices"]]
        assert np.array_equal(b["camera"].data, a["camera"].data)


def test_ply_scale_keeps_normals_unit_and_precision_option(tmp_path):
    o3d = pytest.importorskip("open3d")
    pts, nrm, rgb = sample_cloud()
    src = tmp_path / "a.ply"
    o3d.io.write_point_cloud(str(src), o3d_cloud(pts, nrm, rgb))
    S = T.copy()
    S[:3, :3] *= 2.5
    out = apply(tmp_path, src, "b.ply", matrix=S)
    back = o3d.io.read_point_cloud(str(out))
    assert np.abs(np.asarray(back.points) - moved(pts, S)).max() < 1e-13
    assert np.abs(np.linalg.norm(np.asarray(back.normals), axis=1) - 1).max() < 1e-14
    assert np.abs(np.asarray(back.normals) - nrm @ R.T).max() < 1e-14
    out32 = apply(tmp_path, src, "c.ply", "--precision", "float32")
    plyfile = pytest.importorskip("plyfile")
    assert plyfile.PlyData.read(str(out32))["vertex"]["x"].dtype == np.float32


# --- PCD ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("compressed,ascii_", [(False, False), (True, False), (False, True)])
def test_pcd_from_open3d_is_read_back_by_open3d_and_pypcd4(tmp_path, compressed, ascii_):
    o3d = pytest.importorskip("open3d")
    pypcd4 = pytest.importorskip("pypcd4")
    pts, nrm, rgb = sample_cloud()
    src = tmp_path / "a.pcd"
    o3d.io.write_point_cloud(str(src), o3d_cloud(pts.astype(np.float32), nrm, rgb), write_ascii=ascii_,
                             compressed=compressed)
    base = o3d.io.read_point_cloud(str(src))
    out = apply(tmp_path, src, "b.pcd")
    back = o3d.io.read_point_cloud(str(out))
    exp = moved(np.asarray(base.points))
    assert np.abs(np.asarray(back.points) - exp).max() <= 2.0**-23 * np.abs(exp).max()
    assert np.abs(np.asarray(back.normals) - np.asarray(base.normals) @ R.T).max() < 1e-6
    assert np.array_equal(np.asarray(back.colors), np.asarray(base.colors))
    cloud = pypcd4.PointCloud.from_path(out)
    assert np.abs(cloud.numpy(("x", "y", "z")) - exp).max() <= 2.0**-23 * np.abs(exp).max()


def test_pcd_float64_binary_is_written_so_open3d_reads_it(tmp_path):
    o3d = pytest.importorskip("open3d")
    pts = np.random.default_rng(3).normal(size=(100, 3)) * 10
    src = tmp_path / "d.pcd"
    header = ("VERSION 0.7\nFIELDS x y z intensity\nSIZE 8 8 8 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 100\n"
              "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 100\nDATA binary\n")
    rec = np.empty(100, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("i", "<u4")])
    rec["x"], rec["y"], rec["z"], rec["i"] = pts[:, 0], pts[:, 1], pts[:, 2], np.arange(100) * 3
    src.write_bytes(header.encode() + rec.tobytes())
    out = apply(tmp_path, src, "e.pcd")
    back = np.asarray(o3d.io.read_point_cloud(str(out)).points)
    assert np.abs(back - moved(pts)).max() < 1e-12                 # Open3D reads binary float64 PCD as zeros
    assert b"DATA ascii" in out.read_bytes()[:400]
    assert np.array_equal(io.load(out).points, io.Move(T).points(pts))    # the float64 values, exactly
    rows = out.read_text().splitlines()[-100:]
    assert [int(r.split()[3]) for r in rows] == list(range(0, 300, 3))


def test_pcd_organized_with_rgb_and_nan_from_pypcd4(tmp_path):
    pypcd4 = pytest.importorskip("pypcd4")
    o3d = pytest.importorskip("open3d")
    h, w = 4, 5
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(h * w, 3)).astype(np.float32)
    pts[3] = np.nan
    rgb = pypcd4.PointCloud.encode_rgb(rng.integers(0, 256, (h * w, 3)).astype(np.uint8))
    meta_fields = ("x", "y", "z", "rgb")
    cloud = pypcd4.PointCloud.from_points([pts[:, 0], pts[:, 1], pts[:, 2], rgb], meta_fields,
                                          (np.float32, np.float32, np.float32, np.float32))
    cloud.metadata.width, cloud.metadata.height = w, h
    for encoding in (pypcd4.Encoding.BINARY, pypcd4.Encoding.BINARY_COMPRESSED, pypcd4.Encoding.ASCII):
        src = tmp_path / f"o_{encoding.value}.pcd"
        cloud.save(src, encoding=encoding)
        out = apply(tmp_path, src, f"m_{encoding.value}.pcd")
        got = pypcd4.PointCloud.from_path(out)
        assert (got.metadata.width, got.metadata.height) == (w, h)
        xyz = got.numpy(("x", "y", "z"))
        assert np.isnan(xyz[3]).all() and np.isfinite(np.delete(xyz, 3, 0)).all()
        assert np.abs(np.delete(xyz, 3, 0) - np.delete(moved(pts), 3, 0)).max() < 1e-5
        # rgb bits as in the source file (pypcd4's own ASCII writer prints them as 0.0000000000)
        source_rgb = pypcd4.PointCloud.from_path(src).numpy(("rgb",))
        assert np.array_equal(got.numpy(("rgb",)).view(np.uint32), source_rgb.view(np.uint32))
        assert len(o3d.io.read_point_cloud(str(out), remove_nan_points=False).points) == h * w


@needs_realdata
def test_organized_pcl_scan_stays_organized(tmp_path):
    src = REALDATA / "pcl" / "table_scene_mug_stereo_textured.pcd"
    out = apply(tmp_path, src, "t.pcd")
    head = out.read_bytes()[:400].decode(errors="replace")
    assert "WIDTH 640" in head and "HEIGHT 480" in head and "DATA binary_compressed" in head
    a, b = io.load(src).points, io.load(out).points
    assert np.array_equal(np.isnan(a), np.isnan(b))
    fin = np.isfinite(a).all(1)
    assert np.abs(b[fin] - moved(a[fin])).max() < 1e-5


# --- OBJ, OFF, STL, GLB, text -----------------------------------------------------------------------------


def test_obj_from_trimesh_only_v_and_vn_lines_change(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.creation.box()
    mesh.visual = trimesh.visual.TextureVisuals(uv=np.random.default_rng(0).random((len(mesh.vertices), 2)))
    src = tmp_path / "box.obj"
    mesh.export(src, include_normals=True)
    quad = "\n".join(["o quads", "usemtl none", "f 1 2 3 4", "g side", "f 5 6 7 8", "# end", ""])
    src.write_text(src.read_text() + quad)
    out = apply(tmp_path, src, "moved.obj")
    a, b = src.read_bytes().splitlines(), out.read_bytes().splitlines()
    assert len(a) == len(b)
    for la, lb in zip(a, b):
        key = la.split()[:1]
        if key in ([b"v"], [b"vn"]):
            va, vb = np.array(la.split()[1:4], float), np.array(lb.split()[1:4], float)
            exp = moved(va[None])[0] if key == [b"v"] else va @ R.T
            assert np.abs(vb - exp).max() < 1e-15
            assert la.split()[4:] == lb.split()[4:]
        else:
            assert la == lb
    assert np.abs(io.load(out).points - moved(io.load(src).points)).max() < 1e-14
    trimesh.load(out, process=False, force="mesh")   # trimesh reads it (and splits vertices by uv/normal)


@needs_realdata
def test_real_obj_keeps_every_other_line(tmp_path):
    src = REALDATA / "trimesh" / "fuze.obj"
    out = apply(tmp_path, src, "fuze.obj")
    a, b = src.read_bytes().splitlines(), out.read_bytes().splitlines()
    changed = [la.split()[0] for la, lb in zip(a, b) if la != lb]
    assert len(a) == len(b) and set(changed) <= {b"v", b"vn"}
    assert b"mtllib" in out.read_bytes() and b"vt " in out.read_bytes()


def test_off_stl_glb_from_trimesh(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.creation.icosphere(subdivisions=1)
    for name in ("m.off", "m.stl", "m.glb"):
        src = tmp_path / name
        mesh.export(src)
        out = apply(tmp_path, src, "moved_" + name)
        back = trimesh.load(out, process=False, force="mesh")
        assert np.abs(back.vertices - moved(io.load(src).points)).max() < 1e-6, name
    # STL facet normals follow the rotation
    stl = trimesh.load(tmp_path / "moved_m.stl", process=False)
    raw = np.frombuffer((tmp_path / "moved_m.stl").read_bytes()[84:], dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)),
                                                                           ("a", "<u2")])
    assert np.abs(raw["n"] - stl.face_normals).max() < 1e-5
    # GLB: the scene is moved by a root node, the binary buffer is byte-identical
    src, out = (tmp_path / "m.glb").read_bytes(), (tmp_path / "moved_m.glb").read_bytes()
    assert out.endswith(src[20 + int.from_bytes(src[12:16], "little"):])


def test_xyzn_normals_rotated_and_other_columns_kept(tmp_path):
    pts, nrm, _ = sample_cloud(20)
    src = tmp_path / "a.xyzn"
    np.savetxt(src, np.c_[pts, nrm, np.arange(20)], fmt="%.6f", header="x y z nx ny nz i")
    out = apply(tmp_path, src, "b.xyzn")
    got = np.loadtxt(out)
    src_vals = np.loadtxt(src)
    assert np.abs(got[:, :3] - moved(src_vals[:, :3])).max() < 1e-14
    assert np.abs(got[:, 3:6] - src_vals[:, 3:6] @ R.T).max() < 1e-15
    assert out.read_text().splitlines()[0] == src.read_text().splitlines()[0]
    assert [line.split()[6] for line in out.read_text().splitlines()[1:]] == \
        [line.split()[6] for line in src.read_text().splitlines()[1:]]


def test_conversion_says_what_is_dropped(tmp_path):
    o3d = pytest.importorskip("open3d")
    src = tmp_path / "a.ply"
    o3d.io.write_point_cloud(str(src), o3d_cloud(*sample_cloud()))
    mat = tmp_path / "T.txt"
    np.savetxt(mat, T)
    proc = run("apply", mat, src, tmp_path / "a.xyz", check_rc=0)
    assert "only coordinates are kept" in proc.stdout


# --- CloudCompare as a peer --------------------------------------------------------------------------------

CLOUDCOMPARE = shutil.which("CloudCompare")
needs_cloudcompare = pytest.mark.skipif(CLOUDCOMPARE is None, reason="CloudCompare not installed "
                                        "(apt-get install cloudcompare; .ci/install does)")


def cloudcompare(*args, cwd):
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    proc = subprocess.run([CLOUDCOMPARE, "-SILENT", "-AUTO_SAVE", "OFF", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:]


def read_asc(path):
    lines = path.read_text().splitlines()
    header = lines[0].lstrip("/").split()
    return header, np.loadtxt(lines[1:], ndmin=2)


@needs_cloudcompare
def test_cloudcompare_apply_trans_equals_ours_and_reads_our_output(tmp_path):
    o3d = pytest.importorskip("open3d")
    pts, nrm, rgb = sample_cloud(200)
    src = tmp_path / "a.ply"
    o3d.io.write_point_cloud(str(src), o3d_cloud(pts, nrm, rgb))
    # our matrix, from a real alignment
    tgt = tmp_path / "b.ply"
    o3d.io.write_point_cloud(str(tgt), o3d_cloud(moved(pts), nrm @ R.T, rgb))
    run("align", src, tgt, "--matrix-out", tmp_path / "M.txt", "--aligned", tmp_path / "ours.ply", check_rc=0)
    cloudcompare("-O", src, "-APPLY_TRANS", "M.txt", "-C_EXPORT_FMT", "ASC", "-PREC", "12", "-ADD_HEADER",
                 "-SAVE_CLOUDS", "FILE", "cc.asc", cwd=tmp_path)
    cloudcompare("-O", "ours.ply", "-C_EXPORT_FMT", "ASC", "-PREC", "12", "-ADD_HEADER", "-SAVE_CLOUDS", "FILE",
                 "ours.asc", cwd=tmp_path)
    h1, cc = read_asc(tmp_path / "cc.asc")
    h2, ours = read_asc(tmp_path / "ours.asc")
    assert h1 == h2 and h1[:3] == ["X", "Y", "Z"] and "Nx" in h1 and "R" in h1
    eps = 2.0**-23 * np.abs(moved(pts)).max()                   # CloudCompare holds coordinates as float32
    assert np.abs(cc[:, :3] - ours[:, :3]).max() <= 2 * eps
    assert np.abs(ours[:, :3] - moved(pts)).max() <= eps
    n = [h1.index(c) for c in ("Nx", "Ny", "Nz")]
    # CloudCompare quantises normals (about 0.2 degrees): both its -APPLY_TRANS and its reading of our file
    assert np.abs(cc[:, n] - nrm @ R.T).max() < 1e-2 and np.abs(ours[:, n] - nrm @ R.T).max() < 1e-2
    c = [h1.index(c) for c in ("R", "G", "B")]
    assert np.array_equal(cc[:, c], ours[:, c])
    assert np.array_equal(ours[:, c], np.round(rgb * 255))


@needs_cloudcompare
def test_cloudcompare_reads_our_meshes(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.creation.icosphere(subdivisions=1)
    for name in ("m.obj", "m.off", "m.stl"):
        mesh.export(tmp_path / name)
        apply(tmp_path, tmp_path / name, "moved_" + name)
        cloudcompare("-O", "moved_" + name, "-M_EXPORT_FMT", "PLY", "-PLY_EXPORT_FMT", "ASCII", "-SAVE_MESHES",
                     "FILE", f"cc_{name}.ply", cwd=tmp_path)
        back = io.load(tmp_path / f"cc_{name}.ply").points
        exp = moved(io.load(tmp_path / name).points)
        if name.endswith(".stl"):     # CloudCompare merges the soup's duplicate vertices
            assert np.abs(back[:, None] - exp[None]).min(axis=1).max() < 1e-5
        else:
            assert np.abs(back - exp).max() < 1e-5      # its ASCII PLY has 6 decimals


# --- nothing misread ---------------------------------------------------------------------------------------

BAD = {
    "comma.csv": ("17,71,31,31,82,11\n1,5,2,5,3,5\n", "decimal comma"),
    "comma.xyz": ("17,71 31,31 82,11\n", "decimal commas"),
    "semi.csv": ("17,71;31,31;82,11\n", "decimal comma"),
    "underscore.xyz": ("1_000 2 3\n4 5 6\n", "digit separator"),
    "arabic.xyz": ("\u0661 2 3\n4 5 6\n", "non-ASCII"),
    "five.txt": ("1 2 3 4 5\n", "5 columns"),
    "eight.csv": ("1,2,3,4,5,6,7,8\n", "give --format tum or --format euroc"),
    "count.pts": ("3\n1 2 3\n4 5 6\n", "declares 3 points"),
    "neg.off": ("OFF\n-4 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", "non-negative"),
    "extra.off": ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n9 9 9\n", "data after"),
    "short.off": ("OFF\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", "truncated OFF"),
    "rows.ply": ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
                 "end_header\n0 0 0\n1 1 1\n2 2 2\n3 3 3\n", "declares 2 rows"),
    "sep.ply": ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
                "end_header\n0 0 1_0\n1 1 1\n", "digit separator"),
    "sep.obj": ("v 1_0 0 0\nv 0 1 0\nv 0 0 1\n", "digit separator"),
    "face.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 \u0663\n", "is not an integer index"),
    "face.off": ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2_0\n", "expected a face"),
    "vcg.ply": ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
                "3 0 1 2 7 7\n3 0 1 2\n", "data after the 4 rows"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_misreadable_text_is_refused(tmp_path, name):
    text, fragment = BAD[name]
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    with pytest.raises(rotorreg.RotorregError) as e:
        io.load(path)
    msg = str(e.value)
    assert fragment in msg and str(path) in msg and "\n" not in msg


def test_binary_trailing_and_missing_bytes_are_refused(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    v = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    src = tmp_path / "b.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")]).write(str(src))
    (tmp_path / "trail.ply").write_bytes(src.read_bytes() + b"\x01\x02")
    header = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\n"
              "DATA binary\n").encode()
    (tmp_path / "trail.pcd").write_bytes(header + bytes(24) + b"\x07")
    (tmp_path / "short.pcd").write_bytes(header + bytes(20))
    np.save(tmp_path / "a.npy", np.zeros((3, 3)))
    (tmp_path / "trail.npy").write_bytes((tmp_path / "a.npy").read_bytes() + b"\0" * 8)
    assert io.load(tmp_path / "a.npy").points.shape == (3, 3)
    for name, fragment in [("trail.ply", "trailing bytes"), ("trail.pcd", "trailing bytes"),
                           ("short.pcd", "truncated"), ("trail.npy", "trailing bytes")]:
        with pytest.raises(rotorreg.RotorregError, match=fragment):
            io.load(tmp_path / name)
    # polygons (variable-length lists) then one byte too many
    faces = np.empty(2, dtype=[("vertex_indices", "O")])
    faces["vertex_indices"] = [np.array([0, 1, 2, 3], dtype=np.int32), np.array([0, 1, 2], dtype=np.int32)]
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex"), plyfile.PlyElement.describe(faces, "face")]
                    ).write(str(tmp_path / "poly.ply"))
    assert io.load(tmp_path / "poly.ply").faces.shape == (3, 3)
    (tmp_path / "poly_trail.ply").write_bytes((tmp_path / "poly.ply").read_bytes() + b"\0")
    with pytest.raises(rotorreg.RotorregError, match="trailing bytes"):
        io.load(tmp_path / "poly_trail.ply")
    trimesh = pytest.importorskip("trimesh")
    trimesh.creation.box().export(tmp_path / "box.glb")
    (tmp_path / "trail.glb").write_bytes((tmp_path / "box.glb").read_bytes() + b"\0" * 8)
    with pytest.raises(rotorreg.RotorregError, match="trailing data"):
        io.load(tmp_path / "trail.glb")


def test_cli_refusal_leaves_outputs_untouched(tmp_path):
    bad = tmp_path / "comma.csv"
    bad.write_text("17,71,31,31,82,11\n")
    out = tmp_path / "t.json"
    out.write_text("old")
    proc = run("align", bad, bad.with_name("other.csv"), "-o", out)
    (tmp_path / "other.csv").write_text("1,2,3\n")
    proc = run("align", bad, tmp_path / "other.csv", "-o", out)
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and "decimal comma" in proc.stderr
    assert out.read_text() == "old"


# --- trajectories ------------------------------------------------------------------------------------------


def make_trajectory(n=120, seed=2):
    rng = np.random.default_rng(seed)
    stamps = 1305031102.0 + np.arange(n) * 0.033
    pos = np.cumsum(rng.normal(size=(n, 3)) * 0.05, axis=0)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return stamps, pos, q


def write_tum(path, stamps, pos, q):
    with open(path, "w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, p, qq in zip(stamps, pos, q):
            fh.write("%.6f %.9f %.9f %.9f %.9f %.9f %.9f %.9f\n" % (t, *p, qq[1], qq[2], qq[3], qq[0]))


def estimate_of(stamps, pos, q, scale=1.0, seed=3):
    """An estimate: the ground truth seen from another frame (and scale), with noise, every other pose."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    Rw = Rotation.from_matrix(R)
    est_pos = Rw.inv().apply(pos - T[:3, 3]) / scale + rng.normal(size=pos.shape) * 0.01
    est_q = (Rw.inv() * Rotation.from_quat(q[:, [1, 2, 3, 0]])).as_quat()[:, [3, 0, 1, 2]]
    return stamps[::2] + 0.002, est_pos[::2], est_q[::2]


def evo_ape(ref_path, est_path, fmt, correct_scale):
    evo = pytest.importorskip("evo")  # noqa: F841
    from evo.core import metrics, sync
    from evo.tools import file_interface

    if fmt == "tum":
        ref, est = file_interface.read_tum_trajectory_file(ref_path), file_interface.read_tum_trajectory_file(est_path)
        ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    elif fmt == "euroc":
        ref = file_interface.read_euroc_csv_trajectory(ref_path)
        est = file_interface.read_euroc_csv_trajectory(est_path)
        ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    else:
        ref, est = file_interface.read_kitti_poses_file(ref_path), file_interface.read_kitti_poses_file(est_path)
    est.align(ref, correct_scale=correct_scale)
    out = {}
    for relation, key in ((metrics.PoseRelation.translation_part, "t"), (metrics.PoseRelation.rotation_angle_deg,
                                                                         "r")):
        ape = metrics.APE(relation)
        ape.process_data((ref, est))
        out[key] = ape.get_all_statistics()
    return out, est


def assert_matches_evo(ours, evo_stats, rel=1e-9):
    for key, value in evo_stats.items():
        assert abs(ours[key] - value) <= rel * abs(value), (key, ours[key], value)


@pytest.mark.parametrize("scale", [False, True])
def test_tum_ape_equals_evo(tmp_path, scale):
    pytest.importorskip("evo")
    stamps, pos, q = make_trajectory()
    gt, est = tmp_path / "gt.txt", tmp_path / "est.txt"
    write_tum(gt, stamps, pos, q)
    write_tum(est, *estimate_of(stamps, pos, q, scale=1.7 if scale else 1.0))
    rep = rotorreg.align_files(est, gt, scale=scale, aligned=tmp_path / "aligned.txt")
    evo_stats, evo_est = evo_ape(gt, est, "tum", scale)
    assert rep.data["source"]["format"] == "tum" and rep.data["metrics"]["n"] == 60
    assert_matches_evo(rep.data["metrics"], evo_stats["t"])
    for key in ("rmse", "mean", "median", "max", "min"):
        assert abs(rep.data["metrics"]["rotation_deg"][key] - evo_stats["r"][key]) <= 1e-9 * evo_stats["r"][key]
    # --aligned: the estimate moved, in TUM, as evo aligns it
    from evo.tools import file_interface

    ours = file_interface.read_tum_trajectory_file(tmp_path / "aligned.txt")
    assert np.array_equal(ours.timestamps, file_interface.read_tum_trajectory_file(est).timestamps)
    assert np.abs(ours.positions_xyz - evo_est.positions_xyz).max() < 1e-9
    qa, qb = ours.orientations_quat_wxyz, evo_est.orientations_quat_wxyz
    assert np.abs(np.abs(np.sum(qa * qb, axis=1)) - 1).max() < 1e-12


def test_kitti_and_euroc_ape_equal_evo(tmp_path):
    pytest.importorskip("evo")
    from scipy.spatial.transform import Rotation

    stamps, pos, q = make_trajectory(80)
    est_t, est_p, est_q = estimate_of(stamps, pos, q, seed=4)
    # KITTI: every pose (no timestamps), 12 numbers per row
    def kitti(path, p, qq):
        Rm = Rotation.from_quat(qq[:, [1, 2, 3, 0]]).as_matrix()
        np.savetxt(path, np.concatenate([Rm, p[:, :, None]], axis=2).reshape(-1, 12), fmt="%.12e")
    kitti(tmp_path / "gt_k.txt", pos[::2], q[::2])
    kitti(tmp_path / "est_k.txt", est_p, est_q)
    rep = rotorreg.align_files(tmp_path / "est_k.txt", tmp_path / "gt_k.txt", aligned=tmp_path / "al_k.txt")
    evo_stats, evo_est = evo_ape(tmp_path / "gt_k.txt", tmp_path / "est_k.txt", "kitti", False)
    assert rep.data["source"]["format"] == "kitti"
    assert_matches_evo(rep.data["metrics"], evo_stats["t"])
    al = np.loadtxt(tmp_path / "al_k.txt").reshape(-1, 3, 4)
    assert np.abs(al[:, :, 3] - evo_est.positions_xyz).max() < 1e-9
    # EuRoC: nanosecond stamps, w first, 17 columns
    def euroc(path, t, p, qq):
        with open(path, "w") as fh:
            fh.write("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
                     "q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x, b_w_RS_S_y, "
                     "b_w_RS_S_z, b_a_RS_S_x, b_a_RS_S_y, b_a_RS_S_z\n")
            for ti, pi, qi in zip(t, p, qq):
                fh.write(",".join([str(int(round(ti * 1e9)))] + ["%.9f" % v for v in (*pi, *qi)] +
                                  ["0.1", "0.2", "0.3", "0.01", "0.02", "0.03", "0.5", "0.6", "0.7"]) + "\n")
    euroc(tmp_path / "gt.csv", stamps, pos, q)
    euroc(tmp_path / "est.csv", est_t, est_p, est_q)
    rep = rotorreg.align_files(tmp_path / "est.csv", tmp_path / "gt.csv", aligned=tmp_path / "al.csv")
    evo_stats, _ = evo_ape(tmp_path / "gt.csv", tmp_path / "est.csv", "euroc", False)
    assert rep.data["source"]["format"] == "euroc" and rep.data["metrics"]["n"] == 40
    assert_matches_evo(rep.data["metrics"], evo_stats["t"])
    rows = (tmp_path / "al.csv").read_text().splitlines()
    assert rows[0] == (tmp_path / "est.csv").read_text().splitlines()[0]
    assert all(r.split(",")[-6:] == ["0.01", "0.02", "0.03", "0.5", "0.6", "0.7"] for r in rows[1:])


def test_trajectory_cli_and_offset(tmp_path):
    stamps, pos, q = make_trajectory(60)
    gt, est = tmp_path / "gt", tmp_path / "est.tum"
    write_tum(gt, stamps, pos, q)
    t, p, qq = estimate_of(stamps, pos, q)
    write_tum(est, t + 5.0, p, qq)
    proc = run("align", est, gt)
    assert proc.returncode == 1 and "no timestamps match" in proc.stderr
    proc = run("align", est, gt, "--t-offset", "-5", "--json", check_rc=0)
    assert '"rotation_deg"' in proc.stdout and '"pairs": 30' in proc.stdout
    summary = run("align", est, gt, "--t-offset", "-5", check_rc=0).stdout
    assert "30 of 30 source poses associated" in summary and "rotation err" in summary
    proc = run("align", est, gt, "--format", "nope")
    assert proc.returncode == 2 and "--format nope" in proc.stderr
    # a trajectory written to a point format gets its positions, and says so
    mat = tmp_path / "T.txt"
    np.savetxt(mat, T)
    proc = run("apply", mat, est, tmp_path / "est.ply", check_rc=0)
    assert "only coordinates" in proc.stdout
    assert np.abs(io.load(tmp_path / "est.ply").points - moved(io.load(est).points)).max() < 1e-14
    # a KITTI-shaped file is never read as points
    kitti = tmp_path / "poses.txt"
    np.savetxt(kitti, np.tile(np.c_[np.eye(3), np.ones(3)].ravel()[None], (5, 1)))
    assert io.load(kitti).format == "kitti"
    assert io.load(kitti, "xyz").points.shape == (5, 3)


# --- Python objects in -------------------------------------------------------------------------------------


def test_register_takes_open3d_and_trimesh_objects():
    o3d = pytest.importorskip("open3d")
    trimesh = pytest.importorskip("trimesh")
    mesh = o3d.geometry.TriangleMesh.create_torus()
    moved_mesh = o3d.geometry.TriangleMesh(mesh)
    moved_mesh.transform(T)
    for a, b in [(mesh, moved_mesh), (o3d.geometry.PointCloud(mesh.vertices),
                                      o3d.geometry.PointCloud(moved_mesh.vertices))]:
        res = rotorreg.register(a, b)
        assert np.abs(res.matrix - T).max() < 1e-14
        a.transform(res.transformation)
        va = np.asarray(a.vertices if hasattr(a, "vertices") else a.points)
        vb = np.asarray(b.vertices if hasattr(b, "vertices") else b.points)
        assert np.abs(va - vb).max() < 1e-14
    t = trimesh.creation.icosphere()
    t2 = t.copy()
    t2.apply_transform(T)
    res = rotorreg.register(t, t2)
    assert np.abs(res.matrix - T).max() < 1e-14
    res = rotorreg.register(trimesh.PointCloud(t.vertices), trimesh.PointCloud(t2.vertices))
    t.apply_transform(res.transformation)
    assert np.abs(t.vertices - t2.vertices).max() < 1e-14


# --- conversions: every format we write is read back by the peers ------------------------------------------


def test_every_saved_format_reads_back_in_open3d_and_trimesh(tmp_path):
    o3d = pytest.importorskip("open3d")
    trimesh = pytest.importorskip("trimesh")
    rng = np.random.default_rng(8)
    pts = rng.normal(size=(30, 3)) * 5
    faces = np.r_[rng.permutation(30).reshape(10, 3), rng.integers(0, 30, size=(10, 3))]   # every vertex used
    readers = {".ply": ("o3d", "trimesh"), ".pcd": ("o3d",), ".obj": ("o3d", "trimesh"), ".off": ("o3d", "trimesh"),
               ".stl": ("o3d", "trimesh"), ".glb": ("trimesh",), ".xyz": ("o3d",), ".pts": ("o3d",)}
    for suffix, peers in readers.items():
        path = tmp_path / f"s{suffix}"
        io.save(path, pts, faces)
        tol = 2.0**-23 * 5 * np.abs(pts).max() if suffix in (".stl", ".glb") else 0.0
        exp = io.load(path).points
        assert np.abs(exp - pts).max() <= tol if suffix != ".stl" else True, suffix
        for peer in peers:
            if peer == "o3d":
                if suffix in (".pcd", ".xyz", ".pts"):
                    got = np.asarray(o3d.io.read_point_cloud(str(path)).points)
                else:
                    got = np.asarray(o3d.io.read_triangle_mesh(str(path)).vertices)
            else:
                got = np.asarray(trimesh.load(path, process=False, force="mesh").vertices)
            if suffix == ".stl" or (suffix, peer) == (".obj", "o3d"):
                # a triangle soup, vertices possibly merged by the reader (STL), or re-ordered by face and held
                # as float32 (Open3D's OBJ reader): each of ours is one of theirs
                ref = pts[faces].reshape(-1, 3) if suffix == ".stl" else pts
                tol = max(tol, 2.0**-23 * np.abs(pts).max())
                assert np.abs(got[:, None] - ref[None]).max(axis=2).min(axis=0).max() <= tol, (suffix, peer)
            else:
                if (suffix, peer) == (".off", "o3d"):     # Open3D's OFF reader holds float32
                    tol = max(tol, 2.0**-24 * np.abs(pts).max())
                assert np.abs(got - pts).max() <= tol, (suffix, peer)
