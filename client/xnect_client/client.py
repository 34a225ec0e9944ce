"""`Client`: the service's HTTP API (sessions, clips, skeleton) and the entry to live sessions.

>>> from xnect_client import Client                                    # doctest: +SKIP
>>> with Client("http://127.0.0.1:8000") as client:
...     with client.create_session(camera=(640, 480)) as session:
...         session.send(bgr_image)
...         result = session.next_result(timeout=5)
"""

from __future__ import annotations

import io
import json
import time
import zipfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlencode

import httpx

from xnect_client.errors import ServerUnreachableError, XnectError, raise_for_status
from xnect_client.formats import format_of
from xnect_client.models import (
    CameraIn,
    ClipCreated,
    ClipPublic,
    FrameResult,
    GroundPlane,
    Intrinsics,
    SessionCreate,
    SessionCreated,
    SessionOptions,
    SessionPublic,
    SkeletonInfo,
    StreamError,
    parse_stream_message,
)
from xnect_client.session import Backoff, Session

if TYPE_CHECKING:
    from xnect_client.bus import Subscription

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_ZENOH = "tcp/127.0.0.1:7447"
CHUNK = 1 << 20

CameraLike = CameraIn | dict[str, Any] | tuple[int, int]
Progress = Callable[[int, int | None], None]


def camera_in(
    camera: CameraLike,
    fov_deg: float | None = None,
    intrinsics: Sequence[float] | Intrinsics | None = None,
) -> CameraIn:
    """A `CameraIn` from a model, a dict, or (width, height) plus fov_deg/intrinsics."""
    if isinstance(camera, CameraIn):
        return camera
    if isinstance(camera, dict):
        return CameraIn.model_validate(camera)
    if not (isinstance(camera, tuple | list) and len(camera) == 2):
        raise ValueError(f"camera {camera!r}: expected (width, height), a dict or a CameraIn")
    k = intrinsics
    if k is not None and not isinstance(k, Intrinsics):
        fx, fy, cx, cy = (float(v) for v in k)
        k = Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy)
    return CameraIn(width=int(camera[0]), height=int(camera[1]), fov_deg=fov_deg, intrinsics=k)


class Client:
    """One xnect worker at `base_url`; `api_key` is sent as a bearer token when given."""

    def __init__(
        self, base_url: str = DEFAULT_URL, api_key: str | None = None, timeout: float = 30.0
    ) -> None:
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"base_url {base_url!r}: expected http://HOST:PORT or https://…")
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self._http = httpx.Client(base_url=self.base_url, headers=self.auth_headers(),
                                  timeout=timeout)  # fmt: skip

    # -- plumbing ---------------------------------------------------------------------------

    def auth_headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}

    def ws_url(self, session_id: str, token: str | None, format: str = "msgpack") -> str:
        """The WebSocket URL of a session's stream (token in the query)."""
        base = "ws" + self.base_url[4:]  # http→ws, https→wss
        query: dict[str, str] = {"format": format}
        if token:
            query["token"] = token
        return f"{base}/v1/sessions/{session_id}/stream?{urlencode(query)}"

    def viewer_url(self, session_id: str | None = None, token: str | None = None) -> str:
        """The browser viewer, opened on a session when given."""
        query = {k: v for k, v in (("session", session_id), ("token", token)) if v}
        return f"{self.base_url}/viewer" + (f"?{urlencode(query)}" if query else "")

    def _request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kw)
        except httpx.TransportError as exc:
            raise ServerUnreachableError(f"{method} {self.base_url}{path}: {exc}") from exc
        return raise_for_status(response)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- service ----------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        return self._request("GET", "/healthz").json()

    def ready(self) -> dict[str, Any]:
        """`/readyz` (raises `UnavailableError` while the models load)."""
        return self._request("GET", "/readyz").json()

    def wait_ready(self, timeout: float = 300.0, poll_s: float = 0.5) -> dict[str, Any]:
        """Poll `/readyz` until the worker is ready; raises TimeoutError after `timeout` s."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.ready()
            except XnectError as exc:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{self.base_url} not ready in {timeout} s: {exc}") from exc
            time.sleep(poll_s)

    def skeleton(self) -> SkeletonInfo:
        return SkeletonInfo.model_validate(self._request("GET", "/v1/skeleton").json())

    # -- live sessions ----------------------------------------------------------------------

    def list_sessions(self) -> list[SessionPublic]:
        body = self._request("GET", "/v1/sessions").json()
        return [SessionPublic.model_validate(s) for s in body["sessions"]]

    def get_session(self, session_id: str) -> SessionPublic:
        return SessionPublic.model_validate(
            self._request("GET", f"/v1/sessions/{session_id}").json()
        )

    def delete_session(self, session_id: str, token: str | None) -> None:
        headers = {"X-Session-Token": token} if token else {}
        self._request("DELETE", f"/v1/sessions/{session_id}", headers=headers)

    def create_session_raw(self, request: SessionCreate) -> SessionCreated:
        """`POST /v1/sessions` only (no stream)."""
        body = request.model_dump(exclude_none=True)
        return SessionCreated.model_validate(
            self._request("POST", "/v1/sessions", json=body).json()
        )

    def create_session(
        self,
        camera: CameraLike = (640, 480),
        *,
        fov_deg: float | None = None,
        intrinsics: Sequence[float] | Intrinsics | None = None,
        ground_plane: GroundPlane | dict[str, float] | None = None,
        tracking: bool = True,
        max_people: int | None = None,
        max_in_flight: int = 2,
        reconnect: bool = True,
        backoff: Backoff | None = None,
        give_up_after_s: float | None = 120.0,
        on_reconnect: Callable[[Session], None] | None = None,
        connect_timeout: float = 10.0,
        raise_errors: bool = True,
    ) -> Session:
        """Open a live session and its stream. camera: (width, height) of the frames you will
        send (plus fov_deg or intrinsics fx, fy, cx, cy in pixels), or a `CameraIn`.
        raise_errors: a frame the server refuses raises `StreamFrameError` from the results
        (False: it is only kept in `session.errors`)."""
        gp = GroundPlane.model_validate(ground_plane) if isinstance(ground_plane, dict) \
            else ground_plane  # fmt: skip
        request = SessionCreate(
            camera=camera_in(camera, fov_deg, intrinsics),
            ground_plane=gp,
            options=SessionOptions(tracking=tracking, max_people=max_people),
        )
        created = self.create_session_raw(request)
        session = Session(
            self, request, created, max_in_flight=max_in_flight, reconnect=reconnect,
            backoff=backoff, give_up_after_s=give_up_after_s, on_reconnect=on_reconnect,
            raise_errors=raise_errors,
        )  # fmt: skip
        if not session.wait_connected(connect_timeout):
            session.close()
            raise ServerUnreachableError(
                f"session {created.id}: WebSocket not open after {connect_timeout} s"
            )
        return session

    def subscribe(
        self,
        session_id: str,
        connect: Sequence[str] = (DEFAULT_ZENOH,),
        token: str | None = None,
    ) -> Subscription:
        """Results of a session from the zenoh bus (read-only). `connect`: the worker's zenoh
        endpoints (`xnect serve --zenoh-listen ...`); token: the session's, needed where the
        worker seals its bus (API keys on)."""
        from xnect_client.bus import Subscription

        return Subscription(session_id, connect, token=token)

    def watch(
        self, session_id: str, token: str, timeout: float | None = None
    ) -> Iterator[FrameResult | StreamError]:
        """A session's results over its WebSocket, without sending frames (see `watch`)."""
        return watch(self, session_id, token, timeout)

    # -- clips ------------------------------------------------------------------------------

    def upload_clip(
        self,
        path: str | Path,
        *,
        fov_deg: float | None = None,
        intrinsics: Sequence[float] | None = None,
        tracking: bool = True,
        progress: Progress | None = None,
        ground_plane: Sequence[float] | None = None,
    ) -> ClipCreated:
        """Upload a video file (streamed); `progress(bytes_sent, total)` is called per chunk.
        ground_plane: the floor if known, (camera height m, pitch °[, roll °]); else the
        worker finds it from the people's feet."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"clip {path}: no such file")
        total = path.stat().st_size
        params: dict[str, Any] = {"filename": path.name, "tracking": str(tracking).lower()}
        if fov_deg is not None:
            params["fov_deg"] = fov_deg
        if intrinsics is not None:
            params["intrinsics"] = ",".join(str(float(v)) for v in intrinsics)
        if ground_plane is not None:
            params["ground_plane"] = ",".join(str(float(v)) for v in ground_plane)

        # The route and the key first (a wrong --url or key fails before the file is sent).
        self._request("GET", "/v1/clips")

        def chunks() -> Iterator[bytes]:
            sent = 0
            with path.open("rb") as fh:
                while chunk := fh.read(CHUNK):
                    sent += len(chunk)
                    yield chunk
                    if progress is not None:
                        progress(sent, total)

        response = self._request(
            "POST", "/v1/clips", params=params, content=chunks(),
            headers={"Content-Type": "application/octet-stream", "Content-Length": str(total)},
            timeout=httpx.Timeout(30.0, write=300.0, read=300.0),
        )  # fmt: skip
        return ClipCreated.model_validate(response.json())

    def get_clip(self, clip_id: str) -> ClipPublic:
        return ClipPublic.model_validate(self._request("GET", f"/v1/clips/{clip_id}").json())

    def delete_clip(self, clip_id: str, token: str | None) -> None:
        """Remove a clip job, its upload, its character and its results."""
        headers = {"X-Clip-Token": token} if token else {}
        self._request("DELETE", f"/v1/clips/{clip_id}", headers=headers)

    def wait_clip(
        self,
        clip_id: str,
        timeout: float | None = None,
        poll_s: float = 0.5,
        progress: Callable[[ClipPublic], None] | None = None,
    ) -> ClipPublic:
        """Poll until the clip is done; raises XnectError if it failed, TimeoutError if slow."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            clip = self.get_clip(clip_id)
            if progress is not None:
                progress(clip)
            if clip.state == "done":
                return clip
            if clip.state == "failed":
                raise XnectError(f"clip {clip_id} failed: {clip.reason}")
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"clip {clip_id} is {clip.state} after {timeout} s")
            time.sleep(poll_s)

    def put_character(
        self, clip_id: str, token: str | None, path: str | Path,
        bone_map: dict[str, str] | None = None,
    ) -> dict[str, Any]:  # fmt: skip
        """Upload your own humanoid character (a GLB or VRM file) for a clip: its motion then
        comes on the character's bones (``download_clip(..., character=True)``). The server
        checks it at once: `HTTPError` (422) naming the humanoid bones it misses. bone_map:
        humanoid bone (or xnect joint) → the character's bone name, for bones not found by
        name."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"character {path}: no such file")
        headers = {"Content-Type": "model/gltf-binary"}
        if token:
            headers["X-Clip-Token"] = token
        params: dict[str, Any] = {"filename": path.name}
        if bone_map:
            params["bone_map"] = json.dumps(bone_map)
        response = self._request("PUT", f"/v1/clips/{clip_id}/character", params=params,
                                 content=path.read_bytes(), headers=headers)  # fmt: skip
        body: dict[str, Any] = response.json()
        return body

    def clip_result(
        self, clip_id: str, token: str | None, format: str = "jsonl", *,
        rig: str | None = None, person: int | None = None, character: bool = False,
    ) -> httpx.Response:  # fmt: skip
        """A finished clip's result in ``format`` (``xnect_client.formats.FORMATS``), on
        ``rig``'s bone names, of ``person`` only (character: on the uploaded character's own
        bones, ``put_character``), as the server answers it."""
        headers = {"X-Clip-Token": token} if token else {}
        params: dict[str, Any] = {"format": format}
        if rig is not None:
            params["rig"] = rig
        if person is not None:
            params["person"] = person
        if character:
            params["character"] = "true"
        return self._request("GET", f"/v1/clips/{clip_id}/result", params=params,
                             headers=headers, timeout=600.0)  # fmt: skip

    def download_clip(
        self, clip_id: str, token: str | None, out: str | Path, format: str | None = None, *,
        rig: str | None = None, person: int | None = None, character: bool = False,
    ) -> list[Path]:  # fmt: skip
        """Save a finished clip's motion in the format `out`'s suffix names (unless given;
        ``xnect_client.formats``: .jsonl, .bvh, .zip, .glb, .vrma, .fbx), on `rig`'s bone
        names, of `person` only. BVH: one file per person (with several people, `out`'s stem
        gets a `_person_<id>` suffix); a `.zip` `out` is always a zip (of person_<id>.bvh and,
        from the server, index.json). Written atomically; ValueError for an unknown suffix,
        before asking anything."""
        out = Path(out)
        fmt = format or format_of(out)
        response = self.clip_result(clip_id, token, fmt, rig=rig, person=person,
                                    character=character)  # fmt: skip
        body = response.content
        is_zip = response.headers.get("content-type", "").startswith("application/zip")
        zip_out = out.suffix.lower() == ".zip"
        if is_zip == zip_out or fmt != "bvh":
            return [_write_atomic(out, body)]
        if zip_out:  # one person's BVH, asked for as a zip
            name = _disposition_name(response) or "person.bvh"
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
                z.writestr(name, body)
            return [_write_atomic(out, buf.getvalue())]
        written = []
        with zipfile.ZipFile(io.BytesIO(body)) as z:
            for name in sorted(n for n in z.namelist() if n.endswith(".bvh")):
                target = out.with_name(f"{out.stem}_{Path(name).stem}{out.suffix or '.bvh'}")
                written.append(_write_atomic(target, z.read(name)))
        return written


def _disposition_name(response: httpx.Response) -> str | None:
    """The file name of a ``Content-Disposition: attachment; filename="..."`` answer."""
    value = response.headers.get("content-disposition", "")
    if "filename=" not in value:
        return None
    return Path(value.split("filename=", 1)[1].split(";")[0].strip().strip('"')).name or None


def _write_atomic(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    part = path.with_name(path.name + ".partial")
    part.write_bytes(data)
    part.replace(path)
    return path


def watch(client: Client, session_id: str, token: str, timeout: float | None = None
          ) -> Iterator[FrameResult | StreamError]:  # fmt: skip
    """Read a session's results over its WebSocket without sending frames (needs its token).

    Every result of the session arrives, whichever connection sent the frame. Ends when the
    server closes the stream; `timeout` bounds the wait for each message (TimeoutError).
    """
    import json

    import msgpack
    from websockets.sync.client import connect

    url = client.ws_url(session_id, token)
    with connect(url, additional_headers=client.auth_headers(), max_size=64 << 20) as ws:
        from websockets.exceptions import ConnectionClosed

        while True:
            try:
                message = ws.recv(timeout=timeout)
            except ConnectionClosed:
                return
            obj = msgpack.unpackb(message, raw=False) if isinstance(message, bytes) \
                else json.loads(message)  # fmt: skip
            yield parse_stream_message(obj)
