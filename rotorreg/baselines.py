"""Reference estimators on the same cross-covariance: SVD (Kabsch / Umeyama) and Horn's eigenvector.

They share the interface of :mod:`rotorreg.rotor` (a ``(..., 3, 3)`` array ``B = Σ c p qᵀ`` in, the
rotation mapping p onto q out), so users and benchmarks can compare methods, and tests use them as
oracles that share no code with the rotor estimator.
"""

from __future__ import annotations

import numpy as np

from .transform import matrix_to_quaternion

__all__ = ["svd_from_covariance", "horn_from_covariance", "horn_matrix_array"]


def _safe_gap(mu1, mu2):
    with np.errstate(invalid="ignore", divide="ignore"):
        g = np.where(mu1 > 0, (mu1 - mu2) / np.where(mu1 > 0, mu1, 1.0), 0.0)
    return np.clip(g, 0.0, 4.0 / 3.0)


def svd_from_covariance(B):
    """Kabsch (Arun et al. 1987) with the reflection fix (Umeyama 1991).

    With ``B = U Σ Vᵀ``, the proper rotation maximising ``tr(R B)`` is ``R = V diag(1, 1, d) Uᵀ``,
    ``d = sign(det(V Uᵀ))``. The eigenvalues of Horn's matrix follow from the signed singular values,
    ``μ1 = σ1 + σ2 + dσ3``, ``μ2 = σ1 − σ2 − dσ3``, which gives the same g_H as the other methods.

    Returns ``(R (..., 3, 3), quaternion (..., 4), mu1 (...), gap (...))``.
    """
    B = np.asarray(B, dtype=np.float64)
    U, s, Vt = np.linalg.svd(B)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V) * np.linalg.det(U))
    d = np.where(d == 0, 1.0, d)
    V = V.copy()
    V[..., :, 2] *= d[..., None]
    R = V @ np.swapaxes(U, -1, -2)
    s3 = d * s[..., 2]
    mu1 = s[..., 0] + s[..., 1] + s3
    mu2 = s[..., 0] - s[..., 1] - s3
    return R, matrix_to_quaternion(R), mu1, _safe_gap(mu1, mu2)


def horn_matrix_array(B) -> np.ndarray:
    """Horn's (1987) traceless 4×4 matrix ``N(B)`` as a ``(..., 4, 4)`` array, ``(w, x, y, z)`` order."""
    B = np.asarray(B, dtype=np.float64)
    xx, xy, xz = B[..., 0, 0], B[..., 0, 1], B[..., 0, 2]
    yx, yy, yz = B[..., 1, 0], B[..., 1, 1], B[..., 1, 2]
    zx, zy, zz = B[..., 2, 0], B[..., 2, 1], B[..., 2, 2]
    rows = [
        [xx + yy + zz, yz - zy, zx - xz, xy - yx],
        [yz - zy, xx - yy - zz, xy + yx, zx + xz],
        [zx - xz, xy + yx, -xx + yy - zz, yz + zy],
        [xy - yx, zx + xz, yz + zy, -xx - yy + zz],
    ]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def horn_from_covariance(B):
    """Horn (1987): the top eigenvector of ``N(B)`` by ``numpy.linalg.eigh`` (a general eigen-solver).

    Returns ``(quaternion (..., 4) with w >= 0, mu1 (...), gap (...))``.
    """
    lam, vec = np.linalg.eigh(horn_matrix_array(B))
    q = vec[..., :, 3]
    q = np.where(q[..., :1] < 0, -q, q)
    return q, lam[..., 3], _safe_gap(lam[..., 3], lam[..., 2])
