"""Train the second stage (model/votenet.py, ``RoiHead``) on crops of a trained first stage.

    from robocal.model.roi_train import build_crops, train_roi
    build_crops(["data/a", "data/real-neg"], "weights.pt", "crops/", passes=[1, 4])
    train_roi(["crops/"], "weights.pt", "runs/roi", time_budget_min=30)

The first stage is frozen: its proposals do not change while the second stage learns, so they
are computed once. ``build_crops`` runs the first stage over every usable frame of each
dataset (augmented as training augments, ``passes`` times), keeps its best
``roi_proposals`` boxes after NMS plus, on robot frames, true boxes jittered (some turned
around: the second stage must learn to correct a flipped heading it sees seldom otherwise),
and stores each box's crop (``roi_crop``) with its label: 1 within ``pos_dist`` of a true
centre, 0 beyond ``neg_dist`` of all (every box of a robot-free frame), -1 between. One
``.npz`` per dataset, written atomically; an existing one is kept (a rerun goes on).

``train_roi`` trains the head on those crops (Adam, a time budget, lr / 10 at 70 % and 90 %),
validating on a fixed twentieth of the frames, and writes the first stage's checkpoint with
the head added and ``cfg.roi`` on: ``last.pt`` every epoch, ``best.pt`` by validation loss.
"""

from __future__ import annotations

import json
import math
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from robocal.geometry.transforms import wrap_angle
from robocal.model.augment import AugmentConfig, augment
from robocal.model.augment import for_profile as augment_for_profile
from robocal.model.checkpoint import TRAINING_ONLY_KEYS, read_checkpoint, save_atomic
from robocal.model.dataset import Dataset
from robocal.model.detector import Detector
from robocal.model.profiles import RobotProfile
from robocal.model.robot_model import require_mirror_symmetric
from robocal.model.train import usable_indices
from robocal.model.votenet import (
    VoteNet,
    VoteNetConfig,
    mirror_feats,
    roi_crop,
    roi_loss,
    rotate_yaw,
    wrap_yaw,
)


@dataclass(frozen=True)
class CropConfig:
    pos_dist: float = 0.3  # m, box centre to true centre: a robot
    neg_dist: float = 0.6  # m: not a robot; in between: ignored
    jitter_boxes: int = 2  # jittered true boxes per robot per pass
    jitter_xy: float = 0.12  # m, std
    jitter_z: float = 0.05  # m, std
    jitter_yaw_deg: float = 12.0  # std
    flip_prob: float = 0.3  # a jittered box turned around by pi
    # A jittered box given any heading (uniform). The first stage's proposals on truncated,
    # far or occluded robots are often 30-150 degrees off (held-out synthetic and composite
    # frames), outside what 12-degree jitter and flips teach the head to correct. 0 in
    # version 3's crops; version 4's recipe uses 0.3.
    any_yaw_prob: float = 0.0
    # Points per crop (0: the checkpoint's roi_points). The head trained on them runs with
    # as many: a denser crop keeps more of the few pixels that tell a robot's front from its
    # back (docs/model-card.md, "What the depth shows of the heading"). Candidate H
    # (tenth session): 2048.
    points: int = 0
    seed: int = 0


def _key(root: Path) -> int:
    return zlib.crc32(str(root.resolve()).encode())


def label_boxes(boxes: np.ndarray, gt: np.ndarray, ccfg: CropConfig
                ) -> tuple[np.ndarray, np.ndarray]:
    """(R,7) boxes, (K,7) true boxes -> label (R,) int8 (1, 0, -1) and the nearest true box
    (R,7) (zeros where there is none)."""
    if len(gt) == 0:
        return np.zeros(len(boxes), np.int8), np.zeros((len(boxes), 7), np.float32)
    dist = np.linalg.norm(boxes[:, None, :3] - gt[None, :, :3], axis=-1)  # (R,K)
    near = dist.argmin(1)
    d = dist[np.arange(len(boxes)), near]
    label = np.where(d < ccfg.pos_dist, 1, np.where(d > ccfg.neg_dist, 0, -1)).astype(np.int8)
    return label, gt[near].astype(np.float32)


def jittered_boxes(gt: np.ndarray, n: int, rng: np.random.Generator, ccfg: CropConfig
                   ) -> np.ndarray:
    """(K,7) true boxes -> (K*n,7) copies moved and turned a little, some turned around,
    some (``any_yaw_prob``) given any heading."""
    if len(gt) == 0 or n == 0:
        return np.zeros((0, 7))
    b = np.repeat(gt, n, axis=0).astype(np.float64)
    b[:, :2] += rng.normal(0, ccfg.jitter_xy, (len(b), 2))
    b[:, 2] += rng.normal(0, ccfg.jitter_z, len(b))
    b[:, 6] += np.radians(rng.normal(0, ccfg.jitter_yaw_deg, len(b)))
    b[:, 6] = wrap_angle(b[:, 6] + np.pi * (rng.random(len(b)) < ccfg.flip_prob))
    if ccfg.any_yaw_prob > 0:  # drawn after the rest: any_yaw_prob 0 keeps version 3's boxes
        turn = rng.random(len(b)) < ccfg.any_yaw_prob
        b[turn, 6] = wrap_angle(np.repeat(gt[:, 6], n)[turn]
                                + rng.uniform(-np.pi, np.pi, int(turn.sum())))
    return b


def build_crops(data: Sequence[str | Path], checkpoint: str | Path | None, out_dir: str | Path,
                passes: Sequence[int] | None = None, ccfg: CropConfig | None = None,
                aug: AugmentConfig | None = None, batch: int = 4,
                progress: Callable[[int], None] | None = None) -> list[Path]:
    """One crops file per dataset (``out_dir/<name>-<key>.npz``); see the module docstring.

    passes: augmented passes per dataset (default 1 each). Returns the files.
    """
    ccfg, aug = ccfg or CropConfig(), aug or AugmentConfig()
    passes = list(passes) if passes is not None else [1] * len(data)
    if len(passes) != len(data):
        raise ValueError("passes: one count per dataset")
    det = Detector.load(checkpoint, device="cpu")
    aug, why = augment_for_profile(aug, det.profile)
    if why:
        print(why)
    # Crops keep the floor whatever the detector's head cuts: train-roi cuts it, or not.
    cfg = replace(det.cfg, roi_points=ccfg.points or det.cfg.roi_points, roi_floor_cut=0.0)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for root, n_pass in zip(map(Path, data), passes, strict=True):
        key = _key(root)
        path = out_dir / f"{root.name}-{key:08x}.npz"
        files.append(path)
        if path.exists():  # a rerun goes on, with the same settings only
            with np.load(path) as z:
                had = {"points": 0, **json.loads(str(z["crop_config"]))}  # before points
            if had != asdict(ccfg):
                raise ValueError(f"{path} holds crops made with other settings ({had}); "
                                 "choose a new --out")
            continue
        ds = Dataset(root)
        frames = usable_indices(ds)
        acc: dict[str, list[np.ndarray]] = {k: [] for k in
                                            ("feats", "count", "boxes", "gt", "label",
                                             "score1", "frame")}
        jobs = [(i, p) for p in range(n_pass) for i in frames]
        for j0 in range(0, len(jobs), batch):
            clouds, truths = [], []
            for i, p in jobs[j0:j0 + batch]:
                rng = np.random.default_rng([ccfg.seed, key, i, p])
                s = ds.sample(i)
                pts = s.points[np.isfinite(s.points).all(axis=1)]
                if len(pts) == 0:
                    pts = np.zeros((1, 3), np.float32)
                pts, boxes = augment(pts, s.boxes, rng, aug)
                clouds.append(np.ascontiguousarray(pts, np.float32))
                truths.append((np.asarray(boxes, np.float64).reshape(-1, 7), rng, i))
            for cloud, (first, floor), (gt, rng, i) in zip(
                    clouds, det.first_stage(clouds), truths, strict=True):
                props = [d.box for d in first[: cfg.roi_proposals]]
                score1 = [d.score for d in first[: cfg.roi_proposals]]
                jit = jittered_boxes(gt, ccfg.jitter_boxes, rng, ccfg)
                boxes = np.concatenate([np.reshape(props, (-1, 7)), jit]).astype(np.float32)
                if len(boxes) == 0:
                    continue
                score1 += [-1.0] * len(jit)  # -1: not a first-stage proposal
                g = torch.Generator().manual_seed(int(rng.integers(2**31)))
                feats, count = roi_crop(torch.from_numpy(cloud)[None],
                                        torch.tensor([floor], dtype=torch.float32),
                                        torch.from_numpy(boxes)[None], cfg, g)
                label, near = label_boxes(boxes, gt, ccfg)
                acc["feats"].append(feats[0].numpy().astype(np.float16))
                acc["count"].append(count[0].numpy().astype(np.int32))
                acc["boxes"].append(boxes)
                acc["gt"].append(near)
                acc["label"].append(label)
                acc["score1"].append(np.asarray(score1, np.float32))
                acc["frame"].append(np.full(len(boxes), i, np.int32))
            if progress:
                progress(len(jobs[j0:j0 + batch]))
        arrays = {k: (np.concatenate(v) if v else np.zeros((0,))) for k, v in acc.items()}
        tmp = path.with_name(f".{path.name}.tmp.npz")
        np.savez(tmp, root=np.array(str(root)), key=np.array(key),
                 crop_config=np.array(json.dumps(asdict(ccfg))), **arrays)
        tmp.replace(path)
    return files


@dataclass(frozen=True)
class RoiTrainConfig:
    batch_size: int = 128
    lr: float = 2e-3
    lr_steps: tuple[float, ...] = (0.7, 0.9)  # fractions of the budget: lr / 10
    time_budget_min: float = 30.0
    max_epochs: int = 100
    keep_min: float = 0.5  # each crop keeps a random share in [keep_min, 1] of its points
    val_every_frames: int = 20  # frames whose index % this == 0 (per dataset) validate
    w_center: float = 10.0
    w_heading: float = 2.0
    seed: int = 0
    threads: int | None = None
    # The head's shape for a new head (VoteNetConfig.roi_groups, roi_heading_bins; ignored
    # when the checkpoint already has one, whose shape it keeps)
    roi_groups: int = 0
    roi_heading_bins: int = 0
    # Points a new head draws per crop (0: all the crops hold). Fewer: each crop's first
    # ``points`` slots, which are what roi_crop would have drawn with K = points (the crop's
    # points are in a random order, and a crop with fewer inside repeats them in the same
    # order), so one set of dense crops trains heads of any smaller K.
    points: int = 0
    # Each step draws a crop's ``points`` slots at random among the distinct points it holds
    # (a crop holding fewer than ``points``: all of them in a new random order, then repeated
    # in that order, as inference repeats them): a random K-subset of a random 2048-subset is
    # a random K-subset, so each epoch sees new draws of the same crops (resample_crops). Off:
    # the first ``points`` slots every step (the sixth version's head). Validation always
    # reads the first slots.
    resample: bool = False
    # Share of each batch's crops mirrored left to right in the proposal's frame (y -> -y,
    # the truth's offset y and heading correction negated). The base is symmetric about its
    # x-z plane and the arm's mirror pose (joints 1, 3, 5, 7 negated) is within its limits.
    mirror_prob: float = 0.0
    # A new head's VoteNetConfig.roi_floor_cut (m; ignored when the checkpoint has a head,
    # which keeps its own): the floor's points left out of each crop before its points are
    # drawn, in training as in inference.
    roi_floor_cut: float = 0.0
    # Share of each batch's crops cut by a random plane before their points are drawn: the
    # points beyond it left out, each cut crop keeping a random share in [cut_keep_min, 1)
    # of its points (plane_cut). It stands for the image's edge and a nearer surface, which
    # on the composites of real recordings hide most of the robot (most show at most 5 of
    # the box's 24 cells, and the arm that tells its heading best is out of the picture:
    # docs/real-data.md): a head trained on whole robots leans on the arm and guesses where
    # it is gone. The truth is the whole robot's, as for a robot the frame cuts.
    cut_prob: float = 0.0
    cut_keep_min: float = 0.25


def load_crops(files: Sequence[str | Path]) -> dict[str, np.ndarray]:
    """Crops files -> one dict of arrays, with ``source`` (R,) the file's index."""
    parts = [dict(np.load(f)) for f in files]
    parts = [p for p in parts if p["feats"].ndim == 3]
    if not parts:
        raise ValueError("no crops in the given files")
    if len({p["feats"].shape[-1] for p in parts}) > 1:
        raise ValueError("crops of different sizes (points per crop: "
                         f"{sorted({int(p['feats'].shape[-1]) for p in parts})}): one head "
                         "trains on one size")
    out = {k: np.concatenate([p[k] for p in parts]) for k in
           ("feats", "count", "boxes", "gt", "label", "score1", "frame")}
    out["source"] = np.concatenate([np.full(len(p["label"]), k) for k, p in enumerate(parts)])
    return out


def _dropout(feats: torch.Tensor, g: torch.Generator, keep_min: float) -> torch.Tensor:
    """(R,C,K): each crop keeps its first round(keep * K) points (a random subset: crops are
    drawn at random), the rest of its slots repeat them; keep uniform in [keep_min, 1]."""
    R, _, K = feats.shape
    keep = (keep_min + (1 - keep_min) * torch.rand(R, generator=g)) * K
    slot = torch.arange(K)[None] % keep.long().clamp(min=1)[:, None]  # (R,K)
    return feats.gather(2, slot[:, None, :].expand_as(feats))


def _drawable(feats: torch.Tensor, count: torch.Tensor, floor_cut: float) -> torch.Tensor:
    """(R,C,H) crops holding min(count, H) distinct points -> (R,H) the slots a head may
    draw: the distinct points, those within ``floor_cut`` (m) of the floor (channel 3 is
    the height above it / 2 m) left out."""
    valid = torch.arange(feats.shape[-1])[None] < count.clamp(max=feats.shape[-1])[:, None]
    if floor_cut > 0:
        valid &= feats[:, 3].float() * 2.0 >= floor_cut
    return valid


def plane_cut(xyz: torch.Tensor, valid: torch.Tensor, normal: torch.Tensor,
              keep: torch.Tensor) -> torch.Tensor:
    """(R,3,H) points, (R,H) which slots hold one, (R,3) unit normals, (R,) shares in (0, 1]
    -> (R,H) the slots kept: of each crop's valid points, the ceil(keep * n) lowest along its
    normal (a half-space, so what is left is the crop cut by a plane; ties by slot)."""
    R, _, H = xyz.shape
    s = torch.einsum("rch,rc->rh", xyz, normal)
    n = valid.sum(1)
    order = torch.where(valid, s, math.inf).argsort(dim=1, stable=True)
    rank = torch.empty_like(order)
    rank.scatter_(1, order, torch.arange(H).expand(R, -1).contiguous())
    kept = torch.ceil(keep * n).long().clamp(max=n)
    return valid & (rank < kept[:, None])


def random_cuts(feats: torch.Tensor, count: torch.Tensor, g: torch.Generator, prob: float,
                keep_min: float, floor_cut: float = 0.0) -> torch.Tensor:
    """(R,C,H) crops holding min(count, H) distinct points -> (R,H) the slots kept after a
    share ``prob`` of them (at random) are cut by a plane, its normal uniformly random in
    the crop's own coordinates (x, y, z each scaled to [-1, 1] over the region), each
    keeping a share uniform in [keep_min, 1) of its points (``plane_cut``); the rest keep
    all. With ``floor_cut`` (m) the share is of the points above it (those the head draws),
    the floor's never kept. Negatives are cut alike, so that a cut crop does not tell a
    robot from none."""
    R = len(feats)
    valid = _drawable(feats, count, floor_cut)
    normal = torch.randn(R, 3, generator=g)
    normal = normal / normal.norm(dim=1, keepdim=True).clamp_min(1e-9)
    keep = keep_min + (1 - keep_min) * torch.rand(R, generator=g)
    cut = torch.rand(R, generator=g) < prob
    keep = torch.where(cut, keep, torch.ones_like(keep))
    return plane_cut(feats[:, :3].float(), valid, normal, keep)


def resample_crops(feats: torch.Tensor, count: torch.Tensor, k: int,
                   g: torch.Generator | None, floor_cut: float = 0.0,
                   keep: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(R,C,H) crops, each holding min(count, H) distinct points in its first slots (count
    (R,) the points inside its region) -> (R,C,k) crops and their counts, as ``roi_crop``
    with K = k would draw them: k of the points drawn at random without repeats (g None:
    the first k, in order); a crop holding fewer keeps them all, repeated in order; none:
    zeros. With ``floor_cut`` (m) the points whose height above the floor (channel 3, / 2 m)
    is below it are not drawn, and the count is the share of the region's points above it
    (exact where the crop holds every point of its region). ``keep`` (R,H): only those slots
    are drawn (``random_cuts``), the count scaled alike."""
    R, C, H = feats.shape
    slot = torch.arange(H)
    valid = _drawable(feats, count, floor_cut)  # (R,H)
    if keep is not None:
        valid &= keep
    n = valid.sum(1)  # (R,)
    keys = torch.rand(R, H, generator=g) if g is not None else slot[None].float() / H
    order = torch.where(valid, keys, 2.0).argsort(dim=1)  # the drawable ones first
    take = torch.arange(k)[None] % n.clamp(min=1)[:, None]  # (R,k): fewer than k: repeats
    idx = order.gather(1, take)
    out = feats.gather(2, idx[:, None, :].expand(-1, C, -1))
    out = torch.where((n > 0)[:, None, None], out, torch.zeros_like(out))
    if floor_cut > 0 or keep is not None:
        full = count <= H
        share = n.float() / count.clamp(min=1).clamp(max=H).float()
        count = torch.where(full, n, torch.round(count.float() * share).long())
    return out, count.to(torch.long)


def mirror_crops(feats: torch.Tensor, boxes: torch.Tensor, gt: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Crops (R,ROI_IN,K) and their truths (R,7) mirrored through each proposal's x-z plane:
    the crop's y negated (the region is symmetric in y) and the truth reflected with it, so
    that its offset y and heading correction d change sign. boxes (R,7) the proposals."""
    feats = mirror_feats(feats)
    local = rotate_yaw(gt[:, :3] - boxes[:, :3], -boxes[:, 6])
    local = local * local.new_tensor([1.0, -1.0, 1.0])
    out = gt.clone()
    out[:, :3] = boxes[:, :3] + rotate_yaw(local, boxes[:, 6])
    out[:, 6] = wrap_yaw(2 * boxes[:, 6] - gt[:, 6])
    return feats, out


def _batches(n: int, bs: int, g: torch.Generator) -> list[torch.Tensor]:
    order = torch.randperm(n, generator=g)
    return [order[i:i + bs] for i in range(0, n - bs + 1, bs)] or [order]


def train_roi(crops: Sequence[str | Path], checkpoint: str | Path, out_dir: str | Path,
              rcfg: RoiTrainConfig | None = None, log: Callable[[str], None] = print
              ) -> Path:
    """The first stage's checkpoint plus a trained second stage -> out_dir/best.pt, last.pt.

    Returns best.pt (lowest validation loss)."""
    rcfg = rcfg or RoiTrainConfig()
    if rcfg.threads:
        torch.set_num_threads(rcfg.threads)
    if not 0 < rcfg.cut_keep_min <= 1:
        raise ValueError(f"cut_keep_min must be in (0, 1], got {rcfg.cut_keep_min}")
    # Not the hidden temporaries build_crops writes before its rename (glob matches them).
    files = sorted(p for c in crops for p in (Path(c).glob("*.npz") if Path(c).is_dir()
                                              else [Path(c)]) if not p.name.startswith("."))
    data = load_crops(files)
    base = read_checkpoint(checkpoint)
    cfg = VoteNetConfig.from_dict(base["config"])
    if cfg.roi2:
        raise ValueError(f"{checkpoint} is a cascade of two heads: train each head on its own "
                         "and stack them with `robocal export A --then B`")
    if rcfg.mirror_prob > 0:
        require_mirror_symmetric(RobotProfile.from_dict(base["profile"]),
                                 f"mirroring crops (mirror_prob {rcfg.mirror_prob})")
    if cfg.roi and (cfg.roi_groups, cfg.roi_heading_bins) != (rcfg.roi_groups,
                                                              rcfg.roi_heading_bins):
        log(f"{checkpoint} has a head with roi_groups {cfg.roi_groups}, roi_heading_bins "
            f"{cfg.roi_heading_bins}: training goes on with it (roi_groups "
            f"{rcfg.roi_groups}, roi_heading_bins {rcfg.roi_heading_bins} ignored)")
    held = int(data["feats"].shape[-1])  # the crops' K
    if rcfg.points > held:
        raise ValueError(f"points {rcfg.points}: the crops hold {held} each")
    points = rcfg.points or held  # a new head runs with as many
    if cfg.roi and cfg.roi_points != points:
        given = f"points {points}" if rcfg.points else f"the crops hold {held}"
        raise ValueError(f"{checkpoint}'s head crops {cfg.roi_points} points, {given}: train "
                         "a new head on a first stage alone")
    cfg = cfg if cfg.roi else replace(cfg, roi=True, roi_groups=rcfg.roi_groups,
                                      roi_points=points, roi_heading_bins=rcfg.roi_heading_bins,
                                      roi_floor_cut=rcfg.roi_floor_cut)
    # Drawn afresh each step (resampled, or the floor cut or a plane's first): every slot is kept;
    # otherwise each crop's first slots are what the head draws.
    redraw = rcfg.resample or cfg.roi_floor_cut > 0 or rcfg.cut_prob > 0
    if points < held and not redraw:
        data["feats"] = np.ascontiguousarray(data["feats"][..., :points])
    # Point dropout keeps the first keep_min * K slots of a crop and repeats them; centres
    # beyond those would be repeats in training and not at inference.
    if cfg.roi_groups > rcfg.keep_min * cfg.roi_points:
        raise ValueError(f"roi_groups {cfg.roi_groups} > keep_min * roi_points "
                         f"({rcfg.keep_min} * {cfg.roi_points}): training's centres would "
                         "repeat")
    model = VoteNet(cfg)
    # The head may be new (a first stage alone) or go on training (a checkpoint with one);
    # everything else must match the first stage exactly.
    missing, unexpected = model.load_state_dict(base["model"], strict=False)
    if unexpected or any(not k.startswith("roi.") for k in missing):
        raise ValueError(f"{checkpoint}: its weights do not match its config's network")
    head = model.roi
    assert head is not None
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    val = data["frame"] % rcfg.val_every_frames == 0
    usable = data["label"] >= 0
    t = {k: torch.from_numpy(np.asarray(v)) for k, v in data.items()}
    train_idx = torch.from_numpy(np.flatnonzero(~val & usable))
    val_idx = torch.from_numpy(np.flatnonzero(val & usable))
    log(f"crops: {len(data['label'])} from {len(files)} files; train {len(train_idx)} "
        f"(positive {int((data['label'][~val] == 1).sum())}), val {len(val_idx)}")
    if len(val_idx) == 0:
        log("no validation crops: best.pt is the last epoch's")

    def step(idx: torch.Tensor, g: torch.Generator | None) -> tuple[torch.Tensor, dict]:
        feats, boxes, gt = t["feats"][idx].float(), t["boxes"][idx], t["gt"][idx]
        count = t["count"][idx]
        if redraw:  # validation (g None) draws each crop's first points, uncut
            keep = (random_cuts(feats, count, g, rcfg.cut_prob, rcfg.cut_keep_min,
                                cfg.roi_floor_cut) if g is not None and rcfg.cut_prob > 0
                    else None)
            feats, count = resample_crops(feats, count, points,
                                          g if rcfg.resample else None, cfg.roi_floor_cut, keep)
        if g is not None and rcfg.mirror_prob > 0:
            m = torch.rand(len(idx), generator=g) < rcfg.mirror_prob
            if m.any():
                feats[m], gt[m] = mirror_crops(feats[m], boxes[m], gt[m])
        if g is not None:
            feats = _dropout(feats, g, rcfg.keep_min)
        out = head(feats, count)
        lt = roi_loss(out, boxes, gt, t["label"][idx].long(),
                      rcfg.w_center, rcfg.w_heading, cfg.roi_heading_bins)
        return out, {**lt.terms, "_total": lt.total}

    def validate() -> dict[str, float]:
        head.eval()
        sums: dict[str, float] = {}
        correct = n = 0
        with torch.no_grad():
            for i in range(0, len(val_idx), 1024):
                idx = val_idx[i:i + 1024]
                out, terms = step(idx, None)
                for k, v in terms.items():
                    if k != "_total":
                        sums[k] = sums.get(k, 0.0) + v * len(idx)
                pred = out[:, 0] > 0
                correct += int((pred == (t["label"][idx] == 1)).sum())
                n += len(idx)
        head.train()
        return {**{k: v / max(n, 1) for k, v in sums.items()}, "acc": correct / max(n, 1)}

    opt = torch.optim.Adam(head.parameters(), lr=rcfg.lr)
    g = torch.Generator().manual_seed(rcfg.seed)
    budget = rcfg.time_budget_min * 60
    t0, it, best = time.monotonic(), 0, math.inf
    metrics = (out_dir / "metrics.jsonl").open("a")
    head.train()
    for epoch in range(rcfg.max_epochs):
        for idx in _batches(len(train_idx), rcfg.batch_size, g):
            frac = (time.monotonic() - t0) / budget
            if frac >= 1:
                break
            lr = rcfg.lr * 0.1 ** sum(frac >= s for s in rcfg.lr_steps)
            for pg in opt.param_groups:
                pg["lr"] = lr
            _, terms = step(train_idx[idx], g)
            opt.zero_grad()
            terms.pop("_total").backward()
            opt.step()
            it += 1
            if it % 50 == 0:
                metrics.write(json.dumps({"it": it, "epoch": epoch, "lr": lr, **terms}) + "\n")
                metrics.flush()
        v = validate()
        metrics.write(json.dumps({"it": it, "epoch": epoch, "val": v}) + "\n")
        metrics.flush()
        log(f"epoch {epoch} it {it} {time.monotonic() - t0:.0f}s val " +
            " ".join(f"{k} {x:.4f}" for k, x in v.items()))
        ckpt = _checkpoint(base, model, {"epoch": epoch, "iteration": it, "val": v,
                                         "crops": [str(f) for f in files],
                                         "roi_train_config": asdict(rcfg)})
        save_atomic(ckpt, out_dir / "last.pt")
        if len(val_idx) == 0 or v["loss"] < best:
            best = v.get("loss", math.inf)
            save_atomic(ckpt, out_dir / "best.pt")
        if time.monotonic() - t0 >= budget:
            break
    metrics.close()
    return out_dir / "best.pt"


def _checkpoint(base: dict[str, Any], model: VoteNet, roi_meta: dict[str, Any]
                ) -> dict[str, Any]:
    """The first stage's checkpoint (inference part) with the whole network and roi meta."""
    ckpt = {k: v for k, v in base.items() if k not in TRAINING_ONLY_KEYS}
    ckpt["config"] = model.cfg.to_dict()
    ckpt["model"] = {k: v.detach().clone() for k, v in model.state_dict().items()}
    ckpt["meta"] = {**base.get("meta", {}), "roi": roi_meta,
                    "roi_saved_at": time.strftime("%Y-%m-%dT%H:%M:%S")}
    return ckpt
