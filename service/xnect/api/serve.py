"""`xnect serve`: settings from the environment and the command line, then uvicorn."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import re
import signal
import sys
import time
from collections.abc import Iterator
from typing import Any

from pydantic import ValidationError

from xnect.settings import Settings

_STD_ATTRS = frozenset(
    vars(logging.LogRecord("x", 0, "x", 0, "x", None, None)).keys() | {"message", "asctime"}
)


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and the record's extras."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in vars(record).items():
            if k not in _STD_ATTRS and not k.startswith("_"):
                out[k] = v if isinstance(v, (str, int, float, bool, type(None))) else str(v)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


_SECRET_IN_QUERY = re.compile(r"((?:^|[?&;])(?:token|api_key)=)[^&\s\"']*", re.IGNORECASE)


def redact(text: str) -> str:
    """``text`` with the values of ``token=`` and ``api_key=`` query parameters replaced."""
    return _SECRET_IN_QUERY.sub(r"\1REDACTED", text)


class RedactSecrets(logging.Filter):
    """Removes session tokens and API keys from log records (uvicorn's access log writes
    every request's path with its query string)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        return True


def configure_logging(fmt: str, level: int = logging.INFO) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(RedactSecrets())
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers[:] = []
        lg.propagate = True


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Environment (XNECT_*) first, then every command-line option that was given."""
    names = {
        "host": "host", "port": "port", "zenoh_listen": "zenoh_listen",
        "zenoh_connect": "zenoh_connect", "models": "models", "cache_dir": "cache_dir",
        "api_key": "api_keys", "data_dir": "data_dir", "worker_id": "worker_id",
        "public_url": "public_url", "max_sessions": "max_sessions",
        "session_idle_s": "session_idle_s", "max_frame_bytes": "max_frame_bytes",
        "max_clip_bytes": "max_clip_bytes", "log_format": "log_format",
        "inference_threads": "inference_threads", "batch_window_ms": "batch_window_ms",
        "providers": "providers", "precision": "precision",
    }  # fmt: skip
    overrides = {
        field: getattr(args, arg)
        for arg, field in names.items()
        if getattr(args, arg, None) is not None
    }
    if getattr(args, "no_zenoh", False):
        overrides["zenoh_enabled"] = False
    return Settings(**overrides)


def main(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(args)
    except ValidationError as exc:
        for e in exc.errors():
            where = ".".join(str(x) for x in e["loc"])
            print(f"xnect serve: error: {where + ': ' if where else ''}{e['msg']}", file=sys.stderr)
        return 2
    configure_logging(settings.log_format)

    import uvicorn

    from xnect.api.app import create_app

    config = uvicorn.Config(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
        timeout_graceful_shutdown=10,
        limit_concurrency=settings.max_connections,
        timeout_keep_alive=settings.keep_alive_s,
        # Frames over the limit get a stream error; only messages over twice the limit close
        # the socket (1009 message too big).
        ws_max_size=2 * settings.max_frame_bytes + 64 * 1024,
        lifespan="on",
    )
    _server_class()(config).run()
    return 0


def _server_class() -> type:
    import uvicorn

    class Server(uvicorn.Server):
        """SIGINT/SIGTERM start the graceful shutdown; the process then exits 0 (uvicorn's own
        handler would re-raise the signal after shutting down)."""

        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            sigs = (signal.SIGINT, signal.SIGTERM)
            previous = {s: signal.signal(s, self.handle_exit) for s in sigs}
            try:
                yield
            finally:
                for s, handler in previous.items():
                    signal.signal(s, handler)

    return Server
