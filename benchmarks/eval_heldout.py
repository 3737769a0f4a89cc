"""Weights side by side on every held-out set, the detector alone and after verification.

    python benchmarks/eval_heldout.py --sets sets.json --checkpoint OLD --checkpoint NEW
                                      [--json OUT] [--markdown OUT]

``sets.json`` names each held-out set and its datasets: ``{"name": ["dir", ...], ...}``;
a set of several datasets (lenses, sensors) is pooled into one AP. Each checkpoint runs
``evaluate_fit`` (model/evaluate.py) on each set: the detector's own metrics and those of the
detections that refinement + verification keep (model/refine.py), as the server uses them.
The markdown is the model card's table: one row per set and metric, one column per weights.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from robocal.model.dataset import write_atomic
from robocal.model.evaluate import FitEvaluation, evaluate_fit, json_safe


def _pct(x: float | None) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.1f} %"


def _num(x: float | None, spec: str, scale: float = 1.0) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{scale * x:{spec}}"


def rows(ev: FitEvaluation) -> dict[str, tuple[str, str]]:
    """metric -> (detector alone, after verification)."""
    d, v = ev.detector, ev.verified
    out = {}
    if d.robot_frames:
        out["AP@0.5"] = (_num(d.ap50, ".3f"), _num(v.ap50, ".3f"))
        out["AP@0.25"] = (_num(d.ap25, ".3f"), _num(v.ap25, ".3f"))
        out["position median"] = (_num(d.pos_err_median_m, ".1f", 100) + " cm",
                                  _num(v.pos_err_median_m, ".1f", 100) + " cm")
        out["yaw median"] = (_num(d.yaw_err_median_deg, ".2f") + " deg",
                             _num(v.yaw_err_median_deg, ".2f") + " deg")
        out["heading flips"] = (_pct(d.flip_rate), _pct(v.flip_rate))
    if d.empty_frames:
        n = d.empty_frames
        out["robot-free frames with a detection"] = (
            f"{_pct(d.fp_rate_empty)} ({d.fp_empty_frames} of {n}, score >= 0.5)",
            f"{_pct(ev.fp_verified_frames / n)} ({ev.fp_verified_frames} of {n}, verified)")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=Path, required=True)
    ap.add_argument("--checkpoint", type=Path, action="append", required=True)
    ap.add_argument("--names", nargs="*", help="Column names, one per checkpoint.")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--markdown", type=Path)
    args = ap.parse_args()
    sets: dict[str, list[str]] = json.loads(args.sets.read_text())
    names = args.names or [str(c) for c in args.checkpoint]
    doc: dict = {"sets": sets, "checkpoints": dict(zip(names, map(str, args.checkpoint),
                                                       strict=True)), "results": {}}
    table: dict[str, dict[str, list[str]]] = {}
    for set_name, roots in sets.items():
        doc["results"][set_name] = {}
        for name, ck in zip(names, args.checkpoint, strict=True):
            t0 = time.perf_counter()
            ev = evaluate_fit(roots, ck)
            doc["results"][set_name][name] = {
                "detector": json_safe(asdict(ev.detector)),
                "verified": json_safe(asdict(ev.verified)),
                "fp_verified_frames": ev.fp_verified_frames,
                "fit_ms_median": json_safe(ev.fit_ms_median)}
            for metric, (a, b) in rows(ev).items():
                table.setdefault(f"{set_name}|{metric}", {})[name] = [a, b]
            print(f"{set_name} / {name} ({time.perf_counter() - t0:.0f} s)\n{ev.table()}\n",
                  flush=True)
        if args.json:  # after every set: a long run that dies keeps what it measured
            write_atomic(args.json, json.dumps(doc, indent=2, allow_nan=False).encode())
    head = "| set | metric | " + " | ".join(f"{n}: detector | {n}: verified" for n in names)
    lines = [head + " |", "|" + " --- |" * (2 + 2 * len(names))]
    for key, cols in table.items():
        s, metric = key.split("|")
        cells = [c for n in names for c in cols.get(n, ["", ""])]
        lines.append(f"| {s} | {metric} | " + " | ".join(cells) + " |")
    md = "\n".join(lines) + "\n"
    print(md)
    if args.markdown:
        write_atomic(args.markdown, md.encode())


if __name__ == "__main__":
    main()
