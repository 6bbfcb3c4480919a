"""Load and save point sets and meshes, keeping every vertex of the file in file order.

rotorreg aligns two scans whose points correspond *by index*, so a loader must hand back exactly
the file's vertices in the file's order: no merging of duplicates, no dropping of unreferenced,
NaN or infinite points, no re-ordering. Every loader here is chosen or written for that.

Each format family lives in a module of its own that exports ``LOADERS`` and ``SAVERS`` (suffix to
function) and, optionally, ``MOVERS`` (format name to function) and ``FORMAT_LOADERS`` (``--format``
name to loader); this package merges them into one table each, through which :func:`load`,
:func:`save` and :func:`write_moved` dispatch. A loader takes the checked path and returns
``(points, faces or None)`` (a trajectory loader adds a third item, the
:class:`~.trajectory.Trajectory`); a saver takes ``(tmp path, points (n, 3) float64, faces (m, 3)
int64 or None, binary)`` and writes the temporary file; a mover takes ``(source path, tmp path,
Move)`` and writes the source file moved into the temporary file: every attribute and element kept,
coordinates moved by ``Move.points``, direction attributes (normals) rotated by ``Move.directions``,
the coordinate type from ``Move.float_type``.

======================================  ========  ==================================================
suffix                                  module    how it is read
======================================  ========  ==================================================
``.ply``                                ``ply``   ``plyfile`` (ASCII and binary, any numeric vertex
                                                  type; ``double`` stays float64). An ASCII PLY
                                                  whose face rows carry more values than its header
                                                  declares (MeshLab/VCG writes such files) is
                                                  re-read leniently: the vertex rows strictly, each
                                                  face row's leading index list only.
``.obj``                                ``obj``   a small reader of its own: exactly the ``v``
                                                  lines in file order; ``f`` lines give the faces
                                                  (``v/vt/vn`` forms, negative indices). trimesh is
                                                  *not* used: even with ``process=False,
                                                  maintain_order=True`` it splits an OBJ with
                                                  several ``usemtl``/``o`` blocks into meshes that
                                                  each keep a subset of the vertices.
``.off`` ``.stl`` ``.glb`` ``.gltf``    ``mesh``  ``trimesh.load_scene(..., process=False)`` (no
                                                  merging: an STL stays a triangle soup of 3
                                                  vertices per face).
``.pcd``                                ``pcd``   header parsed here (PCD v.5 and v0.7); ``DATA
                                                  ascii`` rows with numpy; ``binary`` and
                                                  ``binary_compressed`` (LZF) through ``pypcd4``,
                                                  handed a normalised v0.7 header since pypcd4
                                                  refuses ``VERSION .5``. NaN points are kept.
``.xyz`` ``.xyzn`` ``.xyzrgb`` ``.pts`` ``text``  text with numpy: the first three columns of each
``.txt`` ``.csv``                                 row, comma, semicolon or whitespace separated.
``.npy``                                ``text``  ``np.load(allow_pickle=False)``; the array must be
                                                  ``(n, 3)`` and real numeric. ``(n, k > 3)`` is
                                                  refused, not cut to three columns: a transposed
                                                  ``(3, n)`` array would otherwise load silently as
                                                  three wrong points.
======================================  ========  ==================================================

Correspondence and weight files (:func:`load_correspondences`, :func:`load_weights`) are read by
the ``pairs`` module, as text tables or ``.npy``.

Text rules (XYZ-like files, correspondences, weights): blank lines and lines starting with ``#``
or ``//`` are skipped, as is anything after a ``#``; the first remaining line is a header, and
skipped, when *none* of its fields is a number (``x y z``, ``//X,Y,Z``); for ``.pts`` a line that
is a single integer (a point count) is skipped. Any other row that does not parse is an error
naming its 1-based line number.

Text tables: ``.xyz .xyzn .xyzrgb .pts`` (and ``--format xyz``) read the first three columns of rows of
three or more; ``.txt``, ``.csv`` and suffix-less files hold exactly three columns or a trajectory of
:mod:`.trajectory` (TUM, KITTI, EuRoC, by shape), anything else is an error. Every reader refuses
digit separators, non-ASCII digits, decimal commas and counts that differ from what the file holds.

glTF scenes (``.glb``/``.gltf``) are flattened to world coordinates (each node's transform is
applied) and concatenated in the file's mesh/primitive order (the order of trimesh's
``Scene.geometry``); a mesh placed by several nodes appears once per node, in the order trimesh's
scene graph lists those nodes. Camera and line geometry is ignored.

The heavy libraries (trimesh, plyfile, pypcd4) are imported inside the functions that need them,
so ``import rotorreg.io`` stays cheap; a missing one raises
:class:`~rotorreg.errors.DependencyError` saying what to install. Every problem with a file
raises :class:`~rotorreg.errors.FileError` with a one-line message naming the file; exceptions of
the libraries are wrapped (chained with ``from``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FileError, InputError, RotorregError, UsageError
from ..files import atomic_output
from ..files import check_readable as _check_readable
from ..files import one_line as _one_line
from . import e57, las, mesh, obj, pcd, ply, text, trajectory
from ._common import Move, _check_faces, _check_points
from .pairs import load_correspondences, load_weights

__all__ = [
    "Geometry",
    "SUPPORTED_SUFFIXES",
    "SAVE_SUFFIXES",
    "FORMATS",
    "Move",
    "load",
    "save",
    "write_moved",
    "load_correspondences",
    "load_weights",
    "moved_writer",
    "read_crs",
]


# --------------------------------------------------------------------------------------------
# the result type


@dataclass(frozen=True, eq=False)
class Geometry:
    """Points, and triangles if the file is a mesh, exactly as stored in a file.

    Attributes
    ----------
    points : (n, 3) float
        The file's vertices in file order, float64 and C-contiguous. NaN and infinite
        coordinates are kept as they are: the caller decides what to do with them.
    faces : (m, 3) int or None
        Triangle indices (int64) into ``points``; polygons are fan-triangulated. ``None`` for a
        point cloud (including a mesh format holding no faces).
    path : str
        The path the geometry was loaded from.
    format : str
        The format, from the suffix without the dot: ``"ply"``, ``"obj"``, ``"pcd"``, ``"xyz"``,
        ``"npy"``, ``"text"`` (no suffix)..., or the trajectory format (``"tum"``, ``"kitti"``,
        ``"euroc"``), or the ``--format`` given.
    trajectory : Trajectory or None
        For a trajectory file, its timestamps and orientations (``points`` are its positions).
    selection : dict or None
        Which part of a multi-scan file was read (E57: ``{"scan": index, "frame": "world" | "scan"}``),
        passed on to the file's moved writer and CRS reader; ``None`` for other formats.

    Notes
    -----
    Comparison is by identity (``eq=False``): arrays have no single truth value.
    """

    points: np.ndarray
    faces: np.ndarray | None
    path: str
    format: str
    trajectory: trajectory.Trajectory | None = None
    selection: dict | None = None

    def __post_init__(self):
        pts = np.ascontiguousarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points must have shape (n, 3), got {pts.shape}")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "path", str(self.path))
        if self.faces is not None:
            object.__setattr__(self, "faces", _check_faces(self.faces, len(pts)))

    @property
    def is_mesh(self) -> bool:
        """``True`` when the geometry has faces."""
        return self.faces is not None


# --------------------------------------------------------------------------------------------
# the suffix table: every format module's LOADERS and SAVERS, merged


def _merge(modules, table: str) -> dict:
    """Merge the ``table`` dicts (suffix -> function) of ``modules`` into one, in module order.

    Raises
    ------
    RuntimeError
        Two modules claim one suffix (a programming error: neither may silently win).
    """
    merged = {}
    for module in modules:
        for suffix, function in getattr(module, table, {}).items():
            if suffix in merged:
                raise RuntimeError(f"{module.__name__}.{table} claims {suffix!r}, which an earlier module claims")
            merged[suffix] = function
    return merged


# two module orders: they keep SUPPORTED_SUFFIXES and SAVE_SUFFIXES in their former order (error messages list them)
_LOADERS = _merge((ply, obj, mesh, pcd, text, trajectory, las, e57), "LOADERS")
_SAVERS = _merge((ply, text, obj, mesh, pcd, trajectory, las, e57), "SAVERS")
# "write the source moved", by format name: mover(source path, temporary output path, Move) writes the
# source file with its coordinates moved and directions rotated, every other attribute and element kept
_MOVERS = _merge((ply, obj, mesh, pcd, text, trajectory), "MOVERS")
#: Survey formats write their moved copy themselves, streamed, into any suffix of their family:
#: format -> (writer(source path, output path, transform, **selection) -> {"points": n, ...}, suffixes).
_FAMILY_MOVERS = {"las": (las.write_moved, (".las", ".laz")), "laz": (las.write_moved, (".las", ".laz")),
                  "e57": (e57.write_moved, (".e57",))}
#: Source format -> the function reading the CRS a file declares (``None`` when it declares none).
_CRS_READERS = {"las": las.read_crs, "laz": las.read_crs, "e57": e57.read_crs}
#: Loaders that take the ``scan`` and ``frame`` keywords (files holding several scans).
_SCAN_LOADERS = (e57.load_e57,)
_FORMAT_LOADERS = {**{s[1:]: f for s, f in _LOADERS.items() if s}, "text": _LOADERS[""]}
for _module in (text, trajectory):
    _FORMAT_LOADERS.update(_module.FORMAT_LOADERS)

#: Names ``--format`` accepts (the format of the file whatever its suffix).
FORMATS: tuple[str, ...] = tuple(sorted(_FORMAT_LOADERS))

#: Suffixes :func:`load` reads (lower case, with the dot); matching ignores case.
SUPPORTED_SUFFIXES: tuple[str, ...] = tuple(s for s in _LOADERS if s)


def load(path, format: str | None = None, *, scan: int | None = None, e57_frame: str = "world") -> Geometry:
    """Load the points (and triangles, for a mesh) of a file, in file order.

    Parameters
    ----------
    path : str or os.PathLike
        A file whose suffix is one of :data:`SUPPORTED_SUFFIXES` (case ignored), or none (a text
        table: points or a trajectory, by its shape).
    format : str, optional
        One of :data:`FORMATS`: read the file as that format whatever its suffix (``"xyz"``: the
        first three columns of a text table; ``"tum"``, ``"kitti"``, ``"euroc"``: a trajectory).
    scan, e57_frame : optional
        For an E57 file: the scan to read (default: the only one) and ``"world"`` (its pose applied)
        or ``"scan"`` (its own frame); see :mod:`rotorreg.io.e57`. Other formats ignore them.

    Returns
    -------
    Geometry
        ``points`` (n, 3) float64, exactly the file's vertices in file order (NaN/Inf kept);
        ``faces`` (m, 3) int64 or ``None``.

    Raises
    ------
    FileError
        The file is missing, a directory, empty, of an unsupported type, corrupt, truncated,
        holds no points, or has faces referencing missing vertices. The message is one line
        naming the file.
    DependencyError
        The library the format needs (plyfile, trimesh, pypcd4) cannot be imported.
    """
    p = Path(os.fspath(path))
    if not p.exists():
        raise FileError(p, "file not found")
    if p.is_dir():
        raise FileError(p, "is a directory, expected a file")
    suffix = p.suffix.lower()
    if format is not None:
        loader = _FORMAT_LOADERS.get(format)
        if loader is None:
            raise UsageError(f"--format {format}: unknown format; expected one of {', '.join(FORMATS)}")
        fmt = format
    else:
        loader = _LOADERS.get(suffix)
        fmt = suffix[1:] or "text"
    if loader is None:
        raise FileError(
            p,
            f"unsupported file type {suffix!r}; supported: "
            f"{' '.join(SUPPORTED_SUFFIXES)}, no suffix, or --format",
        )
    p = _check_readable(p)
    selection = {"scan": scan, "frame": e57_frame} if loader in _SCAN_LOADERS else None
    try:
        points, faces, *extra = loader(p, **selection) if selection else loader(p)
    except RotorregError:
        raise
    except Exception as exc:  # a library's own error: wrap it, never let it leak
        raise FileError(p, f"cannot read as .{fmt}: {_one_line(exc)}") from exc
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        raise FileError(p, "no points: the file holds 0 vertices, expected at least 1")
    faces = None if faces is None else _check_faces(faces, len(points), path=p)
    traj = extra[0] if extra else None
    return Geometry(points=points, faces=faces, path=str(path), format=traj.format if traj else fmt,
                    trajectory=traj, selection=selection)


#: Suffixes :func:`save` writes (lower case, with the dot).
SAVE_SUFFIXES: tuple[str, ...] = tuple(_SAVERS)


def save(path, points, faces=None, *, binary: bool = True) -> None:
    """Save points (and triangles) atomically, in the format given by the suffix.

    Parameters
    ----------
    path : str or os.PathLike
        Destination; its suffix (one of :data:`SAVE_SUFFIXES`, case ignored) picks the format.
    points : (n, 3) float
        Written as float64 (``%.17g`` in text, so they read back bit-exact) except in STL and
        GLB, which store float32.
    faces : (m, 3) int, optional
        Triangles, written where the format has faces (PLY, OBJ, OFF, STL, GLB); a points-only
        format (NPY, XYZ/TXT/PTS/CSV, PCD) writes just the points. STL needs faces.
    binary : bool, default True
        For ``.ply`` (binary little-endian or ASCII) and ``.pcd`` (``DATA binary`` or ``ascii``).

    Notes
    -----
    PLY vertices are ``double`` with faces as a ``vertex_indices`` list; PCD is
    ``FIELDS x y z / SIZE 8 8 8 / TYPE F F F``; ``.pts`` starts with the point count; ``.csv``
    is comma separated without a header. The file is written through :func:`atomic_output`.

    Raises
    ------
    InputError
        ``points`` is not a non-empty (n, 3) real array or ``faces`` not (m, 3) valid indices.
    FileError
        Unsupported suffix, missing folder, a directory in the way, STL without faces, or the
        write failed.
    """
    target = Path(os.fspath(path))
    suffix = target.suffix.lower()
    saver = _SAVERS.get(suffix)
    if saver is None:
        raise FileError(
            target,
            f"cannot save as {suffix or '(no suffix)'!r}; supported: {' '.join(SAVE_SUFFIXES)}",
        )
    pts = _check_points(points)
    fcs = None if faces is None else _check_faces(faces, len(pts))
    if suffix == ".stl" and fcs is None:
        raise FileError(target, "STL stores triangles only: cannot save points without faces")
    with atomic_output(target) as tmp:
        try:
            saver(tmp, pts, fcs, binary)
        except RotorregError:
            raise
        except Exception as exc:
            raise FileError(target, f"cannot write {suffix}: {_one_line(exc)}") from exc


def write_moved(tmp, geometry: Geometry, matrix, output_suffix: str, *, precision: str | None = None) -> str | None:
    """Write ``geometry``'s source file moved by ``matrix`` into the temporary file ``tmp``.

    When ``output_suffix`` is the source's own (for a trajectory also ``.txt``, ``.csv``, ``.tum`` or none), the
    source file is
    rewritten moved by its format's mover: every attribute and element kept, coordinates moved,
    normals rotated (not scaled). Otherwise the file is converted: coordinates and faces only (a
    trajectory's positions).

    Parameters
    ----------
    tmp : path
        The staged output (from :meth:`rotorreg.files.OutputGroup.stage`).
    geometry : Geometry
        The loaded source.
    matrix : (4, 4) array_like
        ``x -> s R x + t``.
    output_suffix : str
        The output's suffix (lower case, with the dot).
    precision : {None, "float32", "float64"}
        The coordinate type written; ``None`` keeps the source's.

    Returns
    -------
    str or None
        A one-line note when the output is a conversion that keeps less than the source held.
    """
    src = Path(geometry.path)
    family = moved_writer(geometry.format, "x" + output_suffix)
    if family is not None:      # a survey file: written moved by its own streamed writer
        from ..transform import Transform

        try:
            family(src, tmp, Transform.from_matrix(matrix), **(getattr(geometry, "selection", None) or {}))
        except RotorregError:
            raise
        except Exception as exc:
            raise FileError(src, f"cannot write it moved: {_one_line(exc)}") from exc
        return None
    m = Move(matrix, precision)
    same = output_suffix == src.suffix.lower() or (
        geometry.trajectory is not None and output_suffix in (".txt", ".csv", ".tum", ""))
    mover = _MOVERS.get(geometry.format)
    if same and mover is not None:
        try:
            mover(src, Path(tmp), m)
        except RotorregError:
            raise
        except Exception as exc:
            raise FileError(src, f"cannot write it moved: {_one_line(exc)}") from exc
        return None
    saver = _SAVERS.get(output_suffix)
    if saver is None:
        raise FileError(tmp, f"cannot save as {output_suffix!r}; supported: {' '.join(SAVE_SUFFIXES)}")
    if output_suffix == ".stl" and geometry.faces is None:
        raise FileError(tmp, "STL stores triangles only: cannot save points without faces")
    saver(Path(tmp), m.points(geometry.points), geometry.faces, True)
    own = src.suffix or "the same format"
    return (f"{src.suffix or 'the source'} written as {output_suffix}: only coordinates"
            f"{' and triangles' if geometry.faces is not None else ''} are kept (write {own} to keep every attribute)")


def moved_writer(source_format: str, out_path):
    """The survey format's own writer of a moved copy (``f(source_path, out_path, transform, **selection)``)
    when ``out_path`` is of the source's family (LAS/LAZ, E57), else ``None``."""
    entry = _FAMILY_MOVERS.get(source_format)
    if entry is None or Path(os.fspath(out_path)).suffix.lower() not in entry[1]:
        return None
    return entry[0]


def read_crs(geometry) -> dict | None:
    """The coordinate reference system a loaded file declares (see :func:`rotorreg.io.las.crs_info`), or
    ``None`` for a format without CRS records or a file that declares none."""
    reader = _CRS_READERS.get(geometry.format)
    return None if reader is None else reader(Path(geometry.path), **(getattr(geometry, "selection", None) or {}))
