"""Operations: liveness, readiness, Prometheus metrics, and the skeleton definition."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response, status

from xnect.api.deps import ApiKey, ServicesDep, api_key_problem
from xnect.wire import Health, Readiness, SkeletonInfo, WorkerStatus

router = APIRouter(tags=["ops"])


@router.get("/healthz", response_model=Health)
def healthz() -> Health:
    """The process answers."""
    return Health()


@router.get(
    "/readyz",
    response_model=Readiness,
    responses={503: {"model": Readiness, "description": "models not loaded (yet)"}},
)
def readyz(services: ServicesDep, response: Response) -> Readiness:
    """Ready when the models are loaded, Stage III's compiled kernels too (compiled once on a
    fresh install, for a minute or more), and the inference loop runs."""
    loop = services.loop
    ready = loop.ready and loop.alive
    if not ready:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    reason = None if ready else (loop.error or "models loading, or Stage III kernels compiling")
    return Readiness(ready=ready, models=services.settings.models, reason=reason)


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}},
)
def metrics(services: ServicesDep, request: Request) -> Response:
    """Prometheus metrics: stage latencies, frames processed/dropped per session, queue depth,
    sessions, clip jobs. With API keys on, the per-session series (labelled with session ids)
    are only shown to a caller with a key."""
    for state, n in services.clips.counts().items():
        services.metrics.clip_jobs.labels(state).set(n)
    text = services.metrics.render()
    if api_key_problem(request, services) is not None:
        text = b"".join(line for line in text.splitlines(keepends=True) if b'session="' not in line)
    return Response(text, media_type="text/plain; version=0.0.4")


@router.get("/v1/status", response_model=WorkerStatus, dependencies=[ApiKey])
def worker_status(services: ServicesDep) -> WorkerStatus:
    """The same status the zenoh queryable `xnect/v1/workers/{worker_id}` answers."""
    return services.status()


def skeleton_document() -> dict[str, Any]:
    from xnect.tracking.kinematics import skeleton_json

    doc: dict[str, Any] = skeleton_json()
    return doc


@router.get("/v1/skeleton", response_model=SkeletonInfo, dependencies=[ApiKey])
def skeleton() -> SkeletonInfo:
    """Joint names, parents, rest offsets (metres), DOF layout and limits."""
    return SkeletonInfo.model_validate(skeleton_document())
