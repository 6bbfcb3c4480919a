"""Formats read with trimesh: OFF, STL, GLB and glTF (scenes flattened to world coordinates).

OFF is written by a small writer of its own; STL and GLB by trimesh's exporters.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import FileError
from ._common import _preview, _require


def _flatten_scene(scene):
    """Concatenate a trimesh Scene's meshes and point clouds in world coordinates.

    Order: the scene's geometries in ``scene.geometry`` order (the file's), each once per node
    that places it, nodes in scene-graph order.
    """
    import trimesh

    rank = {name: i for i, name in enumerate(scene.geometry)}
    nodes = list(scene.graph.nodes_geometry)
    instances = []
    for j, node in enumerate(nodes):
        matrix, gname = scene.graph[node]
        if gname in rank:
            instances.append((rank[gname], j, np.asarray(matrix, dtype=np.float64), gname))
    instances.sort(key=lambda item: item[:2])
    points, faces, offset, any_mesh = [], [], 0, False
    for _, _, matrix, gname in instances:
        geom = scene.geometry[gname]
        if not isinstance(geom, (trimesh.Trimesh, trimesh.PointCloud)):
            continue  # paths, cameras: no points to align
        v = np.asarray(geom.vertices, dtype=np.float64)
        if not np.array_equal(matrix, np.eye(4)):
            with np.errstate(invalid="ignore", over="ignore"):  # NaN/Inf points stay so
                v = v @ matrix[:3, :3].T + matrix[:3, 3]
        points.append(v)
        if isinstance(geom, trimesh.Trimesh):
            any_mesh = True
            faces.append(np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3) + offset)
        offset += len(v)
    if not points:
        return np.empty((0, 3)), None
    return np.concatenate(points), (np.concatenate(faces) if any_mesh else None)


def _sniff_stl(p: Path):
    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(84)
    if len(head) == 84 and 84 + 50 * struct.unpack("<I", head[80:84])[0] == size:
        return
    if head.lstrip().lower().startswith(b"solid"):
        return
    raise FileError(
        p,
        "not an STL file: expected an ASCII 'solid' header or a binary STL of 84 + 50*count "
        f"bytes, found {size} bytes starting {_preview(head[:16])}",
    )


def _sniff_off(p: Path):
    with open(p, "rb") as fh:
        head = fh.read(4096)
    for line in head.decode("latin-1").splitlines():
        s = line.split("#", 1)[0].strip()
        if s:
            if s.split()[0].upper().endswith("OFF"):
                return
            break
    raise FileError(p, f"not an OFF file: expected an 'OFF' first line, found {_preview(head[:24])}")


def _sniff_gltf(p: Path, binary: bool):
    with open(p, "rb") as fh:
        head = fh.read(64)
    if binary and not head.startswith(b"glTF"):
        raise FileError(p, f"not a GLB file: expected the magic 'glTF', found {_preview(head[:12])}")
    if not binary and not head.lstrip().startswith(b"{"):
        raise FileError(
            p, f"not a glTF file: expected JSON text starting with '{{', found {_preview(head[:12])}"
        )
    if not binary:
        _check_gltf_uris(p)


def _check_gltf_uris(p: Path) -> None:
    """Every external file a ``.gltf`` names (buffers, images) must be a regular file beside it: a FIFO or a
    device there would block or never end the read (data: URIs are embedded and fine)."""
    import json
    import os
    from urllib.parse import unquote

    from ..files import read_bytes

    try:
        doc = json.loads(read_bytes(p, limit=256 << 20, what="glTF file"))
    except ValueError as exc:
        raise FileError(p, f"not a glTF file: invalid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise FileError(p, "not a glTF file: the JSON is not an object")
    for kind in ("buffers", "images"):
        for i, item in enumerate(doc.get(kind) or []):
            uri = item.get("uri") if isinstance(item, dict) else None
            if not isinstance(uri, str) or uri.startswith("data:"):
                continue
            ref = p.parent / unquote(uri)
            if not ref.exists():
                if kind == "images":
                    continue    # a texture is not needed for the points
                raise FileError(p, f"{kind}[{i}] names {uri!r}, which does not exist beside the file")
            if not ref.is_file() or not os.access(ref, os.R_OK):
                raise FileError(p, f"{kind}[{i}] names {uri!r}, which is not a readable regular file")


def _trimesh_loader(file_type: str):
    def loader(p: Path):
        trimesh = _require("trimesh", "trimesh", f"reading .{file_type} files")
        if file_type == "stl":
            _sniff_stl(p)
        elif file_type == "off":
            _sniff_off(p)
        else:
            _sniff_gltf(p, binary=file_type == "glb")
        scene = trimesh.load_scene(str(p), file_type=file_type, process=False)
        return _flatten_scene(scene)

    loader.__name__ = f"_load_{file_type}"
    return loader


def _save_off(tmp: Path, points, faces, binary):
    m = 0 if faces is None else len(faces)
    with open(tmp, "w", encoding="ascii", newline="\n") as fh:
        fh.write(f"OFF\n{len(points)} {m} 0\n")
        np.savetxt(fh, points, fmt="%.17g")
        if faces is not None:
            np.savetxt(fh, faces, fmt="3 %d %d %d")


def _trimesh_saver(file_type: str):
    def saver(tmp: Path, points, faces, binary):
        trimesh = _require("trimesh", "trimesh", f"writing .{file_type} files")
        if faces is not None:
            geom = trimesh.Trimesh(vertices=points, faces=faces, process=False, validate=False)
        elif file_type == "stl":
            raise FileError(tmp, "STL stores triangles only: cannot save points without faces")
        else:
            geom = trimesh.PointCloud(points)
        with np.errstate(invalid="ignore", divide="ignore"):  # NaN points: NaN face normals
            data = geom.export(file_type=file_type)
        with open(tmp, "wb") as fh:
            fh.write(data if isinstance(data, bytes) else data.encode("utf-8"))

    return saver


LOADERS = {
    ".off": _trimesh_loader("off"),
    ".stl": _trimesh_loader("stl"),
    ".glb": _trimesh_loader("glb"),
    ".gltf": _trimesh_loader("gltf"),
}
SAVERS = {
    ".off": _save_off,
    ".stl": _trimesh_saver("stl"),
    ".glb": _trimesh_saver("glb"),
}
