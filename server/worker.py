"""The inference worker: one thread that owns the model, fed by a bounded, fair queue.

- One thread loads the model, warms it up and runs every batch: torch releases the GIL while
  it computes, so the event loop and the decode threads keep running beside it.
- The queue holds at most one frame per key (a stream session, or one /v1/predict request).
  A newer frame for a key that is still waiting replaces it in place (latest frame wins) and
  keeps its place in line; keys are served oldest first. So a fast sender neither jumps the
  line nor pushes another session out: with S sessions a frame waits at most S-1 frames.
- The queue is bounded (``queue_size`` keys); a frame for a new key beyond it is refused
  (``overloaded``), so memory stays bounded whatever the clients send.
- Frames from different keys run as one batch (up to ``max_batch``), waiting at most
  ``max_wait_s`` for a batch to fill once the first frame is there.
- Frames are queued undecoded. Decoding (decompression, depth -> points) runs in the decode
  pool for the batch about to run and, while a batch runs, for the next one in line: so it
  overlaps the model, and a frame that a newer one replaces is (mostly) never decoded.
  Under overload most frames are replaced; decoding every one of them measured as the
  largest cost on 2 cores (8 sessions at 5 Hz: 40 decodes a second for 4 answers).

Results go back to the caller's event loop through its asyncio future.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import enum
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from robocal.errors import UsageError
from robocal.server.metrics import Metrics

log = logging.getLogger("robocal.worker")


@dataclass
class Inference:
    """What the model said about one frame, and what it cost."""

    prepared: Any  # what the job's prepare() returned (robocal.server.prep.UprightCloud)
    detections: list[Any]  # model.detector.Detection, best first
    decode_s: float  # prepare() itself (it may have run while the job waited)
    queue_s: float  # submitted -> its batch started
    detect_s: float  # the whole batch's model time
    batch_size: int
    fits: list[Any] = field(default_factory=list)  # model.refine.PoseFit per detection fitted
    verify_s: float = 0.0  # refinement and verification of this frame's detections


@dataclass(eq=False)
class Job:
    key: str
    # -> an object with .points_upright ((N,3) float32); runs in the decode pool. Raises
    # what the caller wants to see (a ProtocolError for a bad frame).
    prepare: Callable[[], Any]
    future: asyncio.Future[Inference | None]  # None: replaced by a newer frame (dropped)
    loop: asyncio.AbstractEventLoop
    context: Any = None  # the caller's own
    t_submitted: float = field(default=0.0)
    decoding: concurrent.futures.Future | None = None  # once decoding started


class Submit(enum.Enum):
    QUEUED = "queued"
    REPLACED = "replaced"  # an older frame of the same key was waiting: it is dropped
    FULL = "full"


class WorkerStopped(RuntimeError):
    """The worker stopped before it ran the job."""


def _resolve(fut: asyncio.Future, value: Any, exc: BaseException | None) -> None:
    if fut.done():  # the caller went away (cancelled)
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(value)


class InferenceWorker:
    def __init__(self, load: Callable[[], Any], warmup: Callable[[Any], None] | None,
                 pool: concurrent.futures.Executor, metrics: Metrics, queue_size: int,
                 max_batch: int | None, max_wait_s: float, on_ready: Callable[[Any], None],
                 on_failed: Callable[[BaseException], None],
                 verify: Callable[[Any, list[Any]], list[Any]] | None = None) -> None:
        self._load, self._warmup, self._pool = load, warmup, pool
        self._verify = verify  # (prepared, detections) -> fits, after each detection
        self._metrics = metrics
        self.queue_size = queue_size
        self.max_batch = max_batch  # None until the model's device is known
        self.max_wait_s = max_wait_s
        self._on_ready, self._on_failed = on_ready, on_failed
        self._pending: OrderedDict[str, Job] = OrderedDict()
        self._cond = threading.Condition()
        self._stopping = False
        self._busy = 0  # frames in the batch now running
        self._thread = threading.Thread(target=self._run, name="robocal-inference",
                                        daemon=True)

    # -- caller side (the event loop thread) ----------------------------------------------

    def start(self) -> None:
        self._thread.start()

    def submit(self, job: Job) -> tuple[Submit, Job | None]:
        """Queue a job; returns (outcome, the replaced job if any). Never blocks long."""
        with self._cond:
            if self._stopping:
                raise WorkerStopped("the server is shutting down")
            job.t_submitted = time.perf_counter()
            old = self._pending.get(job.key)
            if old is not None:
                self._pending[job.key] = job  # same place in line (OrderedDict keeps it)
                if old.decoding is not None:
                    old.decoding.cancel()  # a no-op if it already runs
                self._prefetch_locked()  # the replaced one may have been next in line
                return Submit.REPLACED, old
            if len(self._pending) >= self.queue_size:
                return Submit.FULL, None
            self._pending[job.key] = job
            if self._busy:  # a batch runs: decode this one now if it runs next
                self._prefetch_locked()
            self._metrics.queue_depth.set(len(self._pending))
            self._cond.notify()
            return Submit.QUEUED, None

    def cancel(self, key: str) -> Job | None:
        """Withdraw a key's waiting job (its session closed); returns it if it was waiting."""
        with self._cond:
            job = self._pending.pop(key, None)
            self._metrics.queue_depth.set(len(self._pending))
        if job is not None and job.decoding is not None:
            job.decoding.cancel()
        return job

    @property
    def depth(self) -> int:
        with self._cond:
            return len(self._pending)

    def stop(self, timeout: float = 10.0) -> None:
        """Finish the jobs already queued, then end the thread (joined up to ``timeout``)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)
        with self._cond:
            left = list(self._pending.values())
            self._pending.clear()
        for job in left:
            job.loop.call_soon_threadsafe(_resolve, job.future, None,
                                          WorkerStopped("the server is shutting down"))

    # -- the worker thread --------------------------------------------------------------------

    def _run(self) -> None:
        try:
            det = self._load()
            if self.max_batch is None:
                self.max_batch = 8 if str(getattr(det, "device", "cpu")).startswith("cuda") else 1
            if self._warmup is not None:
                self._warmup(det)
        except UsageError as e:  # a missing or corrupt checkpoint: its one line says it all
            log.error("model failed to load: %s", e)
            self._on_failed(e)
            return
        except BaseException as e:  # noqa: BLE001 - reported, the service stays up unready
            log.exception("model failed to load")
            self._on_failed(e)
            return
        self._on_ready(det)
        while True:
            batch = self._next_batch()
            if batch is None:
                return
            try:
                self._run_batch(det, batch)
            except Exception:  # a bug of ours: log it, keep the worker (and the server) alive
                log.exception("batch failed")
                self._busy = 0
                for j in batch:
                    with contextlib.suppress(RuntimeError):  # its loop may be closed
                        j.loop.call_soon_threadsafe(_resolve, j.future, None,
                                                    RuntimeError("internal error"))

    def _next_batch(self) -> list[Job] | None:
        with self._cond:
            while not self._pending and not self._stopping:
                self._cond.wait()
            if not self._pending:
                return None  # stopping, nothing left
            max_batch = self.max_batch or 1
            if len(self._pending) < max_batch and self.max_wait_s > 0 and not self._stopping:
                deadline = time.perf_counter() + self.max_wait_s
                while len(self._pending) < max_batch and not self._stopping:
                    left = deadline - time.perf_counter()
                    if left <= 0:
                        break
                    self._cond.wait(left)
            n = min(max_batch, len(self._pending))
            batch = [self._pending.popitem(last=False)[1] for _ in range(n)]
            for j in batch:
                self._start_decoding(j)
            self._prefetch_locked()
            self._busy = n
            self._metrics.queue_depth.set(len(self._pending))
        return batch

    def _start_decoding(self, job: Job) -> None:
        if job.decoding is None:
            job.decoding = self._pool.submit(_timed, job.prepare)

    def _prefetch_locked(self) -> None:
        """Decode the frames that run next (one batch's worth) while the current batch runs."""
        for i, job in enumerate(self._pending.values()):
            if i >= (self.max_batch or 1):
                break
            self._start_decoding(job)

    def _run_batch(self, det: Any, batch: list[Job]) -> None:
        ready: list[tuple[Job, Any, float]] = []
        for j in batch:
            try:
                prepared, decode_s = j.decoding.result()
            except BaseException as e:  # noqa: BLE001 - a bad frame: its own error, no batch's
                j.loop.call_soon_threadsafe(_resolve, j.future, None, e)
                continue
            ready.append((j, prepared, decode_s))
        if not ready:
            self._busy = 0
            return
        t0 = time.perf_counter()
        clouds = [p.points_upright for _, p, _ in ready]
        try:
            outs: list[Any] = det.detect(clouds)
            errs: list[BaseException | None] = [None] * len(ready)
        except Exception as e:  # noqa: BLE001 - one bad cloud must not fail its batch mates
            if len(ready) == 1:
                log.exception("detection failed (session %s)", ready[0][0].key)
                outs, errs = [None], [e]
            else:
                outs, errs = [], []
                for (j, _, _), cloud in zip(ready, clouds, strict=True):
                    try:
                        outs.append(det.detect([cloud])[0])
                        errs.append(None)
                    except Exception as e1:  # noqa: BLE001
                        log.exception("detection failed (session %s)", j.key)
                        outs.append(None)
                        errs.append(e1)
        dt = time.perf_counter() - t0
        self._metrics.batch_size.observe(len(ready))
        for (j, prepared, decode_s), out, err in zip(ready, outs, errs, strict=True):
            fits, verify_s = [], 0.0
            if err is None and out and self._verify is not None:
                t1 = time.perf_counter()
                try:
                    fits = self._verify(prepared, out)
                except Exception:  # noqa: BLE001 - unverified, not failed: the frame is answered
                    log.exception("verification failed (session %s)", j.key)
                verify_s = time.perf_counter() - t1
            prepared.points_upright = None  # the cloud is done with; keep the rest
            res = None if err is not None else Inference(prepared, out, decode_s,
                                                         t0 - j.t_submitted, dt, len(ready),
                                                         fits, verify_s)
            j.loop.call_soon_threadsafe(_resolve, j.future, res, err)
        self._busy = 0


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0
