"""ROS map_server maps: a YAML file plus an image (PGM P2/P5, PPM P3/P6, PNG).

Loading follows nav2_map_server ``loadMapYaml`` / ``loadMapFromFile``:

* ``shade`` is the mean of the R, G, B channels scaled to [0, 1] (in trinary
  mode an alpha channel, if present, is averaged in as a fourth channel);
* ``occ = 1 - shade`` (``occ = shade`` when ``negate``);
* trinary: ``occupied_thresh < occ`` -> 100, ``occ < free_thresh`` -> 0,
  otherwise unknown (-1);
* scale: a pixel that is not fully opaque -> unknown, then the same two
  thresholds, in between ``rint(100 * (occ - free) / (occupied - free))``;
* raw: ``round(255 * shade)`` as-is (``negate`` ignored), 255 is unknown.

The image's top row is the map's top row, so the array is flipped: ``occ[0]``
is the image's bottom row and cell ``(x, y) = (0, 0)`` is the lower-left pixel.
"""
from __future__ import annotations

import io
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from protocol.errors import MapFileError

UNKNOWN = -1
FREE = 0
OCCUPIED = 100
# map_saver's trinary colours and its raw "unknown" pixel.
TRINARY_FREE_PIXEL = 254
TRINARY_OCCUPIED_PIXEL = 0
TRINARY_UNKNOWN_PIXEL = 205
RAW_UNKNOWN_PIXEL = 255
# ROS 1 map_saver's thresholds: with free 0.196 the unknown grey 205
# (occ = 50/255 = 0.19608) reads back as unknown, not free.
DEFAULT_OCCUPIED_THRESH = 0.65
DEFAULT_FREE_THRESH = 0.196

MODES = ("trinary", "scale", "raw")


@dataclass
class GridMap:
    """An occupancy grid: ``occ[y, x]`` int16 in 0..100 or -1, row 0 at the bottom."""

    occ: np.ndarray
    resolution: float = 1.0
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = "map"

    @property
    def width(self) -> int:
        return int(self.occ.shape[1])

    @property
    def height(self) -> int:
        return int(self.occ.shape[0])


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _err(path: Path | str, field: str | None, problem: str) -> MapFileError:
    where = f"{path}" if field is None else f"{path}: field '{field}'"
    return MapFileError(_one_line(f"{where}: {problem}"))


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(doc: dict, key: str, path: Path) -> float:
    if key not in doc:
        raise _err(path, key, "missing")
    v = doc[key]
    if not _is_number(v) or not math.isfinite(float(v)):
        raise _err(path, key, f"must be a finite number, got {v!r}")
    return float(v)


# --- images -----------------------------------------------------------------

_PNM_SKIP = re.compile(rb"(?:\s|#[^\n]*(?:\n|$))*")
_PNM_INT = re.compile(rb"\d+")
_PNM_MAGIC = {b"P2": (1, False), b"P3": (3, False), b"P5": (1, True), b"P6": (3, True)}


MAX_IMAGE_PIXELS = 100_000_000
"""Pixels a map image may have (10000 x 10000): a decompression bomb is refused before it is decoded."""


class _ImageError(Exception):
    """A problem with the image bytes; wrapped with the YAML and field names."""


def _read_pnm(data: bytes) -> tuple[np.ndarray, int]:
    """Parse a PGM/PPM (plain or binary); returns (H, W, C) array and maxval."""
    magic = data[:2]
    if magic not in _PNM_MAGIC:
        raise _ImageError(f"not a PGM/PPM image (magic {magic!r}, expected P2, P3, P5 or P6)")
    channels, binary = _PNM_MAGIC[magic]
    if data[2:3] not in (b" ", b"\t", b"\n", b"\r", b"#"):
        raise _ImageError(f"bad PGM header: no whitespace after {magic.decode()}")
    pos = 2
    header: list[int] = []
    while len(header) < 3:
        pos = _PNM_SKIP.match(data, pos).end()
        m = _PNM_INT.match(data, pos)
        if m is None:
            names = ("width", "height", "maxval")
            raise _ImageError(f"bad PGM header: cannot read {names[len(header)]}")
        header.append(int(m.group()))
        pos = m.end()
    width, height, maxval = header
    if width <= 0 or height <= 0:
        raise _ImageError(f"bad PGM header: size {width}x{height}")
    if width * height > MAX_IMAGE_PIXELS:
        raise _ImageError(f"{width}x{height} pixels is more than the {MAX_IMAGE_PIXELS} allowed")
    if not 0 < maxval < 65536:
        raise _ImageError(f"bad PGM header: maxval {maxval} not in 1..65535")
    count = width * height * channels
    if binary:
        # Exactly one whitespace byte separates the header from the raster.
        if pos >= len(data) or data[pos : pos + 1] not in (b" ", b"\t", b"\n", b"\r"):
            raise _ImageError("bad PGM header: no whitespace before the raster")
        pos += 1
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype("u1")
        need = count * dtype.itemsize
        if len(data) - pos < need:
            raise _ImageError(f"truncated image: {len(data) - pos} of {need} raster bytes")
        values = np.frombuffer(data, dtype=dtype, count=count, offset=pos).astype(np.int64)
    else:
        parts = data[pos:].split()
        if len(parts) < count:
            raise _ImageError(f"truncated image: {len(parts)} of {count} values")
        try:
            values = np.array([int(p) for p in parts[:count]], dtype=np.int64)
        except ValueError:
            raise _ImageError("corrupt plain PGM raster (non-integer value)") from None
    if values.size and values.max() > maxval:
        raise _ImageError(f"corrupt image: pixel value {values.max()} above maxval {maxval}")
    return values.reshape(height, width, channels), maxval


def _read_image(path: Path, yaml_path: Path) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Returns (colour (H, W, C) ints, alpha (H, W) ints or None, maxval)."""
    from protocol.safeio import MAX_IMAGE_BYTES, InputFileError, read_regular_file

    try:  # a regular file of at most MAX_IMAGE_BYTES: never /dev/zero, a FIFO or a directory
        data = read_regular_file(path, MAX_IMAGE_BYTES)
    except InputFileError as exc:
        raise _err(yaml_path, "image", f"image file {path} {exc}") from None
    try:
        return _decode_image(data)
    except _ImageError as exc:
        raise _err(yaml_path, "image", f"{path}: {exc}") from None


def _decode_image(data: bytes) -> tuple[np.ndarray, np.ndarray | None, int]:
    if data[:1] == b"P":
        pix, maxval = _read_pnm(data)
        return pix, None, maxval
    try:
        from PIL import Image, UnidentifiedImageError
    except ImportError:  # pragma: no cover - Pillow ships with matplotlib
        raise _ImageError("only PGM/PPM can be read without Pillow") from None
    import warnings

    try:
        with warnings.catch_warnings():  # our own cap below decides, with a one-line error
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
        with img:
            if img.width * img.height > MAX_IMAGE_PIXELS:
                raise _ImageError(f"{img.width}x{img.height} pixels is more than the {MAX_IMAGE_PIXELS} allowed")
            img.load()
            mode = img.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                # Pillow opens 16-bit grey PNGs as I;16 or I; PNG holds at most 16 bits.
                arr = np.asarray(img, dtype=np.int64)
                if arr.size and (arr.min() < 0 or arr.max() > 65535):
                    raise _ImageError("pixel values outside 0..65535")
                return arr[:, :, None], None, 65535
            if mode == "P":
                img = img.convert("RGBA" if "transparency" in img.info else "RGB")
            elif mode not in ("L", "LA", "RGB", "RGBA"):
                img = img.convert("RGBA" if "A" in mode else "RGB")
            arr = np.asarray(img, dtype=np.int64)
    except UnidentifiedImageError:
        raise _ImageError("unreadable or corrupt image (not a PGM, PPM, PNG or other format Pillow reads)") from None
    except Image.DecompressionBombError as exc:
        raise _ImageError(f"too many pixels ({exc})") from None
    except (OSError, ValueError, SyntaxError) as exc:
        raise _ImageError(f"unreadable or corrupt image ({exc})") from None
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if img.mode in ("LA", "RGBA"):
        return arr[:, :, :-1], arr[:, :, -1], 255
    return arr, None, 255


# --- load -------------------------------------------------------------------


def pixels_to_occupancy(
    colour: np.ndarray,
    alpha: np.ndarray | None,
    maxval: int,
    mode: str,
    negate: bool,
    occupied_thresh: float,
    free_thresh: float,
) -> np.ndarray:
    """nav2 ``loadMapFromFile`` per-pixel rule; rows stay in image order."""
    colour = colour.astype(np.float64)
    if colour.ndim == 2:
        colour = colour[:, :, None]
    if colour.shape[2] == 1:  # a grey pixel has R = G = B
        colour = np.repeat(colour, 3, axis=2)
    if mode == "trinary" and alpha is not None:
        channels = np.concatenate([colour, alpha.astype(np.float64)[:, :, None]], axis=2)
    else:
        channels = colour
    shade = channels.mean(axis=2) / maxval
    occ = shade if negate else 1.0 - shade
    out = np.empty(shade.shape, dtype=np.int16)
    if mode == "raw":
        value = np.round(shade * 255.0)
        ok = (value >= FREE) & (value <= OCCUPIED)
        out[...] = UNKNOWN
        out[ok] = value[ok].astype(np.int16)
        return out
    occupied = occupied_thresh < occ
    free = occ < free_thresh
    if mode == "trinary":
        out[...] = UNKNOWN
    elif mode == "scale":
        out[...] = np.rint((occ - free_thresh) / (occupied_thresh - free_thresh) * 100.0).astype(
            np.int16
        )
    else:
        raise ValueError(f"unknown map mode {mode!r}")
    out[occupied] = OCCUPIED
    out[free] = FREE
    if mode == "scale" and alpha is not None:
        out[alpha != maxval] = UNKNOWN
    return out


def load_map(yaml_path: str | os.PathLike) -> GridMap:
    """Read a ROS map_server YAML and its image into a :class:`GridMap`."""
    path = Path(yaml_path)
    from protocol.safeio import InputFileError, read_text_file, safe_load_yaml

    try:  # a regular file of at most 1 MiB of UTF-8
        text = read_text_file(path)
    except InputFileError as exc:
        if str(exc) == "does not exist":
            raise _err(path, None, "map YAML file does not exist") from None
        raise _err(path, None, f"cannot read map YAML: it {exc}") from None
    try:
        doc = safe_load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise _err(path, None, f"invalid YAML{at}: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(doc, dict):
        raise _err(path, None, f"map YAML must be a mapping, got {type(doc).__name__}")

    image = doc.get("image")
    if "image" not in doc:
        raise _err(path, "image", "missing")
    if not isinstance(image, str) or not image.strip():
        raise _err(path, "image", f"must be a non-empty file name, got {image!r}")
    image_path = Path(image) if os.path.isabs(image) else path.parent / image

    resolution = _number(doc, "resolution", path)
    if resolution <= 0:
        raise _err(path, "resolution", f"must be > 0, got {doc['resolution']!r}")

    if "origin" not in doc:
        raise _err(path, "origin", "missing")
    origin = doc["origin"]
    if (
        not isinstance(origin, (list, tuple))
        or len(origin) != 3
        or not all(_is_number(v) and math.isfinite(float(v)) for v in origin)
    ):
        raise _err(path, "origin", f"must be a list of 3 numbers [x, y, yaw], got {origin!r}")

    if "negate" not in doc:
        raise _err(path, "negate", "missing")
    negate = doc["negate"]
    if isinstance(negate, bool):
        pass
    elif isinstance(negate, int) and negate in (0, 1):
        negate = bool(negate)
    else:
        raise _err(path, "negate", f"must be 0, 1, true or false, got {negate!r}")

    occupied_thresh = _number(doc, "occupied_thresh", path)
    free_thresh = _number(doc, "free_thresh", path)
    for key, v in (("occupied_thresh", occupied_thresh), ("free_thresh", free_thresh)):
        if not 0.0 <= v <= 1.0:
            raise _err(path, key, f"must be in [0, 1], got {doc[key]!r}")
    if free_thresh >= occupied_thresh:
        raise _err(
            path,
            "free_thresh",
            f"must be below occupied_thresh ({free_thresh} >= {occupied_thresh})",
        )

    mode = doc.get("mode", "trinary")
    if mode not in MODES:
        raise _err(path, "mode", f"must be one of {', '.join(MODES)}, got {mode!r}")

    colour, alpha, maxval = _read_image(image_path, path)
    if mode == "raw":
        grey = np.round(colour.astype(np.float64).mean(axis=2) * 255.0 / maxval)
        bad = (grey > OCCUPIED) & (grey != RAW_UNKNOWN_PIXEL)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            raise _err(
                path,
                "image",
                f"{image_path}: pixel (col {col}, row {row}) is {int(grey[row, col])}, but a "
                f"mode: raw map holds 0..100 or {RAW_UNKNOWN_PIXEL} (unknown)",
            )
    occ = pixels_to_occupancy(colour, alpha, maxval, mode, negate, occupied_thresh, free_thresh)
    return GridMap(
        occ=np.ascontiguousarray(occ[::-1]),
        resolution=resolution,
        origin=(float(origin[0]), float(origin[1]), float(origin[2])),
        name=path.stem,
    )


# --- save -------------------------------------------------------------------


def occupancy_to_pixels(
    occ: np.ndarray,
    mode: str,
    occupied_thresh: float = DEFAULT_OCCUPIED_THRESH,
    free_thresh: float = DEFAULT_FREE_THRESH,
) -> tuple[np.ndarray, np.ndarray | None]:
    """nav2 ``tryWriteMapToFile`` per-cell rule: (grey uint8, alpha uint8 or None)."""
    occ = np.asarray(occ)
    unknown = (occ < 0) | (occ > 100)
    if mode == "raw":
        grey = np.where(unknown, RAW_UNKNOWN_PIXEL, occ).astype(np.uint8)
        return grey, None
    if mode == "trinary":
        free_int = int(np.rint(free_thresh * 100.0))
        occupied_int = int(np.rint(occupied_thresh * 100.0))
        grey = np.full(occ.shape, TRINARY_UNKNOWN_PIXEL, dtype=np.uint8)
        grey[~unknown & (occ <= free_int)] = TRINARY_FREE_PIXEL
        grey[~unknown & (occ >= occupied_int)] = TRINARY_OCCUPIED_PIXEL
        return grey, None
    if mode == "scale":
        known = np.where(unknown, 50, occ).astype(np.float64)
        grey = np.rint((100.0 - known) / 100.0 * 255.0).astype(np.uint8)
        grey[unknown] = 128
        alpha = np.where(unknown, 0, 255).astype(np.uint8)
        return grey, alpha
    raise ValueError(f"unknown map mode {mode!r}")


def _yaml_float(v: float) -> str:
    """repr() of a finite float, with the dot YAML 1.1 (PyYAML, yaml-cpp) needs: 1e-05 -> 1.0e-05."""
    text = repr(float(v))
    mantissa, e, exponent = text.partition("e")
    if e and "." not in mantissa:
        text = f"{mantissa}.0e{exponent}"
    return text


def _pgm_bytes(grey: np.ndarray) -> bytes:
    h, w = grey.shape
    return b"P5\n%d %d\n255\n" % (w, h) + np.ascontiguousarray(grey, dtype=np.uint8).tobytes()


def save_map(
    grid: GridMap,
    yaml_path: str | os.PathLike,
    mode: str = "raw",
    occupied_thresh: float = DEFAULT_OCCUPIED_THRESH,
    free_thresh: float = DEFAULT_FREE_THRESH,
) -> Path:
    """Write ``grid`` as map_server YAML + image beside it; returns the image path.

    raw and trinary write a binary PGM (P5). scale writes a grey+alpha PNG
    because unknown cells are transparent pixels, which PGM cannot hold
    (nav2's map_saver also picks PNG for scale).
    """
    if mode not in MODES:
        raise ValueError(f"unknown map mode {mode!r}; expected one of {MODES}")
    if not 0.0 <= free_thresh < occupied_thresh <= 1.0:
        raise ValueError(f"need 0 <= free_thresh < occupied_thresh <= 1, got {free_thresh}, {occupied_thresh}")
    occ = np.asarray(grid.occ)
    if occ.ndim != 2 or occ.size == 0:
        raise ValueError(f"occupancy must be a non-empty 2-D array, got shape {occ.shape}")
    yaml_path = Path(yaml_path)
    grey, alpha = occupancy_to_pixels(occ, mode, occupied_thresh, free_thresh)
    grey, alpha = grey[::-1], (None if alpha is None else alpha[::-1])
    if mode == "scale":
        from PIL import Image

        image_path = yaml_path.with_suffix(".png")
        Image.fromarray(np.dstack([grey, alpha]), mode="LA").save(image_path, optimize=False)
    else:
        image_path = yaml_path.with_suffix(".pgm")
        image_path.write_bytes(_pgm_bytes(grey))
    values = [float(grid.resolution), *(float(v) for v in grid.origin)]
    if len(values) != 4 or not all(math.isfinite(v) for v in values) or values[0] <= 0:
        raise ValueError(f"need a finite resolution > 0 and origin (x, y, yaw), got {grid.resolution}, {grid.origin}")
    res, ox, oy, oyaw = (_yaml_float(v) for v in values)
    text = (
        f"image: {json.dumps(image_path.name)}\n"
        f"mode: {mode}\n"
        f"resolution: {res}\n"
        f"origin: [{ox}, {oy}, {oyaw}]\n"
        f"negate: 0\n"
        f"occupied_thresh: {_yaml_float(occupied_thresh)}\n"
        f"free_thresh: {_yaml_float(free_thresh)}\n"
    )
    yaml_path.write_text(text, encoding="utf-8")
    return image_path


# --- unknown cells ----------------------------------------------------------
# A world map must say, for every cell, what is there; a SLAM map (map_saver's grey 205)
# leaves everything the robot never saw unknown. These two steps, applied after load_map,
# turn such a map into a world (docs/decisions.md, "Unknown cells of a world map").

UNKNOWN_POLICIES = ("occupied", "free", "error")
DEFAULT_UNKNOWN_POLICY = "occupied"
"""What a SLAM user expects: space the robot never saw is not space it may drive through."""

UNKNOWN_FIX = ("choose what they are with --unknown occupied|free (config key 'unknown:'), "
               "or cut the map to its known area with --crop-known (config key 'crop_known: true')")


def check_unknown_policy(policy: object, where: str = "--unknown") -> str:
    """``policy`` if it is one of :data:`UNKNOWN_POLICIES`, else a MapFileError naming the choices."""
    if policy not in UNKNOWN_POLICIES:
        raise MapFileError(f"{where}: must be one of {', '.join(UNKNOWN_POLICIES)}, got {policy!r}")
    return str(policy)


def known_bounds(grid: GridMap) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``, the smallest box (half-open, cells) holding every known cell."""
    ys, xs = np.nonzero(np.asarray(grid.occ) >= 0)
    if xs.size == 0:
        raise MapFileError(f"map {grid.name}: every cell is unknown; there is no known area to use")
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def crop_known(grid: GridMap) -> tuple[GridMap, tuple[int, int]]:
    """The grid cut to :func:`known_bounds`, and the ``(x, y)`` offset of its cell (0, 0) in ``grid``.

    The origin moves to the new lower-left cell (rotated by the map's yaw, as map_server's
    origin is the lower-left pixel's pose), so every kept cell stays where it was in the world.
    """
    x0, y0, x1, y1 = known_bounds(grid)
    ox, oy, yaw = grid.origin
    dx, dy = x0 * grid.resolution, y0 * grid.resolution
    origin = (ox + dx * math.cos(yaw) - dy * math.sin(yaw), oy + dx * math.sin(yaw) + dy * math.cos(yaw), yaw)
    occ = np.ascontiguousarray(np.asarray(grid.occ)[y0:y1, x0:x1])
    return GridMap(occ=occ, resolution=grid.resolution, origin=origin, name=grid.name), (x0, y0)


def fill_unknown(grid: GridMap, policy: str = DEFAULT_UNKNOWN_POLICY, *, source: object = None,
                 cropped: bool = False) -> GridMap:
    """The grid with every unknown cell (-1) made ``occupied`` (100) or ``free`` (0).

    ``error`` refuses a map with unknown cells, with a message that names the fix;
    ``source`` (the map file) names the map in it; ``cropped``: the grid is already cut to its known area.
    """
    check_unknown_policy(policy)
    occ = np.asarray(grid.occ)
    unknown = occ < 0
    n = int(unknown.sum())
    if n == 0:
        return grid
    if policy == "error":
        if cropped:
            raise MapFileError(f"{source or grid.name}: {n} unknown cells inside the known area's bounding box "
                               "(--unknown error, --crop-known); choose what they are with --unknown occupied|free "
                               "(config key 'unknown:')")
        raise MapFileError(f"{source or grid.name}: {n} unknown cells (--unknown error); {UNKNOWN_FIX}")
    out = occ.copy()
    out[unknown] = OCCUPIED if policy == "occupied" else FREE
    return GridMap(occ=out, resolution=grid.resolution, origin=grid.origin, name=grid.name)
