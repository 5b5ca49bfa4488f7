"""The flysend MAVLink 2 dialect: ``flysend.xml`` (includes common.xml) and its
mavgen-generated bindings ``flysend_v20``.

Pass :data:`flysend` (the bindings module) explicitly to ``protocol.codec``;
nothing selects a dialect through environment variables. Regenerate the
bindings with ``python -m protocol.dialect.generate``.
"""
from __future__ import annotations

from . import flysend_v20 as flysend

MSG_ID_PATH_REQUEST = flysend.MAVLINK_MSG_ID_FLYSEND_PATH_REQUEST
MSG_ID_MAP_CELLS = flysend.MAVLINK_MSG_ID_FLYSEND_MAP_CELLS
MSG_ID_SENSOR_PATCH = flysend.MAVLINK_MSG_ID_FLYSEND_SENSOR_PATCH
MSG_ID_STEP = flysend.MAVLINK_MSG_ID_FLYSEND_STEP
MSG_ID_STEP_DONE = flysend.MAVLINK_MSG_ID_FLYSEND_STEP_DONE
MSG_ID_CELLS_ACK = flysend.MAVLINK_MSG_ID_FLYSEND_CELLS_ACK

FLYSEND_MSG_IDS = frozenset(
    {MSG_ID_PATH_REQUEST, MSG_ID_MAP_CELLS, MSG_ID_SENSOR_PATCH, MSG_ID_STEP, MSG_ID_STEP_DONE, MSG_ID_CELLS_ACK}
)

__all__ = [
    "flysend",
    "FLYSEND_MSG_IDS",
    "MSG_ID_PATH_REQUEST",
    "MSG_ID_MAP_CELLS",
    "MSG_ID_SENSOR_PATCH",
    "MSG_ID_STEP",
    "MSG_ID_STEP_DONE",
    "MSG_ID_CELLS_ACK",
]
