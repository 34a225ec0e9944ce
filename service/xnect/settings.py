"""Settings of the worker (`xnect serve`): one `Settings` object, built once and passed down.

Every field can be set from the environment with the prefix ``XNECT_`` (e.g. ``XNECT_PORT``,
``XNECT_API_KEYS=key1,key2``); `xnect serve` options override the environment.
"""

from __future__ import annotations

import ipaddress
import uuid
from pathlib import Path
from typing import Annotated, Literal

import platformdirs
from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from xnect.pipeline.types import PRECISIONS
from xnect.tracking.camera import DEFAULT_HFOV_DEG as DEFAULT_FOV_DEG

LOOPBACK_NAMES = frozenset({"localhost", "ip6-localhost"})


def is_loopback(host: str) -> bool:
    """True when `host` only accepts connections from this machine."""
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _split_csv(value: object) -> object:
    if isinstance(value, str):
        return [v.strip() for v in value.split(",") if v.strip()]
    return value


class Settings(BaseSettings):
    """Limits, endpoints and folders of one worker. Refuses unsafe combinations."""

    model_config = SettingsConfigDict(env_prefix="XNECT_", extra="forbid")

    host: str = Field("127.0.0.1", description="HTTP listen address (loopback unless keys)")
    port: int = Field(8000, ge=0, le=65535, description="HTTP port")
    public_url: str | None = Field(
        None, description="base URL clients reach this worker at (default: from the request)"
    )
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="bearer API keys; required when host is not loopback"
    )
    worker_id: str = Field(
        default_factory=lambda: uuid.uuid4().hex[:12], description="zenoh worker id (random)"
    )

    models: str = Field("default", description="'default' or a model folder of xnect train")
    inference_threads: int = Field(0, ge=0, description="ONNX Runtime threads (0: all cores)")
    providers: str = Field(
        "CPUExecutionProvider",
        description="ONNX Runtime execution providers in order, e.g. trt,cuda,cpu (the gpu "
        "extra); unavailable ones fall back to the CPU with a warning",
    )
    precision: str = Field(
        "auto",
        pattern=f"^({'|'.join(PRECISIONS)})$",
        description="model precision: auto (bf16 BlazePose where the CPU computes bfloat16 "
        "natively, else fp32), fp32, fp16 (GPU), bf16 (CPU)",
    )
    cache_dir: Path | None = Field(None, description="model cache (default: the XDG cache)")
    data_dir: Path = Field(
        default_factory=lambda: Path(platformdirs.user_data_dir("xnect")) / "worker",
        description="clip uploads, results and the SQLite job database",
    )

    zenoh_enabled: bool = Field(True, description="the zenoh bus (--no-zenoh: HTTP only)")
    zenoh_listen: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="zenoh endpoints to listen on, e.g. tcp/127.0.0.1:7447"
    )
    zenoh_connect: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="zenoh router endpoints to connect to"
    )
    zenoh_multicast_scouting: bool = Field(False, description="zenoh multicast discovery")
    zenoh_users_file: Path | None = Field(
        None,
        description="zenoh user/password file (a 'user:password' line each): peers and clients "
        "must log in to the worker's zenoh with one of them (zenoh's usrpwd authentication)",
    )
    zenoh_seal: str = Field(
        "auto",
        pattern="^(auto|on|off)$",
        description="seal each session's zenoh payloads with its token (AES-GCM; frames must "
        "come sealed too): auto = on with API keys",
    )
    zenoh_user: str | None = Field(
        None, description="the worker's own zenoh user, to log in to routers that require one"
    )
    zenoh_password: str | None = Field(
        None, description="the worker's own zenoh password (with --zenoh-user)"
    )

    max_sessions: int = Field(16, ge=1, description="live sessions at once")
    session_idle_s: float = Field(120.0, gt=0, description="idle sessions expire after this")
    session_queue: int = Field(2, ge=1, description="waiting frames per session before drops")
    max_frame_bytes: int = Field(8 * 1024 * 1024, ge=1024, description="largest frame, bytes")
    max_width: int = Field(3840, ge=16, description="widest frame or clip, pixels")
    max_height: int = Field(2160, ge=16, description="tallest frame or clip, pixels")
    max_batch: int = Field(8, ge=1, description="frames per Stage I/II call")
    batch_window_ms: float = Field(
        0.0, ge=0, le=100, description="wait this long for other sessions' frames to batch them"
    )
    max_json_bytes: int = Field(
        64 * 1024, ge=1024, description="largest JSON request body (session create), bytes"
    )
    max_connections: int = Field(
        512, ge=8, description="open HTTP/WebSocket connections before new ones get 503"
    )
    keep_alive_s: int = Field(5, ge=1, description="idle keep-alive connections close after, s")
    max_clip_bytes: int = Field(512 * 1024 * 1024, ge=1024, description="largest upload, bytes")
    max_character_bytes: int = Field(
        64 * 1024 * 1024, ge=1024, description="largest character (GLB/VRM) upload, bytes"
    )
    clip_batch: int = Field(4, ge=1, description="clip frames per step between live batches")
    foot_lock: Literal["auto", "off"] = Field(
        "auto", description="planted feet held and legs solved to reach them (auto), or off"
    )
    proposal_whole_every: int = Field(
        3, ge=1, description="frames between whole-frame person proposals of a tracked stream"
    )
    proposal_sweep_frames: int = Field(
        15, ge=0, description="frames over which a tracked stream sweeps the native-scale tiles"
    )
    proposal_sweep_max_frames: int = Field(
        120, ge=0,
        description="longest sweep period: sweeps that find nobody new double the period up "
        "to this (0: no backing off)",
    )  # fmt: skip
    proposal_search_frames: int = Field(
        15, ge=0,
        description="frames a tracked stream looks again, with each glance, where someone who "
        "vanished behind another person should be (0: never)",
    )  # fmt: skip
    proposal_quiet_frames: int = Field(
        30, ge=0,
        description="while the people a tracked stream follows stay put and nothing moves "
        "outside them, its glance and sweep run once per this many frames (0: on their "
        "schedule)",
    )  # fmt: skip
    proposal_motion: bool = Field(
        True,
        description="a tracked stream's sweep looks first where the frame moves outside the "
        "people it follows (false: the frames are not used to plan the proposals)",
    )
    proposal_apart: bool = Field(
        True,
        description="a tracked stream's sweep tiles run apart from its frames, on a thread of "
        "their own; the people they find join a frame or two later (false: each frame waits "
        "for its tile)",
    )
    default_fov_deg: float = Field(
        DEFAULT_FOV_DEG, gt=1.0, lt=179.0, description="horizontal field of view without intrinsics"
    )
    frame_preview: bool = Field(
        True,
        description="keep each session's last processed frame and serve it as a JPEG to "
        "holders of the session's token (GET /v1/sessions/{id}/frame.jpg, the viewer's video); "
        "--no-frame-preview: frames are dropped once processed",
    )
    log_format: str = Field("json", pattern="^(json|text)$", description="json or text logs")

    @field_validator("api_keys", "zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _csv(cls, value: object) -> object:
        return _split_csv(value)

    @field_validator("api_keys")
    @classmethod
    def _keys_long_enough(cls, keys: list[str]) -> list[str]:
        for k in keys:
            if len(k) < 16:
                raise ValueError(f"api key of {len(k)} characters: expected at least 16")
        return keys

    @model_validator(mode="after")
    def _refuse_open_without_keys(self) -> Settings:
        if not is_loopback(self.host) and not self.api_keys:
            raise ValueError(
                f"host {self.host!r} is not loopback: refusing to start without an API key "
                "(set --api-key or XNECT_API_KEYS)"
            )
        return self

    @model_validator(mode="after")
    def _zenoh_login_complete(self) -> Settings:
        if (self.zenoh_user is None) != (self.zenoh_password is None):
            raise ValueError("zenoh_user and zenoh_password: give both or neither")
        if self.zenoh_users_file is not None and not self.zenoh_users_file.is_file():
            raise ValueError(f"zenoh_users_file {self.zenoh_users_file}: no such file")
        return self

    @property
    def auth_required(self) -> bool:
        return bool(self.api_keys)

    @property
    def bus_sealed(self) -> bool:
        """Whether the sessions' zenoh payloads are sealed with their tokens."""
        return self.zenoh_seal == "on" or (self.zenoh_seal == "auto" and self.auth_required)
