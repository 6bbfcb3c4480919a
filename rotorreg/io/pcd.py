"""PCD (v.5 and v0.7): the header parsed here, ``ascii`` rows with numpy, ``binary`` and
``binary_compressed`` through ``pypcd4``."""

from __future__ import annotations

import struct
from io import BytesIO
from pathlib import Path

import numpy as np

from ..errors import FileError
from ..files import one_line as _one_line
from ..files import read_bytes as _read_bytes
from ._common import NORMAL_NAMES, _format_floats, _parse_rows, _preview, _require, _splice_rows, _xyz_columns

#: The numeric types a PCD field may have (PCL's ``TYPE`` letter to its ``SIZE`` in bytes).
_PCD_TYPES = {"F": (4, 8), "I": (1, 2, 4, 8), "U": (1, 2, 4, 8)}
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
    for name, kind, size, count in zip(fields, out["type"], out["size"], out["count"]):
        if size not in _PCD_TYPES.get(kind, ()) or count < 1:
            raise FileError(
                p,
                f"bad PCD header: field {name!r} has TYPE {_preview(kind)} SIZE {size} COUNT {count}; expected TYPE F "
                f"with SIZE 4 or 8, or I/U with SIZE 1, 2, 4 or 8, and a COUNT of at least 1",
            )
    if min(out["width"], out["height"], out["points"]) < 0:
        raise FileError(p, f"bad PCD header: negative WIDTH {out['width']}, HEIGHT {out['height']} or POINTS "
                           f"{out['points']}")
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
    if h["data"] == "binary" and available != n * itemsize:
        what = "truncated PCD" if available < n * itemsize else "trailing bytes after the PCD data"
        raise FileError(
            p,
            f"{what}: {n} points of {itemsize} bytes need {n * itemsize} bytes of data from byte {offset}, "
            f"found {available}",
        )
    if h["data"] == "binary_compressed":
        if available < 8:
            raise FileError(p, "truncated PCD: the compressed data block is missing")
        compressed, uncompressed = struct.unpack("<II", raw[offset : offset + 8])
        # PCL pads a binary_compressed file with zero bytes (it sizes the file before compressing): allowed
        if available - 8 < compressed or raw[offset + 8 + compressed :].strip(b"\x00"):
            what = "truncated PCD" if available - 8 < compressed else "non-zero trailing bytes after the PCD data"
            raise FileError(
                p, f"{what}: expected {compressed} compressed bytes from byte {offset + 8}, found {available - 8}"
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
    cloud = pypcd4.PointCloud.from_fileobj(BytesIO(canonical + raw[offset:]))
    data = cloud.pc_data
    if len(data) != n:
        raise FileError(p, f"truncated PCD: expected {n} points, decoded {len(data)}")
    return _xyz_columns(p, {c: data[c] for c in "xyz"}, "PCD"), None


def _save_pcd(tmp: Path, points, faces, binary):
    """x y z as float64 in ``DATA ascii`` (``%.17g``): Open3D reads binary float64 PCD as zeros, so binary
    float64 is never written."""
    n = len(points)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\n"
        f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
        "DATA ascii\n"
    )
    with open(tmp, "wb") as fh:
        fh.write(header.encode("ascii"))
        np.savetxt(fh, points, fmt="%.17g")


# --- writing the source moved ---------------------------------------------------------------------


def _record_dtype(h) -> np.dtype:
    """The little-endian record of one point (duplicate field names such as PCL's ``_`` padding renamed)."""
    fields, seen = [], set()
    for i, (name, size, kind, count) in enumerate(zip(h["fields"], h["size"], h["type"], h["count"])):
        key = name if name not in seen else f"{name}__{i}"
        seen.add(key)
        base = np.dtype(f"<{kind.lower()}{size}")
        fields.append((key, base) if count == 1 else (key, base, (count,)))
    return np.dtype(fields)


def _move_pcd(src: Path, tmp: Path, m) -> None:
    """Rewrite a PCD moved: the header kept line for line (WIDTH/HEIGHT, VIEWPOINT, comments), x y z moved,
    ``normal_x/y/z`` rotated, every other field (rgb, intensity, curvature, padding) kept, NaN points NaN.

    ``binary`` and ``binary_compressed`` stay so, except that binary float64 coordinates are written as
    ``DATA ascii``, which Open3D reads (it reads binary float64 PCD as zeros).
    """
    raw = _read_bytes(src)
    h, offset, _ = _pcd_header(src, raw)
    n = h["points"]
    fields = h["fields"]
    normals = next((c for c in NORMAL_NAMES if all(f in fields for f in c)), None)
    moved_names = list("xyz") + list(normals or ())
    header_lines = raw[:offset].splitlines(keepends=True)
    coord_size = {c: h["size"][fields.index(c)] for c in "xyz"}
    want = {c: (m.float_type(f"f{coord_size[c]}") if h["type"][fields.index(c)] == "F"
                else m.float_type("i8")).itemsize for c in "xyz"}
    if any(want[c] != coord_size[c] for c in "xyz"):
        h = dict(h, size=[want.get(f, sz) if f in "xyz" else sz for f, sz in zip(fields, h["size"])],
                 type=["F" if f in "xyz" else t for f, t in zip(fields, h["type"])])
        header_lines = _replace_header(header_lines, SIZE=" ".join(map(str, h["size"])), TYPE=" ".join(h["type"]))
    if h["data"] == "ascii":
        lines = raw[offset:].splitlines(keepends=True)
        rows = [i for i, line in enumerate(lines) if line.strip()]
        starts = np.cumsum(h["count"]) - h["count"]
        cols = [int(starts[fields.index(c)]) for c in moved_names]
        vals = np.array([[line.split()[c] for c in cols] for line in (lines[i] for i in rows)], dtype=np.float64)
        new = _moved_columns(m, vals.reshape(len(rows), len(cols)), normals)
        text = [_format_floats(new[:, j], np.dtype(f"f{h['size'][fields.index(c)]}"))
                for j, c in enumerate(moved_names)]
        _splice_rows(lines, rows, cols, text)
        with open(tmp, "wb") as fh:
            fh.write(b"".join(header_lines))
            fh.write(b"".join(lines))
        return
    src_h, _, _ = _pcd_header(src, raw)
    in_dtype, out_dtype = _record_dtype(src_h), _record_dtype(h)
    if h["data"] == "binary":
        data = np.frombuffer(raw, dtype=in_dtype, count=n, offset=offset)
    else:
        lzf = _require("lzf", "python-lzf", "reading binary_compressed PCD files")
        compressed, size = struct.unpack("<II", raw[offset : offset + 8])
        buffer = lzf.decompress(raw[offset + 8 : offset + 8 + compressed], size)
        data, pos = np.empty(n, dtype=in_dtype), 0
        for name in in_dtype.names:
            nbytes = in_dtype[name].itemsize * n
            data[name] = np.frombuffer(buffer, dtype=in_dtype[name].base, count=nbytes // in_dtype[name].base.itemsize,
                                       offset=pos).reshape(data[name].shape)
            pos += nbytes
    out = data.astype(out_dtype)
    new = _moved_columns(m, np.stack([data[c] for c in moved_names], axis=1), normals)
    for j, c in enumerate(moved_names):
        out[c] = new[:, j]
    if h["data"] == "binary" and any(out_dtype[c] == np.float64 for c in "xyz"):
        header_lines = _replace_header(header_lines, DATA="ascii")
        with open(tmp, "wb") as fh:
            fh.write(b"".join(header_lines))
            columns = [out[name].reshape(n, -1) for name in out_dtype.names]
            formats = []
            for name in out_dtype.names:
                kind = out_dtype[name].base
                width = out[name].reshape(n, -1).shape[1]
                formats += [("%.17g" if kind == np.float64 else "%.9g") if kind.kind == "f" else "%d"] * width
            np.savetxt(fh, np.concatenate([c.astype(np.float64) for c in columns], axis=1), fmt=formats)
        return
    with open(tmp, "wb") as fh:
        fh.write(b"".join(header_lines))
        if h["data"] == "binary":
            fh.write(out.tobytes())
        else:
            lzf = _require("lzf", "python-lzf", "writing binary_compressed PCD files")
            plain = b"".join(np.ascontiguousarray(out[name]).tobytes() for name in out_dtype.names)
            packed = lzf.compress(plain)
            if packed is None:  # incompressible: store it uncompressed
                fh.seek(0)
                fh.truncate()
                fh.write(b"".join(_replace_header(header_lines, DATA="binary")))
                fh.write(out.tobytes())
                return
            fh.write(struct.pack("<II", len(packed), len(plain)))
            fh.write(packed)


def _moved_columns(m, values, normals) -> np.ndarray:
    out = m.points(values[:, :3])
    return np.concatenate([out, m.directions(values[:, 3:6])], axis=1) if normals else out


def _replace_header(lines: list[bytes], **new) -> list[bytes]:
    """PCD header lines with the lines of the keys in ``new`` replaced (same line endings)."""
    out = []
    for line in lines:
        parts = line.split()
        key = parts[0].decode("ascii", errors="replace").upper() if parts else ""
        if key in new:
            ending = line[len(line.rstrip(b"\r\n")):]
            line = f"{key} {new[key]}".encode("ascii") + ending
        out.append(line)
    return out


LOADERS = {".pcd": _load_pcd}
SAVERS = {".pcd": _save_pcd}
MOVERS = {"pcd": _move_pcd}
