"""The frame path that /v1/predict and every stream session share.

A checked frame (server/prep.py) is queued for the model (``Service``) with a ``Ticket``;
the model's answer becomes the protocol's Result (server/results.py). Along the way: the
readiness check that refuses work while loading or draining, the latency metrics, and the
recorder (``--record``), which gets each queued frame and, once answered, its detections.
"""

from __future__ import annotations

import asyncio
import uuid
from dataclasses import dataclass
from functools import partial

import numpy as np

from robocal.server.calibration import SessionCalibration
from robocal.server.metrics import Metrics
from robocal.server.prep import CheckedInput, PrepLimits, decode_frame
from robocal.server.recorder import Recorder, RecordTag
from robocal.server.results import make_result
from robocal.server.service import Service
from robocal.server.sessions import SessionRegistry
from robocal.server.settings import Settings
from robocal.server.worker import Inference, Job, Submit, WorkerStopped
from robocal.wire.protocol import ErrorCode, ProtocolError, Result


@dataclass(frozen=True)
class Ticket:
    """What a queued frame's answer needs besides the model's output (a Job's context)."""

    seq: int
    t_received: float  # perf_counter when its message arrived: the start of total_ms
    record: RecordTag | None = None  # where --record wrote it, for its proposed label


class FramePath:
    def __init__(self, settings: Settings, metrics: Metrics, limits: PrepLimits,
                 service: Service, sessions: SessionRegistry, recorder: Recorder | None
                 ) -> None:
        self.settings, self.metrics, self.limits = settings, metrics, limits
        self.service, self.sessions, self.recorder = service, sessions, recorder

    def check_accepting(self, seq: int | None = None) -> None:
        """ProtocolError(not_ready) while the model loads (or failed) and while draining."""
        if self.sessions.draining:
            raise ProtocolError(ErrorCode.not_ready, "the server is shutting down", seq)
        if not self.service.loaded:
            failure = self.service.failure
            msg = "the model is still loading" if failure is None else \
                f"the model failed to load: {failure}"
            raise ProtocolError(ErrorCode.not_ready, msg, seq)

    def submit(self, key: str, checked: CheckedInput, t_received: float
               ) -> tuple[Job, Submit, Job | None]:
        """Queue a checked frame for the model (decoded later); see InferenceWorker.submit.

        ``t_received``: perf_counter when its message arrived, the start of total_ms.
        Raises ProtocolError: not_ready once stopping, overloaded when the queue is full.
        """
        seq = checked.msg.seq
        tag = self.recorder.new_tag(key, seq) if self.recorder is not None else None
        try:
            job, outcome, old = self.service.submit(
                key, partial(decode_frame, checked, self.limits), Ticket(seq, t_received, tag))
        except WorkerStopped as e:
            raise ProtocolError(ErrorCode.not_ready, str(e), seq) from e
        if outcome is Submit.FULL:
            raise ProtocolError(ErrorCode.overloaded, "the model's queue is full; retry", seq)
        if tag is not None:  # queued: recorded, even if a newer frame replaces it
            self.recorder.frame(tag, checked)
        return job, outcome, old

    def new_calibration(self, world_up: np.ndarray) -> SessionCalibration:
        s = self.settings
        return SessionCalibration(world_up, window=s.calibration_window,
                                  yaw_tol_deg=s.inlier_yaw_deg, pos_tol_m=s.inlier_pos_m,
                                  search_min=s.search_min_frames, lock_min=s.lock_min_frames,
                                  lock_sigma_t_m=s.lock_sigma_t_m,
                                  lock_sigma_yaw_deg=s.lock_sigma_yaw_deg,
                                  loc_sigma_m=s.loc_sigma_m,
                                  loc_sigma_yaw_deg=s.loc_sigma_yaw_deg)

    def answer(self, ticket: Ticket, inference: Inference, cal: SessionCalibration,
               dropped: int) -> Result:
        """The Result of an answered frame; its latencies observed, its detections recorded."""
        result = make_result(inference, ticket.t_received, cal,
                             self.settings.calibration_min_score, dropped)
        if ticket.record is not None:
            self.recorder.propose(ticket.record, result.detections)
        m = self.metrics
        m.decode_seconds.observe(inference.decode_s)
        m.queue_seconds.observe(inference.queue_s)
        m.detect_seconds.observe(inference.detect_s)
        m.total_seconds.observe(result.timing.total_ms / 1e3)
        return result

    async def predict(self, checked: CheckedInput, t_received: float) -> Result:
        """One frame through the shared queue, without a session (POST /v1/predict)."""
        with self.sessions.predict():
            job, _, _ = self.submit(f"predict-{uuid.uuid4().hex}", checked, t_received)
            try:
                inference = await job.future
            except asyncio.CancelledError:
                self.service.cancel(job.key)
                raise
            except WorkerStopped as e:
                raise ProtocolError(ErrorCode.not_ready, str(e), checked.msg.seq) from e
            return self.answer(job.context, inference,
                               self.new_calibration(checked.world_up), dropped=0)

