"""rotorreg.register: rigid / similarity alignment — translation, Umeyama scale, residuals, the
Transform API of the result, serialisation, batches, weights, offsets and scales, degeneracy.

References come from ``tests/oracles.py`` (numpy SVD Kabsch/Umeyama, scipy rotations), never from
rotorreg.baselines.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import oracles as O
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import rotorreg
from rotorreg import DegenerateError, InputError, Transform, register
from rotorreg.rotor import NEWTON_CAP

EPS = O.EPS
MAX_ERR = 1e-13
MEDIAN_ERR = 1e-15

PROPERTY = settings(max_examples=50, deadline=None, derandomize=True, database=None)


def _rng(seed):
    return np.random.default_rng(seed)


def _problem(rng, n=20, q=None, t_scale=10.0, s=1.0, sigma=0.0, spread=1.0):
    """``(P, Q, R, t)`` with ``Q = s·P Rᵀ + t (+ noise)``."""
    q = O.random_quaternions(rng, 1)[0] if q is None else q
    R = O.quat_to_matrix(q)
    P = spread * rng.normal(size=(n, 3)) + rng.normal(size=3)
    t = t_scale * rng.normal(size=3)
    Q = s * (P @ R.T) + t
    if sigma:
        Q = Q + sigma * rng.normal(size=Q.shape)
    return P, Q, R, t


# ==================================================================================================
# Rigid recovery
# ==================================================================================================

@pytest.mark.parametrize("n", [3, 4, 20, 1000, 5000])
def test_noise_free_rigid_recovery(n):
    """Guards rotation and translation recovery for any N (small Gram path and large column path)."""
    rng = _rng(1)
    rot, trans = [], []
    for _ in range(40 if n < 1000 else 5):
        P, Q, R, t = _problem(rng, n)
        res = register(P, Q)
        err = O.rot_error(res.rotation, R)
        # a random triangle can be badly shaped: the floor is then ~2ε/g_H (SVD and eigh alike)
        rot.append(err if res.degeneracy >= 1e-2 else 0.0)
        assert err <= max(MAX_ERR, 20 * EPS / res.degeneracy)
        trans.append(np.abs(res.translation - t).max() / (1 + np.abs(t).max()) * min(1.0, res.degeneracy))
        assert res.scale == 1.0
        assert res.rmse <= 1e-13 * (1 + np.abs(Q).max())
        assert res.iterations <= NEWTON_CAP
    assert max(rot) <= MAX_ERR and np.median(rot) <= 2 * MEDIAN_ERR
    assert max(trans) <= 1e-13


@pytest.mark.parametrize("kind", ["singular", "named", "half-turn", "identity"])
def test_rigid_recovery_special_rotations(kind):
    """Guards register on the paper's singular family, 180° turns and the identity."""
    rng = _rng(2)
    qs = {"singular": O.singular_family(rng, 100), "named": O.named_singular_quats() * 5,
          "half-turn": [O.axis_angle_quat(a, math.pi) for a in rng.normal(size=(100, 3))],
          "identity": [np.array([1.0, 0, 0, 0])] * 10}[kind]
    errs = []
    for q in qs:
        P, Q, R, t = _problem(rng, 20, q=q)
        res = register(P, Q)
        errs.append(O.rot_error(res.rotation, R))
        assert np.abs(res.translation - t).max() <= 1e-13 * (1 + np.abs(t).max())
    assert max(errs) <= MAX_ERR and np.median(errs) <= 2 * MEDIAN_ERR


def test_three_points_and_planar_sets():
    """Guards the minimal case N = 3 and planar sources (with translation)."""
    rng = _rng(3)
    for q in np.vstack([O.random_quaternions(rng, 50), O.singular_family(rng, 50)]):
        P, Q, R, t = _problem(rng, 3, q=q)
        res = register(P, Q)
        assert O.rot_error(res.rotation, R) <= max(MAX_ERR, 20 * EPS / res.degeneracy)
        plane = O.quat_to_matrix(O.random_quaternions(rng, 1)[0])
        P = np.c_[rng.normal(size=(12, 2)), np.zeros(12)] @ plane.T + rng.normal(size=3)
        res = register(P, P @ R.T + t)
        assert O.rot_error(res.rotation, R) <= MAX_ERR
        assert np.abs(res.translation - t).max() <= 1e-13 * (1 + np.abs(t).max())


@pytest.mark.parametrize("method", ["rotor", "svd", "horn"])
def test_noisy_matches_umeyama_rigid(method):
    """Guards the least-squares optimum with translation: equals an SVD oracle (R ≤ 1e-10 rad, t)."""
    rng = _rng(4)
    for i in range(100):
        n = int(rng.integers(4, 60))
        P, Q, _, _ = _problem(rng, n, sigma=rng.choice([1e-3, 0.1, 1.0]))
        w = None if i % 2 else rng.uniform(0.0, 3.0, n)
        res = register(P, Q, w, method=method)
        _, R, t = O.umeyama(P, Q, w, with_scale=False)
        assert O.rot_error(res.rotation, R) <= 1e-10
        assert np.abs(res.translation - t).max() <= 1e-9 * (1 + np.abs(t).max())


def test_paper_method_in_register():
    """Documents method='paper' through register: exact off the family, wrong on it (rotor is not)."""
    rng = _rng(5)
    q_off = np.array([0.9, 0.3, 0.2, 0.1])                    # s·q/2 = 0.35
    P, Q, R, _ = _problem(rng, 20, q=O.canonical(q_off))
    assert O.rot_error(register(P, Q, method="paper").rotation, R) <= 1e-12
    bad = 0
    for q in O.named_singular_quats():
        P, Q, R, _ = _problem(rng, 20, q=q)
        try:
            bad += O.rot_error(register(P, Q, method="paper").rotation, R) > 1e-3
        except rotorreg.EstimationError:
            bad += 1
        assert O.rot_error(register(P, Q).rotation, R) <= MAX_ERR
    assert bad >= 6


# ==================================================================================================
# Scale (Umeyama)
# ==================================================================================================

@pytest.mark.parametrize("s", [1e-6, 0.3, 1.0, 7.5, 1e6])
def test_scale_recovered_noise_free(s):
    """Guards scale=True: a known uniform scale is recovered with R and t (noise-free)."""
    rng = _rng(6)
    for _ in range(20):
        P, Q, R, t = _problem(rng, 15, s=s, t_scale=10.0 * s)     # target coordinates ~ s
        res = register(P, Q, scale=True)
        assert res.scale == pytest.approx(s, rel=1e-13)
        assert O.rot_error(res.rotation, R) <= MAX_ERR
        assert np.abs(res.translation - t).max() <= 1e-13 * (s + np.abs(t).max())
        assert np.abs(res.matrix[:3, :3] - s * res.rotation).max() <= 1e-15 * max(s, 1)


@pytest.mark.parametrize("weighted", [False, True])
def test_scale_matches_umeyama_oracle_noisy(weighted):
    """Guards the Umeyama estimate on noisy data against an independent SVD-Umeyama oracle."""
    rng = _rng(7)
    for _ in range(60):
        n = int(rng.integers(4, 40))
        P, Q, _, _ = _problem(rng, n, s=rng.uniform(0.1, 10), sigma=0.2)
        w = rng.uniform(0.1, 3.0, n) if weighted else None
        res = register(P, Q, w, scale=True)
        s, R, t = O.umeyama(P, Q, w)
        assert res.scale == pytest.approx(s, rel=1e-12)
        assert O.rot_error(res.rotation, R) <= 1e-10
        assert np.abs(res.translation - t).max() <= 1e-9 * (1 + np.abs(t).max())


def test_scale_false_is_rigid_even_when_data_are_scaled():
    """Guards that scale=False never estimates a scale (rigid fit of scaled data)."""
    rng = _rng(8)
    P, Q, _, _ = _problem(rng, 20, s=3.0)
    res = register(P, Q)
    assert res.scale == 1.0
    _, R, t = O.umeyama(P, Q, with_scale=False)
    assert O.rot_error(res.rotation, R) <= 1e-12


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("a,b", [(1e-150, 1e150), (1e150, 1e-150), (1.0, 1e-150), (1e100, 1e100)])
def test_scale_between_extreme_magnitudes(a, b):
    """Guards the Umeyama scale over 300 orders of magnitude (s = b/a up to 1e300), no overflow."""
    rng = _rng(9)
    for _ in range(10):
        P0, Q0, R, t = _problem(rng, 15)
        res = register(a * P0, b * Q0, scale=True)
        assert res.scale == pytest.approx(b / a, rel=1e-13)
        assert O.rot_error(res.rotation, R) <= MAX_ERR
        assert np.abs(res.translation / b - t).max() <= 1e-12 * (1 + np.abs(t).max())


# ==================================================================================================
# Offsets and scales
# ==================================================================================================

@pytest.mark.parametrize("offset", [1e2, 1e4, 1e6])
@pytest.mark.parametrize("n", [20, 2000])
def test_large_offsets_are_centred(offset, n):
    """Guards centring: sources and targets far from the origin (up to 1e6 with spread 1) are aligned
    to the accuracy the coordinates carry (their rounding is ε·offset)."""
    rng = _rng(10)
    errs = []
    for _ in range(30 if n < 1000 else 4):
        q = O.random_quaternions(rng, 1)[0]
        R = O.quat_to_matrix(q)
        P = rng.normal(size=(n, 3)) + offset * rng.normal(size=3)
        t = offset * rng.normal(size=3)
        Q = P @ R.T + t
        res = register(P, Q)
        err = O.rot_error(res.rotation, R)
        errs.append(err)
        assert err <= max(MAX_ERR, 4 * EPS * offset)
        assert res.rmse <= 10 * EPS * offset
        centre = np.abs(P.mean(axis=0)).max()
        assert np.abs(res.translation - t).max() <= 10 * EPS * offset + 2 * err * centre
        assert res.degeneracy > 0.1                      # centred: well conditioned
    assert np.median(errs) <= max(MEDIAN_ERR, EPS * offset)


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("scale", [1e-150, 1e-60, 1e60, 1e150])
@pytest.mark.parametrize("offset", [0.0, 1e3])
def test_extreme_scales_with_offsets(scale, offset):
    """Guards overflow/underflow in register at coordinate scales 1e-150…1e150 (also uncentred)."""
    rng = _rng(11)
    errs = []
    for _ in range(30):
        q = O.random_quaternions(rng, 1)[0]
        R = O.quat_to_matrix(q)
        P = scale * (rng.normal(size=(20, 3)) + offset)
        t = scale * 5.0 * rng.normal(size=3)
        res = register(P, P @ R.T + t)
        err = O.rot_error(res.rotation, R)
        errs.append(err)
        assert err <= max(MAX_ERR, 10 * EPS * offset)
        assert np.isfinite(res.rmse) and res.rmse <= scale * max(1e-13, 10 * EPS * offset)
        assert res.iterations <= NEWTON_CAP
    if offset == 0:
        assert np.median(errs) <= 2 * MEDIAN_ERR


# ==================================================================================================
# Residuals, rmse, Transform behaviour
# ==================================================================================================

@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("scale", [False, True])
def test_residuals_and_rmse(weighted, scale):
    """Guards .residuals (per-point distances), .rmse (weighted RMS) and .rmse_before, by direct
    computation, and that the rmse is the optimal one (equals the oracle's)."""
    rng = _rng(12)
    for _ in range(20):
        n = int(rng.integers(4, 30))
        P, Q, _, _ = _problem(rng, n, s=2.0 if scale else 1.0, sigma=0.3)
        w = rng.uniform(0.1, 3.0, n) if weighted else None
        res = register(P, Q, w, scale=scale)
        direct = np.linalg.norm(Q - (res.scale * P @ res.rotation.T + res.translation), axis=1)
        assert res.residuals.shape == (n,)
        assert np.allclose(res.residuals, direct, rtol=1e-12, atol=1e-14)
        ww = np.ones(n) if w is None else w
        assert res.rmse == pytest.approx(math.sqrt((ww * direct**2).sum() / ww.sum()), rel=1e-12)
        before = np.linalg.norm(Q - P, axis=1)
        assert res.rmse_before == pytest.approx(math.sqrt((ww * before**2).sum() / ww.sum()), rel=1e-12)
        s, R, t = O.umeyama(P, Q, w, with_scale=scale)
        oracle = np.linalg.norm(Q - (s * P @ R.T + t), axis=1)
        assert res.rmse == pytest.approx(math.sqrt((ww * oracle**2).sum() / ww.sum()), rel=1e-10)
        assert res.rmse <= res.rmse_before + 1e-12


def test_apply_and_matrix():
    """Guards apply(points) = s·R·p + t, batched points, and the 4×4 matrix acting on [p; 1]."""
    rng = _rng(13)
    P, Q, _, _ = _problem(rng, 10, s=1.7, sigma=0.05)
    res = register(P, Q, scale=True)
    X = rng.normal(size=(25, 3))
    expected = res.scale * X @ res.rotation.T + res.translation
    assert np.allclose(res.apply(X), expected, rtol=0, atol=1e-13)
    assert np.allclose(res.apply(X[None, None]), expected[None, None], rtol=0, atol=1e-13)
    H = np.c_[X, np.ones(25)] @ res.matrix.T
    assert np.allclose(H[:, :3], expected, rtol=0, atol=1e-13) and np.all(H[:, 3] == 1.0)
    M = res.matrix
    assert M.shape == (4, 4) and np.all(M[3] == [0, 0, 0, 1])
    assert np.allclose(res.apply(P), Q, atol=0.5)


@pytest.mark.parametrize("scale", [False, True])
def test_inverse_round_trip(scale):
    """Guards inverse(): T⁻¹(T(p)) = p, T∘T⁻¹ = identity, (T⁻¹)⁻¹ = T, matrix inverse, and for
    noise-free data inverse() equals registering target onto source."""
    rng = _rng(14)
    for _ in range(20):
        P, Q, R, t = _problem(rng, 12, s=3.0 if scale else 1.0)
        res = register(P, Q, scale=scale)
        inv = res.inverse()
        assert isinstance(inv, Transform)
        X = rng.normal(size=(30, 3)) * 5
        assert np.allclose(inv.apply(res.apply(X)), X, rtol=0, atol=1e-12)
        assert np.allclose(res.apply(inv.apply(X)), X, rtol=0, atol=1e-12)
        assert np.allclose(inv.matrix, np.linalg.inv(res.matrix), rtol=0, atol=1e-12)
        ident = res.compose(inv)
        assert np.allclose(ident.matrix, np.eye(4), rtol=0, atol=1e-12)
        back = inv.inverse()
        assert np.allclose(back.matrix, res.matrix, rtol=0, atol=1e-12)
        other = register(Q, P, scale=scale)
        assert np.allclose(other.matrix, inv.matrix, rtol=0, atol=1e-11)
        assert O.quat_angle_error(inv.quaternion, res.quaternion * [1, -1, -1, -1]) <= 1e-15


def test_quaternion_of_registration():
    """Guards .quaternion (w ≥ 0, unit) and its agreement with .rotation."""
    rng = _rng(15)
    for q in np.vstack([O.random_quaternions(rng, 30), O.singular_family(rng, 30)]):
        P, Q, R, _ = _problem(rng, 10, q=q, sigma=0.01)
        res = register(P, Q)
        assert res.quaternion.shape == (4,) and res.quaternion[0] >= 0
        assert abs(np.linalg.norm(res.quaternion) - 1) <= 4 * EPS
        assert O.rot_error(O.quat_to_matrix(res.quaternion), res.rotation) <= 4e-16 * 4


def test_to_dict_is_json_and_complete():
    """Guards to_dict(): json.dumps-able plain values with matrix/rotation/translation/scale/metrics/
    diagnostics that agree with the object, and Transform.from_dict reading it back."""
    rng = _rng(16)
    P, Q, _, _ = _problem(rng, 30, s=2.5, sigma=0.1)
    res = register(P, Q, scale=True)
    d = res.to_dict()
    text = json.dumps(d)                                  # no numpy scalars or arrays inside
    d = json.loads(text)
    for key in ("matrix", "rotation", "translation", "scale", "metrics", "diagnostics"):
        assert key in d, key
    assert np.allclose(d["matrix"], res.matrix, rtol=0, atol=0)
    assert np.allclose(d["translation"], res.translation, rtol=0, atol=0)
    assert d["scale"] == res.scale
    rot = d["rotation"]
    assert np.allclose(rot["matrix"], res.rotation, rtol=0, atol=0)
    assert np.allclose(rot["quaternion_wxyz"], res.quaternion, rtol=0, atol=0)
    axis, angle = res.axis_angle
    assert rot["angle_deg"] == pytest.approx(math.degrees(angle), rel=1e-15)
    assert np.allclose(rot["axis"], axis)
    m = d["metrics"]
    assert m["n"] == 30
    assert m["rmse"] == pytest.approx(res.rmse, rel=1e-15)
    assert m["rmse_before"] == pytest.approx(res.rmse_before, rel=1e-15)
    assert m["max"] == pytest.approx(res.residuals.max(), rel=1e-15)
    assert m["median"] == pytest.approx(float(np.median(res.residuals)), rel=1e-15)
    diag = d["diagnostics"]
    assert diag["degeneracy"] == pytest.approx(res.degeneracy, rel=1e-15)
    assert diag["well_determined"] is True
    assert 0 <= diag["iterations"] <= NEWTON_CAP
    back = Transform.from_dict(d)
    assert np.allclose(back.matrix, res.matrix, rtol=0, atol=1e-13)
    assert back.scale == pytest.approx(res.scale, rel=1e-13)


def test_to_dict_rigid_and_degenerate_allowed():
    """Guards to_dict() for a rigid fit and for a flagged (allowed) degenerate fit."""
    line = np.outer(np.arange(6.0), [1.0, 2.0, 2.0])
    res = register(line, line + 1.0, allow_degenerate=True)
    d = json.loads(json.dumps(res.to_dict()))
    assert d["scale"] == 1.0
    assert d["diagnostics"]["degeneracy"] < 1e-10
    assert d["diagnostics"]["well_determined"] is False
    assert d["metrics"]["rmse"] <= 1e-13


def test_float32_and_list_inputs():
    """Guards input types: float32 arrays and nested lists are accepted and computed in float64."""
    rng = _rng(17)
    P, Q, R, _ = _problem(rng, 20)
    P32, Q32 = P.astype(np.float32), Q.astype(np.float32)
    res32 = register(P32, Q32, scale=True)
    res64 = register(P32.astype(np.float64), Q32.astype(np.float64), scale=True)
    assert res32.rotation.dtype == np.float64 and res32.translation.dtype == np.float64
    assert np.allclose(res32.matrix, res64.matrix, rtol=0, atol=1e-15)
    assert O.rot_error(res32.rotation, R) <= 1e-5                    # float32 data: ~1e-7
    est32 = rotorreg.estimate_rotation(P32, Q32, np.ones(20, dtype=np.float32), allow_degenerate=True)
    assert est32.matrix.dtype == np.float64
    resl = register(P.tolist(), Q.tolist())
    assert np.allclose(resl.matrix, register(P, Q).matrix, rtol=0, atol=0)
    assert isinstance(res32.rmse, float)


def test_centroids_are_weighted_means():
    """Guards .centroid_source/.centroid_target (weighted) and t = q̄ − s R p̄."""
    rng = _rng(18)
    P, Q, _, _ = _problem(rng, 25, s=1.3, sigma=0.2)
    w = rng.uniform(0.0, 2.0, 25)
    res = register(P, Q, w, scale=True)
    cp, cq = w @ P / w.sum(), w @ Q / w.sum()
    assert np.allclose(res.centroid_source, cp, rtol=0, atol=1e-14)
    assert np.allclose(res.centroid_target, cq, rtol=0, atol=1e-14)
    assert np.allclose(res.translation, cq - res.scale * res.rotation @ cp, rtol=0, atol=1e-13)
    assert res.n == 25


# ==================================================================================================
# Weights
# ==================================================================================================

def test_weights_multiplicity_zero_and_scale():
    """Guards weights in register: weight 2 == duplicated point, weight 0 == point removed (even an
    outlier), and multiplying all weights by a constant changes nothing (R, t, s, rmse)."""
    rng = _rng(19)
    for _ in range(20):
        P, Q, _, _ = _problem(rng, 14, s=1.5, sigma=0.2)
        k = rng.integers(1, 4, size=14)
        a = register(P, Q, k, scale=True)
        b = register(np.repeat(P, k, axis=0), np.repeat(Q, k, axis=0), scale=True)
        assert np.allclose(a.matrix, b.matrix, rtol=0, atol=1e-12)
        assert a.rmse == pytest.approx(b.rmse, rel=1e-10)
        w = rng.uniform(0.1, 2.0, 14)
        w[3] = 0.0
        Qo = Q.copy()
        Qo[3] += 1e4
        keep = np.arange(14) != 3
        c = register(P, Qo, w, scale=True)
        d = register(P[keep], Q[keep], w[keep], scale=True)
        assert np.allclose(c.matrix, d.matrix, rtol=0, atol=1e-12)
        assert c.rmse == pytest.approx(d.rmse, rel=1e-10)
        for factor in (1e-150, 3.0, 1e150):
            e = register(P, Q, w * factor, scale=True)
            f = register(P, Q, w, scale=True)
            assert np.allclose(e.matrix, f.matrix, rtol=0, atol=1e-12)


# ==================================================================================================
# Batches
# ==================================================================================================

@pytest.mark.parametrize("method", rotorreg.METHODS)
@pytest.mark.parametrize("lead", [(7,), (2, 3)])
@pytest.mark.parametrize("scale", [False, True])
@pytest.mark.parametrize("wkind", ["none", "shared", "per-member"])
def test_batched_equals_looped(method, lead, scale, wkind):
    """Guards batched register: R, t, s, degeneracy, iterations, residuals and rmse equal the looped ones."""
    rng = _rng(20)
    n = 12
    size = int(np.prod(lead))
    qs = O.random_quaternions(rng, size)
    R = O.quat_to_matrix(qs).reshape(lead + (3, 3))
    P = rng.normal(size=lead + (n, 3)) + 3.0 * rng.normal(size=lead + (1, 3))
    s = rng.uniform(0.5, 2.0, size=lead + (1, 1))
    Q = s * np.einsum("...ij,...nj->...ni", R, P) + rng.normal(size=lead + (1, 3)) + 0.05 * rng.normal(size=P.shape)
    w = {"none": None, "shared": rng.uniform(0.1, 2, n), "per-member": rng.uniform(0.1, 2, lead + (n,))}[wkind]
    res = register(P, Q, w, scale=scale, method=method)
    assert res.rotation.shape == lead + (3, 3) and res.translation.shape == lead + (3,)
    assert res.matrix.shape == lead + (4, 4) and res.quaternion.shape == lead + (4,)
    assert res.residuals.shape == lead + (n,) and np.shape(res.rmse) == lead
    if scale:
        assert np.shape(res.scale) == lead
    X = rng.normal(size=(5, 3))
    for idx in np.ndindex(*lead):
        wi = None if w is None else (w if w.ndim == 1 else w[idx])
        one = register(P[idx], Q[idx], wi, scale=scale, method=method)
        # the paper's hyperplane sum amplifies rounding (≈1.6e-16/d near its singular family), so the
        # batched and single moments' last-bit differences may grow to ~1e-13 there
        tol = 1e-11 if method == "paper" else 1e-13
        assert np.abs(one.rotation - res.rotation[idx]).max() <= tol
        assert np.abs(one.translation - res.translation[idx]).max() <= 10 * tol
        assert one.scale == pytest.approx(np.asarray(res.scale)[idx] if scale else 1.0, rel=1e-13)
        assert one.degeneracy == pytest.approx(res.degeneracy[idx], rel=1e-10)
        # rounding of the moments differs between the paths: a stopping test may fire one step apart
        assert abs(one.iterations - res.iterations[idx]) <= 1 and res.iterations[idx] <= NEWTON_CAP
        assert np.allclose(one.residuals, res.residuals[idx], rtol=1e-10, atol=1e-13)
        assert one.rmse == pytest.approx(res.rmse[idx], rel=1e-10)
        assert np.allclose(one.apply(X), res.apply(X)[idx], rtol=0, atol=10 * tol)
    inv = res.inverse()
    assert np.allclose(inv.apply(res.apply(P)), P, rtol=0, atol=1e-11)
    with pytest.raises(InputError):
        res.to_dict()                                  # a batch has no single JSON form


def test_batched_degenerate_member_named():
    """Guards register batches: one collinear member raises, naming the member, unless allowed."""
    rng = _rng(21)
    P = rng.normal(size=(2, 3, 8, 3))
    P[1, 0] = np.outer(np.arange(8.0), [0.0, 1.0, 1.0])
    Q = P + 1.0
    with pytest.raises(DegenerateError, match=r"member \(1, 0\)") as info:
        register(P, Q)
    assert info.value.index == (1, 0)
    res = register(P, Q, allow_degenerate=True)
    assert res.degeneracy[1, 0] < 1e-10 and (res.degeneracy >= 1e-10).sum() == 5
    assert np.allclose(res.translation[0, 0], 1.0, atol=1e-13)


# ==================================================================================================
# Degenerate data
# ==================================================================================================

def _register_degenerate_cases():
    rng = _rng(22)
    line = np.outer(np.linspace(-1, 4, 9), [2.0, -1.0, 0.5]) + [10.0, 0, 0]
    R = O.quat_to_matrix(O.random_quaternions(rng, 1)[0])
    cube, octa = O.cube(), O.octahedron()
    return {
        "N=1": (np.array([[1.0, 2.0, 3.0]]), np.array([[0.0, 1.0, -1.0]])),
        "N=2": (np.array([[1.0, 2.0, 3.0], [0.0, -1.0, 5.0]]), np.array([[0.0, 1.0, -1.0], [2.0, 2.0, 2.0]])),
        "collinear": (line, line @ R.T + 3.0),
        "collinear-noisy": (line, line @ R.T + 1e-3 * rng.normal(size=line.shape)),
        "coincident": (np.ones((6, 3)), rng.normal(size=(6, 3))),
        "cube-negated": (cube + 5.0, -cube - 2.0),
        "octahedron-negated": (octa, -octa),
        "octahedron-rotated-negated": (octa - 1.0, -(octa @ R.T) + 7.0),
    }


REG_DEGENERATE = _register_degenerate_cases()


@pytest.mark.parametrize("name", list(REG_DEGENERATE))
@pytest.mark.parametrize("scale", [False, True])
def test_register_degenerate(name, scale):
    """Guards register on undetermined problems (N ≤ 2, collinear, coincident, symmetric −source):
    DegenerateError with g_H; allowed, a proper optimal transform (residual = SVD optimum), flagged."""
    P, Q = REG_DEGENERATE[name]
    with pytest.raises(DegenerateError) as info:
        register(P, Q, scale=scale)
    assert info.value.degeneracy < 1e-10 and "g_H" in str(info.value)
    res = register(P, Q, scale=scale, allow_degenerate=True)
    assert res.degeneracy < 1e-10 and not res.well_determined
    R = res.rotation
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-14 and np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    assert np.all(np.isfinite(res.matrix))
    s, Ro, t = O.umeyama(P, Q, with_scale=scale)
    oracle = np.sum(np.linalg.norm(Q - (s * P @ Ro.T + t), axis=1) ** 2)
    mine = np.sum(res.residuals**2)
    assert mine == pytest.approx(oracle, rel=1e-10, abs=1e-12 * np.sum((Q - Q.mean(0)) ** 2) + 1e-24)


def test_register_degenerate_messages():
    """Guards the degenerate messages: they say why (too few points / collinear / symmetric)."""
    msgs = {}
    for name in ("N=1", "N=2", "collinear", "octahedron-negated"):
        with pytest.raises(DegenerateError) as info:
            register(*REG_DEGENERATE[name])
        msgs[name] = str(info.value)
    assert "1 point pair" in msgs["N=1"]
    assert "2 point pairs" in msgs["N=2"]
    assert "collinear" in msgs["collinear"]
    assert "symmetric" in msgs["octahedron-negated"]


# ==================================================================================================
# Argument checking specific to register
# ==================================================================================================

def test_register_bad_arguments():
    """Guards register's own validation: shapes, N = 0, method, weights (InputError naming them)."""
    A = _rng(23).normal(size=(6, 3))
    cases = [
        ((A, A[:5]), {}, "target"),
        ((np.zeros((0, 3)), np.zeros((0, 3))), {}, "N = 0"),
        ((A, A), {"method": "umeyama"}, "method"),
        ((A, A), {"weights": -np.ones(6)}, "weights"),
        ((A, A), {"weights": np.zeros(6)}, "weights"),
        ((A, A), {"weights": np.ones((2, 6))}, "weights"),
        ((A[:, :2], A[:, :2]), {}, "source"),
    ]
    for args, kwargs, needle in cases:
        with pytest.raises(InputError, match=needle):
            register(*args, **kwargs)
        with pytest.raises(ValueError):
            register(*args, scale=True, **kwargs)


# ==================================================================================================
# Property-based
# ==================================================================================================

_quats = st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4).filter(lambda t: sum(x * x for x in t) > 1e-2)


@PROPERTY
@given(q=_quats, n=st.integers(3, 40), exp=st.integers(-140, 140), log_s=st.floats(-3, 3),
       sigma=st.sampled_from([0.0, 1e-4, 0.1]), weighted=st.booleans(), with_scale=st.booleans(),
       seed=st.integers(0, 2**32 - 1))
def test_property_register_matches_umeyama(q, n, exp, log_s, sigma, weighted, with_scale, seed):
    """Property: for any rotation, size, coordinate scale, similarity scale, noise and weights, register
    equals the SVD-Umeyama oracle (and is exact for noise-free data)."""
    rng = _rng(seed)
    s_true = 10.0**log_s if with_scale else 1.0
    P, Q, R, t = _problem(rng, n, q=O.canonical(q), s=s_true, sigma=sigma)
    w = rng.uniform(0.05, 5.0, n) if weighted else None
    s, Ro, to = O.umeyama(P, Q, w, with_scale=with_scale)
    g = O.gap_oracle(P - P.mean(0), Q - Q.mean(0), w)
    assume(g > 1e-6)
    c = 10.0**exp
    res = register(c * P, c * Q, w, scale=with_scale)
    bound = max(1e-10 if sigma else MAX_ERR, 20 * EPS / g)
    assert O.rot_error(res.rotation, Ro) <= bound
    assert res.scale == pytest.approx(s, rel=1e-10)
    assert np.abs(res.translation / c - to).max() <= 1e-9 * (1 + np.abs(to).max())
    if sigma == 0.0:
        assert O.rot_error(res.rotation, R) <= bound
    assert res.iterations <= NEWTON_CAP


# --- the two moment paths (one Gram product for small N, a chunked pass for large N) -------------

@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("offset", [0.0, 1e3])
@pytest.mark.parametrize("n", [5, 1000, 40_000])
def test_chunked_and_gram_moment_paths_agree(monkeypatch, weighted, offset, n):
    """Guards the large-N chunked pass (provisional centre, residual-mean refinement, strided dots)
    against the small-N Gram path and the SVD oracle, for register and estimate_rotation."""
    import importlib

    reg = importlib.import_module("rotorreg.registration")
    rng = np.random.default_rng(n)
    R = O.quat_to_matrix(O.random_quaternions(rng, 1)[0])
    P = rng.normal(size=(n, 3)) * [3.0, 1.0, 0.5] + offset
    Q = P @ R.T + [1.0, -2.0, 0.5] + 1e-3 * rng.normal(size=(n, 3))
    w = rng.uniform(0.1, 2.0, n) if weighted else None
    results = {}
    for small in (10**9, 0):               # every N through the Gram path, then through the chunked one
        monkeypatch.setattr(reg, "_SMALL_N", small)
        results[small] = (rotorreg.register(P, Q, w), rotorreg.estimate_rotation(P - P.mean(0), Q - Q.mean(0), w))
    (ra, ea), (rb, eb) = results.values()
    assert np.abs(ra.rotation - rb.rotation).max() < 1e-12
    assert np.abs(ra.translation - rb.translation).max() < 1e-12 * (1 + offset)
    assert np.abs(ea.matrix - eb.matrix).max() < 1e-12
    assert ra.degeneracy == pytest.approx(rb.degeneracy, rel=1e-9)
    assert np.allclose(ra.centroid_source, rb.centroid_source, rtol=0, atol=1e-12 * (1 + offset))
    # and both match an independent weighted Kabsch
    ww = np.ones(n) if w is None else w
    cp, cq = ww @ P / ww.sum(), ww @ Q / ww.sum()
    H = (P - cp).T @ ((Q - cq) * ww[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R_svd = Vt.T @ D @ U.T
    assert np.abs(rb.rotation - R_svd).max() < 1e-10


def test_chunked_path_reports_nonfinite_input(monkeypatch):
    """Guards NaN detection in the chunked pass: the first bad row is named."""
    import importlib

    reg = importlib.import_module("rotorreg.registration")
    monkeypatch.setattr(reg, "_SMALL_N", 0)
    P = np.random.default_rng(0).normal(size=(30_000, 3))
    Q = P.copy()
    Q[12_345, 1] = np.nan
    with pytest.raises(rotorreg.InputError, match="12345"):
        rotorreg.register(P, Q)


# --- hardening: arguments, weights, huge coordinates -----------------------------------------------

def _hard_pair(n=20, seed=70):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, 3))
    c, s = np.cos(0.5), np.sin(0.5)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return P, P @ R.T + [5.0, -7.0, 2.0], R


@pytest.mark.parametrize("w", [4.9e-324, 1e-300, 1e-8, 1.0, 1e8, 1e300, 1e307, 1e308])
def test_uniformly_scaled_weights_do_not_change_the_result(w):
    """Guards unnormalised weights: all 4.9e-324 was 'symmetric point set', 1e307 gave t = 0 and a
    rotation 2.6 rad off, 1e308 an internal LinAlgError."""
    P, Q, R = _hard_pair()
    ref = rotorreg.register(P, Q)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = rotorreg.register(P, Q, np.full(len(P), w))
    assert np.abs(res.rotation - R).max() < 1e-14
    assert np.abs(res.translation - [5.0, -7.0, 2.0]).max() < 1e-13
    assert res.rmse == pytest.approx(ref.rmse, abs=1e-14)


@pytest.mark.parametrize("bad,name", [
    (lambda P: P + 0j, "complex"), (lambda P: P > 0, "booleans"), (lambda P: P.astype(str), "strings"),
    (lambda P: [[1.0, 2.0, 3.0], [1.0, 2.0]], "source"),
])
def test_non_real_points_are_input_errors(bad, name):
    """Guards library coercions: complex (imaginary part dropped, rmse 0), bool and string arrays were
    accepted."""
    P, Q, _ = _hard_pair()
    with pytest.raises(rotorreg.InputError, match=name):
        rotorreg.register(bad(P), Q)


@pytest.mark.parametrize("kwargs,match", [
    ({"scale": "yes"}, "scale"), ({"allow_degenerate": 1}, "allow_degenerate"),
    ({"robust": "tls", "inlier_threshold": "1"}, "inlier_threshold"),
    ({"robust": "tls", "inlier_threshold": True}, "inlier_threshold"),
    ({"robust": "tls", "inlier_threshold": float("nan")}, "inlier_threshold"),
])
def test_bad_option_values_are_input_errors(kwargs, match):
    P, Q, _ = _hard_pair()
    with pytest.raises(rotorreg.InputError, match=match):
        rotorreg.register(P, Q, **kwargs)


def test_apply_of_non_points_is_an_input_error():
    P, Q, _ = _hard_pair()
    with pytest.raises(rotorreg.InputError, match="points"):
        rotorreg.register(P, Q).apply("abc")


@pytest.mark.parametrize("scale", [1e150, 1e200, 1e300])
def test_metrics_of_huge_coordinates_are_finite_and_strict_json(scale):
    """Guards metric overflow: at coordinates ~1e300 rmse/max/median were inf and the JSON held
    `Infinity`, which strict parsers refuse."""
    import json

    P, Q, _ = _hard_pair()
    rng = np.random.default_rng(71)
    Q = Q + 1e-3 * rng.normal(size=Q.shape)
    small = rotorreg.register(P, Q).to_dict()["metrics"]
    d = rotorreg.register(P * scale, Q * scale).to_dict()

    def refuse(constant):
        raise AssertionError(f"non-finite JSON constant {constant}")

    json.loads(json.dumps(d, allow_nan=False), parse_constant=refuse)
    for key in ("rmse_before", "rmse", "max", "median"):
        assert d["metrics"][key] == pytest.approx(small[key] * scale, rel=1e-9), key


@pytest.mark.skipif(rotorreg.kernel.kernel_name() != "compiled", reason="the compiled kernel is not built")
@pytest.mark.parametrize("n", [4, 70_000])
def test_compiled_residual_pass_matches_the_numpy_reference(n):
    """The report's residuals (one compiled pass, residuals.c) agree with the numpy reference to a few ulp of
    the largest distance, at every N, and both report a NaN input the same way (the metrics then rescale)."""
    from rotorreg import kernel as K

    rng = np.random.default_rng(n)
    P, Q = rng.normal(size=(n, 3)) * 1e3, rng.normal(size=(n, 3)) * 1e3 + 5
    res = register(P, Q)
    compiled = res.residuals
    before = K.kernel_name()
    try:
        K.select("numpy")
        ref = register(P, Q).residuals
    finally:
        K.select(before)
    assert compiled.shape == ref.shape == (n,)
    assert np.max(np.abs(compiled - ref)) <= 8 * np.finfo(float).eps * ref.max()
    assert res.rmse == pytest.approx(math.sqrt(np.mean(ref**2)), rel=1e-14)
    out = np.empty(n)
    A, t = np.eye(3), np.zeros(3)
    P[n // 2, 1] = np.nan
    assert math.isnan(K.compiled().distances(P, Q, A, t, out))
    with pytest.raises(ValueError, match="P must be"):
        K.compiled().distances(P[:, :2].copy(), Q, A, t, out)
