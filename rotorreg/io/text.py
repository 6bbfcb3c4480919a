"""XYZ-like text tables (``.xyz .xyzn .xyzrgb .pts .txt .csv``) and NPY arrays."""

from __future__ import annotations

from contextlib import suppress
from pathlib import Path

import numpy as np

from ..errors import FileError
from ..files import one_line as _one_line
from ..files import read_bytes as _read_bytes
from . import trajectory
from ._common import _data_rows, _format_floats, _parse_rows, _preview, _splice_rows, _text_lines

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
#: Readers by ``--format`` name.
FORMAT_LOADERS = {"xyz": _text_loader(".xyz")}
