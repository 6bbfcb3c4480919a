"""rotorreg: rigid alignment of corresponding scans with a singularity-free rotor estimator."""

__version__ = "0.1.0"

from .errors import DegenerateError, DependencyError, EstimationError, FileError, InputError, RotorregError, UsageError
from .transform import Transform

__all__ = [
    "__version__",
    "RotorregError",
    "InputError",
    "FileError",
    "UsageError",
    "DependencyError",
    "DegenerateError",
    "EstimationError",
    "Transform",
]
