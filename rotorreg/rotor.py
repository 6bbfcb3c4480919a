"""The rotor estimators: the singularity-free default and the paper's Algorithm 1 as published.

Both work on the 3×3 cross-covariance ``B = Σ c_j p_j q_jᵀ`` (``B[i, k] = Σ c p_i q_k``) and return the
unit rotor (quaternion ``(w, x, y, z)``) that maps the ``p`` onto the ``q``. The paper's 4×4 matrix is
``M_alg = (S/2)·I + N(B)`` with ``N`` Horn's traceless matrix (paper eq. 7.1 and Algorithm 1 lines 6–9;
the ``M`` of eqs. 3.5–7.1 is ``2·M_alg``), so we work with ``N`` and its top eigenvalue ``μ = λ − S/2``.

Every function here is written once in plain arithmetic and runs either on Python floats (one problem:
no per-operation numpy overhead) or elementwise on numpy arrays (a batch), through the small ``_Ops``
adapters below.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["rotor_from_covariance", "paper_from_covariance", "NEWTON_CAP"]

#: Newton iterations are capped: every call returns after a bounded amount of work.
NEWTON_CAP = 60
_EPS = 2.0**-52
_SHIFT0 = 2.0**-44  # initial Cholesky shift above μ1, relative to ‖B‖_F
_SHIFT_GROWTH = 16.0
_SHIFT_TRIES = 14           # 2⁻⁴⁴·16¹³ = 256: the last shift is above √3‖B‖_F ≥ μ1 from any start ≥ −μ1
_INV_SQRT3 = 0.5773502691896258
#: Below this gap the deflated-cubic estimate of g_H is replaced by symmetric eigenvalues.
_GAP_RECHECK = 1e-4
#: Below this g_H (the data determine no rotation) the rotor comes from SVD-Kabsch of B.
_SVD_BELOW = 1e-10
#: Batches are processed in chunks of this many problems (cache-sized temporaries).
_BATCH_CHUNK = 32768


class _ScalarOps:
    """Arithmetic helpers for one problem held in Python floats."""

    sqrt = staticmethod(math.sqrt)
    frexp = staticmethod(math.frexp)
    ldexp = staticmethod(math.ldexp)

    @staticmethod
    def where(cond, a, b):
        return a if cond else b

    @staticmethod
    def any(x):
        return bool(x)

    @staticmethod
    def not_(x):
        return not x

    @staticmethod
    def div(a, b):
        """``a / b``, and 0 where ``b == 0`` (the callers treat that as 'no step')."""
        return a / b if b != 0 else 0.0

    @staticmethod
    def argmax4(d0, d1, d2, d3):
        d = (d0, d1, d2, d3)
        return d.index(max(d))

    @staticmethod
    def choose(k, options):
        return options[k]

    @staticmethod
    def maxabs(values):
        return max(map(abs, values))

    @staticmethod
    def isfinite(x):
        return math.isfinite(x)


class _ArrayOps:
    """The same helpers, elementwise over numpy arrays of equal shape (a batch)."""

    sqrt = staticmethod(np.sqrt)
    where = staticmethod(np.where)
    any = staticmethod(np.any)
    not_ = staticmethod(np.logical_not)
    isfinite = staticmethod(np.isfinite)

    @staticmethod
    def frexp(x):
        return np.frexp(x)

    @staticmethod
    def ldexp(x, e):
        return np.ldexp(x, e)

    @staticmethod
    def div(a, b):
        safe = np.where(b != 0, b, 1.0)
        return np.where(b != 0, a / safe, 0.0)

    @staticmethod
    def argmax4(d0, d1, d2, d3):
        return np.argmax(np.stack([d0, d1, d2, d3]), axis=0)

    @staticmethod
    def choose(k, options):
        return np.choose(k, options)

    @staticmethod
    def maxabs(values):
        out = np.abs(values[0])
        for v in values[1:]:
            np.maximum(out, np.abs(v), out=out)
        return out


def _ops_for(x):
    return _ScalarOps if isinstance(x, float) else _ArrayOps


def horn_matrix(b):
    """Horn's traceless 4×4 matrix ``N(B)`` (Algorithm 1, lines 6–9, without the ``S/2`` diagonal).

    ``b`` is the 9-tuple ``B[0,0], B[0,1], …, B[2,2]``; returns the 10 entries
    ``(n00, n01, n02, n03, n11, n12, n13, n22, n23, n33)`` in ``(w, x, y, z)`` order.
    """
    bxx, bxy, bxz, byx, byy, byz, bzx, bzy, bzz = b
    return (
        bxx + byy + bzz, byz - bzy, bzx - bxz, bxy - byx,
        bxx - byy - bzz, bxy + byx, bzx + bxz,
        -bxx + byy - bzz, byz + bzy,
        -bxx - byy + bzz,
    )


def _det4_sym(n00, n01, n02, n03, n11, n12, n13, n22, n23, n33):
    """Determinant of a symmetric 4×4 matrix by Laplace expansion in 2×2 minors."""
    s0 = n00 * n11 - n01 * n01
    s1 = n00 * n12 - n01 * n02
    s2 = n00 * n13 - n01 * n03
    s3 = n01 * n12 - n11 * n02
    s4 = n01 * n13 - n11 * n03
    s5 = n02 * n13 - n12 * n03
    c5 = n22 * n33 - n23 * n23
    c4 = n12 * n33 - n13 * n23
    c3 = n12 * n23 - n13 * n22
    c2 = n02 * n33 - n03 * n23
    c1 = n02 * n23 - n03 * n22
    c0 = n02 * n13 - n03 * n12
    return s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0


def _char_poly(b, n):
    """Coefficients of ``det(μI − N) = μ⁴ + c2 μ² + c1 μ + c0`` (Horn 1987; cf. paper eq. 5.3)."""
    bxx, bxy, bxz, byx, byy, byz, bzx, bzy, bzz = b
    fro2 = (bxx * bxx + bxy * bxy + bxz * bxz + byx * byx + byy * byy + byz * byz
            + bzx * bzx + bzy * bzy + bzz * bzz)
    det_b = (bxx * (byy * bzz - byz * bzy) - bxy * (byx * bzz - byz * bzx) + bxz * (byx * bzy - byy * bzx))
    return -2.0 * fro2, -8.0 * det_b, _det4_sym(*n), fro2


def _horner(coeffs, x):
    """Value and derivative at ``x`` of the monic cubic or quartic ``xⁿ + c₀xⁿ⁻¹ + … + cₙ₋₁``."""
    if len(coeffs) == 3:
        a, b, c = coeffs
        return ((x + a) * x + b) * x + c, (3.0 * x + 2.0 * a) * x + b
    a, b, c, d = coeffs
    return (((x + a) * x + b) * x + c) * x + d, ((4.0 * x + 3.0 * a) * x + 2.0 * b) * x + c


def _newton_down(coeffs, x, tol, ops, lo, _cap=NEWTON_CAP):
    """Largest root of a monic polynomial with real roots, by Newton from an upper bound ``x``.

    Right of its largest root such a polynomial is increasing and convex, so the iterates decrease
    monotonically (paper §5, Algorithm 1 lines 10–13). We stop when a step is at most ``tol``
    (scale-invariant), is not positive or not finite, or after ``NEWTON_CAP`` steps: every call is
    bounded. No iterate goes below ``lo``, a lower bound of the root: at a double root (collinear
    points) ``p`` and ``p'`` are both rounding noise and one step could otherwise land anywhere below.
    Returns ``(root, derivative there, iterations)``.
    """
    if ops is _ScalarOps:               # one problem: a plain float loop, no masks
        iterations = 0
        dp = 0.0
        for _ in range(_cap):
            p, dp = _horner(coeffs, x)
            if not dp > 0:
                break
            step = p / dp
            if not step > tol:
                break
            x = max(x - step, lo)
            iterations += 1
        return x, dp, iterations
    # A batch: all members step together while most are moving; once fewer than a quarter are, the
    # stragglers (a few need 10–15 steps where most need 4) continue on their own.
    x = np.array(x, dtype=np.float64)
    iterations = np.zeros(x.shape, dtype=np.int64)
    for count in range(_cap):
        p, dp = _horner(coeffs, x)
        step = ops.div(p, dp)
        active = step > tol
        n_active = np.count_nonzero(active)
        if n_active == 0:
            return x, dp, iterations
        x = np.where(active, np.maximum(x - step, lo), x)
        iterations += active
        if 4 * n_active < x.size:
            idx = np.nonzero(active)
            sub = [np.broadcast_to(c, x.shape)[idx] for c in coeffs]
            xs, _, its = _newton_down(sub, x[idx], np.broadcast_to(tol, x.shape)[idx], ops,
                                      np.broadcast_to(lo, x.shape)[idx], _cap=_cap - count - 1)
            x[idx] = xs
            iterations[idx] += its
            return x, _horner(coeffs, x)[1], iterations
    return x, _horner(coeffs, x)[1], iterations


def _cholesky_inverse(n, mu, shift, ops):
    """Inverse of ``A = (μ + shift)·I − N`` through its Cholesky factor ``A = L Lᵀ``.

    Returns the 10 entries of ``A⁻¹ = L⁻ᵀ L⁻¹`` ``(g00, g01, g02, g03, g11, g12, g13, g22, g23, g33)``
    and a flag that is true where every pivot was positive (``A`` positive definite).
    """
    n00, n01, n02, n03, n11, n12, n13, n22, n23, n33 = n
    m = mu + shift
    one = 1.0
    d0 = m - n00
    ok = d0 > 0
    l00 = ops.sqrt(ops.where(ok, d0, one))
    l10, l20, l30 = -n01 / l00, -n02 / l00, -n03 / l00
    d1 = m - n11 - l10 * l10
    ok = ok & (d1 > 0)
    l11 = ops.sqrt(ops.where(ok, d1, one))
    l21 = (-n12 - l20 * l10) / l11
    l31 = (-n13 - l30 * l10) / l11
    d2 = m - n22 - l20 * l20 - l21 * l21
    ok = ok & (d2 > 0)
    l22 = ops.sqrt(ops.where(ok, d2, one))
    l32 = (-n23 - l30 * l20 - l31 * l21) / l22
    d3 = m - n33 - l30 * l30 - l31 * l31 - l32 * l32
    ok = ok & (d3 > 0)
    l33 = ops.sqrt(ops.where(ok, d3, one))
    # X = L⁻¹ (lower triangular)
    x00, x11, x22, x33 = one / l00, one / l11, one / l22, one / l33
    x10 = -l10 * x00 * x11
    x21 = -l21 * x11 * x22
    x32 = -l32 * x22 * x33
    x20 = -(l20 * x00 + l21 * x10) * x22
    x31 = -(l31 * x11 + l32 * x21) * x33
    x30 = -(l30 * x00 + l31 * x10 + l32 * x20) * x33
    g = (
        x00 * x00 + x10 * x10 + x20 * x20 + x30 * x30,
        x10 * x11 + x20 * x21 + x30 * x31,
        x20 * x22 + x30 * x32,
        x30 * x33,
        x11 * x11 + x21 * x21 + x31 * x31,
        x21 * x22 + x31 * x32,
        x31 * x33,
        x22 * x22 + x32 * x32,
        x32 * x33,
        x33 * x33,
    )
    return g, ok


def _sym_matvec(g, v):
    g00, g01, g02, g03, g11, g12, g13, g22, g23, g33 = g
    a, b, c, d = v
    return (
        g00 * a + g01 * b + g02 * c + g03 * d,
        g01 * a + g11 * b + g12 * c + g13 * d,
        g02 * a + g12 * b + g22 * c + g23 * d,
        g03 * a + g13 * b + g23 * c + g33 * d,
    )


def _top_eigenvector(n, mu, fro, ops):
    """Unit eigenvector of ``N`` for its top eigenvalue, from an estimate ``mu`` of it; singularity-free.

    Inverse iteration with the Cholesky factor of ``A = m·I − N`` for a shift ``m`` just above μ1:

    1. ``m = mu + δ`` with ``δ = 2⁻⁴⁴‖B‖_F``, raised 16-fold while a pivot is not positive (``mu`` may be
       below μ1 by rounding — by up to ``ε‖B‖/g_H`` when the top eigenvalues are close, and down to the
       lower bound ``‖B‖_F/√3`` at a double root); the last try is above ``√3‖B‖_F ≥ μ1``.
    2. Newton on ``det(mI − N)`` evaluated through the factor (``d/dm log det = tr A⁻¹``, so the step is
       ``1/tr A⁻¹``), from above, while the step exceeds ``2δ``. Unlike the quartic's coefficients, the
       factor is backward stable, so ``m − μ1`` gets down to ~ε‖B‖ even when ``g_H`` is 1e-10: that keeps
       v1 separated from v2 in the iteration below. Well-conditioned problems need no step here.
    3. Start from the column of ``A⁻¹`` with the largest diagonal entry (its component along v1 is at
       least about 1/2, so no rotation is special — unlike the fixed right-hand side of paper eq. 5.7),
       then one more multiplication by ``A⁻¹``.
    """
    delta = _SHIFT0 * fro
    shift = delta
    for _ in range(_SHIFT_TRIES):
        g, ok = _cholesky_inverse(n, mu, shift, ops)
        bad = ops.not_(ok)
        if not ops.any(bad):
            break
        shift = ops.where(bad, shift * _SHIFT_GROWTH, shift)
    m = mu + shift
    done = ops.not_(ok)
    for _ in range(NEWTON_CAP):
        step = ops.div(1.0, g[0] + g[4] + g[7] + g[9])
        active = (step > 2.0 * delta) & ops.not_(done)
        if not ops.any(active):
            break
        m_new = m - step
        g_new, ok_new = _cholesky_inverse(n, m_new, 0.0, ops)
        accept = active & ok_new
        done = done | ops.not_(accept)
        m = ops.where(accept, m_new, m)
        g = tuple(ops.where(accept, a, b) for a, b in zip(g_new, g))
    g00, g01, g02, g03, g11, g12, g13, g22, g23, g33 = g
    k = ops.argmax4(g00, g11, g22, g33)
    x0 = (
        ops.choose(k, (g00, g01, g02, g03)),
        ops.choose(k, (g01, g11, g12, g13)),
        ops.choose(k, (g02, g12, g22, g23)),
        ops.choose(k, (g03, g13, g23, g33)),
    )
    w, x, y, z = _sym_matvec(g, x0)
    norm = ops.sqrt(w * w + x * x + y * y + z * z)
    sign = ops.where(w < 0, -1.0, 1.0)
    s = sign / norm
    return (w * s, x * s, y * s, z * s), ok


def _rayleigh(n, v):
    n00, n01, n02, n03, n11, n12, n13, n22, n23, n33 = n
    w, x, y, z = v
    return (n00 * w * w + n11 * x * x + n22 * y * y + n33 * z * z
            + 2.0 * (n01 * w * x + n02 * w * y + n03 * w * z + n12 * x * y + n13 * x * z + n23 * y * z))


def _residual(n, v):
    """``|N v − ρ v|²`` with ρ the Rayleigh quotient: the eigenvector's error is about ``|N v − ρ v|`` over the gap."""
    rho = _rayleigh(n, v)
    r = _sym_matvec(n, v)
    return sum((a - rho * c) ** 2 for a, c in zip(r, v))


def _second_root(c2, c1, mu1, tol, ops):
    """μ2: largest root of the deflated cubic ``det(μI − N)/(μ − μ1)``, by Newton down from ``mu1``.

    Clamped to ``μ2 ≥ −μ1/3`` (from Σμ = 0 and μ3, μ4 ≤ μ2). Also returns the cubic's derivative at
    the result, ``(μ2 − μ3)(μ2 − μ4)``, small where μ2 is (nearly) multiple and so only ~√ε accurate.
    """
    a1 = c2 + mu1 * mu1
    # Start at Samuelson's bound for the largest of μ2, μ3, μ4 given their sum −μ1 and their sum of
    # squares 4‖B‖² − μ1² = −2c2 − μ1² (it is ≤ μ1): fewer Newton steps than starting at μ1.
    spread = (2.0 / 3.0) * (-2.0 * c2 - mu1 * mu1 - mu1 * mu1 / 3.0)
    if ops is _ScalarOps:
        start = min(mu1, -mu1 / 3.0 + math.sqrt(max(spread, 0.0)))
    else:
        start = np.minimum(mu1, -mu1 / 3.0 + np.sqrt(np.maximum(spread, 0.0)))
    nu, dq, _ = _newton_down((mu1, a1, c1 + mu1 * a1), start, tol, ops, -mu1 / 3.0)
    return (max(nu, -mu1 / 3.0) if ops is _ScalarOps else np.maximum(nu, -mu1 / 3.0)), dq


def _horn_array(n_entries) -> np.ndarray:
    n00, n01, n02, n03, n11, n12, n13, n22, n23, n33 = (np.asarray(v, dtype=np.float64) for v in n_entries)
    return np.stack([
        np.stack([n00, n01, n02, n03], -1), np.stack([n01, n11, n12, n13], -1),
        np.stack([n02, n12, n22, n23], -1), np.stack([n03, n13, n23, n33], -1),
    ], -2)


def _gap_of(lam) -> np.ndarray:
    mu1, mu2 = lam[..., 3], lam[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        g = np.where(mu1 > 0, (mu1 - mu2) / np.where(mu1 > 0, mu1, 1.0), 0.0)
    return np.clip(g, 0.0, 4.0 / 3.0)


def _gap_from_eigenvalues(n_entries) -> np.ndarray:
    """g_H from symmetric eigenvalues (backward stable: exact to ε even for multiple eigenvalues)."""
    return _gap_of(np.linalg.eigvalsh(_horn_array(n_entries)))


def _eigen_fallback(b, n_entries):
    """g_H and the rotor from a backward-stable symmetric eigen-solver, where polynomial roots lose accuracy.

    For near-multiple top eigenvalues (g_H < 1e-4) the inverse iteration of ``_top_eigenvector`` can stop
    before it separates v1 from v2 (Newton converges only linearly at a multiple root, and stops within 2δ
    of μ1), so the caller keeps whichever of its vector and ``numpy.linalg.eigh``'s has the smaller residual
    ``|N v − ρ v|`` (the vector's error is that over the gap); where g_H < 1e-10 (no rotation determined),
    from SVD-Kabsch of ``B`` itself, which keeps what the sums of ``N(B)`` round away (a far point dominating
    B). Returns ``(gap, quaternion array (..., 4) or None where the polynomial path's vector stands)``.
    """
    from .baselines import svd_from_covariance

    lam, vec = np.linalg.eigh(_horn_array(n_entries))
    gap = _gap_of(lam)
    q = vec[..., :, 3]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)
    svd = gap < _SVD_BELOW
    if np.any(svd):
        B = np.stack([np.asarray(v, dtype=np.float64) for v in b], -1).reshape(np.shape(gap) + (3, 3))
        q = np.where(svd[..., None], svd_from_covariance(B)[1], q)
    return gap, q


def rotor_from_covariance(b, bound=None):
    """The singularity-free rotor estimator on a cross-covariance (rotorreg's default method).

    Parameters
    ----------
    b : tuple of 9 floats, or of 9 arrays of one shape (a batch)
        ``B[0,0], B[0,1], …, B[2,2]`` with ``B = Σ c p qᵀ``.
    bound : float or array, optional
        An upper bound of μ1 in the units of ``b``, such as ``√(Σc|p|² · Σc|q|²)`` (≤ S/2), which is
        exact for noise-free data so that Newton needs one step. ``√3‖B‖_F`` is always used too.

    Returns
    -------
    quaternion : tuple of 4 (w, x, y, z), ``w >= 0``, unit; maps p onto q (``q ≈ R p``).
    mu1 : top eigenvalue of ``N(B)``, in the units of ``b`` (``Σ c q·(R p)`` at the optimum).
    gap : g_H = (μ1 − μ2)/μ1 ∈ [0, 4/3] (docs/method.md), scale-invariant; 0 for ``B = 0``.
    iterations : Newton steps taken (≤ ``NEWTON_CAP``).
    ok : False where no positive-definite shift was found (non-finite input).

    Notes
    -----
    ``B`` is first scaled by a power of two (exact) so that its largest entry is in [1/2, 1): no overflow
    or underflow in the quartic, whatever the data's scale. Newton on the characteristic quartic runs from
    ``min(bound, √3‖B‖_F)`` (both bound μ1 from above) with a scale-invariant stopping rule and a cap. The
    eigenvector comes from inverse iteration with a Cholesky factor (see ``_top_eigenvector``), never
    from a fixed combination of hyperplanes, so no rotation is singular. μ1 is then re-read as the
    Rayleigh quotient of that vector, and μ2 from the deflated cubic (symmetric eigenvalues where
    polynomial roots lose accuracy: a gap below 1e-4, or μ1 or μ2 nearly multiple).
    """
    ops = _ops_for(b[0])
    scalar = ops is _ScalarOps
    if not scalar and np.size(b[0]) > _BATCH_CHUNK:
        return _in_chunks(rotor_from_covariance, b, bound)
    m = ops.maxabs(b)
    if scalar:
        if m == 0:                      # B = 0: every rotation is optimal; return the identity
            return (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0, True
        zero = False
        e = math.frexp(m)[1]
        b = tuple(map(math.ldexp(1.0, -e).__mul__, b))     # exact: a power of two
    else:
        zero = m == 0
        e = np.frexp(np.where(zero, 1.0, m))[1]
        b = tuple(np.ldexp(v, -e) for v in b)
    n = horn_matrix(b)
    c2, c1, c0, fro2 = _char_poly(b, n)
    fro = ops.sqrt(fro2)
    mu = 1.7320508075688772 * fro       # √3‖B‖_F ≥ σ1 + σ2 + σ3 ≥ μ1
    if bound is not None:
        hs = ops.ldexp(bound, -e)
        mu = ops.where(hs < mu, hs, mu)
    tol = 4.0 * _EPS * fro
    # μ1 ≥ ‖B‖_F/√3: the four eigenvalues sum to 0 and their squares to 4‖B‖_F² (eigenvalues a, a, a, −3a).
    mu, _, iterations = _newton_down((0.0, c2, c1, c0), mu, tol, ops, _INV_SQRT3 * fro)
    v, ok = _top_eigenvector(n, mu, fro if scalar else np.where(zero, 1.0, fro), ops)
    mu1 = _rayleigh(n, v)
    mu2, dq2 = _second_root(c2, c1, mu1, tol, ops)
    # Polynomial roots lose accuracy at multiple eigenvalues; recheck with symmetric eigenvalues when
    # the gap is small, when p'(μ1) = (μ1 − μ2)(μ1 − μ3)(μ1 − μ4) is near zero (a triple top eigenvalue,
    # e.g. target = −source of a cube, makes the cubic's iterates noise) or when μ2 is nearly multiple.
    dp1 = (4.0 * mu1 * mu1 + 2.0 * c2) * mu1 + c1
    mu1_2 = mu1 * mu1
    if scalar:
        gap = (mu1 - mu2) / mu1 if mu1 > 0 else 0.0
        if math.isfinite(fro) and (gap < _GAP_RECHECK or dp1 < _GAP_RECHECK**2 * mu1_2 * mu1
                                   or dq2 < _GAP_RECHECK * mu1_2 or not ok):
            g, qe = _eigen_fallback(b, n)
            gap = float(g)
            if gap < _GAP_RECHECK or not ok:
                ve = tuple(qe.tolist())
                if not ok or gap < _SVD_BELOW or _residual(n, ve) < _residual(n, v):
                    v, ok = ve, True
                    mu1 = _rayleigh(n, v)
        return v, math.ldexp(mu1, e), gap, int(iterations), ok
    gap = np.where(mu1 > 0, ops.div(mu1 - mu2, mu1), 0.0)
    recheck = ((gap < _GAP_RECHECK) | (dp1 < _GAP_RECHECK**2 * mu1_2 * mu1)
               | (dq2 < _GAP_RECHECK * mu1_2) | ~ok) & ~zero & np.isfinite(fro)
    if recheck.any():
        idx = np.nonzero(recheck)
        g, qe = _eigen_fallback(tuple(np.broadcast_to(c, recheck.shape)[idx] for c in b),
                                tuple(np.broadcast_to(c, recheck.shape)[idx] for c in n))
        gap = np.array(gap, dtype=np.float64)
        gap[idx] = g
        n_sub = tuple(np.broadcast_to(c, recheck.shape)[idx] for c in n)
        v_sub = tuple(np.broadcast_to(c, recheck.shape)[idx] for c in v)
        better = _residual(n_sub, tuple(qe.T)) < _residual(n_sub, v_sub)
        swap = ((g < _GAP_RECHECK) & (better | (g < _SVD_BELOW))) | ~np.broadcast_to(ok, recheck.shape)[idx]
        v = tuple(np.array(np.broadcast_to(c, recheck.shape), dtype=np.float64) for c in v)
        for i in range(4):
            v[i][tuple(j[swap] for j in idx)] = qe[swap, i]
        ok = ok | recheck
        mu1 = np.where(recheck, _rayleigh(n, v), mu1)
    identity = (1.0, 0.0, 0.0, 0.0)
    v = tuple(np.where(zero, i, c) for i, c in zip(identity, v))
    gap = np.where(zero, 0.0, gap)
    mu1 = np.where(zero, 0.0, np.ldexp(mu1, e))
    return v, mu1, gap, iterations, ok | zero


def _in_chunks(fn, b, extra):
    """Run an elementwise batch estimator over chunks of ``_BATCH_CHUNK`` members.

    Each step of the estimators is a few flops over the whole batch; in chunks the ~30 live
    temporaries stay in cache, which is about 1.5 times faster for 10⁵ members than one pass.
    """
    shape = np.shape(b[0])
    flat = [np.reshape(v, -1) for v in b]
    extra = None if extra is None else np.broadcast_to(extra, shape).reshape(-1)
    pieces = []
    for s in range(0, flat[0].size, _BATCH_CHUNK):
        part = tuple(v[s:s + _BATCH_CHUNK] for v in flat)
        pieces.append(fn(part, None if extra is None else extra[s:s + _BATCH_CHUNK]))
    out = []
    for k, first in enumerate(pieces[0]):
        if isinstance(first, tuple):
            out.append(tuple(np.concatenate([p[k][i] for p in pieces]).reshape(shape) for i in range(len(first))))
        else:
            out.append(np.concatenate([p[k] for p in pieces]).reshape(shape))
    return tuple(out)


# --- the paper's Algorithm 1, as published (typos of docs/method.md fixed) ----------------------------------

def _det3(a, b, c):
    return (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))


def _dual_wedge3(a, b, c):
    """Dual (in 4D) of ``a ∧ b ∧ c``: the vector ``x`` with ``x · d = det[a, b, c, d]`` for all d."""
    rows = [(1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2)]
    out = []
    for i, r in enumerate(rows):
        minor = _det3([a[j] for j in r], [b[j] for j in r], [c[j] for j in r])
        out.append(-minor if (i + 3) % 2 else minor)
    return tuple(out)


def _det4_cols(a1, a2, a3, a4):
    return sum(a4[i] * d for i, d in enumerate(_dual_wedge3(a1, a2, a3)))


def paper_from_covariance(b, s):
    """Algorithm 1 of the paper, as published, on a cross-covariance ``b`` and ``S = Σ c(|p|²+|q|²)``.

    Typos fixed (docs/method.md): line 9 defines ``m_4``; 0-based ``B`` indices; the result is read as
    ``(w, x, y, z)``; Newton starts at ``λ0 = S`` (line 10's ``7S − 3Tr(B)`` is a leftover) and, unlike
    the authors' absolute ``|Δλ| < 1e-5`` test with no cap, stops on a scale-aware tolerance or after
    ``NEWTON_CAP`` steps, so it never hangs. Kept as published: no rescaling, and the eigenvector is the
    dual of the sum of four triple wedges (eq. 5.7, line 18), which vanishes on the whole family of
    rotations with ``q_w − q_x + q_y − q_z = 0`` — that is the flaw this reference method documents.

    Returns ``(quaternion, lam1 − S/2, iterations, ok)``; ``ok`` is false where the hyperplane sum is
    zero or not finite (the authors' code returns a zero quaternion there).
    """
    ops = _ops_for(b[0])
    n00, n01, n02, n03, n11, n12, n13, n22, n23, n33 = horn_matrix(b)
    h = 0.5 * s
    m = ((h + n00, n01, n02, n03), (n01, h + n11, n12, n13),
         (n02, n12, h + n22, n23), (n03, n13, n23, h + n33))   # columns m_1..m_4, lines 6–9
    lam = s
    tol = 4.0 * _EPS * ops.where(s > 0, s, 1.0)
    iterations = 0 * lam
    for _ in range(NEWTON_CAP):
        a = [tuple(m[i][j] - (lam if i == j else 0.0) for j in range(4)) for i in range(4)]
        p = _det4_cols(*a)                                     # characteristic outer product, eq. 5.3
        e = [tuple(1.0 if j == i else 0.0 for j in range(4)) for i in range(4)]
        dp = -(_det4_cols(e[0], a[1], a[2], a[3]) + _det4_cols(a[0], e[1], a[2], a[3])
               + _det4_cols(a[0], a[1], e[2], a[3]) + _det4_cols(a[0], a[1], a[2], e[3]))
        step = ops.div(p, dp)
        step = ops.where(ops.isfinite(step), step, 0.0)
        active = (step > tol) | (step < -tol)
        if not ops.any(active):
            break
        lam = ops.where(active, lam - step, lam)
        iterations = iterations + active
    a1, a2, a3, a4 = [tuple(m[i][j] - (lam if i == j else 0.0) for j in range(4)) for i in range(4)]
    terms = [_dual_wedge3(a1, a3, a4), _dual_wedge3(a1, a2, a4), _dual_wedge3(a1, a2, a3), _dual_wedge3(a2, a3, a4)]
    x = tuple(t0 + t1 + t2 + t3 for t0, t1, t2, t3 in zip(*terms))   # line 18 (γ = 1)
    norm = ops.sqrt(sum(c * c for c in x))
    ok = (norm > 0) & ops.isfinite(norm)
    safe = ops.where(ok, norm, 1.0)
    sign = ops.where(x[0] < 0, -1.0, 1.0)
    q = tuple(ops.where(ok, c * sign / safe, d) for c, d in zip(x, (1.0, 0.0, 0.0, 0.0)))
    return q, lam - h, iterations, ok
