"""Clip jobs: upload a video, watch its progress, download the motion."""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path as FilePath
from typing import Annotated

import cv2
import numpy as np
from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from fastapi.responses import FileResponse
from pydantic import ValidationError
from starlette.requests import HTTPConnection

from xnect.api.body import limited_chunks, refuse_declared
from xnect.api.deps import CLIP_TOKEN_HEADER, ApiKey, ServicesDep, token_of
from xnect.api.services import Services
from xnect.export.formats import MEDIA_TYPES, ExportError, Format, fbx_available
from xnect.export.rigs import Rig
from xnect.files import PARTIAL, disk_full
from xnect.media import preview_jpeg
from xnect.security import same_secret
from xnect.wire import (
    CameraIn,
    CharacterPublic,
    ClipCreated,
    ClipList,
    ClipPublic,
    ClipSummary,
    ErrorBody,
    GroundPlane,
    Intrinsics,
    SessionOptions,
)
from xnect.worker.clips import (
    BVH_ZIP_NAME,
    INPUT_NAME,
    JSONL_NAME,
    MOTION_NAME,
    ClipError,
    ClipRow,
    bvh_payload,
    check_character,
    export_result,
    probe_video,
    read_summary,
    store_character,
    stored_character,
)

router = APIRouter(prefix="/v1/clips", tags=["clips"], dependencies=[ApiKey])

VIDEO_TYPES = ("video/mp4", "video/x-msvideo", "video/avi", "video/quicktime", "video/x-matroska",
               "video/webm", "application/octet-stream")  # fmt: skip
ERRORS: dict[int | str, dict[str, object]] = {
    401: {"model": ErrorBody, "description": "API key missing or wrong"},
    403: {"model": ErrorBody, "description": "clip token missing or wrong"},
    404: {"model": ErrorBody, "description": "unknown or deleted clip"},
}


def clip_public(row: ClipRow, request: Request, summary: ClipSummary | None = None) -> ClipPublic:
    base = str(request.base_url).rstrip("/")
    return ClipPublic(
        id=row.id, state=row.state, reason=row.reason, filename=row.filename, bytes=row.bytes,
        width=row.width, height=row.height, video_fps=row.video_fps,
        frames_total=row.frames_total, frames_done=row.frames_done,
        progress=round(row.progress, 4), fps=row.fps, people=row.people,
        created_us=row.created_us, updated_us=row.updated_us,
        result_url=f"{base}/v1/clips/{row.id}/result", summary=summary,
    )  # fmt: skip


def _row(services: Services, clip_id: str) -> ClipRow:
    row = services.clips.get(clip_id)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"clip {clip_id!r} not found")
    return row


def _owned_row(conn: HTTPConnection, services: Services, clip_id: str) -> ClipRow:
    row = _row(services, clip_id)
    token = token_of(conn, CLIP_TOKEN_HEADER)
    if token is None:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"clip {clip_id}: token required (X-Clip-Token header or ?token=)",
        )
    if not same_secret(token, row.token):
        raise HTTPException(status.HTTP_403_FORBIDDEN, f"clip {clip_id}: wrong token")
    return row


def _camera_of(
    intrinsics: str | None, fov_deg: float | None
) -> tuple[Intrinsics | None, float | None]:
    if intrinsics is None:
        return None, fov_deg
    try:
        return Intrinsics.parse(intrinsics), fov_deg
    except ValueError as exc:  # pydantic's ValidationError included (NaN, inf, fx ≤ 0)
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"intrinsics {intrinsics[:64]!r}: expected finite fx,fy,cx,cy in pixels, fx, fy > 0",
        ) from exc


def _ground_of(text: str | None) -> GroundPlane | None:
    if text is None:
        return None
    try:
        return GroundPlane.parse(text)
    except ValueError as exc:  # pydantic's ValidationError included (NaN, out of range)
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"ground_plane {text[:64]!r}: expected {GroundPlane.TEXT_FORM}, height in (0, 20) "
            "m, angles in (-90, 90)°",
        ) from exc


@router.post(
    "",
    response_model=ClipCreated,
    status_code=status.HTTP_201_CREATED,
    responses={
        401: ERRORS[401],
        411: {"model": ErrorBody, "description": "empty upload"},
        413: {"model": ErrorBody, "description": "upload or video resolution over the limit"},
        415: {"model": ErrorBody, "description": "not a video OpenCV can decode"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "the video file as the raw request body (streamed to disk)",
            "content": {t: {"schema": {"type": "string", "format": "binary"}} for t in VIDEO_TYPES},
        }
    },
)
async def create_clip(
    request: Request,
    services: ServicesDep,
    filename: Annotated[str | None, Query(max_length=255)] = None,
    fov_deg: Annotated[float | None, Query(gt=1, lt=179)] = None,
    intrinsics: Annotated[str | None, Query(description="fx,fy,cx,cy pixels")] = None,
    ground_plane: Annotated[
        str | None,
        Query(max_length=64, description="the floor, if known: height,pitch[,roll] (m, °)"),
    ] = None,
    tracking: bool = True,
) -> ClipCreated:
    """Upload a video (raw body); it is queued and processed when no live frame waits."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype.startswith("multipart/"):
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            "multipart upload: send the video file itself as the request body",
        )
    limit = services.settings.max_clip_bytes
    refuse_declared(request, limit, "upload")
    k, fov = _camera_of(intrinsics, fov_deg)
    ground = _ground_of(ground_plane)
    if k is not None and fov is not None:
        raise HTTPException(422, "give intrinsics or fov_deg, not both")
    clip_id, folder = services.clips.new_upload()
    part = folder / (INPUT_NAME + PARTIAL)
    size = 0
    try:
        try:  # the disk may fill on a write or on the close's flush
            with part.open("wb") as fh:
                async for chunk in limited_chunks(request, limit, "upload"):
                    size += len(chunk)
                    await asyncio.to_thread(fh.write, chunk)
        except OSError as exc:
            if not disk_full(exc):
                raise
            raise HTTPException(
                status.HTTP_507_INSUFFICIENT_STORAGE,
                f"upload stopped after {size} bytes: the worker's disk is full",
            ) from exc
        if size == 0:
            raise HTTPException(status.HTTP_411_LENGTH_REQUIRED, "empty upload: expected a video")
        part.replace(folder / INPUT_NAME)
        s = services.settings
        try:
            info = await asyncio.to_thread(
                probe_video, folder / INPUT_NAME, s.max_width, s.max_height
            )
        except ClipError as exc:
            raise HTTPException(exc.status, f"{filename or 'upload'}: {exc.message}") from exc
        try:
            camera = CameraIn(width=info.width, height=info.height, intrinsics=k, fov_deg=fov)
        except ValidationError as exc:
            msg = "; ".join(e["msg"] for e in exc.errors())
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, msg[:300]) from exc
        row = services.clips.insert(  # a full disk here: the app's 507 (and the cleanup below)
            clip_id, filename, size, info, camera, SessionOptions(tracking=tracking), ground
        )
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    services.clip_runner.notify()
    services.registry.wake()
    return ClipCreated(**clip_public(row, request).model_dump(), token=row.token)


@router.get("", response_model=ClipList, responses={401: ERRORS[401]})
def list_clips(services: ServicesDep, request: Request) -> ClipList:
    return ClipList(clips=[clip_public(r, request) for r in services.clips.list()])


@router.get("/{clip_id}", response_model=ClipPublic, responses={401: ERRORS[401], 404: ERRORS[404]})
def get_clip(
    clip_id: Annotated[str, Path(max_length=64)], services: ServicesDep, request: Request
) -> ClipPublic:
    """State (queued/running/done/failed with reason), progress and processing speed; once
    done, the quality summary (people, seconds each, the floor, foot sliding, jitter)."""
    row = _row(services, clip_id)
    summary = read_summary(services.clips.folder(row.id)) if row.state == "done" else None
    return clip_public(row, request, summary)


@router.get(
    "/{clip_id}/result",
    response_class=Response,
    responses={
        **ERRORS,
        200: {
            "description": "jsonl: JSON lines (one FrameResult per frame); bvh: the one "
            "person's BVH, or a zip of person_<id>.bvh and index.json; glb: every person's "
            "animated armature (or the one given); vrma: one person's VRM animation; fbx: the "
            "GLB through Blender's FBX exporter",
            "content": {t: {} for t in sorted(set(MEDIA_TYPES.values()))},
        },
        409: {"model": ErrorBody, "description": "not done yet, failed, or nobody tracked"},
        422: {"model": ErrorBody, "description": "an unknown person, or a rig where it has none"},
        500: {"model": ErrorBody, "description": "Blender failed to write the FBX"},
        501: {"model": ErrorBody, "description": "FBX asked of a worker without Blender"},
    },
)
def clip_result(
    clip_id: Annotated[str, Path(max_length=64)],
    request: Request,
    services: ServicesDep,
    format: Format = "jsonl",
    rig: Annotated[
        Rig | None, Query(description="bone names (bvh: xnect, glb/fbx: mixamo by default)")
    ] = None,
    person: Annotated[int | None, Query(ge=0, description="that person's id only")] = None,
    character: Annotated[
        bool, Query(description="glb/fbx: the character uploaded to .../character, driven")
    ] = False,
) -> Response:
    """The motion of a finished clip (needs the clip token), in ``format``; with
    ``character``, the user's own character (``PUT /v1/clips/{id}/character``) with the
    motion on its own bones (the person seen longest unless ``person``)."""
    row = _owned_row(request, services, clip_id)
    if row.state != "done":
        detail = f"clip {clip_id} is {row.state}"
        if row.state == "failed":
            detail += f": {row.reason}"
        elif row.frames_total:
            detail += f" ({row.progress:.0%})"
        raise HTTPException(status.HTTP_409_CONFLICT, detail)
    folder = services.clips.folder(clip_id)
    if format == "jsonl":
        if rig is not None or person is not None:
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT,
                "format jsonl: every person of every frame; rig and person are for the "
                "motion formats (bvh, glb, vrma, fbx)",
            )
        return FileResponse(
            folder / JSONL_NAME, media_type=MEDIA_TYPES["jsonl"], filename=f"{clip_id}.jsonl"
        )
    if character and (format not in ("glb", "fbx") or rig is not None):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            "character: a character is written as glb or fbx, on its own bones (no rig)",
        )
    if character and stored_character(folder) is None:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"clip {clip_id}: no character uploaded (PUT /v1/clips/{clip_id}/character)",
        )
    if not (folder / MOTION_NAME).is_file():
        return _without_motion(services, row, format, rig, person)
    if format == "fbx" and (problem := fbx_available()) is not None:
        raise HTTPException(status.HTTP_501_NOT_IMPLEMENTED, f"clip {clip_id}: {problem}")
    from xnect.export.fbx import BlenderMissingError, FbxError

    try:
        path, name = export_result(folder, format, rig, person, character)
    except BlenderMissingError as exc:
        raise HTTPException(status.HTTP_501_NOT_IMPLEMENTED, f"clip {clip_id}: {exc}") from exc
    except FbxError as exc:
        raise HTTPException(status.HTTP_500_INTERNAL_SERVER_ERROR, str(exc)) from exc
    except ExportError as exc:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, f"clip {clip_id}: {exc}"
        ) from exc
    kind = "zip" if path.suffix == ".zip" else format
    return FileResponse(path, media_type=MEDIA_TYPES[kind], filename=name)


def _without_motion(
    services: Services, row: ClipRow, format: str, rig: Rig | None, person: int | None
) -> Response:
    """A finished clip without its people's motion: nobody was tracked (409 saying why), or
    a worker before the motion formats finished it, keeping only its BVH zip."""
    zpath = services.clips.folder(row.id) / BVH_ZIP_NAME
    if zpath.is_file():
        if format != "bvh" or rig not in (None, "xnect") or person is not None:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"clip {row.id}: processed by an older worker, which kept its BVH only "
                "(rig xnect, every person); upload the clip again for other formats",
            )
        body, media, name = bvh_payload(zpath)
        return Response(
            body, media_type=media,
            headers={"Content-Disposition": f'attachment; filename="{name}"'},
        )  # fmt: skip
    why = "no person was tracked"
    if not SessionOptions.model_validate_json(row.options).tracking:
        why = "processed with tracking=false: no Stage III joint rotations"
    elif services.tracker_kind != "stage3":
        why = "this worker runs without Stage III (no joint rotations)"
    raise HTTPException(status.HTTP_409_CONFLICT, f"clip {row.id}: no {format.upper()} ({why})")


@router.put(
    "/{clip_id}/character",
    response_model=CharacterPublic,
    responses={
        **ERRORS,
        411: {"model": ErrorBody, "description": "empty upload"},
        413: {"model": ErrorBody, "description": "over XNECT_MAX_CHARACTER_BYTES"},
        422: {"model": ErrorBody, "description": "not a GLB/VRM, or no humanoid it can name"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "the character's GLB or VRM file as the raw request body",
            "content": {t: {"schema": {"type": "string", "format": "binary"}}
                        for t in ("model/gltf-binary", "application/octet-stream")},
        }
    },
)  # fmt: skip
async def put_character(
    clip_id: Annotated[str, Path(max_length=64)],
    request: Request,
    services: ServicesDep,
    filename: Annotated[str | None, Query(max_length=255)] = None,
    bone_map: Annotated[
        str | None,
        Query(max_length=16384, description="JSON: humanoid bone (or xnect joint) → its bone"),
    ] = None,
) -> CharacterPublic:
    """The user's own humanoid character (GLB or VRM, needs the clip token), for the clip's
    motion on its bones (``GET .../result?format=glb&character=true``): checked at once (its
    humanoid found from the VRM extension or the Mixamo, Unity, Rigify, UE5 names, or
    ``bone_map``), a 422 naming the bones it misses otherwise; it replaces the one before."""
    row = _owned_row(request, services, clip_id)
    limit = services.settings.max_character_bytes
    refuse_declared(request, limit, "character")
    data = bytearray()
    async for chunk in limited_chunks(request, limit, "character"):
        data += chunk
    if not data:
        raise HTTPException(status.HTTP_411_LENGTH_REQUIRED, "empty upload: expected a GLB/VRM")
    name = filename or "character.glb"
    try:
        details = await asyncio.to_thread(check_character, bytes(data), name, bone_map)
    except ValueError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)[:1000]) from exc
    folder = services.clips.folder(row.id)
    try:
        await asyncio.to_thread(store_character, folder, bytes(data), details)
    except OSError as exc:
        if disk_full(exc):
            raise HTTPException(
                status.HTTP_507_INSUFFICIENT_STORAGE, "the worker's disk is full"
            ) from exc
        raise
    return CharacterPublic(name=name, bytes=len(data), bones=details["bones"])


@router.delete(
    "/{clip_id}", status_code=status.HTTP_204_NO_CONTENT, response_class=Response, responses=ERRORS
)
def delete_clip(
    clip_id: Annotated[str, Path(max_length=64)], request: Request, services: ServicesDep
) -> Response:
    """Remove the job, its upload and its results (a running job stops)."""
    _owned_row(request, services, clip_id)
    services.clips.delete(clip_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


def video_media_type(head: bytes) -> str:
    """The Content-Type of a video from its first bytes (at least 64 for WebM): its container,
    as the upload is stored without its name's suffix; ``application/octet-stream`` when none
    is recognised."""
    if head[:4] == b"RIFF" and head[8:12] == b"AVI ":
        return "video/x-msvideo"
    if head[4:8] == b"ftyp":
        return "video/quicktime" if head[8:12] == b"qt  " else "video/mp4"
    if head[:4] == b"\x1a\x45\xdf\xa3":  # EBML: Matroska, or WebM (its DocType says which)
        return "video/webm" if b"webm" in head[:64] else "video/x-matroska"
    if head[:4] == b"OggS":
        return "video/ogg"
    return "application/octet-stream"


def _input_video(services: Services, row: ClipRow) -> FilePath:
    path = services.clips.folder(row.id) / INPUT_NAME
    if not path.is_file():  # deleted under us
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"clip {row.id!r} not found")
    return path


@router.get(
    "/{clip_id}/video",
    response_class=FileResponse,
    responses={
        **ERRORS,
        200: {"description": "the uploaded video as stored", "content": {"video/*": {}}},
        206: {"description": "the byte range asked for (Range: bytes=…)"},
        416: {"description": "a range outside the file"},
    },
)
def clip_video(
    clip_id: Annotated[str, Path(max_length=64)], request: Request, services: ServicesDep
) -> FileResponse:
    """The clip's uploaded video as stored (needs the clip token), its Content-Type from its
    container; HTTP Range requests are answered 206, so a ``<video>`` can seek."""
    row = _owned_row(request, services, clip_id)
    path = _input_video(services, row)
    with path.open("rb") as fh:
        media = video_media_type(fh.read(64))
    return FileResponse(
        path, media_type=media, filename=row.filename or f"{clip_id}_video",
        content_disposition_type="inline", headers={"Cache-Control": "private, no-cache"},
    )  # fmt: skip


def video_frame(path: FilePath, index: int) -> np.ndarray | None:
    """Frame ``index`` (0-based) of the video at ``path``, (H, W, 3) uint8 BGR, decoded by
    OpenCV after seeking there (CAP_PROP_POS_FRAMES); None past its last frame."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            return None
        if index > 0:
            cap.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, image = cap.read()
        return image if ok and image is not None else None
    finally:
        cap.release()


@router.get(
    "/{clip_id}/frame/{index}.jpg",
    response_class=Response,
    responses={
        **ERRORS,
        200: {"content": {"image/jpeg": {}}, "description": "the clip's frame `index`"},
        404: {"model": ErrorBody, "description": "unknown clip, or no such frame"},
    },
)
def clip_frame(
    clip_id: Annotated[str, Path(max_length=64)],
    index: Annotated[int, Path(ge=0, description="the frame, from 0 (a result's `frame`)")],
    request: Request,
    services: ServicesDep,
    width: Annotated[int, Query(ge=16, le=3840, description="widest JPEG, pixels")] = 480,
) -> Response:
    """Frame `index` of the clip's video as a JPEG of at most `width` px (needs the clip
    token): the clip page's picture where the browser cannot play the video itself (AVI,
    MPEG-4 Part 2). `X-Xnect-Frame`: the frame."""
    row = _owned_row(request, services, clip_id)
    path = _input_video(services, row)
    if row.frames_total is not None and index >= row.frames_total:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"clip {clip_id}: frame {index}: expected 0 … {row.frames_total - 1}",
        )
    image = video_frame(path, index)
    if image is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"clip {clip_id}: frame {index} cannot be read"
        )
    return Response(
        preview_jpeg(image, width), media_type="image/jpeg",
        headers={"Cache-Control": "private, max-age=3600", "X-Xnect-Frame": str(index)},
    )  # fmt: skip
