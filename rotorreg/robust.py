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
fewer than half of the pairs are outliers; :func:`breakdown_reason` says when the result contradicts it.
With a given threshold, a consensus search over minimal 3-pair hypotheses (:func:`consensus`) seeds the
IRLS, so that far more than half of the pairs may be outliers (90% and more). Everything is deterministic.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

from .errors import InputError

__all__ = ["Kernel", "KERNELS", "breakdown_reason", "consensus", "robust_fit", "tightest_fit", "unexplained_fraction"]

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


def _irls(fit, w_user, kernel, c, res, warm=False):
    """IRLS (and GNC for TLS) from the fit ``res``; returns ``(result, weights, iterations)``. ``warm``: ``res``
    is already near the answer (a consensus fit), so GNC starts at the TLS end (large ``μ``) to stay there."""
    import numpy as np

    spec = KERNELS[kernel]
    r = res.residuals
    mu = None
    if spec.gnc:
        rho = min(float(np.max(r)) / c, 1e150)      # the largest residual in units of the threshold
        mu = max(1.0 / max(2.0 * rho * rho - 1.0, 1e-300), 1e-6) if rho > 1.0 else 1e12
        if warm:
            mu = 1e6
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


def consensus(P, Q, w_user, c, solve, *, confidence=0.9999, batch=512, max_hypotheses=100_000, seed=0):
    """The largest consensus set of minimal 3-pair hypotheses (RANSAC, Fischler & Bolles 1981), solved
    ``batch`` at a time by the batched estimator.

    ``solve(Ps, Qs)`` maps ``(K, 3, 3)`` source and target triples to ``(R (K, 3, 3), t (K, 3), ok (K,))``
    (``ok``: the triple determines a rotation). Each batch is scored by its inlier count (``|q − Rp − t| ≤ c``)
    on a fixed random subset of 256 pairs, and its best 8 on all pairs; sampling stops once
    ``log(1 − confidence) / log(1 − f³)`` hypotheses were drawn for the best inlier fraction ``f`` so far
    (or at ``max_hypotheses``). Deterministic (``seed``). Returns ``(inliers (N,) bool, hypotheses drawn)``.
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    usable = np.arange(len(P)) if w_user is None else np.flatnonzero(w_user > 0)
    nu = len(usable)
    sub = usable[rng.permutation(nu)[:256]]
    Ps, Qs = P[sub], Q[sub]
    c2 = c * c
    best, best_count = np.zeros(len(P), dtype=bool), 0
    drawn, needed = 0, max_hypotheses
    while drawn < needed:
        idx = rng.integers(0, nu, size=(batch, 3))
        idx = usable[idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])]]
        drawn += batch
        if not len(idx):
            continue
        R, t, ok = solve(P[idx], Q[idx])
        d = Qs[None] - Ps @ np.swapaxes(R, -1, -2) - t[:, None, :]
        score = np.where(ok, (np.einsum("kni,kni->kn", d, d) <= c2).sum(axis=1), -1)
        for j in np.argsort(score)[-8:]:
            if score[j] < 0:
                continue
            e = Q - P @ R[j].T - t[j]
            mask = np.einsum("ni,ni->n", e, e) <= c2
            if w_user is not None:
                mask &= w_user > 0
            count = int(mask.sum())
            if count > best_count:
                best, best_count = mask, count
        f = best_count / nu
        if f >= 1.0:
            break
        if f > 0:
            needed = min(max_hypotheses, int(math.ceil(math.log(1.0 - confidence) / math.log1p(-f ** 3))))
    return best, drawn


def tightest_fit(P, Q, w_user, solve, fitted, *, fraction=0.05, hypotheses=4096, seed=1):
    """Least k-th order residual (Rousseeuw's LMedS with the ``fraction`` quantile instead of the median)
    over ``hypotheses`` minimal 3-pair hypotheses, on a fixed subset of 256 pairs, next to the same
    quantile of the ``fitted`` residuals ``(N,)`` on that subset. A model that fits ``fraction`` of the pairs
    several times tighter than the result means the result is not the inliers' model (breakdown).
    Returns ``(best k-th residual, fitted k-th residual)``."""
    import numpy as np

    rng = np.random.default_rng(seed)
    usable = np.arange(len(P)) if w_user is None else np.flatnonzero(w_user > 0)
    sub = usable[rng.permutation(len(usable))[:256]]
    k = max(8, int(fraction * len(sub)))
    if len(sub) <= k:
        return math.inf, 0.0
    idx = usable[rng.integers(0, len(usable), size=(hypotheses, 3))]
    R, t, ok = solve(P[idx], Q[idx])
    d = Q[sub][None] - P[sub] @ np.swapaxes(R, -1, -2) - t[:, None, :]
    r2 = np.partition(np.einsum("kni,kni->kn", d, d), k, axis=1)[:, k]
    best = float(np.sqrt(np.min(np.where(ok, r2, np.inf))))
    floor = 1e-13 * float(np.abs(Q[sub]).max())      # residuals below this are rounding, noise-free data alike
    return max(best, floor), float(np.partition(fitted[sub], k)[k])


#: Fewer inliers than this is a consensus too small to trust (it could be chance).
MIN_CONSENSUS = 8
#: Without a threshold: an inlier fraction below this breaks the median-based estimate's assumption.
MIN_AUTO_FRACTION = 0.5
#: A fit that leaves more than this fraction of its inliers' spread unexplained is no better than chance: for pairs
#: unrelated to each other the best rotation leaves nearly all of it (0.6–0.97 measured at 30–1,500 pairs), a real
#: alignment about 3σ²/extent² (≤ 1e-3 in tests/test_robust.py's cases); between them, noise half the scan's size.
MAX_UNEXPLAINED = 0.25


def unexplained_fraction(r, w, P, Q, scale):
    """``Σ w r² / Σ w (|q − q̄|² + s²|p − p̄|²)`` of a fit with residuals ``r`` and weights ``w`` (``None``: all 1),
    centroids weighted by ``w``: 0 for a perfect alignment, about 1 for pairs the transform does not relate."""
    import numpy as np

    w = np.ones(len(r)) if w is None else w
    total = float(w.sum())
    top = max(float(np.abs(P).max()), float(np.abs(Q).max()), float(np.max(r)))
    if not (total > 0 and top > 0):
        return 0.0
    e = -math.frexp(top)[1]                 # in units of the data's largest coordinate: no square overflows
    P, Q, r = np.ldexp(P, e), np.ldexp(Q, e), np.ldexp(r, e)
    pc = P - (w @ P) / total
    qc = Q - (w @ Q) / total
    spread = float(w @ np.einsum("ij,ij->i", qc, qc)) + scale * scale * float(w @ np.einsum("ij,ij->i", pc, pc))
    return float(w @ (r * r)) / spread if spread > 0 else 0.0


def breakdown_reason(r, c, threshold_given, n_used, tightest=None, rounding=0.0, unexplained=0.0) -> str | None:
    """Why the robust result cannot be trusted, or None: the consensus set is small, or the fit leaves more than
    :data:`MAX_UNEXPLAINED` of its inliers' spread unexplained (``unexplained``, :func:`unexplained_fraction`:
    the "inliers" are not related by the transform, as when nearly all pairs are outliers), or (automatic
    threshold) fewer than half the pairs are inliers, or the residuals do not separate into inliers and
    outliers, or (``tightest``, from :func:`tightest_fit`) a model fits 5% of the pairs over 3× tighter.
    A threshold at or below ``rounding`` (noise-free inliers) skips the distribution checks.
    For Gaussian inlier noise the threshold ``c = 3·1.4826·median`` is about 6.8σ and only ~1% of
    the inliers lie in ``(c/2, c]``; a broken fit's residuals fill that band (see the README, robust mode)."""

    inl = r <= c
    k = int(inl.sum())
    if k < MIN_CONSENSUS:
        return f"only {k} pairs agree within the threshold {c:.6g} (fewer than {MIN_CONSENSUS})"
    if unexplained > MAX_UNEXPLAINED:
        return (f"the fit leaves {100 * unexplained:.0f}% of the inliers' spread unexplained (threshold {c:.6g}, "
                f"{k} of {n_used} pairs inliers): they are not related by one rigid transform, so most pairs are "
                f"likely outliers; give {'a smaller ' if threshold_given else ''}--inlier-threshold")
    if threshold_given:
        return None
    if k < MIN_AUTO_FRACTION * n_used:
        return (f"only {k} of {n_used} pairs ({100 * k / n_used:.1f}%) are inliers, but the estimated threshold "
                "assumes fewer than half are outliers; give --inlier-threshold")
    if tightest is not None and tightest[1] > 3.0 * tightest[0]:
        return (f"a model that fits 5% of the pairs {tightest[1] / max(tightest[0], 1e-300):.3g}x tighter than the "
                f"result exists (estimated threshold {c:.6g}): more than half of the pairs are likely outliers; "
                "give --inlier-threshold")
    if c <= rounding:
        return None
    band = int(((r > 0.5 * c) & inl).sum())
    expected = 0.0085 * k
    if band > max(0.05 * k, expected + 4.0 * math.sqrt(expected) + 2.0):
        return (f"the residuals do not separate into inliers and outliers ({band} of the {k} inliers lie "
                f"between half the estimated threshold {c:.6g} and it; about {expected:.0f} expected); "
                "give --inlier-threshold")
    return None


def robust_fit(fit, w_user=None, *, kernel="tls", inlier_threshold=None, shape=None, minimal=None, points=None):
    """Robust registration by IRLS around a weighted least-squares solver (see the module docstring).

    ``fit(weights)`` returns the :class:`~rotorreg.Registration` of the weighted problem on arrays the
    caller has validated (``weights`` ``None`` or ``(N,)``), degenerate or not; ``shape`` is the data's
    shape, checked to be one problem ``(N, 3)``. With ``inlier_threshold``, ``minimal`` (the batched
    solver of :func:`consensus`) and ``points`` ``(P, Q)``, a consensus search seeds the IRLS. Returns
    ``(result, inliers (N,) bool, threshold, iterations, info)``; ``result`` is the fit with the last
    weights, ``info`` has ``hypotheses`` (0 without consensus) and ``breakdown`` (a reason or None).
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
    hypotheses = 0
    n_used = int(res.n if w_user is None else (w_user > 0).sum())
    if inlier_threshold is not None:
        c = float(inlier_threshold)
        warm = False
        if minimal is not None and points is not None and n_used >= 6:
            mask, hypotheses = consensus(points[0], points[1], w_user, c, minimal)
            if mask.sum() >= 3:
                res = fit(mask.astype(float) if w_user is None else mask * w_user)
                warm = True
        res, w, total = _irls(fit, w_user, kernel, c, res, warm=warm)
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
    r = res.residuals
    inliers = r <= c
    if w_user is not None:
        inliers &= w_user > 0
    tightest = None
    if inlier_threshold is None and minimal is not None and points is not None and n_used >= 6:
        tightest = tightest_fit(points[0], points[1], w_user, minimal, r)
    rounding = 1e-12 * float(np.abs(res._target).max())
    unexplained = 0.0
    if points is not None:
        unexplained = unexplained_fraction(r, w, points[0], points[1], float(res.scale))
    reason = breakdown_reason(r[w_user > 0] if w_user is not None else r, c, inlier_threshold is not None, n_used,
                              tightest, rounding, unexplained)
    return res, inliers, c, total, {"hypotheses": int(hypotheses), "breakdown": reason}
