"""The relay: HoloLens 2 (hl2ss long throw) + the robot (a RobotLink) -> robocal's server.

Per headset frame: skip it if hl2ss could not locate it (all-zero pose, counted); convert its
time (QPC ticks -> robot clock, ``HeadsetClock``), its pose (row-vector rig pose +
extrinsics -> ``T_world_camera``); ask the robot for ``T_map_base`` at that time (a bounded
wait; none near enough: the frame goes without it, counted stale: never with a wrong one)
and the joints; re-encode the depth with robocal's codec (rvl by default) and send it. The
server's results come back on another thread; each fused calibration goes to
``RobotLink.publish_calibration``. Either side lost: reconnect with exponential backoff
(bounded), the other side kept. A new server session starts a new calibration (the server
keeps one per session).
"""
from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robocal.client_sim import wire
from robocal.geometry.transforms import T_from_list, T_to_list
from robocal.relay import hl2ss
from robocal.relay.robot import HeadsetClock, RobotLink
from robocal.wire.codecs import encode_array
from robocal.wire.protocol import Array, Error, Frame, Result, Welcome

CLIENT_NAME = "robocal-relay"


@dataclass
class RelayConfig:
    hl2ss_host: str
    server_url: str                         # ws://host:port/v1/stream
    token: str | None = None
    hl2ss_port: int = hl2ss.PORT_RM_DEPTH_LONGTHROW
    rc_port: int = hl2ss.PORT_REMOTE_CONFIGURATION
    codec: str = "rvl"
    clock_offset_s: float = 0.0             # robot clock - headset UTC (HeadsetClock extra)
    utc_offset_ticks: int | None = None     # None: asked of the headset on each connect
    max_wait_s: float = 0.3                 # for the robot's pose after the frame's time
    in_flight: int = 0                      # 0: send as frames come; n: wait for answers
    answer_timeout_s: float = 30.0          # with in_flight: give up waiting on an answer
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 10.0
    world_up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    min_m: float = 0.4
    max_m: float = 4.0
    max_frames: int | None = None           # stop after this many headset frames
    status_interval_s: float = 1.0
    io_timeout_s: float = 10.0


@dataclass
class RelayStats:
    frames_in: int = 0          # frames read from the headset
    frames_out: int = 0         # frames sent to the server
    stale: int = 0              # sent without T_map_base: no robot pose near enough
    unlocated: int = 0          # skipped: hl2ss could not locate the headset
    results: int = 0
    errors: int = 0             # error messages from the server
    headset_reconnects: int = 0
    server_reconnects: int = 0
    last_status: str = "-"
    last_pose_age_s: float | None = None
    session: str | None = None
    last_error: str | None = None   # why the last (re)connect failed
    last_fused: dict | None = None
    stale_seqs: list[int] = field(default_factory=list)

    def line(self) -> str:
        age = "-" if self.last_pose_age_s is None else f"{1000 * self.last_pose_age_s:.0f} ms"
        return (f"in {self.frames_in}  out {self.frames_out}  stale {self.stale}  "
                f"unlocated {self.unlocated}  results {self.results}  errors {self.errors}  "
                f"status {self.last_status}  pose age {age}  reconnects headset "
                f"{self.headset_reconnects} server {self.server_reconnects}"
                + (f"  last error: {self.last_error}" if self.last_error else ""))


class Backoff:
    """Exponential, bounded: initial, 2x, 4x, ... up to max; reset on success."""

    def __init__(self, initial: float, maximum: float) -> None:
        self.initial, self.maximum = initial, maximum
        self.delay = initial

    def next(self) -> float:
        d = self.delay
        self.delay = min(self.maximum, self.delay * 2)
        return d

    def reset(self) -> None:
        self.delay = self.initial


class _ServerLink:
    """One WebSocket session: hello sent, welcome read; results read on a thread."""

    def __init__(self, relay: Relay, ws) -> None:  # noqa: ANN001
        self.relay, self.ws = relay, ws
        self.alive = True
        self.answered = threading.Semaphore(0)
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        try:
            for data in self.ws:
                try:
                    msg = wire.parse(data)
                except wire.UnexpectedMessage:
                    continue
                self.relay._on_message(msg)
                if isinstance(msg, Result | Error):
                    # A result also accounts for the frames the server replaced (latest
                    # wins): those are never answered.
                    self.answered.release(1 + (msg.dropped if isinstance(msg, Result) else 0))
        except Exception:  # noqa: BLE001 - any end of the connection
            pass
        finally:
            self.alive = False
            self.answered.release()

    def send(self, data: bytes) -> None:
        self.ws.send(data)

    def close(self) -> None:
        self.alive = False
        with contextlib.suppress(Exception):
            self.ws.close()
        self.thread.join(5)


class Relay:
    def __init__(self, cfg: RelayConfig, robot: RobotLink | None,
                 on_status: Callable[[RelayStats], None] | None = None) -> None:
        self.cfg, self.robot, self.on_status = cfg, robot, on_status
        self.stats = RelayStats()
        self.stop_event = threading.Event()
        self._headset: hl2ss.LongThrowClient | None = None
        self._calibration: hl2ss.LongThrowCalibration | None = None
        self._clock: HeadsetClock | None = None
        self._server: _ServerLink | None = None
        self._seq = 0
        self._pending = 0
        self._last_status_at = 0.0
        self._lock = threading.Lock()

    # -- the headset side -------------------------------------------------------------------

    def _fetch_calibration(self) -> None:
        """The lens (for hello) and the clock, asked again on each (re)connect."""
        c = self.cfg
        cal = hl2ss.download_calibration(c.hl2ss_host, c.hl2ss_port, c.io_timeout_s)
        offset = c.utc_offset_ticks
        if offset is None:
            offset = hl2ss.get_utc_offset(c.hl2ss_host, c.rc_port, c.io_timeout_s)
        self._calibration = cal
        self._clock = HeadsetClock(offset, extra_offset_s=c.clock_offset_s)

    def _connect_headset(self) -> None:
        c = self.cfg
        self._fetch_calibration()
        client = hl2ss.LongThrowClient(c.hl2ss_host, c.hl2ss_port, timeout=c.io_timeout_s)
        self._headset = client.open()

    def _close_headset(self) -> None:
        if self._headset is not None:
            self._headset.close()
            self._headset = None

    # -- the server side --------------------------------------------------------------------

    def _connect_server(self) -> None:
        from websockets.sync.client import connect

        assert self._calibration is not None
        c = self.cfg
        headers = {"Authorization": f"Bearer {c.token}"} if c.token else None
        ws = connect(c.server_url, additional_headers=headers, open_timeout=c.io_timeout_s,
                     max_size=2**26)
        ws.__enter__()      # long-lived: closed in _close_server (websockets >= 17.1 style)
        try:
            sensor = self._calibration.sensor(c.min_m, c.max_m)
            ws.send(wire.pack(wire.hello(sensor, c.world_up, CLIENT_NAME)))
            msg = wire.parse(ws.recv(timeout=c.io_timeout_s))
        except Exception:
            ws.close()
            raise
        if not isinstance(msg, Welcome):
            ws.close()
            text = msg.message if isinstance(msg, Error) else type(msg).__name__
            raise ConnectionRefusedError(f"server refused the session: {text}")
        self.stats.session = msg.session
        self._pending = 0
        self._server = _ServerLink(self, ws)

    def _close_server(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None

    def _on_message(self, msg: Welcome | Result | Error) -> None:
        with self._lock:
            if isinstance(msg, Error):
                self.stats.errors += 1
                return
            if not isinstance(msg, Result):
                return
            self.stats.results += 1
            fused = msg.calibration.fused if msg.calibration is not None else None
        if fused is None:
            return
        self.stats.last_status = fused.status
        self.stats.last_fused = fused.model_dump()
        if self.robot is not None:
            T = None if fused.T_map_world is None else T_from_list(fused.T_map_world)
            self.robot.publish_calibration(T, fused.status, fused.sigma_t_m, fused.sigma_yaw_deg)

    # -- one frame --------------------------------------------------------------------------

    def frame_message(self, f: hl2ss.LongThrowFrame) -> bytes | None:
        """The protocol's frame for a headset frame; None (counted) when not located."""
        assert self._calibration is not None and self._clock is not None
        if not f.located:
            self.stats.unlocated += 1
            return None
        T_wc = hl2ss.T_world_camera(f.pose, self._calibration.extrinsics)
        t = self._clock.to_robot(f.timestamp)
        T_map_base = joints = None
        if self.robot is not None:
            pose = self.robot.pose_at(t, self.cfg.max_wait_s)
            if pose is None:
                self.stats.stale += 1
                self.stats.stale_seqs.append(self._seq)
            else:
                T_map_base = pose.T_map_base
                self.stats.last_pose_age_s = pose.age_s
            joints = self.robot.joints_at(t)
        msg = Frame(seq=self._seq, t=t, depth=Array(**encode_array(f.depth, self.cfg.codec)),
                    T_world_camera=T_to_list(T_wc),
                    T_map_base=None if T_map_base is None else T_to_list(T_map_base),
                    joints=joints or None)
        self._seq += 1
        return wire.pack(msg)

    def _wait_for_room(self) -> None:
        """With ``in_flight``: wait until fewer than that many frames await an answer."""
        link = self._server
        if not self.cfg.in_flight or link is None:
            return
        while self._pending >= self.cfg.in_flight and link.alive:
            if not link.answered.acquire(timeout=self.cfg.answer_timeout_s):
                self._pending = 0       # an answer that never comes: do not stall forever
                return
            self._pending = max(0, self._pending - 1)

    # -- the loop ---------------------------------------------------------------------------

    def _status(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.on_status and (force or now - self._last_status_at >= self.cfg.status_interval_s):
            self._last_status_at = now
            self.on_status(self.stats)

    def _ensure(self, connect: Callable[[], None], is_up: Callable[[], bool],
                backoff: Backoff) -> bool:
        """Connect once if down; False (after sleeping its backoff) if that failed."""
        if is_up():
            return True
        try:
            connect()
        except Exception as e:  # noqa: BLE001 - unreachable, refused, broken: try again later
            self.stats.last_error = f"{type(e).__name__}: {e}"[:160]
            self._status()
            self.stop_event.wait(backoff.next())
            return False
        backoff.reset()
        self.stats.last_error = None
        return True

    def run(self) -> RelayStats:
        """Relay until ``stop()`` or ``max_frames`` headset frames; the stats."""
        c = self.cfg
        hb, sb = Backoff(c.backoff_initial_s, c.backoff_max_s), \
            Backoff(c.backoff_initial_s, c.backoff_max_s)
        headset_was_up = server_was_up = False
        try:
            while not self.stop_event.is_set():
                self._status()
                if c.max_frames is not None and self.stats.frames_in >= c.max_frames:
                    break
                # The lens first (hello needs it), then the server, then the stream: frames
                # are not pulled before they can go anywhere.
                if self._calibration is None and not self._ensure(self._fetch_calibration,
                                                                  lambda: False, hb):
                    continue
                if self._server is not None and not self._server.alive:
                    self._close_server()            # the server went away
                    server_was_up = None
                if not self._ensure(self._connect_server,
                                    lambda: self._server is not None and self._server.alive,
                                    sb):
                    continue
                if server_was_up is None:
                    self.stats.server_reconnects += 1
                server_was_up = True
                if not self._ensure(self._connect_headset, lambda: self._headset is not None,
                                    hb):
                    continue
                if headset_was_up is None:
                    self.stats.headset_reconnects += 1
                headset_was_up = True
                try:
                    f = self._headset.next_frame()  # type: ignore[union-attr]
                except hl2ss.Hl2ssError:
                    self._close_headset()
                    headset_was_up = None       # counted as a reconnect once back
                    continue
                self.stats.frames_in += 1
                data = self.frame_message(f)
                if data is None:
                    continue
                self._wait_for_room()
                try:
                    if self._server is None or not self._server.alive:
                        raise ConnectionError("server session ended")
                    self._server.send(data)
                except Exception:  # noqa: BLE001 - the frame is lost with the session
                    self._close_server()
                    server_was_up = None
                    continue
                self._pending += 1
                self.stats.frames_out += 1
            self._drain()
        finally:
            self._close_headset()
            self._close_server()
            self._status(force=True)
        return self.stats

    def _drain(self, timeout: float = 60.0) -> None:
        """At the end: wait for the answers to the frames sent, then say bye."""
        link = self._server
        if link is None:
            return
        deadline = time.monotonic() + timeout
        while self._pending > 0 and link.alive and time.monotonic() < deadline:
            if link.answered.acquire(timeout=max(0.0, deadline - time.monotonic())):
                self._pending -= 1
        with contextlib.suppress(Exception):
            link.send(wire.bye())

    def stop(self) -> None:
        self.stop_event.set()


def fused_T(stats: RelayStats) -> np.ndarray | None:
    """The last fused T_map_world the relay saw, as a matrix."""
    f = stats.last_fused
    if not f or f.get("T_map_world") is None:
        return None
    return T_from_list(f["T_map_world"])
