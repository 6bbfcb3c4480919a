"""The application functions: :func:`estimate_rotation` (weighted Wahba) and :func:`register` (rigid or
similarity alignment of corresponding points), with validation, centring, diagnostics and residuals.

Arrays are ``(N, 3)`` or batched ``(..., N, 3)``; computation is in float64.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import ArrayLike

from . import kernel as _kernel
from .errors import DegenerateError, EstimationError, InputError, NonFiniteError
from .estimators import ESTIMATORS, CovarianceEstimate
from .transform import Transform, quaternion_to_matrix, real_array, rotation_entries

__all__ = [
    "METHODS",
    "DEGENERATE_BELOW",
    "ILL_CONDITIONED_BELOW",
    "RotationEstimate",
    "Registration",
    "estimate_rotation",
    "error_statistics",
    "register",
]

#: The names of the estimators behind ``method=`` (the table is :data:`rotorreg.estimators.ESTIMATORS`).
METHODS = tuple(ESTIMATORS)
#: ``g_H`` below this: the rotation is not determined by the data (docs/method.md).
DEGENERATE_BELOW = 1e-10
#: ``g_H`` below this: determined, but ill-conditioned (error floor ≈ 2ε/g_H).
ILL_CONDITIONED_BELOW = 1e-4
#: The fields of a registration's assessment tuple, in the order of rotorreg/_kernel/trust.c's.
_TRUST_FIELDS = ("lambda_q", "gap", "certified", "sigma2", "covariance", "rss_from_moments")

_SMALL_N = 20_000       # up to here one (N, 7) Gram product is fastest
_CHUNK = 16384          # rows per chunk in the large-N pass (two 384 KiB buffers)
_HUGE = 2.0**900        # sums of squares outside [_TINY, _HUGE] are recomputed on rescaled data
_TINY = 2.0**-900
_SAFE_LOW, _SAFE_HIGH = 2.0**-400, 2.0**400  # distances whose squares (and their sums) need no rescaling


# --- validation ----------------------------------------------------------------------------------

def _coordinates(value):
    """The ``(N, 3)`` coordinates of an Open3D ``PointCloud``/``TriangleMesh`` or a trimesh ``Trimesh``/``PointCloud``
    (duck-typed: a ``vertices`` or ``points`` attribute, no import), else ``value`` itself."""
    if isinstance(value, (np.ndarray, list, tuple)):
        return value
    for attr in ("vertices", "points"):
        coords = getattr(value, attr, None)
        if coords is not None and not callable(coords):
            return np.asarray(coords)
    return value


def _as_points(name, value) -> np.ndarray:
    a = real_array(name, _coordinates(value), "an array of shape (..., N, 3)")
    if a.ndim < 2 or a.shape[-1] != 3:
        raise InputError(f"expected `{name}` to have shape (N, 3) or (..., N, 3), got {a.shape}")
    return a


def _first_index(mask: np.ndarray):
    idx = tuple(int(i) for i in np.argwhere(mask)[0])
    return idx[0] if len(idx) == 1 else idx


def _nonfinite_error(name: str, a: np.ndarray) -> NonFiniteError:
    bad = ~np.isfinite(a).all(axis=-1)
    first = _first_index(bad)
    row = a[first]
    return NonFiniteError(f"`{name}` has {int(bad.sum())} point(s) with NaN or Inf coordinates; "
                      f"the first is index {first}: {np.asarray(row).tolist()}")


def _validate(source, target, weights):
    P = _as_points("source", source)
    Q = _as_points("target", target)
    if P.shape != Q.shape:
        raise InputError(f"expected `target` to have the shape of `source` {P.shape}, got {Q.shape}")
    n = P.shape[-2]
    if n == 0:
        raise InputError(f"expected at least one point pair, got N = 0 (shape {P.shape})")
    if weights is None:
        return P, Q, None
    w = real_array("weights", weights, "an array")
    if w.shape != (n,) and w.shape != P.shape[:-1]:
        expected = f"({n},)" if P.ndim == 2 else f"({n},) or {P.shape[:-1]}"
        raise InputError(f"expected `weights` to have shape {expected} (one per point pair), got {w.shape}")
    if not np.isfinite(w).all():
        i = _first_index(~np.isfinite(w))
        raise InputError(f"`weights` must be finite: weights[{i}] = {w[i]}")
    if (w < 0).any():
        i = _first_index(w < 0)
        raise InputError(f"`weights` must be non-negative: weights[{i}] = {w[i]}")
    top = w.max(axis=-1, keepdims=True)
    if not (top > 0).all():
        where = "" if w.ndim == 1 else f" for batch member {_first_index(~(top[..., 0] > 0))}"
        raise InputError(f"`weights` must not be all zero{where}")
    # Scale the weights by an exact power of two so that the largest is in [1/2, 1): uniformly scaled
    # weights (4.9e-324 or 1e308 alike) give the same result and no sum over- or underflows.
    w = np.ldexp(w, -np.frexp(top)[1])
    if P.ndim > 2 and w.ndim == 1:
        w = np.broadcast_to(w, P.shape[:-1])
    return P, Q, w


def _check_finite_inputs(P, Q):
    """Raise the first NaN/Inf as an :class:`InputError`; return if everything is finite."""
    for name, a in (("source", P), ("target", Q)):
        if not np.isfinite(a).all():
            raise _nonfinite_error(name, a)


# --- moments: centroids, cross-covariance, sums of squares -----------------------------------------

class _Moments:
    """What the estimators need of the data: ``B = Σ w p̃ q̃ᵀ`` (9 entries), sums of squares ``Σ w|p̃|²``,
    ``Σ w|q̃|²``, the centroids (``p̃ = p − p̄`` when centred) and the total weight. Values are in the
    units of the data divided by ``2**exp_p`` (source) and ``2**exp_q`` (target)."""

    __slots__ = ("b", "spp", "sqq", "cp", "cq", "total", "exp_p", "exp_q", "est", "rescale")

    def __init__(self):
        self.est = None     # the compiled kernel's rotor estimate, computed with the moments
        self.rescale = None     # the compiled kernel's verdict of _needs_rescale


def _small_gram(P, Q, w, centre):
    """Moments of a small problem from one 6×6 Gram product of the centred ``[P Q]``.

    The data are copied once into a ``(6, N)`` array: in that layout numpy's reductions and
    broadcasting run over long contiguous rows, several times faster than over ``(N, 6)``.
    Centroids come from numpy's pairwise row sums (weighted: a dot product), refined by the residual mean
    of the centred rows (the corrected two-pass algorithm), on every path alike.
    """
    n = P.shape[0]
    X = np.empty((6, n))
    X[:3] = P.T
    X[3:] = Q.T
    cs = None
    if w is None:
        total = float(n)
        if centre:
            c = X.sum(axis=1) / total
            X -= c[:, None]
            r = X.sum(axis=1) / total
            X -= r[:, None]
            cs = (c + r).tolist()
        G = (X @ X.T).tolist()
    else:
        total = float(w.sum())
        if centre:
            c = (X @ w) / total
            X -= c[:, None]
            r = (X @ w) / total
            X -= r[:, None]
            cs = (c + r).tolist()
        G = (X @ (X * w).T).tolist()
    g0, g1, g2, g3, g4, g5 = G
    b = (g0[3], g0[4], g0[5], g1[3], g1[4], g1[5], g2[3], g2[4], g2[5])
    return b, g0[0] + g1[1] + g2[2], g3[3] + g4[4] + g5[5], total, cs


def _moments_single(P, Q, w, centre):
    n = P.shape[0]
    m = _Moments()
    m.exp_p = m.exp_q = 0
    if n <= _SMALL_N:
        m.b, m.spp, m.sqq, m.total, sums = _small_gram(P, Q, w, centre)
        if sums is not None:
            m.cp, m.cq = np.array(sums[:3]), np.array(sums[3:])
        return m
    # Large N: a pass over cache-sized chunks of the flat (3N,) arrays, shifted by a provisional centre
    # (the plain mean: a strided sample's can miss a far subset and cost digits) into reused buffers, with
    # strided BLAS dot products; the residual mean corrects the centre. Fresh (N, 3) temporaries (page
    # faults), (N, 3) broadcasting and small-by-long gemm are several times slower.
    m.total = float(n) if w is None else float(w.sum())
    if not centre:
        c0 = d0 = np.zeros(3)
    elif w is None:
        c0, d0 = P.mean(axis=0), Q.mean(axis=0)
    else:
        c0, d0 = (w @ P) / m.total, (w @ Q) / m.total
    Pf, Qf = P.reshape(-1), Q.reshape(-1)
    size = min(n, _CHUNK)
    tp, tq = np.tile(c0, size), np.tile(d0, size)
    x_buf, y_buf = np.empty(3 * size), np.empty(3 * size)
    acc = np.zeros(9)
    spp = sqq = 0.0
    sum_p, sum_q = np.zeros(3), np.zeros(3)
    for s in range(0, n, size):
        e = min(n, s + size)
        k = 3 * (e - s)
        x, y = x_buf[:k], y_buf[:k]
        np.subtract(Pf[3 * s:3 * e], tp[:k], out=x)
        np.subtract(Qf[3 * s:3 * e], tq[:k], out=y)
        if w is None:
            wy = y
            sp_, sqq_ = np.dot(x, x), np.dot(y, y)
            sum_p += [x[i::3].sum() for i in range(3)]
            sum_q += [y[i::3].sum() for i in range(3)]
        else:
            wc = w[s:e]
            wy = y * np.repeat(wc, 3)
            sp_, sqq_ = np.dot(x * np.repeat(wc, 3), x), np.dot(wy, y)
            sum_p += wc @ x.reshape(-1, 3)
            sum_q += wc @ y.reshape(-1, 3)
        spp += sp_
        sqq += sqq_
        acc += [np.dot(x[i::3], wy[j::3]) for i in range(3) for j in range(3)]   # B[i, j] = Σ w p_i q_j
    if centre:
        rp, rq = sum_p / m.total, sum_q / m.total       # exact centroid = provisional centre + residual mean
        acc -= m.total * np.outer(rp, rq).ravel()
        spp -= m.total * float(rp @ rp)
        sqq -= m.total * float(rq @ rq)
        m.cp, m.cq = c0 + rp, d0 + rq
    m.b = tuple(acc.tolist())
    m.spp, m.sqq = float(spp), float(sqq)
    return m


def _moments_batch(P, Q, w, centre):
    m = _Moments()
    m.exp_p = m.exp_q = 0
    def mean(A):
        if w is None:
            return A.mean(axis=-2)
        return np.einsum("...n,...nk->...k", w, A) / m.total[..., None]

    m.total = np.full(P.shape[:-2], float(P.shape[-2])) if w is None else w.sum(axis=-1)
    if centre:      # the mean, refined by the residual mean of the centred points (corrected two-pass)
        c, d = mean(P), mean(Q)
        P = P - c[..., None, :]
        Q = Q - d[..., None, :]
        r, u = mean(P), mean(Q)
        P -= r[..., None, :]
        Q -= u[..., None, :]
        m.cp, m.cq = c + r, d + u
    if w is None:
        Qw = Q
        ww = 1.0
    else:
        Qw = Q * w[..., None]
        ww = w
    B = np.swapaxes(P, -1, -2) @ Qw
    if w is None:
        m.spp = np.einsum("...nk,...nk->...", P, P)
        m.sqq = np.einsum("...nk,...nk->...", Q, Q)
    else:
        m.spp = np.einsum("...n,...nk,...nk->...", ww, P, P)
        m.sqq = np.einsum("...n,...nk,...nk->...", ww, Q, Q)
    m.b = tuple(np.ascontiguousarray(np.moveaxis(B.reshape(B.shape[:-2] + (9,)), -1, 0)))
    return m


def _moments_compiled(kernel, P, Q, w, centre, estimate):
    """Moments (and with ``estimate`` the rotor estimate) of every problem from the compiled kernel's one
    blocked pass (rotorreg/_kernel/kernel.c): the first block of 256 points centred at its mean, the others at
    the running mean, each corrected by its residual mean and merged by Welford updates, so every path
    centres as accurately as a two-pass sum."""
    rows, m_rescale, ok = kernel.solve(P, Q, w, centre, estimate)
    m = _Moments()
    m.exp_p = m.exp_q = 0
    m.rescale = m_rescale
    if P.ndim == 2:
        r = rows.tolist()
        m.b, m.spp, m.sqq, m.total = tuple(r[:9]), r[9], r[10], r[17]
        m.cp, m.cq = rows[11:14], rows[14:17]
        if estimate:
            m.est = CovarianceEstimate(tuple(r[18:22]), r[22], r[23], int(r[24]), rows[26:35].reshape(3, 3))
    else:
        m.b = tuple(np.moveaxis(rows[..., :9], -1, 0))
        m.spp, m.sqq, m.total = rows[..., 9], rows[..., 10], rows[..., 17]
        m.cp, m.cq = rows[..., 11:14], rows[..., 14:17]
        if estimate:    # the quaternions as one (..., 4) array: no per-component stacking
            m.est = CovarianceEstimate(rows[..., 18:22], rows[..., 22], rows[..., 23], rows[..., 24].astype(np.int64),
                                       rows[..., 26:35].reshape(rows.shape[:-1] + (3, 3)))
    if estimate and not ok and not m_rescale:
        raise EstimationError("the rotor estimator found no positive-definite shift (non-finite data?)")
    return m


def _needs_rescale(m) -> bool:
    """True where the sums of squares or ``B`` over- or underflowed (or NaN/Inf came in)."""
    if m.rescale is not None:       # the compiled kernel checked already
        return m.rescale
    if isinstance(m.spp, float):
        total = m.spp + m.sqq + sum(m.b)
        if not math.isfinite(total):
            return True
        # a zero sum of squares is either all-coincident points or an underflow: the rescale tells
        return any(v < _TINY or v > _HUGE for v in (m.spp, m.sqq))
    checks = np.stack([m.spp, m.sqq, *m.b])
    if not np.isfinite(checks).all():
        return True
    squares = checks[:2]
    return bool(((squares < _TINY) | (squares > _HUGE)).any())


def _moments(P, Q, w, centre, method=None):
    """Moments with validity checks; data too large or small for squares is rescaled by powers of 2.
    With the compiled kernel and ``method="rotor"`` the estimate comes with them (``m.est``)."""
    single = P.ndim == 2
    kernel = _kernel.compiled()
    if kernel is not None:
        def compute(P, Q, w, centre):
            return _moments_compiled(kernel, P, Q, w, centre, method == "rotor")
    else:
        compute = _moments_single if single else _moments_batch
    with np.errstate(over="ignore", invalid="ignore"):   # NaN/Inf and overflow are detected below
        m = compute(P, Q, w, centre)
    if not _needs_rescale(m):
        return m
    _check_finite_inputs(P, Q)   # NaN/Inf are an error; otherwise the sums over- or underflowed
    exps = []
    scaled = []
    for A in (P, Q):        # per batch member: members of very different scales may share a batch
        top = np.abs(A).max(axis=(-2, -1))
        e = np.where(top > 0, np.frexp(np.where(top > 0, top, 1.0))[1], 0)
        exps.append(int(e) if single else e)
        scaled.append(np.ldexp(A, -np.asarray(e)[..., None, None]))
    m = compute(scaled[0], scaled[1], w, centre)
    m.exp_p, m.exp_q = exps
    if centre:
        m.cp = np.ldexp(m.cp, np.asarray(m.exp_p)[..., None])
        m.cq = np.ldexp(m.cq, np.asarray(m.exp_q)[..., None])
    return m


# --- estimation ----------------------------------------------------------------------------------

def _run_method(method, m):
    """The estimator of ``method`` (from :data:`~rotorreg.estimators.ESTIMATORS`) on the moments ``m``."""
    if m.est is not None:           # the compiled kernel estimated with the moments
        return m.est
    return ESTIMATORS[method].solve(m.b, m.spp, m.sqq, isinstance(m.spp, float))


def _check_flag(name, value):
    if not isinstance(value, (bool, np.bool_)):
        raise InputError(f"expected `{name}` to be True or False, got {value!r}")


def _check_method(method):
    if method not in ESTIMATORS:
        raise InputError(f"expected `method` to be one of {', '.join(ESTIMATORS)}, got {method!r}")


def _degenerate_reason(P, w, index, centred) -> str:
    """Why the rotation is not determined, in the user's terms (pairs with zero weight do not count)."""
    p = P if index is None else P[index]
    if w is not None:
        p = p[np.asarray(w if index is None else w[index]) > 0]
    n = p.shape[0]
    weighted = " with non-zero weight" if w is not None else ""
    if centred:
        if n <= 2:
            return (f"only {n} point pair{'s' if n != 1 else ''}{weighted} "
                    "(a rotation needs 3 non-collinear points)")
        p = p - p.mean(axis=0)
    sv = np.linalg.svd(p, compute_uv=False) if n else np.zeros(1)
    if sv[0] == 0:
        return "all source points coincide" if centred else "every source vector is zero"
    if len(sv) < 2 or sv[1] <= 1e-7 * sv[0]:
        return "the source points are collinear" if centred else \
            "the source vectors are parallel (a rotation needs two non-parallel vectors)"
    return "several rotations fit equally well (a symmetric point set, e.g. target = −source)"


def _check_degeneracy(gap, allow, P, w, single, centred):
    if allow or (gap >= DEGENERATE_BELOW if single else not (np.asarray(gap) < DEGENERATE_BELOW).any()):
        return
    bad = np.asarray(gap) < DEGENERATE_BELOW
    if single:
        reason = (f"the rotation is not determined by the data: {_degenerate_reason(P, w, None, centred)} "
                  f"(degeneracy g_H = {float(gap):.3g} < {DEGENERATE_BELOW:g})")
        err = DegenerateError(f"{reason}; pass allow_degenerate=True to get one optimal rotation",
                              degeneracy=float(gap))
    else:
        index = _first_index(bad)
        idx = (index,) if isinstance(index, int) else index
        reason = (f"the rotation is not determined by the data for {int(bad.sum())} of {bad.size} batch members; "
                  f"the first is member {index}: {_degenerate_reason(P, w, idx, centred)} "
                  f"(g_H = {float(np.asarray(gap)[idx]):.3g} < {DEGENERATE_BELOW:g})")
        err = DegenerateError(f"{reason}; pass allow_degenerate=True to get one optimal rotation",
                              degeneracy=np.asarray(gap), index=index)
    err.reason = reason
    raise err


def _rotation_matrix(q, single, R=None):
    if R is not None:
        return R
    if single:
        return np.array(rotation_entries(*q)).reshape(3, 3)
    return quaternion_to_matrix(np.stack(q, axis=-1))


def _quaternion_array(q, single):
    if isinstance(q, np.ndarray):       # the compiled kernel's (..., 4) array already
        return q
    return np.array(q) if single else np.stack(q, axis=-1)


def _median(r: np.ndarray) -> float:
    """Median of a 1-D array, partitioning a copy of it only once (np.median sorts more than needed)."""
    n = r.size
    k = n // 2
    part = np.partition(r, [k - 1, k] if n % 2 == 0 else k)
    return float(part[k]) if n % 2 else float(0.5 * (part[k - 1] + part[k]))


def _plain_rms(r: np.ndarray) -> float:
    """Unweighted root mean square of the 1-D distances ``r``, scaled against overflow."""
    top = float(r.max()) if r.size else 0.0
    if _SAFE_LOW < top < _SAFE_HIGH:                # squares neither overflow nor lose digits: no scaled copy
        return math.sqrt(float(np.einsum("i,i->", r, r)) / r.size)   # not BLAS: its threads spin
    e = math.frexp(top)[1] if top > 0 else 0
    rs = np.ldexp(r, -e)
    return float(np.ldexp(math.sqrt(float(np.einsum("i,i->", rs, rs)) / r.size), e))


def _plain_f64(a: np.ndarray) -> bool:
    return a.dtype == np.float64 and a.flags.c_contiguous and a.dtype.isnative


def _squared_distances(P, Q, A, t) -> np.ndarray:
    """``|Q_j + P_j·A − t|²`` for ``(..., N, 3)`` rows (``A = −s·Rᵀ`` gives the residuals of ``T``).

    Large single problems go through cache-sized chunks: no (N, 3) temporaries, whose page faults
    cost more than the arithmetic; einsum is several times faster than a norm over a length-3 axis.
    """
    if P.ndim != 2 or len(P) <= _CHUNK:
        d = P @ A
        d += Q
        d -= t[..., None, :]
        return np.einsum("...i,...i->...", d, d)
    out = np.empty(len(P))
    buf = np.empty((_CHUNK, 3))
    for s in range(0, len(P), _CHUNK):
        e = min(len(P), s + _CHUNK)
        d = buf[: e - s]
        np.matmul(P[s:e], A, out=d)
        d += Q[s:e]
        d -= t
        np.einsum("ij,ij->i", d, d, out=out[s:e])
    return out


def _at_least(g, threshold):
    return np.asarray(g) >= threshold if np.ndim(g) else bool(g >= threshold)


class RotationEstimate:
    """Result of :func:`estimate_rotation`.

    Attributes
    ----------
    quaternion : (..., 4) ndarray
        Hamilton ``(w, x, y, z)``, unit, ``w >= 0``.
    matrix : (..., 3, 3) ndarray
        The proper rotation ``R`` with ``target ≈ source @ R.T``.
    degeneracy : float or (...) ndarray
        g_H = (μ1 − μ2)/μ1 ∈ [0, 4/3] of Horn's matrix: scale-invariant; 0 means not determined.
    iterations : int or (...) ndarray
        Newton steps (0 for ``svd`` and ``horn``, which have none of their own).
    method : str
    """

    __slots__ = ("quaternion", "_matrix", "degeneracy", "iterations", "method")

    def __init__(self, quaternion, matrix, degeneracy, iterations, method):
        self.quaternion = quaternion
        self._matrix = matrix
        self.degeneracy = degeneracy
        self.iterations = iterations
        self.method = method

    @property
    def matrix(self) -> np.ndarray:
        if self._matrix is None:
            self._matrix = quaternion_to_matrix(self.quaternion)
        return self._matrix

    @property
    def determined(self):
        """True where ``g_H >= 1e-10``: the rotation is unique."""
        return _at_least(self.degeneracy, DEGENERATE_BELOW)

    @property
    def well_determined(self):
        """True where ``g_H >= 1e-4``: unique and well conditioned."""
        return _at_least(self.degeneracy, ILL_CONDITIONED_BELOW)

    def __repr__(self) -> str:
        return f"RotationEstimate(method={self.method!r}, quaternion={self.quaternion}, degeneracy={self.degeneracy})"


def estimate_rotation(source: ArrayLike, target: ArrayLike, weights: ArrayLike | None = None, *, method: str = "rotor",
                      allow_degenerate: bool = False) -> RotationEstimate:
    """The proper rotation minimising ``Σ w |target − R·source|²`` (weighted Wahba problem, no centring).

    Parameters
    ----------
    source, target : (N, 3) or (..., N, 3) array_like
        Corresponding vectors, row ``j`` of one with row ``j`` of the other; float32 is accepted and
        computed in float64. Any leading batch shape.
    weights : (N,) or (..., N) array_like, optional
        Non-negative, not all zero; need not sum to 1.
    method : {"rotor", "paper", "svd", "horn"}
        ``"rotor"`` (default): the singularity-free rotor estimator. ``"paper"``: Algorithm 1 as
        published (fails on the rotations with ``q_w − q_x + q_y − q_z = 0``). ``"svd"``: Kabsch with the
        reflection fix. ``"horn"``: Horn's eigenvector by ``numpy.linalg.eigh``.
    allow_degenerate : bool
        If the rotation is not determined by the data (``g_H < 1e-10``), return one optimal rotation
        instead of raising :class:`~rotorreg.DegenerateError`.

    Returns
    -------
    RotationEstimate
        ``.matrix`` (..., 3, 3) with ``target ≈ source @ matrix.T``, ``.quaternion`` (..., 4) as
        ``(w, x, y, z)`` with ``w >= 0``, ``.degeneracy`` (g_H), ``.iterations``.

    Raises
    ------
    InputError
        (also a ``ValueError``) for bad shapes, N = 0, NaN/Inf, negative or all-zero weights.
    DegenerateError
        When ``g_H < 1e-10`` and ``allow_degenerate`` is false; in a batch, names the first member.

    Notes
    -----
    With ``B = Σ w p qᵀ`` and ``S = Σ w(|p|² + |q|²)``, the paper's matrix is ``M = (S/2)I + N(B)``
    (eq. 7.1, Algorithm 1 lines 6–9) and the optimal rotor is its top eigenvector (eq. 3.5). On
    uncentred data with a large common offset ``B`` is nearly rank one and ``.degeneracy`` reports the
    poor conditioning; use :func:`register` to centre.

    References
    ----------
    M. C. Lopez Belon, "A Singularity-Free Rotation Estimator in Geometric Algebra", eqs. 3.5, 5.3, 7.1,
    Algorithm 1; B. K. P. Horn, "Closed-form solution of absolute orientation using unit quaternions",
    JOSA A 4(4), 1987.

    Examples
    --------
    >>> import numpy as np, rotorreg
    >>> p = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> q = p @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]).T     # 90° about z
    >>> est = rotorreg.estimate_rotation(p, q)
    >>> np.round(est.quaternion, 12).tolist()
    [0.707106781187, 0.0, 0.0, 0.707106781187]
    """
    if weights is None and method == "rotor" and (allow_degenerate is True or allow_degenerate is False):
        kernel = _kernel.compiled()
        out = None if kernel is None else kernel.estimate(source, target, allow_degenerate)
        if out is not None:     # one call of the compiled kernel; else the general path (and its errors)
            return RotationEstimate(out[0], out[1], out[2], out[3], "rotor")
    P, Q, w = _validate(source, target, weights)
    _check_method(method)
    _check_flag("allow_degenerate", allow_degenerate)
    single = P.ndim == 2
    est = _run_method(method, _moments(P, Q, w, centre=False, method=method))
    _check_degeneracy(est.gap, allow_degenerate, P, w, single, centred=False)
    iterations = int(est.iterations) if single else np.asarray(est.iterations, dtype=np.int64)
    return RotationEstimate(_quaternion_array(est.quaternion, single), est.rotation, est.gap, iterations, method)


class Registration(Transform):
    """Result of :func:`register`: the transform ``T_target_source`` plus fit quality and diagnostics.

    ``target ≈ scale · rotation · source + translation``. Besides the :class:`~rotorreg.Transform`
    attributes (``rotation``, ``translation``, ``scale``, ``quaternion``, ``matrix``, ``apply``,
    ``inverse``, ``compose``) it has ``degeneracy``, ``iterations``, ``method``, ``centroid_source``,
    ``centroid_target``, ``n`` and, computed on first access only, ``residuals`` ((..., N) distances
    ``|target − T(source)|``), ``rmse`` (weighted by the weights, if given) and ``rmse_before``
    (the same for the identity transform).

    The certificate and the uncertainty (:mod:`rotorreg.trust`, docs/uncertainty.md):

    - ``optimality_gap``: ``(μ1 − λ(q)) / (μ1 − μ4)`` of Horn's matrix, 0 when the rotation is globally optimal;
    - ``certified``: True where ``λ(q)·I − N`` is positive semidefinite up to rounding (the rotation is the
      optimum);
    - ``covariance``: (..., 6, 6) first-order covariance of ``(δθ, t)``, ``δθ`` the small-angle rotation error in
      the target frame (``R_true = exp([δθ]×) R``, radians), ``t`` the translation (data units), for isotropic
      noise estimated from the residuals; NaN without residual degrees of freedom.

    The compiled fast path computes them with the fit (plain attributes); every other path on first use.
    """

    def __init__(self, *args, **kwargs):  # pragma: no cover - built by register() only
        raise TypeError("Registration objects are made by rotorreg.register()")

    @classmethod
    def _make(cls, rotation, translation, scale, quaternion, degeneracy, iterations, method,
              centroid_source, centroid_target, source, target, weights, kernel="numpy", moments=None,
              has_scale=False, trust=None):
        # (positional too: the fast path passes all by position, which binds several times faster than by name)
        # with `trust` (the compiled fast path's) the trust attributes are plain ones of this class: no
        # descriptor of theirs on the class, so that storing and reading them stay Python's fast attribute
        # accesses; otherwise _DeferredTrust computes them on first use
        self = object.__new__(cls if trust is not None else _DeferredTrust)
        self.kernel = kernel
        self._moments, self._has_scale, self._trust = moments, has_scale, trust
        self.rotation = rotation
        self.translation = translation
        self.scale = scale
        self._quaternion = quaternion
        self.degeneracy = degeneracy
        self.iterations = iterations
        self.method = method
        self.centroid_source = centroid_source
        self.centroid_target = centroid_target
        self._source, self._target, self._weights = source, target, weights
        self._residuals = self._before = None
        self.inliers = None
        self.robust = None
        if trust is not None:       # the compiled fast path's: plain attributes, no property call on reading
            self.optimality_gap, self.certified, self.covariance = trust[1], trust[2], trust[4]
        return self

    @property
    def n(self) -> int:
        return self._source.shape[-2]

    @property
    def well_determined(self):
        """True where ``g_H >= 1e-4`` (unique and well conditioned) and a robust fit did not break down."""
        if self.robust is not None and self.robust.get("breakdown"):
            return False
        return _at_least(self.degeneracy, ILL_CONDITIONED_BELOW)

    def _distances(self, A, t) -> np.ndarray:
        """``|target − (source·(−A) + t)|`` per pair, without overflow: squares of coordinates beyond
        ~1e154 overflow, so such data are scaled by a power of two first (exact) and the result back."""
        P, Q = self._source, self._target
        ck = _kernel.compiled()
        if ck is not None and P.ndim == 2 and _plain_f64(P) and _plain_f64(Q):
            r = np.empty(len(P))                            # one compiled pass (residuals.c)
            top = ck.distances(P, Q, np.ascontiguousarray(A, dtype=np.float64),
                               np.ascontiguousarray(t, dtype=np.float64), r)
            if math.isfinite(top) and top <= _HUGE:
                return r
        else:
            with np.errstate(over="ignore", invalid="ignore"):
                d2 = _squared_distances(P, Q, A, t)
            top = float(d2.max()) if d2.size else 0.0     # NaN propagates: one reduction checks both
            if math.isfinite(top) and top <= _HUGE:
                return np.sqrt(d2, out=d2)
        top = max(float(np.abs(self._source).max()), float(np.abs(self._target).max()), float(np.abs(t).max()))
        e = math.frexp(top)[1]
        d2 = _squared_distances(np.ldexp(self._source, -e), np.ldexp(self._target, -e), A, np.ldexp(t, -e))
        return np.ldexp(np.sqrt(d2), e)

    @property
    def residuals(self) -> np.ndarray:
        if self._residuals is None:
            A = -np.asarray(self.scale)[..., None, None] * np.swapaxes(self.rotation, -1, -2)
            self._residuals = self._distances(A, np.asarray(self.translation))
        return self._residuals

    def _rms(self, r):
        """Root mean square (weighted by the weights, if given) of distances ``r``, scaled against overflow."""
        if r.ndim == 1 and self._weights is None:
            return _plain_rms(r)
        top = r.max(axis=-1, keepdims=True)
        e = np.frexp(np.where(top > 0, top, 1.0))[1]
        rs = np.ldexp(r, -e)
        if self._weights is None:
            v = (rs * rs).mean(axis=-1)
        else:
            v = (self._weights * rs * rs).sum(axis=-1) / self._weights.sum(axis=-1)
        v = np.ldexp(np.sqrt(v), e[..., 0])
        return float(v) if v.ndim == 0 else v

    @property
    def rmse(self):
        return self._rms(self.residuals)

    @property
    def _residuals_before(self) -> np.ndarray:
        """``|target − source|`` per pair (kept: the weighted report states it twice)."""
        if self._before is None:
            self._before = self._distances(-np.eye(3), np.zeros(3))
        return self._before

    @property
    def rmse_before(self):
        return self._rms(self._residuals_before)

    # --- trust: the optimality certificate and the uncertainty (rotorreg.trust, docs/uncertainty.md) ---

    @property
    def _fit_moments(self):
        """The moments of the fit; the compiled fast path keeps none, so they are computed on first use."""
        if self._moments is None:
            self._moments = _moments(self._source, self._target, self._weights, centre=True)
        return self._moments

    def _assessment(self) -> tuple:
        """``(lambda_q, gap, certified, sigma2, covariance, rss_from_moments)`` (rotorreg.trust.assess's values): from
        the compiled fast path, else from rotorreg/_kernel/trust.c (single problems) or rotorreg.trust (batches)."""
        if self._trust is None:
            from .trust import assess

            m, w = self._fit_moments, self._weights
            n_used = self.n if w is None else (w > 0).sum(axis=-1)
            single = self._source.ndim == 2
            kernel = _kernel.compiled() if single else None
            if kernel is not None:
                def run(rss=None):
                    return kernel.trust_assess(m.b, m.spp, m.sqq, m.total, int(n_used), int(m.exp_p), int(m.exp_q),
                                               self.quaternion, self.rotation, float(self.scale), m.cp,
                                               bool(self._has_scale), rss)
            else:
                def run(rss=None):
                    t = assess(m.b, m.spp, m.sqq, m.total, n_used, m.exp_p, m.exp_q, quaternion=self.quaternion,
                               rotation=self.rotation, scale=self.scale, centroid_source=self.centroid_source,
                               has_scale=self._has_scale, rss=rss)
                    return tuple(t[k] for k in _TRUST_FIELDS)
            t = run()
            if not np.all(t[5]):            # near noise-free: Σ w r² from the residuals
                r = np.ldexp(self.residuals, -np.asarray(m.exp_q)[..., None])
                rss = (r * r).sum(axis=-1) if w is None else (w * r * r).sum(axis=-1)
                t = run(float(rss) if single else rss)
            self._trust = t
        return self._trust

    def _scalar(self, v):
        return v.item() if np.ndim(v) == 0 and hasattr(v, "item") else v

    @property
    def noise_sigma(self):
        """The estimated noise standard deviation of a pair of average weight: ``√(Σ w r² / ((3n − 6)·w̄))``
        (``3n − 7`` with scale; ``w̄`` the mean of the ``n`` non-zero weights, 1 without weights)."""
        t = self._assessment()
        w = self._weights
        mean_w = 1.0 if w is None else np.asarray(self._fit_moments.total) / (w > 0).sum(axis=-1)
        return self._scalar(np.sqrt(t[3] / mean_w))

    def uncertainty(self) -> dict | None:
        """The JSON-ready uncertainty of a single problem: ``covariance`` (6×6), ``rotation_deg`` and
        ``translation`` 1-σ summaries, ``noise_sigma`` and the convention; None without degrees of freedom
        or when the rotation is not certified."""
        from .trust import COVARIANCE_CONVENTION, summarise

        if not self.certified:
            return None                 # the covariance describes the optimum, which this is not
        cov = self.covariance
        out = summarise(cov)
        if out is None:
            return None
        return {"covariance": cov.tolist(), **out, "noise_sigma": float(self.noise_sigma),
                "convention": COVARIANCE_CONVENTION}

    def to_dict(self) -> dict:
        """:meth:`Transform.to_dict` plus centroids, metrics and diagnostics (single problems)."""
        d = super().to_dict()
        r = self.residuals
        d["centroid_source"] = np.asarray(self.centroid_source).tolist()
        d["centroid_target"] = np.asarray(self.centroid_target).tolist()
        stats = error_statistics(r)
        weighted = self._weights is not None
        kind = "weighted" if weighted else "unweighted"
        d["metrics"] = {
            "n": int(self.n),
            "rmse_before": self.rmse_before,
            "rmse": self.rmse,
            **{k: stats[k] for k in ("mean", "median", "std", "min", "max", "sse")},
            "weighted": weighted,
            "weighting": {"rmse": kind, "rmse_before": kind, **dict.fromkeys(
                ("mean", "median", "std", "min", "max", "sse"), "unweighted")},
        }
        if weighted:
            d["metrics"]["weights"] = "robust" if self.robust is not None else "pairs"
            d["metrics"]["rmse_unweighted"] = _plain_rms(r)
            d["metrics"]["rmse_before_unweighted"] = _plain_rms(self._residuals_before)
        d["diagnostics"] = {
            "degeneracy": float(self.degeneracy),
            "well_determined": bool(self.well_determined),
            "iterations": int(self.iterations),
            "kernel": self.kernel,
            "optimality_gap": float(self.optimality_gap),
            "certified": bool(self.certified),
        }
        d["uncertainty"] = self.uncertainty()
        d["method"] = self.method
        if self.robust is not None:
            d["robust"] = dict(self.robust)
        return d


class _DeferredTrust(Registration):
    """A :class:`Registration` whose certificate and uncertainty are computed on first use (every path but the
    compiled fast one; functools.cached_property: later reads are plain attribute reads)."""

    @functools.cached_property
    def optimality_gap(self):
        return self._scalar(self._assessment()[1])

    @functools.cached_property
    def certified(self):
        return self._scalar(self._assessment()[2])

    @functools.cached_property
    def covariance(self) -> np.ndarray:
        return self._assessment()[4]


def error_statistics(e) -> dict:
    """evo's statistics of errors ``e`` (k,) (its ``get_all_statistics``): ``rmse, mean, median, std, min, max, sse``.

    ``std`` is the population standard deviation (``numpy.std``), ``sse`` the sum of squares. Computed on
    ``e`` scaled by a power of two (exact), so coordinates near 1e300 give finite values; ``sse`` is
    ``None`` where it exceeds the float range.
    """
    e = np.asarray(e, dtype=np.float64)
    top = float(np.max(e)) if len(e) else 0.0
    if _SAFE_LOW < top < _SAFE_HIGH:                # no rescaled copy needed
        k, s = 0, e
    else:
        k = math.frexp(top)[1] if top > 0 and math.isfinite(top) else 0
        s = np.ldexp(e, -k)
    with np.errstate(over="ignore"):
        ss = float(np.einsum("i,i->", s, s))
        sse = math.ldexp(ss, 2 * k) if k < 512 else math.inf
    n = len(e)
    return {"rmse": math.ldexp(math.sqrt(ss / n), k) if n else math.nan, "mean": math.ldexp(float(np.mean(s)), k),
            "median": _median(e), "std": math.ldexp(float(np.std(s)), k), "min": float(np.min(e)),
            "max": top, "sse": sse if math.isfinite(sse) else None}


def register(source: ArrayLike, target: ArrayLike, weights: ArrayLike | None = None, *, scale: bool = False,
             method: str = "rotor", allow_degenerate: bool = False, robust: str | None = None,
             inlier_threshold: float | None = None) -> Registration:
    """Rigid (or, with ``scale=True``, similarity) alignment of corresponding points.

    Centres both sets at their weighted centroids ``p̄, q̄``, estimates the rotation of the centred sets
    (see :func:`estimate_rotation`), optionally the Umeyama scale, and takes the translation from the
    centroids: ``t = q̄ − s·R·p̄``, so that ``target ≈ s·R·source + t``.

    Parameters
    ----------
    source, target : (N, 3) or (..., N, 3) array_like
    weights : (N,) or (..., N) array_like, optional
    scale : bool
        Also estimate a uniform scale ``s = μ1 / Σ w|p − p̄|²`` (Umeyama 1991; ``μ1`` is the top
        eigenvalue of Horn's matrix, i.e. ``λ1 − S/2`` of the paper's).
    method, allow_degenerate
        As in :func:`estimate_rotation`.
    robust : {None, "huber", "cauchy", "tls"}
        Iteratively reweighted least squares with this kernel, the rotor estimator as the weighted
        inner solver (TLS by graduated non-convexity); see :mod:`rotorreg.robust`. The result then has
        ``.inliers`` ((N,) bool) and ``.robust`` (kernel, threshold, iterations, inlier count), and its
        ``rmse`` is weighted by the final robust weights. Single problems only.
    inlier_threshold : float, optional
        The kernel's threshold in the data's units (default: estimated from the residuals).

    Returns
    -------
    Registration
        ``.rotation`` (..., 3, 3), ``.translation`` (..., 3), ``.scale``, ``.matrix`` (..., 4, 4) as
        ``T_target_source``, ``.quaternion``, ``.degeneracy``, ``.residuals``, ``.rmse``, ``.apply``,
        ``.inverse()``, ``.to_dict()``. Residuals are computed only when asked for.

    Examples
    --------
    >>> import numpy as np, rotorreg
    >>> rng = np.random.default_rng(0)
    >>> src = rng.normal(size=(100, 3))
    >>> R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    >>> res = rotorreg.register(src, src @ R.T + [1.0, 2.0, 3.0])
    >>> bool(np.allclose(res.matrix[:3, 3], [1, 2, 3])), res.rmse < 1e-12
    (True, True)
    """
    if weights is None and method == "rotor" and robust is None and inlier_threshold is None:
        fast = _register_fast(source, target, scale, allow_degenerate)
        if fast is not None:
            return fast
    P, Q, w = _validate(source, target, weights)
    _check_method(method)
    _check_flag("scale", scale)
    _check_flag("allow_degenerate", allow_degenerate)
    if robust is not None:
        from .robust import robust_fit

        if P.ndim == 2 and len(P) <= 2 and not allow_degenerate:   # name the input, not what the kernels kept
            _check_degeneracy(0.0, False, P, w, True, centred=True)

        def fit(weights):
            return _register_arrays(P, Q, weights, scale, method)

        def minimal(Ps, Qs):
            r = _register_arrays(Ps, Qs, None, scale, "rotor")
            return r.rotation, r.translation, np.asarray(r.degeneracy) >= ILL_CONDITIONED_BELOW

        res, inliers, threshold, iterations, info = robust_fit(
            fit, w, kernel=robust, inlier_threshold=inlier_threshold, shape=P.shape, minimal=minimal, points=(P, Q))
        _check_degeneracy(res.degeneracy, allow_degenerate, P[inliers], None if w is None else w[inliers], True,
                          centred=True)
        if info["breakdown"] is not None and not allow_degenerate:
            reason = f"robust registration broke down: {info['breakdown']}"
            err = DegenerateError(f"{reason}; pass allow_degenerate=True to get the result anyway",
                                  degeneracy=float(res.degeneracy))
            err.reason = reason
            raise err
        n_used = int(P.shape[0] if w is None else (w > 0).sum())
        res.inliers = inliers
        res.robust = {"kernel": robust, "threshold": threshold, "threshold_given": inlier_threshold is not None,
                      "iterations": int(iterations), "inliers": int(inliers.sum()),
                      "inlier_fraction": float(inliers.sum()) / max(n_used, 1),
                      "hypotheses": info["hypotheses"], "breakdown": info["breakdown"]}
        return res
    if inlier_threshold is not None:
        raise InputError("`inlier_threshold` needs `robust` (one of 'huber', 'cauchy', 'tls')")
    res = _register_arrays(P, Q, w, scale, method)
    _check_degeneracy(res.degeneracy, allow_degenerate, P, w, P.ndim == 2, centred=True)
    return res


#: The compiled fast path computes the certificate and uncertainty with the fit (rotorreg/_kernel/trust.c);
#: ``benchmarks/bench.py --only trust`` turns this off to time ``register`` without them.
_TRUST_ON_FAST_PATH = True


def _register_fast(source, target, scale, allow_degenerate):
    """One float64 (N, 3) pair without weights: validation, moments, estimate and transform in one call of
    the compiled kernel; ``None`` where the general path must run (no kernel, another input, NaN, sums out of
    range, a degenerate problem: that path then gives the error or the rescaled answer)."""
    kernel = _kernel.compiled()
    if kernel is None or (scale is not True and scale is not False) or \
            (allow_degenerate is not True and allow_degenerate is not False):
        return None
    out = kernel.register_single(source, target, scale, _TRUST_ON_FAST_PATH)
    if out is None or not (allow_degenerate or out[4] >= DEGENERATE_BELOW):
        return None
    # _make(rotation, translation, scale, quaternion, degeneracy, iterations, method, centroid_source,
    #       centroid_target, source, target, weights, kernel, moments, has_scale, trust)
    return Registration._make(out[0], out[1], out[2], out[3], out[4], out[5], "rotor", out[6], out[7], source, target,
                              None, "compiled", None, scale, out[10])


def _register_arrays(P, Q, w, scale, method) -> Registration:
    """:func:`register` on validated float64 arrays, degenerate or not (the caller decides)."""
    single = P.ndim == 2
    m = _moments(P, Q, w, centre=True, method=method)
    est = _run_method(method, m)
    q, mu1, gap, its = est.quaternion, est.mu1, est.gap, est.iterations
    R = _rotation_matrix(q, single, est.rotation)
    if scale:
        spp = np.asarray(m.spp, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(spp > 0, np.asarray(mu1) / np.where(spp > 0, spp, 1.0), 1.0)
        s = np.ldexp(s, m.exp_q - m.exp_p)
        s = float(s) if single else s
    else:
        s = 1.0
    cp, cq = m.cp, m.cq
    if single:
        t = cq - s * (R @ cp)
        iterations = int(its)
    else:
        t = cq - np.asarray(s)[..., None] * np.einsum("...ij,...j->...i", R, cp)
        iterations = np.asarray(its, dtype=np.int64)
    return Registration._make(
        R, t, s, _quaternion_array(q, single),
        degeneracy=gap, iterations=iterations, method=method,
        centroid_source=cp, centroid_target=cq, source=P, target=Q, weights=w, moments=m, has_scale=scale,
        kernel=_kernel.kernel_name(),
    )
