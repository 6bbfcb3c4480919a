"""Log an alignment to an offline Rerun recording (``.rrd`` file) for inspection in the Rerun viewer.

Nothing here spawns a viewer or opens a network connection: a :class:`Recording` owns its own
``rerun.RecordingStream("rotorreg", ...)`` that saves to a temporary file next to ``path``; the
file is moved onto ``path`` atomically by :meth:`Recording.close`, so a failed run never leaves a
half-written recording and never clobbers an existing one. Open the result with ``rerun FILE.rrd``.

Algorithm code never branches on "is a recording on": it receives either a :class:`Recording`
or a :class:`NullRecording` (same methods, all doing nothing) from :func:`open_recording`.

``rerun`` is imported only when a real recording is opened, so ``import rotorreg.recording`` stays
cheap. Written against rerun-sdk 0.41.

Entities written by :func:`log_alignment` (all static, i.e. on every timeline):

==========================  ==================================================================
``world``                   ``ViewCoordinates`` (right-handed, Z up)
``world/source``            the source before alignment, grey-blue (``Points3D`` or ``Mesh3D``)
``world/target``            the target, orange (``Points3D`` or ``Mesh3D``)
``world/aligned``           ``transform.apply(source)``, coloured by residual magnitude
``world/correspondences``   ``LineStrips3D`` from aligned source points to their target points
``world/transform``         ``Transform3D`` plus ``TransformAxes3D`` (the source frame's axes)
``summary``                 ``TextDocument`` (markdown), if a summary is given
==========================  ==================================================================
"""

from __future__ import annotations

import os
import uuid
import weakref
from pathlib import Path

import numpy as np

from .errors import DependencyError, FileError, InputError

__all__ = [
    "Recording",
    "NullRecording",
    "open_recording",
    "log_alignment",
    "residual_colors",
    "SOURCE_COLOR",
    "TARGET_COLOR",
    "LINE_COLOR",
    "NAN_COLOR",
]

APPLICATION_ID = "rotorreg"
_INSTALL_HINT = "install it with `pip install 'rerun-sdk>=0.41,<0.42'`"

SOURCE_COLOR = (122, 143, 178)   # grey-blue: the source before alignment
TARGET_COLOR = (255, 140, 26)    # orange: the target
LINE_COLOR = (160, 160, 160)     # correspondences
NAN_COLOR = (255, 0, 255)        # residuals that are NaN (stands out against the viridis ramp)

# Nine stops of matplotlib's viridis (perceptually uniform, colour-blind friendly), sRGB 0-255.
_VIRIDIS = np.array(
    [
        [68, 1, 84],
        [72, 40, 120],
        [62, 74, 137],
        [49, 104, 142],
        [38, 130, 142],
        [31, 158, 137],
        [53, 183, 121],
        [110, 206, 88],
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
        for k in range(3):
            np.add.at(normals, faces[:, k].astype(np.intp), fn)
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
# colour map
# --------------------------------------------------------------------------------------------------
def residual_colors(residuals, *, vmax=None) -> np.ndarray:
    """``(N, 3)`` uint8 viridis colours of residual magnitudes (dark purple = 0, yellow = ``vmax``).

    ``residuals`` is ``(N,)`` (magnitudes, the absolute value is used) or ``(N, 3)`` (vectors,
    their Euclidean norm is used). ``vmax`` defaults to the 99th percentile of the finite
    magnitudes, so a few outliers do not flatten the ramp; larger values (and ``+inf``) saturate.
    All-zero residuals are all dark purple; NaN residuals get :data:`NAN_COLOR`.
    """
    r = np.asarray(residuals, dtype=np.float64)
    if r.ndim == 2 and r.shape[1] == 3:
        m = np.sqrt(np.sum(r * r, axis=1)) if r.size else np.zeros(r.shape[0])
    elif r.ndim == 1:
        m = np.abs(r)
    else:
        raise InputError(f"expected `residuals` to have shape (N,) or (N, 3), got {r.shape}")
    nan = np.isnan(m)
    finite = m[np.isfinite(m)]
    if vmax is None:
        vmax = float(np.percentile(finite, 99.0)) if finite.size else 0.0
        if not vmax > 0 and finite.size:
            vmax = float(finite.max())
    vmax = float(vmax)
    if vmax > 0 and np.isfinite(vmax):
        u = np.clip(np.where(nan, 0.0, m) / vmax, 0.0, 1.0)
    else:  # all zero (or nothing finite): everything at the bottom of the ramp
        u = np.where(np.isposinf(m), 1.0, 0.0)
    x = u * (len(_VIRIDIS) - 1)
    i = np.minimum(x.astype(np.intp), len(_VIRIDIS) - 2)
    w = (x - i)[:, None]
    rgb = _VIRIDIS[i] * (1.0 - w) + _VIRIDIS[i + 1] * w
    out = np.round(rgb).astype(np.uint8)
    out[nan] = NAN_COLOR
    return out


def _even_subsample(n: int, k: int) -> np.ndarray:
    """``k`` indices out of ``range(n)``, evenly spread, strictly increasing, starting at 0."""
    k = max(0, min(n, k))
    return (np.arange(k, dtype=np.int64) * n) // k if k else np.zeros(0, dtype=np.int64)


# --------------------------------------------------------------------------------------------------
# recordings
# --------------------------------------------------------------------------------------------------
def _abandon(stream, tmp_path: str) -> None:
    """Close the file sink and remove the temporary file (also run if a Recording is never closed)."""
    try:
        stream.disconnect()
    except Exception:  # pragma: no cover - best effort during cleanup / interpreter shutdown
        pass
    try:
        os.unlink(tmp_path)
    except FileNotFoundError:
        pass
    except OSError:  # pragma: no cover
        pass


class Recording:
    """A Rerun recording written to ``path`` (``.rrd``) when closed.

    Data goes to a temporary file in the same directory; :meth:`close` finishes it and moves it
    onto ``path`` atomically (``os.replace``). Used as a context manager, an exception inside the
    ``with`` block discards the temporary file and leaves an existing ``path`` untouched.
    All ``log_*`` data is logged static (a single snapshot, no timeline).

    Raises :class:`~rotorreg.errors.DependencyError` if ``rerun`` cannot be imported and
    :class:`~rotorreg.errors.FileError` if the file cannot be created or Rerun logging is
    switched off by the ``RERUN`` environment variable.
    """

    enabled = True

    def __init__(self, path):
        try:
            import rerun as rr
        except ImportError as e:
            raise DependencyError(f"writing a Rerun recording needs the `rerun-sdk` package: {_INSTALL_HINT} ({e})") from e
        self._rr = rr
        self.path = Path(path)
        if self.path.is_dir():
            raise FileError(self.path, "is a directory, expected an .rrd file path")
        self._tmp_path = str(self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex[:12]}.tmp"))
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        if not stream.is_enabled():
            raise FileError(self.path, f"cannot write a recording: Rerun logging is disabled by the environment "
                                       f"(RERUN={os.environ.get('RERUN', '')!r}); unset RERUN")
        try:
            stream.save(self._tmp_path)
        except (RuntimeError, OSError) as e:
            _abandon(stream, self._tmp_path)
            raise FileError(self.path, f"cannot create the recording: {e}") from e
        self._stream = stream
        self._closed = False
        self._finalizer = weakref.finalize(self, _abandon, stream, self._tmp_path)

    # --- logging ---------------------------------------------------------------------------
    def _log(self, entity_path: str, *archetypes) -> None:
        if self._closed:
            raise ValueError(f"recording {self.path} is already closed")
        self._stream.log(entity_path, *archetypes, static=True, strict=True)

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

    def send_blueprint(self, *, spatial_origin: str = "world", text_entity: str | None = None) -> None:
        """Make the default layout: one 3D view of ``spatial_origin/**`` and, if given, a text view."""
        if self._closed:
            raise ValueError(f"recording {self.path} is already closed")
        import rerun.blueprint as rrb

        views = [rrb.Spatial3DView(origin=spatial_origin, name="alignment")]
        if text_entity is not None:
            views.append(rrb.TextDocumentView(origin=text_entity, name="summary"))
        layout = rrb.Horizontal(*views, column_shares=[3, 1]) if len(views) > 1 else views[0]
        blueprint = rrb.Blueprint(layout, rrb.BlueprintPanel(expanded=False),
                                  rrb.SelectionPanel(expanded=False), rrb.TimePanel(expanded=False))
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
        try:
            os.replace(self._tmp_path, self.path)
        except OSError as e:
            self._finalizer()
            raise FileError(self.path, f"cannot move the finished recording into place: {e}") from e
        self._finalizer.detach()

    def discard(self) -> None:
        """Abandon the recording: remove the temporary file, leave ``path`` untouched. Idempotent."""
        self._closed = True
        self._finalizer()

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.discard()
        return False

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

    def send_blueprint(self, *, spatial_origin="world", text_entity=None) -> None:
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


def open_recording(path) -> Recording | NullRecording:
    """A :class:`Recording` writing ``path``, or a :class:`NullRecording` if ``path`` is ``None``."""
    return NullRecording() if path is None else Recording(path)


# --------------------------------------------------------------------------------------------------
# the alignment scene
# --------------------------------------------------------------------------------------------------
def _axis_length(*clouds: np.ndarray) -> float:
    pts = np.concatenate([c for c in clouds if len(c)], axis=0) if any(len(c) for c in clouds) else np.zeros((0, 3))
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        return 1.0
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    return 0.15 * diag if diag > 0 else 1.0


def log_alignment(rec, source, target, transform, *, source_faces=None, target_faces=None,
                  residuals=None, max_lines=2000, summary=None) -> None:
    """Log a source/target pair and the transform aligning them (see the module docstring).

    ``source`` and ``target`` are ``(N, 3)`` and correspond by index. With ``source_faces`` /
    ``target_faces`` ``(M, 3)`` they are logged as meshes, else as point clouds. ``residuals``
    (``(N,)`` magnitudes or ``(N, 3)`` vectors) colour the aligned source; by default they are
    ``transform.apply(source) - target``. At most ``max_lines`` correspondences are drawn, evenly
    subsampled by index (deterministic). ``summary`` is markdown shown in a text view.
    """
    if not rec.enabled:
        return
    src = np.asarray(source, dtype=np.float64)
    tgt = np.asarray(target, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != tgt.shape:
        raise InputError(f"expected `source` and `target` of the same shape (N, 3), got {src.shape} and {tgt.shape}")
    if int(max_lines) < 0:
        raise InputError(f"expected `max_lines` >= 0, got {max_lines}")
    _single_transform(transform)
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite input is logged as it is
        aligned = transform.apply(src)
        res = aligned - tgt if residuals is None else np.asarray(residuals, dtype=np.float64)
    if res.shape[:1] != (len(src),):
        raise InputError(f"expected `residuals` with one entry per point ({len(src)}), got shape {res.shape}")
    colors = residual_colors(res)

    rec.log_view_coordinates("world", "RIGHT_HAND_Z_UP")
    if source_faces is not None:
        rec.log_mesh("world/source", src, source_faces, colors=SOURCE_COLOR)
        rec.log_mesh("world/aligned", aligned, source_faces, colors=colors)
    else:
        rec.log_points("world/source", src, colors=SOURCE_COLOR)
        rec.log_points("world/aligned", aligned, colors=colors)
    if target_faces is not None:
        rec.log_mesh("world/target", tgt, target_faces, colors=TARGET_COLOR)
    else:
        rec.log_points("world/target", tgt, colors=TARGET_COLOR)

    idx = _even_subsample(len(src), int(max_lines))
    if len(idx):
        rec.log_lines("world/correspondences", aligned[idx], tgt[idx], colors=LINE_COLOR)
    rec.log_transform("world/transform", transform, axis_length=_axis_length(src, tgt))
    if summary is not None:
        rec.log_text("summary", summary)
    rec.send_blueprint(spatial_origin="world", text_entity="summary" if summary is not None else None)
