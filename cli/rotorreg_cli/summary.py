"""The summary that ``rotorreg align`` and ``rotorreg demo`` print."""

from __future__ import annotations

import math


def _rmse_line(m) -> str:
    """rmse before/after, saying which are weighted (README: Metrics)."""
    w = m.get("weighting", {})
    label = "weighted" if m.get("weighted") else "unweighted"
    line = f"  rmse         {label}: before {m['rmse_before']:.6g}  after {m['rmse']:.6g}"
    if m.get("weighted"):
        line += (f"  ({m.get('weights', 'pair')} weights; unweighted: before {m['rmse_before_unweighted']:.6g}"
                 f"  after {m['rmse_unweighted']:.6g})")
    return line + (f"\n  residuals    {w.get('max', 'unweighted')}: max {m['max']:.6g}, median {m['median']:.6g}")


def format_summary(report) -> str:
    """The human summary printed by ``rotorreg align``."""
    d = report.data
    T = report.transform
    axis, angle = T.axis_angle
    m = d["metrics"]
    diag = d["diagnostics"]
    lines = [
        f"rotorreg {d['rotorreg_version']}: {d['method']} method, {m['n']} pairs"
        + (f" ({m['dropped']} dropped)" if m.get("dropped") else ""),
        f"  direction    {d['direction']}",
        f"  rotation     {math.degrees(float(angle)):.9g} deg about [{', '.join('%.9g' % v for v in axis)}]",
        f"  quaternion   w x y z = [{', '.join('%.12g' % v for v in T.quaternion)}]",
        f"  translation  [{', '.join('%.12g' % v for v in T.translation)}]",
    ]
    if d["scale"] != 1.0 or report.result.scale != 1.0:
        lines.append(f"  scale        {d['scale']:.12g}")
    lines.append(_rmse_line(m))
    verdict = "(well determined)" if diag["well_determined"] else "(ILL-DETERMINED)"
    if not diag.get("certified", True):
        verdict = "(the data determine the rotation; the returned one is NOT it: see certificate)"
    lines.append(f"  degeneracy   g_H = {diag['degeneracy']:.4g} {verdict}")
    if "certified" in diag:
        lines.append("  certificate  " + (f"globally optimal (gap {diag['optimality_gap']:.2g})" if diag["certified"]
                                          else f"NOT OPTIMAL (gap {diag['optimality_gap']:.3g}): do not use"))
    u = d.get("uncertainty")
    if u:
        lines.append(f"  uncertainty  1-sigma rotation {u['rotation_deg']['worst']:.3g} deg (worst axis), "
                     f"translation {u['translation']['worst']:.3g} (worst direction); noise sigma "
                     f"{u['noise_sigma']:.3g}")
    ref = d.get("refine")
    if ref:
        im = ref["initial"]["metrics"]
        lines.append(f"  refined      {ref['mode']} on all points: {ref['iterations']} iterations in "
                     f"{len(ref['stages'])} stage(s), final distance {ref['stages'][-1]:.6g}, fitness "
                     f"{ref['fitness']:.4g}, inlier rmse {ref['inlier_rmse']:.6g}, {ref['correspondences']} pairs")
        lines.append(f"  initial      from {im['n']} given pairs: rmse {im['rmse']:.6g} "
                     "(the metrics above are of ICP's final correspondences)")
    traj = d.get("trajectory")
    if traj:
        rot = m["rotation_deg"]
        lines.append(f"  trajectory   {traj['source_format']} -> {traj['target_format']}: {traj['pairs']} of "
                     f"{traj['source_poses']} source poses associated; APE mean {m['mean']:.6g}, std {m['std']:.6g}")
        lines.append(f"  rotation err rmse {rot['rmse']:.6g} deg  (max {rot['max']:.6g}, median {rot['median']:.6g})")
    for w in report.warnings:
        lines.append(f"  warning      {w}")
    rob = d.get("robust")
    if rob:
        frac = rob.get("inlier_fraction", rob["inliers"] / max(m["n"], 1))
        lines.append(f"  robust       {rob['kernel']}: {rob['inliers']} of {m['n']} pairs are inliers "
                     f"({100 * frac:.1f}%, threshold {rob['threshold']:.6g}"
                     + (" given" if rob.get("threshold_given") else " estimated")
                     + f", {rob['iterations']} iterations)")
    if report.written:
        lines.append("  wrote        " + ", ".join(report.written))
    return "\n".join(lines)
