"""The TwinCAT 3 project files around the sources, and the executor building what they list."""

from __future__ import annotations

import re
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path, PureWindowsPath

import pytest

from plc_mock.st import StCompileError, load_project
from plc_mock.st.plcproj import SOURCE_SUFFIXES
from tools import REPO

TWINCAT_ST = REPO / "twincat_st"
PLC_FOLDER = TWINCAT_ST / "CDPR"
PLCPROJ = PLC_FOLDER / "CDPR.plcproj"
MSBUILD = "{http://schemas.microsoft.com/developer/msbuild/2003}"
XML_FILES = sorted(p for p in TWINCAT_ST.rglob("*")
                   if p.suffix in (".plcproj", ".tsproj", ".xti", ".TcTTO", *SOURCE_SUFFIXES))
GUID = re.compile(r"\{[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-"
                  r"[0-9a-fA-F]{12}\}")


def _compile_items() -> list[str]:
    root = ET.parse(PLCPROJ).getroot()
    return [item.get("Include") for item in root.iter(f"{MSBUILD}Compile")]


@pytest.mark.parametrize("path", XML_FILES, ids=[p.name for p in XML_FILES])
def test_every_project_file_is_well_formed_xml(path):
    ET.parse(path)


def test_plcproj_lists_every_source_once_as_code():
    root = ET.parse(PLCPROJ).getroot()
    items = list(root.iter(f"{MSBUILD}Compile"))
    listed = [PLC_FOLDER.joinpath(*PureWindowsPath(i.get("Include")).parts) for i in items]
    on_disk = sorted(p for p in PLC_FOLDER.rglob("*") if p.suffix in SOURCE_SUFFIXES)
    assert sorted(p for p in listed if p.suffix in SOURCE_SUFFIXES) == on_disk
    assert PLC_FOLDER / "PlcTask.TcTTO" in listed
    assert len(set(listed)) == len(listed)
    assert all(i.findtext(f"{MSBUILD}SubType") == "Code" for i in items)
    folders = {f.get("Include") for f in root.iter(f"{MSBUILD}Folder")}
    assert folders == {p.parent.name for p in on_disk}


def test_plcproj_references_the_four_libraries():
    root = ET.parse(PLCPROJ).getroot()
    references = {r.get("Include"): r.findtext(f"{MSBUILD}DefaultResolution")
                  for r in root.iter(f"{MSBUILD}PlaceholderReference")}
    assert references == {
        "Tc2_Standard": "Tc2_Standard, * (Beckhoff Automation GmbH)",
        "Tc2_System": "Tc2_System, * (Beckhoff Automation GmbH)",
        "Tc2_MC2": "Tc2_MC2, * (Beckhoff Automation GmbH)",
        "TcUnit": "TcUnit, * (www.tcunit.org)",
    }


def test_the_task_runs_main_every_10_ms(project):
    task = ET.parse(PLC_FOLDER / "PlcTask.TcTTO").getroot().find("Task")
    assert task.findtext("CycleTime") == "10000"          # µs
    assert [c.findtext("Name") for c in task.iter("PouCall")] == ["MAIN"]
    # the executor read the same file
    assert [(t.name, t.cycle_us, t.calls) for t in project.tasks] == \
        [("PlcTask", 10000, ("MAIN",))]
    # the system manager's task of the same name: 100 ns units
    tsproj_task = ET.parse(TWINCAT_ST / "CDPR.tsproj").getroot().find(".//Tasks/Task")
    assert tsproj_task.findtext("Name") == "PlcTask"
    assert int(tsproj_task.get("CycleTime")) * 100 == 10_000_000   # ns


def test_tsproj_names_the_plc_project_and_four_scaled_axes():
    toolpath = (PLC_FOLDER / "POUs" / "FB_CdprToolpath.TcPOU").read_text()
    toolpath_limits = [float(re.search(rf"{name} : LREAL := ([0-9.]+);", toolpath).group(1))
                       for name in ("fMinCable", "fMaxCable")]
    tsproj = ET.parse(TWINCAT_ST / "CDPR.tsproj").getroot()
    plc = tsproj.find(".//Plc/Project")
    assert Path(*PureWindowsPath(plc.get("PrjFilePath")).parts) == Path("CDPR/CDPR.plcproj")
    assert plc.get("GUID") == ET.parse(PLCPROJ).getroot().findtext(f".//{MSBUILD}ProjectGuid")
    nc = ET.parse(TWINCAT_ST / "_Config/NC/NC.xti").getroot()
    files = [a.get("File") for a in nc.iter("Axis")]
    assert len(files) == 4
    for number, name in enumerate(files, start=1):
        axis = ET.parse(TWINCAT_ST / "_Config/NC/Axes" / name).getroot().find("Axis")
        assert axis.get("Id") == str(number)
        enc = axis.find("Encoder/EncPara")
        mm_per_increment = float(enc.get("ScaleFactorNumerator")) / \
            float(enc.get("ScaleFactorDenominator"))
        assert mm_per_increment == pytest.approx(2 * 3.141592653589793 * 45 / 2**20)
        low, high = enc.find("SoftEndMinControl"), enc.find("SoftEndMaxControl")
        assert low.get("Enable") == high.get("Enable") == "true"
        assert float(low.get("Range")) < 1180.7 < float(high.get("Range"))   # stop 1 inside
        # The NC's limits are the backstop: outside the toolpath's own cable limits.
        assert float(low.get("Range")) < toolpath_limits[0]
        assert toolpath_limits[1] < float(high.get("Range"))
        lag = axis.find("Controller/CtrPara/PosDiffControl")
        assert lag.get("Enable") == "true" and float(lag.get("Range")) > 0
        window = axis.find("AxisPara/TargetPosControl")
        assert window.get("Enable") == "true" and float(window.get("Range")) > 0


def test_project_guids_are_unique():
    """Every object has its own GUID; the only repeats are one file naming another."""
    plcproj_guid = ET.parse(PLCPROJ).getroot().findtext(f".//{MSBUILD}ProjectGuid").lower()
    tsproj_guid = ET.parse(TWINCAT_ST / "CDPR.tsproj").getroot().find("Project").get(
        "ProjectGUID").lower()
    found = [plcproj_guid]   # the .plcproj's other GUIDs are TwinCAT's fixed type ids
    for path in [p for p in XML_FILES if p.suffix != ".plcproj"] + [TWINCAT_ST / "CDPR.sln"]:
        found += sorted({g.lower() for g in GUID.findall(path.read_text(encoding="utf-8"))})
    counts = {g: found.count(g) for g in found}
    assert counts.pop(plcproj_guid) == 2     # and the .tsproj's <Plc><Project GUID>
    assert counts.pop(tsproj_guid) == 2      # and the .sln's project entry
    assert all(n == 1 for n in counts.values()), {g: n for g, n in counts.items() if n > 1}


# --- the executor refuses a project that does not match its files ---------------------------
@pytest.fixture
def copy(tmp_path) -> Path:
    target = tmp_path / "twincat_st"
    shutil.copytree(TWINCAT_ST, target)
    return target


def _refusal(root: Path) -> str:
    with pytest.raises(StCompileError) as caught:
        load_project(root)
    return str(caught.value)


def test_a_source_the_project_does_not_list_is_refused(copy):
    stray = copy / "CDPR/POUs/FB_Stray.TcPOU"
    shutil.copy(copy / "CDPR/POUs/F_CableLength.TcPOU", stray)
    assert _refusal(copy) == ("twincat_st/CDPR/POUs/FB_Stray.TcPOU:1: not a Compile item of "
                              "twincat_st/CDPR/CDPR.plcproj (XAE would not build it): add it "
                              "to the project or delete it")


def test_a_listed_file_that_is_missing_is_refused(copy):
    (copy / "CDPR/POUs/F_CableLength.TcPOU").unlink()
    text = (copy / "CDPR/CDPR.plcproj").read_text()
    line = text[:text.index('Include="POUs\\F_CableLength.TcPOU"')].count("\n") + 1
    assert _refusal(copy) == (f"twincat_st/CDPR/CDPR.plcproj:{line}: Compile item "
                              "POUs\\F_CableLength.TcPOU: no such file "
                              "(twincat_st/CDPR/POUs/F_CableLength.TcPOU)")


def test_a_task_calling_no_program_is_refused(copy):
    task = copy / "CDPR/PlcTask.TcTTO"
    task.write_text(task.read_text().replace("<Name>MAIN</Name>", "<Name>MAINX</Name>"))
    assert _refusal(copy) == ("twincat_st/CDPR/PlcTask.TcTTO:1: task PlcTask calls MAINX, "
                              "which is not a PROGRAM of the project")


def test_a_broken_plcproj_is_refused_with_its_line(copy):
    plcproj = copy / "CDPR/CDPR.plcproj"
    lines = plcproj.read_text().splitlines()
    lines[5] = lines[5].replace("</ProjectGuid>", "")
    plcproj.write_text("\n".join(lines) + "\n")
    assert re.match(r"twincat_st/CDPR/CDPR\.plcproj:\d+: not well-formed XML: ",
                    _refusal(copy))


def test_a_folder_without_a_plcproj_is_refused(copy):
    (copy / "CDPR/CDPR.plcproj").unlink()
    assert _refusal(copy).endswith(": no .plcproj below this folder (the executor builds what "
                                   "a TwinCAT PLC project lists)")


def test_the_plcproj_itself_may_be_given(copy):
    project = load_project(copy / "CDPR/CDPR.plcproj")
    assert [p.name for p in project.files] == [
        PureWindowsPath(i).name for i in _compile_items() if not i.endswith(".TcTTO")]
