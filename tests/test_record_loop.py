"""Record, label, train, evaluate: the loop a user runs on their own robot in their own hall.

A real server (uvicorn on loopback) records a streamed session (`robocal serve --record`);
the labeling tool's headless path labels it from the robot's 3 base corners; the existing
training and evaluation read the recording as they read any dataset.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
from typer.testing import CliRunner

from robocal.cli import app as cli
from robocal.geometry.sensors import Sensor
from robocal.labeler.store import LabelStore
from robocal.model.dataset import Dataset
from robocal.model.synth import SynthConfig, generate
from robocal.model.train import train
from robocal.server.settings import Settings
from tests.test_label_helpers import base_corners
from tests.test_server_helpers import (
    TINY_OVERRIDES,
    Client,
    frame_msg,
    live_server,
    points_msg,
    write_random_checkpoint,
)

pytestmark = pytest.mark.slow


def test_record_label_train_eval(tmp_path: Path) -> None:
    # A session of 6 rendered frames: the robot in 5, one aimed away from it.
    src = tmp_path / "session"
    generate(src, 6, seed=1, workers=1, cfg=SynthConfig(frames_per_sequence=6))
    source = Dataset(src)
    rec = tmp_path / "recording"
    ckpt = write_random_checkpoint(tmp_path / "tiny.pt")
    settings = Settings(checkpoint=ckpt, device="cpu", warmup=False, record_dir=rec)

    async def stream(url: str) -> list[dict]:
        c = await Client.open(url)
        welcome = await c.hello(sensor={"preset": "hl2_longthrow"}, world_up=[0, 1, 0])
        results = []
        for i in range(len(source)):
            await c.send(frame_msg(source.frame(i), seq=10 + i, codec="png"))
            results.append(await c.recv())
        await c.send({"type": "bye"})
        assert await c.close_code() == 1000
        return [welcome, *results]

    with live_server(settings) as srv:
        welcome, *results = asyncio.run(stream(srv.ws))
        assert all(r["type"] == "result" for r in results)
        # /v1/predict frames are recorded too: points without T_world_camera (the world is
        # the camera, up its -y) go to a dataset of their own.
        body = {k: v for k, v in points_msg(np.random.default_rng(0).normal(
            0, 1, (2000, 3)), 0).items() if k not in ("type", "T_world_camera")}
        r = httpx.post(f"{srv.http}/v1/predict", content=msgpack.packb(body),
                       headers={"Content-Type": "application/msgpack"}, timeout=60)
        assert r.status_code == 200, r.text
    # The server has stopped: the recorder flushed.

    ds = Dataset(rec)
    assert len(ds) == len(source) and ds.sensor.preset == "hl2_longthrow"
    np.testing.assert_array_equal(ds.sensor.lut, Sensor.from_preset("hl2_longthrow").lut)
    assert ds.meta["generator"]["model"]["checkpoint"] == "tiny.pt"
    assert all(fid.split("-")[1] == welcome["session"] for fid in ds.ids)
    by_t = {source.frame(i).t: i for i in range(len(source))}
    for fid, res in zip(ds.ids, results, strict=True):  # ids sort in the order of arrival
        f = ds.frame(fid)
        g = source.frame(by_t[f.t])
        np.testing.assert_array_equal(f.depth, g.depth)
        np.testing.assert_array_equal(f.T_world_camera, g.T_world_camera)
        np.testing.assert_array_equal(f.T_map_base, g.T_map_base)
        lab = ds.label(fid)
        assert lab.status == "proposed" and lab.extra["seq"] == res["seq"]
        best = res["detections"][0]
        assert lab.extra["score"] == pytest.approx(best["score"])
        np.testing.assert_allclose(lab.robots[0].T_world_base.reshape(16),
                                   best["T_world_base"])
    (sub,) = [p for p in rec.iterdir() if p.name.startswith("sensor-")]
    assert len(Dataset(sub)) == 1 and Dataset(sub).world_up == (0.0, -1.0, 0.0)

    # Label the recording with the tool's headless path: 3 base corners of the robot (here
    # from the renderer's truth; a person clicks them), or "no robot".
    store = LabelStore(rec)
    for fid in ds.ids:
        truth = source.label(by_t[ds.frame(fid).t])
        if truth.status == "no_robot":
            store.write(fid, "no_robot")
            continue
        T = truth.robots[0].T_world_base
        _, robot, _ = store.label_from_corners(fid, base_corners(T)[[0, 1, 3]],
                                               front=T[:3, 0])
        np.testing.assert_allclose(robot.T_world_base, T, atol=1e-6)
        assert abs(robot.size[2] - 1.24) < 0.15  # the highest robot point the headset saw
    counts = LabelStore.counts(store.statuses())
    assert counts["labelled"] == 5 and counts["no_robot"] == 1 and counts["done"] == 6

    # Train a few iterations on it, then evaluate with `robocal eval`, unchanged.
    model_over = {k: v for k, v in TINY_OVERRIDES.items() if k != "name"}
    res = train(rec, "cpu", tmp_path / "run", device="cpu", progress=False,
                model_overrides=model_over,
                train_overrides={"iterations": 3, "batch_size": 3, "num_workers": 0,
                                 "log_every": 1})
    assert res.iteration == 3 and res.last.exists()
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert lines and all(np.isfinite(x["loss"]) for x in lines if x["kind"] == "train")
    out = tmp_path / "eval.json"
    run = CliRunner().invoke(cli, ["eval", "--data", str(rec), "--checkpoint", str(res.last),
                                   "--device", "cpu", "--json", str(out)])
    assert run.exit_code == 0, run.output
    metrics = json.loads(out.read_text())
    assert metrics["robot_frames"] == 5 and metrics["empty_frames"] == 1
