"""The files in twincat_st/ are what TwinCAT 3 writes, and each one parses with blark."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import pytest

from plc_mock.st.project import SOURCE_SUFFIXES, _parse_cached
from tools import REPO

TWINCAT_ST = REPO / "twincat_st"
FILES = sorted(p for p in TWINCAT_ST.rglob("*") if p.suffix in SOURCE_SUFFIXES)
GUID = re.compile(r"^\{[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}\}$")
KIND = {".TcPOU": "POU", ".TcGVL": "GVL", ".TcDUT": "DUT"}


def test_there_are_sources_tests_and_no_strays():
    names = {p.stem for p in FILES}
    assert {"MAIN", "FB_AnomalyGate", "FB_TorqueSampler", "FB_CdprToolpath", "GVL_CDPR",
            "ST_TorqueSample", "ST_GatewayStatus", "E_DetectorState", "E_GateReason"} <= names
    assert all(p.parent.name == "Tests" for p in FILES if p.stem.endswith("_Test"))


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_file_is_twincat_xml_and_parses_with_blark(path):
    root = ET.parse(path).getroot()
    assert root.tag == "TcPlcObject" and root.get("Version") == "1.1.0.1"
    assert root.get("ProductVersion", "").startswith("3.1.4024.")
    objects = list(root)
    assert len(objects) == 1, "one POU/GVL/DUT per file"
    obj = objects[0]
    assert obj.tag == KIND[path.suffix] and obj.get("Name") == path.stem
    assert GUID.match(obj.get("Id", ""))
    if obj.tag == "POU":
        assert obj.get("SpecialFunc") == "None"
        assert obj.find("Implementation/ST") is not None
    # blark's parse (cached by file content, so this is the parser's own result).
    items = _parse_cached(path, path.name)
    assert items and all(parts for _identifier, parts in items)


def test_object_ids_are_unique():
    ids = [list(ET.parse(p).getroot())[0].get("Id") for p in FILES]
    methods = [m.get("Id") for p in FILES for m in ET.parse(p).getroot().iter("Method")]
    assert len(set(ids + methods)) == len(ids + methods)
