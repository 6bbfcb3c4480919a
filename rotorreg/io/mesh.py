"""Meshes: OFF (a reader and writer of its own), STL, GLB and glTF (read with trimesh, scenes flattened to
world coordinates; written by trimesh's exporters), and their movers (the source rewritten moved)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from ..errors import FileError
from ..files import read_bytes as _read_bytes
from ._common import _check_rows, _fan, _format_floats, _index, _preview, _require, _splice_rows


def _flatten_scene(scene):
    """Concatenate a trimesh Scene's meshes and point clouds in world coordinates.

    Order: the scene's geometries in ``scene.geometry`` order (the file's), each once per node
    that places it, nodes in scene-graph order.
    """
    import trimesh

    rank = {name: i for i, name in enumerate(scene.geometry)}
    nodes = list(scene.graph.nodes_geometry)
    instances = []
    for j, node in enumerate(nodes):
        matrix, gname = scene.graph[node]
        if gname in rank:
            instances.append((rank[gname], j, np.asarray(matrix, dtype=np.float64), gname))
    instances.sort(key=lambda item: item[:2])
    points, faces, offset, any_mesh = [], [], 0, False
    for _, _, matrix, gname in instances:
        geom = scene.geometry[gname]
        if not isinstance(geom, (trimesh.Trimesh, trimesh.PointCloud)):
            continue  # paths, cameras: no points to align
        v = np.asarray(geom.vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"the geometry {gname!r} has vertices of shape {v.shape}, expected (n, 3)")
        if not np.array_equal(matrix, np.eye(4)):
            with np.errstate(invalid="ignore", over="ignore"):  # NaN/Inf points stay so
                v = v @ matrix[:3, :3].T + matrix[:3, 3]
        points.append(v)
        if isinstance(geom, trimesh.Trimesh):
            any_mesh = True
            faces.append(np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3) + offset)
        offset += len(v)
    if not points:
        return np.empty((0, 3)), None
    return np.concatenate(points), (np.concatenate(faces) if any_mesh else None)


def _sniff_stl(p: Path):
    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(84)
    if len(head) == 84 and 84 + 50 * struct.unpack("<I", head[80:84])[0] == size:
        return
    if head.lstrip().lower().startswith(b"solid"):
        return
    raise FileError(
        p,
        "not an STL file: expected an ASCII 'solid' header or a binary STL of 84 + 50*count "
        f"bytes, found {size} bytes starting {_preview(head[:16])}",
    )


def _off_layout(p: Path, raw: bytes):
    """Parse an OFF file's structure: ``(keyword, counts, vertex rows, face rows)``.

    Rows are ``(0-based line index, fields)``. Checked: the keyword (``OFF``, ``COFF``, ``NOFF``,
    ``CNOFF``, ``STOFF``...; not 4-D ``4OFF`` or ``nOFF``), non-negative integer counts, and that the
    file holds exactly the declared vertex and face rows and nothing after them.
    """
    if b"\x00" in raw[:4096]:
        raise FileError(p, "not an OFF file: it holds binary data (binary OFF is not supported)")
    lines = raw.decode("latin-1").splitlines()
    content = []
    for i, line in enumerate(lines):
        fields = line.split("#", 1)[0].split()
        if fields:
            content.append((i, fields))
    if not content or not content[0][1][0].upper().endswith("OFF"):
        raise FileError(p, f"not an OFF file: expected an 'OFF' first line, found {_preview(raw[:24])}")
    i0, first = content[0]
    keyword = first[0].upper()
    prefix = keyword[:-3]
    if "4" in prefix or first[0][:-3].endswith("n"):
        raise FileError(p, f"line {i0 + 1}: {first[0]} (4-D or n-D OFF) is not supported; expected 3-D OFF")
    rest = content[1:]
    if len(first) > 1:
        counts_fields, counts_line, body = first[1:], i0, rest
    elif rest:
        counts_line, counts_fields = rest[0]
        body = rest[1:]
    else:
        raise FileError(p, "OFF file ends after its keyword: expected a line 'vertices faces edges'")
    try:
        counts = [int(c) for c in counts_fields[:3]]
    except ValueError:
        counts = []
    if len(counts) < 2 or any(c < 0 for c in counts):
        raise FileError(p, f"line {counts_line + 1}: expected non-negative integer counts 'vertices faces edges', "
                           f"found {_preview(' '.join(counts_fields))}")
    nv, nf = counts[0], counts[1]
    vertices, faces = body[:nv], body[nv : nv + nf]
    if len(vertices) < nv or len(faces) < nf:
        raise FileError(p, f"truncated OFF: the header declares {nv} vertices and {nf} faces, the file holds "
                           f"{len(body)} data rows")
    if len(body) > nv + nf:
        extra = body[nv + nf][0]
        raise FileError(p, f"line {extra + 1}: data after the {nv} vertices and {nf} faces the header declares")
    return keyword, counts, vertices, faces


def _load_off(p: Path):
    raw = _read_bytes(p)
    keyword, counts, vertices, faces = _off_layout(p, raw)
    for i, fields in vertices:
        if len(fields) < 3:
            raise FileError(p, f"line {i + 1}: expected a vertex 'x y z', found {len(fields)} value(s)")
    rows = [(i + 1, " ".join(f[:3])) for i, f in vertices]
    _check_rows(p, rows)
    try:
        points = np.array([f[:3] for _, f in vertices], dtype=np.float64).reshape(-1, 3)
    except ValueError:
        from ._common import _raise_not_a_number

        _raise_not_a_number(p, ((i + 1, f[:3]) for i, f in vertices), "a vertex 'x y z'")
        raise  # pragma: no cover
    polys = []
    for i, fields in faces:
        try:
            k = _index(fields[0])
            idx = [_index(v) for v in fields[1 : 1 + k]]
        except ValueError:
            idx, k = [], -1
        if k < 3 or len(idx) != k:
            raise FileError(p, f"line {i + 1}: expected a face 'k i1 ... ik' with k >= 3, "
                               f"found {_preview(' '.join(fields))}")
        polys.append(idx)
    return points, (_fan(polys) if polys else None)


def _move_off(src: Path, tmp: Path, m) -> None:
    """Rewrite an OFF moved: vertex x y z moved (and NOFF normals rotated); header, comments, colours, faces
    with their polygon sizes and every other byte kept."""
    raw = _read_bytes(src)
    keyword, _, vertices, _ = _off_layout(src, raw)
    lines = raw.splitlines(keepends=True)
    vals = np.array([f[:6 if "N" in keyword[:-3] else 3] for _, f in vertices], dtype=np.float64)
    moved = m.points(vals[:, :3])
    if "N" in keyword[:-3]:
        moved = np.concatenate([moved, m.directions(vals[:, 3:6])], axis=1)
    text = [_format_floats(moved[:, j], np.float64) for j in range(moved.shape[1])]
    _splice_rows(lines, [i for i, _ in vertices], range(moved.shape[1]), text)
    with open(tmp, "wb") as fh:
        fh.write(b"".join(lines))


def _sniff_gltf(p: Path, binary: bool):
    with open(p, "rb") as fh:
        head = fh.read(64)
    if binary and not head.startswith(b"glTF"):
        raise FileError(p, f"not a GLB file: expected the magic 'glTF', found {_preview(head[:12])}")
    if binary:
        size = p.stat().st_size
        length = struct.unpack("<I", head[8:12])[0] if len(head) >= 12 else -1
        if length != size:
            raise FileError(p, f"GLB header declares {length} bytes, the file holds {size}"
                               f"{' (trailing data)' if size > length >= 0 else ''}")
        pos = 12
        with open(p, "rb") as fh:
            while pos < size:
                fh.seek(pos)
                chunk = fh.read(8)
                if len(chunk) < 8:
                    raise FileError(p, f"byte {pos}: a GLB chunk header is cut short")
                pos += 8 + struct.unpack("<I", chunk[:4])[0]
        if pos != size:
            raise FileError(p, f"GLB chunks end at byte {pos}, the file holds {size} bytes")
        _check_glb_document(p, size)
    if not binary and not head.lstrip().startswith(b"{"):
        raise FileError(
            p, f"not a glTF file: expected JSON text starting with '{{', found {_preview(head[:12])}"
        )
    if not binary:
        _check_gltf_uris(p)


_GLTF_COMPONENTS = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_GLTF_TYPES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _check_glb_document(p: Path, size: int) -> None:
    """Read a GLB's JSON chunk (and the length of its BIN chunk) and check the document's layout."""
    with open(p, "rb") as fh:
        fh.seek(12)
        length, kind = struct.unpack("<I4s", fh.read(8))
        if kind != b"JSON":
            raise FileError(p, f"GLB: the first chunk is {_preview(kind)}, expected 'JSON'")
        raw = fh.read(length)
        binary = None
        if 20 + length + 8 <= size:
            fh.seek(20 + length)
            blen, bkind = struct.unpack("<I4s", fh.read(8))
            binary = blen if bkind == b"BIN\0" else None
    try:
        doc = json.loads(raw)
    except (ValueError, RecursionError):
        return                  # trimesh's own error, wrapped by io.load ("cannot read as .glb: ...")
    _check_gltf_layout(p, doc, _buffer_sizes(p, doc, binary))


def _buffer_sizes(p: Path, doc, binary) -> dict:
    """Buffer index to the bytes really there: the GLB's BIN chunk (``binary``) for a buffer without a URI,
    the decoded length of a data: URI, the size of a regular file beside the glTF."""
    import os
    from urllib.parse import unquote

    sizes = {}
    buffers = doc.get("buffers") if isinstance(doc, dict) else None
    for i, b in enumerate(buffers if isinstance(buffers, list) else []):
        uri = b.get("uri") if isinstance(b, dict) else None
        if uri is None:
            if binary is not None and i == 0:
                sizes[i] = binary
        elif isinstance(uri, str) and uri.startswith("data:"):
            payload = uri.partition(",")[2]
            if ";base64" in uri.partition(",")[0]:
                sizes[i] = len(payload) * 3 // 4 - len(payload) + len(payload.rstrip("="))
        elif isinstance(uri, str):
            ref = p.parent / unquote(uri)
            if ref.is_file():
                sizes[i] = os.path.getsize(ref)
    return sizes


def _gltf_int(p, where, value, low=0):
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise FileError(p, f"glTF {where} is {_preview(repr(value))}, expected an integer of at least {low}")
    return value


def _check_gltf_layout(p: Path, doc, sizes: dict) -> None:
    """Check what trimesh trusts in a glTF document: every buffer view inside its buffer (``sizes``: buffer
    index to the bytes really there, where known), every accessor inside its view, known component types and
    element types, POSITION a VEC3, indices integer scalars (a multiple of 3 for triangles), and a buffer-less
    accessor (zeros trimesh would allocate) no larger than 64 times the file."""
    if not isinstance(doc, dict):
        raise FileError(p, "not a glTF file: the JSON is not an object")
    lists = {}
    for key in ("buffers", "bufferViews", "accessors", "meshes"):
        value = doc.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise FileError(p, f"glTF {key!r} is not a list of objects")
        lists[key] = value
    buffers = []
    for i, b in enumerate(lists["buffers"]):
        n = _gltf_int(p, f"buffers[{i}].byteLength", b.get("byteLength"), 1)
        if i in sizes and sizes[i] < n:
            raise FileError(p, f"glTF buffers[{i}] declares {n} bytes, the file holds {sizes[i]}")
        buffers.append(n)
    views = []
    for i, v in enumerate(lists["bufferViews"]):
        where = f"bufferViews[{i}]"
        b = _gltf_int(p, f"{where}.buffer", v.get("buffer"))
        start = _gltf_int(p, f"{where}.byteOffset", v.get("byteOffset", 0))
        n = _gltf_int(p, f"{where}.byteLength", v.get("byteLength"), 1)
        stride = _gltf_int(p, f"{where}.byteStride", v.get("byteStride", 0)) if "byteStride" in v else None
        if b >= len(buffers) or start + n > buffers[b]:
            raise FileError(p, f"glTF {where} (bytes {start}..{start + n}) lies outside its buffer {b}"
                               f"{'' if b >= len(buffers) else f' of {buffers[b]} bytes'}")
        if stride is not None and not 4 <= stride <= 252:
            raise FileError(p, f"glTF {where}.byteStride is {stride}, expected 4 to 252")
        views.append((n, stride))
    limit = 64 * p.stat().st_size + (1 << 20)
    accessors = []
    for i, a in enumerate(lists["accessors"]):
        where = f"accessors[{i}]"
        component, kind = a.get("componentType"), a.get("type")
        if component not in _GLTF_COMPONENTS or kind not in _GLTF_TYPES:
            raise FileError(p, f"glTF {where}: componentType {_preview(repr(component))} and type "
                               f"{_preview(repr(kind))}, expected one of {sorted(_GLTF_COMPONENTS)} and of "
                               f"{', '.join(_GLTF_TYPES)}")
        count = _gltf_int(p, f"{where}.count", a.get("count"), 1)
        item = _GLTF_COMPONENTS[component] * _GLTF_TYPES[kind]
        if "bufferView" in a:
            j = _gltf_int(p, f"{where}.bufferView", a.get("bufferView"))
            start = _gltf_int(p, f"{where}.byteOffset", a.get("byteOffset", 0))
            if j >= len(views):
                raise FileError(p, f"glTF {where} names bufferViews[{j}], the file has {len(views)}")
            n, stride = views[j]
            need = start + (count - 1) * (stride or item) + item
            if need > n:
                raise FileError(p, f"glTF {where}: {count} {kind} items need {need} bytes of bufferViews[{j}], "
                                   f"which holds {n}")
        elif count * item > limit:
            raise FileError(p, f"glTF {where}: {count} {kind} items without a buffer view ({count * item} bytes) "
                               f"in a file of {p.stat().st_size} bytes")
        accessors.append((kind, component, count))
    for i, mesh in enumerate(lists["meshes"]):
        prims = mesh.get("primitives", [])
        if not isinstance(prims, list) or not all(isinstance(q, dict) for q in prims):
            raise FileError(p, f"glTF meshes[{i}].primitives is not a list of objects")
        for k, prim in enumerate(prims):
            where = f"meshes[{i}].primitives[{k}]"
            attributes = prim.get("attributes", {})
            if not isinstance(attributes, dict):
                raise FileError(p, f"glTF {where}.attributes is not an object")
            for name, j in attributes.items():
                if _gltf_int(p, f"{where}.attributes.{name}", j) >= len(accessors):
                    raise FileError(p, f"glTF {where}.attributes.{name} names accessors[{j}], the file has "
                                       f"{len(accessors)}")
            if "POSITION" in attributes and accessors[attributes["POSITION"]][0] != "VEC3":
                raise FileError(p, f"glTF {where}: POSITION is a {accessors[attributes['POSITION']][0]} accessor, "
                                   f"expected VEC3")
            if "indices" in prim:
                j = _gltf_int(p, f"{where}.indices", prim["indices"])
                if j >= len(accessors):
                    raise FileError(p, f"glTF {where}.indices names accessors[{j}], the file has {len(accessors)}")
                kind, component, count = accessors[j]
                if kind != "SCALAR" or component not in (5121, 5123, 5125):
                    raise FileError(p, f"glTF {where}: indices are a {kind} accessor of componentType {component}, "
                                       f"expected unsigned integer SCALARs")
                if prim.get("mode", 4) == 4 and count % 3:
                    raise FileError(p, f"glTF {where}: {count} triangle indices, not a multiple of 3")


def _check_gltf_uris(p: Path) -> None:
    """Every external file a ``.gltf`` names (buffers, images) must be a regular file beside it: a FIFO or a
    device there would block or never end the read (data: URIs are embedded and fine)."""
    import json
    import os
    from urllib.parse import unquote

    from ..files import read_bytes

    try:
        doc = json.loads(read_bytes(p, limit=256 << 20, what="glTF file"))
    except ValueError as exc:
        raise FileError(p, f"not a glTF file: invalid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise FileError(p, "not a glTF file: the JSON is not an object")
    for kind in ("buffers", "images"):
        for i, item in enumerate(doc.get(kind) or []):
            uri = item.get("uri") if isinstance(item, dict) else None
            if not isinstance(uri, str) or uri.startswith("data:"):
                continue
            ref = p.parent / unquote(uri)
            if not ref.exists():
                if kind == "images":
                    continue    # a texture is not needed for the points
                raise FileError(p, f"{kind}[{i}] names {uri!r}, which does not exist beside the file")
            if not ref.is_file() or not os.access(ref, os.R_OK):
                raise FileError(p, f"{kind}[{i}] names {uri!r}, which is not a readable regular file")
    _check_gltf_layout(p, doc, _buffer_sizes(p, doc, None))


def _trimesh_loader(file_type: str):
    def loader(p: Path):
        trimesh = _require("trimesh", "trimesh", f"reading .{file_type} files")
        if file_type == "stl":
            _sniff_stl(p)
        else:
            _sniff_gltf(p, binary=file_type == "glb")
        scene = trimesh.load_scene(str(p), file_type=file_type, process=False)
        return _flatten_scene(scene)

    loader.__name__ = f"_load_{file_type}"
    return loader


def _save_off(tmp: Path, points, faces, binary):
    m = 0 if faces is None else len(faces)
    with open(tmp, "w", encoding="ascii", newline="\n") as fh:
        fh.write(f"OFF\n{len(points)} {m} 0\n")
        np.savetxt(fh, points, fmt="%.17g")
        if faces is not None:
            np.savetxt(fh, faces, fmt="3 %d %d %d")


def _trimesh_saver(file_type: str):
    def saver(tmp: Path, points, faces, binary):
        trimesh = _require("trimesh", "trimesh", f"writing .{file_type} files")
        if faces is not None:
            geom = trimesh.Trimesh(vertices=points, faces=faces, process=False, validate=False)
        elif file_type == "stl":
            raise FileError(tmp, "STL stores triangles only: cannot save points without faces")
        else:
            geom = trimesh.PointCloud(points)
        with np.errstate(invalid="ignore", divide="ignore"):  # NaN points: NaN face normals
            data = geom.export(file_type=file_type)
        with open(tmp, "wb") as fh:
            fh.write(data if isinstance(data, bytes) else data.encode("utf-8"))

    return saver


_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])


def _move_stl(src: Path, tmp: Path, m) -> None:
    """Rewrite an STL moved: vertices moved, facet normals rotated; binary: header and attribute bytes kept;
    ASCII: every line other than the ``facet normal`` and ``vertex`` numbers kept."""
    raw = _read_bytes(src)
    n = struct.unpack("<I", raw[80:84])[0] if len(raw) >= 84 else -1
    if len(raw) == 84 + 50 * n:
        rec = np.frombuffer(raw, dtype=_STL_RECORD, count=n, offset=84).copy()
        rec["vertices"] = m.points(rec["vertices"].reshape(-1, 3)).reshape(-1, 3, 3)
        rec["normal"] = m.directions(rec["normal"])
        with open(tmp, "wb") as fh:
            fh.write(raw[:84])
            fh.write(rec.tobytes())
        return
    lines = raw.splitlines(keepends=True)
    for key, cols, fn in ((b"vertex", (1, 2, 3), m.points), (b"facet", (2, 3, 4), m.directions)):
        rows = [i for i, line in enumerate(lines) if line.split()[:1] == [key]]
        if rows:
            vals = np.array([lines[i].split()[cols[0]:cols[0] + 3] for i in rows], dtype=np.float64)
            moved = fn(vals)
            _splice_rows(lines, rows, cols, [_format_floats(moved[:, j], np.float32) for j in range(3)])
    with open(tmp, "wb") as fh:
        fh.write(b"".join(lines))


def _scene_moved(doc: dict, m) -> dict:
    """A glTF document whose every scene is moved: a new root node carrying the transform (``matrix``,
    column-major as glTF stores it) above the scene's former root nodes. Nodes, meshes, accessors and
    buffers are untouched, so the file keeps its materials, textures, animations and float32 data."""
    nodes = doc.setdefault("nodes", [])
    scenes = doc.get("scenes") or [{"nodes": [i for i in range(len(nodes))
                                               if not any(i in n.get("children", ()) for n in nodes)]}]
    matrix = [float(v) for v in m.matrix.T.ravel()]
    for scene in scenes:
        nodes.append({"name": "rotorreg_transform", "matrix": matrix, "children": list(scene.get("nodes", []))})
        scene["nodes"] = [len(nodes) - 1]
    doc["scenes"] = scenes
    doc.setdefault("scene", 0)
    return doc


def _move_glb(src: Path, tmp: Path, m) -> None:
    raw = _read_bytes(src)
    magic, version, length = struct.unpack("<4sII", raw[:12])
    chunk_len, chunk_type = struct.unpack("<I4s", raw[12:20])
    if magic != b"glTF" or chunk_type != b"JSON" or length != len(raw):
        raise FileError(src, f"not a GLB 2 file with a JSON first chunk of the declared length {length}")
    doc = _scene_moved(json.loads(raw[20 : 20 + chunk_len]), m)
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    rest = raw[20 + chunk_len :]
    with open(tmp, "wb") as fh:
        fh.write(struct.pack("<4sII", b"glTF", version, 12 + 8 + len(text) + len(rest)))
        fh.write(struct.pack("<I4s", len(text), b"JSON"))
        fh.write(text)
        fh.write(rest)


def _move_gltf(src: Path, tmp: Path, m) -> None:
    doc = _scene_moved(json.loads(_read_bytes(src).decode("utf-8")), m)
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=2)


LOADERS = {
    ".off": _load_off,
    ".stl": _trimesh_loader("stl"),
    ".glb": _trimesh_loader("glb"),
    ".gltf": _trimesh_loader("gltf"),
}
MOVERS = {"off": _move_off, "stl": _move_stl, "glb": _move_glb, "gltf": _move_gltf}
SAVERS = {
    ".off": _save_off,
    ".stl": _trimesh_saver("stl"),
    ".glb": _trimesh_saver("glb"),
}
