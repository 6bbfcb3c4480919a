"""Load and save point sets and meshes, keeping every vertex of the file in file order.

rotorreg aligns two scans whose points correspond *by index*, so a loader must hand back exactly
the file's vertices in the file's order: no merging of duplicates, no dropping of unreferenced,
NaN or infinite points, no re-ordering. Every loader here is chosen or written for that:

======================================  ==========================================================
suffix                                  how it is read
======================================  ==========================================================
``.ply``                                ``plyfile`` (ASCII and binary, any numeric vertex type;
                                        ``double`` stays float64). An ASCII PLY whose face rows
                                        carry more values than its header declares (MeshLab/VCG
                                        writes such files) is re-read leniently: the vertex rows
                                        strictly, each face row's leading index list only.
``.obj``                                a small reader of its own: exactly the ``v`` lines in file
                                        order; ``f`` lines give the faces (``v/vt/vn`` forms,
                                        negative indices). trimesh is *not* used: even with
                                        ``process=False, maintain_order=True`` it splits an OBJ with
                                        several ``usemtl``/``o`` blocks into meshes that each keep
                                        a subset of the vertices.
``.off`` ``.stl`` ``.glb`` ``.gltf``    ``trimesh.load_scene(..., process=False)`` (no merging: an
                                        STL stays a triangle soup of 3 vertices per face).
``.pcd``                                header parsed here (PCD v.5 and v0.7); ``DATA ascii`` rows
                                        with numpy; ``binary`` and ``binary_compressed`` (LZF)
                                        through ``pypcd4``, handed a normalised v0.7 header since
                                        pypcd4 refuses ``VERSION .5``. NaN points are kept.
``.xyz`` ``.xyzn`` ``.xyzrgb`` ``.pts`` text with numpy: the first three columns of each row,
``.txt`` ``.csv``                       comma, semicolon or whitespace separated.
``.npy``                                ``np.load(allow_pickle=False)``; the array must be
                                        ``(n, 3)`` and real numeric. ``(n, k > 3)`` is refused,
                                        not cut to three columns: a transposed ``(3, n)`` array
                                        would otherwise load silently as three wrong points.
======================================  ==========================================================

Text rules (XYZ-like files, correspondences, weights): blank lines and lines starting with ``#``
or ``//`` are skipped, as is anything after a ``#``; the first remaining line is a header, and
skipped, when *none* of its fields is a number (``x y z``, ``//X,Y,Z``); for ``.pts`` a line that
is a single integer (a point count) is skipped. Any other row that does not parse is an error
naming its 1-based line number.

glTF scenes (``.glb``/``.gltf``) are flattened to world coordinates (each node's transform is
applied) and concatenated in the file's mesh/primitive order (the order of trimesh's
``Scene.geometry``); a mesh placed by several nodes appears once per node, in the order trimesh's
scene graph lists those nodes. Camera and line geometry is ignored.

The heavy libraries (trimesh, plyfile, pypcd4) are imported inside the functions that need them,
so ``import rotorreg.io`` stays cheap; a missing one raises
:class:`~rotorreg.errors.DependencyError` saying what to install. Every problem with a file
raises :class:`~rotorreg.errors.FileError` with a one-line message naming the file; exceptions of
the libraries are wrapped (chained with ``from``).
"""

from __future__ import annotations

import importlib
import io
import os
import struct
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DependencyError, FileError, InputError, RotorregError
from .files import atomic_output
from .files import check_readable as _check_readable
from .files import one_line as _one_line
from .files import read_bytes as _read_bytes

__all__ = [
    "Geometry",
    "SUPPORTED_SUFFIXES",
    "SAVE_SUFFIXES",
    "load",
    "save",
    "load_correspondences",
    "load_weights",
]


# --------------------------------------------------------------------------------------------
# the result type


@dataclass(frozen=True, eq=False)
class Geometry:
    """Points, and triangles if the file is a mesh, exactly as stored in a file.

    Attributes
    ----------
    points : (n, 3) float
        The file's vertices in file order, float64 and C-contiguous. NaN and infinite
        coordinates are kept as they are: the caller decides what to do with them.
    faces : (m, 3) int or None
        Triangle indices (int64) into ``points``; polygons are fan-triangulated. ``None`` for a
        point cloud (including a mesh format holding no faces).
    path : str
        The path the geometry was loaded from.
    format : str
        The format, from the suffix without the dot: ``"ply"``, ``"obj"``, ``"pcd"``, ``"xyz"``,
        ``"npy"``...

    Notes
    -----
    Comparison is by identity (``eq=False``): arrays have no single truth value.
    """

    points: np.ndarray
    faces: np.ndarray | None
    path: str
    format: str

    def __post_init__(self):
        pts = np.ascontiguousarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points must have shape (n, 3), got {pts.shape}")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "path", str(self.path))
        if self.faces is not None:
            object.__setattr__(self, "faces", _check_faces(self.faces, len(pts)))

    @property
    def is_mesh(self) -> bool:
        """``True`` when the geometry has faces."""
        return self.faces is not None


# --------------------------------------------------------------------------------------------
# small helpers


def _preview(data, limit: int = 40) -> str:
    """A short printable excerpt of bytes or text for an error message."""
    if isinstance(data, bytes):
        shown = repr(data[:limit])
    else:
        data = " ".join(data.split())
        shown = repr(data if len(data) <= limit else data[:limit] + "...")
    return shown


def _require(module: str, package: str, what: str):
    """Import a heavy optional library, or raise DependencyError with the install hint."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise DependencyError(
            f"{what} needs the '{package}' package, which cannot be imported ({_one_line(exc)}): "
            f"pip install {package}"
        ) from exc


def _text_lines(p: Path, raw: bytes, kind: str) -> list[str]:
    """Decode a text file into lines, refusing binary data."""
    if b"\x00" in raw[:1 << 20]:
        raise FileError(p, f"contains binary data (NUL bytes); expected a text {kind} file")
    # undecodable bytes become U+FFFD; a data row holding one fails to parse and is reported
    return raw.decode("utf-8-sig", errors="replace").splitlines()


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _split(s: str, delim):
    return [t.strip() for t in s.split(delim)] if delim else s.split()


def _data_rows(p: Path, lines: list[str], count_lines: bool = False) -> list[tuple[int, str]]:
    """The ``(line number, text)`` of the data rows of a text table.

    Skips blank lines, ``#`` and ``//`` comments (and the rest of a line after ``#``), a first
    line in which no field is a number (a header) and, with ``count_lines``, lines holding one
    integer (the point counts of a PTS file).
    """
    rows = []
    first = True
    for no, line in enumerate(lines, 1):
        s = line.split("#", 1)[0].strip()
        if not s or s.startswith("//"):
            continue
        if first:
            first = False
            if not any(_is_number(t) for t in s.replace(",", " ").replace(";", " ").split()):
                continue  # a header line such as "x y z" or "source,target,weight"
        if count_lines and s.isdigit():
            continue
        rows.append((no, s))
    return rows


def _parse_rows(p: Path, rows, ncols: int, exact: bool, expected: str):
    """Parse the first ``ncols`` numeric fields of each data row.

    Returns ``(values, line_numbers)``: ``(k, ncols)`` float64 and ``(k,)`` int. The separator
    (comma, semicolon or whitespace) is taken from the first row.
    """
    if not rows:
        return np.empty((0, ncols)), np.empty(0, dtype=np.int64)
    first = rows[0][1]
    delim = "," if "," in first else (";" if ";" in first else None)
    cells, short = [], None
    for no, s in rows:
        toks = _split(s.rstrip(",;"), delim)
        if len(toks) < ncols or (exact and len(toks) != ncols):
            short = (no, s, len(toks))
            break
        cells.append(toks[:ncols])
    try:
        values = np.array(cells, dtype=np.float64).reshape(len(cells), ncols)
    except ValueError:
        # name the first row with a field that is not a number
        for (no, s), toks in zip(rows, cells):
            for t in toks:
                if not _is_number(t):
                    raise FileError(
                        p, f"line {no}: {_preview(t)} is not a number; expected {expected}"
                    ) from None
        raise  # pragma: no cover - np.array failed for another reason
    if short is not None:
        no, s, found = short
        raise FileError(p, f"line {no}: expected {expected}, found {found} column(s): {_preview(s)}")
    lines = np.fromiter((no for no, _ in rows), dtype=np.int64, count=len(rows))
    return values, lines


def _fan(polygons) -> np.ndarray:
    """Fan-triangulate polygons (sequences of vertex indices) into an ``(m, 3)`` int64 array.

    Polygons of fewer than 3 vertices are dropped.
    """
    polygons = [np.asarray(q, dtype=np.int64).ravel() for q in polygons]
    lengths = np.fromiter((len(q) for q in polygons), dtype=np.int64, count=len(polygons))
    if len(polygons) == 0:
        return np.empty((0, 3), dtype=np.int64)
    if np.all(lengths == 3):
        return np.concatenate(polygons).reshape(-1, 3)
    flat = np.concatenate(polygons) if len(polygons) else np.empty(0, np.int64)
    starts = np.cumsum(lengths) - lengths
    ntri = np.where(lengths >= 3, lengths - 2, 0)
    owner = np.repeat(np.arange(len(polygons)), ntri)
    first_tri = np.cumsum(ntri) - ntri
    k = np.arange(int(ntri.sum())) - np.repeat(first_tri, ntri) + 1
    base = starts[owner]
    return np.stack([flat[base], flat[base + k], flat[base + k + 1]], axis=1)


def _check_faces(faces, n_points: int, path=None) -> np.ndarray | None:
    """Validate triangle indices: ``(m, 3)`` integers in ``0..n_points-1``. ``m == 0`` gives None."""

    def fail(msg):
        raise FileError(path, msg) if path is not None else InputError(msg)

    f = np.asarray(faces)
    if f.size == 0:
        return None
    if f.dtype.kind not in "iu":
        if f.dtype.kind != "f" or not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
            fail(f"faces must be integer vertex indices, got dtype {f.dtype}")
    if f.ndim != 2 or f.shape[1] != 3:
        fail(f"faces must have shape (m, 3), got {f.shape}")
    f = np.ascontiguousarray(f, dtype=np.int64)
    bad = np.flatnonzero((f < 0).any(axis=1) | (f >= n_points).any(axis=1))
    if len(bad):
        row = int(bad[0])
        value = int(f[row][(f[row] < 0) | (f[row] >= n_points)][0])
        fail(
            f"face {row} references vertex {value}, but there are {n_points} vertices "
            f"(valid indices 0..{n_points - 1}); {len(bad)} face(s) out of range"
        )
    return f


def _check_points(points) -> np.ndarray:
    pts = np.asarray(points)
    if pts.dtype.kind not in "iuf":
        raise InputError(f"points must be real numbers, got dtype {pts.dtype}")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must have shape (n, 3), got {pts.shape}")
    if len(pts) == 0:
        raise InputError("points is empty: nothing to save")
    return np.ascontiguousarray(pts, dtype=np.float64)


def _is_packed_xyz_double(dtype: np.dtype) -> bool:
    """True for a record of exactly native float64 x, y, z at offsets 0, 8, 16 (a view is (n, 3))."""
    if dtype.names != ("x", "y", "z") or dtype.itemsize != 24:
        return False
    return all(dtype.fields[c][0] == np.dtype("=f8") and dtype.fields[c][1] == 8 * i for i, c in enumerate("xyz"))


def _xyz_columns(p: Path, columns: dict, where: str) -> np.ndarray:
    """Stack the x, y, z columns of a structured record array into ``(n, 3)`` float64."""
    missing = [c for c in "xyz" if c not in columns]
    if missing:
        raise FileError(
            p, f"{where} has no {'/'.join(missing)} field; found: {', '.join(columns) or 'none'}"
        )
    n = len(columns["x"])
    pts = np.empty((n, 3), dtype=np.float64)
    for j, c in enumerate("xyz"):
        col = np.asarray(columns[c])
        if col.dtype.kind not in "iuf" or col.ndim != 1:
            raise FileError(p, f"{where} field '{c}' is not a scalar number (dtype {col.dtype})")
        pts[:, j] = col
    return pts


# --------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FACE_LISTS = ("vertex_indices", "vertex_index")


def _ply_header(raw: bytes):
    """Minimal PLY header parse: ``(format, [(name, count, [(prop, list?, dtype)])], body_start)``."""
    end = raw.find(b"end_header")
    if end < 0:
        return None
    nl = raw.find(b"\n", end)
    body = len(raw) if nl < 0 else nl + 1
    fmt, elements = None, []
    for line in raw[:end].decode("ascii", errors="replace").splitlines():
        t = line.split()
        if not t:
            continue
        if t[0] == "format" and len(t) > 1:
            fmt = t[1]
        elif t[0] == "element" and len(t) == 3:
            elements.append((t[1], int(t[2]), []))
        elif t[0] == "property" and elements:
            if t[1] == "list" and len(t) == 5:
                elements[-1][2].append((t[4], True, _PLY_TYPES.get(t[3], "f8")))
            elif len(t) == 3:
                elements[-1][2].append((t[2], False, _PLY_TYPES.get(t[1], "f8")))
    return fmt, elements, body


def _ply_ascii_lenient(p: Path, raw: bytes):
    """Re-read an ASCII PLY whose non-vertex rows do not match the header.

    Vertex rows must match the header exactly; of each face row only the leading index list is
    read (the rest is ignored); other elements are skipped row by row.
    """
    fmt, elements, body_start = _ply_header(raw)
    lines = raw[body_start:].decode("ascii", errors="replace").split("\n")
    header_lines = raw[:body_start].count(b"\n")
    pos, points, faces = 0, None, None
    for name, count, props in elements:
        rows = lines[pos : pos + count]
        if len(rows) < count or (count and not rows[-1].strip()):
            raise FileError(
                p, f"truncated PLY: element '{name}' declares {count} rows, the file ends before"
            )
        if name == "vertex":
            if any(is_list for _, is_list, _ in props):
                raise FileError(p, "PLY vertex element has list properties: cannot read it")
            names = [n for n, _, _ in props]
            cols = {}
            toks = [r.split() for r in rows]
            for i, t in enumerate(toks):
                if len(t) != len(props):
                    raise FileError(
                        p,
                        f"line {header_lines + pos + i + 1}: vertex row has {len(t)} values, "
                        f"the header declares {len(props)}",
                    )
            for c in "xyz":
                if c in names:
                    j = names.index(c)
                    dtype = props[j][2]
                    try:
                        col = np.array([t[j] for t in toks], dtype=np.float64)
                    except ValueError as exc:
                        raise FileError(p, f"PLY vertex '{c}' value is not a number: {exc}") from exc
                    with np.errstate(over="ignore"):  # as plyfile: 1e39 as float is inf
                        cols[c] = col.astype(dtype) if dtype.startswith("f") else col
            points = _xyz_columns(p, cols, "PLY vertex element")
        elif name == "face" and props and props[0][1] and props[0][0] in _FACE_LISTS:
            polys = []
            for i, r in enumerate(rows):
                t, k = r.split(), -1
                try:
                    k = int(t[0])
                    idx = [int(v) for v in t[1 : 1 + k]]
                except (ValueError, IndexError):
                    idx = []
                if not t or len(idx) != k:
                    raise FileError(
                        p, f"line {header_lines + pos + i + 1}: malformed face row {_preview(r)}"
                    )
                polys.append(idx)
            faces = _fan(polys)
        pos += count
    if points is None:
        raise FileError(p, "PLY header declares no 'vertex' element")
    return points, faces


def _load_ply(p: Path):
    plyfile = _require("plyfile", "plyfile", "reading PLY files")
    with open(p, "rb") as fh:
        head = fh.read(4)
    if not head.startswith(b"ply") or head[3:4] not in (b"\n", b"\r"):
        raise FileError(p, f"not a PLY file: expected the magic line 'ply', found {_preview(head)}")
    triangles = {"face": {name: 3 for name in _FACE_LISTS}}
    try:
        try:
            # fast path: memory-map faces assuming triangles; plyfile checks every list length
            data = plyfile.PlyData.read(str(p), known_list_len=triangles)
        except plyfile.PlyElementParseError as exc:
            if "unexpected list length" not in str(exc):
                raise
            data = plyfile.PlyData.read(str(p))
    except plyfile.PlyHeaderParseError as exc:
        raise FileError(p, f"bad PLY header: {_one_line(exc)}") from exc
    except plyfile.PlyElementParseError as exc:
        raw = _read_bytes(p)
        header = _ply_header(raw)
        element = exc.element.name if exc.element is not None else None
        if header and header[0] == "ascii" and element not in (None, "vertex"):
            return _ply_ascii_lenient(p, raw)
        count = exc.element.count if exc.element is not None else "?"
        raise FileError(
            p,
            f"truncated or corrupt PLY data ({' '.join(str(exc).split())}); "
            f"the header declares {count} '{element}' rows",
        ) from exc
    except UnicodeDecodeError as exc:
        raise FileError(p, f"bad PLY header: not ASCII text ({_one_line(exc)})") from exc

    names = [e.name for e in data.elements]
    if "vertex" not in names:
        raise FileError(
            p,
            "PLY header declares no 'vertex' element; found elements: "
            f"{', '.join(names) or 'none'}",
        )
    vertex = data["vertex"].data
    if _is_packed_xyz_double(vertex.dtype):     # the common float64 cloud: one contiguous copy
        points = np.array(vertex.view(np.dtype("=f8")).reshape(-1, 3))
    else:
        points = _xyz_columns(p, {n: vertex[n] for n in vertex.dtype.names or ()}, "PLY vertex element")
    faces = None
    if "face" in names:
        face = data["face"].data
        key = next((k for k in _FACE_LISTS if k in (face.dtype.names or ())), None)
        if key is not None and len(face):
            column = face[key]
            if column.dtype != object:  # memory-mapped (m, 3) triangles
                faces = np.array(column, dtype=np.int64).reshape(len(face), -1)
            else:
                faces = _fan(column)
    del data, vertex  # release the memory map
    return points, faces


# --------------------------------------------------------------------------------------------
# OBJ


def _load_obj(p: Path):
    raw = _read_bytes(p)
    lines = _text_lines(p, raw, "OBJ")
    verts, vlines, polys = [], [], []
    for no, line in enumerate(lines, 1):
        if not line or line[0] not in "vf \t":
            continue
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        key = parts[0]
        if key == "v":
            if len(parts) < 4:
                raise FileError(
                    p, f"line {no}: expected 'v x y z', found {len(parts) - 1} value(s)"
                )
            verts.append(parts[1:4])
            vlines.append(no)
        elif key == "f":
            idx = []
            for tok in parts[1:]:
                try:
                    i = int(tok.split("/", 1)[0])
                except ValueError:
                    raise FileError(
                        p, f"line {no}: face vertex {_preview(tok)} is not an integer index"
                    ) from None
                if i == 0:
                    raise FileError(p, f"line {no}: face index 0 (OBJ indices start at 1)")
                idx.append(i - 1 if i > 0 else len(verts) + i)  # negative: relative to the end
            if len(idx) < 3:
                raise FileError(p, f"line {no}: face with {len(idx)} vertices, expected >= 3")
            polys.append(idx)
    if not verts:
        raise FileError(p, "no vertices: expected 'v x y z' lines, found none")
    try:
        points = np.array(verts, dtype=np.float64)
    except ValueError:
        for no, v in zip(vlines, verts):
            for t in v:
                if not _is_number(t):
                    raise FileError(
                        p, f"line {no}: {_preview(t)} is not a number; expected 'v x y z'"
                    ) from None
        raise  # pragma: no cover
    return points, (_fan(polys) if polys else None)


# --------------------------------------------------------------------------------------------
# trimesh formats: OFF, STL, GLB, glTF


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


def _sniff_off(p: Path):
    with open(p, "rb") as fh:
        head = fh.read(4096)
    for line in head.decode("latin-1").splitlines():
        s = line.split("#", 1)[0].strip()
        if s:
            if s.split()[0].upper().endswith("OFF"):
                return
            break
    raise FileError(p, f"not an OFF file: expected an 'OFF' first line, found {_preview(head[:24])}")


def _sniff_gltf(p: Path, binary: bool):
    with open(p, "rb") as fh:
        head = fh.read(64)
    if binary and not head.startswith(b"glTF"):
        raise FileError(p, f"not a GLB file: expected the magic 'glTF', found {_preview(head[:12])}")
    if not binary and not head.lstrip().startswith(b"{"):
        raise FileError(
            p, f"not a glTF file: expected JSON text starting with '{{', found {_preview(head[:12])}"
        )


def _trimesh_loader(file_type: str):
    def loader(p: Path):
        trimesh = _require("trimesh", "trimesh", f"reading .{file_type} files")
        if file_type == "stl":
            _sniff_stl(p)
        elif file_type == "off":
            _sniff_off(p)
        else:
            _sniff_gltf(p, binary=file_type == "glb")
        scene = trimesh.load_scene(str(p), file_type=file_type, process=False)
        return _flatten_scene(scene)

    loader.__name__ = f"_load_{file_type}"
    return loader


# --------------------------------------------------------------------------------------------
# PCD

_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
             "POINTS", "DATA")  # fmt: skip


def _pcd_header(p: Path, raw: bytes):
    """Parse a PCD header; return ``(dict, data offset, header line count)``."""
    header, pos, lines = {}, 0, 0
    while "DATA" not in header:
        nl = raw.find(b"\n", pos)
        if nl < 0 or lines > 200:
            raise FileError(p, "not a PCD file: expected a header ending in a 'DATA' line")
        line_bytes = raw[pos:nl]
        pos, lines = nl + 1, lines + 1
        try:
            line = line_bytes.decode("ascii").strip()
        except UnicodeDecodeError:
            raise FileError(
                p, f"not a PCD file: line {lines} of the header is not text: {_preview(line_bytes)}"
            ) from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key.upper() not in _PCD_KEYS:
            raise FileError(
                p, f"not a PCD file: line {lines}: expected one of {' '.join(_PCD_KEYS)}, "
                f"found {_preview(line)}",
            )
        header[key.upper()] = values
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH"):
        if key not in header:
            raise FileError(p, f"PCD header lacks its {key} line")
    fields = header["FIELDS"]
    counts = header.get("COUNT", ["1"] * len(fields))
    try:
        out = {
            "fields": fields,
            "size": [int(s) for s in header["SIZE"]],
            "type": [t.upper() for t in header["TYPE"]],
            "count": [int(c) for c in counts],
            "width": int(header["WIDTH"][0]),
            "height": int(header.get("HEIGHT", ["1"])[0]),
            "viewpoint": header.get("VIEWPOINT", "0 0 0 1 0 0 0".split()),
            "data": header["DATA"][0].lower() if header["DATA"] else "",
        }
        out["points"] = int(header["POINTS"][0]) if "POINTS" in header else None
    except (ValueError, IndexError) as exc:
        raise FileError(p, f"bad PCD header: {_one_line(exc)}") from exc
    if out["points"] is None:
        out["points"] = out["width"] * out["height"]
    if not len(fields) == len(out["size"]) == len(out["type"]) == len(out["count"]):
        raise FileError(
            p,
            f"bad PCD header: {len(fields)} FIELDS but {len(out['size'])} SIZE, "
            f"{len(out['type'])} TYPE and {len(out['count'])} COUNT entries",
        )
    if out["points"] != out["width"] * out["height"]:
        raise FileError(
            p,
            f"bad PCD header: POINTS {out['points']} != WIDTH {out['width']} x HEIGHT "
            f"{out['height']}",
        )
    if out["data"] not in ("ascii", "binary", "binary_compressed"):
        raise FileError(
            p, f"unsupported PCD DATA {_preview(out['data'])}: expected ascii, binary or "
            "binary_compressed",
        )
    for c in "xyz":
        if c not in fields:
            raise FileError(p, f"PCD has no '{c}' field; found FIELDS {' '.join(fields)}")
        if out["count"][fields.index(c)] != 1:
            raise FileError(p, f"PCD field '{c}' has COUNT {out['count'][fields.index(c)]}, expected 1")
    return out, pos, lines


def _load_pcd(p: Path):
    raw = _read_bytes(p)
    h, offset, header_lines = _pcd_header(p, raw)
    n = h["points"]
    if n == 0:
        return np.empty((0, 3)), None
    if h["data"] == "ascii":
        lines = raw[offset:].decode("utf-8", errors="replace").splitlines()
        rows = [(header_lines + i + 1, s) for i, s in enumerate(lines) if s.strip()]
        ncols = sum(h["count"])
        values, _ = _parse_rows(p, rows, ncols, False, f"{ncols} values per point as FIELDS declare")
        if len(values) != n:
            raise FileError(p, f"expected {n} points (POINTS {n}), found {len(values)} data rows")
        starts = np.cumsum(h["count"]) - h["count"]
        return values[:, [int(starts[h["fields"].index(c)]) for c in "xyz"]].copy(), None

    pypcd4 = _require("pypcd4", "pypcd4", "reading binary PCD files")
    itemsize = sum(s * c for s, c in zip(h["size"], h["count"]))
    available = len(raw) - offset
    if h["data"] == "binary" and available < n * itemsize:
        raise FileError(
            p,
            f"truncated PCD: {n} points of {itemsize} bytes need {n * itemsize} bytes of data, "
            f"found {available}",
        )
    if h["data"] == "binary_compressed":
        if available < 8:
            raise FileError(p, "truncated PCD: the compressed data block is missing")
        compressed, uncompressed = struct.unpack("<II", raw[offset : offset + 8])
        if available - 8 < compressed:
            raise FileError(
                p, f"truncated PCD: expected {compressed} compressed bytes, found {available - 8}"
            )
        if uncompressed != n * itemsize:
            raise FileError(
                p,
                f"corrupt PCD: {n} points of {itemsize} bytes are {n * itemsize} bytes, the "
                f"compressed block says {uncompressed}",
            )
    # pypcd4 accepts only VERSION 0.7 headers: hand it an equivalent, normalised one
    canonical = "\n".join(
        [
            "VERSION 0.7",
            "FIELDS " + " ".join(h["fields"]),
            "SIZE " + " ".join(map(str, h["size"])),
            "TYPE " + " ".join(h["type"]),
            "COUNT " + " ".join(map(str, h["count"])),
            f"WIDTH {h['width']}",
            f"HEIGHT {h['height']}",
            "VIEWPOINT " + " ".join(h["viewpoint"]),
            f"POINTS {n}",
            f"DATA {h['data']}",
            "",
        ]
    ).encode("ascii")
    cloud = pypcd4.PointCloud.from_fileobj(io.BytesIO(canonical + raw[offset:]))
    data = cloud.pc_data
    if len(data) != n:
        raise FileError(p, f"truncated PCD: expected {n} points, decoded {len(data)}")
    return _xyz_columns(p, {c: data[c] for c in "xyz"}, "PCD"), None


# --------------------------------------------------------------------------------------------
# text tables and NPY


def _text_loader(count_lines: bool = False):
    def loader(p: Path):
        lines = _text_lines(p, _read_bytes(p), "point")
        rows = _data_rows(p, lines, count_lines=count_lines)
        values, _ = _parse_rows(p, rows, 3, False, "at least 3 numeric columns (x y z)")
        return values, None

    return loader


def _load_npy_array(p: Path) -> np.ndarray:
    """``np.load`` with ``allow_pickle=False``; refuse pickles, archives and non-real dtypes."""
    with open(p, "rb") as fh:
        magic = fh.read(6)
    if magic.startswith(b"PK\x03\x04"):
        raise FileError(p, "is an .npz archive, expected a single .npy array")
    if magic[:1] == b"\x80":  # a pickle protocol marker
        raise FileError(
            p,
            "refused: the file is pickled Python data (loaded with allow_pickle=False); save a plain "
            "numeric array with np.save",
        )
    if magic != b"\x93NUMPY":
        raise FileError(
            p, f"not an .npy file: expected the magic b'\\x93NUMPY', found {_preview(magic)}"
        )
    try:
        arr = np.load(p, allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise FileError(
                p,
                "refused: the array holds pickled Python objects (loaded with "
                "allow_pickle=False); save a plain numeric array with np.save",
            ) from exc
        raise FileError(p, f"not a valid .npy file: {_one_line(exc)}") from exc
    except Exception as exc:
        raise FileError(p, f"not a valid .npy file: {_one_line(exc)}") from exc
    if not isinstance(arr, np.ndarray):
        with suppress(Exception):
            arr.close()
        raise FileError(p, "is an .npz archive, expected a single .npy array")
    if arr.dtype.kind not in "iuf":
        raise FileError(p, f"expected a real numeric array, found dtype {arr.dtype}")
    return arr


def _load_npy(p: Path):
    arr = _load_npy_array(p)
    if arr.ndim != 2 or arr.shape[1] != 3:
        hint = ""
        if arr.ndim == 2 and arr.shape[0] == 3:
            hint = "; a (3, n) array needs transposing (save arr.T)"
        elif arr.ndim == 2 and arr.shape[1] > 3:
            hint = "; if the first three columns are x y z, save arr[:, :3]"
        raise FileError(p, f"expected an (n, 3) array of x y z, found shape {arr.shape}{hint}")
    return arr.astype(np.float64), None


# --------------------------------------------------------------------------------------------
# dispatch and the public loader

_LOADERS = {
    ".ply": _load_ply,
    ".obj": _load_obj,
    ".off": _trimesh_loader("off"),
    ".stl": _trimesh_loader("stl"),
    ".glb": _trimesh_loader("glb"),
    ".gltf": _trimesh_loader("gltf"),
    ".pcd": _load_pcd,
    ".xyz": _text_loader(),
    ".xyzn": _text_loader(),
    ".xyzrgb": _text_loader(),
    ".pts": _text_loader(count_lines=True),
    ".txt": _text_loader(),
    ".csv": _text_loader(),
    ".npy": _load_npy,
}

#: Suffixes :func:`load` reads (lower case, with the dot); matching ignores case.
SUPPORTED_SUFFIXES: tuple[str, ...] = tuple(_LOADERS)


def load(path) -> Geometry:
    """Load the points (and triangles, for a mesh) of a file, in file order.

    Parameters
    ----------
    path : str or os.PathLike
        A file whose suffix is one of :data:`SUPPORTED_SUFFIXES` (case ignored).

    Returns
    -------
    Geometry
        ``points`` (n, 3) float64, exactly the file's vertices in file order (NaN/Inf kept);
        ``faces`` (m, 3) int64 or ``None``.

    Raises
    ------
    FileError
        The file is missing, a directory, empty, of an unsupported type, corrupt, truncated,
        holds no points, or has faces referencing missing vertices. The message is one line
        naming the file.
    DependencyError
        The library the format needs (plyfile, trimesh, pypcd4) cannot be imported.
    """
    p = Path(os.fspath(path))
    if not p.exists():
        raise FileError(p, "file not found")
    if p.is_dir():
        raise FileError(p, "is a directory, expected a file")
    suffix = p.suffix.lower()
    loader = _LOADERS.get(suffix)
    if loader is None:
        raise FileError(
            p,
            f"unsupported file type {suffix or '(no suffix)'!r}; supported: "
            f"{' '.join(SUPPORTED_SUFFIXES)}",
        )
    p = _check_readable(p)
    fmt = suffix[1:]
    try:
        points, faces = loader(p)
    except RotorregError:
        raise
    except Exception as exc:  # a library's own error: wrap it, never let it leak
        raise FileError(p, f"cannot read as .{fmt}: {_one_line(exc)}") from exc
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        raise FileError(p, "no points: the file holds 0 vertices, expected at least 1")
    faces = None if faces is None else _check_faces(faces, len(points), path=p)
    return Geometry(points=points, faces=faces, path=str(path), format=fmt)


# --------------------------------------------------------------------------------------------
# savers: (tmp path, points (n,3) float64, faces (m,3) int64 or None, binary) -> None


def _save_ply(tmp: Path, points, faces, binary):
    plyfile = _require("plyfile", "plyfile", "writing PLY files")
    vertex = np.empty(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    vertex["x"], vertex["y"], vertex["z"] = points[:, 0], points[:, 1], points[:, 2]
    elements = [plyfile.PlyElement.describe(vertex, "vertex")]
    if faces is not None:
        index_type = "<i4" if len(points) <= np.iinfo(np.int32).max else "<u4"
        face = np.empty(len(faces), dtype=[("vertex_indices", index_type, (3,))])
        face["vertex_indices"] = faces
        elements.append(
            plyfile.PlyElement.describe(
                face, "face", len_types={"vertex_indices": "u1"},
                val_types={"vertex_indices": index_type[1:]},
            )
        )  # fmt: skip
    plyfile.PlyData(elements, text=not binary, byte_order="<").write(str(tmp))


def _save_npy(tmp: Path, points, faces, binary):
    with open(tmp, "wb") as fh:
        np.save(fh, points, allow_pickle=False)


def _text_saver(delimiter: str, count_line: bool = False):
    def saver(tmp: Path, points, faces, binary):
        with open(tmp, "w", encoding="ascii", newline="\n") as fh:
            if count_line:
                fh.write(f"{len(points)}\n")
            np.savetxt(fh, points, fmt="%.17g", delimiter=delimiter)

    return saver


def _save_obj(tmp: Path, points, faces, binary):
    with open(tmp, "w", encoding="ascii", newline="\n") as fh:
        fh.write(f"# written by rotorreg: {len(points)} vertices\n")
        np.savetxt(fh, points, fmt="v %.17g %.17g %.17g")
        if faces is not None:
            np.savetxt(fh, faces + 1, fmt="f %d %d %d")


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


def _save_pcd(tmp: Path, points, faces, binary):
    n = len(points)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\n"
        f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    )
    with open(tmp, "wb") as fh:
        fh.write(header.encode("ascii"))
        if binary:
            fh.write(np.ascontiguousarray(points, dtype="<f8").tobytes())
        else:
            np.savetxt(fh, points, fmt="%.17g")


_SAVERS = {
    ".ply": _save_ply,
    ".npy": _save_npy,
    ".xyz": _text_saver(" "),
    ".txt": _text_saver(" "),
    ".pts": _text_saver(" ", count_line=True),
    ".csv": _text_saver(","),
    ".obj": _save_obj,
    ".off": _save_off,
    ".stl": _trimesh_saver("stl"),
    ".glb": _trimesh_saver("glb"),
    ".pcd": _save_pcd,
}

#: Suffixes :func:`save` writes (lower case, with the dot).
SAVE_SUFFIXES: tuple[str, ...] = tuple(_SAVERS)


def save(path, points, faces=None, *, binary: bool = True) -> None:
    """Save points (and triangles) atomically, in the format given by the suffix.

    Parameters
    ----------
    path : str or os.PathLike
        Destination; its suffix (one of :data:`SAVE_SUFFIXES`, case ignored) picks the format.
    points : (n, 3) float
        Written as float64 (``%.17g`` in text, so they read back bit-exact) except in STL and
        GLB, which store float32.
    faces : (m, 3) int, optional
        Triangles, written where the format has faces (PLY, OBJ, OFF, STL, GLB); a points-only
        format (NPY, XYZ/TXT/PTS/CSV, PCD) writes just the points. STL needs faces.
    binary : bool, default True
        For ``.ply`` (binary little-endian or ASCII) and ``.pcd`` (``DATA binary`` or ``ascii``).

    Notes
    -----
    PLY vertices are ``double`` with faces as a ``vertex_indices`` list; PCD is
    ``FIELDS x y z / SIZE 8 8 8 / TYPE F F F``; ``.pts`` starts with the point count; ``.csv``
    is comma separated without a header. The file is written through :func:`atomic_output`.

    Raises
    ------
    InputError
        ``points`` is not a non-empty (n, 3) real array or ``faces`` not (m, 3) valid indices.
    FileError
        Unsupported suffix, missing folder, a directory in the way, STL without faces, or the
        write failed.
    """
    target = Path(os.fspath(path))
    suffix = target.suffix.lower()
    saver = _SAVERS.get(suffix)
    if saver is None:
        raise FileError(
            target,
            f"cannot save as {suffix or '(no suffix)'!r}; supported: {' '.join(SAVE_SUFFIXES)}",
        )
    pts = _check_points(points)
    fcs = None if faces is None else _check_faces(faces, len(pts))
    if suffix == ".stl" and fcs is None:
        raise FileError(target, "STL stores triangles only: cannot save points without faces")
    with atomic_output(target) as tmp:
        try:
            saver(tmp, pts, fcs, binary)
        except RotorregError:
            raise
        except Exception as exc:
            raise FileError(target, f"cannot write {suffix}: {_one_line(exc)}") from exc


# --------------------------------------------------------------------------------------------
# correspondences and weights


def _check_count(name: str, n) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise InputError(f"{name} must be a non-negative integer, got {n!r}")
    return int(n)


def _table_from(p: Path, min_cols: int, max_cols: int, expected: str):
    """Read a numeric table from text or ``.npy``: ``(values (k, c) float64, where)``.

    ``where(i)`` names data row ``i`` for a message: ``"line 7"`` (text) or ``"row 7"`` (NPY).
    """
    if p.suffix.lower() == ".npy":
        arr = _load_npy_array(p)
        if arr.ndim == 1 and min_cols == 1:
            arr = arr[:, None]
        if arr.ndim != 2 or not min_cols <= arr.shape[1] <= max_cols:
            raise FileError(p, f"expected {expected}, found an array of shape {arr.shape}")
        return arr.astype(np.float64), (lambda i: f"row {i + 1}")
    rows = _data_rows(p, _text_lines(p, _read_bytes(p), "table"))
    if not rows:
        return np.empty((0, min_cols)), None
    first = rows[0][1]
    delim = "," if "," in first else (";" if ";" in first else None)
    ncols = len(_split(first.rstrip(",;"), delim))
    if not min_cols <= ncols <= max_cols:
        raise FileError(
            p, f"line {rows[0][0]}: expected {expected}, found {ncols} column(s): {_preview(first)}"
        )
    values, linenos = _parse_rows(p, rows, ncols, True, f"{ncols} columns like the first row")
    return values, (lambda i: f"line {linenos[i]}")


def load_correspondences(path, n_source: int, n_target: int):
    """Load index pairs ``source_index target_index [weight]``.

    Parameters
    ----------
    path : str or os.PathLike
        Text (two or three columns, 0-based indices, whitespace/comma/semicolon separated,
        ``#`` comments, an optional first header line) or ``.npy`` of shape ``(k, 2)`` or
        ``(k, 3)``. Indices may be written as integral floats (``12.0``, ``1.2e+01``).
    n_source, n_target : int
        Number of points of the source and target scans: the valid index ranges.

    Returns
    -------
    src_idx : (k,) int64
    tgt_idx : (k,) int64
    weights : (k,) float64 or None
        ``None`` when the file has two columns.

    Raises
    ------
    FileError
        Empty file or no pairs, a non-integer or out-of-range index, a negative or non-finite
        weight, all weights zero; the message names the file and the 1-based line (or row).
    InputError
        ``n_source`` or ``n_target`` is not a non-negative integer.
    """
    n_source = _check_count("n_source", n_source)
    n_target = _check_count("n_target", n_target)
    p = _check_readable(path)
    values, where = _table_from(p, 2, 3, "2 or 3 columns: source_index target_index [weight]")
    if len(values) == 0:
        raise FileError(p, "no correspondences: expected rows of 'source_index target_index'")
    idx = []
    for j, (side, n) in enumerate((("source", n_source), ("target", n_target))):
        col = values[:, j]
        integral = np.isfinite(col) & (col == np.round(col))
        if not integral.all():
            i = int(np.flatnonzero(~integral)[0])
            raise FileError(p, f"{where(i)}: {side} index {float(col[i])!r} is not an integer")
        bad = np.flatnonzero((col < 0) | (col >= n))
        if len(bad):
            i = int(bad[0])
            valid = f"valid {side} indices are 0..{n - 1}" if n else f"the {side} has no points"
            raise FileError(
                p,
                f"{where(i)}: {side} index {int(col[i])} is out of range: {valid} "
                f"(the {side} has {n} points)",
            )
        idx.append(col.astype(np.int64))
    weights = None
    if values.shape[1] == 3:
        weights = _check_weights(p, values[:, 2], where)
    return idx[0], idx[1], weights


def _check_weights(p: Path, w: np.ndarray, where) -> np.ndarray:
    bad = np.flatnonzero(~np.isfinite(w))
    if len(bad):
        i = int(bad[0])
        raise FileError(p, f"{where(i)}: weight {float(w[i])!r} is not finite")
    bad = np.flatnonzero(w < 0)
    if len(bad):
        i = int(bad[0])
        raise FileError(p, f"{where(i)}: weight {float(w[i])!r} is negative; weights must be >= 0")
    if not np.any(w > 0):
        raise FileError(p, f"all {len(w)} weights are zero: at least one must be positive")
    return np.ascontiguousarray(w, dtype=np.float64)


def load_weights(path, n: int) -> np.ndarray:
    """Load one non-negative weight per point pair.

    Parameters
    ----------
    path : str or os.PathLike
        Text with one number per line (``#`` comments and a first header line allowed) or an
        ``.npy`` of shape ``(n,)`` (or ``(n, 1)``).
    n : int
        The number of pairs; the file must hold exactly ``n`` weights.

    Returns
    -------
    (n,) float64

    Raises
    ------
    FileError
        Wrong count ("expected 1000 weights (one per pair), found 998"), a line with other than
        one value, a negative or non-finite weight, all weights zero, empty file.
    InputError
        ``n`` is not a non-negative integer.
    """
    n = _check_count("n", n)
    p = _check_readable(path)
    values, where = _table_from(p, 1, 1, "one weight per line (an (n,) array for .npy)")
    if len(values) != n:
        raise FileError(p, f"expected {n} weights (one per pair), found {len(values)}")
    return _check_weights(p, values[:, 0], where)
