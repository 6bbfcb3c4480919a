"""rotorreg: rigid alignment of corresponding scans with a singularity-free rotor estimator.

The public names load on first use (PEP 562): ``import rotorreg`` imports only the exceptions, so the
command line's ``--help`` and a batch's dispatching process never load numpy.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from .errors import (
    DegenerateError,
    DependencyError,
    EstimationError,
    FileError,
    InputError,
    NonFiniteError,
    RotorregError,
    UsageError,
)

__version__ = "0.1.0"

#: public name -> the submodule that defines it
_LAZY = {
    "estimate_rotation": "registration",
    "register": "registration",
    "METHODS": "registration",
    "RotationEstimate": "registration",
    "Registration": "registration",
    "Transform": "transform",
    "align_files": "pipeline",
    "apply_file": "pipeline",
    "AlignReport": "pipeline",
}

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    from .pipeline import AlignReport, align_files, apply_file  # noqa: F401
    from .registration import METHODS, Registration, RotationEstimate, estimate_rotation, register  # noqa: F401
    from .transform import Transform  # noqa: F401

__all__ = [
    "__version__",
    *_LAZY,
    "RotorregError",
    "InputError",
    "NonFiniteError",
    "FileError",
    "UsageError",
    "DependencyError",
    "DegenerateError",
    "EstimationError",
]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'rotorreg' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
