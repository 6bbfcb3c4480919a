"""The table of rotation estimators behind ``method=``: one entry per method, one result type.

Every estimator works on the moments of the data — the 3×3 cross-covariance ``B = Σ w p qᵀ`` (as the
9-tuple ``B[0,0], B[0,1], …, B[2,2]`` of floats, or of arrays for a batch) and the sums of squares
``Σ w|p|²``, ``Σ w|q|²`` — and returns a :class:`CovarianceEstimate`. To add a method, write one
function ``solve(b, spp, sqq, single) -> CovarianceEstimate`` and add one :data:`ESTIMATORS` entry;
``rotorreg align --method`` and its help read the table.

This module imports numpy only inside the solvers, so the command line can read the table at start-up.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

from .errors import EstimationError

__all__ = ["CovarianceEstimate", "Estimator", "ESTIMATORS"]


class CovarianceEstimate(NamedTuple):
    """What every estimator returns (floats for one problem, arrays over the batch shape otherwise).

    ``quaternion`` is the 4-tuple ``(w, x, y, z)``, unit, ``w >= 0``, mapping p onto q; ``mu1`` the top
    eigenvalue of Horn's matrix ``N(B)`` in the units of ``b`` (``Σ w q·(R p)`` at the optimum); ``gap``
    the degeneracy g_H = (μ1 − μ2)/μ1 ∈ [0, 4/3]; ``iterations`` the Newton steps (0 for methods without
    any); ``rotation`` the ``(..., 3, 3)`` matrix where the method computes it anyway, else ``None``.
    """

    quaternion: tuple
    mu1: Any
    gap: Any
    iterations: Any
    rotation: Any = None


class Estimator(NamedTuple):
    """An entry of :data:`ESTIMATORS`: a one-line ``summary`` (for help texts) and the ``solve`` function."""

    summary: str
    solve: Callable[..., CovarianceEstimate]


def _all(ok, single) -> bool:
    if single:
        return bool(ok)
    import numpy as np

    return bool(np.all(ok))


def _rotor(b, spp, sqq, single) -> CovarianceEstimate:
    import numpy as np

    from .rotor import rotor_from_covariance

    # Cauchy–Schwarz: μ1 ≤ Σ w|p||q| ≤ √(Σw|p|²·Σw|q|²), exact for noise-free data, in any units.
    bound = math.sqrt(spp) * math.sqrt(sqq) if single else np.sqrt(spp) * np.sqrt(sqq)
    q, mu1, gap, its, ok = rotor_from_covariance(b, bound)
    if not _all(ok, single):
        raise EstimationError("the rotor estimator found no positive-definite shift (non-finite data?)")
    return CovarianceEstimate(q, mu1, gap, its)


def _paper(b, spp, sqq, single) -> CovarianceEstimate:
    from .rotor import _gap_from_eigenvalues, horn_matrix, paper_from_covariance

    q, mu1, its, ok = paper_from_covariance(b, spp + sqq)
    if not _all(ok, single):
        raise EstimationError("method='paper': the sum of the four hyperplane wedges (paper eq. 5.7) is "
                              "zero or not finite, so Algorithm 1 gives no rotation for these data")
    gap = _gap_from_eigenvalues(horn_matrix(b))
    return CovarianceEstimate(q, mu1, float(gap) if single else gap, its)


def _matrix(b):
    import numpy as np

    return np.stack(b, axis=-1).reshape(np.shape(b[0]) + (3, 3))


def _from_arrays(qa, mu1, gap, single, R=None) -> CovarianceEstimate:
    q = tuple(qa[..., i] for i in range(4))
    if single:
        q = tuple(float(v) for v in q)
        mu1, gap = float(mu1), float(gap)
    return CovarianceEstimate(q, mu1, gap, 0 * mu1, R)


def _svd(b, spp, sqq, single) -> CovarianceEstimate:
    from .baselines import svd_from_covariance

    R, qa, mu1, gap = svd_from_covariance(_matrix(b))
    return _from_arrays(qa, mu1, gap, single, R)


def _horn(b, spp, sqq, single) -> CovarianceEstimate:
    from .baselines import horn_from_covariance

    qa, mu1, gap = horn_from_covariance(_matrix(b))
    return _from_arrays(qa, mu1, gap, single)


#: The estimators behind ``method=``, in the order the help lists them; ``"rotor"`` is the default.
ESTIMATORS: dict[str, Estimator] = {
    "rotor": Estimator("singularity-free rotor estimator (default)", _rotor),
    "paper": Estimator("the paper's Algorithm 1 as published (fails on q_w - q_x + q_y - q_z = 0)", _paper),
    "svd": Estimator("Kabsch by SVD with the reflection fix", _svd),
    "horn": Estimator("Horn's quaternion by numpy.linalg.eigh", _horn),
}
