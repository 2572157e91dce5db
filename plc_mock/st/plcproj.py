"""Reading a TwinCAT 3 PLC project file (``.plcproj``) and its task files (``.TcTTO``).

The ``.plcproj`` is an MSBuild file. Its ``Compile`` items are what XAE builds.
The executor compiles exactly those items, so the mock runs what the controller
runs. A source file on disk that the project does not list, or a listed file
that is missing, is refused: either would make the two builds differ.

Errors are :class:`StCompileError` with ``file:line: reason`` (line 1 when the
file as a whole is at fault).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path, PureWindowsPath

from .errors import StCompileError

__all__ = ["SOURCE_SUFFIXES", "TASK_SUFFIX", "PlcProjectFile", "PlcTask", "find_plcproj",
           "read_plcproj"]

SOURCE_SUFFIXES = (".TcDUT", ".TcGVL", ".TcPOU")
TASK_SUFFIX = ".TcTTO"
_MSBUILD = "{http://schemas.microsoft.com/developer/msbuild/2003}"


@dataclass(frozen=True)
class PlcTask:
    """One ``.TcTTO``: the task's name, cycle time (µs, as the file says) and the POUs it calls."""

    name: str
    cycle_us: int
    calls: tuple[str, ...]
    file: Path


@dataclass(frozen=True)
class PlcProjectFile:
    """What a ``.plcproj`` lists: ST sources (in project order), tasks, library placeholders."""

    path: Path
    sources: tuple[Path, ...]
    tasks: tuple[PlcTask, ...]
    references: dict[str, str]       # placeholder name -> DefaultResolution


def find_plcproj(root: Path) -> Path:
    """The one ``.plcproj`` at or below ``root`` (``root`` may be the file itself)."""
    if root.is_file():
        if root.suffix != ".plcproj":
            raise StCompileError(f"{root}:1: not a .plcproj file")
        return root
    if not root.is_dir():
        raise StCompileError(f"{root}:1: no such folder")
    found = sorted(root.rglob("*.plcproj"))
    if not found:
        raise StCompileError(f"{root}:1: no .plcproj below this folder (the executor builds "
                             "what a TwinCAT PLC project lists)")
    if len(found) > 1:
        names = ", ".join(str(p.relative_to(root)) for p in found)
        raise StCompileError(f"{root}:1: {len(found)} .plcproj files ({names}); give one")
    return found[0]


def _parse_xml(path: Path, shown: str) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        line = exc.position[0] if getattr(exc, "position", None) else 1
        raise StCompileError(f"{shown}:{line}: not well-formed XML: {exc}") from None
    except OSError as exc:
        raise StCompileError(f"{shown}:1: cannot read: {exc.strerror or exc}") from None


def _line_of(text: str, needle: str) -> int:
    """1-based line of the first ``needle`` in ``text`` (ElementTree keeps no line numbers)."""
    at = text.find(needle)
    return text.count("\n", 0, at) + 1 if at >= 0 else 1


def read_plcproj(plcproj: Path, shown_base: Path) -> PlcProjectFile:
    """Read ``plcproj`` and check it against the files on disk.

    ``shown_base`` is the folder error messages name files relative to.
    """
    def shown(path: Path) -> str:
        try:
            return str(path.relative_to(shown_base))
        except ValueError:
            return str(path)

    me = shown(plcproj)
    root = _parse_xml(plcproj, me)
    if root.tag != f"{_MSBUILD}Project":
        raise StCompileError(f"{me}:1: root element is {root.tag}, not an MSBuild <Project>")
    text = plcproj.read_text(encoding="utf-8-sig", errors="replace")
    folder = plcproj.parent
    sources: list[Path] = []
    tasks: list[PlcTask] = []
    seen: set[str] = set()
    for item in root.iter(f"{_MSBUILD}Compile"):
        include = item.get("Include") or ""
        line = _line_of(text, f'Include="{include}"')
        if not include:
            raise StCompileError(f"{me}:{line}: Compile item without Include")
        if include.lower() in seen:
            raise StCompileError(f"{me}:{line}: Compile item {include} is listed twice")
        seen.add(include.lower())
        # MSBuild paths use backslashes; they are relative to the .plcproj's folder.
        path = folder.joinpath(*PureWindowsPath(include).parts)
        if not path.is_file():
            raise StCompileError(f"{me}:{line}: Compile item {include}: no such file "
                                 f"({shown(path)})")
        if path.suffix in SOURCE_SUFFIXES:
            sources.append(path)
        elif path.suffix == TASK_SUFFIX:
            tasks.append(_read_task(path, shown(path)))
        else:
            raise StCompileError(f"{me}:{line}: Compile item {include}: the executor does not "
                                 f"support {path.suffix} objects")
    listed = set(sources)
    for path in sorted(p for p in folder.rglob("*") if p.suffix in SOURCE_SUFFIXES):
        if path not in listed:
            raise StCompileError(f"{shown(path)}:1: not a Compile item of {me} (XAE would not "
                                 "build it): add it to the project or delete it")
    if not sources:
        raise StCompileError(f"{me}:1: lists no {', '.join(SOURCE_SUFFIXES)} files")
    references = {}
    for ref in root.iter(f"{_MSBUILD}PlaceholderReference"):
        resolution = ref.find(f"{_MSBUILD}DefaultResolution")
        references[ref.get("Include") or ""] = (resolution.text or "").strip() \
            if resolution is not None else ""
    return PlcProjectFile(plcproj, tuple(sources), tuple(tasks), references)


_DIGITS = re.compile(r"^\s*\d+\s*$")


def _read_task(path: Path, shown: str) -> PlcTask:
    root = _parse_xml(path, shown)
    task = root.find("Task")
    if root.tag != "TcPlcObject" or task is None:
        raise StCompileError(f"{shown}:1: not a TwinCAT task object (<TcPlcObject><Task>)")
    text = path.read_text(encoding="utf-8-sig", errors="replace")
    cycle = task.findtext("CycleTime")
    if cycle is None or not _DIGITS.match(cycle) or int(cycle) <= 0:
        raise StCompileError(f"{shown}:{_line_of(text, '<CycleTime')}: CycleTime must be a "
                             f"positive number of microseconds, got {cycle!r}")
    calls = tuple((call.findtext("Name") or "").strip() for call in task.iter("PouCall"))
    if not calls or not all(calls):
        raise StCompileError(f"{shown}:{_line_of(text, '<PouCall')}: the task calls no POU "
                             "(PouCall/Name)")
    return PlcTask(task.get("Name") or path.stem, int(cycle), calls, path)
