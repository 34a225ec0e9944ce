"""A real server for the client tests (module-scoped: one per test file)."""

from __future__ import annotations

from _support.server import server  # noqa: F401  (the module-scoped real server)
