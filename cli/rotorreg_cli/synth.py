"""``rotorreg synth`` and ``rotorreg demo``: synthetic pairs with ground truth, and the built-in demo."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rotorreg.errors import FileError, InputError, UsageError

#: The generator's parameter names as the command line spells them, for its messages.
_OPTION_NAMES = {"`fmt`": "--format", "`angle_deg`": "--angle", "`axis`": "--axis", "`n`": "-n/--points",
                 "`noise`": "--noise", "`scale`": "--scale", "`translation`": "--translation",
                 "`outliers`": "--outliers", "`shape`": "--shape", "`rotation`": "--rotation"}


def _check_outdir(outdir) -> Path:
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise UsageError(f"OUTDIR {outdir}: exists and is not a folder")
    if not out.parent.is_dir():
        raise UsageError(f"OUTDIR {outdir}: the parent folder {str(out.parent)!r} does not exist")
    return out


def _in_option_names(exc: InputError) -> InputError:
    text = str(exc)
    for name, option in _OPTION_NAMES.items():
        text = text.replace(name, option)
    return UsageError(text) if text != str(exc) else exc


def synth_command(outdir, *, shape, n, rotation, angle_deg, axis, translation, scale, noise, outliers,
                  shuffle, seed, fmt, force=False) -> str:
    """Generate one pair, write it with its truth.json, and return the lines to print."""
    import rotorreg_synth

    if shape not in rotorreg_synth.SHAPES:
        raise UsageError(f"--shape: expected one of {', '.join(rotorreg_synth.SHAPES)}, got {shape!r}")
    if rotation not in rotorreg_synth.ROTATION_PRESETS:
        raise UsageError(f"--rotation: expected one of {', '.join(rotorreg_synth.ROTATION_PRESETS)}, got {rotation!r}")
    if (angle_deg is None) != (axis is None):
        raise UsageError("--angle and --axis go together: give both or neither")
    out = _check_outdir(outdir)
    fmt = fmt.lstrip(".")
    if fmt not in rotorreg_synth.FORMATS:
        raise UsageError(f"--format: expected one of {', '.join(rotorreg_synth.FORMATS)}, got {fmt!r}")
    try:
        pair = rotorreg_synth.make_pair(shape, n=n, rotation=rotation, angle_deg=angle_deg, axis=axis,
                                        translation=translation, scale=scale, noise=noise, outliers=outliers,
                                        shuffle=shuffle, seed=seed)
        paths = rotorreg_synth.write_pair(pair, out, fmt=fmt, overwrite=force)
    except FileError as exc:
        if "exists;" in str(exc):
            raise UsageError(f"{exc}; use --force to replace them") from None
        raise
    except InputError as exc:
        raise _in_option_names(exc) from None
    lines = [f"wrote a {shape} pair of {len(pair.source)} points to {out}/"]
    lines += [f"  {k:<16}{v}" for k, v in paths.items() if v is not None]
    return "\n".join(lines)


def demo_command(outdir) -> str:
    """Synthesise a torus pair (random rotation, a little noise), align it, report against the truth."""
    import rotorreg_synth
    from rotorreg.pipeline import align_files

    from .summary import format_summary

    out = _check_outdir(outdir)
    out.mkdir(exist_ok=True)
    pair = rotorreg_synth.make_pair("torus", n=5000, rotation="random", noise=1e-3, seed=7)
    paths = rotorreg_synth.write_pair(pair, out, fmt="ply")
    report = align_files(
        paths["source"],
        paths["target"],
        output=str(out / "transform.json"),
        matrix_out=str(out / "matrix.txt"),
        aligned=str(out / "aligned.ply"),
        rerun=str(out / "alignment.rrd"),
        rerun_up="z",  # rotorreg_synth's shapes are Z up
    )
    truth = pair.transform
    est = report.result
    rel = est.rotation @ truth.rotation.T
    rot_err = float(np.linalg.norm(rel - np.eye(3)) / math.sqrt(2.0))
    t_err = float(np.linalg.norm(est.translation - truth.translation))
    t_axis, t_angle = truth.axis_angle
    lines = [
        "rotorreg demo: a synthetic torus scan (5000 points, Gaussian noise 0.1% of its radius),",
        "rotated and moved by a random rigid transform, aligned with the rotor estimator.",
        "",
        format_summary(report),
        "",
        "  truth        rotation %.9g deg about [%s], translation [%s]" % (
            math.degrees(float(t_angle)), ", ".join("%.9g" % v for v in t_axis),
            ", ".join("%.12g" % v for v in truth.translation)),
        f"  error        rotation {rot_err:.3g} rad, translation {t_err:.3g} (scan radius ~1)",
        "",
        f"  inputs       {paths['source']}, {paths['target']}, truth {paths['truth']}",
        f"  open the recording with:  rerun {out / 'alignment.rrd'}",
    ]
    return "\n".join(lines)
