"""Independent oracles and data generators for the rotorreg tests.

Nothing here imports rotorreg: the references are written from the textbook formulas with
``numpy.linalg.svd`` / ``numpy.linalg.eigvalsh`` and ground-truth rotations come from
``scipy.spatial.transform.Rotation``, so a bug in the library cannot hide in its own oracle.

Conventions: quaternions are Hamilton ``(w, x, y, z)``; points are rows, ``target ≈ source @ R.T``.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.spatial.transform import Rotation

EPS = np.finfo(np.float64).eps

# The paper's singular family: rotations whose quaternion satisfies s·q = 0 with s = (1, −1, 1, −1).
SINGULAR_S = np.array([1.0, -1.0, 1.0, -1.0])

# Named members of that family (axis, angle in degrees), from docs/method.md.
NAMED_SINGULAR = [
    ((1.0, 0.0, 0.0), 90.0),
    ((0.0, -1.0, 0.0), 90.0),
    ((0.0, 0.0, 1.0), 90.0),
    ((1.0, 1.0, 1.0), 120.0),
    ((1.0, -1.0, 1.0), 60.0),
    ((1.0, 1.0, 0.0), 180.0),
    ((0.0, 1.0, 1.0), 180.0),
    ((1.0, 0.0, -1.0), 180.0),
]


# --- rotations ------------------------------------------------------------------------------------

def canonical(q):
    """Unit quaternions with ``w >= 0``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def random_quaternions(rng, n):
    """``n`` uniformly distributed unit quaternions (normalised 4D Gaussians), ``w >= 0``."""
    return canonical(rng.normal(size=(n, 4)))


def quat_to_matrix(q):
    """Rotation matrices of ``(w, x, y, z)`` quaternions, via scipy (scalar-last internally)."""
    q = np.asarray(q, dtype=np.float64)
    flat = q.reshape(-1, 4)
    R = Rotation.from_quat(flat[:, [1, 2, 3, 0]]).as_matrix()
    return R.reshape(q.shape[:-1] + (3, 3))


def axis_angle_quat(axis, angle_rad):
    """``(w, x, y, z)`` of a rotation by ``angle_rad`` about ``axis`` (not necessarily unit)."""
    n = np.asarray(axis, dtype=np.float64)
    n = n / np.linalg.norm(n)
    half = 0.5 * angle_rad
    return np.concatenate([[math.cos(half)], math.sin(half) * n])


def singular_family(rng, n):
    """``n`` random unit quaternions projected onto the hyperplane ``s·q = 0`` and renormalised."""
    q = rng.normal(size=(n, 4))
    q = q - np.outer(q @ SINGULAR_S, SINGULAR_S) / 4.0
    return canonical(q)


def near_singular(rng, n, d):
    """Unit quaternions at distance ``d = |s·q|/2`` from the singular family."""
    q0 = singular_family(rng, n)
    u = SINGULAR_S / 2.0                        # unit normal of the hyperplane
    sign = rng.choice([-1.0, 1.0], size=(n, 1))
    q = math.sqrt(1.0 - d * d) * q0 + sign * d * u
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def named_singular_quats():
    return [axis_angle_quat(ax, math.radians(deg)) for ax, deg in NAMED_SINGULAR]


def quat_mul(a, b):
    """Hamilton product of ``(..., 4)`` quaternions."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_angle_error(qa, qb):
    """Angle (rad) of the relative rotation ``qa⁻¹ qb`` by ``atan2`` (accurate near 0 and π)."""
    qa = np.asarray(qa, dtype=np.float64)
    qb = np.asarray(qb, dtype=np.float64)
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    qb = qb / np.linalg.norm(qb, axis=-1, keepdims=True)
    conj = qa * np.array([1.0, -1.0, -1.0, -1.0])
    r = quat_mul(conj, qb)
    return 2.0 * np.arctan2(np.linalg.norm(r[..., 1:], axis=-1), np.abs(r[..., 0]))


def rot_error(Ra, Rb):
    """``‖Ra − Rb‖_F / √2`` — equals ``2 sin(θ/2) ≈ θ`` for rotations, full resolution near 0."""
    d = np.asarray(Ra, dtype=np.float64) - np.asarray(Rb, dtype=np.float64)
    return np.linalg.norm(d, axis=(-2, -1)) / math.sqrt(2.0)


# --- point sets -----------------------------------------------------------------------------------

def cube():
    return np.array(list(itertools.product([-1.0, 1.0], repeat=3)))


def octahedron():
    return np.vstack([np.eye(3), -np.eye(3)])


def tetrahedron():
    return np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])


def icosahedron():
    phi = (1.0 + math.sqrt(5.0)) / 2.0
    pts = []
    for a, b in itertools.product([-1.0, 1.0], repeat=2):
        pts += [(0.0, a, b * phi), (a, b * phi, 0.0), (b * phi, 0.0, a)]
    return np.array(pts)


def regular_polygon(k, radius=1.0):
    t = 2.0 * np.pi * np.arange(k) / k
    return radius * np.stack([np.cos(t), np.sin(t), np.zeros(k)], axis=-1)


def known_optimum_noise(rng, P, sigma, weights=None):
    """Noise ``E`` such that the weighted Wahba optimum for ``(P, (P + E) @ R.T)`` is exactly ``R``.

    The optimum maximises ``tr(R_opt · Σ w p (R x)ᵀ) = tr(R_opt K Rᵀ)`` with ``K = Σ w p xᵀ``; when
    ``K`` is symmetric positive definite the maximiser is ``R`` itself. Random noise is corrected by a
    component in the span of the points that removes the antisymmetric part of ``K``.
    """
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    E = sigma * rng.normal(size=P.shape)
    Pw = P * w[:, None]
    C = Pw.T @ P                                   # Σ w p pᵀ
    K = Pw.T @ (P + E)
    A = 0.5 * (K - K.T)
    E = E - P @ np.linalg.solve(C, A)              # Σ w p Δᵀ = −A  →  K becomes symmetric
    K = Pw.T @ (P + E)
    assert np.allclose(K, K.T, atol=1e-12 * np.abs(K).max())
    assert np.linalg.eigvalsh(0.5 * (K + K.T)).min() > 0
    return E


# --- estimators -------------------------------------------------------------------------------------

def kabsch(P, Q, weights=None):
    """Weighted Kabsch by SVD with the reflection fix: the proper R minimising Σ w|q − R p|²."""
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    w = np.ones(P.shape[-2]) if weights is None else np.asarray(weights, dtype=np.float64)
    H = np.einsum("...n,...ni,...nk->...ik", np.broadcast_to(w, P.shape[:-1]), P, Q)   # Σ w p qᵀ
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[..., 2, 2] = np.where(d == 0, 1.0, d)
    return V @ D @ np.swapaxes(U, -1, -2)


def umeyama(P, Q, weights=None, with_scale=True):
    """Weighted Umeyama (1991): ``(s, R, t)`` minimising Σ w|q − (s R p + t)|², by SVD."""
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    W = w.sum()
    mp = (w @ P) / W
    mq = (w @ Q) / W
    Pc, Qc = P - mp, Q - mq
    Sigma = (Qc * w[:, None]).T @ Pc / W           # Σ w (q − q̄)(p − p̄)ᵀ / W
    U, D, Vt = np.linalg.svd(Sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_p = (w * (Pc * Pc).sum(axis=1)).sum() / W
    s = float(np.trace(np.diag(D) @ S) / var_p) if with_scale and var_p > 0 else 1.0
    t = mq - s * R @ mp
    return s, R, t


def wahba_residual(P, Q, R, weights=None):
    """Σ w |q − R p|²."""
    w = np.ones(P.shape[-2]) if weights is None else np.asarray(weights, dtype=np.float64)
    r = Q - P @ np.swapaxes(R, -1, -2)
    return float((w * (r * r).sum(axis=-1)).sum())


def _left(a):
    """Matrix of ``x ↦ a x`` (Hamilton product, ``a`` on the left)."""
    w, x, y, z = a
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def _right(b):
    """Matrix of ``x ↦ x b`` (Hamilton product, ``b`` on the right)."""
    w, x, y, z = b
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def horn_matrix_oracle(P, Q, weights=None):
    """Horn's 4×4 matrix as the quadratic form ``r ↦ Σ w q·(r p r*)`` on unit quaternions ``r``.

    Built from quaternion multiplication matrices, not from Horn's closed-form entries. With pure
    quaternions ``p̂ = (0, p)``, ``q̂ = (0, q)`` and unit ``r`` (right multiplication by ``r`` is
    orthogonal): ``q·(r p r*) = ⟨q̂, r p̂ r*⟩ = ⟨q̂ r, r p̂⟩ = rᵀ L(q̂)ᵀ R(p̂) r``, so
    ``N = Σ w L(q̂)ᵀ R(p̂)``, symmetrised.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    N = np.zeros((4, 4))
    for c, p, q in zip(w, P, Q):
        N += c * (_left(np.r_[0.0, q]).T @ _right(np.r_[0.0, p]))
    return 0.5 * (N + N.T)


def gap_oracle(P, Q, weights=None):
    """g_H = (μ1 − μ2)/μ1 from ``numpy.linalg.eigvalsh`` of the oracle Horn matrix."""
    mu = np.linalg.eigvalsh(horn_matrix_oracle(P, Q, weights))
    return (mu[3] - mu[2]) / mu[3]


def gap_noise_free_oracle(P, weights=None):
    """Noise-free g_H in closed form: ``2(1 − λmax(C)/tr C)`` with ``C = Σ w p pᵀ``.

    (The normalised smallest principal moment of inertia: 4/3 isotropic, 1 planar-isotropic, 0 collinear.)
    """
    P = np.asarray(P, dtype=np.float64)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    C = (P * w[:, None]).T @ P
    lam = np.linalg.eigvalsh(C)
    return 2.0 * (lam[0] + lam[1]) / lam.sum()
