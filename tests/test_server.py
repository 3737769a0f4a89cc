"""The server end to end: a real uvicorn on loopback, real websockets and httpx clients.

Most tests serve a random-init tiny model (fast, meaningless detections): they check the
protocol, the plumbing and the limits. The accuracy test needs the shipped weights and is
skipped while model/weights/husky_iiwa.pt is absent.
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest

from robocal.geometry.transforms import T_from_list, T_to_list, inv_T, rotation_angle_deg
from robocal.model.dataset import Dataset
from robocal.server.settings import Settings
from robocal.wire.codecs import encode_array
from tests.test_server_helpers import (
    Client,
    LiveServer,
    frame_msg,
    live_server,
    metric,
    points_msg,
    write_random_checkpoint,
)

TOKEN = "s3cret-token"


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


@pytest.fixture(scope="module")
def server(tiny_ckpt: Path):
    # calibration_min_score 0: the random model's scores say nothing, but every frame's best
    # detection should still go through the calibration path.
    with live_server(Settings(checkpoint=tiny_ckpt, device="cpu", calibration_min_score=0.0,
                              max_sessions=16)) as srv:
        yield srv


@pytest.fixture(scope="module")
def token_server(tiny_ckpt: Path):
    with live_server(Settings(checkpoint=tiny_ckpt, device="cpu", token=TOKEN,
                              max_sessions=2, queue_size=1, warmup=False)) as srv:
        yield srv


@pytest.fixture(scope="module")
def ds(small_dataset: Path) -> Dataset:
    return Dataset(small_dataset)


def scene(n: int = 4000, seed: int = 0) -> np.ndarray:
    """A camera-frame cloud (OpenCV: z forward): floor below, a block ahead."""
    rng = np.random.default_rng(seed)
    floor = np.column_stack([rng.uniform(-2, 2, n // 2), np.full(n // 2, 1.5),
                             rng.uniform(0.5, 4, n // 2)])
    block = np.column_stack([rng.uniform(-0.6, 0.6, n - n // 2), rng.uniform(0.3, 1.5,
                             n - n // 2), rng.uniform(2.0, 2.7, n - n // 2)])
    return np.concatenate([floor, block]).astype(np.float32)


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def assert_rigid(values: list[float]) -> np.ndarray:
    return T_from_list(values)  # raises unless a proper rigid transform


def same_result(a: dict[str, Any], b: dict[str, Any]) -> None:
    """Two results of one frame agree: detections and calibration (not timing)."""
    assert a["seq"] == b["seq"] and len(a["detections"]) == len(b["detections"])
    for da, db in zip(a["detections"], b["detections"], strict=True):
        assert da["score"] == pytest.approx(db["score"], abs=1e-9)
        for k in ("center", "size", "T_world_base"):
            np.testing.assert_allclose(da[k], db[k], atol=1e-9)
    assert ("calibration" in a) == ("calibration" in b)
    if "calibration" in a:
        ca, cb = a["calibration"], b["calibration"]
        assert [d["verified"] for d in a["detections"]] == \
            [d["verified"] for d in b["detections"]]
        for part in ("frame", "fused"):
            ta = (ca.get(part) or {}).get("T_map_world")
            tb = (cb.get(part) or {}).get("T_map_world")
            assert (ta is None) == (tb is None), part
            if ta is not None:
                np.testing.assert_allclose(ta, tb, atol=1e-9)
        assert ca["fused"]["frames"] == cb["fused"]["frames"]
        assert ca["fused"]["status"] == cb["fused"]["status"]


# -- HTTP ------------------------------------------------------------------------------------


def test_http_endpoints_and_docs(server: LiveServer) -> None:
    with httpx.Client(base_url=server.http) as http:
        assert http.get("/healthz").json() == {"status": "ok"}
        ready = http.get("/readyz")
        assert ready.status_code == 200 and ready.json()["status"] == "ready"
        info = http.get("/v1/info").json()
        assert info["protocol"] == 1 and info["ready"] is True
        assert {"raw", "zstd", "png", "lz4"} <= set(info["codecs"])
        assert set(info["sensor_presets"]) == {"hl2_longthrow", "hl2_ahat", "hl1_longthrow"}
        assert info["model"]["robot"] == "husky_iiwa" and info["robot"]["name"] == "husky_iiwa"
        assert info["limits"]["max_message_bytes"] >= 512 * 512 * 2 * 2  # raw AHAT, margin
        text = http.get("/metrics").text
        for name in ("robocal_frames_received_total", "robocal_frames_answered_total",
                     "robocal_frames_dropped_total", "robocal_errors_total",
                     "robocal_queue_depth", "robocal_batch_size_bucket",
                     "robocal_decode_seconds_bucket", "robocal_queue_seconds_bucket",
                     "robocal_detect_seconds_bucket", "robocal_total_seconds_bucket",
                     "robocal_open_sessions"):
            assert name in text, name
        spec = http.get("/openapi.json").json()
        assert {"/healthz", "/readyz", "/metrics", "/v1/info", "/v1/predict"} <= set(spec["paths"])
        body = spec["paths"]["/v1/predict"]["post"]["requestBody"]["content"]
        assert set(body) == {"application/json", "application/msgpack"}
        schemas = spec["components"]["schemas"]
        for name in ("PredictRequest", "Result", "Detection", "Fused", "Sensor", "Array",
                     "Hello", "Frame", "Welcome", "Error", "HttpError", "Info"):
            assert name in schemas, name
        assert http.get("/docs").status_code == 200


def test_settings_from_env_and_cli(monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    from robocal.cli import app

    monkeypatch.setenv("ROBOCAL_PORT", "9123")
    monkeypatch.setenv("ROBOCAL_DEVICE", "cpu")
    monkeypatch.setenv("ROBOCAL_TOKEN", "abc")
    monkeypatch.setenv("ROBOCAL_MAX_BATCH", "4")
    s = Settings()
    assert (s.port, s.device, s.token_value(), s.max_batch) == (9123, "cpu", "abc", 4)
    assert Settings(port=8001).port == 8001  # what the CLI passes wins over the environment
    monkeypatch.setenv("ROBOCAL_DEVICE", "tpu")
    with pytest.raises(ValueError):
        Settings()
    out = CliRunner().invoke(app, ["serve", "--help"], terminal_width=200).output
    for opt in ("--host", "--port", "--checkpoint", "--device", "--token"):
        assert opt in out
    missing = CliRunner().invoke(app, ["serve", "--checkpoint", "/nonexistent.pt",
                                       "--device", "cpu"])
    assert missing.exit_code != 0 and "not found" in missing.output


def test_not_ready_when_the_model_is_missing(tmp_path: Path) -> None:
    """/healthz serves, /readyz says why not, frames get not_ready / 503 + Retry-After."""
    srv = LiveServer(Settings(checkpoint=tmp_path / "missing.pt", device="cpu"))
    srv.thread.start()
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                r = httpx.get(f"{srv.http}/readyz")
                if r.json()["status"] == "failed":
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        assert r.status_code == 503 and "missing.pt" in r.json()["error"]
        assert httpx.get(f"{srv.http}/healthz").status_code == 200
        p = httpx.post(f"{srv.http}/v1/predict", json={"points": {}})
        assert p.status_code == 503 and p.json()["code"] == "not_ready"
        assert "Retry-After" in p.headers

        async def ws() -> None:
            c = await Client.open(srv.ws)
            err = await c.recv()
            assert err["type"] == "error" and err["code"] == "not_ready"
            assert await c.close_code() == 1013

        run(ws())
    finally:
        srv.stop()


# -- streaming -------------------------------------------------------------------------------


def test_stream_sequence_in_order(server: LiveServer, ds: Dataset) -> None:
    profile_center = np.array([0.155, 0.0, 0.62])

    async def go() -> None:
        c = await Client.open(server.ws)
        welcome = await c.hello(sensor={"preset": "hl2_longthrow"}, world_up=[0, 1, 0])
        assert welcome["type"] == "welcome" and welcome["protocol"] == 1
        assert welcome["session"] and welcome["model"]["robot"] == "husky_iiwa"
        assert set(welcome["limits"]) == {"max_message_bytes", "max_points"}
        verified = 0
        for i in range(10):
            frame = ds.frame(i)
            await c.send(frame_msg(frame, seq=100 + i))
            r = await c.recv()
            assert r["type"] == "result" and r["seq"] == 100 + i and r["t"] == frame.t
            assert r["dropped"] == 0 and r["detections"]
            assert set(r["timing"]) == {"queue_ms", "decode_ms", "detect_ms", "total_ms",
                                        "verify_ms"}
            assert r["timing"]["total_ms"] >= r["timing"]["detect_ms"] > 0
            scores = [d["score"] for d in r["detections"]]
            assert scores == sorted(scores, reverse=True) and 0 <= scores[-1] <= scores[0] <= 1
            for d in r["detections"]:
                T_wb = assert_rigid(d["T_world_base"])
                # the box centre in the world is the profile's centre carried by the pose
                np.testing.assert_allclose(T_wb[:3, :3] @ profile_center + T_wb[:3, 3],
                                           d["center"], atol=1e-6)
                assert len(d["size"]) == 3 and isinstance(d["verified"], bool)
            cal = r["calibration"]
            best = next((d for d in r["detections"] if d["verified"]), None)
            # Only a verified detection calibrates, at its refined pose.
            if best is None:
                assert cal.get("frame") is None
            else:
                assert set(best["fit"]) == {"rmse_m", "inlier_frac", "coverage"}
                T_wb = T_from_list(best["T_world_base"])
                np.testing.assert_allclose(cal["frame"]["T_map_world"],
                                           T_to_list(frame.T_map_base @ inv_T(T_wb)), atol=1e-9)
                verified += 1
            fused = cal["fused"]
            assert fused["frames"] == verified and fused["inliers"] <= verified
            assert fused["status"] in ("searching", "converging", "locked")
            if fused["status"] != "searching":
                R = assert_rigid(fused["T_map_world"])[:3, :3]
                np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-9)  # up -> +z
                assert fused["sigma_t_m"] >= 0 and fused["sigma_yaw_deg"] >= 0
            else:
                assert fused.get("T_map_world") is None
        # (a random model's detections verify only by chance: tests/test_verify.py has the
        # shipped model's)
        # reset: the next frame starts a new fusion; a frame without T_map_base has none
        await c.send({"type": "reset"})
        await c.send(frame_msg(ds.frame(0), seq=200))
        assert (await c.recv())["calibration"]["fused"]["frames"] <= 1
        await c.send(frame_msg(ds.frame(1), seq=201, with_map=False))
        assert "calibration" not in await c.recv()
        await c.send({"type": "bye"})
        assert await c.close_code() == 1000

    run(go())


def test_predict_json_and_msgpack_match_the_stream(server: LiveServer, ds: Dataset,
                                                   tmp_path: Path) -> None:
    frame = ds.frame(3)
    msg = frame_msg(frame, seq=7, codec="png")

    async def streamed(hello: dict[str, Any], m: dict[str, Any]) -> dict[str, Any]:
        c = await Client.open(server.ws)
        await c.hello(**hello)
        await c.send(m)
        r = await c.recv()
        await c.close()
        return r

    ref = run(streamed({"sensor": {"preset": "hl2_longthrow"}}, msg))
    body = {k: v for k, v in msg.items() if k != "type"}
    body["sensor"] = {"preset": "hl2_longthrow"}
    body["world_up"] = [0.0, 1.0, 0.0]
    # JSON, as curl sends it: array data in base64.
    as_json = dict(body, depth=dict(body["depth"],
                                    data=base64.b64encode(body["depth"]["data"]).decode()))
    r = httpx.post(f"{server.http}/v1/predict", content=json.dumps(as_json),
                   headers={"Content-Type": "application/json"}, timeout=60)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("application/json")
    same_result(r.json(), ref)
    r = httpx.post(f"{server.http}/v1/predict", content=msgpack.packb(body),
                   headers={"Content-Type": "application/msgpack",
                            "Accept": "application/msgpack"}, timeout=60)
    assert r.status_code == 200 and r.headers["content-type"] == "application/msgpack"
    same_result(msgpack.unpackb(r.content), ref)

    # Points without T_world_camera: the world is the camera, up defaults to [0, -1, 0].
    # The body from the helper the docs point to, sent by curl itself where there is one.
    pts = scene()
    ref = run(streamed({"world_up": [0, -1, 0]}, dict(points_msg(pts, 0), t=0.0)))
    np.save(tmp_path / "cloud.npy", pts)
    body_json = subprocess.run([sys.executable, "-m", "robocal.server.predict_body",
                                str(tmp_path / "cloud.npy"), "--codec", "zstd"],
                               check=True, capture_output=True, text=True).stdout
    (tmp_path / "frame.json").write_text(body_json)
    url = f"{server.http}/v1/predict"
    if shutil.which("curl"):
        out = subprocess.run(["curl", "-s", "-H", "Content-Type: application/json", "--data",
                              f"@{tmp_path / 'frame.json'}", url],
                             check=True, capture_output=True, text=True, timeout=60).stdout
        same_result(json.loads(out), ref)
    r = httpx.post(url, content=body_json, headers={"Content-Type": "application/json"},
                   timeout=60)
    assert r.status_code == 200, r.text
    same_result(r.json(), ref)


def test_bad_inputs_get_their_errors_while_another_session_is_served(
        server: LiveServer, ds: Dataset) -> None:
    limits = server.settings

    async def victim(stop: asyncio.Event) -> list[dict[str, Any]]:
        c = await Client.open(server.ws)
        await c.hello(sensor={"preset": "hl2_longthrow"})
        got, seq = [], 0
        while not stop.is_set():
            await c.send(frame_msg(ds.frame(seq % 10), seq))
            got.append(await c.recv())
            seq += 1
        await c.send({"type": "bye"})
        assert await c.close_code() == 1000
        return got

    async def expect_close(first: bytes | dict[str, Any], code: str, close: int) -> None:
        c = await Client.open(server.ws)
        await (c.send_raw(first) if isinstance(first, bytes) else c.send(first))
        err = await c.recv()
        assert err["type"] == "error" and err["code"] == code, err
        assert await c.close_code() == close

    async def attacker() -> None:
        hello = {"type": "hello", "protocol": 1, "client": "x"}
        await expect_close(b"\x00\xffnot msgpack", "bad_hello", 1003)  # garbage first
        await expect_close(frame_msg(ds.frame(0), 0), "bad_hello", 1003)  # frame before hello
        await expect_close(dict(hello, protocol=2), "bad_hello", 1003)
        await expect_close(dict(hello, sensor={"preset": "kinect"}), "bad_hello", 1003)
        await expect_close(dict(hello, world_up=[0, 0, 0]), "bad_hello", 1003)
        bad_lut = {"width": 4, "height": 3, "lut": encode_array(np.zeros((3, 3, 2), np.float32))}
        await expect_close(dict(hello, sensor=bad_lut), "bad_hello", 1003)

        c = await Client.open(server.ws)
        await c.hello(sensor={"preset": "hl2_longthrow"})
        good = frame_msg(ds.frame(0), 0)
        nan_pose = [float("nan")] * 16
        big = np.zeros((limits.max_points + 1, 3), np.float32)
        cases: list[tuple[Any, int | None]] = [
            (b"\xc1\xc1garbage", None),
            ("a text message", None),
            (dict(good, seq=1, depth=encode_array(np.zeros((100, 100), np.uint16))), 1),
            (points_msg(np.zeros((10, 2), np.float32), 2), 2),  # wrong shape
            (dict(good, seq=3, T_world_camera=nan_pose), 3),
            (dict(good, seq=4, T_world_camera=[0.0] * 16), 4),  # hl2ss's "not located"
            (dict(good, seq=5, depth=dict(good["depth"], codec="bogus")), 5),
            (points_msg(np.zeros((0, 3), np.float32), 6), 6),  # empty cloud
            (points_msg(big, 7, codec="zstd"), 7),  # too many points
            (dict(good, seq=8, depth=dict(good["depth"], codec="raw")), 8),  # wrong byte count
            (dict(good, seq=9, depth=dict(good["depth"], data=b"\x28\xb5\x2f\xfdjunk")), 9),
            ({k: v for k, v in dict(good, seq=10).items() if k != "T_world_camera"}, 10),
            (dict(good, seq=11, T_map_base=[1.0] * 16), 11),
            (dict(points_msg(scene(), 12), depth=good["depth"]), 12),  # both depth and points
            ({"type": "nonsense", "seq": 13}, 13),
        ]
        for msg, seq in cases:
            if isinstance(msg, bytes | str):
                await c.send_raw(msg)
            else:
                await c.send(msg)
            err = await c.recv()
            assert err["type"] == "error" and err["code"] == "bad_frame", (seq, err)
            assert err.get("seq") == seq, (seq, err)
        await c.send(dict(good, seq=99))  # the session goes on
        r = await c.recv()
        assert r["type"] == "result" and r["seq"] == 99
        # A message over max_message_bytes closes with 1009.
        await c.send_raw(b"\x00" * (limits.max_message_bytes + 1000))
        assert await c.close_code() == 1009

    async def go() -> None:
        stop = asyncio.Event()
        v = asyncio.create_task(victim(stop))
        try:
            await attacker()
        finally:
            stop.set()
        got = await v
        assert got and all(r["type"] == "result" for r in got)
        assert [r["seq"] for r in got] == list(range(len(got)))

    run(go())

    # The same over HTTP.
    def post(body: Any, **kw: Any) -> httpx.Response:
        return httpx.post(f"{server.http}/v1/predict", timeout=60, **kw,
                          **({"json": body} if body is not None else {}))

    r = post(None, content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 400 and r.json()["code"] == "bad_frame"
    r = post(None, content=b"\xc1", headers={"Content-Type": "application/msgpack"})
    assert r.status_code == 400 and r.json()["code"] == "bad_frame"
    pts = encode_array(scene())
    pts["data"] = base64.b64encode(pts["data"]).decode()
    r = post({"points": dict(pts, codec="bogus")})
    assert r.status_code == 400 and "codec" in r.json()["message"]
    r = post({"points": pts, "T_world_camera": [0.0] * 16})
    assert r.status_code == 400 and "T_world_camera" in r.json()["message"]
    depth = encode_array(np.zeros((288, 320), np.uint16), "zstd")
    depth["data"] = base64.b64encode(depth["data"]).decode()
    r = post({"depth": depth})
    assert r.status_code == 400 and "sensor" in r.json()["message"]
    r = post(None, content=b"\x00" * (2 * limits.max_message_bytes),
             headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and r.json()["code"] == "too_large"
    r = post({"points": pts})
    assert r.status_code == 200  # and it still serves


def test_token_and_session_limit(token_server: LiveServer) -> None:
    srv = token_server
    auth = {"Authorization": f"Bearer {TOKEN}"}

    async def go() -> None:
        c = await Client.open(srv.ws, headers={"Authorization": "Bearer wrong"})
        err = await c.recv()
        assert err["code"] == "unauthorized" and await c.close_code() == 1008
        c = await Client.open(srv.ws)  # no token anywhere
        await c.send({"type": "hello", "protocol": 1, "client": "x"})
        err = await c.recv()
        assert err["code"] == "unauthorized" and await c.close_code() == 1008
        c = await Client.open(srv.ws)
        await c.send({"type": "hello", "protocol": 1, "client": "x", "token": "nope"})
        assert (await c.recv())["code"] == "unauthorized" and await c.close_code() == 1008
        # The three accepted ways: header, query, hello.
        a = await Client.open(srv.ws, headers=auth)
        assert (await a.hello())["type"] == "welcome"
        b = await Client.open(srv.ws + f"?token={TOKEN}")
        assert (await b.hello())["type"] == "welcome"
        # max_sessions is 2: a third is refused, and admitted once one leaves.
        c = await Client.open(srv.ws)
        err = await c.recv()
        assert err["code"] == "overloaded" and await c.close_code() == 1013
        await a.send({"type": "bye"})
        assert await a.close_code() == 1000
        await asyncio.sleep(0.2)
        c = await Client.open(srv.ws)
        assert (await c.hello(token=TOKEN))["type"] == "welcome"
        await c.send(points_msg(scene(), 1))
        assert (await c.recv())["type"] == "result"
        await b.close()
        await c.close()

    run(go())
    body = {"points": encode_array(scene())}
    r = httpx.post(f"{srv.http}/v1/predict", content=msgpack.packb(body),
                   headers={"Content-Type": "application/msgpack"}, timeout=60)
    assert r.status_code == 401 and r.json()["code"] == "unauthorized"
    r = httpx.post(f"{srv.http}/v1/predict", content=msgpack.packb(body),
                   headers={"Content-Type": "application/msgpack", **auth}, timeout=60)
    assert r.status_code == 200
    assert httpx.get(f"{srv.http}/readyz").status_code == 200  # probes need no token
    assert metric(httpx.get(f"{srv.http}/metrics").text, "robocal_errors_total",
                  'code="unauthorized"') == 4


def test_a_full_queue_answers_503_with_retry_after(token_server: LiveServer) -> None:
    """queue_size 1: a burst of predicts gets 503 overloaded for what does not fit, at once."""
    body = msgpack.packb({"points": encode_array(scene(20000))})
    headers = {"Content-Type": "application/msgpack", "Authorization": f"Bearer {TOKEN}"}

    async def burst() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=token_server.http, timeout=60) as http:
            return await asyncio.gather(*(http.post("/v1/predict", content=body,
                                                    headers=headers) for _ in range(12)))

    rs = run(burst())
    codes = sorted(r.status_code for r in rs)
    assert set(codes) == {200, 503} and codes.count(200) >= 1, codes
    for r in rs:
        if r.status_code == 503:
            assert r.json()["code"] == "overloaded" and r.headers["Retry-After"] == "1"


def test_a_fast_sender_sees_drops_counted_exactly(server: LiveServer) -> None:
    n = 40
    before = metric(httpx.get(f"{server.http}/metrics").text, "robocal_frames_dropped_total")

    async def go() -> list[dict[str, Any]]:
        c = await Client.open(server.ws)
        await c.hello()
        clouds = [scene(20000, seed=i) for i in range(4)]
        for i in range(n):  # as fast as the socket takes them
            await c.send(points_msg(clouds[i % 4], i))
        await c.send({"type": "bye"})  # answers the frame in hand, then closes 1000
        got = []
        try:
            while True:
                got.append(await c.recv())
        except Exception:  # noqa: BLE001 - the close ends the loop
            pass
        assert c.conn.close_code == 1000
        return got

    got = run(go())
    assert all(r["type"] == "result" for r in got)
    seqs = [r["seq"] for r in got]
    assert seqs == sorted(set(seqs)) and seqs[-1] == n - 1  # in order; the latest answered
    dropped = sum(r["dropped"] for r in got)
    assert dropped == n - len(got) and dropped > 0
    after = metric(httpx.get(f"{server.http}/metrics").text, "robocal_frames_dropped_total")
    assert after - before == dropped


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return math.nan


def test_eight_sessions_at_5hz(server: LiveServer, ds: Dataset) -> None:
    """8 sessions x 5 Hz x 5 s (the 30 s run is benchmarks/bench_server.py): no errors,
    every session answered throughout, drops counted exactly, queue and memory bounded."""
    sessions, rate_hz, seconds = 8, 5.0, 5.0
    msgs = [frame_msg(ds.frame(i), 0) for i in range(10)]
    depth_seen: list[int] = []
    rss0 = _rss_mb()

    async def one(k: int) -> tuple[int, list[tuple[float, dict[str, Any]]]]:
        c = await Client.open(server.ws)
        await c.hello(sensor={"preset": "hl2_longthrow"})
        got: list[tuple[float, dict[str, Any]]] = []
        t0 = time.monotonic()

        async def reader() -> None:
            try:
                while True:
                    m = await c.recv(60)
                    got.append((time.monotonic() - t0, m))
            except Exception:  # noqa: BLE001 - the close ends it
                pass

        rd = asyncio.create_task(reader())
        sent = 0
        while time.monotonic() - t0 < seconds:
            await c.send(dict(msgs[(sent + k) % 10], seq=sent))
            sent += 1
            await asyncio.sleep(max(0.0, sent / rate_hz - (time.monotonic() - t0)))
        await c.send({"type": "bye"})
        await asyncio.wait_for(rd, 60)
        return sent, got

    async def watch(stop: asyncio.Event) -> None:
        while not stop.is_set():
            depth_seen.append(server.runtime.service.depth)
            await asyncio.sleep(0.05)

    async def go() -> list[tuple[int, list[tuple[float, dict[str, Any]]]]]:
        stop = asyncio.Event()
        w = asyncio.create_task(watch(stop))
        out = await asyncio.gather(*(one(k) for k in range(sessions)))
        stop.set()
        await w
        return out

    results = run(go())
    answers = [m for _, got in results for _, m in got]
    assert all(m["type"] == "result" for m in answers), [m for m in answers
                                                         if m["type"] != "result"][:3]
    # One frame's model time, measured: the machine may be busy with other work (training).
    detect_s = float(np.mean([m["timing"]["detect_ms"] + m["timing"]["verify_ms"]
                              for m in answers])) / 1e3
    counts = []
    for sent, got in results:
        msgs_ = [m for _, m in got]
        assert sent >= 0.7 * rate_hz * seconds  # the client shares the 2 cores
        assert sum(m["dropped"] for m in msgs_) == sent - len(msgs_)  # exact
        seqs = [m["seq"] for m in msgs_]
        assert seqs == sorted(set(seqs)) and seqs[-1] == sent - 1
        # Answered throughout: served in turn, so no session waits much longer than one
        # round of all sessions' frames.
        gaps = np.diff([0.0, *[t for t, _ in got]])
        assert gaps.max() < 1.5 * sessions * detect_s + 1.0, (gaps.max(), detect_s)
        counts.append(len(msgs_))
    # No starving: every session gets its turn, about seconds / (sessions x model time).
    fair = seconds / (sessions * detect_s)
    assert min(counts) >= min(3, 0.5 * fair) and min(counts) >= 0.5 * max(counts), counts
    assert max(depth_seen) <= sessions  # one waiting frame per session at most
    assert _rss_mb() - rss0 < 200


# -- accuracy with the shipped model --------------------------------------------------------


def _shipped_weights() -> Path:
    from robocal.model.detector import DEFAULT_WEIGHTS

    return DEFAULT_WEIGHTS


@pytest.mark.slow
@pytest.mark.skipif(not _shipped_weights().exists(),
                    reason="shipped weights model/weights/husky_iiwa.pt are absent (not "
                           "trained yet): the accuracy test needs the real model")
def test_fused_calibration_accuracy_with_the_shipped_model(tmp_path: Path) -> None:
    """A 20-frame synthetic sequence over /v1/stream: results in seq order with detections,
    and the fused T_map_world within 2 degrees and 5 cm of the truth.

    The 5 cm are measured where the robot is (the error of T_map_world applied to the
    robot's positions): the translation of T_map_world itself is the error at the headset
    world's origin, which the synthetic sequences put up to ~28 m away, where every 0.1
    degree of yaw is 5 cm.
    """
    from robocal.model.synth import SynthConfig, generate

    n = 20
    cfg = SynthConfig(frames_per_sequence=n, p_robot_absent=0.0, p_look_away=0.0,
                      p_partial=0.0)
    generate(tmp_path / "seq", n, seed=11, cfg=cfg)
    seq_ds = Dataset(tmp_path / "seq")
    T_mw_true = np.asarray(seq_ds.label(0).extra["truth"]["T_map_world"]).reshape(4, 4)
    truth_bases = [np.asarray(seq_ds.label(i).extra["truth"]["T_map_base"]).reshape(4, 4)
                   for i in range(n)]

    with live_server(Settings(device="cpu")) as srv:
        async def go() -> list[dict[str, Any]]:
            c = await Client.open(srv.ws)
            await c.hello(sensor={"preset": seq_ds.sensor.preset or "hl2_longthrow"},
                          world_up=list(seq_ds.world_up))
            out = []
            for i in range(n):
                await c.send(frame_msg(seq_ds.frame(i), i))
                out.append(await c.recv(120))
            await c.close()
            return out

        got = run(go())
    assert [r["seq"] for r in got] == list(range(n))
    assert sum(1 for r in got if r["detections"]) >= 0.8 * n
    fused = got[-1]["calibration"]["fused"]
    T_est = T_from_list(fused["T_map_world"])
    ang = rotation_angle_deg(T_est[:3, :3].T @ T_mw_true[:3, :3])
    T_wm = inv_T(T_mw_true)
    at_robot = max(float(np.linalg.norm(T_est[:3, :3] @ (T_wm[:3, :3] @ T[:3, 3] + T_wm[:3, 3])
                                        + T_est[:3, 3] - T[:3, 3])) for T in truth_bases)
    raw = float(np.linalg.norm(T_est[:3, 3] - T_mw_true[:3, 3]))
    assert ang <= 2.0 and at_robot <= 0.05, (
        f"rotation {ang:.2f} deg, {at_robot * 100:.1f} cm at the robot ({raw * 100:.1f} cm "
        f"at the world origin), {fused['inliers']}/{fused['frames']} inliers")
