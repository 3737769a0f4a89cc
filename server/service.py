"""The running service: model worker, decode pool, sessions, readiness, draining.

One ``Service`` per app (create_app makes it; the lifespan starts and stops it). The HTTP
routes and the stream sessions go through it for everything that is not transport: queueing
a checked frame for the inference worker (which has it decoded in the decode pool just
before its turn), and turning the model's answer into a protocol ``Result``.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from robocal.server.calibration import SessionCalibration
from robocal.server.metrics import Metrics
from robocal.server.prep import CheckedFrame, PrepLimits, decode_frame
from robocal.server.recorder import RecordedFrame, Recorder, tag_prepare
from robocal.server.settings import Settings
from robocal.server.worker import Inference, InferenceWorker, Job, Submit, WorkerStopped

import robocal
from robocal.geometry.transforms import T_to_list
from robocal.wire.codecs import CODECS, decode_array, encode_array
from robocal.wire.protocol import (
    PROTOCOL_VERSION,
    Calibration,
    Detection,
    ErrorCode,
    FrameCalibration,
    Fused,
    Limits,
    ModelInfo,
    ProtocolError,
    Result,
    Timing,
)

if TYPE_CHECKING:
    from robocal.server.stream import StreamSession

log = logging.getLogger("robocal.server")

SERVER_NAME = f"robocal/{robocal.__version__}"


@dataclass(frozen=True)
class Ticket:
    """What a queued frame's answer needs before decoding: its seq and its clock."""

    seq: int
    t_received: float  # perf_counter when its message arrived: the start of total_ms


def model_config(det: Any) -> Any:
    """The detector's VoteNetConfig (``det.cfg``; ``det.config`` in the detector's first
    announced interface)."""
    return getattr(det, "cfg", None) or det.config


def warmup_cloud(n: int, seed: int = 0) -> np.ndarray:
    """An upright scene (floor, a wall, a robot-sized box) to run the model on before ready."""
    rng = np.random.default_rng(seed)
    k = n // 3
    floor = np.column_stack([rng.uniform(-2, 2, k), rng.uniform(0.5, 4, k),
                             np.full(k, -1.6)])
    wall = np.column_stack([rng.uniform(-2, 2, k), np.full(k, 4.0), rng.uniform(-1.6, 1, k)])
    box = np.column_stack([rng.uniform(-0.5, 0.8, n - 2 * k), rng.uniform(1.8, 2.5, n - 2 * k),
                           rng.uniform(-1.6, -0.4, n - 2 * k)])
    return np.concatenate([floor, wall, box]).astype(np.float32)


class Service:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.metrics = Metrics()
        # The largest array a frame or hello may decode to: a float32 cloud of max_points
        # (a LUT is 8 bytes a pixel, depth 2); compressed data never decodes past it.
        self.limits = PrepLimits(max_points=settings.max_points,
                                 max_array_bytes=settings.max_points * 12)
        # None: a session still in its handshake (it holds a max_sessions slot already).
        self.sessions: dict[str, StreamSession | None] = {}
        self.ready = False
        self.draining = False
        self.failure: str | None = None
        self.detector: Any = None
        self.model_info: ModelInfo | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self._ready_event: asyncio.Event | None = None
        self.pool: ThreadPoolExecutor | None = None
        self.worker: InferenceWorker | None = None
        self._predicts = 0  # /v1/predict requests in flight
        # --record: every validated frame and its answer into a dataset (server/recorder.py).
        self.recorder = Recorder(settings.record_dir, self.limits, settings.record_queue) \
            if settings.record_dir is not None else None

    # -- life cycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        """Start loading the model in the worker thread; returns at once (not ready yet)."""
        self.loop = asyncio.get_running_loop()
        self._ready_event = asyncio.Event()
        self.pool = ThreadPoolExecutor(self.settings.decode_workers,
                                       thread_name_prefix="robocal-decode")
        s = self.settings
        self.worker = InferenceWorker(
            load=self._load_model, warmup=self._warmup if s.warmup else None, pool=self.pool,
            metrics=self.metrics, queue_size=s.queue_size, max_batch=s.max_batch,
            max_wait_s=s.max_wait_ms / 1000.0,
            on_ready=lambda det: self.loop.call_soon_threadsafe(self._set_ready, det),
            on_failed=lambda e: self.loop.call_soon_threadsafe(self._set_failed, e))
        self.worker.start()
        if self.recorder is not None:
            self.recorder.start()

    def _load_model(self) -> Any:
        # Imported here: torch and the model stay out of processes that only parse settings.
        import torch
        from robocal.model.detector import Detector

        threads = self.settings.torch_threads or os.cpu_count() or 1
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        det = Detector.load(self.settings.checkpoint, device=self.settings.device)
        log.info("model loaded in %.1f s: %s on %s, %d torch threads", time.perf_counter() - t0,
                 self.settings.checkpoint or "shipped weights", det.device, threads)
        return det

    def _warmup(self, det: Any) -> None:
        """JIT-compiled point ops and torch's first calls cost seconds: pay before ready."""
        t0 = time.perf_counter()
        n = model_config(det).infer_points or 20000
        clouds = [warmup_cloud(n, seed) for seed in range(max(1, self.worker.max_batch or 1))]
        det.detect(clouds[0])
        if len(clouds) > 1:
            det.detect(clouds)
        det.detect(clouds[0])
        # Codecs with JIT-compiled kernels (rvl) load or compile them on first use: a second
        # or so that would otherwise land on a client's first frame.
        depth = np.full((8, 8), 1000, np.uint16)
        for codec in CODECS:
            enc = encode_array(depth, codec)
            decode_array("uint16", [8, 8], codec, enc["data"], 1 << 20)
        log.info("model warm in %.1f s", time.perf_counter() - t0)

    def _set_ready(self, det: Any) -> None:
        self.detector = det
        ckpt = self.settings.checkpoint
        self.model_info = ModelInfo(name=model_config(det).name, robot=det.profile.name,
                                    checkpoint=Path(ckpt).name if ckpt else "husky_iiwa.pt")
        if self.recorder is not None:
            self.recorder.set_model(det.profile, {"server": SERVER_NAME,
                                                  "model": self.model_info.model_dump()})
        self.ready = not self.draining
        self.metrics.ready.set(1 if self.ready else 0)
        self._ready_event.set()
        log.info("ready: max_batch %s, max_wait %.1f ms", self.worker.max_batch,
                 self.settings.max_wait_ms)

    def _set_failed(self, e: BaseException) -> None:
        self.failure = f"{type(e).__name__}: {e}"
        self._ready_event.set()

    async def wait_ready(self, timeout: float | None = None) -> bool:
        await asyncio.wait_for(self._ready_event.wait(), timeout)
        return self.ready

    async def drain(self) -> None:
        """SIGTERM: refuse new work, answer the frames in hand, close sessions with 1001."""
        if self.draining:
            return
        self.draining = True
        self.ready = False
        self.metrics.ready.set(0)
        log.info("draining: %d sessions, %d frames queued", len(self.sessions),
                 self.worker.depth if self.worker else 0)
        timeout = self.settings.drain_timeout_s
        await asyncio.gather(*(s.drain(timeout) for s in list(self.sessions.values()) if s),
                             return_exceptions=True)
        deadline = time.monotonic() + timeout
        while self._predicts and time.monotonic() < deadline:
            await asyncio.sleep(0.02)

    async def stop(self) -> None:
        if self.worker is not None:
            await asyncio.to_thread(self.worker.stop, self.settings.drain_timeout_s)
        if self.recorder is not None:  # after the worker: its last answers are queued
            await asyncio.to_thread(self.recorder.close, self.settings.drain_timeout_s)
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)

    # -- the frame path ------------------------------------------------------------------------

    def check_accepting(self, seq: int | None = None) -> None:
        if self.draining:
            raise ProtocolError(ErrorCode.not_ready, "the server is shutting down", seq)
        if not self.ready:
            msg = "the model is still loading" if self.failure is None else \
                f"the model failed to load: {self.failure}"
            raise ProtocolError(ErrorCode.not_ready, msg, seq)

    async def run_in_pool(self, fn: Any, *args: Any) -> Any:
        return await self.loop.run_in_executor(self.pool, fn, *args)

    def submit(self, key: str, checked: CheckedFrame, t_received: float
               ) -> tuple[Job, Submit, Job | None]:
        """Queue a checked frame for the model (decoded later); see InferenceWorker.submit.

        ``t_received``: perf_counter when its message arrived, the start of total_ms.
        """
        seq = checked.msg.seq
        prepare = partial(decode_frame, checked, self.limits)
        tag = self.recorder.new_tag(key, seq) if self.recorder is not None else None
        if tag is not None:  # the prepared frame carries its tag to make_result
            prepare = tag_prepare(prepare, tag)
        job = Job(key=key, prepare=prepare, future=self.loop.create_future(), loop=self.loop,
                  context=Ticket(seq, t_received))
        try:
            outcome, old = self.worker.submit(job)
        except WorkerStopped as e:
            raise ProtocolError(ErrorCode.not_ready, str(e), seq) from e
        if outcome is Submit.FULL:
            raise ProtocolError(ErrorCode.overloaded, "the model's queue is full; retry", seq)
        if tag is not None:  # queued: recorded, even if a newer frame replaces it
            self.recorder.frame(tag, checked)
        return job, outcome, old

    async def predict(self, checked: CheckedFrame, t_received: float) -> Result:
        """One frame through the shared queue, without a session (POST /v1/predict)."""
        self._predicts += 1
        try:
            job, _, _ = self.submit(f"predict-{uuid.uuid4().hex}", checked, t_received)
            try:
                inference = await job.future
            except asyncio.CancelledError:
                self.worker.cancel(job.key)
                raise
            except WorkerStopped as e:
                raise ProtocolError(ErrorCode.not_ready, str(e), checked.msg.seq) from e
            cal = self.new_calibration(checked.world_up)
            return self.make_result(inference, t_received, cal, dropped=0)
        finally:
            self._predicts -= 1

    def new_calibration(self, world_up: np.ndarray) -> SessionCalibration:
        s = self.settings
        return SessionCalibration(world_up, window=s.calibration_window,
                                  yaw_tol_deg=s.inlier_yaw_deg, pos_tol_m=s.inlier_pos_m)

    def make_result(self, inference: Inference, t_received: float, cal: SessionCalibration,
                    dropped: int) -> Result:
        """The model's detections (upright frame) -> a Result in the world frame.

        Detection: T_world_base = T_world_upright @ T_upright_base; centre = the box centre
        carried to the world. With T_map_base, the best detection (if it scores at least
        calibration_min_score) gives this frame's T_map_world and joins the session's fusion.
        """
        f = inference.prepared
        T_wu = f.T_world_upright
        dets = []
        for d in inference.detections:
            T_world_base = T_wu @ d.T_upright_base
            center = T_wu[:3, :3] @ d.box[:3] + T_wu[:3, 3]
            dets.append(Detection(score=float(d.score), center=center.tolist(),
                                     size=[float(x) for x in d.box[3:6]],
                                     T_world_base=T_to_list(T_world_base)))
        if isinstance(f, RecordedFrame) and f.record is not None:
            self.recorder.propose(f.record, dets)
        calibration = None
        if f.T_map_base is not None:
            frame_cal = None
            best = inference.detections[0] if inference.detections else None
            if best is not None and best.score >= self.settings.calibration_min_score:
                T_map_world = cal.add(f.T_map_base, T_wu @ best.T_upright_base)
                frame_cal = FrameCalibration(T_map_world=T_to_list(T_map_world))
            est = cal.fused
            fused = None if est is None else Fused(
                T_map_world=T_to_list(est.T_map_world), frames=est.frames,
                inliers=est.inliers, sigma_t_m=est.sigma_t_m, sigma_yaw_deg=est.sigma_yaw_deg)
            if frame_cal is not None or fused is not None:
                calibration = Calibration(frame=frame_cal, fused=fused)
        total_s = time.perf_counter() - t_received
        m = self.metrics
        m.decode_seconds.observe(inference.decode_s)
        m.queue_seconds.observe(inference.queue_s)
        m.detect_seconds.observe(inference.detect_s)
        m.total_seconds.observe(total_s)
        timing = Timing(queue_ms=inference.queue_s * 1e3, decode_ms=inference.decode_s * 1e3,
                        detect_ms=inference.detect_s * 1e3, total_ms=total_s * 1e3)
        return Result(seq=f.seq, t=f.t, detections=dets, calibration=calibration,
                      timing=timing, dropped=dropped)

    # -- descriptions -------------------------------------------------------------------------

    def wire_limits(self) -> Limits:
        return Limits(max_message_bytes=self.settings.max_message_bytes,
                      max_points=self.settings.max_points)

    def info(self) -> dict[str, Any]:
        from robocal.geometry.sensors import PRESETS
        from robocal.wire.codecs import CODECS

        return {
            "server": SERVER_NAME, "version": robocal.__version__, "protocol": PROTOCOL_VERSION,
            "model": self.model_info.model_dump() if self.model_info else None,
            "robot": self.detector.profile.to_dict() if self.detector is not None else None,
            "limits": self.wire_limits().model_dump(), "codecs": sorted(CODECS),
            "sensor_presets": sorted(PRESETS), "ready": self.ready,
        }
