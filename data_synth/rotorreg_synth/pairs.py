"""Synthetic scan pairs with known ground truth: :func:`make_pair`, :func:`write_pair`, :func:`truth_dict`."""

from __future__ import annotations

import contextlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import rotorreg
from rotorreg.errors import FileError, InputError
from rotorreg.transform import Transform, quaternion_to_matrix

from .rotations import ROTATION_PRESETS, _finite_float, _vector3, make_rotation
from .shapes import SHAPES, make_shape

__all__ = ["Pair", "make_pair", "write_pair", "truth_dict", "FORMATS", "MESH_FORMATS"]

#: Point file formats :func:`write_pair` accepts (those of ``rotorreg.io.save``).
FORMATS: tuple[str, ...] = ("ply", "obj", "off", "stl", "glb", "pcd", "xyz", "txt", "csv", "npy")
#: The formats that store faces; faces are passed to ``rotorreg.io.save`` for these only.
MESH_FORMATS: tuple[str, ...] = ("ply", "obj", "off", "stl", "glb")

# Independent random streams, so that changing one option leaves the others' draws unchanged (e.g.
# the same seed with and without noise gives the same source, rotation and translation).
_STREAMS = ("shape", "rotation", "translation", "noise", "outliers", "shuffle")


@dataclass(eq=False)
class Pair:
    """A source scan, a target scan and the ground truth relating them.

    Attributes
    ----------
    source : (N, 3) float64 ndarray
    target : (N, 3) float64 ndarray
        ``scale · R · source + t`` (+ noise), rows in target order: ``target[i]`` belongs to
        ``source[i]`` unless shuffled, then to the pairs in :attr:`correspondences`.
    faces : (M, 3) int64 ndarray or None
        Triangles of the source (mesh shapes only).
    target_faces : (M, 3) int64 ndarray or None
        The same triangles in target row indices (``faces`` itself unless shuffled).
    transform : rotorreg.Transform
        Ground truth ``T_target_source``.
    correspondences : (N, 2) int64 ndarray or None
        When shuffled, the rows ``(source_index, target_index)`` sorted by source index; else None.
    inliers : (N,) bool ndarray
        Indexed by **source** index: False where the target counterpart was replaced by an outlier.
    params : dict
        Every generation option and what it resolved to (JSON-ready).
    """

    source: np.ndarray
    target: np.ndarray
    faces: np.ndarray | None
    target_faces: np.ndarray | None
    transform: Transform
    correspondences: np.ndarray | None
    inliers: np.ndarray
    params: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of points of each scan."""
        return int(self.source.shape[0])

    @property
    def outlier_indices(self) -> np.ndarray:
        """Source indices whose target counterpart is an outlier, ascending (int64)."""
        return np.flatnonzero(~self.inliers).astype(np.int64)

    @property
    def target_index(self) -> np.ndarray:
        """``(N,)`` int64: the target row of each source point (``arange(N)`` unless shuffled)."""
        if self.correspondences is None:
            return np.arange(self.n, dtype=np.int64)
        idx = np.empty(self.n, dtype=np.int64)
        idx[self.correspondences[:, 0]] = self.correspondences[:, 1]
        return idx

    def matched_target(self) -> np.ndarray:
        """The target rows reordered to source order: ``matched_target()[i]`` pairs with ``source[i]``."""
        return self.target[self.target_index]


# --------------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------------
def _int_option(name, value, low) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"expected `{name}` to be an integer, got {value!r}")
    if value < low:
        raise InputError(f"expected `{name}` >= {low}, got {value}")
    return int(value)


def _rms_radius(points: np.ndarray) -> float:
    if len(points) == 0:
        return 0.0
    c = points - points.mean(axis=0)
    return float(np.sqrt(np.einsum("ij,ij->", c, c) / len(points)))


# --------------------------------------------------------------------------------------------------
# generation
# --------------------------------------------------------------------------------------------------
def make_pair(
    shape: str = "torus",
    *,
    n: int = 2000,
    rotation: str = "random",
    angle_deg=None,
    axis=None,
    translation=None,
    scale: float = 1.0,
    noise: float = 0.0,
    outliers: float = 0.0,
    shuffle: bool = False,
    seed: int = 0,
) -> Pair:
    """Make a source scan and a transformed, optionally noisy, shuffled and outlier-ridden target.

    Parameters
    ----------
    shape : str
        One of :data:`SHAPES`: meshes ``"torus"``, ``"box"`` (2 × 1.4 × 1), ``"sphere"``,
        ``"knot"`` (a trefoil tube), point clouds ``"blob"`` (solid, irregular), ``"plane"``
        (exactly planar) and ``"line"`` (exactly collinear: the rotation about it is undetermined).
    n : int
        Number of points: exact for point clouds; for meshes the vertex count closest to ``n`` that
        the shape's grid reaches (``params["n_points"]`` holds the true count).
    rotation : str
        One of :data:`ROTATION_PRESETS`: ``"random"``, ``"identity"``, ``"half-turn"``,
        ``"singular"`` (``q_w − q_x + q_y − q_z = 0``), ``"singular-near"`` (within 1e-6 rad).
    angle_deg : float, optional
        See :func:`rotorreg_synth.rotations.make_rotation`.
    axis : (3,) array_like, optional
        See :func:`rotorreg_synth.rotations.make_rotation`.
    translation : (3,) array_like, optional
        Default: a random direction times ``U(0.5, 2)`` times the source's RMS radius.
    scale : float
        Uniform scale ``> 0`` (1: rigid).
    noise : float
        Isotropic Gaussian noise added to the target, standard deviation per coordinate
        ``noise · RMS radius of the noise-free target`` (``params["noise_sigma"]``).
    outliers : float
        Fraction in ``[0, 1]`` of target points (``round(outliers · N)`` of them, chosen at random)
        replaced by points uniform in the target's axis-aligned bounding box inflated by 50 %
        (half-extents × 1.5).
    shuffle : bool
        Permute the target rows at random; :attr:`Pair.correspondences` gives the pairs.
    seed : int
        Non-negative. Everything is a deterministic function of the options; each random aspect has
        its own stream, so e.g. adding noise leaves the source, rotation and translation unchanged.

    Returns
    -------
    Pair

    Raises
    ------
    rotorreg.InputError
        An option has the wrong type or value.
    rotorreg.UsageError
        ``angle_deg``/``axis`` contradict the rotation preset.

    Examples
    --------
    >>> from rotorreg_synth import make_pair
    >>> pair = make_pair("blob", n=100, seed=1)
    >>> pair.source.shape, bool(abs(pair.target - pair.transform.apply(pair.source)).max() < 1e-12)
    ((100, 3), True)
    """
    if shape not in SHAPES:
        raise InputError(f"expected `shape` to be one of {', '.join(SHAPES)}, got {shape!r}")
    if not isinstance(rotation, str) or rotation not in ROTATION_PRESETS:
        raise InputError(f"expected `rotation` to be one of {', '.join(ROTATION_PRESETS)}, got {rotation!r}")
    n = _int_option("n", n, 1)
    seed = _int_option("seed", seed, 0)
    scale = _finite_float("scale", scale, low=0.0, low_open=True)
    noise = _finite_float("noise", noise, low=0.0)
    outliers = _finite_float("outliers", outliers, low=0.0, high=1.0)
    if not isinstance(shuffle, (bool, np.bool_)):
        raise InputError(f"expected `shuffle` to be True or False, got {shuffle!r}")
    shuffle = bool(shuffle)
    t_given = _vector3("translation", translation)
    axis_given = _vector3("axis", axis)

    rngs = dict(zip(_STREAMS, (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(_STREAMS)))))

    source, faces, shape_params = make_shape(shape, n, rngs["shape"])
    N = source.shape[0]

    q, rot_info = make_rotation(rotation, rngs["rotation"], angle_deg=angle_deg, axis=axis_given)
    R = quaternion_to_matrix(q)                               # identity: exactly I
    size = _rms_radius(source)
    if t_given is None:
        d = rngs["translation"].standard_normal(3)
        d /= np.linalg.norm(d)
        t = d * rngs["translation"].uniform(0.5, 2.0) * (size if size > 0 else 1.0)
    else:
        t = t_given.copy()
    T = Transform(R, t, scale, quaternion=q)

    target = T.apply(source)                                  # exactly scale·P·Rᵀ + t
    sigma = noise * _rms_radius(target)
    if sigma > 0:
        target = target + sigma * rngs["noise"].standard_normal(target.shape)

    n_out = int(math.floor(outliers * N + 0.5))
    inliers = np.ones(N, dtype=bool)
    if n_out:
        out_idx = np.sort(rngs["outliers"].choice(N, size=n_out, replace=False))
        lo, hi = target.min(axis=0), target.max(axis=0)
        centre, half = 0.5 * (lo + hi), 0.75 * (hi - lo)
        target[out_idx] = centre + half * rngs["outliers"].uniform(-1.0, 1.0, (n_out, 3))
        inliers[out_idx] = False

    correspondences = None
    target_faces = None if faces is None else faces
    if shuffle:
        order = rngs["shuffle"].permutation(N)                # target row j holds source point order[j]
        pos = np.empty(N, dtype=np.int64)
        pos[order] = np.arange(N, dtype=np.int64)             # source i lives at target row pos[i]
        target = target[order]
        correspondences = np.stack([np.arange(N, dtype=np.int64), pos], axis=1)
        if faces is not None:
            target_faces = pos[faces]

    params = {
        "generator": "rotorreg_synth",
        "shape": shape,
        "n": n,
        "n_points": int(N),
        "n_faces": None if faces is None else int(len(faces)),
        "rotation": rotation,
        "angle_deg": None if angle_deg is None else float(angle_deg),
        "axis": None if axis_given is None else axis_given.tolist(),
        "translation": None if t_given is None else t_given.tolist(),
        "scale": scale,
        "noise": noise,
        "noise_sigma": float(sigma),
        "outliers": outliers,
        "n_outliers": n_out,
        "shuffle": shuffle,
        "seed": seed,
        "rms_radius_source": size,
        "shape_params": shape_params,
        **rot_info,
    }
    return Pair(
        source=source,
        target=np.ascontiguousarray(target),
        faces=faces,
        target_faces=target_faces,
        transform=T,
        correspondences=correspondences,
        inliers=inliers,
        params=params,
    )


# --------------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------------
def truth_dict(pair: Pair, paths: dict) -> dict:
    """The ``truth.json`` content: the ``rotorreg align --output`` schema plus generator details.

    Parameters
    ----------
    pair : Pair
    paths : dict
        ``{"source": path, "target": path, "correspondences": path or None}`` as written (stored
        as given, i.e. relative paths stay relative to the working directory of the writer).

    Returns
    -------
    dict
        ``Transform.to_dict()`` of the ground truth (``matrix``, ``rotation``, ``translation``,
        ``scale``) plus ``source``/``target`` ``{"path", "points"}``, ``correspondences``,
        ``rotorreg_version``, ``outliers`` ``{"count", "fraction", "source_indices",
        "target_indices"}``, ``noise_sigma`` and ``generator`` (= ``pair.params``). Floats are
        Python floats, so ``json.dump`` round-trips them exactly.
    """
    def _p(key):
        v = paths.get(key)
        return None if v is None else os.fspath(v)

    d = pair.transform.to_dict()
    out_src = pair.outlier_indices
    d["source"] = {"path": _p("source"), "points": pair.n}
    d["target"] = {"path": _p("target"), "points": int(pair.target.shape[0])}
    d["correspondences"] = _p("correspondences")
    d["rotorreg_version"] = rotorreg.__version__
    d["outliers"] = {
        "count": int(out_src.size),
        "fraction": float(out_src.size / pair.n) if pair.n else 0.0,
        "source_indices": out_src.tolist(),
        "target_indices": np.sort(pair.target_index[out_src]).tolist(),
    }
    d["noise_sigma"] = float(pair.params.get("noise_sigma", 0.0))
    d["generator"] = json.loads(json.dumps(pair.params))      # a deep, JSON-clean copy
    return d


def write_pair(pair: Pair, outdir, *, fmt: str = "ply", prefix: str = "", overwrite: bool = True) -> dict:
    """Write a pair as ``<prefix>source.<fmt>``, ``<prefix>target.<fmt>``, correspondences and truth.

    Parameters
    ----------
    pair : Pair
    outdir : path-like
        Created (with parents) if missing.
    fmt : str
        One of :data:`FORMATS`, written by ``rotorreg.io.save``. Faces are written for the mesh
        formats (:data:`MESH_FORMATS`) when the pair has them. Only ``ply``, ``obj``, ``off``,
        ``npy``, ``xyz``, ``txt``, ``csv`` and ``pcd`` read back bit-exact and in vertex order:
        ``glb`` stores float32 and ``stl`` a triangle soup (3 vertices per face, so it reads back
        with other indices; it also needs faces).
    prefix : str
        Prepended to every file name.

    Returns
    -------
    dict
        ``{"source": path, "target": path, "correspondences": path or None, "truth": path}``.
        ``<prefix>correspondences.txt`` (shuffled pairs only) has the header line
        ``source_index target_index`` and two integer columns; ``<prefix>truth.json`` holds
        :func:`truth_dict`. Every file is written atomically.
    """
    fmt = str(fmt).lower().lstrip(".")
    if fmt not in FORMATS:
        raise InputError(f"expected `fmt` to be one of {', '.join(FORMATS)}, got {fmt!r}")
    from rotorreg import io as rio
    from rotorreg.files import OutputGroup

    outdir = Path(outdir)
    paths = {
        "source": outdir / f"{prefix}source.{fmt}",
        "target": outdir / f"{prefix}target.{fmt}",
        "correspondences": None if pair.correspondences is None else outdir / f"{prefix}correspondences.txt",
        "truth": outdir / f"{prefix}truth.json",
    }
    if not overwrite:
        existing = [str(p) for p in paths.values() if p is not None and os.path.lexists(p)]
        if existing:
            raise FileError(existing[0], f"exists; {len(existing)} of the pair's files are there already "
                                         "(nothing was written)")
    created = not outdir.exists()
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FileError(outdir, f"cannot create the output directory ({exc.strerror or exc})") from exc
    mesh = fmt in MESH_FORMATS
    try:
        with OutputGroup() as group:        # all files or none
            rio.save(group.stage(paths["source"]), pair.source, faces=pair.faces if mesh else None)
            rio.save(group.stage(paths["target"]), pair.target, faces=pair.target_faces if mesh else None)
            if paths["correspondences"] is not None:
                body = "\n".join(f"{int(s)} {int(t)}" for s, t in pair.correspondences)
                group.stage(paths["correspondences"]).write_text(
                    "source_index target_index\n" + body + ("\n" if body else ""), encoding="utf-8")
            truth = truth_dict(pair, paths)
            group.stage(paths["truth"]).write_text(json.dumps(truth, indent=2, allow_nan=False) + "\n",
                                                   encoding="utf-8")
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                outdir.rmdir()          # only if still empty: a failed run leaves no folder of its own behind
        raise
    return {k: (None if v is None else str(v)) for k, v in paths.items()}
