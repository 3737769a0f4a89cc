"""Fused calibration per session, through the public protocol: a real `robocal serve`, the
simulated headset replaying a dataset, one session per sequence.

    python benchmarks/eval_sessions.py DATASET [--frames 20] [--joints] [--json OUT]

For every sequence (one headset session, its own world anchor and the robot's driving), the
fused ``T_map_world`` and its ``status`` after ``--frames`` frames are compared with the
sequence's true T_map_world, at the robot (where the overlay is drawn), and with the server's
own one-sigma claims for it (``sigma_t_m``, ``sigma_yaw_deg``): ``sigma_check`` says how
often the error lies within 1, 2 and 3 of them. ``sigma_t_m`` is the 3-D total (the root of
the three axes' variances summed), so for a calibrated Gaussian error about 61 % lie within
1 sigma and 99 % within 2; for the yaw, 68 % and 95 %. With ``--joints`` the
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
                     "angle_deg": None if err is None else err.angle_deg,
                     "sigma_t_m": last.fused_sigma_t_m if last else None,
                     "sigma_yaw_deg": last.fused_sigma_yaw_deg if last else None})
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
        "sigma_check": {"all": sigma_check(errs),
                        "locked": sigma_check([r for r in errs if r["status"] == "locked"])},
    }
    for r in rows:
        print(r)
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "sessions": rows}, indent=1))


def sigma_check(rows: list[dict]) -> dict:
    """How the fused errors compare with the server's one-sigma claims: the share within k
    sigma (k = 1, 2, 3) and the median ratio, for the translation at the robot and the
    rotation (the whole angle against the yaw's sigma: roll and pitch come from gravity)."""
    out: dict = {"sessions": len(rows)}
    for key, err, sig in (("t", "at_robot_m", "sigma_t_m"), ("yaw", "angle_deg", "sigma_yaw_deg")):
        r = np.array([x[err] / x[sig] for x in rows if x.get(sig)])
        if not len(r):
            out[key] = dict.fromkeys(("within_1", "within_2", "within_3", "ratio_median",
                                      "ratio_max"))
            continue
        out[key] = {**{f"within_{k}": float(np.mean(r <= k)) for k in (1, 2, 3)},
                    "ratio_median": float(np.median(r)), "ratio_max": float(r.max())}
    return out


if __name__ == "__main__":
    main()
