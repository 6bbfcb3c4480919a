"""Survey scans: LAS/LAZ (laspy) and E57 (pye57) in and out, CRS kept and checked, streamed alignment.

Real files come from ../shared/realdata (laspy's and pye57's test data); every case is also run on files
written here by laspy and pye57 themselves, so a fresh clone without ../shared tests every path.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

laspy = pytest.importorskip("laspy")
pye57 = pytest.importorskip("pye57")

from rotorreg import io as rio  # noqa: E402
from rotorreg.errors import FileError  # noqa: E402
from rotorreg.io import e57 as re57  # noqa: E402
from rotorreg.io import las as rlas  # noqa: E402
from rotorreg.transform import Transform  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "realdata"
LASDIR, E57DIR = REAL / "laspy", REAL / "pye57"
ROTORREG = str(Path(sys.executable).with_name("rotorreg"))
WKT = ('PROJCS["NAD83 / UTM zone 10N",GEOGCS["NAD83",DATUM["North_American_Datum_1983",SPHEROID["GRS 1980",'
       '6378137,298.257222101]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],'
       'PROJECTION["Transverse_Mercator"],PARAMETER["central_meridian",-123],UNIT["metre",1],'
       'AUTHORITY["EPSG","26910"]]')
WKT_OTHER = WKT.replace("zone 10N", "zone 11N").replace("-123", "-117").replace("26910", "26911")


def real(name: str) -> Path:
    p = LASDIR / name if name.endswith((".las", ".laz")) else E57DIR / name
    if not p.exists():
        pytest.skip(f"{p} is absent (../shared/realdata holds the real sample files)")
    return p


def rot(angle_deg, axis=(0.0, 0.0, 1.0)):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(angle_deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def run(*args, ok=True):
    r = subprocess.run([ROTORREG, *map(str, args)], capture_output=True, text=True, timeout=300)
    if ok:
        assert r.returncode == 0, r.stderr
    return r


def write_las(path, xyz, *, point_format=6, version="1.4", scales=(1e-3, 1e-3, 1e-3), offsets=None, wkt=None,
              normals=None, compress=None, seed=0):
    """A LAS/LAZ written by laspy: the points, random intensity/classification, optional WKT CRS and normals."""
    rng = np.random.default_rng(seed)
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.asarray(scales, float)
    header.offsets = np.floor(xyz.min(axis=0)) if offsets is None else np.asarray(offsets, float)
    if normals is not None:
        header.add_extra_dims([laspy.ExtraBytesParams(name=n, type=np.float32) for n in ("NormalX", "NormalY",
                                                                                         "NormalZ")])
    if wkt is not None:
        header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(wkt))
        if version == "1.4":
            header.global_encoding.wkt = True
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.intensity = rng.integers(0, 65535, len(xyz))
    las.classification = rng.integers(0, 20, len(xyz))
    if normals is not None:
        las.NormalX, las.NormalY, las.NormalZ = normals.T.astype(np.float32)
    las.write(str(path), do_compress=compress)
    return laspy.read(str(path))


def terrain(n, seed=0, base=(512_000.0, 4_180_000.0, 120.0)):
    """Georeferenced, non-planar points (UTM-like coordinates)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 300, size=(n, 2))
    z = 8 * np.sin(xy[:, 0] / 37) * np.cos(xy[:, 1] / 23) + rng.uniform(0, 5, n)
    return np.column_stack([xy, z]) + base


def las_xyz(las):
    return np.column_stack([las.x, las.y, las.z])


# ------------------------------------------------------------------------------------------------
# reading


@pytest.mark.parametrize("name", ["simple.las", "simple.laz", "autzen_trim.laz", "extrabytes.las", "1_4_w_evlr.las",
                                  "1_4_w_evlr.laz", "plane.laz", "vegetation_1_3.las",
                                  "file_with_both_wkt_and_geotiff_vlrs.las"])
def test_real_las_reads_every_point_as_laspy_scales_it(name):
    p = real(name)
    ref = laspy.read(str(p))
    g = rio.load(p)
    assert g.format == p.suffix[1:] and g.faces is None
    assert np.array_equal(g.points, las_xyz(ref))       # X·scale + offset, float64, file order


@pytest.mark.parametrize("name, epsg, units", [
    ("1_4_w_evlr.las", 2903, "US survey foot"),
    ("file_with_both_wkt_and_geotiff_vlrs.las", 32104, "Foot_US"),
    ("autzen_trim.laz", None, "foot"),
    ("plane.laz", None, "metre"),
    ("simple.las", None, None),
])
def test_real_crs_records(name, epsg, units):
    crs = rlas.read_crs(real(name))
    if units is None:
        assert crs is None
        return
    assert crs["epsg"] == epsg and crs["units"] == units


def test_las_written_by_laspy_round_trips_at_high_offsets(tmp_path):
    xyz = terrain(5000) + [1.2e6, 0, 0]
    ref = write_las(tmp_path / "a.las", xyz, scales=(1e-6, 1e-6, 1e-6), offsets=(1.712e6, 4.18e6, 0.0), wkt=WKT)
    assert np.array_equal(rio.load(tmp_path / "a.las").points, las_xyz(ref))
    assert rlas.read_crs(tmp_path / "a.las")["epsg"] == 26910


# ------------------------------------------------------------------------------------------------
# writing the source moved


def _records_equal_but_xyz(a, b):
    for name in a.point_format.dimension_names:
        if name not in ("X", "Y", "Z"):
            assert np.array_equal(np.asarray(a[name]), np.asarray(b[name])), name


def _vlr_bytes(h):
    return [(v.user_id, v.record_id, bytes(v.record_data_bytes())) for v in h.vlrs if v.user_id != "laszip encoded"]


@pytest.mark.parametrize("name", ["autzen_trim.laz", "extrabytes.las", "1_4_w_evlr.laz", "vegetation_1_3.las",
                                  "file_with_both_wkt_and_geotiff_vlrs.las"])
def test_real_file_moved_keeps_every_record_vlr_and_evlr(tmp_path, name):
    p = real(name)
    T = Transform(rot(1.5, (0.2, 0.1, 1.0)), [12.25, -3.5, 0.75])
    out = tmp_path / ("moved" + p.suffix)
    rlas.write_moved(p, out, T)
    a, b = laspy.read(str(p)), laspy.read(str(out))
    assert b.header.version == a.header.version and b.header.point_format.id == a.header.point_format.id
    assert b.header.are_points_compressed == a.header.are_points_compressed
    assert np.array_equal(b.header.scales, a.header.scales)
    _records_equal_but_xyz(a, b)
    assert _vlr_bytes(b.header) == _vlr_bytes(a.header)
    assert [bytes(v.record_data_bytes()) for v in b.header.evlrs or []] == \
        [bytes(v.record_data_bytes()) for v in a.header.evlrs or []]
    moved = T.apply(las_xyz(a))
    assert (np.abs(las_xyz(b) - moved) <= 0.5 * a.header.scales * (1 + 1e-6) + 1e-9).all()   # the file's resolution
    assert np.allclose(b.header.mins, moved.min(axis=0), atol=a.header.scales.max())
    assert np.allclose(b.header.maxs, moved.max(axis=0), atol=a.header.scales.max())
    assert rlas.read_crs(out) == rlas.read_crs(p)


def test_identity_move_rewrites_the_same_records(tmp_path):
    p = real("1_4_w_evlr.laz")
    rlas.write_moved(p, tmp_path / "same.laz", Transform(np.eye(3), np.zeros(3)))
    assert np.array_equal(laspy.read(str(tmp_path / "same.laz")).points.array, laspy.read(str(p)).points.array)


def test_laz_output_reads_back_through_lazrs_and_laszip(tmp_path):
    xyz = terrain(3000)
    src = write_las(tmp_path / "s.laz", xyz, wkt=WKT, compress=True)
    T = Transform(rot(20), [5.0, -2.0, 1.0])
    rlas.write_moved(tmp_path / "s.laz", tmp_path / "m.laz", T)
    arrays = []
    for backend in (laspy.LazBackend.Lazrs, laspy.LazBackend.Laszip):
        assert backend.is_available(), f"{backend} is not installed"
        with laspy.open(str(tmp_path / "m.laz"), laz_backend=backend) as r:
            arrays.append(r.read().points.array)
    assert np.array_equal(arrays[0], arrays[1])
    b = laspy.read(str(tmp_path / "m.laz"))
    assert np.abs(las_xyz(b) - T.apply(las_xyz(src))).max() <= 0.5e-3 + 1e-9


def test_normals_in_extra_bytes_are_rotated(tmp_path):
    xyz = terrain(500)
    nrm = np.random.default_rng(1).normal(size=(500, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    write_las(tmp_path / "n.las", xyz, normals=nrm)
    R = rot(30, (1, 1, 0))
    rlas.write_moved(tmp_path / "n.las", tmp_path / "m.las", Transform(R, [1.0, 2.0, 3.0]))
    b = laspy.read(str(tmp_path / "m.las"))
    got = np.column_stack([b.NormalX, b.NormalY, b.NormalZ])
    assert np.allclose(got, (nrm.astype(np.float32) @ R.T), atol=1e-6)


def test_offsets_refit_when_the_move_leaves_the_integer_range(tmp_path):
    xyz = terrain(2000)
    write_las(tmp_path / "s.las", xyz, scales=(1e-4, 1e-4, 1e-4))
    T = Transform(np.eye(3), [250_000.0, 0.0, 0.0])       # 2.5e9 steps: beyond int32 with the old offsets
    info = rlas.write_moved(tmp_path / "s.las", tmp_path / "m.las", T)
    assert info["offsets_changed"]
    b = laspy.read(str(tmp_path / "m.las"))
    assert np.array_equal(b.header.scales, [1e-4] * 3)
    assert np.abs(las_xyz(b) - T.apply(xyz)).max() <= 0.5e-4 + 1e-9


def test_move_that_cannot_keep_the_resolution_is_refused_and_nothing_written(tmp_path):
    # X and Y span 4e9 steps of 1e-3 each: a 45° turn spreads X over 5.7e9, more than 2^32 steps
    xyz = np.array([[0.0, 0.0, 0.0], [4_000_000.0, 4_000_000.0, 0.0], [10.0, 5.0, 1.0], [20.0, 2.0, 3.0]])
    write_las(tmp_path / "wide.las", xyz, offsets=(2_000_000.0, 2_000_000.0, 0.0))
    (tmp_path / "T.txt").write_text("\n".join(" ".join(map(str, r)) for r in Transform(rot(45), [0, 0, 0]).matrix))
    (tmp_path / "out.las").write_bytes(b"keep me")
    r = run("apply", tmp_path / "T.txt", tmp_path / "wide.las", tmp_path / "out.las", ok=False)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1
    assert "cannot be stored at this resolution" in r.stderr and "out.las" in r.stderr
    assert (tmp_path / "out.las").read_bytes() == b"keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["T.txt", "out.las", "wide.las"]


# ------------------------------------------------------------------------------------------------
# end to end: a georeferenced pair


def _pair(tmp_path, n=4000, compress=True, wkt_target=WKT, seed=0):
    xyz = terrain(n, seed)
    R, t = rot(2.0, (0.05, -0.02, 1.0)), np.array([3.25, -1.5, 0.4])
    suffix = ".laz" if compress else ".las"
    src = write_las(tmp_path / f"source{suffix}", xyz, wkt=WKT, compress=compress, seed=seed)
    tgt = write_las(tmp_path / f"target{suffix}", las_xyz(src) @ R.T + t, wkt=wkt_target, compress=compress,
                    seed=seed + 1)
    return tmp_path / f"source{suffix}", tmp_path / f"target{suffix}", R, t, src, tgt


def test_survey_pair_to_aligned_laz_with_its_crs(tmp_path):
    s, t_path, R, t, src, tgt = _pair(tmp_path)
    run("align", s, t_path, "-o", tmp_path / "T.json", "--aligned", tmp_path / "aligned.laz")
    d = json.loads((tmp_path / "T.json").read_text())
    assert d["source"]["crs"]["epsg"] == 26910 and d["target"]["crs"]["epsg"] == 26910
    assert d["units"] == "metre"
    M = np.array(d["matrix"])
    assert np.abs(M[:3, :3] - R).max() < 1e-6          # 1 mm quantisation over a 300 m extent
    out = laspy.read(str(tmp_path / "aligned.laz"))
    assert out.header.are_points_compressed and rlas.read_crs(tmp_path / "aligned.laz")["epsg"] == 26910
    assert np.abs(las_xyz(out) - las_xyz(tgt)).max() < 3e-3       # quantised at 1 mm on both sides
    _records_equal_but_xyz(src, out)


def test_different_crs_is_refused_unless_ignore_crs(tmp_path):
    s, t_path, *_ = _pair(tmp_path, n=500, wkt_target=WKT_OTHER)
    r = run("align", s, t_path, "-o", tmp_path / "T.json", ok=False)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1
    assert "EPSG:26910" in r.stderr and "EPSG:26911" in r.stderr and "--ignore-crs" in r.stderr
    assert not (tmp_path / "T.json").exists()
    r = run("align", s, t_path, "-o", tmp_path / "T.json", "--ignore-crs")
    assert "warning" in r.stderr and "EPSG:26911" in r.stderr
    assert json.loads((tmp_path / "T.json").read_text())["target"]["crs"]["epsg"] == 26911


def test_batch_takes_survey_pairs(tmp_path):
    s, t_path, R, t, src, tgt = _pair(tmp_path, n=400, compress=True)
    write_las(tmp_path / "other.las", las_xyz(tgt), wkt=WKT_OTHER)
    (tmp_path / "m.csv").write_text(f"id,source,target,aligned\nok,{s.name},{t_path.name},al.laz\n"
                                    f"crs,{s.name},other.las,\n")
    r = run("batch", tmp_path / "m.csv", "-o", tmp_path / "r.jsonl", "-j", "1", ok=False)
    assert r.returncode == 1
    records = {d["id"]: d for d in map(json.loads, (tmp_path / "r.jsonl").read_text().splitlines())}
    assert records["ok"]["target"]["crs"]["epsg"] == 26910 and (tmp_path / "al.laz").exists()
    assert "EPSG:26911" in json.dumps(records["crs"])
    run("batch", tmp_path / "m.csv", "-o", tmp_path / "r2.jsonl", "-j", "1", "--ignore-crs")


def test_apply_writes_the_source_moved(tmp_path):
    s, t_path, R, t, src, tgt = _pair(tmp_path, n=800, compress=False)
    T = Transform(R, t)
    (tmp_path / "T.txt").write_text("\n".join(" ".join("%.17g" % v for v in r) for r in T.matrix))
    run("apply", tmp_path / "T.txt", s, tmp_path / "out.laz")
    out = laspy.read(str(tmp_path / "out.laz"))
    assert out.header.are_points_compressed     # the output's suffix decides LAS or LAZ
    assert np.abs(las_xyz(out) - T.apply(las_xyz(src))).max() <= 0.5e-3 + 1e-9
    _records_equal_but_xyz(src, out)


def test_las_to_other_formats_and_back(tmp_path):
    s, t_path, R, t, src, tgt = _pair(tmp_path, n=600, compress=False)
    run("align", s, t_path, "--aligned", tmp_path / "aligned.ply")
    assert np.abs(rio.load(tmp_path / "aligned.ply").points - las_xyz(tgt)).max() < 3e-3
    rio.save(tmp_path / "pts.laz", las_xyz(src))         # generic points to a new LAZ (scale 1e-4)
    assert np.abs(rio.load(tmp_path / "pts.laz").points - las_xyz(src)).max() <= 0.5e-4 + 1e-9


# ------------------------------------------------------------------------------------------------
# streaming


def _oracle(P, Q):
    """Kabsch in extended precision on exactly centred data."""
    Pl, Ql = P.astype(np.longdouble), Q.astype(np.longdouble)
    x, y = Pl - Pl.mean(axis=0), Ql - Ql.mean(axis=0)
    U, _, Vt = np.linalg.svd((x.T @ y).astype(np.float64))
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


@pytest.mark.parametrize("compress", [True, False])
def test_streamed_equals_in_memory(tmp_path, compress):
    s, t_path, R, t, src, tgt = _pair(tmp_path, n=30_000, compress=compress)
    a = json.loads(run("align", s, t_path, "--json", "--no-stream").stdout)
    b = json.loads(run("align", s, t_path, "--json", "--stream", "--aligned", tmp_path / "al.laz",
                       "--rerun", tmp_path / "r.rrd").stdout)
    assert b["streamed"] and "streamed" not in a
    Ma, Mb = np.array(a["matrix"]), np.array(b["matrix"])
    oracle = _oracle(las_xyz(src), las_xyz(tgt))
    assert np.abs(Mb[:3, :3] - oracle).max() < 1e-13 and np.abs(Ma[:3, :3] - oracle).max() < 1e-13
    assert np.abs(Ma - Mb).max() < 1e-8
    for k in ("rmse", "rmse_before", "max", "median"):
        assert b["metrics"][k] == pytest.approx(a["metrics"][k], rel=1e-6), k
    assert b["metrics"]["n"] == a["metrics"]["n"] == 30_000
    assert (tmp_path / "r.rrd").stat().st_size > 0
    assert np.abs(las_xyz(laspy.read(str(tmp_path / "al.laz"))) - las_xyz(tgt)).max() < 3e-3


def test_streamed_with_correspondences_weights_and_small_chunks(tmp_path):
    from rotorreg import register
    from rotorreg.stream import fit_streamed

    rng = np.random.default_rng(3)
    P = terrain(5000, 2)
    perm = rng.permutation(5000)
    R, t = rot(10, (1, 2, 3)), np.array([1.0, 2.0, 3.0])
    Q = (P @ R.T + t)[perm] + rng.normal(0, 0.01, (5000, 3))
    np.save(tmp_path / "P.npy", P)
    np.save(tmp_path / "Q.npy", Q)
    inv = np.argsort(perm)
    pairs = np.column_stack([np.arange(5000), inv])[::2]
    w = rng.uniform(0.1, 2.0, len(pairs))
    np.savetxt(tmp_path / "c.txt", np.column_stack([pairs, w]), fmt=["%d", "%d", "%.17g"])
    fit = fit_streamed(tmp_path / "P.npy", tmp_path / "Q.npy", correspondences=tmp_path / "c.txt", size=777)
    ref = register(P[pairs[:, 0]], Q[pairs[:, 1]], w)
    assert np.abs(fit.transform.matrix - ref.matrix).max() < 1e-9
    assert fit.data["metrics"]["rmse"] == pytest.approx(ref.rmse, rel=1e-9)
    # the streamed residuals are centred, so they are not rounded at the data's offset (~4e6 here, ulp 9e-10)
    # as the in-memory ones are: against those to the coordinates' rounding, against an exact oracle tightly
    assert fit.data["metrics"]["median"] == pytest.approx(float(np.median(ref.residuals)), rel=1e-7)
    T = fit.transform
    Pl, Ql = (np.asarray(X, dtype=np.longdouble) for X in (P[pairs[:, 0]], Q[pairs[:, 1]]))
    cp, cq = np.array(fit.data["centroid_source"]), np.array(fit.data["centroid_target"])
    exact = np.sqrt((((Ql - cq) - (Pl - cp) @ (T.scale * T.rotation.T)) ** 2).sum(axis=1))
    assert fit.data["metrics"]["median"] == pytest.approx(float(np.median(exact)), rel=1e-12)
    assert fit.data["metrics"]["max"] == pytest.approx(float(exact.max()), rel=1e-12)


def test_streamed_nan_rows_are_an_error_or_dropped(tmp_path):
    P = terrain(3000)
    Q = P @ rot(5).T + [1.0, 0.0, 0.0]
    P[1234] = np.nan
    np.save(tmp_path / "P.npy", P)
    np.save(tmp_path / "Q.npy", Q)
    r = run("align", "--stream", tmp_path / "P.npy", tmp_path / "Q.npy", ok=False)
    assert r.returncode == 1 and "point 1234" in r.stderr and "P.npy" in r.stderr
    d = json.loads(run("align", "--stream", "--drop-invalid", tmp_path / "P.npy", tmp_path / "Q.npy", "--json").stdout)
    assert d["metrics"]["dropped"] == 1 and d["metrics"]["n"] == 2999
    assert np.abs(np.array(d["rotation"]["matrix"]) - rot(5)).max() < 1e-12


def test_stream_refuses_what_it_cannot_do(tmp_path):
    s, t_path, *_ = _pair(tmp_path, n=300, compress=False)
    r = run("align", "--stream", "--robust", "huber", s, t_path, ok=False)
    assert r.returncode == 2 and "--robust" in r.stderr
    rio.save(tmp_path / "a.obj", las_xyz(laspy.read(str(s))))
    r = run("align", "--stream", tmp_path / "a.obj", t_path, ok=False)
    assert r.returncode == 2 and "a.obj" in r.stderr


_LIMITED = """
import resource, sys
from rotorreg_cli.main import main
limit = int(sys.argv[1]) << 20
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
sys.exit(main(sys.argv[2:]))
"""


def test_streaming_runs_where_memory_cannot_hold_both_files(tmp_path):
    """3,000,000-point LAZ pair under an address-space limit the in-memory path cannot live in."""
    n = 3_000_000
    rng = np.random.default_rng(0)
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.scales, header.offsets = np.array([1e-3] * 3), np.array([500_000.0, 4_000_000.0, 0.0])
    rec = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    rec.X = rng.integers(0, 2_000_000, n, dtype=np.int32)
    rec.Y = rng.integers(0, 2_000_000, n, dtype=np.int32)
    rec.Z = rng.integers(0, 200_000, n, dtype=np.int32)
    with laspy.open(str(tmp_path / "s.laz"), mode="w", header=header, do_compress=True) as w:
        w.write_points(rec)
    del rec
    T = Transform(rot(4, (0.1, 0.3, 1.0)), [2.0, -1.0, 0.5])
    rlas.write_moved(tmp_path / "s.laz", tmp_path / "t.laz", T)
    # one malloc arena: the decompressor's threads would otherwise each reserve 64 MiB of address space
    env = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MALLOC_ARENA_MAX": "1", "PATH": "/usr/bin:/bin"}
    base = subprocess.run([sys.executable, "-c", "import resource, laspy, rotorreg.pipeline, rotorreg.stream, "
                           "lazrs; print(open('/proc/self/status').read())"], capture_output=True, text=True,
                          env=env, check=True).stdout
    vm = int(next(line.split()[1] for line in base.splitlines() if line.startswith("VmPeak"))) >> 10
    limit = vm + 200     # MiB: the two files as float64 alone need 144 MiB, the in-memory path more
    args = [sys.executable, "-c", _LIMITED, str(limit), "align", tmp_path / "s.laz", tmp_path / "t.laz", "--json"]
    mem = subprocess.run([*map(str, args), "--no-stream"], capture_output=True, text=True, env=env, timeout=300)
    assert mem.returncode != 0, "the in-memory path fitted under the limit: the test proves nothing"
    streamed = subprocess.run([*map(str, args), "--stream"], capture_output=True, text=True, env=env, timeout=300)
    assert streamed.returncode == 0, streamed.stderr
    d = json.loads(streamed.stdout)
    assert np.abs(np.array(d["rotation"]["matrix"]) - T.rotation).max() < 1e-9
    assert d["metrics"]["n"] == n and d["metrics"]["rmse"] < 1e-3


# ------------------------------------------------------------------------------------------------
# bad input


def _patched(src: Path, dst: Path, offset: int, data: bytes) -> Path:
    raw = bytearray(src.read_bytes())
    raw[offset:offset + len(data)] = data
    dst.write_bytes(bytes(raw))
    return dst


def _bad_files(tmp_path):
    import struct

    xyz = terrain(20_000)
    write_las(tmp_path / "ok.las", xyz, point_format=3, version="1.2", wkt=WKT)
    write_las(tmp_path / "ok.laz", xyz, point_format=3, version="1.2", compress=True)
    ok, okz = tmp_path / "ok.las", tmp_path / "ok.laz"
    raw = okz.read_bytes()
    (tmp_path / "cut.laz").write_bytes(raw[: len(raw) * 2 // 3])
    mid = len(raw) // 2
    (tmp_path / "garbled.laz").write_bytes(raw[:mid] + bytes(4096) + raw[mid + 4096:])
    (tmp_path / "cut.las").write_bytes(ok.read_bytes()[:-50])
    _patched(ok, tmp_path / "count.las", 107, struct.pack("<I", 20_001 - 2))       # legacy point count
    _patched(ok, tmp_path / "format.las", 104, bytes([42]))
    _patched(ok, tmp_path / "vlr.las", 227 + 20, struct.pack("<H", 60000))          # a VLR longer than the header
    return {
        "cut.laz": "truncated",
        "garbled.laz": "",
        "cut.las": "truncated",
        "count.las": "point count disagrees with the header",
        "format.las": "",
        "vlr.las": "",
    }


def test_bad_las_files_are_one_line_errors_and_nothing_is_written(tmp_path):
    cases = _bad_files(tmp_path)
    good = tmp_path / "ok.las"
    for name, words in cases.items():
        runs = [("align", tmp_path / name, good, "-o", tmp_path / "T.json", "--aligned", tmp_path / "al.laz")]
        if name in ("cut.laz", "count.las", "vlr.las"):
            runs.append(("align", "--stream", good, tmp_path / name, "-o", tmp_path / "T.json"))
        for args in runs:
            r = run(*args, ok=False)
            assert r.returncode == 1, (name, r.stderr)
            lines = r.stderr.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("rotorreg: error: ") and name in lines[0], (name, lines)
            assert words in lines[0], (name, lines)
            assert "internal error" not in lines[0] and "Traceback" not in r.stderr
            assert not (tmp_path / "T.json").exists() and not (tmp_path / "al.laz").exists()


def test_counts_that_differ_are_an_error(tmp_path):
    write_las(tmp_path / "a.las", terrain(100))
    write_las(tmp_path / "b.las", terrain(101))
    for flag in ("--stream", "--no-stream"):
        r = run("align", flag, tmp_path / "a.las", tmp_path / "b.las", ok=False)
        assert r.returncode == 1 and "100 points" in r.stderr and "101" in r.stderr


# ------------------------------------------------------------------------------------------------
# E57


def write_e57(path, scans):
    """An E57 written by pye57: ``scans`` is a list of ``(points, rotation_wxyz, translation)``."""
    with pye57.E57(str(path), mode="w") as e:
        for i, (pts, q, t) in enumerate(scans):
            data = {"cartesianX": pts[:, 0].copy(), "cartesianY": pts[:, 1].copy(), "cartesianZ": pts[:, 2].copy(),
                    "intensity": np.linspace(0, 1, len(pts)).astype(np.float32)}
            e.write_scan_raw(data, name=f"scan {i}", rotation=np.asarray(q, float), translation=np.asarray(t, float))


def test_real_e57_files():
    g = rio.load(real("pumpAVisualReferenceImage.e57"))
    assert g.points.shape == (155201, 3) and g.format == "e57"
    raw = pye57.E57(str(real("pumpAVisualReferenceImage.e57"))).read_scan_raw(0, ignore_unsupported_fields=True)
    assert np.array_equal(g.points[:, 0], raw["cartesianX"])
    # a pose that is a translation only: world = own frame + (4, 5, 6)
    p = real("translationWithoutRotation.e57")
    assert np.array_equal(rio.load(p).points, rio.load(p, e57_frame="scan").points + [4.0, 5.0, 6.0])
    assert rio.load(real("testWithNormals.e57")).points.shape == (2, 3)


def test_e57_moved_keeps_points_images_and_changes_the_pose(tmp_path):
    p = real("pumpAVisualReferenceImage.e57")
    T = Transform(rot(25, (0.3, 0.1, 1)), [1.0, -2.0, 0.5])
    re57.write_moved(p, tmp_path / "m.e57", T)
    a, b = pye57.E57(str(p)), pye57.E57(str(tmp_path / "m.e57"))
    ra, rb = (e.read_scan_raw(0, ignore_unsupported_fields=True) for e in (a, b))
    assert set(ra) == set(rb) and all(np.array_equal(ra[k], rb[k]) for k in ra)       # stored values untouched
    assert b.root["images2D"].childCount() == a.root["images2D"].childCount() == 1
    assert np.allclose(rio.load(tmp_path / "m.e57").points, T.apply(rio.load(p).points), atol=1e-12)


def test_e57_two_scans_pick_align_and_move_one(tmp_path):
    P = terrain(2000, 5, base=(10.0, 20.0, 1.0))
    R, t = rot(15, (0.2, 0.4, 1.0)), np.array([0.5, -0.25, 0.1])
    q1 = Transform(rot(40), [1.0, 2.0, 3.0]).quaternion
    # scan 0: P in world; scan 1: the target R P + t, stored in its own frame under pose (q1, [1, 2, 3])
    local = Transform(rot(40), [1.0, 2.0, 3.0]).inverse().apply(P @ R.T + t)
    write_e57(tmp_path / "two.e57", [(P, [1, 0, 0, 0], [0, 0, 0]), (local, q1, [1.0, 2.0, 3.0])])
    write_e57(tmp_path / "src.e57", [(P, [1, 0, 0, 0], [0, 0, 0])])
    r = run("align", tmp_path / "src.e57", tmp_path / "two.e57", ok=False)
    assert r.returncode == 2 and "2 scans" in r.stderr and "--scan" in r.stderr and "'scan 1'" in r.stderr
    r = run("align", tmp_path / "src.e57", tmp_path / "two.e57", "--scan", "5", ok=False)
    assert r.returncode == 2 and "--scan 5" in r.stderr
    d = json.loads(run("align", tmp_path / "src.e57", tmp_path / "two.e57", "--scan", ":1", "--json",
                       "--aligned", tmp_path / "al.e57").stdout)
    assert np.abs(np.array(d["rotation"]["matrix"]) - R).max() < 1e-5        # pye57 stores float32
    assert np.abs(rio.load(tmp_path / "al.e57").points - rio.load(tmp_path / "two.e57", scan=1).points).max() < 1e-4
    r = run("align", tmp_path / "src.e57", tmp_path / "two.e57", "--scan", "1", ok=False)   # 1 for both files
    assert r.returncode == 2 and "src.e57 holds 1 scan" in r.stderr


def test_e57_bad_input(tmp_path):
    with pye57.E57(str(tmp_path / "empty.e57"), mode="w"):
        pass
    r = run("align", tmp_path / "empty.e57", tmp_path / "empty.e57", ok=False)
    assert r.returncode == 1 and "no scans" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    write_e57(tmp_path / "a.e57", [(terrain(50), [1, 0, 0, 0], [0, 0, 0])])
    raw = (tmp_path / "a.e57").read_bytes()
    (tmp_path / "cut.e57").write_bytes(raw[:len(raw) // 2])
    r = run("align", tmp_path / "cut.e57", tmp_path / "a.e57", ok=False)
    assert r.returncode == 1 and "cut.e57" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "****" not in r.stderr
    write_e57(tmp_path / "b.e57", [(terrain(51), [1, 0, 0, 0], [0, 0, 0])])
    r = run("align", tmp_path / "a.e57", tmp_path / "b.e57", ok=False)
    assert r.returncode == 1 and "50 points" in r.stderr and "51" in r.stderr
    write_e57(tmp_path / "big.e57", [(terrain(50) * 2.0, [1, 0, 0, 0], [0, 0, 0])])
    r = run("align", tmp_path / "a.e57", tmp_path / "big.e57", "--scale", "--aligned", tmp_path / "o.e57", ok=False)
    assert r.returncode == 1 and "rigid" in r.stderr and not (tmp_path / "o.e57").exists()
    with pytest.raises(FileError, match="no scans"):
        rio.load(tmp_path / "empty.e57")


def test_points_to_e57_keep_nan_points(tmp_path):
    P = terrain(100) * 1e-3
    P[7] = [np.nan, 1.0, np.inf]
    rio.save(tmp_path / "p.e57", P)
    back = rio.load(tmp_path / "p.e57").points
    assert np.isnan(back[7]).all() and np.array_equal(np.delete(back, 7, 0), np.delete(P, 7, 0))


def test_uncompressed_las_is_read_without_laspy_as_laspy_reads_it(tmp_path):
    """LasRecords (the streamed path's reader of uncompressed LAS, no laspy import) gives laspy's coordinates,
    count and CRS on every real sample, and refuses the bad files LasChunks refuses."""
    import glob

    files = sorted(glob.glob(str(REAL / "laspy" / "*.las")))
    if not files:
        pytest.skip(f"no LAS samples in {REAL / 'laspy'} (../shared/realdata holds the real sample files)")
    for f in files:
        a, b = rlas.LasChunks(Path(f)), rlas.LasRecords(Path(f))
        assert a.count == b.count
        assert np.array_equal(np.concatenate(list(a.chunks(1000))), np.concatenate(list(b.chunks(333))))
        assert rlas.crs_info(a.header) == rlas.read_crs(Path(f)), f
    for name in _bad_files(tmp_path):
        if name.endswith(".las"):
            with pytest.raises(FileError):
                rlas.LasRecords(tmp_path / name)
            with pytest.raises(FileError):
                rlas.LasChunks(tmp_path / name)
    code = ("import sys, rotorreg.stream as s; from rotorreg import io; io.read_crs(sys.argv[1]); "
            "s.fit_streamed(sys.argv[1], sys.argv[1]); print('laspy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "ok.las")], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "False"
