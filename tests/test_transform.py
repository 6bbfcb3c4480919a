"""rotorreg.transform: quaternion ↔ matrix conversions, the Transform algebra (apply, compose,
inverse), from_matrix validation, axis–angle accuracy and dict serialisation.

Ground truth comes from scipy.spatial.transform.Rotation and tests/oracles.py.
"""

from __future__ import annotations

import json
import math

import numpy as np
import oracles as O
import pytest
from scipy.spatial.transform import Rotation

from rotorreg import InputError, Transform
from rotorreg.transform import canonical_quaternion, matrix_to_quaternion, quaternion_to_matrix

EPS = O.EPS


def _rng(seed):
    return np.random.default_rng(seed)


def _special_quaternions(rng):
    """Random, singular-family, half-turn, near-half-turn, tiny and identity rotations."""
    qs = [O.random_quaternions(rng, 200), O.singular_family(rng, 50), np.array(O.named_singular_quats())]
    axes = np.vstack([np.eye(3), -np.eye(3), [[1, 1, 0], [0, 1, 1], [1, 0, -1], [1, 1, 1]], rng.normal(size=(50, 3))])
    for angle in (math.pi, math.pi - 1e-9, math.pi - 1e-4, 1e-12, 1e-6, 0.0):
        qs.append(np.array([O.axis_angle_quat(a, angle) for a in axes]))
    return O.canonical(np.vstack(qs))


def _same_rotation_quat(qa, qb):
    """Angle between two quaternions, sign-insensitive (q and −q are the same rotation)."""
    return O.quat_angle_error(qa, qb)


# ==================================================================================================
# quaternion ↔ matrix
# ==================================================================================================

def test_quaternion_to_matrix_matches_scipy():
    """Guards the (w, x, y, z) Hamilton convention of quaternion_to_matrix (batched) against scipy."""
    rng = _rng(1)
    qs = _special_quaternions(rng)
    R = quaternion_to_matrix(qs)
    assert R.shape == (len(qs), 3, 3)
    assert O.rot_error(R, O.quat_to_matrix(qs)).max() <= 4 * EPS
    lead = quaternion_to_matrix(qs[:6].reshape(2, 3, 4))
    assert lead.shape == (2, 3, 3, 3)
    assert np.array_equal(lead.reshape(6, 3, 3), R[:6])


def test_matrix_to_quaternion_round_trips():
    """Guards matrix_to_quaternion (Shepperd): R → q recovers the rotation with w ≥ 0, unit norm, for
    every kind of rotation incl. 180° (w = 0) and near-180°; q → R → q and R → q → R round trips."""
    rng = _rng(2)
    qs = _special_quaternions(rng)
    R = O.quat_to_matrix(qs)
    q = matrix_to_quaternion(R)
    assert q.shape == qs.shape
    assert np.all(q[:, 0] >= 0)
    assert np.abs(np.linalg.norm(q, axis=1) - 1).max() <= 4 * EPS
    assert _same_rotation_quat(q, qs).max() <= 8 * EPS
    # where w > 0 clearly, the canonical quaternion is unique: compare componentwise
    clear = qs[:, 0] > 1e-6
    assert np.abs(q[clear] - qs[clear]).max() <= 8 * EPS
    assert O.rot_error(quaternion_to_matrix(q), R).max() <= 8 * EPS
    q2 = matrix_to_quaternion(quaternion_to_matrix(q))
    assert _same_rotation_quat(q2, q).max() <= 8 * EPS


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0, 1, 1), (1, 0, -1), (1, 2, 3)])
def test_half_turns_have_zero_w(axis):
    """Guards 180° rotations: w = 0 (≥ 0), the axis is recovered up to sign, R is symmetric."""
    q_true = O.axis_angle_quat(axis, math.pi)
    R = O.quat_to_matrix(q_true)
    q = matrix_to_quaternion(R)
    assert q[0] >= 0 and abs(q[0]) <= 4 * EPS
    assert min(np.abs(q - q_true).max(), np.abs(q + q_true).max()) <= 4 * EPS
    T = Transform(R, np.zeros(3))
    axis_est, angle = T.axis_angle
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    assert angle == pytest.approx(math.pi, abs=8 * EPS)
    assert min(np.linalg.norm(axis_est - n), np.linalg.norm(axis_est + n)) <= 4 * EPS


def test_shepperd_branches_all_exercised():
    """Guards each of Shepperd's four branches (largest of tr, R00, R11, R22)."""
    cases = [O.axis_angle_quat((1, 2, 3), 0.5),            # trace largest
             O.axis_angle_quat((1, 0.1, 0.1), 3.0),        # R00 largest
             O.axis_angle_quat((0.1, 1, 0.1), 3.0),        # R11 largest
             O.axis_angle_quat((0.1, 0.1, 1), 3.0)]        # R22 largest
    for branch, q in enumerate(cases):
        R = O.quat_to_matrix(q)
        assert int(np.argmax([np.trace(R), R[0, 0], R[1, 1], R[2, 2]])) == branch
        assert _same_rotation_quat(matrix_to_quaternion(R), q) <= 4 * EPS


def test_canonical_quaternion():
    """Guards canonical_quaternion: unit norm and w ≥ 0 (sign flip), batched."""
    rng = _rng(3)
    raw = rng.normal(size=(100, 4)) * rng.uniform(1e-3, 1e3, size=(100, 1))
    c = canonical_quaternion(raw)
    assert np.all(c[:, 0] >= 0)
    assert np.abs(np.linalg.norm(c, axis=1) - 1).max() <= 4 * EPS
    assert _same_rotation_quat(c, raw).max() <= 4 * EPS
    assert np.array_equal(canonical_quaternion([-1.0, 0, 0, 0]), [1.0, 0, 0, 0])


# ==================================================================================================
# axis–angle
# ==================================================================================================

@pytest.mark.parametrize("angle", [1e-12, 1e-9, 1e-6, 1e-3])
def test_axis_angle_tiny_angles(angle):
    """Guards axis_angle (atan2 of the quaternion) for tiny rotations: relative accuracy, where
    arccos of the trace would give 0 or ~1e-8 garbage."""
    rng = _rng(4)
    for n in rng.normal(size=(50, 3)):
        n = n / np.linalg.norm(n)
        R = Rotation.from_rotvec(angle * n).as_matrix()
        axis, got = Transform(R, np.zeros(3)).axis_angle
        assert got == pytest.approx(angle, rel=1e-12)
        assert np.linalg.norm(axis - n) <= 1e-12
        axis_q, got_q = Transform(R, np.zeros(3), quaternion=O.axis_angle_quat(n, angle)).axis_angle
        assert got_q == pytest.approx(angle, rel=1e-14)


@pytest.mark.parametrize("delta", [1e-3, 1e-6, 1e-9, 1e-12, 0.0])
def test_axis_angle_near_pi(delta):
    """Guards axis_angle near π (angle π − δ): absolute accuracy ~ε, axis up to sign at exactly π."""
    rng = _rng(5)
    for n in rng.normal(size=(50, 3)):
        n = n / np.linalg.norm(n)
        q = O.axis_angle_quat(n, math.pi - delta)
        axis, got = Transform(O.quat_to_matrix(q), np.zeros(3)).axis_angle
        assert got == pytest.approx(math.pi - delta, abs=1e-14)
        assert 0.0 <= got <= math.pi
        err = np.linalg.norm(axis - n) if delta else min(np.linalg.norm(axis - n), np.linalg.norm(axis + n))
        assert err <= 1e-14 + (4 * EPS / delta if delta else 0.0)


def test_axis_angle_identity_and_batch():
    """Guards the identity convention (axis (1, 0, 0), angle 0) and batched axis_angle."""
    axis, angle = Transform(np.eye(3), np.zeros(3)).axis_angle
    assert angle == 0.0 and np.array_equal(axis, [1.0, 0.0, 0.0])
    rng = _rng(6)
    qs = O.random_quaternions(rng, 6).reshape(2, 3, 4)
    T = Transform(O.quat_to_matrix(qs), np.zeros((2, 3, 3)))
    axis, angle = T.axis_angle
    assert axis.shape == (2, 3, 3) and angle.shape == (2, 3)
    rv = Rotation.from_quat(qs.reshape(6, 4)[:, [1, 2, 3, 0]]).as_rotvec()
    assert np.allclose(angle.ravel(), np.linalg.norm(rv, axis=1), rtol=0, atol=1e-14)


# ==================================================================================================
# Transform algebra
# ==================================================================================================

def _random_transform(rng, scale=False, lead=()):
    n = int(np.prod(lead)) if lead else 1
    q = O.random_quaternions(rng, n).reshape(lead + (4,))
    R = O.quat_to_matrix(q)
    t = 10 * rng.normal(size=lead + (3,))
    s = rng.uniform(0.2, 5.0, size=lead) if scale else 1.0
    if scale and not lead:
        s = float(s)
    return Transform(R, t, s)


@pytest.mark.parametrize("scale", [False, True])
def test_apply_and_matrix_agree(scale):
    """Guards apply(P) = s·P Rᵀ + t and the homogeneous 4×4 matrix."""
    rng = _rng(7)
    T = _random_transform(rng, scale)
    P = rng.normal(size=(20, 3))
    expected = T.scale * P @ T.rotation.T + T.translation
    assert np.allclose(T.apply(P), expected, rtol=0, atol=1e-13)
    H = np.c_[P, np.ones(20)] @ T.matrix.T
    assert np.allclose(H[:, :3], expected, rtol=0, atol=1e-13)
    assert np.array_equal(T.matrix[3], [0, 0, 0, 1])


@pytest.mark.parametrize("scale", [False, True])
def test_compose_and_inverse_identities(scale):
    """Guards the group laws: (A∘B)(p) = A(B(p)), associativity, T∘T⁻¹ = T⁻¹∘T = I, (T⁻¹)⁻¹ = T,
    (A∘B)⁻¹ = B⁻¹∘A⁻¹, matrices multiply, and ``@`` is compose."""
    rng = _rng(8)
    A, B, C = (_random_transform(rng, scale) for _ in range(3))
    P = rng.normal(size=(15, 3))
    assert np.allclose(A.compose(B).apply(P), A.apply(B.apply(P)), rtol=0, atol=1e-12)
    assert np.allclose((A @ B).matrix, A.matrix @ B.matrix, rtol=0, atol=1e-12)
    assert np.allclose(((A @ B) @ C).matrix, (A @ (B @ C)).matrix, rtol=0, atol=1e-12)
    I4 = np.eye(4)
    assert np.allclose((A @ A.inverse()).matrix, I4, rtol=0, atol=1e-13)
    assert np.allclose((A.inverse() @ A).matrix, I4, rtol=0, atol=1e-13)
    assert np.allclose(A.inverse().inverse().matrix, A.matrix, rtol=0, atol=1e-13)
    assert np.allclose((A @ B).inverse().matrix, (B.inverse() @ A.inverse()).matrix, rtol=0, atol=1e-12)
    assert np.allclose(A.inverse().matrix, np.linalg.inv(A.matrix), rtol=0, atol=1e-13)
    assert np.allclose(A.inverse().apply(A.apply(P)), P, rtol=0, atol=1e-12)
    if scale:
        assert (A @ B).scale == pytest.approx(A.scale * B.scale, rel=1e-15)
        assert A.inverse().scale == pytest.approx(1.0 / A.scale, rel=1e-15)
    ident = Transform(np.eye(3), np.zeros(3))
    assert np.allclose((A @ ident).matrix, A.matrix, rtol=0, atol=0)
    assert np.allclose((ident @ A).matrix, A.matrix, rtol=0, atol=1e-15)


def test_inverse_keeps_quaternion_consistent():
    """Guards inverse() of a transform that carries a quaternion: the conjugate, w ≥ 0, matching Rᵀ."""
    rng = _rng(9)
    for q in O.random_quaternions(rng, 20):
        T = Transform(O.quat_to_matrix(q), rng.normal(size=3), quaternion=q)
        inv = T.inverse()
        assert inv.quaternion[0] >= 0
        assert O.rot_error(O.quat_to_matrix(inv.quaternion), T.rotation.T) <= 4 * EPS
        assert _same_rotation_quat(inv.quaternion, q * [1, -1, -1, -1]) <= 4 * EPS


def test_batched_transforms():
    """Guards batched Transforms: compose/inverse/apply elementwise over leading shapes."""
    rng = _rng(10)
    A = _random_transform(rng, True, lead=(2, 3))
    B = _random_transform(rng, True, lead=(2, 3))
    P = rng.normal(size=(2, 3, 7, 3))
    AB = A @ B
    for idx in np.ndindex(2, 3):
        a = Transform(A.rotation[idx], A.translation[idx], float(A.scale[idx]))
        b = Transform(B.rotation[idx], B.translation[idx], float(B.scale[idx]))
        assert np.allclose(AB.matrix[idx], (a @ b).matrix, rtol=0, atol=1e-13)
        assert np.allclose(A.inverse().matrix[idx], a.inverse().matrix, rtol=0, atol=1e-13)
        assert np.allclose(A.apply(P)[idx], a.apply(P[idx]), rtol=0, atol=1e-13)
    with pytest.raises(InputError, match="single"):
        A.to_dict()
    assert "batch" in repr(A)


def test_constructor_validates_shapes():
    """Guards Transform(...) shape checks: InputError naming the argument and the shape received."""
    with pytest.raises(InputError, match=r"rotation.*\(2, 2\)"):
        Transform(np.eye(2), np.zeros(3))
    with pytest.raises(InputError, match=r"translation.*\(2,\)"):
        Transform(np.eye(3), np.zeros(2))
    with pytest.raises(InputError, match="points"):
        Transform(np.eye(3), np.zeros(3)).apply(np.zeros((4, 2)))


# ==================================================================================================
# from_matrix / to_dict / from_dict
# ==================================================================================================

def test_from_matrix_accepts_rigid_and_similarity():
    """Guards from_matrix on valid input: rigid blocks kept exactly, similarity scale recovered."""
    rng = _rng(11)
    for q in _special_quaternions(rng)[::7]:
        R = O.quat_to_matrix(q)
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, rng.normal(size=3)
        T = Transform.from_matrix(M)
        assert T.scale == 1.0
        assert np.array_equal(T.rotation, R)
        assert np.array_equal(T.translation, M[:3, 3])
        assert _same_rotation_quat(T.quaternion, q) <= 8 * EPS
        s = 10.0 ** rng.uniform(-3, 3)
        M[:3, :3] = s * R
        T = Transform.from_matrix(M)
        assert T.scale == pytest.approx(s, rel=1e-14)
        assert O.rot_error(T.rotation, R) <= 8 * EPS
        assert np.allclose(T.matrix, M, rtol=1e-14, atol=1e-14 * s)


def test_from_matrix_reorthonormalises_small_errors():
    """Guards from_matrix with a slightly non-orthonormal block (e.g. printed with 9 digits)."""
    rng = _rng(12)
    R = O.quat_to_matrix(O.random_quaternions(rng, 1)[0])
    M = np.eye(4)
    M[:3, :3] = np.round(R, 9)
    T = Transform.from_matrix(M)
    # rebuilt from a unit quaternion: each entry within ~2 ulp, so R·Rᵀ within a few ulp of I (4.5 ulp seen)
    assert np.abs(T.rotation @ T.rotation.T - np.eye(3)).max() <= 8 * EPS
    assert O.rot_error(T.rotation, R) <= 1e-8


def _bad_matrices():
    R = O.quat_to_matrix(O.axis_angle_quat((1, 2, 3), 0.7))
    M = np.eye(4)
    M[:3, :3] = R
    reflect = M.copy()
    reflect[:3, :3] = R @ np.diag([1.0, 1.0, -1.0])
    shear = M.copy()
    shear[0, 1] += 0.1
    aniso = M.copy()
    aniso[:3, :3] = R @ np.diag([1.0, 2.0, 1.0])
    last = M.copy()
    last[3] = [0.0, 0.0, 0.1, 1.0]
    nan = M.copy()
    nan[1, 3] = np.nan
    singular = M.copy()
    singular[:3, :3] = 0.0
    return {
        "reflection": (reflect, "determinant"),
        "shear": (shear, "rotation"),
        "anisotropic-scale": (aniso, "rotation"),
        "last-row": (last, "last row"),
        "nan": (nan, "finite"),
        "singular": (singular, "determinant"),
        "3x3": (np.eye(3), "4x4"),
        "3x4": (np.eye(4)[:3], "4x4"),
    }


@pytest.mark.parametrize("name", list(_bad_matrices()))
def test_from_matrix_rejects_non_rigid(name):
    """Guards from_matrix validation: reflections, shears, anisotropic scale, a projective last row,
    NaN, singular blocks and wrong shapes raise InputError (a ValueError) saying what was expected."""
    M, needle = _bad_matrices()[name]
    with pytest.raises(InputError) as info:
        Transform.from_matrix(M)
    assert isinstance(info.value, ValueError)
    assert needle in str(info.value) and "expected" in str(info.value)


@pytest.mark.parametrize("scale", [1.0, 0.25, 40.0])
def test_to_dict_round_trip(scale):
    """Guards to_dict(): JSON-serialisable plain values, consistent fields, and from_dict inverse."""
    rng = _rng(13)
    q = O.random_quaternions(rng, 1)[0]
    T = Transform(O.quat_to_matrix(q), rng.normal(size=3), scale)
    d = json.loads(json.dumps(T.to_dict()))
    assert set(d) >= {"matrix", "rotation", "translation", "scale"}
    assert np.array_equal(np.array(d["matrix"]), T.matrix)
    assert np.array_equal(np.array(d["rotation"]["matrix"]), T.rotation)
    assert _same_rotation_quat(d["rotation"]["quaternion_wxyz"], q) <= 8 * EPS
    assert d["rotation"]["quaternion_wxyz"][0] >= 0
    rv = Rotation.from_quat(np.r_[q[1:], q[0]]).as_rotvec()
    assert d["rotation"]["angle_deg"] == pytest.approx(math.degrees(np.linalg.norm(rv)), rel=1e-13)
    assert d["scale"] == scale
    back = Transform.from_dict(d)
    assert np.allclose(back.matrix, T.matrix, rtol=0, atol=1e-14 * max(1.0, scale))
    assert back.scale == pytest.approx(scale, rel=1e-14)


def test_from_dict_rejects_garbage():
    """Guards from_dict input checks."""
    for bad in ({}, {"rotation": []}, [1, 2], "matrix"):
        with pytest.raises(InputError, match="matrix"):
            Transform.from_dict(bad)
    with pytest.raises(InputError):
        Transform.from_dict({"matrix": [[1, 0], [0, 1]]})


def test_repr():
    """Guards repr of single transforms (angle in degrees, axis, translation)."""
    T = Transform(O.quat_to_matrix(O.axis_angle_quat((0, 0, 1), math.pi / 2)), [1.0, 2.0, 3.0])
    text = repr(T)
    assert "90" in text and "translation=[1.0, 2.0, 3.0]" in text


def test_load_refuses_devices_fifos_and_huge_files(tmp_path):
    """Guards unbounded reads: Transform.load('/dev/zero') grew without bound (MemoryError), a FIFO hung."""
    import os

    from rotorreg import FileError, Transform

    with pytest.raises(FileError, match="not a regular file"):
        Transform.load("/dev/zero")
    fifo = tmp_path / "t.json"
    os.mkfifo(fifo)
    with pytest.raises(FileError, match="not a regular file"):
        Transform.load(fifo)
    big = tmp_path / "big.txt"
    big.write_bytes(b" " * (2 << 20))
    with pytest.raises(FileError, match="more than a transform file can be"):
        Transform.load(big)


@pytest.mark.parametrize("text,words", [
    ('{"matrix": [[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}', "4x4 matrix"),
    ('{"matrix": [[1, 0, 0, ' + "9" * 5001 + '], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}', "invalid JSON"),
    ('{"matrix": [[true, false, false, false], [false, true, false, false], [false, false, true, false], '
     '[false, false, false, true]]}', "booleans"),
    ("1e300 0 0 0\n0 1e300 0 0\n0 0 1e300 0\n0 0 0 1\n", "below 1e150"),
    ("1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n", "4 lines of 4 numbers"),
])
def test_bad_transform_files_are_one_line_file_errors(tmp_path, text, words):
    """Guards `apply` with a ragged matrix or a 5,001-digit integer: internal errors before; found by
    the fuzzer (tests/fuzz_readers.py)."""
    import warnings

    from rotorreg import FileError, Transform

    p = tmp_path / ("t.json" if text.startswith("{") else "t.txt")
    p.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(FileError, match=words):
            Transform.load(p)
