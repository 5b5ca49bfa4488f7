"""Regenerate the flysend MAVLink 2 bindings from ``flysend.xml``.

``python -m protocol.dialect.generate`` rewrites ``flysend_v20.py`` beside this
file; ``--output PATH`` writes elsewhere (the reproducibility test uses that).

``flysend.xml`` includes ``common.xml``. We do not keep a copy of the standard
XMLs: pymavlink's wheel ships them in ``pymavlink/dialects/v20/``, and mavgen
resolves an ``<include>`` relative to the including file, so generation runs in
a temporary directory holding our XML beside symlinks to the wheel's XMLs.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
XML = HERE / "flysend.xml"
MODULE = HERE / "flysend_v20.py"


def standard_xml_dir() -> Path:
    """The directory of MAVLink 2 XML definitions shipped inside pymavlink."""
    import pymavlink

    return Path(pymavlink.__file__).resolve().parent / "dialects" / "v20"


def generate(output: Path = MODULE, xml: Path = XML) -> Path:
    """Run mavgen (MAVLink 2.0, Python3, validated) on ``xml``; write ``output``."""
    from pymavlink.generator import mavgen

    std = standard_xml_dir()
    with tempfile.TemporaryDirectory(prefix="flysend-mavgen-") as tmp:
        tmpdir = Path(tmp)
        for std_xml in std.glob("*.xml"):
            if std_xml.name != xml.name:
                os.symlink(std_xml, tmpdir / std_xml.name)
        shutil.copyfile(xml, tmpdir / xml.name)
        # mavgen names the dialect (DIALECT = ...) after the output's basename.
        out = tmpdir / (xml.stem + ".py")
        opts = mavgen.Opts(str(out), wire_protocol="2.0", language="Python3", validate=True)
        log = io.StringIO()
        try:
            with contextlib.redirect_stdout(log):
                ok = mavgen.mavgen(opts, [str(tmpdir / xml.name)])
        except SystemExit as exc:  # mavgen calls exit() on some XML errors
            raise RuntimeError(f"mavgen failed on {xml}: {log.getvalue().strip()}") from exc
        if not ok or not out.exists():
            raise RuntimeError(f"mavgen failed on {xml}: {log.getvalue().strip()}")
        output = Path(output)
        output.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out, output)
    return output


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=MODULE, help="where to write the module")
    args = parser.parse_args(argv)
    path = generate(args.output)
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
