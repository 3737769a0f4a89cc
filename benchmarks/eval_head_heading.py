"""A first head's heading on crops it did not train on: the error of its corrected yaw.

    python benchmarks/eval_head_heading.py --crops WORK/crops-h \
        --checkpoint model/weights/husky_iiwa.pt --checkpoint RUN/best.pt [--points 512] \
        [--json OUT]

The crops are `robocal crops` output; the robot crops (label 1) of every ``--val-every``-th
frame validate, as `train-roi` holds them out (its default: every 20th), so a head trained
on the same crops is judged on the frames it did not train on. Each checkpoint's first head
(``roi``) runs on each crop's first ``--points`` points (what a crop of that many would
have drawn; default: the head's own roi_points) and corrects the crop's box; the error is
the angle between the corrected yaw and the truth. Split by where the crops come from (a
composite of a real frame, from a file named ``tum_*``, or anything else) and by how far
the crop's box was off (under 45 degrees, or 45 and more: the crops' jitter gives 30 % of
the boxes any heading), it prints the median error and the shares off by more than 90
degrees (backwards) and by 30 to 90 degrees.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from robocal.geometry.boxes import yaw_error
from robocal.model.checkpoint import load_checkpoint
from robocal.model.dataset import write_atomic
from robocal.model.roi_train import load_crops
from robocal.model.votenet import roi_correction, roi_targets


def heading_errors(checkpoint: Path, data: dict[str, np.ndarray], points: int | None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The first head's corrected-yaw error (degrees, [0, 180]) on every crop in ``data``,
    and how far off each crop's box was (degrees)."""
    model, _ = load_checkpoint(checkpoint, "cpu")
    if model.roi is None:
        raise SystemExit(f"{checkpoint}: no second stage")
    k = points or model.cfg.roi_points
    if k > data["feats"].shape[-1]:
        raise SystemExit(f"--points {k}: the crops hold {data['feats'].shape[-1]}")
    feats = torch.from_numpy(np.ascontiguousarray(data["feats"][..., :k])).float()
    count = torch.from_numpy(data["count"])
    boxes = torch.from_numpy(data["boxes"]).float()
    gt = torch.from_numpy(data["gt"]).float()
    _, h = roi_targets(boxes, gt)
    d_true = torch.atan2(h[:, 1], h[:, 0]).numpy()
    with torch.no_grad():
        out = torch.cat([model.roi(feats[i:i + 1024], count[i:i + 1024])
                         for i in range(0, len(feats), 1024)])
    d = roi_correction(out, model.cfg.roi_heading_bins).numpy()
    err = np.degrees(yaw_error(d, d_true))
    return err, np.degrees(np.abs(d_true))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crops", type=Path, required=True)
    ap.add_argument("--checkpoint", type=Path, action="append", required=True)
    ap.add_argument("--points", type=int)
    ap.add_argument("--val-every", type=int, default=20)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    files = sorted(p for p in args.crops.glob("*.npz") if not p.name.startswith("."))
    data = load_crops(files)
    keep = (data["frame"] % args.val_every == 0) & (data["label"] == 1)
    real = np.array([files[s].name.startswith("tum_") for s in data["source"]])[keep]
    data = {k: v[keep] for k, v in data.items()}
    torch.set_num_threads(min(2, torch.get_num_threads()))
    doc: dict = {"crops": str(args.crops), "val_every": args.val_every, "results": {}}
    for ck in args.checkpoint:
        err, off = heading_errors(ck, data, args.points)
        rows = {}
        for src, s1 in (("composites", real), ("synthetic", ~real)):
            for box, s2 in (("box under 45 deg off", off < 45), ("box 45 deg or more off",
                                                                 off >= 45)):
                e = err[s1 & s2]
                rows[f"{src}, {box}"] = {
                    "crops": int(len(e)), "median_deg": float(np.median(e)) if len(e) else None,
                    "backwards": float(np.mean(e > 90)) if len(e) else None,
                    "off_30_90": float(np.mean((e > 30) & (e <= 90))) if len(e) else None}
        doc["results"][str(ck)] = rows
        for name, r in rows.items():
            if r["crops"]:
                print(f"{ck}  {name}: {r['crops']} crops, median {r['median_deg']:.1f} deg, "
                      f"backwards {100 * r['backwards']:.1f} %, 30-90 deg off "
                      f"{100 * r['off_30_90']:.1f} %")
    if args.json:
        write_atomic(args.json, json.dumps(doc, indent=1).encode())


if __name__ == "__main__":
    main()
