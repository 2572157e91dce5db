"""`cdpr-plc-mock test` as a real subprocess: the suites, a failing assert, a syntax error."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tools import REPO

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

TWINCAT_ST = REPO / "twincat_st"
SAMPLER_TEST = "CDPR/Tests/FB_TorqueSampler_Test.TcPOU"
SAMPLER = "CDPR/POUs/FB_TorqueSampler.TcPOU"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plc_mock", "test", *args],
                          capture_output=True, text=True, timeout=600)


@pytest.fixture
def copy(tmp_path) -> Path:
    target = tmp_path / "twincat_st"
    shutil.copytree(TWINCAT_ST, target)
    return target


def _replace_once(path: Path, old: str, new: str) -> int:
    """Replace ``old`` (it must occur once) and return the 1-based line it was on."""
    text = path.read_text()
    assert text.count(old) == 1, old
    path.write_text(text.replace(old, new))
    return text[:text.index(old)].count("\n") + 1


def test_the_repository_project_passes_every_suite(project):
    done = _run()
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    assert lines[-1] == f"{len(project.tcunit_tests())} passed, 0 failed"
    assert not any(line.startswith("FAIL") for line in lines)


def test_a_broken_assert_fails_and_is_printed(copy, project):
    line = _replace_once(copy / SAMPLER_TEST,
                         "AssertEquals_UDINT(Expected := 2, Actual := fbSampler.nSampleCount",
                         "AssertEquals_UDINT(Expected := 3, Actual := fbSampler.nSampleCount")
    done = _run("--project", str(copy))
    assert done.returncode == 1, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    assert lines[-1] == f"{len(project.tcunit_tests()) - 1} passed, 1 failed"
    failed = lines.index("FAIL FB_TorqueSampler_Test.AppendsOneSamplePerCallWithSeqTimeAndTorques")
    assert lines[failed + 1].strip() == (f"twincat_st/{SAMPLER_TEST}:{line}: Expected 3, "
                                         "Actual 2, nSampleCount after two calls")


def test_a_syntax_error_is_refused_with_file_and_line(copy):
    line = _replace_once(copy / SAMPLER, "nSampleCount := nSampleCount + 1;",
                         "nSampleCount := nSampleCount + ;")
    done = _run("--project", str(copy))
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.startswith(f"error: twincat_st/{SAMPLER}:{line}: does not parse"), \
        done.stderr
    assert "passed" not in done.stdout


def test_a_project_folder_that_does_not_exist_is_refused(tmp_path):
    done = _run("--project", str(tmp_path / "nowhere"))
    assert done.returncode == 2
    assert done.stderr.strip() == f"error: {tmp_path / 'nowhere'}:1: no such folder"
