"""The TcUnit subset the suites in ``twincat_st/**/Tests`` use, as strict as TcUnit itself:
the run-time side (FB_TestSuite, the runner and its results). The compile-time side,
which checks each assert call as TcUnit's declarations do, is :mod:`.tcunit_asserts`.

Supported: ``FB_X_Test EXTENDS FB_TestSuite``; inside its methods ``TEST('name')``,
``TEST_FINISHED()``, ``AssertTrue``/``AssertFalse(Condition, Message)``, the typed
``AssertEquals_<T>(Expected, Actual, Message)`` of TcUnit's FB_TestSuite for every
elementary type the executor has (``_REAL``/``_LREAL`` also take ``Delta``), and the
untyped ``AssertEquals(Expected, Actual, Message)``. TcUnit declares the untyped one
with inputs of type ANY, which take a variable's address: a literal, an enum constant
or an expression there is refused at compile time (``file:line: reason``), and so are
two variables of different types (TcUnit fails such an assertion on every run). Typed
inputs convert as an assignment to that type does. ``TcUnit.RUN()`` in the test
program calls every suite instance once per cycle. As in TcUnit, a test may span
cycles: it is finished when it calls ``TEST_FINISHED()``, and assertions made after
that are ignored. A test fails on its first failed assertion (all failures are kept
with their ST file:line).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["TestResult", "TcUnitRunner", "TESTSUITE_BASE"]


@dataclass
class TestResult:
    suite: str
    name: str
    finished: bool = False
    failures: list[str] = field(default_factory=list)
    assertions: int = 0
    first_cycle: int = 0
    finished_cycle: int | None = None

    @property
    def passed(self) -> bool:
        return self.finished and not self.failures


class _FbBase:
    __slots__ = ("_rt",)

    def __init__(self, rt: Any) -> None:
        self._rt = rt

    def __call__(self) -> None:
        pass


class FB_TestSuite(_FbBase):
    __slots__ = ()

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        rt.tcunit.register(self)


TESTSUITE_BASE = FB_TestSuite


class TcUnitRunner:
    """Per-runtime registry of suites and results."""

    def __init__(self, rt: Any) -> None:
        self._rt = rt
        self.suites: list[Any] = []
        self.results: dict[tuple[int, str], TestResult] = {}
        self._current: TestResult | None = None
        self.runs = 0

    def register(self, suite: Any) -> None:
        self.suites.append(suite)

    def run(self) -> bool:
        self.runs += 1
        for suite in self.suites:
            self._current = None
            suite()
        self._current = None
        return True

    @property
    def all_finished(self) -> bool:
        return self.runs > 0 and all(r.finished for r in self.results.values())

    def ordered_results(self) -> list[TestResult]:
        return list(self.results.values())

    # --- called from generated code -----------------------------------------------------
    def test(self, suite: Any, name: str) -> None:
        key = (id(suite), name)
        result = self.results.get(key)
        if result is None:
            result = TestResult(type(suite)._st_name, name, first_cycle=self._rt.cycle_count)
            self.results[key] = result
        self._current = result

    def test_finished(self, suite: Any) -> None:
        result = self._require("TEST_FINISHED")
        if not result.finished:
            result.finished = True
            result.finished_cycle = self._rt.cycle_count

    def _require(self, what: str) -> TestResult:
        if self._current is None:
            from .errors import StRuntimeError

            raise StRuntimeError(f"{what} called outside a TEST()")
        return self._current

    def _check(self, ok: bool, text: str, message: str, where: str) -> None:
        result = self._require("an assertion")
        if result.finished:
            return
        result.assertions += 1
        if not ok:
            result.failures.append(f"{where}: {text}, {message}")

    def assert_equals(self, suite: Any, expected: Any, actual: Any, message: str, where: str,
                      names: dict[int, str] | None = None) -> None:
        def show(v: Any) -> str:
            return f"{names[v]}({v})" if names and v in names else repr(v)

        self._check(expected == actual, f"Expected {show(expected)}, Actual {show(actual)}",
                    message, where)

    def assert_near(self, suite: Any, expected: float, actual: float, delta: float,
                    message: str, where: str) -> None:
        self._check(abs(expected - actual) <= delta,
                    f"Expected {expected!r} +/- {delta!r}, Actual {actual!r}", message, where)

    def assert_true(self, suite: Any, condition: bool, expected: bool, message: str,
                    where: str) -> None:
        self._check(condition is expected, f"Expected {expected}, Actual {condition}",
                    message, where)
