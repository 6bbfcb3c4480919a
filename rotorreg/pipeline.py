"""The file-to-file pipeline: files in, transform and outputs out (``align``, ``apply``, ``demo``, ``batch``).

Load both files → pair the points (by index or a correspondence file) → check for NaN/Inf →
``rotorreg.register`` → write every requested output, all or none, each atomically.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Union

import numpy as np

from . import __version__, io
from .crs import check_crs
from .errors import DegenerateError, FileError, InputError, NonFiniteError, UsageError
from .files import STDOUT, OutputGroup, check_output, check_readable, same_file
from .registration import DEGENERATE_BELOW, ILL_CONDITIONED_BELOW, Registration, error_statistics, register
from .transform import Transform, matrix_to_quaternion
from .trust import CERTIFIED_BELOW


@dataclass
class AlignReport:
    """What an alignment produced: the JSON-ready ``data``, the result, the outputs and any warnings."""

    data: dict
    result: Registration
    transform: Transform
    written: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    #: ``(source, target, P, Q, info)``: the loaded scans and the paired points (see :func:`pair_points`)
    loaded: tuple | None = field(default=None, repr=False)
    initial: Registration | None = None     # with refine: the alignment of the given pairs, before ICP


def check_outputs(inputs: dict, outputs: dict) -> None:
    """Fail fast (exit 2), before any work, on outputs that cannot be written or would overwrite an input.

    ``inputs`` and ``outputs`` map option names (e.g. ``"SOURCE"``, ``"--output"``) to paths or None.
    ``-`` (standard output) is allowed where an option documents it (``--output``, ``--matrix-out``).
    """
    seen = {}
    for opt, path in outputs.items():
        if path is None:
            continue
        if os.fspath(path) == STDOUT:
            if opt not in ("--output", "--matrix-out"):
                raise UsageError(f"{opt} -: standard output is only for --output and --matrix-out")
            real = STDOUT
        else:
            try:
                check_output(path, f"{opt} {path}")
            except FileError as exc:
                raise UsageError(str(exc)) from None
            for in_opt, in_path in inputs.items():
                if in_path is not None and same_file(path, in_path):
                    raise UsageError(f"{opt} {path}: is the {in_opt} input file; rotorreg never writes over an input")
            real = os.path.realpath(path)
        if real in seen:
            raise UsageError(f"{opt} and {seen[real]} both name {path}; give each output its own file")
        seen[real] = opt
    aligned = outputs.get("--aligned")
    source_suffix = Path(inputs["SOURCE"]).suffix.lower() if inputs.get("SOURCE") is not None else None
    if aligned is not None and Path(aligned).suffix.lower() not in (*io.SAVE_SUFFIXES, source_suffix):
        raise UsageError(f"--aligned {aligned}: unsupported format {Path(aligned).suffix!r}, "
                         f"expected the source's own or one of {', '.join(io.SAVE_SUFFIXES)}")
    rrd = outputs.get("--rerun")
    if rrd is not None and Path(rrd).suffix.lower() != ".rrd":
        raise UsageError(f"--rerun {rrd}: expected a .rrd file name, got suffix {Path(rrd).suffix!r}")


def _nonfinite_rows(a: np.ndarray) -> np.ndarray:
    if np.isfinite(a).all():            # the common case, without a slow (N, 3) row reduction
        return np.zeros(len(a), dtype=bool)
    return ~np.isfinite(a).all(axis=1)


def associate(ref_stamps, est_stamps, max_diff: float = 0.01, offset: float = 0.0):
    """Pair two trajectories' poses by timestamp as evo does (``evo.core.sync.associate_trajectories``).

    The trajectory with fewer poses is matched against the other: each of its stamps takes the closest
    stamp of the other (``offset`` added to the estimate's stamps) if within ``max_diff``.

    Parameters
    ----------
    ref_stamps : (m,) float
        The reference's (target's) timestamps, seconds.
    est_stamps : (n,) float
        The estimate's (source's) timestamps.

    Returns
    -------
    est_index, ref_index : (k,) int64
        Matched pose indices, in the order of the shorter trajectory.
    """
    ref = np.asarray(ref_stamps, dtype=np.float64)
    est = np.asarray(est_stamps, dtype=np.float64)
    est_longer = len(est) > len(ref)
    short, long_ = (ref, est) if est_longer else (est, ref)
    i_short, i_long = _matching_time_indices(short, long_, max_diff, offset if est_longer else -offset)
    return (i_long, i_short) if est_longer else (i_short, i_long)


def _matching_time_indices(stamps_1, stamps_2, max_diff, offset_2):
    """``evo.core.sync.matching_time_indices``, vectorised: the same comparisons in the same order."""
    stamps_2 = stamps_2 + offset_2
    if not np.all(np.diff(stamps_2) >= 0):      # unsorted: the closest stamp by linear search
        diffs = np.abs(stamps_2[None, :] - stamps_1[:, None]) if len(stamps_1) * len(stamps_2) < 4e7 else None
        if diffs is None:
            best = np.array([int(np.argmin(np.abs(stamps_2 - s))) for s in stamps_1], dtype=np.int64)
            d = np.abs(stamps_2[best] - stamps_1)
        else:
            best = np.argmin(diffs, axis=1)
            d = diffs[np.arange(len(stamps_1)), best]
        keep = np.flatnonzero(d <= max_diff)
        return keep, best[keep]
    inside = ~((stamps_1 < stamps_2[0] - max_diff) | (stamps_1 > stamps_2[-1] + max_diff))
    idx = np.minimum(np.searchsorted(stamps_2, stamps_1, side="right"), len(stamps_2) - 1)
    diff_ub = stamps_2[idx] - stamps_1
    diff_lb = np.where(idx > 0, stamps_1 - stamps_2[np.maximum(idx - 1, 0)], np.inf)
    upper = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    lower = ~upper & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    keep = np.flatnonzero(inside & (upper | lower))
    best = np.where(upper, idx, idx - 1)[keep]
    return keep, best.astype(np.int64)


def rotation_errors_deg(R_target, R_source, R) -> np.ndarray:
    """Angles (degrees) of ``R_target_i^T · R · R_source_i``: the rotational APE of the aligned poses, as evo's
    ``APE(PoseRelation.rotation_angle_deg)`` (the angle of ``inv(ref_i) · est_i``)."""
    E = np.einsum("nji,jk,nkl->nil", R_target, R, R_source)
    q = matrix_to_quaternion(E)
    return np.degrees(2 * np.arctan2(np.linalg.norm(q[:, 1:], axis=1), np.abs(q[:, 0])))


def pair_points(src: io.Geometry, tgt: io.Geometry, *, correspondences=None, weights=None,
                drop_invalid=False, t_max_diff: float = 0.01, t_offset: float = 0.0):
    """Corresponding ``(P, Q, w, info)`` from two loaded geometries.

    Points pair by index unless a correspondence file is given; two trajectories with timestamps pair by
    timestamp (:func:`associate`, ``t_max_diff`` and ``t_offset`` in seconds, added to the source's).
    Pairs with NaN/Inf coordinates are an
    error naming the file, the first bad index and how many, or are dropped with ``drop_invalid``.
    ``info`` says what was done (``pairs``, ``dropped``, ``identity`` pairing).
    """
    ns, nt = len(src.points), len(tgt.points)
    w = None
    if correspondences is None and src.trajectory is not None and tgt.trajectory is not None \
            and src.trajectory.timestamps is not None and tgt.trajectory.timestamps is not None:
        si, ti = associate(tgt.trajectory.timestamps, src.trajectory.timestamps, t_max_diff, t_offset)
        if len(si) == 0:
            raise InputError(f"{src.path} and {tgt.path}: no timestamps match within --t-max-diff {t_max_diff:g} s "
                             f"(--t-offset {t_offset:g} s); source {src.trajectory.timestamps[0]:.17g}.."
                             f"{src.trajectory.timestamps[-1]:.17g}, target {tgt.trajectory.timestamps[0]:.17g}.."
                             f"{tgt.trajectory.timestamps[-1]:.17g}")
        P, Q = src.points[si], tgt.points[ti]
        identity = False
    elif correspondences is not None:
        si, ti, w = io.load_correspondences(correspondences, ns, nt)
        P, Q = src.points[si], tgt.points[ti]
        identity = False
    else:
        if ns != nt:
            raise InputError(f"{src.path} has {ns} points and {tgt.path} has {nt}: without --correspondences "
                             f"points pair by index, so the counts must be equal")
        si = ti = None
        P, Q = src.points, tgt.points
        identity = True
    if weights is not None:
        if w is not None:
            raise UsageError("weights given twice: in the correspondence file's third column and with --weights")
        w = io.load_weights(weights, len(P))
    info = {"dropped": 0, "identity": identity, "source_index": si, "target_index": ti}
    if drop_invalid:
        bad = _nonfinite_rows(P) | _nonfinite_rows(Q)
        info["dropped"] = dropped = int(bad.sum())
        if dropped:
            keep = ~bad
            P, Q = P[keep], Q[keep]
            w = None if w is None else w[keep]
            base = np.arange(len(keep))
            info.update(identity=False, source_index=(base if si is None else si)[keep],
                        target_index=(base if ti is None else ti)[keep])
            if len(P) == 0:
                raise InputError(f"every pair has NaN or Inf coordinates ({dropped} dropped), nothing left to align")
    info["pairs"] = len(P)
    return P, Q, w, info


def nonfinite_error(src, tgt, P, Q, info) -> InputError:
    """The file-level message for NaN/Inf among the paired points (the library only names `source`)."""
    for g, A, idx in ((src, P, info["source_index"]), (tgt, Q, info["target_index"])):
        b = _nonfinite_rows(A)
        if b.any():
            first = int(np.argmax(b))
            point_index = first if idx is None else int(idx[first])
            return InputError(f"{g.path}: {int(b.sum())} of the paired points have NaN or Inf coordinates "
                              f"(the first is point {point_index}); use --drop-invalid to drop those pairs")
    return InputError("NaN or Inf among the paired points")


def add_crs(data: dict, source_crs, target_crs) -> None:
    """Record each file's CRS in the JSON, and the units the transform is in (the target's CRS units)."""
    data["source"]["crs"] = source_crs
    data["target"]["crs"] = target_crs
    data["units"] = None if target_crs is None else target_crs.get("units")


def trust_warnings(res: Registration, method: str) -> list:
    """Warnings from a robust breakdown and the optimality certificate (docs/uncertainty.md); empty when neither."""
    out = []
    if res.robust is not None and res.robust.get("breakdown"):
        out.append(f"robust registration broke down: {res.robust['breakdown']} (returned anyway: --allow-degenerate)")
    if res.certified:
        return out
    hint = (" (the paper's Algorithm 1 fails on the rotations with q_w - q_x + q_y - q_z = 0; "
            "use --method rotor)") if method == "paper" else ""
    return out + [f"NOT CERTIFIED: the returned rotation is not the least-squares optimum (optimality gap "
                  f"{res.optimality_gap:.3g} > {CERTIFIED_BELOW:g}){hint}"]


def _write_matrix(path, matrix) -> None:
    with open(path, "w", encoding="ascii") as fh:
        for row in np.asarray(matrix):
            fh.write(" ".join("%.17g" % v for v in row) + "\n")


PathLike = Union[str, "os.PathLike[str]"]


def align_files(source: PathLike, target: PathLike, *, output: PathLike | None = None,
                matrix_out: PathLike | None = None, aligned: PathLike | None = None, rerun: PathLike | None = None,
                inliers_out: PathLike | None = None, correspondences: PathLike | None = None,
                weights: PathLike | None = None, scale: bool = False, method: str = "rotor", invert: bool = False,
                drop_invalid: bool = False, allow_degenerate: bool = False, robust: str | None = None,
                inlier_threshold: float | None = None, rerun_up: str | None = None,
                rerun_max_points: int | None = None, format: str | None = None, t_max_diff: float = 0.01,
                t_offset: float = 0.0, precision: str | None = None, ignore_crs: bool = False,
                stream: bool | None = None, scan: int | None = None, e57_frame: str = "world",
                refine: str | None = None, refine_max_distance: float | None = None) -> AlignReport:
    """Align the scan in ``source`` onto ``target`` and write the requested outputs.

    ``format`` reads both inputs as that format (:data:`rotorreg.io.FORMATS`) whatever their suffix.
    Two trajectories pair by timestamp (``t_max_diff``, ``t_offset`` in seconds, as evo's ``--t_max_diff``
    and ``--t_offset``); their report adds the rotational error of the aligned poses (``metrics.rotation_deg``).
    ``precision`` (``"float32"``, ``"float64"``) is the coordinate type of ``aligned``; by default the source's.
    With ``refine`` (``"icp"`` or ``"icp-plane"``, :mod:`rotorreg.refine`) the alignment of the pairs is only
    the start: ICP on all points of both files refines it, and the result describes ICP's final
    correspondence set; ``data["refine"]`` records the initial transform, its metrics and what ICP did.


    Returns an :class:`AlignReport`. Raises :class:`rotorreg.RotorregError` subclasses (exit codes 1–3);
    on any error no output is created and existing files are untouched.

    Files that declare a coordinate reference system (LAS/LAZ, E57) must declare the same one unless
    ``ignore_crs``; the JSON records each file's CRS and the target's units. ``stream`` (``None``:
    automatic for files of :data:`rotorreg.stream.AUTO_STREAM_POINTS` points or more) aligns in
    passes over chunks, never holding both files (:func:`rotorreg.stream.fit_streamed`). ``scan`` (one index
    for both files, or a ``(source, target)`` pair with ``None`` for "the only scan") and ``e57_frame``
    pick an E57 file's scan and whether its pose is applied (:mod:`rotorreg.io.e57`).
    """
    inputs = {"SOURCE": source, "TARGET": target, "--correspondences": correspondences, "--weights": weights}
    outputs = {"--output": output, "--matrix-out": matrix_out, "--aligned": aligned, "--rerun": rerun,
               "--inliers-out": inliers_out}
    check_outputs(inputs, outputs)
    if inliers_out is not None and robust is None:
        raise UsageError("--inliers-out needs --robust (huber, cauchy or tls)")
    if inlier_threshold is not None and robust is None:
        raise UsageError("--inlier-threshold needs --robust (huber, cauchy or tls)")
    scans = scan if isinstance(scan, tuple) else (scan, scan)
    if scan is not None and not any(Path(p).suffix.lower() == ".e57" for p in (source, target)):
        raise UsageError(f"--scan {scan}: applies to E57 files, and neither SOURCE nor TARGET is one")
    if refine_max_distance is not None and refine is None:
        raise UsageError("--refine-max-distance needs --refine (icp or icp-plane)")
    if refine is not None and scale:
        raise UsageError("--refine estimates a rigid transform; it cannot be combined with --scale")

    _check_precision(precision)
    if use_stream(source, target, stream, robust):
        return _align_streamed(source, target, output=output, matrix_out=matrix_out, aligned=aligned, rerun=rerun,
                               correspondences=correspondences, weights=weights, scale=scale, method=method,
                               invert=invert, drop_invalid=drop_invalid, allow_degenerate=allow_degenerate,
                               rerun_up=rerun_up, rerun_max_points=rerun_max_points, ignore_crs=ignore_crs,
                               scans=scans, e57_frame=e57_frame)
    src = io.load(source, format, scan=scans[0], e57_frame=e57_frame)
    tgt = io.load(target, format, scan=scans[1], e57_frame=e57_frame)
    crs = (io.read_crs(src), io.read_crs(tgt))
    crs_warnings = check_crs(str(source), crs[0], str(target), crs[1], ignore=ignore_crs)
    P, Q, w, info = pair_points(src, tgt, correspondences=correspondences, weights=weights,
                                drop_invalid=drop_invalid, t_max_diff=t_max_diff, t_offset=t_offset)
    try:
        res = register(P, Q, w, scale=scale, method=method, allow_degenerate=allow_degenerate,
                                robust=robust, inlier_threshold=inlier_threshold)
    except NonFiniteError as exc:           # checked inside register at no extra pass; name the file here
        raise nonfinite_error(src, tgt, P, Q, info) from exc
    except DegenerateError as exc:
        raise _degenerate(source, target, exc) from exc

    warnings = crs_warnings + _fit_warnings(info["dropped"], res.degeneracy)
    initial = None
    if refine is not None:
        from .refine import refine_icp

        initial = res
        warnings += [f"initial alignment of the pairs: {w}" for w in trust_warnings(res, method)]
        res, icp, _ = refine_icp(src.points, tgt.points, initial, mode=refine, max_distance=refine_max_distance,
                                 initial_rmse=initial.rmse, target_faces=tgt.faces,
                                 register_options={"method": method, "allow_degenerate": allow_degenerate})
        if not icp["converged"]:
            warnings.append(f"ICP did not settle within its iteration cap ({icp['iterations']} iterations)")
    warnings += trust_warnings(res, method)

    T = res.inverse() if invert else res
    data = _report_data(res.to_dict(), T, invert, info["dropped"], (source, src.format, len(src.points)),
                        (target, tgt.format, len(tgt.points)), crs, correspondences, weights)
    if initial is not None:
        first = initial.to_dict()
        data["refine"] = {**icp, "initial": {k: first[k] for k in ("matrix", "rotation", "translation", "quaternion",
                                                                   "metrics", "diagnostics") if k in first}}
    if src.trajectory is not None and tgt.trajectory is not None:
        si, ti = (np.arange(len(P)) if v is None else v for v in (info["source_index"], info["target_index"]))
        errors = rotation_errors_deg(tgt.trajectory.rotations[ti], src.trajectory.rotations[si], res.rotation)
        data["metrics"]["rotation_deg"] = error_statistics(errors)
        data["trajectory"] = {"source_format": src.format, "target_format": tgt.format, "pairs": int(len(P)),
                              "source_poses": int(len(src.points)), "target_poses": int(len(tgt.points)),
                              "t_max_diff": t_max_diff, "t_offset": t_offset}
    report = AlignReport(data=data, result=res, transform=T, warnings=warnings, loaded=(src, tgt, P, Q, info),
                         initial=initial)
    write_outputs(report, src, tgt, P, Q, info, output=output, matrix_out=matrix_out, aligned=aligned,
                  rerun=rerun, inliers_out=inliers_out, rerun_up=rerun_up, rerun_max_points=rerun_max_points,
                  precision=precision)
    return report


def _degenerate(source, target, exc: DegenerateError) -> DegenerateError:
    return DegenerateError(f"{source} -> {target}: {exc.reason}; use --allow-degenerate to get one optimal "
                           "rotation", degeneracy=exc.degeneracy)


def _fit_warnings(dropped: int, degeneracy: float) -> list:
    warnings = []
    if dropped:
        warnings.append(f"dropped {dropped} pair(s) with NaN or Inf coordinates")
    if degeneracy < DEGENERATE_BELOW:
        warnings.append(f"the rotation is not determined by the data (g_H = {degeneracy:.3g}); "
                        "one optimal rotation was returned (--allow-degenerate)")
    elif degeneracy < ILL_CONDITIONED_BELOW:
        warnings.append(f"the rotation is ill-determined (g_H = {degeneracy:.3g} < {ILL_CONDITIONED_BELOW:g}): "
                        "nearly collinear or symmetric points; expect an error of about 2e-16/g_H rad or more")
    return warnings


def _report_data(data, T, invert, dropped, source, target, crs, correspondences, weights) -> dict:
    """The JSON of an alignment: the fit's fields, the direction, the files (``(path, format, points)``)."""
    if invert:
        data.update(T.to_dict())     # matrix, rotation, translation, scale of T_source_target
    data["direction"] = "T_source_target (maps target into source)" if invert else \
        "T_target_source (maps source into target)"
    data["metrics"]["dropped"] = dropped
    for key, (path, fmt, n) in (("source", source), ("target", target)):
        data[key] = {"path": str(path), "points": int(n), "format": fmt}
    add_crs(data, *crs)
    data["correspondences"] = None if correspondences is None else str(correspondences)
    data["weights"] = None if weights is None else str(weights)
    data["rotorreg_version"] = __version__
    return data


def use_stream(source, target, stream: bool | None, robust) -> bool:
    """Whether :func:`align_files` streams: as asked (``--stream`` needs two streamable files and no
    ``--robust``), or by default when both can be and one has :data:`rotorreg.stream.AUTO_STREAM_POINTS`
    points or more."""
    if stream is False:
        return False
    from . import stream as streaming

    if stream is None:
        if robust is not None or not (streaming.streamable(source) and streaming.streamable(target)):
            return False
        counts = [streaming.point_count(p) for p in (source, target)]
        return None not in counts and max(counts) >= streaming.AUTO_STREAM_POINTS
    if robust is not None:
        raise UsageError("--stream cannot be combined with --robust: reweighting needs every pair in memory")
    for opt, path in (("SOURCE", source), ("TARGET", target)):
        why = streaming.why_not_streamable(path)
        if why is not None:
            raise UsageError(f"--stream: {opt} {path} {why}" if why.startswith("cannot") else
                             f"--stream: {opt} {path}: {why} (streamable formats: {streaming.STREAMABLE})")
    return True


class _FileRef:
    """A file of the streamed path: its ``path`` and ``format``; ``points`` load on first use (only for an
    ``--aligned`` output in another format family than the source's)."""

    faces = None
    is_mesh = False
    trajectory = None
    selection = None

    def __init__(self, path):
        self.path = str(path)
        self.format = Path(self.path).suffix.lower().lstrip(".")
        self._points = None

    @property
    def points(self):
        if self._points is None:
            sel = self.selection or {}
            self._points = (io.load(self.path, scan=sel.get("scan"), e57_frame=sel.get("frame", "world")).points
                            if sel else io.load(self.path).points)
        return self._points


def _align_streamed(source, target, *, output, matrix_out, aligned, rerun, correspondences, weights, scale,
                    method, invert, drop_invalid, allow_degenerate, rerun_up, rerun_max_points,
                    ignore_crs, scans=(None, None), e57_frame="world") -> AlignReport:
    """:func:`align_files` in passes over chunks (:func:`rotorreg.stream.fit_streamed`)."""
    from .recording import DEFAULT_MAX_POINTS
    from .stream import fit_streamed

    src, tgt = _FileRef(source), _FileRef(target)
    for ref, scan in ((src, scans[0]), (tgt, scans[1])):
        if ref.format == "e57":
            ref.selection = {"scan": scan, "frame": e57_frame}
    crs = (io.read_crs(src), io.read_crs(tgt))
    warnings = check_crs(str(source), crs[0], str(target), crs[1], ignore=ignore_crs)
    try:
        fit = fit_streamed(source, target, correspondences=correspondences, weights=weights, scale=scale,
                           method=method, drop_invalid=drop_invalid, allow_degenerate=allow_degenerate,
                           sample_points=(rerun_max_points or DEFAULT_MAX_POINTS) if rerun is not None else 10_000,
                           selections=(src.selection, tgt.selection))
    except DegenerateError as exc:
        raise _degenerate(source, target, exc) from exc
    warnings += _fit_warnings(fit.dropped, fit.degeneracy)
    T = fit.transform.inverse() if invert else fit.transform
    data = _report_data(fit.data, T, invert, fit.dropped, (source, src.format, fit.counts[0]),
                        (target, tgt.format, fit.counts[1]), crs, correspondences, weights)
    report = AlignReport(data=data, result=fit.transform, transform=T, warnings=warnings)
    P, Q = fit.sample
    info = {"identity": False, "source_index": None, "target_index": None, "dropped": fit.dropped}
    write_outputs(report, src, tgt, P, Q, info, output=output, matrix_out=matrix_out, aligned=aligned,
                  rerun=rerun, rerun_up=rerun_up, rerun_max_points=rerun_max_points)
    return report


def _check_precision(precision) -> None:
    if precision not in (None, "float32", "float64"):
        raise UsageError(f"--precision {precision}: expected float32 or float64")


def write_outputs(report, src, tgt, P, Q, info, *, output, matrix_out, aligned, rerun, inliers_out=None,
                  rerun_up=None, rerun_max_points=None, precision=None) -> None:
    """Write all outputs or none (:class:`rotorreg.files.OutputGroup`): each is staged first and committed
    only when all were written; the JSON (``output``) is renamed last, as the marker of a complete run."""
    import json

    res = report.result
    with OutputGroup() as group:
        if matrix_out is not None:
            _write_matrix(group.stage(matrix_out), report.transform.matrix)
        if aligned is not None:
            note = io.write_moved(group.stage(aligned), src, res.matrix, Path(aligned).suffix.lower(),
                                  precision=precision)
            if note:
                report.warnings.append(f"--aligned {aligned}: {note}")
        if inliers_out is not None:
            with open(group.stage(inliers_out), "w", encoding="ascii") as fh:
                fh.write("source_index target_index inlier\n")
                pairs = report.initial or res           # the inliers among the given pairs
                n = len(pairs.inliers)
                si, ti = (np.arange(n) if v is None else v for v in (info["source_index"], info["target_index"]))
                for i, j, ok in zip(si.tolist(), ti.tolist(), pairs.inliers.tolist()):
                    fh.write(f"{i} {j} {int(ok)}\n")
        if rerun is not None:
            from .recording import DEFAULT_MAX_POINTS, default_up, log_alignment, open_recording

            tmp = group.stage(rerun)
            faces_ok = info["identity"]
            notes = [f"{report.data['method']} method: `{src.path}` ({src.format}) → `{tgt.path}` ({tgt.format})"]
            with open_recording(str(tmp), staged=True) as rec:     # the group commits it with the other outputs
                log_alignment(rec, P, Q, res if report.initial is None else report.transform, residuals=None,
                              source_faces=src.faces if faces_ok else None,
                              target_faces=tgt.faces if faces_ok else None,
                              up=rerun_up or default_up(tgt.format, src.format),
                              max_points=rerun_max_points or DEFAULT_MAX_POINTS,
                              summary="\n".join(f"- {n}" for n in notes + report.warnings))
        if output is not None:
            with open(group.stage(output), "w", encoding="utf-8") as fh:
                json.dump(report.data, fh, indent=2, allow_nan=False)
                fh.write("\n")
    report.written = [p for p in (output, matrix_out, aligned, rerun, inliers_out) if p is not None]


def apply_file(transform: PathLike, input_path: PathLike, output: PathLike, *, invert: bool = False,
               format: str | None = None, precision: str | None = None) -> str:
    """``rotorreg apply``: write ``input_path`` moved by a saved transform; returns the line(s) to print.

    In the input's own format the output is the input file moved (every attribute and element kept, normals
    rotated: :func:`rotorreg.io.write_moved`); in another format, coordinates and faces only (said in the
    returned text).
    """
    check_outputs({"TRANSFORM": transform, "INPUT": input_path}, {"OUTPUT": output})
    _check_precision(precision)
    suffix = Path(output).suffix.lower()
    same = suffix == Path(input_path).suffix.lower()
    if not same and suffix not in io.SAVE_SUFFIXES:
        raise UsageError(f"OUTPUT {output}: unsupported format {Path(output).suffix!r}, "
                         f"expected the input's own or one of {', '.join(io.SAVE_SUFFIXES)}")
    T = Transform.load(transform)
    if invert:
        T = T.inverse()
    ref = _FileRef(input_path)
    if format is None and io.moved_writer(ref.format, output) is not None:   # a survey file: moved, streamed
        from .stream import point_count

        check_readable(input_path)
        with OutputGroup() as group:
            io.write_moved(group.stage(output), ref, T.matrix, suffix, precision=precision)
        n, kind, note = point_count(input_path), f"{ref.format.upper()} records kept", None
    else:
        geom = io.load(input_path, format)
        with OutputGroup() as group:
            note = io.write_moved(group.stage(output), geom, T.matrix, suffix, precision=precision)
        n = len(geom.points)
        kind = f"mesh ({len(geom.faces)} faces)" if geom.is_mesh else (
            f"{geom.format} trajectory" if geom.trajectory is not None else "point cloud")
    inverse = "the inverse of " if invert else ""
    line = f"wrote {output}: {n} points, {kind}, mapped by {inverse}{transform}"
    return line if note is None else f"{line}\nwarning: {note}"
