"""Server settings: every field is also a ``ROBOCAL_<FIELD>`` environment variable.

Precedence (pydantic-settings): explicit keyword arguments (what ``robocal serve`` passes for
the options given on its command line) > environment > defaults.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# A raw HoloLens 2 AHAT depth frame is 512 x 512 x 2 B = 512 KiB, its float32 LUT (sent once,
# in hello) 2 MiB; 4 MiB leaves room for both with msgpack framing, and for a raw float32
# cloud of a full long-throw frame (320 x 288 x 12 B = 1.1 MiB).
DEFAULT_MAX_MESSAGE_BYTES = 4 * 1024 * 1024
# Every pixel of the largest preset (AHAT, 512 x 512) as a point.
DEFAULT_MAX_POINTS = 512 * 512


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="ROBOCAL_", extra="ignore")

    # Network. Loopback by default; the container images set ROBOCAL_HOST=0.0.0.0.
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    token: SecretStr | None = Field(
        None, description="Bearer token clients must present; none: no authentication.")

    # Model.
    checkpoint: Path | None = Field(
        None, description="Detector checkpoint; none: the shipped model/weights/husky_iiwa.pt.")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    torch_threads: int | None = Field(
        None, ge=1, description="torch intra-op threads; none: all cores.")
    warmup: bool = True

    # Limits.
    max_message_bytes: int = Field(DEFAULT_MAX_MESSAGE_BYTES, ge=1024)
    max_points: int = Field(DEFAULT_MAX_POINTS, ge=1)
    max_sessions: int = Field(32, ge=1)
    # Frames waiting for the model, all sessions and /v1/predict together. A stream session
    # holds at most one waiting frame (latest wins), so with max_sessions <= queue_size only
    # /v1/predict bursts can fill it.
    queue_size: int = Field(64, ge=1)

    # Batching across sessions. None: 8 on CUDA, 1 on CPU, where a batch of B costs B single
    # frames (benchmarks/bench_server.py, docs/benchmarks.md) and only adds latency.
    max_batch: int | None = Field(None, ge=1)
    # How long the worker waits for a batch to fill once it holds one frame. Frames that
    # arrive while a batch runs are batched anyway; waiting only pays on a GPU.
    max_wait_ms: float = Field(2.0, ge=0.0)
    decode_workers: int = Field(2, ge=1, description="Threads that decode and prepare frames.")
    keep_freed_memory: bool = Field(
        True, description="Ask glibc to keep freed memory for reuse (robocal/allocator.py): "
                          "8 to 13 % faster per frame where measured, RSS at its "
                          "high-water mark.")

    # Calibration fusion (server/calibration.py).
    calibration_window: int = Field(300, ge=1, description="Frames a session's fusion keeps.")
    calibration_min_score: float = Field(
        0.3, ge=0.0, le=1.0, description="Best detections below this give no calibration.")
    inlier_yaw_deg: float = Field(10.0, gt=0.0)
    inlier_pos_m: float = Field(0.3, gt=0.0)
    # Only verified detections calibrate (model/refine.py): refined to the robot's surface,
    # checked against its geometric model along the camera's rays.
    verify: bool = Field(True, description="Refine and verify detections against the robot's "
                                           "geometric model (false: none is verified).")
    verify_top_k: int = Field(2, ge=1, description="Detections per frame refined and verified.")
    verify_min_score: float = Field(0.1, ge=0.0, le=1.0,
                                    description="Detections below this score are not fitted.")
    verify_occluders_hide: bool = Field(
        True, description="Something nearer than the robot, outside its box, hides the rays "
                          "behind it (false: they count against coverage, the rule before "
                          "2026-12-18; model/refine.py FitConfig.occluders_hide).")
    # The robot's own localisation noise per frame (AMCL-like), added to each frame's
    # measured detection uncertainty in the fusion.
    loc_sigma_m: float = Field(0.02, gt=0.0)
    loc_sigma_yaw_deg: float = Field(0.5, gt=0.0)
    # status: converging once lock_min_frames verified frames agree, locked when the fused
    # one-sigma uncertainty at the robot is within these.
    lock_min_frames: int = Field(10, ge=1)
    lock_sigma_t_m: float = Field(0.01, gt=0.0)
    lock_sigma_yaw_deg: float = Field(0.3, gt=0.0)
    search_min_frames: int = Field(3, ge=1, description="Consistent verified frames before "
                                                        "a fused T_map_world is given.")

    # Recording (server/recorder.py): every validated frame and its detection, as a dataset.
    record_dir: Path | None = Field(
        None, description="Record frames into this dataset directory (docs/dataset.md); "
                          "none: no recording.")
    record_queue: int = Field(256, ge=1, description="Frames waiting to be written; beyond "
                                                      "it frames go unrecorded (logged).")

    # Life cycle.
    drain_timeout_s: float = Field(10.0, ge=0.0, description="SIGTERM: time to answer frames.")
    retry_after_s: int = Field(1, ge=0)
    log_level: Literal["debug", "info", "warning", "error"] = "info"

    @field_validator("token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, v: object) -> object:
        # compose passes ROBOCAL_TOKEN="" when the variable is unset: that means no token,
        # not "the empty string is the token".
        return None if v == "" else v

    def token_value(self) -> str | None:
        return self.token.get_secret_value() if self.token is not None else None
