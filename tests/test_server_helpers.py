"""Shared by the server tests: a checkpoint to serve, a live uvicorn, a WebSocket client.

No tests here. The server runs for real on loopback (a socket bound to port 0) in a
background thread, and clients talk to it over TCP with websockets and httpx.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import httpx  # noqa: E402
import msgpack  # noqa: E402
import numpy as np  # noqa: E402
from websockets.asyncio.client import ClientConnection, connect  # noqa: E402
from websockets.exceptions import ConnectionClosed  # noqa: E402

from robocal.client_sim.server_process import Loopback  # noqa: E402
from robocal.geometry.transforms import T_to_list  # noqa: E402
from robocal.server.serve import DrainingServer, make_server  # noqa: E402
from robocal.server.settings import Settings  # noqa: E402
from robocal.wire.codecs import encode_array  # noqa: E402

# A random-init model small enough to answer in tens of milliseconds on 2 cores. Its
# detections are meaningless; the tests that need a real model use the shipped weights.
TINY_OVERRIDES = dict(
    name="tiny-random", num_points=2048, infer_points=2048,
    sa_npoint=(256, 128, 64, 32), sa_nsample=(16, 16, 8, 8),
    sa_mlp=((16, 16, 32), (32, 32, 64), (32, 32, 64), (32, 32, 64)),
    fp_mlp=((64, 64), (64, 64)), num_proposals=32, proposal_mlp=(32, 32, 32),
    head_hidden=(32, 32), score_threshold=0.0)


def write_random_checkpoint(path: Path, config: str = "tiny", seed: int = 0) -> Path:
    """A checkpoint in model.train's format with random weights: 'tiny' or 'cpu' sized."""
    import torch

    from robocal.model.profiles import load_profile
    from robocal.model.train import TRAIN_CPU, make_checkpoint
    from robocal.model.votenet import CPU, VoteNet

    cfg = replace(CPU, **TINY_OVERRIDES) if config == "tiny" else \
        replace(CPU, name="cpu-random")
    torch.manual_seed(seed)
    model = VoteNet(cfg).eval()
    ckpt = make_checkpoint(model, TRAIN_CPU, load_profile("husky_iiwa"),
                           state={"random_init": True})
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, path)
    return path


class LiveServer(Loopback):
    """uvicorn serving create_app(settings) on a loopback port, in a background thread."""

    def __init__(self, settings: Settings) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.settings = settings.model_copy(update={"host": "127.0.0.1", "port": self.port})
        self.server: DrainingServer = make_server(self.settings)
        self.runtime = self.server.runtime
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                       daemon=True)

    def start(self, timeout: float = 120.0) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.http}/readyz", timeout=2).status_code == 200:
                    return self
            if not self.thread.is_alive():
                raise RuntimeError("server thread died")
            time.sleep(0.1)
        raise TimeoutError("server not ready")

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)
        self.sock.close()


@contextlib.contextmanager
def live_server(settings: Settings) -> Iterator[LiveServer]:
    srv = LiveServer(settings).start()
    try:
        yield srv
    finally:
        srv.stop()


# -- a WebSocket client ---------------------------------------------------------------------


class Client:
    def __init__(self, conn: ClientConnection) -> None:
        self.conn = conn

    @classmethod
    async def open(cls, url: str, headers: dict[str, str] | None = None,
                   max_size: int | None = 2**26) -> Client:
        return cls(await connect(url, additional_headers=headers, max_size=max_size,
                                 open_timeout=20))

    async def send(self, obj: dict[str, Any]) -> None:
        await self.conn.send(msgpack.packb(obj, use_bin_type=True))

    async def send_raw(self, data: bytes | str) -> None:
        await self.conn.send(data)

    async def recv(self, timeout: float = 30.0) -> dict[str, Any]:
        data = await asyncio.wait_for(self.conn.recv(), timeout)
        return msgpack.unpackb(data, raw=False)

    async def hello(self, **fields: Any) -> dict[str, Any]:
        await self.send({"type": "hello", "protocol": 1, "client": "pytest", **fields})
        return await self.recv()

    async def close_code(self, timeout: float = 30.0) -> int | None:
        """Read until the server closes; its close code."""
        try:
            while True:
                await asyncio.wait_for(self.conn.recv(), timeout)
        except ConnectionClosed as e:
            return e.rcvd.code if e.rcvd is not None else None

    async def close(self) -> None:
        await self.conn.close()


# -- frames ------------------------------------------------------------------------------------


def frame_msg(frame: Any, seq: int, codec: str = "zstd", with_map: bool = True
              ) -> dict[str, Any]:
    """A dataset frame (model.dataset.Frame with depth) as a protocol frame message."""
    msg: dict[str, Any] = {"type": "frame", "seq": seq, "t": float(frame.t),
                           "depth": encode_array(frame.depth, codec),
                           "T_world_camera": T_to_list(frame.T_world_camera)}
    if with_map and frame.T_map_base is not None:
        msg["T_map_base"] = T_to_list(frame.T_map_base)
    return msg


def points_msg(points: np.ndarray, seq: int, T_world_camera: np.ndarray | None = None,
               codec: str = "raw") -> dict[str, Any]:
    return {"type": "frame", "seq": seq, "t": float(seq),
            "points": encode_array(np.asarray(points, np.float32), codec),
            "T_world_camera": T_to_list(np.eye(4) if T_world_camera is None else T_world_camera)}


def metric(text: str, name: str, labels: str = "") -> float:
    """A sample's value from Prometheus text (0 if absent)."""
    key = f"{name}{{{labels}}}" if labels else name
    for line in text.splitlines():
        if line.startswith(key + " "):
            return float(line.split()[-1])
    return 0.0
