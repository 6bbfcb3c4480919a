"""rotorreg.estimate_rotation and the estimators behind ``method=``: accuracy, the paper's flaw,
scales, batches, iteration caps, degeneracy, argument checking, weights and the g_H measure.

Every reference value comes from ``tests/oracles.py`` (numpy SVD / eigvalsh, scipy rotations); no
oracle imports rotorreg. Rotation errors are ``‖R_est − R_true‖_F/√2`` or the atan2 angle of the
relative quaternion (never ``arccos`` of the trace, which resolves only √ε near 0).
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import oracles as O
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import rotorreg
from rotorreg import DegenerateError, EstimationError, InputError, RotorregError, estimate_rotation
from rotorreg.rotor import NEWTON_CAP

EPS = O.EPS
#: The acceptance bound for any noise-free rotation.
MAX_ERR = 1e-13
#: Precision-regression guards (measured: median ≈ 3.6e-16, p95 ≈ 7e-16, max ≈ 1.2e-15).
MEDIAN_ERR = 1e-15
P95_ERR = 2.5e-15

PROPERTY = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _rng(seed):
    return np.random.default_rng(seed)


def _pure(rng, q, n=20, scale=1.0):
    """Noise-free Wahba data for the rotation ``q``: ``(P, Q, R)`` with ``Q = P @ R.T``."""
    R = O.quat_to_matrix(q)
    P = scale * rng.normal(size=(n, 3))
    return P, P @ R.T, R


def _errors(qs, rng, n=20, scale=1.0, **kw):
    """Matrix and quaternion errors of estimate_rotation over the quaternions ``qs``."""
    em, eq = [], []
    for q in qs:
        P, Q, R = _pure(rng, q, n, scale)
        est = estimate_rotation(P, Q, **kw)
        em.append(O.rot_error(est.matrix, R))
        eq.append(O.quat_angle_error(est.quaternion, q))
        assert est.iterations <= NEWTON_CAP
    return np.array(em), np.array(eq)


def _assert_precise(err, max_err=MAX_ERR, median=MEDIAN_ERR, p95=P95_ERR):
    assert np.all(np.isfinite(err))
    assert err.max() <= max_err, f"max error {err.max():.3g} > {max_err:g}"
    assert np.median(err) <= median, f"median error {np.median(err):.3g} > {median:g}"
    assert np.percentile(err, 95) <= p95, f"95th percentile {np.percentile(err, 95):.3g} > {p95:g}"


# ==================================================================================================
# The oracles themselves
# ==================================================================================================

def test_oracles_are_consistent():
    """Guards the test oracles: Kabsch, Horn-by-quaternion-algebra and the closed-form gap agree."""
    rng = _rng(0)
    for q in O.random_quaternions(rng, 20):
        P, Q, R = _pure(rng, q, 12)
        assert O.rot_error(O.kabsch(P, Q), R) < 1e-14
        lam, V = np.linalg.eigh(O.horn_matrix_oracle(P, Q))
        assert O.quat_angle_error(V[:, 3], q) < 1e-14
        assert lam[3] == pytest.approx((P * P).sum(), rel=1e-13)
        assert O.gap_oracle(P, Q) == pytest.approx(O.gap_noise_free_oracle(P), rel=1e-10)
    for q in O.named_singular_quats():
        assert abs(q @ O.SINGULAR_S) < 1e-15
    assert np.abs(O.singular_family(rng, 50) @ O.SINGULAR_S).max() < 1e-15
    assert np.allclose(np.abs(O.near_singular(rng, 50, 1e-5) @ O.SINGULAR_S) / 2, 1e-5, rtol=1e-6)


# ==================================================================================================
# Noise-free accuracy
# ==================================================================================================

def test_noise_free_random_rotations_precision():
    """Guards the headline precision: ≤ 1e-13 rad always, ~1e-15 typically, over 1000 rotations."""
    rng = _rng(1)
    em, eq = _errors(O.random_quaternions(rng, 1000), rng)
    _assert_precise(em)
    _assert_precise(eq)


def test_noise_free_random_rotations_precision_batched():
    """Guards the batched (vectorised) code path's precision on 1000 problems at once."""
    rng = _rng(2)
    qs = O.random_quaternions(rng, 1000)
    R = O.quat_to_matrix(qs)
    P = rng.normal(size=(1000, 20, 3))
    Q = np.einsum("bij,bnj->bni", R, P)
    est = estimate_rotation(P, Q)
    assert est.matrix.shape == (1000, 3, 3) and est.quaternion.shape == (1000, 4)
    _assert_precise(O.rot_error(est.matrix, R))
    _assert_precise(O.quat_angle_error(est.quaternion, qs))
    assert np.all(est.iterations <= NEWTON_CAP)


@pytest.mark.parametrize("n", [3, 4, 20, 1000])
def test_identity_rotation(n):
    """Guards the identity (q = (1,0,0,0)): no spurious rotation, w ≥ 0, for any N."""
    rng = _rng(3)
    P = rng.normal(size=(n, 3))
    est = estimate_rotation(P, P.copy())
    assert O.rot_error(est.matrix, np.eye(3)) <= 1e-15
    assert est.quaternion[0] > 0
    assert O.quat_angle_error(est.quaternion, [1.0, 0, 0, 0]) <= 1e-15


def _half_turn_axes(rng):
    fixed = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (-1, 0, 0), (1, 1, 0), (0, 1, 1), (1, 0, -1),
             (1, 1, 1), (1, -1, 1), (-1, 2, 3), (1e-9, 0, 1), (1, 1e-12, 0)]
    return [np.array(a, float) for a in fixed] + list(rng.normal(size=(200, 3)))


def test_half_turns_about_many_axes():
    """Guards 180° rotations (w = 0, where sign choices and Shepperd branches matter)."""
    rng = _rng(4)
    qs = [O.axis_angle_quat(a, math.pi) for a in _half_turn_axes(rng)]
    em, eq = [], []
    for q in qs:
        P, Q, R = _pure(rng, q)
        est = estimate_rotation(P, Q)
        assert est.quaternion[0] >= 0
        assert abs(np.linalg.norm(est.quaternion) - 1) < 4 * EPS
        em.append(O.rot_error(est.matrix, R))
        eq.append(O.quat_angle_error(est.quaternion, q))
    _assert_precise(np.array(em))
    _assert_precise(np.array(eq))


def test_singular_family_sampled():
    """Guards singularity-freedom on the paper's whole family q_w − q_x + q_y − q_z = 0 (500 samples)."""
    rng = _rng(5)
    em, eq = _errors(O.singular_family(rng, 500), rng)
    _assert_precise(em)
    _assert_precise(eq)


@pytest.mark.parametrize("axis,deg", O.NAMED_SINGULAR, ids=[f"{d:g}deg-{a}" for a, d in O.NAMED_SINGULAR])
@pytest.mark.parametrize("n", [3, 20])
def test_named_singular_members(axis, deg, n):
    """Guards the named members of the singular family (90° about +x, −y, +z; 120°; 60°; 180°…)."""
    rng = _rng(6)
    q = O.axis_angle_quat(axis, math.radians(deg))
    em, eq = _errors([q] * 20, rng, n=n)
    assert em.max() <= MAX_ERR and eq.max() <= MAX_ERR
    assert np.median(em) <= 2 * MEDIAN_ERR


def test_named_singular_members_exact_data():
    """Guards exactly representable singular cases (integer data, B with exact zeros)."""
    Rx = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])          # 90° about x
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])          # 90° about z
    for R in (Rx, Rz, Rx.T @ Rz):
        for P in (np.eye(3), np.array([[1.0, 2, 3], [-1, 0, 2], [4, 1, -2], [0, 0, 1]])):
            est = estimate_rotation(P, P @ R.T)
            assert O.rot_error(est.matrix, R) <= 1e-15


@pytest.mark.parametrize("d", [1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3])
def test_near_singular_family(d):
    """Guards the neighbourhood of the family, where the paper's error grows like 1.6e-16/d."""
    rng = _rng(7)
    em, eq = _errors(O.near_singular(rng, 60, d), rng)
    _assert_precise(em)
    _assert_precise(eq)


@pytest.mark.parametrize("kind", ["random", "singular", "half-turn"])
def test_planar_point_sets(kind):
    """Guards planar sources (one zero principal moment): still exact, g_H ≈ 1 when isotropic."""
    rng = _rng(8)
    qs = {"random": O.random_quaternions(rng, 100), "singular": O.singular_family(rng, 100),
          "half-turn": [O.axis_angle_quat(a, math.pi) for a in rng.normal(size=(100, 3))]}[kind]
    errs = []
    for q in qs:
        plane = O.quat_to_matrix(O.random_quaternions(rng, 1)[0])
        P = np.c_[rng.normal(size=(15, 2)), np.zeros(15)] @ plane.T
        R = O.quat_to_matrix(q)
        est = estimate_rotation(P, P @ R.T)
        errs.append(O.rot_error(est.matrix, R))
    _assert_precise(np.array(errs))
    # planar isotropic set (a regular hexagon) in a tilted plane: g_H = 1
    P = O.regular_polygon(6) @ plane.T
    est = estimate_rotation(P, P @ R.T)
    assert est.degeneracy == pytest.approx(1.0, abs=1e-12)   # μ2 = μ3 double: rechecked by eigvalsh
    assert O.rot_error(est.matrix, R) <= 1e-15 * 4


@pytest.mark.parametrize("kind", ["random", "singular", "half-turn"])
def test_three_points(kind):
    """Guards the minimal non-degenerate case N = 3 (a triangle, hence planar)."""
    rng = _rng(9)
    qs = {"random": O.random_quaternions(rng, 200), "singular": O.singular_family(rng, 200),
          "half-turn": [O.axis_angle_quat(a, math.pi) for a in rng.normal(size=(200, 3))]}[kind]
    errs, ratio = [], []
    for q in qs:
        P, Q, R = _pure(rng, q, 3)
        est = estimate_rotation(P, Q)
        errs.append(O.rot_error(est.matrix, R))
        ratio.append(errs[-1] * est.degeneracy / EPS)
    assert max(errs) <= MAX_ERR
    assert np.median(errs) <= 2 * MEDIAN_ERR
    assert max(ratio) <= 20


def test_two_non_parallel_vectors_determine_a_rotation():
    """Guards that estimate_rotation (no translation) does not over-reject: 2 non-parallel vectors
    fix a rotation (only register, which also fits a translation, needs 3 points)."""
    rng = _rng(10)
    for q in O.random_quaternions(rng, 50):
        P, Q, R = _pure(rng, q, 2)
        est = estimate_rotation(P, Q)
        assert est.degeneracy > 1e-10
        assert O.rot_error(est.matrix, R) <= 20 * EPS / est.degeneracy


def test_matrix_and_quaternion_agree_and_are_proper():
    """Guards the output contract: unit quaternion with w ≥ 0, proper orthonormal matrix matching it."""
    rng = _rng(11)
    for q in np.vstack([O.random_quaternions(rng, 50), O.singular_family(rng, 50)]):
        P, Q, R = _pure(rng, q)
        Qn = Q + 0.1 * rng.normal(size=Q.shape)
        est = estimate_rotation(P, Qn)
        assert est.quaternion.shape == (4,) and est.matrix.shape == (3, 3)
        assert est.quaternion[0] >= 0
        assert abs(np.linalg.norm(est.quaternion) - 1) <= 4 * EPS
        assert np.abs(est.matrix @ est.matrix.T - np.eye(3)).max() <= 1e-15 * 8
        assert np.linalg.det(est.matrix) == pytest.approx(1.0, abs=1e-14)
        assert O.rot_error(est.matrix, O.quat_to_matrix(est.quaternion)) <= 1e-15 * 4


# ==================================================================================================
# Noisy data: the least-squares optimum
# ==================================================================================================

@pytest.mark.parametrize("method", ["rotor", "svd", "horn"])
def test_noisy_matches_kabsch(method):
    """Guards optimality: with noise (and weights) every estimator finds the SVD-Kabsch optimum ≤ 1e-10 rad."""
    rng = _rng(12)
    worst = 0.0
    for i in range(200):
        q = O.random_quaternions(rng, 1)[0] if i % 2 else O.singular_family(rng, 1)[0]
        n = int(rng.integers(4, 60))
        P, Q, R = _pure(rng, q, n)
        Q = Q + rng.choice([1e-3, 0.1, 1.0]) * rng.normal(size=Q.shape)
        w = None if i % 3 == 0 else rng.uniform(0.0, 3.0, size=n)
        est = estimate_rotation(P, Q, w, method=method)
        ref = O.kabsch(P, Q, w)
        worst = max(worst, O.rot_error(est.matrix, ref))
        assert est.iterations <= NEWTON_CAP
    assert worst <= 1e-10


def test_noisy_optimum_on_the_singular_family():
    """Guards noisy data whose exact optimum lies on the singular family (noise does not move it off)."""
    rng = _rng(13)
    qs = list(O.singular_family(rng, 60)) + O.named_singular_quats()
    errs = []
    for q in qs:
        R = O.quat_to_matrix(q)
        P = rng.normal(size=(25, 3))
        w = rng.uniform(0.5, 2.0, size=25)
        Q = (P + O.known_optimum_noise(rng, P, 0.2, w)) @ R.T
        est = estimate_rotation(P, Q, w)
        errs.append(O.rot_error(est.matrix, R))
        assert O.rot_error(est.matrix, O.kabsch(P, Q, w)) <= 1e-10
    assert max(errs) <= 1e-13


def test_unrelated_target_matches_kabsch_residual():
    """Guards pure-noise problems (target independent of source): still the optimum, by residual."""
    rng = _rng(14)
    for _ in range(100):
        P, Q = rng.normal(size=(2, 8, 3))
        est = estimate_rotation(P, Q, allow_degenerate=True)
        ref = O.kabsch(P, Q)
        e_res, r_res = O.wahba_residual(P, Q, est.matrix), O.wahba_residual(P, Q, ref)
        assert e_res <= r_res * (1 + 1e-12) + 1e-12
        if O.gap_oracle(P, Q) > 1e-3:
            assert O.rot_error(est.matrix, ref) <= 1e-10


# ==================================================================================================
# Scales and offsets
# ==================================================================================================

SCALES = [1e-150, 1e-100, 1e-40, 1e-8, 1e8, 1e40, 1e100, 1e150]


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("scale", SCALES)
def test_extreme_scales(scale):
    """Guards overflow/underflow: coordinates from 1e-150 to 1e150 are as accurate as at scale 1."""
    rng = _rng(15)
    qs = np.vstack([O.random_quaternions(rng, 60), O.singular_family(rng, 20)])
    em, eq = _errors(qs, rng, scale=scale)
    _assert_precise(em)
    _assert_precise(eq)


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("a,b", [(1e-150, 1e150), (1e150, 1e-150), (1e-150, 1.0), (1.0, 1e150), (3e-77, 7e123)])
def test_source_and_target_of_different_magnitudes(a, b):
    """Guards the Wahba optimum's invariance to scaling source and target separately (and g_H's)."""
    rng = _rng(16)
    for q in np.vstack([O.random_quaternions(rng, 20), O.singular_family(rng, 5)]):
        P, Q, R = _pure(rng, q)
        base = estimate_rotation(P, Q)
        est = estimate_rotation(a * P, b * Q)
        assert O.rot_error(est.matrix, R) <= MAX_ERR
        assert est.degeneracy == pytest.approx(base.degeneracy, rel=1e-12)


@pytest.mark.filterwarnings("error")
def test_batch_mixing_extreme_scales():
    """Guards batched rescaling: each member is rescaled on its own, so a batch mixing 1e-150 and 1e150
    problems gives the same results as solving them one by one."""
    rng = _rng(17)
    qs = O.random_quaternions(rng, 4)
    R = O.quat_to_matrix(qs)
    P = rng.normal(size=(4, 10, 3)) * np.array([1e-150, 1.0, 1e100, 1e150])[:, None, None]
    Q = np.einsum("bij,bnj->bni", R, P)
    est = estimate_rotation(P, Q)
    assert O.rot_error(est.matrix, R).max() <= MAX_ERR
    for i in range(4):
        assert est.degeneracy[i] == pytest.approx(estimate_rotation(P[i], Q[i]).degeneracy, rel=1e-12)


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("scale", [1e-300, 1e-200, 1e-165, 1e160, 1e200, 1e300])
def test_scales_beyond_specified_range(scale):
    """Guards the full double range beyond the specified 1e±150: squares that underflow to exactly 0
    (coordinates ≲ 1e-162) must not be taken for coincident points, and squares that overflow
    (coordinates ≳ 1e154) must not leak a RuntimeWarning."""
    rng = _rng(18)
    em, _ = _errors(O.random_quaternions(rng, 10), rng, scale=scale)
    assert em.max() <= MAX_ERR


def offset_direction():
    return np.array([1.0, 0.3, -0.2])


def _offset_problem(rng, offset, n=20):
    direction = offset_direction()
    q = O.random_quaternions(rng, 1)[0]
    R = O.quat_to_matrix(q)
    P = rng.normal(size=(n, 3)) + offset * direction
    return P, P @ R.T, R


@pytest.mark.parametrize("offset", [1e2, 1e3, 1e4, 1e5])
def test_uncentred_offset_reports_poor_conditioning(offset):
    """Guards .degeneracy on uncentred data: a common offset c ≫ spread σ makes g_H ≈ 4σ²/c² small;
    it must equal the closed-form oracle and flag the problem as not well determined."""
    rng = _rng(19)
    for _ in range(10):
        P, Q, R = _offset_problem(rng, offset)
        est = estimate_rotation(P, Q)
        g = O.gap_noise_free_oracle(P)
        assert est.degeneracy == pytest.approx(g, rel=1e-3)
        rough = 4.0 / np.sum(offset_direction() ** 2) / offset**2      # 4σ²/|c|², up to sampling
        assert rough / 3 < g < 3 * rough
        assert est.well_determined == (g >= 1e-4)
        assert est.determined


def test_uncentred_offset_1e6_raises_with_the_measure():
    """Guards the rejection of uncentred data with offset 1e6 (g_H ≈ 3e-12 < 1e-10): DegenerateError
    carrying g_H; with allow_degenerate=True the same small g_H is returned and flagged."""
    rng = _rng(20)
    P, Q, R = _offset_problem(rng, 1e6)
    g = O.gap_noise_free_oracle(P)
    with pytest.raises(DegenerateError) as info:
        estimate_rotation(P, Q)
    assert info.value.degeneracy == pytest.approx(g, rel=1e-2)
    est = estimate_rotation(P, Q, allow_degenerate=True)
    assert est.degeneracy == pytest.approx(g, rel=1e-2) and not est.determined
    assert est.iterations <= NEWTON_CAP


@pytest.mark.parametrize("method", ["rotor", "svd", "horn"])
@pytest.mark.parametrize("offset", [1e1, 1e2, 1e3, 1e4, 1e5])
def test_uncentred_accuracy_limited_only_by_conditioning(offset, method):
    """Guards the error floor ≈ 2ε/g_H of ill-conditioned (but determined) problems: the estimate
    is never worse than 20ε/g_H (on these data SVD stays ≤ 1.1ε/g_H and eigh ≤ 6.2ε/g_H)."""
    rng = _rng(21)
    worst = 0.0
    for _ in range(40):
        P, Q, R = _offset_problem(rng, offset)
        est = estimate_rotation(P, Q, allow_degenerate=True, method=method)
        worst = max(worst, O.rot_error(est.matrix, R) * est.degeneracy / EPS)
    assert worst <= 20, f"error = {worst:.3g}·ε/g_H"


@pytest.mark.parametrize("method", ["rotor", "svd", "horn"])
@pytest.mark.parametrize("thickness", [1e-1, 1e-2, 1e-3, 1e-4, 1e-5])
def test_thin_sets_accuracy_limited_only_by_conditioning(thickness, method):
    """Guards nearly collinear (thin) centred sets, g_H ≈ 4·thickness²: error ≤ 20ε/g_H, never garbage
    while g_H ≥ 1e-10 (no DegenerateError is raised, so a wrong answer would be silent). On these data
    SVD stays ≤ 1.7ε/g_H and eigh ≤ 6.9ε/g_H."""
    rng = _rng(22)
    worst = 0.0
    for _ in range(40):
        q = O.random_quaternions(rng, 1)[0]
        R = O.quat_to_matrix(q)
        P = rng.normal(size=(20, 3)) * [1.0, thickness, thickness]
        res = rotorreg.register(P, P @ R.T + rng.normal(size=3), method=method)
        worst = max(worst, O.rot_error(res.rotation, R) * res.degeneracy / EPS)
    assert worst <= 20, f"error = {worst:.3g}·ε/g_H"


# ==================================================================================================
# method="paper": the published Algorithm 1 and its flaw
# ==================================================================================================

def _paper_error(P, Q, R):
    """Rotation error of method='paper', or inf when it raises EstimationError."""
    try:
        est = estimate_rotation(P, Q, method="paper")
    except EstimationError:
        return math.inf
    assert est.iterations <= NEWTON_CAP
    return O.rot_error(est.matrix, R)


@pytest.mark.parametrize("axis,deg", O.NAMED_SINGULAR, ids=[f"{d:g}deg-{a}" for a, d in O.NAMED_SINGULAR])
def test_paper_fails_on_named_members_where_rotor_passes(axis, deg):
    """Documents the paper's flaw: Algorithm 1 (fixed right-hand side s = (1,−1,1,−1), eq. 5.7)
    returns garbage on the singular family, while the default estimator is exact on the same data."""
    rng = _rng(23)
    R = O.quat_to_matrix(O.axis_angle_quat(axis, math.radians(deg)))
    paper = []
    for _ in range(20):
        P = rng.normal(size=(20, 3))
        Q = P @ R.T
        paper.append(_paper_error(P, Q, R))
        assert O.rot_error(estimate_rotation(P, Q).matrix, R) <= MAX_ERR
    # On the family the paper's output is rounding noise: usually far off, occasionally right by luck.
    assert np.median(paper) > 1e-3
    assert max(paper) > 0.5


def test_paper_fails_on_the_sampled_family_where_rotor_passes():
    """Documents the flaw on the whole 2-parameter family (not just the named members)."""
    rng = _rng(24)
    paper, rotor = [], []
    for q in O.singular_family(rng, 200):
        P, Q, R = _pure(rng, q)
        paper.append(_paper_error(P, Q, R))
        rotor.append(O.rot_error(estimate_rotation(P, Q).matrix, R))
    paper = np.array(paper)
    assert paper.min() > 1e-3
    assert np.median(paper) > 0.1
    _assert_precise(np.array(rotor))


def test_paper_noise_does_not_help():
    """Documents that noise does not rescue the paper when the optimum is on the family. Its system is then
    singular up to rounding, so its answer depends on the rounding of B: a member may by chance come out right
    (one of the eight did, 7e-16, after the moments' summation order changed by an ulp), never most of them."""
    rng = _rng(25)
    paper = []
    for q in O.named_singular_quats():
        R = O.quat_to_matrix(q)
        P = rng.normal(size=(30, 3))
        Q = (P + O.known_optimum_noise(rng, P, 0.1)) @ R.T
        paper.append(_paper_error(P, Q, R))
        assert O.rot_error(estimate_rotation(P, Q).matrix, R) <= MAX_ERR
    assert sum(e > 1e-3 for e in paper) >= len(paper) - 1 and np.median(paper) > 0.5


def test_paper_raises_estimation_error_on_exact_zero():
    """Guards the paper's exact-zero case: an EstimationError (RotorregError), not a zero quaternion."""
    Rx = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    P = np.eye(3)
    with pytest.raises(EstimationError) as info:
        estimate_rotation(P, P @ Rx.T, method="paper")
    assert isinstance(info.value, RotorregError)
    assert "paper" in str(info.value)
    assert O.rot_error(estimate_rotation(P, P @ Rx.T).matrix, Rx) <= 1e-15


@pytest.mark.parametrize("d", [1e-8, 1e-6])
def test_paper_error_grows_near_the_family(d):
    """Documents the paper's error growth ~1.6e-16/d at distance d from the family; rotor stays ~ε."""
    rng = _rng(26)
    paper, rotor = [], []
    for q in O.near_singular(rng, 40, d):
        P, Q, R = _pure(rng, q)
        paper.append(_paper_error(P, Q, R))
        rotor.append(O.rot_error(estimate_rotation(P, Q).matrix, R))
    assert np.median(paper) > 1e-2 * 1.6e-16 / d
    assert np.median(paper) > 100 * np.median(rotor)
    _assert_precise(np.array(rotor))


def test_paper_works_away_from_the_family():
    """Guards the reference implementation of Algorithm 1: accurate wherever d = |s·q|/2 ≥ 0.05,
    noise-free and noisy (Kabsch optimum)."""
    rng = _rng(27)
    qs = O.random_quaternions(rng, 400)
    qs = qs[np.abs(qs @ O.SINGULAR_S) / 2 >= 0.05][:200]
    errs = []
    for q in qs:
        P, Q, R = _pure(rng, q)
        errs.append(_paper_error(P, Q, R))
        Qn = Q + 0.05 * rng.normal(size=Q.shape)
        est = estimate_rotation(P, Qn, method="paper")
        assert O.rot_error(est.matrix, O.kabsch(P, Qn)) <= 1e-10
    assert max(errs) <= 1e-12


# ==================================================================================================
# Batches and bounded iterations
# ==================================================================================================

@pytest.mark.parametrize("method", rotorreg.METHODS)
@pytest.mark.parametrize("lead", [(1,), (7,), (2, 3)])
@pytest.mark.parametrize("wkind", ["none", "shared", "per-member"])
def test_batched_equals_looped(method, lead, wkind):
    """Guards the vectorised path: every batched result equals the one-problem result."""
    rng = _rng(28)
    n = 15
    size = int(np.prod(lead))
    qs = np.vstack([O.random_quaternions(rng, size - size // 2), O.singular_family(rng, size // 2)])
    if method == "paper":
        qs = O.random_quaternions(rng, size)
    R = O.quat_to_matrix(qs).reshape(lead + (3, 3))
    P = rng.normal(size=lead + (n, 3))
    Q = np.einsum("...ij,...nj->...ni", R, P) + 0.05 * rng.normal(size=P.shape)
    w = {"none": None, "shared": rng.uniform(0.1, 2, n), "per-member": rng.uniform(0.1, 2, lead + (n,))}[wkind]
    est = estimate_rotation(P, Q, w, method=method)
    assert est.matrix.shape == lead + (3, 3)
    assert est.quaternion.shape == lead + (4,)
    assert np.shape(est.degeneracy) == lead and np.shape(est.iterations) == lead
    for idx in np.ndindex(*lead):
        wi = None if w is None else (w if w.ndim == 1 else w[idx])
        one = estimate_rotation(P[idx], Q[idx], wi, method=method)
        assert np.abs(one.matrix - est.matrix[idx]).max() <= 1e-13
        assert np.abs(one.quaternion - est.quaternion[idx]).max() <= 1e-13
        assert one.degeneracy == pytest.approx(est.degeneracy[idx], rel=1e-10)
        # rounding of the moments differs between the paths: a stopping test may fire one step apart
        assert abs(one.iterations - est.iterations[idx]) <= 1 and est.iterations[idx] <= NEWTON_CAP


def test_iterations_bounded_on_hard_problems():
    """Guards termination: Newton is capped (≤ NEWTON_CAP) and the calls return promptly on problems
    that make the authors' code loop forever (scale ≥ 1e6, uncentred offsets ≥ 1e4, 2-cycles)."""
    rng = _rng(29)
    start = time.perf_counter()
    for scale in [1e-150, 1e-6, 1.0, 1e6, 1e9, 1e140]:   # x offset 1e6: |coordinates| ≤ 1e146
        for offset in [0.0, 1e4, 1e6]:
            for noise in [0.0, 1e-3, 1.0]:
                P = scale * (rng.normal(size=(4, 30, 3)) + offset)
                R = O.quat_to_matrix(O.random_quaternions(rng, 4))
                Q = np.einsum("bij,bnj->bni", R, P) + scale * noise * rng.normal(size=P.shape)
                for method in rotorreg.METHODS:
                    est = estimate_rotation(P, Q, method=method, allow_degenerate=True)
                    assert np.all(est.iterations <= NEWTON_CAP)
                    assert np.all(np.isfinite(est.quaternion))
                    one = estimate_rotation(P[0], Q[0], method=method, allow_degenerate=True)
                    assert one.iterations <= NEWTON_CAP
    assert time.perf_counter() - start < 20.0
    assert NEWTON_CAP <= 100


def test_noise_free_needs_no_newton_iterations():
    """Guards the exact upper bound √(Σ|p|²Σ|q|²) = μ1 for noise-free data (Newton needs ≤ 1 step)."""
    rng = _rng(30)
    for q in O.random_quaternions(rng, 50):
        P, Q, _ = _pure(rng, q)
        assert estimate_rotation(P, Q).iterations <= 1


# ==================================================================================================
# Property-based tests
# ==================================================================================================

_quats = st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4).filter(
    lambda t: sum(x * x for x in t) > 1e-2)


@PROPERTY
@given(q=_quats, n=st.integers(3, 40), exp=st.integers(-150, 150), weighted=st.booleans(),
       seed=st.integers(0, 2**32 - 1))
def test_property_noise_free_recovery(q, n, exp, weighted, seed):
    """Property: any rotation, size, scale and weights — noise-free data give the rotation to
    ≤ 1e-13 rad (or to the conditioning floor 20ε/g_H for the rare ill-conditioned random set)."""
    rng = _rng(seed)
    q = O.canonical(q)
    P, Q, R = _pure(rng, q, n, scale=10.0**exp)
    w = rng.uniform(0.01, 10.0, n) if weighted else None
    est = estimate_rotation(P, Q, w)
    assume(est.degeneracy > 1e-8)
    err = O.rot_error(est.matrix, R)
    assert err <= max(MAX_ERR, 20 * EPS / est.degeneracy)
    assert est.iterations <= NEWTON_CAP
    assert est.degeneracy == pytest.approx(O.gap_noise_free_oracle(P / 10.0**exp, w), rel=1e-6, abs=1e-14)


@PROPERTY
@given(q=_quats, n=st.integers(4, 40), sigma=st.sampled_from([1e-6, 1e-3, 0.1, 1.0]),
       exp=st.integers(-100, 100), seed=st.integers(0, 2**32 - 1))
def test_property_noisy_matches_kabsch(q, n, sigma, exp, seed):
    """Property: with noise and random weights the estimate is the SVD-Kabsch optimum (≤ 1e-10 rad)."""
    rng = _rng(seed)
    P, Q, R = _pure(rng, O.canonical(q), n)
    Q = Q + sigma * rng.normal(size=Q.shape)
    w = rng.uniform(0.0, 5.0, n)
    assume(O.gap_oracle(P, Q, w) > 1e-4)
    s = 10.0**exp
    est = estimate_rotation(s * P, s * Q, w)
    assert O.rot_error(est.matrix, O.kabsch(P, Q, w)) <= 1e-10


@PROPERTY
@given(q=_quats, n=st.integers(3, 25), k=st.integers(-300, 300), seed=st.integers(0, 2**32 - 1))
def test_property_weight_scale_invariance(q, n, k, seed):
    """Property: multiplying all weights by 2**k changes nothing (rotation, g_H)."""
    rng = _rng(seed)
    P, Q, _ = _pure(rng, O.canonical(q), n)
    Q = Q + 0.1 * rng.normal(size=Q.shape)
    w = rng.uniform(0.1, 3.0, n)
    a = estimate_rotation(P, Q, w)
    b = estimate_rotation(P, Q, w * 2.0**k)
    assert np.abs(a.matrix - b.matrix).max() <= 1e-14
    assert a.degeneracy == pytest.approx(b.degeneracy, rel=1e-12)


@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(lead=st.sampled_from([(2,), (5,), (2, 2), (1, 3)]), n=st.integers(3, 12),
       seed=st.integers(0, 2**32 - 1))
def test_property_batch_equals_loop(lead, n, seed):
    """Property: batched and looped results agree for arbitrary shapes."""
    rng = _rng(seed)
    P = rng.normal(size=lead + (n, 3))
    R = O.quat_to_matrix(O.random_quaternions(rng, int(np.prod(lead)))).reshape(lead + (3, 3))
    Q = np.einsum("...ij,...nj->...ni", R, P) + 0.01 * rng.normal(size=P.shape)
    est = estimate_rotation(P, Q, allow_degenerate=True)
    for idx in np.ndindex(*lead):
        one = estimate_rotation(P[idx], Q[idx], allow_degenerate=True)
        assert np.abs(one.matrix - est.matrix[idx]).max() <= 1e-12


# ==================================================================================================
# Degenerate data
# ==================================================================================================

def _symmetric(kind):
    return {"cube": O.cube, "octahedron": O.octahedron, "tetrahedron": O.tetrahedron,
            "icosahedron": O.icosahedron}[kind]()


def _degenerate_cases():
    rng = _rng(31)
    line = np.outer(np.linspace(-2, 3, 7), [1.0, 2.0, -0.5])
    R = O.quat_to_matrix(O.random_quaternions(rng, 1)[0])
    cases = {
        "collinear": (line, line @ R.T),
        "collinear-noisy": (line, line @ R.T + 1e-3 * rng.normal(size=line.shape)),
        "N=1": (np.array([[1.0, 2.0, 3.0]]), np.array([[3.0, -1.0, 2.0]])),
        "N=2-parallel": (np.array([[1.0, 2.0, 3.0], [-2.0, -4.0, -6.0]]),
                         np.array([[3.0, -1.0, 2.0], [-6.0, 2.0, -4.0]])),
        "zeros": (np.zeros((5, 3)), rng.normal(size=(5, 3))),
    }
    for kind in ("cube", "octahedron", "tetrahedron", "icosahedron"):
        S = _symmetric(kind)
        cases[f"{kind}-negated"] = (S, -S)
        cases[f"{kind}-rotated-negated"] = (S, -(S @ R.T))
    return cases


DEGENERATE = _degenerate_cases()


@pytest.mark.parametrize("name", list(DEGENERATE))
def test_degenerate_raises_with_measure(name):
    """Guards the refusal of undetermined rotations: DegenerateError (a ValueError) carrying g_H."""
    P, Q = DEGENERATE[name]
    with pytest.raises(DegenerateError) as info:
        estimate_rotation(P, Q)
    err = info.value
    assert isinstance(err, ValueError) and isinstance(err, RotorregError)
    assert err.degeneracy is not None and 0 <= err.degeneracy < 1e-10
    assert err.index is None
    assert "g_H" in str(err) and "allow_degenerate" in str(err)


@pytest.mark.parametrize("name", list(DEGENERATE))
def test_degenerate_allowed_returns_an_optimal_rotation(name):
    """Guards allow_degenerate=True: a proper rotation whose residual equals the SVD optimum, flagged."""
    P, Q = DEGENERATE[name]
    est = estimate_rotation(P, Q, allow_degenerate=True)
    assert est.degeneracy < 1e-10 and not est.determined
    R = est.matrix
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-14 and np.linalg.det(R) == pytest.approx(1, abs=1e-14)
    mine, ref = O.wahba_residual(P, Q, R), O.wahba_residual(P, Q, O.kabsch(P, Q))
    assert mine == pytest.approx(ref, rel=1e-12, abs=1e-12 * (np.sum(P * P) + np.sum(Q * Q)))


@pytest.mark.parametrize("kind", ["cube", "octahedron", "icosahedron"])
def test_isotropic_negated_is_the_triple_eigenvalue_case(kind):
    """Guards the hardest degenerate case: Q = −P of an isotropic set has a triple top eigenvalue of
    Horn's matrix (every half-turn is optimal); the oracle confirms the triple eigenvalue."""
    S = _symmetric(kind)
    mu = np.linalg.eigvalsh(O.horn_matrix_oracle(S, -S))
    assert mu[3] - mu[1] <= 1e-12 * abs(mu[3])
    for method in rotorreg.METHODS:
        if method == "paper":
            continue
        est = estimate_rotation(S, -S, method=method, allow_degenerate=True)
        assert est.degeneracy < 1e-10
        assert np.trace(est.matrix) == pytest.approx(-1.0, abs=1e-12)   # a half-turn


@pytest.mark.parametrize("kind", ["cube", "octahedron", "icosahedron"])
def test_rotated_isotropic_negated_always_degenerate(kind):
    """Guards g_H on Q = −(P Rᵀ) of an isotropic set for *every* rotation R (not just R = I): the top
    eigenvalue is triple, so g_H = 0 and DegenerateError must be raised — a misread second root of the
    deflated cubic must not report such data as well determined."""
    rng = _rng(45)
    S = _symmetric(kind)
    wrong = []
    for q in O.random_quaternions(rng, 50):
        Q = -(S @ O.quat_to_matrix(q).T)
        assert O.gap_oracle(S, Q) < 1e-12
        est = estimate_rotation(S, Q, allow_degenerate=True)
        if not est.degeneracy < 1e-10:
            wrong.append(est.degeneracy)
        mine, ref = O.wahba_residual(S, Q, est.matrix), O.wahba_residual(S, Q, O.kabsch(S, Q))
        assert mine == pytest.approx(ref, rel=1e-12)
    assert not wrong, f"{len(wrong)} of 50 reported as determined, e.g. g_H = {wrong[:3]}"


@pytest.mark.parametrize("lead,bad", [((7,), (3,)), ((2, 3), (1, 2)), ((4,), (0,))])
def test_degenerate_batch_member(lead, bad):
    """Guards batches: one degenerate member raises only without allow_degenerate, and the message and
    .index name that member; with allow_degenerate the others are exact and only it is flagged."""
    rng = _rng(32)
    R = O.quat_to_matrix(O.random_quaternions(rng, int(np.prod(lead)))).reshape(lead + (3, 3))
    P = rng.normal(size=lead + (10, 3))
    P[bad] = np.outer(np.arange(10.0), [1.0, -2.0, 0.5])
    Q = np.einsum("...ij,...nj->...ni", R, P)
    with pytest.raises(DegenerateError) as info:
        estimate_rotation(P, Q)
    index = bad[0] if len(bad) == 1 else bad
    assert info.value.index == index
    assert f"member {index}" in str(info.value)
    assert np.shape(info.value.degeneracy) == lead and info.value.degeneracy[bad] < 1e-10
    est = estimate_rotation(P, Q, allow_degenerate=True)
    flagged = est.degeneracy < 1e-10
    assert flagged[bad] and flagged.sum() == 1
    good = ~flagged
    assert O.rot_error(est.matrix[good], R[good]).max() <= MAX_ERR


def _collinear_pairs(rng, count, n_range=(2, 8)):
    """Exactly collinear sources (2–7 points on a random line: picked landmarks, a straight segment)
    and rigidly moved, optionally noisy, targets."""
    out = []
    for k in range(count):
        n = int(rng.integers(*n_range))
        P = rng.normal(size=3) + rng.normal(size=n)[:, None] * rng.normal(size=3)
        R = O.quat_to_matrix(O.random_quaternions(rng, 1)[0])
        Q = P @ R.T + rng.normal(size=3)
        if k % 3 == 0:
            Q = Q + 1e-3 * rng.normal(size=Q.shape)
        out.append((P, Q))
    return out


def test_collinear_data_is_degenerate_not_an_estimation_failure():
    """Guards the collinear regression: about 4% of exactly collinear sets raised EstimationError
    ("non-finite data?") because Newton started on a double root of the quartic and jumped below μ1,
    and the Cholesky shift could not climb back. Every one must be a DegenerateError naming collinear
    points (or too few pairs), and allow_degenerate=True must return an optimal rotation."""
    rng = _rng(61)
    failures = []
    for P, Q in _collinear_pairs(rng, 1500):
        with pytest.raises(DegenerateError) as info:
            rotorreg.register(P, Q)
        assert "collinear" in str(info.value) or "point pair" in str(info.value)
        try:
            res = rotorreg.register(P, Q, allow_degenerate=True)
        except RotorregError as exc:      # pragma: no cover - the regression
            failures.append(repr(exc))
            continue
        Pc, Qc = P - P.mean(axis=0), Q - Q.mean(axis=0)
        mine, ref = O.wahba_residual(Pc, Qc, res.rotation), O.wahba_residual(Pc, Qc, O.kabsch(Pc, Qc))
        assert mine == pytest.approx(ref, rel=1e-9, abs=1e-12 * (np.sum(Pc * Pc) + np.sum(Qc * Qc)))
    assert not failures, f"{len(failures)} of 1500 failed, e.g. {failures[:2]}"


def test_collinear_batch_and_wahba_vectors_are_degenerate():
    """Guards the batched path and estimate_rotation on the same family: one vector pair and parallel
    vectors are DegenerateError; allow_degenerate returns proper rotations at the SVD optimum."""
    rng = _rng(62)
    pairs = _collinear_pairs(rng, 600, n_range=(5, 6))
    P = np.stack([p for p, _ in pairs])
    Q = np.stack([q for _, q in pairs])
    with pytest.raises(DegenerateError):
        rotorreg.register(P, Q)
    res = rotorreg.register(P, Q, allow_degenerate=True)
    assert (np.asarray(res.degeneracy) < 1e-10).all()
    for i in range(0, 600, 37):
        Pc, Qc = P[i] - P[i].mean(axis=0), Q[i] - Q[i].mean(axis=0)
        mine, ref = O.wahba_residual(Pc, Qc, res.rotation[i]), O.wahba_residual(Pc, Qc, O.kabsch(Pc, Qc))
        assert mine == pytest.approx(ref, rel=1e-9, abs=1e-12 * (np.sum(Pc * Pc) + np.sum(Qc * Qc)))
    for _ in range(300):
        p, q = rng.normal(size=(1, 3)), rng.normal(size=(1, 3))
        with pytest.raises(DegenerateError, match="parallel"):
            estimate_rotation(p, q)
        est = estimate_rotation(p, q, allow_degenerate=True)
        assert O.wahba_residual(p, q, est.matrix) == pytest.approx(O.wahba_residual(p, q, O.kabsch(p, q)),
                                                                   rel=1e-9, abs=1e-13)


@pytest.mark.parametrize("weights,expected", [
    ([0, 0, 0, 1.0, 0, 0], "only 1 point pair with non-zero weight"),
    ([0, 2.0, 0, 1.0, 0, 0], "only 2 point pairs with non-zero weight"),
])
def test_degenerate_reason_counts_weighted_pairs(weights, expected):
    """Guards the message for one or two non-zero weights: it names the count, not a symmetric set."""
    P = _rng(63).normal(size=(6, 3))
    with pytest.raises(DegenerateError, match=expected):
        rotorreg.register(P, P + 1.0, weights)


def test_all_points_identical_is_degenerate():
    P = np.tile([1.0, 2.0, 3.0], (6, 1))
    with pytest.raises(DegenerateError, match="coincide"):
        rotorreg.register(P, P + 5.0)


# ==================================================================================================
# Bad arguments
# ==================================================================================================

def _a(n=5, seed=33):
    return _rng(seed).normal(size=(n, 3))


def _with(a, idx, value):
    a = np.array(a, dtype=np.float64)
    a[idx] = value
    return a


BAD_ARGS = {
    "mismatched-N": (lambda: ((_a(5), _a(4)), {}), ["target", "(5, 3)", "(4, 3)"]),
    "mismatched-batch": (lambda: ((np.zeros((2, 5, 3)), np.zeros((3, 5, 3))), {}), ["target", "(2, 5, 3)", "(3, 5, 3)"]),
    "N=0": (lambda: ((np.zeros((0, 3)), np.zeros((0, 3))), {}), ["N = 0"]),
    "source-2-columns": (lambda: ((_a()[:, :2], _a()[:, :2]), {}), ["source", "(5, 2)", "3"]),
    "target-4-columns": (lambda: ((_a(), np.zeros((5, 4))), {}), ["target", "(5, 4)", "3"]),
    "source-1d": (lambda: ((np.zeros(3), np.zeros(3)), {}), ["source", "(3,)"]),
    "source-not-numeric": (lambda: (("abc", _a()), {}), ["source"]),
    "source-nan": (lambda: ((_with(_a(), (3, 1), np.nan), _a()), {}), ["source", "index 3", "nan"]),
    "target-nan": (lambda: ((_a(), _with(_with(_a(), (2, 0), np.nan), (4, 2), np.nan)), {}), ["target", "index 2", "nan"]),
    "source-inf": (lambda: ((_with(_a(), (1, 2), np.inf), _a()), {}), ["source", "index 1", "inf"]),
    "target-neg-inf": (lambda: ((_a(), _with(_a(), (4, 0), -np.inf)), {}), ["target", "index 4", "inf"]),
    "batch-nan": (lambda: ((np.broadcast_to(_a(), (3, 5, 3)), _with(np.broadcast_to(_a(), (3, 5, 3)), (1, 3, 2), np.nan)), {}),
                  ["target", "(1, 3)"]),
    "weights-negative": (lambda: ((_a(), _a()), {"weights": [1.0, 1.0, -0.5, 1.0, 1.0]}), ["weights", "[2]", "-0.5", "non-negative"]),
    "weights-all-zero": (lambda: ((_a(), _a()), {"weights": np.zeros(5)}), ["weights", "zero"]),
    "weights-nan": (lambda: ((_a(), _a()), {"weights": [1.0, np.nan, 1, 1, 1]}), ["weights", "[1]", "finite"]),
    "weights-inf": (lambda: ((_a(), _a()), {"weights": [1.0, 1, 1, np.inf, 1]}), ["weights", "[3]"]),
    "weights-shape": (lambda: ((_a(), _a()), {"weights": np.ones(3)}), ["weights", "(5,)", "(3,)"]),
    "weights-batch-member-zero": (lambda: ((np.zeros((3, 5, 3)), np.zeros((3, 5, 3))), {"weights": np.r_[np.ones((2, 5)), np.zeros((1, 5))]}),
                                  ["weights", "zero", "member 2"]),
    "weights-not-numeric": (lambda: ((_a(), _a()), {"weights": "heavy"}), ["weights"]),
    "method": (lambda: ((_a(), _a()), {"method": "kabsch"}), ["method", "'kabsch'", "rotor", "svd"]),
}


@pytest.mark.parametrize("func", ["estimate_rotation", "register"])
@pytest.mark.parametrize("case", list(BAD_ARGS))
def test_bad_arguments(func, case):
    """Guards argument checking: InputError (a ValueError) naming the argument, expected vs received,
    and for NaN/Inf the index of the first bad row — never a warning, a crash or a silent result."""
    make, needles = BAD_ARGS[case]
    args, kwargs = make()
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # no RuntimeWarning may leak before the InputError
        with pytest.raises(InputError) as info:
            getattr(rotorreg, func)(*args, **kwargs)
    err = info.value
    assert isinstance(err, ValueError) and isinstance(err, RotorregError)
    msg = str(err)
    for needle in needles:
        assert needle in msg, f"{needle!r} not in {msg!r}"


def test_large_n_nan_reports_first_row():
    """Guards the large-N (column-wise) moment path: the first bad row is still reported."""
    P = _rng(34).normal(size=(2000, 3))
    P[1500, 1] = np.nan
    P[1700, 0] = np.nan
    for func in (estimate_rotation, rotorreg.register):
        with pytest.raises(InputError, match="index 1500"):
            func(P, P[::-1].copy())


# ==================================================================================================
# Weights
# ==================================================================================================

def _noisy(rng, n, sigma=0.1):
    q = O.random_quaternions(rng, 1)[0]
    P, Q, R = _pure(rng, q, n)
    return P, Q + sigma * rng.normal(size=Q.shape), R


def test_integer_weights_equal_duplicated_points():
    """Guards weight semantics: weight k == the point repeated k times."""
    rng = _rng(35)
    for _ in range(30):
        P, Q, _ = _noisy(rng, 12)
        k = rng.integers(0, 4, size=12)
        k[:3] = np.maximum(k[:3], 1)
        a = estimate_rotation(P, Q, k)
        b = estimate_rotation(np.repeat(P, k, axis=0), np.repeat(Q, k, axis=0))
        assert np.abs(a.matrix - b.matrix).max() <= 1e-13
        assert a.degeneracy == pytest.approx(b.degeneracy, rel=1e-10)


@pytest.mark.parametrize("c", [1e-200, 1e-10, 0.37, 8.0, 1e10, 1e200])
def test_weights_scale_invariance(c):
    """Guards that only relative weights matter (also at extreme magnitudes: no overflow)."""
    rng = _rng(36)
    for _ in range(20):
        P, Q, _ = _noisy(rng, 15)
        w = rng.uniform(0.1, 3.0, 15)
        a = estimate_rotation(P, Q, w)
        b = estimate_rotation(P, Q, c * w)
        assert np.abs(a.matrix - b.matrix).max() <= 1e-13
        assert a.degeneracy == pytest.approx(b.degeneracy, rel=1e-10)


def test_zero_weight_equals_point_removed():
    """Guards zero weights: a zero-weight pair (even a wild outlier) is as if it were not there."""
    rng = _rng(37)
    for _ in range(30):
        P, Q, _ = _noisy(rng, 15)
        Q[4] = 1e3 * rng.normal(size=3)
        w = rng.uniform(0.1, 3.0, 15)
        w[4] = 0.0
        keep = np.arange(15) != 4
        a = estimate_rotation(P, Q, w)
        b = estimate_rotation(P[keep], Q[keep], w[keep])
        assert np.abs(a.matrix - b.matrix).max() <= 1e-13


def test_uniform_weights_equal_no_weights():
    """Guards weights=None ≡ all-ones weights."""
    rng = _rng(38)
    P, Q, _ = _noisy(rng, 20)
    a, b = estimate_rotation(P, Q), estimate_rotation(P, Q, np.ones(20))
    assert np.abs(a.matrix - b.matrix).max() <= 1e-15


# ==================================================================================================
# The degeneracy measure g_H
# ==================================================================================================

@pytest.mark.parametrize("method", rotorreg.METHODS)
def test_degeneracy_matches_eigh_oracle(method):
    """Guards g_H = (μ1 − μ2)/μ1 of Horn's matrix against an independent eigvalsh oracle."""
    rng = _rng(39)
    for i in range(100):
        n = int(rng.integers(3, 40))
        P, Q, _ = _pure(rng, O.random_quaternions(rng, 1)[0], n)
        P = P * rng.uniform(0.2, 3.0, size=3)                    # anisotropic
        Q = Q + rng.choice([0.0, 0.01, 0.3]) * rng.normal(size=Q.shape)
        w = None if i % 2 else rng.uniform(0.1, 2.0, n)
        g = O.gap_oracle(P, Q, w)
        est = estimate_rotation(P, Q, w, method=method, allow_degenerate=True)
        assert est.degeneracy == pytest.approx(g, rel=1e-6, abs=1e-13)
        assert 0.0 <= est.degeneracy <= 4.0 / 3.0 + 1e-15


def test_degeneracy_small_gaps_match_eigh_oracle():
    """Guards g_H in the ill-conditioned range 1e-9…1e-3 (the DegenerateError/flag decisions)."""
    rng = _rng(40)
    for thickness in [1e-2, 1e-3, 1e-4, 3e-5]:
        P = rng.normal(size=(20, 3)) * [1.0, thickness, 2 * thickness]
        R = O.quat_to_matrix(O.random_quaternions(rng, 1)[0])
        Q = P @ R.T
        g = O.gap_oracle(P, Q)
        est = estimate_rotation(P, Q)
        assert est.degeneracy == pytest.approx(g, rel=1e-4)


@pytest.mark.parametrize("kind", ["cube", "octahedron", "tetrahedron", "icosahedron"])
def test_degeneracy_isotropic_sets_is_four_thirds(kind):
    """Guards the top of the scale: noise-free isotropic sets have g_H = 4/3."""
    rng = _rng(41)
    S = _symmetric(kind)
    for q in O.random_quaternions(rng, 10):
        R = O.quat_to_matrix(q)
        est = estimate_rotation(S, S @ R.T)
        # μ2 = μ3 = μ4 is a triple root of the deflated cubic: the symmetric-eigenvalue recheck makes it exact
        assert est.degeneracy == pytest.approx(4.0 / 3.0, abs=1e-12)
        assert O.rot_error(est.matrix, R) <= 1e-15 * 4


@pytest.mark.parametrize("k", [3, 4, 5, 8])
def test_degeneracy_planar_isotropic_is_one(k):
    """Guards planar isotropic sets (regular polygons): g_H = 1."""
    rng = _rng(42)
    for q in O.random_quaternions(rng, 10):
        R = O.quat_to_matrix(q)
        P = O.regular_polygon(k, radius=2.5)
        est = estimate_rotation(P, P @ R.T)
        # μ2 = μ3 = 0 is a double eigenvalue (√ε by polynomial roots): guards the eigenvalue recheck
        assert est.degeneracy == pytest.approx(1.0, abs=1e-12)


def test_degeneracy_noise_free_closed_form_and_scale_invariance():
    """Guards g_H = 2(1 − λmax(C)/tr C) for noise-free data, and its invariance to scaling P and Q."""
    rng = _rng(43)
    for _ in range(50):
        P = rng.normal(size=(10, 3)) * rng.uniform(0.01, 3.0, size=3)
        R = O.quat_to_matrix(O.random_quaternions(rng, 1)[0])
        g = O.gap_noise_free_oracle(P)
        est = estimate_rotation(P, P @ R.T)
        assert est.degeneracy == pytest.approx(g, rel=1e-9)
        scaled = estimate_rotation(3e-7 * P, 5e12 * (P @ R.T))
        assert scaled.degeneracy == pytest.approx(est.degeneracy, rel=1e-12)


def test_degeneracy_flags():
    """Guards .determined (g_H ≥ 1e-10) and .well_determined (g_H ≥ 1e-4)."""
    rng = _rng(44)
    P = rng.normal(size=(20, 3))
    est = estimate_rotation(P, P)
    assert est.determined and est.well_determined
    thin = P * [1.0, 1e-3, 1e-3]
    est = estimate_rotation(thin, thin)
    assert est.determined and not est.well_determined
    line = np.outer(np.arange(5.0), [1.0, 1.0, 0.0])
    est = estimate_rotation(line, line, allow_degenerate=True)
    assert not est.determined and not est.well_determined
