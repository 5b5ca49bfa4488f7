"""The flysend MAVLink 2 dialect: reproducible bindings, no id collisions."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from protocol import codec as codec_mod
from protocol import dialect as dialect_pkg
from protocol.dialect import flysend
from protocol.dialect.generate import MODULE, XML, generate, standard_xml_dir

FLYSEND_NAMES = {
    "FLYSEND_PATH_REQUEST",
    "FLYSEND_MAP_CELLS",
    "FLYSEND_SENSOR_PATCH",
    "FLYSEND_STEP",
    "FLYSEND_STEP_DONE",
    "FLYSEND_CELLS_ACK",
}


def include_graph(root: Path) -> list[Path]:
    """Every XML reachable from ``root`` through <include> (resolved like mavgen)."""
    seen: list[Path] = []
    todo = [root.resolve()]
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.append(path)
        for inc in ET.parse(path).getroot().iter("include"):
            todo.append((path.parent / inc.text.strip()).resolve())
    return seen


def message_ids(path: Path) -> dict[int, str]:
    return {int(m.get("id")): m.get("name") for m in ET.parse(path).getroot().iter("message")}


def flysend_ids() -> dict[int, str]:
    return message_ids(XML)


def test_bindings_regenerate_byte_for_byte(tmp_path):
    out = generate(tmp_path / "flysend_v20.py")
    assert out.read_bytes() == MODULE.read_bytes(), "run: python -m protocol.dialect.generate"


def test_generated_module_is_mavlink2_and_not_path_dependent():
    text = MODULE.read_text(encoding="utf-8")
    assert flysend.WIRE_PROTOCOL_VERSION == "2.0"
    assert flysend.DIALECT == "flysend"
    assert "/tmp" not in text and "flysend-mavgen-" not in text


def test_dialect_defines_the_six_messages_with_constants_matching_the_codec():
    ids = flysend_ids()
    assert set(ids.values()) == FLYSEND_NAMES
    by_name = {v: k for k, v in ids.items()}
    assert codec_mod.MSG_ID_PATH_REQUEST == by_name["FLYSEND_PATH_REQUEST"] == dialect_pkg.MSG_ID_PATH_REQUEST
    assert codec_mod.MSG_ID_MAP_CELLS == by_name["FLYSEND_MAP_CELLS"] == dialect_pkg.MSG_ID_MAP_CELLS
    assert codec_mod.MSG_ID_SENSOR_PATCH == by_name["FLYSEND_SENSOR_PATCH"] == dialect_pkg.MSG_ID_SENSOR_PATCH
    assert codec_mod.MSG_ID_STEP == by_name["FLYSEND_STEP"] == dialect_pkg.MSG_ID_STEP
    assert codec_mod.MSG_ID_STEP_DONE == by_name["FLYSEND_STEP_DONE"] == dialect_pkg.MSG_ID_STEP_DONE
    assert codec_mod.MSG_ID_CELLS_ACK == by_name["FLYSEND_CELLS_ACK"] == dialect_pkg.MSG_ID_CELLS_ACK
    for msgid in ids:
        assert msgid in flysend.mavlink_map
    # the bindings also carry common.xml
    assert flysend.MAVLINK_MSG_ID_HEARTBEAT == 0 and 0 in flysend.mavlink_map


@pytest.mark.parametrize("root", ["common.xml", "ardupilotmega.xml", "all.xml"])
def test_no_message_id_or_name_collides_with_the_include_graph(root):
    files = include_graph(standard_xml_dir() / root)
    assert len(files) > 1
    ours = flysend_ids()
    for path in files:
        theirs = message_ids(path)
        clash = set(ours) & set(theirs)
        assert not clash, f"{path.name} already uses ids {sorted(clash)}"
        assert not FLYSEND_NAMES & set(theirs.values()), path.name


def test_ardupilotmega_graph_reaches_the_known_dialect_ranges():
    names = {p.name for p in include_graph(standard_xml_dir() / "ardupilotmega.xml")}
    assert {"common.xml", "icarous.xml", "cubepilot.xml", "csAirLink.xml"} <= names


def test_no_collision_with_any_shipped_xml():
    ours = set(flysend_ids())
    for path in sorted(standard_xml_dir().glob("*.xml")):
        if path.name == "flysend.xml":  # our own, where `flysend dialect --install` copies it
            continue
        assert not ours & set(message_ids(path)), path.name


def test_every_payload_fits_255_bytes_and_arrays_sit_last_on_the_wire():
    for msgid in flysend_ids():
        cls = flysend.mavlink_map[msgid]
        assert cls.unpacker.size <= 255, cls.msgname
        # MAVLink 2 trims trailing zero bytes: the arrays must come last on the
        # wire so short arrays cost little.
        order = cls.ordered_fieldnames
        array_names = [n for n, a in zip(cls.fieldnames, cls.array_lengths) if a]
        if array_names:
            assert order[-len(array_names):] == [n for n in order if n in array_names], cls.msgname


def test_generate_command_writes_the_module(tmp_path, capsys):
    from protocol.dialect.generate import main

    out = tmp_path / "sub" / "bindings.py"
    assert main(["--output", str(out)]) == 0
    assert out.read_bytes() == MODULE.read_bytes()
    assert "wrote" in capsys.readouterr().err


def test_generate_reports_a_broken_xml(tmp_path):
    bad = tmp_path / "flysend.xml"
    bad.write_text(XML.read_text().replace('name="seeker"', 'name="class"', 1))
    with pytest.raises(RuntimeError, match="mavgen failed"):
        generate(tmp_path / "out.py", xml=bad)
