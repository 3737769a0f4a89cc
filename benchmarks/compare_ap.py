"""Two detectors on the same held-out frames: AP@0.5 with a paired bootstrap over frames.

    python benchmarks/compare_ap.py --sets docs/eval/heldout-sets.json \
        --set "randomised held-out: synth-3, 4 lenses (seeds 9701-9704)" \
        --set "composited real backgrounds (held-out frames, seed 9705)" \
        --checkpoint model/weights/husky_iiwa-v5.pt --checkpoint CANDIDATE.pt \
        [--names v5 H] [--cache DIR] [--resamples 2000] [--json OUT]

Each ``--set`` (a list of datasets in ``sets.json``, as eval_heldout reads it) is scored on
its own, and all of them pooled into one ranking (the issue's set is the randomised sets and
the composites pooled). A resample draws each set's frames with replacement, as many as it
has (stratified, so the pool keeps its mixture), the same frames for both detectors; the
difference B - A is taken on each. It prints each AP, its 95 % interval, and the interval
and share of resamples with B > A for the difference. Why: the composites hold 177 robots
a draw, and one draw's AP moves by a few hundredths from the next (docs/model-card.md,
"How far one held-out draw decides"); a rule judged on one draw needs the interval beside
it. Frames are resampled one by one, but the frames of one synthetic sequence (10 a room)
and the placements on one real frame are not independent, so the intervals are, if
anything, too narrow: a difference that this calls unresolved is unresolved. ``--cache``
keeps each detector's per-frame results (one pickle per checkpoint and set, keyed by its
path and size), so that a second comparison does not run a detector again.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
from pathlib import Path

import numpy as np

from robocal.model.dataset import write_atomic
from robocal.model.detector import Detector
from robocal.model.evaluate import FrameResult, average_precision, match_frame, scored_frames


def frame_results(checkpoint: Path, roots: list[str], cache: Path | None) -> list[FrameResult]:
    """The detector's FrameResult on every usable frame of the datasets, in order."""
    key = hashlib.sha1(json.dumps([str(checkpoint.resolve()), checkpoint.stat().st_size,
                                   roots]).encode()).hexdigest()[:16]
    path = cache / f"{checkpoint.stem}-{key}.pkl" if cache else None
    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    det = Detector.load(checkpoint, device="cpu")
    results = [r for *_, r in scored_frames(det, roots, 100, None)]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, pickle.dumps(results))
    return results


def matched(results: list[FrameResult], iou: float = 0.5
            ) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Per frame: its counted detections' scores and whether each is a match, and the
    robots to find in it (hard ones left out), as AP counts them (evaluate.compute_metrics)."""
    scores, tps = [], []
    for r in results:
        s, tp = match_frame(r, iou)
        scores.append(np.asarray(s, np.float64))
        tps.append(np.asarray(tp, bool))
    n_gt = np.array([int((~r.gt_hard).sum()) for r in results])
    return scores, tps, n_gt


def ap_of(parts: tuple[list[np.ndarray], list[np.ndarray], np.ndarray], idx: np.ndarray
          ) -> float:
    """AP@0.5 of the frames idx (with repeats) as one pooled ranking."""
    scores, tps, n_gt = parts
    s = np.concatenate([scores[i] for i in idx]) if len(idx) else np.zeros(0)
    t = np.concatenate([tps[i] for i in idx]) if len(idx) else np.zeros(0, bool)
    return average_precision(s, t, int(n_gt[idx].sum()))


def compare(a: list[list[FrameResult]], b: list[list[FrameResult]], resamples: int,
            seed: int = 0) -> dict[str, dict[str, float]]:
    """a, b: per set, each detector's frame results on the same frames. Returns, per set and
    for the pool ("pooled"), both APs, their 95 % intervals and the difference's."""
    if [len(x) for x in a] != [len(x) for x in b]:
        raise ValueError("the two detectors were not run on the same frames")
    rng = np.random.default_rng(seed)
    offsets = np.cumsum([0] + [len(x) for x in a])
    pa, pb = matched([r for x in a for r in x]), matched([r for x in b for r in x])
    groups = {f"set {k}": [np.arange(offsets[k], offsets[k + 1])] for k in range(len(a))}
    if len(a) > 1:
        groups["pooled"] = [np.arange(offsets[k], offsets[k + 1]) for k in range(len(a))]
    out = {}
    for name, strata in groups.items():
        full = np.concatenate(strata)
        draws = np.empty((resamples, 2))
        for j in range(resamples):
            idx = np.concatenate([rng.choice(s, len(s)) for s in strata])
            draws[j] = ap_of(pa, idx), ap_of(pb, idx)
        d = draws[:, 1] - draws[:, 0]
        lo, hi = np.percentile(draws, [2.5, 97.5], axis=0)
        out[name] = {"frames": int(len(full)), "ap_a": ap_of(pa, full), "ap_b": ap_of(pb, full),
                     "ap_a_lo": float(lo[0]), "ap_a_hi": float(hi[0]),
                     "ap_b_lo": float(lo[1]), "ap_b_hi": float(hi[1]),
                     "diff": ap_of(pb, full) - ap_of(pa, full),
                     "diff_lo": float(np.percentile(d, 2.5)),
                     "diff_hi": float(np.percentile(d, 97.5)),
                     "p_b_better": float(np.mean(d > 0))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=Path, required=True)
    ap.add_argument("--set", action="append", required=True, dest="set_names")
    ap.add_argument("--checkpoint", type=Path, action="append", required=True)
    ap.add_argument("--names", nargs=2)
    ap.add_argument("--cache", type=Path)
    ap.add_argument("--resamples", type=int, default=2000)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if len(args.checkpoint) != 2:
        ap.error("two --checkpoint: A (the one to beat), then B")
    sets = json.loads(args.sets.read_text())
    for n in args.set_names:
        if not isinstance(sets.get(n), list):
            ap.error(f"--set {n!r}: not a list of datasets in {args.sets}")
    names = args.names or [c.stem for c in args.checkpoint]
    runs = [[frame_results(c, sets[n], args.cache) for n in args.set_names]
            for c in args.checkpoint]
    out = compare(runs[0], runs[1], args.resamples)
    labels = {f"set {k}": n for k, n in enumerate(args.set_names)} | {"pooled": "pooled"}
    for k, v in out.items():
        print(f"{labels[k]} ({v['frames']} frames): {names[0]} {v['ap_a']:.3f} "
              f"[{v['ap_a_lo']:.3f}, {v['ap_a_hi']:.3f}], {names[1]} {v['ap_b']:.3f} "
              f"[{v['ap_b_lo']:.3f}, {v['ap_b_hi']:.3f}]; {names[1]} - {names[0]} "
              f"{v['diff']:+.3f} [{v['diff_lo']:+.3f}, {v['diff_hi']:+.3f}], better in "
              f"{100 * v['p_b_better']:.0f} % of {args.resamples} resamples")
    if args.json:
        doc = {"sets": args.set_names, "checkpoints": [str(c) for c in args.checkpoint],
               "names": names, "resamples": args.resamples,
               "results": {labels[k]: v for k, v in out.items()}}
        write_atomic(args.json, json.dumps(doc, indent=1).encode())


if __name__ == "__main__":
    main()
