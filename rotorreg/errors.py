"""Exceptions raised by rotorreg. Each carries the exit code the command line maps it to."""

from __future__ import annotations


class RotorregError(Exception):
    """Base class of every error rotorreg raises on purpose.

    ``exit_code`` is what the command line exits with: 1 for input or data errors,
    2 for usage errors, 3 when the rotation is not determined by the data.
    """

    exit_code = 1


class InputError(RotorregError, ValueError):
    """An argument or a data set is not what was expected (shape, value, NaN, weights...)."""


class NonFiniteError(InputError):
    """Coordinates with NaN or Inf; the message gives the first bad index and how many there are."""


class FileError(InputError):
    """A file cannot be read or written as asked: missing, unsupported, empty, corrupt.

    The message names the file. ``path`` holds it.
    """

    def __init__(self, path, message: str):
        self.path = str(path)
        self.message = message
        super().__init__(f"{self.path}: {message}")


class UsageError(RotorregError, ValueError):
    """The options contradict each other or name an impossible output (exit code 2)."""

    exit_code = 2


class DependencyError(RotorregError, ImportError):
    """An optional heavy dependency (open3d, rerun, trimesh) cannot be imported; says what to install."""


class DegenerateError(RotorregError, ValueError):
    """The rotation is not determined by the data (collinear points, N <= 2, symmetric sets...).

    ``degeneracy`` is the gap measure g_H (scalar, or the array of a batch) and ``index`` the
    first degenerate batch member (``None`` for a single problem).
    """

    exit_code = 3

    def __init__(self, message: str, degeneracy=None, index=None):
        self.degeneracy = degeneracy
        self.index = index
        self.reason = message   # the message without the library's hint on how to proceed
        super().__init__(message)


class EstimationError(RotorregError):
    """An estimator failed to produce a rotation (only the reference ``method="paper"`` can)."""
