"""The app factory's routes and error handlers, without a model: the lifespan never runs, so
the model is still "loading" and every frame is refused the protocol's way."""

from __future__ import annotations

import msgpack
import pytest
from fastapi.testclient import TestClient

from robocal.server.app import create_app
from robocal.server.settings import Settings

TOKEN = "t0ken"


@pytest.fixture()
def client() -> TestClient:
    # No `with`: the lifespan (and so the model's loading) never starts.
    return TestClient(create_app(Settings(token=TOKEN, retry_after_s=3)))


def test_health_while_loading(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 503 and r.headers["retry-after"] == "3"
    assert r.json() == {"sessions": 0, "queue_depth": 0, "status": "loading"}
    info = client.get("/v1/info").json()
    assert info["ready"] is False and info["model"] is None and info["protocol"] == 1
    assert "robocal_ready 0.0" in client.get("/metrics").text


def test_predict_errors_are_mapped_by_the_handlers(client: TestClient) -> None:
    body = {"seq": 1, "t": 0.0}
    r = client.post("/v1/predict", json=body)  # auth comes first
    assert r.status_code == 401 and r.json() == {"code": "unauthorized",
                                                 "message": "missing or wrong token"}
    r = client.post("/v1/predict?token=wrong", json=body)
    assert r.status_code == 401
    r = client.post("/v1/predict", json=body, headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 503 and r.headers["retry-after"] == "3"
    assert r.json() == {"code": "not_ready", "message": "the model is still loading"}
    r = client.post(f"/v1/predict?token={TOKEN}", json=body,
                    headers={"Accept": "application/msgpack"})
    assert r.headers["content-type"] == "application/msgpack"
    assert msgpack.unpackb(r.content)["code"] == "not_ready"
    metrics = client.get("/metrics").text
    assert 'robocal_errors_total{code="unauthorized"} 2.0' in metrics
    assert 'robocal_errors_total{code="not_ready"} 2.0' in metrics


def test_bad_bodies_and_internal_errors(client: TestClient) -> None:
    runtime = client.app.state.runtime
    runtime.frames.check_accepting = lambda seq=None: None  # as if the model were ready
    auth = {"Authorization": f"Bearer {TOKEN}"}
    r = client.post("/v1/predict", content=b"{not json", headers=auth)
    assert r.status_code == 400 and r.json()["code"] == "bad_frame"
    r = client.post("/v1/predict", content=msgpack.packb([1, 2]),
                    headers={**auth, "Content-Type": "application/msgpack"})
    assert r.status_code == 400 and "MessagePack map" in r.json()["message"]
    r = client.post("/v1/predict", content=b"x" * (runtime.settings.max_message_bytes * 2),
                    headers=auth)
    assert r.status_code == 413 and r.json()["code"] == "too_large"

    async def broken(*args: object) -> None:
        raise RuntimeError("a bug of ours")

    runtime.service.run_in_pool = broken
    r = client.post("/v1/predict", headers=auth, json={
        "seq": 1, "t": 0.0, "points": {"dtype": "float32", "shape": [1, 3], "codec": "raw",
                                       "data": "AAAAAAAAAAAAAAAA"}})
    assert r.status_code == 500
    assert r.json() == {"code": "internal", "message": "internal error"}


def test_stream_refuses_while_loading(client: TestClient) -> None:
    from starlette.websockets import WebSocketDisconnect

    with client.websocket_connect(f"/v1/stream?token={TOKEN}") as ws:
        err = msgpack.unpackb(ws.receive_bytes())
        assert err["type"] == "error" and err["code"] == "not_ready"
        with pytest.raises(WebSocketDisconnect) as e:
            ws.receive_bytes()
        assert e.value.code == 1013
    with client.websocket_connect("/v1/stream?token=wrong") as ws:
        assert msgpack.unpackb(ws.receive_bytes())["code"] == "unauthorized"
        with pytest.raises(WebSocketDisconnect) as e:
            ws.receive_bytes()
        assert e.value.code == 1008
