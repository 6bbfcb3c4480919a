"""The summary that ``rotorreg align`` and ``rotorreg demo`` print."""

from __future__ import annotations

import math


def format_summary(report) -> str:
    """The human summary printed by ``rotorreg align``."""
    d = report.data
    T = report.transform
    axis, angle = T.axis_angle
    m = d["metrics"]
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
    lines += [
        f"  rmse         before {m['rmse_before']:.6g}  after {m['rmse']:.6g}  (max {m['max']:.6g}, "
        f"median {m['median']:.6g})",
        f"  degeneracy   g_H = {d['diagnostics']['degeneracy']:.4g} "
        + ("(well determined)" if d["diagnostics"]["well_determined"] else "(ILL-DETERMINED)"),
    ]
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
        lines.append(f"  robust       {rob['kernel']}: {rob['inliers']} of {m['n']} pairs are inliers "
                     f"(threshold {rob['threshold']:.6g}, {rob['iterations']} iterations)")
    if report.written:
        lines.append("  wrote        " + ", ".join(report.written))
    return "\n".join(lines)
