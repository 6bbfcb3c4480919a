"""OBJ: a reader of its own (exactly the ``v`` lines, in file order) and a writer of ``v``/``f`` lines."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileError
from ..files import read_bytes as _read_bytes
from ._common import _check_rows, _fan, _format_floats, _index, _preview, _raise_not_a_number, _splice_rows, _text_lines

#: Face lines longer than this (characters) with plain indices are parsed by numpy, not token by token: a
#: polygon of 30 million indices would otherwise hold a Python string and int per index (gigabytes).
_LONG_FACE = 1 << 16


def _long_face(p: Path, no: int, line: str) -> np.ndarray:
    """The 1-based indices of one long ``f`` line of plain positive integers, checked token for token."""
    body = line.lstrip()[1:]
    b = np.frombuffer(body.encode("ascii", "replace"), dtype=np.uint8)
    space = (b == 32) | (b == 9) | (b == 13)
    digit = (b >= 48) & (b <= 57)
    if not (space | digit).all():
        bad = int(np.argmax(~(space | digit)))
        raise FileError(p, f"line {no}: face vertex {_preview(body[max(bad - 8, 0):bad + 8])} is not an integer index")
    tokens = int(np.count_nonzero(digit[1:] & space[:-1])) + int(bool(digit[0])) if len(b) else 0
    idx = np.fromstring(body, dtype=np.int64, sep=" ") if tokens else np.empty(0, np.int64)
    if len(idx) != tokens:
        raise FileError(p, f"line {no}: expected {tokens} face indices, could read {len(idx)}")
    if tokens and idx.min() == 0:
        raise FileError(p, f"line {no}: face index 0 (OBJ indices start at 1)")
    return idx


def _load_obj(p: Path):
    raw = _read_bytes(p)
    lines = _text_lines(p, raw, "OBJ")
    verts, vlines, polys = [], [], []
    for no, line in enumerate(lines, 1):
        if not line or line[0] not in "vf \t":
            continue
        if len(line) > _LONG_FACE and line.lstrip().startswith("f ") and "/" not in line and "-" not in line \
                and "#" not in line:
            parts = ["f"]     # the long-face path below reads the indices without a string per index
        else:
            parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        key = parts[0]
        if key == "v":
            if len(parts) < 4:
                raise FileError(
                    p, f"line {no}: expected 'v x y z', found {len(parts) - 1} value(s)"
                )
            verts.append(parts[1:4])
            vlines.append(no)
        elif key == "f" and len(line) > _LONG_FACE and "/" not in line and "-" not in line and "#" not in line:
            idx = _long_face(p, no, line)       # one polygon of very many plain indices: at numpy's speed
            if len(idx) < 3:
                raise FileError(p, f"line {no}: face with {len(idx)} vertices, expected >= 3")
            polys.append(idx - 1)
        elif key == "f":
            idx = []
            for tok in parts[1:]:
                try:
                    i = _index(tok.split("/", 1)[0].lstrip("-")) * (-1 if tok.startswith("-") else 1)
                except ValueError:
                    raise FileError(
                        p, f"line {no}: face vertex {_preview(tok)} is not an integer index"
                    ) from None
                if i == 0:
                    raise FileError(p, f"line {no}: face index 0 (OBJ indices start at 1)")
                idx.append(i - 1 if i > 0 else len(verts) + i)  # negative: relative to the end
            if len(idx) < 3:
                raise FileError(p, f"line {no}: face with {len(idx)} vertices, expected >= 3")
            polys.append(idx)
    if not verts:
        raise FileError(p, "no vertices: expected 'v x y z' lines, found none")
    _check_rows(p, [(no, " ".join(v)) for no, v in zip(vlines, verts)])
    try:
        points = np.array(verts, dtype=np.float64)
    except ValueError:
        _raise_not_a_number(p, zip(vlines, verts), "'v x y z'")
        raise  # pragma: no cover - np.array failed for another reason
    return points, (_fan(polys) if polys else None)


def _move_obj(src: Path, tmp: Path, m) -> None:
    """Rewrite an OBJ moved: the x y z of each ``v`` line moved and each ``vn`` rotated; every other line and
    byte (``vt``, faces with their polygon sizes, groups, ``mtllib``, comments, line endings) copied as is."""
    raw = _read_bytes(src)
    lines = raw.splitlines(keepends=True)
    v_rows, vn_rows, v_vals, vn_vals = [], [], [], []
    for i, line in enumerate(lines):
        parts = line.split(b"#", 1)[0].split()
        key = parts[0] if parts else b""
        if key == b"v":
            v_rows.append(i)
            v_vals.append(parts[1:4])
        elif key == b"vn":
            vals = parts[1:4]
            if len(vals) != 3:
                raise FileError(src, f"line {i + 1}: expected 'vn x y z', found {len(vals)} value(s)")
            vn_rows.append(i)
            vn_vals.append(vals)
    for rows, vals, fn in ((v_rows, v_vals, m.points), (vn_rows, vn_vals, m.directions)):
        if rows:
            moved = fn(np.array(vals, dtype=np.float64).reshape(-1, 3))
            _splice_rows(lines, rows, (1, 2, 3), [_format_floats(moved[:, j], np.float64) for j in range(3)])
    with open(tmp, "wb") as fh:
        fh.write(b"".join(lines))


def _save_obj(tmp: Path, points, faces, binary):
    with open(tmp, "w", encoding="ascii", newline="\n") as fh:
        fh.write(f"# written by rotorreg: {len(points)} vertices\n")
        np.savetxt(fh, points, fmt="v %.17g %.17g %.17g")
        if faces is not None:
            np.savetxt(fh, faces + 1, fmt="f %d %d %d")


LOADERS = {".obj": _load_obj}
SAVERS = {".obj": _save_obj}
MOVERS = {"obj": _move_obj}
