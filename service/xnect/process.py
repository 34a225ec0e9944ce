"""`xnect process`: run the pipeline over an image, a folder of images or a video file.

Writes one JSON object per frame (JSON lines) to stdout or --out; with Stage III (videos, by
default) people carry stable ids, camera-frame positions and joint angles; `--format bvh
--out DIR` writes one BVH per person id, on the floor's world frame by default (`--frame`).
The floor is found from the people's feet unless `--ground-plane` gives it; every result
carries it (`floor`) and each person's world-frame joints and root.

Inputs: an image; a video; a folder. A folder whose images all have the same size is one
sequence (frames of a video at 30 fps, tracked); a folder of images of different sizes, or
any folder with ``--photos``, is a set of unrelated photos: each is processed alone, every
proposal pass on each, and reported at its own size with its file name (``source``).
"""

from __future__ import annotations

import argparse
import itertools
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
from xnect.wire import FrameResult, GroundPlane, Intrinsics

if TYPE_CHECKING:
    from xnect.media import Frame
    from xnect.pipeline.types import FramePoses, PoseEstimator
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
) -> Iterator[tuple[FrameResult, list[object]]]:
    """Each frame's result and the tracker's own per-person objects (for BVH), in order.

    stream: the Stage I/II state (what regions to follow, when to run the proposals);
    tracker: Stage III (ids, camera-frame joints, rotations) or the per-frame stand-in;
    photos: unrelated photos, each reported at its own size with its file name.
    Stage III of a frame runs on a thread of its own while the next frame's Stage I/II runs
    (as the worker's loop does)."""

    def stage12(frame: Frame) -> FramePoses:
        return stream.estimate(estimator, frame.image)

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
) -> SessionTracker:
    """The worker's Stage III tracker for a w × h video (intrinsics in px, else a horizontal
    field of view of fov_deg degrees; the floor given, else found)."""
    from xnect.wire import CameraIn, SessionOptions
    from xnect.worker.stage3 import make_tracker, resolve_camera

    w, h = size
    camera = resolve_camera(CameraIn(width=w, height=h, intrinsics=intrinsics), fov_deg)
    return make_tracker(camera, ground, SessionOptions())


JSONL_SUFFIXES = (".jsonl", ".json", ".ndjson")


def check_output(out: str | None, fmt: str) -> None:
    """Refuse an --out the chosen format cannot write (never JSON lines in motion.fbx)."""
    if out is None:
        return
    suffix = Path(out).suffix.lower()
    if fmt == "bvh":
        if suffix and not Path(out).is_dir():
            raise InputError(
                f"--out {out}: --format bvh writes a folder (person_<id>.bvh and index.json); "
                "give a folder name"
            )
        return
    if suffix == ".bvh":
        raise InputError(f"--out {out}: for BVH use --format bvh --out FOLDER")
    if suffix not in JSONL_SUFFIXES:
        raise InputError(
            f"--out {out}: unknown output format {suffix or '(no extension)'!r}; expected "
            f"{', '.join(JSONL_SUFFIXES)} (JSON lines) or --format bvh --out FOLDER"
        )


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
    if args.format == "bvh" and (args.out is None or photos):
        raise InputError("--format bvh needs a video or a folder of frames and --out DIR")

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
    frames = iter_frames(source)
    track = not photos and not args.no_track
    if track:
        first = next(frames)
        h, w = first.image.shape[:2]
        frames = itertools.chain([first], frames)
        tracker = stage3_tracker(intrinsics, (w, h), settings.default_fov_deg, ground)
        stream = PersonStream(ScheduleOptions.from_settings(settings))
    else:
        from xnect.worker.stage3 import PerFrameTracker

        tracker = PerFrameTracker()
        # photos: each on its own; --no-track video: every proposal pass on every frame
        stream = PersonStream(ScheduleOptions(every_frame=True), follow=not photos)
    bar = _progress(info.frame_count, info.kind != "image" and sys.stderr.isatty())
    history: list[list[object]] = []
    try:
        for result, tracked in frame_results(estimator, frames, stream, tracker, photos):
            if args.format == "jsonl":
                out.write(result.model_dump_json(exclude_none=True) + "\n")
            else:
                history.append(tracked)
            bar.update(1)  # type: ignore[attr-defined]
    finally:
        bar.close()  # type: ignore[attr-defined]
    if args.format == "bvh":
        from xnect.tracking.bvh import write_bvh

        people: Any = history  # the trackers' TrackedPerson lists
        paths = write_bvh(people, info.fps or 30.0, Path(args.out), args.min_seconds,
                          getattr(args, "frame", "world"))  # fmt: skip
        print(json.dumps({"bvh": {str(k): str(v) for k, v in paths.items()}}), file=sys.stderr)
    return 0


def main(args: argparse.Namespace) -> int:
    """Entry point of `xnect process`; clear one-line errors, exit 2 on bad input and 1 when
    the models cannot be built."""
    from xnect_models.build import BuildError
    from xnect_models.cache import ManifestError
    from xnect_models.fetch import FetchError

    from xnect.pipeline.loading import ModelsError

    try:
        with ExitStack() as stack:
            check_output(args.out, args.format)
            if args.out is not None and args.format == "jsonl":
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
