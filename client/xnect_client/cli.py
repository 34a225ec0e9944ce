"""`xnect-client`: stream a camera or a video, upload a clip, watch a session, drive a VMC
receiver. The server is --url (or $XNECT_URL, default http://127.0.0.1:8000); --api-key (or
$XNECT_API_KEY) when the server asks for one.

  xnect-client stream --camera 0 --vmc 127.0.0.1:39539     webcam to a game engine (VMC)
  xnect-client stream --video clip.mp4 --out results.jsonl
  xnect-client upload clip.mp4 --out motion.glb               a clip's motion: .glb, .fbx,
                                                               .vrma, .bvh, .zip or .jsonl
  xnect-client subscribe SESSION_ID --record session.jsonl    results from the zenoh bus
  xnect-client people SESSION_ID --token TOKEN                 ids, time seen, root positions
  xnect-client vmc SESSION_ID --to 127.0.0.1:39539            a running session to VMC
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

from xnect_client.client import DEFAULT_URL, DEFAULT_ZENOH, Client
from xnect_client.errors import (
    ServerUnreachableError,
    SessionClosedError,
    StreamFrameError,
    XnectError,
)
from xnect_client.formats import RIGS, SUFFIXES, format_of
from xnect_client.models import FrameResult, StreamError


def _log(*parts: object) -> None:
    print("xnect-client:", *parts, file=sys.stderr, flush=True)


def _client(args: argparse.Namespace) -> Client:
    return Client(args.url, api_key=args.api_key)


def _parse_floats(text: str | None, n: int, what: str) -> list[float] | None:
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n:
        raise ValueError(f"{what} {text!r}: expected {n} comma-separated numbers")
    return values


@contextlib.contextmanager
def _output(path: str | None) -> Iterator[IO[str] | None]:
    """A JSON-lines file written to PATH.partial and renamed on success; '-' is stdout."""
    if path is None:
        yield None
    elif path == "-":
        yield sys.stdout
    else:
        target = Path(path)
        part = target.with_name(target.name + ".partial")
        with part.open("w") as fh:
            yield fh
        part.replace(target)


def _frames(args: argparse.Namespace) -> tuple[Any, float | None]:
    """An opened cv2.VideoCapture and the pacing fps (None: as fast as results come)."""
    import cv2

    if args.video is not None:
        if not Path(args.video).is_file():
            raise ValueError(f"--video {args.video}: no such file")
        cap = cv2.VideoCapture(args.video)
        native = cap.get(cv2.CAP_PROP_FPS) or 0.0
        fps = args.fps if args.fps is not None else (native or None)
    else:
        cap = cv2.VideoCapture(int(args.camera))
        fps = args.fps
    if not cap.isOpened():
        source = args.video if args.video is not None else f"camera {args.camera}"
        raise ValueError(f"{source}: OpenCV cannot open it")
    return cap, (fps if fps and fps > 0 else None)


def _overlay(image: Any, result: FrameResult) -> Any:
    import cv2

    out = image.copy()
    for person in result.people:
        for (x, y), c in zip(person.joints_2d, person.confidence, strict=False):
            if c > 0.2:
                cv2.circle(out, (int(x), int(y)), 3, (0, 255, 0), -1)
        if person.id is not None and person.joints_2d:
            x, y = person.joints_2d[0]
            cv2.putText(out, str(person.id), (int(x), int(y) - 8), cv2.FONT_HERSHEY_SIMPLEX,
                        0.6, (0, 255, 255), 2)  # fmt: skip
    return out


def cmd_stream(args: argparse.Namespace) -> int:
    import cv2

    cap, fps = _frames(args)
    ok, first = cap.read()
    if not ok:
        raise ValueError("the source gave no frame")
    h, w = first.shape[:2]
    intrinsics = _parse_floats(args.intrinsics, 4, "--intrinsics")
    sender = None
    out_path = args.out if args.out is not None or args.vmc or args.show else "-"
    with _client(args) as client, _output(out_path) as out:
        if args.vmc is not None:
            from xnect_client.vmc import VmcSender, parse_target

            host, port = parse_target(args.vmc)
            sender = VmcSender(client.skeleton(), host, port, person_id=args.person,
                               mirror=args.mirror, hold_s=args.hold,
                               on_switch=_report_switch)  # fmt: skip
            _log(f"VMC to {host}:{port}")
        session = client.create_session(
            camera=(w, h), fov_deg=args.fov, intrinsics=intrinsics, tracking=not args.no_track
        )
        _log(f"session {session.id}; viewer: {client.viewer_url(session.id, session.token)}")
        show = args.show
        if show:
            try:
                cv2.namedWindow("xnect")
            except cv2.error:
                import webbrowser

                _log("this OpenCV has no window support: opening the browser viewer instead")
                webbrowser.open(client.viewer_url(session.id, session.token))
                show = False
        latest: dict[str, Any] = {}
        stop = threading.Event()
        t0 = time.monotonic()

        def read_results() -> None:
            while True:
                try:
                    result = session.next_result()
                except StreamFrameError as exc:
                    _log(f"error: {exc}")
                    continue
                except SessionClosedError:
                    break
                latest["result"] = result
                if out is not None:
                    out.write(result.model_dump_json(exclude_none=True) + "\n")
                if sender is not None:
                    sender.send(result)
            stop.set()

        reader = threading.Thread(target=read_results, daemon=True)
        reader.start()
        frame, n = first, 0
        try:
            while frame is not None and (args.frames is None or n < args.frames):
                start = time.monotonic()
                session.send(frame)
                n += 1
                if show and "result" in latest:
                    cv2.imshow("xnect", _overlay(frame, latest["result"]))
                    if cv2.waitKey(1) & 0xFF in (27, ord("q")):
                        break
                if fps is not None:
                    time.sleep(max(0.0, 1.0 / fps - (time.monotonic() - start)))
                ok, frame = cap.read()
                if not ok:
                    frame = None
            deadline = time.monotonic() + 10.0
            while session.received + len(session.errors) < session.sent and \
                    time.monotonic() < deadline:  # fmt: skip
                time.sleep(0.05)
        except KeyboardInterrupt:
            pass
        finally:
            session.close()
            reader.join(5.0)
            cap.release()
            if sender is not None:
                sender.close()
        dt = time.monotonic() - t0
        _log(f"sent {session.sent} frames, {session.received} results, "
             f"{len(session.errors)} errors, {session.reconnects} reconnects in {dt:.1f} s "
             f"({session.received / dt if dt else 0:.1f} results/s)")  # fmt: skip
    return 0


def cmd_upload(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    out = Path(args.out) if args.out else Path(args.file).with_suffix(".jsonl")
    fmt = format_of(out)  # an unknown suffix: one line, exit 2, nothing uploaded
    if fmt == "jsonl" and (args.rig is not None or args.person is not None):
        motion = ", ".join(s for s, f in SUFFIXES.items() if f != "jsonl")
        raise ValueError(
            f"--out {out}: JSON lines hold every person on our skeleton; --rig and --person "
            f"are for the motion files ({motion})"
        )
    character, bone_map = _character_of(args, fmt, out)
    intrinsics = _parse_floats(args.intrinsics, 4, "--intrinsics")
    ground = None
    if args.ground_plane is not None:
        n = len(args.ground_plane.split(","))
        ground = _parse_floats(args.ground_plane, n if n in (2, 3) else 2, "--ground-plane")
    size = Path(args.file).stat().st_size if Path(args.file).is_file() else None
    with _client(args) as client:
        with tqdm(total=size, unit="B", unit_scale=True, desc="upload", file=sys.stderr,
                  disable=args.quiet) as bar:  # fmt: skip
            done = [0]

            def on_bytes(sent: int, total: int | None) -> None:
                bar.update(sent - done[0])
                done[0] = sent

            clip = client.upload_clip(args.file, fov_deg=args.fov, intrinsics=intrinsics,
                                      tracking=not args.no_track, progress=on_bytes,
                                      ground_plane=ground)  # fmt: skip
        _log(f"clip {clip.id} {clip.state}")
        if character is not None:  # checked by the worker at once; a bad one: nothing kept
            try:
                kept = client.put_character(clip.id, clip.token, character, bone_map)
            except Exception:
                client.delete_clip(clip.id, clip.token)
                raise
            _log(f"character {kept['name']}: {kept['bones']} humanoid bones")
        with tqdm(total=clip.frames_total, unit="frame", desc="process", file=sys.stderr,
                  disable=args.quiet) as bar:  # fmt: skip

            def on_clip(c: Any) -> None:
                if c.frames_total and bar.total != c.frames_total:
                    bar.total = c.frames_total
                bar.update(c.frames_done - bar.n)

            final = client.wait_clip(clip.id, timeout=args.timeout, progress=on_clip)
        paths = client.download_clip(clip.id, clip.token, out, fmt, rig=args.rig,
                                     person=args.person,
                                     character=character is not None)  # fmt: skip
    _log(
        f"{final.frames_done} frames, {final.people} people"
        + (f", {final.fps:.1f} fps" if final.fps else "")
        + ": "
        + ", ".join(map(str, paths))
    )
    return 0


def _character_of(
    args: argparse.Namespace, fmt: str, out: Path
) -> tuple[Path | None, dict[str, str] | None]:
    """--character FILE and --bone-map FILE, checked before anything is uploaded."""
    if args.character is None:
        if args.bone_map is not None:
            raise ValueError("--bone-map: it names a character's bones; give --character too")
        return None, None
    if fmt not in ("glb", "fbx") or args.rig is not None:
        raise ValueError(f"--character: the character is written as .glb or .fbx on its own "
                         f"bones (no --rig), not {out}")  # fmt: skip
    path = Path(args.character)
    if not path.is_file():
        raise ValueError(f"--character {path}: no such file")
    bone_map = None
    if args.bone_map is not None:
        try:
            loaded = json.loads(Path(args.bone_map).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ValueError(f"--bone-map {args.bone_map}: {exc}") from exc
        if not isinstance(loaded, dict):
            raise ValueError(f"--bone-map {args.bone_map}: expected a JSON object")
        bone_map = {str(k): str(v) for k, v in loaded.items()}
    return path, bone_map


def _results(args: argparse.Namespace, client: Client) -> Iterator[FrameResult]:
    """A session's results: its WebSocket when --token is given, else the zenoh bus."""
    if args.token:
        for item in client.watch(args.session_id, args.token):
            if isinstance(item, StreamError):
                _log(f"frame {item.frame}: {item.code}: {item.message}")
            else:
                yield item
        return
    sub = client.subscribe(args.session_id, args.zenoh or [DEFAULT_ZENOH])
    with sub:
        yield from sub


def cmd_subscribe(args: argparse.Namespace) -> int:
    n = 0
    with _client(args) as client, _output(args.record) as record:
        try:
            for result in _results(args, client):
                line = result.model_dump_json(exclude_none=True)
                if record is not None:
                    record.write(line + "\n")
                if not args.quiet:
                    print(line, flush=True)
                n += 1
                if args.frames is not None and n >= args.frames:
                    break
        except KeyboardInterrupt:
            pass
    _log(f"{n} results")
    return 0


def _report_switch(new: int | None, old: int | None) -> None:
    if old is None:
        _log(f"VMC: following person {new} (the nearest); --person ID to pick another")
    else:
        _log(f"VMC: person {old} lost; now following person {new} (the nearest)")


def cmd_people(args: argparse.Namespace) -> int:
    """The people of a session over its next results: id, frames seen, first/last time,
    last root position (m; world frame on the floor when the server gives it, else camera
    frame) — the ids `--person` takes."""
    seen: dict[int, dict[str, Any]] = {}
    n = 0
    with _client(args) as client:
        for result in _results(args, client):
            n += 1
            for p in result.people:
                if p.id is None:
                    continue
                row = seen.setdefault(p.id, {"frames": 0, "first_s": result.timestamp_us / 1e6})
                row["frames"] += 1
                row["last_s"] = result.timestamp_us / 1e6
                row["root"] = p.world_root_position or p.root_position
                row["frame"] = "world" if p.world_root_position else "camera"
            if n >= args.frames:
                break
    frames = {row.get("frame", "camera") for row in seen.values()}
    axes = "world: x left, y up, z away" if frames == {"world"} else "camera frame"
    print(f"{'id':>4} {'frames':>6} {'first s':>9} {'last s':>9}  root position (m, {axes})")
    for pid, row in sorted(seen.items()):
        root = "" if row["root"] is None else ", ".join(f"{v:+.2f}" for v in row["root"])
        print(f"{pid:>4} {row['frames']:>6} {row['first_s']:>9.2f} {row['last_s']:>9.2f}  {root}")
    _log(f"{len(seen)} people over {n} results")
    return 0


def cmd_vmc(args: argparse.Namespace) -> int:
    from xnect_client.vmc import VmcSender, parse_target

    host, port = parse_target(args.to)
    n = 0
    with _client(args) as client:
        skeleton = client.skeleton()
        with VmcSender(skeleton, host, port, person_id=args.person, mirror=args.mirror,
                       root_translation=not args.no_root_translation, hold_s=args.hold,
                       on_switch=_report_switch, frame=args.frame) as sender:  # fmt: skip
            _log(f"session {args.session_id} to VMC {host}:{port}")
            try:
                for result in _results(args, client):
                    sender.send(result)
                    n += 1
                    if args.frames is not None and n >= args.frames:
                        break
            except KeyboardInterrupt:
                pass
    _log(f"{n} frames sent to {host}:{port}")
    return 0


def _server_options(parser: argparse.ArgumentParser, url: Any, key: Any) -> None:
    parser.add_argument(
        "--url", default=url, help=f"server base URL (default: $XNECT_URL or {DEFAULT_URL})"
    )
    parser.add_argument("--api-key", default=key, help="API key (default: $XNECT_API_KEY)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="xnect-client", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    _server_options(parser, os.environ.get("XNECT_URL", DEFAULT_URL),
                    os.environ.get("XNECT_API_KEY"))  # fmt: skip
    # the same options after the subcommand (xnect-client stream --url ...) win
    common = argparse.ArgumentParser(add_help=False)
    _server_options(common, argparse.SUPPRESS, argparse.SUPPRESS)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("stream", parents=[common],
                       help="stream a camera or a video file, print/forward results")  # fmt: skip
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--camera", type=int, help="camera index (OpenCV)")
    src.add_argument("--video", help="video file")
    p.add_argument(
        "--fps",
        type=float,
        default=None,
        help="send rate (default: the video's own rate; 0: as fast as results come)",
    )
    p.add_argument("--frames", type=int, default=None, help="stop after N frames")
    p.add_argument("--show", action="store_true", help="overlay window (or the browser viewer)")
    p.add_argument(
        "--out",
        default=None,
        help="JSON lines file ('-': stdout, the default without --vmc/--show)",
    )
    p.add_argument("--vmc", default=None, metavar="HOST:PORT", help="also send to a VMC receiver")
    p.add_argument("--person", type=int, default=None, help="VMC: person id (default nearest)")
    p.add_argument("--mirror", action="store_true", help="VMC: mirror the avatar")
    p.add_argument(
        "--hold",
        type=float,
        default=2.0,
        help="VMC: keep the followed person through gaps this long, s (2)",
    )
    p.add_argument("--fov", type=float, default=None, help="horizontal field of view, degrees")
    p.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy in pixels")
    p.add_argument("--no-track", action="store_true", help="per-frame poses (no Stage III)")
    p.set_defaults(func=cmd_stream)

    p = sub.add_parser("upload", parents=[common], help="upload a clip, wait, download its motion")
    p.add_argument("file")
    p.add_argument(
        "--out",
        default=None,
        help="the motion file; its suffix names the format: .glb (animated armatures), .fbx "
        "(through the worker's Blender), .vrma (one person, VRM), .bvh (one file per person), "
        ".zip (the BVH files), .jsonl (every frame's result; the default: FILE.jsonl)",
    )
    p.add_argument(
        "--rig",
        choices=RIGS,
        default=None,
        help="bone names of .bvh/.zip (default xnect), .glb/.fbx (default mixamo)",
    )
    p.add_argument(
        "--person",
        type=int,
        default=None,
        help="that person's id only (.vrma: default the one seen longest)",
    )
    p.add_argument(
        "--character",
        default=None,
        metavar="AVATAR.glb|.vrm",
        help="your own humanoid (GLB or VRM): --out .glb/.fbx is it with the motion on its "
        "bones (the person seen longest unless --person)",
    )
    p.add_argument("--bone-map", default=None, metavar="MAP.json",
                   help="--character: humanoid bone (or xnect joint) → its bone name")  # fmt: skip
    p.add_argument("--fov", type=float, default=None)
    p.add_argument("--intrinsics", default=None)
    p.add_argument(
        "--ground-plane",
        default=None,
        metavar="HEIGHT,PITCH[,ROLL]",
        help="the floor, if known (m, degrees); default: the worker finds it",
    )
    p.add_argument("--no-track", action="store_true")
    p.add_argument("--timeout", type=float, default=None, help="seconds to wait for the result")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_upload)

    for name, func, text in (
        ("subscribe", cmd_subscribe, "print (and record) a session's results"),
        ("people", cmd_people, "list a session's people: ids (for --person), time seen, root"),
        ("vmc", cmd_vmc, "send a session's person to a VMC receiver (VSeeFace, EVMC4U, ...)"),
    ):
        p = sub.add_parser(name, parents=[common], help=text)
        p.add_argument("session_id")
        p.add_argument(
            "--zenoh",
            action="append",
            default=None,
            metavar="ENDPOINT",
            help=f"zenoh endpoint of the worker (default {DEFAULT_ZENOH})",
        )
        p.add_argument(
            "--token",
            default=None,
            help="session token: read the session's WebSocket instead of zenoh",
        )
        p.add_argument("--frames", type=int, default=None, help="stop after N results")
        if name == "subscribe":
            p.add_argument("--record", default=None, metavar="FILE", help="JSON lines file")
            p.add_argument("--quiet", action="store_true", help="do not print results")
        elif name == "people":
            p.set_defaults(frames=30)
        else:
            p.add_argument("--to", default="127.0.0.1:39539", metavar="HOST:PORT")
            p.add_argument("--person", type=int, default=None, help="person id (default nearest)")
            p.add_argument("--mirror", action="store_true", help="mirror the avatar")
            p.add_argument(
                "--hold",
                type=float,
                default=2.0,
                help="keep the followed person through gaps this long, s (2)",
            )
            p.add_argument("--no-root-translation", action="store_true",
                           help="keep the avatar's root at the origin")  # fmt: skip
            p.add_argument(
                "--frame",
                choices=["world", "camera"],
                default="world",
                help="world: the avatar on the floor the server found (default); camera: "
                "camera-relative root",
            )
        p.set_defaults(func=func)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ServerUnreachableError as exc:
        _log(f"error: {exc}")
        if "zenoh" not in str(exc):
            _log(f"is a worker running at {args.url}? Start one there with `make serve` (or "
                 "`xnect serve`), or point at yours with --url URL or XNECT_URL")  # fmt: skip
        return 2
    except (XnectError, ValueError, FileNotFoundError, TimeoutError) as exc:
        _log(f"error: {exc}")
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
