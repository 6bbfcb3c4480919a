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

from typing import Callable, NamedTuple

from .errors import InputError

__all__ = ["Kernel", "KERNELS", "robust_fit"]

_MAX_ITERATIONS = 200
_GNC_FACTOR = 1.4


def _huber(r, c, mu):
    import numpy as np

    with np.errstate(divide="ignore", over="ignore"):    # only where r <= c, which the where discards
        return np.where(r <= c, 1.0, c / np.maximum(r, 1e-300))


def _cauchy(r, c, mu):
    import numpy as np

    with np.errstate(over="ignore"):     # (r/c)² = inf: weight 0
        return 1.0 / (1.0 + (r / c) ** 2)


def _tls(r, c, mu):
    """GNC-TLS weights (Yang et al. 2020, eq. 14) at the surrogate parameter ``mu``."""
    import numpy as np

    # in units of the threshold, so that no square over- or underflows whatever the data's scale
    x = r / c
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):   # huge for r ≈ 0: clipped to 1 below
        x2 = x * x
        mid = np.sqrt(mu * (mu + 1.0)) / np.maximum(x, 1e-300) - mu
    return np.where(x2 <= mu / (mu + 1.0), 1.0, np.where(x2 >= (mu + 1.0) / mu, 0.0, np.clip(mid, 0.0, 1.0)))


class Kernel(NamedTuple):
    """An entry of :data:`KERNELS`: a one-line ``summary``, the IRLS weight function
    ``weights(residuals, threshold, mu)`` and whether it is run by graduated non-convexity (``gnc``)."""

    summary: str
    weights: Callable
    gnc: bool = False


#: The robust kernels behind ``robust=`` (``rotorreg align --robust`` reads this table).
KERNELS: dict[str, Kernel] = {
    "huber": Kernel("w = min(1, c/r), convex, bounded influence", _huber),
    "cauchy": Kernel("w = 1/(1 + (r/c)^2), redescending", _cauchy),
    "tls": Kernel("truncated least squares by graduated non-convexity", _tls, gnc=True),
}


def _irls(fit, w_user, kernel, c, res):
    """IRLS (and GNC for TLS) from the fit ``res``; returns ``(result, weights, iterations)``."""
    import numpy as np

    spec = KERNELS[kernel]
    r = res.residuals
    mu = None
    if spec.gnc:
        rho = min(float(np.max(r)) / c, 1e150)      # the largest residual in units of the threshold
        mu = max(1.0 / max(2.0 * rho * rho - 1.0, 1e-300), 1e-6) if rho > 1.0 else 1e12
    w = None
    iterations = 0
    for _ in range(_MAX_ITERATIONS):
        iterations += 1
        w_new = spec.weights(r, c, mu)
        if w_user is not None:
            w_new = w_new * w_user
        if not (w_new > 0).sum() >= 3:
            break                                  # too few points left to determine a rotation
        converged = w is not None and np.max(np.abs(w_new - w)) < 1e-9
        w = w_new
        if converged and (not spec.gnc or mu >= 1e6 or np.all((w == 0) | (w == 1))):
            break
        res = fit(w)
        r = res.residuals
        if spec.gnc:
            mu *= _GNC_FACTOR
    return res, w, iterations


def robust_fit(fit, w_user=None, *, kernel="tls", inlier_threshold=None, shape=None):
    """Robust registration by IRLS around a weighted least-squares solver (see the module docstring).

    ``fit(weights)`` returns the :class:`~rotorreg.Registration` of the weighted problem on arrays the
    caller has validated (``weights`` ``None`` or ``(N,)``), degenerate or not; ``shape`` is the data's
    shape, checked to be one problem ``(N, 3)``. Returns ``(result, inliers (N,) bool, threshold,
    iterations)``; ``result`` is the fit with the last weights.
    """
    import numpy as np

    if kernel not in KERNELS:
        raise InputError(f"expected `robust` to be one of {', '.join(KERNELS)}, got {kernel!r}")
    number = isinstance(inlier_threshold, (int, float, np.integer, np.floating)) and \
        not isinstance(inlier_threshold, bool)
    if inlier_threshold is not None and not (number and np.isfinite(inlier_threshold) and inlier_threshold > 0):
        raise InputError(f"expected `inlier_threshold` to be a positive number, got {inlier_threshold!r}")
    if shape is not None and len(shape) != 2:
        raise InputError(f"robust registration takes one problem of shape (N, 3), got {tuple(shape)}")
    res = fit(w_user)
    total = 0
    if inlier_threshold is not None:
        c = float(inlier_threshold)
        res, w, total = _irls(fit, w_user, kernel, c, res)
    else:
        r = res.residuals
        c = float(np.median(r)) or float(np.max(r)) or 1.0
        for _ in range(10):
            res, w, its = _irls(fit, w_user, "tls", c, res)
            total += its
            r = res.residuals
            passing = r[r <= c]
            c_new = 3.0 * 1.4826 * float(np.median(passing)) if passing.size >= 3 else c
            # residuals of exact data are rounding noise (a few ε·|target|): a threshold below that noise
            # would split the inliers by the last bits of the arithmetic
            c_new = max(c_new, 64.0 * float(np.finfo(float).eps) * (1.0 + float(np.max(np.abs(res._target)))))
            settled = abs(c_new - c) <= 0.05 * c
            c = c_new
            if settled:
                break
        if kernel != "tls":
            res, w, its = _irls(fit, w_user, kernel, c, res)
            total += its
    inliers = res.residuals <= c
    return res, inliers, c, total
