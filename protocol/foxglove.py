"""Foxglove well-known JSON messages (``foxglove.Grid``, ``foxglove.SceneUpdate``).

Pure functions returning plain dicts ready for ``json.dumps``; the wire log
(``protocol.wirelog``) writes them on JSON channels whose ``jsonschema`` schema
carries the well-known name, which is how Foxglove recognises them.

The schemas are Foxglove's official JSON schemas, embedded unchanged
(``protocol/foxglove_schemas/``, from the npm package ``@foxglove/schemas``), and
every builder emits every field they require (empty arrays for the primitive
kinds an entity does not use).

Geometry: a grid cell ``(x, y)`` (0-indexed, ``(0, 0)`` the lower-left cell)
covers ``[ox + x*res, ox + (x+1)*res) x [oy + y*res, oy + (y+1)*res)`` in the
``map`` frame, where ``(ox, oy)`` is the map origin and ``res`` its
resolution (ROS map_server convention). Positions are drawn at cell centres.

Grid occupancy is one UINT8 field ``occupancy``: 0..100 as in the map, and
:data:`UNKNOWN` (255, i.e. ROS's int8 -1 read as unsigned) for unknown cells,
so a single colour-mapped field shows free, occupied and unknown.
"""
from __future__ import annotations

import base64
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

UNKNOWN = 255
"""Grid byte for an unknown cell."""

UINT8 = 1
"""foxglove.NumericType UINT8."""

LINE_STRIP = 0
"""foxglove.LineType LINE_STRIP."""

GRID_SCHEMA_NAME = "foxglove.Grid"
SCENE_UPDATE_SCHEMA_NAME = "foxglove.SceneUpdate"

RGBA = tuple[float, float, float, float]


# --------------------------------------------------------------------------- schemas
_SCHEMA_DIR = Path(__file__).with_name("foxglove_schemas")


def official_schema_bytes(name: str) -> bytes:
    """The official Foxglove JSON schema ``name`` (e.g. ``foxglove.Grid``), byte for byte as published.

    Copied unchanged from the npm package ``@foxglove/schemas`` (see foxglove_schemas/README.md).
    """
    return (_SCHEMA_DIR / f"{name}.json").read_bytes()


GRID_SCHEMA_BYTES = official_schema_bytes(GRID_SCHEMA_NAME)
SCENE_UPDATE_SCHEMA_BYTES = official_schema_bytes(SCENE_UPDATE_SCHEMA_NAME)
GRID_SCHEMA: dict = json.loads(GRID_SCHEMA_BYTES)
SCENE_UPDATE_SCHEMA: dict = json.loads(SCENE_UPDATE_SCHEMA_BYTES)


# --------------------------------------------------------------------------- builders
def timestamp(time_ns: int) -> dict:
    """``{sec, nsec}`` of a non-negative time in nanoseconds."""
    if time_ns < 0:
        raise ValueError(f"timestamp must be >= 0 ns, got {time_ns}")
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> dict:
    return {
        "position": {"x": float(x), "y": float(y), "z": float(z)},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }


def _color(rgba: RGBA) -> dict:
    r, g, b, a = rgba
    return {"r": float(r), "g": float(g), "b": float(b), "a": float(a)}


def occupancy_bytes(occupancy: np.ndarray) -> bytes:
    """Grid bytes of an ``[y, x]`` occupancy array, bottom row first.

    Values 0..100 are kept; anything else (NaN, negative, > 100) is unknown
    (:data:`UNKNOWN`).
    """
    occ = np.asarray(occupancy)
    if occ.ndim != 2:
        raise ValueError(f"occupancy must be a 2-D [y, x] array, got shape {occ.shape}")
    as_float = occ.astype(np.float64)
    known = np.isfinite(as_float) & (as_float >= 0) & (as_float <= 100)
    out = np.full(occ.shape, UNKNOWN, dtype=np.uint8)
    out[known] = np.rint(as_float[known]).astype(np.uint8)
    return out.tobytes(order="C")


def grid(
    occupancy: np.ndarray,
    *,
    timestamp_ns: int,
    resolution: float = 1.0,
    origin: tuple[float, float] = (0.0, 0.0),
    frame_id: str = "map",
) -> dict:
    """A ``foxglove.Grid`` of an agent's occupancy map (``[y, x]``, row 0 at the bottom).

    Foxglove's grid data is row-major from the pose origin, which is exactly the
    map_server layout, so rows are written as they are.
    """
    occ = np.asarray(occupancy)
    data = occupancy_bytes(occ)
    height, width = occ.shape
    return {
        "timestamp": timestamp(timestamp_ns),
        "frame_id": frame_id,
        "pose": _pose(origin[0], origin[1]),
        "column_count": int(width),
        "cell_size": {"x": float(resolution), "y": float(resolution)},
        "row_stride": int(width),
        "cell_stride": 1,
        "fields": [{"name": "occupancy", "offset": 0, "type": UINT8}],
        "data": base64.b64encode(data).decode("ascii"),
    }


def cell_centre(
    cell: tuple[int, int], resolution: float = 1.0, origin: tuple[float, float] = (0.0, 0.0)
) -> tuple[float, float]:
    """World ``(x, y)`` of a cell's centre."""
    return (origin[0] + (cell[0] + 0.5) * resolution, origin[1] + (cell[1] + 0.5) * resolution)


def position_entity(
    entity_id: str,
    cell: tuple[int, int],
    *,
    timestamp_ns: int,
    shape: str = "cube",
    color: RGBA = (0.1, 0.4, 1.0, 1.0),
    resolution: float = 1.0,
    origin: tuple[float, float] = (0.0, 0.0),
    z: float = 0.0,
    frame_id: str = "map",
) -> dict:
    """A ``foxglove.SceneEntity`` drawing an agent at ``cell`` as a cube or a sphere."""
    if shape not in ("cube", "sphere"):
        raise ValueError(f"shape must be 'cube' or 'sphere', got {shape!r}")
    cx, cy = cell_centre(cell, resolution, origin)
    size = 0.8 * resolution
    primitive = {
        "pose": _pose(cx, cy, z + size / 2),
        "size": {"x": size, "y": size, "z": size},
        "color": _color(color),
    }
    entity = _entity(entity_id, timestamp_ns, frame_id)
    entity["cubes" if shape == "cube" else "spheres"] = [primitive]
    return entity


def path_entity(
    entity_id: str,
    cells: Sequence[tuple[int, int]],
    *,
    timestamp_ns: int,
    color: RGBA = (1.0, 0.5, 0.0, 1.0),
    thickness: float = 0.1,
    resolution: float = 1.0,
    origin: tuple[float, float] = (0.0, 0.0),
    z: float = 0.05,
    frame_id: str = "map",
) -> dict:
    """A ``foxglove.SceneEntity`` drawing a path through cell centres as a line strip."""
    points = []
    for cell in cells:
        cx, cy = cell_centre(cell, resolution, origin)
        points.append({"x": cx, "y": cy, "z": float(z)})
    entity = _entity(entity_id, timestamp_ns, frame_id)
    entity["lines"] = [
        {
            "type": LINE_STRIP,
            "pose": _pose(),
            "thickness": float(thickness) * resolution,
            "scale_invariant": False,
            "points": points,
            "color": _color(color),
            "colors": [],   # empty: every point has ``color``
            "indices": [],  # empty: the points in order
        }
    ]
    return entity


PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")
"""Every primitive array of a ``foxglove.SceneEntity`` (all required, empty when unused)."""


def _entity(entity_id: str, timestamp_ns: int, frame_id: str) -> dict:
    entity = {
        "timestamp": timestamp(timestamp_ns),
        "frame_id": frame_id,
        "id": str(entity_id),
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
    }
    entity.update({kind: [] for kind in PRIMITIVES})
    return entity


def scene_update(entities: Sequence[dict], *, deletions: Sequence[dict] = ()) -> dict:
    """A ``foxglove.SceneUpdate``; entities replace earlier ones with the same id."""
    return {"deletions": list(deletions), "entities": list(entities)}


def scene_of(
    *,
    timestamp_ns: int,
    positions: Mapping[str, tuple[int, int]] | None = None,
    paths: Mapping[str, Sequence[tuple[int, int]]] | None = None,
    colors: Mapping[str, RGBA] | None = None,
    shape: str = "cube",
    resolution: float = 1.0,
    origin: tuple[float, float] = (0.0, 0.0),
    frame_id: str = "map",
) -> dict:
    """A scene update with one entity per named position and per named path.

    Entity ids are ``pos/<name>`` and ``path/<name>`` so a later update replaces
    them; ``colors[name]`` colours both.
    """
    positions, paths, colors = positions or {}, paths or {}, colors or {}
    entities = []
    for name, cell in positions.items():
        kw = {"color": colors[name]} if name in colors else {}
        entities.append(
            position_entity(
                f"pos/{name}", cell, timestamp_ns=timestamp_ns, shape=shape,
                resolution=resolution, origin=origin, frame_id=frame_id, **kw,
            )
        )
    for name, cells in paths.items():
        kw = {"color": colors[name]} if name in colors else {}
        entities.append(
            path_entity(
                f"path/{name}", cells, timestamp_ns=timestamp_ns,
                resolution=resolution, origin=origin, frame_id=frame_id, **kw,
            )
        )
    return scene_update(entities)
