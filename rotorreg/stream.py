"""Alignment of files larger than memory: the estimator's moments in one pass over chunks, the residual
metrics in a second, never both files in memory.

What the estimators need is the cross-covariance ``B``, the sums of squares and the centroids
(docs/method.md; :data:`rotorreg.estimators.ESTIMATORS` ``solve(b, spp, sqq, single)``). Here they
are accumulated chunk by chunk, by the compiled kernel (``stream_moments`` of ``rotorreg/_kernel/stream.c``:
blocks of 256 pairs, the first centred at its mean, every later one at the running mean and corrected by
its residual mean, merged by Welford/Chan updates) straight from the rows as stored (a LAS file's
integers scaled in its loop), or by the numpy reference :class:`_Moments` where it is not built: each
chunk shifted by a provisional centre of its own (the mean of a strided sample of it), centred exactly and
merged with the pairwise update of Chan, Golub and LeVeque (1979): ``B ← B + B_c + (W·W_c/(W + W_c)) δp δqᵀ``.
Either way a georeferenced offset of ~1e6 is removed before any product.

Readers (:func:`open_chunks`, by suffix): LAS (:class:`rotorreg.io.las.LasRecords`, without laspy) and LAZ
(:class:`rotorreg.io.las.LasChunks`), E57 (:class:`rotorreg.io.e57.E57Chunks`, one scan), binary PLY
(:class:`rotorreg.io.ply.PlyChunks`), text tables (:class:`rotorreg.io.text.TextChunks`, parsed once and
spilled) and ``.npy`` (:class:`NpyChunks`). Points pair by index, or through a correspondence file: then
the paired coordinates are gathered first (one pass over each file; 48 bytes per pair are held, the
files never). Weights are held (8 bytes per pair).

The second pass computes the squared residuals ``|(q − c_q) − sR(p − c_p)|²`` (centred: the data's offset
does not round them): RMSE before and after and the maximum exactly, the median from the squared residuals
kept in float64 up to :data:`EXACT_MEDIAN_PAIRS` pairs and as float32 above (4 bytes per pair; relative error
of the median ≤ 3e-8), selected through a histogram of their top 16 bits, and an evenly spaced subsample of
the pairs for the recording.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .errors import DegenerateError, FileError, InputError
from .estimators import ESTIMATORS
from .files import check_readable
from .kernel import compiled
from .registration import DEGENERATE_BELOW, _degenerate_reason
from .transform import Transform, rotation_entries

__all__ = ["AUTO_STREAM_POINTS", "CHUNK", "streamable", "point_count", "open_chunks", "StreamFit", "fit_streamed"]

#: ``stream=None`` streams when both files can be streamed and one holds at least this many points.
AUTO_STREAM_POINTS = 5_000_000
#: Pairs per chunk.
CHUNK = 1 << 18
_BLOCK = 32768
#: Up to this many pairs the residuals are kept as float64 for the median, above it as float32.
EXACT_MEDIAN_PAIRS = 4 << 20


class NpyChunks:
    """An ``(n, 3)`` ``.npy`` file read in chunks of rows (C order, any real dtype), without a memory map."""

    def __init__(self, path):
        self.path = p = Path(os.fspath(path))
        self._fh = open(p, "rb")
        try:
            version = np.lib.format.read_magic(self._fh)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read_header(self._fh)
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
        if size > self.count * 3 * dtype.itemsize:
            self._fh.close()
            raise FileError(p, f"trailing bytes after the array: its header declares {shape} {dtype}, the file holds "
                               f"{size - self.count * 3 * dtype.itemsize} bytes more")

    def chunks(self, size: int = CHUNK):
        for rows, _ in self.raw_chunks(size):
            yield rows.astype(np.float64)

    def raw_chunks(self, size: int = CHUNK):
        """Yield ``(rows, None)``: ``(k, 3)`` rows as stored where float32/float64 in native order, else float64."""
        self._fh.seek(self._start)
        native = self.dtype.isnative and self.dtype.kind == "f" and self.dtype.itemsize in (4, 8)
        done = 0
        while done < self.count:
            k = min(size, self.count - done)
            raw = self._fh.read(k * 3 * self.dtype.itemsize)
            rows = np.frombuffer(raw, dtype=self.dtype).reshape(k, 3)
            yield (rows if native else rows.astype(np.float64)), None
            done += k

    def close(self):
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _readers():
    from .io import e57, las, ply, text

    table = {**las.CHUNKED, **ply.CHUNKED, **text.CHUNKED, **e57.CHUNKED}
    table[".npy"] = NpyChunks
    return table


#: What ``--stream`` reads, for messages.
STREAMABLE = ".las .laz .e57 .npy .ply (binary) .xyz .xyzn .xyzrgb .pts .txt .csv (points, not trajectories)"


def why_not_streamable(path) -> str | None:
    """Why :func:`open_chunks` cannot read ``path`` (by its suffix, and for a format that streams only in some
    of its forms, PLY: binary, by its header), or ``None`` when it can."""
    reader = _readers().get(Path(os.fspath(path)).suffix.lower())
    if reader is None:
        return f"cannot be read in chunks; streamable formats: {STREAMABLE}"
    check = getattr(reader, "why_not", None)
    return None if check is None else check(path)


def streamable(path) -> bool:
    """True when :func:`open_chunks` can read ``path`` (:func:`why_not_streamable`)."""
    return why_not_streamable(path) is None


def open_chunks(path, selection=None):
    """Open a file for reading its points in chunks: an object with ``count``, ``chunks(size)``
    (yielding ``(k, 3)`` float64 in file order), ``raw_chunks(size)`` (yielding ``(rows, scale_offset)``:
    :func:`_float`) and ``close()``. ``selection``: an E57 file's ``{"scan": index or None, "frame": ...}``."""
    p = check_readable(path)
    reader = _readers().get(p.suffix.lower())
    if reader is None:
        raise FileError(p, f"cannot be read in chunks (--stream reads {', '.join(sorted(_readers()))})")
    return reader(p, **selection) if selection and p.suffix.lower() == ".e57" else reader(p)


def point_count(path) -> int | None:
    """The number of points of a streamable file from its header alone, else ``None`` (a text table has no
    header count: reading it is parsing it)."""
    from .io import text

    if not streamable(path) or _readers().get(Path(os.fspath(path)).suffix.lower()) is text.TextChunks:
        return None
    from .errors import RotorregError

    try:
        with open_chunks(path) as r:
            return r.count
    except RotorregError:
        return None          # the in-memory loader reports it (an E57 of several scans: --scan)


# ------------------------------------------------------------------------------------------------
# the passes


class _CompiledMoments:
    """:class:`_Moments` computed by the compiled kernel (``stream_moments`` of ``rotorreg/_kernel/stream.c``),
    straight from the stored rows: integers scaled in its loop, blocks of 256 centred at the running mean."""

    def __init__(self, ck):
        self._ck = ck
        self._state = np.zeros(47)

    @property
    def total(self):
        return float(self._state[0])

    def add(self, P, ps, Q, qs, w):
        self._ck.stream_moments(self._state, P, ps, Q, qs, w)

    def result(self):
        st = self._state
        M = (st[13:24] + st[24:35]) + st[35:46]
        b = tuple(M[:9].tolist())
        return b, float(M[9]), float(M[10]), st[1:4] + st[7:10], st[4:7] + st[10:13]


class _Moments:
    """Running weighted moments of paired chunks: each chunk is shifted by its own provisional centre
    (the mean of a strided sample of it; the subtraction is exact for coordinates far from zero),
    reduced to its centred 6×6 Gram matrix of ``[p, q]`` by one BLAS product, and merged by the
    pairwise update of Chan, Golub and LeVeque, with every mean kept relative to the first chunk's
    centre, so no sum ever carries the data's offset."""

    def __init__(self):
        self.G = np.zeros((6, 6))       # centred Gram matrix of [p, q] so far
        self.origin = None              # (6,) the first chunk's provisional centre
        self.mean = None                # (6,) weighted mean so far, relative to origin
        self.total = 0.0
        self._buf = None

    def add(self, P, ps, Q, qs, w):
        P, Q = _float(P, ps), _float(Q, qs)
        for s in range(0, len(P), _BLOCK):      # short BLAS sums: rounding grows with the length summed
            self._add(P[s:s + _BLOCK], Q[s:s + _BLOCK], None if w is None else w[s:s + _BLOCK])

    def _add(self, P, Q, w):
        k = len(P)
        step = max(1, k // 1024)
        c = np.concatenate([P[::step].mean(axis=0), Q[::step].mean(axis=0)])
        if self._buf is None or len(self._buf) < k:
            self._buf = np.empty((k, 6))
        M = self._buf[:k]
        np.subtract(P, c[:3], out=M[:, :3])
        np.subtract(Q, c[3:], out=M[:, 3:])
        if w is None:
            wc = float(k)
            G = M.T @ M
            s = M.sum(axis=0)
        else:
            wc = float(w.sum())
            if wc == 0:
                return
            G = M.T @ (M * w[:, None])
            s = w @ M
        mu = s / wc
        G -= wc * np.outer(mu, mu)
        if self.origin is None:
            self.origin = c
        mu += c - self.origin           # c − origin: exact (Sterbenz) for coordinates far from zero
        if self.mean is None:
            self.G, self.mean, self.total = G, mu, wc
            return
        n = self.total + wc
        d = mu - self.mean
        self.G += G + (self.total * wc / n) * np.outer(d, d)
        self.mean = self.mean + d * (wc / n)
        self.total = n

    def result(self):
        """``(b (9,), spp, sqq, centroid_source, centroid_target)`` of the centred pairs."""
        G = self.G
        b = tuple(G[:3, 3:].ravel().tolist())
        centroid = self.origin + self.mean
        return b, float(np.trace(G[:3, :3])), float(np.trace(G[3:, 3:])), centroid[:3], centroid[3:]


def _nonfinite(path, A, first_index):
    bad = ~np.isfinite(A).all(axis=1)
    i = int(np.argmax(bad))
    return InputError(f"{path}: point {first_index + i} has NaN or Inf coordinates (and {int(bad.sum()) - 1} more "
                      "in its chunk); use --drop-invalid to drop those pairs")


class _Replay:
    """The chunks of one file, pass after pass: the first pass reads the file; later ones read it again,
    or, for a compressed file (where decoding is the cost), replay a temporary spill of its stored
    integers (12 bytes per point, on disk, never in memory)."""

    def __init__(self, reader):
        self.reader = reader
        self.count = reader.count
        self._spill = None
        self._passes = 0

    def chunks(self, size):
        """Yield ``(rows, scale_offset)`` chunks (:func:`_float` turns one into float64 coordinates)."""
        r = self.reader
        first = self._passes == 0
        self._passes += 1
        if not getattr(r, "compressed", False) or not hasattr(r, "integers"):
            yield from r.raw_chunks(size)
            return
        so = r.scale_offset
        if first:
            import tempfile

            self._spill = tempfile.TemporaryFile(prefix="rotorreg-stream-")
            for ints in r.integers(size):
                self._spill.write(memoryview(np.ascontiguousarray(ints)).cast("B"))
                yield ints, so
            return
        self._spill.seek(0)
        buf = np.empty((min(size, self.count), 3), dtype=np.int32)
        done = 0
        while done < self.count:
            k = min(len(buf), self.count - done)
            self._spill.readinto(memoryview(buf[:k]).cast("B"))
            yield buf[:k], so
            done += k

    def close(self):
        if self._spill is not None:
            self._spill.close()
        self.reader.close()


class _Pairs:
    """The pairs of two files in chunks ``(P, Q, w, first pair index)``, by index or through correspondences
    (then gathered once, on the first pass)."""

    def __init__(self, source, target, si, ti, weights, size, selections=(None, None)):
        self.source, self.target, self.weights, self.size = source, target, weights, size
        self.a, self.b = _Replay(open_chunks(source, selections[0])), None
        try:
            self.b = _Replay(open_chunks(target, selections[1]))
        except BaseException:
            self.a.close()
            raise
        self.counts = (self.a.count, self.b.count)
        self.si, self.ti = si, ti
        self._gathered = None

    def __iter__(self):
        """Yield ``(P, p_so, Q, q_so, w, start)``: rows and their scale/offset (:func:`_float`) per file."""
        size, w = self.size, self.weights
        if self.si is None:
            start = 0
            for (P, ps), (Q, qs) in zip(self.a.chunks(size), self.b.chunks(size)):
                yield P, ps, Q, qs, None if w is None else w[start:start + len(P)], start
                start += len(P)
            return
        if self._gathered is None:
            self._gathered = (_gather(self.a, self.si, size), _gather(self.b, self.ti, size))
        P, Q = self._gathered
        for s in range(0, len(P), size):
            yield P[s:s + size], None, Q[s:s + size], None, None if w is None else w[s:s + size], s

    def close(self):
        for r in (self.a, self.b):
            if r is not None:
                r.close()


def _gather(replay, index, size):
    """``points[index]`` of a file read in chunks (one pass; ``index`` already checked against the count)."""
    out = np.empty((len(index), 3))
    order = np.argsort(index, kind="stable")
    sorted_index = index[order]
    start = 0
    for chunk, so in replay.chunks(size):
        lo, hi = np.searchsorted(sorted_index, [start, start + len(chunk)])
        sel = order[lo:hi]
        out[sel] = _float(chunk[index[sel] - start], so)
        start += len(chunk)
    return out


def _float(rows, so):
    """``(k, 3)`` float64 coordinates of a chunk: stored integers ``X·scale + offset`` (``so``: the scales, then
    the offsets; as laspy computes them), or float rows as they are."""
    if so is None:
        return np.asarray(rows, dtype=np.float64)
    out = rows.astype(np.float64)
    out *= so[:3]
    out += so[3:]
    return out


_RBLOCK = 16384     # rows per BLAS product in the residual pass: one (N, 3) @ (3, 3) call is ~80× slower


def _squared_residuals(P, Q, A, cp, cq):
    """``|(q − c_q) − (p − c_p)·A|²`` (the residual of ``q ≈ p·A + t``, ``t = c_q − c_p·A``, centred: no offset of
    the data rounds the product) and ``|q − p|²`` per pair, ``(k,)`` each, in cache-sized blocks."""
    k = len(P)
    after, before = np.empty(k), np.empty(k)
    buf, u = np.empty((min(k, _RBLOCK), 3)), np.empty((min(k, _RBLOCK), 3))
    for s in range(0, k, _RBLOCK):
        e = min(k, s + _RBLOCK)
        d, x = buf[:e - s], u[:e - s]
        np.subtract(P[s:e], cp, out=x)
        np.matmul(x, A, out=d)
        np.subtract(Q[s:e], cq, out=x)
        np.subtract(x, d, out=d)
        np.einsum("ij,ij->i", d, d, out=after[s:e])
        np.subtract(Q[s:e], P[s:e], out=d)
        np.einsum("ij,ij->i", d, d, out=before[s:e])
    return after, before


_MEDIAN_BLOCK = 1 << 20


def _median_of_squares(r2, hist=None) -> float:
    """The median of ``sqrt(r2)`` (``r2`` ≥ 0): the middle squared value(s) selected, then their roots. With
    ``hist`` (counts of the top 16 bits of ``r2``'s values, which order non-negative floats) only the values
    in the bin of each middle rank are partitioned."""
    n = r2.size
    ranks = [n // 2] if n % 2 else [n // 2 - 1, n // 2]
    if hist is None:
        part = np.partition(r2, ranks)
        mid = [float(part[j]) for j in ranks]
    else:
        bits = r2.view(np.uint32 if r2.dtype == np.float32 else np.uint64)
        shift = 8 * r2.dtype.itemsize - 16
        cum = np.cumsum(hist)
        mid, held = [], {}
        for j in ranks:
            b = int(np.searchsorted(cum, j, side="right"))
            if b not in held:          # the values in bin b, gathered block by block (no (n,) temporaries)
                held[b] = np.sort(np.concatenate([r2[s:s + _MEDIAN_BLOCK][(bits[s:s + _MEDIAN_BLOCK] >> shift) == b]
                                                  for s in range(0, n, _MEDIAN_BLOCK)]))
            mid.append(float(held[b][j - (int(cum[b - 1]) if b else 0)]))
    roots = [math.sqrt(v) for v in mid]
    return roots[0] if n % 2 else 0.5 * (roots[0] + roots[1])


class StreamFit:
    """What :func:`fit_streamed` found: ``transform`` (T_target_source), ``data`` (the JSON fields the
    in-memory path's ``Registration.to_dict`` has), ``sample`` (subsampled pairs ``(P, Q)``),
    ``dropped`` and ``degeneracy``."""

    def __init__(self, transform, data, sample, dropped, degeneracy):
        self.transform, self.data, self.sample, self.dropped, self.degeneracy = (
            transform, data, sample, dropped, degeneracy)


def _prepare(ck, P, ps, Q, qs, w, start, source, target, drop_invalid):
    """A chunk pair as the moments and residuals take it: ``(P, p_so, Q, q_so, w, dropped)``. Stored integers
    stay integers for the compiled kernel (scaled in its loop) and are scaled here for the numpy one; float rows
    are checked for NaN/Inf (:func:`_clean`)."""
    if ps is not None and qs is not None and ck is not None:
        return P, ps, Q, qs, w, 0                       # integers are finite
    if ps is not None or ck is None:
        P = _float(P, ps)
    if qs is not None or ck is None:
        Q = _float(Q, qs)
    P, Q, w, d = _clean(P, Q, w, start, source, target, drop_invalid)
    return P, None, Q, None, w, d


def _clean(P, Q, w, start, source, target, drop_invalid):
    """Drop (or refuse) pairs with NaN/Inf; returns ``(P, Q, w, dropped)``."""
    with np.errstate(over="ignore", invalid="ignore"):
        if math.isfinite(float(P.sum()) + float(Q.sum())):     # the common case, without (k, 3) row reductions
            return P, Q, w, 0
    okP, okQ = np.isfinite(P).all(axis=1), np.isfinite(Q).all(axis=1)
    if okP.all() and okQ.all():
        return P, Q, w, 0
    if not drop_invalid:
        raise _nonfinite(source, P, start) if not okP.all() else _nonfinite(target, Q, start)
    keep = okP & okQ
    return P[keep], Q[keep], None if w is None else w[keep], int((~keep).sum())


def fit_streamed(source, target, *, correspondences=None, weights=None, scale=False, method="rotor",
                 drop_invalid=False, allow_degenerate=False, sample_points=1_000_000, size=CHUNK,
                 selections=(None, None)) -> StreamFit:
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
    selections : (dict or None, dict or None)
        The source's and the target's E57 scan and frame (``{"scan": ..., "frame": ...}``).

    Returns
    -------
    StreamFit

    Raises
    ------
    InputError, FileError, DegenerateError
        As the in-memory path does.
    """
    pairs = _Pairs(source, target, None, None, None, size, selections)
    try:
        return _fit(pairs, correspondences, weights, scale, method, drop_invalid, allow_degenerate, sample_points)
    finally:
        pairs.close()


def _fit(pairs, correspondences, weights, scale, method, drop_invalid, allow_degenerate, sample_points):
    from .io import load_correspondences, load_weights

    source, target, counts = pairs.source, pairs.target, pairs.counts
    w = None
    if correspondences is not None:
        pairs.si, pairs.ti, w = load_correspondences(correspondences, *counts)
    elif counts[0] != counts[1]:
        raise InputError(f"{source} has {counts[0]} points and {target} has {counts[1]}: without "
                         "--correspondences points pair by index, so the counts must be equal")
    npairs = counts[0] if pairs.si is None else len(pairs.si)
    if weights is not None:
        if w is not None:
            from .errors import UsageError

            raise UsageError("weights given twice: in the correspondence file's third column and with --weights")
        w = load_weights(weights, npairs)
    if w is not None:
        if not np.isfinite(w).all() or (w < 0).any() or not (w > 0).any():
            raise InputError("weights must be finite, non-negative and not all zero")
        w = np.ldexp(w, -np.frexp(w.max())[1])     # as the in-memory path: largest weight in [1/2, 1)
    pairs.weights = w

    # pass 1: the moments
    ck = compiled()
    m = _Moments() if ck is None else _CompiledMoments(ck)
    dropped = 0
    step = max(1, math.ceil(npairs / sample_points)) if sample_points else npairs + 1
    sample_p, sample_q = [], []
    for P, ps, Q, qs, wc, start in pairs:
        P, ps, Q, qs, wc, d = _prepare(ck, P, ps, Q, qs, wc, start, source, target, drop_invalid)
        dropped += d
        if len(P):
            m.add(P, ps, Q, qs, wc)
            first = (-(start - dropped + d)) % step
            sample_p.append(np.array(_float(P[first::step], ps), dtype=np.float64))
            sample_q.append(np.array(_float(Q[first::step], qs), dtype=np.float64))
    if not m.total > 0:
        raise InputError("every pair has NaN or Inf coordinates or zero weight, nothing left to align")
    b, spp, sqq, cp, cq = m.result()
    est = ESTIMATORS[method].solve(b, spp, sqq, True)
    R = est.rotation if est.rotation is not None else np.array(rotation_entries(*est.quaternion)).reshape(3, 3)
    R = np.asarray(R, dtype=np.float64)
    s = float(est.mu1) / spp if scale and spp > 0 else 1.0
    t = cq - s * (R @ cp)
    T = Transform(R, t, s, quaternion=np.asarray(est.quaternion))

    Ps, Qs = np.concatenate(sample_p), np.concatenate(sample_q)
    if est.gap < DEGENERATE_BELOW and not allow_degenerate:
        reason = (f"the rotation is not determined by the data: {_degenerate_reason(Ps, None, None, True)} "
                  f"(degeneracy g_H = {float(est.gap):.3g} < {DEGENERATE_BELOW:g})")
        err = DegenerateError(f"{reason}; pass allow_degenerate=True to get one optimal rotation",
                              degeneracy=float(est.gap))
        err.reason = reason
        raise err

    # pass 2: residuals before and after
    n = npairs - dropped
    r2 = np.empty(n, dtype=np.float64 if n <= EXACT_MEDIAN_PAIRS else np.float32)
    hist = np.zeros(1 << 16, dtype=np.uint64) if ck is not None else None
    ss_before = ss_after = 0.0
    top = 0.0
    k = 0
    A = s * R.T
    At = np.ascontiguousarray(A, dtype=np.float64).ravel()
    for P, ps, Q, qs, wc, start in pairs:
        P, ps, Q, qs, wc, _ = _prepare(ck, P, ps, Q, qs, wc, start, source, target, True)
        if not len(P):
            continue
        out = r2[k:k + len(P)]
        if ck is not None:
            sa, sb, mx = ck.stream_residuals(P, ps, Q, qs, wc, At, cp, cq, out, hist)
        else:
            ra, rb = _squared_residuals(P, Q, A, cp, cq)
            sa, sb = (float(ra.sum()), float(rb.sum())) if wc is None else (float(wc @ ra), float(wc @ rb))
            mx = float(ra.max())
            out[:] = ra
        ss_after += sa
        ss_before += sb
        top = max(top, mx)
        k += len(P)
    total = m.total
    data = T.to_dict()
    data["centroid_source"] = cp.tolist()
    data["centroid_target"] = cq.tolist()
    data["metrics"] = {"n": int(n), "rmse_before": math.sqrt(ss_before / total), "rmse": math.sqrt(ss_after / total),
                       "max": math.sqrt(top), "median": _median_of_squares(r2, hist)}
    from .registration import ILL_CONDITIONED_BELOW

    data["diagnostics"] = {"degeneracy": float(est.gap), "well_determined": bool(est.gap >= ILL_CONDITIONED_BELOW),
                           "iterations": int(est.iterations)}
    data["method"] = method
    data["streamed"] = True
    fit = StreamFit(T, data, (Ps, Qs), dropped, float(est.gap))
    fit.counts = counts
    return fit
