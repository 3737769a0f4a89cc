"""Inference: upright clouds in, the robot's boxes and base poses out.

    det = Detector.load()                     # model/weights/husky_iiwa.pt
    for d in det.detect(points):              # points: (N,3) float32, upright frame
        d.score, d.box, d.T_upright_base      # best first

``detect`` also takes a list of clouds and runs them as one batch. Each cloud is subsampled to
the config's ``infer_points`` with an RNG seeded afresh per cloud, so the same cloud always
gives the same answer. Proposals below ``score_threshold`` are dropped, the rest go through
oriented NMS (robocal.geometry.boxes.nms). A network with a second stage (``cfg.roi``) then
judges and refines the best of them on the whole cloud (model/votenet.py), and NMS runs again.

The Detector runs a copy of the network with each BatchNorm folded into the layer before it
(``fold_batchnorm``): the same outputs to float rounding, less work per frame.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, overload

import numpy as np
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from robocal.errors import UsageError
from robocal.geometry.boxes import T_from_box, nms
from robocal.model.augment import subsample
from robocal.model.checkpoint import load_checkpoint, pick_device
from robocal.model.profiles import RobotProfile
from robocal.model.votenet import VoteNet, VoteNetConfig

DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "husky_iiwa.pt"


def fold_batchnorm(model: VoteNet) -> VoteNet:
    """An inference copy of ``model``: every BatchNorm that follows a convolution or linear
    layer in a Sequential (all of VoteNet's do: shared_mlp, the heads' fc) folded into it.

    In eval mode BN is the affine map gamma (y - mean) / sqrt(var + eps) + beta of the
    layer's output y = W x, so W and the bias absorb it: the same outputs to float rounding
    (tests/test_votenet.py compares with the unfolded network), one pass over each feature
    map fewer (5 to 9 % of a CPU frame's time, docs/benchmarks.md). A copy, so that a
    caller's network (a training run's, say) keeps its BatchNorms and can still train.
    What it assumes, as VoteNet's layers are: each BN normalises its layer's output channels
    (a Linear's BatchNorm1d sees (B, C) input), and no layer so folded is also called on its
    own, outside its Sequential.
    """
    model = copy.deepcopy(model).eval()
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        for i in range(len(seq) - 1):
            layer, bn = seq[i], seq[i + 1]
            if isinstance(layer, nn.Conv1d | nn.Conv2d) and \
                    isinstance(bn, nn.BatchNorm1d | nn.BatchNorm2d):
                seq[i], seq[i + 1] = fuse_conv_bn_eval(layer, bn), nn.Identity()
            elif isinstance(layer, nn.Linear) and isinstance(bn, nn.BatchNorm1d):
                seq[i], seq[i + 1] = fuse_linear_bn_eval(layer, bn), nn.Identity()
    left = [n for n, m in model.named_modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if left:  # a new layer pattern: fold it too rather than run half-folded networks
        raise RuntimeError(f"BatchNorm not after a conv or linear layer: {left}")
    return model


@dataclass
class Detection:
    # objectness, softmax probability; with a second stage, its probability (times the first
    # stage's, cfg.roi_score "product")
    score: float
    box: np.ndarray  # (7,) [cx, cy, cz, l, w, h, yaw], upright frame
    T_upright_base: np.ndarray  # (4,4) the robot's base pose in the upright frame


class Detector:
    def __init__(self, model: VoteNet, profile: RobotProfile, device: str = "auto",
                 meta: dict[str, Any] | None = None) -> None:
        self.device = pick_device(device)
        self.model = fold_batchnorm(model).to(self.device)
        self.profile = profile
        self.meta = meta or {}

    @property
    def cfg(self) -> VoteNetConfig:
        return self.model.cfg

    @classmethod
    def load(cls, checkpoint: str | Path | None = None, device: str = "auto") -> Detector:
        """A checkpoint written by model.train (None: the shipped default weights).

        UsageError (one line) for a missing file or one that is not a detector checkpoint.
        """
        path = Path(checkpoint) if checkpoint is not None else DEFAULT_WEIGHTS
        if checkpoint is None and not path.exists():
            raise UsageError(f"detector checkpoint not found: {path} (no default weights "
                             "shipped yet: train one with robocal train)")
        dev = pick_device(device)
        model, ckpt = load_checkpoint(path, dev)
        try:
            profile = RobotProfile.from_dict(ckpt["profile"])
        except ValueError as e:
            raise UsageError(f"{path}: {e}") from e
        return cls(model, profile, str(dev), ckpt.get("meta"))

    @overload
    def detect(self, points: np.ndarray) -> list[Detection]: ...
    @overload
    def detect(self, points: Sequence[np.ndarray]) -> list[list[Detection]]: ...

    def detect(self, points: np.ndarray | Sequence[np.ndarray]
               ) -> list[Detection] | list[list[Detection]]:
        """(N,3) cloud -> its detections; a list of clouds -> a list of them (one batch)."""
        single = isinstance(points, np.ndarray) and points.ndim == 2
        clouds = [np.asarray(c, np.float32).reshape(-1, 3) for c in
                  ([points] if single else list(points))]
        finite = [c[np.isfinite(c).all(axis=1)] for c in clouds]
        results = []
        for cloud, (first, floor) in zip(finite, self.first_stage(finite), strict=True):
            if self.model.roi is not None and first:
                first = self.second_stage(cloud, floor, first)
            results.append(first)
        return results[0] if single else results

    def first_stage(self, clouds: Sequence[np.ndarray]) -> list[tuple[list[Detection], float]]:
        """Finite (N,3) clouds -> each one's first-stage detections (vote clusters, NMS) and
        its floor z, as one batch. An empty cloud: no detections, floor 0."""
        results: list[tuple[list[Detection], float]] = [([], 0.0) for _ in clouds]
        todo = [i for i, c in enumerate(clouds) if len(c) > 0]  # an empty cloud: no robot
        if todo:
            # Without infer_points (the paper tests whole clouds) pad to the largest cloud
            # with repeats of each cloud's own points.
            n = self.cfg.infer_points or max(len(clouds[i]) for i in todo)
            # A generator seeded afresh per cloud: the same cloud always gives the same answer.
            seed = self.cfg.infer_seed
            xyz = np.stack([subsample(clouds[i], n, np.random.default_rng(seed))
                            for i in todo])  # (B,n,3)
            with torch.inference_mode():
                out = self.model(torch.from_numpy(xyz).to(self.device))
                boxes, scores = self.model.decode(out)  # (B,P,7), (B,P)
            boxes_np = boxes.double().cpu().numpy()
            scores_np = scores.double().cpu().numpy()
            floors = out["floor"].double().cpu().numpy()
            for b, i in enumerate(todo):
                results[i] = (self._postprocess(boxes_np[b], scores_np[b]), float(floors[b]))
        return results

    def second_stage(self, points: np.ndarray, floor: float,
                     first: list[Detection]) -> list[Detection]:
        """The best roi_proposals first-stage detections, judged and refined on the whole
        cloud (N,3) (not the subsample: a far robot keeps all its points), NMS again."""
        first = first[: self.cfg.roi_proposals]
        boxes = torch.tensor(np.stack([d.box for d in first]), dtype=torch.float32,
                             device=self.device)
        scores = torch.tensor([d.score for d in first], dtype=torch.float32,
                              device=self.device)
        xyz = torch.from_numpy(np.ascontiguousarray(points, np.float32)).to(self.device)
        gen = torch.Generator(device=self.device).manual_seed(self.cfg.infer_seed)
        with torch.inference_mode():
            boxes, scores = self.model.refine(xyz[None], torch.tensor([floor], device=self.device),
                                              boxes, scores, gen)
        return self._postprocess(boxes.double().cpu().numpy(), scores.double().cpu().numpy())

    def _postprocess(self, boxes: np.ndarray, scores: np.ndarray) -> list[Detection]:
        """(P,7), (P,) -> detections above the threshold after NMS, best first."""
        keep = np.flatnonzero(scores >= self.cfg.score_threshold)
        keep = keep[np.argsort(-scores[keep], kind="stable")][: self.cfg.nms_pre_max]
        if len(keep) == 0:
            return []
        boxes, scores = boxes[keep], scores[keep]
        boxes[:, 3:6] = np.maximum(boxes[:, 3:6], 1e-3)  # an untrained head can go negative
        kept = nms(boxes, scores, self.cfg.nms_iou)
        center_base = self.profile.box_center_base
        return [Detection(score=float(scores[k]), box=boxes[k].copy(),
                          T_upright_base=T_from_box(boxes[k], center_base)) for k in kept]
