"""Bus key expressions: the one reference for every key flysend uses.

Every key lives under a run prefix ``flysend/<run_id>/`` so that several runs
can share one Zenoh network without hearing each other. ``run_id`` matches
``[A-Za-z0-9][A-Za-z0-9_-]*``; agent, seeker and vehicle ids are non-negative integers.

=====================================  =======  =====================================
key                                    kind     carries
=====================================  =======  =====================================
``flysend/<run>/seeker/<id>/request``  request  seeker ``id``'s path-request frames
``flysend/<run>/seeker/<id>/cells``    cells    map-cell frames to seeker ``id``
``flysend/<run>/seeker/<id>/ack``      ack      seeker ``id``'s acks of map cells
``flysend/<run>/clock/tick``           tick     the lockstep clock (``id`` is None)
``flysend/<run>/clock/done/<agent>``   done     agent ``agent`` finished its step
``flysend/<run>/vehicle/<sysid>/tx``   tx       frames a vehicle link sends
``flysend/<run>/vehicle/<sysid>/rx``   rx       frames a vehicle link receives
``flysend/<run>/sensor/<agent>``       sensor   agent ``agent``'s sensor patches
``flysend/<run>/report/<agent>``       report   agent ``agent``'s final report (JSON, not MAVLink)
=====================================  =======  =====================================

Wildcards (for subscribers only): ``flysend/<run>/**`` (everything in a run,
for a recorder), ``flysend/<run>/seeker/*/request`` (all requests, for the
supporter), ``flysend/<run>/clock/done/*`` (all step reports, for the clock).

Matching follows Zenoh key-expression semantics: ``*`` is exactly one non-empty
chunk, ``**`` is zero or more chunks. :func:`key_matches` implements this for
the in-memory bus; the Zenoh bus leaves it to Zenoh.

Outside the data keys, the Zenoh bus declares one liveliness token per
subscription, ``flysend_bus/sub/<token>/<keyexpr>``, so that a publisher can
count subscribers (:func:`subscription_token_key`). Liveliness tokens never
reach ordinary subscribers, so a recorder on ``flysend/<run>/**`` does not see them.

Build keys only with the functions here; never format them by hand elsewhere.
"""
from __future__ import annotations

import re
from functools import lru_cache

PREFIX = "flysend"
TOKEN_PREFIX = "flysend_bus/sub"

# A leading letter or digit: a run id travels as a command-line value, and "-x" would read as a flag.
_RUN_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*\Z")
_TOKEN_RE = re.compile(r"[A-Za-z0-9_-]+\Z")
_FORBIDDEN = set("#?$")

KINDS = ("request", "cells", "ack", "tick", "done", "tx", "rx", "sensor", "report")
"""Every kind :func:`parse_key` can return."""


def check_run_id(run: str) -> str:
    """Return ``run`` if it is a valid run id, else raise ``ValueError``."""
    if not isinstance(run, str) or not _RUN_RE.match(run):
        raise ValueError(f"run id {run!r} must match [A-Za-z0-9][A-Za-z0-9_-]*")
    return run


def _check_id(what: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{what} {value!r} must be a non-negative integer")
    return value


def run_prefix(run: str) -> str:
    """``flysend/<run>``: the prefix of every key of one run."""
    return f"{PREFIX}/{check_run_id(run)}"


def request_key(run: str, seeker: int) -> str:
    """Where seeker ``seeker`` publishes its path requests."""
    return f"{run_prefix(run)}/seeker/{_check_id('seeker', seeker)}/request"


def cells_key(run: str, seeker: int) -> str:
    """Where the supporter publishes map cells for seeker ``seeker``."""
    return f"{run_prefix(run)}/seeker/{_check_id('seeker', seeker)}/cells"


def ack_key(run: str, seeker: int) -> str:
    """Where seeker ``seeker`` acknowledges map-cell frames."""
    return f"{run_prefix(run)}/seeker/{_check_id('seeker', seeker)}/ack"


def tick_key(run: str) -> str:
    """Where the clock owner announces each step."""
    return f"{run_prefix(run)}/clock/tick"


def done_key(run: str, agent: int) -> str:
    """Where agent ``agent`` reports that it finished a step."""
    return f"{run_prefix(run)}/clock/done/{_check_id('agent', agent)}"


def vehicle_tx_key(run: str, sysid: int) -> str:
    """Frames sent by the vehicle link of MAVLink system ``sysid``."""
    return f"{run_prefix(run)}/vehicle/{_check_id('sysid', sysid)}/tx"


def vehicle_rx_key(run: str, sysid: int) -> str:
    """Frames received by the vehicle link of MAVLink system ``sysid``."""
    return f"{run_prefix(run)}/vehicle/{_check_id('sysid', sysid)}/rx"


def sensor_key(run: str, agent: int) -> str:
    """Sensor patches of agent ``agent``."""
    return f"{run_prefix(run)}/sensor/{_check_id('agent', agent)}"


def report_key(run: str, agent: int) -> str:
    """Agent ``agent``'s final report of a run (a JSON document, the one non-MAVLink payload)."""
    return f"{run_prefix(run)}/report/{_check_id('agent', agent)}"


def all_reports(run: str) -> str:
    """Every agent's final report (for the clock owner)."""
    return f"{run_prefix(run)}/report/*"


def all_keys(run: str) -> str:
    """``flysend/<run>/**``: every key of one run (for a recorder)."""
    return f"{run_prefix(run)}/**"


def all_requests(run: str) -> str:
    """Every seeker's request key (for the supporter)."""
    return f"{run_prefix(run)}/seeker/*/request"


def all_acks(run: str) -> str:
    """Every seeker's ack key (for the supporter)."""
    return f"{run_prefix(run)}/seeker/*/ack"


def all_done(run: str) -> str:
    """Every agent's step report (for the clock owner)."""
    return f"{run_prefix(run)}/clock/done/*"


_PARSE = [
    (re.compile(r"seeker/(\d+)/request"), "request"),
    (re.compile(r"seeker/(\d+)/cells"), "cells"),
    (re.compile(r"seeker/(\d+)/ack"), "ack"),
    (re.compile(r"clock/tick()"), "tick"),
    (re.compile(r"clock/done/(\d+)"), "done"),
    (re.compile(r"vehicle/(\d+)/tx"), "tx"),
    (re.compile(r"vehicle/(\d+)/rx"), "rx"),
    (re.compile(r"sensor/(\d+)"), "sensor"),
    (re.compile(r"report/(\d+)"), "report"),
]


def parse_key(key: str) -> tuple[str, int | None]:
    """``(kind, id)`` of a flysend key; ``id`` is None for the clock tick.

    Raises ``ValueError`` for anything that is not a key of the table above.
    """
    return _parse(key)[1:]


def run_of(key: str) -> str:
    """The run id of a flysend key."""
    return _parse(key)[0]


@lru_cache(maxsize=4096)
def _parse(key: str) -> tuple[str, str, int | None]:
    parts = key.split("/", 2) if isinstance(key, str) else []
    if len(parts) == 3 and parts[0] == PREFIX and _RUN_RE.match(parts[1]):
        for pattern, kind in _PARSE:
            m = pattern.fullmatch(parts[2])
            if m:
                ident = int(m.group(1)) if m.group(1) else None
                return parts[1], kind, ident
    raise ValueError(f"not a flysend key: {key!r}")


@lru_cache(maxsize=4096)
def check_key(key: str) -> str:
    """Return ``key`` if it is a concrete key (publishable), else raise ``ValueError``."""
    chunks = _chunks(key)
    for c in chunks:
        if "*" in c:
            raise ValueError(f"key {key!r} contains a wildcard; publish needs a concrete key")
    return key


def check_keyexpr(keyexpr: str) -> str:
    """Return ``keyexpr`` if it is a subscribable key expression, else raise ``ValueError``.

    Supported: literal chunks, ``*`` and ``**`` as whole chunks (no ``$*``).
    """
    _chunks(keyexpr)
    return keyexpr


def _chunks(keyexpr: str) -> list[str]:
    if not isinstance(keyexpr, str) or not keyexpr:
        raise ValueError(f"key expression {keyexpr!r} is empty or not a string")
    chunks = keyexpr.split("/")
    for c in chunks:
        if not c:
            raise ValueError(f"key expression {keyexpr!r} has an empty chunk")
        if _FORBIDDEN & set(c):
            raise ValueError(f"key expression {keyexpr!r} contains one of '#', '?', '$'")
        if "*" in c and c not in ("*", "**"):
            raise ValueError(f"key expression {keyexpr!r}: '*' must be a whole chunk")
    for a, b in zip(chunks, chunks[1:]):
        if a == "**" and b in ("*", "**"):
            raise ValueError(f"key expression {keyexpr!r} is not canonical ('**/*' is '*/**', '**/**' is '**')")
    return chunks


@lru_cache(maxsize=8192)
def key_matches(keyexpr: str, key: str) -> bool:
    """Whether the concrete ``key`` matches the key expression ``keyexpr``.

    Zenoh semantics: ``*`` matches exactly one chunk, ``**`` zero or more.
    """
    return _match(tuple(_chunks(keyexpr)), tuple(_chunks(key)))


@lru_cache(maxsize=8192)
def _match(pattern: tuple[str, ...], key: tuple[str, ...]) -> bool:
    if not pattern:
        return not key
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return any(_match(rest, key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (head == "*" or head == key[0]) and _match(rest, key[1:])


def subscription_token_key(token: str, keyexpr: str) -> str:
    """Liveliness token announcing one bus subscription to ``keyexpr``.

    The subscribed expression is embedded verbatim, so a publisher finds the
    subscriptions matching its key with :func:`subscription_token_query`.
    """
    if not _TOKEN_RE.match(token):
        raise ValueError(f"token id {token!r} must match [A-Za-z0-9_-]+")
    return f"{TOKEN_PREFIX}/{token}/{check_keyexpr(keyexpr)}"


def subscription_token_query(key: str) -> str:
    """Liveliness key expression whose tokens are subscriptions matching ``key``."""
    return f"{TOKEN_PREFIX}/*/{check_key(key)}"


def token_of(token_key: str) -> str:
    """The token id inside a :func:`subscription_token_key`."""
    prefix = TOKEN_PREFIX + "/"
    if not token_key.startswith(prefix):
        raise ValueError(f"not a subscription token key: {token_key!r}")
    return token_key[len(prefix):].split("/", 1)[0]
