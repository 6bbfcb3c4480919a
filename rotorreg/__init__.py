"""rotorreg: rigid alignment of corresponding scans with a singularity-free rotor estimator."""

__version__ = "0.1.0"

from .errors import (DegenerateError, DependencyError, EstimationError, FileError, InputError, NonFiniteError,
                     RotorregError, UsageError)
from .register import METHODS, Registration, RotationEstimate, estimate_rotation, register
from .transform import Transform

__all__ = [
    "__version__",
    "estimate_rotation",
    "register",
    "METHODS",
    "RotationEstimate",
    "Registration",
    "Transform",
    "RotorregError",
    "InputError",
    "NonFiniteError",
    "FileError",
    "UsageError",
    "DependencyError",
    "DegenerateError",
    "EstimationError",
]
