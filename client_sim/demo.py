"""``robocal demo``: the whole product in one command, on one machine.

1. A background process starts rendering a simulated HoloLens 2 session (a person walking
   around the driving husky_iiwa robot), while
2. a ``robocal serve`` child process with the shipped model starts on a free loopback port
   and warms up.
3. Once both are ready, the headset streams the frames at the sensor's 5 Hz, showing each
   answer live: the detection, the frame's and the fused T_map_world against the truth.
4. The summary, the verdict (the fused calibration within 5 cm at the robot and 2 degrees
   of the truth) and the exit code: 0 on a pass.

Every frame is rendered before streaming starts: on a small machine the renderer would
otherwise take CPU from the model while it answers, and the demo would show the contention
rather than the server.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console

from robocal.client_sim.client import DEFAULT_CODEC, SessionError
from robocal.client_sim.render import RenderAhead, RenderSpec
from robocal.client_sim.server_process import ServerProcess
from robocal.client_sim.sim import SimOptions, exit_code, play
from robocal.client_sim.view import verdict_text

# A session whose room and walk were checked to show the robot throughout; any seed works,
# this one makes the README's output reproducible.
DEMO_SEED = 3
DEMO_FRAMES = 120  # 24 s at 5 Hz: with the trained model the fused error settles within ~15 s


@dataclass
class DemoOptions:
    checkpoint: Path | None = None  # None: the shipped model/weights/husky_iiwa.pt
    frames: int = DEMO_FRAMES
    seed: int = DEMO_SEED
    codec: str = DEFAULT_CODEC
    plot: Path | None = None
    ready_timeout_s: float = 90.0


def shipped_weights() -> Path:
    from robocal.model.detector import DEFAULT_WEIGHTS

    return DEFAULT_WEIGHTS


def run_demo(opts: DemoOptions, console: Console | None = None) -> int:
    """0 if the fused calibration passes, 1 if not (or on errors), 2 if it cannot run."""
    console = console or Console()
    t0 = time.perf_counter()
    weights = opts.checkpoint or shipped_weights()
    if not weights.exists():
        console.print(f"[red]no model at {weights}[/red]: the shipped weights are missing "
                      "(pass --checkpoint to use another)")
        return 2
    source = RenderAhead(RenderSpec(seed=opts.seed, n_frames=opts.frames),
                         buffer=opts.frames + 1)
    server = ServerProcess(checkpoint=opts.checkpoint)
    try:
        source.start()
        server.start()
        console.print(f"robocal demo: server on {server.http} with {weights.name}; rendering "
                      f"{opts.frames} HoloLens 2 long-throw frames of a person walking around "
                      "the driving husky_iiwa ...")
        ready_s = server.wait_ready(opts.ready_timeout_s)
        console.print(f"server ready after {ready_s:.1f} s")
        n = source.wait_buffered(opts.frames)
        console.print(f"{n} frames rendered after {time.perf_counter() - t0:.1f} s; streaming "
                      f"at {source.rate_hz:g} Hz")
        sim = SimOptions(url=server.ws, codec=opts.codec, plot=opts.plot, prefill=n)
        title = (f"robocal demo: simulated HoloLens 2 -> {server.ws} ({opts.codec}, "
                 f"{source.rate_hz:g} Hz)")
        _, summary = play(sim, source, console, title)
    except (RuntimeError, SessionError) as e:  # the server, the renderer or the session
        console.print(f"[red]demo failed:[/red] {e}")
        return 2
    finally:
        source.close()
        server.stop()
    console.print(verdict_text(summary))
    console.print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    return exit_code(summary, require_verdict=True)

