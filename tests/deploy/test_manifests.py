"""The Dockerfile, compose file, Kubernetes manifests and zenoh router config, parsed and
checked against the code: every XNECT_* variable they set is a worker setting and validates,
the probes and healthcheck hit routes the app serves, the router config loads in zenoh, and
the commands are the ones the tests run (`xnect serve`; `python -m xnect.bus.router`).
`docker build` cannot run here; these checks are what stands in for it."""

from __future__ import annotations

import importlib.metadata
import json
import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from xnect.settings import Settings

REPO = Path(__file__).resolve().parents[2]
KEY = "deploy-test-key-0123456789"


def dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    text = (REPO / "Dockerfile").read_text()
    joined = re.sub(r"\\\n", " ", "\n".join(
        line for line in text.splitlines() if not line.lstrip().startswith("#")
    ))  # fmt: skip
    out = []
    for line in joined.splitlines():
        if line.strip():
            word, _, rest = line.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def docker_env() -> dict[str, str]:
    env: dict[str, str] = {}
    for word, rest in dockerfile():
        if word == "ENV":
            for item in shlex.split(rest):
                k, _, v = item.partition("=")
                env[k] = v
    return env


def settings_from_env(env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> Settings:
    """Settings() built from exactly these XNECT_* variables (the rest of XNECT_* cleared)."""
    import os

    for k in list(os.environ):
        if k.startswith("XNECT_"):
            monkeypatch.delenv(k)
    for k, v in env.items():
        if k.startswith("XNECT_"):
            monkeypatch.setenv(k, v)
    return Settings()


def xnect_names(env: dict[str, str]) -> set[str]:
    return {k for k in env if k.startswith("XNECT_")}


def setting_fields() -> set[str]:
    return {f"XNECT_{name.upper()}" for name in Settings.model_fields}


def route_paths() -> set[str]:
    from xnect.api.app import create_app

    app = create_app(Settings(data_dir=Path("/nonexistent-unused")))
    return set(app.openapi()["paths"])


def test_dockerfile_runs_a_non_root_worker_with_a_readyz_healthcheck() -> None:
    ins = dockerfile()
    words = [w for w, _ in ins]
    assert ins[0][0] == "FROM" and ins[0][1].startswith("nvidia/cuda:")
    assert "runtime" in ins[0][1]
    user = [r for w, r in ins if w == "USER"]
    assert user == ["xnect"], "the image runs as the non-root user xnect"
    assert words.index("USER") < words.index("ENTRYPOINT")
    (health,) = [r for w, r in ins if w == "HEALTHCHECK"]
    assert "/readyz" in health and "${XNECT_PORT}" in health
    assert "/readyz" in route_paths() and "/healthz" in route_paths()
    (entry,) = [json.loads(r) for w, r in ins if w == "ENTRYPOINT"]
    (cmd,) = [json.loads(r) for w, r in ins if w == "CMD"]
    assert Path(entry[0]).name == "xnect" and cmd == ["serve"]
    (volume,) = [json.loads(r) for w, r in ins if w == "VOLUME"]
    env = docker_env()
    assert env["XNECT_CACHE_DIR"] in volume and env["XNECT_DATA_DIR"] in volume
    run = " ".join(r for w, r in ins if w == "RUN")
    assert "[gpu]" in run and "uninstall -y onnxruntime onnxruntime-gpu" in run


def test_dockerfile_environment_is_a_valid_worker_config(monkeypatch: pytest.MonkeyPatch) -> None:
    env = docker_env()
    unknown = xnect_names(env) - setting_fields()
    assert not unknown, f"Dockerfile sets variables the worker does not read: {unknown}"
    s = settings_from_env({**env, "XNECT_API_KEYS": KEY}, monkeypatch)
    assert (s.host, s.port) == ("0.0.0.0", int(env["XNECT_PORT"]))
    assert str(s.cache_dir) == env["XNECT_CACHE_DIR"]
    assert s.providers.split(",")[0] == "CUDAExecutionProvider"
    with pytest.raises(ValueError, match="refusing to start without an API key"):
        settings_from_env(env, monkeypatch)


def test_serve_reads_host_and_port_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from xnect.api.serve import settings_from_args
    from xnect.cli import build_parser

    monkeypatch.setenv("XNECT_HOST", "0.0.0.0")
    monkeypatch.setenv("XNECT_PORT", "8123")
    monkeypatch.setenv("XNECT_API_KEYS", KEY)
    s = settings_from_args(build_parser().parse_args(["serve"]))
    assert (s.host, s.port) == ("0.0.0.0", 8123)
    s = settings_from_args(build_parser().parse_args(["serve", "--port", "9000"]))
    assert s.port == 9000


def compose() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load((REPO / "deploy/compose.yaml").read_text())
    return data


def _expand(value: str, given: dict[str, str]) -> str:
    """Compose's ${VAR}, ${VAR:-default} and ${VAR:?message}."""

    def one(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2) or "", m.group(3) or ""
        if name in given:
            return given[name]
        if op == ":-":
            return arg
        raise AssertionError(f"compose needs {name}: {arg}")

    return re.sub(r"\$\{(\w+)(:[-?])?([^}]*)\}", one, value)


def test_compose_has_a_router_and_two_valid_workers(monkeypatch: pytest.MonkeyPatch) -> None:
    c = compose()
    services = c["services"]
    assert set(services) == {"zenoh", "worker-a", "worker-b"}
    router = services["zenoh"]
    assert router["command"] == ["-c", "/etc/zenoh/router.json5"]
    assert any(v.startswith("./zenoh/router.json5:") for v in router["volumes"])
    ids, urls = set(), set()
    for name in ("worker-a", "worker-b"):
        w = services[name]
        env = {k: _expand(str(v), {"XNECT_API_KEYS": KEY}) for k, v in w["environment"].items()}
        assert xnect_names(env) <= setting_fields(), xnect_names(env) - setting_fields()
        s = settings_from_env({**docker_env(), **env}, monkeypatch)
        assert s.zenoh_connect == ["tcp/zenoh:7447"]
        ids.add(s.worker_id)
        urls.add(s.public_url)
        assert w["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
        assert any(v.startswith("models:/var/cache/xnect") for v in w["volumes"])
        host_port = w["ports"][0].split(":")[0]
        assert s.public_url == f"http://localhost:{host_port}"
    assert ids == {"worker-a", "worker-b"} and len(urls) == 2
    assert services["worker-b"]["depends_on"]["worker-a"]["condition"] == "service_healthy"
    with pytest.raises(AssertionError, match="set XNECT_API_KEYS"):
        _expand(str(services["worker-a"]["environment"]["XNECT_API_KEYS"]), {})


def k8s(name: str) -> list[dict[str, Any]]:
    return [d for d in yaml.safe_load_all((REPO / "deploy/k8s" / name).read_text()) if d]


def test_k8s_worker_requests_a_gpu_probes_routes_and_keeps_sessions_sticky(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    docs = {d["kind"]: d for d in k8s("worker.yaml")}
    assert set(docs) == {"Deployment", "PersistentVolumeClaim", "Service"}
    pod = docs["Deployment"]["spec"]["template"]["spec"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    (c,) = pod["containers"]
    assert c["resources"]["limits"]["nvidia.com/gpu"] == 1
    paths = route_paths()
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe]["httpGet"]["path"] in paths, probe
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    names = {e["name"] for e in c["env"]}
    assert {n for n in names if n.startswith("XNECT_")} <= setting_fields()
    plain = {e["name"]: e["value"] for e in c["env"] if "value" in e}
    expanded = {k: re.sub(r"\$\((\w+)\)", "10.0.0.7", v) for k, v in plain.items()}
    s = settings_from_env({**docker_env(), **expanded, "XNECT_API_KEYS": KEY}, monkeypatch)
    assert s.public_url == "http://10.0.0.7:8000" and s.zenoh_connect == ["tcp/zenoh-router:7447"]
    svc = docs["Service"]["spec"]
    assert svc["sessionAffinity"] == "ClientIP"
    assert svc["selector"] == docs["Deployment"]["spec"]["selector"]["matchLabels"]


def _router_keys(conf: zenoh.Config) -> tuple[Any, ...]:
    return tuple(json.loads(conf.get_json(k)) for k in
                 ("mode", "listen/endpoints", "scouting/multicast/enabled"))  # fmt: skip


def test_router_configs_load_in_zenoh_and_agree() -> None:
    file_conf = zenoh.Config.from_file(str(REPO / "deploy/zenoh/router.json5"))
    docs = {d["kind"]: d for d in k8s("zenoh-router.yaml")}
    cm_conf = zenoh.Config.from_json5(docs["ConfigMap"]["data"]["router.json5"])
    assert _router_keys(file_conf) == _router_keys(cm_conf)
    assert _router_keys(file_conf) == ("router", ["tcp/0.0.0.0:7447"], False)
    dep = docs["Deployment"]["spec"]["template"]["spec"]["containers"][0]
    assert dep["args"] == compose()["services"]["zenoh"]["command"]
    image = dep["image"]
    assert image == compose()["services"]["zenoh"]["image"]
    version = importlib.metadata.version("eclipse-zenoh")
    assert image.endswith(f":{version}"), f"router image {image}, Python eclipse-zenoh {version}"
    assert docs["Service"]["spec"]["ports"][0]["port"] == 7447


def test_every_setting_is_a_serve_flag_and_every_flag_a_setting() -> None:
    """`xnect serve`'s flags are generated from Settings: one each way, with the field's help."""
    import argparse

    from xnect.api.serve import flag_of
    from xnect.cli import build_parser
    from xnect.settings import Settings

    parser = build_parser()
    serve = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[
        "serve"
    ]
    dests = {a.dest for a in serve._actions if a.dest != "help"}
    assert dests == set(Settings.model_fields)
    for name, field in Settings.model_fields.items():
        action = next(a for a in serve._actions if a.dest == name)
        assert flag_of(name) in action.option_strings
        assert field.description and field.description in (action.help or "").replace("%%", "%")
        assert f"XNECT_{name.upper()}" in (action.help or "")
    args = parser.parse_args(
        [
            "serve",
            "--no-zenoh",
            "--api-key",
            "k" * 16,
            "--api-key",
            "j" * 16,
            "--max-sessions",
            "3",
            "--batch-window-ms",
            "2.5",
        ]
    )
    from xnect.api.serve import settings_from_args

    s = settings_from_args(args)
    assert (s.zenoh_enabled, s.api_keys, s.max_sessions, s.batch_window_ms) == (
        False,
        ["k" * 16, "j" * 16],
        3,
        2.5,
    )
