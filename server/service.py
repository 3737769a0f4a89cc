"""``Service``: runs the model, and nothing else.

It loads the detector in the inference worker's thread (server/worker.py), warms it up
(server/warmup.py), owns the decode pool, and runs queued jobs in batches. Sessions, readiness
as the HTTP side sees it, draining, recording and the protocol's results are elsewhere
(server/sessions.py, server/runtime.py, server/frames.py, server/results.py).
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from robocal.server.metrics import Metrics
from robocal.server.settings import Settings
from robocal.server.warmup import warm_up
from robocal.server.worker import InferenceWorker, Job, Submit
from robocal.wire.protocol import ModelInfo

log = logging.getLogger("robocal.server")

# The checkpoint that model_info names when none is configured (model/weights/husky_iiwa.pt).
SHIPPED_CHECKPOINT = "husky_iiwa.pt"


class Service:
    """The detector behind a bounded, fair queue; loaded in the background by ``start``."""

    def __init__(self, settings: Settings, metrics: Metrics) -> None:
        self.settings = settings
        self.metrics = metrics
        self.loaded = False  # loaded and warmed up
        self.failure_exc: BaseException | None = None  # why it failed to load
        self.detector: Any = None
        self.fitter: Any = None  # model.refine.PoseFitter, loaded with the detector
        self.model_info: ModelInfo | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.pool: ThreadPoolExecutor | None = None
        self.worker: InferenceWorker | None = None
        self._on_loaded: Callable[[Service], None] | None = None

    # -- life cycle ---------------------------------------------------------------------------

    async def start(self, on_loaded: Callable[[Service], None] | None = None) -> None:
        """Start loading the model in the worker thread; returns at once (not loaded yet).

        ``on_loaded(service)`` runs on the event loop once the model is loaded and warm.
        """
        self.loop = asyncio.get_running_loop()
        self._on_loaded = on_loaded
        s = self.settings
        self.pool = ThreadPoolExecutor(s.decode_workers, thread_name_prefix="robocal-decode")
        self.worker = InferenceWorker(
            load=self._load_model, warmup=self._warmup if s.warmup else None, pool=self.pool,
            metrics=self.metrics, queue_size=s.queue_size, max_batch=s.max_batch,
            max_wait_s=s.max_wait_ms / 1000.0,
            on_ready=lambda det: self.loop.call_soon_threadsafe(self._set_loaded, det),
            on_failed=lambda e: self.loop.call_soon_threadsafe(self._set_failed, e),
            verify=self._verify if s.verify else None)
        self.worker.start()

    async def stop(self) -> None:
        """Finish the jobs in hand (up to drain_timeout_s), then end the worker and the pool."""
        if self.worker is not None:
            await asyncio.to_thread(self.worker.stop, self.settings.drain_timeout_s)
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)

    def _load_model(self) -> Any:
        # Imported here: torch and the model stay out of processes that only parse settings.
        import torch

        if self.settings.keep_freed_memory:
            from robocal.allocator import keep_freed_memory

            keep_freed_memory()

        from robocal.model.detector import Detector

        threads = self.settings.torch_threads or os.cpu_count() or 1
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        det = Detector.load(self.settings.checkpoint, device=self.settings.device)
        if self.settings.verify:
            from robocal.model.refine import FitConfig, PoseFitter

            prof = det.profile
            cfg = FitConfig(occluders_hide=self.settings.verify_occluders_hide)
            self.fitter = PoseFitter.for_profile(prof, cfg)
        log.info("model loaded in %.1f s: %s on %s, %d torch threads", time.perf_counter() - t0,
                 self.settings.checkpoint or "shipped weights", det.device, threads)
        return det

    def _verify(self, prepared: Any, detections: list[Any]) -> list[Any]:
        """Refine and verify the frame's best detections (model/refine.py), in the worker."""
        joints = prepared.joints
        if joints is not None and not set(self.fitter.model.joint_names()) <= set(joints):
            joints = None  # not all of the arm's joints: its pose is unknown
        return [self.fitter.fit(prepared.points_upright, d.T_upright_base, joints)
                for d in detections[: self.settings.verify_top_k]
                if d.score >= self.settings.verify_min_score]

    def _warmup(self, det: Any) -> None:
        warm_up(det, self.worker.max_batch or 1)

    def _set_loaded(self, det: Any) -> None:
        self.detector = det
        ckpt = self.settings.checkpoint
        self.model_info = ModelInfo(name=det.cfg.name, robot=det.profile.name,
                                    checkpoint=Path(ckpt).name if ckpt else SHIPPED_CHECKPOINT)
        self.loaded = True
        if self._on_loaded is not None:
            self._on_loaded(self)
        log.info("ready: max_batch %s, max_wait %.1f ms", self.worker.max_batch,
                 self.settings.max_wait_ms)

    def _set_failed(self, e: BaseException) -> None:
        self.failure_exc = e

    @property
    def failure(self) -> str | None:
        """Why the model failed to load ("Type: message"); None unless it did."""
        e = self.failure_exc
        return None if e is None else f"{type(e).__name__}: {e}"

    # -- running frames -----------------------------------------------------------------------

    def submit(self, key: str, prepare: Callable[[], Any], context: Any
               ) -> tuple[Job, Submit, Job | None]:
        """Queue ``prepare`` (run in the decode pool before its turn) under ``key``.

        Returns (the job, its outcome, the job it replaced if any); see InferenceWorker.submit.
        Raises WorkerStopped once the worker stops.
        """
        job = Job(key=key, prepare=prepare, future=self.loop.create_future(), loop=self.loop,
                  context=context)
        outcome, old = self.worker.submit(job)
        return job, outcome, old

    def cancel(self, key: str) -> None:
        """Withdraw a key's waiting job, if any (its session closed, its request went away)."""
        if self.worker is not None:
            self.worker.cancel(key)

    @property
    def depth(self) -> int:
        """Jobs waiting for the model."""
        return self.worker.depth if self.worker is not None else 0

    async def run_in_pool(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` in the decode pool (CPU-bound preparation off the event loop)."""
        return await self.loop.run_in_executor(self.pool, fn, *args)
