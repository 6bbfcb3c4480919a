"""OBJ: a reader of its own (exactly the ``v`` lines, in file order) and a writer of ``v``/``f`` lines."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileError
from ..files import read_bytes as _read_bytes
from ._common import _fan, _preview, _raise_not_a_number, _text_lines


def _load_obj(p: Path):
    raw = _read_bytes(p)
    lines = _text_lines(p, raw, "OBJ")
    verts, vlines, polys = [], [], []
    for no, line in enumerate(lines, 1):
        if not line or line[0] not in "vf \t":
            continue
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
        elif key == "f":
            idx = []
            for tok in parts[1:]:
                try:
                    i = int(tok.split("/", 1)[0])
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
    try:
        points = np.array(verts, dtype=np.float64)
    except ValueError:
        _raise_not_a_number(p, zip(vlines, verts), "'v x y z'")
        raise  # pragma: no cover - np.array failed for another reason
    return points, (_fan(polys) if polys else None)


def _save_obj(tmp: Path, points, faces, binary):
    with open(tmp, "w", encoding="ascii", newline="\n") as fh:
        fh.write(f"# written by rotorreg: {len(points)} vertices\n")
        np.savetxt(fh, points, fmt="v %.17g %.17g %.17g")
        if faces is not None:
            np.savetxt(fh, faces + 1, fmt="f %d %d %d")


LOADERS = {".obj": _load_obj}
SAVERS = {".obj": _save_obj}
