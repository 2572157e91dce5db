"""TcUnit's assert calls checked at compile time, as TcUnit declares them: ``TEST``,
``TEST_FINISHED``, ``AssertTrue``/``AssertFalse``, the typed ``AssertEquals_<T>`` and the
untyped ``AssertEquals`` (inputs of type ANY: variables of one type only). Each handler
turns a call into code for :class:`~.tcunit.TcUnitRunner` at run time.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .types import ELEMENTARY, ElementaryType, EnumType, string_type
from .values import BOOL, X, is_bool, is_string, same_type

__all__ = ["TCUNIT_FUNCTIONS", "TYPED_ASSERTS"]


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

    args = _named_args(ex, fname, positional, named, ["testname"])
    if not is_string(args["testname"].type) or args["testname"].const is None:
        raise ex.error("TEST needs a constant test name")
    return X(f"_tc.test({_suite_self(ex, fname)}, {args['testname'].code})", BOOL)


def _test_finished(ex: Any, fname: str, positional: list, named: dict) -> Any:

    _named_args(ex, fname, positional, named, [])
    return X(f"_tc.test_finished({_suite_self(ex, fname)})", BOOL)


def _message(ex: Any, x: Any) -> str:

    if not is_string(x.type):
        raise ex.error("Message must be a STRING")
    return x.code


def _assert_any(ex: Any, fname: str, positional: list, named: dict) -> Any:
    """Untyped AssertEquals: TcUnit's inputs are ANY, so both must be variables of one type."""

    args = _named_args(ex, fname, positional, named, ["expected", "actual", "message"])
    e, a = args["expected"], args["actual"]
    for key, x in (("Expected", e), ("Actual", a)):
        if not x.lvalue or x.const is not None:
            raise ex.error(f"{fname}: {key} is a literal, constant or expression, but TcUnit "
                           f"declares it ANY (a variable); use a typed AssertEquals_<TYPE>")
        if not isinstance(x.type, (ElementaryType, EnumType)):
            raise ex.error(f"{fname}: {key} of type {x.type.name} is not an elementary type")
    same = same_type(e.type, a.type) or e.type.name == a.type.name or (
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
