"""The client's own wire models (pydantic), mirroring the service's `xnect.wire`.

They accept unknown fields (a newer server may add some) and never import the server package.
Coordinates: metres in the camera frame (x right, y down, z forward); 2D in pixels.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class _Wire(BaseModel):
    model_config = ConfigDict(extra="ignore")


class FootContact(_Wire):
    """One foot's contact with the floor."""

    foot: Literal["left", "right"]
    state: Literal["planted", "swing", "free"]
    probability: float = 0.0


class PersonResult(_Wire):
    """One person in one frame; joint lists are in the skeleton's joint order (J joints)."""

    id: int | None = None
    score: float = 0.0
    joints_2d: list[list[float]] = Field(..., description="(J, 2) pixels")
    confidence: list[float] = Field(..., description="(J,) in [0, 1]")
    joints_3d: list[list[float]] = Field(..., description="(J, 3) metres, camera frame")
    root_relative: bool = True
    rotations: list[list[float]] | None = Field(
        None, description="(J, 4) parent-relative unit quaternions x, y, z, w, camera frame"
    )
    root_position: list[float] | None = Field(None, description="(3,) metres, camera frame")
    dofs: list[float] | None = None
    tracking_state: list[int] | None = None
    world_joints_3d: list[list[float]] | None = Field(
        None, description="(J, 3) metres, world frame on the floor: y up, floor at y = 0"
    )
    world_root_position: list[float] | None = Field(None, description="(3,) metres, world frame")
    world_root_rotation: list[float] | None = Field(
        None, description="(4,) root quaternion x, y, z, w, world frame"
    )
    root_state: int | None = Field(None, description="2 tracked, 1 uncertain")
    root_sd_m: float | None = None
    contacts: list[FootContact] | None = Field(
        None, description="left and right foot: state planted / swing / free, probability"
    )

    def joints_3d_array(self) -> np.ndarray:
        """(J, 3) float64 metres."""
        return np.asarray(self.joints_3d, dtype=np.float64).reshape(-1, 3)

    def joints_2d_array(self) -> np.ndarray:
        """(J, 2) float64 pixels."""
        return np.asarray(self.joints_2d, dtype=np.float64).reshape(-1, 2)

    def rotations_array(self) -> np.ndarray | None:
        """(J, 4) float64 quaternions x, y, z, w, or None when the server sent none."""
        if self.rotations is None:
            return None
        return np.asarray(self.rotations, dtype=np.float64).reshape(-1, 4)


class FloorResult(_Wire):
    """The floor (normal · p + height = 0, p camera frame) and its world frame: origin on the
    floor below the camera, y up, z away from the camera, x to its left."""

    normal: list[float]
    height_m: float
    pitch_deg: float
    roll_deg: float
    confidence: float
    source: str
    camera_position: list[float]
    camera_rotation: list[float]


class FrameResult(_Wire):
    """All people of one processed frame."""

    type: Literal["result"] = "result"
    session_id: str | None = None
    frame: int
    timestamp_us: int
    received_us: int | None = None
    processed_us: int | None = None
    width: int
    height: int
    source: str | None = None
    people: list[PersonResult]
    floor: FloorResult | None = None
    dropped: int | None = None


class StreamError(_Wire):
    """An error for one frame; the session goes on."""

    type: Literal["error"] = "error"
    session_id: str | None = None
    frame: int | None = None
    code: str
    message: str


class Intrinsics(_Wire):
    fx: float
    fy: float
    cx: float
    cy: float


class CameraIn(_Wire):
    """The session's camera: image size, and intrinsics or a horizontal field of view."""

    width: int
    height: int
    intrinsics: Intrinsics | None = None
    fov_deg: float | None = None


class GroundPlane(_Wire):
    camera_height_m: float
    pitch_deg: float = 0.0
    roll_deg: float = 0.0


class SessionOptions(_Wire):
    tracking: bool = True
    max_people: int | None = None
    filter_min_cutoff: float | None = None
    filter_beta: float | None = None
    proposal_whole_every: int | None = None
    proposal_sweep_frames: int | None = None
    foot_lock: Literal["auto", "off"] | None = None


class SessionCreate(_Wire):
    """Body of `POST /v1/sessions`."""

    camera: CameraIn
    ground_plane: GroundPlane | None = None
    options: SessionOptions = Field(default_factory=SessionOptions)


class ZenohKeys(_Wire):
    frames: str
    skeletons: str
    errors: str | None = None
    sealed: bool = False


class SessionPublic(_Wire):
    """A live session as the server reports it."""

    id: str
    tracker: str | None = None
    frames_received: int = 0
    frames_processed: int = 0
    frames_dropped: int = 0
    frames_failed: int = 0
    ws_url: str | None = None
    frames_url: str | None = None
    zenoh: ZenohKeys | None = None
    camera: dict[str, Any] | None = None
    floor: FloorResult | None = None


class SessionCreated(SessionPublic):
    token: str | None = None


class ClipPublic(_Wire):
    """A clip job: state is queued, running, done or failed."""

    id: str
    state: str
    reason: str | None = None
    filename: str | None = None
    bytes: int = 0
    frames_total: int | None = None
    frames_done: int = 0
    progress: float = 0.0
    fps: float | None = None
    people: int | None = None
    result_url: str | None = None


class ClipCreated(ClipPublic):
    token: str | None = None


class SkeletonJoint(_Wire):
    name: str
    parent: str | None
    rest_offset: list[float] = Field(..., description="(3,) metres from the parent, camera frame")
    unity_bone: str | None = None


class SkeletonInfo(_Wire):
    """The skeleton as `GET /v1/skeleton` serves it (joint order = result joint order)."""

    joints: list[SkeletonJoint]
    root: str | None = None

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    def parents(self) -> np.ndarray:
        """(J,) int parent index, -1 for the root."""
        index = {j.name: i for i, j in enumerate(self.joints)}
        return np.array([-1 if j.parent is None else index[j.parent] for j in self.joints])

    def rest_offsets(self) -> np.ndarray:
        """(J, 3) float64 metres, camera frame of a person facing the camera."""
        return np.asarray([j.rest_offset for j in self.joints], dtype=np.float64)


def parse_stream_message(obj: dict[str, Any]) -> FrameResult | StreamError:
    """A decoded WS/zenoh message (dict) to a `FrameResult` or a `StreamError`."""
    if obj.get("type") == "error":
        return StreamError.model_validate(obj)
    return FrameResult.model_validate(obj)
