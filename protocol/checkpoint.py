"""Checkpoints of a process's state, so that a killed process can be restarted where it was.

``flysend launch`` gives every child the directory ``OUT/state`` in
:data:`STATE_DIR_ENV`; a process it restarts also gets :data:`RESUME_ENV` = 1.
Each service writes ``<dir>/<name>.pkl`` at the end of every step (before it
reports the step, so that nothing a peer has seen is missing from the file),
each simulated vehicle after every change of its state (before it answers).

A file is a pickle of ``{"format", "name", "state"}`` written to a temporary
file in the same directory and renamed over the old one (``os.replace``), so a
process killed mid-write leaves the previous checkpoint intact (the kernel's page
cache holds what a killed process wrote). Checkpoints are fsynced by default: the
file before the rename and the directory after it, so the previous checkpoint or
the new one survives a crash of the machine, whole (secure by default: the safe
option is on). Today only a restart within the live run reads one, so
``FLYSEND_CHECKPOINT_FSYNC=0`` (no fsync) loses nothing a reader would see; it
saves a lockstep step ~4 fsyncs on its critical path (measured: a 3 kB save 7.4 ms
median with fsync on this machine's ext4, against ~0.1 ms without; a whole
``flysend launch`` of the paper's team 2.2 s against 1.95 s; README, Performance).
Pickles are trusted input here — the files are written by the run's own
processes into its own output directory.
"""
from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from protocol.errors import UserError

STATE_DIR_ENV = "FLYSEND_STATE_DIR"
"""Directory of the run's checkpoints (set by ``flysend launch`` for every child)."""
RESUME_ENV = "FLYSEND_RESUME"
"""Set to 1 in the environment of a restarted process: load the checkpoint first."""
FSYNC_ENV = "FLYSEND_CHECKPOINT_FSYNC"
FSYNC = os.environ.get(FSYNC_ENV, "1") != "0"
"""Checkpoints are fsynced (file, then directory) unless ``$FLYSEND_CHECKPOINT_FSYNC`` is 0."""
FORMAT = 1
VEHICLE_RESUMED_TEXT = "flysend: resumed"
"""A restarted vehicle's STATUSTEXT starts with this (its service reports it to the clock)."""


def save(path: str | os.PathLike, obj: Any) -> int:
    """Pickle ``obj`` to ``path`` atomically (tmp file + ``os.replace``); returns the bytes written."""
    path = Path(path)
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        if FSYNC:
            os.fsync(f.fileno())  # the data on disk before the name points at it
    os.replace(tmp, path)
    if FSYNC:
        fsync_dir(path.parent)  # and the rename itself
    return len(data)


def fsync_dir(directory: str | os.PathLike) -> None:
    """Make a rename in ``directory`` durable (no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def load(path: str | os.PathLike) -> Any | None:
    """The object pickled at ``path``; None when there is no such file.

    A file that does not unpickle raises :class:`UserError` naming it.
    """
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        return None
    try:
        return pickle.loads(data)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise UserError(f"checkpoint {path}: cannot be read ({type(exc).__name__}: {exc})") from None


class Checkpoint:
    """The checkpoint file of one process (``<directory>/<name>.pkl``).

    ``resume``: the process was restarted and should start from :meth:`load`.
    """

    def __init__(self, directory: str | os.PathLike, name: str, *, resume: bool = False) -> None:
        self.directory = Path(directory)
        self.name = name
        self.resume = resume
        self.path = self.directory / f"{name}.pkl"
        self.saves = 0
        self.bytes = 0

    @classmethod
    def from_env(cls, name: str, environ: Mapping[str, str] = os.environ) -> Checkpoint | None:
        """The checkpoint ``flysend launch`` asked for in the environment, or None."""
        directory = environ.get(STATE_DIR_ENV)
        if not directory:
            return None
        return cls(directory, name, resume=environ.get(RESUME_ENV, "") not in ("", "0"))

    def save(self, state: Any) -> None:
        if not self.saves:
            self.directory.mkdir(parents=True, exist_ok=True)
        self.bytes = save(self.path, {"format": FORMAT, "name": self.name, "state": state})
        self.saves += 1

    def load(self) -> Any | None:
        """The saved state, or None when nothing was saved yet."""
        obj = load(self.path)
        if obj is None:
            return None
        if not isinstance(obj, dict) or obj.get("format") != FORMAT or obj.get("name") != self.name:
            raise UserError(f"checkpoint {self.path}: not a format-{FORMAT} checkpoint of {self.name}")
        return obj["state"]


def clear(directory: str | os.PathLike) -> None:
    """Remove the checkpoints of an earlier run from ``directory`` (a new run starts clean)."""
    d = Path(directory)
    if not d.is_dir():
        return
    for p in d.iterdir():
        if p.suffix in (".pkl", ".tmp") and p.is_file():
            p.unlink()
