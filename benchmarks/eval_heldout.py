"""Weights side by side on every held-out set, the detector alone and after verification.

    python benchmarks/eval_heldout.py --sets sets.json --checkpoint OLD --checkpoint NEW
                                      [--names old new] [--json OUT] [--markdown OUT]
    python benchmarks/eval_heldout.py --merge OLD.json NEW.json --markdown OUT

``sets.json`` names each held-out set and its datasets: ``{"name": ["dir", ...], ...}``;
a set of several datasets (lenses, sensors) is pooled into one AP. ``{"name": {"pool":
["set", ...]}}`` pools sets listed before it, without running anything again. Each checkpoint runs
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
from robocal.model.evaluate import (
    FitEvaluation,
    FrameResult,
    evaluate_fit,
    json_safe,
    match_frame,
    pool_fit,
)
from robocal.model.profiles import load_profile


def _pct(x: float | None) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.1f} %"


def _num(x: float | None, spec: str, scale: float = 1.0) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{scale * x:{spec}}"


def at_threshold(results: list[FrameResult], thr: float) -> tuple[float, float]:
    """(share of robot-free frames with a detection >= thr, share of robots (not hard) that a
    detection >= thr matches at IoU 0.25): one operating point of the detector's score."""
    empty = [r for r in results if len(r.gt) == 0]
    fp = float(np.mean([bool(len(r.scores) and r.scores.max() >= thr) for r in empty])) \
        if empty else float("nan")
    n_gt = sum(int((~r.gt_hard).sum()) for r in results)
    found = 0
    for r in results:
        keep = r.scores >= thr
        sub = FrameResult(boxes=r.boxes[keep], scores=r.scores[keep], gt=r.gt, gt_hard=r.gt_hard)
        found += sum(match_frame(sub, 0.25)[1])
    return fp, found / n_gt if n_gt else float("nan")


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
    for thr in (0.7, 0.9):  # other operating points of the raw score
        fp, rec = at_threshold(ev.raw_results, thr)
        if d.empty_frames:
            out[f"robot-free frames with a detection >= {thr}"] = (_pct(fp), "")
        if d.robot_frames:
            out[f"robots found at score >= {thr} (IoU 0.25)"] = (_pct(rec), "")
    return out


def markdown(docs: list[dict]) -> str:
    """The model card's table from eval JSONs (this script's): a row per set and metric, the
    detector alone for each weights, then after verification for each."""
    names = list(dict.fromkeys(n for d in docs for n in d["checkpoints"]))
    res: dict[str, dict[str, dict]] = {}
    for d in docs:
        for set_name, per in d["results"].items():
            res.setdefault(set_name, {}).update(per)
    head = ("| set | metric | " + " | ".join(f"{n} detector" for n in names) + " | "
            + " | ".join(f"{n} verified" for n in names) + " |")
    lines = [head, "|" + " --- |" * (2 + 2 * len(names))]
    for set_name, per in res.items():
        metrics = list(dict.fromkeys(m for n in names for m in per.get(n, {}).get("rows", {})))
        for m in metrics:
            cells = [per.get(n, {}).get("rows", {}).get(m, ["", ""]) for n in names]
            lines.append(f"| {set_name} | {m} | " + " | ".join(c[0] for c in cells) + " | "
                         + " | ".join(c[1] for c in cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=Path)
    ap.add_argument("--checkpoint", type=Path, action="append", default=[])
    ap.add_argument("--names", nargs="*", help="Column names, one per checkpoint.")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--merge", type=Path, nargs="*", default=[],
                    help="Earlier runs' JSON files: their columns come first in the table.")
    ap.add_argument("--markdown", type=Path)
    args = ap.parse_args()
    docs = [json.loads(p.read_text()) for p in args.merge]
    if args.checkpoint:
        if args.sets is None:
            ap.error("--checkpoint needs --sets")
        docs.append(run(args.sets, args.checkpoint, args.names, args.json))
    if not docs:
        ap.error("nothing to do: give --sets and --checkpoint, or --merge")
    md = markdown(docs)
    print(md)
    if args.markdown:
        write_atomic(args.markdown, md.encode())


def run(sets_path: Path, checkpoints: list[Path], names: list[str] | None,
        json_out: Path | None) -> dict:
    sets: dict[str, list[str] | dict] = json.loads(sets_path.read_text())
    center_base = load_profile().box_center_base
    done: dict[tuple[str, str], FitEvaluation] = {}
    names = names or [str(c) for c in checkpoints]
    doc: dict = {"sets": sets, "checkpoints": dict(zip(names, map(str, checkpoints),
                                                       strict=True)), "results": {}}
    for set_name, roots in sets.items():
        doc["results"][set_name] = {}
        for name, ck in zip(names, checkpoints, strict=True):
            t0 = time.perf_counter()
            if isinstance(roots, dict):
                ev = pool_fit([done[(p, name)] for p in roots["pool"]], center_base)
            else:
                ev = evaluate_fit(roots, ck)
            done[(set_name, name)] = ev
            doc["results"][set_name][name] = {
                "detector": json_safe(asdict(ev.detector)),
                "verified": json_safe(asdict(ev.verified)),
                "fp_verified_frames": ev.fp_verified_frames,
                "fit_ms_median": json_safe(ev.fit_ms_median), "rows": rows(ev)}
            print(f"{set_name} / {name} ({time.perf_counter() - t0:.0f} s)\n{ev.table()}\n",
                  flush=True)
        if json_out:  # after every set: a long run that dies keeps what it measured
            write_atomic(json_out, json.dumps(doc, indent=2, allow_nan=False).encode())
    return doc


if __name__ == "__main__":
    main()
