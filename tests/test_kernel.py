"""The compiled kernel (rotorreg._ckernel) against the numpy reference, and both against a high-precision
oracle (mpmath) on the edge cases: near-multiple top eigenvalues, a far point under allow_degenerate, large
offsets and far subsets in the centring.

Pins (stated): on the same cross-covariance both give the same bits (no fused multiply-add in the kernel);
their moments agree to 16ε of the data's sums; on well-conditioned problems their rotations agree to 1e-15 rad,
on near-multiple ones both are within 10·ε/g_H of the exact optimum.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import rotorreg
from rotorreg import kernel as K
from rotorreg.errors import DependencyError, UsageError
from rotorreg.registration import _moments
from rotorreg.rotor import rotor_from_covariance

mp = pytest.importorskip("mpmath")
EPS = 2.0**-52
EXE = Path(sys.executable).with_name("rotorreg")
CK = pytest.importorskip("rotorreg._ckernel", reason="the compiled kernel is not built (pip install .)")


@pytest.fixture
def use():
    """Switch the kernel for one test; the process default comes back afterwards."""
    before = K.kernel_name()

    def select(name):
        return K.select(name)

    yield select
    K.select(before)


def _rot(rng, n=None):
    return Rotation.random(n, random_state=rng).as_matrix()


def _angle(Ra, Rb):
    """Rotation angle of Ra Rbᵀ, accurate for tiny angles."""
    D = Ra @ np.swapaxes(Rb, -1, -2)
    s = np.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1)
    c = np.trace(D, axis1=-2, axis2=-1) - 1
    return np.arctan2(np.linalg.norm(s, axis=-1), c)


# --- the oracle: exact centred moments and Horn's top eigenvector in 50 digits ----------------------------

def _oracle(P, Q):
    """Exact optimum (quaternion, g_H) of the centred problem, in mpmath from the double data."""
    mp.mp.dps = 50
    n = len(P)
    Pm = [[mp.mpf(float(x)) for x in row] for row in P]
    Qm = [[mp.mpf(float(x)) for x in row] for row in Q]
    cp = [mp.fsum(r[i] for r in Pm) / n for i in range(3)]
    cq = [mp.fsum(r[i] for r in Qm) / n for i in range(3)]
    Pm = [[r[i] - cp[i] for i in range(3)] for r in Pm]
    Qm = [[r[i] - cq[i] for i in range(3)] for r in Qm]
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = [[mp.fsum(Pm[k][i] * Qm[k][j] for k in range(n)) for j in range(3)]
                                                for i in range(3)]
    N = mp.matrix([[xx + yy + zz, yz - zy, zx - xz, xy - yx], [yz - zy, xx - yy - zz, xy + yx, zx + xz],
                   [zx - xz, xy + yx, -xx + yy - zz, yz + zy], [xy - yx, zx + xz, yz + zy, -xx - yy + zz]])
    E, V = mp.eigsy(N)
    order = sorted(range(4), key=lambda i: E[i])
    q = [V[i, order[3]] for i in range(4)]
    return q, float((E[order[3]] - E[order[2]]) / E[order[3]])


def _mp_angle(q, exact):
    d = min(mp.sqrt(mp.fsum((mp.mpf(float(a)) - s * b) ** 2 for a, b in zip(q, exact))) for s in (1, -1))
    return float(4 * mp.asin(d / 2))


def _near_multiple_cases():
    """Determined problems whose top eigenvalues of Horn's matrix nearly coincide (g_H from 1e-10 to 1e-6)."""
    rng = np.random.default_rng(3)
    cases = {}
    for d in (1e-3, 1e-4, 1e-5, 7e-6):          # nearly collinear points
        t = rng.standard_normal(20)
        P = np.outer(t, rng.standard_normal(3)) + d * rng.standard_normal((20, 3))
        cases[f"collinear-{d:g}"] = (P, P @ _rot(rng).T + 1e-9 * rng.standard_normal((20, 3)))
    for d, noise in ((1e-10, 0), (1e-8, 0), (0, 1e-9), (0, 1e-10), (1e-7, 1e-9)):   # target ≈ −source, isotropic
        X = rng.standard_normal((30, 3))
        X -= X.mean(0)
        w, V = np.linalg.eigh(X.T @ X)
        X = X @ V @ np.diag(w**-0.5) @ V.T @ np.diag([1 + d, 1, 1 - d])
        cases[f"negated-isotropic-{d:g}-{noise:g}"] = (X, -X @ _rot(rng).T + noise * rng.standard_normal((30, 3)) + 3)
    for d in (1e-4, 1e-8):                       # a negated cube, slightly deformed
        S = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        S = S * (1 + d * rng.standard_normal((8, 3)))
        cases[f"negated-cube-{d:g}"] = (S, -S @ _rot(rng).T)
    return cases


NEAR = _near_multiple_cases()


@pytest.mark.parametrize("kernel", ["compiled", "numpy"])
@pytest.mark.parametrize("name", list(NEAR))
def test_near_multiple_eigenvalues_within_ten_eps_over_gap(name, kernel, use):
    """Guards the near-multiple family: every determined problem within 10·ε/g_H of the exact optimum
    (the inverse iteration can stop within 2δ of μ1; the eigen-solver's vector is kept where its residual
    is smaller), no EstimationError."""
    use(kernel)
    P, Q = NEAR[name]
    exact, g = _oracle(P, Q)
    assert g >= 1e-10
    res = rotorreg.register(P, Q)
    assert res.degeneracy == pytest.approx(g, rel=1e-3, abs=20 * EPS)
    assert _mp_angle(res.quaternion, exact) <= 10 * EPS / g


@pytest.mark.parametrize("kernel", ["compiled", "numpy"])
def test_far_point_allow_degenerate_keeps_the_unit_points(kernel, use):
    """Guards allow_degenerate with 0 < g_H ≲ 1e-12: one point 1e8 away from 19 unit points. The rotor then
    comes from SVD-Kabsch of B (whose small block survives), not nearly the second eigenvector (residuals 2.7)."""
    use(kernel)
    rng = np.random.default_rng(5)
    P = rng.standard_normal((20, 3))
    P[0] = [1e8, 0, 0]
    Q = P @ _rot(rng).T + [1, 2, 3]
    res = rotorreg.register(P, Q, allow_degenerate=True)
    assert 0 < res.degeneracy < 1e-12
    assert res.residuals[1:].max() < 1e-6


# --- compiled against numpy ----------------------------------------------------------------------------------

def test_same_covariance_same_bits():
    """The C estimator is rotor.py operation for operation: on the same B, the same quaternion, μ1, g_H and
    iteration count, bit for bit (well-separated problems, where no eigen-solver is consulted)."""
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(3, 40))
        P = rng.standard_normal((n, 3)) * 10 ** rng.uniform(-3, 3)
        Q = P @ _rot(rng).T + 1e-3 * rng.standard_normal((n, 3))
        B = P.T @ Q
        bound = float(np.sqrt((P * P).sum()) * np.sqrt((Q * Q).sum()))
        q, mu1, gap, its, ok = rotor_from_covariance(tuple(B.ravel().tolist()), bound)
        assert CK.rotor(tuple(B.ravel().tolist()), bound) == (*q, mu1, gap, its, ok)


def _problems(rng):
    n = 50
    P = rng.standard_normal((n, 3)) * 3 + [1e3, -2e3, 5]
    Q = P @ _rot(rng).T + [1, 2, 3] + 1e-4 * rng.standard_normal((n, 3))
    w = rng.uniform(0.1, 2.0, n)
    return P, Q, w


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("batched", [False, True])
def test_moments_and_estimates_pinned(weighted, batched, use):
    """Moments agree to 16ε of the sums they are made of; rotations to 1e-15 rad, translations to 8ε|P|."""
    rng = np.random.default_rng(1)
    if batched:
        pairs = [_problems(rng) for _ in range(7)]
        P, Q, w = (np.stack(x) for x in zip(*pairs))
    else:
        P, Q, w = _problems(rng)
    ws = w if weighted else None
    out = {}
    for k in ("compiled", "numpy"):
        use(k)
        m = _moments(P, Q, None if ws is None else ws / ws.max(), True)
        out[k] = (np.stack([np.asarray(b) for b in m.b], -1), np.asarray(m.cp), rotorreg.register(P, Q, ws))
    (bc, cpc, rc), (bn, cpn, rn) = out["compiled"], out["numpy"]
    Pc = P - P.mean(-2, keepdims=True)
    Qc = Q - Q.mean(-2, keepdims=True)
    scale = np.sqrt((Pc * Pc).sum((-2, -1)) * (Qc * Qc).sum((-2, -1)))
    assert (np.abs(bc - bn).max(-1) <= 16 * EPS * scale).all()
    assert np.abs(cpc - cpn).max() <= 16 * EPS * np.abs(P).max()
    assert _angle(rc.rotation, rn.rotation).max() <= 1e-15
    assert np.abs(rc.translation - rn.translation).max() <= 8 * EPS * np.abs(P).max()
    assert np.array_equal(rc.degeneracy > 1e-4, rn.degeneracy > 1e-4)


def test_float32_and_strided_inputs_need_no_copy():
    """The kernel reads float32 and any strides directly: the same moments as a contiguous float64 copy."""
    rng = np.random.default_rng(2)
    base = rng.standard_normal((3, 400, 6))
    P, Q = base[:, ::2, 1:4], base[:, 1::2, ::2]              # strided views
    W = rng.uniform(size=(3, 400))[:, ::2]
    for a, b, w in ((P, Q, None), (P, Q, W), (P.astype(np.float32), Q.astype(np.float32), W.astype(np.float32))):
        ref = CK.solve(np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
                       None if w is None else np.ascontiguousarray(w, dtype=np.float64), True, True)[0]
        got = CK.solve(a, b, w, True, True)[0]
        assert np.array_equal(got, ref)


def test_baseline_and_vector_builds_of_the_moments_agree():
    """moments.c is built for the baseline and (x86) for AVX2+FMA: both give the same moments to rounding."""
    rng = np.random.default_rng(10)
    for n in (3000, 3001, 1027, 10, 7, 5, 3):       # whole groups of four points and 1-3 left over
        P = rng.standard_normal((5, n, 3)) + [100.0, 0, -7]
        Q = P[..., [1, 2, 0]] * 2.0 + 1e-3 * rng.standard_normal(P.shape)
        W = rng.uniform(size=(5, n))
        best = [CK.solve(P, Q, w, c, True)[0] for w in (None, W) for c in (True, False)]
        try:
            CK.use_moments("baseline")
            base = [CK.solve(P, Q, w, c, True)[0] for w in (None, W) for c in (True, False)]
        finally:
            CK.use_moments("best")
        for a, b in zip(best, base):
            scale = np.abs(a[..., :11]).max()
            assert np.abs(a[..., :11] - b[..., :11]).max() <= 64 * EPS * scale
            assert np.abs(a[..., 11:18] - b[..., 11:18]).max() <= 64 * EPS * np.abs(a[..., 11:18]).max()
            # uncentred at offset 100 the problems are ill-conditioned: the error bound is ~ε/g_H
            bound = np.maximum(1e-14, 64 * EPS / a[..., 23])
            assert (_angle(a[..., 26:35].reshape(-1, 3, 3), b[..., 26:35].reshape(-1, 3, 3)) <= bound).all()
    assert CK.MOMENTS in ("avx2", "baseline")


def test_threaded_pass_equals_the_single_thread_pass():
    """A problem or batch shared between threads (Chan merge of the ranges) gives the single-thread moments
    to rounding, on a large offset and with weights."""
    rng = np.random.default_rng(12)
    P = rng.standard_normal((20_001, 3)) * [1, 2, 3] + 1e6
    Q = P @ _rot(rng).T + 5 + 1e-3 * rng.standard_normal(P.shape)
    W = rng.uniform(size=len(P))
    Pb, Qb = P[:20_000].reshape(2000, 10, 3), Q[:20_000].reshape(2000, 10, 3)
    one = [CK.solve(P, Q, w, True, True)[0] for w in (None, W)] + [CK.solve(Pb, Qb, None, True, True)[0]]
    before = CK.threads(1000)
    try:
        many = [CK.solve(P, Q, w, True, True)[0] for w in (None, W)] + [CK.solve(Pb, Qb, None, True, True)[0]]
        fast = CK.estimate(Pb, Qb, True)
    finally:
        CK.threads(before)
    for a, b in zip(one, many):
        assert np.abs(a[..., :11] - b[..., :11]).max() <= 64 * EPS * np.abs(a[..., :11]).max()
        assert np.abs(a[..., 11:17] - b[..., 11:17]).max() <= 4 * EPS * 1e6
        assert _angle(a[..., 26:35].reshape(-1, 3, 3), b[..., 26:35].reshape(-1, 3, 3)).max() <= 1e-14
    assert np.array_equal(fast[1], CK.estimate(Pb, Qb, True)[1])     # per problem: the same bits


def test_prefetched_pass_of_a_large_problem_matches_a_long_double_oracle():
    """From 200,000 points the pass prefetches the next block (its own build of the block loop, weighted or not):
    its centred moments match sums in long double."""
    rng = np.random.default_rng(16)
    n = 250_001
    P = rng.standard_normal((n, 3)) * [1, 2, 3] + [1e3, -50, 7]
    Q = P @ _rot(rng).T + 5 + 1e-3 * rng.standard_normal(P.shape)
    W = rng.uniform(size=n)
    for w in (None, W):
        row = CK.solve(P, Q, w, True, False)[0]
        wl = np.ones(n, np.longdouble) if w is None else w.astype(np.longdouble)
        Pl, Ql = P.astype(np.longdouble), Q.astype(np.longdouble)
        cp, cq = (wl[:, None] * Pl).sum(0) / wl.sum(), (wl[:, None] * Ql).sum(0) / wl.sum()
        B = np.einsum("n,ni,nj->ij", wl, Pl - cp, Ql - cq)
        assert np.abs(row[:9] - B.ravel().astype(float)).max() <= 64 * EPS * float(np.abs(B).max())
        assert np.abs(row[11:14] - cp.astype(float)).max() <= 4 * EPS * 1e3
        spp = float(np.einsum("n,ni,ni->", wl, Pl - cp, Pl - cp))
        assert abs(row[9] - spp) <= 64 * EPS * spp


def test_large_offset_all_paths_agree(use):
    """At offset 1e12, weights=None, weights=ones and the batched path give the same rotation (once 4e-8 rad
    apart): every path refines its centre by the residual mean."""
    rng = np.random.default_rng(4)
    P = rng.standard_normal((200, 3)) + 1e12
    Q = (P - 1e12) @ _rot(rng).T + 1e12 + 1e-6 * rng.standard_normal((200, 3))
    for k in ("compiled", "numpy"):
        use(k)
        runs = [rotorreg.register(P, Q).rotation, rotorreg.register(P, Q, np.ones(200)).rotation,
                rotorreg.register(P[None], Q[None]).rotation[0]]
        for R in runs[1:]:
            assert _angle(R, runs[0]) <= 4e-15, k


@pytest.mark.parametrize("kernel", ["compiled", "numpy"])
def test_far_subset_costs_no_digits_at_large_n(kernel, use):
    """N > 20,000 with every 1024th point 50 units away: centred as accurately as a two-pass sum (once the
    strided-sample centre lost two digits: 4.7e-14 against 6.8e-16)."""
    use(kernel)
    rng = np.random.default_rng(6)
    n = 60_000
    P = rng.standard_normal((n, 3))
    P[::1024] += 50.0
    R = _rot(rng)
    Q = P @ R.T + [1, -2, 3]
    res = rotorreg.register(P, Q)
    assert _angle(res.rotation, R) <= 2e-15
    assert np.abs(res.centroid_source - P.mean(0)).max() <= 1e-14


# --- dispatch, fall-back, reporting ----------------------------------------------------------------------------

def test_select_and_environment(use, tmp_path):
    """ROTORREG_KERNEL=numpy forces the reference (the JSON names it); bad names are one clear error."""
    assert use("numpy") == "numpy" and K.compiled() is None
    assert use("compiled") == "compiled" and K.compiled() is CK
    assert use("auto") == "compiled"
    with pytest.raises(UsageError, match="ROTORREG_KERNEL"):
        K.select("fortran")
    rng = np.random.default_rng(8)
    P = rng.standard_normal((30, 3))
    np.save(tmp_path / "a.npy", P)
    np.save(tmp_path / "b.npy", P @ _rot(rng).T)
    for name in ("numpy", "compiled"):
        env = {**os.environ, "ROTORREG_KERNEL": name}
        out = subprocess.run([EXE, "align", tmp_path / "a.npy", tmp_path / "b.npy", "--json"], env=env,
                             capture_output=True, text=True, check=True).stdout
        assert json.loads(out)["diagnostics"]["kernel"] == name


def test_numpy_path_runs_where_the_extension_is_missing():
    """Where rotorreg._ckernel cannot be imported, "auto" runs the numpy path and "compiled" says why not."""
    code = ("import sys; sys.modules['rotorreg._ckernel'] = None; import numpy as np, rotorreg; "
            "from rotorreg import kernel; print(kernel.kernel_name()); "
            "r = rotorreg.register(np.eye(3) * [1, 2, 3], np.eye(3) * [1, 2, 3]); print(r.kernel); "
            "kernel.select('compiled')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={k: v for k, v in os.environ.items() if k != "ROTORREG_KERNEL"})
    assert proc.stdout.split() == ["numpy", "numpy"]
    assert "DependencyError" in proc.stderr and "not built" in proc.stderr
    assert issubclass(DependencyError, rotorreg.RotorregError)


def test_fast_path_matches_the_general_path(use):
    """register()'s one-call fast path (float64, no weights) gives what the general compiled path gives."""
    use("compiled")
    rng = np.random.default_rng(9)
    P = rng.standard_normal((12, 3))
    Q = 2.0 * P @ _rot(rng).T + [4, 5, 6]
    for scale in (False, True):
        fast = rotorreg.register(P, Q, scale=scale)
        slow = rotorreg.register(P, Q, np.ones(12), scale=scale)   # weights take the general path
        assert fast.kernel == slow.kernel == "compiled"
        assert _angle(fast.rotation, slow.rotation) <= 1e-15
        assert fast.scale == pytest.approx(slow.scale, rel=1e-15)
        assert np.allclose(fast.translation, slow.translation, rtol=0, atol=1e-13)
        numbers = ("n", "rmse_before", "rmse", "mean", "median", "std", "min", "max", "sse")
        mf, ms = fast.to_dict()["metrics"], slow.to_dict()["metrics"]
        assert {k: mf[k] for k in numbers} == pytest.approx({k: ms[k] for k in numbers}, rel=1e-9, abs=1e-14)
    big = rng.standard_normal((40, 7))
    views = [(big[::2, 1:4], big[1::2, 4:7]), (np.asfortranarray(P), np.asfortranarray(Q)),
             (P.astype(">f8"), Q.astype(">f8")), (P.astype(np.float32), Q.astype(np.float32))]
    for a, b in views:      # strided, Fortran order, big-endian, float32: the same as a contiguous copy
        ref = rotorreg.register(np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64))
        got = rotorreg.register(a, b)
        assert _angle(got.rotation, ref.rotation) <= 1e-15
        assert np.allclose(got.translation, ref.translation, rtol=0, atol=1e-14)
    with pytest.raises(rotorreg.DegenerateError):
        rotorreg.register(np.zeros((5, 3)) + [0, 0, 1] * np.arange(5)[:, None], np.ones((5, 3)))
    with pytest.raises(rotorreg.InputError, match="NaN"):
        rotorreg.register(np.full((4, 3), np.nan), np.ones((4, 3)))


def test_estimate_fast_path_matches_the_general_path(use):
    """estimate_rotation()'s one-call path (rotor, no weights; single or batched, float64 or float32, any
    strides) gives what the general compiled path gives; where it cannot answer (degenerate, NaN, N = 0,
    other inputs) the general path runs and raises the same errors as the numpy reference."""
    use("compiled")
    rng = np.random.default_rng(11)
    P = rng.standard_normal((5, 12, 3))
    Q = np.einsum("bij,bnj->bni", _rot(rng, 5), P) + 1e-3 * rng.standard_normal((5, 12, 3))
    big = rng.standard_normal((5, 24, 7))
    cases = [(P[0], Q[0]), (P, Q), (P.astype(np.float32), Q.astype(np.float32)), (big[:, ::2, 1:4], big[:, 1::2, 4:]),
             (P[None, :2], Q[None, :2])]
    for a, b in cases:
        got = CK.estimate(a, b, False)
        assert got is not None
        fast = rotorreg.estimate_rotation(a, b)
        slow = rotorreg.estimate_rotation(a, b, np.ones(a.shape[-2]))     # weights take the general path
        assert fast.quaternion.shape == slow.quaternion.shape and fast.matrix.shape == slow.matrix.shape
        assert np.array_equal(fast.quaternion, got[0]) and np.array_equal(fast.matrix, got[1])
        assert _angle(fast.matrix, slow.matrix).max() <= 1e-15
        assert np.allclose(fast.degeneracy, slow.degeneracy, rtol=1e-12, atol=0)
        assert type(fast.degeneracy) is type(slow.degeneracy) and type(fast.iterations) is type(slow.iterations)
        assert np.array_equal(fast.iterations, slow.iterations)
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    bad = [(line, line), (np.stack([P[0], line[[0, 1, 2, 3, 4] * 2 + [0, 1]]]), np.stack([Q[0], Q[0]])),
           (np.full((4, 3), np.nan), np.ones((4, 3))), (np.zeros((0, 3)), np.zeros((0, 3))),
           (np.ones((4, 3)), np.ones((5, 3))), (np.ones((4, 2)), np.ones((4, 2)))]
    for a, b in bad:
        messages = []
        for k in ("compiled", "numpy"):
            use(k)
            with pytest.raises(rotorreg.RotorregError) as info:
                rotorreg.estimate_rotation(a, b)
            # g_H of a degenerate problem is rounding noise, different in the two kernels' sums
            messages.append((type(info.value), re.sub(r"g_H = \S+", "g_H = ...", str(info.value))))
        assert messages[0] == messages[1]
    use("compiled")
    assert CK.estimate(line, line, False) is None
    est = rotorreg.estimate_rotation(line, line, allow_degenerate=True)
    assert est.degeneracy < 1e-10 and np.allclose(line @ est.matrix.T, line)


# --- the exactly degenerate and weight-scale families, on both kernels ----------------------------------

def _kabsch_residual(P, Q, R):
    Pc, Qc = P - P.mean(0), Q - Q.mean(0)
    U, _, Vt = np.linalg.svd(Pc.T @ Qc)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    best = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return [float(np.sum((Qc - Pc @ A.T) ** 2)) for A in (R, best)], float(np.sum(Pc * Pc) + np.sum(Qc * Qc))


@pytest.mark.parametrize("kernel", ["compiled", "numpy"])
def test_exactly_degenerate_data_is_a_degenerate_error(kernel, use):
    """Guards the exactly degenerate family on both kernels: collinear sets (once ~2% raised EstimationError,
    "non-finite data?"), all points identical and one or two non-zero weights raise DegenerateError, single
    and batched; allow_degenerate=True returns a rotation at the SVD optimum."""
    use(kernel)
    rng = np.random.default_rng(13)
    pairs = []
    for k in range(300):
        n = int(rng.integers(2, 8))
        P = rng.normal(size=3) + rng.normal(size=n)[:, None] * rng.normal(size=3)
        Q = P @ _rot(rng).T + rng.normal(size=3) + (1e-3 * rng.normal(size=(n, 3)) if k % 3 == 0 else 0.0)
        pairs.append((P, Q))
    for P, Q in pairs:
        with pytest.raises(rotorreg.DegenerateError, match="collinear|point pair"):
            rotorreg.register(P, Q)
        res = rotorreg.register(P, Q, allow_degenerate=True)
        (mine, ref), size = _kabsch_residual(P, Q, res.rotation)
        assert mine == pytest.approx(ref, rel=1e-9, abs=1e-12 * size)
    five = [(p, q) for p, q in pairs if len(p) == 5]
    Pb, Qb = np.stack([p for p, _ in five]), np.stack([q for _, q in five])
    with pytest.raises(rotorreg.DegenerateError, match="member 0"):
        rotorreg.register(Pb, Qb)
    assert (np.asarray(rotorreg.register(Pb, Qb, allow_degenerate=True).degeneracy) < 1e-10).all()
    for P, Q in pairs[:50]:         # uncentred: the vectors themselves are parallel
        line = P - P.mean(0)
        with pytest.raises(rotorreg.DegenerateError, match="parallel"):
            rotorreg.estimate_rotation(line, Q - Q.mean(0))
        assert np.isfinite(rotorreg.estimate_rotation(line, Q - Q.mean(0), allow_degenerate=True).matrix).all()
    same = np.tile([1.0, 2.0, 3.0], (6, 1))
    with pytest.raises(rotorreg.DegenerateError, match="coincide"):
        rotorreg.register(same, same + 5.0)
    assert np.allclose(rotorreg.register(same, same + 5.0, allow_degenerate=True).apply(same), same + 5.0)
    P = rng.normal(size=(6, 3))
    for w, count in (([0, 0, 0, 1.0, 0, 0], "only 1 point pair"), ([0, 2.0, 0, 1.0, 0, 0], "only 2 point pairs")):
        with pytest.raises(rotorreg.DegenerateError, match=count):
            rotorreg.register(P, P @ _rot(rng).T + 1.0, np.array(w))


@pytest.mark.parametrize("kernel", ["compiled", "numpy"])
@pytest.mark.parametrize("w", [4.9e-324, 1e-300, 1e-8, 1e8, 1e300, 1e308])
def test_uniform_weights_of_any_scale_change_nothing(w, kernel, use):
    """Guards the weight-scale family on both kernels: uniform weights from the smallest subnormal to 1e308
    give the unweighted result (single and batched); once tiny and huge ones failed in the estimator."""
    use(kernel)
    rng = np.random.default_rng(14)
    P = rng.standard_normal((3, 20, 3)) * 5 + 100
    Q = np.einsum("bij,bnj->bni", _rot(rng, 3), P) + 1e-3 * rng.standard_normal(P.shape)
    plain = rotorreg.register(P, Q)
    weighted = rotorreg.register(P, Q, np.full(20, w))
    assert _angle(weighted.rotation, plain.rotation).max() <= 1e-15
    assert np.abs(weighted.translation - plain.translation).max() <= 1e-12
    one = rotorreg.register(P[1], Q[1], np.full(20, w))
    assert _angle(one.rotation, plain.rotation[1]) <= 1e-15


@pytest.mark.parametrize("lanes", ["best", "baseline"])      # AVX2 vectors of four lanes (x86), plain C lanes
def test_interleaved_batch_estimates_are_the_scalar_bits(lanes):
    """A batch is estimated four problems at a time (interleaved, branch-free Newton; on x86 the four lanes in AVX
    vectors); every member gets the scalar estimator's bits on its B, hard members included (redone by the scalar
    path: a collinear set, target = −source, B = 0, a far point), whatever its place in the batch."""
    CK.use_moments(lanes)
    try:
        _interleaved_bits()
    finally:
        CK.use_moments("best")


def _interleaved_bits():
    rng = np.random.default_rng(15)
    n_b = 1003
    P = rng.standard_normal((n_b, 10, 3)) * 10 ** rng.uniform(-3, 3, (n_b, 1, 1))
    Q = np.einsum("bij,bnj->bni", _rot(rng, n_b), P) + 1e-3 * rng.standard_normal(P.shape)
    P[5] = np.outer(np.arange(10.0), [1, 2, 3])
    Q[5] = P[5] + 1.0
    Q[6] = -P[6]
    P[7] = Q[7] = 0.0
    P[8, 0] = [1e8, 0, 0]
    for centre in (True, False):
        rows = CK.solve(P, Q, None, centre, True)[0]
        for i in range(n_b):
            b, bound = tuple(rows[i, :9].tolist()), float(np.sqrt(rows[i, 9]) * np.sqrt(rows[i, 10]))
            assert CK.rotor(b, bound) == (*rows[i, 18:22].tolist(), rows[i, 22], rows[i, 23], int(rows[i, 24]),
                                          bool(rows[i, 25])), i
    P, Q = np.delete(P, 7, axis=0), np.delete(Q, 7, axis=0)     # B = 0 sends estimate() to the general path
    est = CK.estimate(P, Q, True)
    for i in range(0, n_b - 1, 7):
        one = CK.estimate(P[i], Q[i], True)
        assert np.array_equal(one[0], est[0][i]) and one[2] == est[2][i] and one[3] == est[3][i]
