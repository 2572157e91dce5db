"""asyncua's ``ua`` constructors, typed with the values they take.

asyncua annotates the fields of its structures with its wire types (``ua.Int16``,
``ua.UInt32``, ``ua.String``, ...: int and str subclasses that choose the binary
encoding), yet takes plain int and str, as its own examples do. A type checker
would refuse every such call; these wrappers say it once.
"""

from __future__ import annotations

from asyncua import ua

__all__ = ["node_id", "status_code"]


def node_id(identifier: int | str, namespace: int = 0) -> ua.NodeId:
    """``ua.NodeId(identifier, namespace)``."""
    return ua.NodeId(identifier, namespace)  # type: ignore[arg-type]  # wire-type annotations


def status_code(value: int) -> ua.StatusCode:
    """``ua.StatusCode(value)``, e.g. ``status_code(ua.StatusCodes.BadUserAccessDenied)``."""
    return ua.StatusCode(value)  # type: ignore[arg-type]  # wire-type annotations
