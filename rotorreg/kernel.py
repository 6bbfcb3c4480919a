"""Which core runs the estimator: the compiled kernel (``rotorreg._ckernel``, C) or the numpy reference.

The compiled kernel computes the moments of the data (one blocked pass: centroids, cross-covariance, sums
of squares), the rotor estimate, the degeneracy g_H and the loop over a batch; the numpy implementation in
:mod:`rotorreg.registration` and :mod:`rotorreg.rotor` is the reference it is tested against. The compiled
one runs wherever the extension was built (``pip install .``); the numpy one where it was not, or when the
environment variable ``ROTORREG_KERNEL=numpy`` (read once, on first use) or :func:`select` asks for it.

This module imports neither numpy nor the extension at import time: ``rotorreg --version`` reads
:func:`kernel_name` without loading them.
"""

from __future__ import annotations

import importlib.util
import os

from .errors import DependencyError, UsageError

__all__ = ["KERNELS", "ENV_VAR", "kernel_name", "select", "compiled"]

#: The names :func:`select` and ``ROTORREG_KERNEL`` accept; ``"auto"`` is the compiled one where built.
KERNELS = ("auto", "compiled", "numpy")
ENV_VAR = "ROTORREG_KERNEL"

_UNSET = object()
_module = _UNSET        # the extension module, or None for the numpy path


def _built() -> bool:
    return importlib.util.find_spec("rotorreg._ckernel") is not None


def _resolve(name: str):
    choice = name.strip().lower() or "auto"
    if choice not in KERNELS:
        raise UsageError(f"expected {ENV_VAR} or select() to be one of {', '.join(KERNELS)}, got {name!r}")
    if choice == "numpy":
        return None
    try:
        from . import _ckernel
    except ImportError as exc:
        if choice == "compiled":
            raise DependencyError(f"the compiled kernel rotorreg._ckernel is not built ({exc}); "
                                  "reinstall with `pip install .` (needs a C compiler)") from None
        return None
    return _ckernel


def compiled():
    """The extension module, or ``None`` where the numpy reference runs."""
    global _module
    if _module is _UNSET:
        _module = _resolve(os.environ.get(ENV_VAR, ""))
    return _module


def select(name: str) -> str:
    """Choose the kernel for this process: ``"auto"``, ``"compiled"`` or ``"numpy"``; returns the one in use.

    Raises :class:`~rotorreg.UsageError` for another name and :class:`~rotorreg.DependencyError` for
    ``"compiled"`` where the extension is not built.
    """
    global _module
    _module = _resolve(name)
    return kernel_name()


def kernel_name() -> str:
    """``"compiled"`` or ``"numpy"``: the kernel the estimator runs on, without loading it if not loaded yet."""
    if _module is not _UNSET:
        return "numpy" if _module is None else "compiled"
    choice = os.environ.get(ENV_VAR, "").strip().lower()
    if choice == "numpy":
        return "numpy"
    if choice in ("", "auto"):
        return "compiled" if _built() else "numpy"
    return "numpy" if compiled() is None else "compiled"
