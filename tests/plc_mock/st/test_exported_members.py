"""plc_mock.st's public surface is exactly its __all__, and every name in it resolves."""

from __future__ import annotations

import plc_mock.st as st


def test_all_names_resolve():
    for name in st.__all__:
        assert getattr(st, name) is not None, name


def test_public_surface():
    assert set(st.__all__) == {
        "load_project", "Project", "Runtime", "SymbolInfo", "StError", "StCompileError",
        "StRuntimeError", "SymbolError", "UnsupportedConstruct"}
    assert issubclass(st.UnsupportedConstruct, st.StCompileError)
    assert issubclass(st.StCompileError, st.StError)
    assert issubclass(st.SymbolError, st.StError) and issubclass(st.SymbolError, KeyError)
