"""E57 (ASTM E2807) through pye57 (libE57Format).

An E57 file holds several scans (``/data3D``), each with its points in its own frame and a pose
(rotation quaternion and translation) that places it in the file's world frame. rotorreg reads one
scan: ``scan=N`` (0-based) picks it; without it the file must hold exactly one. ``frame="world"``
(the default) gives the points with the scan's pose applied, ``frame="scan"`` in the scan's own
frame. Points are in file order; a point whose ``cartesianInvalidState`` (or
``sphericalInvalidState``) is not 0 has no valid coordinates and is read as NaN, never dropped, so
indices keep corresponding (``--drop-invalid`` drops such pairs). Spherical scans are converted to
Cartesian coordinates.

:func:`write_moved` writes a copy of the whole file — every scan, every point field bit for bit,
images, extensions, metadata — in which only the moved scan's pose changes: the points themselves are
not rewritten. With ``frame="world"`` the new pose is ``T·pose`` (the scan's world points move by
``T``); with ``frame="scan"`` it is ``pose·T`` (the scan moves by ``T`` within its own frame: its world
points become ``pose(T(p))``, its stored own-frame coordinates stay as they are). A pose is rigid,
so a similarity transform (``--scale``) is refused for E57 outputs.

The file's CRS is its ``coordinateMetadata`` string (E57 coordinates are in metres); a scan read in
its own frame declares none.
"""

from __future__ import annotations

import os
import re
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import FileError, UsageError
from ..files import one_line
from ._common import _require


def _one_line(exc) -> str:
    """One line of a libE57 exception, without the debug text it appends after ``****``."""
    return one_line(exc).split(" **** ")[0]

__all__ = ["load_e57", "write_moved", "read_crs", "LOADERS", "SAVERS"]

FRAMES = ("world", "scan")
_COPY_CHUNK = 1 << 18


def _pye57():
    return _require("pye57", "pye57", "reading E57 (rotorreg[survey])")


@contextmanager
def _quiet():
    """Silence file descriptor 2 while libE57 runs: it prints its exceptions' debug text on stderr
    before they reach Python (where they become one-line FileErrors)."""
    import sys

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def _open(p: Path):
    pye57 = _pye57()
    try:
        with _quiet():
            return pye57.E57(str(p))
    except Exception as exc:
        raise FileError(p, f"not a readable E57 file: {_one_line(exc)}") from exc


def _scan_list(e57) -> str:
    items = []
    for i in range(e57.scan_count):
        h = e57.get_header(i)
        name = h["name"].value() if h.node.isDefined("name") else "unnamed"
        items.append(f"{i}: {name!r}, {h.point_count} points")
    return "; ".join(items)


def _pick(p: Path, e57, scan):
    count = e57.scan_count
    if count == 0:
        raise FileError(p, "holds no scans (its data3D list is empty)")
    if scan is None:
        if count > 1:
            raise UsageError(f"{p}: holds {count} scans ({_scan_list(e57)}); pick one with --scan N")
        return 0
    if not 0 <= scan < count:
        raise UsageError(f"--scan {scan}: {p} holds {count} scan(s) ({_scan_list(e57)})")
    return scan


def _check_frame(frame):
    if frame not in FRAMES:
        raise UsageError(f"E57 frame must be one of {', '.join(FRAMES)}, got {frame!r}")


def _record_bits(node, libe57, get_node) -> int:
    """Bits a record of a compressed vector's prototype takes at least (its bitpack codec, ASTM E2807 §9.6):
    32/64 per float, ``ceil(log2(max - min + 1))`` per integer or scaled integer; strings count 0."""
    if isinstance(node, libe57.FloatNode):
        return 64 if node.precision() == libe57.FloatPrecision.E57_DOUBLE else 32
    if isinstance(node, (libe57.IntegerNode, libe57.ScaledIntegerNode)):
        span = int(node.maximum()) - int(node.minimum())
        return max(span, 0).bit_length()
    if isinstance(node, (libe57.StructureNode, libe57.VectorNode)):
        return sum(_record_bits(get_node(node, i), libe57, get_node) for i in range(node.childCount()))
    return 0


def _check_scan_size(p: Path, header, index: int, n: int) -> None:
    """Refuse a scan whose declared point count cannot be in the file, before buffers of that size are made:
    libE57 trusts ``recordCount``, and the read allocates for it (a count of 10¹² in a 3 KiB file)."""
    from pye57 import libe57
    from pye57.utils import get_node

    try:
        proto = libe57.StructureNode(header.points.prototype())
        bits = _record_bits(proto, libe57, get_node)
    except Exception as exc:
        raise FileError(p, f"scan {index}: unreadable point prototype: {_one_line(exc)}") from exc
    size = p.stat().st_size
    if bits and n * bits > 8 * size:
        raise FileError(p, f"scan {index} declares {n} points of {bits} bits each ({n * bits // 8} bytes); the file "
                           f"holds {size} bytes")
    if not bits and n > 64 * size:
        raise FileError(p, f"scan {index} declares {n} points of constant fields in a file of {size} bytes")


def _scan_fields(p: Path, header, index: int):
    """``(count, coordinate fields to read, invalid-state field)`` of a scan, its declared size checked."""
    fields = set(header.point_fields)
    n = int(header.point_count)
    if n == 0:
        raise FileError(p, f"scan {index} holds no points")
    _check_scan_size(p, header, index, n)
    if {"cartesianX", "cartesianY", "cartesianZ"} <= fields:
        names, state = ["cartesianX", "cartesianY", "cartesianZ"], "cartesianInvalidState"
    elif {"sphericalRange", "sphericalAzimuth", "sphericalElevation"} <= fields:
        names, state = ["sphericalRange", "sphericalAzimuth", "sphericalElevation"], "sphericalInvalidState"
    else:
        raise FileError(p, f"scan {index} has neither cartesianX/Y/Z nor sphericalRange/Azimuth/Elevation "
                           f"fields; found: {', '.join(sorted(fields))}")
    if state in fields:
        names.append(state)
    return n, names, state


def _pose(header, p="E57 file"):
    """``(R (3, 3), t (3,))`` of a scan's pose (identity where the file gives none); ``p`` names the file."""
    from ..transform import rotation_entries

    if not header.has_pose():
        return np.eye(3), np.zeros(3)
    node = header.node["pose"]
    q = np.array([1.0, 0.0, 0.0, 0.0])
    t = np.zeros(3)
    if node.isDefined("rotation"):
        rot = node["rotation"]
        q = np.array([rot[c].value() for c in "wxyz"], dtype=np.float64)
        big = float(np.max(np.abs(q))) if np.isfinite(q).all() else 0.0
        if not 0 < big < np.inf:
            raise FileError(p, f"the pose's rotation quaternion {q.tolist()} is not a finite, non-zero quaternion")
        q /= big * np.linalg.norm(q / big)      # scaled first: no overflow for entries near 1e308
    if node.isDefined("translation"):
        tr = node["translation"]
        t = np.array([tr[c].value() for c in "xyz"], dtype=np.float64)
        if not np.isfinite(t).all():
            raise FileError(p, f"the pose's translation {t.tolist()} is not finite")
    return np.array(rotation_entries(*q)).reshape(3, 3), t


def load_e57(p: Path, *, scan=None, frame="world"):
    """The points of one scan, ``(n, 3)`` float64 in file order (invalid points as NaN), no faces."""
    _check_frame(frame)
    e57 = _open(p)
    try:
        index = _pick(p, e57, scan)
        header = e57.get_header(index)
        n, names, state = _scan_fields(p, header, index)
        try:
            with _quiet():
                data, buffers = e57.make_buffers(names, n)
                got = header.points.reader(buffers)
                try:
                    read = got.read()
                finally:
                    got.close()
        except Exception as exc:
            raise FileError(p, f"cannot read the points of scan {index}: {_one_line(exc)}") from exc
        if read != n:
            raise FileError(p, f"scan {index} declares {n} points, its data holds {read}")
        pts = np.stack([np.asarray(data[c], dtype=np.float64) for c in names[:3]], axis=1)
        if names[0] == "sphericalRange":
            r, az, el = pts.T
            pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1)
        if state in data:
            pts[np.asarray(data[state]) != 0] = np.nan
        if frame == "world":
            R, t = _pose(header, p)
            pts = pts @ R.T + t
        return pts, None
    finally:
        e57.close()


class E57Chunks:
    """The points of one scan of an E57 file read in chunks (``rotorreg.stream``): libE57's compressed-vector
    reader filling buffers of ``size`` points at a time, the same coordinates as :func:`load_e57` (spherical
    converted, invalid points NaN, the scan's pose applied with ``frame="world"``). Each pass decodes the scan
    again."""

    compressed = False

    def __init__(self, path, *, scan=None, frame="world"):
        _check_frame(frame)
        self.path = p = Path(path)
        self.frame = frame
        self._e57 = _open(p)
        try:
            self.index = index = _pick(p, self._e57, scan)
            header = self._header = self._e57.get_header(index)
            self.count, self._names, self._state = _scan_fields(p, header, index)
            self._pose = _pose(header) if frame == "world" else None
        except BaseException:
            self._e57.close()
            raise

    def raw_chunks(self, size: int = 1 << 18):
        """Yield ``((k, 3) float64, None)`` in file order."""
        p, names, state, index = self.path, self._names, self._state, self.index
        k_max = min(size, self.count)
        try:
            with _quiet():
                data, buffers = self._e57.make_buffers(names, k_max)
                reader = self._header.points.reader(buffers)
        except Exception as exc:
            raise FileError(p, f"cannot read the points of scan {index}: {_one_line(exc)}") from exc
        done = 0
        try:
            while done < self.count:
                try:
                    with _quiet():
                        k = reader.read()
                except Exception as exc:
                    raise FileError(p, f"cannot read the points of scan {index}: {_one_line(exc)}") from exc
                if k == 0:
                    raise FileError(p, f"scan {index} declares {self.count} points, its data holds {done}")
                pts = np.stack([np.asarray(data[c][:k], dtype=np.float64) for c in names[:3]], axis=1)
                if names[0] == "sphericalRange":
                    r, az, el = pts.T
                    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1)
                if state in data:
                    pts[np.asarray(data[state][:k]) != 0] = np.nan
                if self._pose is not None:
                    R, t = self._pose
                    pts = pts @ R.T + t
                done += k
                yield pts, None
        finally:
            reader.close()

    def chunks(self, size: int = 1 << 18):
        for rows, _ in self.raw_chunks(size):
            yield rows

    def close(self):
        self._e57.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_crs(p: Path, *, frame="world", scan=None) -> dict | None:
    """The file's ``coordinateMetadata`` as a CRS (``None`` when empty, or for a scan's own frame)."""
    if frame == "scan":
        return None
    e57 = _open(p)
    try:
        root = e57.root
        text = root["coordinateMetadata"].value().strip() if root.isDefined("coordinateMetadata") else ""
    finally:
        e57.close()
    if not text:
        return None
    from .las import _wkt_top

    epsg = None
    m = re.fullmatch(r"\s*EPSG\s*:\s*(\d+)\s*", text, flags=re.I)
    if m:
        epsg = int(m.group(1))
    _, name, wkt_epsg, unit = _wkt_top(text)
    is_wkt = name is not None
    return {"epsg": epsg or wkt_epsg, "name": name, "units": unit or "metre", "wkt": text if is_wkt else None,
            "source": "coordinateMetadata", "text": text}


# ------------------------------------------------------------------------------------------------
# writing: the whole file copied, one pose changed


def _buffer_dtype(node, libe57):
    if isinstance(node, libe57.FloatNode):
        return np.float64 if node.precision() == libe57.FloatPrecision.E57_DOUBLE else np.float32
    if isinstance(node, (libe57.IntegerNode, libe57.ScaledIntegerNode)):
        return np.int64
    raise FileError(node.pathName(), f"point field of node type {type(node).__name__} cannot be copied")


def _copy_points(pair, src_imf, dst_imf, libe57, get_node):
    """Copy the records of a compressed vector (raw values: no conversion, no scaling)."""
    proto = libe57.StructureNode(pair["in"].prototype())
    names, arrays, ins, outs = [], [], libe57.VectorSourceDestBuffer(), libe57.VectorSourceDestBuffer()
    for i in range(proto.childCount()):
        node = get_node(proto, i)
        name = node.elementName()
        arr = np.empty(_COPY_CHUNK, dtype=_buffer_dtype(node, libe57))
        names.append(name)
        arrays.append(arr)
        ins.append(libe57.SourceDestBuffer(src_imf, name, arr, _COPY_CHUNK, False, False))
        outs.append(libe57.SourceDestBuffer(dst_imf, name, arr, _COPY_CHUNK, False, False))
    reader = pair["in"].reader(ins)
    writer = pair["out"].writer(outs)
    try:
        while True:
            k = reader.read()
            if k == 0:
                break
            writer.write(k)
    finally:
        reader.close()
        writer.close()


def _copy_blob(pair):
    size = pair["in"].byteCount()
    buf = np.empty(min(size, 1 << 22), dtype=np.uint8)
    done = 0
    while done < size:
        k = min(len(buf), size - done)
        pair["in"].read(buf, done, k)
        pair["out"].write(buf, done, k)
        done += k


def write_moved(source_path, out_path, transform, *, scan=None, frame="world") -> dict:
    """Write a copy of the E57 ``source_path`` in which scan ``scan`` is moved by ``transform``.

    Parameters
    ----------
    source_path, out_path : path-like
    transform : rotorreg.Transform
        Rigid (``scale == 1``).
    scan : int, optional
        The scan that was aligned (default: the only one).
    frame : {"world", "scan"}
        How it was read: the new pose is ``T·pose`` (world) or ``pose·T`` (scan).

    Returns
    -------
    dict
        ``{"scan", "points", "pose": {"rotation_wxyz", "translation"}}``.
    """
    from pye57 import libe57
    from pye57.utils import copy_node, get_node

    from ..transform import Transform

    _check_frame(frame)
    src_p, out_p = Path(os.fspath(source_path)), Path(os.fspath(out_path))
    if abs(float(transform.scale) - 1.0) > 1e-12:
        raise FileError(out_p, f"an E57 scan pose is rigid: cannot store the scale {float(transform.scale):.12g} "
                               "(align without --scale, or write another format)")
    e57 = _open(src_p)
    try:
        index = _pick(src_p, e57, scan)
        points = int(e57.get_header(index).point_count)
        R0, t0 = _pose(e57.get_header(index), src_p)
        pose = Transform(R0, t0)
        new = transform.compose(pose) if frame == "world" else pose.compose(transform)
        src_imf = e57.image_file
        try:
            os.unlink(out_p)        # libE57 creates its file itself
        except FileNotFoundError:
            pass
        try:
            with _quiet():
                dst = libe57.ImageFile(str(out_p), "w")
        except Exception as exc:
            raise FileError(out_p, f"cannot write: {_one_line(exc)}") from exc
        try:
            for i in range(src_imf.extensionsCount()):
                dst.extensionsAdd(src_imf.extensionsPrefix(i), src_imf.extensionsUri(i))
            root_in, root_out = src_imf.root(), dst.root()
            vectors, blobs = [], []
            for i in range(root_in.childCount()):
                child = get_node(root_in, i)
                name = child.elementName()
                if name == "data3D":
                    out = libe57.VectorNode(dst, allowHeteroChildren=child.allowHeteroChildren())
                    for k in range(child.childCount()):
                        node = get_node(child, k)
                        if k == index:
                            copied, v, b = _moved_scan(node, dst, new, libe57, copy_node, get_node)
                        else:
                            copied, v, b = copy_node(node, dst)
                        out.append(copied)
                        vectors += v
                        blobs += b
                else:
                    out, v, b = copy_node(child, dst)
                    vectors += v
                    blobs += b
                root_out.set(name, out)
            with _quiet():
                for pair in vectors:
                    _copy_points(pair, src_imf, dst, libe57, get_node)
                for pair in blobs:
                    _copy_blob(pair)
                dst.close()
        except BaseException:
            dst.cancel()
            raise
    except FileError:
        raise
    except Exception as exc:
        raise FileError(src_p, f"cannot copy the E57 file: {_one_line(exc)}") from exc
    finally:
        e57.close()
    return {"scan": index, "points": points,
            "pose": {"rotation_wxyz": new.quaternion.tolist(), "translation": new.translation.tolist()}}


def _moved_scan(node, dst, pose, libe57, copy_node, get_node):
    """A copy of a scan node with ``pose`` as its pose (every other child copied as it is)."""
    out = libe57.StructureNode(dst)
    vectors, blobs = [], []
    for i in range(node.childCount()):
        child = get_node(node, i)
        if child.elementName() == "pose":
            continue
        copied, v, b = copy_node(child, dst)
        out.set(child.elementName(), copied)
        vectors += v
        blobs += b
    q, t = pose.quaternion, pose.translation
    pose_node = libe57.StructureNode(dst)
    rot = libe57.StructureNode(dst)
    for c, v in zip("wxyz", q):
        rot.set(c, libe57.FloatNode(dst, float(v)))
    tr = libe57.StructureNode(dst)
    for c, v in zip("xyz", t):
        tr.set(c, libe57.FloatNode(dst, float(v)))
    pose_node.set("rotation", rot)
    pose_node.set("translation", tr)
    out.set("pose", pose_node)
    return out, vectors, blobs


def save_e57(tmp: Path, points: np.ndarray, faces, binary: bool) -> None:
    """Write points as a one-scan E57 (``cartesianX/Y/Z`` as double-precision floats, identity pose).

    A point with NaN or Inf coordinates is kept, as ``cartesianInvalidState`` 2 (no coordinates) with
    zeros stored: it reads back as NaN.
    """
    from pye57 import libe57

    pts = np.array(points, dtype=np.float64)
    invalid = ~np.isfinite(pts).all(axis=1)
    pts[invalid] = 0.0
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass
    e57 = _pye57().E57(str(tmp), mode="w")
    imf = e57.image_file
    try:
        scan = libe57.StructureNode(imf)
        import uuid

        scan.set("guid", libe57.StringNode(imf, "{%s}" % uuid.uuid4()))
        scan.set("name", libe57.StringNode(imf, "rotorreg"))
        proto = libe57.StructureNode(imf)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        for j, c in enumerate("XYZ"):
            proto.set(f"cartesian{c}", libe57.FloatNode(imf, float(lo[j]), libe57.FloatPrecision.E57_DOUBLE,
                                                         float(lo[j]), float(hi[j])))
        proto.set("cartesianInvalidState", libe57.IntegerNode(imf, 0, 0, 2))
        cv = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
        scan.set("points", cv)
        e57.data3d.append(scan)
        cols = [np.ascontiguousarray(pts[:, j]) for j in range(3)]
        state = np.where(invalid, 2, 0).astype(np.int8)
        bufs = libe57.VectorSourceDestBuffer()
        for j, c in enumerate("XYZ"):
            bufs.append(libe57.SourceDestBuffer(imf, f"cartesian{c}", cols[j], len(pts), True, True))
        bufs.append(libe57.SourceDestBuffer(imf, "cartesianInvalidState", state, len(pts), True, True))
        writer = cv.writer(bufs)
        writer.write(len(pts))
        writer.close()
    finally:
        e57.close()


LOADERS = {".e57": load_e57}
SAVERS = {".e57": save_e57}
#: Suffix → a chunked reader (``rotorreg.stream``; options ``scan`` and ``frame``).
CHUNKED = {".e57": E57Chunks}
