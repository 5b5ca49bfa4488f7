"""MAVLink 2 message signing: the key and its configuration.

A signed MAVLink 2 frame ends with a 13-byte block: link id (1 byte), a 48-bit
timestamp in units of 10 microseconds since 2015-01-01 00:00 UTC, and the first
6 bytes of ``sha256(secret_key + frame_without_those_6_bytes)``. The
timestamp must grow on every frame of one (link, system, component) stream;
receivers reject anything not newer than what they last accepted.

Here the timestamp comes from a function the caller passes in (the
simulator's clock), never from the wall clock read inside the codec.
"""
from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from .errors import UserError

ENV_VAR = "FLYSEND_SIGNING_KEY"
KEY_BYTES = 32
TICKS_PER_SECOND = 100_000
"""The signing timestamp counts 10-microsecond ticks."""
NEW_STREAM_WINDOW = 6_000_000
"""A new stream is accepted if at most 60 s (in ticks) behind "now" (as pymavlink)."""
MAX_FUTURE = 6_000_000
"""A frame is rejected (``future_timestamp``) when its timestamp is more than 60 s (in ticks) ahead
of the receiver's "now": accepted, it would become the stream's last timestamp, and every honest
frame after it would look like a replay (pymavlink has no such bound)."""

_HEX64 = re.compile(r"[0-9a-fA-F]{64}")


def parse_key(text: str, source: str) -> bytes:
    """A 32-byte key from exactly 64 hex digits; UserError naming ``source`` else."""
    stripped = text.strip()
    if not _HEX64.fullmatch(stripped):
        raise UserError(f"{source}: signing key must be exactly 64 hex digits (32 bytes)")
    return bytes.fromhex(stripped)


def load_signing_key(env: Mapping[str, str] = os.environ, key_file: str | os.PathLike | None = None) -> bytes | None:
    """The signing key from ``key_file`` (hex text) if given, else ``$FLYSEND_SIGNING_KEY``.

    Returns ``None`` when neither is set (no signing). A malformed key raises
    :class:`UserError` naming the file or the variable.
    """
    if key_file is not None:
        path = Path(key_file)
        try:
            text = path.read_text(encoding="ascii")
        except (OSError, UnicodeDecodeError) as exc:
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else "not ASCII hex text"
            raise UserError(f"signing key file {path}: {reason}") from None
        return parse_key(text, f"signing key file {path}")
    if ENV_VAR in env:
        return parse_key(env[ENV_VAR], ENV_VAR)
    return None


def verify_frame(key: bytes, frame: bytes | bytearray | memoryview) -> str | None:
    """Why a whole MAVLink 2 frame fails the signature check with ``key`` (``unsigned``,
    ``bad_signature``, ``truncated``), or None when it is signed with ``key``.

    Checks the signature only (no CRC, no replay window): for a recorder that must not
    log a forger's frames as the run's traffic."""
    frame = bytes(frame)
    if len(frame) < 10 or frame[0] != 0xFD:
        return "truncated" if len(frame) < 10 else "bad_magic"
    if not frame[2] & 0x01:
        return "unsigned"
    if len(frame) != 10 + frame[1] + 2 + 13:
        return "truncated"
    if signature(key, frame[:-6]) != frame[-6:]:
        return "bad_signature"
    return None


def timestamp_from_seconds(seconds: float) -> int:
    """Signing timestamp (10 us ticks) for ``seconds`` after the signing epoch."""
    return int(round(seconds * TICKS_PER_SECOND))


@dataclass(frozen=True, slots=True)
class SigningConfig:
    """How a :class:`~protocol.codec.Codec` signs and a ``Decoder`` verifies.

    ``timestamp_fn`` returns the current signing timestamp in 10 us ticks (see
    :func:`timestamp_from_seconds`); the codec never lets it go backwards and
    adds one per frame sent within the same tick.
    """

    key: bytes
    link_id: int
    timestamp_fn: Callable[[], int]

    def __post_init__(self) -> None:
        if not isinstance(self.key, (bytes, bytearray)) or len(self.key) != KEY_BYTES:
            raise ValueError(f"SigningConfig: key must be {KEY_BYTES} bytes")
        if not isinstance(self.link_id, int) or not 0 <= self.link_id <= 255:
            raise ValueError(f"SigningConfig: link_id={self.link_id!r} must be 0..255")
        if not callable(self.timestamp_fn):
            raise ValueError("SigningConfig: timestamp_fn must be callable (returns 10 us ticks)")


def signature(key: bytes, frame_without_sig: bytes | bytearray | memoryview) -> bytes:
    """The 6 signature bytes for a frame whose last 6 bytes are not yet written."""
    h = hashlib.sha256()
    h.update(key)
    h.update(frame_without_sig)
    return h.digest()[:6]
