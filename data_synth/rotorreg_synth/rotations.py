"""Ground-truth rotations by preset, including the paper's singular family.

The singular family (``docs/method.md``): rotations whose Hamilton quaternion
``q = (w, x, y, z)`` satisfies ``s·q = w − x + y − z = 0`` with ``s = (1, −1, 1, −1)``. In
axis–angle form ``cot(θ/2) = n_x − n_y + n_z``: every axis has exactly one singular angle, and
every angle in ``[60°, 180°]`` is singular for a circle of axes. The paper's Algorithm 1 fails on
it. The unit quaternions of the family form the great 2-sphere ``{q : |q| = 1, s·q = 0}``.
"""

from __future__ import annotations

import math

import numpy as np

from rotorreg.errors import InputError, UsageError
from rotorreg.transform import canonical_quaternion

__all__ = [
    "ROTATION_PRESETS",
    "SINGULAR_NORMAL",
    "NEAR_SINGULAR_MAX_RAD",
    "NEAR_SINGULAR_MIN_RAD",
    "singular_residual",
    "singular_angle_deg",
    "make_rotation",
]

#: ``"random"``: uniform (Haar) rotation, or ``angle_deg``/``axis`` as given; ``"identity"``: 0°;
#: ``"half-turn"``: 180° about a random (or the given) axis; ``"singular"``: a random member of the
#: paper's singular family; ``"singular-near"``: a rotation within 1e-6 rad of one.
ROTATION_PRESETS: tuple[str, ...] = ("random", "identity", "half-turn", "singular", "singular-near")

#: ``s`` of the singular family ``s·q = 0``, normalised (its entries ±1/2 are exact in binary).
SINGULAR_NORMAL = np.array([0.5, -0.5, 0.5, -0.5])
#: ``"singular-near"`` draws the rotation angle to the nearest singular rotation log-uniformly in
#: ``[NEAR_SINGULAR_MIN_RAD, NEAR_SINGULAR_MAX_RAD]``.
NEAR_SINGULAR_MIN_RAD = 1e-9
NEAR_SINGULAR_MAX_RAD = 1e-6


def _finite_float(name, value, *, low=None, high=None, low_open=False) -> float:
    if isinstance(value, bool):
        raise InputError(f"expected `{name}` to be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"expected `{name}` to be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise InputError(f"expected a finite `{name}`, got {v}")
    if low is not None and (v <= low if low_open else v < low):
        raise InputError(f"expected `{name}` {'>' if low_open else '>='} {low}, got {v}")
    if high is not None and v > high:
        raise InputError(f"expected `{name}` <= {high}, got {v}")
    return v


def singular_residual(q) -> np.ndarray:
    """``q_w − q_x + q_y − q_z`` of ``(..., 4)`` unit quaternions: 0 on the singular family.

    For a unit quaternion the rotation angle to the closest singular rotation is
    ``2·asin(|residual| / 2)`` (≈ ``|residual|`` near the family).
    """
    q = np.asarray(q, dtype=np.float64)
    return q[..., 0] - q[..., 1] + q[..., 2] - q[..., 3]


def singular_angle_deg(axis) -> float:
    """The one rotation angle (degrees, in ``(0°, 360°)``) about ``axis`` that is singular.

    Angles above 180° are the rotation by ``360° − θ`` about ``−axis``.
    """
    n = _unit_axis(axis)
    return math.degrees(2.0 * math.atan2(1.0, float(n[0] - n[1] + n[2])))


def _vector3(name, value):
    if value is None:
        return None
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"expected `{name}` to be 3 numbers, got {value!r}") from None
    if a.shape != (3,) or not np.isfinite(a).all():
        raise InputError(f"expected `{name}` to be 3 finite numbers, got {np.asarray(value).tolist()!r}")
    return a


def _unit_axis(axis) -> np.ndarray:
    if axis is None:
        raise InputError("expected `axis` to be 3 numbers, got None")
    a = _vector3("axis", axis)
    norm = float(np.linalg.norm(a))
    if not norm > 0:
        raise InputError("expected a non-zero `axis`, got [0, 0, 0]")
    return a / norm


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    while True:
        a = rng.standard_normal(3)
        norm = float(np.linalg.norm(a))
        if norm > 1e-12:
            return a / norm


def _axis_angle_quaternion(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    half = 0.5 * angle_rad
    return np.concatenate([[math.cos(half)], math.sin(half) * axis])


def _project_singular(q: np.ndarray) -> np.ndarray:
    """The closest point of the singular great sphere to ``q`` (then normalised), twice for rounding."""
    for _ in range(2):
        q = q - float(SINGULAR_NORMAL @ q) * SINGULAR_NORMAL
        q = q / np.linalg.norm(q)
    return q


def _singular_member(rng, axis, angle_deg) -> np.ndarray:
    if axis is not None and angle_deg is not None:
        raise UsageError("the 'singular' presets take `axis` or `angle_deg`, not both "
                         "(each axis has exactly one singular angle; see singular_angle_deg)")
    if axis is not None:
        n = _unit_axis(axis)
        q = _axis_angle_quaternion(n, math.radians(singular_angle_deg(n)))
    elif angle_deg is not None:
        # Axes with cot(θ/2) = n·u√3, u = (1, −1, 1)/√3: a circle around u at "height" c.
        theta = math.radians(angle_deg)
        c = math.cos(theta / 2.0) / (math.sin(theta / 2.0) * math.sqrt(3.0)) if math.sin(theta / 2.0) else math.inf
        if not abs(c) <= 1.0:
            raise InputError(f"no rotation by {angle_deg}° is singular: singular angles lie in "
                             f"[60°, 300°] (cot(θ/2) = n_x − n_y + n_z ∈ [−√3, √3])")
        u = np.array([1.0, -1.0, 1.0]) / math.sqrt(3.0)
        w = _random_axis(rng)
        w = w - (w @ u) * u
        while np.linalg.norm(w) < 1e-6:   # pragma: no cover - probability ~0
            w = _random_axis(rng)
            w = w - (w @ u) * u
        w /= np.linalg.norm(w)
        n = c * u + math.sqrt(max(0.0, 1.0 - c * c)) * w
        q = _axis_angle_quaternion(n / np.linalg.norm(n), theta)
    else:
        q = rng.standard_normal(4)        # uniform on the great sphere after projection
    return _project_singular(q)


def make_rotation(preset: str, rng: np.random.Generator, *, angle_deg=None, axis=None):
    """A ground-truth rotation as a unit quaternion.

    Parameters
    ----------
    preset : str
        One of :data:`ROTATION_PRESETS`.
    rng : numpy.random.Generator
    angle_deg : float, optional
        ``"random"``: the angle (the axis random unless given). ``"identity"``: must be 0 if given.
        ``"half-turn"``: must be 180 if given. ``"singular"``, ``"singular-near"``: pick a random
        singular axis for this angle (needs 60° ≤ angle ≤ 300°).
    axis : (3,) array_like, optional
        ``"random"``: the axis (the angle uniform in [0°, 180°) unless given). ``"half-turn"``: the
        axis. ``"singular"``, ``"singular-near"``: use this axis' singular angle. Not allowed with
        ``"identity"``.

    Returns
    -------
    q : (4,) float64 ndarray
        Canonical ``(w, x, y, z)`` quaternion, ``w >= 0``.
    info : dict
        JSON-ready details: for ``"singular-near"`` the angle ``"singular_offset_rad"`` to the
        closest singular rotation and that rotation's quaternion ``"singular_base_wxyz"``.
    """
    if preset not in ROTATION_PRESETS:
        raise InputError(f"expected `rotation` to be one of {', '.join(ROTATION_PRESETS)}, got {preset!r}")
    if angle_deg is not None:
        angle_deg = _finite_float("angle_deg", angle_deg)
    info: dict = {}
    if preset == "identity":
        if axis is not None or (angle_deg is not None and angle_deg != 0.0):
            raise UsageError("rotation='identity' takes no `axis` and no non-zero `angle_deg`")
        q = np.array([1.0, 0.0, 0.0, 0.0])
    elif preset == "half-turn":
        if angle_deg is not None and angle_deg != 180.0:
            raise UsageError(f"rotation='half-turn' is 180°, got angle_deg={angle_deg}")
        n = _random_axis(rng) if axis is None else _unit_axis(axis)
        q = np.concatenate([[0.0], n])       # exactly w = 0: the angle is exactly π
    elif preset == "random":
        if angle_deg is None and axis is None:
            q = rng.standard_normal(4)       # Haar-uniform after normalisation
            while np.linalg.norm(q) < 1e-12:  # pragma: no cover - probability ~0
                q = rng.standard_normal(4)
        else:
            n = _random_axis(rng) if axis is None else _unit_axis(axis)
            angle = rng.uniform(0.0, 180.0) if angle_deg is None else angle_deg
            q = _axis_angle_quaternion(n, math.radians(angle))
    else:
        q = _singular_member(rng, axis, angle_deg)
        if preset == "singular-near":
            lo, hi = math.log(NEAR_SINGULAR_MIN_RAD), math.log(NEAR_SINGULAR_MAX_RAD)
            offset = math.exp(rng.uniform(lo, hi))
            sign = 1.0 if rng.random() < 0.5 else -1.0
            info["singular_base_wxyz"] = canonical_quaternion(q).tolist()
            # Along the great circle from q towards ±ŝ (⟂ q): the rotation moves by `offset` rad.
            half = 0.5 * offset
            q = math.cos(half) * q + sign * math.sin(half) * SINGULAR_NORMAL
            info["singular_offset_rad"] = offset
    q = canonical_quaternion(q)
    if preset == "half-turn":
        q = np.concatenate([[0.0], q[1:]])   # keep w = +0.0 (no −0.0)
    return q, info
