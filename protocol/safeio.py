"""Reading input files that may be hostile or mistaken: regular files only, a byte cap, safe YAML.

A path given on the command line or named by a config can be a directory, a FIFO
(reading blocks forever), a symlink to ``/dev/zero`` (reading never ends), a file of
gigabytes, or a YAML "billion laughs" (a few hundred bytes whose aliases expand to
gigabytes). Everything here fails fast with an ``OSError``-free, one-line reason.
"""
from __future__ import annotations

import os
import stat
from pathlib import Path

import yaml

MAX_CONFIG_BYTES = 1 << 20
"""Scenario configs and map YAML files are a few hundred bytes; 1 MiB is far beyond any real one."""
MAX_IMAGE_BYTES = 256 << 20
"""Map images: a 16-bit 10000 x 10000 PGM is 200 MB; nothing larger is read."""
MAX_YAML_NODES = 100_000
"""Nodes of a YAML document counted as if every alias were copied out: a hand-written config has
hundreds; an alias bomb of a few hundred bytes has billions (and hangs whoever walks it)."""


class InputFileError(Exception):
    """Why a file cannot be read (one line, without the path: the caller names the file)."""


def read_regular_file(path: str | os.PathLike, max_bytes: int) -> bytes:
    """The bytes of ``path`` if it is a regular file (after symlinks) of at most ``max_bytes``.

    Raises :class:`InputFileError` for a missing file, a directory, a device, a FIFO or a
    socket (checked before opening, and again on the opened descriptor), and for a file
    larger than ``max_bytes`` (never reading more than ``max_bytes + 1`` bytes).
    """
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise InputFileError("does not exist") from None
    except OSError as exc:
        raise InputFileError(exc.strerror or str(exc)) from None
    if stat.S_ISDIR(st.st_mode):
        raise InputFileError("is a directory, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise InputFileError("is not a regular file (a device, FIFO or socket)")
    if st.st_size > max_bytes:
        raise InputFileError(f"is {st.st_size} bytes, more than the {max_bytes} bytes allowed")
    try:
        # O_NONBLOCK: should the path have been swapped for a FIFO since stat(), open does not block.
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise InputFileError(exc.strerror or str(exc)) from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise InputFileError("is not a regular file (a device, FIFO or socket)")
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise InputFileError(f"is more than the {max_bytes} bytes allowed")
    return data


def read_text_file(path: str | os.PathLike, max_bytes: int = MAX_CONFIG_BYTES) -> str:
    """:func:`read_regular_file` decoded as UTF-8 (InputFileError when it is not UTF-8 text)."""
    data = read_regular_file(path, max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputFileError(f"is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})") from None


def _expanded_size(node, memo: dict[int, int], depth: int = 0) -> int:
    if id(node) in memo:
        return memo[id(node)]
    if depth > 100:
        raise yaml.YAMLError("YAML nested more than 100 levels deep: refused")
    memo[id(node)] = 1  # a (self-)recursive alias counts once while being measured
    n = 1
    if isinstance(node, yaml.SequenceNode):
        n += sum(_expanded_size(c, memo, depth + 1) for c in node.value)
    elif isinstance(node, yaml.MappingNode):
        n += sum(_expanded_size(k, memo, depth + 1) + _expanded_size(v, memo, depth + 1) for k, v in node.value)
    memo[id(node)] = min(n, MAX_YAML_NODES + 1)
    return memo[id(node)]


def safe_load_yaml(text: str):
    """``yaml.safe_load``, refusing a document whose aliases expand to more than MAX_YAML_NODES nodes."""
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        if _expanded_size(node, {}) > MAX_YAML_NODES:
            raise yaml.YAMLError(f"more than {MAX_YAML_NODES} values once its aliases (*name) are expanded: "
                                 "refused (an alias bomb?)")
        return loader.construct_document(node)
    finally:
        loader.dispose()


def short_repr(value: object, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for error messages about arbitrary input."""
    if isinstance(value, (list, tuple, dict, set)) and len(value) > 20:
        return f"a {type(value).__name__} of {len(value)} items"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
