"""Fused calibration per session, through the public protocol: a real `robocal serve`, the
simulated headset replaying a dataset, one session per sequence.

    python benchmarks/eval_sessions.py DATASET [--frames 20] [--joints] [--json OUT]

For every sequence (one headset session, its own world anchor and the robot's driving), the
fused ``T_map_world`` and its ``status`` after ``--frames`` frames are compared with the
sequence's true T_map_world, at the robot (where the overlay is drawn). With ``--joints`` the
frames carry the arm's joint positions (PROTOCOL.md ``joints``). Frames go at the sensor's
rate, 5 Hz, as a HoloLens sends them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from robocal.client_sim.client import ClientConfig, run_session
from robocal.client_sim.replay import DatasetReplay
from robocal.client_sim.server_process import ServerProcess


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--joints", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    server = ServerProcess()
    try:
        server.start()
        server.wait_ready(120)
        src = DatasetReplay(args.data, send_joints=args.joints)
        run = asyncio.run(run_session(ClientConfig(url=server.ws), src))
    finally:
        server.stop()
    by_seq: dict[str, list] = defaultdict(list)
    for r in run.records:
        by_seq[r.sequence].append(r)
    rows = []
    for seq, recs in by_seq.items():
        answered = [r for r in recs if r.answered][: args.frames]
        last = answered[-1] if answered else None
        err = last.fused_err if last is not None else None
        rows.append({"sequence": seq, "frames": len(answered),
                     "status": last.fused_status if last else "none",
                     "verified_frames": sum(r.verified > 0 for r in answered),
                     "at_robot_m": None if err is None else err.at_robot_m,
                     "angle_deg": None if err is None else err.angle_deg})
    errs = [r for r in rows if r["at_robot_m"] is not None]
    t = np.array([r["at_robot_m"] for r in errs])
    a = np.array([r["angle_deg"] for r in errs])
    summary = {
        "sessions": len(rows), "with_fused": len(errs),
        "locked": sum(r["status"] == "locked" for r in rows),
        "searching": sum(r["status"] == "searching" for r in rows),
        "at_robot_m_median": float(np.median(t)) if len(t) else None,
        "at_robot_m_p90": float(np.percentile(t, 90)) if len(t) else None,
        "angle_deg_median": float(np.median(a)) if len(a) else None,
        "angle_deg_p90": float(np.percentile(a, 90)) if len(a) else None,
        "joints": args.joints, "frames": args.frames, "data": str(args.data),
    }
    for r in rows:
        print(r)
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "sessions": rows}, indent=1))


if __name__ == "__main__":
    main()
