"""The TcUnit subset the suites in ``twincat_st/**/Tests`` use, as strict as TcUnit itself.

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

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["TestResult", "TcUnitRunner", "TESTSUITE_BASE", "TCUNIT_FUNCTIONS"]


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


# --- compile-time handlers (ExprCompiler -> X) ---------------------------------------------
def _named_args(ex: Any, fname: str, positional: list, named: dict, order: list[str]) -> dict:
    values = dict(zip(order, positional, strict=False))
    for low, (pname, node) in named.items():
        if low not in order:
            raise ex.error(f"{fname} has no input {pname}")
        values[low] = ex.expr(node)
    missing = [o for o in order if o not in values]
    if missing:
        raise ex.error(f"{fname} needs {', '.join(missing)}")
    return values


def _suite_self(ex: Any, fname: str) -> str:
    fb = ex.s.fb
    while fb is not None and fb.base is not None:
        fb = fb.base
    if fb is None or fb.name != "FB_TestSuite":
        raise ex.error(f"{fname} outside a FB_TestSuite")
    return ex.s.self_code


def _test(ex: Any, fname: str, positional: list, named: dict) -> Any:
    from .compiler import BOOL, X, is_string

    args = _named_args(ex, fname, positional, named, ["testname"])
    if not is_string(args["testname"].type) or args["testname"].const is None:
        raise ex.error("TEST needs a constant test name")
    return X(f"_tc.test({_suite_self(ex, fname)}, {args['testname'].code})", BOOL)


def _test_finished(ex: Any, fname: str, positional: list, named: dict) -> Any:
    from .compiler import BOOL, X

    _named_args(ex, fname, positional, named, [])
    return X(f"_tc.test_finished({_suite_self(ex, fname)})", BOOL)


def _message(ex: Any, x: Any) -> str:
    from .compiler import is_string

    if not is_string(x.type):
        raise ex.error("Message must be a STRING")
    return x.code


def _assert_any(ex: Any, fname: str, positional: list, named: dict) -> Any:
    """Untyped AssertEquals: TcUnit's inputs are ANY, so both must be variables of one type."""
    from .compiler import BOOL, ExprCompiler, X, is_string
    from .types import ElementaryType, EnumType

    args = _named_args(ex, fname, positional, named, ["expected", "actual", "message"])
    e, a = args["expected"], args["actual"]
    for key, x in (("Expected", e), ("Actual", a)):
        if not x.lvalue or x.const is not None:
            raise ex.error(f"{fname}: {key} is a literal, constant or expression, but TcUnit "
                           f"declares it ANY (a variable); use a typed AssertEquals_<TYPE>")
        if not isinstance(x.type, (ElementaryType, EnumType)):
            raise ex.error(f"{fname}: {key} of type {x.type.name} is not an elementary type")
    same = ExprCompiler._same_type(e.type, a.type) or e.type.name == a.type.name or (
        is_string(e.type) and is_string(a.type))
    if not same:
        raise ex.error(f"{fname}: Expected is {e.type.name} and Actual is {a.type.name}; "
                       "TcUnit fails AssertEquals on different types")
    names = ""
    if isinstance(a.type, EnumType):
        names = ", " + repr({v: k for k, v in a.type.members.items()})
    return X(f"_tc.assert_equals({_suite_self(ex, fname)}, {e.code}, {a.code}, "
             f"{_message(ex, args['message'])}, {str(ex.where)!r}{names})", BOOL)


def _typed_assert(type_name: str) -> Callable:
    """AssertEquals_<type_name>: inputs converted to the declared type (REAL/LREAL: Delta)."""
    def handler(ex: Any, fname: str, positional: list, named: dict) -> Any:
        from .compiler import BOOL, X
        from .types import ELEMENTARY, string_type

        stype = string_type(255) if type_name == "STRING" else ELEMENTARY[type_name]
        near = stype.kind == "real"
        order = ["expected", "actual"] + (["delta"] if near else []) + ["message"]
        args = _named_args(ex, fname, positional, named, order)
        code = {key: ex.coerce(args[key], stype, f"input {key.title()} of {fname}")
                for key in order if key != "message"}
        suite = _suite_self(ex, fname)
        message = _message(ex, args["message"])
        if near:
            return X(f"_tc.assert_near({suite}, {code['expected']}, {code['actual']}, "
                     f"{code['delta']}, {message}, {str(ex.where)!r})", BOOL)
        return X(f"_tc.assert_equals({suite}, {code['expected']}, {code['actual']}, "
                 f"{message}, {str(ex.where)!r})", BOOL)
    return handler


def _assert_bool(expected: bool) -> Callable:
    def handler(ex: Any, fname: str, positional: list, named: dict) -> Any:
        from .compiler import BOOL, X, is_bool

        args = _named_args(ex, fname, positional, named, ["condition", "message"])
        if not is_bool(args["condition"].type):
            raise ex.error(f"{fname} needs a BOOL condition")
        return X(f"_tc.assert_true({_suite_self(ex, fname)}, {args['condition'].code}, "
                 f"{expected}, {_message(ex, args['message'])}, {str(ex.where)!r})", BOOL)
    return handler


# TcUnit's FB_TestSuite.AssertEquals_<T> for the types the executor has (it has no DATE,
# DATE_AND_TIME, TIME_OF_DAY or WSTRING: those asserts are unknown names here).
TYPED_ASSERTS = ("BOOL", "BYTE", "WORD", "DWORD", "LWORD", "SINT", "USINT", "INT", "UINT",
                 "DINT", "UDINT", "LINT", "ULINT", "REAL", "LREAL", "TIME", "LTIME", "STRING")

TCUNIT_FUNCTIONS: dict[str, Callable] = {
    "test": _test,
    "test_finished": _test_finished,
    "assertequals": _assert_any,
    **{f"assertequals_{t.lower()}": _typed_assert(t) for t in TYPED_ASSERTS},
    "asserttrue": _assert_bool(True),
    "assertfalse": _assert_bool(False),
}
