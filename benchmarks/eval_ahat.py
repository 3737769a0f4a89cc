"""HoloLens 2 AHAT (the short-throw sensor): what the detector does on it.

    python benchmarks/eval_ahat.py [--frames 200] [--seed 9601] [--checkpoint A --checkpoint B]
                                   [--json OUT]

AHAT is 512 x 512 at 45 Hz and returns depth to about 1 m (its phase wraps beyond: the
``hl2_ahat`` preset's ``max_m`` 1.0, ``max_return_m`` 1.055). At that range a headset sees
part of the robot: the base's top and a stretch of the arm, never the whole box. This renders
frames with the robot 0.6 to 1.4 m from the head (box centre, horizontal; nearer than the
robot's own length) through the preset's lens, everything else as ``robocal synth``'s
defaults with the arm moving, and scores each checkpoint on them, the detector alone and after
refinement + verification, with the full-frame latency (262,144 pixels, more than the
long-throw's 92,160). A frame counts its robot as "hard" when fewer than 100 of its points lie
in the box, as `robocal eval` does; the counts of visible points are reported too.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np

from robocal.model.dataset import Dataset
from robocal.model.evaluate import evaluate_fit, json_safe
from robocal.model.synth import SynthConfig, generate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=9601)
    ap.add_argument("--checkpoint", type=Path, action="append",
                    help="Weights to score (repeat; default: the shipped ones).")
    ap.add_argument("--data", type=Path, help="Keep the rendered set here (default: a temp dir).")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    tmp = None
    data = args.data
    if data is None:
        tmp = tempfile.TemporaryDirectory(prefix="robocal-ahat-")
        data = Path(tmp.name) / "ahat"
    if not (data / "meta.json").exists():
        cfg = SynthConfig(arm="random", distance_m=(0.6, 1.4), p_robot_absent=0.0,
                          p_look_away=0.0)
        generate(data, args.frames, args.seed, sensor="hl2_ahat", cfg=cfg)
    ds = Dataset(data)
    visible = [ds.label(i).extra.get("visible_points", 0) for i in range(len(ds))]
    out: dict = {"frames": len(ds), "seed": args.seed, "sensor": "hl2_ahat",
                 "visible_points_median": float(np.median(visible)),
                 "frames_with_robot_visible": int(np.sum(np.array(visible) > 0)),
                 "checkpoints": {}}
    for ck in args.checkpoint or [None]:
        ev = evaluate_fit(data, ck)
        name = str(ck or "default")
        out["checkpoints"][name] = {"detector": json_safe(asdict(ev.detector)),
                                    "verified": json_safe(asdict(ev.verified)),
                                    "fit_ms_median": json_safe(ev.fit_ms_median)}
        print(f"## {name}\n{ev.detector.table()}\n\n{ev.table()}\n")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, allow_nan=False))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
