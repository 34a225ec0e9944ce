"""Two real workers and a zenoh router on loopback: discovery, spreading, kill -9 failover.

The router is `python -m xnect.bus.router` with deploy/zenoh/router.json5 (the compose and
Kubernetes router config); the workers are `xnect serve` configured only through the
environment variables that deploy/compose.yaml sets (XNECT_ZENOH_CONNECT, XNECT_WORKER_ID,
XNECT_PUBLIC_URL, XNECT_API_KEYS, ...), as two processes sharing the model cache.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import pytest
import zenoh
from _support.net import free_port
from xnect_client.bus import zenoh_config
from xnect_client.discovery import Cluster, WorkerInfo, least_loaded

REPO = Path(__file__).resolve().parents[2]
API_KEY = "failover-test-key-0123456789"


def wait_for(cond: object, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout} s")


class Proc:
    def __init__(self, name: str, cmd: list[str], env: dict[str, str], log: Path) -> None:
        self.name, self.log = name, log
        self.proc = subprocess.Popen(cmd, env=env, stdout=log.open("ab"), stderr=subprocess.STDOUT)

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path_factory.mktemp("router") / "router.log"
    cmd = [sys.executable, "-m", "xnect.bus.router", "-c", str(REPO / "deploy/zenoh/router.json5"),
           "--listen", endpoint]  # fmt: skip
    p = Proc("router", cmd, dict(os.environ), log)
    wait_for(lambda: "up" in log.read_text() or p.proc.poll() is not None, 30, "router start")
    assert p.proc.poll() is None, p.tail()
    yield endpoint
    p.stop()


def start_worker(name: str, router: str, tmp: Path, cache: Path | None) -> tuple[Proc, str]:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = dict(
        os.environ,
        XNECT_HOST="127.0.0.1",
        XNECT_PORT=str(port),
        XNECT_API_KEYS=API_KEY,
        XNECT_ZENOH_CONNECT=router,
        XNECT_WORKER_ID=name,
        XNECT_PUBLIC_URL=url,
        XNECT_DATA_DIR=str(tmp / name),
        XNECT_INFERENCE_THREADS="1",
        XNECT_LOG_FORMAT="text",
        OMP_NUM_THREADS="1",
    )
    if cache is not None:
        env["XNECT_CACHE_DIR"] = str(cache)
    return Proc(name, [sys.executable, "-m", "xnect.cli", "serve"], env, tmp / f"{name}.log"), url


def wait_ready(proc: Proc, url: str, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.proc.poll() is None, f"{proc.name} exited:\n{proc.tail()}"
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"{proc.name} not ready in {timeout} s:\n{proc.tail()}")


@pytest.fixture
def workers(router: str, tmp_path: Path, model_cache: Path | None) -> Iterator[dict[str, Proc]]:
    procs = {}
    for name in ("worker-a", "worker-b"):
        procs[name], url = start_worker(name, router, tmp_path, model_cache)
        procs[name].url = url  # type: ignore[attr-defined]
    for p in procs.values():
        wait_ready(p, p.url)  # type: ignore[attr-defined]
    yield procs
    for p in procs.values():
        p.stop()


def test_least_loaded_prefers_ready_workers_with_room() -> None:
    def w(wid: str, sessions: int, busy: float = 0.0, ready: bool = True) -> WorkerInfo:
        return WorkerInfo(wid, "http://h", ready, sessions, 4, 0, busy)

    assert least_loaded([w("a", 2), w("b", 1)]).worker_id == "b"
    assert least_loaded([w("a", 1, busy=0.9), w("b", 2)]).worker_id == "b"
    assert least_loaded([w("a", 0, ready=False), w("b", 3)]).worker_id == "b"
    with pytest.raises(Exception, match="no ready worker"):
        least_loaded([w("a", 4), w("b", 0)], exclude=["b"])


def test_sessions_spread_and_survive_kill_9(
    router: str, workers: dict[str, Proc], vtest_avi: Path
) -> None:
    cap = cv2.VideoCapture(str(vtest_avi))
    jpegs = []
    while len(jpegs) < 40:
        ok, frame = cap.read()
        assert ok
        jpegs.append(cv2.imencode(".jpg", frame)[1].tobytes())
    size = (frame.shape[1], frame.shape[0])

    seen: list[tuple[float, str]] = []  # (arrival time, session id) of every skeleton message
    with zenoh.open(zenoh_config([router])) as bus, Cluster([router], api_key=API_KEY) as cluster:
        sub = bus.declare_subscriber(
            "xnect/v1/sessions/*/skeletons",
            lambda s: seen.append((time.monotonic(), str(s.key_expr).split("/")[3])),
        )
        wait_for(lambda: cluster.alive() >= set(workers), 10, "both liveliness tokens")
        ready = [w.worker_id for w in cluster.workers() if w.ready]
        assert sorted(ready) == sorted(workers)

        s1 = cluster.create_session(camera=size, max_in_flight=2)
        s2 = cluster.create_session(camera=size, max_in_flight=2)
        placed = {cluster.worker_of(s1), cluster.worker_of(s2)}
        assert placed == set(workers), f"sessions not spread over both workers: {placed}"

        stop = threading.Event()

        def feed(session: object) -> None:
            i = 0
            while not stop.is_set():
                session.send(jpegs[i % len(jpegs)], wait_s=1.0)  # type: ignore[attr-defined]
                i += 1
                time.sleep(0.05)

        def drain(session: object, got: list[tuple[float, str]]) -> None:
            while not stop.is_set():
                try:
                    r = session.next_result(timeout=0.5)  # type: ignore[attr-defined]
                except TimeoutError:
                    continue
                got.append((time.monotonic(), r.session_id))

        ws1: list[tuple[float, str]] = []
        threads = [threading.Thread(target=feed, args=(s,), daemon=True) for s in (s1, s2)]
        threads += [threading.Thread(target=drain, args=(s1, ws1), daemon=True),
                    threading.Thread(target=drain, args=(s2, []), daemon=True)]  # fmt: skip
        for t in threads:
            t.start()
        old_id = s1.id
        wait_for(lambda: any(sid == old_id for _, sid in seen), 60, "skeletons of session 1")
        victim = cluster.worker_of(s1)
        survivor = cluster.worker_of(s2)
        assert victim is not None and survivor is not None

        t_kill = time.monotonic()
        workers[victim].proc.send_signal(signal.SIGKILL)
        wait_for(lambda: s1.id != old_id and any(sid == s1.id for _, sid in seen), 30,
                 "skeletons of the re-created session on the bus")  # fmt: skip
        resumed = min(t for t, sid in seen if sid == s1.id) - t_kill
        ws_resumed = min((t for t, sid in ws1 if sid == s1.id), default=None)
        wait_for(lambda: any(sid == s1.id for _, sid in ws1), 10, "results on the WebSocket")
        stop.set()
        for t in threads:
            t.join(5)
        sub.undeclare()

        print(
            f"\nfailover: skeletons again on the bus {resumed:.2f} s after kill -9 of {victim}"
            f"; WebSocket {None if ws_resumed is None else round(ws_resumed - t_kill, 2)} s"
        )
        assert cluster.worker_of(s1) == survivor
        assert cluster.alive() == {survivor}
        assert s1.recreated >= 1 and cluster.moves == 1
        status = httpx.get(f"{workers[survivor].url}/v1/sessions",  # type: ignore[attr-defined]
                           headers={"Authorization": f"Bearer {API_KEY}"}).json()  # fmt: skip
        assert s1.id in {s["id"] for s in status["sessions"]}
        # How fast it resumed is a figure (printed above), not an assertion: a loaded machine
        # is slower; the 30 s wait above is the liveness bound.
