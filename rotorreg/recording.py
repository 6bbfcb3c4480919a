"""Log an alignment to an offline Rerun recording (``.rrd`` file) for inspection in the Rerun viewer.

Nothing here spawns a viewer or opens a network connection: a :class:`Recording` owns its own
``rerun.RecordingStream("rotorreg", ...)`` that saves to a temporary file next to ``path``; the
file is moved onto ``path`` atomically by :meth:`Recording.close`, so a failed run never leaves a
half-written recording and never clobbers an existing one. Open the result with ``rerun FILE.rrd``.

Algorithm code never branches on "is a recording on": it receives either a :class:`Recording`
or a :class:`NullRecording` (same methods, all doing nothing) from :func:`open_recording`.

``rerun`` is imported only when a real recording is opened, so ``import rotorreg.recording`` stays
cheap. Written against rerun-sdk 0.41.

The scene (:func:`log_alignment`, and one step per pair of :class:`BatchRecording`):

===========================  =================================================================
``scene``                    ``ViewCoordinates`` (the ``up`` axis) and ``Transform3D``: the shift
                             (true coordinates = logged coordinates + shift)
``scene/source``             the source in its own pose, blue (``Points3D`` or ``Mesh3D``)
``scene/target``             the target, orange (``Points3D`` or ``Mesh3D``); dimmed in *after*
``scene/aligned``            ``T(source)`` as points, coloured by residual (robust: ``.../inliers``
                             and ``.../outliers``, magenta)
``scene/correspondences``    ``LineStrips3D`` source → target (subsampled)
``scene/axes/source``        ``Arrows3D``: the source frame's axes at the source centroid
``scene/axes/aligned``       ``Arrows3D``: the same axes mapped by ``T`` (at the aligned centroid)
``scene/labels/before|after``  names of the layers, drawn in their colours in each view (batch: a
                             failed pair's ``FAILED`` and reason, in red)
``residuals/bars|scale|ticks``  the colour scale: a histogram of residuals in the colours of
                             ``scene/aligned``, with numbers (a 2D view)
``summary``                  ``TextDocument``: a markdown table (transform, metrics, colours)
``metrics/*``                (batch only) ``Scalars`` per pair on the ``pair`` timeline
===========================  =================================================================

The blueprint shows *before* (source, target, correspondences) and *after* (target dimmed,
aligned) side by side with one camera framing, the summary and the colour scale under them.
"""

from __future__ import annotations

import functools
import math
import os
import threading
import uuid
import weakref
from pathlib import Path

import numpy as np

from .errors import DependencyError, FileError, InputError
from .files import OutputGroup
from .transform import Transform

__all__ = [
    "Recording",
    "NullRecording",
    "BatchRecording",
    "open_recording",
    "import_rerun",
    "log_alignment",
    "residual_colors",
    "default_up",
    "check_up",
    "global_shift",
    "prepare_batch_pair",
    "UP_AXES",
    "FORMAT_UP",
    "DEFAULT_MAX_POINTS",
    "RESIDUAL_RANGE_FRACTION",
    "RESIDUAL_FLOOR_FRACTION",
    "SOURCE_COLOR",
    "TARGET_COLOR",
    "TARGET_DIM_COLOR",
    "ALIGNED_COLOR",
    "OUTLIER_COLOR",
    "LINE_COLOR",
    "NAN_COLOR",
    "FAILED_COLOR",
]

APPLICATION_ID = "rotorreg"
_INSTALL_HINT = "install it with `pip install 'rerun-sdk>=0.41,<0.42'`"

SOURCE_COLOR = (66, 133, 244)    # blue: the source before alignment
TARGET_COLOR = (255, 140, 26)    # orange: the target
TARGET_DIM_COLOR = (150, 85, 25, 150)  # the target in the *after* view, under the aligned points (alpha)
ALIGNED_COLOR = (33, 145, 140)   # teal: the aligned source at residual 0 (bottom of the scale)
OUTLIER_COLOR = (255, 0, 255)    # magenta: pairs a robust fit rejected
LINE_COLOR = (160, 160, 160)     # correspondences
NAN_COLOR = (128, 128, 128)      # residuals that are NaN
FAILED_COLOR = (255, 70, 70)     # batch: the label of a pair that failed
_AXIS_COLORS = ((230, 60, 60), (60, 200, 60), (80, 110, 255))  # x, y, z

#: Largest number of points logged per layer (source, target, aligned); more are evenly subsampled.
DEFAULT_MAX_POINTS = 1_000_000
#: The residual colour scale runs from 0 to this fraction of the target's bounding-box diagonal.
RESIDUAL_RANGE_FRACTION = 0.01
#: With ``--robust`` it runs to the inlier threshold, but at least to this fraction of the diagonal: on
#: noise-free data the threshold is at rounding level, and rounding noise must not show as colour.
RESIDUAL_FLOOR_FRACTION = 1e-4

#: Values of ``up`` (``"+x"`` etc. are accepted too).
UP_AXES = ("x", "y", "z", "-x", "-y", "-z")
#: The up axis assumed per file format (suffix without the dot); others (npy, txt, csv) have none.
FORMAT_UP = {
    "gltf": "y", "glb": "y",                 # glTF: +Y up by the specification
    "ply": "y", "obj": "y", "off": "y",      # Blender's exporters (Y up), MeshLab, the Stanford scans
    "stl": "z",                              # CAD and 3D printing: Z is the build direction
    "pcd": "z", "xyz": "z", "xyzn": "z", "xyzrgb": "z", "pts": "z",  # lidar, survey, robotics
    "las": "z", "laz": "z", "e57": "z",
}
_UP_VIEW = {"x": "RIGHT_HAND_X_UP", "-x": "RIGHT_HAND_X_DOWN", "y": "RIGHT_HAND_Y_UP",
            "-y": "RIGHT_HAND_Y_DOWN", "z": "RIGHT_HAND_Z_UP", "-z": "RIGHT_HAND_Z_DOWN"}

# The upper half of matplotlib's viridis (perceptually uniform, colour-blind friendly), sRGB 0-255:
# bright enough on the viewer's dark background at 0, brightest (yellow) at the top of the scale.
_RAMP = np.array(
    [
        [33, 145, 140],
        [34, 168, 132],
        [68, 190, 112],
        [122, 209, 81],
        [189, 223, 38],
        [253, 231, 37],
    ],
    dtype=np.float64,
)


# --------------------------------------------------------------------------------------------------
# input checks (rerun only warns on bad input outside strict mode, so we check before it sees it)
# --------------------------------------------------------------------------------------------------
def _points(name, value) -> np.ndarray:
    a = np.asarray(value)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"expected `{name}` to have shape (N, 3), got {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise InputError(f"expected `{name}` to be numeric, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float32)


def _colors(name, value, n: int) -> np.ndarray:
    """One colour ``(3|4,)`` or one per item ``(n, 3|4)``; uint8 0-255 or floats 0-1. Returns uint8."""
    a = np.asarray(value)
    if a.ndim not in (1, 2) or a.shape[-1] not in (3, 4) or (a.ndim == 2 and a.shape[0] != n):
        raise InputError(f"expected `{name}` to have shape (3,), (4,), ({n}, 3) or ({n}, 4), got {a.shape}")
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise InputError(f"expected `{name}` to be finite, found NaN or Inf")
        return np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
    if np.issubdtype(a.dtype, np.integer):
        if a.size and (a.min() < 0 or a.max() > 255):
            raise InputError(f"expected integer `{name}` in 0..255")
        return a.astype(np.uint8)
    raise InputError(f"expected `{name}` to be numeric, got dtype {a.dtype}")


def _radii(value, n: int) -> np.ndarray:
    a = np.asarray(value, dtype=np.float32)
    if a.ndim > 1 or (a.ndim == 1 and a.shape[0] != n):
        raise InputError(f"expected `radii` to be a scalar or have shape ({n},), got {a.shape}")
    return np.atleast_1d(a)


def _faces(value, n_vertices: int) -> np.ndarray:
    f = np.asarray(value)
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"expected `faces` to have shape (M, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if f.size and not (np.issubdtype(f.dtype, np.floating) and np.all(f == np.round(f))):
            raise InputError(f"expected integer vertex indices in `faces`, got dtype {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise InputError(f"expected `faces` to index the {n_vertices} vertices, found indices {f.min()}..{f.max()}")
    return np.ascontiguousarray(f, dtype=np.uint32)


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (rerun lights meshes only when they carry normals)."""
    v = vertices.astype(np.float64)
    normals = np.zeros_like(v)
    if faces.size:
        tri = v[faces.astype(np.intp)]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        idx = faces.astype(np.intp).ravel()
        for j in range(3):  # bincount: much faster than np.add.at on big meshes
            normals[:, j] = np.bincount(idx, weights=np.repeat(fn[:, j], 3), minlength=len(v))
    with np.errstate(invalid="ignore", divide="ignore"):
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = np.where(length > 0, normals / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])
    return normals.astype(np.float32)


def _single_transform(transform):
    R = np.asarray(transform.rotation, dtype=np.float64)
    t = np.asarray(transform.translation, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or np.ndim(transform.scale) != 0:
        raise InputError(f"expected a single transform, got a batch of shape {R.shape[:-2]}")
    return R, t, float(transform.scale)


# --------------------------------------------------------------------------------------------------
# colour map, up axis, shift
# --------------------------------------------------------------------------------------------------
def _magnitudes(residuals) -> np.ndarray:
    r = np.asarray(residuals, dtype=np.float64)
    if r.ndim == 2 and r.shape[1] == 3:
        return np.sqrt(np.sum(r * r, axis=1)) if r.size else np.zeros(r.shape[0])
    if r.ndim == 1:
        return np.abs(r)
    raise InputError(f"expected `residuals` to have shape (N,) or (N, 3), got {r.shape}")


def _ramp(u: np.ndarray) -> np.ndarray:
    """``u`` in [0, 1] → uint8 sRGB of the residual scale (a 1024-entry lookup table: one pass)."""
    i = (np.clip(u, 0.0, 1.0) * (len(_LUT) - 1) + 0.5).astype(np.intp)
    return _LUT[i]


def _make_lut(n: int = 1024) -> np.ndarray:
    x = np.linspace(0.0, 1.0, n) * (len(_RAMP) - 1)
    i = np.minimum(x.astype(np.intp), len(_RAMP) - 2)
    w = (x - i)[:, None]
    return np.round(_RAMP[i] * (1.0 - w) + _RAMP[i + 1] * w).astype(np.uint8)


_LUT = _make_lut()


def _pack(rgb) -> np.ndarray:
    """Opaque colours ``(n, 3)`` (uint8 values) as rerun's packed ``0xRRGGBBAA`` uint32 ``(n,)``: rerun takes
    these as they are, where it packs ``(n, 3)`` colours itself (a few passes per column)."""
    c = np.asarray(rgb, dtype=np.uint32).reshape(-1, 3)
    return (c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | np.uint32(0xFF)


_LUT32 = _pack(_LUT)


def residual_colors(residuals, *, vmax=None) -> np.ndarray:
    """``(N, 3)`` uint8 colours of residual magnitudes: :data:`ALIGNED_COLOR` (teal) at 0, yellow at ``vmax``.

    ``residuals`` is ``(N,)`` (magnitudes, the absolute value is used) or ``(N, 3)`` (vectors,
    their Euclidean norm is used). Larger values (and ``+inf``) saturate. ``vmax`` is an absolute
    value in the data's units; it defaults to the largest finite magnitude. All-zero residuals (or
    ``vmax`` 0) are all teal; NaN residuals get :data:`NAN_COLOR`.
    """
    m = _magnitudes(residuals)
    nan = np.isnan(m)
    if vmax is None:
        finite = m[np.isfinite(m)]
        vmax = float(finite.max()) if finite.size else 0.0
    vmax = float(vmax)
    if vmax > 0 and np.isfinite(vmax):
        with np.errstate(invalid="ignore"):
            u = np.where(nan, 0.0, m) / vmax
    else:  # all zero (or nothing finite): everything at the bottom of the ramp
        u = np.where(np.isposinf(m), 1.0, 0.0)
    out = _ramp(u)
    out[nan] = NAN_COLOR
    return out


def check_up(up) -> str:
    """The canonical name (``"x"`` … ``"-z"``) of an up axis; ``"+y"`` and upper case are accepted."""
    u = str(up).strip().lower() if isinstance(up, str) else None
    u = u[1:] if u and u.startswith("+") else u
    if u not in UP_AXES:
        raise InputError(f"expected `up` to be one of {', '.join(UP_AXES)}, got {up!r}")
    return u


def default_up(*formats) -> str:
    """The up axis of the first format in :data:`FORMAT_UP` (e.g. the target's, then the source's), else ``"z"``."""
    for f in formats:
        up = FORMAT_UP.get(str(f or "").lower().lstrip("."))
        if up is not None:
            return up
    return "z"


def _up_vector(up: str) -> np.ndarray:
    v = np.zeros(3)
    v["xyz".index(up[-1])] = -1.0 if up.startswith("-") else 1.0
    return v


def _cloud_bounds(P: np.ndarray):
    """``(lo, hi)`` of the finite rows of one ``(N, 3)`` cloud, or ``None``."""
    if not len(P):
        return None
    lo = np.array([P[:, k].min() for k in range(3)])  # per column: ~5x faster than min(axis=0) on (N, 3)
    hi = np.array([P[:, k].max() for k in range(3)])
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):   # NaN propagates: filter only then
        P = P[np.all(np.isfinite(P), axis=1)]
        if not len(P):
            return None
        lo, hi = P.min(axis=0), P.max(axis=0)
    return lo, hi


def _merge(*bounds):
    """The union of ``(lo, hi)`` boxes (``None`` entries ignored), or ``None``."""
    bs = [b for b in bounds if b is not None]
    if not bs:
        return None
    if len(bs) == 2:
        return np.minimum(bs[0][0], bs[1][0]), np.maximum(bs[0][1], bs[1][1])
    return np.min([b[0] for b in bs], axis=0), np.max([b[1] for b in bs], axis=0)


def _bounds(*clouds: np.ndarray):
    """``(lo, hi)`` of the finite points of all clouds, or ``None``."""
    return _merge(*map(_cloud_bounds, clouds))


def _centroid(P: np.ndarray) -> np.ndarray:
    c = P.mean(axis=0) if len(P) else np.zeros(3)
    if not np.isfinite(c).all():
        P = P[np.all(np.isfinite(P), axis=1)]
        c = P.mean(axis=0) if len(P) else np.zeros(3)
    return c


def _needs_shift(bounds, shift) -> bool:
    lo, hi = bounds
    d = hi - lo
    extent = math.sqrt(float(d @ d)) or 1.0           # np.linalg.norm's own sum, without its overhead
    return max(map(abs, (lo - shift).tolist() + (hi - shift).tolist())) > 10.0 * extent


def global_shift(*clouds, previous=None) -> np.ndarray:
    """The shift subtracted from logged coordinates, so that float32 keeps their precision.

    Zero (or ``previous``) while every finite coordinate is within 10× the bounding-box diagonal of
    the origin (of ``previous``); otherwise the bounding-box centre rounded to a multiple of
    ``10**floor(log10(diagonal))``, a round number such as ``(352000, 5648300, 100)``.
    """
    return _shift_for(_bounds(*(np.asarray(c, dtype=np.float64).reshape(-1, 3) for c in clouds)), previous)


def _shift_for(b, previous=None) -> np.ndarray:
    prev = np.zeros(3) if previous is None else np.asarray(previous, dtype=np.float64)
    if b is None or not _needs_shift(b, prev):
        return prev.copy()
    lo, hi = b
    extent = float(np.linalg.norm(hi - lo))
    grid = 10.0 ** math.floor(math.log10(extent)) if extent > 0 else 1.0
    return np.round((lo + hi) / 2.0 / grid) * grid


@functools.lru_cache(maxsize=64)
def _even_subsample(n: int, k: int) -> np.ndarray:
    """``k`` indices out of ``range(n)``, evenly spread, strictly increasing, starting at 0 (read-only: cached,
    the pairs of a batch mostly share their sizes)."""
    k = max(0, min(n, k))
    idx = (np.arange(k, dtype=np.int64) * n) // k if k else np.zeros(0, dtype=np.int64)
    idx.setflags(write=False)
    return idx


# --------------------------------------------------------------------------------------------------
# recordings
# --------------------------------------------------------------------------------------------------
class _NoPandas:
    """An import hook that makes ``import pandas`` fail (see :func:`import_rerun`)."""

    def find_spec(self, name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ImportError("pandas is not imported for a Rerun recording")
        return None


def import_rerun():
    """``import rerun``, and keep pyarrow from importing pandas; raises :class:`DependencyError` without rerun.

    pyarrow looks for pandas once per process, at its first ``pa.array`` of a numpy array (every log call
    makes some), and importing pandas takes ~0.3 s of CPU. Unless pandas is already imported, that first
    look is made here with ``import pandas`` failing, so pyarrow then takes numpy arrays without it
    (``pa.Table.from_pandas`` and ``pa.array`` of a pandas object still work). Thread-safe (the batch
    recording imports rerun in a thread); cheap once done.
    """
    try:
        import rerun as rr
    except ImportError as e:
        raise DependencyError(
            f"writing a Rerun recording needs the `rerun-sdk` package: {_INSTALL_HINT} ({e})") from e
    global _pyarrow_primed
    if not _pyarrow_primed:
        with _import_lock:
            if not _pyarrow_primed:
                import sys

                import pyarrow as pa

                hook = None
                if "pandas" not in sys.modules:
                    hook = _NoPandas()
                    sys.meta_path.insert(0, hook)
                try:
                    pa.array(np.zeros(1, dtype=np.uint32))
                finally:
                    if hook is not None:
                        sys.meta_path.remove(hook)
                _pyarrow_primed = True
    return rr


_pyarrow_primed = False
_import_lock = threading.Lock()


def _abandon(stream, group) -> None:
    """Close the file sink and remove the temporary file (also run if a Recording is never closed)."""
    try:
        stream.disconnect()
    except Exception:  # pragma: no cover - best effort during cleanup / interpreter shutdown
        pass
    if group is not None:
        group.discard()


class _ClosedOnExit:
    """``with``: :meth:`close` on success, :meth:`discard` on an exception."""

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.discard()
        return False


class Recording(_ClosedOnExit):
    """A Rerun recording written to ``path`` (``.rrd``) when closed.

    Data goes to a temporary file staged by :class:`rotorreg.files.OutputGroup`; :meth:`close` finishes
    it and commits it onto ``path`` (atomically for a regular file; a link is written through, a device
    written to). Used as a context manager, an exception inside the ``with`` block discards the
    temporary file and leaves an existing ``path`` untouched.
    ``log_*`` data is logged static (on every timeline) until :meth:`set_time` picks a timeline step.

    Raises :class:`~rotorreg.errors.DependencyError` if ``rerun`` cannot be imported and
    :class:`~rotorreg.errors.FileError` if the file cannot be created or Rerun logging is
    switched off by the ``RERUN`` environment variable.
    """

    enabled = True

    def __init__(self, path, *, staged=False):
        rr = import_rerun()
        self._rr = rr
        self.path = Path(path)
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        if not stream.is_enabled():
            raise FileError(self.path, f"cannot write a recording: Rerun logging is disabled by the environment "
                                       f"(RERUN={os.environ.get('RERUN', '')!r}); unset RERUN")
        # staged: `path` is a temporary file of the caller's OutputGroup, which commits or removes it
        self._group = None if staged else OutputGroup()
        self._tmp_path = str(self.path) if staged else str(self._group.stage(self.path))
        try:
            stream.save(self._tmp_path)
        except (RuntimeError, OSError) as e:
            _abandon(stream, self._group)
            raise FileError(self.path, f"cannot create the recording: {e}") from e
        self._stream = stream
        self._closed = False
        self._static = True
        self._finalizer = weakref.finalize(self, _abandon, stream, self._group)

    # --- logging ---------------------------------------------------------------------------
    def _log(self, entity_path: str, *archetypes) -> None:
        if self._closed:
            raise ValueError(f"recording {self.path} is already closed")
        self._stream.log(entity_path, *archetypes, static=self._static, strict=True)

    def set_time(self, timeline: str, sequence: int) -> None:
        """Log what follows at ``timeline = sequence`` (a sequence timeline) instead of statically."""
        self._stream.set_time(str(timeline), sequence=int(sequence))
        self._static = False

    def log_points(self, entity_path: str, points, *, colors=None, radii=None) -> None:
        """``Points3D``: ``points`` ``(N, 3)``; ``colors`` one or ``(N, 3|4)``; ``radii`` scalar or ``(N,)``."""
        P = _points("points", points)
        kw = {}
        if colors is not None:
            kw["colors"] = _colors("colors", colors, len(P))
        if radii is not None:
            kw["radii"] = _radii(radii, len(P))
        self._log(entity_path, self._rr.Points3D(P, **kw))

    def log_mesh(self, entity_path: str, vertices, faces, *, colors=None) -> None:
        """``Mesh3D`` triangle mesh with vertex normals; ``colors`` one colour or one per vertex."""
        V = _points("vertices", vertices)
        F = _faces(faces, len(V))
        kw = {}
        if colors is not None:
            c = _colors("colors", colors, len(V))
            kw["vertex_colors" if c.ndim == 2 else "albedo_factor"] = c
        self._log(entity_path, self._rr.Mesh3D(vertex_positions=V, triangle_indices=F,
                                               vertex_normals=_vertex_normals(V, F), **kw))

    def log_lines(self, entity_path: str, starts, ends, *, colors=None) -> None:
        """``LineStrips3D`` of ``N`` two-point segments ``starts[i] -> ends[i]``."""
        S = _points("starts", starts)
        E = _points("ends", ends)
        if S.shape != E.shape:
            raise InputError(f"expected `starts` and `ends` of the same shape, got {S.shape} and {E.shape}")
        kw = {}
        if colors is not None:
            kw["colors"] = _colors("colors", colors, len(S))
        self._log(entity_path, self._rr.LineStrips3D(np.stack([S, E], axis=1), **kw))

    def log_transform(self, entity_path: str, transform, *, axis_length=None) -> None:
        """``Transform3D`` of a single rotorreg :class:`~rotorreg.transform.Transform`.

        The entity's frame is the source frame placed in its parent's (target) frame:
        ``parent = scale · R · child + t``. With ``axis_length`` the viewer also draws its axes
        (``TransformAxes3D``).
        """
        R, t, s = _single_transform(transform)
        w, x, y, z = np.asarray(transform.quaternion, dtype=np.float64)
        rr = self._rr
        parts = [rr.Transform3D(translation=t.astype(np.float32),
                                quaternion=rr.Quaternion(xyzw=[x, y, z, w]),  # rerun is scalar-last
                                scale=s)]
        if axis_length is not None:
            parts.append(rr.TransformAxes3D(float(axis_length)))
        self._log(entity_path, *parts)

    def log_text(self, entity_path: str, markdown: str) -> None:
        """``TextDocument`` with media type ``text/markdown``."""
        self._log(entity_path, self._rr.TextDocument(str(markdown), media_type="text/markdown"))

    def log_view_coordinates(self, entity_path: str, name: str = "RIGHT_HAND_Z_UP") -> None:
        """``ViewCoordinates`` named like the ``rr.ViewCoordinates`` constants (e.g. ``RIGHT_HAND_Y_UP``)."""
        rr = self._rr
        vc = getattr(rr.ViewCoordinates, name, None) if name.isupper() else None
        if not isinstance(vc, rr.components.ViewCoordinates):
            raise InputError(f"unknown view coordinates {name!r}, expected e.g. 'RIGHT_HAND_Z_UP'")
        self._log(entity_path, rr.ViewCoordinates(xyz=vc))

    def send_blueprint(self, blueprint) -> None:
        """Make ``blueprint`` (a ``rerun.blueprint.Blueprint``) the recording's default layout."""
        if self._closed:
            raise ValueError(f"recording {self.path} is already closed")
        self._stream.send_blueprint(blueprint, make_active=True, make_default=True)

    # --- lifetime --------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Flush, finish the file (footer included) and move it onto ``path``. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._stream.flush()
            self._stream.disconnect()  # drops the file sink: writes the footer, closes the file
        except Exception as e:
            self._finalizer()
            raise FileError(self.path, f"cannot finish the recording: {e}") from e
        self._finalizer.detach()
        if self._group is not None:
            self._group.commit()

    def discard(self) -> None:
        """Abandon the recording: remove the temporary file, leave ``path`` untouched. Idempotent."""
        self._closed = True
        self._finalizer()

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r}{', closed' if self._closed else ''})"


class NullRecording:
    """A recording that records nothing: every method accepts the same arguments and does nothing."""

    enabled = False
    path = None
    closed = False

    def log_points(self, entity_path, points, *, colors=None, radii=None) -> None:
        pass

    def log_mesh(self, entity_path, vertices, faces, *, colors=None) -> None:
        pass

    def log_lines(self, entity_path, starts, ends, *, colors=None) -> None:
        pass

    def log_transform(self, entity_path, transform, *, axis_length=None) -> None:
        pass

    def log_text(self, entity_path, markdown) -> None:
        pass

    def log_view_coordinates(self, entity_path, name="RIGHT_HAND_Z_UP") -> None:
        pass

    def set_time(self, timeline, sequence) -> None:
        pass

    def send_blueprint(self, blueprint) -> None:
        pass

    def close(self) -> None:
        pass

    def discard(self) -> None:
        pass

    def __enter__(self) -> "NullRecording":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        return False

    def __repr__(self) -> str:
        return "NullRecording()"


def open_recording(path, *, staged=False) -> Recording | NullRecording:
    """A :class:`Recording` writing ``path``, or a :class:`NullRecording` if ``path`` is ``None``. ``staged``:
    ``path`` is a temporary file staged by the caller's :class:`rotorreg.files.OutputGroup`, which commits it
    (the recording then writes it directly, without staging a file of its own)."""
    return NullRecording() if path is None else Recording(path, staged=staged)


# --------------------------------------------------------------------------------------------------
# the alignment scene
# --------------------------------------------------------------------------------------------------
_HIST_BINS = 16
_EYE3 = np.eye(3)
_CHUNK = 1 << 20
_SCALE_COLORS = _ramp((np.arange(_HIST_BINS) + 0.5) / _HIST_BINS)
# the colour scale's geometry (see _Pair._scale): its bars' x, the colour bar under them, the numbers under it
_SCALE_BW, _SCALE_HEIGHT = 3.0 / (_HIST_BINS + 1), 1.0
_SCALE_X = (np.arange(_HIST_BINS + 1) + 0.5) * _SCALE_BW
_SCALE_X_LIST = _SCALE_X.tolist()
_SCALE_BAR = np.empty((_HIST_BINS + 1, 2, 2))
_SCALE_BAR[:, :, 0] = _SCALE_X[:, None]
_SCALE_BAR[:, 0, 1], _SCALE_BAR[:, 1, 1] = 0.10, 0.16
_SCALE_POS = np.array([[0.0, 0.32], [0.5 * _HIST_BINS * _SCALE_BW, 0.32], [_HIST_BINS * _SCALE_BW, 0.32],
                       [_SCALE_X[-1], 0.5]])
_SCALE_OUTLIER_COLORS = _pack(np.vstack([_SCALE_COLORS, np.array([OUTLIER_COLOR], dtype=np.uint8)]))
_SCALE_MORE_COLORS = _pack(np.vstack([_SCALE_COLORS, _RAMP[-1:].astype(np.uint8)]))
_LINE_PACKED, _OUTLIER_PACKED = _pack(LINE_COLOR), _pack(OUTLIER_COLOR)


def _ui_radius(points: float) -> list:
    return [-float(points)]  # rerun: a negative radius is in UI points (constant on screen)


def _fmt(v: float) -> str:
    return "%.6g" % v


def _vec(v) -> str:
    return "(" + ", ".join(["%.12g" % x for x in np.asarray(v, dtype=np.float64).tolist()]) + ")"


def _rgb(c) -> str:
    return "rgb(%d, %d, %d)" % tuple(c[:3])


def _residual_magnitudes(transform, src, tgt) -> np.ndarray:
    """``|T(source) − target|`` per pair, in chunks (no full aligned copy of a big scan)."""
    out = np.empty(len(src))
    with np.errstate(invalid="ignore", over="ignore"):
        for a in range(0, len(src), _CHUNK):
            d = transform.apply(src[a:a + _CHUNK]) - tgt[a:a + _CHUNK]
            out[a:a + _CHUNK] = np.sqrt(np.einsum("ij,ij->i", d, d))
    return out


def _diagonal(bounds) -> float:
    if bounds is None:
        return 0.0
    d = bounds[1] - bounds[0]
    return math.sqrt(float(d @ d))                    # np.linalg.norm of a vector, without its overhead


def _apply(P, R, t, s) -> np.ndarray:
    """``s · P Rᵀ + t`` with the arithmetic of :meth:`Transform.apply` (the same bits), in place."""
    with np.errstate(invalid="ignore", over="ignore"):
        A = P @ R.T
        if s != 1.0:
            A *= s
        A += t
    return A


#: :func:`_layer_stats` copies clouds up to this size at once, bigger ones chunk by chunk.
_SMALL_CLOUD = 1 << 16


def _layer_stats(*clouds):
    """``([bounds of each cloud], [centroid of the first two])`` of ``(N, 3)`` clouds of one ``N``: one
    transposed copy, then one reduction per statistic (a reduction down the columns of ``(N, 3)`` is slow).
    Bounds as :func:`_cloud_bounds` (``None`` for no finite point), centroids as :func:`_centroid`."""
    n = len(clouds[0])
    if n > _SMALL_CLOUD:   # the bounds chunk by chunk (the min of the minima), the centroids as _centroid
        chunks = [_layer_stats(*(P[a:a + _SMALL_CLOUD] for P in clouds))[0] for a in range(0, n, _SMALL_CLOUD)]
        return [_merge(*(c[i] for c in chunks)) for i in range(len(clouds))], [_centroid(P) for P in clouds[:2]]
    if n:
        X = np.empty((len(clouds), 3, n))
        for i, P in enumerate(clouds):
            X[i] = P.T
        lo, hi = X.min(axis=2), X.max(axis=2)
        if math.isfinite(float(lo.sum()) + float(hi.sum())):    # else (or on overflow) by cloud
            sums = X[:2].sum(axis=2) / n
            return [(lo[i], hi[i]) for i in range(len(clouds))], [sums[0], sums[1]]
    return [_cloud_bounds(P) for P in clouds], [_centroid(P) for P in clouds[:2]]


def _finite_colors(m: np.ndarray, vmax: float) -> np.ndarray:
    """:func:`residual_colors` of finite float64 magnitudes ``m >= 0``, packed (:func:`_pack`), in fewer passes."""
    if not (vmax > 0 and math.isfinite(vmax)):
        return _pack(residual_colors(m, vmax=vmax))
    u = m / vmax
    np.clip(u, 0.0, 1.0, out=u)
    u *= len(_LUT) - 1
    u += 0.5
    return _LUT32[u.astype(np.intp)]


def _median(a: np.ndarray) -> float:
    """``np.median`` of a 1-D array without NaN, non-empty: one partition."""
    n = len(a)
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    p = np.partition(a, (k - 1, k))
    return float((p[k - 1] + p[k]) / 2.0)


class _Pair:
    """One aligned pair, checked, subsampled and shifted, ready to log (all arrays in the shifted frame).

    With ``place=False`` the pair is only *prepared*: everything that does not depend on the shift (the
    subsampled points, colours, residual histogram, metrics, summary rows), small enough to pickle;
    :meth:`place` then decides the shift (a batch worker prepares, the batch's parent places). ``compact``
    keeps the points as float32 already when the pair's own shift is zero (half the bytes); such a pair
    can then only be placed at shift zero (:meth:`fits`).
    """

    def __init__(self, source, target, transform, *, source_faces=None, target_faces=None, residuals=None,
                 inliers=None, max_lines=2000, max_points=DEFAULT_MAX_POINTS, up="z", shift=None,
                 previous_shift=None, residual_range=None, summary=None, title=None, place=True, compact=False):
        src = np.asarray(source, dtype=np.float64)
        tgt = np.asarray(target, dtype=np.float64)
        if src.ndim != 2 or src.shape[1] != 3 or src.shape != tgt.shape:
            raise InputError(
                f"expected `source` and `target` of the same shape (N, 3), got {src.shape} and {tgt.shape}")
        if int(max_lines) < 0:
            raise InputError(f"expected `max_lines` >= 0, got {max_lines}")
        if int(max_points) < 1:
            raise InputError(f"expected `max_points` >= 1, got {max_points}")
        R, t, s = _single_transform(transform)
        self.up = check_up(up)
        n = self.n = len(src)
        self.subsampled = n > int(max_points)
        A_all = None                                  # T(source) of all points, when it is computed anyway
        if residuals is None:
            cached = getattr(transform, "residuals", None)
            if isinstance(cached, np.ndarray) and cached.shape == (n,):
                mags = np.asarray(cached)
            elif not self.subsampled and n <= _CHUNK and type(transform).apply is Transform.apply:
                A_all = _apply(src, R, t, s)          # Transform.apply's arithmetic: the same residuals
                with np.errstate(invalid="ignore", over="ignore"):
                    d = A_all - tgt
                    mags = np.sqrt(np.einsum("ij,ij->i", d, d))
            else:
                mags = _residual_magnitudes(transform, src, tgt)
        else:
            mags = _magnitudes(residuals)
            if mags.shape != (n,):
                raise InputError(f"expected `residuals` with one entry per point ({n}), "
                                 f"got shape {np.shape(residuals)}")
        if inliers is None:
            inliers = getattr(transform, "inliers", None)
        if inliers is not None:
            inliers = np.asarray(inliers, dtype=bool)
            if inliers.shape != (n,):
                raise InputError(f"expected `inliers` with one entry per point ({n}), got shape {inliers.shape}")
        self.robust = getattr(transform, "robust", None)

        # subsample (the same indices in all layers: they correspond by index)
        idx = _even_subsample(n, int(max_points)) if self.subsampled else None
        pick = (lambda a: a[idx]) if self.subsampled else (lambda a: a)
        S, Q, m = pick(src), pick(tgt), pick(mags)
        self.k = len(S)
        self.faces = []
        for faces, pts in ((source_faces, src), (target_faces, tgt)):
            self.faces.append(None if faces is None or self.subsampled else _faces(faces, len(pts)))
        self.faces_dropped = self.subsampled and (source_faces is not None or target_faces is not None)

        # the bounds, centroids and aligned points (unshifted: the shift is decided by :meth:`place`)
        A = A_all if A_all is not None else _apply(S, R, t, s)
        (sb, tb, ab), (c, cq) = _layer_stats(S, Q, A)
        bounds_st = _merge(sb, tb)
        self._S64, self._Q64, self._A64 = S, Q, A
        self._f32 = None
        if compact and not place and not _shift_for(bounds_st).any():
            self._f32 = self._shifted(np.zeros(3))
            self._S64 = self._Q64 = self._A64 = None
        self._st, self._sb64, self._tb64, self._ab64 = bounds_st, sb, tb, ab

        # residual scale
        size = _diagonal(tb) or _diagonal(bounds_st)
        if residual_range is not None:
            self.vmax, self.range_rule = float(residual_range), "given"
        elif self.robust is not None and self.robust.get("threshold") is not None:
            floor = RESIDUAL_FLOOR_FRACTION * size
            self.vmax = max(float(self.robust["threshold"]), floor)
            self.range_rule = ("the robust inlier threshold" if self.vmax > floor else
                               f"the robust inlier threshold {_fmt(float(self.robust['threshold']))} is below the "
                               f"floor, {RESIDUAL_FLOOR_FRACTION:.2%} of the target's bounding-box diagonal")
        else:
            self.vmax = RESIDUAL_RANGE_FRACTION * size
            self.range_rule = f"{RESIDUAL_RANGE_FRACTION:.0%} of the target's bounding-box diagonal"
        if not (self.vmax >= 0 and np.isfinite(self.vmax)):
            raise InputError(f"expected `residual_range` > 0, got {residual_range}")
        all_finite = mags.dtype == np.float64 and bool(np.isfinite(mags).all())
        # packed colours (_pack)
        self.colors = _finite_colors(m, self.vmax) if all_finite else _pack(residual_colors(m, vmax=self.vmax))
        self.inliers = None if inliers is None else pick(inliers)

        # correspondences: drawn from the source in its own pose to the target
        li = _even_subsample(self.k, int(max_lines))
        self.line_idx = li
        # axes of the source frame at its centroid, and mapped by T
        self._c = c
        self.axis_length = 0.2 * (_diagonal(sb) or 1.0)
        self.offset = cq - c   # source → target, in *before*
        with np.errstate(invalid="ignore", over="ignore"):
            self._c_al64 = s * (R @ c) + t
        self.R, self.t, self.s = R, t, s
        self.size = size
        self.summary, self.title = summary, title
        # what the residuals give (the full arrays are not kept: a prepared pair is sent between processes)
        fin = mags if all_finite else mags[np.isfinite(mags)]
        rmse = getattr(transform, "rmse", None)
        self.rmse = float(np.sqrt(np.mean(fin * fin))) if rmse is None and fin.size else rmse
        self.max = float(fin.max()) if fin.size else None
        self.degeneracy = getattr(transform, "degeneracy", None)
        self.inlier_count = None if inliers is None else int(np.count_nonzero(inliers))
        self.inlier_fraction = None if inliers is None else self.inlier_count / n
        if inliers is None:
            self._hist = self._histogram(fin, None)
        else:   # the histogram of the finite inliers; every outlier in the last bar
            self._hist = self._histogram(fin[inliers if all_finite else inliers[np.isfinite(mags)]],
                                             n - self.inlier_count)
        self._md = self._markdown_rows(transform, fin)
        if place:
            self.place(shift, previous_shift)

    #: The small float64 vectors of a prepared pair (name, size) and its boxes: pickled packed in one array
    #: (each pickled array costs a few microseconds, more than its bytes).
    _VECTORS = (("R", 9), ("t", 3), ("_c", 3), ("_c_al64", 3), ("offset", 3))
    _BOXES = ("_st", "_sb64", "_tb64", "_ab64")

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        if all(name in state for name, _ in self._VECTORS) and all(name in state for name in self._BOXES):
            parts = [np.asarray(state.pop(name), dtype=np.float64).reshape(size) for name, size in self._VECTORS]
            present = []
            for name in self._BOXES:
                b = state.pop(name)
                present.append(b is not None)
                parts += [] if b is None else [b[0], b[1]]
            state["_packed"] = (np.concatenate(parts), tuple(present))
        if isinstance(state.get("line_idx"), np.ndarray):   # _even_subsample(k, its length): made again
            state["line_idx"] = len(state["line_idx"])
        return state

    def __setstate__(self, state) -> None:
        packed = state.pop("_packed", None)
        if isinstance(state.get("line_idx"), int):
            state["line_idx"] = _even_subsample(state["k"], state["line_idx"])
        self.__dict__.update(state)
        if packed is not None:
            flat, present = packed
            i = 0
            for name, size in self._VECTORS:
                v = flat[i:i + size]
                setattr(self, name, v.reshape(3, 3) if size == 9 else v)
                i += size
            for name, there in zip(self._BOXES, present):
                setattr(self, name, (flat[i:i + 3], flat[i + 3:i + 6]) if there else None)
                i += 6 if there else 0

    def place(self, shift=None, previous_shift=None) -> "_Pair":
        """Decide the shift (``shift``, else :func:`global_shift` of the pair kept at ``previous_shift``) and
        make the logged arrays, float32 in the shifted frame. Once; returns ``self``."""
        sh = np.asarray(shift, dtype=np.float64).reshape(3) if shift is not None else \
            _shift_for(self._st, previous_shift)
        if self._f32 is not None and sh.any():
            raise InputError("expected shift zero for a compact prepared pair (see _Pair.fits)")
        self.shift = sh
        self.S, self.Q, self.A = self._f32 if self._f32 is not None else self._shifted(sh)
        boxes = (self._st, self._ab64, self._sb64, self._tb64)
        if sh.any():
            boxes = [None if b is None else (b[0] - sh, b[1] - sh) for b in boxes]
            self.c_src, self.c_al = self._c - sh, self._c_al64 - sh
        else:                                         # x - 0 is x
            self.c_src, self.c_al = self._c, self._c_al64
        self.bounds, self._abounds, self._sb, self._tb = boxes
        del self._S64, self._Q64, self._A64, self._f32
        return self

    def _shifted(self, sh) -> tuple:
        """The three layers in the shifted frame, float32, as one ``(3, k, 3)`` array (one array to pickle)."""
        out = np.empty((3,) + self._S64.shape, dtype=np.float32)
        with np.errstate(over="ignore", invalid="ignore"):
            for i, X in enumerate((self._S64, self._Q64, self._A64)):
                if sh.any():
                    np.subtract(X, sh, out=out[i], casting="same_kind")
                else:                                 # x - 0 is x: only the cast
                    out[i] = X
        return out

    def fits(self, previous_shift=None) -> bool:
        """True when :meth:`place` can place the pair (not placed yet) after a pair with ``previous_shift``."""
        if hasattr(self, "shift"):
            return False
        return self._f32 is None or not _shift_for(self._st, previous_shift).any()

    # --- logging ---------------------------------------------------------------------------
    def fields(self) -> list:
        """``[(entity_path, archetype name, {field: array})]`` of the scene (``scene`` itself excepted).

        Every value has one entry per instance (a single entry is a splat), so that a batch can
        concatenate many pairs into columns.
        """
        ui = _ui_radius
        out = []
        for path, P, faces, color in (("scene/source", self.S, self.faces[0], SOURCE_COLOR),
                                      ("scene/target", self.Q, self.faces[1], TARGET_COLOR)):
            if faces is not None:
                out.append((path, "Mesh3D", {"vertex_positions": P, "triangle_indices": faces,
                                             "vertex_normals": _vertex_normals(P, faces), "albedo_factor": [color]}))
            else:
                out.append((path, "Points3D", {"positions": P, "colors": [color], "radii": ui(2.0)}))
        if self.inliers is None:
            out.append(("scene/aligned", "Points3D", {"positions": self.A, "colors": self.colors, "radii": ui(2.0)}))
        else:
            ok = self.inliers
            out.append(("scene/aligned/inliers", "Points3D", {"positions": self.A[ok], "colors": self.colors[ok],
                                                              "radii": ui(2.0)}))
            out.append(("scene/aligned/outliers", "Points3D", {"positions": self.A[~ok], "colors": [OUTLIER_COLOR],
                                                               "radii": ui(3.0)}))
        li = self.line_idx
        if len(li):
            lines = np.empty((len(li), 2, 3), dtype=self.S.dtype)
            lines[:, 0], lines[:, 1] = self.S[li], self.Q[li]
            if self.inliers is None:
                colors = _LINE_PACKED
            else:
                colors = np.where(self.inliers[li], _LINE_PACKED, _OUTLIER_PACKED)
            out.append(("scene/correspondences", "LineStrips3D", {"strips": lines, "colors": colors,
                                                                  "radii": ui(0.5)}))
        L = self.axis_length
        M = self.s * self.R * L
        origins = np.empty((2, 3, 3))
        origins[0], origins[1] = self.c_src, self.c_al
        out.append(("scene/axes/source", "Arrows3D", {"origins": origins[0], "vectors": _EYE3 * L,
                                                      "colors": _AXIS_COLORS, "labels": ["x", "y", "z"]}))
        out.append(("scene/axes/aligned", "Arrows3D", {"origins": origins[1], "vectors": M.T,
                                                       "colors": _AXIS_COLORS, "labels": ["T x", "T y", "T z"]}))
        out += self._labels()
        out += self._scale()
        out.append(("summary", "TextDocument", {"text": [self.markdown()], "media_type": ["text/markdown"]}))
        return out

    def log(self, rec) -> dict:
        """Log the whole scene (statically, or at the recording's time); returns ``{path: {archetype names}}``."""
        rr = rec._rr
        rec._log("scene", rr.ViewCoordinates(xyz=getattr(rr.ViewCoordinates, _UP_VIEW[self.up])),
                 rr.Transform3D(translation=self.shift))
        kinds: dict = {}
        for path, arch, fields in self.fields():
            rec._log(path, getattr(rr, arch)(**fields))
            kinds.setdefault(path, set()).add(arch)
        return kinds

    def _labels(self):
        """The layer names, written in their colours just above each layer."""
        k = "xyz".index(self.up[-1])
        sign = -1.0 if self.up.startswith("-") else 1.0
        lift = 0.08 * (_diagonal(self.bounds) or 1.0)

        def top(b):  # above the middle of a layer's bounding box (along up: half its height, and the lift)
            if b is None:
                return [0.0, 0.0, 0.0]
            lo, hi = b[0].tolist(), b[1].tolist()
            p = [(a + z) / 2 for a, z in zip(lo, hi)]
            p[k] += sign * ((hi[k] - lo[k]) / 2 + lift)
            return p

        al = "aligned (colour = residual)" if self.inliers is None else "aligned inliers / outliers (magenta)"
        pt = {"radii": _ui_radius(4.0), "show_labels": [True]}
        return [("scene/labels/before", "Points3D", {"positions": np.array([top(self._sb), top(self._tb)]),
                                                     "labels": ["source", "target"],
                                                     "colors": [SOURCE_COLOR, TARGET_COLOR], **pt}),
                ("scene/labels/after", "Points3D", {"positions": np.array([top(self._abounds)]), "labels": [al],
                                                    "colors": [ALIGNED_COLOR], **pt})]

    def _histogram(self, m, outliers) -> tuple:
        """``([count per bin and the last bar's], outliers?)`` of the colour scale (:meth:`_scale`).

        ``m``: the finite residuals to count (of the inliers, with ``outliers`` the number of outliers, all
        counted in the last bar; else the last bar counts those above the scale).
        """
        nb, vmax = _HIST_BINS, self.vmax
        over = int(np.count_nonzero(m > vmax)) if outliers is None else outliers
        counts = np.empty(nb + 1, dtype=np.int64)
        if vmax > 0:  # bincount: several times faster than np.histogram on small pairs
            b = (m[m <= vmax] * (nb / vmax)).astype(np.intp)
            np.minimum(b, nb - 1, out=b)
            counts[:nb] = np.bincount(b, minlength=nb)
        else:
            counts[:nb] = 0
            counts[0] = len(m) - over
        counts[nb] = over
        return counts.tolist(), outliers is not None

    def _scale(self):
        """The colour scale: a histogram of residuals, bars in the colours of the aligned points, with numbers."""
        vmax = self.vmax
        counts, outliers = self._hist
        colors, over_label = (_SCALE_OUTLIER_COLORS, "outliers") if outliers else (_SCALE_MORE_COLORS, "more")
        # in floats: a few numbers per pair, cheaper than numpy calls (the same IEEE operations)
        nz = [i for i, c in enumerate(counts) if c]
        most = max(1, max(counts))
        bars = [(_SCALE_X_LIST[i], counts[i] / most * _SCALE_HEIGHT) for i in nz]
        # the colour bar under the baseline (constant), then the bars (y points down in 2D views)
        heights = np.array([[[x, 0.0], [x, -max(h, 0.01)]] for x, h in bars]).reshape(-1, 2, 2)
        bar = np.concatenate([_SCALE_BAR, heights])
        pos = np.concatenate([_SCALE_POS, np.array([[x, -h - 0.08] for x, h in bars]).reshape(-1, 2)])
        labels = ["%.3g" % (v * vmax) for v in (0.0, 0.5, 1.0)] + [over_label] + [str(counts[i]) for i in nz]
        return [("residuals/bars", "LineStrips2D", {"strips": bar, "colors": np.concatenate([colors, colors[nz]]),
                                                    "radii": [0.42 * _SCALE_BW]}),
                ("residuals/labels", "Points2D", {"positions": pos, "labels": labels, "colors": [(200, 200, 200)],
                                                  "radii": [0.01], "show_labels": [True]})]

    def _markdown_rows(self, T, fin) -> tuple:
        """The summary rows before and after the shift's (which :meth:`markdown` adds), as ``(head, tail)``."""
        quaternion = T.quaternion
        w, x, y, z = (float(v) for v in np.asarray(quaternion, dtype=np.float64).reshape(4))
        v = math.sqrt(x * x + y * y + z * z)           # Transform.axis_angle, in floats
        angle = 2.0 * math.atan2(v, w)
        axis = (x / v, y / v, z / v) if v > 0 else (1.0, 0.0, 0.0)
        rows = [
            ("source", f"blue {_rgb(SOURCE_COLOR)}, in its own pose (*before*)"),
            ("target", f"orange {_rgb(TARGET_COLOR)}; dimmed under the aligned points in *after*"),
            ("aligned", f"T(source), coloured by residual: teal 0 → yellow ≥ {_fmt(self.vmax)}"
             + ("; outliers magenta" if self.inliers is not None else "")),
        ]
        rmse = self.rmse
        before = getattr(T, "rmse_before", None)
        rows.append(("rmse", (f"before {_fmt(before)} → " if before is not None else "")
                     + (f"after **{_fmt(rmse)}**" if rmse is not None else "n/a")))
        if fin.size:
            rows.append(("residual max / median", f"{_fmt(self.max)} / {_fmt(_median(fin))}"))
        g = getattr(T, "degeneracy", None)
        if g is not None:
            ok = bool(getattr(T, "well_determined", True))
            rows.append(("degeneracy g_H", f"{float(g):.4g} ({'well determined' if ok else '**ILL-DETERMINED**'})"))
        if self.inlier_count is not None:
            k = self.inlier_count
            rob = self.robust or {}
            rows.append(("inliers", f"{k} of {self.n}" + (f" ({rob['kernel']}, threshold {_fmt(rob['threshold'])})"
                                                          if rob.get("kernel") else "")))
        tail = [
            ("rotation", f"{math.degrees(float(angle)):.9g}° about {_vec(axis)}"),
            ("quaternion w x y z", _vec(quaternion)),
            ("translation", _vec(self.t)),
            ("scale", "%.12g" % self.s),
        ]
        tail.append(("colour scale", f"0 … {_fmt(self.vmax)} ({self.range_rule})"))
        tail.append(("up axis", f"+{self.up}" if not self.up.startswith("-") else self.up))
        logged = f"{self.k} of {self.n} per layer" + (" (evenly subsampled)" if self.subsampled else "")
        if self.faces_dropped:
            logged += "; meshes shown as points"
        tail.append(("points logged", logged))
        tail.append(("correspondences drawn", f"{len(self.line_idx)} of {self.n}"))
        return rows, tail

    def markdown(self) -> str:
        head, tail = self._md
        rows = ([("pair", str(self.title))] if self.title else []) + head
        rows.append(("shift", ("none" if not self.shift.any() else
                               f"{_vec(self.shift)}: the viewer's coordinates + shift = true coordinates")))
        text = "| | |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows + tail)
        if self.summary:
            text += "\n\n" + str(self.summary)
        return text

    def info(self) -> dict:
        return {"shift": self.shift.copy(), "residual_range": self.vmax, "up": self.up, "points_logged": self.k,
                "points": self.n, "subsampled": self.subsampled}


def _eye(rrb, bounds, up: str, offset):
    """A camera framing ``bounds`` from above the side, source on the left and target on the right."""
    lo, hi = bounds
    centre = (lo + hi) / 2.0
    radius = max(float(np.linalg.norm(hi - lo)) / 2.0, 1e-9)
    u = _up_vector(up)
    d = np.asarray(offset, dtype=np.float64) - u * float(np.dot(offset, u))
    if np.linalg.norm(d) <= 1e-6 * radius:           # no offset: look along the axis after up
        d = np.roll(np.abs(u), 1)
    h = np.cross(d / np.linalg.norm(d), u)
    el = math.radians(25.0)
    e = math.cos(el) * h + math.sin(el) * u
    return rrb.EyeControls3D(position=centre + 2.0 * radius * e, look_target=centre, eye_up=u)


def _blueprint(rec, *, bounds, up, offset, kinds, batch=False):
    """Before | after (one camera), and the summary, the colour scale (and, for a batch, the metrics) below."""
    import rerun.blueprint as rrb

    rr = rec._rr
    eye = _eye(rrb, bounds, up, offset) if bounds is not None else None
    dim = []
    if "Mesh3D" in kinds.get("scene/target", ()):
        dim.append(rr.Mesh3D.from_fields(albedo_factor=TARGET_DIM_COLOR))
    if "Points3D" in kinds.get("scene/target", ()):
        dim.append(rr.Points3D.from_fields(colors=TARGET_DIM_COLOR, radii=rr.Radius.ui_points(1.25)))
    before = rrb.Spatial3DView(origin="scene", name="before: source (blue), target (orange)", eye_controls=eye,
                               contents=["+ $origin/source", "+ $origin/target", "+ $origin/correspondences",
                                         "+ $origin/axes/source", "+ $origin/labels/before"])
    after = rrb.Spatial3DView(origin="scene", name="after: aligned (by residual) over the target (dimmed)",
                              eye_controls=eye, overrides={"scene/target": dim} if dim else None,
                              contents=["+ $origin/target", "+ $origin/aligned/**", "+ $origin/axes/aligned",
                                        "+ $origin/labels/after"])
    summary = rrb.TextDocumentView(origin="summary", name="summary")
    scale = rrb.Spatial2DView(origin="residuals", name="residuals |T(source) − target| (data units)",
                              visual_bounds=rrb.VisualBounds2D(x_range=[-0.25, 3.25], y_range=[-1.25, 0.6]))
    bottom = [summary, scale]
    if batch:
        bottom.append(rrb.Vertical(
            rrb.TimeSeriesView(origin="metrics", contents=["+ $origin/rmse", "+ $origin/max"], name="rmse, max"),
            rrb.TimeSeriesView(origin="metrics", contents="+ $origin/degeneracy", name="degeneracy g_H"),
            rrb.TimeSeriesView(origin="metrics", contents="+ $origin/inlier_fraction", name="inlier fraction")))
    layout = rrb.Vertical(rrb.Horizontal(before, after),
                          rrb.Horizontal(*bottom, column_shares=[3, 2, 2][:len(bottom)]), row_shares=[3, 2])
    return rrb.Blueprint(layout, rrb.BlueprintPanel(state="expanded"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed"))


def log_alignment(rec, source, target, transform, *, source_faces=None, target_faces=None, residuals=None,
                  inliers=None, max_lines=400, max_points=DEFAULT_MAX_POINTS, up="z", shift=None,
                  residual_range=None, summary=None):
    """Log a source/target pair and the transform aligning them, with the default layout (module docstring).

    ``source`` and ``target`` are ``(N, 3)`` and correspond by index. With ``source_faces`` /
    ``target_faces`` ``(M, 3)`` they are logged as meshes, else as point clouds. ``residuals``
    (``(N,)`` magnitudes or ``(N, 3)`` vectors) colour the aligned source; by default they are
    ``|T(source) − target|``. ``inliers`` ``(N,)`` bool (default: ``transform.inliers`` of a robust
    :class:`~rotorreg.Registration`) splits the aligned points into inliers and outliers.

    At most ``max_points`` points per layer and ``max_lines`` correspondences are logged, evenly
    subsampled by index (deterministic; meshes become points when subsampled). ``up`` is one of
    :data:`UP_AXES`. ``shift`` (default :func:`global_shift`) is subtracted from every coordinate
    and logged as the ``scene`` transform. The residual colours run from 0 to ``residual_range``
    (default: the robust inlier threshold, else :data:`RESIDUAL_RANGE_FRACTION` of the target's
    bounding-box diagonal). ``summary`` is markdown appended to the summary table.
    Returns ``{"shift", "residual_range", "up", "points_logged", "points", "subsampled"}`` (``None``
    for a :class:`NullRecording`).
    """
    if not rec.enabled:
        return None
    pair = _Pair(source, target, transform, source_faces=source_faces, target_faces=target_faces,
                 residuals=residuals, inliers=inliers, max_lines=max_lines, max_points=max_points, up=up,
                 shift=shift, residual_range=residual_range, summary=summary)
    kinds = pair.log(rec)
    rec.send_blueprint(_blueprint(rec, bounds=pair.bounds, up=pair.up, offset=pair.offset, kinds=kinds))
    return pair.info()


# --------------------------------------------------------------------------------------------------
# many pairs in one recording
# --------------------------------------------------------------------------------------------------
#: Largest number of points logged per layer and pair in a :class:`BatchRecording`.
BATCH_MAX_POINTS = 50_000
_METRICS = (("rmse", (31, 119, 180)), ("max", (255, 127, 14)), ("degeneracy", (44, 160, 44)),
            ("inlier_fraction", (214, 39, 40)))


def prepare_batch_pair(source, target, transform, *, max_points=BATCH_MAX_POINTS, max_lines=100, up="z",
                       compact=False, **kw):
    """A pair prepared for :meth:`BatchRecording.log_prepared` (in any process; rerun is not needed).

    ``max_points`` and ``max_lines`` must be the recording's; the other arguments are those of
    :meth:`BatchRecording.log_pair`. The result holds the subsampled points (float64, before the
    batch's shift), their colours, the residual histogram and the metrics: a few arrays of at most
    ``max_points`` rows, cheap to pickle. ``compact``: the points as float32 when the pair needs no shift
    of its own; the recording then logs it only if the batch's shift is zero there (:meth:`BatchRecording.fits`).
    """
    pair = _Pair(source, target, transform, max_lines=max_lines, max_points=max_points, up=up, place=False,
                 compact=compact, **kw)
    pair.max_points, pair.max_lines = int(max_points), int(max_lines)
    return pair


#: Fields every pair of a batch logs with the same value: logged once, static, instead of at every step.
#: (Rerun: static data of a component hides its data on the timeline, so none of these is ever temporal.)
_BATCH_STATIC = {
    ("scene/source", "Points3D"): ("colors", "radii"), ("scene/source", "Mesh3D"): ("albedo_factor",),
    ("scene/target", "Points3D"): ("colors", "radii"), ("scene/target", "Mesh3D"): ("albedo_factor",),
    ("scene/aligned", "Points3D"): ("radii",), ("scene/aligned/inliers", "Points3D"): ("radii",),
    ("scene/aligned/outliers", "Points3D"): ("colors", "radii"), ("scene/correspondences", "LineStrips3D"): ("radii",),
    ("scene/axes/source", "Arrows3D"): ("colors", "labels"), ("scene/axes/aligned", "Arrows3D"): ("colors", "labels"),
    ("scene/labels/before", "Points3D"): ("radii", "show_labels"),
    ("scene/labels/after", "Points3D"): ("radii", "show_labels"),
    ("residuals/bars", "LineStrips2D"): ("radii",), ("residuals/labels", "Points2D"): ("radii", "show_labels"),
    ("summary", "TextDocument"): ("media_type",),
}


def _arrow_segments(rr, strips: np.ndarray):
    """``(n, 2, 3)`` (or ``(n, 2, 2)``) two-point line strips as the Arrow array of rerun's ``LineStrip3D`` (or
    ``LineStrip2D``), without rerun's loop per strip."""
    import pyarrow as pa

    batch = rr.components.LineStrip3DBatch if strips.shape[-1] == 3 else rr.components.LineStrip2DBatch
    kind = batch._ARROW_DATATYPE
    flat = pa.array(np.ascontiguousarray(strips, dtype=np.float32).reshape(-1), type=pa.float32())
    points = pa.FixedSizeListArray.from_arrays(flat, type=kind.value_type)
    offsets = pa.array(np.arange(0, 2 * len(strips) + 1, 2, dtype=np.int32))
    return pa.ListArray.from_arrays(offsets, points, type=kind)


class BatchRecording(_ClosedOnExit):
    """One recording of many aligned pairs: one step per pair on the ``pair`` timeline.

    Each :meth:`log_pair` logs the same scene as :func:`log_alignment` at ``pair = step`` (a layer
    a pair lacks is empty at that step, so scrubbing never shows a stale layer) and the pair's
    metrics (``metrics/rmse``, ``metrics/max``, ``metrics/degeneracy``, ``metrics/inlier_fraction``)
    as time series, so bad pairs stand out in the plots. :meth:`log_failure` records a pair that
    could not be aligned. :meth:`close` writes the layout (the views of :func:`log_alignment` plus
    the metric plots; the camera frames every pair) and moves the file onto ``path``.

    Pairs are buffered and written as columns (``send_columns``) every ``flush_rows`` pairs, so that
    :meth:`close` has little left to write: a pair costs a fraction of a millisecond, not a dozen log
    calls. Within a *segment* (the steps between changes of the scene transform, or ~``flush_bytes`` of
    data) every field any pair of the segment has is written for each of its steps (empty where a pair
    lacks it), so the recording does not depend on ``flush_rows``. Steps
    should increase. A pair keeps the previous pair's shift while its coordinates stay within 10×
    its extent of it (see :func:`global_shift`). ``up`` is the default up axis; a pair may give its own.
    """

    enabled = True

    def __init__(self, path, *, up="z", max_points=BATCH_MAX_POINTS, max_lines=100, timeline="pair",
                 flush_bytes=64 << 20, flush_rows=128):
        self.up = check_up(up)
        if int(max_points) < 1:
            raise InputError(f"expected `max_points` >= 1, got {max_points}")
        if int(max_lines) < 0:
            raise InputError(f"expected `max_lines` >= 0, got {max_lines}")
        self.max_points, self.max_lines, self.timeline = int(max_points), int(max_lines), str(timeline)
        self._flush_bytes, self._flush_rows = int(flush_bytes), max(1, int(flush_rows))
        self._segment: list = []    # the steps of the current segment already written
        self._sent: dict = {}       # (path, archetype) -> the field names written in the current segment
        self._rec = Recording(path)
        self.path = self._rec.path
        self._rr = self._rec._rr
        self._shift = None
        self._scene = None          # the (up, shift) last logged at `scene`
        self._known: dict = {}      # (path, archetype) -> field names ever logged
        self._static: set = set()   # ((path, archetype), field) logged static (_BATCH_STATIC)
        self._buf: dict = {}        # (path, archetype) -> {field: [(row, value)]}
        self._steps: list = []
        self._bytes = 0
        self._lo = self._hi = None
        self._offset = np.zeros(3)
        self.pairs = 0
        rr = self._rr
        for name, color in _METRICS:
            self._rec._log(f"metrics/{name}", rr.SeriesLines(colors=color, names=name),
                           rr.SeriesPoints(colors=color, names=name, marker_sizes=3.0))

    @property
    def closed(self) -> bool:
        return self._rec.closed

    def _add(self, step, entries) -> None:
        """Buffer ``[(path, archetype, {field: value})]`` as the row of ``step``."""
        if self._rec.closed:
            raise ValueError(f"recording {self.path} is already closed")
        row = len(self._steps)
        self._steps.append(int(step))
        nbytes = 0
        for path, arch, fields in entries:
            key = (path, arch)
            buf = self._buf.get(key)
            if buf is None:
                buf = self._buf[key] = {}
            names = self._known.get(key)
            if names is None:
                names = self._known[key] = set()
            static = _BATCH_STATIC.get(key, ())
            for name, value in fields.items():
                if name in static:
                    if (key, name) not in self._static:
                        self._static.add((key, name))
                        self._rec._stream.log(path, getattr(self._rr, arch).from_fields(**{name: value}),
                                              static=True, strict=True)
                    continue
                rows = buf.get(name)
                if rows is None:
                    rows = buf[name] = []
                    names.add(name)
                rows.append((row, value))
                nbytes += value.nbytes if type(value) is np.ndarray else 64
        self._bytes += nbytes
        self.pairs += 1
        if self._bytes > self._flush_bytes:
            self._flush()
        elif len(self._steps) >= self._flush_rows:
            self._flush(end=False)

    def _flush(self, end=True) -> None:
        """Write the buffered rows: one ``send_columns`` per entity and archetype (empty where a row lacks it).

        ``end``: the segment ends here. Otherwise the steps written stay in the segment: a field that
        first appears later in it is written empty at those steps then (as if all were written at once).
        """
        if self._steps:
            self._send_rows()
        if end:
            self._segment, self._sent = [], {}

    def _send_rows(self) -> None:
        rr = self._rr
        steps = self._steps
        index = [rr.TimeColumn(self.timeline, sequence=steps)]
        segment = [rr.TimeColumn(self.timeline, sequence=self._segment)] if self._segment else None
        for (path, arch), names in self._known.items():
            if not names:                                  # every field static
                continue
            buf = self._buf.get((path, arch), {})
            sent = self._sent.setdefault((path, arch), set())
            if segment is not None and names - sent:      # new in this segment: empty at its earlier steps
                empty = np.zeros(len(self._segment), dtype=np.int64)
                cols = [c for name in sorted(names - sent)
                        for c in getattr(rr, arch).columns(**{name: []}).partition(empty)]
                rr.send_columns(path, indexes=segment, columns=cols, recording=self._rec._stream, strict=True)
            sent.update(names)
            columns = []
            for name in sorted(names):
                rows = buf.get(name, [])
                lengths = np.zeros(len(steps), dtype=np.int64)
                lengths[[r for r, _ in rows]] = [len(v) for _, v in rows]
                values = [v for _, v in rows if len(v)]
                if values and isinstance(values[0], np.ndarray):
                    data = np.concatenate([np.asarray(v) for v in values])
                    if name == "strips":             # rerun loops over the strips in Python
                        data = _arrow_segments(rr, data)
                else:
                    data = [x for v in values for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
                # from_fields, not columns(): columns() partitions a point column per point first (several
                # passes over it), only to be partitioned again by pair here
                columns += [b.partition(lengths)
                            for b in getattr(rr, arch).from_fields(**{name: data}).as_component_batches()]
            rr.send_columns(path, indexes=index, columns=columns, recording=self._rec._stream, strict=True)
        self._segment += steps
        self._buf, self._steps, self._bytes = {}, [], 0

    def log_pair(self, step, pair_id, source, target, transform, *, source_faces=None, target_faces=None,
                 residuals=None, inliers=None, up=None, summary=None) -> dict:
        """Log one aligned pair at ``pair = step`` (an int); ``pair_id`` names it in the summary.

        The other arguments are as for :func:`log_alignment`. Returns the same dict.
        """
        pair = self.prepare(source, target, transform, source_faces=source_faces, target_faces=target_faces,
                            residuals=residuals, inliers=inliers, up=up, summary=summary)
        return self.log_prepared(step, pair_id, pair)

    def prepare(self, source, target, transform, *, source_faces=None, target_faces=None, residuals=None,
                inliers=None, up=None, summary=None):
        """The part of :meth:`log_pair` that does not depend on the other pairs (an opaque, picklable object).

        A worker process can prepare a pair where its arrays are loaded, and the process owning the
        recording log it with :meth:`log_prepared`; see :func:`prepare_batch_pair` (no recording needed).
        """
        return prepare_batch_pair(source, target, transform, source_faces=source_faces, target_faces=target_faces,
                                  residuals=residuals, inliers=inliers, up=self.up if up is None else up,
                                  summary=summary, max_points=self.max_points, max_lines=self.max_lines)

    def fits(self, pair) -> bool:
        """True when :meth:`log_prepared` can log ``pair`` next (False: a compact pair where the shift is not zero)."""
        return pair.fits(self._shift)

    def log_prepared(self, step, pair_id, pair) -> dict:
        """Log a pair of :meth:`prepare` (or :func:`prepare_batch_pair` with this recording's ``max_points``
        and ``max_lines``) at ``pair = step``; the same as :meth:`log_pair`. Returns the same dict."""
        if not isinstance(pair, _Pair) or hasattr(pair, "shift"):
            raise InputError("expected a pair prepared by BatchRecording.prepare, not yet logged")
        if (pair.max_points, pair.max_lines) != (self.max_points, self.max_lines):
            raise InputError(f"expected a pair prepared with max_points={self.max_points}, max_lines={self.max_lines}"
                             f", got {pair.max_points}, {pair.max_lines}")
        pair.title = f"{pair_id} (step {int(step)})"
        pair.place(previous_shift=self._shift)
        self._shift = pair.shift
        if self._scene is None or self._scene[0] != pair.up or not np.array_equal(self._scene[1], pair.shift):
            self._flush()  # the scene transform changes from this step on
            rr = self._rr
            self._rec.set_time(self.timeline, int(step))
            self._rec._log("scene", rr.ViewCoordinates(xyz=getattr(rr.ViewCoordinates, _UP_VIEW[pair.up])),
                           rr.Transform3D(translation=pair.shift))
            self._scene = (pair.up, pair.shift)
        entries = pair.fields()
        metrics = {"rmse": pair.rmse, "max": pair.max, "degeneracy": pair.degeneracy,
                   "inlier_fraction": pair.inlier_fraction}
        entries += [(f"metrics/{k}", "Scalars", {"scalars": [float(v)]}) for k, v in metrics.items() if v is not None]
        self._add(step, entries)
        if pair.bounds is not None:
            lo, hi = pair.bounds
            self._lo = lo if self._lo is None else np.minimum(self._lo, lo)
            self._hi = hi if self._hi is None else np.maximum(self._hi, hi)
            if all(map(math.isfinite, pair.offset.tolist())):
                self._offset = self._offset + pair.offset
        return pair.info()

    def log_failure(self, step, pair_id, message) -> None:
        """Record a pair that failed at ``pair = step``: its layers empty, ``FAILED`` and the message written
        in red in both views (where the camera looks: the middle of the pairs so far), the colour scale
        and the summary."""
        text = f"| | |\n|---|---|\n| pair | {pair_id} (step {int(step)}) |\n| **failed** | {message} |"
        short = " ".join(str(message).split())
        short = short if len(short) <= 90 else short[:89] + "…"
        label = f"pair {pair_id} FAILED: {short}"
        where = np.zeros((1, 3)) if self._lo is None else ((self._lo + self._hi) / 2.0)[None, :]
        pt = {"positions": where, "labels": [label], "colors": [FAILED_COLOR], "radii": _ui_radius(4.0),
              "show_labels": [True]}
        self._add(step, [("summary", "TextDocument", {"text": [text], "media_type": ["text/markdown"]}),
                         ("scene/labels/before", "Points3D", pt), ("scene/labels/after", "Points3D", pt),
                         ("residuals/labels", "Points2D", {"positions": np.array([[1.5, -0.5]]),
                                                           "labels": ["failed: no residuals"],
                                                           "colors": [FAILED_COLOR], "radii": [0.01],
                                                           "show_labels": [True]})])

    def close(self) -> None:
        """Write the buffered pairs and the layout, finish the file and move it onto ``path``. Idempotent."""
        if self._rec.closed:
            return
        try:
            self._flush()
            bounds = None if self._lo is None else (self._lo, self._hi)
            kinds: dict = {}
            for path, arch in self._known:
                kinds.setdefault(path, set()).add(arch)
            self._rec.send_blueprint(_blueprint(self._rec, bounds=bounds, up=self.up, offset=self._offset,
                                                kinds=kinds, batch=True))
        except BaseException:
            self._rec.discard()
            raise
        self._rec.close()

    def discard(self) -> None:
        """Abandon the recording: remove the temporary file, leave ``path`` untouched. Idempotent."""
        self._rec.discard()

    def __repr__(self) -> str:
        return f"BatchRecording({str(self.path)!r}, {self.pairs} pairs{', closed' if self.closed else ''})"
