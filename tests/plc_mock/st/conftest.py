"""Shared fixtures: the project in twincat_st/ is parsed and compiled once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from plc_mock.st import load_project
from tools import REPO

TWINCAT_ST = REPO / "twincat_st"


@pytest.fixture(scope="session")
def project():
    return load_project(TWINCAT_ST)


#: One POU file in TwinCAT's XML (for projects written by a test).
XML_POU = """<?xml version="1.0" encoding="utf-8"?>
<TcPlcObject Version="1.1.0.1" ProductVersion="3.1.4024.12">
  <POU Name="{name}" Id="{{00000000-0000-0000-0000-000000000001}}" SpecialFunc="None">
    <Declaration><![CDATA[{decl}]]></Declaration>
    <Implementation>
      <ST><![CDATA[{impl}]]></ST>
    </Implementation>
  </POU>
</TcPlcObject>
"""


def write_plcproj(folder: Path, name: str = "P") -> Path:
    """A minimal .plcproj listing every source in ``folder`` (for projects written by a test)."""
    includes = ["\\".join(p.relative_to(folder).parts) for p in sorted(folder.rglob("*"))
                if p.suffix in (".TcDUT", ".TcGVL", ".TcPOU")]
    items = "".join(f'    <Compile Include="{i}">\n      <SubType>Code</SubType>\n'
                    "    </Compile>\n" for i in includes)
    path = folder / f"{name}.plcproj"
    path.write_text('<?xml version="1.0" encoding="utf-8"?>\n<Project DefaultTargets="Build" '
                    'xmlns="http://schemas.microsoft.com/developer/msbuild/2003">\n'
                    f"  <ItemGroup>\n{items}  </ItemGroup>\n</Project>\n", encoding="utf-8")
    return path
