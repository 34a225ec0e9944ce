"""`xnect-client` says what went wrong and what to do (issue 12, first-hour friction)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from _support.net import free_port

REPO = Path(__file__).resolve().parents[2]


def client_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    e = dict(os.environ, PYTHONPATH=str(REPO / "client"), **(env or {}))
    e.pop("XNECT_URL", None)
    e.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "xnect_client.cli", *args],
        capture_output=True, text=True, timeout=120, env=e,
    )  # fmt: skip


def test_no_worker_names_the_url_and_how_to_start_one(tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{free_port()}"
    clip = tmp_path / "clip.avi"
    clip.write_bytes(b"x" * 10)
    for args in (["--url", url, "upload", str(clip)], ["upload", str(clip), "--url", url]):
        done = client_cli(*args)
        assert done.returncode == 2, done.stderr
        assert url in done.stderr and "make serve" in done.stderr and "XNECT_URL" in done.stderr
    done = client_cli("upload", str(clip), env={"XNECT_URL": url})
    assert url in done.stderr
    assert "XNECT_URL" in client_cli("--help").stdout
    assert "--url" in client_cli("upload", "--help").stdout


def test_upload_to_a_wrong_path_fails_before_sending_the_file(server: Any, tmp_path: Path) -> None:
    big = tmp_path / "big.avi"
    big.write_bytes(os.urandom(1 << 20))
    done = client_cli("upload", str(big), "--url", server.url + "/not-xnect")
    assert done.returncode == 2
    assert "GET " in done.stderr and "/not-xnect/v1/clips" in done.stderr and "404" in done.stderr


def test_vmc_without_zenoh_says_to_use_the_token(server: Any) -> None:
    done = client_cli("vmc", "0123456789abcdef", "--url", server.url,
                      "--zenoh", f"tcp/127.0.0.1:{free_port()}", "--frames", "1")  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "--token" in done.stderr and "--zenoh-listen" in done.stderr
    assert "Traceback" not in done.stderr


def test_people_lists_the_ids_a_user_can_pick(server: Any, vtest_avi: Path) -> None:
    import time

    from _support.server import video_frames
    from xnect_client import Client

    frames = video_frames(vtest_avi, 6)
    with Client(server.url) as client, client.create_session(camera=(768, 576)) as session:
        e = dict(os.environ, PYTHONPATH=str(REPO / "client"))
        proc = subprocess.Popen(
            [sys.executable, "-m", "xnect_client.cli", "people", session.id, "--url", server.url,
             f"--token={session.token}", "--frames", "4"],  # a token may start with '-'
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e,
        )  # fmt: skip
        time.sleep(2.0)  # the watcher connects
        for f in frames:
            session.send(f)
            session.next_result(timeout=120)
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    lines = out.splitlines()
    assert lines[0].split()[:2] == ["id", "frames"]
    rows = [line.split() for line in lines[1:]]
    assert rows and all(r[0].isdigit() and int(r[1]) >= 1 for r in rows)
    assert "people over 4 results" in err
