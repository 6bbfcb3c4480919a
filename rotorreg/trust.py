"""Can the answer be trusted? The optimality certificate and the first-order uncertainty of a registration.

Both come from Horn's 4×4 matrix ``N(B)`` of the (centred) moments and the returned quaternion, in O(1)
after the moments; see docs/uncertainty.md for the derivation.

- Certificate: ``q`` maximises ``qᵀNq`` over unit quaternions (so the rotation is globally optimal)
  exactly when ``λ(q)·I − N`` is positive semidefinite, ``λ(q) = qᵀNq``. Its smallest eigenvalue is
  ``λ(q) − μ1``; the eigenvalues of ``N`` come from LAPACK (``numpy.linalg.eigh``), independently of the
  estimator. ``optimality_gap = (μ1 − λ(q)) / (μ1 − μ4)`` ∈ [0, 1]: 0 at the optimum, and the achieved
  least-squares cost exceeds the optimal one by ``2 s (μ1 − λ(q))``.
- Uncertainty: with isotropic noise of variance ``σ²/w_j`` on the target points, the small-angle error
  ``δ`` of the rotation (``R_true = exp([δ]×) R̂``, target frame) has covariance
  ``Σ_δ = (2σ²/s) Σ_{k=2..4} u_k u_kᵀ / (μ1 − μk)`` with ``u_k`` the vector part of ``v_k ⊗ v̄1``
  (eigen-gaps and eigenvectors of ``N``), and ``σ̂² = Σ w r² / (3n − 6)`` (``3n − 7`` with scale).
"""

from __future__ import annotations

__all__ = ["CERTIFIED_BELOW", "COVARIANCE_CONVENTION", "assess", "horn_array", "summarise"]

#: How :func:`assess`'s ``covariance`` is laid out (written into the JSON next to it).
COVARIANCE_CONVENTION = (
    "6x6 first-order covariance of (dtheta_x, dtheta_y, dtheta_z, t_x, t_y, t_z): dtheta the small-angle "
    "rotation error in the target frame, R_true = exp([dtheta]x) R (radians), t the translation (data units); "
    "isotropic noise of variance noise_sigma^2/w_j on the target points; docs/uncertainty.md. "
    "Open3D's information matrix of the same fit is noise_sigma^2 * inv(J C J^T), J = [[I, 0], [[t]x, I]]")
#: Σ w r² from the moments loses ``ε / this`` of its relative accuracy to cancellation below this fraction.
_CANCELS_BELOW = 1e-10
#: ``optimality_gap`` at or below this is rounding: the result is certified globally optimal.
CERTIFIED_BELOW = 1e-12


def horn_array(b):
    """Horn's matrix ``N(B)`` as a ``(..., 4, 4)`` array from the 9-tuple ``b`` (:func:`rotorreg.rotor.horn_matrix`)."""
    import numpy as np

    from .rotor import horn_matrix

    n = horn_matrix(b)
    N = np.empty(np.shape(n[0]) + (4, 4))
    k = 0
    for i in range(4):
        for j in range(i, 4):
            N[..., i, j] = N[..., j, i] = n[k]
            k += 1
    return N


def _skew(a):
    import numpy as np

    z = np.zeros(a.shape[:-1])
    x, y, w = a[..., 0], a[..., 1], a[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def assess(b, spp, sqq, total, n_used, exp_p, exp_q, quaternion, rotation, scale, centroid_source, has_scale,
           rss=None):
    """Certificate and uncertainty of one or a batch of registrations (see the module docstring).

    Parameters
    ----------
    b, spp, sqq, total : the centred moments (9-tuple ``B``, ``Σw|p̃|²``, ``Σw|q̃|²``, ``Σw``), in the units
        of the data divided by ``2**exp_p`` (source) and ``2**exp_q`` (target); floats or ``(...)`` arrays.
    n_used : int or (...) array
        Pairs with non-zero weight.
    quaternion : (..., 4) ndarray
        The returned rotation ``(w, x, y, z)``; ``rotation`` (..., 3, 3) its matrix.
    scale : float or (...) array
        The returned scale (1 for rigid); ``has_scale`` whether it was estimated (one more parameter).
    centroid_source : (..., 3) ndarray
    rss : float or (...) array, optional
        ``Σ w (r / 2**exp_q)²`` of the result (residuals ``r`` in data units), where the moments cannot give
        it accurately (``rss_from_moments`` false: cancellation on near noise-free data).

    Returns
    -------
    dict
        ``lambda_q``, ``gap`` (optimality gap, (...)), ``certified`` (...) bool, ``sigma2`` (the noise
        variance per unit weight, data units², NaN without residual degrees of freedom), ``covariance``
        (..., 6, 6) over ``(δθx, δθy, δθz, tx, ty, tz)`` (radians, data units), ``rss_from_moments``
        (False where cancellation made the moments unusable and ``rss`` is needed).
    """
    import numpy as np

    if isinstance(spp, float):
        return _assess_single(np, b, spp, sqq, total, n_used, exp_p, exp_q, quaternion, rotation, scale,
                              centroid_source, has_scale, rss)
    N = horn_array(b)
    q = np.asarray(quaternion, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    lam = np.einsum("...i,...ij,...j->...", q, N, q)
    mu, V = np.linalg.eigh(N)                      # ascending: mu[..., 3] = μ1
    spread = mu[..., 3] - mu[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        gap = np.where(spread > 0, np.maximum(mu[..., 3] - lam, 0.0) / np.where(spread > 0, spread, 1.0), 0.0)
    certified = gap <= CERTIFIED_BELOW

    # the noise: Σ w r² = Σw|q̃|² − 2 s λ(q) + s² Σw|p̃|² in scaled units (s in those units too)
    s_sc = np.ldexp(np.asarray(scale, dtype=np.float64), np.asarray(exp_p) - np.asarray(exp_q))
    big = np.asarray(sqq) + s_sc * s_sc * np.asarray(spp)
    rss_sc = np.asarray(sqq) - 2.0 * s_sc * lam + s_sc * s_sc * np.asarray(spp)
    from_moments = rss_sc > _CANCELS_BELOW * big
    if rss is not None:
        rss_sc = np.where(from_moments, rss_sc, rss)
    rss_sc = np.maximum(rss_sc, 0.0)
    dof = 3.0 * np.asarray(n_used, dtype=np.float64) - (7.0 if has_scale else 6.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        sigma2_sc = np.where(dof > 0, rss_sc / np.where(dof > 0, dof, 1.0), np.nan)

    # rotation: Σ_δ = (2σ²/s) Σ_k u_k u_kᵀ / (μ1 − μk), u_k = vec(v_k ⊗ conj(v1)) (docs/uncertainty.md)
    v1 = V[..., :, 3]
    w1, x1 = v1[..., :1], -v1[..., 1:]              # conj(v1) = (w1, x1)
    cov_r = np.zeros(np.shape(lam) + (3, 3))
    for k in range(3):
        vk = V[..., :, k]
        u = vk[..., :1] * x1 + w1 * vk[..., 1:] + np.cross(vk[..., 1:], x1)
        with np.errstate(invalid="ignore", divide="ignore"):
            inv_gap = 1.0 / (mu[..., 3] - mu[..., k])
        cov_r += inv_gap[..., None, None] * u[..., :, None] * u[..., None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        cov_r *= (2.0 * sigma2_sc / s_sc)[..., None, None]

    # translation t = q̄ − s R p̄: δt = ε̄ + [a]× δ − δs·a/s with a = s R p̄, Var(ε̄) = σ²/Σw, Var(s) = σ²/Σw|p̃|²
    with np.errstate(over="ignore", invalid="ignore"):   # squares of data beyond ~1e154: covariance not finite
        return _finish(np, lam, gap, certified, from_moments, sigma2_sc, cov_r, spp, total, exp_p, exp_q, rotation,
                       scale, centroid_source, has_scale)


def _finish(np, lam, gap, certified, from_moments, sigma2_sc, cov_r, spp, total, exp_p, exp_q, rotation, scale,
            centroid_source, has_scale):
    sigma2 = np.ldexp(sigma2_sc, 2 * np.asarray(exp_q))
    a = np.asarray(scale)[..., None] * np.einsum("...ij,...j->...i", np.asarray(rotation), np.asarray(centroid_source))
    A = _skew(a)
    cross = A @ cov_r
    cov_t = cross @ np.swapaxes(A, -1, -2) + (sigma2 / np.asarray(total))[..., None, None] * np.eye(3)
    if has_scale:
        spp_real = np.ldexp(np.asarray(spp, dtype=np.float64), 2 * np.asarray(exp_p))
        with np.errstate(invalid="ignore", divide="ignore"):
            var_s = np.where(spp_real > 0, sigma2 / np.where(spp_real > 0, spp_real, 1.0), 0.0)
        aa = a / np.asarray(scale)[..., None]
        cov_t = cov_t + var_s[..., None, None] * aa[..., :, None] * aa[..., None, :]
    cov = np.empty(np.shape(lam) + (6, 6))
    cov[..., :3, :3] = cov_r
    cov[..., 3:, :3] = cross
    cov[..., :3, 3:] = np.swapaxes(cross, -1, -2)
    cov[..., 3:, 3:] = cov_t
    return {"lambda_q": lam, "gap": gap, "certified": certified, "sigma2": sigma2, "covariance": cov,
            "rss_from_moments": from_moments}


def _assess_single(np, b, spp, sqq, total, n_used, exp_p, exp_q, quaternion, rotation, scale, centroid_source,
                   has_scale, rss):
    """:func:`assess` for one problem: one LAPACK ``eigh`` of the 4×4, the rest on Python floats (a few µs)."""
    import math

    from .rotor import horn_matrix

    n00, n01, n02, n03, n11, n12, n13, n22, n23, n33 = horn_matrix(b)
    Nl = [[n00, n01, n02, n03], [n01, n11, n12, n13], [n02, n12, n22, n23], [n03, n13, n23, n33]]
    mu_a, V_a = np.linalg.eigh(np.array(Nl))
    mu = mu_a.tolist()
    V = V_a.T.tolist()                              # V[k] = the eigenvector of mu[k]
    w, x, y, z = (float(v) for v in quaternion)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    q = (w / norm, x / norm, y / norm, z / norm)
    lam = sum(q[i] * sum(Nl[i][j] * q[j] for j in range(4)) for i in range(4))
    spread = mu[3] - mu[0]
    gap = max(mu[3] - lam, 0.0) / spread if spread > 0 else 0.0
    s_sc = math.ldexp(float(scale), exp_p - exp_q)
    big = sqq + s_sc * s_sc * spp
    rss_sc = sqq - 2.0 * s_sc * lam + s_sc * s_sc * spp
    from_moments = rss_sc > _CANCELS_BELOW * big
    if rss is not None and not from_moments:
        rss_sc = float(rss)
    rss_sc = max(rss_sc, 0.0)
    dof = 3.0 * float(n_used) - (7.0 if has_scale else 6.0)
    sigma2_sc = rss_sc / dof if dof > 0 else math.nan
    w1, x1 = V[3][0], (-V[3][1], -V[3][2], -V[3][3])
    cov_r = [[0.0] * 3 for _ in range(3)]
    for k in range(3):
        vk = V[k]
        a0, a = vk[0], vk[1:]
        u = [a0 * x1[i] + w1 * a[i] for i in range(3)]
        u[0] += a[1] * x1[2] - a[2] * x1[1]
        u[1] += a[2] * x1[0] - a[0] * x1[2]
        u[2] += a[0] * x1[1] - a[1] * x1[0]
        d = mu[3] - mu[k]
        f = (2.0 * sigma2_sc / s_sc / d) if d > 0 else math.inf
        for i in range(3):
            for j in range(3):
                cov_r[i][j] += f * u[i] * u[j]
    try:
        sigma2 = math.ldexp(sigma2_sc, 2 * exp_q)
    except OverflowError:                          # squares of data beyond ~1e154: covariance not finite
        sigma2 = math.inf
    cr = np.array(cov_r)
    with np.errstate(over="ignore", invalid="ignore"):
        a0, a1, a2 = (float(scale) * (np.asarray(rotation) @ np.asarray(centroid_source))).tolist()
        A = np.array([[0.0, -a2, a1], [a2, 0.0, -a0], [-a1, a0, 0.0]])
        cross = A @ cr
        cov = np.empty((6, 6))
        cov[:3, :3] = cr
        cov[3:, :3] = cross
        cov[:3, 3:] = cross.T
        cov[3:, 3:] = cross @ A.T
        var = sigma2 / total
        if has_scale:
            spp_real = math.ldexp(spp, 2 * exp_p) if spp > 0 else 0.0
            var_s = sigma2 / spp_real if spp_real > 0 else 0.0
            aa = np.array([a0, a1, a2]) / float(scale)
            cov[3:, 3:] += var_s * np.outer(aa, aa)
        for i in range(3, 6):
            cov[i, i] += var
    return {"lambda_q": lam, "gap": gap, "certified": gap <= CERTIFIED_BELOW, "sigma2": sigma2, "covariance": cov,
            "rss_from_moments": from_moments}


def summarise(cov):
    """1-σ summaries of one ``(6, 6)`` covariance: ``rotation_deg`` (per principal axis, ascending, the
    worst, and the axes as rows) and ``translation`` (per coordinate and the worst direction)."""
    import numpy as np

    cov = np.asarray(cov)
    if not np.isfinite(cov).all():
        return None
    ev, axes = np.linalg.eigh(cov[:3, :3])
    sd_r = np.degrees(np.sqrt(np.maximum(ev, 0.0)))
    evt = np.linalg.eigvalsh(cov[3:, 3:])
    return {
        "rotation_deg": {"principal": sd_r.tolist(), "axes": axes.T.tolist(), "worst": float(sd_r[-1])},
        "translation": {"xyz": np.sqrt(np.maximum(np.diag(cov[3:, 3:]), 0.0)).tolist(),
                        "worst": float(np.sqrt(max(evt[-1], 0.0)))},
    }
