"""XYZ-like text tables (``.xyz .xyzn .xyzrgb .pts .txt .csv``) and NPY arrays."""

from __future__ import annotations

from contextlib import suppress
from pathlib import Path

import numpy as np

from ..errors import FileError
from ..files import one_line as _one_line
from ..files import read_bytes as _read_bytes
from ._common import _data_rows, _parse_rows, _preview, _text_lines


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


LOADERS = {
    ".xyz": _text_loader(),
    ".xyzn": _text_loader(),
    ".xyzrgb": _text_loader(),
    ".pts": _text_loader(count_lines=True),
    ".txt": _text_loader(),
    ".csv": _text_loader(),
    ".npy": _load_npy,
}
SAVERS = {
    ".npy": _save_npy,
    ".xyz": _text_saver(" "),
    ".txt": _text_saver(" "),
    ".pts": _text_saver(" ", count_line=True),
    ".csv": _text_saver(","),
}
