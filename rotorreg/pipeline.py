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
from .errors import DegenerateError, FileError, InputError, NonFiniteError, UsageError
from .files import STDOUT, OutputGroup, check_output, same_file
from .registration import DEGENERATE_BELOW, ILL_CONDITIONED_BELOW, Registration, register
from .transform import Transform
from .trust import CERTIFIED_BELOW


@dataclass
class AlignReport:
    """What an alignment produced: the JSON-ready ``data``, the result, the outputs and any warnings."""

    data: dict
    result: Registration
    transform: Transform
    written: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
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
    if aligned is not None and Path(aligned).suffix.lower() not in io.SAVE_SUFFIXES:
        raise UsageError(f"--aligned {aligned}: unsupported format {Path(aligned).suffix!r}, "
                         f"expected one of {', '.join(io.SAVE_SUFFIXES)}")
    rrd = outputs.get("--rerun")
    if rrd is not None and Path(rrd).suffix.lower() != ".rrd":
        raise UsageError(f"--rerun {rrd}: expected a .rrd file name, got suffix {Path(rrd).suffix!r}")


def _nonfinite_rows(a: np.ndarray) -> np.ndarray:
    if np.isfinite(a).all():            # the common case, without a slow (N, 3) row reduction
        return np.zeros(len(a), dtype=bool)
    return ~np.isfinite(a).all(axis=1)


def pair_points(src: io.Geometry, tgt: io.Geometry, *, correspondences=None, weights=None,
                drop_invalid=False):
    """Corresponding ``(P, Q, w, info)`` from two loaded geometries.

    Points pair by index unless a correspondence file is given. Pairs with NaN/Inf coordinates are an
    error naming the file, the first bad index and how many, or are dropped with ``drop_invalid``.
    ``info`` says what was done (``pairs``, ``dropped``, ``identity`` pairing).
    """
    ns, nt = len(src.points), len(tgt.points)
    w = None
    if correspondences is not None:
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
                rerun_max_points: int | None = None, refine: str | None = None,
                refine_max_distance: float | None = None) -> AlignReport:
    """Align the scan in ``source`` onto ``target`` and write the requested outputs.

    With ``refine`` (``"icp"`` or ``"icp-plane"``, :mod:`rotorreg.refine`) the alignment of the pairs is only
    the start: ICP on all points of both files refines it, and the result describes ICP's final
    correspondence set; ``data["refine"]`` records the initial transform, its metrics and what ICP did.

    Returns an :class:`AlignReport`. Raises :class:`rotorreg.RotorregError` subclasses (exit codes 1–3);
    on any error no output is created and existing files are untouched.
    """
    inputs = {"SOURCE": source, "TARGET": target, "--correspondences": correspondences, "--weights": weights}
    outputs = {"--output": output, "--matrix-out": matrix_out, "--aligned": aligned, "--rerun": rerun,
               "--inliers-out": inliers_out}
    check_outputs(inputs, outputs)
    if inliers_out is not None and robust is None:
        raise UsageError("--inliers-out needs --robust (huber, cauchy or tls)")
    if inlier_threshold is not None and robust is None:
        raise UsageError("--inlier-threshold needs --robust (huber, cauchy or tls)")
    if refine_max_distance is not None and refine is None:
        raise UsageError("--refine-max-distance needs --refine (icp or icp-plane)")
    if refine is not None and scale:
        raise UsageError("--refine estimates a rigid transform; it cannot be combined with --scale")

    src = io.load(source)
    tgt = io.load(target)
    P, Q, w, info = pair_points(src, tgt, correspondences=correspondences, weights=weights,
                                drop_invalid=drop_invalid)
    try:
        res = register(P, Q, w, scale=scale, method=method, allow_degenerate=allow_degenerate,
                                robust=robust, inlier_threshold=inlier_threshold)
    except NonFiniteError as exc:           # checked inside register at no extra pass; name the file here
        raise nonfinite_error(src, tgt, P, Q, info) from exc
    except DegenerateError as exc:
        raise DegenerateError(f"{source} -> {target}: {exc.reason}; use --allow-degenerate to get one optimal "
                              "rotation", degeneracy=exc.degeneracy) from exc

    warnings = []
    if info["dropped"]:
        warnings.append(f"dropped {info['dropped']} pair(s) with NaN or Inf coordinates")
    if res.degeneracy < DEGENERATE_BELOW:
        warnings.append(f"the rotation is not determined by the data (g_H = {res.degeneracy:.3g}); "
                        "one optimal rotation was returned (--allow-degenerate)")
    elif res.degeneracy < ILL_CONDITIONED_BELOW:
        warnings.append(f"the rotation is ill-determined (g_H = {res.degeneracy:.3g} < {ILL_CONDITIONED_BELOW:g}): "
                        "nearly collinear or symmetric points; expect an error of about 2e-16/g_H rad or more")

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
    data = res.to_dict()
    if initial is not None:
        first = initial.to_dict()
        data["refine"] = {**icp, "initial": {k: first[k] for k in ("matrix", "rotation", "translation", "quaternion",
                                                                   "metrics", "diagnostics") if k in first}}
    if invert:
        data.update(T.to_dict())     # matrix, rotation, translation, scale of T_source_target
    data["direction"] = "T_source_target (maps target into source)" if invert else \
        "T_target_source (maps source into target)"
    data["metrics"]["dropped"] = info["dropped"]
    data["source"] = {"path": str(source), "points": int(len(src.points)), "format": src.format}
    data["target"] = {"path": str(target), "points": int(len(tgt.points)), "format": tgt.format}
    data["correspondences"] = None if correspondences is None else str(correspondences)
    data["weights"] = None if weights is None else str(weights)
    data["rotorreg_version"] = __version__

    report = AlignReport(data=data, result=res, transform=T, warnings=warnings, initial=initial)
    write_outputs(report, src, tgt, P, Q, info, output=output, matrix_out=matrix_out, aligned=aligned,
                  rerun=rerun, inliers_out=inliers_out, rerun_up=rerun_up, rerun_max_points=rerun_max_points)
    return report


def write_outputs(report, src, tgt, P, Q, info, *, output, matrix_out, aligned, rerun, inliers_out=None,
                  rerun_up=None, rerun_max_points=None) -> None:
    """Write all outputs or none (:class:`rotorreg.files.OutputGroup`): each is staged first and committed
    only when all were written; the JSON (``output``) is renamed last, as the marker of a complete run."""
    import json

    res = report.result
    with OutputGroup() as group:
        if matrix_out is not None:
            _write_matrix(group.stage(matrix_out), report.transform.matrix)
        if aligned is not None:
            io.save(group.stage(aligned), res.apply(src.points), src.faces)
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
            with open_recording(str(tmp)) as rec:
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


def apply_file(transform: PathLike, input_path: PathLike, output: PathLike, *, invert: bool = False) -> str:
    """``rotorreg apply``: map a geometry file by a saved transform; returns the line to print."""
    check_outputs({"TRANSFORM": transform, "INPUT": input_path}, {"OUTPUT": output})
    if Path(output).suffix.lower() not in io.SAVE_SUFFIXES:
        raise UsageError(f"OUTPUT {output}: unsupported format {Path(output).suffix!r}, "
                         f"expected one of {', '.join(io.SAVE_SUFFIXES)}")
    T = Transform.load(transform)
    if invert:
        T = T.inverse()
    geom = io.load(input_path)
    io.save(output, T.apply(geom.points), geom.faces)
    kind = f"mesh ({len(geom.faces)} faces)" if geom.is_mesh else "point cloud"
    inverse = "the inverse of " if invert else ""
    return f"wrote {output}: {len(geom.points)} points, {kind}, mapped by {inverse}{transform}"
