"""The detector's public surface is exactly ``__all__``."""

from __future__ import annotations

import gateway.detector as detector


def test_all_names_exist_and_nothing_else_is_public():
    for name in detector.__all__:
        assert hasattr(detector, name), name
    public = {n for n in vars(detector) if not n.startswith("_")}
    submodules = {"engine", "errors", "model", "modelfile", "params"}
    assert public - submodules == set(detector.__all__)


def test_states_are_the_plc_enum():
    from gateway.status import DetectorState

    assert detector.DetectorState is DetectorState
    assert [s.value for s in DetectorState] == [0, 1, 2, 3, 4]
