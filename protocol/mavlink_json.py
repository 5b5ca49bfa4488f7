"""MAVLink 2 frames as JSON, with JSON schemas generated from the dialect XML.

The wire log keeps every raw frame on its ``mavlink2`` channel and, beside it, the
decoded message as JSON on ``<key>/<MESSAGE_NAME>`` (schema ``mavlink.<MESSAGE_NAME>``,
encoding ``jsonschema``), so that Foxglove's Raw Messages and Plot panels show the
fields (bits per period, epsilon, allocations, positions) of a channel Foxglove
cannot decode itself.

Schemas come from ``protocol/dialect/flysend.xml`` and everything it includes
(``common.xml`` -> ``standard.xml`` -> ``minimal.xml``, pymavlink's copies), read
with pymavlink's own XML parser: one object per message with every field in XML
order (extensions included), integers bounded by their C type, floats as numbers
(a NaN or infinite value, which JSON cannot hold, leaves its field out: float fields
are not required), ``char[N]`` as strings,
other arrays as lists of at most N items, descriptions, units and enum names from
the XML; plus ``mavlink_header`` (sysid, compid, seq, signed). Nothing here reads a
clock or a socket.
"""
from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

from protocol.dialect import flysend

SCHEMA_PREFIX = "mavlink."
HEADER_FIELD = "mavlink_header"

_INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1), "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1), "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 2**8 - 1),
}
_FLOATS = ("float", "double")

_HEADER_SCHEMA = {
    "type": "object",
    "description": "The MAVLink 2 frame header",
    "properties": {
        "sysid": {"type": "integer", "minimum": 0, "maximum": 255, "description": "Sender system id"},
        "compid": {"type": "integer", "minimum": 0, "maximum": 255, "description": "Sender component id"},
        "seq": {"type": "integer", "minimum": 0, "maximum": 255, "description": "Packet sequence number"},
        "msgid": {"type": "integer", "minimum": 0, "description": "Message id"},
        "signed": {"type": "boolean", "description": "The frame carries a MAVLink 2 signature"},
    },
    "required": ["sysid", "compid", "seq", "msgid", "signed"],
}


def dialect_xml() -> Path:
    """The flysend dialect XML (it includes common.xml)."""
    from protocol.dialect.generate import XML

    return XML


def _xml_files() -> list[Path]:
    """flysend.xml and every XML it includes, transitively (includes resolved as mavgen does)."""
    from protocol.dialect.generate import standard_xml_dir

    std = standard_xml_dir()
    out: list[Path] = []
    todo = [dialect_xml()]
    while todo:
        path = todo.pop(0)
        if path in out:
            continue
        out.append(path)
        for inc in _parse(path).include:
            local = path.parent / inc
            todo.append(local if local.exists() else std / inc)
    return out


@lru_cache(maxsize=None)
def _parse(path: Path):
    import contextlib
    import io

    from pymavlink.generator import mavparse

    with contextlib.redirect_stdout(io.StringIO()):  # mavparse prints progress
        return mavparse.MAVXML(str(path), mavparse.PROTOCOL_2_0)


def _one_line(text: str | None) -> str:
    return " ".join((text or "").split())


def _field_schema(f) -> dict:
    base = f.type
    desc = _one_line(f.description)
    extras = []
    if f.units:
        extras.append(f"[{f.units}]")
    if f.enum:
        extras.append(f"(enum {f.enum}{', bitmask' if f.display == 'bitmask' else ''})")
    if base == "char":
        s: dict = {"type": "string", "maxLength": f.array_length} if f.array_length else {"type": "string"}
    else:
        if base in _FLOATS:
            # JSON has no NaN or infinity and Foxglove's JSON channel parser takes one type per
            # field (no ["number", "null"]): a non-finite float field is left out of the message.
            item: dict = {"type": "number"}
            extras.append("(absent when NaN or infinite)")
        else:
            lo, hi = _INT_RANGES[base]
            item = {"type": "integer", "minimum": lo, "maximum": hi}
        s = {"type": "array", "items": item, "maxItems": f.array_length} if f.array_length else dict(item)
    desc = " ".join([desc, *extras]).strip()
    if desc:
        s["description"] = desc
    return s


@lru_cache(maxsize=None)
def _messages() -> dict[int, object]:
    """msgid -> mavparse message, over the whole include graph."""
    out: dict[int, object] = {}
    for path in _xml_files():
        for m in _parse(path).message:
            out.setdefault(m.id, m)
    return out


def _source(msgid: int) -> str:
    for path in _xml_files():
        if any(m.id == msgid for m in _parse(path).message):
            return path.name
    return "?"


@lru_cache(maxsize=None)
def message_schema(msgid: int) -> dict:
    """The JSON schema of message ``msgid`` (KeyError when the dialect has no such message)."""
    m = _messages()[msgid]
    props = {HEADER_FIELD: _HEADER_SCHEMA}
    props.update({f.name: _field_schema(f) for f in m.fields})
    return {
        "title": SCHEMA_PREFIX + m.name,
        "description": _one_line(m.description),
        "$comment": f"MAVLink message {m.id} from {_source(msgid)} (flysend dialect); generated by protocol/mavlink_json.py",
        "type": "object",
        "properties": props,
        "required": [HEADER_FIELD] + [f.name for f in m.fields if f.type not in _FLOATS],
    }


def schema_name(msg_name: str) -> str:
    return SCHEMA_PREFIX + msg_name


class FrameDecoder:
    """Decodes one complete MAVLink 2 frame at a time with the generated flysend bindings
    (which hold common.xml's messages too). Signatures are not checked (there is no key
    here): the raw frame beside the JSON is the record of what was on the wire."""

    def __init__(self) -> None:
        self._mav = flysend.MAVLink(None)

    def decode(self, frame: bytes) -> tuple[str, int, dict] | None:
        """``(MESSAGE_NAME, msgid, json object)``, or None for anything that is not one good frame."""
        try:
            msg = self._mav.decode(bytearray(frame))
        except Exception:  # noqa: BLE001 - pymavlink raises MAVError, struct.error, KeyError, ...
            return None
        if msg is None or msg.get_type() == "BAD_DATA":
            return None
        msgid = msg.get_msgId()
        if msgid not in _messages():
            return None
        obj = {HEADER_FIELD: {"sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent(),
                              "seq": msg.get_seq(), "msgid": msgid, "signed": bool(msg.get_signed())}}
        for name, kind in _field_kinds(msgid):
            v = getattr(msg, name)
            if kind == "int":
                obj[name] = v
            elif kind == "float":
                if math.isfinite(v):
                    obj[name] = v
            elif kind == "char":
                obj[name] = v.decode("utf-8", "replace").rstrip("\x00") if isinstance(v, (bytes, bytearray)) else v
            elif kind == "ints":
                obj[name] = list(v)
            elif all(math.isfinite(x) for x in v):  # floats
                obj[name] = list(v)
        return msg.get_type(), msgid, obj


@lru_cache(maxsize=None)
def _field_kinds(msgid: int) -> tuple[tuple[str, str], ...]:
    """``(name, kind)`` in XML order; kind int, float, char, ints or floats (arrays)."""
    out = []
    for f in _messages()[msgid].fields:
        if f.type == "char":
            kind = "char"
        elif f.type in _FLOATS:
            kind = "floats" if f.array_length else "float"
        else:
            kind = "ints" if f.array_length else "int"
        out.append((f.name, kind))
    return tuple(out)
