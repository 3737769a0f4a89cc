"""Detector evaluation on a labelled dataset: AP, recall, pose and heading errors, latency.

Matching rules (what every figure below counts):
- a detection matches a robot when their oriented 3D IoU reaches the threshold *and* its
  heading is within 90 degrees of the truth: a robot facing backwards is an error, never a
  match, although its IoU is that of a correct box;
- robots with fewer than ``min_points`` cloud points inside their box are "hard": a detection
  on one is neither a true nor a false positive, and missing one is no miss (their count is
  reported); frames labelled ``no_robot`` have no robot to find.
AP is the area under the interpolated precision-recall curve (all points, VOC 2010+), over
all detections of all frames ranked by score.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from robocal.geometry.boxes import box_from_T, box_iou_3d, points_in_box, yaw_error
from robocal.model.dataset import Dataset, Sample

if TYPE_CHECKING:  # imported where used: evaluating the detector alone needs no fitter
    from robocal.model.detector import Detection
    from robocal.model.refine import PoseFitter

FLIP_DEG = 90.0


def average_precision(scores: np.ndarray, is_tp: np.ndarray, n_gt: int) -> float:
    """Area under the interpolated precision-recall curve.

    scores, is_tp: (D,) every counted detection (hard ones left out), n_gt: robots to find.
    """
    if n_gt == 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores), kind="stable")
    tp = np.asarray(is_tp, dtype=np.float64)[order]
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    recall = ctp / n_gt
    precision = ctp / np.maximum(ctp + cfp, 1e-12)
    r = np.concatenate([[0.0], recall, [recall[-1] if len(recall) else 0.0]])
    p = np.concatenate([[1.0], precision, [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]  # precision envelope
    return float(np.sum((r[1:] - r[:-1]) * p[1:]))


@dataclass
class FrameResult:
    """One frame's detections and truth, in the upright frame."""

    boxes: np.ndarray  # (D,7) detections, best first
    scores: np.ndarray  # (D,)
    gt: np.ndarray  # (G,7)
    gt_hard: np.ndarray  # (G,) bool
    latency_ms: float = 0.0


def match_frame(fr: FrameResult, iou_thr: float) -> tuple[list[float], list[bool]]:
    """Greedy by score: each detection takes the best unmatched robot it matches.

    Returns the (score, is_tp) of every counted detection (those on hard robots dropped).
    """
    taken = np.zeros(len(fr.gt), dtype=bool)
    scores, tps = [], []
    for box, score in zip(fr.boxes, fr.scores, strict=True):
        best, best_iou = -1, iou_thr
        hard_hit = False
        for g, gt in enumerate(fr.gt):
            iou = box_iou_3d(box, gt)
            if iou < iou_thr or np.degrees(yaw_error(box[6], gt[6])) > FLIP_DEG:
                continue
            if fr.gt_hard[g]:
                hard_hit = True
            elif not taken[g] and iou >= best_iou:
                best, best_iou = g, iou
        if best >= 0:
            taken[best] = True
            scores.append(float(score))
            tps.append(True)
        elif not hard_hit:
            scores.append(float(score))
            tps.append(False)
    return scores, tps


@dataclass
class Metrics:
    frames: int
    robot_frames: int  # frames with a robot to find (not hard)
    hard_robots: int
    empty_frames: int  # frames labelled no_robot
    ap25: float
    ap50: float
    top1_recall: float  # robot frames whose best detection matches at IoU 0.25
    pos_err_median_m: float  # base position, over top-1 detections within IoU 0.25 (any heading)
    pos_err_p90_m: float
    yaw_err_median_deg: float  # over the same detections, full circle
    yaw_err_p90_deg: float
    flip_rate: float  # of those detections, the share more than 90 degrees off
    size_err_mean_m: list[float] = field(default_factory=list)  # |l|, |w|, |h| errors
    fp_rate_empty: float = 0.0  # empty frames with a detection of score >= 0.5
    fp_empty_frames: int = 0  # how many
    latency_ms_median: float = 0.0
    latency_ms_p90: float = 0.0

    def table(self) -> str:
        """Markdown rows; n/a where the set has nothing to measure (no robots, no empties)."""
        def f(v: float, spec: str, scale: float = 1.0) -> str:
            return "n/a" if not np.isfinite(v) else f"{scale * v:{spec}}"

        pos = f"{f(self.pos_err_median_m, '.1f', 100)} cm / {f(self.pos_err_p90_m, '.1f', 100)} cm"
        rows = [
            ("frames (robot / hard / empty)",
             f"{self.frames} ({self.robot_frames} / {self.hard_robots} / {self.empty_frames})"),
            ("AP@0.25", f(self.ap25, ".3f")), ("AP@0.5", f(self.ap50, ".3f")),
            ("top-1 recall @0.25", f(self.top1_recall, ".3f")),
            ("base position error median / p90", pos),
            ("yaw error median", f"{f(self.yaw_err_median_deg, '.2f')} deg"),
            ("heading flips (of matches)", f"{f(self.flip_rate, '.2f', 100)} %"),
            ("size error mean (l, w, h)",
             ", ".join(f(e, ".1f", 100) for e in self.size_err_mean_m) + " cm"),
            ("empty frames with a detection >= 0.5",
             f"{f(self.fp_rate_empty, '.2f', 100)} % ({self.fp_empty_frames} of "
             f"{self.empty_frames})"),
            ("latency per frame median / p90",
             f"{f(self.latency_ms_median, '.0f')} ms / {f(self.latency_ms_p90, '.0f')} ms"),
        ]
        w = max(len(k) for k, _ in rows)
        return "\n".join(f"| {k:<{w}} | {v} |" for k, v in rows)


def compute_metrics(results: list[FrameResult], center_base: np.ndarray) -> Metrics:
    aps = {}
    n_gt = int(sum((~r.gt_hard).sum() for r in results))
    for thr in (0.25, 0.5):
        all_s, all_tp = [], []
        for r in results:
            s, tp = match_frame(r, thr)
            all_s += s
            all_tp += tp
        aps[thr] = average_precision(np.array(all_s), np.array(all_tp, dtype=bool), n_gt)

    pos, yaw, size, hits = [], [], [], 0
    robot_frames = empty = 0
    fp_empty = 0
    for r in results:
        easy = np.flatnonzero(~r.gt_hard)
        if len(r.gt) == 0:
            empty += 1
            fp_empty += bool(len(r.scores) and r.scores.max() >= 0.5)
            continue
        if len(easy) == 0:
            continue
        robot_frames += 1
        if len(r.boxes) == 0:
            continue
        top = r.boxes[0]
        ious = np.array([box_iou_3d(top, r.gt[g]) for g in easy])
        g = easy[int(np.argmax(ious))]
        if ious.max() < 0.25:
            continue
        gt = r.gt[g]
        err = float(np.degrees(yaw_error(top[6], gt[6])))
        hits += err <= FLIP_DEG
        # Base position: the box centre moved back along the box's own heading.
        def base_xy(b: np.ndarray) -> np.ndarray:
            c, s = np.cos(b[6]), np.sin(b[6])
            off = np.array([c * center_base[0] - s * center_base[1],
                            s * center_base[0] + c * center_base[1], center_base[2]])
            return b[:3] - off

        pos.append(float(np.linalg.norm(base_xy(top) - base_xy(gt))))
        yaw.append(err)
        size.append(np.abs(top[3:6] - gt[3:6]))
    lat = np.array([r.latency_ms for r in results])
    nan = float("nan")
    return Metrics(
        frames=len(results), robot_frames=robot_frames,
        hard_robots=int(sum(r.gt_hard.sum() for r in results)), empty_frames=empty,
        ap25=aps[0.25], ap50=aps[0.5], top1_recall=hits / robot_frames if robot_frames else nan,
        pos_err_median_m=float(np.median(pos)) if pos else nan,
        pos_err_p90_m=float(np.percentile(pos, 90)) if pos else nan,
        yaw_err_median_deg=float(np.median(yaw)) if yaw else nan,
        yaw_err_p90_deg=float(np.percentile(yaw, 90)) if yaw else nan,
        flip_rate=float(np.mean(np.array(yaw) > FLIP_DEG)) if yaw else nan,
        size_err_mean_m=np.mean(size, axis=0).tolist() if size else [nan] * 3,
        fp_rate_empty=fp_empty / empty if empty else nan, fp_empty_frames=fp_empty,
        latency_ms_median=float(np.median(lat)) if len(lat) else nan,
        latency_ms_p90=float(np.percentile(lat, 90)) if len(lat) else nan,
    )


DataRoots = str | Path | Sequence[str | Path]


def _datasets(data: DataRoots) -> list[Dataset]:
    """One dataset or several: several are pooled (one ranking for AP, one set of errors), so
    a held-out set may span lenses and sensors, one dataset each."""
    roots = [data] if isinstance(data, str | Path) else list(data)
    if not roots:
        raise ValueError("no dataset to evaluate")
    return [Dataset(r) for r in roots]


def scored_frames(det, data: DataRoots, min_points: int, limit: int | None, progress=None):
    """Each usable frame's label, upright sample, detections and detector FrameResult, over
    one dataset or several (pooled, as evaluate pools them). What a benchmark that scores the
    detector's frames its own way starts from.

    limit: at most this many frames of each dataset."""
    for ds in _datasets(data):
        yield from scored_dataset(det, ds, min_points, limit, progress)


def frame_result(sample: Sample, dets: list[Detection], min_points: int,
                 latency_ms: float = 0.0) -> FrameResult:
    """The detector's FrameResult for one frame: its detections against the sample's boxes,
    a box with fewer than ``min_points`` of the sample's points in it counted as hard."""
    hard = np.array([points_in_box(sample.points, b).sum() < min_points
                     for b in sample.boxes], dtype=bool)
    return FrameResult(boxes=np.array([d.box for d in dets]).reshape(-1, 7),
                       scores=np.array([d.score for d in dets]), gt=sample.boxes,
                       gt_hard=hard, latency_ms=latency_ms)


def scored_dataset(det, ds: Dataset, min_points: int, limit: int | None, progress=None):
    for fid in ds.ids[:limit] if limit else ds.ids:
        label = ds.label(fid)
        if label is None or not label.usable:
            continue
        frame = ds.frame(fid)
        # timed as the server runs it: depth -> points -> upright frame -> detect
        t0 = time.perf_counter()
        sample = ds.sample(fid, frame=frame, label=label)
        dets = det.detect(sample.points)
        latency = 1000 * (time.perf_counter() - t0)
        yield label, sample, dets, frame_result(sample, dets, min_points, latency)
        if progress:
            progress(1)


def evaluate(data: DataRoots, checkpoint: str | Path | None = None, device: str = "auto",
             min_points: int = 100, limit: int | None = None, progress=None) -> Metrics:
    """Run the detector over every usable frame of a dataset (or several, pooled); score it."""
    from robocal.model.detector import Detector

    det = Detector.load(checkpoint, device=device)
    results = [r for *_, r in scored_frames(det, data, min_points, limit, progress)]
    return compute_metrics(results, det.profile.box_center_base)


def write_fit_json(ev: FitEvaluation, path: str | Path, **context) -> None:
    """Both columns of a FitEvaluation, as write_json writes one."""
    from robocal.model.dataset import write_atomic

    # The detector's metrics at the top level, as write_json writes them (earlier files and
    # their readers stay valid); what verification adds beside them.
    doc = {**context, **json_safe(asdict(ev.detector)), "joints": ev.joints,
           "verified": json_safe(asdict(ev.verified)),
           "fit_ms_median": json_safe(ev.fit_ms_median), "fit_ms_p90": json_safe(ev.fit_ms_p90),
           "fp_verified_frames": ev.fp_verified_frames}
    write_atomic(Path(path), json.dumps(doc, indent=2, allow_nan=False).encode())


def json_safe(v):
    """NaN (nothing to measure) is not JSON: null, in nested dicts and lists too."""
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list):
        return [json_safe(x) for x in v]
    return None if isinstance(v, float) and not np.isfinite(v) else v


def write_json(metrics: Metrics, path: str | Path, **context) -> None:
    from robocal.model.dataset import write_atomic

    doc = {k: json_safe(v) for k, v in {**context, **asdict(metrics)}.items()}
    write_atomic(Path(path), json.dumps(doc, indent=2, allow_nan=False).encode())


@dataclass
class FitEvaluation:
    """The detector alone and after refinement + verification, on the same frames."""

    detector: Metrics
    verified: Metrics  # verified detections only, at their refined poses
    fit_ms_median: float
    fit_ms_p90: float
    fp_verified_frames: int  # empty frames with any verified detection
    joints: bool  # whether the arm's joint positions were given to the fit
    # Per frame, for pooling evaluations (pool_fit): detector and verified results, fit times.
    raw_results: list[FrameResult] = field(default_factory=list, repr=False)
    verified_results: list[FrameResult] = field(default_factory=list, repr=False)
    fit_ms: list[float] = field(default_factory=list, repr=False)

    def table(self) -> str:
        d, v = self.detector, self.verified

        def f(x: float, spec: str, scale: float = 1.0) -> str:
            return "n/a" if not np.isfinite(x) else f"{scale * x:{spec}}"

        rows = [
            ("AP@0.25", f(d.ap25, ".3f"), f(v.ap25, ".3f")),
            ("AP@0.5", f(d.ap50, ".3f"), f(v.ap50, ".3f")),
            ("top-1 recall @0.25", f(d.top1_recall, ".3f"), f(v.top1_recall, ".3f")),
            ("base position median / p90",
             f"{f(d.pos_err_median_m, '.1f', 100)} / {f(d.pos_err_p90_m, '.1f', 100)} cm",
             f"{f(v.pos_err_median_m, '.1f', 100)} / {f(v.pos_err_p90_m, '.1f', 100)} cm"),
            ("yaw median / p90", f"{f(d.yaw_err_median_deg, '.2f')} / "
             f"{f(d.yaw_err_p90_deg, '.2f')} deg",
             f"{f(v.yaw_err_median_deg, '.2f')} / {f(v.yaw_err_p90_deg, '.2f')} deg"),
            ("heading flips", f"{f(d.flip_rate, '.2f', 100)} %", f"{f(v.flip_rate, '.2f', 100)} %"),
            ("false positives on empty frames",
             f"{f(d.fp_rate_empty, '.2f', 100)} % ({d.fp_empty_frames} of {d.empty_frames}, "
             "score >= 0.5)",
             f"{f(self.fp_verified_frames / max(d.empty_frames, 1), '.2f', 100)} % "
             f"({self.fp_verified_frames} of {d.empty_frames}, verified)"),
            ("refine + verify per frame median / p90", "",
             f"{f(self.fit_ms_median, '.1f')} / {f(self.fit_ms_p90, '.1f')} ms"),
        ]
        head = f"| metric | detector | after refinement + verification (joints {'sent' if self.joints else 'not sent'}) |\n| --- | --- | --- |"  # noqa: E501
        return head + "\n" + "\n".join(f"| {a} | {b} | {c} |" for a, b, c in rows)


def evaluate_fit(data: DataRoots, checkpoint: str | Path | None = None, device: str = "auto",
                 min_points: int = 100, limit: int | None = None, progress=None,
                 joints: bool = False, top_k: int = 3) -> FitEvaluation:
    """Detector, then PoseFitter (model/refine.py) on its ``top_k`` detections of each frame.

    ``joints``: give the fit the arm's joint positions the frame was rendered with (a label's
    ``extra["joints"]``, what a client sends as ``joints``); otherwise the arm is unknown.
    """
    from robocal.model.detector import Detector
    from robocal.model.refine import PoseFitter

    det = Detector.load(checkpoint, device=device)
    prof = det.profile
    fitter = PoseFitter.for_profile(prof)
    raw, ver, fit_ms = [], [], []
    fp_verified = 0
    for label, sample, dets, res in scored_frames(det, data, min_points, limit, progress):
        q = label.extra.get("joints") if joints else None
        t0 = time.perf_counter()
        kept = verified_result(fitter, prof.box_center_base, sample, dets, res, q, top_k)
        fit_ms.append(1000 * (time.perf_counter() - t0))
        fp_verified += bool(len(sample.boxes) == 0 and len(kept.boxes))
        raw.append(res)
        ver.append(kept)
    return _fit_evaluation(raw, ver, fit_ms, fp_verified, joints, prof.box_center_base)


def verified_result(fitter: PoseFitter, center_base: np.ndarray, sample: Sample,
                    dets: list[Detection], res: FrameResult, joints: dict[str, float] | None,
                    top_k: int) -> FrameResult:
    """The frame's detections that refinement + verification keep (``fitter`` on the best
    ``top_k``), at their refined poses, against the same
    truth as the detector's FrameResult ``res``."""
    fits = [fitter.fit(sample.points, d.T_upright_base, joints) for d in dets[:top_k]]
    kept = [(d, f) for d, f in zip(dets, fits, strict=False) if f.verified]
    return FrameResult(
        boxes=np.array([box_from_T(f.T_upright_base, center_base, d.box[3:6])
                        for d, f in kept]).reshape(-1, 7),
        scores=np.array([d.score for d, _ in kept]), gt=sample.boxes, gt_hard=res.gt_hard)


def _fit_evaluation(raw: list[FrameResult], ver: list[FrameResult], fit_ms: list[float],
                    fp_verified: int, joints: bool, center_base: np.ndarray) -> FitEvaluation:
    nan = float("nan")
    return FitEvaluation(detector=compute_metrics(raw, center_base),
                         verified=compute_metrics(ver, center_base),
                         fit_ms_median=float(np.median(fit_ms)) if fit_ms else nan,
                         fit_ms_p90=float(np.percentile(fit_ms, 90)) if fit_ms else nan,
                         fp_verified_frames=fp_verified, joints=joints, raw_results=raw,
                         verified_results=ver, fit_ms=fit_ms)


def pool_fit(evs: Sequence[FitEvaluation], center_base: np.ndarray) -> FitEvaluation:
    """Several evaluations as one: one ranking for AP over all their frames (as evaluating
    their datasets together would give, without running the detector again)."""
    if not evs or len({e.joints for e in evs}) != 1:
        raise ValueError("pool_fit needs evaluations, all with joints or all without")
    return _fit_evaluation([r for e in evs for r in e.raw_results],
                           [r for e in evs for r in e.verified_results],
                           [t for e in evs for t in e.fit_ms],
                           sum(e.fp_verified_frames for e in evs), evs[0].joints, center_base)
