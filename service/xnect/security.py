"""Comparing secrets (API keys, session and clip tokens) from untrusted input."""

from __future__ import annotations

import hmac
import secrets

# Sequence numbers and timestamps travel as msgpack/JSON integers; beyond signed 64 bits
# msgpack cannot write them back to the readers of a session.
MAX_INT64 = (1 << 63) - 1


def new_token() -> str:
    """A URL-safe random token (32 characters, 192 bits) that does not start with '-', so it
    can follow a command-line flag (``--token TOKEN``) as it is."""
    while True:
        token = secrets.token_urlsafe(24)
        if not token.startswith("-"):
            return token


def same_secret(given: str | None, expected: str) -> bool:
    """Constant-time comparison of two strings of any characters (``hmac.compare_digest``
    refuses non-ASCII ``str``, so both are compared as UTF-8 bytes)."""
    if given is None:
        return False
    return hmac.compare_digest(
        given.encode("utf-8", "surrogateescape"), expected.encode("utf-8", "surrogateescape")
    )
