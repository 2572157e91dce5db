"""Every TcUnit test in twincat_st/**/Tests, run through the executor, reported one by one."""

from __future__ import annotations

from pathlib import Path

import pytest

from plc_mock.st import load_project

TWINCAT_ST = Path(__file__).resolve().parents[2] / "twincat_st"
# Collected from the sources themselves (TEST('...') calls); the session fixture reuses the
# in-process parse cache, so the project is parsed once.
_TESTS = load_project(TWINCAT_ST).tcunit_tests()


@pytest.fixture(scope="module")
def results(project):
    plc = project.instantiate(programs=["PRG_TEST"])
    return {(r.suite, r.name): r for r in plc.run_tcunit(max_cycles=10_000)}


def test_suites_exist_for_every_function_block():
    suites = {suite for suite, _ in _TESTS}
    assert {"FB_AnomalyGate_Test", "FB_TorqueSampler_Test", "FB_CdprToolpath_Test"} <= suites


@pytest.mark.parametrize(("suite", "name"), _TESTS, ids=[f"{s}.{n}" for s, n in _TESTS])
def test_tcunit(results, suite, name):
    result = results.get((suite, name))
    assert result is not None, f"{suite}.{name} never ran its TEST()"
    assert result.finished, f"{suite}.{name} did not call TEST_FINISHED()"
    assert result.assertions > 0, f"{suite}.{name} asserted nothing"
    assert not result.failures, "\n".join(result.failures)
