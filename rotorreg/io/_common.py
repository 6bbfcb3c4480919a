"""Helpers shared by the format modules: optional imports, text tables, polygons, point and face checks.

None of them imports a heavy library.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

from ..errors import DependencyError, FileError, InputError
from ..files import one_line as _one_line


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
    """The fields of a data row, split at ``delim`` (white space for ``None``); a trailing ``,`` or ``;`` is ignored."""
    s = s.rstrip(",;")
    return [t.strip() for t in s.split(delim)] if delim else s.split()


def _delimiter(first_row: str):
    """The separator of a text table, from its first data row: ``","``, ``";"`` or ``None`` (white space)."""
    return "," if "," in first_row else (";" if ";" in first_row else None)


def _raise_not_a_number(p: Path, numbered_tokens, expected: str) -> None:
    """Raise a FileError naming the first token of ``(line number, tokens)`` rows that is not a number.

    For use when numpy refused to parse a table; returns if every token is a number.
    """
    for no, toks in numbered_tokens:
        for t in toks:
            if not _is_number(t):
                raise FileError(p, f"line {no}: {_preview(t)} is not a number; expected {expected}") from None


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
    delim = _delimiter(rows[0][1])
    cells, short = [], None
    for no, s in rows:
        toks = _split(s, delim)
        if len(toks) < ncols or (exact and len(toks) != ncols):
            short = (no, s, len(toks))
            break
        cells.append(toks[:ncols])
    try:
        values = np.array(cells, dtype=np.float64).reshape(len(cells), ncols)
    except ValueError:
        _raise_not_a_number(p, ((no, toks) for (no, _), toks in zip(rows, cells)), expected)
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
