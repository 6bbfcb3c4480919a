"""XYZ-like text tables (``.xyz .xyzn .xyzrgb .pts .txt .csv``) and NPY arrays."""

from __future__ import annotations

from contextlib import suppress
from pathlib import Path

import numpy as np

from ..errors import FileError
from ..files import one_line as _one_line
from ..files import read_bytes as _read_bytes
from . import trajectory
from ._common import _data_rows, _delimiter, _format_floats, _parse_rows, _preview, _splice_rows, _text_lines

#: Suffixes whose format says "x y z first, then other columns" (``.xyzn``: then a normal).
_XYZ_FIRST = (".xyz", ".xyzn", ".xyzrgb", ".pts")


def _text_loader(suffix: str):
    """A loader for text points with ``suffix``.

    ``.xyz .xyzn .xyzrgb .pts`` (and ``--format xyz``): the first three columns of rows of three or
    more. ``.txt``, ``.csv`` and no suffix: exactly three columns, or a trajectory by its shape
    (:func:`.trajectory.sniff`), else an error.
    """

    def loader(p: Path):
        lines = _text_lines(p, _read_bytes(p), "point")
        rows = _data_rows(p, lines, count_lines=suffix == ".pts")
        if suffix not in _XYZ_FIRST:
            fmt = trajectory.sniff(p, rows, suffix)
            if fmt is not None:
                return trajectory.FORMAT_LOADERS[fmt](p)
        if suffix == ".pts":
            _check_pts_count(p, lines, len(rows))
        exact = suffix not in _XYZ_FIRST
        expected = "3 numeric columns (x y z)" if exact else "at least 3 numeric columns (x y z)"
        values, _ = _parse_rows(p, rows, 3, exact, expected)
        return values, None

    loader.__name__ = f"_load_{suffix[1:] or 'text'}"
    return loader


def _check_pts_count(p: Path, lines, n_rows: int) -> None:
    """A PTS file's leading point count (if any) must equal its number of rows."""
    for no, line in enumerate(lines, 1):
        s = line.strip()
        if not s or s.startswith(("#", "//")):
            continue
        if s.isdigit() and int(s) != n_rows:
            raise FileError(p, f"line {no}: the PTS header declares {int(s)} points, the file holds {n_rows} rows")
        return


def _move_text(suffix: str):
    """The mover of a text point file: x y z (and ``.xyzn``'s normal) replaced, every other byte kept."""

    def mover(src: Path, tmp: Path, m):
        raw = _read_bytes(src)
        lines = raw.splitlines(keepends=True)
        rows = _data_rows(src, _text_lines(src, raw, "point"), count_lines=suffix == ".pts")
        ncols = 6 if suffix == ".xyzn" else 3
        values, _ = _parse_rows(src, rows, ncols, False, f"at least {ncols} numeric columns")
        moved = [m.points(values[:, :3])]
        if ncols == 6:
            moved.append(m.directions(values[:, 3:6]))
        moved = np.concatenate(moved, axis=1)
        text = [_format_floats(moved[:, j], m.float_type(np.float64)) for j in range(ncols)]
        _splice_rows(lines, [no - 1 for no, _ in rows], range(ncols), text)
        with open(tmp, "wb") as fh:
            fh.write(b"".join(lines))

    return mover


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
    with open(p, "rb") as fh:
        version = np.lib.format.read_magic(fh)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
            np.lib.format.read_array_header_2_0
        read_header(fh)
        data_start = fh.tell()
    size = p.stat().st_size
    if size != data_start + arr.nbytes:
        raise FileError(p, f"trailing bytes after the array: its header declares {arr.shape} {arr.dtype} "
                           f"({arr.nbytes} bytes from byte {data_start}), the file holds {size - data_start}")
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


def _move_npy(src: Path, tmp: Path, m):
    arr = _load_npy_array(src)
    with open(tmp, "wb") as fh:
        np.save(fh, m.points(arr).astype(m.float_type(arr.dtype)), allow_pickle=False)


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


# --- reading in chunks (streamed alignment) --------------------------------------------------------

_FIRST_BYTES = 1 << 16      # the first block, read exactly as the loader reads it (header, separator, shape)
_BLOCK_BYTES = 1 << 23      # later blocks: parsed by numpy's loadtxt, re-read exactly where it refuses one


class TextChunks:
    """A text point table (``.xyz .xyzn .xyzrgb .pts .txt .csv``) read in blocks for a streamed alignment.

    The table is parsed once, when opened, block by block (numpy's C parser, ``np.loadtxt``; a block it
    refuses, or that holds ``//`` comments, ``_`` or non-ASCII bytes, is read again row by row as the
    in-memory loader reads it, which names the line at fault), and its x y z are spilled to a temporary file
    (24 bytes per point, on disk), which the passes read. The same rows as the loader: comments, a header
    line, blank lines and PTS count lines skipped, the separator of the first data row; ``.xyz``-family:
    the first three of at least three columns; ``.txt``/``.csv``: exactly three (a trajectory is not
    streamed).
    """

    compressed = False

    def __init__(self, path):
        import tempfile

        self.path = Path(path)
        self._suffix = self.path.suffix.lower()
        self._spill = tempfile.TemporaryFile(prefix="rotorreg-text-")
        try:
            self.count = self._parse()
        except BaseException:
            self._spill.close()
            raise
        if self.count == 0:
            self._spill.close()
            raise FileError(self.path, "no points: the file holds no data rows")

    @classmethod
    def why_not(cls, path) -> str | None:
        """Why ``path`` cannot be streamed (a trajectory), or ``None`` (also when it is unreadable or corrupt)."""
        p = Path(path)
        if p.suffix.lower() in _XYZ_FIRST:
            return None
        try:
            with open(p, "rb") as fh:
                raw = fh.read(_FIRST_BYTES)
            rows = _data_rows(p, _text_lines(p, raw[:raw.rfind(b"\n") + 1] or raw, "point"))
            fmt = trajectory.sniff(p, rows[:1], p.suffix.lower())
        except (OSError, FileError):
            return None
        return None if fmt is None else f"holds a {fmt} trajectory, which is aligned in memory (not streamed)"

    def _parse(self) -> int:
        p, suffix = self.path, self._suffix
        exact = suffix not in _XYZ_FIRST
        expected = "3 numeric columns (x y z)" if exact else "at least 3 numeric columns (x y z)"
        count_lines = suffix == ".pts"
        total, line0, delim, first_count = 0, 0, None, None
        with open(p, "rb") as fh:
            carry, first = b"", True
            while True:
                raw = fh.read(_FIRST_BYTES if first else _BLOCK_BYTES)
                if raw:
                    block = carry + raw
                    cut = block.rfind(b"\n") + 1
                    if cut == 0:
                        carry = block
                        continue
                    block, carry = block[:cut], block[cut:]
                else:
                    block, carry = carry, b""
                    if not block:
                        break
                if first:
                    lines = _text_lines(p, block, "point")
                    rows = _data_rows(p, lines, count_lines=count_lines)
                    if exact and trajectory.sniff(p, rows[:1], suffix) is not None:
                        raise FileError(p, "holds a trajectory, which is aligned in memory (not streamed)")
                    if count_lines and first_count is None:
                        first_count = _leading_count(lines)
                    values, _ = _parse_rows(p, rows, 3, exact, expected)
                    if rows:                    # else only comments so far: the header may come later
                        delim = _delimiter(rows[0][1], p, rows[0][0])
                        first = False
                else:
                    values = _fast_rows(block, delim, exact)
                    if values is None:
                        lines = block.decode("utf-8", errors="replace").splitlines()
                        rows = [(line0 + no, s) for no, s in _later_rows(lines, count_lines)]
                        values, _ = _parse_rows(p, rows, 3, exact, expected)
                if len(values):
                    self._spill.write(np.ascontiguousarray(values[:, :3], dtype=np.float64).tobytes())
                total += len(values)
                line0 += block.count(b"\n")
                if not raw:
                    break
        if count_lines and first_count is not None and first_count != total:
            raise FileError(p, f"the PTS header declares {first_count} points, the file holds {total} rows")
        return total

    def raw_chunks(self, size: int = 1 << 18):
        """Yield ``((k, 3) float64, None)`` from the spill, in file order."""
        self._spill.seek(0)
        buf = np.empty((min(size, self.count), 3))
        done = 0
        while done < self.count:
            k = min(len(buf), self.count - done)
            self._spill.readinto(memoryview(buf[:k]).cast("B"))
            done += k
            yield buf[:k], None

    def chunks(self, size: int = 1 << 18):
        for rows, _ in self.raw_chunks(size):
            yield rows.copy()

    def close(self):
        self._spill.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _leading_count(lines) -> int | None:
    """The point count on a PTS file's first data line, if that line is one integer."""
    for line in lines:
        s = line.strip()
        if not s or s.startswith(("#", "//")):
            continue
        return int(s) if s.isdigit() else None
    return None


def _later_rows(lines, count_lines):
    """``(line number within the block, text)`` of the data rows after the file's first (no header check)."""
    for no, line in enumerate(lines, 1):
        s = line.split("#", 1)[0].strip()
        if not s or s.startswith("//") or (count_lines and s.isdigit()):
            continue
        yield no, s


def _fast_rows(block: bytes, delim, exact: bool):
    """The rows of a block by numpy's C parser, or ``None`` where the row-by-row reader must read it."""
    import io

    if not block.isascii() or b"_" in block or b"//" in block:
        return None
    try:
        values = np.loadtxt(io.BytesIO(block), dtype=np.float64, delimiter=delim, comments="#", ndmin=2,
                            usecols=None if exact else (0, 1, 2))
    except ValueError:
        return None
    if values.size == 0:
        return np.empty((0, 3))
    if values.shape[1] != 3:
        return None
    return values


_TEXT = (".xyz", ".xyzn", ".xyzrgb", ".pts", ".txt", ".csv")
LOADERS = {**{s: _text_loader(s) for s in _TEXT}, ".npy": _load_npy, "": _text_loader("")}
SAVERS = {
    ".npy": _save_npy,
    ".xyz": _text_saver(" "),
    ".txt": _text_saver(" "),
    ".pts": _text_saver(" ", count_line=True),
    ".csv": _text_saver(","),
}
#: Movers by format name (the suffix without its dot; ``text`` for a suffix-less file).
MOVERS = {**{s[1:]: _move_text(s) for s in _TEXT}, "npy": _move_npy, "text": _move_text("")}
#: Suffix → a chunked reader (``rotorreg.stream``).
CHUNKED = {suffix: TextChunks for suffix in _TEXT}
#: Readers by ``--format`` name.
FORMAT_LOADERS = {"xyz": _text_loader(".xyz")}
