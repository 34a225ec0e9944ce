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
from pydantic_core import PydanticUndefined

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


# Flags whose name is not the setting's (kept from earlier releases): setting → flag.
FLAG_NAMES = {"api_keys": "--api-key", "zenoh_enabled": "--zenoh"}


def flag_of(name: str) -> str:
    """The ``xnect serve`` flag of a setting: ``max_sessions`` → ``--max-sessions``."""
    return FLAG_NAMES.get(name, "--" + name.replace("_", "-"))


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per ``Settings`` field (name, type and help from the field; a list is a
    repeatable flag, a bool ``--x/--no-x``). Defaults are None: a flag that is not given
    leaves the environment (``XNECT_*``) and the field's default in charge."""
    for name, field in Settings.model_fields.items():
        env = f"XNECT_{name.upper()}"
        text = field.description or name.replace("_", " ")
        default = None if field.default_factory is not None else field.default
        shown = "" if default in (None, PydanticUndefined) else f"; default {default!r}"
        help_text = f"{text} (${env}{shown})".replace("%", "%%")
        kind = field.annotation
        origin = getattr(kind, "__origin__", None)
        flag = flag_of(name)
        if kind is bool:
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction,
                                default=None, help=help_text)  # fmt: skip
        elif origin is list or "list[" in str(kind):
            parser.add_argument(flag, dest=name, action="append", default=None, help=help_text)
        else:
            parser.add_argument(flag, dest=name, default=None, type=_scalar_type(kind),
                                help=help_text)  # fmt: skip


def _scalar_type(kind: Any) -> Any:
    text = str(kind)
    if kind is int or text == "int":
        return int
    if kind is float or text == "float":
        return float
    return str


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Environment (XNECT_*) first, then every command-line option that was given."""
    overrides = {
        name: getattr(args, name)
        for name in Settings.model_fields
        if getattr(args, name, None) is not None
    }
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
