"""Live frames: the synthetic renderer (model/synth.py) along a scenario's trajectories.

``LiveRenderer`` renders frame k of a ``Scenario`` (client_sim/trajectory.py) in one room,
as ``robocal synth`` renders its sets (synth-3): the full time-of-flight model (the room's
albedos, returned power, multipath, the range cut) and, by default, the arm at work
(``ArmMotion``), its joint positions sent with each frame as the robot's ``joint_states``
would be (PROTOCOL.md ``joints``). What it leaves out: people (a session's minutes of walking
would take them out of any room ``build_room`` makes) and decoys.
``RenderAhead`` runs it in a separate process and buffers what it renders, so the session's
event loop keeps the sensor's clock: pybullet holds the GIL for the ~0.1 to 1 s a frame
takes, which in-process would stall sending and receiving (and inflate measured latency).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import queue
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from robocal.client_sim.captures import Capture, Truth
from robocal.client_sim.trajectory import ArmMotion, Scenario, make_scenario
from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import make_T
from robocal.model.profiles import RobotProfile, load_profile
from robocal.model.synth import (
    Scene,
    SequencePlan,
    SynthConfig,
    ToFState,
    build_room,
    tof_artefacts,
)

# The robot's footprint (base frame, x and y) as a few points that, each with model.synth's
# 0.45 m camera keep-out radius, cover the whole Husky + iiwa box with a margin.
_FOOTPRINT_XY = ((-0.35, 0.0), (0.15, 0.0), (0.65, 0.0))
_KEEP_OUT_GRID_M = 0.4  # keep-out points closer than this are merged (room building is O(n))


def live_config() -> SynthConfig:
    """What a live session renders by default: synth-3's rooms and sensor, the arm at work."""
    return SynthConfig(arm="random")


def scene_config(cfg: SynthConfig | None = None) -> SynthConfig:
    """model.synth's randomisation (default: ``live_config``), with rooms big enough for a
    whole session's walk (the head circles up to ~5 m from the room's centre)."""
    cfg = cfg or live_config()
    return replace(cfg, room_size_m=(max(cfg.room_size_m[0], 11.0), max(cfg.room_size_m[1], 16.0)))


def _keep_out_poses(scenario: Scenario, step_s: float = 0.1) -> list[np.ndarray]:
    """Poses whose positions no furniture may cover: the head's whole walk and the ground
    the robot drives over, thinned to one per grid cell."""
    duration = scenario.n_frames / scenario.rate_hz
    seen: set[tuple[int, int]] = set()
    out: list[np.ndarray] = []

    def add(xy: np.ndarray) -> None:
        cell = (math.floor(xy[0] / _KEEP_OUT_GRID_M), math.floor(xy[1] / _KEEP_OUT_GRID_M))
        if cell not in seen:
            seen.add(cell)
            out.append(make_T(np.eye(3), [xy[0], xy[1], 0.0]))

    for k in range(int(duration / step_s) + 2):
        t = scenario.t0 + k * step_s
        add(scenario.head.pose(t)[:2, 3])
        T_mb = scenario.robot.pose(t)
        for x, y in _FOOTPRINT_XY:
            add(T_mb[:2, :2] @ np.array([x, y]) + T_mb[:2, 3])
    return out


def build_scenario_room(scene: Scene, scenario: Scenario, rng: np.random.Generator) -> dict:
    """model.synth.build_room for a whole session: it keeps furniture off the poses of a
    plan, so the plan handed to it carries the robot's and the head's whole paths."""
    times = scenario.times()
    robot_poses = [scenario.robot.pose(t) for t in times[:: max(1, len(times) // 8)]]
    plan = SequencePlan(T_map_world=scenario.T_map_world, robot_present=True,
                        robot_poses=robot_poses, camera_poses=_keep_out_poses(scenario),
                        times=times)
    return build_room(scene, plan, rng, scene.cfg)


class LiveRenderer:
    """Renders a scenario's frames, in order or not, in one room.

    ``send_joints``: each capture carries the arm's joint positions (what a robot with an arm
    publishes); without them the server takes the arm as unknown."""

    def __init__(self, scenario: Scenario, sensor: Sensor, profile: RobotProfile,
                 cfg: SynthConfig | None = None, seed: int = 0, send_joints: bool = True,
                 ) -> None:
        self.scenario, self.sensor, self.send_joints = scenario, sensor, send_joints
        self.scene = Scene(profile, sensor, scene_config(cfg))
        cfg = self.scene.cfg
        self.rng = np.random.default_rng([seed, 11])
        self.room = build_scenario_room(self.scene, scenario, self.rng)
        # Their own streams, as in model.synth.render_sequence: the arm and the full ToF
        # model change nothing else a seed draws.
        duration = scenario.n_frames / scenario.rate_hz
        self.arm = ArmMotion.draw(self.scene.robot_joints, np.random.default_rng([seed, 12]),
                                  scenario.t0, duration) if cfg.arm == "random" else \
            ArmMotion.hold(self.scene.robot_joints, scenario.t0)
        self.tof = ToFState.draw(self.scene, sensor, cfg, np.random.default_rng([seed, 13])) \
            if cfg.artefacts and cfg.tof == "full" else None

    def frame(self, k: int) -> Capture:
        sc = self.scenario
        t = sc.t0 + k / sc.rate_hz
        T_map_base = sc.robot.pose(t)
        joints = self.arm.at(t)
        self.scene.set_robot_pose(T_map_base)
        self.scene.set_joints(joints)
        dist, ids = self.scene.render(sc.head.pose(t))
        depth = tof_artefacts(dist, self.sensor, self.scene.cfg, self.rng, ids=ids,
                              state=self.tof)
        return Capture(index=k, t=t, T_world_camera=sc.T_world_camera(t),
                       T_map_base=sc.localisation.pose_for_frame(t), depth=depth,
                       truth=Truth(sc.T_map_world, T_map_base), sequence="live",
                       joints=joints if self.send_joints else None)


@dataclass(frozen=True)
class RenderSpec:
    """Everything the render process needs to rebuild the scenario (it is deterministic)."""

    seed: int
    n_frames: int
    sensor: str = "hl2_longthrow"
    robot: str = "husky_iiwa"
    rate_hz: float | None = None  # None: the sensor's
    cfg: SynthConfig = field(default_factory=live_config)
    send_joints: bool = True

    def make(self) -> tuple[Scenario, Sensor, RobotProfile]:
        sensor = Sensor.from_preset(self.sensor)
        scenario = make_scenario(self.seed, self.rate_hz or sensor.rate_hz, self.n_frames,
                                 max_range_m=sensor.max_m)
        return scenario, sensor, load_profile(self.robot)


def _render_process(spec: RenderSpec, out: mp.Queue) -> None:
    try:
        scenario, sensor, profile = spec.make()
        renderer = LiveRenderer(scenario, sensor, profile, spec.cfg, spec.seed,
                                spec.send_joints)
        for k in range(spec.n_frames):
            out.put(("capture", renderer.frame(k)))
        out.put(("end", None))
    except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it
        out.put(("error", f"{type(e).__name__}: {e}"))


class RenderError(RuntimeError):
    pass


class RenderAhead:
    """A CaptureSource rendering in a child process, up to ``buffer`` frames ahead."""

    def __init__(self, spec: RenderSpec, buffer: int = 256) -> None:
        self.spec = spec
        scenario, self.sensor, _ = spec.make()
        self.scenario = scenario
        self.rate_hz = scenario.rate_hz
        self.n_frames = spec.n_frames
        self.world_up = (0.0, 1.0, 0.0)
        self.description = f"live render ({spec.sensor}, seed {spec.seed})"
        ctx = mp.get_context("spawn")  # pybullet state must not be forked
        self._q: mp.Queue = ctx.Queue(maxsize=max(1, buffer))
        self._proc = ctx.Process(target=_render_process, args=(spec, self._q), daemon=True,
                                 name="robocal-render")
        self._ready: deque[Capture] = deque()
        self._ended = False

    def start(self) -> None:
        self._proc.start()

    def _pull(self, timeout: float | None) -> bool:
        """Move one message from the process into the buffer; False on timeout or end."""
        if self._ended:
            return False
        try:
            kind, item = self._q.get(timeout=timeout)
        except queue.Empty:
            if not self._proc.is_alive() and self._q.empty():
                raise RenderError(
                    f"the render process died (exit {self._proc.exitcode})") from None
            return False
        if kind == "error":
            raise RenderError(f"rendering failed: {item}")
        if kind == "end":
            self._ended = True
            return False
        self._ready.append(item)
        return True

    def wait_buffered(self, n: int, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while len(self._ready) < n and not self._ended:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            self._pull(timeout=1.0 if left is None else min(left, 1.0))
        return len(self._ready)

    def next(self, timeout: float | None = None) -> Capture | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._ready and not self._ended:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise TimeoutError("no frame rendered in time")
            self._pull(timeout=1.0 if left is None else min(left, 1.0))
        return self._ready.popleft() if self._ready else None

    def close(self) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
        with contextlib.suppress(Exception):
            self._proc.join(5)
        self._q.close()
        self._q.cancel_join_thread()  # frames nobody will read must not block exit
