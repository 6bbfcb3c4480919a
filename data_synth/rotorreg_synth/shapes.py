"""Source shapes of the synthetic scans: four closed meshes and three point clouds.

Every generator is plain numpy, so the vertex order is fixed by this file alone (not by the installed
trimesh version) and a shape is reproducible bit for bit. Meshes are closed, consistently wound with
outward normals, and have about ``n`` vertices (the resolution is chosen to come closest; the true
count is reported). Point clouds have exactly ``n`` points.

Sizes are of order one: every shape fits in ``[-1.5, 1.5]³`` and is centred near the origin.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["SHAPES", "MESH_SHAPES", "POINT_SHAPES", "make_shape"]

#: Shapes with faces (closed triangle meshes).
MESH_SHAPES: tuple[str, ...] = ("torus", "box", "sphere", "knot")
#: Shapes without faces. ``"plane"`` is exactly planar (z = 0 in the source frame) and ``"line"``
#: exactly collinear (on the x axis): degenerate or ill-conditioned registration problems.
POINT_SHAPES: tuple[str, ...] = ("blob", "plane", "line")
#: Every shape :func:`make_shape` knows.
SHAPES: tuple[str, ...] = MESH_SHAPES + POINT_SHAPES

# Fixed geometry of each shape (reported in ``Pair.params["shape_params"]``).
_TORUS = {"major_radius": 1.0, "minor_radius": 0.35}
_BOX = {"extents": [2.0, 1.4, 1.0]}
_SPHERE = {"radius": 1.0}
_KNOT = {"p": 2, "q": 3, "major_radius": 0.8, "minor_radius": 0.4, "tube_radius": 0.2}
_BLOB = {"semi_axes": [1.0, 0.75, 0.55], "bumps": 6, "bump_amplitude": 0.15}
_PLANE = {"extents": [2.0, 1.2], "normal": [0.0, 0.0, 1.0]}
_LINE = {"length": 2.0, "direction": [1.0, 0.0, 0.0]}


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------
def _grid_quads(index: np.ndarray, wrap_u: bool, wrap_v: bool) -> np.ndarray:
    """Two triangles per cell of a 2-D grid of vertex indices ``index[u, v]``.

    The cell ``(u, v)`` has corners ``a = (u, v)``, ``b = (u+1, v)``, ``c = (u+1, v+1)``,
    ``d = (u, v+1)`` and becomes triangles ``(a, b, c)`` and ``(a, c, d)``. With ``wrap_*`` the
    grid is periodic along that direction.
    """
    if wrap_u:
        index = np.concatenate([index, index[:1]], axis=0)
    if wrap_v:
        index = np.concatenate([index, index[:, :1]], axis=1)
    a = index[:-1, :-1]
    b = index[1:, :-1]
    c = index[1:, 1:]
    d = index[:-1, 1:]
    tri = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], axis=2)
    return tri.reshape(-1, 3).astype(np.int64)


def _orient_outward(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip every face if the mesh's signed volume is negative (consistent winding assumed)."""
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    volume = np.einsum("ij,ij->", a, np.cross(b, c)) / 6.0
    return faces if volume > 0 else faces[:, ::-1].copy()


def _closest_product(n: int, ratio: float, minimum: int = 3, minimum_u: int = 3) -> tuple[int, int]:
    """Integers ``u >= minimum_u``, ``v >= minimum`` with ``v/u ≈ ratio`` and ``u·v`` closest to ``n``."""
    best = None
    u0 = max(minimum_u, int(round(math.sqrt(max(n, 1) / ratio))))
    for u in range(max(minimum_u, u0 - 3), u0 + 4):
        for v in {max(minimum, int(math.floor(n / u))), max(minimum, int(math.ceil(n / u)))}:
            key = (abs(u * v - n), abs(math.log(v / u / ratio)))
            if best is None or key < best[0]:
                best = (key, u, v)
    return best[1], best[2]


# --------------------------------------------------------------------------------------------------
# meshes
# --------------------------------------------------------------------------------------------------
def _torus(n: int):
    R, r = _TORUS["major_radius"], _TORUS["minor_radius"]
    # Square cells: (2πR/nu) ≈ (2πr/nv), i.e. nv/nu ≈ r/R.
    nu, nv = _closest_product(n, r / R)
    theta = 2.0 * np.pi * np.arange(nu) / nu
    phi = 2.0 * np.pi * np.arange(nv) / nv
    ct, st = np.cos(theta)[:, None], np.sin(theta)[:, None]
    cp, sp = np.cos(phi)[None, :], np.sin(phi)[None, :]
    ring = R + r * cp
    z = np.broadcast_to(r * sp, (nu, nv))
    pts = np.stack([ring * ct, ring * st, z], -1).reshape(-1, 3)
    faces = _grid_quads(np.arange(nu * nv).reshape(nu, nv), True, True)
    return pts, _orient_outward(pts, faces), dict(_TORUS, sections=[nu, nv])


def _box_counts(n: int, extents) -> tuple[int, int, int]:
    """Segments per edge ``(a, b, c)`` ∝ extents with ``2(ab + bc + ca) + 2`` vertices closest to ``n``."""
    L = [float(x) for x in extents]
    best = None
    for a in range(1, int(math.sqrt(max(n, 1))) + 3):
        fb, fc = a * L[1] / L[0], a * L[2] / L[0]
        for b in {max(1, math.floor(fb)), max(1, math.ceil(fb))}:
            for c in {max(1, math.floor(fc)), max(1, math.ceil(fc))}:
                count = 2 * (a * b + b * c + c * a) + 2
                key = (abs(count - n), abs(math.log(b / fb)) + abs(math.log(c / fc)))
                if best is None or key < best[0]:
                    best = (key, (a, b, c))
    return best[1]


def _box(n: int):
    ext = np.asarray(_BOX["extents"], dtype=np.float64)
    a, b, c = _box_counts(n, ext)
    shape = (a + 1, b + 1, c + 1)
    i, j, k = np.meshgrid(np.arange(a + 1), np.arange(b + 1), np.arange(c + 1), indexing="ij")
    on_surface = (i == 0) | (i == a) | (j == 0) | (j == b) | (k == 0) | (k == c)
    index = np.full(shape, -1, dtype=np.int64)
    index[on_surface] = np.arange(int(on_surface.sum()))
    lattice = np.stack([i, j, k], -1)[on_surface].astype(np.float64)
    pts = (lattice / np.array([a, b, c], dtype=np.float64) - 0.5) * ext
    faces = []
    for axis, size in enumerate((a, b, c)):
        for side, outward in ((0, -1.0), (size, 1.0)):
            grid = np.take(index, side, axis=axis)           # the two remaining axes, in order
            tri = _grid_quads(grid, False, False)
            # Cells (u, v) with u, v the remaining axes in increasing order: the triangle normal
            # e_u × e_v is +e_axis for axis 0 and 2 and −e_axis for axis 1 (cyclic order).
            sign = 1.0 if axis != 1 else -1.0
            faces.append(tri if sign == outward else tri[:, ::-1])
    faces = np.concatenate(faces).astype(np.int64)
    return pts, _orient_outward(pts, faces), dict(_BOX, segments=[a, b, c])


def _sphere(n: int):
    radius = _SPHERE["radius"]
    # UV sphere: `rings` latitude circles (poles excluded) of `seg` points each, plus two poles.
    rings, seg = _closest_product(max(n - 2, 1), 2.0, minimum=2)
    seg = max(seg, 3)
    lat = np.pi * (np.arange(rings) + 1) / (rings + 1)           # colatitude in (0, π)
    lon = 2.0 * np.pi * np.arange(seg) / seg
    sl, cl = np.sin(lat)[:, None], np.cos(lat)[:, None]
    body = np.stack([sl * np.cos(lon)[None, :], sl * np.sin(lon)[None, :], np.broadcast_to(cl, (rings, seg))], -1)
    pts = radius * np.concatenate([[[0.0, 0.0, 1.0]], body.reshape(-1, 3), [[0.0, 0.0, -1.0]]])
    north, south = 0, rings * seg + 1
    grid = 1 + np.arange(rings * seg).reshape(rings, seg)
    faces = [_grid_quads(grid, False, True)]
    nxt = np.roll(np.arange(seg), -1)
    first, last = grid[0], grid[-1]
    faces.append(np.stack([np.full(seg, north), first, first[nxt]], -1))
    faces.append(np.stack([np.full(seg, south), last[nxt], last], -1))
    faces = np.concatenate(faces).astype(np.int64)
    return pts, _orient_outward(pts, faces), dict(_SPHERE, rings=rings, segments=seg)


def _knot_curve(t: np.ndarray):
    """Points, unit tangents and torus normals of the (p, q) torus knot at parameters ``t``."""
    p, q = _KNOT["p"], _KNOT["q"]
    R, r = _KNOT["major_radius"], _KNOT["minor_radius"]
    u, v = p * t, q * t
    ring = R + r * np.cos(v)
    C = np.stack([ring * np.cos(u), ring * np.sin(u), r * np.sin(v)], -1)
    dring = -r * q * np.sin(v)
    dC = np.stack([dring * np.cos(u) - ring * p * np.sin(u),
                   dring * np.sin(u) + ring * p * np.cos(u),
                   r * q * np.cos(v)], -1)
    T = dC / np.linalg.norm(dC, axis=-1, keepdims=True)
    N = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], -1)  # normal of the torus
    return C, T, N, np.linalg.norm(dC, axis=-1)


def _knot(n: int):
    rho = _KNOT["tube_radius"]
    tt = 2.0 * np.pi * np.arange(4096) / 4096
    length = float(_knot_curve(tt)[3].mean() * 2.0 * np.pi)
    # At least 24 sections along the curve: coarser tubes would cut through themselves.
    nu, nv = _closest_product(n, 2.0 * np.pi * rho / length, minimum_u=24)
    t = 2.0 * np.pi * np.arange(nu) / nu
    C, T, N, _ = _knot_curve(t)
    N = N - np.einsum("ij,ij->i", N, T)[:, None] * T          # the torus normal is ⟂ T already
    N /= np.linalg.norm(N, axis=-1, keepdims=True)
    B = np.cross(T, N)
    phi = 2.0 * np.pi * np.arange(nv) / nv
    pts = (C[:, None, :] + rho * (np.cos(phi)[None, :, None] * N[:, None, :]
                                  + np.sin(phi)[None, :, None] * B[:, None, :])).reshape(-1, 3)
    faces = _grid_quads(np.arange(nu * nv).reshape(nu, nv), True, True)
    return pts, _orient_outward(pts, faces), dict(_KNOT, sections=[nu, nv])


# --------------------------------------------------------------------------------------------------
# point clouds
# --------------------------------------------------------------------------------------------------
def _blob(n: int, rng: np.random.Generator):
    """A solid, irregular, anisotropic blob: a ball with a smooth random radial bumpiness."""
    d = rng.standard_normal((n, 3))
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), np.finfo(float).tiny)
    radius = rng.random(n) ** (1.0 / 3.0)                       # uniform in the ball
    k = rng.standard_normal((_BLOB["bumps"], 3)) * 1.5          # smooth bumps of the surface
    phase = rng.uniform(0.0, 2.0 * np.pi, _BLOB["bumps"])
    bump = np.sin(d @ k.T + phase).mean(axis=-1)
    pts = d * (radius * (1.0 + _BLOB["bump_amplitude"] * 2.0 * bump))[:, None]
    return pts * np.asarray(_BLOB["semi_axes"]), None, dict(_BLOB)


def _plane(n: int, rng: np.random.Generator):
    ext = np.asarray(_PLANE["extents"])
    pts = np.zeros((n, 3))
    pts[:, :2] = (rng.random((n, 2)) - 0.5) * ext
    return pts, None, dict(_PLANE)


def _line(n: int, rng: np.random.Generator):
    pts = np.zeros((n, 3))
    pts[:, 0] = (rng.random(n) - 0.5) * _LINE["length"]
    return pts, None, dict(_LINE)


def make_shape(shape: str, n: int, rng: np.random.Generator):
    """Vertices, faces and fixed geometry of one source shape.

    Parameters
    ----------
    shape : str
        One of :data:`SHAPES`.
    n : int
        Requested number of points: exact for point clouds, the closest reachable vertex count for
        meshes (at least the coarsest closed mesh of that kind).
    rng : numpy.random.Generator
        Used by the point clouds only; meshes are deterministic.

    Returns
    -------
    points : (N, 3) float64 ndarray
    faces : (M, 3) int64 ndarray or None
        Outward-wound triangles of the mesh shapes; ``None`` for point clouds.
    shape_params : dict
        JSON-ready geometry (radii, extents, resolution).
    """
    if shape in MESH_SHAPES:
        pts, faces, info = {"torus": _torus, "box": _box, "sphere": _sphere, "knot": _knot}[shape](n)
    else:
        pts, faces, info = {"blob": _blob, "plane": _plane, "line": _line}[shape](n, rng)
    return np.ascontiguousarray(pts, dtype=np.float64), faces, info
