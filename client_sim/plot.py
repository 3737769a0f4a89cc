"""``--plot FILE.png``: a session's errors and latency against frame number."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from robocal.client_sim.records import FrameRecord
from robocal.client_sim.summary import PASS_ANGLE_DEG, PASS_AT_ROBOT_M


def plot_session(records: Sequence[FrameRecord], path: str | Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")  # no display: CI, servers
    import matplotlib.pyplot as plt

    ans = [r for r in records if r.answered]

    def series(get):  # (seq, value) where the value exists
        pts = [(r.seq, get(r)) for r in ans]
        pts = [(s, v) for s, v in pts if v is not None]
        return [s for s, _ in pts], [v for _, v in pts]

    fig, (ax_t, ax_r, ax_l) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    s, v = series(lambda r: r.frame_err.at_robot_m * 100 if r.frame_err else None)
    ax_t.plot(s, v, ".", color="0.6", label="frame, at the robot")
    s, v = series(lambda r: r.fused_err.at_robot_m * 100 if r.fused_err else None)
    ax_t.plot(s, v, "-", color="C0", label="fused, at the robot")
    s, v = series(lambda r: r.fused_err.at_origin_m * 100 if r.fused_err else None)
    ax_t.plot(s, v, "--", color="C1", label="fused, at the world origin")
    ax_t.axhline(PASS_AT_ROBOT_M * 100, color="C2", lw=0.8, ls=":")
    ax_t.set_yscale("log")
    ax_t.set_ylabel("translation error (cm)")
    ax_t.legend(fontsize=8)

    s, v = series(lambda r: r.frame_err.angle_deg if r.frame_err else None)
    ax_r.plot(s, v, ".", color="0.6", label="frame")
    s, v = series(lambda r: r.fused_err.angle_deg if r.fused_err else None)
    ax_r.plot(s, v, "-", color="C0", label="fused")
    ax_r.axhline(PASS_ANGLE_DEG, color="C2", lw=0.8, ls=":")
    ax_r.set_yscale("log")
    ax_r.set_ylabel("rotation error (deg)")
    ax_r.legend(fontsize=8)

    s, v = series(lambda r: r.rtt_ms)
    ax_l.plot(s, v, ".-", color="C3", label="round trip")
    s, v = series(lambda r: r.server_ms)
    ax_l.plot(s, v, ".", color="C4", label="server total_ms")
    ax_l.set_ylabel("latency (ms)")
    ax_l.set_xlabel("frame (seq)")
    ax_l.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
