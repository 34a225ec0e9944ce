"""`xnect process`: run the pipeline over an image, a folder of images or a video file.

Writes one JSON object per frame (JSON lines) to stdout or --out; with Stage III (videos, by
default) people carry stable ids, camera-frame positions and joint angles; an animation file
(`--out motion.glb|.vrma|.fbx|.bvh|.zip|FOLDER`, or `--format`) holds each person's motion on
a rig (`--rig`) or on the user's own character (`--character`), in the floor's world frame.
The floor is found from the people's feet unless `--ground-plane` gives it: a video is read
twice, the first pass finding the floor over the whole clip, so that every world coordinate,
from the first frame on, stands on it (the second pass runs Stage III alone again on the
first pass's poses). Every result carries the floor (`floor`) and each person's world-frame
joints, root and feet (`contacts`; planted feet held by the foot lock, `--foot-lock`).

Inputs: an image; a video; a folder. A folder whose images all have the same size is one
sequence (frames of a video at 30 fps, tracked); a folder of images of different sizes, or
any folder with ``--photos``, is a set of unrelated photos: each is processed alone, every
proposal pass on each, and reported at its own size with its file name (``source``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from pydantic import ValidationError

from xnect.files import atomic_text
from xnect.media import InputError, iter_frames, probe
from xnect.pipeline.schedule import PersonStream, ScheduleOptions
from xnect.pipeline.types import FramePoses
from xnect.wire import FrameResult, GroundPlane, Intrinsics

if TYPE_CHECKING:
    from xnect.media import Frame
    from xnect.pipeline.types import PoseEstimator
    from xnect.worker.stage3 import SessionTracker


def parse_intrinsics(text: str | None) -> Intrinsics | None:
    """'fx,fy,cx,cy' (pixels) to Intrinsics (``Intrinsics.parse``); InputError with what was
    expected."""
    if text is None:
        return None
    try:
        return Intrinsics.parse(text)
    except ValueError as exc:  # pydantic's ValidationError included (NaN, inf, fx ≤ 0)
        raise InputError(
            f"--intrinsics: expected finite fx,fy,cx,cy in pixels (fx, fy > 0), got {text!r}"
        ) from exc


def parse_ground_plane(text: str | None) -> GroundPlane | None:
    """'height,pitch[,roll]' (metres, degrees) to a GroundPlane; InputError if malformed."""
    if text is None:
        return None
    try:
        return GroundPlane.parse(text)
    except ValueError as exc:  # pydantic's ValidationError included
        raise InputError(
            f"--ground-plane: expected HEIGHT,PITCH[,ROLL] (metres, degrees; height in (0, 20),"
            f" angles in (-90, 90)), got {text!r}"
        ) from exc


def frame_results(
    estimator: PoseEstimator,
    frames: Iterator[Frame],
    stream: PersonStream,
    tracker: SessionTracker,
    photos: bool = False,
    known: list[FramePoses] | None = None,
    record: list[FramePoses] | None = None,
) -> Iterator[tuple[FrameResult, list[object]]]:
    """Each frame's result and the tracker's own per-person objects (for BVH), in order.

    stream: the Stage I/II state (what regions to follow, when to run the proposals);
    tracker: Stage III (ids, camera-frame joints, rotations) or the per-frame stand-in;
    photos: unrelated photos, each reported at its own size with its file name.
    known: each frame's Stage I/II poses from an earlier pass (then the estimator is not
    run); record: a list each frame's poses are appended to.
    Stage III of a frame runs on a thread of its own while the next frame's Stage I/II runs
    (as the worker's loop does)."""

    def stage12(frame: Frame) -> FramePoses:
        found = known[frame.index] if known is not None else stream.estimate(estimator, frame.image)
        if record is not None:
            record.append(found)
        return found

    def track(frame: Frame, poses: FramePoses) -> tuple[FrameResult, list[object]]:
        people, tracked = tracker.update(frame.image, poses, frame.timestamp_us)
        h, w = frame.image.shape[:2]
        result = FrameResult(
            frame=frame.index,
            timestamp_us=frame.timestamp_us,
            width=w,
            height=h,
            source=Path(frame.source).name if photos else None,
            people=people,
            floor=tracker.floor(),
        )
        return result, tracked

    with ThreadPoolExecutor(1, "stage3") as stage3:
        tracking: Future[tuple[FrameResult, list[object]]] | None = None
        while True:
            try:
                frame = next(frames, None)
                poses = None if frame is None else stage12(frame)
            except Exception:
                if tracking is not None:  # a bad frame: the last good frame's result first
                    yield tracking.result()
                raise
            if tracking is not None:
                yield tracking.result()
            if frame is None or poses is None:
                return
            tracking = stage3.submit(track, frame, poses)


def stage3_tracker(
    intrinsics: Intrinsics | None,
    size: tuple[int, int],
    fov_deg: float,
    ground: GroundPlane | None = None,
    floor: Any = None,
    foot_lock: str = "auto",
    record: bool = False,
) -> SessionTracker:
    """The worker's Stage III tracker for a w × h video (intrinsics in px, else a horizontal
    field of view of fov_deg degrees; the floor given, else ``floor`` (a ``Floor`` a first
    pass found), else found as it goes; foot_lock: the foot lock's mode; record: keep the
    people for ``Stage3Tracker.refined``)."""
    from xnect.wire import CameraIn, SessionOptions
    from xnect.worker.stage3 import make_tracker, resolve_camera

    w, h = size
    camera = resolve_camera(CameraIn(width=w, height=h, intrinsics=intrinsics), fov_deg)
    return make_tracker(camera, ground, SessionOptions(), floor, foot_lock, record)


def output_format(out: str | None, fmt: str | None) -> str:
    """The format ``--out`` and ``--format`` ask for (``export.formats.format_for``): one
    line, exit 2, before anything runs, for a suffix nobody writes or a disagreement."""
    from xnect.export.formats import format_for

    try:
        return format_for(out, fmt)
    except ValueError as exc:
        raise InputError(str(exc)) from exc


def _progress(total: int | None, enabled: bool) -> object:
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", disable=not enabled, file=sys.stderr, leave=False)


def run(args: argparse.Namespace, out: IO[str]) -> int:
    source = Path(args.input)
    info = probe(source)
    photos = (
        info.kind == "image"
        or info.kind == "photos"
        or (info.kind == "folder" and getattr(args, "photos", False))
    )
    intrinsics = parse_intrinsics(args.intrinsics)
    ground = parse_ground_plane(getattr(args, "ground_plane", None))
    fmt = output_format(args.out, getattr(args, "format", None))
    if fmt != "jsonl" and photos:
        raise InputError(f"--out {args.out}: a {fmt} file needs a video or a folder of frames")
    if fmt != "jsonl" and args.no_track:
        raise InputError(f"--out {args.out}: a {fmt} file needs Stage III (leave --no-track out)")
    character = _read_character(args) if fmt != "jsonl" else None

    from xnect.pipeline.loading import load_estimator
    from xnect.settings import Settings

    try:  # XNECT_PROVIDERS, XNECT_PRECISION, XNECT_PROPOSAL_*, … as the worker reads them
        settings = Settings.model_validate({"host": "127.0.0.1"})  # process serves nothing
    except ValidationError as exc:  # one line: the first problem
        e = exc.errors()[0]
        where = "XNECT_" + "_".join(str(x) for x in e["loc"]).upper()
        raise InputError(f"{where}: {e['msg']}") from exc
    estimator = load_estimator(
        args.models, args.cache_dir or settings.cache_dir, settings.inference_threads,
        getattr(args, "providers", None) or settings.providers,
        getattr(args, "precision", None) or settings.precision,
        getattr(args, "landmarks", None) or ("heavy" if photos else "full"),
    )  # fmt: skip
    track = not photos and not args.no_track
    foot_lock = getattr(args, "foot_lock", None) or settings.foot_lock
    progress = info.kind != "image" and sys.stderr.isatty()
    poses: list[FramePoses] | None = None
    floor = None
    if track:
        first = next(iter_frames(source))
        h, w = first.image.shape[:2]
        schedule = ScheduleOptions.from_settings(settings)
        if ground is None:  # the first pass: the floor over the whole clip
            fov = settings.default_fov_deg
            poses, floor = _find_floor(estimator, source, schedule, intrinsics, (w, h), fov,
                                       info.frame_count, progress)  # fmt: skip
        tracker = stage3_tracker(intrinsics, (w, h), settings.default_fov_deg, ground, floor,
                                 foot_lock, record=True)  # fmt: skip
        stream = PersonStream(schedule)
    else:
        from xnect.worker.stage3 import PerFrameTracker

        tracker = PerFrameTracker()
        # photos: each on its own; --no-track video: every proposal pass on every frame
        stream = PersonStream(ScheduleOptions(every_frame=True), follow=not photos)
    bar = _progress(info.frame_count, progress)
    results: list[FrameResult] = []  # a tracked video's, written once refined
    frames = iter_frames(source)
    try:
        for result, _ in frame_results(estimator, frames, stream, tracker, photos, poses):
            if track:
                results.append(result.model_copy(update={"people": []}))
            else:
                out.write(result.model_dump_json(exclude_none=True) + "\n")
            bar.update(1)  # type: ignore[attr-defined]
    finally:
        bar.close()  # type: ignore[attr-defined]
    history: list[list[Any]] = []
    if track:  # the whole clip in view: its people refined (``tracking.refine``)
        from xnect.tracking.quality import clip_summary

        history = tracker.refined(info.fps or 30.0)  # type: ignore[attr-defined]
        floor_state = getattr(tracker, "floor_state", None)
        summary = clip_summary(history, info.fps or 30.0, floor_state)
        print(json.dumps({"summary": summary}), file=sys.stderr)
        if fmt == "jsonl":
            for result, people in zip(results, history, strict=True):
                result.people = tracker.wire(people)  # type: ignore[attr-defined]
                out.write(result.model_dump_json(exclude_none=True) + "\n")
    if fmt != "jsonl":
        written = _write_motion(args, fmt, history, info.fps or 30.0, character)
        print(json.dumps({fmt: [str(p) for p in written]}), file=sys.stderr)
    return 0


def _find_floor(
    estimator: PoseEstimator,
    source: Path,
    schedule: ScheduleOptions,
    intrinsics: Intrinsics | None,
    size: tuple[int, int],
    fov_deg: float,
    total: int | None,
    progress: bool,
) -> tuple[list[FramePoses], Any]:
    """The first pass over a clip: Stage I–III on every frame, to find the floor over the
    whole clip before any world coordinate is written. Returns each frame's poses (the
    second pass runs Stage III again on them, from the first frame on that floor) and the
    floor found (None: not found; the second pass then starts from the default as live
    sessions do)."""
    tracker = stage3_tracker(intrinsics, size, fov_deg, foot_lock="off")
    stream = PersonStream(schedule)
    poses: list[FramePoses] = []
    bar = _progress(total, progress)
    try:
        for _ in frame_results(estimator, iter_frames(source), stream, tracker, record=poses):
            bar.update(1)  # type: ignore[attr-defined]
    finally:
        bar.close()  # type: ignore[attr-defined]
    return poses, getattr(tracker, "estimated_floor", None)


def _read_character(args: argparse.Namespace) -> tuple[bytes, str, dict[str, str] | None] | None:
    """--character FILE (a humanoid GLB or VRM) and --bone-map FILE (JSON) read, or None."""
    path = getattr(args, "character", None)
    if path is None:
        if getattr(args, "bone_map", None):
            raise InputError("--bone-map: it names a character's bones; give --character too")
        return None
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"--character {path}: cannot be read ({exc.strerror})") from exc
    from xnect.export.retarget import humanoid_map, parse_bone_map, read_character

    bone_map = None
    if getattr(args, "bone_map", None):
        try:
            bone_map = parse_bone_map(Path(args.bone_map).read_text(encoding="utf-8"),
                                      args.bone_map)  # fmt: skip
        except (OSError, ValueError) as exc:
            raise InputError(f"--bone-map {args.bone_map}: {exc}") from exc
    try:  # its humanoid found before the clip is processed: a bad character fails at once
        humanoid_map(read_character(data, Path(path).name), bone_map)
    except ValueError as exc:
        raise InputError(f"--character {path}: {exc}") from exc
    return data, Path(path).name, bone_map


def _write_motion(
    args: argparse.Namespace,
    fmt: str,
    history: list[list[Any]],
    fps: float,
    character: tuple[bytes, str, dict[str, str] | None] | None,
) -> list[Path]:
    """The tracked people as ``fmt`` at --out (``export.formats.write_motion``; BVH in the
    camera frame through ``tracking.bvh`` as before)."""
    min_seconds = getattr(args, "min_seconds", 0.0)
    rig = getattr(args, "rig", None)
    if fmt == "bvh" and getattr(args, "frame", "world") == "camera":
        from xnect.tracking.bvh import write_bvh

        out = Path(args.out)
        if out.suffix:
            raise InputError(f"--out {out}: --frame camera writes a folder of BVH files")
        paths = write_bvh(history, fps, out, min_seconds, "camera", rig=rig or "xnect")
        return list(paths.values())
    from xnect.export.formats import write_motion
    from xnect.export.motion import people_motions

    motions = people_motions(history, fps, min_seconds)
    try:
        return write_motion(
            fmt, motions, Path(args.out), rig=rig,
            character=None if character is None else character[0],
            character_name="" if character is None else character[1],
            bone_map=None if character is None else character[2],
            person=getattr(args, "person", None), min_seconds=min_seconds,
        )  # fmt: skip
    except ValueError as exc:  # ExportError: one line
        raise InputError(str(exc)) from exc


def main(args: argparse.Namespace) -> int:
    """Entry point of `xnect process`; clear one-line errors, exit 2 on bad input and 1 when
    the models cannot be built."""
    from xnect_models.build import BuildError
    from xnect_models.cache import ManifestError
    from xnect_models.fetch import FetchError

    from xnect.pipeline.loading import ModelsError

    try:
        with ExitStack() as stack:
            fmt = output_format(args.out, getattr(args, "format", None))
            if args.out is not None and fmt == "jsonl":
                out: IO[str] = stack.enter_context(atomic_text(Path(args.out)))
            else:
                out = sys.stdout
            return run(args, out)
    except (InputError, ModelsError) as exc:
        print(f"xnect process: error: {exc}", file=sys.stderr)
        return 2
    except (BuildError, FetchError, ManifestError) as exc:
        print(f"xnect process: models: {exc}", file=sys.stderr)
        return 1
