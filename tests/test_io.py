"""Tests of rotorreg.io: every real file loads with the right count and order, checked against an
independent reading of its bytes; bad input gives a one-line FileError naming the file; round
trips; atomic writes; correspondence and weight files."""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import pickle
import pkgutil
import stat
import struct
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from rotorreg import io as rio
from rotorreg.errors import DependencyError, FileError, InputError

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
TM = REALDATA / "trimesh"
PCL = REALDATA / "pcl"
needs_realdata = pytest.mark.skipif(
    not REALDATA.is_dir(),
    reason=f"real test files not found: expected the shared folder at {REALDATA}",
)


def assert_file_error(excinfo, path, *fragments):
    """The error is a FileError whose one-line message names the file and says what it must."""
    err = excinfo.value
    assert isinstance(err, FileError)
    text = str(err)
    assert "\n" not in text, text
    assert str(path) in text, text
    assert err.path == str(path)
    for fragment in fragments:
        assert fragment in text, text


# --------------------------------------------------------------------------------------------
# independent readers (no rotorreg code): parse the bytes by hand

_PLY_NP = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4",
           "uint": "u4", "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1",
           "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}  # fmt: skip


def ref_ply_header(raw: bytes):
    end = raw.index(b"end_header") + len(b"end_header")
    end = raw.index(b"\n", end) + 1
    fmt, elements = None, []
    for line in raw[:end].decode("ascii").splitlines():
        t = line.split()
        if t and t[0] == "format":
            fmt = t[1]
        elif t and t[0] == "element":
            elements.append([t[1], int(t[2]), []])
        elif t and t[0] == "property":
            elements[-1][2].append((t[-1], t[1:-1]))
    return fmt, elements, end


def ref_ply_ascii(path: Path):
    """Vertices (x, y, z as their declared type) and face index lists of an ASCII PLY."""
    raw = path.read_bytes()
    fmt, elements, end = ref_ply_header(raw)
    assert fmt == "ascii"
    lines = raw[end:].decode("ascii").splitlines()
    (vname, nv, vprops), *rest = elements
    assert vname == "vertex"
    names = [n for n, _ in vprops]
    cols = [names.index(c) for c in "xyz"]
    types = [_PLY_NP[vprops[c][1][0]] for c in cols]
    pts = np.array(
        [[np.dtype(t).type(float(line.split()[c])) for c, t in zip(cols, types)] for line in lines[:nv]],
        dtype=np.float64,
    )
    faces = []
    if rest and rest[0][0] == "face":
        for line in lines[nv : nv + rest[0][1]]:
            t = line.split()
            faces.append([int(v) for v in t[1 : 1 + int(t[0])]])
    return pts, faces


def ref_fan(polys):
    return np.array([[q[0], q[k], q[k + 1]] for q in polys for k in range(1, len(q) - 1)])


def ref_ply_binary_vertices(path: Path):
    raw = path.read_bytes()
    fmt, elements, end = ref_ply_header(raw)
    assert fmt == "binary_little_endian"
    vname, nv, vprops = elements[0]
    dtype = np.dtype([(n, "<" + _PLY_NP[t[0]]) for n, t in vprops])
    v = np.frombuffer(raw, dtype=dtype, count=nv, offset=end)
    return np.stack([v[c].astype(np.float64) for c in "xyz"], axis=1), raw, end + nv * dtype.itemsize


def ref_fuze_binary_faces(raw: bytes, pos: int, count: int):
    """Face rows of fuze.ply: list uchar int vertex_indices, list uchar float texcoord, 4 uchar."""
    faces = []
    for _ in range(count):
        n = raw[pos]
        faces.append(struct.unpack_from(f"<{n}i", raw, pos + 1))
        pos += 1 + 4 * n
        m = raw[pos]
        pos += 1 + 4 * m + 4
    assert pos == len(raw)
    return np.array(faces)


def ref_obj(path: Path):
    verts, faces = [], []
    for line in path.read_text(errors="replace").splitlines():
        t = line.split()
        if t[:1] == ["v"]:
            verts.append([float(x) for x in t[1:4]])
        elif t[:1] == ["f"]:
            faces.append([int(x.split("/")[0]) - 1 for x in t[1:]])
    return np.array(verts), faces


def ref_off(path: Path):
    lines = [ln.split("#")[0].strip() for ln in path.read_text().splitlines()]
    lines = [ln for ln in lines if ln]
    assert lines[0] == "OFF"
    nv, nf = (int(x) for x in lines[1].split()[:2])
    pts = np.array([[float(x) for x in ln.split()[:3]] for ln in lines[2 : 2 + nv]])
    faces = [[int(x) for x in ln.split()[1 : 1 + int(ln.split()[0])]] for ln in lines[2 + nv : 2 + nv + nf]]
    return pts, faces


def ref_stl_binary(path: Path):
    raw = path.read_bytes()
    (n,) = struct.unpack_from("<I", raw, 80)
    rec = np.dtype([("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    assert 84 + n * rec.itemsize == len(raw)
    return np.frombuffer(raw, dtype=rec, count=n, offset=84)["v"].reshape(-1, 3).astype(np.float64)


def ref_xyz(path: Path):
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    return np.array([[float(x) for x in ln.split()[:3]] for ln in lines])


def ref_pcd(path: Path):
    """Header dict, data offset and raw bytes of a PCD file, parsed by hand."""
    raw = path.read_bytes()
    header, pos = {}, 0
    while "DATA" not in header:
        nl = raw.index(b"\n", pos)
        line = raw[pos:nl].decode("ascii").strip()
        pos = nl + 1
        if line and not line.startswith("#"):
            key, *vals = line.split()
            header[key] = vals
    return header, pos, raw


def ref_pcd_dtype(header):
    np_type = {("F", "4"): "<f4", ("F", "8"): "<f8", ("U", "1"): "<u1", ("U", "4"): "<u4",
               ("I", "4"): "<i4", ("U", "2"): "<u2", ("I", "2"): "<i2", ("I", "1"): "<i1"}  # fmt: skip
    return [(f, np_type[(t, s)]) for f, t, s in zip(header["FIELDS"], header["TYPE"], header["SIZE"])]


def lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Pure-Python LZF decoder (the format PCL uses for DATA binary_compressed)."""
    out, i, n = bytearray(), 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            out += data[i : i + ctrl + 1]
            i += ctrl + 1
            continue
        length = ctrl >> 5
        ref = len(out) - ((ctrl & 0x1F) << 8) - 1
        if length == 7:
            length += data[i]
            i += 1
        ref -= data[i]
        i += 1
        length += 2
        if ref + length <= len(out):
            out += out[ref : ref + length]
        else:  # overlapping back-reference: byte by byte
            for k in range(length):
                out.append(out[ref + k])
    assert len(out) == out_len
    return bytes(out)


def ref_pcd_compressed_xyz(path: Path, decompress):
    header, pos, raw = ref_pcd(path)
    assert header["DATA"] == ["binary_compressed"]
    n = int(header["POINTS"][0])
    comp, uncomp = struct.unpack_from("<II", raw, pos)
    buf = decompress(raw[pos + 8 : pos + 8 + comp], uncomp)
    cols, off = {}, 0
    for name, dt in ref_pcd_dtype(header):  # field-major: all x, then all y, ...
        size = np.dtype(dt).itemsize * n
        cols[name] = np.frombuffer(buf[off : off + size], dtype=dt)
        off += size
    return np.stack([cols[c].astype(np.float64) for c in "xyz"], axis=1)


def ref_glb(path: Path):
    """World positions and triangles of a one-mesh GLB, from its JSON and BIN chunks."""
    raw = path.read_bytes()
    magic, _, total = struct.unpack_from("<4sII", raw, 0)
    assert magic == b"glTF" and total == len(raw)
    jlen, _ = struct.unpack_from("<II", raw, 12)
    gltf = json.loads(raw[20 : 20 + jlen])
    blen, _ = struct.unpack_from("<II", raw, 20 + jlen)
    binary = raw[28 + jlen : 28 + jlen + blen]

    def accessor(i, comps, dtype):
        acc = gltf["accessors"][i]
        view = gltf["bufferViews"][acc["bufferView"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        itemsize = np.dtype(dtype).itemsize * comps
        stride = view.get("byteStride", itemsize)
        rows = [
            np.frombuffer(binary, dtype=dtype, count=comps, offset=start + k * stride)
            for k in range(acc["count"])
        ]
        return np.array(rows)

    prim = gltf["meshes"][0]["primitives"][0]
    pos = accessor(prim["attributes"]["POSITION"], 3, "<f4").astype(np.float64)
    idx = accessor(prim["indices"], 1, "<u2").reshape(-1, 3)
    # the chain of node matrices from the scene root down to the node holding mesh 0
    nodes = gltf["nodes"]
    parent = {c: i for i, node in enumerate(nodes) for c in node.get("children", [])}
    k = next(i for i, node in enumerate(nodes) if node.get("mesh") == 0)
    world = np.eye(4)
    while k is not None:
        local = np.array(nodes[k].get("matrix", np.eye(4).ravel()), dtype=np.float64).reshape(4, 4).T
        world = local @ world
        k = parent.get(k)
    return pos @ world[:3, :3].T + world[:3, 3], idx, gltf, binary


# --------------------------------------------------------------------------------------------
# import cost and the result type


def test_import_is_cheap():
    code = (
        "import sys, rotorreg.io\n"
        "heavy = [m for m in ('trimesh', 'plyfile', 'pypcd4', 'open3d', 'pydantic', 'laspy', 'pye57') if m in sys.modules]\n"
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_supported_suffixes():
    assert set(rio.SUPPORTED_SUFFIXES) == {
        ".ply", ".obj", ".off", ".stl", ".glb", ".gltf", ".pcd", ".xyz", ".xyzn", ".xyzrgb",
        ".pts", ".txt", ".csv", ".npy", ".tum", ".las", ".laz", ".e57",
    }  # fmt: skip
    assert all(s == s.lower() and s.startswith(".") for s in rio.SUPPORTED_SUFFIXES)
    assert set(rio.SAVE_SUFFIXES) <= set(rio.SUPPORTED_SUFFIXES)


def test_suffix_table_merges_every_format_module():
    """Every suffix has exactly one loader (and at most one saver) among the modules of rotorreg.io, and the
    merged tables hold all of them, in SUPPORTED_SUFFIXES and SAVE_SUFFIXES order."""
    modules = [importlib.import_module(f"{rio.__name__}.{m.name}") for m in pkgutil.iter_modules(rio.__path__)]
    for table, merged, suffixes in [
        ("LOADERS", rio._LOADERS, rio.SUPPORTED_SUFFIXES),
        ("SAVERS", rio._SAVERS, rio.SAVE_SUFFIXES),
    ]:
        claims = {}
        for module in modules:
            for suffix, function in getattr(module, table, {}).items():
                claims.setdefault(suffix, []).append(function)
        assert {s: len(f) for s, f in claims.items()} == dict.fromkeys(claims, 1), table
        assert {s: f[0] for s, f in claims.items()} == merged, f"a module's {table} is not merged"
        assert suffixes == tuple(s for s in merged if s)   # "" (no suffix) is read, not listed


def test_merge_refuses_a_suffix_claimed_twice():
    first = types.SimpleNamespace(__name__="first", LOADERS={".xyz": len})
    second = types.SimpleNamespace(__name__="second", LOADERS={".xyz": abs})
    with pytest.raises(RuntimeError, match=r"second\.LOADERS claims '\.xyz'"):
        rio._merge((first, second), "LOADERS")


def test_geometry_type():
    pts = np.arange(12, dtype=np.float32).reshape(4, 3)[::-1]  # not contiguous, float32
    g = rio.Geometry(points=pts, faces=[[0, 1, 2]], path=Path("a.ply"), format="ply")
    assert g.points.dtype == np.float64 and g.points.flags.c_contiguous
    assert g.faces.dtype == np.int64 and g.is_mesh and g.path == "a.ply"
    assert not rio.Geometry(points=np.zeros((2, 3)), faces=None, path="p", format="xyz").is_mesh
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.points = np.zeros((1, 3))
    with pytest.raises(InputError):
        rio.Geometry(points=np.zeros((4, 2)), faces=None, path="p", format="xyz")
    with pytest.raises(InputError, match="references vertex 9"):
        rio.Geometry(points=np.zeros((4, 3)), faces=[[0, 1, 9]], path="p", format="ply")


# --------------------------------------------------------------------------------------------
# real files: count and order against an independent reading


def check_geometry(g, path, fmt):
    assert g.points.dtype == np.float64 and g.points.flags.c_contiguous
    assert g.points.ndim == 2 and g.points.shape[1] == 3
    assert g.path == str(path) and g.format == fmt
    if g.faces is not None:
        assert g.faces.dtype == np.int64 and g.faces.shape[1] == 3
        assert g.faces.min() >= 0 and g.faces.max() < len(g.points)


@needs_realdata
@pytest.mark.parametrize(
    "name, n_points, n_faces",
    [("bunny.ply", 8171, 16301), ("fuze_ascii.ply", 502, 1000), ("suzanne.ply", 1966, 32 + 2 * 468),
     ("points_ascii.ply", 5, None)],
)  # fmt: skip
def test_ascii_ply(name, n_points, n_faces):
    path = TM / name
    g = rio.load(path)
    check_geometry(g, path, "ply")
    ref_pts, ref_faces = ref_ply_ascii(path)
    assert len(g.points) == n_points
    np.testing.assert_array_equal(g.points, ref_pts)  # float32 values, exactly, in file order
    if n_faces is None:
        assert g.faces is None
    else:
        assert len(g.faces) == n_faces
        np.testing.assert_array_equal(g.faces, ref_fan(ref_faces))


@needs_realdata
def test_fuze_binary_ply_and_its_ascii_and_obj_twins():
    g = rio.load(TM / "fuze.ply")
    check_geometry(g, TM / "fuze.ply", "ply")
    ref_pts, raw, pos = ref_ply_binary_vertices(TM / "fuze.ply")
    ref_faces = ref_fuze_binary_faces(raw, pos, 1000)
    assert g.points.shape == (502, 3)
    np.testing.assert_array_equal(g.points, ref_pts)
    np.testing.assert_array_equal(g.faces, ref_faces)
    # fuze_ascii.ply's face rows hold more values than its header declares (VCG writes an
    # undeclared texture list); its vertices are the same 502, not trimesh's 664 seam-split ones
    a = rio.load(TM / "fuze_ascii.ply")
    np.testing.assert_array_equal(a.points, g.points)
    np.testing.assert_array_equal(a.faces, g.faces)
    # fuze.obj: the same model, same vertex order (its text is float64, the PLY float32)
    o = rio.load(TM / "fuze.obj")
    np.testing.assert_allclose(o.points, g.points, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(o.faces, g.faces)


@needs_realdata
def test_points_bin_ply():
    g = rio.load(TM / "points_bin.ply")
    ref_pts, _, _ = ref_ply_binary_vertices(TM / "points_bin.ply")
    np.testing.assert_array_equal(g.points, ref_pts)
    assert g.faces is None and not g.is_mesh  # "element face 0": a point cloud
    np.testing.assert_array_equal(g.points, rio.load(TM / "points_ascii.ply").points)


@needs_realdata
@pytest.mark.parametrize(
    "name, n_points, n_faces",
    [("fuze.obj", 502, 1000), ("fandisk.obj", 2877, 5750), ("quadknot.obj", 1440, 2880)],
)
def test_obj_gives_exactly_its_v_lines(name, n_points, n_faces):
    path = TM / name
    g = rio.load(path)
    check_geometry(g, path, "obj")
    ref_pts, ref_faces = ref_obj(path)
    assert g.points.shape == (n_points, 3) and len(g.faces) == n_faces
    np.testing.assert_array_equal(g.points, ref_pts)
    np.testing.assert_array_equal(g.faces, ref_fan(ref_faces))


@needs_realdata
@pytest.mark.parametrize("name, n_points, n_faces", [("ballA.off", 1900, 3796), ("comments.off", 8, 12)])
def test_off(name, n_points, n_faces):
    path = TM / name
    g = rio.load(path)
    check_geometry(g, path, "off")
    ref_pts, ref_faces = ref_off(path)
    assert g.points.shape == (n_points, 3) and len(g.faces) == n_faces
    np.testing.assert_array_equal(g.points, ref_pts)
    # trimesh splits a quad abcd as abc + cda (same triangles as the fan abc + acd) and may
    # list them in another order: compare the triangles as sets of corners
    assert sorted(map(sorted, g.faces.tolist())) == sorted(map(sorted, ref_fan(ref_faces).tolist()))


@needs_realdata
def test_stl_is_a_triangle_soup():
    g = rio.load(TM / "teapot.stl")
    check_geometry(g, TM / "teapot.stl", "stl")
    ref = ref_stl_binary(TM / "teapot.stl")
    assert g.points.shape == (3 * 894, 3)
    np.testing.assert_array_equal(g.points, ref)
    np.testing.assert_array_equal(g.faces, np.arange(3 * 894).reshape(-1, 3))
    # the soup repeats shared corners: none were merged
    assert len(np.unique(g.points, axis=0)) < len(g.points)


@needs_realdata
def test_glb_world_coordinates_in_file_order():
    g = rio.load(TM / "Duck.glb")
    check_geometry(g, TM / "Duck.glb", "glb")
    ref_pts, ref_faces, _, _ = ref_glb(TM / "Duck.glb")
    assert g.points.shape == (2399, 3) and g.faces.shape == (4212, 3)
    np.testing.assert_allclose(g.points, ref_pts, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(g.faces, ref_faces)


@needs_realdata
def test_gltf_with_external_buffer(tmp_path):
    _, _, gltf, binary = ref_glb(TM / "Duck.glb")
    gltf = json.loads(json.dumps(gltf))
    gltf["buffers"][0]["uri"] = "Duck.bin"
    for image in gltf.get("images", []):  # drop the embedded texture: not needed for points
        image.pop("bufferView", None)
        image["uri"] = "missing.png"
    (tmp_path / "Duck.bin").write_bytes(binary)
    (tmp_path / "Duck.gltf").write_text(json.dumps(gltf))
    g = rio.load(tmp_path / "Duck.gltf")
    assert g.format == "gltf"
    glb = rio.load(TM / "Duck.glb")
    np.testing.assert_array_equal(g.points, glb.points)
    np.testing.assert_array_equal(g.faces, glb.faces)


def make_glb(path: Path, meshes, nodes, roots):
    """Write a GLB by hand: ``meshes`` [(positions (k, 3), triangles (m, 3))], glTF ``nodes``."""
    blob, views, accessors, gltf_meshes = b"", [], [], []
    for pos, tri in meshes:
        parts = [(np.asarray(pos, "<f4"), "VEC3", 5126), (np.asarray(tri, "<u2"), "SCALAR", 5123)]
        for data, kind, ctype in parts:
            raw = data.tobytes()
            views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(raw)})
            acc = {"bufferView": len(views) - 1, "componentType": ctype, "type": kind}
            acc["count"] = int(data.size)
            if kind == "VEC3":
                acc.update(count=len(data), min=data.min(0).tolist(), max=data.max(0).tolist())
            accessors.append(acc)
            blob += raw + b"\0" * (-len(raw) % 4)
        n = len(accessors)
        gltf_meshes.append({"primitives": [{"attributes": {"POSITION": n - 2}, "indices": n - 1}]})
    gltf = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": roots}], "nodes": nodes,
        "meshes": gltf_meshes, "accessors": accessors, "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
    }  # fmt: skip
    js = json.dumps(gltf).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js  # JSON chunk
    body += struct.pack("<II", len(blob), 0x004E4942) + blob  # BIN chunk
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)


def test_glb_scene_order_and_transforms(tmp_path):
    tri = [[0, 1, 2]]
    m0 = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32)
    m1 = np.array([[0, 0, 5], [2, 0, 5], [0, 2, 5], [3, 3, 3]], dtype=np.float32)
    nodes = [
        {"mesh": 1, "translation": [10.0, 0.0, 0.0]},  # listed first, but mesh 1
        {"children": [2], "scale": [2.0, 2.0, 2.0]},
        {"mesh": 0, "translation": [0.0, 0.0, 1.0]},  # world = scale 2 after translate (0,0,1)
    ]
    path = tmp_path / "two.glb"
    make_glb(path, [(m0, tri), (m1, [[0, 1, 2], [1, 2, 3]])], nodes, roots=[0, 1])
    g = rio.load(path)
    # file mesh order: mesh 0's instance, then mesh 1's; each in world coordinates
    expected = np.concatenate([2.0 * (m0 + [0, 0, 1]), m1 + [10, 0, 0]])
    np.testing.assert_allclose(g.points, expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(g.faces, [[0, 1, 2], [3, 4, 5], [4, 5, 6]])


@needs_realdata
@pytest.mark.parametrize("name, n_points", [("points_cloudcompare.xyz", 101), ("points_agisoft.xyz", 100)])
def test_xyz_text_with_extra_columns(name, n_points):
    path = TM / name
    g = rio.load(path)
    check_geometry(g, path, "xyz")
    assert g.faces is None
    assert g.points.shape == (n_points, 3)
    np.testing.assert_array_equal(g.points, ref_xyz(path))


@needs_realdata
@pytest.mark.parametrize("name", ["bunny.pcd", "bun0.pcd"])
def test_pcd_ascii(name):
    path = PCL / name
    g = rio.load(path)
    check_geometry(g, path, "pcd")
    header, pos, raw = ref_pcd(path)
    rows = [ln.split() for ln in raw[pos:].decode().splitlines() if ln.strip()]
    ref = np.array([[float(v) for v in r[:3]] for r in rows])
    assert g.points.shape == (397, 3) == ref.shape
    np.testing.assert_array_equal(g.points, ref)


@needs_realdata
def test_pcd_binary():
    path = PCL / "colored_cloud.pcd"
    g = rio.load(path)
    header, pos, raw = ref_pcd(path)
    n = int(header["POINTS"][0])
    v = np.frombuffer(raw, dtype=ref_pcd_dtype(header), count=n, offset=pos)
    assert g.points.shape == (1000, 3)
    np.testing.assert_array_equal(g.points, np.stack([v[c] for c in "xyz"], axis=1).astype(np.float64))


@needs_realdata
def test_pcd_binary_compressed_against_pure_python_lzf():
    g = rio.load(PCL / "milk.pcd")
    assert g.points.shape == (13704, 3)
    np.testing.assert_array_equal(g.points, ref_pcd_compressed_xyz(PCL / "milk.pcd", lzf_decompress))


@needs_realdata
def test_pcd_organized_with_nan_points_kept():
    path = PCL / "table_scene_mug_stereo_textured.pcd"
    g = rio.load(path)
    assert g.points.shape == (640 * 480, 3)
    nan_rows = np.isnan(g.points).any(axis=1)
    assert nan_rows.sum() == 97920 and np.isnan(g.points[nan_rows]).all()
    assert np.isfinite(g.points[~nan_rows]).all()
    assert nan_rows[0]  # the first pixel has no depth: it stays at index 0
    lzf = pytest.importorskip("lzf", reason="python-lzf gives the independent decode")
    ref = ref_pcd_compressed_xyz(path, lzf.decompress)
    np.testing.assert_array_equal(g.points, ref)


# --------------------------------------------------------------------------------------------
# traps that other readers fall into


def test_obj_multi_material_unreferenced_negative_indices(tmp_path):
    # trimesh (process=False, maintain_order=True) splits this into two meshes holding vertex
    # subsets and drops vertex 5; the contract is exactly the v lines in file order
    text = (
        "# test\nmtllib missing.mtl\nv 0 0 0\nv 1 0 0 1.0\nv 0 1 0 0.5 0.5 0.5\nv 0 0 1\nv 5 5 5\n"
        "vt 0 0\nvt 1 0\nvt 0 1\nvn 0 0 1\no first\nusemtl a\nf 1/1/1 2/2/1 3/3/1\n"
        "o second\nusemtl b\nf -4//1 -2//1 -1//1\nf 1 2 3 4\n"
    )
    path = tmp_path / "multi.obj"
    path.write_text(text)
    g = rio.load(path)
    np.testing.assert_array_equal(g.points, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [5, 5, 5]])
    np.testing.assert_array_equal(g.faces, [[0, 1, 2], [1, 3, 4], [0, 1, 2], [0, 2, 3]])


def test_obj_point_cloud(tmp_path):
    path = tmp_path / "cloud.obj"
    path.write_text("v 1 2 3\nv 4 5 6\nv nan inf -inf\n")
    g = rio.load(path)
    assert g.faces is None
    np.testing.assert_array_equal(g.points, [[1, 2, 3], [4, 5, 6], [np.nan, np.inf, -np.inf]])


def test_ply_double_stays_double_and_big_endian(tmp_path):
    import plyfile

    pts = np.array([[0.1, 1 / 3, np.pi], [1e-300, -2.5e300, np.nextafter(1.0, 2.0)]])
    v = np.empty(2, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("w", "u1")])
    v["x"], v["y"], v["z"], v["w"] = pts[:, 0], pts[:, 1], pts[:, 2], 7
    for byte_order in "<>":
        path = tmp_path / f"d{byte_order == '>'}.ply"
        plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], byte_order=byte_order).write(str(path))
        np.testing.assert_array_equal(rio.load(path).points, pts)


def test_ply_ascii_inf_and_nan_kept(tmp_path):
    path = tmp_path / "inf.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n1 2 3\ninf -inf nan\n4 5 6\n"
    )
    np.testing.assert_array_equal(rio.load(path).points, [[1, 2, 3], [np.inf, -np.inf, np.nan], [4, 5, 6]])


@needs_realdata
@pytest.mark.parametrize("name", ["bunny.ply", "suzanne.ply"])
def test_binary_copies_of_ascii_meshes(tmp_path, name):
    # bunny: all triangles (memory-mapped fast path); suzanne: quads (the general path)
    import plyfile

    data = plyfile.PlyData.read(str(TM / name))
    data.text = False
    data.byte_order = "<"
    path = tmp_path / name
    data.write(str(path))
    a, b = rio.load(TM / name), rio.load(path)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.faces, b.faces)


def test_text_variants(tmp_path):
    cases = {
        "a.csv": "x,y,z\n1, 2, 3\n4,5,6,\n",
        "b.txt": "# comment\n\n1 2 3  # inline\n\t4\t5\t6\n",
        "c.xyzn": "//X Y Z Nx Ny Nz\n1 2 3 0 0 1\n4 5 6 0 0 1\n",
        "d.xyzrgb": "1;2;3;255;0;0\n4;5;6;0;255;0\n",
        "e.pts": "2\n1 2 3 10 1 2 3\n4 5 6 10 1 2 3\n",
        "f.XYZ": "1 2 3\n4 5 6",
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        g = rio.load(tmp_path / name)
        np.testing.assert_array_equal(g.points, [[1, 2, 3], [4, 5, 6]], err_msg=name)
        assert g.faces is None and g.format == Path(name).suffix[1:].lower()


def test_text_bom_and_crlf(tmp_path):
    path = tmp_path / "w.txt"
    path.write_bytes("\ufeffx y z\r\n1 2 3\r\n4 5 6\r\n".encode("utf-8"))
    np.testing.assert_array_equal(rio.load(path).points, [[1, 2, 3], [4, 5, 6]])


def test_ply_ascii_face_rows_with_undeclared_values(tmp_path):
    # what MeshLab/VCG writes (fuze_ascii.ply): face rows longer than the header says
    head = (
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
        "property uchar red\nend_header\n"
    )
    verts = "0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
    path = tmp_path / "vcg.ply"
    path.write_text(head + verts + "3 0 1 2 9 1 1 1\n4 0 1 2 3 9 1 1 1\n")
    g = rio.load(path)
    np.testing.assert_array_equal(g.points, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_array_equal(g.faces, [[0, 1, 2], [0, 1, 2], [0, 2, 3]])
    # vertex rows are still read strictly
    path.write_text(head + verts.replace("1 0 0", "1 0") + "3 0 1 2 9\n3 0 1 2 9 1\n")
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path)
    path.write_text(head + verts + "3 0 1 2 9 1\n3 0 x 2 9 1\n")
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "line 16", "malformed face row")


def test_pcd_v5_binary_with_padding(tmp_path):
    # pypcd4 itself refuses VERSION .5; a '_' padding field and no VIEWPOINT line
    pts = np.array([[1.5, -2.0, 3.25], [np.nan, np.nan, np.nan], [7, 8, 9]], dtype=np.float32)
    layout = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "<u1", (4,)), ("i", "<u2")]
    rec = np.zeros(3, dtype=layout)
    rec["x"], rec["y"], rec["z"] = pts.T
    head = (
        "# .PCD v.5\nVERSION .5\nFIELDS x y z _ intensity\nSIZE 4 4 4 1 2\nTYPE F F F U U\n"
        "COUNT 1 1 1 4 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA binary\n"
    )
    path = tmp_path / "v5.pcd"
    path.write_bytes(head.encode() + rec.tobytes())
    np.testing.assert_array_equal(rio.load(path).points, pts.astype(np.float64))


def test_npy_dtypes(tmp_path):
    path = tmp_path / "p.npy"
    a = np.array([[1.5, 2, 3], [np.nan, 0, -1]], dtype=np.float32)
    np.save(path, a)
    g = rio.load(path)
    np.testing.assert_array_equal(g.points, a.astype(np.float64))
    np.save(path, np.arange(6, dtype=np.int16).reshape(2, 3))
    np.testing.assert_array_equal(rio.load(path).points, [[0, 1, 2], [3, 4, 5]])


# --------------------------------------------------------------------------------------------
# bad input: a one-line FileError naming the file


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(FileError) as e:
        rio.load(tmp_path / "nope.ply")
    assert_file_error(e, tmp_path / "nope.ply", "not found")
    with pytest.raises(FileError) as e:
        rio.load(tmp_path)
    assert_file_error(e, tmp_path, "directory")


def test_unsupported_suffix_lists_supported(tmp_path):
    path = tmp_path / "scan.rcp"
    path.write_bytes(b"abc")
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "'.rcp'", *rio.SUPPORTED_SUFFIXES)


@pytest.mark.parametrize("suffix", rio.SUPPORTED_SUFFIXES)
def test_empty_file(tmp_path, suffix):
    path = tmp_path / f"empty{suffix}"
    path.write_bytes(b"")
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "empty file")


@needs_realdata
def test_header_only_and_zero_vertex_ply():
    with pytest.raises(FileError) as e:
        rio.load(TM / "ply_empty_header.ply")
    assert_file_error(e, TM / "ply_empty_header.ply", "no 'vertex' element")
    with pytest.raises(FileError) as e:
        rio.load(TM / "empty.ply")
    assert_file_error(e, TM / "empty.ply", "no points", "0 vertices")


@needs_realdata
def test_truncated_ply(tmp_path):
    import plyfile

    raw = (TM / "bunny.ply").read_bytes()
    path = tmp_path / "half.ply"
    path.write_bytes(raw[: len(raw) // 2])  # bunny.ply is ASCII: ends inside the vertex rows
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "truncated", "8171")
    # the binary copy cut in half: ends inside the memory-mapped vertex block
    data = plyfile.PlyData.read(str(TM / "bunny.ply"))
    data.text = False
    full = tmp_path / "bin.ply"
    data.write(str(full))
    raw = full.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "truncated")
    # fuze.ply cut inside its (variable-length) face rows
    raw = (TM / "fuze.ply").read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "truncated", "'face'")


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".obj", ".stl", ".off", ".glb", ".xyz", ".npy"])
def test_garbage_bytes(tmp_path, suffix):
    path = tmp_path / f"garbage{suffix}"
    path.write_bytes(np.random.default_rng(7).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path)


def test_library_errors_are_wrapped(tmp_path):
    path = tmp_path / "bad.glb"
    path.write_bytes(b"glTF" + b"\x02\x00\x00\x00" + b"\x30\x00\x00\x00" + b"\x1c\x00\x00\x00JSON" + b"\xff" * 28)
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "cannot read as .glb")
    assert e.value.__cause__ is not None


def test_text_errors_name_the_line(tmp_path):
    path = tmp_path / "bad.xyz"
    path.write_text("x y z\n1 2 3\n4 5 6\n7 8\n")
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "line 4", "at least 3 numeric columns", "found 2")
    path.write_text("1 2 3\n# c\n4 five 6\n")
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "line 3", "'five' is not a number")
    path.write_text("x y z\n# only a header\n")
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "no points")
    path.write_text("1 2 3\nlorem ipsum dolor sit\n")
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "line 2")


def test_npy_refusals(tmp_path):
    path = tmp_path / "p.npy"
    np.save(path, np.array([[1, 2, 3], "x"], dtype=object), allow_pickle=True)
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "pickled", "allow_pickle=False")
    path.write_bytes(pickle.dumps({"points": [[1, 2, 3]]}))
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "pickled")
    shapes = [((3, 10), "transposing"), ((10, 4), "arr[:, :3]"), ((10,), "(10,)"), ((2, 5, 3), "(2, 5, 3)")]
    for shape, hint in shapes:
        np.save(path, np.zeros(shape))
        with pytest.raises(FileError) as e:
            rio.load(path)
        assert_file_error(e, path, "expected an (n, 3) array", str(shape), hint)
    np.save(path, np.zeros((0, 3)))
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "no points")
    np.save(path, np.zeros((4, 3), dtype=complex))
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "complex")


@pytest.mark.parametrize(
    "name, text",
    [
        ("f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"),
        ("f.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n"),
        ("f.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                  "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                  "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 -1\n"),
    ],
)  # fmt: skip
def test_faces_out_of_range(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path)
    if name != "f.off":  # trimesh checks OFF itself; the others are checked here
        assert "face 0 references vertex" in str(e.value) and "valid indices 0..2" in str(e.value)


def test_obj_errors(tmp_path):
    path = tmp_path / "e.obj"
    for text, fragment in [
        ("# nothing\nvn 0 0 1\n", "no vertices"),
        ("v 1 2\n", "line 1"),
        ("v 1 2 3\nv 1 x 3\n", "line 2"),
        ("v 1 2 3\nv 1 2 3\nv 1 2 3\nf 1 2 a\n", "line 4"),
        ("v 1 2 3\nf 0 1 2\n", "index 0"),
    ]:
        path.write_text(text)
        with pytest.raises(FileError) as e:
            rio.load(path)
        assert_file_error(e, path, fragment)


@needs_realdata
def test_pcd_errors(tmp_path):
    path = tmp_path / "e.pcd"
    raw = (PCL / "milk.pcd").read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "truncated")
    raw = (PCL / "colored_cloud.pcd").read_bytes()
    path.write_bytes(raw[: len(raw) - 100])
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "truncated")
    text = (PCL / "bunny.pcd").read_text()
    path.write_text(text.replace("FIELDS x y z", "FIELDS x y w"))
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "no 'z' field")
    path.write_text(text.replace("POINTS 397", "POINTS 398"))
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "POINTS 398")
    path.write_text(text.rsplit("\n", 2)[0] + "\n")  # drop the last point
    with pytest.raises(FileError) as e:
        rio.load(path)
    assert_file_error(e, path, "expected 397 points", "found 396")


def test_missing_library_raises_dependency_error(tmp_path, monkeypatch):
    path = tmp_path / "c.pcd"
    (tmp_path / "c.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\n"
                                     b"HEIGHT 1\nPOINTS 2\nDATA binary\n" + bytes(24))
    (tmp_path / "c.ply").write_text("ply\nformat ascii 1.0\nend_header\n")
    (tmp_path / "c.stl").write_text("solid c\nendsolid c\n")
    for module, target in [("pypcd4", path), ("plyfile", tmp_path / "c.ply"), ("trimesh", tmp_path / "c.stl")]:
        monkeypatch.setitem(sys.modules, module, None)  # makes `import module` fail
        with pytest.raises(DependencyError, match=f"pip install {module}"):
            rio.load(target)
        monkeypatch.delitem(sys.modules, module)


# --------------------------------------------------------------------------------------------
# save: round trips


RNG = np.random.default_rng(42)
PTS = RNG.normal(scale=10.0, size=(40, 3))
PTS[5] = [np.nan, np.inf, -np.inf]
PTS[6] = [0.1, 1 / 3, 1e-310]  # not float32-representable, one subnormal
FACES = RNG.integers(0, 40, size=(25, 3))
FLOAT64_FORMATS = [".ply", ".npy", ".xyz", ".txt", ".pts", ".csv", ".obj", ".off", ".pcd"]
MESH_FORMATS = {".ply", ".obj", ".off", ".stl", ".glb"}


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("with_faces", [False, True])
@pytest.mark.parametrize("suffix", FLOAT64_FORMATS)
def test_round_trip_bit_exact(tmp_path, suffix, with_faces, binary):
    path = tmp_path / f"out{suffix}"
    rio.save(path, PTS, FACES if with_faces else None, binary=binary)
    g = rio.load(path)
    assert g.points.tobytes() == PTS.tobytes() or np.array_equal(g.points, PTS, equal_nan=True)
    np.testing.assert_array_equal(g.points, PTS)
    assert np.signbit(g.points).tolist() == np.signbit(PTS).tolist()
    if with_faces and suffix in MESH_FORMATS:
        np.testing.assert_array_equal(g.faces, FACES)
    else:
        assert g.faces is None  # points-only formats write just the points
    assert os.listdir(tmp_path) == [path.name]


def test_round_trip_stl_and_glb(tmp_path):
    f32 = PTS.astype(np.float32).astype(np.float64)
    rio.save(tmp_path / "m.stl", PTS, FACES)
    g = rio.load(tmp_path / "m.stl")  # a triangle soup: 3 float32 corners per face
    np.testing.assert_array_equal(g.points, f32[FACES].reshape(-1, 3))
    np.testing.assert_array_equal(g.faces, np.arange(3 * len(FACES)).reshape(-1, 3))
    rio.save(tmp_path / "m.glb", PTS, FACES)
    g = rio.load(tmp_path / "m.glb")
    np.testing.assert_array_equal(g.points, f32)
    np.testing.assert_array_equal(g.faces, FACES)
    rio.save(tmp_path / "p.glb", PTS)
    g = rio.load(tmp_path / "p.glb")
    np.testing.assert_array_equal(g.points, f32)
    assert g.faces is None


def test_saved_headers(tmp_path):
    rio.save(tmp_path / "a.ply", PTS, FACES)
    head = (tmp_path / "a.ply").read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in head
    assert "element vertex 40\nproperty double x\nproperty double y\nproperty double z" in head
    assert "element face 25\nproperty list uchar int vertex_indices" in head
    rio.save(tmp_path / "a.pcd", PTS)
    head = (tmp_path / "a.pcd").read_bytes()[:300].decode(errors="replace")
    for line in ["FIELDS x y z", "SIZE 8 8 8", "TYPE F F F", "WIDTH 40", "POINTS 40", "DATA ascii\n"]:
        assert line in head
    rio.save(tmp_path / "a.csv", PTS[:2])
    assert (tmp_path / "a.csv").read_text().splitlines()[1] == ",".join("%.17g" % v for v in PTS[1])
    rio.save(tmp_path / "a.pts", PTS[:2])
    assert (tmp_path / "a.pts").read_text().splitlines()[0] == "2"


def test_pcd_written_is_read_by_pypcd4(tmp_path):
    pypcd4 = pytest.importorskip("pypcd4")
    rio.save(tmp_path / "a.pcd", PTS)
    cloud = pypcd4.PointCloud.from_path(tmp_path / "a.pcd")
    np.testing.assert_array_equal(cloud.numpy(("x", "y", "z")), PTS)


def test_save_refusals(tmp_path):
    with pytest.raises(FileError) as e:
        rio.save(tmp_path / "a.rcp", PTS)
    assert_file_error(e, tmp_path / "a.rcp", ".ply")
    with pytest.raises(FileError) as e:
        rio.save(tmp_path / "a.stl", PTS)
    assert_file_error(e, tmp_path / "a.stl", "triangles only")
    with pytest.raises(FileError) as e:
        rio.save(tmp_path / "no" / "such" / "a.ply", PTS)
    assert_file_error(e, tmp_path / "no" / "such" / "a.ply", "does not exist")
    (tmp_path / "d.ply").mkdir()
    with pytest.raises(FileError) as e:
        rio.save(tmp_path / "d.ply", PTS)
    assert_file_error(e, tmp_path / "d.ply", "directory")
    for bad in [np.zeros((4, 2)), np.zeros((0, 3)), np.array([["a", "b", "c"]])]:
        with pytest.raises(InputError):
            rio.save(tmp_path / "a.ply", bad)
    with pytest.raises(InputError, match="references vertex 40"):
        rio.save(tmp_path / "a.ply", PTS, [[0, 1, 40]])
    with pytest.raises(InputError, match=r"shape \(m, 3\)"):
        rio.save(tmp_path / "a.ply", PTS, [[0, 1, 2, 3]])
    assert sorted(os.listdir(tmp_path)) == ["d.ply"]


# --------------------------------------------------------------------------------------------
# atomicity


def test_atomic_output_success(tmp_path):
    target = tmp_path / "scan.ply"
    target.write_bytes(b"old")
    os.chmod(target, 0o640)
    with rio.atomic_output(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".ply" and tmp.exists()
        tmp.write_bytes(b"new")
        assert target.read_bytes() == b"old"
    assert target.read_bytes() == b"new"
    assert stat.S_IMODE(target.stat().st_mode) == 0o640
    assert os.listdir(tmp_path) == ["scan.ply"]


@pytest.mark.parametrize("exc_type", [RuntimeError, KeyboardInterrupt])
def test_atomic_output_failure_leaves_target(tmp_path, exc_type):
    target = tmp_path / "scan.ply"
    target.write_bytes(b"original bytes")
    with pytest.raises(exc_type):
        with rio.atomic_output(target) as tmp:
            tmp.write_bytes(b"partial")
            raise exc_type("boom")
    assert target.read_bytes() == b"original bytes"
    assert os.listdir(tmp_path) == ["scan.ply"]
    # and when nothing was there, nothing is left
    with pytest.raises(RuntimeError):
        with rio.atomic_output(tmp_path / "new.ply") as tmp:
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == ["scan.ply"]


def test_failing_save_leaves_existing_file(tmp_path, monkeypatch):
    target = tmp_path / "scan.ply"
    rio.save(target, PTS, FACES)
    before = target.read_bytes()

    def failing(tmp, points, faces, binary):
        tmp.write_bytes(b"ply\nhalf a file")
        raise OSError("disk full")

    monkeypatch.setitem(rio._SAVERS, ".ply", failing)
    with pytest.raises(FileError) as e:
        rio.save(target, PTS * 2)
    assert_file_error(e, target, "disk full")
    assert e.value.__cause__ is not None
    assert target.read_bytes() == before
    assert os.listdir(tmp_path) == ["scan.ply"]


def test_atomic_output_refusals(tmp_path):
    with pytest.raises(FileError) as e:
        with rio.atomic_output(tmp_path / "missing" / "a.txt"):
            pass
    assert_file_error(e, tmp_path / "missing" / "a.txt", "does not exist")
    with pytest.raises(FileError) as e:
        with rio.atomic_output(tmp_path):
            pass
    assert_file_error(e, tmp_path, "directory")


# --------------------------------------------------------------------------------------------
# correspondences and weights


def test_correspondences_text_forms(tmp_path):
    path = tmp_path / "c.txt"
    for text in [
        "0 1\n2 3\n4 0\n",
        "source_index target_index\n# comment\n0, 1\n2, 3\n\n4, 0 # last\n",
        "0;1\n2;3\n4;0\n",
        "0.0 1.000000000000000000e+00\n2 3\n4 0\n",  # np.savetxt's default float format
    ]:
        path.write_text(text)
        src, tgt, w = rio.load_correspondences(path, 5, 4)
        assert src.dtype == np.int64 and tgt.dtype == np.int64 and w is None
        np.testing.assert_array_equal(src, [0, 2, 4])
        np.testing.assert_array_equal(tgt, [1, 3, 0])
    path.write_text("src,tgt,w\n0,1,0.5\n2,3,0\n")
    src, tgt, w = rio.load_correspondences(path, 5, 4)
    assert w.dtype == np.float64
    np.testing.assert_array_equal(w, [0.5, 0.0])


def test_correspondences_npy(tmp_path):
    path = tmp_path / "c.npy"
    np.save(path, np.array([[0, 3], [1, 2]], dtype=np.int32))
    src, tgt, w = rio.load_correspondences(path, 2, 4)
    np.testing.assert_array_equal(src, [0, 1])
    np.testing.assert_array_equal(tgt, [3, 2])
    assert w is None
    np.save(path, np.array([[0, 3, 0.25], [1, 2, 1.0]]))
    np.testing.assert_array_equal(rio.load_correspondences(path, 2, 4)[2], [0.25, 1.0])
    np.save(path, np.zeros((3, 4)))
    with pytest.raises(FileError) as e:
        rio.load_correspondences(path, 2, 4)
    assert_file_error(e, path, "(3, 4)")
    np.save(path, np.array([[0, 5]]))
    with pytest.raises(FileError) as e:
        rio.load_correspondences(path, 2, 4)
    assert_file_error(e, path, "row 1", "target index 5 is out of range", "0..3", "4 points")


@pytest.mark.parametrize(
    "text, fragments",
    [
        ("# pairs\n0 1\n1.5 2\n", ["line 3", "source index 1.5 is not an integer"]),
        ("0 1\n1 x\n", ["line 2", "'x' is not a number"]),
        ("0 1\n8171 2\n", ["line 2", "source index 8171 is out of range", "0..8170", "8171 points"]),
        ("0 1\n0 -1\n", ["line 2", "target index -1 is out of range", "0..999", "1000 points"]),
        ("0 1 1\n0 2 -0.5\n", ["line 2", "weight -0.5 is negative"]),
        ("0 1 1\n0 2 nan\n", ["line 2", "not finite"]),
        ("0 1 0\n0 2 0\n", ["all 2 weights are zero"]),
        ("0 1 1\n0 2\n", ["line 2", "3 columns like the first row", "found 2"]),
        ("0 1 1 1\n", ["line 1", "2 or 3 columns", "found 4"]),
        ("source target\n# none\n", ["no correspondences"]),
        ("", ["empty file"]),
    ],
)
def test_correspondence_errors(tmp_path, text, fragments):
    path = tmp_path / "c.txt"
    path.write_text(text)
    with pytest.raises(FileError) as e:
        rio.load_correspondences(path, 8171, 1000)
    assert_file_error(e, path, *fragments)


def test_correspondence_counts_validated(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text("0 0\n")
    with pytest.raises(InputError):
        rio.load_correspondences(path, -1, 3)
    with pytest.raises(FileError):
        rio.load_correspondences(tmp_path / "missing.txt", 3, 3)


def test_weights(tmp_path):
    path = tmp_path / "w.txt"
    path.write_text("weight\n1\n0.5\n# c\n0\n")
    w = rio.load_weights(path, 3)
    assert w.dtype == np.float64 and w.shape == (3,)
    np.testing.assert_array_equal(w, [1, 0.5, 0])
    np.save(tmp_path / "w.npy", np.array([1.0, 2.0], dtype=np.float32))
    np.testing.assert_array_equal(rio.load_weights(tmp_path / "w.npy", 2), [1, 2])


@pytest.mark.parametrize(
    "text, n, fragments",
    [
        ("1\n" * 998, 1000, ["expected 1000 weights (one per pair), found 998"]),
        ("1\n-2\n", 2, ["line 2", "negative"]),
        ("1\ninf\n", 2, ["line 2", "not finite"]),
        ("0\n0\n", 2, ["all 2 weights are zero"]),
        ("1 2\n", 1, ["line 1", "one weight per line", "found 2"]),
        ("1\nabc\n", 2, ["line 2", "'abc' is not a number"]),
    ],
)
def test_weight_errors(tmp_path, text, n, fragments):
    path = tmp_path / "w.txt"
    path.write_text(text)
    with pytest.raises(FileError) as e:
        rio.load_weights(path, n)
    assert_file_error(e, path, *fragments)


def test_weight_npy_shape(tmp_path):
    path = tmp_path / "w.npy"
    np.save(path, np.ones((3, 2)))
    with pytest.raises(FileError) as e:
        rio.load_weights(path, 3)
    assert_file_error(e, path, "(3, 2)")


# The peak resident size of this process in MiB, from VmHWM: unlike ru_maxrss it starts anew at exec, so a
# child of a large pytest process does not report its parent's peak as its own.
_PEAK = ("def peak():\n"
         "    for line in open('/proc/self/status'):\n"
         "        if line.startswith('VmHWM:'):\n"
         "            return int(line.split()[1]) / 1024\n")


def test_a_large_correspondence_file_parses_in_bounded_memory(tmp_path):
    """Guards amplification: a 5M-pair correspondence text took 2 GiB and 39 s (a Python object per
    field). 2M pairs now load with peak memory within a small multiple of the arrays they hold
    (measured in a fresh process), and every row is right."""
    import subprocess
    import sys

    n = 2_000_000
    idx = np.arange(n)
    path = tmp_path / "pairs.txt"
    np.savetxt(path, np.c_[idx, idx[::-1], np.ones(n)], fmt=["%d", "%d", "%.1f"], header="source target weight")
    code = (_PEAK + "import sys, numpy as np; from rotorreg import io; import rotorreg.io.pairs; base = peak(); "
            f"s, t, w = io.load_correspondences(sys.argv[1], {n}, {n}); "
            "ok = (s == np.arange(len(s))).all() and (t == s[::-1]).all() and (w == 1).all(); "
            "print(len(s), bool(ok), peak() - base)")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True,
                         timeout=300).stdout.split()
    arrays_mib = 3 * n * 8 / 2**20
    assert out[0] == str(n) and out[1] == "True"
    assert float(out[2]) < 6 * arrays_mib, f"peak grew by {out[2]} MiB for {arrays_mib:.0f} MiB of arrays"


def test_a_gltf_whose_buffer_is_a_fifo_is_refused_at_once(tmp_path):
    """Guards the hang: a .gltf whose buffer URI named a FIFO blocked forever in the loader."""
    import json
    import os

    os.mkfifo(tmp_path / "buf.bin")
    doc = {"asset": {"version": "2.0"}, "buffers": [{"uri": "buf.bin", "byteLength": 36}], "meshes": []}
    (tmp_path / "m.gltf").write_text(json.dumps(doc))
    with pytest.raises(FileError, match="not a readable regular file"):
        rio.load(tmp_path / "m.gltf")
    doc["buffers"][0]["uri"] = "missing.bin"
    (tmp_path / "m.gltf").write_text(json.dumps(doc))
    with pytest.raises(FileError, match="does not exist"):
        rio.load(tmp_path / "m.gltf")


def test_an_obj_face_of_millions_of_indices_parses_in_bounded_memory(tmp_path):
    """Guards amplification: one OBJ face line of 30M indices (60 MB) reached 3.4 GiB (a Python string and
    int per index). A 3M-index polygon over 200k vertices now loads with the right faces, its peak growth
    within 8x its triangles (measured: 433 MiB, against 731 MiB token by token), in a fresh process."""
    import subprocess
    import sys

    n, m = 3_000_000, 200_000
    path = tmp_path / "big.obj"
    with open(path, "w") as fh:
        fh.write("".join(f"v {i} {i % 7} {i % 11}\n" for i in range(m)))
        fh.write("f " + " ".join(str(1 + (i * 7919) % m) for i in range(n)) + "\n")
    code = (_PEAK + "import sys, numpy as np; from rotorreg import io; import rotorreg.io.obj; "
            "base = peak(); g = io.load(sys.argv[1]); f = g.faces; "
            "ok = f.shape == (%d, 3) and (f[:, 0] == 0).all() and (f[:, 1] == np.arange(1, %d) * 7919 %% %d).all(); "
            "print(bool(ok), peak() - base)" % (n - 2, n - 1, m))
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True,
                         timeout=300).stdout.split()
    assert out[0] == "True"
    faces_mib = (n - 2) * 3 * 8 / 2**20
    assert float(out[1]) < 8 * faces_mib, f"peak grew by {out[1]} MiB for {faces_mib:.0f} MiB of faces"
