"""The compiled passes of a streamed alignment (rotorreg/_kernel/stream.c) against their numpy reference in
rotorreg/stream.py: moments, residuals and the median from the histogram, on stored LAS-like integers (strided,
unaligned views into point records), float32 and float64 rows, with and without weights."""

import numpy as np
import pytest

from rotorreg import kernel, stream

ck = kernel.compiled()
pytestmark = pytest.mark.skipif(ck is None, reason="the compiled kernel is not built")


def _records(n, seed, offset_bytes=1):
    """``(n, 3)`` int32 views of X, Y, Z inside 34-byte records, starting ``offset_bytes`` into a buffer (unaligned)."""
    rng = np.random.default_rng(seed)
    raw = np.zeros(n * 34 + offset_bytes, dtype=np.uint8)
    rec = raw[offset_bytes:].view(np.dtype([("X", "<i4"), ("Y", "<i4"), ("Z", "<i4"), ("rest", "V22")]))
    rec["X"] = rng.integers(-2_000_000, 2_000_000, n)
    rec["Y"] = rng.integers(-2_000_000, 2_000_000, n)
    rec["Z"] = rng.integers(0, 300_000, n)
    ints = raw[offset_bytes:].reshape(n, 34)[:, :12].view("<i4")
    assert not ints.flags.aligned or offset_bytes % 4 == 0
    return ints


def _so(scale, offset):
    return np.array([*scale, *offset], dtype=np.float64)


def _moments_both(chunks, w=None):
    a, b = stream._Moments(), stream._CompiledMoments(ck)
    start = 0
    for P, ps, Q, qs in chunks:
        wc = None if w is None else w[start:start + len(P)]
        a.add(P, ps, Q, qs, wc)
        b.add(P, ps, Q, qs, wc)
        start += len(P)
    return a.result(), b.result(), a.total, b.total


def _close(ra, rb, rel):
    (ba, sppa, sqqa, cpa, cqa), (bb, sppb, sqqb, cpb, cqb) = ra, rb
    scale = max(abs(x) for x in ba)
    assert np.abs(np.array(ba) - np.array(bb)).max() <= rel * scale
    assert sppb == pytest.approx(sppa, rel=rel) and sqqb == pytest.approx(sqqa, rel=rel)
    assert np.abs(cpa - cpb).max() <= 1e-15 * np.abs(cpa).max() + 1e-12 * np.sqrt(sppa / 1e5)
    assert np.abs(cqa - cqb).max() <= 1e-15 * np.abs(cqa).max() + 1e-12 * np.sqrt(sqqa / 1e5)


@pytest.mark.parametrize("weighted", [False, True])
def test_moments_of_stored_integers_match_the_numpy_reference(weighted):
    n = 100_003
    P, Q = _records(n, 1, offset_bytes=1), _records(n, 2, offset_bytes=3)
    ps, qs = _so([1e-3, 1e-3, 1e-4], [512_000.0, 4_180_000.0, 120.0]), _so([0.01] * 3, [-3e5, 1e6, 0.0])
    rng = np.random.default_rng(5)
    w = rng.uniform(0, 2, n) if weighted else None
    if weighted:
        w[:1000] = 0.0                       # the first blocks weigh nothing: the reference comes later
    sizes = [1, 255, 256, 257, 7777, 40_000]
    chunks, s = [], 0
    while s < n:
        k = sizes[len(chunks) % len(sizes)]
        chunks.append((P[s:s + k], ps, Q[s:s + k], qs))
        s += k
    ra, rb, ta, tb = _moments_both(chunks, w)
    assert tb == pytest.approx(ta, rel=1e-13)
    _close(ra, rb, 1e-11)
    # against float64 coordinates computed by numpy (laspy's X·scale + offset), in one chunk
    ra2, rb2, _, _ = _moments_both([(stream._float(P, ps), None, stream._float(Q, qs), None)], w)
    _close(ra, rb2, 1e-11)


def test_moments_of_float_rows_any_stride():
    n = 50_000
    rng = np.random.default_rng(7)
    base = rng.normal(0, 100, (n, 6)) + [5e5, 4e6, 10, 6e5, 4.1e6, 20]
    P64 = base[:, 0:6:2]                       # strided float64 columns
    Q32 = np.asarray(base[:, 3:6], dtype=np.float32)
    ra, rb, _, _ = _moments_both([(P64[s:s + 999], None, Q32[s:s + 999], None) for s in range(0, n, 999)])
    _close(ra, rb, 1e-11)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_residuals_and_median_match_the_numpy_reference(dtype):
    n = 30_001
    P = _records(n, 3, offset_bytes=2)
    ps = _so([1e-3] * 3, [512_000.0, 4_180_000.0, 120.0])
    Pf = stream._float(P, ps)
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    Q = Pf @ R.T + [10.0, -5.0, 2.0] + np.random.default_rng(4).normal(0, 0.01, (n, 3))
    w = np.random.default_rng(6).uniform(0, 1, n)
    A = np.ascontiguousarray(R.T)
    cp, cq = Pf.mean(axis=0), Q.mean(axis=0)
    for weights in (None, w):
        out, hist = np.empty(n, dtype), np.zeros(1 << 16, np.uint64)
        sa, sb, mx = ck.stream_residuals(P, ps, Q, None, weights, A.ravel(), cp, cq, out, hist)
        ra, rb = stream._squared_residuals(Pf, Q, A, cp, cq)
        # to the rounding of the centred coordinates (|p − c_p| up to ~2000 here), and of float32 storage
        ulp = 8 * np.finfo(float).eps * np.abs(Pf - cp).max()
        rel = 6e-8 if dtype == np.float32 else 0.0
        assert (np.abs(np.sqrt(out.astype(np.float64)) - np.sqrt(ra)) <= ulp + rel * np.sqrt(ra)).all()
        ref_a, ref_b = (ra.sum(), rb.sum()) if weights is None else (weights @ ra, weights @ rb)
        assert sa == pytest.approx(ref_a, rel=1e-12) and sb == pytest.approx(ref_b, rel=1e-12)
        assert mx == pytest.approx(ra.max(), rel=1e-12)
        assert int(hist.sum()) == n
        median = stream._median_of_squares(out, hist)
        assert median == stream._median_of_squares(out)                  # the same value as a full partition
        assert median == float(np.median(np.sqrt(out.astype(np.float64))))
        assert stream._median_of_squares(out[:-1], _hist(out[:-1])) == float(np.median(np.sqrt(
            out[:-1].astype(np.float64))))


def _hist(r2):
    bits = r2.view(np.uint32 if r2.dtype == np.float32 else np.uint64) >> (8 * r2.dtype.itemsize - 16)
    return np.bincount(bits.astype(np.int64), minlength=1 << 16).astype(np.uint64)


def test_fit_streamed_compiled_equals_numpy(tmp_path):
    laspy = pytest.importorskip("laspy")
    n = 70_000
    rng = np.random.default_rng(9)
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = np.array([1e-3] * 3), np.array([500_000.0, 4_000_000.0, 0.0])
    rec = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    rec.X, rec.Y = rng.integers(0, 500_000, n), rng.integers(0, 500_000, n)
    rec.Z = rng.integers(0, 50_000, n)
    las = laspy.LasData(header, rec)
    las.write(str(tmp_path / "s.las"))
    from rotorreg.io import las as rlas
    from rotorreg.transform import Transform

    c, s = np.cos(0.2), np.sin(0.2)
    rlas.write_moved(tmp_path / "s.las", tmp_path / "t.las", Transform([[c, -s, 0], [s, c, 0], [0, 0, 1]], [3, 2, 1]))
    w = rng.uniform(0.5, 1.5, n)
    np.savetxt(tmp_path / "w.txt", w)
    fits = []
    for name in ("numpy", "compiled"):
        kernel.select(name)
        try:
            fits.append(stream.fit_streamed(tmp_path / "s.las", tmp_path / "t.las", weights=tmp_path / "w.txt",
                                            size=9999))
        finally:
            kernel.select("auto")
    a, b = fits
    assert np.abs(a.transform.rotation - b.transform.rotation).max() < 1e-12
    # the translation c_q − R·c_p carries the rounding of coordinates ~4e6 (ulp 4.7e-10)
    assert np.abs(a.transform.translation - b.transform.translation).max() < 4 * np.spacing(4.5e6)
    for key in ("rmse", "rmse_before", "max", "median"):
        assert b.data["metrics"][key] == pytest.approx(a.data["metrics"][key], rel=1e-9), key


def test_bad_arguments_are_errors():
    st = np.zeros(47)
    P = np.zeros((4, 3))
    with pytest.raises(ValueError):
        ck.stream_moments(st, np.zeros((4, 2)), None, P, None, None)
    with pytest.raises(ValueError):
        ck.stream_moments(st, np.zeros((4, 3), dtype=">f8"), None, P, None, None)
    with pytest.raises(ValueError):
        ck.stream_moments(st, np.zeros((4, 3), dtype=np.int32), None, P, None, None)      # no scale/offset
    with pytest.raises(ValueError):
        ck.stream_moments(st, P, None, np.zeros((5, 3)), None, None)
    with pytest.raises(ValueError):
        ck.stream_moments(np.zeros(46), P, None, P, None, None)
