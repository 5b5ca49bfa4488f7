"""``flysend dialect``: the flysend MAVLink dialect for pymavlink's tools (mavutil, mavlogdump, MAVProxy, MAVExplorer).

``flysend dialect`` prints where the dialect's XML and generated module are and the
commands that use it; ``flysend dialect --install`` copies them into the pymavlink that
this Python imports, under the name ``flysend``:

* ``pymavlink/dialects/v20/flysend.xml`` and ``flysend.py`` (the MAVLink 2 module),
* ``pymavlink/dialects/v10/flysend.py``, the same module: mavutil imports a dialect from
  ``v10`` until it has seen a MAVLink 2 frame, and the flysend ids (54000-54005) do not
  exist in MAVLink 1, so no ``v10`` module can be generated; a MAVLink 2 module reads both.

Then ``mavutil.mavlink_connection(path, dialect="flysend")``, ``mavlogdump.py --dialect
flysend``, ``mavproxy.py --dialect=flysend`` and ``MAVLINK_DIALECT=flysend MAVExplorer.py``
decode FLYSEND_* messages by name. ``--dir`` installs into another pymavlink ``dialects``
directory (e.g. the one of a MAVProxy in another environment).
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from protocol.errors import UserError

NAME = "flysend"


def pymavlink_dialects_dir() -> Path:
    import pymavlink

    return Path(pymavlink.__file__).resolve().parent / "dialects"


def install(dialects: Path) -> list[Path]:
    """Copy the XML and the generated module into ``dialects/v20`` (and the module into ``v10``)."""
    from protocol.dialect.generate import MODULE, XML

    v20, v10 = dialects / "v20", dialects / "v10"
    if not v20.is_dir():
        raise UserError(f"--dir: {dialects} is not a pymavlink dialects directory (no v20/ in it)")
    v10.mkdir(exist_ok=True)
    out = []
    try:
        for src, dst in ((XML, v20 / f"{NAME}.xml"), (MODULE, v20 / f"{NAME}.py"), (MODULE, v10 / f"{NAME}.py")):
            shutil.copyfile(src, dst)
            out.append(dst)
    except OSError as exc:
        raise UserError(f"cannot install the dialect into {dialects}: {exc.strerror or exc}") from None
    return out


def cmd_dialect(args: argparse.Namespace) -> int:
    from protocol.dialect.generate import MODULE, XML

    dialects = Path(args.dir) if args.dir else pymavlink_dialects_dir()
    if args.install:
        for path in install(dialects):
            print(f"installed {path}")
    else:
        print(f"dialect XML: {XML}")
        print(f"generated pymavlink module: {MODULE}")
        installed = (dialects / "v20" / f"{NAME}.py").exists()
        print(f"pymavlink dialects: {dialects} ({'installed' if installed else 'not installed: flysend dialect --install'})")
    print("use it with: mavlogdump.py --dialect flysend FILE.tlog | mavproxy.py --dialect=flysend ... | "
          "MAVLINK_DIALECT=flysend MAVExplorer.py FILE.tlog | mavutil.mavlink_connection(FILE, dialect='flysend')")
    return 0


def register(sub) -> None:
    p = sub.add_parser("dialect", help="the flysend MAVLink dialect for pymavlink, mavlogdump, MAVProxy, MAVExplorer",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--install", action="store_true",
                   help="copy the dialect into pymavlink's dialects directory as 'flysend'")
    p.add_argument("--dir", metavar="DIALECTS", help="a pymavlink dialects directory (default: this Python's)")
    p.set_defaults(func=cmd_dialect)
