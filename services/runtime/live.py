"""A live view of a running bridge: the wire log's channels served over Foxglove's WebSocket protocol.

``flysend launch --foxglove [HOST:PORT]`` (and ``flysend run --foxglove``) give the
recorder a :class:`FoxgloveLive` sink: every channel the MCAP file gets (raw
``mavlink2`` frames, their decoded JSON, the ``foxglove.Grid`` maps and the
``foxglove.SceneUpdate`` scene, with the same schemas) is advertised and every
message published as it is written. The server is Foxglove's own Python SDK
(``foxglove-sdk``, ``foxglove.start_server``), listening on 127.0.0.1:8765 unless
told otherwise; open it in the Foxglove app with "Open connection" ->
``ws://127.0.0.1:8765``.

Live messages are stamped ``start_unix_ns + log time`` (the run's wall-clock start,
read by the caller, plus the simulated time), so the app's clock shows the present.
"""
from __future__ import annotations

import ipaddress

from protocol.errors import UserError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


def parse_address(text: str | None) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``PORT`` or ``HOST`` (an IP address); missing parts are the defaults."""
    if text is None or text == "":
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port_text = text.rpartition(":")
    if not sep:
        if text.isdigit():
            host, port_text = "", text
        else:
            host, port_text = text, ""
    host = host.strip("[]") or DEFAULT_HOST
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise UserError(f"--foxglove: {host!r} is not an IP address (e.g. 127.0.0.1:8765)") from None
    try:
        port = int(port_text) if port_text else DEFAULT_PORT
    except ValueError:
        raise UserError(f"--foxglove: port {port_text!r} is not a number (e.g. 127.0.0.1:8765)") from None
    if not 0 <= port <= 65535:
        raise UserError(f"--foxglove: port {port} outside 0..65535")
    return host, port


class FoxgloveLive:
    """The recorder's live sink (``protocol.wirelog.WireLogWriter(live=...)``) on a Foxglove WebSocket server."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, start_unix_ns: int = 0,
                 name: str = "flysend") -> None:
        import foxglove

        self._foxglove = foxglove
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        except Exception as exc:  # noqa: BLE001 - the SDK raises a RuntimeError with the OS reason
            raise UserError(f"--foxglove {host}:{port}: cannot listen: {exc}") from None
        self.host = host
        self.port = int(self.server.port)
        self.start_unix_ns = int(start_unix_ns)
        self._channels: dict[int, object] = {}
        self._by_topic: dict[tuple, object] = {}

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def channel(self, cid: int, topic: str, encoding: str, schema_name: str, schema_data: bytes) -> None:
        """Advertise wire-log channel ``cid`` (a topic seen before, e.g. in an earlier run, is reused)."""
        key = (topic, encoding, schema_name, schema_data)
        ch = self._by_topic.get(key)
        if ch is None:
            fg = self._foxglove
            if schema_name:
                schema = fg.Schema(name=schema_name, encoding="jsonschema", data=schema_data)
                ch = fg.Channel(topic, message_encoding=encoding, schema=schema, context=self.context)
            else:  # a raw channel without a schema, as in the MCAP file (the SDK's Channel wants one)
                ch = self.context._create_channel(topic, message_encoding=encoding, schema=None, metadata=None)
            self._by_topic[key] = ch
        self._channels[cid] = ch

    def begin_run(self) -> None:
        """A new wire log starts (its channel ids start again at 1)."""
        self._channels.clear()

    def message(self, cid: int, log_time_ns: int, data: bytes) -> None:
        ch = self._channels.get(cid)
        if ch is not None:
            ch.log(bytes(data), log_time=self.start_unix_ns + int(log_time_ns))

    def close(self) -> None:
        for ch in self._by_topic.values():
            ch.close()
        self._channels.clear()
        self._by_topic.clear()
        self.server.stop()
