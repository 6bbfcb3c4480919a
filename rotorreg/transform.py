"""Rigid and similarity transforms: rotation, translation, scale; apply, invert, compose, serialise.

Convention: a transform ``T_target_source`` maps source coordinates into the target frame,
``target ≈ scale · R · source + t``. Points are rows, so for an ``(N, 3)`` array
``T.apply(P) == scale * P @ R.T + t``. Quaternions are Hamilton, scalar first ``(w, x, y, z)``,
with ``w >= 0``. The 4×4 matrix is row-major and acts on column vectors ``[x, y, z, 1]``.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import InputError

__all__ = [
    "Transform",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "canonical_quaternion",
    "rotation_entries",
]


def canonical_quaternion(q) -> np.ndarray:
    """Normalise ``(..., 4)`` quaternions and flip their sign so that ``w >= 0``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def rotation_entries(w, x, y, z):
    """The 9 entries (row-major) of the rotation matrix of a unit quaternion; floats or arrays."""
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return (
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    )


def quaternion_to_matrix(q) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)`` in ``(w, x, y, z)`` order."""
    q = np.asarray(q, dtype=np.float64)
    entries = rotation_entries(*np.moveaxis(q, -1, 0))
    return np.stack(entries, axis=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(R) -> np.ndarray:
    """Unit quaternions ``(..., 4)``, ``(w, x, y, z)`` with ``w >= 0``, of rotation matrices ``(..., 3, 3)``.

    Shepperd's method: of the four candidate formulas it uses the one with the largest
    denominator, so no rotation is special.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    cand = np.stack(
        [
            np.stack([1 + tr, d21, d02, d10], -1),
            np.stack([d21, 1 + 2 * m00 - tr, s01, s02], -1),
            np.stack([d02, s01, 1 + 2 * m11 - tr, s12], -1),
            np.stack([d10, s02, s12, 1 + 2 * m22 - tr], -1),
        ],
        -2,
    )
    k = np.argmax(np.stack([tr, m00, m11, m22], -1), axis=-1)
    q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    return canonical_quaternion(q)


#: A transform file (the JSON of ``rotorreg align`` with metrics, or a 4×4 matrix) is far below this.
_TRANSFORM_BYTES = 1 << 20


def real_array(name, value, expected: str) -> np.ndarray:
    """``value`` as a float64 array, refusing what is not real numbers (complex, bool, strings, objects):
    an :class:`InputError` naming ``name`` and saying ``expected``."""
    try:
        a = np.asarray(value)
        if a.dtype == object:               # ragged lists, huge Python integers
            a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:      # ragged nested lists and the like
        raise InputError(f"expected `{name}` to be {expected}, got {type(value).__name__} ({exc})") from None
    if a.dtype.kind not in "fiu":
        kind = {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes", "O": "objects"}.get(
            a.dtype.kind, f"dtype {a.dtype}")
        raise InputError(f"expected `{name}` to be {expected} of real numbers, got {kind}")
    return a.astype(np.float64, copy=False)


def _as_float_array(name, value, shape_tail) -> np.ndarray:
    a = real_array(name, value, f"an array of shape (..., {', '.join(map(str, shape_tail))})")
    if a.shape[a.ndim - len(shape_tail):] != shape_tail or a.ndim < len(shape_tail):
        raise InputError(f"expected `{name}` to have shape (..., {', '.join(map(str, shape_tail))}), got {a.shape}")
    return a


class Transform:
    """A rigid (``scale == 1``) or similarity transform ``T_target_source``, possibly batched.

    Parameters
    ----------
    rotation : (..., 3, 3) array_like
        Proper rotation matrices.
    translation : (..., 3) array_like
    scale : float or (...) array_like, optional
        Uniform scale, 1 for a rigid transform.
    quaternion : (..., 4) array_like, optional
        The rotation as a ``(w, x, y, z)`` quaternion, if already known (saves a conversion).

    Examples
    --------
    >>> import numpy as np
    >>> T = Transform(np.eye(3), [1.0, 2.0, 3.0])
    >>> T.apply([[0.0, 0.0, 0.0]])
    array([[1., 2., 3.]])
    """

    def __init__(self, rotation, translation, scale=1.0, quaternion=None):
        self.rotation = _as_float_array("rotation", rotation, (3, 3))
        self.translation = _as_float_array("translation", translation, (3,))
        self.scale = np.asarray(scale, dtype=np.float64)
        if self.scale.ndim == 0:
            self.scale = float(self.scale)
        self._quaternion = None if quaternion is None else canonical_quaternion(quaternion)

    # --- views -------------------------------------------------------------------------------
    @property
    def quaternion(self) -> np.ndarray:
        """``(..., 4)`` Hamilton quaternion ``(w, x, y, z)``, ``w >= 0``."""
        if self._quaternion is None:
            self._quaternion = matrix_to_quaternion(self.rotation)
        return self._quaternion

    @property
    def matrix(self) -> np.ndarray:
        """``(..., 4, 4)`` homogeneous matrix: ``target = matrix @ [source; 1]``."""
        lead = self.rotation.shape[:-2]
        M = np.zeros(lead + (4, 4))
        M[..., :3, :3] = np.asarray(self.scale)[..., None, None] * self.rotation
        M[..., :3, 3] = self.translation
        M[..., 3, 3] = 1.0
        return M

    @property
    def transformation(self) -> np.ndarray:
        """The ``(4, 4)`` matrix as a new C-contiguous float64 array, the form Open3D's ``geometry.transform(T)``
        and trimesh's ``apply_transform(T)`` take (Open3D's ``RegistrationResult.transformation`` name)."""
        return np.ascontiguousarray(self.matrix, dtype=np.float64)

    @property
    def axis_angle(self):
        """``(axis (..., 3), angle (...))``: unit axis and angle in radians in ``[0, π]``.

        Computed from the quaternion with ``atan2``, accurate for small and large angles alike.
        The axis of the identity is ``(1, 0, 0)`` by convention.
        """
        q = self.quaternion
        v = q[..., 1:]
        s = np.linalg.norm(v, axis=-1)
        angle = 2.0 * np.arctan2(s, q[..., 0])
        with np.errstate(invalid="ignore", divide="ignore"):
            axis = np.where(s[..., None] > 0, v / s[..., None], np.array([1.0, 0.0, 0.0]))
        return axis, angle

    # --- algebra -----------------------------------------------------------------------------
    def apply(self, points) -> np.ndarray:
        """Map ``(..., N, 3)`` source points into the target frame."""
        P = _as_float_array("points", points, (3,))
        s = np.asarray(self.scale)[..., None, None]
        with np.errstate(invalid="ignore", over="ignore"):     # NaN/Inf points stay non-finite, silently
            return s * (P @ np.swapaxes(self.rotation, -1, -2)) + self.translation[..., None, :]

    def inverse(self) -> "Transform":
        """``T_source_target``: maps target coordinates into the source frame."""
        Rt = np.swapaxes(self.rotation, -1, -2)
        inv_s = 1.0 / np.asarray(self.scale)
        t = -inv_s[..., None] * np.einsum("...ij,...j->...i", Rt, self.translation)
        q = None
        if self._quaternion is not None:
            q = self._quaternion * np.array([1.0, -1.0, -1.0, -1.0])
        return Transform(Rt, t, inv_s if np.ndim(inv_s) else float(inv_s), q)

    def compose(self, other: "Transform") -> "Transform":
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        R = self.rotation @ other.rotation
        s_self = np.asarray(self.scale)
        t = s_self[..., None] * np.einsum("...ij,...j->...i", self.rotation, other.translation) + self.translation
        s = s_self * np.asarray(other.scale)
        return Transform(R, t, s if np.ndim(s) else float(s))

    __matmul__ = compose

    # --- serialisation -----------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain JSON-ready values (lists and floats) of a single (unbatched) transform."""
        if self.rotation.ndim != 2:
            raise InputError(f"to_dict() needs a single transform, got a batch of shape {self.rotation.shape[:-2]}")
        axis, angle = self.axis_angle
        return {
            "matrix": self.matrix.tolist(),
            "rotation": {
                "matrix": self.rotation.tolist(),
                "quaternion_wxyz": self.quaternion.tolist(),
                "axis": axis.tolist(),
                "angle_deg": math.degrees(float(angle)),
            },
            "translation": self.translation.tolist(),
            "scale": float(self.scale),
        }

    @classmethod
    def from_matrix(cls, matrix, *, atol: float = 1e-6) -> "Transform":
        """Read a ``(4, 4)`` rigid or similarity matrix; raise :class:`InputError` if it is neither."""
        M = real_array("matrix", matrix, "a 4x4 matrix")
        if M.shape != (4, 4):
            raise InputError(f"expected a 4x4 matrix, got shape {M.shape}")
        if not np.all(np.isfinite(M)):
            raise InputError("expected a finite 4x4 matrix, found NaN or Inf")
        if np.abs(M).max() > 1e150:     # squares of the entries would overflow in the checks below
            raise InputError(f"expected a 4x4 matrix with entries below 1e150, got {np.abs(M).max():.3g}")
        if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], rtol=0, atol=atol):
            raise InputError(f"expected the last row of the 4x4 matrix to be [0 0 0 1], got {M[3].tolist()}")
        A = M[:3, :3]
        det = np.linalg.det(A)
        if not det > 0:
            raise InputError(f"expected a rotation block with positive determinant, got det = {det:.6g}")
        s = float(np.cbrt(det))
        if abs(s - 1.0) <= 1e-12:
            s = 1.0                      # rigid: keep the block bit-exact
        R = A / s if s != 1.0 else A.copy()
        err = np.abs(R @ R.T - np.eye(3)).max()
        if err > atol:
            raise InputError(f"expected the 3x3 block to be a scaled rotation, but R·Rᵀ differs from I by {err:.3g}")
        q = matrix_to_quaternion(R)
        R = quaternion_to_matrix(q) if err > 1e-12 else R
        return cls(R, M[:3, 3], s, q)

    @classmethod
    def from_dict(cls, d: dict) -> "Transform":
        """Inverse of :meth:`to_dict` (also accepts the full ``rotorreg align`` JSON)."""
        if not isinstance(d, dict) or "matrix" not in d:
            raise InputError("expected a transform object with a 'matrix' entry")
        return cls.from_matrix(d["matrix"])

    # --- files --------------------------------------------------------------------------------
    def save_json(self, path) -> None:
        """Write :meth:`to_dict` as JSON, atomically."""
        import json

        from .files import atomic_output

        with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
            json.dump(self.to_dict(), fh, indent=2, allow_nan=False)
            fh.write("\n")

    def save_txt(self, path) -> None:
        """Write the 4×4 matrix as four lines of four ``%.17g`` numbers (``numpy.loadtxt`` and
        CloudCompare's ``-APPLY_TRANS`` read it), atomically."""
        from .files import atomic_output

        with atomic_output(path) as tmp:
            np.savetxt(tmp, self.matrix, fmt="%.17g")

    @classmethod
    def load(cls, path) -> "Transform":
        """Read a transform from the JSON of ``rotorreg align`` (or :meth:`save_json`) or a 4×4 text matrix.

        Raises :class:`~rotorreg.FileError` naming the file when it is neither.
        """
        import json
        import os

        from .errors import FileError
        from .files import check_readable, read_bytes

        p = os.fspath(path)
        if not os.path.lexists(p):
            raise FileError(p, "file not found, expected a transform (JSON or a 4x4 text matrix)")
        raw = read_bytes(check_readable(p), limit=_TRANSFORM_BYTES, what="transform file")
        text = raw.decode("utf-8", errors="replace").strip()
        try:
            if text.startswith("{"):
                try:
                    d = json.loads(text)
                except json.JSONDecodeError as exc:
                    raise InputError(f"invalid JSON at line {exc.lineno}: {exc.msg}") from None
                except ValueError as exc:       # e.g. an integer of more than 4300 digits
                    raise InputError(f"invalid JSON: {exc}") from None
                return cls.from_dict(d)
            rows = [line.replace(",", " ").split() for line in text.splitlines()
                    if line.strip() and not line.lstrip().startswith("#")]
            if len(rows) != 4 or any(len(r) != 4 for r in rows):
                raise InputError(f"expected 4 lines of 4 numbers, found {len(rows)} line(s) "
                                 f"of {sorted({len(r) for r in rows})} numbers")
            try:
                M = np.array([[float(v) for v in r] for r in rows])
            except ValueError:
                raise InputError("expected a 4x4 matrix of numbers or a rotorreg JSON object") from None
            if M.shape != (4, 4):
                raise InputError(f"expected 4 lines of 4 numbers, found {len(rows)} line(s) "
                                 f"of {sorted({len(r) for r in rows})} numbers")
            return cls.from_matrix(M)
        except FileError:
            raise
        except InputError as exc:
            raise FileError(p, str(exc)) from None

    def __repr__(self) -> str:
        if self.rotation.ndim == 2:
            axis, angle = self.axis_angle
            return (f"Transform(angle={math.degrees(float(angle)):.6g} deg, axis={np.round(axis, 6).tolist()}, "
                    f"translation={self.translation.tolist()}, scale={self.scale})")
        return f"Transform(batch={self.rotation.shape[:-2]})"
