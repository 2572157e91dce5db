"""OPC-UA user passwords: salted PBKDF2-SHA256 hashes, as the config stores them.

The config holds only ``pbkdf2_sha256$<iterations>$<salt>$<digest>`` lines, made by
:func:`hash_password` (``cdpr-gateway config hash-password``); the OPC-UA server checks
a login with :func:`verify_password` in a worker thread.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import re

__all__ = ["check_password_hash", "hash_password", "verify_password"]

_PASSWORD_SCHEME = "pbkdf2_sha256"
#: 100 000 iterations cost ~25 ms on the CX-class target; the OPC-UA server runs the
#: check in a worker thread, so the cost falls on the login, not on the event loop.
_DEFAULT_PBKDF2_ITERATIONS = 100_000
_MIN_PBKDF2_ITERATIONS = 10_000
_PASSWORD_HASH_RE = re.compile(
    rf"^{_PASSWORD_SCHEME}\$(?P<iterations>[0-9]+)\$(?P<salt>[A-Za-z0-9+/=]+)\$(?P<digest>[A-Za-z0-9+/=]+)$"
)


def hash_password(password: str, *, iterations: int = _DEFAULT_PBKDF2_ITERATIONS) -> str:
    """Return ``pbkdf2_sha256$<iterations>$<salt>$<digest>`` for ``password`` (16-byte salt)."""
    if not password:
        raise ValueError("an empty password cannot be hashed")
    if iterations < _MIN_PBKDF2_ITERATIONS:
        raise ValueError(f"iterations must be at least {_MIN_PBKDF2_ITERATIONS}")
    salt = os.urandom(16)
    digest = hashlib.pbkdf2_hmac("sha256", password.encode("utf-8"), salt, iterations)
    return "$".join(
        (
            _PASSWORD_SCHEME,
            str(iterations),
            base64.b64encode(salt).decode(),
            base64.b64encode(digest).decode(),
        )
    )


def verify_password(password: str, password_hash: str) -> bool:
    """True when ``password`` matches a :func:`hash_password` hash (constant-time compare)."""
    match = _PASSWORD_HASH_RE.match(password_hash)
    if match is None:
        return False
    salt = base64.b64decode(match["salt"])
    expected = base64.b64decode(match["digest"])
    actual = hashlib.pbkdf2_hmac("sha256", password.encode("utf-8"), salt, int(match["iterations"]))
    return hmac.compare_digest(actual, expected)


def check_password_hash(value: str) -> str:
    match = _PASSWORD_HASH_RE.match(value)
    if match is None:
        raise ValueError(
            f"expected '{_PASSWORD_SCHEME}$<iterations>$<salt>$<digest>' as made by "
            "`cdpr-gateway config hash-password` (plain-text passwords are not accepted)"
        )
    if int(match["iterations"]) < _MIN_PBKDF2_ITERATIONS:
        raise ValueError(f"at least {_MIN_PBKDF2_ITERATIONS} PBKDF2 iterations are required")
    try:
        salt = base64.b64decode(match["salt"], validate=True)
        digest = base64.b64decode(match["digest"], validate=True)
    except ValueError as exc:
        raise ValueError("salt or digest is not valid base64") from exc
    if len(salt) < 8 or len(digest) != 32:
        raise ValueError("salt must be at least 8 bytes and the SHA-256 digest 32 bytes")
    return value

