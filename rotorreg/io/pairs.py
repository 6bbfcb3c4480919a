"""Correspondence files (index pairs, optional weights) and weight files: text tables or NPY."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileError, InputError
from ..files import check_readable as _check_readable
from ..files import read_bytes as _read_bytes
from ._common import _data_rows, _delimiter, _parse_rows, _preview, _split, _text_lines
from .text import _load_npy_array

__all__ = ["load_correspondences", "load_weights"]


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
    raw = _read_bytes(p)
    fast = _fast_table(p, raw, min_cols, max_cols)
    if fast is not None:
        return fast
    rows = _data_rows(p, _text_lines(p, raw, "table"))
    if not rows:
        return np.empty((0, min_cols)), None
    first = rows[0][1]
    ncols = len(_split(first, _delimiter(first)))
    if not min_cols <= ncols <= max_cols:
        raise FileError(
            p, f"line {rows[0][0]}: expected {expected}, found {ncols} column(s): {_preview(first)}"
        )
    values, linenos = _parse_rows(p, rows, ncols, True, f"{ncols} columns like the first row")
    return values, (lambda i: f"line {linenos[i]}")


def _fast_table(p: Path, raw: bytes, min_cols: int, max_cols: int):
    """The table at numpy's speed (``numpy.loadtxt``), or ``None`` to take the exact row-by-row path.

    Only for plain ASCII tables of one separator and ``#`` comments; whatever numpy cannot read, or
    reads differently from the row-by-row rules (a header, ``//`` comments, fields that are not plain
    numbers), goes the exact way, which also words the messages. Line numbers for a message about a
    row are found only when one is needed.
    """
    if not raw or b"//" in raw or b"\x00" in raw or not raw.isascii():
        return None
    head = raw[:4096].split(b"\n")
    first = next((ln.split(b"#", 1)[0].strip() for ln in head if ln.split(b"#", 1)[0].strip()), None)
    if first is None:
        return None
    delim = _delimiter(first.decode())
    toks = _split(first.decode(), delim)
    if not min_cols <= len(toks) <= max_cols or not all(_plain_number(t) for t in toks):
        return None     # a header line, or something to word a message about
    import io as _io

    try:
        values = np.loadtxt(_io.BytesIO(raw), delimiter=delim, comments="#", ndmin=2, dtype=np.float64,
                            encoding="ascii")
    except ValueError:
        return None
    if values.shape[1] != len(toks):
        return None
    lines = None

    def where(i):
        nonlocal lines
        if lines is None:
            lines = [no for no, _ in _data_rows(p, _text_lines(p, raw, "table"))]
        return f"line {lines[i]}"

    return values, where


def _plain_number(token: str) -> bool:
    """A decimal number as numpy reads it (no digit separators, no words like 'nan' or 'inf')."""
    t = token.lstrip("+-")
    starts = t[:1].isdigit() or (t[:1] == "." and t[1:2].isdigit())
    return starts and "_" not in t and t.isascii()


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
