"""Grid cells <-> vehicle positions (local NED metres and WGS-84 degrees).

The paper works on an abstract grid; vehicles fly in metres and ground stations
speak latitude/longitude. :class:`CellFrame` ties the two together: x grows
east, y grows north, and cell ``(x, y)`` (0-indexed, ``(0, 0)`` the lower-left
cell, as in ROS map_server) has its centre at::

    east  = (x + 0.5) * resolution_m + origin_x
    north = (y + 0.5) * resolution_m + origin_y

metres from home. Global coordinates use a local flat-earth (equirectangular)
approximation around home with the WGS-84 equatorial radius; maps here span at
most a few kilometres, where its error is far below one cell, and the forward
and inverse formulas are exact inverses of each other, so cell -> global ->
cell round trips do not depend on the approximation.

MAVLink's ``_INT`` frames carry degrees * 1e7 in int32 fields
(:func:`deg_to_e7`, :func:`e7_to_deg`).
"""
from __future__ import annotations

import math
from dataclasses import KW_ONLY, dataclass

from protocol.errors import ConfigError

WGS84_RADIUS_M = 6_378_137.0
"""WGS-84 semi-major axis (equatorial radius), metres."""

E7 = 10_000_000
_INT32_MAX = 2**31 - 1


def deg_to_e7(deg: float) -> int:
    """Degrees -> the int32 degrees * 1e7 of MAVLink's ``_INT`` frames."""
    if not math.isfinite(deg):
        raise ValueError(f"cannot encode non-finite angle {deg!r} as degE7")
    v = round(deg * E7)
    if not -_INT32_MAX - 1 <= v <= _INT32_MAX:
        raise ValueError(f"angle {deg!r} deg does not fit an int32 degE7 field")
    return v


def e7_to_deg(value: int) -> float:
    """MAVLink degrees * 1e7 (int) -> degrees (float)."""
    return value / E7


def _wrap180(deg: float) -> float:
    """An angle difference folded into [-180, 180)."""
    return (deg + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class CellFrame:
    """Placement of a ``width`` x ``height`` grid of ``resolution_m`` cells in the world.

    ``origin_xy`` is where the lower-left corner of cell ``(0, 0)`` lies, in
    metres east and north of home (the ROS map_server ``origin``, yaw 0).
    ``home_*`` is the geodetic position of the local NED origin; ``down`` in
    NED is measured from ``home_alt_m``.
    """

    width: int
    height: int
    resolution_m: float
    origin_xy: tuple[float, float] = (0.0, 0.0)
    _: KW_ONLY
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ConfigError(f"cell frame: {name} must be a positive integer, got {v!r}")
        if not (isinstance(self.resolution_m, (int, float)) and math.isfinite(self.resolution_m)
                and self.resolution_m > 0):
            raise ConfigError(
                f"cell frame: resolution_m must be a positive number of metres, got {self.resolution_m!r}")
        if len(self.origin_xy) != 2 or not all(math.isfinite(float(v)) for v in self.origin_xy):
            raise ConfigError(f"cell frame: origin_xy must be two finite numbers, got {self.origin_xy!r}")
        object.__setattr__(self, "origin_xy", (float(self.origin_xy[0]), float(self.origin_xy[1])))
        # The equirectangular scale cos(lat) vanishes at the poles.
        if not (math.isfinite(self.home_lat_deg) and abs(self.home_lat_deg) <= 85.0):
            raise ConfigError(
                f"cell frame: home_lat_deg must be within [-85, 85] degrees, got {self.home_lat_deg!r}")
        if not (math.isfinite(self.home_lon_deg) and -180.0 <= self.home_lon_deg <= 180.0):
            raise ConfigError(
                f"cell frame: home_lon_deg must be within [-180, 180] degrees, got {self.home_lon_deg!r}")
        if not math.isfinite(self.home_alt_m):
            raise ConfigError(f"cell frame: home_alt_m must be finite, got {self.home_alt_m!r}")

    # -- cells <-> local NED -------------------------------------------------

    def contains(self, x: int, y: int) -> bool:
        """Whether ``(x, y)`` is a cell of the grid."""
        return 0 <= x < self.width and 0 <= y < self.height

    def _check_cell(self, x: int, y: int) -> None:
        if not self.contains(x, y):
            raise ValueError(f"cell ({x}, {y}) is off the {self.width}x{self.height} map")

    def cell_to_local_ned(self, x: int, y: int, down: float = 0.0) -> tuple[float, float, float]:
        """Centre of cell ``(x, y)`` as ``(north, east, down)`` metres from home."""
        self._check_cell(x, y)
        ox, oy = self.origin_xy
        east = (x + 0.5) * self.resolution_m + ox
        north = (y + 0.5) * self.resolution_m + oy
        return north, east, float(down)

    def local_ned_to_cell(self, north: float, east: float) -> tuple[int, int]:
        """The cell that contains the point ``(north, east)``; ValueError off the map.

        Cells are half-open squares: the west and south edges belong to the cell.
        """
        if not (math.isfinite(north) and math.isfinite(east)):
            raise ValueError(f"point (north={north!r}, east={east!r}) is not finite")
        ox, oy = self.origin_xy
        x = math.floor((east - ox) / self.resolution_m)
        y = math.floor((north - oy) / self.resolution_m)
        if not self.contains(x, y):
            raise ValueError(
                f"point (north={north:.3f} m, east={east:.3f} m) is off the "
                f"{self.width}x{self.height} map")
        return x, y

    # -- local NED <-> global ------------------------------------------------

    @property
    def _metres_per_deg_lat(self) -> float:
        return math.radians(1.0) * WGS84_RADIUS_M

    @property
    def _metres_per_deg_lon(self) -> float:
        return math.radians(1.0) * WGS84_RADIUS_M * math.cos(math.radians(self.home_lat_deg))

    def local_ned_to_global(self, north: float, east: float) -> tuple[float, float]:
        """``(north, east)`` metres from home -> ``(lat_deg, lon_deg)`` (equirectangular)."""
        lat = self.home_lat_deg + north / self._metres_per_deg_lat
        lon = self.home_lon_deg + east / self._metres_per_deg_lon
        return lat, _wrap180(lon)

    def global_to_local_ned(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """``(lat_deg, lon_deg)`` -> ``(north, east)`` metres from home (equirectangular)."""
        north = (lat_deg - self.home_lat_deg) * self._metres_per_deg_lat
        east = _wrap180(lon_deg - self.home_lon_deg) * self._metres_per_deg_lon
        return north, east

    def alt_amsl(self, down: float = 0.0) -> float:
        """Altitude above mean sea level of a point ``down`` metres below home."""
        return self.home_alt_m - down

    # -- cells <-> global ----------------------------------------------------

    def cell_to_global(self, x: int, y: int) -> tuple[float, float]:
        """Centre of cell ``(x, y)`` as ``(lat_deg, lon_deg)``."""
        north, east, _ = self.cell_to_local_ned(x, y)
        return self.local_ned_to_global(north, east)

    def global_to_cell(self, lat_deg: float, lon_deg: float) -> tuple[int, int]:
        """The cell containing ``(lat_deg, lon_deg)``; ValueError off the map."""
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg)):
            raise ValueError(f"position (lat={lat_deg!r}, lon={lon_deg!r}) is not finite")
        north, east = self.global_to_local_ned(lat_deg, lon_deg)
        try:
            return self.local_ned_to_cell(north, east)
        except ValueError:
            raise ValueError(
                f"position (lat={lat_deg:.7f}, lon={lon_deg:.7f}) is off the "
                f"{self.width}x{self.height} map") from None

    def cell_to_global_int(self, x: int, y: int) -> tuple[int, int]:
        """Centre of cell ``(x, y)`` as ``(lat_e7, lon_e7)`` for MAVLink ``_INT`` frames."""
        lat, lon = self.cell_to_global(x, y)
        return deg_to_e7(lat), deg_to_e7(lon)

    def global_int_to_cell(self, lat_e7: int, lon_e7: int) -> tuple[int, int]:
        """The cell containing ``(lat_e7, lon_e7)`` (degrees * 1e7); ValueError off the map."""
        return self.global_to_cell(e7_to_deg(lat_e7), e7_to_deg(lon_e7))
