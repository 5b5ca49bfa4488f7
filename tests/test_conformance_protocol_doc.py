"""docs/protocol.md §4 says what protocol/dialect/flysend.xml says: every flysend message, its id, its
fields in the XML's order with their types and array lengths, which are extensions, and the values
of its enums. (The document is the specification others implement from: a dialect change that it
does not follow, like the path request's pos_x/pos_y, breaks every agent written from it.)"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = (ROOT / "docs" / "protocol.md").read_text()
XML = ET.parse(ROOT / "protocol" / "dialect" / "flysend.xml").getroot()


def doc_messages() -> dict[str, tuple[int, list[tuple[str, str, str]]]]:
    """name -> (id, [(field, type, meaning)]) from the ``### 4.x NAME (id)`` sections."""
    out = {}
    for m in re.finditer(r"^### 4\.\d+ (FLYSEND_\w+) \((\d+)\)[^\n]*\n(.*?)(?=^#|\Z)", DOC, re.S | re.M):
        rows = []
        for line in m.group(3).splitlines():
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if len(cells) != 3 or cells[0] in ("field", "---"):
                continue
            for name in cells[0].split(","):
                rows.append((name.strip(), cells[1], cells[2]))
        out[m.group(1)] = (int(m.group(2)), rows)
    return out


def xml_messages() -> dict[str, tuple[int, list[tuple[str, str, bool, str | None]]]]:
    """name -> (id, [(field, type without _t, is extension, enum)])."""
    out = {}
    for msg in XML.iter("message"):
        fields, ext = [], False
        for el in msg:
            if el.tag == "extensions":
                ext = True
            elif el.tag == "field":
                fields.append((el.get("name"), el.get("type").replace("_t", ""), ext, el.get("enum")))
        out[msg.get("name")] = (int(msg.get("id")), fields)
    return out


def test_every_message_is_specified_with_its_id():
    doc, xml = doc_messages(), xml_messages()
    assert sorted(doc) == sorted(xml)
    assert {n: i for n, (i, _) in doc.items()} == {n: i for n, (i, _) in xml.items()}


def test_fields_types_array_lengths_and_extensions_match_the_xml():
    doc, xml = doc_messages(), xml_messages()
    for name, (_, fields) in xml.items():
        rows = doc[name][1]
        assert [r[0] for r in rows] == [f[0] for f in fields], name
        for (field, dtype, meaning), (_, xtype, ext, enum) in zip(rows, fields):
            words = dtype.split()
            assert words[0] == xtype, (name, field, dtype, xtype)
            assert words[1:] == ([enum] if enum else []), (name, field, dtype, enum)
            assert ("extension" in meaning) == ext, (name, field, meaning)
        # A "≤ N" bound on a frame's count is its arrays' length.
        arrays = {int(t.split("[")[1].rstrip("]")) for _, t, _, _ in fields if "[" in t}
        for field, _, meaning in rows:
            if field == "count" and "≤" in meaning:
                assert {int(re.search(r"≤ (\d+)", meaning).group(1))} == arrays, (name, meaning)


def test_enum_values_match_the_xml():
    doc = {f: meaning for _, rows in doc_messages().values() for f, _, meaning in rows}
    users = {f[3]: f[0] for _, fields in xml_messages().values() for f in fields if f[3]}
    for enum in XML.iter("enum"):
        prefix = enum.get("name") + "_"
        want = {int(e.get("value")): e.get("name").removeprefix(prefix) for e in enum.iter("entry")}
        got = {int(v): n for v, n in re.findall(r"(?:^|; |, )(\d+) ([A-Z_]+)", doc[users[enum.get("name")]])}
        assert got == want, enum.get("name")
