"""PLY: read with ``plyfile`` (ASCII and binary), with a lenient re-read of MeshLab-style ASCII face rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileError
from ..files import one_line as _one_line
from ..files import read_bytes as _read_bytes
from ..files import read_records as _read_records
from ._common import (
    NORMAL_NAMES,
    _check_number_text,
    _fan,
    _format_floats,
    _index,
    _preview,
    _require,
    _splice_rows,
    _xyz_columns,
)

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FACE_LISTS = ("vertex_indices", "vertex_index")


def _is_packed_xyz_double(dtype: np.dtype) -> bool:
    """True for a record of exactly native float64 x, y, z at offsets 0, 8, 16 (a view is (n, 3))."""
    if dtype.names != ("x", "y", "z") or dtype.itemsize != 24:
        return False
    return all(dtype.fields[c][0] == np.dtype("=f8") and dtype.fields[c][1] == 8 * i for i, c in enumerate("xyz"))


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
                elements[-1][2].append((t[4], True, _PLY_TYPES.get(t[3], "f8"), _PLY_TYPES.get(t[2], "u1")))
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
            if any(is_list for _, is_list, *_ in props):
                raise FileError(p, "PLY vertex element has list properties: cannot read it")
            names = [n for n, *_ in props]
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
                    k = _index(t[0])
                    idx = [_index(v) for v in t[1 : 1 + k]]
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
    extra = [i for i, line in enumerate(lines[pos:]) if line.strip()]
    if extra:
        declared = sum(count for _, count, _ in elements)
        raise FileError(p, f"line {header_lines + pos + extra[0] + 1}: data after the {declared} rows the header "
                           f"declares ({len(extra)} more non-blank line(s))")
    _check_number_text(p, raw[body_start:].decode("ascii", errors="replace"), header_lines + 1)
    return points, faces


def _load_ply(p: Path):
    plyfile = _require("plyfile", "plyfile", "reading PLY files")
    with open(p, "rb") as fh:
        head = fh.read(4)
    if not head.startswith(b"ply") or head[3:4] not in (b"\n", b"\r"):
        raise FileError(p, f"not a PLY file: expected the magic line 'ply', found {_preview(head)}")
    triangles = {"face": {name: 3 for name in _FACE_LISTS}}
    try:
        # an ASCII value beyond its type's range (1e39 for a float) becomes inf, which the callers report
        # as a non-finite point; numpy's cast warning is not the user's to read
        with np.errstate(over="ignore", invalid="ignore"):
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

    _check_ply_size(p, data)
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


def _check_ply_size(p: Path, data) -> None:
    """The body must hold what the header declares, no more: trailing rows or bytes are an error."""
    raw_size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(1 << 16)
    header = _ply_header(head)
    if header is None:
        return
    fmt, elements, body = header
    if fmt == "ascii":
        text = _read_ascii_body(p, body)
        rows = sum(1 for line in text.splitlines() if line.strip())
        declared = sum(count for _, count, _ in elements)
        if rows != declared:
            counts = ", ".join(f"{count} {name}" for name, count, _ in elements)
            raise FileError(p, f"the header declares {declared} rows ({counts}), the body holds {rows} non-blank lines")
        _check_number_text(p, text, head[:body].count(b"\n") + 1)
        return
    expected = 0
    for name, count, props in elements:
        fixed = _fixed_list_length(data, name)
        for prop in props:
            if not prop[1]:
                expected += count * np.dtype(prop[2]).itemsize
            elif fixed is not None:
                expected += count * (np.dtype(prop[3]).itemsize + fixed * np.dtype(prop[2]).itemsize)
            else:   # variable-length lists, read by plyfile as object arrays: their lengths give the bytes
                column = data[name].data[prop[0]]
                total = int(sum(len(v) for v in column))
                expected += count * np.dtype(prop[3]).itemsize + total * np.dtype(prop[2]).itemsize
    if raw_size != body + expected:
        what = "trailing bytes after" if raw_size > body + expected else "fewer bytes than"
        raise FileError(p, f"{what} the declared elements: the header declares {expected} bytes of data at byte "
                           f"{body}, the file holds {raw_size - body}")


def _fixed_list_length(data, name) -> int | None:
    """The list length of an element plyfile memory-mapped with a known list length, else None."""
    el = data[name]
    if el.data.dtype.names is None:
        return None
    for field in el.data.dtype.names:
        sub = el.data.dtype.fields[field][0]
        if sub.subdtype is not None:
            return int(np.prod(sub.subdtype[1]))
    return None


def _read_ascii_body(p: Path, body: int) -> str:
    return _read_bytes(p)[body:].decode("ascii", errors="replace")


# --- reading in chunks (streamed alignment) --------------------------------------------------------


class PlyChunks:
    """The vertices of a binary PLY read in chunks of records (``rotorreg.stream``), without plyfile.

    Streamable: a binary PLY (either byte order) whose vertex element has no list property and is preceded
    only by elements of fixed-size records. The file must hold at least the declared vertex records
    (what follows them, faces say, is not read).
    """

    def __init__(self, path):
        self.path = Path(path)
        why = self._layout()
        if why:
            raise FileError(self.path, why)
        self._check()

    @classmethod
    def why_not(cls, path) -> str | None:
        """Why ``path`` is a PLY that cannot be streamed (ASCII, lists in or before the vertices), or ``None``
        (also for a file that cannot be opened or is corrupt: reading it says why)."""
        reader = cls.__new__(cls)
        reader.path = Path(path)
        try:
            return reader._layout()
        except (OSError, FileError):
            return None

    def _layout(self) -> str | None:
        """Parse the header: ``None`` when the layout can be streamed, else why not; FileError when corrupt."""
        p = self.path
        with open(p, "rb") as fh:
            head = fh.read(1 << 16)
        if not head.startswith(b"ply") or head[3:4] not in (b"\n", b"\r"):
            raise FileError(p, f"not a PLY file: expected the magic line 'ply', found {_preview(head[:8])}")
        header = _ply_header(head)
        if header is None:
            raise FileError(p, "bad PLY header: no end_header in its first 64 KiB")
        fmt, elements, body = header
        if fmt not in ("binary_little_endian", "binary_big_endian"):
            return f"is {fmt} PLY: only binary PLY can be read in chunks"
        order = ">" if fmt == "binary_big_endian" else "<"
        offset = body
        for name, count, props in elements:
            if any(prop[1] for prop in props):
                if name == "vertex":
                    return "PLY vertex element has list properties: cannot read it in chunks"
                return f"PLY element '{name}' before the vertices has list properties: cannot read it in chunks"
            dtype = np.dtype([(prop[0], order + prop[2]) for prop in props])
            if name == "vertex":
                break
            offset += count * dtype.itemsize
        else:
            raise FileError(p, "PLY header declares no 'vertex' element")
        self.count, self.dtype, self._offset = int(count), dtype, offset
        return None

    def _check(self) -> None:
        p, d, count = self.path, self.dtype, self.count
        missing = [c for c in "xyz" if c not in (d.names or ())]
        if missing:
            raise FileError(p, f"PLY vertex element has no {'/'.join(missing)} field; found: {', '.join(d.names)}")
        if count <= 0:
            raise FileError(p, "no points: the PLY vertex element has 0 rows, expected at least 1")
        size = p.stat().st_size
        if size < self._offset + count * d.itemsize:
            raise FileError(p, f"truncated PLY: the header declares {count} vertex records of {d.itemsize} bytes at "
                               f"byte {self._offset}, the file holds {max(size - self._offset, 0) // d.itemsize}")

    def raw_chunks(self, size: int = 1 << 18):
        """Yield ``((k, 3) rows, None)``: a view of x, y, z in the records where they are adjacent fields of one
        native float type, else a float64 copy."""
        d = self.dtype
        f = [d.fields[c] for c in "xyz"]
        t = f[0][0]
        adjacent = (all(x[0] == t for x in f) and t.isnative and t.kind == "f"
                    and f[1][1] == f[0][1] + t.itemsize and f[2][1] == f[0][1] + 2 * t.itemsize)
        buf = np.empty(min(size, self.count), dtype=d)
        raw = buf.view(np.uint8)

        def truncated(read):
            return f"truncated PLY: the data ends after {read} of {self.count} vertex records"

        for k in _read_records(self.path, self._offset, self.count, d.itemsize, raw, truncated):
            if adjacent:
                rows = raw[:k * d.itemsize].reshape(k, d.itemsize)[:, f[0][1]:f[0][1] + 3 * t.itemsize].view(t)
            else:
                rows = np.stack([buf[:k][c].astype(np.float64) for c in "xyz"], axis=1)
            yield rows, None

    def chunks(self, size: int = 1 << 18):
        for rows, _ in self.raw_chunks(size):
            yield rows.astype(np.float64)

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --- writing the source moved ---------------------------------------------------------------------

_TYPE_NAMES = {"f4": "float", "f8": "double"}


def _move_ply(src: Path, tmp: Path, m) -> None:
    """Rewrite a PLY moved: header and every element kept byte for byte, the vertex x y z moved and normals
    rotated in place (binary: in the vertex block; ASCII: in the vertex rows' fields)."""
    raw = _read_bytes(src)
    fmt, elements, body = _ply_header(raw)
    names = [e[0] for e in elements]
    vi = names.index("vertex")
    vprops = elements[vi][2]
    if any(prop[1] for prop in vprops):
        raise FileError(src, "PLY vertex element has list properties: cannot write it moved")
    pnames = [prop[0] for prop in vprops]
    types = {prop[0]: prop[2] for prop in vprops}
    normals = next((n for n in NORMAL_NAMES if all(c in pnames for c in n)), None)
    coord_types = {c: m.float_type(types[c]) for c in "xyz"}
    header = raw[:body]
    if any(np.dtype(types[c]) != coord_types[c] for c in "xyz"):
        header = _retype_header(header, vi, {c: coord_types[c] for c in "xyz"})
    n = elements[vi][1]
    if fmt == "ascii":
        lines = raw[body:].splitlines(keepends=True)
        start = sum(count for _, count, _ in elements[:vi])
        row_lines = [i for i, line in enumerate(lines) if line.strip()][start : start + n]
        toks = [lines[i].split() for i in row_lines]
        xyz = np.array([[t[pnames.index(c)] for c in "xyz"] for t in toks], dtype=np.float64).reshape(n, 3)
        cols = [pnames.index(c) for c in "xyz"]
        moved = m.points(xyz)
        text = [_format_floats(moved[:, j], coord_types[c]) for j, c in enumerate("xyz")]
        if normals:
            nrm = np.array([[t[pnames.index(c)] for c in normals] for t in toks], dtype=np.float64).reshape(n, 3)
            rotated = m.directions(nrm)
            cols += [pnames.index(c) for c in normals]
            text += [_format_floats(rotated[:, j], types[c]) for j, c in enumerate(normals)]
        _splice_rows(lines, row_lines, cols, text)
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(b"".join(lines))
        return
    order = ">" if fmt == "binary_big_endian" else "<"
    offset = body
    for name, count, props in elements[:vi]:
        if any(prop[1] for prop in props):
            raise FileError(src, f"PLY element '{name}' before the vertices has lists: cannot write it moved")
        offset += count * sum(np.dtype(prop[2]).itemsize for prop in props)
    dtype = np.dtype([(prop[0], order + prop[2]) for prop in vprops])
    vertex = np.frombuffer(raw, dtype=dtype, count=n, offset=offset)
    out_dtype = np.dtype([(c, order + (coord_types[c].str[1:] if c in "xyz" else prop[2]))
                          for c, prop in zip(pnames, vprops)])
    moved = vertex.astype(out_dtype)
    xyz = np.stack([vertex[c] for c in "xyz"], axis=1)
    new = m.points(xyz)
    for j, c in enumerate("xyz"):
        moved[c] = new[:, j]
    if normals:
        rotated = m.directions(np.stack([vertex[c] for c in normals], axis=1))
        for j, c in enumerate(normals):
            moved[c] = rotated[:, j]
    with open(tmp, "wb") as fh:
        fh.write(header)
        fh.write(raw[body:offset])
        fh.write(moved.tobytes())
        fh.write(raw[offset + n * dtype.itemsize:])


def _retype_header(header: bytes, vertex_index: int, new_types: dict) -> bytes:
    """The PLY header with the vertex element's properties ``new_types`` (name -> float dtype) retyped."""
    lines = header.split(b"\n")
    element = -1
    for i, line in enumerate(lines):
        t = line.split()
        if t[:1] == [b"element"]:
            element += 1
        elif element == vertex_index and len(t) == 3 and t[0] == b"property":
            name = t[2].decode("ascii")
            if name in new_types:
                lines[i] = b"property " + _TYPE_NAMES[new_types[name].str[1:]].encode() + b" " + t[2]
    return b"\n".join(lines)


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


LOADERS = {".ply": _load_ply}
SAVERS = {".ply": _save_ply}
MOVERS = {"ply": _move_ply}
#: Suffix → a chunked reader (``rotorreg.stream``).
CHUNKED = {".ply": PlyChunks}
