"""The SDK and the CLI against a real `xnect serve` (real models, uvicorn, zenoh on loopback)."""

from __future__ import annotations

import asyncio
import itertools
import json
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from _support.net import free_port
from _support.server import LiveServer, video_frames
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import BlockingOSCUDPServer
from unity_fk import BONE_JOINT, UNITY_PARENT, unity_fk
from xnect_client import (
    AuthError,
    Backoff,
    Client,
    FrameResult,
    HTTPError,
    NotFoundError,
    ServerUnreachableError,
)
from xnect_client.cli import main as cli_main
from xnect_client.vmc import BoneMap, person_to_vmc, positions_to_unity, world_axes

NUM_JOINTS = 28


@pytest.fixture(scope="module")
def frames(vtest_avi: Path) -> list[np.ndarray]:
    return video_frames(vtest_avi, 36)


@pytest.fixture(scope="module")
def short_clip(frames: list[np.ndarray], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The first 12 frames of vtest.avi as an MJPG AVI (a real video file, short to process)."""
    path = tmp_path_factory.mktemp("clip") / "walk.avi"
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
    for f in frames[:12]:
        writer.write(f)
    writer.release()
    assert path.stat().st_size > 10_000
    return path


def check_result(result: FrameResult, size: tuple[int, int]) -> None:
    assert isinstance(result, FrameResult)
    assert (result.width, result.height) == size
    for person in result.people:
        assert len(person.joints_2d) == len(person.joints_3d) == NUM_JOINTS
        assert len(person.confidence) == NUM_JOINTS


def test_stream_a_video_and_get_typed_results(server: LiveServer, frames: list[np.ndarray]) -> None:
    h, w = frames[0].shape[:2]
    with Client(server.url) as client, client.create_session(camera=(w, h)) as session:
        assert session.id in [s.id for s in client.list_sessions()]
        seqs = [session.send(f, timestamp_us=1_000_000 + 40_000 * i)
                for i, f in enumerate(frames[:16])]  # fmt: skip
        assert seqs == list(range(16))
        results: list[FrameResult] = []
        while not results or results[-1].frame < 15:
            results.append(session.next_result(timeout=120))
        assert session.errors == type(session.errors)()  # no per-frame errors
    assert [r.frame for r in results] == sorted({r.frame for r in results})
    assert len(results) == 16  # flow control: the server dropped nothing
    for r in results:
        check_result(r, (w, h))
        assert r.timestamp_us == 1_000_000 + 40_000 * r.frame
    tracked = [p for r in results for p in r.people]
    assert tracked, "nobody found in 16 frames of vtest.avi"
    assert all(p.id is not None and p.rotations is not None for p in tracked)
    q = np.array([p.rotations for p in tracked])
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-3)


def test_async_iteration(server: LiveServer, frames: list[np.ndarray]) -> None:
    h, w = frames[0].shape[:2]

    async def run() -> list[int]:
        seen: list[int] = []
        with Client(server.url) as client, client.create_session(camera=(w, h)) as session:
            for f in frames[:6]:
                await session.asend(f)
            async for result in session:
                check_result(result, (w, h))
                seen.append(result.frame)
                if result.frame == 5:
                    break
        return seen

    assert asyncio.run(asyncio.wait_for(run(), 180)) == list(range(6))


def feed_until(session: object, frames: list[np.ndarray], done: threading.Event | threading.Thread,
               limit: int = 80) -> int:  # fmt: skip
    """Send frames (looping) until `done` (an event set, or a thread ended); returns the count.

    Listeners that connect while frames already flow (zenoh, a second WebSocket) see the
    frames after they joined; feeding until they finish makes the tests independent of how
    long joining takes."""
    n = 0
    while n < limit:
        finished = done.is_set() if isinstance(done, threading.Event) else not done.is_alive()
        if finished:
            break
        session.send(frames[n % len(frames)])  # type: ignore[attr-defined]
        n += 1
    return n


def test_zenoh_subscription_sees_the_session(server: LiveServer, frames: list[np.ndarray]) -> None:
    """Every result on the bus is the WebSocket's result of the same frame."""
    h, w = frames[0].shape[:2]
    bus: list[FrameResult] = []
    got = threading.Event()
    with (
        Client(server.url) as client,
        client.create_session(camera=(w, h)) as session,
        client.subscribe(session.id, [server.zenoh]) as sub,
    ):

        def read_bus() -> None:
            while len(bus) < 8:
                bus.append(sub.next_result(timeout=60))
            got.set()

        reader = threading.Thread(target=read_bus, daemon=True)
        reader.start()
        sent = feed_until(session, frames, got)
        ws = [session.next_result(timeout=120) for _ in range(sent)]
        reader.join(60)
    assert len(bus) == 8, f"{len(bus)} results on zenoh after {sent} frames"
    by_frame = {r.frame: r for r in ws}
    frames_seen = [r.frame for r in bus]
    assert frames_seen == list(range(frames_seen[0], frames_seen[0] + 8))  # in order, no gap
    for r in bus:
        assert r.session_id == session.id
        assert r.model_dump() == by_frame[r.frame].model_dump()


def test_http_errors_carry_the_servers_message(server: LiveServer, tmp_path: Path) -> None:
    with Client(server.url) as client:
        with pytest.raises(NotFoundError, match="'no-such-session' not found") as nf:
            client.get_session("no-such-session")
        assert nf.value.status == 404
        with pytest.raises(HTTPError, match=r"camera\.width") as bad:
            client.create_session(camera=(8, 480))
        assert bad.value.status == 422
        with client.create_session(camera=(640, 480)) as session:
            with pytest.raises(AuthError, match="wrong token") as auth:
                client.delete_session(session.id, "not-the-token")
            assert auth.value.status == 403
        junk = tmp_path / "notes.avi"
        junk.write_bytes(b"this is not a video" * 100)
        with pytest.raises(HTTPError) as upload:
            client.upload_clip(junk)
        assert upload.value.status in (415, 422) and "notes.avi" in upload.value.detail
    with Client(f"http://127.0.0.1:{free_port()}") as nobody, pytest.raises(ServerUnreachableError):
        nobody.health()


def test_clip_upload_with_progress_then_bvh_and_jsonl(server: LiveServer, short_clip: Path,
                                                      tmp_path: Path) -> None:  # fmt: skip
    progress: list[tuple[int, int | None]] = []
    with Client(server.url) as client:
        clip = client.upload_clip(short_clip, progress=lambda n, t: progress.append((n, t)))
        total = short_clip.stat().st_size
        assert progress[-1] == (total, total) and progress == sorted(progress)
        done = client.wait_clip(clip.id, timeout=300)
        assert done.frames_done == done.frames_total == 12
        jsonl = client.download_clip(clip.id, clip.token, tmp_path / "motion.jsonl")
        bvh = client.download_clip(clip.id, clip.token, tmp_path / "motion.bvh")
    lines = jsonl[0].read_text().splitlines()
    assert len(lines) == 12
    results = [FrameResult.model_validate_json(line) for line in lines]
    assert [r.frame for r in results] == list(range(12))
    assert bvh and all(p.suffix == ".bvh" for p in bvh)
    text = bvh[0].read_text()
    assert text.startswith("HIERARCHY") and "MOTION" in text
    assert not list(tmp_path.glob("*.partial"))


def test_cli_upload_and_subscribe(server: LiveServer, short_clip: Path, frames: list[np.ndarray],
                                  tmp_path: Path) -> None:  # fmt: skip
    out = tmp_path / "cli.jsonl"
    assert cli_main(["--url", server.url, "upload", str(short_clip), "--out", str(out),
                     "--quiet", "--ground-plane", "6,25"]) == 0  # fmt: skip
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(lines) == 12
    assert all(x["floor"]["source"] == "given" and x["floor"]["pitch_deg"] == 25.0 for x in lines)

    h, w = frames[0].shape[:2]
    record = tmp_path / "record.jsonl"
    with Client(server.url) as client, client.create_session(camera=(w, h)) as session:
        code: list[int] = []
        sub = threading.Thread(target=lambda: code.append(cli_main([
            "--url", server.url, "subscribe", session.id, "--zenoh", server.zenoh,
            "--record", str(record), "--frames", "5", "--quiet"])))  # fmt: skip
        sub.start()
        feed_until(session, frames, sub)
        sub.join(120)
    assert code == [0]
    recorded = [json.loads(line) for line in record.read_text().splitlines()]
    first = recorded[0]["frame"]
    assert [r["frame"] for r in recorded] == list(range(first, first + 5))


def test_cli_vmc_forwards_a_live_session(server: LiveServer, frames: list[np.ndarray]) -> None:
    """`xnect-client vmc SESSION --token` to a real OSC server: bundles of the tracked person."""
    messages: list[tuple[str, tuple[object, ...]]] = []
    dispatcher = Dispatcher()
    dispatcher.set_default_handler(lambda addr, *args: messages.append((addr, args)))
    osc = BlockingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    threading.Thread(target=osc.serve_forever, daemon=True).start()
    h, w = frames[0].shape[:2]
    try:
        with Client(server.url) as client, client.create_session(camera=(w, h)) as session:
            code: list[int] = []
            vmc = threading.Thread(target=lambda: code.append(cli_main([
                "--url", server.url, "vmc", session.id, f"--token={session.token}",
                "--to", f"127.0.0.1:{osc.server_address[1]}", "--frames", "10"])))  # fmt: skip
            vmc.start()
            feed_until(session, frames, vmc)
            vmc.join(120)
        time.sleep(0.3)
    finally:
        osc.shutdown()
        osc.server_close()
    assert code == [0]
    oks = [a for addr, a in messages if addr == "/VMC/Ext/OK"]
    # loaded, calibrating (2: the session's floor still the default, the first seconds of a
    # live stream) or calibrated (3), normal mode
    assert len(oks) == 10 and all(a[0] == 1 and a[1] in (2, 3) and a[2] == 0 for a in oks)
    bones = [a for addr, a in messages if addr == "/VMC/Ext/Bone/Pos"]
    assert sum(a[3] for a in oks) > 0 and bones, "no tracked person reached the VMC receiver"
    assert {a[0] for a in bones} >= {"Hips", "Spine", "Head", "LeftUpperArm", "RightLowerLeg"}
    assert np.allclose([np.linalg.norm(a[4:8]) for a in bones], 1.0, atol=1e-5)


def test_cli_stream_a_video_to_jsonl_and_vmc(server: LiveServer, short_clip: Path,
                                             tmp_path: Path) -> None:  # fmt: skip
    """`xnect-client stream --video FILE --out … --vmc …`: every frame's result, and bundles."""
    bundles: list[str] = []
    dispatcher = Dispatcher()
    dispatcher.map("/VMC/Ext/OK", lambda addr, *args: bundles.append(addr))
    osc = BlockingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    threading.Thread(target=osc.serve_forever, daemon=True).start()
    out = tmp_path / "stream.jsonl"
    try:
        target = f"127.0.0.1:{osc.server_address[1]}"
        code = cli_main(["--url", server.url, "stream", "--video", str(short_clip), "--fps", "0",
                         "--out", str(out), "--vmc", target])  # fmt: skip
        time.sleep(0.3)
    finally:
        osc.shutdown()
        osc.server_close()
    assert code == 0
    results = [FrameResult.model_validate_json(line) for line in out.read_text().splitlines()]
    assert [r.frame for r in results] == list(range(12))
    assert len(bundles) == 12


def test_stream_resumes_after_a_server_restart(server: LiveServer, frames: list[np.ndarray]
                                               ) -> None:  # fmt: skip
    """Restart the server mid-stream: the session is re-created once the new worker is
    ready, and results flow again."""
    h, w = frames[0].shape[:2]
    stop = threading.Event()
    reconnected = threading.Event()
    with Client(server.url) as client:
        session = client.create_session(camera=(w, h), backoff=Backoff(0.1, 1.0),
                                        on_reconnect=lambda s: reconnected.set())  # fmt: skip
        first_id = session.id

        def feed() -> None:
            i = 0
            while not stop.is_set():
                session.send(frames[i % len(frames)])
                i += 1
                time.sleep(0.02)

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        try:
            before = [session.next_result(timeout=120) for _ in range(5)]
            server.restart()
            assert reconnected.wait(120), "the session did not reconnect"
            after = []
            while len(after) < 5:
                r = session.next_result(timeout=120)
                if r.session_id != first_id:
                    after.append(r)
        finally:
            stop.set()
            feeder.join(10)
            session.close()
    assert session.reconnects >= 1 and session.recreated >= 1
    # it came back once the new worker's models were loaded: no frame was refused
    assert not [e for e in session.errors if e.code == "not_ready"], list(session.errors)
    assert session.id != first_id and all(r.session_id == session.id for r in after)
    assert min(r.frame for r in after) > max(r.frame for r in before)  # sequence goes on
    for r in before + after:
        check_result(r, (w, h))


def test_vmc_pose_of_real_tracked_people_matches_their_joints(
    server: LiveServer, frames: list[np.ndarray]
) -> None:
    """Stage III's rotations of real people, converted for VMC, drive a Unity humanoid whose
    bones point where the tracked joints are (Unity frame), for every person and bone, in the
    world frame on the floor (default) and in the camera frame."""
    h, w = frames[0].shape[:2]
    with Client(server.url) as client:
        skeleton = client.skeleton()
        with client.create_session(camera=(w, h)) as session:
            for f in frames[:10]:
                session.send(f)
            results = [session.next_result(timeout=120) for _ in range(10)]
    names = skeleton.names
    people = [p for r in results for p in r.people]
    assert people, "nobody tracked in 10 frames of vtest.avi"
    assert all(p.world_joints_3d is not None for p in people)
    for mirror, frame in itertools.product((False, True), ("world", "camera")):
        bones = BoneMap.from_skeleton(skeleton, mirror=mirror)
        for person in people:
            pose = person_to_vmc(person, bones, frame=frame)
            sent = dict(zip(pose.bone_names, zip(pose.bone_positions, pose.bone_rotations,
                                                 strict=True), strict=True))  # fmt: skip
            world = unity_fk(pose.root_position, pose.root_rotation, sent)
            joints = (
                world_axes(mirror) * np.asarray(person.world_joints_3d)
                if frame == "world"
                else positions_to_unity(person.joints_3d_array(), mirror)
            )
            for bone, parent in UNITY_PARENT.items():
                if parent is None:
                    continue
                child, base = BONE_JOINT[bone], BONE_JOINT[parent]
                if mirror:
                    child, base = mirrored(child), mirrored(base)
                sent_dir = world[bone] - world[parent]
                seen_dir = joints[names.index(child)] - joints[names.index(base)]
                cos = sent_dir @ seen_dir / np.linalg.norm(sent_dir) / np.linalg.norm(seen_dir)
                assert cos > np.cos(np.radians(0.5)), (person.id, bone, mirror, cos)


def mirrored(name: str) -> str:
    for a, b in (("left_", "right_"), ("right_", "left_")):
        if name.startswith(a):
            return b + name[len(a) :]
    return name


def test_vmc_of_per_frame_people_points_the_bones_at_their_joints(
    server: LiveServer, frames: list[np.ndarray]
) -> None:
    """A session without Stage III sends no rotations; the bridge solves them from the joints:
    each bone of the Unity humanoid points at its main child joint."""
    h, w = frames[0].shape[:2]
    with Client(server.url) as client:
        skeleton = client.skeleton()
        with client.create_session(camera=(w, h), tracking=False) as session:
            for f in frames[:6]:
                session.send(f)
            results = [session.next_result(timeout=120) for _ in range(6)]
    people = [p for r in results for p in r.people]
    assert people and all(p.rotations is None and p.root_relative for p in people)
    bones = BoneMap.from_skeleton(skeleton)
    names = skeleton.names
    main_child = {names[j]: names[c] for j, c in enumerate(bones.solver.main_child) if c >= 0}
    checked = 0
    for person in people:
        pose = person_to_vmc(person, bones)
        sent = dict(zip(pose.bone_names, zip(pose.bone_positions, pose.bone_rotations,
                                             strict=True), strict=True))  # fmt: skip
        world = unity_fk(pose.root_position, pose.root_rotation, sent)
        joints = positions_to_unity(person.joints_3d_array())
        for bone, parent in UNITY_PARENT.items():
            if parent is None or main_child.get(BONE_JOINT[parent]) != BONE_JOINT[bone]:
                continue
            child, base = BONE_JOINT[bone], BONE_JOINT[parent]
            sent_dir = world[bone] - world[parent]
            seen_dir = joints[names.index(child)] - joints[names.index(base)]
            cos = sent_dir @ seen_dir / np.linalg.norm(sent_dir) / np.linalg.norm(seen_dir)
            assert cos > np.cos(np.radians(0.5)), (bone, cos)
            checked += 1
    assert checked >= 10 * len(people)
