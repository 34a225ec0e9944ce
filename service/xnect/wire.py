"""Wire models (pydantic): what crosses HTTP, WebSocket, zenoh and `xnect process` output.

Internal results are dataclasses of numpy arrays; the converters here are the only place
where they become lists of floats.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from xnect.pipeline.types import FramePoses
from xnect.security import MAX_INT64


class FootContact(BaseModel):
    """One foot's contact with the floor (Stage III's foot lock)."""

    foot: Literal["left", "right"]
    state: Literal["planted", "swing", "free"] = Field(
        ..., description="planted: held where it planted; swing: stepping; free: as fitted"
    )
    probability: float = Field(
        ..., description="in [0, 1], from the fitted sole's height above the floor and speed"
    )


class PersonResult(BaseModel):
    """One person in one frame. Joint lists are in the skeleton's joint order."""

    id: int | None = Field(default=None, description="stable track id (Stage III); None per-frame")
    score: float = Field(..., description="person score in [0, 1]")
    joints_2d: list[list[float]] = Field(..., description="(J, 2) pixels")
    confidence: list[float] = Field(..., description="(J,) in [0, 1]")
    joints_3d: list[list[float]] = Field(
        ..., description="(J, 3) metres, camera frame x right, y down, z forward"
    )
    root_relative: bool = Field(
        default=True,
        description="True when joints_3d is pelvis-relative (not yet placed by Stage III)",
    )
    rotations: list[list[float]] | None = Field(
        default=None, description="(J, 4) parent-relative unit quaternions x, y, z, w"
    )
    root_position: list[float] | None = Field(default=None, description="(3,) metres, camera frame")
    dofs: list[float] | None = Field(
        default=None, description="joint-angle vector, see /v1/skeleton"
    )
    tracking_state: list[int] | None = Field(
        default=None, description="(J,) 2 tracked, 1 inferred, 0 not tracked (as Kinect)"
    )
    world_joints_3d: list[list[float]] | None = Field(
        default=None,
        description="(J, 3) metres, world frame on the floor (see FloorResult): y up, "
        "floor at y = 0, z away from the camera, x to the camera's left",
    )
    world_root_position: list[float] | None = Field(
        default=None, description="(3,) metres, world frame"
    )
    world_root_rotation: list[float] | None = Field(
        default=None, description="(4,) the root's unit quaternion x, y, z, w in the world frame"
    )
    root_state: int | None = Field(
        default=None, description="2 tracked, 1 uncertain (the filtered root's spread is large)"
    )
    root_sd_m: float | None = Field(
        default=None, description="standard deviation of the root's floor position, metres"
    )
    contacts: list[FootContact] | None = Field(
        default=None, description="left and right foot: planted, swing or free, and how likely"
    )


class FloorResult(BaseModel):
    """The floor (Kinect's FloorClipPlane: normal · p + height = 0 on the floor, p in the
    camera frame) and the world frame it defines: origin on the floor below the camera, y up,
    z away from the camera along the floor, x to the camera's left, metres."""

    normal: list[float] = Field(..., description="(3,) unit up normal, camera frame")
    height_m: float = Field(..., description="camera height above the floor, metres")
    pitch_deg: float = Field(..., description="camera pitch, degrees, positive looking down")
    roll_deg: float = Field(..., description="camera roll, degrees")
    confidence: float = Field(..., description="in [0, 1]: 0 the default, 1 given")
    source: Literal["default", "estimated", "given"]
    camera_position: list[float] = Field(..., description="(3,) camera centre, world frame")
    camera_rotation: list[float] = Field(
        ..., description="(4,) quaternion x, y, z, w taking camera-frame vectors to the world"
    )


class FrameResult(BaseModel):
    """All people of one processed frame."""

    type: Literal["result"] = "result"
    session_id: str | None = None
    frame: int = Field(..., description="frame sequence number")
    timestamp_us: int = Field(..., description="capture timestamp (client's clock), µs")
    received_us: int | None = Field(default=None, description="server wall clock at arrival, µs")
    processed_us: int | None = Field(default=None, description="server wall clock when done, µs")
    width: int
    height: int
    source: str | None = Field(
        default=None, description="file name of the photo (`xnect process` on photos)"
    )
    people: list[PersonResult]
    floor: FloorResult | None = Field(
        default=None, description="the floor and world frame (Stage III only)"
    )
    dropped: int | None = Field(
        default=None, description="frames of this session dropped so far (live sessions only)"
    )


class SkeletonJoint(BaseModel):
    name: str
    parent: str | None = Field(..., description="parent joint's name; None for the root")
    rest_offset: list[float] = Field(..., description="(3,) metres from the parent, camera frame")
    unity_bone: str | None = Field(default=None, description="Unity HumanBodyBones name")


class SkeletonDof(BaseModel):
    index: int
    name: str
    joint: str
    type: Literal["translation", "rotation"]
    axis: Literal["x", "y", "z"]
    units: Literal["metres", "radians"]
    lower: float | None = Field(..., description="limit; None: unlimited")
    upper: float | None = Field(..., description="limit; None: unlimited")


class SkeletonInfo(BaseModel):
    """`GET /v1/skeleton` (and `xnect skeleton`): joints in result order, the DOF layout of
    θ (`dofs` in results) with limits, and the rotation convention."""

    joints: list[SkeletonJoint]
    units: str
    axes: str
    root: str
    dofs: list[SkeletonDof]
    num_dofs: int
    rotation_order: str
    rotation_convention: str
    root_dofs: str


def rounded(a: np.ndarray | Any, nd: int) -> list[Any]:
    """An array as nested lists of Python floats rounded to ``nd`` decimals (one C call)."""
    out: list[Any] = np.round(np.asarray(a, np.float64), nd).tolist()
    return out


def people_from_poses(poses: FramePoses) -> list[PersonResult]:
    """Per-frame (Stage I/II) poses to wire people: root-relative 3D, no ids."""
    return [
        PersonResult(
            id=None,
            score=round(float(poses.scores[p]), 4),
            joints_2d=rounded(poses.joints_2d[p], 2),
            confidence=rounded(poses.confidence[p], 4),
            joints_3d=rounded(poses.joints_3d[p], 4),
            root_relative=True,
        )
        for p in range(len(poses))
    ]


# ---------------------------------------------------------------------------------------------
# Service wire models (`xnect serve`): requests (…Create, FrameIn) and answers (…Public).


MIN_FOCAL = 0.5 / math.tan(math.radians(89.5))  # focal length per pixel of size, 179° view


class Intrinsics(BaseModel):
    """Pinhole intrinsics in pixels (finite; the focal lengths at most a 179° view of the
    frame are checked against the camera's size by ``CameraIn``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    fx: float = Field(..., gt=0)
    fy: float = Field(..., gt=0)
    cx: float
    cy: float

    @classmethod
    def parse(cls, text: str) -> Intrinsics:
        """'fx,fy,cx,cy' (pixels: ``xnect process --intrinsics``, the clip upload's
        ``intrinsics``) → Intrinsics; ValueError (pydantic's included) if not four finite
        numbers with fx, fy > 0."""
        vals = [float(v) for v in text.split(",")]
        if len(vals) != 4:
            raise ValueError(f"expected 4 numbers, got {len(vals)}")
        return cls.model_validate(dict(zip(("fx", "fy", "cx", "cy"), vals, strict=True)))


class CameraIn(BaseModel):
    """The session's camera. Give `intrinsics` or a horizontal `fov_deg`, or neither (the
    worker's default field of view, 60° unless configured, then applies)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    width: int = Field(..., ge=16, description="frame width, pixels")
    height: int = Field(..., ge=16, description="frame height, pixels")
    intrinsics: Intrinsics | None = None
    fov_deg: float | None = Field(default=None, gt=1.0, lt=179.0, description="horizontal, degrees")

    @model_validator(mode="after")
    def _one_of(self) -> CameraIn:
        if self.intrinsics is not None and self.fov_deg is not None:
            raise ValueError("camera: give intrinsics or fov_deg, not both")
        k = self.intrinsics
        # fx ≥ width / (2 tan(89.5°)): at most a 179° view, as fov_deg allows
        if k is not None and (k.fx < MIN_FOCAL * self.width or k.fy < MIN_FOCAL * self.height):
            raise ValueError(
                f"camera.intrinsics: expected fx ≥ {MIN_FOCAL * self.width:.3g} and "
                f"fy ≥ {MIN_FOCAL * self.height:.3g} px (a view under 179°), got "
                f"fx={k.fx:.3g}, fy={k.fy:.3g}"
            )
        return self


class CameraPublic(BaseModel):
    """The camera a session uses, resolved to intrinsics."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    fov_deg: float = Field(..., description="horizontal field of view, degrees")
    source: Literal["intrinsics", "fov", "default_fov"]


class GroundPlane(BaseModel):
    """A known floor: camera height above it, downward pitch and roll. Without one the
    floor is estimated from the people's feet (`FrameResult.floor`)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    camera_height_m: float = Field(..., gt=0, lt=20, description="metres above the floor")
    pitch_deg: float = Field(default=0.0, gt=-90, lt=90, description="downward tilt, degrees")
    roll_deg: float = Field(default=0.0, gt=-90, lt=90, description="roll, degrees")

    TEXT_FORM: ClassVar[str] = "HEIGHT,PITCH[,ROLL] (metres, degrees)"

    @classmethod
    def parse(cls, text: str) -> GroundPlane:
        """'height,pitch[,roll]' (metres, degrees: ``xnect process --ground-plane``, the clip
        upload's ``ground_plane``) → GroundPlane; ValueError (pydantic's included) if not."""
        vals = [float(v) for v in text.split(",")]
        if len(vals) not in (2, 3):
            raise ValueError(f"expected 2 or 3 numbers, got {len(vals)}")
        names = ("camera_height_m", "pitch_deg", "roll_deg")
        return cls.model_validate(dict(zip(names, vals, strict=False)))


class SessionOptions(BaseModel):
    """Stage III options of one session."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    tracking: bool = Field(
        default=True, description="Stage III (ids, fitting); False: per-frame poses"
    )
    max_people: int | None = Field(default=None, ge=1, le=64)
    filter_min_cutoff: float | None = Field(
        default=None, gt=0, description="1€ filter min cutoff, Hz"
    )
    filter_beta: float | None = Field(default=None, ge=0, description="1€ filter speed coefficient")
    proposal_whole_every: int | None = Field(
        default=None, ge=1, le=1000,
        description="frames between whole-frame person proposals (default: the worker's)",
    )  # fmt: skip
    proposal_sweep_frames: int | None = Field(
        default=None, ge=0, le=10000,
        description="frames over which the native-scale tiles are swept (0: no sweep)",
    )  # fmt: skip
    foot_lock: Literal["auto", "off"] | None = Field(
        default=None,
        description="planted feet held where they planted, the legs solved to reach them "
        "(auto), or the motion as fitted with contacts reported only (off); default: the "
        "worker's (XNECT_FOOT_LOCK, auto)",
    )


class SessionCreate(BaseModel):
    """Body of `POST /v1/sessions`."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    camera: CameraIn
    ground_plane: GroundPlane | None = None
    options: SessionOptions = Field(default_factory=lambda: SessionOptions())


class ZenohKeys(BaseModel):
    frames: str = Field(
        ..., description="publish msgpack frames here (FrameIn with token, or sealed)"
    )
    skeletons: str = Field(..., description="msgpack FrameResult of every processed frame")
    errors: str = Field(..., description="msgpack StreamError for frames that fail")
    sealed: bool = Field(
        False,
        description="the worker seals this session's payloads with its token (xnect/bus/seal.py) "
        "and accepts only sealed frames",
    )


class SessionPublic(BaseModel):
    """A live session as `GET /v1/sessions/{id}` reports it."""

    id: str
    camera: CameraPublic
    ground_plane: GroundPlane | None
    floor: FloorResult | None = Field(
        default=None, description="the floor as known now (given or estimated; Stage III)"
    )
    options: SessionOptions
    tracker: str = Field(..., description="'stage3' or 'per-frame'")
    created_us: int
    last_active_us: int
    expires_in_s: float
    frames_received: int
    frames_processed: int
    frames_dropped: int
    frames_failed: int
    queue_depth: int
    ws_url: str
    frames_url: str
    zenoh: ZenohKeys


class SessionCreated(SessionPublic):
    """Answer of `POST /v1/sessions`: the session and its token (shown only once)."""

    token: str = Field(..., description="send as X-Session-Token header or ?token=")


class SessionList(BaseModel):
    sessions: list[SessionPublic]


class FrameIn(BaseModel):
    """One frame on the WebSocket or zenoh (a msgpack map).

    Either an encoded `image` (JPEG/PNG bytes) or raw BGR bytes with `shape` [H, W, 3].
    `token` is required on zenoh (the WebSocket checks it when connecting), except in a
    sealed frame (``ZenohKeys.sealed``): opening it under the session key proves the token.
    """

    model_config = ConfigDict(extra="forbid")

    seq: int = Field(..., ge=0, le=MAX_INT64, description="frame sequence number")
    timestamp_us: int = Field(
        ..., ge=0, le=MAX_INT64, description="capture time, client's clock, µs"
    )
    image: bytes = Field(..., description="JPEG/PNG bytes, or raw BGR when shape is given")
    shape: tuple[int, int, int] | None = Field(default=None, description="[H, W, 3] for raw BGR")
    token: str | None = None


class StreamError(BaseModel):
    """An error for one frame (WebSocket, zenoh errors key); the session goes on."""

    type: Literal["error"] = "error"
    session_id: str | None = None
    frame: int | None = Field(default=None, description="sequence number when known")
    code: str = Field(..., description="machine-readable, e.g. bad_image, bad_message")
    message: str


ClipState = Literal["queued", "running", "done", "failed"]


class PersonSummary(BaseModel):
    """One tracked person of a clip (``tracking.quality``)."""

    id: int
    first_frame: int
    last_frame: int
    seconds: float = Field(..., description="from the first frame seen to the last")
    frames_seen: int
    fs_mm: float | None = Field(
        default=None, description="foot sliding: a toe's move on the floor, mm per 30 fps frame"
    )
    jitter_m_s3: float | None = Field(default=None, description="joints' third difference")
    uncertain_root_frames: int = Field(..., description="frames whose root is uncertain")


class FloorSummary(BaseModel):
    source: Literal["default", "estimated", "given"]
    camera_height_m: float
    pitch_deg: float
    roll_deg: float
    confidence: float


class ClipSummary(BaseModel):
    """The quality of a done clip's motion (``tracking.quality.clip_summary``)."""

    frames: int
    fps: float
    people: list[PersonSummary]
    fs_mm: float | None = Field(default=None, description="foot sliding over everyone, mm")
    jitter_m_s3: float | None = None
    floor: FloorSummary | None = None


class ClipPublic(BaseModel):
    """A clip job as `GET /v1/clips/{id}` reports it."""

    id: str
    state: ClipState
    reason: str | None = Field(default=None, description="why it failed")
    filename: str | None
    bytes: int
    width: int | None
    height: int | None
    video_fps: float | None
    frames_total: int | None
    frames_done: int
    progress: float = Field(..., ge=0, le=1)
    fps: float | None = Field(default=None, description="processing speed, frames per second")
    people: int | None = Field(default=None, description="distinct person ids in the result")
    created_us: int
    updated_us: int
    result_url: str
    summary: ClipSummary | None = Field(
        default=None, description="done: people, seconds each, the floor, foot sliding, jitter"
    )


class CharacterPublic(BaseModel):
    """A character uploaded to a clip (``PUT /v1/clips/{id}/character``)."""

    name: str
    bytes: int
    bones: int = Field(..., description="humanoid bones found on it")


class ClipCreated(ClipPublic):
    token: str = Field(..., description="send as X-Clip-Token header or ?token=")


class ClipList(BaseModel):
    clips: list[ClipPublic]


class ErrorBody(BaseModel):
    detail: str


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Readiness(BaseModel):
    ready: bool
    models: str
    reason: str | None = None


class SessionLoad(BaseModel):
    id: str
    queue_depth: int
    frames_processed: int
    frames_dropped: int


class WorkerStatus(BaseModel):
    """Answer of the zenoh queryable `xnect/v1/workers/{worker_id}`."""

    worker_id: str
    ready: bool
    models: str
    tracker: str
    sessions: list[SessionLoad] = Field(
        ..., description="per-session load; empty on the zenoh bus when API keys are on"
    )
    session_count: int
    max_sessions: int
    queue_depth: int
    frames_processed: int
    batches: int
    mean_batch: float
    busy: float = Field(..., description="fraction of the last interval spent in inference")
    clips_queued: int
    clips_running: int
    http_url: str | None
