"""rotorreg_synth: synthetic scan pairs with known ground truth for rotorreg's tests, benchmarks and demo.

>>> from rotorreg_synth import make_pair, write_pair
>>> pair = make_pair("torus", n=500, rotation="singular", noise=0.01, shuffle=True, seed=3)
>>> pair.source.shape == pair.target.shape
True

``make_pair`` builds a source shape (:data:`SHAPES`), a ground-truth ``T_target_source``
(:data:`ROTATION_PRESETS`, translation, scale) and the target ``scale·R·source + t`` with optional
Gaussian noise, outliers and a row shuffle. ``write_pair`` writes both scans (``rotorreg.io``), the
correspondences and a ``truth.json`` in the schema of ``rotorreg align --output``.
"""

from __future__ import annotations

from .pairs import FORMATS, MESH_FORMATS, Pair, make_pair, truth_dict, write_pair
from .rotations import ROTATION_PRESETS, singular_angle_deg, singular_residual
from .shapes import MESH_SHAPES, POINT_SHAPES, SHAPES

__all__ = [
    "SHAPES",
    "MESH_SHAPES",
    "POINT_SHAPES",
    "ROTATION_PRESETS",
    "FORMATS",
    "MESH_FORMATS",
    "Pair",
    "make_pair",
    "write_pair",
    "truth_dict",
    "singular_residual",
    "singular_angle_deg",
]
