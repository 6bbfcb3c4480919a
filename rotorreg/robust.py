"""Outlier-robust registration: iteratively reweighted least squares with the rotor estimator inside.

Each iteration solves a weighted least-squares problem exactly (the rotor estimator with weights
``w_j = w_user,j · ρ'(r_j)/r_j``) and updates the weights from the new residuals ``r_j``. Kernels:

- ``"huber"``: ``w = min(1, c/r)`` (convex; bounded influence).
- ``"cauchy"``: ``w = 1/(1 + (r/c)²)`` (redescending).
- ``"tls"``: truncated least squares by graduated non-convexity (Yang, Antonante, Tzoumas, Carlone,
  "Graduated Non-Convexity for Robust Spatial Perception", RA-L 2020): the TLS cost is approached
  through a sequence of surrogates controlled by ``μ`` (convex for small ``μ``, TLS as ``μ → ∞``), so no
  initial guess is needed; points with ``r > c`` end with weight 0.

The threshold ``c`` (in the data's units) is ``inlier_threshold`` if given; otherwise it is estimated:
a first GNC pass with a generous ``c`` (the median residual of the least-squares fit), then
``c = 3 · 1.4826 · median`` of the residuals that pass, repeated until it settles. That assumes that
fewer than half of the pairs are outliers. Everything is deterministic.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["KERNELS", "robust_register"]

KERNELS = ("huber", "cauchy", "tls")
_MAX_ITERATIONS = 200
_GNC_FACTOR = 1.4


def _weights(kernel, r, c, mu):
    if kernel == "huber":
        with np.errstate(divide="ignore"):
            return np.where(r <= c, 1.0, c / np.maximum(r, 1e-300))
    if kernel == "cauchy":
        return 1.0 / (1.0 + (r / c) ** 2)
    # GNC-TLS weights (Yang et al. 2020, eq. 14)
    r2, c2 = r * r, c * c
    lo, hi = mu / (mu + 1.0) * c2, (mu + 1.0) / mu * c2
    with np.errstate(divide="ignore", invalid="ignore"):
        mid = c / np.maximum(r, 1e-300) * np.sqrt(mu * (mu + 1.0)) - mu
    return np.where(r2 <= lo, 1.0, np.where(r2 >= hi, 0.0, np.clip(mid, 0.0, 1.0)))


def _fit(P, Q, w, scale, method):
    from .register import register

    return register(P, Q, w, scale=scale, method=method, allow_degenerate=True)


def _irls(P, Q, w_user, kernel, c, scale, method, res):
    """IRLS (and GNC for TLS) from the fit ``res``; returns ``(result, weights, iterations)``."""
    r = res.residuals
    mu = None
    if kernel == "tls":
        rmax2 = float(np.max(r)) ** 2
        mu = max(c * c / max(2.0 * rmax2 - c * c, 1e-300), 1e-6) if rmax2 > c * c else 1e12
    w = None
    iterations = 0
    for iterations in range(1, _MAX_ITERATIONS + 1):
        w_new = _weights(kernel, r, c, mu)
        if w_user is not None:
            w_new = w_new * w_user
        if not (w_new > 0).sum() >= 3:
            break                                  # too few points left to determine a rotation
        converged = w is not None and np.max(np.abs(w_new - w)) < 1e-9
        w = w_new
        if converged and (kernel != "tls" or mu >= 1e6 or np.all((w == 0) | (w == 1))):
            break
        res = _fit(P, Q, w, scale, method)
        r = res.residuals
        if kernel == "tls":
            mu *= _GNC_FACTOR
    return res, w, iterations


def robust_register(P, Q, w_user=None, *, kernel="tls", inlier_threshold=None, scale=False, method="rotor"):
    """Robust registration of corresponding points (see the module docstring).

    Returns ``(result, inliers (N,) bool, threshold, iterations)``; ``result`` is the
    :class:`~rotorreg.Registration` of the last weighted fit.
    """
    if kernel not in KERNELS:
        raise InputError(f"expected `robust` to be one of {', '.join(KERNELS)}, got {kernel!r}")
    if inlier_threshold is not None and not (np.isfinite(inlier_threshold) and inlier_threshold > 0):
        raise InputError(f"expected `inlier_threshold` to be a positive number, got {inlier_threshold!r}")
    if P.ndim != 2:
        raise InputError(f"robust registration takes one problem of shape (N, 3), got {P.shape}")
    res = _fit(P, Q, w_user, scale, method)
    total = 0
    if inlier_threshold is not None:
        c = float(inlier_threshold)
        res, w, total = _irls(P, Q, w_user, kernel, c, scale, method, res)
    else:
        r = res.residuals
        c = float(np.median(r)) or float(np.max(r)) or 1.0
        for _ in range(10):
            res, w, its = _irls(P, Q, w_user, "tls", c, scale, method, res)
            total += its
            r = res.residuals
            passing = r[r <= c]
            c_new = 3.0 * 1.4826 * float(np.median(passing)) if passing.size >= 3 else c
            if c_new <= 0:
                c_new = float(np.finfo(float).eps) * (1.0 + float(np.max(np.abs(Q))))
            settled = abs(c_new - c) <= 0.05 * c
            c = c_new
            if settled:
                break
        if kernel != "tls":
            res, w, its = _irls(P, Q, w_user, kernel, c, scale, method, res)
            total += its
    inliers = res.residuals <= c
    return res, inliers, c, total
