"""Refinement without correspondences: ICP on all points of both scans, from a rotor alignment of a few pairs.

The CloudCompare "point pairs" workflow: a few hand-picked landmark pairs give a coarse alignment; ICP
(Besl & McKay 1992; Chen & Medioni 1992 for point-to-plane) on the full scans refines it. The ICP is
Open3D's (``registration_icp``, run one iteration at a time so that the iterations can be counted and
stopped on Open3D's own criteria, made relative). The final transform is rotorreg's exact least-squares
fit to ICP's final correspondence set — for point-to-point ICP the fixpoint of its own step, for
point-to-plane the same pairs fitted point to point (on the scans in tests/test_refine.py the two agree
to ~1e-4 rad) — so the optimality certificate and the uncertainty describe that set.

Partial overlap: points outside the other scan's overlap pull towards its border when the correspondence
distance is wide, so without ``max_distance`` the ICP runs coarse to fine: from
:func:`default_max_distance`, each stage converged, the distance shrinks by 0.7 until it is at most 1.5 times
the inlier rmse (about the sampling spacing plus noise). A given ``max_distance`` is used alone.

Open3D is imported only here (the ``icp`` extra: ``pip install 'rotorreg[icp]'``).
"""

from __future__ import annotations

from .errors import InputError, UsageError

__all__ = ["REFINE_MODES", "default_max_distance", "refine_icp"]

#: ``--refine`` choices: point-to-point and point-to-plane ICP.
REFINE_MODES = ("icp", "icp-plane")
_MAX_ITERATIONS = 100       # per stage
_RELATIVE = 1e-7            # Open3D's stopping rule, relative: fitness and inlier rmse both settle
_SHRINK = 0.7               # next stage's correspondence distance
_STOP_RATIO = 1.5           # last stage: distance at most this times the inlier rmse
_MAX_STAGES = 12


def _open3d():
    try:
        import open3d as o3d
    except ImportError:
        raise UsageError("--refine needs Open3D, which is not installed: pip install 'rotorreg[icp]'") from None
    return o3d


def default_max_distance(target_points, initial_rmse: float) -> float:
    """The ICP correspondence distance when none is given: ``max(3 × the initial pairs' rmse, 1% of the target's
    bounding-box diagonal)`` — wide enough for the coarse alignment's error, narrow enough to reject the
    parts of the scans that do not overlap."""
    import numpy as np

    diag = float(np.linalg.norm(np.nanmax(target_points, axis=0) - np.nanmin(target_points, axis=0)))
    return max(3.0 * float(initial_rmse), 0.01 * diag)


def refine_icp(source_points, target_points, initial, *, mode="icp", max_distance=None, initial_rmse=0.0,
               target_faces=None, register_options=None):
    """Refine ``initial`` (a :class:`~rotorreg.Transform`, source → target) by ICP on all finite points.

    Parameters
    ----------
    source_points, target_points : (n, 3), (m, 3) ndarray
        Every point of both scans (non-finite points are left out of the ICP and counted).
    mode : {"icp", "icp-plane"}
    max_distance : float, optional
        Correspondence distance (data units); default :func:`default_max_distance`.
    target_faces : (k, 3) ndarray, optional
        The target mesh's triangles: point-to-plane normals come from them; else they are estimated
        from the 30 nearest neighbours.
    register_options : dict, optional
        Keywords of :func:`rotorreg.register` for the final fit (``scale`` is not supported by ICP).

    Returns
    -------
    (Registration, dict, ndarray)
        The final registration (on the final correspondence set) and what ICP did: ``mode``,
        ``max_distance``, ``iterations``, ``fitness``, ``inlier_rmse``, ``correspondences``, ``converged``,
        ``ignored_nonfinite``, ``normals``, ``stages`` (the distances used) and ``icp_matrix`` (Open3D's
        final 4×4); and Open3D's final ``(4, 4)`` matrix.
    """
    import numpy as np

    from .registration import register

    if mode not in REFINE_MODES:
        raise InputError(f"expected `refine` to be one of {', '.join(REFINE_MODES)}, got {mode!r}")
    o3d = _open3d()
    reg = o3d.pipelines.registration
    okp = np.isfinite(source_points).all(axis=1)
    okq = np.isfinite(target_points).all(axis=1)
    ip, iq = np.flatnonzero(okp), np.flatnonzero(okq)
    P, Q = source_points[ip], target_points[iq]
    given = max_distance is not None
    if max_distance is None:
        max_distance = default_max_distance(Q, initial_rmse)
    if not (max_distance > 0 and np.isfinite(max_distance)):
        raise InputError(f"expected --refine-max-distance to be a positive number, got {max_distance!r}")
    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Q))
    normals = None
    if mode == "icp-plane":
        if target_faces is not None and okq.all():
            mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(target_points),
                                             o3d.utility.Vector3iVector(np.asarray(target_faces, dtype=np.int32)))
            mesh.compute_vertex_normals()
            b.normals = mesh.vertex_normals
            normals = "from the target mesh's faces"
        else:
            b.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
            normals = "estimated (30 nearest neighbours)"
        estimation = reg.TransformationEstimationPointToPlane()
    else:
        estimation = reg.TransformationEstimationPointToPoint(False)
    one = reg.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0, max_iteration=1)
    T = np.asarray(initial.matrix, dtype=np.float64)
    iterations, converged, stages = 0, True, []
    d = float(max_distance)
    while True:                                  # coarse to fine: see the module docstring
        prev, stage_converged = None, False
        for _ in range(_MAX_ITERATIONS):
            r = reg.registration_icp(a, b, d, T, estimation, one)
            iterations += 1
            T = np.asarray(r.transformation)
            if prev is not None and abs(r.fitness - prev[0]) <= _RELATIVE * max(prev[0], 1e-300) \
                    and abs(r.inlier_rmse - prev[1]) <= _RELATIVE * max(prev[1], 1e-300):
                stage_converged = True
                break
            prev = (r.fitness, r.inlier_rmse)
        converged &= stage_converged
        stages.append(d)
        if given or len(stages) >= _MAX_STAGES or d <= _STOP_RATIO * r.inlier_rmse or len(r.correspondence_set) < 3:
            break
        d *= _SHRINK
    cs = np.asarray(r.correspondence_set)
    if len(cs) < 3:
        raise InputError(f"ICP kept {len(cs)} correspondences within --refine-max-distance {max_distance:g}: "
                         "too few to fit a rotation (a larger distance or a better initial alignment is needed)")
    opts = dict(register_options or {})
    res = register(source_points[ip[cs[:, 0]]], target_points[iq[cs[:, 1]]], **opts)
    info = {
        "mode": mode,
        "max_distance": float(max_distance),
        "max_distance_given": given,
        "iterations": int(iterations),
        "stages": stages,
        "converged": converged,
        "fitness": float(r.fitness),
        "inlier_rmse": float(r.inlier_rmse),
        "correspondences": int(len(cs)),
        "ignored_nonfinite": int((~okp).sum() + (~okq).sum()),
        "normals": normals,
        "icp_matrix": T.tolist(),
    }
    return res, info, T
