"""The terminal view of a session: a live table (rich.live) of the latest answers, then the
summary. Where the output is not a terminal (CI logs, a pipe), one plain line per answer.
"""

from __future__ import annotations

import time
from collections import deque

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from robocal.client_sim.records import FrameRecord
from robocal.client_sim.summary import (
    PASS_ANGLE_DEG,
    PASS_AT_ROBOT_M,
    SessionSummary,
    send_rate,
)


def _num(v: float | None, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def _cm(v_m: float | None) -> str:
    return "-" if v_m is None else f"{v_m * 100:.1f}"


class SessionView:
    """An observer for client.run_session, drawing as frames are sent and answered."""

    def __init__(self, console: Console, *, title: str, target_rate_hz: float, n_frames: int,
                 codec: str, rows: int = 14, max_m: float = PASS_AT_ROBOT_M,
                 max_deg: float = PASS_ANGLE_DEG) -> None:
        self.console, self.title = console, title
        self.target_rate_hz, self.n_frames, self.codec = target_rate_hz, n_frames, codec
        self.max_m, self.max_deg = max_m, max_deg
        self.rows: deque[FrameRecord] = deque(maxlen=rows)
        self.sent: list[FrameRecord] = []
        self.answered = self.dropped = self.errors = 0
        self.messages: deque[str] = deque(maxlen=3)
        self.live: Live | None = None
        self._t0 = time.perf_counter()
        self._plain_header = False

    # -- context --------------------------------------------------------------------------------
    def __enter__(self) -> SessionView:
        if self.console.is_terminal:
            self.live = Live(console=self.console, get_renderable=self._render,
                             refresh_per_second=4, transient=False)
            self.live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.live is not None:
            self.live.__exit__(None, None, None)
            self.live = None

    # -- observer -------------------------------------------------------------------------------
    def on_sent(self, rec: FrameRecord) -> None:
        if not self.sent:
            self._t0 = rec.sent_at
        self.sent.append(rec)

    def on_answer(self, rec: FrameRecord) -> None:
        self.answered += 1
        self.dropped += rec.dropped
        self.rows.append(rec)
        if self.live is None:
            if not self._plain_header:
                self.console.print(self._header_line())
                self._plain_header = True
            self.console.print(self._plain_row(rec), highlight=False)

    def on_error(self, text: str) -> None:
        self.errors += 1
        self.messages.append(text)
        if self.live is None:
            self.console.print(f"[red]error[/red] {text}")

    # -- drawing --------------------------------------------------------------------------------
    def status(self) -> Text:
        rate = send_rate([r.sent_at for r in self.sent])
        kb = (sum(r.bytes for r in self.sent) / len(self.sent) / 1e3) if self.sent else 0.0
        line = Text()
        line.append(f"sent {len(self.sent)}/{self.n_frames}")
        line.append(f" at {_num(rate)} Hz (sensor {self.target_rate_hz:g} Hz)")
        line.append(f" | answered {self.answered} | dropped {self.dropped} | ")
        line.append(f"errors {self.errors}", style="red" if self.errors else None)
        line.append(f" | {kb:.1f} kB/frame ({self.codec})")
        late = sum(1 for r in self.sent if r.late_s > 0.5 / self.target_rate_hz)
        if len(self.sent) >= 5 and late > 0.2 * len(self.sent) and rate is not None:
            line.append(f"\nframes are rendered slower than the sensor's {self.target_rate_hz:g}"
                        f" Hz: sending at {rate:.1f} Hz, the rate they come", style="yellow")
        return line

    def _row_cells(self, r: FrameRecord) -> list[str]:
        fe, fu = r.frame_err, r.fused_err
        return [str(r.seq), f"{r.sent_at - self._t0:.1f}",
                "-" if r.score is None else f"{r.detections}:{r.score:.2f}",
                _cm(r.det_err_m),
                _cm(fe.at_robot_m if fe else None), _num(fe.angle_deg if fe else None),
                _cm(fu.at_robot_m if fu else None), _num(fu.angle_deg if fu else None, ".2f"),
                _cm(fu.at_origin_m if fu else None),
                f"{r.fused_inliers}/{r.fused_frames}" if r.fused_frames else "-",
                _num(r.rtt_ms, ".0f"), _num(r.server_ms, ".0f"), str(r.dropped)]

    _COLUMNS = ("seq", "at s", "det:score", "det cm", "frame cm@robot", "frame deg",
                "fused cm@robot", "fused deg", "fused cm@origin", "inliers", "rtt ms",
                "server ms", "drop")

    def _table(self) -> Table:
        t = Table(title=self.title, title_justify="left", expand=False, pad_edge=False)
        for c in self._COLUMNS:
            t.add_column(c, justify="right", no_wrap=True)
        for r in self.rows:
            style = None
            if r.fused_err is not None:
                style = "green" if r.fused_err.within(self.max_m, self.max_deg) else None
            t.add_row(*self._row_cells(r), style=style)
        return t

    def _render(self) -> Group:
        parts: list = [self._table(), self.status()]
        parts += [Text(m, style="red") for m in self.messages]
        return Group(*parts)

    def _header_line(self) -> str:
        return " ".join(f"{c:>{w}}" for c, w in zip(self._COLUMNS, self._widths(), strict=True))

    @staticmethod
    def _widths() -> tuple[int, ...]:
        return (4, 5, 9, 6, 14, 9, 14, 9, 15, 7, 6, 9, 4)

    def _plain_row(self, r: FrameRecord) -> str:
        cells = self._row_cells(r)
        return " ".join(f"{c:>{w}}" for c, w in zip(cells, self._widths(), strict=True))


def summary_table(s: SessionSummary) -> Table:
    t = Table(title="summary", title_justify="left", show_header=False, pad_edge=False)
    t.add_column("what")
    t.add_column("value")
    lat, srv = s.latency_ms, s.server_ms
    rate = f"{_num(s.send_rate_hz)} Hz sent (sensor {s.target_rate_hz:g} Hz)"
    if s.late_frames:
        rate += f", {s.late_frames} frames late (rendering slower than the sensor)"
    t.add_row("source", f"{s.source}, codec {s.codec}")
    t.add_row("frames", f"{s.frames_sent} sent, {s.answered} answered, {s.dropped} dropped "
                        f"(latest frame wins), {s.errors} errors")
    t.add_row("rate", rate)
    t.add_row("bytes per frame", "-" if s.bytes_per_frame is None
              else f"{s.bytes_per_frame / 1e3:.1f} kB")
    t.add_row("round trip ms", f"p50 {_num(lat.p50, '.0f')}  p95 {_num(lat.p95, '.0f')}  "
                               f"p99 {_num(lat.p99, '.0f')}  max {_num(lat.max, '.0f')}")
    t.add_row("server total_ms", f"p50 {_num(srv.p50, '.0f')}  p95 {_num(srv.p95, '.0f')}")
    t.add_row("detections", f"{s.frames_with_detection}/{s.answered} answered frames; "
                            f"base position error median {_num(s.detection_err_cm_median)} cm")
    fe = s.frame_error
    t.add_row("per-frame T_map_world",
              f"{fe.n} frames; at the robot median {_num(fe.at_robot_cm_median)} cm "
              f"(p90 {_num(fe.at_robot_cm_p90)}), rotation median "
              f"{_num(fe.angle_deg_median, '.2f')} deg (p90 {_num(fe.angle_deg_p90, '.2f')})")
    if s.fused is not None:
        f = s.fused
        t.add_row("fused T_map_world", f"{f.inliers}/{f.frames} inlier frames; at the robot "
                  f"{f.at_robot_cm:.1f} cm (worst over its path {f.worst_at_robot_cm:.1f} cm), "
                  f"rotation {f.angle_deg:.2f} deg; at the world origin {f.at_origin_cm:.1f} cm")
        if s.converged_at_seq is not None:
            t.add_row("converged", f"within {f.max_cm:g} cm / {f.max_deg:g} deg from frame "
                      f"{s.converged_at_seq} on ({_num(s.converged_after_s)} s in)")
    t.add_row("duration", f"{s.duration_s:.1f} s")
    return t


def verdict_text(s: SessionSummary) -> Text:
    f = s.fused
    if f is None:
        return Text("no fused calibration to judge (no truth, or no frame was calibrated)",
                    style="yellow")
    word, style = ("PASS", "bold green") if f.passed else ("FAIL", "bold red")
    return Text(f"{word}: fused calibration {f.worst_at_robot_cm:.1f} cm at the robot "
                f"(limit {f.max_cm:g} cm), {f.angle_deg:.2f} deg (limit {f.max_deg:g} deg), "
                f"status {f.status}", style=style)
