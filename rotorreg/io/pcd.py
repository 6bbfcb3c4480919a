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
from ._common import _parse_rows, _preview, _require, _xyz_columns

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
    cloud = pypcd4.PointCloud.from_fileobj(BytesIO(canonical + raw[offset:]))
    data = cloud.pc_data
    if len(data) != n:
        raise FileError(p, f"truncated PCD: expected {n} points, decoded {len(data)}")
    return _xyz_columns(p, {c: data[c] for c in "xyz"}, "PCD"), None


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


LOADERS = {".pcd": _load_pcd}
SAVERS = {".pcd": _save_pcd}
