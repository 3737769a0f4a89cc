"""``robocal sim``: one simulated headset session, shown live, then summarised."""

from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass, replace
from pathlib import Path

from rich.console import Console

from robocal.client_sim import wire
from robocal.client_sim.captures import CaptureSource
from robocal.client_sim.client import (
    DEFAULT_CODEC,
    ClientConfig,
    SessionError,
    SessionRun,
    run_session,
)
from robocal.client_sim.plot import plot_session
from robocal.client_sim.render import RenderAhead, RenderError, RenderSpec, live_config
from robocal.client_sim.replay import DatasetReplay
from robocal.client_sim.summary import SessionSummary, summarize
from robocal.client_sim.view import SessionView, summary_table, verdict_text

DEFAULT_LIVE_FRAMES = 60
# Frames rendered before the clock starts, so that the renderer's start-up (the room, the
# first frames) does not show as late frames.
LIVE_PREFILL = 10


@dataclass
class SimOptions:
    url: str
    token: str | None = None
    fps: float | None = None  # None: the sensor's rate
    frames: int | None = None  # None: the whole dataset, or DEFAULT_LIVE_FRAMES live
    codec: str = DEFAULT_CODEC
    dataset: Path | None = None
    sensor: str = "hl2_longthrow"
    seed: int = 0
    plot: Path | None = None
    json_out: Path | None = None
    prefill: int | None = None  # None: LIVE_PREFILL live, nothing to wait for in a replay
    arm_working: bool = True  # live: the arm moves (False: held in the transport pose)
    send_joints: bool = True  # live: frames carry the arm's joint positions


def make_source(opts: SimOptions) -> CaptureSource:
    if opts.dataset is not None:
        return DatasetReplay(opts.dataset, limit=opts.frames)
    cfg = live_config() if opts.arm_working else replace(live_config(), arm="transport")
    return RenderAhead(RenderSpec(seed=opts.seed, n_frames=opts.frames or DEFAULT_LIVE_FRAMES,
                                  sensor=opts.sensor, rate_hz=opts.fps, cfg=cfg,
                                  send_joints=opts.send_joints))


def play(opts: SimOptions, source: CaptureSource, console: Console, title: str
         ) -> tuple[SessionRun, SessionSummary]:
    """Run one session with the live view; print and return its summary."""
    prefill = opts.prefill if opts.prefill is not None else (
        0 if opts.dataset is not None else min(source.n_frames, LIVE_PREFILL))
    cfg = ClientConfig(url=opts.url, token=opts.token, fps=opts.fps, codec=opts.codec,
                       prefill=prefill)
    rate = opts.fps or source.rate_hz
    view = SessionView(console, title=title, target_rate_hz=rate, n_frames=source.n_frames,
                       codec=opts.codec)
    with view:
        run = asyncio.run(run_session(cfg, source, view))
    summary = summarize(run.records, source=source.description, codec=opts.codec,
                        target_rate_hz=rate, session_errors=len(run.session_errors))
    console.print(summary_table(summary))
    for text in run.session_errors:
        console.print(f"[red]session error:[/red] {text}")
    if opts.plot is not None:
        path = plot_session(run.records, opts.plot, title=title)
        console.print(f"plot: {path}")
    if opts.json_out is not None:
        opts.json_out.write_text(json.dumps(summary.model_dump(mode="json"), indent=2))
    return run, summary


def exit_code(summary: SessionSummary, require_verdict: bool = False) -> int:
    """0 if the session ran without errors and its fused calibration passed; 1 on errors or
    a FAIL. A session with nothing to judge (no truth, nothing calibrated) is 0 for sim and,
    with ``require_verdict`` (the demo, which exists to show a calibration), 1."""
    if summary.errors:
        return 1
    if summary.fused is None:
        return 1 if require_verdict else 0
    return 0 if summary.fused.passed else 1


def run_sim(opts: SimOptions, console: Console | None = None) -> int:
    """The exit code (``exit_code``): 1 on errors or a FAIL, else 0."""
    console = console or Console()
    wire.check_codec(opts.codec)
    source = make_source(opts)
    title = (f"robocal sim: {source.description} -> {opts.url}, {opts.codec}, "
             f"{opts.fps or source.rate_hz:g} Hz")
    try:
        source.start()
        if isinstance(source, RenderAhead):
            console.print(f"rendering {source.n_frames} frames ({opts.sensor}) in a "
                          f"background process, {LIVE_PREFILL} ahead before sending ...")
        _, summary = play(opts, source, console, title)
    except (SessionError, RenderError) as e:
        console.print(f"[red]robocal sim: {e}[/red]")
        return 1
    finally:
        source.close()
    console.print(verdict_text(summary))
    return exit_code(summary)
