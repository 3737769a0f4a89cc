"""Prometheus metrics of one server instance, on its own registry.

Own registry rather than the process-global one: tests and benchmarks run several apps in
one process, and the global registry refuses a second metric of the same name.
"""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST as CONTENT_TYPE  # noqa: F401 - re-exported
from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)

from robocal.wire.protocol import ErrorCode

# Seconds: 1 ms to 10 s, dense where a CPU detection (100-500 ms) lands.
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4,
                   0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32)

# The *_created samples double the output and no dashboard of ours reads them.
disable_created_metrics()


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.frames_in = Counter("robocal_frames_received", "Frames received (stream and "
                                 "predict), before validation", ["source"], registry=r)
        self.frames_answered = Counter("robocal_frames_answered", "Frames answered with a "
                                       "result", ["source"], registry=r)
        self.frames_dropped = Counter("robocal_frames_dropped", "Stream frames replaced by a "
                                      "newer one of their session before detection", registry=r)
        self.errors = Counter("robocal_errors", "Errors sent, by protocol code", ["code"],
                              registry=r)
        for code in ErrorCode:  # every code shows from the start, at 0
            self.errors.labels(code.value)
        self.queue_depth = Gauge("robocal_queue_depth", "Frames waiting for the model",
                                 registry=r)
        self.batch_size = Histogram("robocal_batch_size", "Frames per model batch",
                                    buckets=BATCH_BUCKETS, registry=r)
        self.decode_seconds = Histogram("robocal_decode_seconds", "Decode and point-cloud "
                                        "preparation per frame", buckets=LATENCY_BUCKETS,
                                        registry=r)
        self.queue_seconds = Histogram("robocal_queue_seconds", "Wait for the model per frame",
                                       buckets=LATENCY_BUCKETS, registry=r)
        self.detect_seconds = Histogram("robocal_detect_seconds", "Model time of the batch a "
                                        "frame ran in", buckets=LATENCY_BUCKETS, registry=r)
        self.total_seconds = Histogram("robocal_total_seconds", "Message received to result "
                                       "ready, per frame", buckets=LATENCY_BUCKETS, registry=r)
        self.open_sessions = Gauge("robocal_open_sessions", "Open /v1/stream sessions",
                                   registry=r)
        self.ready = Gauge("robocal_ready", "1 once the model is loaded and warm, 0 while "
                           "loading or draining", registry=r)

    def error(self, code: ErrorCode | str) -> None:
        self.errors.labels(str(code)).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)
