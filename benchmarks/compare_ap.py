"""Two detectors on the same held-out frames: AP@0.5 with a paired bootstrap over scenes.

    python benchmarks/compare_ap.py --sets docs/eval/heldout-sets.json \
        --set "randomised held-out: synth-3, 4 lenses (seeds 9701-9704)" \
        --set "composited real backgrounds (held-out frames, seed 9705)" \
        --checkpoint model/weights/husky_iiwa-v5.pt --checkpoint CANDIDATE.pt \
        [--names v5 H] [--cache DIR] [--resamples 2000] [--by scene|frame] [--json OUT]

Each ``--set`` (a list of datasets in ``sets.json``, as eval_heldout reads it) is scored on
its own, and all of them pooled into one ranking (the issue's set is the randomised sets and
the composites pooled). A resample draws each set's units with replacement, as many as it
has (stratified, so the pool keeps its mixture), the same units for both detectors, and the
difference B - A is taken on each. It prints each AP, its 95 % interval, and the interval
and share of resamples with B > A for the difference.

The unit (``--by scene``, the default) is what frames share: a synthetic sequence (one
room, one arm motion, 10 frames) or a real background frame with its composites'
placements, drawn whole, since such frames are not independent. ``--by frame`` resamples
frame by frame: on the model card's comparisons its intervals are up to 1.7 times narrower
for an AP and up to 1.4 times for a difference. Why any of this: the composites hold 177
robots a draw, and one draw's AP moves by a few hundredths from the next
(docs/model-card.md, "How far one held-out draw decides"); a rule judged on one draw needs
the interval beside it. ``--cache`` keeps each detector's per-frame results (one pickle per
checkpoint and set, keyed by the checkpoint's bytes and the set's paths), so that a second
comparison does not run a detector again.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
from pathlib import Path

import numpy as np

from robocal.model.dataset import Dataset, write_atomic
from robocal.model.detector import Detector
from robocal.model.evaluate import FrameResult, average_precision, match_frame, scored_frames


def frame_results(checkpoint: Path, roots: list[str], cache: Path | None) -> list[FrameResult]:
    """The detector's FrameResult on every usable frame of the datasets, in order."""
    # Keyed by the weights' bytes, not their path: model/weights/husky_iiwa.pt is whichever
    # version ships, and two versions' files may be the same size.
    weights = hashlib.sha1(checkpoint.read_bytes()).hexdigest()
    key = hashlib.sha1(json.dumps([weights, roots]).encode()).hexdigest()[:16]
    path = cache / f"{checkpoint.stem}-{key}.pkl" if cache else None
    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    det = Detector.load(checkpoint, device="cpu")
    results = [r for *_, r in scored_frames(det, roots, 100, None)]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, pickle.dumps(results))
    return results


def scene_keys(roots: list[str]) -> list[str]:
    """Each usable frame's scene, in frame_results' order: for a composite its real frame
    (file and index, from its label), else its sequence; what --by scene resamples whole."""
    keys = []
    for root in roots:
        ds = Dataset(root)
        for fid in ds.ids:
            label = ds.label(fid)
            if label is None or not label.usable:
                continue
            if "real_file" in label.extra and "frame_index" in label.extra:
                keys.append(f"{label.extra['real_file']}:{label.extra['frame_index']}")
            else:
                keys.append(f"{root}:{ds.frame(fid).sequence}")
    return keys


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
            seed: int = 0, keys: list[list[str]] | None = None
            ) -> dict[str, dict[str, float]]:
    """a, b: per set, each detector's frame results on the same frames; keys: per set, each
    frame's scene (scene_keys), resampled whole (None: each frame its own). Returns, per set
    and for the pool ("pooled"), both APs, their 95 % intervals and the difference's."""
    if [len(x) for x in a] != [len(x) for x in b]:
        raise ValueError("the two detectors were not run on the same frames")
    if keys is not None and [len(k) for k in keys] != [len(x) for x in a]:
        raise ValueError("one scene key per frame of each set")
    rng = np.random.default_rng(seed)
    offsets = np.cumsum([0] + [len(x) for x in a])
    pa, pb = matched([r for x in a for r in x]), matched([r for x in b for r in x])
    # Each set's units: arrays of frame indices (into the pooled lists) drawn together.
    units = []
    for k in range(len(a)):
        frames = np.arange(offsets[k], offsets[k + 1])
        if keys is None:
            units.append([frames[i:i + 1] for i in range(len(frames))])
        else:
            by: dict[str, list[int]] = {}
            for i, key in zip(frames, keys[k], strict=True):
                by.setdefault(key, []).append(int(i))
            units.append([np.array(v) for v in by.values()])
    groups = {f"set {k}": [units[k]] for k in range(len(a))}
    if len(a) > 1:
        groups["pooled"] = units
    out = {}
    for name, strata in groups.items():
        full = np.concatenate([u for s in strata for u in s])
        draws = np.empty((resamples, 2))
        for j in range(resamples):
            idx = np.concatenate([s[i] for s in strata for i in rng.integers(len(s), size=len(s))])
            draws[j] = ap_of(pa, idx), ap_of(pb, idx)
        d = draws[:, 1] - draws[:, 0]
        lo, hi = np.percentile(draws, [2.5, 97.5], axis=0)
        out[name] = {"frames": int(len(full)), "units": sum(len(s) for s in strata),
                     "ap_a": ap_of(pa, full), "ap_b": ap_of(pb, full),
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
    ap.add_argument("--by", choices=("scene", "frame"), default="scene",
                    help="the unit resampled (default: a sequence or a real background frame)")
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
    keys = [scene_keys(sets[n]) for n in args.set_names] if args.by == "scene" else None
    out = compare(runs[0], runs[1], args.resamples, keys=keys)
    labels = {f"set {k}": n for k, n in enumerate(args.set_names)} | {"pooled": "pooled"}
    for k, v in out.items():
        print(f"{labels[k]} ({v['frames']} frames, {v['units']} {args.by}s): "
              f"{names[0]} {v['ap_a']:.3f} "
              f"[{v['ap_a_lo']:.3f}, {v['ap_a_hi']:.3f}], {names[1]} {v['ap_b']:.3f} "
              f"[{v['ap_b_lo']:.3f}, {v['ap_b_hi']:.3f}]; {names[1]} - {names[0]} "
              f"{v['diff']:+.3f} [{v['diff_lo']:+.3f}, {v['diff_hi']:+.3f}], better in "
              f"{100 * v['p_b_better']:.0f} % of {args.resamples} resamples")
    if args.json:
        doc = {"sets": args.set_names, "checkpoints": [str(c) for c in args.checkpoint],
               "names": names, "resamples": args.resamples, "by": args.by,
               "results": {labels[k]: v for k, v in out.items()}}
        write_atomic(args.json, json.dumps(doc, indent=1).encode())


if __name__ == "__main__":
    main()
