"""LAS 1.0–1.4 and LAZ through laspy (LAZ with its lazrs backend, else laszip).

Coordinates are what the file defines: the stored 32-bit integers ``X, Y, Z`` times the header's
scales plus its offsets, in float64 (``X·scale + offset``, as laspy computes them), in file order.
Every reader here goes through :class:`LasChunks`, which reads the point records in chunks and checks
what laspy lets pass: a point count that disagrees with the header (an uncompressed file whose size
does not match, a LAZ stream that ends early), an undecodable chunk, an unknown point format.

:func:`write_moved` writes the source file moved by a transform: every point record is copied byte
for byte except ``X, Y, Z`` (re-quantised at the file's own scale); the header (version, point
format, scales, GUID, dates, system identifier...) is kept except its bounds, point counts and the
offsets when they must change; every VLR and EVLR (hence the CRS records) is kept; LAZ stays LAZ.
It streams, so a file larger than memory can be moved.

The CRS of a file (:func:`crs_info`) comes from its OGC WKT record (``LASF_Projection`` 2112) and its
GeoTIFF keys (``LASF_Projection`` 34735), parsed here without pyproj: the EPSG code (the WKT's
top-level ``AUTHORITY`` or the GeoTIFF ``ProjectedCSTypeGeoKey``/``GeographicTypeGeoKey``), the
linear unit and the WKT text.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np

from ..errors import FileError
from ..files import one_line as _one_line
from ..files import read_records as _read_records
from ._common import _require

__all__ = ["LasChunks", "LasRecords", "load_las", "save_las", "write_moved", "crs_info", "LOADERS", "SAVERS", "CHUNKED"]

#: Points per chunk when streaming (about 30–60 MB of records and coordinates).
CHUNK_POINTS = 1 << 20
_INT32 = (-(2**31), 2**31 - 1)


def _laspy():
    laspy = _require("laspy", "laspy", "reading LAS/LAZ (rotorreg[survey])")
    import logging

    # laspy logs a short read as an error on stderr; it is turned into a FileError here instead
    log = logging.getLogger("laspy")
    if not any(isinstance(h, logging.NullHandler) for h in log.handlers):
        log.addHandler(logging.NullHandler())
        log.propagate = False
    return laspy


def _check_laz_chunk_table(p: Path) -> int | None:
    """Refuse a LAZ file whose chunk table declares more chunks than the file could hold: lazrs would try to
    allocate a table of that size and abort the process (out of memory) instead of raising."""
    import struct

    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(375)
        if len(head) < 227 or head[:4] != b"LASF" or not head[104] & 0x80:    # not LAZ: nothing to check
            return None
        offset = struct.unpack_from("<I", head, 96)[0]
        fh.seek(offset)
        raw = fh.read(8)
        if len(raw) < 8:
            raise FileError(p, "truncated LAZ: no chunk table offset after the header")
        table = struct.unpack("<q", raw)[0]
        if table == -1:                         # written at the end of the file, by a streaming writer
            fh.seek(max(size - 8, 0))
            table = struct.unpack("<q", fh.read(8).rjust(8, b"\0"))[0]
        if not offset + 8 <= table <= size - 8:
            raise FileError(p, f"truncated or corrupt LAZ: the chunk table offset {table} lies outside the file "
                               f"({size} bytes)")
        fh.seek(table)
        version, chunks = struct.unpack("<II", fh.read(8))
    if chunks > size:
        raise FileError(p, f"corrupt LAZ: the chunk table declares {chunks} chunks in a file of {size} bytes")
    return chunks


#: Bytes of a point record of each point format (ASPRS LAS 1.4 R15, tables 7–17); extra bytes may follow.
_RECORD_SIZES = (20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67)
_HEADER_SIZES = {0: 227, 1: 227, 2: 227, 3: 235, 4: 375}
_LAZ_CHUNK_BUFFER = 1 << 26


def _check_record_room(p: Path, count: int, length: int, room: int) -> None:
    """The ``room`` bytes between the point data's offset and the EVLRs (or the end) hold exactly ``count``
    records of ``length`` bytes (less than one record left over)."""
    if room < count * length:
        raise FileError(p, f"truncated: the header declares {count} point records of {length} bytes, "
                           f"the file holds {max(room, 0) // length}")
    if room - count * length >= length:
        raise FileError(p, f"the header declares {count} point records but the file holds "
                           f"{room // length} (point count disagrees with the header)")


def _check_las_header(p: Path) -> None:
    """Refuse a LAS/LAZ file whose header contradicts the file before laspy reads it.

    laspy trusts the header: a VLR count of 2³¹ keeps it reading empty VLRs for minutes, a point count
    beyond the file makes the reader allocate for it, and lazrs aborts the process (out of memory) on a
    chunk size whose buffer (chunk size × record length) does not fit. Checked here, from the bytes: the
    version (1.0–1.4) and header size, the point format (0–10) and a record length of at least its size,
    finite non-zero scales, the offset to the point data within the file, every VLR between the header
    and the points, every EVLR within the file, the point count × record length within the file (LAS),
    and for LAZ the chunk table (:func:`_check_laz_chunk_table`) against the point count and chunk size.
    """
    import struct

    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(375)
        if len(head) < 227 or head[:4] != b"LASF":
            return                              # laspy's own message: not a LAS file, or truncated
        major, minor = head[24], head[25]
        if major != 1 or minor not in _HEADER_SIZES:
            raise FileError(p, f"unsupported LAS version {major}.{minor}, expected 1.0 to 1.4")
        header_size, offset, n_vlrs, fmt_byte, record = struct.unpack_from("<HIIBH", head, 94)
        need = _HEADER_SIZES[minor]
        if not need <= header_size <= offset <= size:
            raise FileError(p, f"corrupt LAS header: header size {header_size} (at least {need} for LAS 1.{minor}) "
                               f"and offset to the point data {offset} must be in order within the file "
                               f"({size} bytes)")
        fmt = fmt_byte & 0x3F
        compressed = fmt_byte & 0xC0 == 0x80
        if fmt >= len(_RECORD_SIZES):
            raise FileError(p, f"unknown point format {fmt}, expected 0 to {len(_RECORD_SIZES) - 1}")
        if record < _RECORD_SIZES[fmt]:
            raise FileError(p, f"corrupt LAS header: point records of {record} bytes, point format {fmt} "
                               f"needs at least {_RECORD_SIZES[fmt]}")
        scales = struct.unpack_from("<3d", head, 131)
        offsets = struct.unpack_from("<3d", head, 155)
        if not all(math.isfinite(s) and s != 0 for s in scales) or not all(map(math.isfinite, offsets)):
            raise FileError(p, f"corrupt LAS header: scales {scales} and offsets {offsets} must be finite, "
                               f"the scales non-zero")
        count = struct.unpack_from("<I", head, 107)[0]
        if minor >= 4:
            count = struct.unpack_from("<Q", head, 247)[0]
        if n_vlrs * 54 > offset - header_size:
            raise FileError(p, f"corrupt LAS header: {n_vlrs} VLRs of at least 54 bytes each cannot fit in the "
                               f"{offset - header_size} bytes between the header and the point data")
        _vlr_table(fh, p)
        points_end = size
        if minor >= 4:
            first, n_evlrs = struct.unpack_from("<QI", head, 235)
            if n_evlrs:
                if not offset <= first <= size or n_evlrs * 60 > size - first:
                    raise FileError(p, f"corrupt LAS header: {n_evlrs} EVLRs from offset {first} cannot fit in "
                                       f"the file ({size} bytes, point data from {offset})")
                pos = first
                for i in range(n_evlrs):
                    fh.seek(pos + 20)
                    length = struct.unpack("<Q", fh.read(8))[0]
                    pos += 60 + length
                    if pos > size:
                        raise FileError(p, f"corrupt EVLR {i}: its {length} bytes run past the end of the file "
                                           f"({size} bytes)")
                points_end = first
    if not compressed:
        if count * record > points_end - offset:
            raise FileError(p, f"truncated or corrupt LAS: the header declares {count} point records of {record} "
                               f"bytes, the file holds {max(points_end - offset, 0) // record}")
        return
    chunks = _check_laz_chunk_table(p)
    laszip = _laszip_vlr(p)
    if laszip is None:
        return                                  # laspy's own message: no LASzip record
    compressor, chunk_size, items = laszip
    sizes = [size for _, size, _ in items]
    if sum(sizes) != record or not items:
        raise FileError(p, f"corrupt LAZ: the LASzip record's {len(items)} items hold {sum(sizes)} bytes per point, "
                           f"the header's point records {record}")
    for kind, item_size, version in items:
        known = _LAZ_ITEMS.get(kind)
        if known is None or known[0] not in (None, item_size) or version not in known[1]:
            raise FileError(p, f"corrupt LAZ: unknown LASzip item (type {kind}, {item_size} bytes, version {version})")
    layered = all(kind >= 10 for kind, _, _ in items)
    if layered != (compressor == 3) or compressor not in (1, 2, 3):
        raise FileError(p, f"corrupt LAZ: LASzip compressor {compressor} for items of types "
                           f"{sorted({k for k, _, _ in items})} (LAS 1.4 items take the layered compressor 3, "
                           f"the others 1 or 2)")
    if chunks is not None and chunk_size == 0xFFFFFFFF:                       # variable-size chunks
        if layered:
            _check_laz_layers(p, offset, record, items, chunk_size)
        return
    if chunks is None:
        return
    if chunk_size == 0 or count and chunks != -(-count // chunk_size):
        raise FileError(p, f"corrupt LAZ: {count} points in chunks of {chunk_size} make "
                           f"{-(-count // chunk_size) if chunk_size else 'no'} chunks, the chunk table holds {chunks}")
    if chunk_size > count and chunk_size * record > _LAZ_CHUNK_BUFFER:
        raise FileError(p, f"corrupt LAZ: a chunk size of {chunk_size} points for {count} points (the decoder "
                           f"would allocate {chunk_size * record} bytes)")
    if layered:
        _check_laz_layers(p, offset, record, items, chunk_size)


#: LASzip item type -> (its size in bytes, or None for the extra bytes; the versions lazrs decodes).
_LAZ_ITEMS = {0: (None, (1, 2)), 6: (20, (1, 2)), 7: (8, (1, 2)), 8: (6, (1, 2)), 9: (29, (1,)),
              10: (30, (3, 4)), 11: (6, (3, 4)), 12: (8, (3, 4)), 13: (29, (3, 4)), 14: (None, (3, 4))}


def _check_laz_layers(p: Path, offset: int, record: int, items, chunk_size: int) -> None:
    """Each chunk of a layered (LAS 1.4) LAZ file starts with its first point, its point count and the byte
    size of every layer; lazrs allocates those sizes as they are. Checked: the count within the chunk size and
    the layers within the chunk's bytes (from the chunk table)."""
    import struct

    import lazrs

    layers = sum({10: 9, 11: 1, 12: 2, 13: 1}.get(kind, size) for kind, size, _ in items)
    with open(p, "rb") as fh:
        for user, rec, pos, length in _vlr_table(fh):
            if user == b"laszip encoded" and rec == 22204:
                fh.seek(pos)
                vlr_data = fh.read(length)
        fh.seek(offset)
        try:
            table = lazrs.read_chunk_table(fh, lazrs.LazVlr(vlr_data))
        except BaseException as exc:
            if not isinstance(exc, Exception) and not _is_panic(exc):
                raise
            raise FileError(p, f"corrupt LAZ: unreadable chunk table ({_one_line(exc)})") from exc
        start = offset + 8
        head = record + 4 + 4 * layers
        for i, (points, nbytes) in enumerate(table):     # points: of a variable-size chunk (else chunk_size)
            fh.seek(start)
            raw = fh.read(head)
            if len(raw) < head or nbytes < head:
                raise FileError(p, f"truncated or corrupt LAZ: chunk {i} at byte {start} is cut short")
            n = struct.unpack_from("<I", raw, record)[0]
            sizes = struct.unpack_from(f"<{layers}I", raw, record + 4)
            if n > (points if chunk_size == 0xFFFFFFFF else chunk_size) or sum(sizes) > nbytes - head:
                raise FileError(p, f"corrupt LAZ: chunk {i} declares {n} points in layers of {sum(sizes)} bytes, "
                                   f"the chunk holds {nbytes - head} bytes (chunk size {chunk_size})")
            start += nbytes


def _laszip_vlr(p: Path):
    """``(compressor, chunk size, [(item type, size, version)])`` of the ``laszip encoded`` VLR (record 22204),
    or None where there is none."""
    import struct

    with open(p, "rb") as fh:
        for user, record, pos, length in _vlr_table(fh):
            if user == b"laszip encoded" and record == 22204 and length >= 34:
                fh.seek(pos)
                raw = fh.read(length)
                compressor = struct.unpack_from("<H", raw, 0)[0]
                chunk_size = struct.unpack_from("<I", raw, 12)[0]
                n = struct.unpack_from("<H", raw, 32)[0]
                if 34 + 6 * n > len(raw):
                    raise FileError(p, f"corrupt LAZ: the LASzip record declares {n} items in {length} bytes")
                return compressor, chunk_size, [struct.unpack_from("<HHH", raw, 34 + 6 * i) for i in range(n)]
    return None


def _is_panic(exc: BaseException) -> bool:
    """A Rust panic of lazrs, raised through pyo3 as a ``PanicException`` (a BaseException, not an Exception)."""
    return type(exc).__name__ == "PanicException"


def _laz_backends(laspy) -> tuple:
    """The LAZ backends rotorreg reads and writes with: lazrs's where installed (a corrupt file is an
    error), else whatever laspy has."""
    available = laspy.LazBackend.detect_available()
    lazrs = tuple(b for b in available if b in (laspy.LazBackend.LazrsParallel, laspy.LazBackend.Lazrs))
    return lazrs or tuple(available)


def _lib_error(p, what, exc) -> FileError:
    text = _one_line(exc)
    if "LazBackend" in text or "lazrs" in text.lower() and "import" in text.lower():
        from ..errors import DependencyError

        return DependencyError(f"{p}: decompressing LAZ needs the 'lazrs' package (or 'laszip'): "
                               f"pip install lazrs ({text})")
    return FileError(p, f"{what}: {text}")


class _StoredIntegers:
    """What both chunk readers derive from their ``integers(size)`` (the stored ``X, Y, Z``, chunk by chunk) and
    their ``scale_offset`` (``(6,)``: the header's scales, then its offsets)."""

    def scale(self, ints) -> np.ndarray:
        """``(k, 3)`` float64 ``X·scale + offset`` of ``(k, 3)`` stored integers (any row stride)."""
        out = ints.astype(np.float64)           # a contiguous copy: the arithmetic below runs flat
        k = len(out)
        if getattr(self, "_tiles", None) is None or len(self._tiles[0]) < 3 * k:
            so = self.scale_offset
            self._tiles = (np.tile(so[:3], k), np.tile(so[3:], k))
        flat = out.reshape(-1)
        flat *= self._tiles[0][:3 * k]
        flat += self._tiles[1][:3 * k]
        return out

    def _truncated(self, read: int) -> str:
        return f"truncated: the header declares {self.count} point records, the data ends after {read}"

    def raw_chunks(self, size: int = CHUNK_POINTS):
        """Yield ``(ints, scale_offset)``: the stored ``X, Y, Z`` and :attr:`scale_offset`."""
        so = self.scale_offset
        for ints in self.integers(size):
            yield ints, so

    def chunks(self, size: int = CHUNK_POINTS):
        """Yield ``(k, 3)`` float64 coordinates in file order, chunk by chunk."""
        for ints in self.integers(size):
            yield self.scale(ints)


class LasChunks(_StoredIntegers):
    """A LAS/LAZ file opened for reading in chunks.

    Parameters
    ----------
    path : path-like
        A checked, readable file.

    Attributes
    ----------
    header : laspy.LasHeader
    count : int
        The number of point records (from the header, checked against the file).
    compressed : bool
    """

    def __init__(self, path):
        laspy = _laspy()
        self.path = p = Path(os.fspath(path))
        _check_las_header(p)
        try:
            # lazrs where installed: laspy falls back from a backend that fails to the next, and laszip's C++
            # decoder crashes the process (SIGSEGV) on a corrupt chunk that lazrs reports as an error
            self._reader = laspy.open(p, laz_backend=_laz_backends(laspy))
        except BaseException as exc:
            if not isinstance(exc, Exception) and not _is_panic(exc):
                raise
            raise _lib_error(p, "not a readable LAS/LAZ file", exc) from exc
        h = self.header = self._reader.header
        self.count = int(h.point_count)
        self.compressed = bool(h.are_points_compressed)
        if self.count == 0:
            self.close()
            raise FileError(p, "no points: the header declares 0 point records, expected at least 1")
        try:
            with open(p, "rb") as fh:
                _vlr_table(fh, p)
        except FileError:
            self.close()
            raise
        if not self.compressed:
            self._check_size()

    def _check_size(self) -> None:
        """An uncompressed file holds exactly ``count`` records between the point offset and the EVLRs/end."""
        h, p = self.header, self.path
        size = h.point_format.size
        end = int(h.start_of_first_evlr) if getattr(h, "number_of_evlrs", 0) else p.stat().st_size
        _check_record_room(p, self.count, size, end - int(h.offset_to_point_data))

    def records(self, size: int = CHUNK_POINTS):
        """Yield the point records (laspy ``ScaleAwarePointRecord``) in chunks of at most ``size``."""
        done = 0
        while done < self.count:
            n = min(size, self.count - done)
            try:
                rec = self._reader.read_points(n)
            except BaseException as exc:
                if not isinstance(exc, Exception) and not _is_panic(exc):
                    raise
                raise _lib_error(self.path, f"cannot read point records {done}..{done + n - 1} "
                                            f"(corrupt or truncated data)", exc) from exc
            if len(rec) != n:
                raise FileError(self.path, f"truncated: the header declares {self.count} point records, "
                                           f"the data ends after {done + len(rec)}")
            done += n
            yield rec

    def xyz(self, rec) -> np.ndarray:
        """``(k, 3)`` float64 coordinates of a chunk of records: ``X·scale + offset``."""
        return self.scale(self._xyz_view(rec.array if hasattr(rec, "array") else rec))

    @staticmethod
    def _xyz_view(records: np.ndarray) -> np.ndarray:
        """The ``X, Y, Z`` of point records as an ``(k, 3)`` int32 view: every point format starts with them."""
        raw = records.view(np.uint8).reshape(len(records), records.dtype.itemsize)
        return raw[:, :12].view("<i4")

    def integers(self, size: int = CHUNK_POINTS):
        """Yield the stored ``X, Y, Z`` as ``(k, 3)`` int32 chunks (views, valid until the next) in file order.

        An uncompressed file is read straight into a reused record buffer (no decoding is needed, and
        nothing but the chunk is held); a LAZ file through laspy's decompressor.
        """
        if self.compressed:
            for rec in self.records(size):
                yield self._xyz_view(rec.array)
            return
        h = self.header
        buf = np.empty(min(size, self.count), dtype=h.point_format.dtype())
        for k in _read_records(self.path, int(h.offset_to_point_data), self.count, buf.itemsize, buf.view(np.uint8),
                               self._truncated):
            yield self._xyz_view(buf[:k])

    @property
    def scale_offset(self) -> np.ndarray:
        """``(6,)`` float64: the header's scales, then its offsets."""
        h = self.header
        return np.concatenate([np.asarray(h.scales, np.float64), np.asarray(h.offsets, np.float64)])

    def close(self) -> None:
        try:
            self._reader.close()
        except Exception:  # noqa: BLE001 - closing a reader that failed to open
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


#: Bytes of each point format's record before extra bytes (LAS 1.4 R15, table of point data record formats).
_RECORD_SIZES = {0: 20, 1: 28, 2: 26, 3: 34, 4: 57, 5: 63, 6: 30, 7: 36, 8: 38, 9: 59, 10: 67}


class LasRecords(_StoredIntegers):
    """An uncompressed LAS file's point records read in chunks straight from its bytes, without laspy (which
    takes about 0.3 s to import): the public header parsed here, checked as :class:`LasChunks` checks it (point
    format, record length, a point count that disagrees with the file's size, VLRs that run into the points).
    Used where only the coordinates are needed (the streamed alignment); a LAZ file goes to :class:`LasChunks`.

    Attributes
    ----------
    count : int
    scale_offset : (6,) float64
        The header's scales, then its offsets.
    compressed : bool
        Always False.
    """

    compressed = False

    def __init__(self, path):
        import struct

        self.path = p = Path(os.fspath(path))
        _check_las_header(p)            # the same headers refused as by LasChunks and load_las
        with open(p, "rb") as fh:
            head = fh.read(375)
            if len(head) < 227 or head[:4] != b"LASF":
                raise FileError(p, f"not a LAS file: expected the signature 'LASF' and a header of at least 227 "
                                   f"bytes, found {head[:4]!r} and {len(head)} bytes")
            major, minor = head[24], head[25]
            if major != 1 or minor > 4:
                raise FileError(p, f"unsupported LAS version {major}.{minor}, expected 1.0 to 1.4")
            header_size, offset, nvlr, fmt, length, legacy = struct.unpack_from("<HIIBHI", head, 94)
            if fmt & 0xC0:
                raise FileError(p, "is compressed (LAZ): read it with LasChunks")
            if fmt not in _RECORD_SIZES:
                raise FileError(p, f"unknown point format {fmt} (LAS defines 0 to 10)")
            if length < _RECORD_SIZES[fmt]:
                raise FileError(p, f"point format {fmt} records need at least {_RECORD_SIZES[fmt]} bytes, the "
                                   f"header declares {length}")
            if header_size < 227 or offset < header_size:
                raise FileError(p, f"corrupt LAS header: header size {header_size}, point data at byte {offset}")
            count, evlr_start, nevlr = legacy, 0, 0
            if minor >= 4 and len(head) >= 375:
                evlr_start, nevlr, count64 = struct.unpack_from("<QIQ", head, 235)
                count = count64 or legacy
            self.scale_offset = np.array(struct.unpack_from("<6d", head, 131), dtype=np.float64)
            _vlr_table(fh, p)
        self.count, self.record_size, self._offset = int(count), int(length), int(offset)
        self._evlrs = (int(evlr_start), int(nevlr))
        if self.count == 0:
            raise FileError(p, "no points: the header declares 0 point records, expected at least 1")
        end = int(evlr_start) if nevlr else p.stat().st_size
        _check_record_room(p, self.count, length, end - self._offset)

    def integers(self, size: int = CHUNK_POINTS):
        """Yield the stored ``X, Y, Z`` as ``(k, 3)`` int32 views (valid until the next) of records read into a
        reused buffer, in file order."""
        length = self.record_size
        buf = np.empty(min(size, self.count) * length, dtype=np.uint8)
        for k in _read_records(self.path, self._offset, self.count, length, buf, self._truncated):
            yield buf[:k * length].reshape(k, length)[:, :12].view("<i4")

    def crs(self) -> dict | None:
        """:func:`crs_info` of the file, from the bytes of its VLRs and EVLRs."""
        import struct

        records = []
        with open(self.path, "rb") as fh:
            for user, record, pos, length in _vlr_table(fh):
                if user == b"LASF_Projection":
                    fh.seek(pos)
                    records.append((record, fh.read(length)))
            start, n = self._evlrs
            pos = start
            for _ in range(n):
                fh.seek(pos)
                head = fh.read(60)
                if len(head) < 60:
                    break
                user, (record, length) = head[2:18].split(b"\0")[0], struct.unpack_from("<HQ", head, 18)
                if user == b"LASF_Projection":
                    records.append((record, fh.read(length)))
                pos += 60 + length
        return _crs_from_records(_parsed_projection(records))

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _parsed_projection(records) -> list:
    """``[(kind, value)]`` of raw ``LASF_Projection`` records ``(record id, bytes)``, parsed as laspy parses them
    (a record laspy cannot parse is skipped, as laspy keeps it unparsed)."""
    import struct

    out = []
    for record, data in records:
        try:
            if record == 2112:
                out.append(("wkt", data.decode("utf-8").rstrip("\0")))
            elif record == 34735:
                if len(data) < 8:
                    continue
                k = (len(data) - 8) // 8
                out.append(("geokeys", [struct.unpack_from("<4H", data, 8 + 8 * i) for i in range(k)]))
            elif record == 34736:
                if len(data) % 8:
                    continue
                out.append(("doubles", list(struct.unpack(f"<{len(data) // 8}d", data))))
            elif record == 34737:
                out.append(("ascii", [t.decode("ascii") for t in data.split(b"\0")]))
        except (UnicodeDecodeError, struct.error):
            continue
    return out


def _las_reader(path):
    """:class:`LasRecords` for an uncompressed LAS file (no laspy), else :class:`LasChunks`."""
    with open(os.fspath(path), "rb") as fh:
        head = fh.read(105)
    if len(head) == 105 and head[:4] == b"LASF" and not head[104] & 0xC0:
        return LasRecords(path)
    return LasChunks(path)


def load_las(p: Path):
    """All points of a LAS/LAZ file, ``(n, 3)`` float64 in file order (no faces)."""
    with LasChunks(p) as src:
        out = np.empty((src.count, 3))
        s = 0
        for xyz in src.chunks():
            out[s:s + len(xyz)] = xyz
            s += len(xyz)
    return out, None


# ------------------------------------------------------------------------------------------------
# writing


def _fit_offsets(path, mins, maxs, scales, offsets):
    """Offsets (3,) with which every coordinate in ``[mins, maxs]`` is a 32-bit integer at ``scales``.

    Keeps ``offsets`` where they still fit (an identity move rewrites the same integers), else the
    middle of the range rounded to a multiple of the scale. Raises FileError when the range itself is
    wider than 2³² steps of the scale.
    """
    out = np.array(offsets, dtype=np.float64)
    for j, axis in enumerate("XYZ"):
        lo, hi = (float(mins[j]) - out[j]) / scales[j], (float(maxs[j]) - out[j]) / scales[j]
        if _INT32[0] + 1 <= lo and hi <= _INT32[1] - 1:
            continue
        span = (float(maxs[j]) - float(mins[j])) / scales[j]
        if not span < 2**32 - 4:
            raise FileError(path, f"the moved {axis} coordinates span {float(maxs[j]) - float(mins[j]):.6g}, "
                                  f"more than 2^32 steps of the file's scale {scales[j]:g}: they cannot be stored "
                                  f"at this resolution")
        mid = 0.5 * (float(mins[j]) + float(maxs[j]))
        out[j] = round(mid / scales[j]) * scales[j]
    return out


def _corners(mins, maxs) -> np.ndarray:
    lo, hi = np.asarray(mins, float), np.asarray(maxs, float)
    return np.array([[(lo, hi)[i >> k & 1][k] for k in range(3)] for i in range(8)])


def _moved(xyz, A, t, block: int = 16384):
    """``xyz·A + t`` for ``(k, 3)`` rows, in cache-sized BLAS products (one long one is many times slower)."""
    out = np.empty_like(xyz)
    for s in range(0, len(xyz), block):
        np.matmul(xyz[s:s + block], A, out=out[s:s + block])
    out += t
    return out


def _quantise(path, xyz, scales, offsets, out_arr, first_index):
    """Store ``xyz`` (k, 3) as the int32 ``X, Y, Z`` of ``out_arr``, refusing coordinates that overflow."""
    for j, c in enumerate("XYZ"):
        v = np.rint((xyz[:, j] - offsets[j]) / scales[j])
        bad = ~((v >= _INT32[0]) & (v <= _INT32[1]))
        if bad.any():
            i = int(np.argmax(bad))
            raise FileError(path, f"point {first_index + i}: the moved {c} coordinate {xyz[i, j]:.17g} does not fit "
                                  f"a 32-bit integer at scale {scales[j]:g} and offset {offsets[j]:.17g}")
        out_arr[c] = v.astype(np.int32)


def _rotate_normals(rec, names, R) -> None:
    """Rotate the per-point normal dimensions ``names`` (three extra-bytes fields) of a record chunk."""
    arr = rec.array
    n = np.stack([arr[c].astype(np.float64) for c in names], axis=1) @ R.T
    for j, c in enumerate(names):
        arr[c] = n[:, j].astype(arr[c].dtype)


_NORMAL_NAMES = (("normalx", "normaly", "normalz"), ("normal_x", "normal_y", "normal_z"), ("nx", "ny", "nz"))


def _normal_fields(point_format):
    """The names of three floating-point extra dimensions holding normals, or None."""
    extra = {n.lower(): n for n in point_format.extra_dimension_names}
    for names in _NORMAL_NAMES:
        if all(n in extra for n in names):
            real = tuple(extra[n] for n in names)
            if all(point_format.dimension_by_name(n).kind.name == "FloatingPoint" for n in real):
                return real
    return None


def _vlr_table(fh, path=None) -> list:
    """``[(user_id, record_id, data offset, length)]`` of the VLRs of an open LAS/LAZ file (public header).

    With ``path``, a VLR that runs past the start of the point data raises FileError (a corrupt record
    length, which laspy reads through into the points).
    """
    import struct

    fh.seek(94)
    header_size, offset_to_points, count = struct.unpack("<HII", fh.read(10))
    table, pos = [], header_size
    for i in range(count):
        fh.seek(pos)
        head = fh.read(54)
        if len(head) < 54:
            break
        user, record, length = head[2:18].rstrip(b"\0"), *struct.unpack("<HH", head[18:22])
        table.append((user, record, pos + 54, length))
        pos += 54 + length
        if pos > offset_to_points:
            if path is not None:
                name = user.decode("ascii", "replace")
                raise FileError(path, f"corrupt VLR {i} ({name!r}, record {record}): its {length} bytes run "
                                      f"{pos - offset_to_points} bytes past the start of the point data "
                                      f"(offset {offset_to_points})")
            break
    return table


def _restore_vlrs(src_p: Path, out_p: Path) -> None:
    """Give the output's VLRs the source's exact bytes where laspy rewrote them (it resets the
    statistics of the extra-bytes descriptors); the LASzip record is the writer's own."""
    with open(src_p, "rb") as a, open(out_p, "r+b") as b:
        theirs, ours = _vlr_table(a), _vlr_table(b)
        seen: dict = {}
        for user, record, pos, length in ours:
            if user == b"laszip encoded":
                continue
            k = seen[(user, record)] = seen.get((user, record), -1) + 1
            match = [r for r in theirs if r[:2] == (user, record)]
            if k < len(match) and match[k][3] == length:
                a.seek(match[k][2])
                raw = a.read(length)
                b.seek(pos)
                if b.read(length) != raw:
                    b.seek(pos)
                    b.write(raw)


def write_moved(source_path, out_path, transform, *, chunk: int = CHUNK_POINTS) -> dict:
    """Write ``source_path`` moved by ``transform`` to ``out_path`` (a temporary path of an OutputGroup).

    Parameters
    ----------
    source_path : path-like
        A LAS or LAZ file.
    out_path : path-like
        Where to write; ``.laz`` compresses, ``.las`` does not (the source's own kind is kept when
        the suffixes agree).
    transform : rotorreg.Transform
        Applied to every point: ``x' = s·R·x + t``; floating-point normal dimensions
        (``NormalX/Y/Z``, ``normal_x/y/z``, ``nx/ny/nz``) are rotated.

    Returns
    -------
    dict
        ``{"points", "offsets", "offsets_changed", "scales"}``.

    Raises
    ------
    FileError
        The source cannot be read, or a moved coordinate does not fit a 32-bit integer at the file's
        scale (then nothing usable is written; the caller's OutputGroup discards the temporary file).
    """
    laspy = _laspy()
    from copy import deepcopy

    src_p = Path(os.fspath(source_path))
    out_p = Path(os.fspath(out_path))
    R = np.asarray(transform.rotation, float)
    s = float(transform.scale)
    t = np.asarray(transform.translation, float)
    A = s * R.T
    with LasChunks(src_p) as src:
        h = deepcopy(src.header)
        scales = np.asarray(h.scales, float)
        moved = _corners(h.mins, h.maxs) @ A + t
        offsets = _fit_offsets(out_p, moved.min(axis=0), moved.max(axis=0), scales, h.offsets)
        h.offsets = offsets
        normals = _normal_fields(h.point_format)
        evlrs = src.header.evlrs
        compress = out_p.suffix.lower() == ".laz"
        if compress and h.version.minor < 4 and evlrs:
            raise FileError(src_p, "has EVLRs, which LAZ before LAS 1.4 cannot hold")
        try:
            fh = open(out_p, "wb")
        except OSError as exc:
            raise FileError(out_p, f"cannot write: {_one_line(exc)}") from exc
        try:
            writer = laspy.LasWriter(fh, header=h, do_compress=compress, laz_backend=_laz_backends(laspy)[0]
                                     if compress else None)
        except Exception as exc:
            fh.close()
            raise _lib_error(out_p, "cannot write LAS/LAZ", exc) from exc
        ok = False
        try:
            done = 0
            for rec in src.records(chunk):
                xyz = _moved(src.xyz(rec), A, t)
                _quantise(src_p, xyz, scales, offsets, rec.array, done)
                if normals is not None:
                    _rotate_normals(rec, normals, R)
                writer.write_points(laspy.PackedPointRecord(rec.array, rec.point_format))
                done += len(rec)
            if evlrs:
                writer.write_evlrs(evlrs)
            ok = True
        finally:
            if not ok:
                try:
                    writer.close()
                except Exception:  # noqa: BLE001 - the error above is the one to report
                    fh.close()
        try:
            writer.close()
        except Exception as exc:
            raise _lib_error(out_p, "cannot write LAS/LAZ", exc) from exc
    _restore_vlrs(src_p, out_p)
    return {"points": done, "offsets": offsets.tolist(), "scales": scales.tolist(),
            "offsets_changed": bool(np.any(offsets != np.asarray(src.header.offsets)))}


def save_las(tmp: Path, points: np.ndarray, faces, binary: bool) -> None:
    """Write points (no faces) as a new LAS 1.4 point-format-6 file (LAZ for a ``.laz`` name).

    The scale is 1e-4 per axis (0.1 mm in metres), coarser by powers of ten where a range needs it
    to fit 32-bit integers; the offsets are the minima rounded to a multiple of the scale. Use
    :func:`write_moved` to keep a LAS source's own records, scale and CRS.
    """
    laspy = _laspy()
    pts = np.asarray(points, float)
    if not np.isfinite(pts).all():
        raise FileError(tmp, "LAS stores finite coordinates only: the points hold NaN or Inf")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    scales = np.full(3, 1e-4)
    for j in range(3):
        while (hi[j] - lo[j]) / scales[j] > 2**31:
            scales[j] *= 10
    offsets = np.array([math.floor(lo[j] / scales[j]) * scales[j] for j in range(3)])
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = scales, offsets
    rec = laspy.ScaleAwarePointRecord.zeros(len(pts), header=header)
    _quantise(tmp, pts, scales, offsets, rec.array, 0)
    compress = tmp.suffix.lower() == ".laz"
    with open(tmp, "wb") as fh, laspy.LasWriter(fh, header=header, do_compress=compress,
                                                laz_backend=_laz_backends(laspy)[0] if compress else None) as w:
        w.write_points(laspy.PackedPointRecord(rec.array, rec.point_format))


# ------------------------------------------------------------------------------------------------
# CRS records

_UNITS = {9001: "metre", 9002: "foot", 9003: "US survey foot", 9102: "degree"}
_USER_DEFINED = 32767


def _wkt_top(wkt: str):
    """The top-level keyword, name, EPSG authority and linear unit of a WKT1 string (``None`` where absent)."""
    m = re.match(r"\s*([A-Z_]+)\s*\[\s*\"([^\"]*)\"", wkt)
    if not m:
        return None, None, None, None
    kind, name = m.group(1), m.group(2)
    depth, start, children = 0, None, []
    for i, ch in enumerate(wkt):
        if ch in "[(":
            depth += 1
            if depth == 2:
                start = i
        elif ch in "])":
            if depth == 2 and start is not None:
                head = wkt[:start].rstrip()
                key = re.search(r"([A-Z_]+)\s*$", head)
                children.append((key.group(1) if key else "", wkt[start:i + 1]))
                start = None
            depth -= 1
    epsg = unit = None
    for key, body in children:
        if key == "AUTHORITY":
            a = re.match(r"\[\s*\"EPSG\"\s*,\s*\"?(\d+)\"?", body)
            if a:
                epsg = int(a.group(1))
        elif key == "UNIT" and unit is None:
            u = re.match(r"\[\s*\"([^\"]*)\"", body)
            unit = u.group(1) if u else None
        elif key in ("PROJCS", "GEOGCS", "GEOCCS") and kind == "COMPD_CS" and unit is None:
            _, _, _, unit = _wkt_top(key + body)
    return kind, name, epsg, unit


def crs_info(header) -> dict | None:
    """The CRS a LAS header declares, or ``None``.

    Returns
    -------
    dict or None
        ``{"epsg": int or None, "name": str or None, "units": str or None, "wkt": str or None,
        "source": "wkt" | "geotiff" | "wkt+geotiff"}``, plus ``"geotiff": {"keys": [[id, location,
        count, value], ...], "ascii", "doubles"}`` when the file has GeoTIFF keys. The WKT's values
        win over the GeoTIFF keys' where both are present (as laspy's ``parse_crs`` prefers it).
    """
    parsed = []
    for v in list(header.vlrs) + list(header.evlrs or []):
        kind = type(v).__name__
        if kind == "WktCoordinateSystemVlr":
            parsed.append(("wkt", v.string))
        elif kind == "GeoKeyDirectoryVlr":
            parsed.append(("geokeys", [(int(k.id), int(k.tiff_tag_location), int(k.count), int(k.value_offset))
                                       for k in v.geo_keys]))
        elif kind == "GeoAsciiParamsVlr":
            parsed.append(("ascii", list(v.strings)))
        elif kind == "GeoDoubleParamsVlr":
            parsed.append(("doubles", [float(d.value) for d in v.doubles]))
    return _crs_from_records(parsed)


def _crs_from_records(parsed) -> dict | None:
    """:func:`crs_info` of ``[(kind, value)]`` records: ``("wkt", str)``, ``("geokeys", [(id, location, count,
    value)])``, ``("ascii", [str])``, ``("doubles", [float])``, in file order."""
    wkt = keys = None
    ascii, doubles = "", []
    for kind, v in parsed:
        if kind == "wkt" and wkt is None and v.strip():
            wkt = v.strip()
        elif kind == "geokeys" and keys is None:
            entries = list(v)
            keys = {e[0]: (e[1], e[3]) for e in entries}
        elif kind == "ascii":
            ascii = "\0".join(v)
        elif kind == "doubles":
            doubles = list(v)
    if wkt is None and keys is None:
        return None
    info = {"epsg": None, "name": None, "units": None, "wkt": wkt,
            "source": "+".join(x for x, v in (("wkt", wkt), ("geotiff", keys)) if v is not None)}
    if keys is not None:
        info["geotiff"] = {"keys": [list(e) for e in entries if e[0]], "ascii": ascii, "doubles": doubles}
        loc, offset = keys.get(1026, (None, 0))          # GTCitationGeoKey: the CRS's name, in the ASCII params
        count = next((e[2] for e in entries if e[0] == 1026), 0)
        if loc == 34737 and ascii:
            info["name"] = ascii[offset:offset + count].strip("|\0 ") or None
        def direct(key):
            loc, value = keys.get(key, (None, None))
            return value if loc == 0 and value not in (0, _USER_DEFINED) else None

        info["epsg"] = direct(3072) or direct(2048)
        unit = direct(3076) or direct(2054)
        info["units"] = _UNITS.get(unit, None if unit is None else f"EPSG unit {unit}")
    if wkt is not None:
        _, name, epsg, unit = _wkt_top(wkt)
        info["name"] = name
        if epsg is not None:
            info["epsg"] = epsg
        if unit is not None:
            info["units"] = unit
    return info


def read_crs(p: Path, **_) -> dict | None:
    """:func:`crs_info` of a LAS/LAZ file (reads its header and VLRs only; an uncompressed file without laspy)."""
    with _las_reader(p) as src:
        return src.crs() if isinstance(src, LasRecords) else crs_info(src.header)


LOADERS = {".las": load_las, ".laz": load_las}
SAVERS = {".las": save_las, ".laz": save_las}
#: Suffix → a chunked reader (an object with ``count``, ``chunks(size)`` and ``close()``).
CHUNKED = {".las": _las_reader, ".laz": _las_reader}
