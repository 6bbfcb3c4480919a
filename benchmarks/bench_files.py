"""``rotorreg apply`` and ``align --aligned`` on a 1,000,000-point binary PLY with normals and colours, against a
minimal numpy read-transform-write of the same file, side by side in one run.

Target (issue 13): each at most 2.5x the numpy script. The file is binary little-endian PLY with float32
``x y z nx ny nz`` and uchar ``red green blue`` (what Open3D and CloudCompare write for a coloured cloud with
normals). The numpy peer parses the header, reads the vertex block with ``np.fromfile``, moves the points,
rotates the normals and writes header and block; for ``align`` it also reads the target and solves Kabsch by
SVD. Wall times of whole processes (start-up included), best of 3. Nothing here asserts.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np

_DTYPE = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
          ("red", "u1"), ("green", "u1"), ("blue", "u1")]

_NUMPY_APPLY = r"""
import sys, numpy as np
dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                  ("red", "u1"), ("green", "u1"), ("blue", "u1")])
def read(path):
    with open(path, "rb") as f:
        head = b""
        while not head.endswith(b"end_header\n"):
            head += f.readline()
        n = int([l for l in head.split(b"\n") if l.startswith(b"element vertex")][0].split()[2])
        return head, np.fromfile(f, dtype=dtype, count=n)
mode = sys.argv[1]
head, v = read(sys.argv[2])
if mode == "align":
    _, w = read(sys.argv[3])
    P = np.stack([v[c] for c in "xyz"], 1).astype(np.float64)
    Q = np.stack([w[c] for c in "xyz"], 1).astype(np.float64)
    cp, cq = P.mean(0), Q.mean(0)
    U, S, Vt = np.linalg.svd((P - cp).T @ (Q - cq))
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = cq - R @ cp
    out = sys.argv[4]
else:
    M = np.loadtxt(sys.argv[3])
    R, t = M[:3, :3], M[:3, 3]
    out = sys.argv[4]
xyz = np.stack([v[c] for c in "xyz"], 1).astype(np.float64) @ R.T + t
nrm = np.stack([v["n" + c] for c in "xyz"], 1).astype(np.float64) @ R.T
o = v.copy()
for j, c in enumerate("xyz"):
    o[c] = xyz[:, j]
    o["n" + c] = nrm[:, j]
with open(out, "wb") as f:
    f.write(head)
    f.write(o.tobytes())
"""


def write_cloud(path, n, rng, matrix=None):
    pts = rng.standard_normal((n, 3)) * [2.0, 1.0, 0.5]
    nrm = rng.standard_normal((n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    if matrix is not None:
        pts, nrm = pts @ matrix[:3, :3].T + matrix[:3, 3], nrm @ matrix[:3, :3].T
    v = np.empty(n, dtype=_DTYPE)
    for j, c in enumerate("xyz"):
        v[c], v["n" + c] = pts[:, j], nrm[:, j]
    v["red"], v["green"], v["blue"] = rng.integers(0, 256, (3, n), dtype=np.uint8)
    head = "ply\nformat binary_little_endian 1.0\ncomment bench\nelement vertex %d\n" % n + "".join(
        f"property {'float' if t == '<f4' else 'uchar'} {name}\n" for name, t in _DTYPE) + "end_header\n"
    with open(path, "wb") as fh:
        fh.write(head.encode("ascii"))
        fh.write(v.tobytes())


def bench_files(echo=print, quick=False):
    sys.path.insert(0, str(Path(__file__).parent))
    from bench import _best_child, _fmt_time

    from rotorreg.transform import quaternion_to_matrix

    exe = str(Path(sys.executable).with_name("rotorreg"))
    n = 200_000 if quick else 1_000_000
    rng = np.random.default_rng(4)
    q = rng.standard_normal(4)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = quaternion_to_matrix(q / np.linalg.norm(q)), [1.0, -2.0, 0.5]
    with tempfile.TemporaryDirectory() as tmp:
        a, b, mat = (os.path.join(tmp, name) for name in ("a.ply", "b.ply", "M.txt"))
        # the same seed for both clouds: b is a moved exactly
        write_cloud(a, n, np.random.default_rng(9))
        write_cloud(b, n, np.random.default_rng(9), M)
        np.savetxt(mat, M, fmt="%.17g")
        script = os.path.join(tmp, "peer.py")
        Path(script).write_text(_NUMPY_APPLY)
        out = os.path.join(tmp, "out.ply")
        t_apply, rss_apply = _best_child([exe, "apply", mat, a, out], repeat=3)
        t_np_apply, _ = _best_child([sys.executable, script, "apply", a, mat, out], repeat=3)
        t_align, rss_align = _best_child([exe, "align", a, b, "--aligned", out], repeat=3)
        t_np_align, _ = _best_child([sys.executable, script, "align", a, b, out], repeat=3)
    echo(f"writing the source moved: {n}-point binary PLY, float32 x y z + normals + uchar rgb (best of 3)")
    echo(f"  rotorreg apply           {_fmt_time(t_apply):>11}   peak RSS {rss_apply:7.1f} MiB")
    echo(f"  numpy read-move-write    {_fmt_time(t_np_apply):>11}   ratio = {t_apply / t_np_apply:.2f} (target <= 2.5)")
    echo(f"  rotorreg align --aligned {_fmt_time(t_align):>11}   peak RSS {rss_align:7.1f} MiB")
    echo(f"  numpy read-2 + SVD + write {_fmt_time(t_np_align):>9}   "
         f"ratio = {t_align / t_np_align:.2f} (target <= 2.5)")
    echo("")


if __name__ == "__main__":
    bench_files(quick="--quick" in sys.argv)
