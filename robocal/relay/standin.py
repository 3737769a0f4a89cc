"""A HoloLens 2 stand-in: an hl2ss server for long-throw depth, serving rendered frames.

It speaks ``robocal.relay.hl2ss``'s format byte for byte (the server side of the same
constants): the long-throw stream (mode 1: PNG depth + AB, sensor ticks, row-vector rig
pose), the calibration (mode 2: uv2xy, extrinsics, scale, maps, K) and the remote
configuration's UTC-offset query. The frames are ``robocal.model.synth`` renders along a
``client_sim`` scenario (``client_sim/render.py``), so the truth is known per frame: the
session's ``T_map_world``, the robot's ``T_map_base`` and the camera's ``T_world_camera``.

hl2ss's conventions are applied on the way out: the pose is of the rig node, not of the
camera (``T_world_rig = T_world_camera @ T_camera_rig`` with a fixed, known rig-to-camera
extrinsics), row-vector and float32; the timestamps are QPC ticks of a headset clock that
may be off from the robot's (``clock_offset_s``: the headset's UTC is that much behind the
robot's clock); depth is in 1/scale m.

Clocks: scenario time ``t`` (client_sim's sensor clock) maps to the robot's clock as
``t_robot = t + robot_epoch_s``; the headset stamps the frame ``to_qpc(t_robot -
clock_offset_s)`` and reports ``utc_offset_ticks``. A relay with ``HeadsetClock(utc_offset,
extra_offset_s=clock_offset_s)`` recovers ``t_robot``.

For tests: ``drop()`` cuts the open stream (the headset's app going away mid-stream),
``pause()`` / ``resume()`` stop and restart listening on the same ports, and
``unlocated`` lists frames served with an all-zero pose.
"""
from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from robocal.geometry.transforms import inv_T, make_T, rot_x, rot_y, rot_z
from robocal.relay import hl2ss
from robocal.relay.robot import HeadsetClock, TrajectoryRobot

ROBOT_EPOCH_S = 1_750_000_000.0     # the robot's clock: Unix time, as ROS time is
# A plausible FILETIME-based offset (the headset booted in 2025): filetime = qpc + offset.
UTC_OFFSET_TICKS = 133_900_000_000_000_000


def calibration_error(T_map_world: np.ndarray | None, truth: np.ndarray
                      ) -> tuple[float, float]:
    """(translation m, rotation deg) of a T_map_world against the truth; inf for None."""
    if T_map_world is None:
        return float("inf"), float("inf")
    from robocal.geometry.transforms import rotation_angle_deg

    D = inv_T(truth) @ np.asarray(T_map_world, dtype=np.float64)
    return float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D[:3, :3])


def default_T_camera_rig() -> np.ndarray:
    """The long-throw camera relative to the rig node: tilted down, a few cm off (known)."""
    T_rig_camera = make_T(rot_x(math.radians(-18.0)) @ rot_y(math.radians(2.0))
                          @ rot_z(math.radians(-1.5)), [0.004, 0.035, -0.012])
    return inv_T(T_rig_camera)


@dataclass(frozen=True)
class StandInFrame:
    t: float                    # scenario time
    depth: np.ndarray           # uint16 (288, 320), mm, radial
    T_world_camera: np.ndarray  # truth
    T_map_base: np.ndarray      # truth


@dataclass
class StandInScene:
    """Rendered frames of one scenario, with its truth and the robot's localisation."""

    frames: list[StandInFrame]
    T_map_world: np.ndarray
    lut: np.ndarray
    scenario: object            # client_sim.trajectory.Scenario
    robot_epoch_s: float = ROBOT_EPOCH_S

    def t_robot(self, k: int) -> float:
        return self.frames[k].t + self.robot_epoch_s

    def feed(self, robot: TrajectoryRobot, reports: bool = True,
             gaps: tuple[tuple[float, float], ...] = (), margin_s: float = 0.0,
             rate_hz: float = 15.0) -> int:
        """Give ``robot`` the robot's poses on the robot clock: the scenario's localisation
        reports (noisy, 15 Hz) or, ``reports=False``, the truth at ``rate_hz`` from
        ``margin_s`` before the first frame to as long after the last. Samples whose
        scenario time falls in one of ``gaps`` are left out (localisation lost)."""
        sc = self.scenario
        loc = sc.localisation
        if reports:
            samples = [(r.stamp, r.T_map_base) for r in loc.reports]
        else:
            start, end = loc.start - margin_s, loc.end + margin_s
            times = start + np.arange(int((end - start) * rate_hz) + 1) / rate_hz
            samples = [(float(t), sc.robot.pose(float(t))) for t in times]
        n_added = 0
        for stamp, T in samples:
            if any(a <= stamp <= b for a, b in gaps):
                continue
            robot.add(stamp + self.robot_epoch_s, T)
            n_added += 1
        return n_added


def render_scene(seed: int = 3, n_frames: int = 30, speed_mps: float = 0.5,
                 rate_hz: float = 5.0) -> StandInScene:
    """``n_frames`` long-throw frames along a client_sim scenario whose robot drives at
    ``speed_mps``, rendered by model.synth (client_sim.render.LiveRenderer)."""
    from robocal.client_sim.render import LiveRenderer, live_config
    from robocal.client_sim.trajectory import Localisation, Scenario, make_scenario
    from robocal.geometry.sensors import Sensor
    from robocal.model.profiles import load_profile

    sensor = Sensor.from_preset("hl2_longthrow")
    base = make_scenario(seed, rate_hz, n_frames, max_range_m=sensor.max_m)
    robot = replace(base.robot, speed_mps=speed_mps)
    loc = base.localisation
    scenario = Scenario(base.T_map_world, robot, replace(base.head, robot=robot),
                        Localisation(robot, loc.cfg, loc.start, loc.end, loc.seed),
                        base.rate_hz, base.t0, base.n_frames)
    # The arm held and synth-2's sensor (the basic artefacts): the stand-in robot publishes
    # no joint_states, and the tests it serves check the relay's pairing and clocks against
    # errors measured on these frames; what synth-3's sensor and a working arm do to a
    # session is the session benchmarks' (docs/verification.md).
    renderer = LiveRenderer(scenario, sensor, load_profile("husky_iiwa"),
                            replace(live_config(), arm="transport", tof="basic"), seed=seed)
    frames = []
    for k in range(n_frames):
        cap = renderer.frame(k)
        frames.append(StandInFrame(cap.t, cap.depth.astype(np.uint16), cap.T_world_camera,
                                   cap.truth.T_map_base))
    return StandInScene(frames, scenario.T_map_world, sensor.lut, scenario)


@dataclass
class StandIn:
    """The hl2ss server of a stand-in headset (long-throw and remote-configuration ports)."""

    scene: StandInScene
    rate_hz: float = 5.0                    # how fast frames are served (wall clock)
    clock_offset_s: float = 0.0             # the headset's UTC behind the robot's clock
    utc_offset_ticks: int = UTC_OFFSET_TICKS
    scale: float = 1000.0                   # depth / scale = metres (a real HL2: 1000)
    T_camera_rig: np.ndarray = field(default_factory=default_T_camera_rig)
    unlocated: frozenset[int] = frozenset()  # frame indices served with an all-zero pose
    payload_kind: str = hl2ss.PAYLOAD_PNG
    loop: bool = False                      # after the last frame start over, time going on
    host: str = "127.0.0.1"
    port: int = 0                           # 0: any free port (then fixed across pause)
    rc_port: int = 0
    sent: int = 0                           # frames served so far (the next index)
    connections: int = 0                    # long-throw stream connections accepted
    _stop: threading.Event = field(default_factory=threading.Event, repr=False)
    _listeners: list[socket.socket] = field(default_factory=list, repr=False)
    _clients: list[socket.socket] = field(default_factory=list, repr=False)
    _threads: list[threading.Thread] = field(default_factory=list, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def clock(self) -> HeadsetClock:
        """The headset's clock as the robot sees it: what a relay must use to be right."""
        return HeadsetClock(self.utc_offset_ticks, extra_offset_s=self.clock_offset_s)

    # -- what goes on the wire --------------------------------------------------------------

    def calibration(self) -> hl2ss.LongThrowCalibration:
        k = np.array([208.0, 208.0, (hl2ss.WIDTH - 1) / 2, (hl2ss.HEIGHT - 1) / 2], np.float32)
        cols, rows = np.meshgrid(np.arange(hl2ss.WIDTH, dtype=np.float32),
                                 np.arange(hl2ss.HEIGHT, dtype=np.float32))
        return hl2ss.LongThrowCalibration(
            uv2xy=self.scene.lut.astype(np.float32),
            extrinsics=hl2ss.hl2ss_extrinsics(self.T_camera_rig), scale=float(self.scale),
            undistort_map=np.dstack([cols, rows]), intrinsics=k)

    def qpc(self, k: int) -> int:
        n = len(self.scene.frames)
        lap_s = (self.scene.frames[-1].t - self.scene.frames[0].t) * n / max(1, n - 1)
        return HeadsetClock(self.utc_offset_ticks).to_qpc(
            self.scene.t_robot(k % n) + (k // n) * lap_s - self.clock_offset_s)

    def packet(self, k: int) -> hl2ss.Packet:
        """Frame k as hl2ss sends it (k past the last: the frames again, ``loop``)."""
        ts = self.qpc(k)
        k %= len(self.scene.frames)
        f = self.scene.frames[k]
        depth = np.round(f.depth.astype(np.float64) * (self.scale / 1000.0))
        depth = np.clip(depth, 0, 65535).astype(np.uint16)
        ab = np.clip(depth // 4 + 100, 0, 65535).astype(np.uint16) * (depth > 0)
        payload = hl2ss.encode_longthrow(depth, ab, sensor_ticks=ts - 12345,
                                         kind=self.payload_kind)
        if k in self.unlocated:
            pose = np.zeros((4, 4), np.float32)
        else:
            pose = hl2ss.hl2ss_pose(f.T_world_camera @ self.T_camera_rig)
        return hl2ss.Packet(ts, payload, pose)

    # -- the server -------------------------------------------------------------------------

    def start(self) -> StandIn:
        self._stop.clear()
        lt = self._listen(self.port)
        rc = self._listen(self.rc_port)
        self.port, self.rc_port = lt.getsockname()[1], rc.getsockname()[1]
        self._spawn(self._accept_loop, lt, self._serve_longthrow)
        self._spawn(self._accept_loop, rc, self._serve_rc)
        return self

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, port))
        s.listen(4)
        s.settimeout(0.1)
        self._listeners.append(s)
        return s

    def _spawn(self, target, *args) -> None:  # noqa: ANN001
        t = threading.Thread(target=target, args=args, daemon=True)
        self._threads.append(t)
        t.start()

    def _accept_loop(self, listener: socket.socket, handler) -> None:  # noqa: ANN001
        while not self._stop.is_set():
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(None)
            with self._lock:
                self._clients.append(conn)
            self._spawn(self._handle, conn, handler)

    def _handle(self, conn: socket.socket, handler) -> None:  # noqa: ANN001
        try:
            handler(conn)
        except OSError:
            pass
        finally:
            with self._lock:
                if conn in self._clients:
                    self._clients.remove(conn)
            with contextlib.suppress(OSError):
                conn.close()

    def _serve_rc(self, conn: socket.socket) -> None:
        while not self._stop.is_set():
            cmd = conn.recv(1)
            if not cmd:
                return
            if cmd[0] == hl2ss.RC_GET_UTC_OFFSET_CMD:
                conn.sendall(hl2ss.RC_UTC_OFFSET.pack(self.utc_offset_ticks))
            else:
                return  # a command this stand-in does not implement

    def _serve_longthrow(self, conn: socket.socket) -> None:
        mode = hl2ss._recv_exact(conn, 1)[0]
        if mode == hl2ss.MODE_CALIBRATION:
            conn.sendall(hl2ss.pack_calibration(self.calibration()))
            return
        _, divisor, _png_filter = hl2ss.CONFIG_LONGTHROW.unpack(
            bytes([mode]) + hl2ss._recv_exact(conn, hl2ss.CONFIG_LONGTHROW.size - 1))
        self.connections += 1
        period = max(1, divisor) / self.rate_hz
        next_at = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                k = self.sent
                if k >= len(self.scene.frames) and not self.loop:
                    break
                self.sent += 1
            p = self.packet(k)
            if mode == hl2ss.MODE_DATA:
                p = hl2ss.Packet(p.timestamp, p.payload, None)
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            conn.sendall(hl2ss.pack_packet(p))
            next_at = max(next_at + period, time.monotonic() - period)
        # All served: keep the stream open (a real headset would go on), until stopped.
        while not self._stop.is_set() and conn in self._clients:
            time.sleep(0.05)

    def drop(self) -> None:
        """Cut every open connection (the stream breaks mid-way); keep listening."""
        with self._lock:
            clients, self._clients = self._clients, []
        for c in clients:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                c.close()

    def pause(self) -> None:
        """The headset goes away: stop listening and cut the connections."""
        self._stop.set()
        for s in self._listeners:
            with contextlib.suppress(OSError):
                s.close()
        self._listeners = []
        self.drop()
        for t in self._threads:
            t.join(2)
        self._threads = []

    def resume(self) -> StandIn:
        """The headset comes back, on the same ports."""
        return self.start()

    stop = pause

    def __enter__(self) -> StandIn:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
