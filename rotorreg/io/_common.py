"""Helpers shared by the format modules: optional imports, text tables, polygons, point and face checks.

None of them imports a heavy library.
"""

from __future__ import annotations

import importlib
import re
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


_DECIMAL_COMMA = re.compile(r"[+-]?\d+,\d+(?:[eE][+-]?\d+)?")


def _delimiter(first_row: str, p: Path | None = None, no: int = 0):
    """The separator of a text table, from its first data row: ``","``, ``";"`` or ``None`` (white space).

    A row whose white-space separated fields all look like ``17,71`` uses decimal commas: with a path,
    that is a :class:`FileError` (such a row would otherwise read as twice as many numbers).
    """
    if ";" in first_row:
        return ";"
    if "," in first_row:
        fields = first_row.split()
        if p is not None and len(fields) >= 2 and all(_DECIMAL_COMMA.fullmatch(t) for t in fields):
            raise FileError(p, f"line {no}: {_preview(first_row)} uses decimal commas; expected a decimal point "
                               "(1.5, not 1,5)")
        return ","
    return None


def _index(token: str) -> int:
    """An ASCII decimal integer (a face index or count); ``ValueError`` otherwise, where ``int`` would also take
    ``1_0`` or non-ASCII digits."""
    if not token.isascii() or "_" in token:
        raise ValueError(f"not a plain decimal integer: {token!r}")
    return int(token)


def _check_rows(p: Path, rows, what: str = "numbers") -> None:
    """Refuse digit separators and non-ASCII characters in the ``(line number, text)`` data rows."""
    blob = "\n".join(s for _, s in rows)
    if blob.isascii() and "_" not in blob:
        return
    for no, s in rows:
        _check_number_text(p, s, no, what)


def _raise_not_a_number(p: Path, numbered_tokens, expected: str) -> None:
    """Raise a FileError naming the first token of ``(line number, tokens)`` rows that is not a number.

    For use when numpy refused to parse a table; returns if every token is a number.
    """
    for no, toks in numbered_tokens:
        for t in toks:
            if not _is_number(t):
                hint = " (a decimal comma? expected a decimal point)" if _DECIMAL_COMMA.fullmatch(t) else ""
                raise FileError(p, f"line {no}: {_preview(t)} is not a number{hint}; expected {expected}") from None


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
    _check_rows(p, rows)
    delim = _delimiter(rows[0][1], p, rows[0][0])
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
        hint = ""
        if delim == "," and found == 2 * ncols:
            hint = "; decimal commas (1,5 for 1.5)? expected decimal points"
        raise FileError(p, f"line {no}: expected {expected}, found {found} column(s): {_preview(s)}{hint}")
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


# --------------------------------------------------------------------------------------------
# writing the source moved: the transform handed to every format's mover


class Move:
    """A similarity ``x -> s R x + t`` as the movers apply it: points moved, directions rotated.

    Parameters
    ----------
    matrix : (4, 4) array_like
        ``T_target_source`` (row-major, acting on column vectors). Its upper 3×3 block is ``s R``
        with ``R`` a proper rotation and ``s > 0``.
    precision : {None, "float32", "float64"}
        The coordinate type to write; ``None`` keeps the source's.

    Attributes
    ----------
    matrix : (4, 4) float64
    linear : (3, 3) float64
        ``s R``, applied to points.
    rotation : (3, 3) float64
        ``R`` alone, applied to normals (so unit normals stay unit under a scale).
    translation : (3,) float64
    """

    def __init__(self, matrix, precision=None):
        m = np.array(matrix, dtype=np.float64).reshape(4, 4)
        self.matrix = m
        self.linear = m[:3, :3].copy()
        self.translation = m[:3, 3].copy()
        s = float(np.cbrt(np.linalg.det(self.linear)))
        self.scale = s
        self.rotation = self.linear / s
        self.precision = precision

    def points(self, xyz) -> np.ndarray:
        """``(n, 3)`` (or ``(..., 3)``) points moved, float64; NaN points stay NaN."""
        return _affine(xyz, self.linear, self.translation)

    def directions(self, nxyz) -> np.ndarray:
        """``(n, 3)`` direction vectors (normals) rotated by ``R``, float64; not scaled."""
        return _affine(nxyz, self.rotation, None)

    def float_type(self, source_dtype) -> np.dtype:
        """The float type to store moved coordinates read as ``source_dtype``.

        ``--precision`` wins; else a float type stays itself and an integer type becomes float64
        (an integer cannot hold rotated coordinates).
        """
        if self.precision is not None:
            return np.dtype(self.precision)
        d = np.dtype(source_dtype)
        return d if d.kind == "f" else np.dtype(np.float64)


def _affine(v, A, t) -> np.ndarray:
    """``v @ A.T (+ t)`` for ``(..., 3)`` rows, as three scaled column sums in float64: no BLAS call, which for
    a tall ``(n, 3) @ (3, 3)`` product is slower than the arithmetic (and threads on a loaded machine)."""
    v = np.asarray(v)
    x, y, z = (v[..., k].astype(np.float64, copy=False) for k in range(3))
    out = np.empty(v.shape[:-1] + (3,), dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        for i in range(3):
            r = out[..., i]
            np.multiply(x, A[i, 0], out=r)
            r += y * A[i, 1]
            r += z * A[i, 2]
            if t is not None:
                r += t[i]
    return out


#: Normal (direction) attribute names, as PLY, PCD and Open3D write them: (x, y, z) triples.
NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))


def _format_floats(values: np.ndarray, dtype) -> list[str]:
    """Text for floats that reads back exactly in ``dtype``: ``%.17g`` for float64, ``%.9g`` for float32."""
    fmt = "%.9g" if np.dtype(dtype) == np.float32 else "%.17g"
    with np.errstate(over="ignore"):    # beyond the type's range: inf, as the readers read such a value
        v = np.asarray(values, dtype=dtype).astype(np.float64)
    return [fmt % x for x in v.ravel().tolist()]


_TOKEN = re.compile(rb"[^\s,;]+")


def _splice_rows(lines: list[bytes], row_lines, columns, new_text) -> None:
    """Replace fields of text rows in place, keeping every other byte of the line.

    Parameters
    ----------
    lines : list of bytes
        The file's lines (each with its line ending), modified in place.
    row_lines : (k,) int
        0-based index into ``lines`` of each data row.
    columns : sequence of int
        The 0-based field positions to replace (fields are runs of bytes other than white space,
        ``,`` and ``;``).
    new_text : list of list of str
        ``new_text[j][i]`` replaces field ``columns[j]`` of row ``i``.
    """
    cols = list(columns)
    last = max(cols)
    for i, li in enumerate(np.asarray(row_lines).tolist()):
        line = lines[li]
        spans = []
        for k, m in enumerate(_TOKEN.finditer(line)):
            spans.append(m.span())
            if k >= last:
                break
        out, pos = [], 0
        for j, c in sorted(enumerate(cols), key=lambda jc: jc[1]):
            a, b = spans[c]
            out.append(line[pos:a])
            out.append(new_text[j][i].encode("ascii"))
            pos = b
        out.append(line[pos:])
        lines[li] = b"".join(out)


# --------------------------------------------------------------------------------------------
# strict numbers: what Python's float() accepts beyond plain ASCII decimals is refused

_DIGIT_SEPARATOR = re.compile(r"\d_\d")


def _check_number_text(p: Path, text: str, first_line: int = 1, what: str = "numbers") -> None:
    """Refuse digit separators (``1_000``) and non-ASCII characters (Unicode digits, ``−``) in numeric text.

    Python's ``float`` (and so numpy) reads ``1_000`` as 1000 and ``٣`` as 3; a scan file holding
    them was written by something else than a number formatter. ``first_line`` is the 1-based line
    number of ``text``'s first line, for the message.
    """
    bad = _DIGIT_SEPARATOR.search(text)
    kind = "a digit separator '_'"
    if not text.isascii():
        k = next(i for i, ch in enumerate(text) if ord(ch) > 127)
        if bad is None or k < bad.start():
            bad, kind = k, f"the non-ASCII character {text[k]!r} (U+{ord(text[k]):04X})"
    if bad is None:
        return
    at = bad if isinstance(bad, int) else bad.start()
    line = first_line + text.count("\n", 0, at)
    start = text.rfind("\n", 0, at) + 1
    end = text.find("\n", at)
    row = text[start:] if end < 0 else text[start:end]
    raise FileError(p, f"line {line}: {kind} in {_preview(row)}; expected plain decimal {what}")
