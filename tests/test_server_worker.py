"""server/worker.py with a fake model: latest wins in place, fairness, bounds, batching,
lazy decoding, and failures that stay with their own frame."""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from robocal.server.metrics import Metrics
from robocal.server.worker import InferenceWorker, Job, Submit, WorkerStopped


@dataclass
class Prepared:
    points_upright: np.ndarray
    tag: str


class FakeDetector:
    """Records each batch; a cloud whose first value is NaN makes detect() raise."""

    device = "cpu"

    def __init__(self, delay: float = 0.0) -> None:
        self.batches: list[list[float]] = []
        self.delay = delay
        self.gate = threading.Event()
        self.gate.set()

    def detect(self, clouds: list[np.ndarray]) -> list[list[Any]]:
        self.gate.wait(10)
        if any(np.isnan(c[0, 0]) for c in clouds):
            raise RuntimeError("bad cloud")
        self.batches.append([float(c[0, 0]) for c in clouds])
        time.sleep(self.delay)
        return [[f"det{c[0, 0]:.0f}"] for c in clouds]


class Harness:
    def __init__(self, max_batch: int = 1, queue_size: int = 8, max_wait_s: float = 0.0,
                 delay: float = 0.0) -> None:
        self.det = FakeDetector(delay)
        self.pool = ThreadPoolExecutor(2)
        self.decoded: list[str] = []
        self.ready = threading.Event()
        self.worker = InferenceWorker(lambda: self.det, None, self.pool, Metrics(), queue_size,
                                      max_batch, max_wait_s, on_ready=lambda d: self.ready.set(),
                                      on_failed=lambda e: None)

    def job(self, loop: asyncio.AbstractEventLoop, key: str, value: float,
            fail: Exception | None = None) -> Job:
        def prepare() -> Prepared:
            self.decoded.append(f"{key}:{value:.0f}")
            if fail is not None:
                raise fail
            return Prepared(np.full((4, 3), value, np.float32), f"{key}:{value:.0f}")

        return Job(key=key, prepare=prepare, future=loop.create_future(), loop=loop)

    def __enter__(self) -> Harness:
        self.worker.start()
        assert self.ready.wait(10)
        return self

    def __exit__(self, *exc: Any) -> None:
        self.det.gate.set()
        self.worker.stop(5)
        self.pool.shutdown()


def test_latest_wins_in_place_and_sessions_take_turns() -> None:
    async def go() -> None:
        loop = asyncio.get_running_loop()
        with Harness() as h:
            h.det.gate.clear()  # hold the model: everything below queues
            first = h.job(loop, "a", 0)
            assert h.worker.submit(first)[0] is Submit.QUEUED
            await asyncio.sleep(0.05)  # "a:0" is now in the model, blocked
            a1, b1, a2, c1, b2 = (h.job(loop, "a", 1), h.job(loop, "b", 10),
                                  h.job(loop, "a", 2), h.job(loop, "c", 20),
                                  h.job(loop, "b", 11))
            assert h.worker.submit(a1)[0] is Submit.QUEUED
            assert h.worker.submit(b1)[0] is Submit.QUEUED
            outcome, old = h.worker.submit(a2)
            assert outcome is Submit.REPLACED and old is a1
            assert h.worker.submit(c1)[0] is Submit.QUEUED
            assert h.worker.submit(b2) == (Submit.REPLACED, b1)
            assert h.worker.depth == 3
            h.det.gate.set()
            results = await asyncio.gather(first.future, a2.future, b2.future, c1.future)
            # a kept its place in line although its frame was replaced; b, then c
            assert h.det.batches == [[0.0], [2.0], [11.0], [20.0]]
            assert [r.prepared.tag for r in results] == ["a:0", "a:2", "b:11", "c:20"]
            assert results[1].detections == ["det2"] and results[1].queue_s > 0
            assert not a1.future.done() and not b1.future.done()  # the caller resolves these

    asyncio.run(go())


def test_queue_is_bounded_and_replaced_frames_are_not_decoded() -> None:
    async def go() -> None:
        loop = asyncio.get_running_loop()
        with Harness(queue_size=2) as h:
            h.det.gate.clear()
            busy = h.job(loop, "z", 99)
            h.worker.submit(busy)
            await asyncio.sleep(0.05)
            # z:99 runs; x and y queue (x's decoding is prefetched: it runs next)
            assert h.worker.submit(h.job(loop, "x", 1))[0] is Submit.QUEUED
            assert h.worker.submit(h.job(loop, "y", 2))[0] is Submit.QUEUED
            assert h.worker.submit(h.job(loop, "w", 3))[0] is Submit.FULL  # bounded
            for v in range(3, 30):  # y floods: replaced in place, never decoded
                assert h.worker.submit(h.job(loop, "y", v))[0] is Submit.REPLACED
            last = h.job(loop, "y", 30)
            h.worker.submit(last)
            h.det.gate.set()
            assert (await last.future).prepared.tag == "y:30"
            assert [d for d in h.decoded if d.startswith("y")] == ["y:30"]

    asyncio.run(go())


def test_batches_across_sessions() -> None:
    async def go() -> None:
        loop = asyncio.get_running_loop()
        with Harness(max_batch=3, max_wait_s=0.2) as h:
            jobs = [h.job(loop, k, v) for k, v in (("a", 1), ("b", 2), ("c", 3), ("d", 4))]
            for j in jobs:
                h.worker.submit(j)
            res = await asyncio.gather(*(j.future for j in jobs))
            assert h.det.batches == [[1.0, 2.0, 3.0], [4.0]]
            assert [r.batch_size for r in res] == [3, 3, 3, 1]

    asyncio.run(go())


def test_failures_stay_with_their_frame() -> None:
    async def go() -> None:
        loop = asyncio.get_running_loop()
        with Harness(max_batch=3, max_wait_s=0.2) as h:
            bad_decode = h.job(loop, "a", 1, fail=ValueError("corrupt"))
            bad_model = h.job(loop, "b", float("nan"))
            good = h.job(loop, "c", 3)
            for j in (bad_decode, bad_model, good):
                h.worker.submit(j)
            with pytest.raises(ValueError, match="corrupt"):
                await bad_decode.future
            with pytest.raises(RuntimeError, match="bad cloud"):
                await bad_model.future
            assert (await good.future).detections == ["det3"]
            # and the worker goes on
            after = h.job(loop, "a", 5)
            h.worker.submit(after)
            assert (await after.future).detections == ["det5"]

    asyncio.run(go())


def test_stop_finishes_queued_work_then_refuses() -> None:
    async def go() -> None:
        loop = asyncio.get_running_loop()
        h = Harness(delay=0.05).__enter__()
        jobs = [h.job(loop, k, v) for k, v in (("a", 1), ("b", 2))]
        for j in jobs:
            h.worker.submit(j)
        await asyncio.to_thread(h.worker.stop, 5)
        assert [(await j.future).detections for j in jobs] == [["det1"], ["det2"]]
        with pytest.raises(WorkerStopped):
            h.worker.submit(h.job(loop, "c", 3))
        h.pool.shutdown()

    asyncio.run(go())
