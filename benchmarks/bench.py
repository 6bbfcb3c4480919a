"""rotorreg against its peers, measured side by side in one run: ``python benchmarks/bench.py [--only ...]``.

Needs the ``bench`` extra (``pip install -e ".[bench]"``: scipy, open3d).

Times are the best of several repeats (the minimum is the least noisy estimate on a shared machine);
ratios are rotorreg's time over the peer's, so < 1 means rotorreg is faster. Nothing here asserts.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

import rotorreg


def _best(fn, target_seconds=0.4, repeat=5, max_number=100_000, timer=time.perf_counter):
    """Best time per call in seconds: calibrate the loop count, then take the minimum of ``repeat`` runs.
    ``timer=time.process_time`` gives CPU time (all threads of the process), which other jobs on a shared
    machine disturb much less than wall time."""
    t0 = time.perf_counter()
    fn()
    one = max(time.perf_counter() - t0, 1e-7)
    number = int(min(max_number, max(1, target_seconds / repeat / one)))
    return min(timeit.repeat(fn, number=number, repeat=repeat, timer=timer)) / number


def _fmt_time(s):
    if s is None:
        return "n/a"
    if s < 1e-3:
        return f"{s * 1e6:.2f} us"
    if s < 1:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


def _ratio(a, b):
    return "n/a" if a is None or b is None else f"{a / b:.3f}"


def _open3d():
    try:
        import open3d as o3d
    except Exception as exc:  # noqa: BLE001 - report, don't fail
        print(f"note: open3d cannot be imported ({exc}); its columns show n/a. On Debian/Ubuntu it needs "
              "the system library libusb-1.0-0: apt-get install libusb-1.0-0", file=sys.stderr)
        return None
    return o3d


def _random_pair(n, rng):
    from scipy.spatial.transform import Rotation

    P = rng.standard_normal((n, 3))
    R = Rotation.random(random_state=rng).as_matrix()
    Q = P @ R.T + np.array([0.3, -1.2, 2.0]) + 1e-3 * rng.standard_normal((n, 3))
    return P, Q


def _kabsch(P, Q):
    """numpy SVD-Kabsch with centring and the reflection fix (a peer a user would write)."""
    cp, cq = P.mean(0), Q.mean(0)
    H = (P - cp).T @ (Q - cq)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, cq - R @ cp


#: The authors' C++ LARotorEstimator, µs per call on this machine (docs/method.md): the estimate alone.
AUTHORS_CPP_US = {10: 0.13, 1000: 2.5, 100_000: 295.0, 1_000_000: 5345.0}


def _kernels():
    """The estimator kernels to time: the compiled one where it is built, and the numpy reference."""
    from rotorreg import kernel

    names = ["compiled", "numpy"] if kernel.select("auto") == "compiled" else ["numpy"]
    if names == ["numpy"]:
        print("note: the compiled kernel is not built; only the numpy path is timed", file=sys.stderr)
    return names


def _with_kernel(name, fn):
    from rotorreg import kernel

    kernel.select(name)
    try:
        return fn()
    finally:
        kernel.select("auto")


def bench_register(echo, quick=False):
    """Targets (issue 10): N = 10 and 1,000: ≤ 0.3× Open3D's point-to-point estimation (with its
    conversions); N = 1e5 and 1e6: ≤ 2× the one-pass floor ``numpy.dot(P.ravel(), Q.ravel())`` and
    ≤ 0.1× Open3D. The compiled and the numpy kernel side by side, and the authors' C++ (docs/method.md)."""
    from scipy.spatial.transform import Rotation

    o3d = _open3d()
    kernels = _kernels()
    rng = np.random.default_rng(0)
    sizes = [10, 1000, 100_000] if quick else [10, 1000, 100_000, 1_000_000]
    echo("register(source, target) on random data, noise 1e-3 (best of 5; ratio = rotorreg compiled / peer)")
    header = (f"{'N':>9} {'compiled':>11} {'numpy':>11} {'open3d':>11} {'scipy':>11} {'np-kabsch':>11} "
              f"{'floor':>11} {'C++ paper':>11} {'/open3d':>8} {'/floor':>8} {'/scipy':>8} {'/kabsch':>8} "
              f"{'numpy/o3d':>9} {'cpu':>11} {'floor cpu':>11} {'cpu/floor':>9}")
    echo(header)
    rows = []
    for n in sizes:
        P, Q = _random_pair(n, rng)
        times = {k: _with_kernel(k, lambda: _best(lambda: rotorreg.register(P, Q))) for k in kernels}
        t_ours = times[kernels[0]]
        t_np = times["numpy"]
        t_o3d = None
        if o3d is not None:
            est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
            idx = np.repeat(np.arange(n, dtype=np.int32)[:, None], 2, axis=1)

            def run_o3d():
                a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
                b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Q))
                return est.compute_transformation(a, b, o3d.utility.Vector2iVector(idx))

            t_o3d = _best(run_o3d)
        Pc, Qc = P - P.mean(0), Q - Q.mean(0)
        t_scipy = _best(lambda: Rotation.align_vectors(Qc, Pc))
        t_kabsch = _best(lambda: _kabsch(P, Q))
        Pf, Qf = P.ravel(), Q.ravel()
        t_floor = _best(lambda: np.dot(Pf, Qf))
        c_ours = _with_kernel(kernels[0], lambda: _best(lambda: rotorreg.register(P, Q), timer=time.process_time))
        c_floor = _best(lambda: np.dot(Pf, Qf), timer=time.process_time)
        cpp = AUTHORS_CPP_US.get(n)
        rows.append((n, t_ours, t_np, t_o3d, t_scipy, t_kabsch, t_floor))
        echo(f"{n:>9} {_fmt_time(t_ours):>11} {_fmt_time(t_np):>11} {_fmt_time(t_o3d):>11} {_fmt_time(t_scipy):>11} "
             f"{_fmt_time(t_kabsch):>11} {_fmt_time(t_floor):>11} {_fmt_time(None if cpp is None else cpp * 1e-6):>11} "
             f"{_ratio(t_ours, t_o3d):>8} {_ratio(t_ours, t_floor):>8} {_ratio(t_ours, t_scipy):>8} "
             f"{_ratio(t_ours, t_kabsch):>8} {_ratio(t_np, t_o3d):>9} {_fmt_time(c_ours):>11} {_fmt_time(c_floor):>11} "
             f"{_ratio(c_ours, c_floor):>9}")
    echo("  targets: /open3d <= 0.3 at N = 10, 1000; /floor <= 2 and /open3d <= 0.1 at N = 1e5, 1e6")
    echo("  (cpu: CPU time of the process, all its threads: compiled register and the floor)")
    echo("  (floor: one numpy.dot(P.ravel(), Q.ravel()), a single pass over both arrays; C++ paper: the authors'")
    echo("   LARotorEstimator on this machine, estimate only, docs/method.md)")
    echo("")
    echo("estimate_rotation by method on the same data (us per call at N=10 / ms at N=1e5), per kernel:")
    P10, Q10 = _random_pair(10, rng)
    P5, Q5 = _random_pair(100_000, rng)
    for k in kernels:
        for method in rotorreg.METHODS:
            a = _with_kernel(k, lambda: _best(lambda: rotorreg.estimate_rotation(P10, Q10, method=method)))
            b = _with_kernel(k, lambda: _best(lambda: rotorreg.estimate_rotation(P5, Q5, method=method)))
            echo(f"  {k:<8} {method:<6} {a * 1e6:8.2f} us {b * 1e3:8.3f} ms")
    echo("")
    return rows


def bench_batch(echo, quick=False):
    """Targets (issue 10): B = 100,000 problems of N = 10: ≤ 0.15 µs per problem and ≤ 0.1× batched
    numpy SVD-Kabsch; the authors' C++ does one in 0.13 µs (docs/method.md); ≥ 10× a Python loop over Open3D."""
    o3d = _open3d()
    kernels = _kernels()
    rng = np.random.default_rng(1)
    B = 20_000 if quick else 100_000
    n = 10
    P = rng.standard_normal((B, n, 3))
    from scipy.spatial.transform import Rotation

    R = Rotation.random(B, random_state=rng).as_matrix()
    Q = np.einsum("bij,bnj->bni", R, P) + 1e-3 * rng.standard_normal((B, n, 3))

    def batched_kabsch():
        H = np.swapaxes(P, -1, -2) @ Q
        U, _, Vt = np.linalg.svd(H)
        d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
        V = np.swapaxes(Vt, -1, -2).copy()
        V[..., :, 2] *= d[..., None]
        return V @ np.swapaxes(U, -1, -2)

    times = {k: _with_kernel(k, lambda: _best(lambda: rotorreg.estimate_rotation(P, Q), repeat=3,
                                              target_seconds=1.0) / B) for k in kernels}
    t_ours = times[kernels[0]]
    t_svd = _best(batched_kabsch, repeat=3, target_seconds=1.0) / B
    cpu = None
    if kernels[0] == "compiled":        # one thread, CPU time: the whole call, and the moments alone
        from rotorreg import _ckernel

        before = _ckernel.threads(1 << 60)
        try:
            calls = (lambda: rotorreg.estimate_rotation(P, Q), lambda: _ckernel.solve(P, Q, None, False, False))
            cpu = [_best(fn, repeat=5, target_seconds=1.0, timer=time.process_time) / B for fn in calls]
        finally:
            _ckernel.threads(before)
    t_o3d = None
    if o3d is not None:
        est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
        idx = o3d.utility.Vector2iVector(np.repeat(np.arange(n, dtype=np.int32)[:, None], 2, axis=1))
        k = 2000
        def loop_o3d():
            for i in range(k):
                a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P[i]))
                b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Q[i]))
                est.compute_transformation(a, b, idx)

        t_o3d = _best(loop_o3d, repeat=3) / k
    echo(f"batched estimate_rotation: B = {B} problems of N = {n} (time per problem)")
    for k in kernels:
        echo(f"  rotorreg {k:<8}       {_fmt_time(times[k]):>11}   ratio /kabsch = {_ratio(times[k], t_svd)}")
    echo(f"  numpy batched Kabsch   {_fmt_time(t_svd):>11}")
    if cpu is not None:
        echo(f"  compiled, one thread, CPU time: {_fmt_time(cpu[0])} per problem, of which moments "
             f"{_fmt_time(cpu[1])} and estimate {_fmt_time(cpu[0] - cpu[1])}")
    echo(f"  authors' C++ (one)     {_fmt_time(AUTHORS_CPP_US[10] * 1e-6):>11}   ratio rotorreg/C++ = "
         f"{_ratio(t_ours, AUTHORS_CPP_US[10] * 1e-6)}")
    echo("  targets: <= 0.15 us per problem and /kabsch <= 0.1")
    echo(f"  open3d Python loop     {_fmt_time(t_o3d):>11}   speed-up of rotorreg = "
         f"{'n/a' if t_o3d is None else f'{t_o3d / t_ours:.1f}x'}")
    echo("")
    return t_ours, t_svd, t_o3d


def bench_robust(echo, quick=False):
    """Issue 4: 50% of the correspondences replaced by random points, Gaussian noise on the rest.
    Targets: rotation within 1e-3 rad and translation within 1% of the scan size, where plain least
    squares is far off; compared with Open3D's RANSAC on the same correspondences (accuracy and time)."""
    from scipy.spatial.transform import Rotation

    import rotorreg_synth

    o3d = _open3d()
    trials = 3 if quick else 10
    n = 2000
    echo(f"robust registration: {n}-point torus pairs, 50% outliers, noise 0.2% (median / worst of {trials} seeds)")
    rows = {}
    for seed in range(trials):
        pair = rotorreg_synth.make_pair("torus", n=n, rotation="random", noise=2e-3, outliers=0.5, seed=seed)
        P, Q = pair.source, pair.matched_target()
        R_true, t_true = pair.transform.rotation, pair.transform.translation
        size = float(np.linalg.norm(P.max(0) - P.min(0)))

        def record(name, fn):
            t0 = time.perf_counter()
            R, t = fn()
            dt = time.perf_counter() - t0
            err_r = float(np.linalg.norm(Rotation.from_matrix(R @ R_true.T).as_rotvec()))
            err_t = float(np.linalg.norm(t - t_true)) / size
            rows.setdefault(name, []).append((err_r, err_t, dt))

        record("least squares", lambda: (lambda r: (r.rotation, r.translation))(rotorreg.register(P, Q)))
        for kernel in ("tls", "cauchy", "huber"):
            record(f"rotorreg {kernel}",
                   lambda k=kernel: (lambda r: (r.rotation, r.translation))(rotorreg.register(P, Q, robust=k)))
        if o3d is not None:
            idx = o3d.utility.Vector2iVector(np.repeat(np.arange(n, dtype=np.int32)[:, None], 2, axis=1))
            sigma = float(pair.params.get("noise_sigma", 2e-3))

            def ransac():
                o3d.utility.random.seed(seed)
                a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
                b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Q))
                res = o3d.pipelines.registration.registration_ransac_based_on_correspondence(
                    a, b, idx, 5 * sigma * np.sqrt(3),
                    o3d.pipelines.registration.TransformationEstimationPointToPoint(False), 3, [],
                    o3d.pipelines.registration.RANSACConvergenceCriteria(100000, 0.999))
                M = np.asarray(res.transformation)
                return M[:3, :3], M[:3, 3]

            record("open3d RANSAC", ransac)
    echo(f"  {'method':<16} {'rot err (rad)':>22} {'trans err / size':>22} {'time':>11}")
    for name, vals in rows.items():
        a = np.array(vals)
        echo(f"  {name:<16} {np.median(a[:, 0]):10.2e} / {a[:, 0].max():9.2e} "
             f"{np.median(a[:, 1]):10.2e} / {a[:, 1].max():9.2e} {_fmt_time(float(np.median(a[:, 2]))):>11}")
    echo("")
    return rows


def _cpu_interleaved(fns, reps, rounds):
    """Best CPU time per call (``time.process_time``: all threads of this process, unaffected by other processes'
    load) of each function, measured in ``rounds`` interleaved rounds of ``reps`` calls each."""
    best = [float("inf")] * len(fns)
    for fn in fns:
        fn()
    for _ in range(rounds):
        for k, fn in enumerate(fns):
            t0 = time.process_time()
            for _ in range(reps):
                fn()
            best[k] = min(best[k], (time.process_time() - t0) / reps)
    return best


def bench_trust(echo, quick=False):
    """Issue 9: the certificate and the uncertainty add ≤ 5% to ``register`` at N = 1000 and 1e6. The compiled
    fast path computes them with the fit (rotorreg/_kernel/trust.c); here ``register`` with them and reading
    ``.certified`` and ``.covariance``, against ``register`` with them switched off, in CPU time, interleaved.
    Then the Monte Carlo check of the predicted uncertainty (≥ 2,000 trials per geometry)."""
    from scipy.spatial.transform import Rotation

    from rotorreg import registration

    rng = np.random.default_rng(0)
    echo("certificate + uncertainty: register(P, Q) + .certified + .covariance, against register(P, Q) without them "
         "(CPU time, best of interleaved rounds)")
    echo(f"{'N':>9} {'register':>11} {'+ trust':>11} {'extra':>8}")
    for n, reps, rounds in ([(1000, 2000, 10), (100_000, 20, 5)] if quick else
                            [(1000, 20_000, 25), (1_000_000, 20, 15)]):
        P, Q = _random_pair(n, rng)

        def plain():
            registration._TRUST_ON_FAST_PATH = False
            rotorreg.register(P, Q)

        def trusted():
            registration._TRUST_ON_FAST_PATH = True
            r = rotorreg.register(P, Q)
            return r.certified, r.covariance

        t_plain, t_trust = _cpu_interleaved([plain, trusted], reps, rounds)
        registration._TRUST_ON_FAST_PATH = True
        echo(f"{n:>9} {_fmt_time(t_plain):>11} {_fmt_time(t_trust):>11} {100 * (t_trust / t_plain - 1):7.1f}%")
    trials = 2000 if quick else 10_000
    n = 40
    chi2_6_95 = 12.591587243743977
    echo(f"Monte Carlo: {trials} noisy trials per geometry, N = {n}, one batched register call each")
    echo(f"  {'geometry':<10} {'coverage 95%':>13} {'rot 1σ observed/predicted (3 axes)':>38} "
         f"{'trans 1σ obs/pred (3 axes)':>30}")
    for name, spread, sigma in (("isotropic", (1.0, 1.0, 1.0), 0.02), ("planar", (1.0, 1.0, 0.0), 0.02),
                                ("elongated", (4.0, 0.5, 0.25), 0.01)):
        base = rng.normal(size=(n, 3)) * spread + [5.0, -2.0, 1.0]
        R = Rotation.random(random_state=rng).as_matrix()
        t = rng.normal(size=3)
        Q = base @ R.T + t + sigma * rng.normal(size=(trials, n, 3))
        res = rotorreg.register(np.broadcast_to(base, Q.shape), Q)
        err = np.concatenate([Rotation.from_matrix(R @ np.swapaxes(res.rotation, 1, 2)).as_rotvec(),
                              t - res.translation], axis=1)
        cov = res.covariance
        cover = float((np.einsum("ti,tij,tj->t", err, np.linalg.inv(cov), err) <= chi2_6_95).mean())
        ratios = []
        for block in (slice(0, 3), slice(3, 6)):
            ev, axes = np.linalg.eigh(cov.mean(axis=0)[block, block])
            ratios.append((err[:, block] @ axes).std(axis=0) / np.sqrt(ev))
        echo(f"  {name:<10} {100 * cover:12.2f}% {'  '.join(f'{v:.3f}' for v in ratios[0]):>38} "
             f"{'  '.join(f'{v:.3f}' for v in ratios[1]):>30}")
    echo("")


def bench_robust_90(echo, quick=False):
    """Issue 9: 90% random outliers among 10,000 pairs, noise within the threshold: consensus + GNC-TLS
    against Open3D's registration_ransac_based_on_correspondence at the same threshold (target ≤ 3× its time
    at equal or better accuracy). Timed in CPU time of this process (``time.process_time``: every thread, so
    Open3D's parallel RANSAC counts all the work it does) and in wall time (what a user waits on an idle
    machine; on a shared one it includes waiting for the cores)."""
    from scipy.spatial.transform import Rotation

    o3d = _open3d()
    n, trials = 10_000, (2 if quick else 5)
    echo(f"robust, 90% outliers: {n} pairs, Gaussian points, noise 0.005, threshold 0.03 (median / worst of "
         f"{trials} seeds)")
    rows = {}
    for seed in range(trials):
        rng = np.random.default_rng(100 + seed)
        P = rng.normal(size=(n, 3))
        R_true = Rotation.random(random_state=rng).as_matrix()
        t_true = rng.normal(size=3)
        Q = P @ R_true.T + t_true + 0.005 * rng.normal(size=(n, 3))
        bad = rng.permutation(n)[: int(0.9 * n)]
        Q[bad] = rng.uniform(Q.min(0), Q.max(0), size=(len(bad), 3))

        def record(name, fn):
            t0, c0 = time.perf_counter(), time.process_time()
            R, t = fn()
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            rows.setdefault(name, []).append((float(np.linalg.norm(Rotation.from_matrix(R @ R_true.T).as_rotvec())),
                                              float(np.linalg.norm(t - t_true)), dt, dc))

        def ours():
            r = rotorreg.register(P, Q, robust="tls", inlier_threshold=0.03)
            return r.rotation, r.translation

        record("rotorreg tls", ours)
        if o3d is not None:
            idx = o3d.utility.Vector2iVector(np.repeat(np.arange(n, dtype=np.int32)[:, None], 2, axis=1))

            def ransac(iterations):
                o3d.utility.random.seed(seed)
                a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
                b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Q))
                res = o3d.pipelines.registration.registration_ransac_based_on_correspondence(
                    a, b, idx, 0.03, o3d.pipelines.registration.TransformationEstimationPointToPoint(False), 3, [],
                    o3d.pipelines.registration.RANSACConvergenceCriteria(iterations, 0.9999))
                M = np.asarray(res.transformation)
                return M[:3, :3], M[:3, 3]

            record("open3d RANSAC", lambda: ransac(100_000))
            record("open3d 10k its", lambda: ransac(10_000))
    echo(f"  {'method':<16} {'rot err (rad)':>22} {'trans err':>22} {'wall':>11} {'CPU':>11}")
    for name, vals in rows.items():
        a = np.array(vals)
        echo(f"  {name:<16} {np.median(a[:, 0]):10.2e} / {a[:, 0].max():9.2e} "
             f"{np.median(a[:, 1]):10.2e} / {a[:, 1].max():9.2e} {_fmt_time(float(np.median(a[:, 2]))):>11} "
             f"{_fmt_time(float(np.median(a[:, 3]))):>11}")
    for peer in ("open3d RANSAC", "open3d 10k its"):
        if peer in rows:
            ours, theirs = np.median(np.array(rows["rotorreg tls"]), axis=0), np.median(np.array(rows[peer]), axis=0)
            echo(f"  time ratio rotorreg / {peer}: CPU {ours[3] / theirs[3]:.3f}, wall {ours[2] / theirs[2]:.3f} "
                 "(target <= 3)")
    echo("")
    return rows


def _run_child(args):
    """Run a command with output discarded; return its wall time in seconds."""
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        pid = os.posix_spawn(args[0], list(args), os.environ,
                             file_actions=[(os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0),
                                           (os.POSIX_SPAWN_DUP2, err.fileno(), 2)])
        _, status = os.waitpid(pid, 0)
        wall = time.perf_counter() - t0
        code = os.waitstatus_to_exitcode(status)
        if code != 0:
            err.seek(0)
            raise RuntimeError(f"{' '.join(map(str, args))} failed ({code}): {err.read().decode(errors='replace')}")
    return wall


# The kernel charges a process that execs with the memory high-water mark of the image it replaces,
# and a child of this benchmark (which holds large arrays) starts as that image. So the peak is read
# by a small wrapper process that forks, execs the command and reports the command's own rusage.
_RSS_WRAPPER = r"""
import os, sys
pid = os.fork()
if pid == 0:
    fd = os.open(os.devnull, os.O_WRONLY); os.dup2(fd, 1)
    os.execv(sys.argv[1], sys.argv[1:])
_, status, ru = os.wait4(pid, 0)
print(ru.ru_maxrss, os.waitstatus_to_exitcode(status))
"""


def _peak_rss_mib(args):
    import subprocess

    out = subprocess.run([sys.executable, "-c", _RSS_WRAPPER, *map(str, args)], capture_output=True, text=True,
                         check=True).stdout.split()
    if out[1] != "0":
        raise RuntimeError(f"{' '.join(map(str, args))} failed ({out[1]})")
    return int(out[0]) / 1024.0


def _best_child(args, repeat=5):
    """Best wall time of ``repeat`` runs, and the peak RSS of one more run."""
    return min(_run_child(args) for _ in range(repeat)), _peak_rss_mib(args)


_NUMPY_READER = r"""
import sys, numpy as np
def read(path):
    with open(path, 'rb') as f:
        head = b''
        while not head.endswith(b'end_header\n'):
            head += f.readline()
        n = int([l for l in head.split(b'\n') if l.startswith(b'element vertex')][0].split()[2])
        return np.fromfile(f, dtype='<f8', count=3 * n).reshape(n, 3)
a = read(sys.argv[1]); b = read(sys.argv[2])
print(a.shape, b.shape)
"""


def bench_cli(echo, quick=False):
    """Targets (issue 3): ``rotorreg --help`` ≤ 1.5× ``python -c "import click"``; ``align`` on two 1e6-point
    float64 PLY files ≤ 2× a minimal numpy reader script, peak memory ≤ (python + numpy + click) + 5× the
    two coordinate arrays; with ``--rerun``: extra time and file size per million points."""
    exe = str(Path(sys.executable).with_name("rotorreg"))
    py = sys.executable
    # Byte-compile the three packages first, as an ordinary install does: with PYTHONDONTWRITEBYTECODE
    # set (as on the project's machines) an editable checkout is otherwise recompiled on every start.
    import compileall

    import rotorreg_cli
    import rotorreg_synth


    for pkg in (rotorreg, rotorreg_cli, rotorreg_synth):
        compileall.compile_dir(str(Path(pkg.__file__).parent), quiet=1)
    t_help, _ = _best_child([exe, "--help"], repeat=7)
    t_click, _ = _best_child([py, "-c", "import click"], repeat=7)
    echo("command line start-up (best of 7, wall time)")
    echo(f"  rotorreg --help          {_fmt_time(t_help):>11}")
    echo(f"  python -c 'import click' {_fmt_time(t_click):>11}   ratio = {t_help / t_click:.3f} (target <= 1.5)")
    echo("")
    from rotorreg import io

    n = 200_000 if quick else 1_000_000
    rng = np.random.default_rng(2)
    P, Q = _random_pair(n, rng)
    with tempfile.TemporaryDirectory() as tmp:
        a, b = os.path.join(tmp, "a.ply"), os.path.join(tmp, "b.ply")
        io.save(a, P)
        io.save(b, Q)
        script = os.path.join(tmp, "reader.py")
        Path(script).write_text(_NUMPY_READER)
        out = os.path.join(tmp, "out.json")
        t_align, rss_align = _best_child([exe, "align", a, b, "-o", out], repeat=3)
        t_read, _ = _best_child([py, script, a, b], repeat=3)
        _, rss_base = _best_child([py, "-c", "import numpy, click"], repeat=3)
        arrays_mib = 2 * P.nbytes / 2**20
        rrd = os.path.join(tmp, "out.rrd")
        t_rerun, rss_rerun = _best_child([exe, "align", a, b, "-o", out, "--rerun", rrd], repeat=2)
        size = os.path.getsize(rrd)
    echo(f"rotorreg align on two {n}-point binary float64 PLY files (best of 3)")
    echo(f"  rotorreg align           {_fmt_time(t_align):>11}   peak RSS {rss_align:7.1f} MiB")
    echo(f"  numpy reader script      {_fmt_time(t_read):>11}   ratio = {t_align / t_read:.3f} (target <= 2)")
    limit = rss_base + 5 * arrays_mib
    echo(f"  memory: python+numpy+click {rss_base:.1f} MiB + 5 x {arrays_mib:.1f} MiB arrays = {limit:.1f} MiB limit;"
         f" align used {rss_align:.1f} MiB ({'within' if rss_align <= limit else 'OVER'})")
    per_m = 1e6 / n
    echo(f"  with --rerun             {_fmt_time(t_rerun):>11}   extra {_fmt_time((t_rerun - t_align) * per_m)} "
         f"(target <= 1 s) and {size * per_m / 2**20:.1f} MiB of .rrd per million points (target <= 40); "
         f"peak RSS {rss_rerun:.1f} MiB")
    echo("")


def run_benchmarks(quick=False, only="all", echo=print):
    import platform

    echo(f"rotorreg {rotorreg.__version__} benchmark - {platform.machine()}, {os.cpu_count()} cores, "
         f"numpy {np.__version__}, python {platform.python_version()}")
    try:
        from threadpoolctl import threadpool_info

        blas = [f"{i['internal_api']} {i.get('version')} ({i.get('architecture')}, {i['num_threads']} threads)"
                for i in threadpool_info() if i.get("user_api") == "blas"]
        echo(f"BLAS: {', '.join(blas) or 'unknown'}")
    except Exception:  # noqa: BLE001
        pass
    echo("")
    for name, runs in TABLES.items():
        if only in (name, "all"):
            for run in runs:
                run()(echo, quick)


def _from(module, name):
    """A benchmark of a sibling module, imported only when its table runs."""
    return lambda: getattr(__import__(module), name)


#: The benchmark tables, by the name `--only` takes; each a list of functions (echo, quick).
TABLES = {
    "register": [lambda: bench_register],
    "batch": [lambda: bench_batch],
    "robust": [lambda: bench_robust, lambda: bench_robust_90],
    "trust": [lambda: bench_trust],
    "cli": [lambda: bench_cli],
    "batch-files": [_from("bench_batch", "bench_batch_files"), _from("bench_batch", "bench_batch_recording")],
    "files": [_from("bench_files", "bench_files")],
}




def main(argv=None) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes and repetitions (a smoke run)")
    parser.add_argument("--only", choices=(*TABLES, "all"), default="all", help="which table to measure")
    args = parser.parse_args(argv)
    try:
        import scipy  # noqa: F401 - the peers of the benchmark
    except ImportError:
        print("benchmarks/bench.py needs the bench extra: pip install -e '.[bench]' (scipy, open3d)", file=sys.stderr)
        return 2
    run_benchmarks(quick=args.quick, only=args.only)
    return 0


if __name__ == "__main__":
    sys.exit(main())
