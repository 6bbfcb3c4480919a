"""Alignment of files larger than memory: the estimator's moments in one pass over chunks, the residual
metrics in a second, never both files in memory.

What the estimators need is the cross-covariance ``B``, the sums of squares and the centroids
(docs/method.md; :data:`rotorreg.estimators.ESTIMATORS` ``solve(b, spp, sqq, single)``). Here they
are accumulated chunk by chunk: each chunk is shifted by a provisional centre (the first chunk's
mean, which removes georeferenced offsets of ~1e6 before any product), centred at its own mean, and
merged into the running sums with the pairwise update of Chan, Golub and LeVeque (1979):
``B ← B + B_c + (W·W_c/(W + W_c)) δp δqᵀ``. That is at least as accurate as the in-memory path's
single provisional centre.

Readers (:func:`open_chunks`): LAS/LAZ (:class:`rotorreg.io.las.LasChunks`) and ``.npy`` (read in
chunks from the file, no memory map). Points pair by index, or through a correspondence file: then
the paired coordinates are gathered first (one pass over each file; 48 bytes per pair are held, the
files never). Weights are held (8 bytes per pair).

The second pass computes the residuals ``|q − (sRp + t)|``: RMSE before and after and the maximum
exactly, the median from the residuals kept in float64 up to :data:`EXACT_MEDIAN_PAIRS` pairs and as
float32 above (relative error ≤ 6e-8, 4 bytes per pair), and an evenly spaced
subsample of the pairs for the recording.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .errors import DegenerateError, FileError, InputError
from .estimators import ESTIMATORS
from .files import check_readable
from .registration import DEGENERATE_BELOW, _degenerate_reason, _median
from .transform import Transform, rotation_entries

__all__ = ["AUTO_STREAM_POINTS", "CHUNK", "streamable", "point_count", "open_chunks", "StreamFit", "fit_streamed"]

#: ``stream=None`` streams when both files can be streamed and one holds at least this many points.
AUTO_STREAM_POINTS = 5_000_000
#: Pairs per chunk.
CHUNK = 1 << 20
#: Up to this many pairs the residuals are kept as float64 for the median, above it as float32.
EXACT_MEDIAN_PAIRS = 4 << 20


class NpyChunks:
    """An ``(n, 3)`` ``.npy`` file read in chunks of rows (C order, any real dtype), without a memory map."""

    def __init__(self, path):
        self.path = p = Path(os.fspath(path))
        self._fh = open(p, "rb")
        try:
            version = np.lib.format.read_magic(self._fh)
            shape, fortran, dtype = np.lib.format._read_array_header(self._fh, version)
        except Exception as exc:
            self._fh.close()
            raise FileError(p, f"not a .npy file: {exc}") from exc
        if len(shape) != 2 or shape[1] != 3 or dtype.kind not in "iuf" or dtype.hasobject:
            self._fh.close()
            raise FileError(p, f"expected an (n, 3) real array, found shape {shape} of dtype {dtype}")
        if fortran:
            self._fh.close()
            raise FileError(p, "is stored in Fortran order, which cannot be read in chunks of rows")
        self.count, self.dtype = int(shape[0]), dtype
        self._start = self._fh.tell()
        size = p.stat().st_size - self._start
        if size < self.count * 3 * dtype.itemsize:
            self._fh.close()
            raise FileError(p, f"truncated: the header declares {self.count} rows, the file holds "
                               f"{size // (3 * dtype.itemsize)}")
        if self.count == 0:
            self._fh.close()
            raise FileError(p, "no points: the array has 0 rows, expected at least 1")

    def chunks(self, size: int = CHUNK):
        self._fh.seek(self._start)
        done = 0
        while done < self.count:
            k = min(size, self.count - done)
            raw = self._fh.read(k * 3 * self.dtype.itemsize)
            yield np.frombuffer(raw, dtype=self.dtype).reshape(k, 3).astype(np.float64)
            done += k

    def close(self):
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _readers():
    from .io import las

    table = dict(las.CHUNKED)
    table[".npy"] = NpyChunks
    return table


def streamable(path) -> bool:
    """True when :func:`open_chunks` can read ``path`` (by its suffix)."""
    return Path(os.fspath(path)).suffix.lower() in _readers()


def open_chunks(path):
    """Open a file for reading its points in chunks: an object with ``count``, ``chunks(size)``
    (yielding ``(k, 3)`` float64 in file order) and ``close()``."""
    p = check_readable(path)
    reader = _readers().get(p.suffix.lower())
    if reader is None:
        raise FileError(p, f"cannot be read in chunks (--stream reads {', '.join(sorted(_readers()))})")
    return reader(p)


def point_count(path) -> int | None:
    """The number of points of a streamable file from its header alone, else ``None``."""
    if not streamable(path):
        return None
    try:
        with open_chunks(path) as r:
            return r.count
    except FileError:
        return None          # the in-memory loader reports it


# ------------------------------------------------------------------------------------------------
# the passes


class _Moments:
    """Running weighted moments of paired chunks (Chan et al.'s pairwise update)."""

    def __init__(self):
        self.total = 0.0
        self.mp = self.mq = None         # means, relative to the provisional centres c0, d0
        self.c0 = self.d0 = None
        self.B = np.zeros((3, 3))
        self.spp = self.sqq = 0.0

    def add(self, P, Q, w):
        if self.c0 is None:
            self.c0, self.d0 = P.mean(axis=0), Q.mean(axis=0)
            self.mp, self.mq = np.zeros(3), np.zeros(3)
        x = P - self.c0
        y = Q - self.d0
        if w is None:
            wc = float(len(x))
            mx, my = x.mean(axis=0), y.mean(axis=0)
            x -= mx
            y -= my
            Bc = x.T @ y
            spp, sqq = float(np.einsum("ij,ij->", x, x)), float(np.einsum("ij,ij->", y, y))
        else:
            wc = float(w.sum())
            if wc == 0:
                return
            mx, my = (w @ x) / wc, (w @ y) / wc
            x -= mx
            y -= my
            wy = y * w[:, None]
            Bc = x.T @ wy
            spp, sqq = float(np.einsum("i,ij,ij->", w, x, x)), float(np.einsum("ij,ij->", wy, y))
        n = self.total + wc
        f = self.total * wc / n
        dx, dy = mx - self.mp, my - self.mq
        self.B += Bc + f * np.outer(dx, dy)
        self.spp += spp + f * float(dx @ dx)
        self.sqq += sqq + f * float(dy @ dy)
        self.mp += dx * (wc / n)
        self.mq += dy * (wc / n)
        self.total = n


def _nonfinite(path, A, first_index):
    bad = ~np.isfinite(A).all(axis=1)
    i = int(np.argmax(bad))
    return InputError(f"{path}: point {first_index + i} has NaN or Inf coordinates (and {int(bad.sum()) - 1} more "
                      "in its chunk); use --drop-invalid to drop those pairs")


def _pairs(source, target, si, ti, weights, size):
    """Yield ``(P, Q, w, first pair index)`` chunks of the pairs."""
    if si is None:
        with open_chunks(source) as a, open_chunks(target) as b:
            if a.count != b.count:
                raise InputError(f"{source} has {a.count} points and {target} has {b.count}: without "
                                 "--correspondences points pair by index, so the counts must be equal")
            start = 0
            for P, Q in zip(a.chunks(size), b.chunks(size)):
                w = None if weights is None else weights[start:start + len(P)]
                yield P, Q, w, start
                start += len(P)
        return
    P, Q = _gather(source, si, size), _gather(target, ti, size)
    for s in range(0, len(P), size):
        yield P[s:s + size], Q[s:s + size], None if weights is None else weights[s:s + size], s


def _gather(path, index, size):
    """``points[index]`` of a file read in chunks (one pass; ``index`` checked against the count)."""
    out = np.empty((len(index), 3))
    order = np.argsort(index, kind="stable")
    sorted_index = index[order]
    with open_chunks(path) as r:
        start = 0
        for chunk in r.chunks(size):
            lo, hi = np.searchsorted(sorted_index, [start, start + len(chunk)])
            sel = order[lo:hi]
            out[sel] = chunk[index[sel] - start]
            start += len(chunk)
    return out


class StreamFit:
    """What :func:`fit_streamed` found: ``transform`` (T_target_source), ``data`` (the JSON fields the
    in-memory path's ``Registration.to_dict`` has), ``sample`` (subsampled pairs ``(P, Q)``),
    ``dropped`` and ``degeneracy``."""

    def __init__(self, transform, data, sample, dropped, degeneracy):
        self.transform, self.data, self.sample, self.dropped, self.degeneracy = (
            transform, data, sample, dropped, degeneracy)


def _clean(P, Q, w, start, source, target, drop_invalid):
    """Drop (or refuse) pairs with NaN/Inf; returns ``(P, Q, w, dropped)``."""
    okP, okQ = np.isfinite(P).all(axis=1), np.isfinite(Q).all(axis=1)
    if okP.all() and okQ.all():
        return P, Q, w, 0
    if not drop_invalid:
        raise _nonfinite(source, P, start) if not okP.all() else _nonfinite(target, Q, start)
    keep = okP & okQ
    return P[keep], Q[keep], None if w is None else w[keep], int((~keep).sum())


def fit_streamed(source, target, *, correspondences=None, weights=None, scale=False, method="rotor",
                 drop_invalid=False, allow_degenerate=False, sample_points=1_000_000, size=CHUNK) -> StreamFit:
    """Register two streamable files in two passes over their chunks (module docstring).

    Parameters
    ----------
    source, target : path-like
        Files :func:`open_chunks` reads.
    correspondences, weights : path-like, optional
        As for ``rotorreg align`` (read by :func:`rotorreg.io.load_correspondences` / ``load_weights``).
    scale, method, drop_invalid, allow_degenerate
        As in :func:`rotorreg.pipeline.align_files`.
    sample_points : int
        At most this many pairs are kept (evenly spaced) in ``StreamFit.sample``.

    Returns
    -------
    StreamFit

    Raises
    ------
    InputError, FileError, DegenerateError
        As the in-memory path does.
    """
    from .io import load_correspondences, load_weights

    ns, nt = (open_chunks(p) for p in (source, target))
    counts = (ns.count, nt.count)
    ns.close()
    nt.close()
    si = ti = w = None
    if correspondences is not None:
        si, ti, w = load_correspondences(correspondences, *counts)
    elif counts[0] != counts[1]:
        raise InputError(f"{source} has {counts[0]} points and {target} has {counts[1]}: without "
                         "--correspondences points pair by index, so the counts must be equal")
    npairs = counts[0] if si is None else len(si)
    if weights is not None:
        if w is not None:
            from .errors import UsageError

            raise UsageError("weights given twice: in the correspondence file's third column and with --weights")
        w = load_weights(weights, npairs)
    if w is not None:
        if not np.isfinite(w).all() or (w < 0).any() or not (w > 0).any():
            raise InputError("weights must be finite, non-negative and not all zero")
        w = np.ldexp(w, -np.frexp(w.max())[1])     # as the in-memory path: largest weight in [1/2, 1)

    # pass 1: the moments
    m = _Moments()
    dropped = 0
    for P, Q, wc, start in _pairs(source, target, si, ti, w, size):
        P, Q, wc, d = _clean(P, Q, wc, start, source, target, drop_invalid)
        dropped += d
        if len(P):
            m.add(P, Q, wc)
    if m.total == 0 or m.c0 is None:
        raise InputError("every pair has NaN or Inf coordinates or zero weight, nothing left to align")
    b = tuple(m.B.ravel().tolist())
    est = ESTIMATORS[method].solve(b, m.spp, m.sqq, True)
    R = est.rotation if est.rotation is not None else np.array(rotation_entries(*est.quaternion)).reshape(3, 3)
    R = np.asarray(R, dtype=np.float64)
    s = float(est.mu1) / m.spp if scale and m.spp > 0 else 1.0
    cp, cq = m.c0 + m.mp, m.d0 + m.mq
    t = cq - s * (R @ cp)
    T = Transform(R, t, s, quaternion=np.asarray(est.quaternion))

    # pass 2: residuals before and after, and the sample
    n = npairs - dropped
    step = max(1, math.ceil(n / sample_points)) if sample_points else n + 1
    r32 = np.empty(n, dtype=np.float64 if n <= EXACT_MEDIAN_PAIRS else np.float32)
    ss_before = ss_after = 0.0
    top = 0.0
    k = 0
    sample_p, sample_q = [], []
    A = s * R.T
    for P, Q, wc, start in _pairs(source, target, si, ti, w, size):
        P, Q, wc, _ = _clean(P, Q, wc, start, source, target, True)
        if not len(P):
            continue
        d0 = Q - P
        d1 = Q - (P @ A + t)
        rb = np.einsum("ij,ij->i", d0, d0)
        ra = np.einsum("ij,ij->i", d1, d1)
        if wc is None:
            ss_before += float(rb.sum())
            ss_after += float(ra.sum())
        else:
            ss_before += float(wc @ rb)
            ss_after += float(wc @ ra)
        ra = np.sqrt(ra)
        top = max(top, float(ra.max()))
        r32[k:k + len(ra)] = ra
        first = (-k) % step
        sample_p.append(P[first::step])
        sample_q.append(Q[first::step])
        k += len(ra)
    total = m.total
    Ps, Qs = np.concatenate(sample_p), np.concatenate(sample_q)
    if est.gap < DEGENERATE_BELOW and not allow_degenerate:
        reason = (f"the rotation is not determined by the data: {_degenerate_reason(Ps, None, None, True)} "
                  f"(degeneracy g_H = {float(est.gap):.3g} < {DEGENERATE_BELOW:g})")
        err = DegenerateError(f"{reason}; pass allow_degenerate=True to get one optimal rotation",
                              degeneracy=float(est.gap))
        err.reason = reason
        raise err
    data = T.to_dict()
    data["centroid_source"] = cp.tolist()
    data["centroid_target"] = cq.tolist()
    data["metrics"] = {"n": int(n), "rmse_before": math.sqrt(ss_before / total), "rmse": math.sqrt(ss_after / total),
                       "max": top, "median": _median(r32)}
    from .registration import ILL_CONDITIONED_BELOW

    data["diagnostics"] = {"degeneracy": float(est.gap), "well_determined": bool(est.gap >= ILL_CONDITIONED_BELOW),
                           "iterations": int(est.iterations)}
    data["method"] = method
    data["streamed"] = True
    return StreamFit(T, data, (Ps, Qs), dropped, float(est.gap))
