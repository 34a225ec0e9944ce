"""Clip jobs: uploaded videos processed in the background, state in SQLite.

Files of clip ``<id>`` live in ``<data_dir>/clips/<id>/``: ``input`` (the video),
``result.jsonl`` (one FrameResult per frame) and ``result_motion.npz`` (each tracked person's
``PersonMotion``, ``export.formats.save_motions``), from which every motion format is written
when first asked for (``export_result``: ``export_<format>_<rig>_<person>.<ext>``, kept for
the next request). Clips finished by a worker before that kept ``result_bvh.zip`` (one BVH
per person id) instead; it is still served as their BVH. Results are written to ``*.partial``
and renamed into place before the job is marked done (exports: built in a ``*.partial``
folder and renamed), so a result file is never half-written. On start, jobs left ``running``
by a killed worker go back to ``queued`` and run again from the first frame.

A tracked clip without a given floor is read twice: the first pass (Stage I–III, nothing
written) finds the floor over the whole clip and keeps each frame's Stage I/II poses; the
second runs Stage III afresh on those poses, on that floor from the first frame (the foot lock
on). The second pass takes ``SECOND_PASS_BATCH`` times as many frames a step (no models run),
and the progress counts both passes. A tracked clip's people are then refined with the whole
clip in view (``tracking.refine``) and its results written, on a thread of its own (seconds
of work that live sessions do not wait for); the job is done when that is over.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import shutil
import sqlite3
import tempfile
import threading
import time
import zipfile
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np

from xnect.export.rigs import Rig
from xnect.files import PARTIAL, atomic_path, atomic_text, durable_replace
from xnect.pipeline.schedule import PersonStream
from xnect.pipeline.types import FramePoses, PoseEstimator, StageTimings
from xnect.security import new_token
from xnect.wire import (
    CameraIn,
    ClipState,
    ClipSummary,
    FrameResult,
    GroundPlane,
    SessionOptions,
)
from xnect.worker.metrics import Metrics
from xnect.worker.registry import now_us
from xnect.worker.stage3 import CameraSpec, SessionTracker, resolve_camera

log = logging.getLogger("xnect.clips")

INPUT_NAME = "input"
JSONL_NAME = "result.jsonl"
SUMMARY_NAME = "summary.json"
CHARACTER_NAME = "character.glb"  # a user's character (GLB or VRM), PUT .../character
CHARACTER_INFO = "character.json"  # its name, size, humanoid bones found, bone map
SECOND_PASS_BATCH = 4  # the second pass runs Stage III alone: this many times clip_batch a step
FINISH_WAIT_S = 0.02  # a step waits this long for a clip's finishing thread (live frames wait)
MOTION_NAME = "result_motion.npz"
BVH_ZIP_NAME = "result_bvh.zip"  # what clips finished before MOTION_NAME kept
EXTENSIONS = {"bvh": "bvh", "glb": "glb", "vrma": "vrma", "fbx": "fbx"}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS clips (
    id TEXT PRIMARY KEY,
    token TEXT NOT NULL,
    state TEXT NOT NULL,
    reason TEXT,
    filename TEXT,
    bytes INTEGER NOT NULL,
    width INTEGER,
    height INTEGER,
    video_fps REAL,
    frames_total INTEGER,
    frames_done INTEGER NOT NULL DEFAULT 0,
    fps REAL,
    people INTEGER,
    camera TEXT NOT NULL,
    options TEXT NOT NULL,
    ground TEXT,
    attempts INTEGER NOT NULL DEFAULT 0,
    created_us INTEGER NOT NULL,
    updated_us INTEGER NOT NULL
)
"""


@dataclass(frozen=True)
class ClipRow:
    id: str
    token: str
    state: ClipState
    reason: str | None
    filename: str | None
    bytes: int
    width: int | None
    height: int | None
    video_fps: float | None
    frames_total: int | None
    frames_done: int
    fps: float | None
    people: int | None
    camera: str
    options: str
    attempts: int
    created_us: int
    updated_us: int
    ground: str | None = None  # GroundPlane JSON: the floor, when the upload gave it

    @property
    def progress(self) -> float:
        if self.state == "done":
            return 1.0
        if not self.frames_total:
            return 0.0
        return min(1.0, self.frames_done / self.frames_total)


@dataclass(frozen=True)
class VideoInfo:
    width: int
    height: int
    fps: float | None
    frame_count: int | None


class ClipError(ValueError):
    def __init__(self, message: str, status: int = 422) -> None:
        super().__init__(message)
        self.message = message
        self.status = status


def probe_video(path: Path, max_width: int, max_height: int) -> VideoInfo:
    """Check with OpenCV that `path` is a video whose first frame decodes; its size and rate."""
    with path.open("rb") as fh:
        head = fh.read(16)
    if head.startswith((b"\xff\xd8\xff", b"\x89PNG")):
        raise ClipError("upload is a still image, not a video: send it to a session's /frames", 415)
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise ClipError("upload is not a video OpenCV can open (unknown container)", 415)
        ok, frame = cap.read()
        if not ok or frame is None:
            raise ClipError("upload is not a decodable video: no frame could be read", 415)
        h, w = frame.shape[:2]
        if w > max_width or h > max_height:
            raise ClipError(f"video size {w}x{h}: the limit is {max_width}x{max_height}", 413)
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        return VideoInfo(w, h, fps if 0 < fps < 1000 else None, count if count > 0 else None)
    finally:
        cap.release()


class ClipStore:
    """SQLite job table plus the clip folders. Thread-safe (one connection, one lock).

    A failure that cannot be written (the disk is full: SQLite cannot grow its log) is kept
    in memory, shown by ``get``, ``list`` and ``counts``, and written by the next ``flush``
    that can (the clip runner calls it between jobs); before, such a job stayed ``running``
    until the worker restarted."""

    def __init__(self, data_dir: Path) -> None:
        self.root = data_dir / "clips"
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._unwritten: dict[str, str] = {}  # clip id → the reason it failed
        self._db = sqlite3.connect(
            str(data_dir / "clips.db"), check_same_thread=False, isolation_level=None
        )
        self._db.row_factory = sqlite3.Row
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute(_SCHEMA)
            columns = {r["name"] for r in self._db.execute("PRAGMA table_info(clips)")}
            if "ground" not in columns:  # a database from before clips could give the floor
                self._db.execute("ALTER TABLE clips ADD COLUMN ground TEXT")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def folder(self, clip_id: str) -> Path:
        return self.root / clip_id

    def new_upload(self) -> tuple[str, Path]:
        """A fresh clip id and the folder its upload streams into."""
        clip_id = secrets.token_hex(8)
        folder = self.folder(clip_id)
        folder.mkdir(parents=True)
        return clip_id, folder

    def recover(self) -> list[str]:
        """After a restart: running jobs back to queued, partial files and orphan uploads
        removed. Returns the ids re-queued."""
        with self._lock:
            rows = self._db.execute("SELECT id FROM clips WHERE state='running'").fetchall()
            ids = [r["id"] for r in rows]
            self._db.execute(
                "UPDATE clips SET state='queued', frames_done=0, fps=NULL, updated_us=? "
                "WHERE state='running'",
                (now_us(),),
            )
            known = {r["id"] for r in self._db.execute("SELECT id FROM clips").fetchall()}
        for folder in self.root.iterdir():
            if folder.name not in known:
                shutil.rmtree(folder, ignore_errors=True)
                continue
            for f in folder.glob("*" + PARTIAL):  # a result's file, or an export's folder
                if f.is_dir():
                    shutil.rmtree(f, ignore_errors=True)
                else:
                    f.unlink(missing_ok=True)
        if ids:
            log.info("clip jobs re-queued after restart", extra={"clips": ids})
        return ids

    def insert(
        self, clip_id: str, filename: str | None, size: int, info: VideoInfo, camera: CameraIn,
        options: SessionOptions, ground: GroundPlane | None = None,
    ) -> ClipRow:  # fmt: skip
        t = now_us()
        with self._lock:
            self._db.execute(
                "INSERT INTO clips (id, token, state, filename, bytes, width, height, video_fps,"
                " frames_total, camera, options, ground, created_us, updated_us)"
                " VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    clip_id, new_token(), filename, size, info.width, info.height,
                    info.fps, info.frame_count, camera.model_dump_json(),
                    options.model_dump_json(),
                    None if ground is None else ground.model_dump_json(), t, t,
                ),
            )  # fmt: skip
        row = self.get(clip_id)
        assert row is not None
        return row

    def get(self, clip_id: str) -> ClipRow | None:
        with self._lock:
            r = self._db.execute("SELECT * FROM clips WHERE id=?", (clip_id,)).fetchone()
            return self._row(r) if r is not None else None

    def list(self) -> list[ClipRow]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM clips ORDER BY created_us").fetchall()
            return [self._row(r) for r in rows]

    def _row(self, r: sqlite3.Row) -> ClipRow:
        row = dict(r)
        if (reason := self._unwritten.get(row["id"])) is not None:
            row.update(state="failed", reason=reason)
        return ClipRow(**row)

    def counts(self) -> dict[str, int]:
        """Jobs by state; a failure kept in memory counts as failed (as ``get`` shows it)."""
        with self._lock:
            rows = self._db.execute("SELECT state, COUNT(*) AS n FROM clips GROUP BY state")
            got = {r["state"]: int(r["n"]) for r in rows.fetchall()}
            if self._unwritten:  # almost never: only after a disk filled up
                ids = tuple(self._unwritten)
                marks = ",".join("?" * len(ids))
                for r in self._db.execute(f"SELECT state FROM clips WHERE id IN ({marks})", ids):
                    got[r["state"]] -= 1
                    got["failed"] = got.get("failed", 0) + 1
        return {s: got.get(s, 0) for s in ("queued", "running", "done", "failed")}

    def next_queued(self) -> ClipRow | None:
        with self._lock:
            r = self._db.execute(
                "SELECT * FROM clips WHERE state='queued' ORDER BY created_us LIMIT 1"
            ).fetchone()
        return ClipRow(**dict(r)) if r is not None else None

    def _update(self, clip_id: str, **fields: Any) -> None:
        fields["updated_us"] = now_us()
        cols = ", ".join(f"{k}=?" for k in fields)
        with self._lock:
            self._db.execute(f"UPDATE clips SET {cols} WHERE id=?", (*fields.values(), clip_id))

    def start(self, clip_id: str) -> None:
        with self._lock:
            self._db.execute(
                "UPDATE clips SET state='running', frames_done=0, attempts=attempts+1,"
                " reason=NULL, updated_us=? WHERE id=?",
                (now_us(), clip_id),
            )

    def progress(self, clip_id: str, frames_done: int, fps: float | None) -> None:
        self._update(clip_id, frames_done=frames_done, fps=fps)

    def finish(self, clip_id: str, frames_done: int, fps: float | None, people: int) -> None:
        self._update(
            clip_id, state="done", frames_done=frames_done, frames_total=frames_done, fps=fps,
            people=people,
        )  # fmt: skip

    def fail(self, clip_id: str, reason: str) -> None:
        """Mark the job failed; kept in memory if that cannot be written now (``flush``)."""
        with self._lock:
            self._unwritten[clip_id] = reason
        self.flush()

    def flush(self) -> None:
        """Write the failures kept in memory, as far as the disk takes them."""
        with self._lock:
            for clip_id, reason in list(self._unwritten.items()):
                try:
                    self._db.execute(
                        "UPDATE clips SET state='failed', reason=?, updated_us=? WHERE id=?",
                        (reason, now_us(), clip_id),
                    )
                except (sqlite3.OperationalError, OSError) as exc:
                    extra = {"clip": clip_id, "error": str(exc)}
                    log.warning("clip failure not written yet", extra=extra)
                    return
                del self._unwritten[clip_id]

    def requeue(self, clip_id: str) -> None:
        self._update(clip_id, state="queued", frames_done=0, fps=None)

    def delete(self, clip_id: str) -> bool:
        with self._lock:
            cur = self._db.execute("DELETE FROM clips WHERE id=?", (clip_id,))
            self._unwritten.pop(clip_id, None)
        shutil.rmtree(self.folder(clip_id), ignore_errors=True)
        return cur.rowcount > 0


def write_motions(history: list[list[Any]], fps: float, out: Path) -> int:
    """Each tracked person's motion (Stage III's TrackedPerson lists, ``people_motions``)
    saved at `out` (atomically, synced) when anyone was tracked. Returns the number of people
    saved."""
    from xnect.export.formats import save_motions
    from xnect.export.motion import people_motions

    motions = people_motions(history, fps)
    if motions:
        save_motions(motions, out, durable=True)
    return len(motions)


def write_summary(history: list[list[Any]], fps: float, floor: Any, out: Path) -> None:
    """The clip's quality summary (``tracking.quality.clip_summary``) at ``out``, JSON."""
    from xnect.tracking.quality import clip_summary

    summary = ClipSummary.model_validate(clip_summary(history, fps, floor))
    with atomic_text(out) as fh:
        fh.write(summary.model_dump_json() + "\n")


def read_summary(folder: Path) -> ClipSummary | None:
    """A done clip's summary (None: not written, as by workers before it)."""
    try:
        return ClipSummary.model_validate_json((folder / SUMMARY_NAME).read_text("utf-8"))
    except (OSError, ValueError):
        return None


def export_name(
    fmt: str, rig: str | None, person: int | None, people: int, character: bool = False
) -> str:
    """The file an export is kept in: ``export_<fmt>_<rig>_<person>.<ext>`` (``default``,
    ``all`` where not chosen; ``character`` in place of the rig for the uploaded character's
    own GLB/FBX); a BVH of several people is a zip."""
    ext = "zip" if fmt == "bvh" and person is None and people > 1 else EXTENSIONS[fmt]
    kind = "character" if character else rig or "default"
    return f"export_{fmt}_{kind}_{'all' if person is None else person}.{ext}"


def check_character(data: bytes, name: str, bone_map: str | None) -> dict[str, Any]:
    """A character upload (GLB or VRM bytes, its file name, a bone-map JSON or None) read and
    its humanoid found (``export.retarget``): the file's details, or ValueError in one line
    (not a glTF binary, a bad bone map, the humanoid bones it misses)."""
    from xnect.export.retarget import humanoid_map, parse_bone_map, read_character

    mapping = parse_bone_map(bone_map, "bone_map") if bone_map else None
    character = read_character(data, name)
    bones = humanoid_map(character, mapping)
    return {"name": name, "bytes": len(data), "bones": len(bones), "bone_map": mapping}


def store_character(folder: Path, data: bytes, details: dict[str, Any]) -> None:
    """Keep a checked character (``check_character``) in the clip's folder, written whole,
    and drop the exports made with the one before."""
    with atomic_path(folder / CHARACTER_NAME) as part:
        part.write_bytes(data)
    with atomic_text(folder / CHARACTER_INFO) as fh:
        fh.write(json.dumps(details) + "\n")
    for old in folder.glob("export_*_character_*"):
        old.unlink(missing_ok=True)


def stored_character(folder: Path) -> tuple[bytes, dict[str, Any]] | None:
    """The clip's character and its details, or None when none was uploaded."""
    try:
        details: dict[str, Any] = json.loads((folder / CHARACTER_INFO).read_text("utf-8"))
        return (folder / CHARACTER_NAME).read_bytes(), details
    except (OSError, ValueError):
        return None


def export_result(
    folder: Path, fmt: str, rig: Rig | None, person: int | None, character: bool = False
) -> tuple[Path, str]:
    """A finished clip's motion as ``fmt`` (``export.formats.write_motion``: BVH one file
    when one person is given or tracked, else a zip with index.json), built from its
    ``MOTION_NAME`` the first time and kept in the folder. Returns the file and the name to
    download it as (``person_<id>.bvh``, ``<clip>_bvh.zip``, ``<clip>[_person_<id>].glb``…).
    ExportError (one line) when it cannot be written (an unknown person, FBX without
    Blender, ...)."""
    from xnect.export.formats import ExportError, load_motions, select_people, write_motion

    motions = load_motions(folder / MOTION_NAME)
    chosen = select_people(motions, person)
    name = export_name(fmt, rig, person, len(chosen), character)
    path = folder / name
    body: bytes | None = None
    details: dict[str, Any] = {}
    if character:
        kept = stored_character(folder)
        if kept is None:
            raise ExportError("no character uploaded: PUT /v1/clips/{id}/character first")
        body, details = kept
    if not path.is_file():
        build = Path(tempfile.mkdtemp(prefix="export_", suffix=PARTIAL, dir=folder))
        try:  # concurrent requests each build in a folder of their own; the last rename wins
            write_motion(fmt, motions, build / name, rig=rig, person=person, character=body,
                         character_name=details.get("name", ""),
                         bone_map=details.get("bone_map"))  # fmt: skip
            (build / name).replace(path)
        finally:
            shutil.rmtree(build, ignore_errors=True)
    clip, ext = folder.name, path.suffix[1:]
    if ext == "zip":
        return path, f"{clip}_bvh.zip"
    if fmt == "bvh":
        return path, f"person_{chosen[0].id}.bvh"
    return path, f"{clip}.{ext}" if person is None else f"{clip}_person_{person}.{ext}"


@dataclass
class _Run:
    row: ClipRow
    cap: cv2.VideoCapture
    tracker: SessionTracker
    out: IO[str]
    width: int
    height: int
    fps: float
    started: float
    history: list[list[Any]]
    ids: set[int]
    index: int = 0
    last_report: float = 0.0
    last_ts: int = -1
    stream: PersonStream = field(default_factory=PersonStream)  # its people, the schedule
    # The first pass (finding the floor over the whole clip): each frame's Stage I/II poses,
    # kept for the second pass, which writes the results (Stage III alone, on that floor).
    finding_floor: bool = False
    poses: list[FramePoses] = field(default_factory=list)
    first_pass_frames: int = 0
    camera: CameraSpec | None = None
    options: SessionOptions | None = None
    # A tracked clip's results wait for the whole clip (``Stage3Tracker.refined``): each
    # frame's result without its people, until the end; then the finishing thread.
    results: list[FrameResult] | None = None
    finishing: Future[None] | None = None


class ClipRunner:
    """Runs clip jobs a few frames at a time on the inference thread, between live batches."""

    def __init__(
        self,
        store: ClipStore,
        make_tracker: Callable[..., SessionTracker],
        metrics: Metrics | None,
        batch: int,
        default_fov_deg: float,
        make_stream: Callable[[SessionOptions], PersonStream] | None = None,
    ) -> None:
        """make_stream: the Stage I/II stream state of a clip (default: the default schedule)."""
        self.store = store
        self.make_tracker = make_tracker
        self.make_stream = make_stream or (lambda _options: PersonStream())
        self.metrics = metrics
        self.batch = batch
        self.default_fov_deg = default_fov_deg
        self.current: _Run | None = None
        self._finisher = ThreadPoolExecutor(1, "xnect-clip-finish")
        self._idle_checked = 0.0
        self._has_queued = True

    def notify(self) -> None:
        """A job was queued (called from the API)."""
        self._has_queued = True

    def has_work(self) -> bool:
        self.store.flush()
        if self.current is not None:
            return True
        if not self._has_queued and time.monotonic() - self._idle_checked < 2.0:
            return False
        self._idle_checked = time.monotonic()
        self._has_queued = self.store.next_queued() is not None
        return self._has_queued

    def step(self, estimator: PoseEstimator) -> None:
        """Process up to `batch` frames of the current job (opening the next one if needed)."""
        if self.current is None:
            row = self.store.next_queued()
            if row is None:
                self._has_queued = False
                return
            try:
                self.current = self._open(row)
            except Exception as exc:
                log.exception("clip %s cannot start", row.id)
                self.store.fail(row.id, f"cannot start: {exc}")
                return
        run = self.current
        if run.finishing is not None:
            try:
                self._finished(run)
            except Exception as exc:  # marking it done failed (a full disk): failed, said why
                log.exception("clip %s failed", run.row.id)
                self.current = None
                self.store.fail(run.row.id, f"finishing failed: {exc}")
            return
        if self.store.get(run.row.id) is None:  # deleted while running
            self._close(run, keep=False)
            return
        try:
            self._advance(run, estimator)
        except Exception as exc:
            log.exception("clip %s failed", run.row.id)
            self._close(run, keep=False)
            self.store.fail(run.row.id, f"processing failed at frame {run.index}: {exc}")

    def _open(self, row: ClipRow) -> _Run:
        folder = self.store.folder(row.id)
        cap = cv2.VideoCapture(str(folder / INPUT_NAME))
        if not cap.isOpened():
            raise ClipError("video can no longer be opened")
        camera = resolve_camera(
            CameraIn.model_validate_json(row.camera).model_copy(
                update={"width": row.width, "height": row.height}
            ),
            self.default_fov_deg,
        )
        options = SessionOptions.model_validate_json(row.options)
        ground = None if row.ground is None else GroundPlane.model_validate_json(row.ground)
        self.store.start(row.id)
        out = (folder / (JSONL_NAME + PARTIAL)).open("w", encoding="utf-8")
        log.info("clip started", extra={"clip": row.id, "attempt": row.attempts + 1})
        # Without a given floor, a tracked clip is read twice: the first pass finds the floor
        # over the whole clip, so that the results stand on it from the first frame.
        finding = options.tracking and ground is None
        first = options.model_copy(update={"foot_lock": "off"}) if finding else options
        record = options.tracking and not finding  # the writing pass's tracker keeps them
        tracker = self.make_tracker(camera, ground, first, record=record)
        return _Run(
            row=row, cap=cap, tracker=tracker, out=out, results=[] if record else None,
            stream=self.make_stream(options),
            width=row.width or 0, height=row.height or 0, fps=row.video_fps or 30.0,
            started=time.monotonic(), history=[], ids=set(), finding_floor=finding,
            camera=camera, options=options,
        )  # fmt: skip

    def _read(self, run: _Run, count: int) -> list[tuple[int, np.ndarray]]:
        frames: list[tuple[int, np.ndarray]] = []
        while len(frames) < count:
            ok, image = run.cap.read()
            if not ok or image is None:
                break
            pos_ms = run.cap.get(cv2.CAP_PROP_POS_MSEC)
            index = run.index + len(frames)
            ts = round(pos_ms * 1000) if pos_ms > 0 else round(index * 1e6 / run.fps)
            ts = max(ts, run.last_ts + 1)  # Stage III needs strictly increasing times
            run.last_ts = ts
            frames.append((ts, image))
        return frames

    def _advance(self, run: _Run, estimator: PoseEstimator) -> None:
        second = not run.finding_floor and run.first_pass_frames > 0
        frames = self._read(run, self.batch * (SECOND_PASS_BATCH if second else 1))
        if not frames:
            if run.finding_floor:
                self._second_pass(run)
            else:
                self._finish(run)
            return
        if second:  # Stage III alone, on the first pass's poses
            start = run.index
            poses = run.poses[start : start + len(frames)]
            if len(poses) != len(frames):
                raise ClipError("the video gave more frames the second time it was read")
        else:
            timings = StageTimings()
            # consecutive frames of one clip: each frame looks first where the previous
            # frame's people were (so they are run one after another, not as one batch)
            poses = [run.stream.estimate(estimator, image, timings) for _, image in frames]
            if self.metrics is not None:
                self.metrics.batch_frames.labels("clip").observe(len(frames))
                self.metrics.clip_frames.inc(len(frames))
        if run.finding_floor:
            for (ts, image), p in zip(frames, poses, strict=True):
                run.tracker.update(image, p, ts)
                run.poses.append(p)
                run.index += 1
            self._report(run, run.index // 2)
            return
        for (ts, image), p in zip(frames, poses, strict=True):
            people, tracked = run.tracker.update(image, p, ts)
            h, w = image.shape[:2]
            result = FrameResult(
                frame=run.index, timestamp_us=ts, width=w, height=h, people=people,
                floor=run.tracker.floor(),
            )  # fmt: skip
            if run.results is not None:  # written refined, at the end
                run.results.append(result.model_copy(update={"people": []}))
            else:
                run.out.write(result.model_dump_json(exclude_none=True) + "\n")
                run.history.append(tracked)
            run.ids.update(int(pp.id) for pp in people if pp.id is not None)
            run.index += 1
        done = (run.first_pass_frames + run.index) // 2 if second else run.index
        self._report(run, done)

    def _report(self, run: _Run, frames_done: int) -> None:
        now = time.monotonic()
        if now - run.last_report > 0.5:
            run.last_report = now
            self.store.progress(run.row.id, frames_done, self._fps(run))

    def _second_pass(self, run: _Run) -> None:
        """The first pass is over: the video again from its start, Stage III afresh on the
        floor it found (the default where it found none, as a live session starts)."""
        known = getattr(run.tracker, "estimated_floor", None)
        run.cap.release()
        cap = cv2.VideoCapture(str(self.store.folder(run.row.id) / INPUT_NAME))
        if not cap.isOpened():
            raise ClipError("video can no longer be opened")
        assert run.camera is not None and run.options is not None
        run.cap, run.finding_floor = cap, False
        run.first_pass_frames, run.index, run.last_ts = run.index, 0, -1
        run.tracker = self.make_tracker(run.camera, None, run.options, known, record=True)
        run.results = []

    def _fps(self, run: _Run) -> float | None:
        elapsed = time.monotonic() - run.started
        done = run.first_pass_frames + run.index  # frames read, both passes
        return round(done / 2 / elapsed, 3) if elapsed > 0 and done else None

    def _finish(self, run: _Run) -> None:
        """The last frame is read: a tracked clip's people are refined and written on a
        thread of their own (seconds of work the live sessions should not wait for;
        ``_finished`` marks the job done when it is over), another's results are done."""
        run.cap.release()
        if run.results is None:
            self._write_out(run)
            self._done(run)
            return
        run.finishing = self._finisher.submit(self._write_refined, run)

    def _write_refined(self, run: _Run) -> None:
        """The clip's people refined with the whole clip in view, each frame's result written
        with them, and their motions (on the finishing thread)."""
        assert run.results is not None
        history = run.tracker.refined(run.fps)  # type: ignore[attr-defined]
        for result, people in zip(run.results, history, strict=True):
            result.people = run.tracker.wire(people)  # type: ignore[attr-defined]
            run.out.write(result.model_dump_json(exclude_none=True) + "\n")
        run.history = history
        self._write_out(run)

    def _write_out(self, run: _Run) -> None:
        folder = self.store.folder(run.row.id)
        run.out.flush()
        os.fsync(run.out.fileno())
        run.out.close()
        if any(run.history):
            write_motions(run.history, run.fps, folder / MOTION_NAME)
            write_summary(run.history, run.fps, getattr(run.tracker, "floor_state", None),
                          folder / SUMMARY_NAME)  # fmt: skip
        durable_replace(folder / (JSONL_NAME + PARTIAL), folder / JSONL_NAME)

    def _finished(self, run: _Run) -> None:
        """The finishing thread of the current job: done (or failed) once it is over."""
        assert run.finishing is not None
        try:
            run.finishing.result(timeout=FINISH_WAIT_S)
        except TimeoutError:
            return
        except Exception as exc:
            log.exception("clip %s failed", run.row.id)
            self._close(run, keep=False)
            self.store.fail(run.row.id, f"writing the results failed: {exc}")
            return
        self._done(run)

    def _done(self, run: _Run) -> None:
        self.current = None
        self.store.finish(run.row.id, run.index, self._fps(run), len(run.ids))
        log.info(
            "clip done", extra={"clip": run.row.id, "frames": run.index, "fps": self._fps(run)}
        )

    def _close(self, run: _Run, keep: bool) -> None:
        with contextlib.suppress(Exception):
            run.out.close()
        run.cap.release()
        if not keep:
            (self.store.folder(run.row.id) / (JSONL_NAME + PARTIAL)).unlink(missing_ok=True)
        self.current = None

    def interrupt(self) -> None:
        """Graceful shutdown: drop the partial result and put the job back in the queue."""
        run = self.current
        if run is None:
            return
        if run.finishing is not None:  # its writing is under way: let it end first
            with contextlib.suppress(Exception):
                run.finishing.result(timeout=60)
        self._close(run, keep=False)
        if self.store.get(run.row.id) is not None:
            self.store.requeue(run.row.id)
            log.info("clip re-queued at shutdown", extra={"clip": run.row.id})


def iter_jsonl(path: Path, chunk: int = 1 << 16) -> Iterator[bytes]:
    with path.open("rb") as fh:
        while data := fh.read(chunk):
            yield data


def bvh_payload(path: Path) -> tuple[bytes, str, str]:
    """The BVH answer: the single BVH when the zip holds one person, else the zip.
    Returns (body, media type, file name)."""
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        if len(names) == 1:
            return zf.read(names[0]), "application/octet-stream", names[0]
    return path.read_bytes(), "application/zip", path.name
