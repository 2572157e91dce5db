"""The wheel works on its own: built from a copy of the repo, installed into a fresh venv,
run from a folder outside the repo with the repo not importable.

The fresh venv borrows the dev venv's dependencies through a ``.pth`` line naming its
site-packages. Python does not read the ``.pth`` files of a folder added that way, so the
dev venv's editable finder never loads: ``gateway`` and ``plc_mock`` can only come from
the wheel, which the first test checks.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pyads
import pytest

from plc_mock.st import load_project
from tools import REPO, addresses

pytestmark = pytest.mark.slow

GATEWAY_OFFLINE = 2  # E_GateReason: no heartbeat from a gateway yet
_NOT_COPIED = shutil.ignore_patterns(".git", ".venv", "node_modules", "build", "*.egg-info",
                                     "__pycache__", ".*_cache", ".hypothesis", "out")


@dataclass(frozen=True)
class Install:
    wheel: Path
    venv: Path
    outside: Path  # an empty folder outside the repo: the working directory of every command
    env: dict[str, str]

    def bin(self, name: str) -> str:
        return str(self.venv / "bin" / name)

    def run(self, *args: str, timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
        return subprocess.run(args, cwd=self.outside, env=self.env, capture_output=True,
                              text=True, timeout=timeout_s)


@pytest.fixture(scope="module")
def install(tmp_path_factory: pytest.TempPathFactory) -> Install:
    root = tmp_path_factory.mktemp("wheel")
    assert not root.resolve().is_relative_to(REPO)
    source = root / "source"  # a copy, so the in-tree build leaves nothing in the repo
    shutil.copytree(REPO, source, ignore=_NOT_COPIED)
    dist = root / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(source), "--no-deps",
                    "--no-build-isolation", "--quiet", "-w", str(dist)],
                   check=True, capture_output=True, timeout=300)
    (wheel,) = dist.glob("cdpr_gateway-*.whl")

    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=120)
    python = venv / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_path("
                                "'purelib'))"], check=True, capture_output=True, text=True,
                               timeout=60).stdout.strip())
    borrowed = dict.fromkeys([sysconfig.get_path("purelib"), sysconfig.get_path("platlib")])
    (site / "borrowed_dev_venv.pth").write_text("".join(f"{p}\n" for p in borrowed))
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                    "--no-deps", "--no-index", "--quiet", str(wheel)],
                   check=True, capture_output=True, timeout=300)

    outside = root / "elsewhere"
    outside.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(PYTHONNOUSERSITE="1", PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}")
    return Install(wheel=wheel, venv=venv, outside=outside, env=env)


def test_the_commands_run_the_wheels_code_and_its_st_project(install: Install):
    done = install.run(install.bin("python"), "-c",
                       "import gateway, plc_mock, plc_mock.plc, gateway.demo as d;"
                       "print(gateway.__file__); print(plc_mock.__file__);"
                       "print(plc_mock.plc.DEFAULT_PROJECT_DIR); print(d._shipped_demo_config())")
    assert done.returncode == 0, done.stderr
    paths = [Path(line) for line in done.stdout.splitlines()]
    assert len(paths) == 4
    site = install.venv.resolve()
    for path in paths:
        assert path.resolve().is_relative_to(site), f"{path} is not in the wheel's install"
    assert (paths[2] / "CDPR" / "CDPR.plcproj").is_file()


def test_the_wheel_holds_every_file_of_twincat_st_and_of_both_packages(install: Install):
    names = set(zipfile.ZipFile(install.wheel).namelist())
    project = [p for p in (REPO / "twincat_st").rglob("*") if p.is_file()]
    assert len(project) > 20  # the .sln, .tsproj, .plcproj, POUs, DUTs, GVLs, tests, axes
    wanted = {f"plc_mock/twincat_st/{p.relative_to(REPO / 'twincat_st').as_posix()}"
              for p in project}
    for package in ("gateway", "plc_mock"):
        wanted |= {p.relative_to(REPO).as_posix() for p in (REPO / package).rglob("*.py")}
        wanted.add(f"{package}/py.typed")
    wanted.add("gateway/demo_config/demo.toml")
    assert sorted(wanted - names) == []


def test_cdpr_plc_mock_test_passes_the_bundled_suites(install: Install):
    expected = load_project(REPO / "twincat_st").tcunit_tests()
    done = install.run(install.bin("cdpr-plc-mock"), "test")
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.splitlines()[-1] == f"{len(expected)} passed, 0 failed"


def test_cdpr_plc_mock_serve_runs_the_bundled_st_program_over_ads(install: Install):
    ip = addresses.share(252, 254)[0]
    mock = subprocess.Popen([install.bin("cdpr-plc-mock"), "serve", "--scenario", "gust-cycles",
                             "--hours", "0.05", "--ip", ip], cwd=install.outside, env=install.env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = mock.stdout.readline()
        assert ready.startswith(f"READY ads={ip}:48898"), ready + mock.stderr.read()
        plc = pyads.Connection(f"{ip}.1.1", 851, ip)
        plc.open()
        try:
            def eventually(name: str, plc_type: type, wanted: object) -> object:
                deadline = time.monotonic() + 60
                while (value := plc.read_by_name(name, plc_type)) != wanted:
                    if time.monotonic() > deadline:
                        return value
                    time.sleep(0.05)
                return value

            first = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
            assert eventually("GVL_CDPR.bAtStop", pyads.PLCTYPE_BOOL, True) is True
            # Only the ST program's FB_AnomalyGate writes these: at its stop, no gateway, held.
            assert eventually("GVL_CDPR.eGateReason", pyads.PLCTYPE_INT,
                              GATEWAY_OFFLINE) == GATEWAY_OFFLINE
            assert plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL) is False
            assert plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT) > first
        finally:
            plc.close()
        mock.send_signal(signal.SIGTERM)
        out, err = mock.communicate(timeout=60)
        assert mock.returncode == 0, err
        assert out.splitlines()[-1].startswith("SUMMARY "), out
    finally:
        if mock.poll() is None:
            mock.kill()
            mock.communicate()


def test_cdpr_gateway_demo_runs_from_the_wheel(install: Install):
    work = install.outside / "demo"
    done = install.run(install.bin("cdpr-gateway"), "demo", "--speed", "5", "--out-dir",
                       str(work), timeout_s=280)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "LIVE TIMELINE" in done.stdout and "SCORES" in done.stdout, done.stdout
    assert f"--config {work / 'demo.toml'}" in done.stdout
    assert "event=robot_start" in (work / "gateway.log").read_text()
    assert sorted(install.venv.rglob("*.npz")) == []  # models stay in the demo's folder
