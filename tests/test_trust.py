"""Knowing when to trust the answer: the optimality certificate, the first-order uncertainty (checked by a
seeded Monte Carlo), and the weighted/unweighted labels of the metrics.

Oracles: ``numpy.linalg.eigvalsh`` of the quaternion-product Horn matrix (tests/oracles.py), the closed-form
Hessian ``tr(C)·I − sym(C)`` of the least-squares cost (docs/uncertainty.md), and the spread of the errors
over seeded noisy trials.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import oracles as O
import pytest

import rotorreg
from rotorreg import io
from rotorreg.trust import CERTIFIED_BELOW, assess

EXE = str(Path(sys.executable).with_name("rotorreg"))
CHI2_6_95 = 12.591587243743977        # 95% quantile of chi-square with 6 degrees of freedom


def _noisy(rng, n=200, sigma=0.01, spread=(1.0, 1.0, 1.0)):
    P = rng.normal(size=(n, 3)) * spread
    q = O.random_quaternions(rng, 1)[0]
    R = O.quat_to_matrix(q)
    t = rng.normal(size=3)
    Q = P @ R.T + t + sigma * rng.normal(size=(n, 3))
    return P, Q, R, t


# --- the certificate ------------------------------------------------------------------------------------

@pytest.mark.parametrize("method", rotorreg.METHODS)
def test_every_method_is_certified_on_ordinary_data(method):
    rng = np.random.default_rng(1)
    for _ in range(20):
        P, Q, _, _ = _noisy(rng, n=50, sigma=0.05)
        res = rotorreg.register(P, Q, method=method)
        assert res.certified is True and 0.0 <= res.optimality_gap <= CERTIFIED_BELOW
        d = res.to_dict()["diagnostics"]
        assert d["certified"] is True and d["optimality_gap"] == res.optimality_gap


def test_the_gap_of_a_wrong_quaternion_is_measured_against_an_eigvalsh_oracle():
    rng = np.random.default_rng(2)
    P, Q, _, _ = _noisy(rng, n=30, sigma=0.1)
    res = rotorreg.register(P, Q)
    Pc, Qc = P - P.mean(0), Q - Q.mean(0)
    N = O.horn_matrix_oracle(Pc, Qc)
    mu = np.linalg.eigvalsh(N)
    m = res._fit_moments
    for angle in (1e-3, 0.1, 1.0, np.pi):
        qe = O.quat_mul(O.axis_angle_quat(rng.normal(size=3), angle), res.quaternion)
        lam = qe @ N @ qe
        want = (mu[3] - lam) / (mu[3] - mu[0])
        t = assess(m.b, m.spp, m.sqq, m.total, 30, m.exp_p, m.exp_q, qe, O.quat_to_matrix(qe), 1.0,
                   res.centroid_source, False)
        assert abs(float(t["gap"]) - want) <= 1e-12 + 1e-9 * want
        assert bool(t["certified"]) is False                  # even 1e-3 rad is far above rounding


def test_paper_on_its_singular_family_is_flagged_by_the_library():
    """Where the paper's Algorithm 1 returns a wrong rotation (its singular family), the certificate says so;
    members where its hyperplane sum is exactly zero raise EstimationError instead (tests/test_estimators.py)."""
    rng = np.random.default_rng(3)
    P = rng.normal(size=(300, 3))
    flagged = 0
    for axis, deg in O.NAMED_SINGULAR:
        R = O.quat_to_matrix(O.axis_angle_quat(axis, np.radians(deg)))
        try:
            res = rotorreg.register(P, P @ R.T + 1.0, method="paper")
        except rotorreg.EstimationError:
            continue
        if O.rot_error(res.rotation, R) <= 0.1:
            continue
        flagged += 1
        assert res.certified is False and res.optimality_gap > 0.01
        d = res.to_dict()
        assert d["diagnostics"]["certified"] is False and d["uncertainty"] is None
        assert rotorreg.register(P, P @ R.T + 1.0).certified is True
    assert flagged >= 1, "no member of the family gave the paper's method a wrong answer to flag"


def test_batch_certificate_is_per_member():
    rng = np.random.default_rng(4)
    P = rng.normal(size=(6, 40, 3))
    R = O.quat_to_matrix(O.axis_angle_quat((0.0, 0.0, 1.0), np.pi / 2))
    Q = P @ R.T
    res = rotorreg.register(P, Q, method="paper")
    assert res.certified.shape == (6,) and not res.certified.any()
    ok = rotorreg.register(P, Q + 0.01 * rng.normal(size=Q.shape))
    assert ok.certified.all() and ok.covariance.shape == (6, 6, 6)
    for i in range(6):
        one = rotorreg.register(P[i], Q[i] + 0.0)
        assert one.certified


def test_cli_flags_the_paper_failure(tmp_path):
    rng = np.random.default_rng(5)
    P = rng.normal(size=(200, 3))
    R = O.quat_to_matrix(O.axis_angle_quat((1.0, 0.0, 0.0), np.pi / 2))
    io.save(tmp_path / "a.xyz", P)
    io.save(tmp_path / "b.xyz", P @ R.T)
    proc = subprocess.run([EXE, "align", tmp_path / "a.xyz", tmp_path / "b.xyz", "--method", "paper",
                           "-o", tmp_path / "t.json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "rotorreg: warning: NOT CERTIFIED" in proc.stderr and "--method rotor" in proc.stderr
    assert "NOT OPTIMAL" in proc.stdout and "(well determined)" not in proc.stdout
    d = json.loads((tmp_path / "t.json").read_text())
    assert d["diagnostics"]["certified"] is False and d["diagnostics"]["optimality_gap"] > 0.1
    proc = subprocess.run([EXE, "align", tmp_path / "a.xyz", tmp_path / "b.xyz"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and "warning" not in proc.stderr and "globally optimal" in proc.stdout


# --- the uncertainty ------------------------------------------------------------------------------------

@pytest.mark.parametrize("scale", [False, True])
def test_eigen_gap_covariance_equals_the_closed_form_hessian(scale):
    rng = np.random.default_rng(6)
    P, Q, _, _ = _noisy(rng, n=80, sigma=0.05, spread=(3.0, 1.0, 0.3))
    w = rng.uniform(0.5, 2.0, size=80)
    res = rotorreg.register(P, Q, w, scale=scale)
    W = w.sum()
    pc, qc = P - w @ P / W, Q - w @ Q / W
    R, s = res.rotation, res.scale
    C = (qc * w[:, None]).T @ (pc @ R.T)                  # Σ w q̃ (R p̃)ᵀ
    Hh = np.trace(C) * np.eye(3) - 0.5 * (C + C.T)         # half the Hessian of Σ w |q̃ − sRp̃|² / s
    r = Q - res.apply(P)
    sigma2 = float(w @ (r * r).sum(1)) / (3 * 80 - (7 if scale else 6))     # per unit weight
    cov_r = sigma2 / s * np.linalg.inv(Hh)
    np.testing.assert_allclose(res.covariance[:3, :3], cov_r, rtol=1e-9, atol=1e-15)
    assert abs(res.noise_sigma ** 2 - sigma2 / w.mean()) <= 1e-9 * sigma2       # at the average weight
    u = res.uncertainty()
    assert u["rotation_deg"]["worst"] == pytest.approx(np.degrees(np.sqrt(np.linalg.eigvalsh(cov_r)[-1])))


def _rotvec_error(R_true, R_est):
    """δ with ``R_true = exp([δ]×) R_est``, through the quaternion of ``R_true R_estᵀ``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R_true @ np.swapaxes(R_est, -1, -2)).as_rotvec()


@pytest.mark.parametrize("shape,spread,sigma", [
    ("isotropic", (1.0, 1.0, 1.0), 0.02),
    ("planar", (1.0, 1.0, 0.0), 0.02),
    ("elongated", (4.0, 0.5, 0.25), 0.01),
])
def test_monte_carlo_spread_and_coverage(shape, spread, sigma):
    """2,400 seeded trials per geometry in one batch: the predicted 1σ of every rotation and translation
    principal direction matches the observed spread within 10%, the 95% ellipsoid covers 93–97%."""
    trials, n = 2400, 40
    rng = np.random.default_rng(7)
    base = rng.normal(size=(n, 3)) * spread + [5.0, -2.0, 1.0]
    R = O.quat_to_matrix(O.axis_angle_quat((0.3, -0.5, 0.8), 1.1))
    t = np.array([1.0, 2.0, -3.0])
    P = np.broadcast_to(base, (trials, n, 3))
    Q = base @ R.T + t + sigma * rng.normal(size=(trials, n, 3))
    res = rotorreg.register(P, Q)
    assert res.certified.all()
    err = np.concatenate([_rotvec_error(R, res.rotation), t - res.translation], axis=1)   # (trials, 6)
    cov = res.covariance
    d2 = np.einsum("ti,tij,tj->t", err, np.linalg.inv(cov), err)
    coverage = float((d2 <= CHI2_6_95).mean())
    assert 0.93 <= coverage <= 0.97, coverage
    mean_cov = cov.mean(axis=0)
    for block in (slice(0, 3), slice(3, 6)):
        ev, axes = np.linalg.eigh(mean_cov[block, block])
        observed = (err[:, block] @ axes).std(axis=0)
        np.testing.assert_allclose(observed, np.sqrt(ev), rtol=0.10)


def test_weighted_uncertainty_models_weights_as_inverse_variances():
    trials, n = 2000, 30
    rng = np.random.default_rng(8)
    base = rng.normal(size=(n, 3))
    w = rng.uniform(0.2, 5.0, size=n)
    R = O.quat_to_matrix(O.axis_angle_quat((1.0, 2.0, 3.0), 0.4))
    Q = base @ R.T + 0.02 * rng.normal(size=(trials, n, 3)) / np.sqrt(w)[:, None]
    res = rotorreg.register(np.broadcast_to(base, (trials, n, 3)), Q, w)
    err = np.concatenate([_rotvec_error(R, res.rotation), -res.translation], axis=1)
    d2 = np.einsum("ti,tij,tj->t", err, np.linalg.inv(res.covariance), err)
    assert 0.93 <= float((d2 <= CHI2_6_95).mean()) <= 0.97


def test_uncertainty_in_the_json_and_without_degrees_of_freedom():
    rng = np.random.default_rng(9)
    P, Q, _, _ = _noisy(rng, n=100)
    d = rotorreg.register(P, Q).to_dict()
    u = d["uncertainty"]
    json.dumps(d, allow_nan=False)
    C = np.array(u["covariance"])
    assert C.shape == (6, 6) and np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
    assert len(u["rotation_deg"]["principal"]) == 3 and u["rotation_deg"]["worst"] == max(u["rotation_deg"]["principal"])
    assert u["translation"]["worst"] >= max(u["translation"]["xyz"]) - 1e-15
    assert "target frame" in u["convention"]
    # two pairs: 3·2 − 6 = 0 residual degrees of freedom, no uncertainty
    three = rotorreg.register(P[:3], Q[:3])
    assert three.to_dict()["uncertainty"] is not None
    assert rotorreg.register(P[:2], Q[:2], allow_degenerate=True).to_dict()["uncertainty"] is None


def test_noise_free_uncertainty_is_tiny_not_garbage():
    rng = np.random.default_rng(10)
    P, Q, _, _ = _noisy(rng, n=100, sigma=0.0)
    res = rotorreg.register(P * 1e6, Q * 1e6)
    u = res.uncertainty()
    assert u["rotation_deg"]["worst"] < 1e-9 and u["noise_sigma"] < 1e-6


# --- metrics that say what they are ---------------------------------------------------------------------

def test_metrics_are_labelled_and_rmse_before_is_computed_like_rmse():
    rng = np.random.default_rng(11)
    P, Q, _, _ = _noisy(rng, n=60, sigma=0.1)
    w = rng.uniform(0.0, 3.0, size=60)
    res = rotorreg.register(P, Q, w)
    m = res.to_dict()["metrics"]
    assert m["weighted"] is True and m["weights"] == "pairs"
    assert m["weighting"] == {"rmse": "weighted", "rmse_before": "weighted",
                              **dict.fromkeys(("mean", "median", "std", "min", "max", "sse"), "unweighted")}
    r = np.linalg.norm(Q - res.apply(P), axis=1)
    r0 = np.linalg.norm(Q - P, axis=1)
    assert m["rmse"] == pytest.approx(np.sqrt(w @ r**2 / w.sum()), rel=1e-12)
    assert m["rmse_before"] == pytest.approx(np.sqrt(w @ r0**2 / w.sum()), rel=1e-12)
    assert m["rmse_unweighted"] == pytest.approx(np.sqrt(np.mean(r**2)), rel=1e-12)
    assert m["rmse_before_unweighted"] == pytest.approx(np.sqrt(np.mean(r0**2)), rel=1e-12)
    assert m["max"] == pytest.approx(r.max(), rel=1e-12)
    plain = rotorreg.register(P, Q).to_dict()["metrics"]
    assert plain["weighted"] is False and set(plain["weighting"].values()) == {"unweighted"}
    assert "rmse_unweighted" not in plain


def test_summary_labels_weighted_metrics(tmp_path):
    rng = np.random.default_rng(12)
    P, Q, _, _ = _noisy(rng, n=50, sigma=0.1)
    io.save(tmp_path / "a.xyz", P)
    io.save(tmp_path / "b.xyz", Q)
    np.savetxt(tmp_path / "w.txt", rng.uniform(0.5, 2.0, size=50))
    proc = subprocess.run([EXE, "align", tmp_path / "a.xyz", tmp_path / "b.xyz", "-w", tmp_path / "w.txt"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "rmse         weighted: before" in proc.stdout and "unweighted: before" in proc.stdout
    assert "residuals    unweighted: max" in proc.stdout and "uncertainty  1-sigma rotation" in proc.stdout


def test_covariance_converts_to_open3d_information_matrix():
    """docs/uncertainty.md: Open3D's information matrix of the same fit is σ̂²·(J C Jᵀ)⁻¹, J = [[I, 0], [[t]×, I]]."""
    import open3d as o3d

    rng = np.random.default_rng(13)
    P, Q, _, _ = _noisy(rng, n=400, sigma=0.002, spread=(2.0, 1.0, 0.5))
    res = rotorreg.register(P, Q)
    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Q))
    info = np.asarray(o3d.pipelines.registration.get_information_matrix_from_point_clouds(a, b, 0.02, res.matrix))
    t = res.translation
    K = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    J = np.block([[np.eye(3), np.zeros((3, 3))], [K, np.eye(3)]])
    mine = res.noise_sigma ** 2 * np.linalg.inv(J @ res.covariance @ J.T)
    np.testing.assert_allclose(mine, info, rtol=1e-3, atol=1e-3 * np.abs(info).max())


# --- the compiled assessment (rotorreg/_kernel/trust.c) against the numpy reference ---------------------------

def _kernel_or_skip():
    k = rotorreg.kernel.compiled()
    if k is None:
        pytest.skip("the compiled kernel is not built (ROTORREG_KERNEL=numpy or no extension)")
    return k


def _problems(rng, count):
    """Seeded problems across sizes, shapes (planar included), scales and noise down to near noise-free."""
    for i in range(count):
        n = int(rng.integers(3, 300))
        spread = np.array([1.0, 1.0, 0.0]) if i % 7 == 0 else rng.uniform(0.01, 3.0, size=3)
        P = rng.normal(size=(n, 3)) * spread * 10.0 ** rng.uniform(-3, 3) + rng.normal(size=3) * 10
        q = O.random_quaternions(rng, 1)[0]
        sigma = 0.0 if i % 11 == 0 else 10.0 ** rng.uniform(-6, 0)
        Q = P @ O.quat_to_matrix(q).T + rng.normal(size=3) + sigma * np.abs(P).max() * rng.normal(size=(n, 3))
        yield i, n, P, Q, bool(i % 3 == 0)


def test_compiled_assessment_matches_the_numpy_reference():
    """trust.c against rotorreg.trust.assess on the same moments: the certificate's verdict always agrees; the gap
    within 1e-12 where both certify (trust.c reports an upper bound there) and to 1e-9 relative where not; σ² and the
    covariance to 1e-9 relative plus the rounding the moments' Σ w r² = Sqq − 2sλ + s²Spp amplifies (ε·sums/Σ w r²)."""
    from rotorreg import registration as reg

    k = _kernel_or_skip()
    rng = np.random.default_rng(20)
    uncertified = 0
    for i, n, P, Q, scale in _problems(rng, 600):
        res = reg._register_arrays(P, Q, None, scale, "rotor")
        m = reg._moments(P, Q, None, centre=True)
        q = res.quaternion
        if i % 5 == 1:                       # a wrong quaternion, from 1e-8 rad to π off
            q = O.quat_mul(O.axis_angle_quat(rng.normal(size=3), 10.0 ** rng.uniform(-8, 0.5)), q)
        R = O.quat_to_matrix(q)
        r = np.ldexp(np.linalg.norm(Q - res.scale * P @ R.T - (m.cq - res.scale * R @ m.cp), axis=1), -m.exp_q)
        rss = float(r @ r)
        ref = assess(m.b, m.spp, m.sqq, m.total, n, m.exp_p, m.exp_q, q, R, res.scale, m.cp, scale, rss=rss)
        lam, gap, certified, sigma2, cov, _ = k.trust_assess(m.b, m.spp, m.sqq, m.total, n, m.exp_p, m.exp_q, q, R,
                                                             res.scale, m.cp, scale, rss)
        assert certified is bool(ref["certified"]), (i, gap, ref["gap"])
        if certified:
            assert gap <= CERTIFIED_BELOW and ref["gap"] <= CERTIFIED_BELOW
        else:
            uncertified += 1
            assert gap == pytest.approx(float(ref["gap"]), rel=1e-9, abs=1e-15)
        s_sc = np.ldexp(res.scale, m.exp_p - m.exp_q)
        amplify = 1e-15 * (m.sqq + s_sc * s_sc * m.spp) / max(rss, 1e-300)
        if np.isfinite(ref["sigma2"]):
            assert sigma2 == pytest.approx(float(ref["sigma2"]), rel=1e-9 + amplify)
        if i % 5 != 1 and np.isfinite(ref["covariance"]).all():
            # (for a wrong quaternion the reference works in the basis of the exact eigenvector, trust.c in that of q)
            np.testing.assert_allclose(cov, ref["covariance"], rtol=0,
                                       atol=(1e-9 + amplify) * np.abs(ref["covariance"]).max())
    assert uncertified >= 50


@pytest.mark.parametrize("scale", [False, True])
def test_fast_path_carries_the_assessment_of_the_reference(scale):
    """register's compiled fast path computes the certificate and covariance with the fit; the numpy kernel (no fast
    path, rotorreg.trust) gives the same."""
    _kernel_or_skip()
    rng = np.random.default_rng(21)
    for sigma in (1e-2, 1e-9, 0.0):                 # 1e-9 and 0: Σ r² from the residuals, not the moments
        P, Q, _, _ = _noisy(rng, n=500, sigma=sigma)
        fast = rotorreg.register(P, Q, scale=scale)
        assert fast._trust is not None and fast.kernel == "compiled"
        try:
            rotorreg.kernel.select("numpy")
            ref = rotorreg.register(P, Q, scale=scale)
        finally:
            rotorreg.kernel.select("auto")
        assert ref.kernel == "numpy" and ref._trust is None
        assert fast.certified is True and ref.certified is True and fast.optimality_gap <= CERTIFIED_BELOW
        if sigma == 0.0:                    # residuals of exact data are rounding: both tiny, not equal
            assert np.abs(fast.covariance[:3, :3]).max() < 1e-24 and np.abs(ref.covariance[:3, :3]).max() < 1e-24
            continue
        np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=1e-6, atol=1e-6 * np.abs(ref.covariance).max())
        assert fast.noise_sigma == pytest.approx(ref.noise_sigma, rel=1e-6, abs=1e-300)
        assert fast.to_dict()["uncertainty"]["rotation_deg"]["worst"] == pytest.approx(
            ref.to_dict()["uncertainty"]["rotation_deg"]["worst"], rel=1e-6)


def test_fast_path_trust_attributes_are_plain_and_the_rest_deferred():
    """On the compiled fast path the certificate and covariance are plain instance attributes, with no descriptor of
    theirs on the class (so storing and reading them are Python's specialised attribute accesses: the ≤ 5% budget);
    every other path's result computes them on first use."""
    _kernel_or_skip()
    rng = np.random.default_rng(3)
    P, Q, _, _ = _noisy(rng, n=200, sigma=1e-3)
    fast = rotorreg.register(P, Q)
    assert isinstance(fast, rotorreg.Registration)
    for name in ("certified", "covariance", "optimality_gap"):
        assert name in vars(fast) and not any(name in vars(k) for k in type(fast).__mro__)
    slow = rotorreg.register(P, Q, weights=np.ones(len(P)))
    assert isinstance(slow, rotorreg.Registration) and "certified" not in vars(slow)
    assert slow.certified is True and "certified" in vars(slow)
    np.testing.assert_allclose(slow.covariance, fast.covariance, rtol=1e-6, atol=1e-6 * np.abs(fast.covariance).max())
