"""Operations endpoints and the OpenAPI document of a real worker."""

from __future__ import annotations

from typing import Any

import httpx
from _server import create_session
from prometheus_client.parser import text_string_to_metric_families

CONTRACT = {
    ("post", "/v1/sessions"), ("get", "/v1/sessions"), ("get", "/v1/sessions/{session_id}"),
    ("delete", "/v1/sessions/{session_id}"), ("get", "/v1/sessions/{session_id}/stream"),
    ("post", "/v1/sessions/{session_id}/frames"), ("post", "/v1/clips"),
    ("get", "/v1/clips/{clip_id}"), ("get", "/v1/clips/{clip_id}/result"),
    ("delete", "/v1/clips/{clip_id}"), ("get", "/v1/skeleton"), ("get", "/healthz"),
    ("get", "/readyz"), ("get", "/metrics"),
}  # fmt: skip


def test_health_and_readiness(http: httpx.Client) -> None:
    assert http.get("/healthz").json() == {"status": "ok"}
    r = http.get("/readyz")
    assert r.status_code == 200 and r.json()["ready"] is True and r.json()["models"] == "default"


def test_skeleton(http: httpx.Client) -> None:
    doc = http.get("/v1/skeleton").json()
    names = [j["name"] for j in doc["joints"]]
    assert len(names) == 28 and names[0] == "pelvis" and "left_wrist" in names
    assert doc["num_dofs"] == len(doc["dofs"]) == 46 and doc["rotation_order"]
    assert doc["dofs"][0] == {"index": 0, "name": "root_tx", "joint": "pelvis",
                              "type": "translation", "axis": "x", "units": "metres",
                              "lower": None, "upper": None}  # fmt: skip


def test_openapi_lists_every_route_with_its_models(http: httpx.Client) -> None:
    doc = http.get("/openapi.json").json()
    ops = {(m, p) for p, item in doc["paths"].items() for m in item}
    assert ops >= CONTRACT, f"missing: {CONTRACT - ops}"
    schemas = doc["components"]["schemas"]

    def ref(content: dict[str, Any]) -> str:
        schema = next(iter(content.values()))["schema"]
        return str(schema.get("$ref", "")).rsplit("/", 1)[-1]

    paths = doc["paths"]
    assert ref(paths["/v1/sessions"]["post"]["requestBody"]["content"]) == "SessionCreate"
    assert ref(paths["/v1/sessions"]["post"]["responses"]["201"]["content"]) == "SessionCreated"
    assert ref(paths["/v1/sessions"]["get"]["responses"]["200"]["content"]) == "SessionList"
    frames = paths["/v1/sessions/{session_id}/frames"]["post"]
    assert set(frames["requestBody"]["content"]) == {"image/jpeg", "image/png"}
    assert ref(frames["responses"]["200"]["content"]) == "FrameResult"
    assert ref(frames["responses"]["422"]["content"]) == "ErrorBody"
    assert "video/mp4" in paths["/v1/clips"]["post"]["requestBody"]["content"]
    assert ref(paths["/v1/clips"]["post"]["responses"]["201"]["content"]) == "ClipCreated"
    assert ref(paths["/v1/clips/{clip_id}"]["get"]["responses"]["200"]["content"]) == "ClipPublic"
    ws = paths["/v1/sessions/{session_id}/stream"]["get"]
    assert ref(ws["requestBody"]["content"]) == "FrameIn"
    assert ref(paths["/v1/skeleton"]["get"]["responses"]["200"]["content"]) == "SkeletonInfo"
    assert {"SkeletonJoint", "SkeletonDof", "FloorResult"} <= set(schemas)
    for name in ("FrameIn", "FrameResult", "StreamError", "PersonResult", "SessionPublic"):
        assert name in schemas
    # Every operation answers with a documented model or a documented non-JSON body.
    for method, path in CONTRACT:
        responses = paths[path][method]["responses"]
        ok = next(v for k, v in responses.items() if k.startswith(("2", "1")))
        assert "content" in ok or method == "delete", (method, path)


def test_metrics_after_live_frames(http: httpx.Client, vtest_jpegs: list[bytes]) -> None:
    s = create_session(http)
    for i in range(2):
        r = http.post(
            f"/v1/sessions/{s['id']}/frames", content=vtest_jpegs[i],
            headers={"Content-Type": "image/jpeg", "X-Session-Token": s["token"]},
        )  # fmt: skip
        assert r.status_code == 200
    text = http.get("/metrics").text
    families = {f.name: f for f in text_string_to_metric_families(text)}
    processed = {
        sample.labels["session"]: sample.value
        for sample in families["xnect_frames_processed"].samples
        if sample.name.endswith("_total")
    }
    assert processed[s["id"]] == 2.0
    stages = {x.labels["stage"] for x in families["xnect_stage_seconds"].samples}
    assert {"stage1_2", "stage3"} <= stages
    for name in (
        "xnect_queue_depth",
        "xnect_sessions",
        "xnect_clip_jobs",
        "xnect_frames_dropped",
        "xnect_frame_latency_seconds",
        "xnect_batch_frames",
        "xnect_models_ready",
    ):
        assert name in families, name  # fmt: skip
    assert families["xnect_sessions"].samples[0].value >= 1
    assert families["xnect_models_ready"].samples[0].value == 1
    http.delete(f"/v1/sessions/{s['id']}", headers={"X-Session-Token": s["token"]})
    text = http.get("/metrics").text
    assert f'session="{s["id"]}"' not in text, "series of a closed session are dropped"
