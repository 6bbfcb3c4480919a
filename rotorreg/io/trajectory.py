"""Trajectories: TUM, KITTI poses and EuRoC ground-truth CSV, read as poses and written back moved.

============  ===========================================================  ==========================
format        a row                                                        as evo reads it
============  ===========================================================  ==========================
``tum``       ``timestamp tx ty tz qx qy qz qw`` (white space)             ``file_interface.read_tum_trajectory_file``
``kitti``     12 numbers: the 3×4 pose ``[R | t]`` row-major               ``read_kitti_poses_file`` (no timestamps)
``euroc``     ``#timestamp [ns], p_RS_R_x, p_y, p_z, q_w, q_x, q_y, q_z,``  ``read_euroc_csv_trajectory`` (seconds
              then velocity and biases (17 columns; at least 8)            = nanoseconds / 1e9)
============  ===========================================================  ==========================

A trajectory's points are its positions; :class:`Trajectory` keeps the timestamps and orientations.
Moving one by ``x -> s R x + t`` maps each pose ``(R_i, p_i)`` to ``(R R_i, s R p_i + t)``; in EuRoC
the world-frame velocity ``v_RS_R`` is mapped by ``s R`` and the body-frame biases are kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FileError
from ..files import read_bytes as _read_bytes
from ..transform import matrix_to_quaternion, quaternion_to_matrix
from ._common import (
    _check_rows,
    _data_rows,
    _delimiter,
    _format_floats,
    _parse_rows,
    _splice_rows,
    _split,
)

#: The trajectory formats and their column counts (EuRoC: at least).
COLUMNS = {"tum": 8, "kitti": 12, "euroc": 8}


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Poses of a trajectory, in file order.

    Attributes
    ----------
    format : {"tum", "kitti", "euroc"}
    timestamps : (n,) float64 or None
        Seconds (EuRoC's nanoseconds divided by 1e9, as evo does); ``None`` for KITTI.
    positions : (n, 3) float64
    rotations : (n, 3, 3) float64
        Orientation of each pose (body to world).
    quaternions : (n, 4) float64 or None
        The file's quaternions ``(w, x, y, z)``, normalised (TUM, EuRoC).
    """

    format: str
    timestamps: np.ndarray | None
    positions: np.ndarray
    rotations: np.ndarray
    quaternions: np.ndarray | None = None


def _rows(p: Path):
    lines = _read_bytes(p).decode("utf-8-sig", errors="replace").splitlines()
    return _data_rows(p, lines)


def sniff(p: Path, rows, suffix: str) -> str | None:
    """The trajectory format a text table's shape says, or ``None`` for three columns (points).

    Raises
    ------
    FileError
        The shape is neither x y z nor a trajectory, or fits two trajectory formats.
    """
    if not rows:
        return None
    no, first = rows[0]
    delim = _delimiter(first, p, no)
    n = len(_split(first, delim))
    if n == 3:
        return None
    header = _header_line(p)
    if n >= 8 and delim == "," and header is not None and "timestamp" in header.lower():
        return "euroc"
    if n == 12:
        return "kitti"
    if n == 8 and delim is None:
        return "tum"
    if n == 8:
        raise FileError(p, f"line {no}: 8 comma-separated columns fit a TUM or an EuRoC trajectory (no "
                           "'#timestamp' header); give --format tum or --format euroc")
    hint = ""
    if delim == "," and n == 6:
        hint = "; 6 comma-separated values may be x y z with decimal commas (17,71 for 17.71): use decimal points"
    raise FileError(p, f"line {no}: {n} columns; a {suffix or 'suffix-less'} file holds x y z (3 columns) or a "
                       "trajectory (tum: 8, kitti: 12, euroc: a '#timestamp' CSV); for x y z followed by other "
                       f"columns use .xyz or --format xyz{hint}")


def _header_line(p: Path) -> str | None:
    """The first non-blank line if it is a comment or has no number (a CSV header), else ``None``."""
    with open(p, "rb") as fh:
        head = fh.read(4096).decode("utf-8-sig", errors="replace")
    for line in head.splitlines():
        s = line.strip()
        if s:
            return s if s.startswith("#") or not any(ch.isdigit() for ch in s.split(",")[0]) else None
    return None


def read(p: Path, fmt: str) -> Trajectory:
    """Read a trajectory of format ``fmt`` (one of :data:`COLUMNS`) from ``p``."""
    rows = _rows(p)
    _check_rows(p, rows)
    ncols = COLUMNS[fmt]
    values, _ = _parse_rows(p, rows, ncols, fmt != "euroc", f"{ncols} numeric columns of a {fmt} trajectory")
    if len(values) == 0:
        raise FileError(p, f"no poses: expected rows of {ncols} numbers ({fmt} trajectory)")
    if fmt == "tum":
        q = _unit(p, values[:, [7, 4, 5, 6]], rows)
        return Trajectory(fmt, values[:, 0].copy(), values[:, 1:4].copy(), quaternion_to_matrix(q), q)
    if fmt == "euroc":
        q = _unit(p, values[:, 4:8], rows)
        return Trajectory(fmt, values[:, 0] / 1e9, values[:, 1:4].copy(), quaternion_to_matrix(q), q)
    poses = values.reshape(-1, 3, 4)
    return Trajectory(fmt, None, poses[:, :, 3].copy(), poses[:, :, :3].copy())


def _unit(p: Path, quat, rows) -> np.ndarray:
    norm = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(~(norm > 1e-12) | ~np.isfinite(norm))
    if len(bad):
        raise FileError(p, f"line {rows[int(bad[0])][0]}: the quaternion has norm {norm[bad[0]]:.3g}; expected "
                           f"a unit quaternion ({len(bad)} such row(s))")
    return quat / norm[:, None]


def _quaternion_product(a, b) -> np.ndarray:
    """Hamilton products ``a ⊗ b`` of ``(..., 4)`` quaternions ``(w, x, y, z)``."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def move(traj: Trajectory, m) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``(n, 3)`` and rotations ``(n, 3, 3)`` of ``traj`` moved by the :class:`~._common.Move` ``m``."""
    return m.points(traj.positions), np.einsum("ij,njk->nik", m.rotation, traj.rotations)


def write_moved(src: Path, tmp: Path, m, fmt: str) -> None:
    """Write the trajectory ``src`` (format ``fmt``) moved by ``m``: the same rows, the pose columns replaced.

    Every other byte (comments, header, timestamps as written, separators, EuRoC's biases) is kept.
    """
    raw = _read_bytes(src)
    lines = raw.splitlines(keepends=True)
    text_lines = raw.decode("utf-8-sig", errors="replace").splitlines()
    rows = _data_rows(src, text_lines)
    traj = read(src, fmt)
    pos, rot = move(traj, m)
    row_lines = [no - 1 for no, _ in rows]
    if fmt == "kitti":
        pose = np.concatenate([rot, pos[:, :, None]], axis=2).reshape(-1, 12)
        cols, values = range(12), pose
    else:
        # q_R ⊗ q_i: the file's quaternion sign convention carries over
        q = _quaternion_product(matrix_to_quaternion(m.rotation), traj.quaternions)
        if fmt == "tum":
            cols, values = range(1, 8), np.concatenate([pos, q[:, 1:], q[:, :1]], axis=1)
        else:
            cols, values = range(1, 8), np.concatenate([pos, q], axis=1)
            ncols = len(_split(rows[0][1], ","))
            if ncols >= 11:  # v_RS_R: a world-frame velocity
                vel, _ = _parse_rows(src, rows, 11, False, "11 columns")
                cols, values = range(1, 11), np.concatenate([values, vel[:, 8:11] @ m.linear.T], axis=1)
    text = [_format_floats(values[:, j], np.float64) for j in range(values.shape[1])]
    _splice_rows(lines, row_lines, list(cols), text)
    with open(tmp, "wb") as fh:
        fh.write(b"".join(lines))


def _loader(fmt: str):
    def loader(p: Path):
        traj = read(p, fmt)
        return traj.positions, None, traj

    loader.__name__ = f"_load_{fmt}"
    return loader


LOADERS = {".tum": _loader("tum")}
SAVERS = {}
#: Readers by ``--format`` name.
FORMAT_LOADERS = {fmt: _loader(fmt) for fmt in COLUMNS}


def _mover(fmt: str):
    def mover(src: Path, tmp: Path, m) -> None:
        write_moved(src, tmp, m, fmt)

    return mover


MOVERS = {fmt: _mover(fmt) for fmt in COLUMNS}
