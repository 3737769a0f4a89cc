"""The second stage: crops against a brute-force reference, its targets, loss, config, training."""

# ruff: noqa: E402
from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

# Before torch's first import, as in test_votenet.py: passive OpenMP waiting on 2 cores.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch

from robocal.errors import UsageError
from robocal.model.checkpoint import export_weights, load_checkpoint, read_checkpoint
from robocal.model.dataset import Dataset
from robocal.model.detector import DEFAULT_WEIGHTS, Detector
from robocal.model.pointops import region_select, region_select_naive
from robocal.model.roi_train import (
    CropConfig,
    RoiTrainConfig,
    build_crops,
    jittered_boxes,
    label_boxes,
    load_crops,
    mirror_crops,
    plane_cut,
    random_cuts,
    resample_crops,
    train_roi,
)
from robocal.model.votenet import (
    ROI_IN,
    RoiHead,
    VoteNet,
    VoteNetConfig,
    angle_to_bin,
    fuse_turns,
    fuse_views,
    get_config,
    heading_certainty,
    mirror_out,
    roi_apply,
    roi_correction,
    roi_crop,
    roi_loss,
    roi_region,
    roi_targets,
    turned,
)
from tests.test_server_helpers import write_random_checkpoint
from tests.test_votenet import make_dataset, synthetic_scene

torch.set_num_threads(2)

# Few points per crop, so that random clouds of a few hundred points give regions with more
# and with fewer inside points than K.
CROP_CFG = get_config("cpu", roi=True, roi_points=24)
# A small head: the loss and gradient tests need its shape, not its capacity.
SMALL_HEAD = get_config("cpu", roi=True, roi_points=32, roi_mlp=(16, 32), roi_fc=(32,))


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return np.remainder(np.asarray(a) + np.pi, 2 * np.pi) - np.pi


def _random_cloud_and_boxes(
    seed: int, n: int = 300, m: int = 6
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two clouds (2,n,3) in a 4 x 4 x 2 m room, their floors (2,) and boxes (2,m+1,7): m
    random ones in the room plus one far outside it (no point inside)."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-2, -2, -1], [2, 2, 1], (2, n, 3))
    floor = np.array([-1.0, -0.7])
    boxes = np.concatenate(
        [
            rng.uniform(-1.5, 1.5, (2, m, 2)),
            rng.uniform(-0.5, 0.5, (2, m, 1)),
            rng.uniform(0.3, 1.5, (2, m, 3)),
            rng.uniform(-np.pi, np.pi, (2, m, 1)),
        ],
        axis=-1,
    )
    far = np.array([[[20.0, 20.0, 0.0, 1.0, 0.6, 1.0, 0.4]]] * 2)
    boxes = np.concatenate([boxes, far], axis=1)
    return (
        torch.tensor(xyz, dtype=torch.float32),
        torch.tensor(floor, dtype=torch.float32),
        torch.tensor(boxes, dtype=torch.float32),
    )


def _reference_inside(
    xyz: np.ndarray, box: np.ndarray, cfg: VoteNetConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Brute force, one point at a time: the indices of the points inside the box's region and
    their coordinates in it (each in [-1, 1])."""
    centre, half = (t.double().numpy() for t in roi_region(torch.tensor(box).double(), cfg))
    c, s = math.cos(-box[6]), math.sin(-box[6])
    idx, local = [], []
    for i, p in enumerate(xyz.astype(np.float64)):
        d = p - box[:3]
        q = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])  # rotate by -yaw
        q = (q - centre) / half
        if np.all(np.abs(q) <= 1):
            idx.append(i)
            local.append(q)
    return np.array(idx, int), np.array(local).reshape(-1, 3)


# -----------------------------------------------------------------------------------------
# roi_region, roi_crop


def test_roi_region_grows_the_box_by_the_margins() -> None:
    cfg = CROP_CFG
    centre, half = roi_region(torch.tensor([1.0, 2.0, 0.5, 1.2, 0.6, 1.0, 0.7]), cfg)
    m_xy, below, top = cfg.roi_margin_xy, cfg.roi_margin_below, cfg.roi_margin_top
    torch.testing.assert_close(centre, torch.tensor([0.0, 0.0, (top - below) / 2]))
    torch.testing.assert_close(
        half, torch.tensor([0.6 + m_xy, 0.3 + m_xy, 0.5 + (top + below) / 2])
    )


@pytest.mark.parametrize(("seed", "floor_cut"), [(0, 0.0), (1, 0.0), (2, 0.3)])
def test_roi_crop_matches_a_brute_force_reference(seed: int, floor_cut: float) -> None:
    """Each slot an inside point (none below floor + roi_floor_cut), drawn without repeats
    or, with fewer inside, every one of them and then repeats; the count is theirs."""
    cfg = replace(CROP_CFG, roi_floor_cut=floor_cut)
    K = cfg.roi_points
    xyz, floor, boxes = _random_cloud_and_boxes(seed)
    feats, count = roi_crop(xyz, floor, boxes, cfg, torch.Generator().manual_seed(seed))
    B, M = boxes.shape[:2]
    assert feats.shape == (B, M, ROI_IN, K) and count.shape == (B, M)
    seen = {"more": 0, "fewer": 0, "none": 0}
    for b in range(B):
        pts = xyz[b].double().numpy()
        height = (pts[:, 2] - float(floor[b])) / 2.0
        for m in range(M):
            ref_idx, ref_local = _reference_inside(pts, boxes[b, m].double().numpy(), cfg)
            if floor_cut:
                above = height[ref_idx] * 2.0 >= floor_cut
                ref_idx, ref_local = ref_idx[above], ref_local[above]
            n_in = int(count[b, m])
            assert n_in == len(ref_idx), (b, m)
            f = feats[b, m].double().numpy().T  # (K, ROI_IN)
            if n_in == 0:
                seen["none"] += 1
                assert np.all(f == 0)
                continue
            assert np.all(np.abs(f[:, :3]) <= 1 + 1e-6)
            # Each slot is one real inside point: its region coordinates and its height.
            ref = np.column_stack([ref_local, height[ref_idx]])
            dist = np.abs(f[:, None, :] - ref[None]).max(-1)  # (K, n_in)
            match = dist.argmin(1)
            assert np.all(dist[np.arange(K), match] < 1e-5), (b, m)
            if n_in >= K:
                seen["more"] += 1
                assert len(set(match.tolist())) == K  # drawn without repeats
            else:
                seen["fewer"] += 1
                assert set(match.tolist()) == set(range(n_in))  # every inside point, ...
                np.testing.assert_array_equal(f, f[np.arange(K) % n_in])  # ... then repeats
    # The random boxes exercise every case.
    assert all(v > 0 for v in seen.values()), seen


def test_roi_crop_yaw_convention_forward_is_positive_x() -> None:
    """A point 0.5 m ahead along the box's heading lies at local +x, on the box's axis."""
    cfg = CROP_CFG
    for yaw in (0.0, 0.9, 2.5, -2.0):
        box = torch.tensor([[[1.0, -2.0, 0.6, 1.3, 0.7, 1.2, yaw]]])
        p = box[0, 0, :3] + torch.tensor([0.5 * math.cos(yaw), 0.5 * math.sin(yaw), 0.0])
        feats, count = roi_crop(p[None, None], torch.zeros(1), box, cfg)
        _, half = roi_region(box, cfg)
        assert int(count) == 1
        x, y = float(feats[0, 0, 0, 0]), float(feats[0, 0, 1, 0])
        assert x == pytest.approx(0.5 / float(half[0, 0, 0]), abs=1e-5) and x > 0
        assert y == pytest.approx(0.0, abs=1e-5)


def test_roi_crop_draws_follow_the_generator() -> None:
    cfg = CROP_CFG
    xyz, floor, boxes = _random_cloud_and_boxes(0)

    def crop(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        return roi_crop(xyz, floor, boxes, cfg, torch.Generator().manual_seed(seed))

    (a, count), (b, _) = crop(3), crop(3)
    assert torch.equal(a, b)  # a seeded generator: one answer per cloud
    c, _ = crop(4)
    many = count > cfg.roi_points
    assert many.any()
    # Where more points are inside than drawn, another seed draws another subset.
    assert not torch.equal(a[many], c[many])
    # Where all are taken, the draw order changes but the set of points does not.
    few = (count > 0) & ~many
    for i, j in zip(*torch.nonzero(few, as_tuple=True), strict=True):
        sa = {tuple(p) for p in a[i, j].T.tolist()}
        sc = {tuple(p) for p in c[i, j].T.tolist()}
        assert sa == sc


# -----------------------------------------------------------------------------------------
# roi_targets, roi_apply, roi_loss


def _boxes_and_truths(seed: int, r: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """r proposals and their true boxes: moved, resized, turned, a quarter of them nearly
    (or exactly) turned around."""
    rng = np.random.default_rng(seed)
    boxes = np.column_stack(
        [rng.uniform(-3, 3, (r, 3)), rng.uniform(0.5, 1.5, (r, 3)), rng.uniform(-np.pi, np.pi, r)]
    )
    gt = boxes.copy()
    gt[:, :3] += rng.normal(0, 0.3, (r, 3))
    gt[:, 3:6] *= rng.uniform(0.8, 1.2, (r, 3))
    dyaw = rng.normal(0, 0.3, r)
    flip = np.arange(r) % 4 == 0
    dyaw[flip] = np.pi + rng.uniform(-1e-3, 1e-3, flip.sum())
    dyaw[0] = np.pi
    dyaw[4] = -np.pi
    gt[:, 6] = _wrap(gt[:, 6] + dyaw)
    return torch.tensor(boxes, dtype=torch.float64), torch.tensor(gt, dtype=torch.float64)


@pytest.mark.parametrize("seed", [0, 1])
def test_roi_apply_inverts_roi_targets(seed: int) -> None:
    boxes, gt = _boxes_and_truths(seed)
    offset, heading = roi_targets(boxes, gt)
    logit = torch.randn(len(boxes), 1, dtype=torch.float64)  # anything: apply ignores it
    for scale in (1.0, 3.0):  # the heading vector need not be a unit vector
        out = torch.cat([logit, offset, scale * heading], dim=1)
        refined = roi_apply(boxes, out)
        torch.testing.assert_close(refined[:, :3], gt[:, :3])
        torch.testing.assert_close(refined[:, 3:6], boxes[:, 3:6])  # the proposal's size
        err = _wrap((refined[:, 6] - gt[:, 6]).numpy())
        assert np.abs(err).max() < 1e-6
        assert torch.all((refined[:, 6] >= -math.pi) & (refined[:, 6] <= math.pi))


def _bins_output(boxes: torch.Tensor, gt: torch.Tensor, bins: int, seed: int = 0
                 ) -> torch.Tensor:
    """A heading-bins RoiHead output that says exactly gt: the true bin's logit highest,
    its residual the truth's, every other bin's residual noise."""
    offset, heading = roi_targets(boxes, gt)
    cls, res = angle_to_bin(torch.atan2(heading[:, 1], heading[:, 0]), bins)
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(len(boxes), bins, generator=g, dtype=boxes.dtype)
    logits[torch.arange(len(boxes)), cls] = logits.max(-1).values + 0.5
    resid = torch.randn(len(boxes), bins, generator=g, dtype=boxes.dtype)
    resid[torch.arange(len(boxes)), cls] = res / (math.pi / bins)
    logit = torch.randn(len(boxes), 1, generator=g, dtype=boxes.dtype)
    return torch.cat([logit, offset, logits, resid], dim=1)


@pytest.mark.parametrize("bins", [2, 12])
def test_roi_apply_with_heading_bins_inverts_roi_targets(bins: int) -> None:
    """The most probable bin's centre plus its own residual is the correction, whatever the
    other bins' residuals; a flip (d = pi) included."""
    boxes, gt = _boxes_and_truths(bins)
    refined = roi_apply(boxes, _bins_output(boxes, gt, bins), bins)
    torch.testing.assert_close(refined[:, :3], gt[:, :3])
    torch.testing.assert_close(refined[:, 3:6], boxes[:, 3:6])
    assert np.abs(_wrap((refined[:, 6] - gt[:, 6]).numpy())).max() < 1e-6
    # The direct reading of the same tensor is another thing: the layouts are not mixed up.
    assert not torch.allclose(roi_apply(boxes, _bins_output(boxes, gt, bins)[:, :6]), refined)


def test_roi_loss_with_heading_bins_is_classification_and_residual() -> None:
    """Near 0 at the truth with confident logits; the wrong bin costs its cross-entropy;
    negatives' truths (NaN) cost nothing; every layer of a bins head gets gradients."""
    bins = 12
    boxes, gt = (t.float() for t in _boxes_and_truths(5, 16))
    label = torch.tensor([1, 0, -1, 1] * 4)
    gt[label == 0] = float("nan")  # a negative's truth may be anything
    out = _bins_output(boxes, torch.where(label[:, None] == 0, boxes, gt), bins)
    cls, _ = angle_to_bin(torch.atan2(*roi_targets(boxes, gt)[1].flip(-1).unbind(-1)), bins)
    sure = out.clone()
    sure[:, 4:4 + bins] *= 0
    sure[torch.arange(16), 4 + cls.clamp(min=0)] = 30.0
    lt = roi_loss(sure, boxes, gt, label, heading_bins=bins)
    assert lt.terms["heading"] < 1e-6 and lt.terms["center"] < 1e-6
    assert math.isfinite(lt.terms["loss"])
    wrong = sure.clone()
    wrong[:, 4:4 + bins] = wrong[:, 4:4 + bins].roll(bins // 2, dims=-1)  # the flipped bin
    assert roi_loss(wrong, boxes, gt, label, heading_bins=bins).terms["heading"] > 20
    torch.manual_seed(0)
    head = RoiHead(replace(SMALL_HEAD, roi_heading_bins=bins)).train()
    out = head(*_head_inputs(16))
    assert out.shape == (16, 4 + 2 * bins)
    lt = roi_loss(out, boxes, gt, label, heading_bins=bins)
    lt.total.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
               for p in head.parameters())
    with pytest.raises(ValueError, match="roi_heading_bins"):
        get_config("cpu", roi=True, roi_heading_bins=1)


def test_heading_certainty_is_the_mass_within_90_degrees_of_the_chosen_bin() -> None:
    """Against a brute force over bin centres; a head sure of its bin gives about 1, one
    split between a bin and its opposite about 1/2 (bins exactly 90 degrees off count for
    neither side)."""
    g = torch.Generator().manual_seed(3)
    for bins in (2, 8, 12):
        out = torch.randn(20, 4 + 2 * bins, generator=g, dtype=torch.float64) * 2
        got = heading_certainty(out, bins)
        prob = out[:, 4:4 + bins].softmax(-1).numpy()
        for r in range(20):
            k = int(prob[r].argmax())
            near = [i for i in range(bins)
                    if np.degrees(abs(_wrap(2 * np.pi * (i - k) / bins))) < 90 - 1e-6]
            assert got[r].item() == pytest.approx(prob[r, near].sum()), (bins, r)
    sure = torch.zeros(1, 4 + 24, dtype=torch.float64)
    sure[0, 4 + 3] = 30.0
    assert heading_certainty(sure, 12).item() == pytest.approx(1.0)
    split = torch.zeros(1, 4 + 24, dtype=torch.float64)
    split[0, 4 + 3] = split[0, 4 + 9] = 30.0
    assert heading_certainty(split, 12).item() == pytest.approx(0.5)
    with pytest.raises(ValueError, match="roi_heading_score"):
        get_config("cpu", roi=True, roi_heading_score=1.0)  # a direct head has no bins


def test_roi_targets_are_in_the_proposal_frame() -> None:
    """A true centre 1 m ahead of a proposal is offset (1, 0, 0) whatever the yaw; the same
    yaw is no correction (1, 0), the opposite one (-1, 0)."""
    for yaw in (0.3, 2.0, -2.8):
        box = torch.tensor([[1.0, 1.0, 0.5, 1.3, 0.7, 1.2, yaw]])
        gt = box.clone()
        gt[0, :2] += torch.tensor([math.cos(yaw), math.sin(yaw)])
        offset, heading = roi_targets(box, gt)
        torch.testing.assert_close(offset, torch.tensor([[1.0, 0.0, 0.0]]))
        torch.testing.assert_close(heading, torch.tensor([[1.0, 0.0]]))
        gt[0, 6] = yaw + math.pi
        torch.testing.assert_close(roi_targets(box, gt)[1], torch.tensor([[-1.0, 0.0]]))


def _head_inputs(r: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    feats = torch.rand(r, ROI_IN, SMALL_HEAD.roi_points, generator=g) * 2 - 1
    return feats, torch.randint(0, 2000, (r,), generator=g)


def test_grouped_head_groups_match_a_brute_force_reference() -> None:
    """RoiHead.group: the first S crop points are centres; each takes its k nearest crop
    points (by region xyz), their xyz less the centre's and their height, through the local
    PointNet, max-pooled; the centre's own features come first."""
    torch.manual_seed(0)
    cfg = replace(SMALL_HEAD, roi_groups=6, roi_group_k=5, roi_group_mlp=(8, 12))
    head = RoiHead(cfg).eval()
    feats = torch.rand(3, ROI_IN, 32, generator=torch.Generator().manual_seed(1)) * 2 - 1
    with torch.no_grad():
        got = head.group(feats)
        assert got.shape == (3, ROI_IN + 12, 6)
        for r in range(3):
            f = feats[r].numpy()  # (ROI_IN,K)
            for s_ in range(6):
                d = np.linalg.norm(f[:3] - f[:3, s_:s_ + 1], axis=0)
                nn_ = np.argsort(d)[:5]
                rel = np.concatenate([f[:3, nn_] - f[:3, s_:s_ + 1], f[3:, nn_]])
                local = head.local(torch.from_numpy(rel)[None]).amax(-1)[0]
                torch.testing.assert_close(got[r, :ROI_IN, s_], feats[r, :, s_])
                torch.testing.assert_close(got[r, ROI_IN:, s_], local, rtol=1e-5, atol=1e-6)
    # A crop of fewer points than groups or k uses what it has; the head runs end to end.
    small = replace(cfg, roi_groups=64, roi_group_k=50)
    out = RoiHead(small).eval()(feats, torch.full((3,), 32))
    assert out.shape == (3, 6) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="roi_groups"):
        get_config("cpu", roi=True, roi_groups=-1)


def test_roi_loss_terms_and_gradients() -> None:
    torch.manual_seed(0)
    head = RoiHead(SMALL_HEAD).train()
    boxes, gt = (t.float() for t in _boxes_and_truths(2, 16))
    label = torch.tensor([1, 0, -1, 1] * 4)
    gt[label != 1] = float("nan")  # a non-positive's truth may be anything: no NaN gradient
    out = head(*_head_inputs(16))
    assert out.shape == (16, 6)
    lt = roi_loss(out, boxes, gt, label)
    assert torch.isfinite(lt.total) and all(math.isfinite(v) for v in lt.terms.values())
    assert lt.terms["pos_frac"] == pytest.approx(0.5)
    lt.total.backward()
    grads = [p.grad for p in head.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert all(g.abs().sum() > 0 for g in grads)  # every layer learns from the loss


def test_roi_loss_is_zero_on_the_targets_and_ignores_label_minus_one() -> None:
    boxes, gt = (t.float() for t in _boxes_and_truths(3, 12))
    label = torch.tensor([1, 1, 0, -1, 1, -1, 0, 1, -1, 0, 1, 1])
    offset, heading = roi_targets(boxes, gt)
    logit = torch.randn(12, 1, generator=torch.Generator().manual_seed(0))
    out = torch.cat([logit, offset, heading], dim=1)
    lt = roi_loss(out, boxes, gt, label)
    assert lt.terms["center"] < 1e-6 and lt.terms["heading"] < 1e-6

    # Rows labelled -1 change nothing: not the classification term, whatever their logit
    # and box; not the regression terms, however wrong.
    wild = out.clone()
    ign = label == -1
    wild[ign] = torch.tensor([50.0, 9.0, -9.0, 9.0, -1.0, 0.0])
    wild_gt = gt.clone()
    wild_gt[ign, :3] += 100.0
    keep = ~ign
    a = roi_loss(wild, boxes, wild_gt, label)
    b = roi_loss(out[keep], boxes[keep], gt[keep], label[keep])
    for k in ("cls", "center", "heading"):
        assert a.terms[k] == pytest.approx(b.terms[k], rel=1e-5, abs=1e-7), k
    # Without positives the regression terms vanish and the total stays finite.
    neg = roi_loss(out, boxes, gt, torch.zeros(12, dtype=torch.long))
    assert neg.terms["center"] == 0 and neg.terms["heading"] == 0
    assert math.isfinite(neg.terms["loss"]) and neg.terms["cls"] > 0


# -----------------------------------------------------------------------------------------
# The network and its config


def test_second_stage_is_optional_and_old_weights_load_strictly() -> None:
    assert isinstance(VoteNet(get_config("cpu", roi=True)).roi, RoiHead)
    plain = VoteNet(get_config("cpu"))
    assert plain.roi is None
    assert not any(k.startswith("roi.") for k in plain.state_dict())
    # load_checkpoint loads strictly: weights from before the second stage (no roi in their
    # config) still do, and version 3 (and every version since) carries it.
    for v in ("v1", "v2"):
        model, ckpt = load_checkpoint(DEFAULT_WEIGHTS.with_name(f"husky_iiwa-{v}.pt"))
        assert model.roi is None and not model.cfg.roi, v
        assert not any(k.startswith("roi.") for k in ckpt["model"]), v
    model, _ = load_checkpoint(DEFAULT_WEIGHTS.with_name("husky_iiwa-v3.pt"))
    assert isinstance(model.roi, RoiHead) and model.roi2 is None and not model.cfg.roi2
    # Version 4: a grouped head, then version 3's as the second head.
    model, ckpt = load_checkpoint(DEFAULT_WEIGHTS.with_name("husky_iiwa-v4.pt"))
    assert isinstance(model.roi, RoiHead) and model.cfg.roi and model.cfg.roi_groups > 0
    assert isinstance(model.roi2, RoiHead) and model.cfg.roi2 and model.cfg.roi2_groups == 0
    v3 = read_checkpoint(DEFAULT_WEIGHTS.with_name("husky_iiwa-v3.pt"))["model"]
    for k, v in v3.items():  # version 3 inside: its first stage, and its head as roi2
        assert torch.equal(ckpt["model"][k.replace("roi.", "roi2.", 1)], v), k
    # Version 5: version 4's two heads on a retrained first stage.
    model, v5 = load_checkpoint(DEFAULT_WEIGHTS.with_name("husky_iiwa-v5.pt"))
    assert v5["config"] == ckpt["config"]
    heads = [k for k in ckpt["model"] if k.startswith(("roi.", "roi2."))]
    assert heads and all(torch.equal(v5["model"][k], ckpt["model"][k]) for k in heads)
    assert any(not torch.equal(v5["model"][k], v) for k, v in ckpt["model"].items()
               if k not in heads)
    # Version 6: version 5's first stage, a new first head that classifies its heading
    # correction into 12 bins, and version 3's head second.
    model, v6 = load_checkpoint(DEFAULT_WEIGHTS.with_name("husky_iiwa-v6.pt"))
    assert (model.cfg.roi_heading_bins, model.cfg.roi2_heading_bins) == (12, 0)
    assert model.cfg.roi_groups == 64 and model.roi.fc[-1].out_features == 4 + 2 * 12
    assert model.cfg.roi_heading_score == 0
    first = [k for k in v5["model"] if not k.startswith(("roi.", "roi2."))]
    assert all(torch.equal(v6["model"][k], v5["model"][k]) for k in first)
    for k, v in v3.items():
        if k.startswith("roi."):
            assert torch.equal(v6["model"][k.replace("roi.", "roi2.", 1)], v), k
    # Version 7: version 6's tensors, its heading certainty in the score.
    model7, v7 = load_checkpoint(DEFAULT_WEIGHTS.with_name("husky_iiwa-v7.pt"))
    assert v7["config"] == {**v6["config"], "roi_heading_score": 1.0}
    assert v7["model"].keys() == v6["model"].keys()
    assert all(torch.equal(v, v6["model"][k]) for k, v in v7["model"].items())
    # The shipped ones (version 8): version 7 with a new second head of version 3's shape
    # (trained on crops that include views looking down at the robot); all else version 7's.
    model, shipped = load_checkpoint(DEFAULT_WEIGHTS)
    # Its file also spells out the fields added since version 7, at their defaults.
    assert model.cfg == model7.cfg
    assert shipped["model"].keys() == v7["model"].keys()
    second = [k for k in v7["model"] if k.startswith("roi2.")]
    weights = [k for k in second if k.endswith((".weight", ".bias"))]
    assert weights and all(not torch.equal(shipped["model"][k], v7["model"][k]) for k in weights)
    trained = shipped["meta"]["roi2"]["roi_train_config"]
    assert (trained["roi_groups"], trained["points"], trained["resample"]) == (0, 512, True)
    assert trained["mirror_prob"] == 0.5
    assert all(torch.equal(v, v7["model"][k]) for k, v in shipped["model"].items()
               if k not in second)


def test_config_round_trips_the_roi_fields() -> None:
    cfg = get_config(
        "cpu",
        roi=True,
        roi_proposals=5,
        roi_points=128,
        roi_margin_xy=0.25,
        roi_margin_below=0.1,
        roi_margin_top=0.9,
        roi_mlp=(32, 64),
        roi_fc=(64,),
        roi_score="product",
        roi_turns=4,
        roi_groups=32,
        roi_group_k=8,
        roi_group_mlp=(16, 24),
        roi_floor_cut=0.03,
    )
    assert VoteNetConfig.from_dict(cfg.to_dict()) == cfg
    assert VoteNetConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg  # lists
    # A config written before the second stage existed has none.
    old = {k: v for k, v in get_config("cpu").to_dict().items() if not k.startswith("roi")}
    assert not VoteNetConfig.from_dict(old).roi
    with pytest.raises(ValueError, match="roi_score"):
        get_config("cpu", roi=True, roi_score="max")
    with pytest.raises(ValueError, match="roi_turns"):
        get_config("cpu", roi=True, roi_turns=0)
    with pytest.raises(ValueError, match="roi_floor_cut"):
        get_config("cpu", roi=True, roi2_floor_cut=-0.1)
    with pytest.raises(ValueError, match="roi2"):
        get_config("cpu", roi2=True)
    two = get_config("cpu", roi=True, roi2=True, roi2_groups=8)
    assert VoteNetConfig.from_dict(json.loads(json.dumps(two.to_dict()))) == two


def _refine_inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A synthetic scene (1,N,3), its floor, 5 boxes around its points, their scores."""
    rng = np.random.default_rng(seed)
    pts, box = synthetic_scene(rng, True, 1500)
    xyz = torch.from_numpy(pts)[None]
    boxes = np.repeat(box[None], 5, axis=0)
    boxes[:, :2] += rng.normal(0, 0.5, (5, 2))
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, 5)
    floor = torch.quantile(xyz[..., 2], 0.0099, dim=1)
    return (
        xyz,
        floor,
        torch.tensor(boxes, dtype=torch.float32),
        torch.tensor(rng.uniform(0.1, 1.0, 5), dtype=torch.float32),
    )


def test_refine_shapes_scores_and_product() -> None:
    torch.manual_seed(0)
    model = VoteNet(replace(SMALL_HEAD, roi_score="roi")).eval()
    xyz, floor, boxes, scores = _refine_inputs()
    gen = torch.Generator().manual_seed(0)
    refined, p = model.refine(xyz, floor, boxes, scores, gen)
    assert refined.shape == (5, 7) and p.shape == (5,)
    assert torch.all((p >= 0) & (p <= 1))
    torch.testing.assert_close(refined[:, 3:6], boxes[:, 3:6])  # the size is the proposal's

    # "product": the same head's probability times the first stage's score.
    prod = VoteNet(replace(SMALL_HEAD, roi_score="product")).eval()
    prod.load_state_dict(model.state_dict())
    refined2, p2 = prod.refine(xyz, floor, boxes, scores, torch.Generator().manual_seed(0))
    torch.testing.assert_close(refined2, refined)
    torch.testing.assert_close(p2, p * scores)

    with pytest.raises(RuntimeError, match="second stage"):
        VoteNet(get_config("cpu")).refine(xyz, floor, boxes, scores)


def test_refine_equals_the_head_on_whole_cloud_crops() -> None:
    """refine is roi_crop + RoiHead + roi_apply on the whole cloud (a cloud wholly inside the
    boxes' regions), its score the head's probability times the first stage's."""
    torch.manual_seed(1)
    model = VoteNet(SMALL_HEAD).eval()
    rng = np.random.default_rng(1)
    boxes = torch.tensor(
        [[0.0, 0.0, 0.0, 1.3, 0.7, 1.2, 0.4], [0.3, -0.2, 0.1, 1.0, 0.6, 1.0, -2.0]],
        dtype=torch.float32,
    )
    xyz = torch.tensor(rng.uniform(-0.5, 0.5, (1, 400, 3)), dtype=torch.float32)
    floor, scores = torch.tensor([-0.6]), torch.tensor([0.9, 0.4])
    got = model.refine(xyz, floor, boxes, scores, torch.Generator().manual_seed(5))
    with torch.no_grad():
        feats, count = roi_crop(
            xyz, floor, boxes[None], SMALL_HEAD, torch.Generator().manual_seed(5)
        )
        out = model.roi(feats[0], count[0])
    assert torch.equal(got[0], roi_apply(boxes, out))  # version 3's path, bit for bit
    torch.testing.assert_close(got[1], torch.sigmoid(out[:, 0]) * scores)  # "product"


def test_turned_gives_each_box_its_headings_in_order() -> None:
    boxes = torch.tensor(
        [[1.0, 2.0, 0.6, 1.3, 0.7, 1.2, 3.0], [0.0, -1.0, 0.5, 1.0, 0.6, 1.0, -0.2]]
    )
    hyp = turned(boxes, 4)
    assert hyp.shape == (8, 7)
    for m in range(2):
        for k in range(4):
            row = hyp[4 * m + k]
            torch.testing.assert_close(row[:6], boxes[m, :6])
            want = _wrap(float(boxes[m, 6]) + k * math.pi / 2)
            assert abs(_wrap(float(row[6]) - want)) < 1e-6 and -math.pi <= float(row[6]) < math.pi
    assert torch.equal(turned(boxes, 1), boxes) and torch.equal(hyp[::4], boxes)  # k = 0 as is


def _fuse_reference(boxes: np.ndarray, p: np.ndarray, agree_deg: float = 45.0) -> np.ndarray:
    """One proposal at a time, in loops: each hypothesis's support (the p of those within
    agree_deg of it), the best supported (ties: the more probable), the weighted means of it
    and those that agree with it; the size is the first hypothesis's."""
    out = []
    for b, w in zip(boxes, np.maximum(p, 1e-6), strict=True):
        T = len(b)
        near = [[abs(_wrap(b[i, 6] - b[j, 6])) <= np.radians(agree_deg) + 1e-9 for j in range(T)]
                for i in range(T)]
        support = [sum(w[j] for j in range(T) if near[i][j]) for i in range(T)]
        seed = max(range(T), key=lambda i: (round(support[i], 6), w[i]))
        keep = np.array(near[seed])
        ww = np.where(keep, w, 0.0) / np.sum(w[keep])
        yaw = math.atan2(float(np.sum(ww * np.sin(b[:, 6]))), float(np.sum(ww * np.cos(b[:, 6]))))
        out.append([*(ww[:, None] * b[:, :3]).sum(0), *b[0, 3:6], _wrap(yaw)])
    return np.array(out)


def test_fuse_turns_matches_a_reference_and_its_limits() -> None:
    rng = np.random.default_rng(3)
    boxes = rng.normal(0, 1, (50, 4, 7))
    boxes[:, :, 3:6] = boxes[:, :1, 3:6]  # hypotheses of one proposal share its size
    boxes[..., 6] = rng.uniform(-np.pi, np.pi, (50, 4))
    boxes[::2, :, 6] = boxes[::2, :1, 6] + rng.normal(0, 0.3, (25, 4))  # half mostly agree
    p = rng.uniform(0, 1, (50, 4))
    got = fuse_turns(torch.tensor(boxes), torch.tensor(p)).numpy()
    want = _fuse_reference(boxes, p)
    np.testing.assert_allclose(got[:, :6], want[:, :6], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(_wrap(got[:, 6] - want[:, 6]), 0, atol=1e-9)
    assert np.all((got[:, 6] >= -np.pi) & (got[:, 6] < np.pi))
    # Headings either side of +-pi average to pi, not to 0 (vectors, not angles).
    wrap = np.zeros((1, 2, 7))
    wrap[0, :, 6] = [math.pi - 0.1, -math.pi + 0.1]
    yaw = float(fuse_turns(torch.tensor(wrap), torch.ones(1, 2, dtype=torch.float64))[0, 6])
    assert abs(_wrap(yaw - math.pi)) < 1e-9
    # Three that agree outvote one elsewhere, even when that one is the most probable, and
    # the outlier does not pull them.
    four = np.zeros((1, 4, 7))
    four[0, :, 0] = [1.0, 1.2, 1.1, 9.0]
    four[0, :, 6] = [0.1, 0.2, 0.0, 2.5]
    p4 = torch.tensor([[0.96, 0.97, 0.96, 0.99]], dtype=torch.float64)
    got = fuse_turns(torch.tensor(four), p4)[0].numpy()
    np.testing.assert_allclose(got[0], (0.96 * 1.0 + 0.97 * 1.2 + 0.96 * 1.1) / 2.89, rtol=1e-12)
    assert abs(got[6] - 0.1) < 0.05
    # Saturated probabilities (all exactly 1): agreement still decides.
    four[0, 0, 6] = 2.6  # now 0, 1 and 3 agree (about 2.55) and 2 stands alone
    four[0, 1, 6] = 2.55
    got = fuse_turns(torch.tensor(four), torch.ones(1, 4, dtype=torch.float64))[0].numpy()
    assert abs(got[6] - 2.55) < 0.06 and abs(got[0] - (1.0 + 1.2 + 9.0) / 3) < 1e-9
    # Every hypothesis rejected: still defined and finite.
    zero = fuse_turns(torch.tensor(boxes[:2]), torch.zeros(2, 4, dtype=torch.float64))
    assert torch.isfinite(zero).all()


class _KnowingHead(torch.nn.Module):
    """A stand-in head for refine's logic: it knows the true heading and corrects a
    hypothesis within 100 degrees of it exactly, and sends one further off elsewhere with a
    higher probability (what an untrained corner of a real head may do)."""

    def __init__(self, hyp: torch.Tensor, truth_yaw: float) -> None:
        super().__init__()
        self.hyp, self.truth = hyp, truth_yaw

    def forward(self, feats: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
        d = torch.remainder(self.truth - self.hyp[:, 6] + math.pi, 2 * math.pi) - math.pi
        good = d.abs() < math.radians(100)
        corr = torch.where(good, d, torch.full_like(d, 1.0))
        logit = torch.where(good, torch.full_like(d, 2.0), torch.full_like(d, 4.0))
        out = torch.zeros(len(d), 6)
        out[:, 0], out[:, 4], out[:, 5] = logit, torch.cos(corr), torch.sin(corr)
        return out


@pytest.mark.parametrize("off_deg", [0.0, 90.0, 135.0, 180.0, -100.0])
def test_refine_with_turns_corrects_a_proposal_far_off_in_heading(off_deg: float) -> None:
    """With four hypotheses, a proposal 90, 135 or 180 degrees off comes out at the true
    heading when the head corrects those hypotheses near the truth, however sure it is of
    the others; with one (version 3) it cannot."""
    cfg = replace(SMALL_HEAD, roi_turns=4)
    model = VoteNet(cfg).eval()
    xyz, floor, _, _ = _refine_inputs(0)
    truth = 0.7
    boxes = torch.tensor([[0.0, 0.0, 0.6, 1.3, 0.7, 1.2, truth + math.radians(off_deg)]])
    model.roi = _KnowingHead(turned(boxes, 4), truth)
    got, _ = model.refine(xyz, floor, boxes, torch.ones(1))
    assert abs(_wrap(float(got[0, 6]) - truth)) < 1e-5, got
    if abs(off_deg) >= 135:  # one hypothesis, out of the head's reach: stays wrong
        single = VoteNet(replace(SMALL_HEAD, roi_turns=1)).eval()
        single.roi = _KnowingHead(boxes, truth)
        got1, _ = single.refine(xyz, floor, boxes, torch.ones(1))
        assert abs(_wrap(float(got1[0, 6]) - truth)) > 0.5


def test_train_roi_refuses_centres_its_dropout_would_repeat(
    roi_run: RoiRun, tmp_path: Path
) -> None:
    K = read_checkpoint(roi_run.first)["config"]["roi_points"]
    rcfg = RoiTrainConfig(time_budget_min=0.05, max_epochs=1, roi_groups=K, keep_min=0.5)
    with pytest.raises(ValueError, match="repeat"):
        train_roi(roi_run.crops, roi_run.first, tmp_path / "r", rcfg, log=lambda _: None)


def test_refine_with_turns_is_the_fused_head_on_turned_crops() -> None:
    """roi_turns 4: the head runs on the crops of each proposal turned by 0, 90, 180 and 270
    degrees; the boxes are the fused corrections, the score the mean probability (times the
    first stage's)."""
    torch.manual_seed(2)
    cfg = replace(SMALL_HEAD, roi_turns=4)
    model = VoteNet(cfg).eval()
    xyz, floor, boxes, scores = _refine_inputs(2)
    got = model.refine(xyz, floor, boxes, scores, torch.Generator().manual_seed(7))
    with torch.no_grad():
        hyp = turned(boxes, 4)
        feats, count = roi_crop(xyz, floor, hyp[None], cfg, torch.Generator().manual_seed(7))
        out = model.roi(feats[0], count[0])
        p = torch.sigmoid(out[:, 0]).view(5, 4)
        want = fuse_turns(roi_apply(hyp, out).view(5, 4, 7), p)
    torch.testing.assert_close(got[0], want)
    torch.testing.assert_close(got[1], p.mean(-1) * scores)
    assert got[0].shape == (5, 7) and torch.all(got[0][:, 6].abs() <= math.pi + 1e-6)


@pytest.mark.parametrize("bins", [0, 12])
def test_mirror_out_is_the_mirrored_views_box_reflected_back(bins: int) -> None:
    """mirror_out against geometry: a head's output on a crop mirrored through the proposal's
    x-z plane gives a box for the mirrored world; reflecting that box back through the plane
    (centre by the matrix, yaw 2 yaw_b - yaw) is what the mapped output gives on the
    proposal itself. Mirroring twice is the identity."""
    g = torch.Generator().manual_seed(4)
    R = 9
    boxes = torch.cat([torch.rand(R, 3, generator=g) * 4 - 2, 0.5 + torch.rand(R, 3, generator=g),
                       (torch.rand(R, 1, generator=g) * 2 - 1) * math.pi], dim=1).double()
    out = torch.randn(R, 4 + (2 * bins if bins else 2), generator=g).double()
    in_mirror = roi_apply(boxes, out, bins)  # the box the mirrored view sees
    got = roi_apply(boxes, mirror_out(out, bins), bins)
    for b, m, w in zip(boxes, in_mirror, got, strict=True):
        c, s = math.cos(float(b[6])), math.sin(float(b[6]))
        rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        refl = rot @ torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64)) @ rot.T
        torch.testing.assert_close(w[:3], refl @ (m[:3] - b[:3]) + b[:3])
        torch.testing.assert_close(w[3:6], b[3:6])
        assert abs(_wrap(float(w[6]) - (2 * float(b[6]) - float(m[6])))) < 1e-6  # bins: float32
    torch.testing.assert_close(mirror_out(mirror_out(out, bins), bins), out)


@pytest.mark.parametrize("bins", [0, 12])
def test_fuse_views_is_the_mean_of_the_views(bins: int) -> None:
    """fuse_views against a brute force, crop by crop: the mean probability, the mean offset,
    and the heading of the mean vector, or the argmax bin of the mean bin probabilities with
    that bin's mean residual; its heading certainty is the mean posterior's. One view: itself."""
    g = torch.Generator().manual_seed(5)
    V, R = 4, 7
    views = torch.randn(V, R, 4 + (2 * bins if bins else 2), generator=g).double()
    fused = fuse_views(views, bins)
    for r in range(R):
        v = views[:, r].numpy()
        p = (1 / (1 + np.exp(-v[:, 0]))).mean()
        assert abs(float(torch.sigmoid(fused[r, 0])) - p) < 1e-9
        np.testing.assert_allclose(fused[r, 1:4].numpy(), v[:, 1:4].mean(0))
        if bins:
            e = np.exp(v[:, 4:4 + bins] - v[:, 4:4 + bins].max(1, keepdims=True))
            prob = (e / e.sum(1, keepdims=True)).mean(0)
            k = int(np.argmax(prob))
            want = k * 2 * math.pi / bins + v[:, 4 + bins + k].mean() * math.pi / bins
            gap = np.minimum(np.abs(np.arange(bins) - k), bins - np.abs(np.arange(bins) - k))
            near = prob[gap * (2 * math.pi / bins) < math.pi / 2 - 1e-6].sum()
            assert abs(float(heading_certainty(fused[r:r + 1], bins)) - near) < 1e-9
        else:
            want = math.atan2(v[:, 5].mean(), v[:, 4].mean())
        got = float(roi_correction(fused[r:r + 1], bins))
        assert abs(_wrap(got - want)) < 1e-6
    assert torch.equal(fuse_views(views[:1], bins), views[0])


def test_refine_with_draws_and_mirrors_fuses_the_heads_views() -> None:
    """roi_draws 3 with roi_mirror: the first head runs on three draws of each crop (one
    generator, drawn in turn) and on each one's mirror (y negated, mapped back by
    mirror_out); its boxes and score are those of the fused output, as by hand."""
    torch.manual_seed(3)
    cfg = replace(SMALL_HEAD, roi_heading_bins=6, roi_draws=3, roi_mirror=True,
                  roi_heading_score=1.0)
    model = VoteNet(cfg).eval()
    xyz, floor, boxes, scores = _refine_inputs(3)
    got = model.refine(xyz, floor, boxes, scores, torch.Generator().manual_seed(8))
    with torch.no_grad():
        gen = torch.Generator().manual_seed(8)
        views = []
        for _ in range(3):
            feats, count = roi_crop(xyz, floor, boxes[None], cfg, gen)
            views.append(model.roi(feats[0], count[0]))
            m = feats[0].clone()
            m[:, 1] = -m[:, 1]
            views.append(mirror_out(model.roi(m, count[0]), 6))
        out = fuse_views(torch.stack(views), 6)
        want = roi_apply(boxes, out, 6)
        p = torch.sigmoid(out[:, 0]) * heading_certainty(out, 6)
    torch.testing.assert_close(got[0], want)
    torch.testing.assert_close(got[1], p * scores)
    # One view and no mirror: the single-crop path.
    one = VoteNet(replace(cfg, roi_draws=1, roi_mirror=False)).eval()
    one.load_state_dict(model.state_dict())
    b1, _ = one.refine(xyz, floor, boxes, scores, torch.Generator().manual_seed(8))
    with torch.no_grad():
        feats, count = roi_crop(xyz, floor, boxes[None], cfg, torch.Generator().manual_seed(8))
        assert torch.equal(b1, roi_apply(boxes, model.roi(feats[0], count[0]), 6))
    with pytest.raises(ValueError, match="roi_draws"):
        get_config("cpu", roi=True, roi_draws=0)


def test_refine_with_a_second_head_refines_the_first_heads_boxes() -> None:
    """roi2: after the first head, a crop around its boxes, the second head's correction, and
    the score times the second head's probability; the draws continue one generator."""
    torch.manual_seed(4)
    cfg = replace(SMALL_HEAD, roi_groups=8, roi_group_k=4, roi2=True)
    model = VoteNet(cfg).eval()
    assert isinstance(model.roi2, RoiHead) and model.roi2.groups == 0  # roi2_groups 0
    xyz, floor, boxes, scores = _refine_inputs(4)
    got = model.refine(xyz, floor, boxes, scores, torch.Generator().manual_seed(9))
    g = torch.Generator().manual_seed(9)
    with torch.no_grad():
        feats, count = roi_crop(xyz, floor, boxes[None], cfg, g)
        out1 = model.roi(feats[0], count[0])
        b1 = roi_apply(boxes, out1)
        feats, count = roi_crop(xyz, floor, b1[None], cfg, g)
        out2 = model.roi2(feats[0], count[0])
    assert torch.equal(got[0], roi_apply(b1, out2))
    p1, p2 = torch.sigmoid(out1[:, 0]), torch.sigmoid(out2[:, 0])
    torch.testing.assert_close(got[1], p1 * p2 * scores)


def test_refine_with_every_box_far_from_the_cloud() -> None:
    torch.manual_seed(0)
    model = VoteNet(SMALL_HEAD).eval()
    xyz, floor, boxes, scores = _refine_inputs()
    boxes[:, :2] += 50.0  # no point within reach of any box
    refined, p = model.refine(xyz, floor, boxes, scores, torch.Generator().manual_seed(0))
    assert refined.shape == (5, 7) and torch.all((p >= 0) & (p <= 1))


# -----------------------------------------------------------------------------------------
# Crops from a first stage, training the head, detecting with it

CCFG = CropConfig()
ROBOT_FREE = 3  # make_dataset(no_robot_every=4): frame 3 has no robot


@dataclass
class RoiRun:
    data: Path
    first: Path  # the first stage: a random tiny network, score_threshold 0
    crops: list[Path]
    out: Path  # train_roi's folder
    best: Path


@pytest.fixture(scope="module")
def roi_run(tmp_path_factory: pytest.TempPathFactory) -> RoiRun:
    root = tmp_path_factory.mktemp("roi")
    ds = make_dataset(root / "data", 5, seed=3)
    first = write_random_checkpoint(root / "first.pt")
    crops = build_crops([ds.root], first, root / "crops", ccfg=CCFG)
    best = train_roi(
        [root / "crops"],
        first,
        root / "run",
        RoiTrainConfig(time_budget_min=0.05, max_epochs=1, batch_size=16),
        log=lambda _: None,
    )
    return RoiRun(ds.root, first, crops, root / "run", best)


def test_build_crops_labels_and_keeps_an_existing_file(roi_run: RoiRun) -> None:
    assert len(roi_run.crops) == 1 and roi_run.crops[0].exists()
    c = load_crops(roi_run.crops)
    R = len(c["label"])
    cfg = Detector.load(roi_run.first, device="cpu").cfg
    assert c["feats"].shape == (R, ROI_IN, cfg.roi_points) and c["count"].shape == (R,)
    assert set(np.unique(c["frame"])) == set(range(5))  # every frame gave crops
    d = np.linalg.norm(c["boxes"][:, :3] - c["gt"][:, :3], axis=1)
    pos = c["label"] == 1
    assert pos.any() and np.all(d[pos] < CCFG.pos_dist)
    free = c["frame"] == ROBOT_FREE
    assert np.all(c["label"][free] == 0) and np.all(c["gt"][free] == 0)
    robot = ~free
    want = np.where(d < CCFG.pos_dist, 1, np.where(d > CCFG.neg_dist, 0, -1))
    np.testing.assert_array_equal(c["label"][robot], want[robot])
    # Jittered true boxes (score1 -1): jitter_boxes per robot frame, none without a robot.
    for f in range(5):
        n_jit = int((c["score1"][c["frame"] == f] == -1).sum())
        assert n_jit == (0 if f == ROBOT_FREE else CCFG.jitter_boxes), f
    # Proposals: at most roi_proposals per frame, with first-stage scores.
    props = c["score1"] >= 0
    assert np.all(np.bincount(c["frame"][props], minlength=5) <= cfg.roi_proposals)
    assert np.all(c["score1"][props] <= 1)

    mtime = roi_run.crops[0].stat().st_mtime_ns
    again = build_crops([roi_run.data], roi_run.first, roi_run.crops[0].parent, ccfg=CCFG)
    assert again == roi_run.crops and roi_run.crops[0].stat().st_mtime_ns == mtime
    # ... but never one made with other settings: it would pass for what was asked.
    with pytest.raises(ValueError, match="other settings"):
        build_crops([roi_run.data], roi_run.first, roi_run.crops[0].parent,
                    ccfg=replace(CCFG, any_yaw_prob=0.3))
    assert roi_run.crops[0].stat().st_mtime_ns == mtime


def test_train_roi_writes_loadable_checkpoints_with_a_frozen_first_stage(roi_run: RoiRun) -> None:
    assert roi_run.best == roi_run.out / "best.pt"
    base = read_checkpoint(roi_run.first)
    for name in ("best.pt", "last.pt"):
        ckpt = read_checkpoint(roi_run.out / name)
        assert ckpt["config"]["roi"] is True
        model, _ = load_checkpoint(roi_run.out / name)  # strict
        assert isinstance(model.roi, RoiHead)
        assert ckpt["meta"]["roi"]["epoch"] == 0
        # Only the head trained: every first-stage tensor is the base checkpoint's.
        assert set(ckpt["model"]) - set(base["model"]) == {
            k for k in ckpt["model"] if k.startswith("roi.")
        }
        for k, v in base["model"].items():
            assert torch.equal(ckpt["model"][k], v), k
    assert (roi_run.out / "metrics.jsonl").exists()


def test_detect_with_a_second_stage_is_deterministic_and_prunes(roi_run: RoiRun) -> None:
    det = Detector.load(roi_run.best, device="cpu")
    assert det.model.roi is not None
    cloud = Dataset(roi_run.data).sample(0).points
    a, b = det.detect(cloud), det.detect(cloud.copy())
    assert [d.score for d in a] == [d.score for d in b]
    assert all(np.array_equal(x.box, y.box) for x, y in zip(a, b, strict=True))
    ((first, _),) = det.first_stage([cloud])
    assert len(first) > 0  # score_threshold 0: the random first stage always proposes
    assert len(a) <= min(len(first), det.cfg.roi_proposals)
    scores = [d.score for d in a]
    assert scores == sorted(scores, reverse=True) and all(0 <= s <= 1 for s in scores)


def test_train_roi_without_validation_crops(roi_run: RoiRun, tmp_path: Path) -> None:
    # The same crops with frame indices 1..5: none is a multiple of val_every_frames.
    c = dict(np.load(roi_run.crops[0]))
    c["frame"] = c["frame"] + 1
    (tmp_path / "crops").mkdir()
    np.savez(tmp_path / "crops" / "shifted.npz", **c)
    best = _train_quickly(tmp_path / "crops", roi_run.first, tmp_path / "run")
    assert (tmp_path / "run" / "last.pt").exists() and best.parent == tmp_path / "run"


def _train_quickly(crops: Path, first: Path, out: Path) -> Path:
    rcfg = RoiTrainConfig(time_budget_min=0.05, max_epochs=1, batch_size=16)
    return train_roi([crops], first, out, rcfg, log=lambda _: None)


def test_train_roi_grouped_head_trains_loads_and_keeps_its_shape(
    roi_run: RoiRun, tmp_path: Path
) -> None:
    """A new head takes RoiTrainConfig.roi_groups; training on from a checkpoint with a head
    keeps that head's shape whatever roi_groups says."""
    rcfg = RoiTrainConfig(time_budget_min=0.05, max_epochs=1, batch_size=16, roi_groups=8)
    best = train_roi(roi_run.crops, roi_run.first, tmp_path / "g", rcfg, log=lambda _: None)
    model, ckpt = load_checkpoint(best)  # strict
    assert model.cfg.roi_groups == 8 and any(k.startswith("roi.local.") for k in ckpt["model"])
    again = train_roi(roi_run.crops, best, tmp_path / "g2", replace(rcfg, roi_groups=0),
                      log=lambda _: None)
    assert load_checkpoint(again)[0].cfg.roi_groups == 8
    det = Detector.load(best)  # detects, and gives one answer for one cloud
    xyz = synthetic_scene(np.random.default_rng(0), True, 3000)[0]
    a, b = det.detect(xyz), det.detect(xyz)
    assert [d.score for d in a] == [d.score for d in b]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.box, y.box)


def test_export_sets_the_heading_hypotheses_and_refuses_what_it_cannot(
    roi_run: RoiRun, tmp_path: Path
) -> None:
    from tests.test_cli import assert_usage_error, robocal

    res = robocal("export", str(roi_run.best), str(tmp_path / "t4.pt"), "--roi-turns", "4")
    assert res.returncode == 0, res.stderr
    model, ckpt = load_checkpoint(tmp_path / "t4.pt")
    assert model.cfg.roi_turns == 4
    base = read_checkpoint(roi_run.best)
    assert {**ckpt["config"], "roi_turns": 1} == base["config"]  # nothing else changed
    for k, v in base["model"].items():
        assert torch.equal(ckpt["model"][k], v), k
    # --roi-draws / --roi-mirror: the first head's views, nothing else.
    res = robocal("export", str(roi_run.best), str(tmp_path / "v.pt"), "--roi-draws", "3",
                  "--roi-mirror")
    assert res.returncode == 0, res.stderr
    model, ckpt = load_checkpoint(tmp_path / "v.pt")
    assert (model.cfg.roi_draws, model.cfg.roi_mirror) == (3, True)
    assert {**ckpt["config"], "roi_draws": 1, "roi_mirror": False} == \
        {**base["config"], "roi_draws": 1, "roi_mirror": False}
    for k, v in base["model"].items():
        assert torch.equal(ckpt["model"][k], v), k
    # A first stage alone has no hypotheses to set; nothing is written.
    assert_usage_error(robocal("export", str(roi_run.first), str(tmp_path / "x.pt"),
                               "--roi-turns", "4"), "no second stage")
    assert not (tmp_path / "x.pt").exists()
    with pytest.raises(UsageError, match="not an inference setting"):
        export_weights(roi_run.best, tmp_path / "y.pt", {"roi_margin_xy": 0.5})


class _ByHand(NamedTuple):
    boxes: torch.Tensor  # the first stage's best roi_proposals boxes
    xyz: torch.Tensor
    floor: torch.Tensor
    k1: int  # the points the first head's crops drew
    by_hand: torch.Tensor  # both heads run by hand: crop, head, roi_apply, crop, head, apply
    refined: torch.Tensor  # VoteNet.refine's boxes on the same proposals


def _cascade_by_hand(det: Detector, cloud: np.ndarray) -> _ByHand:
    """A two-head cascade's refine against its heads run one after the other by hand, each
    drawing its own points and decoding its own heading, with the generator refine uses."""
    ((first, floor),) = det.first_stage([cloud])
    boxes = torch.tensor(np.stack([d.box for d in first[: det.cfg.roi_proposals]]),
                         dtype=torch.float32)
    xyz, fl = torch.from_numpy(cloud)[None], torch.tensor([floor])
    g = torch.Generator().manual_seed(det.cfg.infer_seed)
    with torch.no_grad():
        feats, count = roi_crop(xyz, fl, boxes[None], det.cfg, g)
        b1 = roi_apply(boxes, det.model.roi(feats[0], count[0]), det.cfg.roi_heading_bins)
        cfg2 = replace(det.cfg, roi_points=det.cfg.roi2_points or det.cfg.roi_points,
                       roi_floor_cut=det.cfg.roi2_floor_cut)
        feats2, count2 = roi_crop(xyz, fl, b1[None], cfg2, g)
        b2 = roi_apply(b1, det.model.roi2(feats2[0], count2[0]), det.cfg.roi2_heading_bins)
        got, _ = det.model.refine(xyz, fl, boxes, torch.ones(len(boxes)),
                                  torch.Generator().manual_seed(det.cfg.infer_seed))
    return _ByHand(boxes, xyz, fl, int(feats.shape[-1]), b2, got)


def test_denser_crops_train_a_head_that_runs_on_as_many_points(
    roi_run: RoiRun, tmp_path: Path
) -> None:
    """CropConfig.points crops K points whatever the first stage's roi_points; a new head
    trained on them runs with K; a head trained on one K does not go on training on
    another; stacked, each head draws its own (export --roi-points, --roi2-points set them)."""
    from tests.test_cli import robocal

    base_k = Detector.load(roi_run.first, device="cpu").cfg.roi_points
    k = 2 * base_k
    (dense,) = build_crops([roi_run.data], roi_run.first, tmp_path / "crops",
                           ccfg=replace(CCFG, points=k))
    c = load_crops([dense])
    assert c["feats"].shape[1:] == (ROI_IN, k)
    sparse = load_crops(roi_run.crops)  # the same frames, boxes and labels, fewer points
    np.testing.assert_array_equal(c["boxes"], sparse["boxes"])
    np.testing.assert_array_equal(c["label"], sparse["label"])
    np.testing.assert_array_equal(c["count"], sparse["count"])
    best = _train_quickly(tmp_path / "crops", roi_run.first, tmp_path / "run")
    model, _ = load_checkpoint(best)
    assert model.cfg.roi_points == k and model.cfg.roi
    with pytest.raises(ValueError, match=f"crops {base_k} points, the crops hold {k}"):
        _train_quickly(tmp_path / "crops", roi_run.best, tmp_path / "run2")
    with pytest.raises(ValueError, match="crops of different sizes"):
        load_crops([dense, *roi_run.crops])
    # The sparse head stacks behind the dense one and draws its own K; export sets either.
    det = Detector.load(export_weights(best, tmp_path / "cascade.pt", then=roi_run.best))
    assert (det.cfg.roi_points, det.cfg.roi2_points) == (k, base_k)
    cloud = Dataset(roi_run.data).sample(0).points
    c = _cascade_by_hand(det, cloud)
    assert c.k1 == k
    torch.testing.assert_close(c.refined, c.by_hand)
    res = robocal("export", str(tmp_path / "cascade.pt"), str(tmp_path / "k.pt"),
                  "--roi-points", str(base_k), "--roi2-points", str(k))
    assert res.returncode == 0, res.stderr
    assert read_checkpoint(tmp_path / "k.pt")["config"] == {
        **read_checkpoint(tmp_path / "cascade.pt")["config"], "roi_points": base_k,
        "roi2_points": k}
    assert isinstance(det.detect(Dataset(roi_run.data).sample(0).points), list)


def test_a_crops_first_slots_are_the_crop_of_fewer_points() -> None:
    """What RoiTrainConfig.points relies on: with the same draw, the first K' slots of a
    K-point crop are the K'-point crop (fewer inside than K': repeated alike), and the count
    is every point inside either way."""
    rng = np.random.default_rng(4)
    xyz = torch.tensor(rng.uniform(-3, 3, (1, 20000, 3)), dtype=torch.float32)
    boxes = torch.tensor([[[0.0, 0.0, 0.0, 1.3, 0.7, 1.2, 0.4], [2.8, 2.8, 2.8, 1.3, 0.7, 1.2,
                                                                 -1.0]]])
    floor = torch.tensor([-3.0])
    cfg = get_config("cpu", roi=True, roi_points=512)
    big, n_big = roi_crop(xyz, floor, boxes, cfg, torch.Generator().manual_seed(7))
    small, n_small = roi_crop(xyz, floor, boxes, replace(cfg, roi_points=128),
                              torch.Generator().manual_seed(7))
    assert n_big.tolist() == n_small.tolist() and n_big[0, 0] > 128 and n_big[0, 1] < 128
    torch.testing.assert_close(big[..., :128], small, rtol=0, atol=0)


def test_resampled_crops_are_k_distinct_points_of_each_crop_or_its_repeats() -> None:
    """RoiTrainConfig.resample: a crop holding at least k distinct points gives k of them,
    none twice, different from draw to draw; one holding fewer gives every one of them, then
    repeats in order (what roi_crop draws with K = k); none, zeros."""
    rng = np.random.default_rng(0)
    held, k = 64, 16
    count = torch.tensor([0, 5, 16, 40, 64, 500])
    feats = torch.zeros(len(count), ROI_IN, held)
    for i, c in enumerate(count.tolist()):
        pts = torch.tensor(rng.uniform(-1, 1, (ROI_IN, max(c, 1))), dtype=torch.float32)
        n = min(c, held)
        feats[i] = pts[:, torch.arange(held) % max(n, 1)] if c else 0.0
    a, ca = resample_crops(feats, count, k, torch.Generator().manual_seed(1))
    b, _ = resample_crops(feats, count, k, torch.Generator().manual_seed(2))
    assert torch.equal(ca, count)  # no floor cut: the region's count as it was
    assert a.shape == (len(count), ROI_IN, k)
    for i, c in enumerate(count.tolist()):
        n = min(c, held)
        if n == 0:
            assert torch.all(a[i] == 0)
            continue
        distinct = {tuple(p) for p in feats[i, :, :n].T.tolist()}
        got = [tuple(p) for p in a[i].T.tolist()]
        if n < k:  # all of them, then repeated in order
            assert set(got) == distinct
            torch.testing.assert_close(a[i], a[i][:, torch.arange(k) % n], rtol=0, atol=0)
            continue
        assert len(set(got)) == k and set(got) <= distinct  # k of its points, none twice
        if n > k:
            assert not torch.equal(a[i], b[i])


@pytest.mark.parametrize("floor_cut", [0.0, 0.25])
def test_resampling_a_crop_that_holds_its_whole_region_is_roi_crop(floor_cut: float) -> None:
    """resample_crops against ground truth: a crop holding every point of its region (count
    <= H), redrawn with k points and the floor cut, is exactly roi_crop with K = k and
    roi_floor_cut on the same draw (the first k drawable points in the cloud's random order,
    repeated in order where fewer), counts included."""
    xyz, floor, boxes = _random_cloud_and_boxes(6, n=400)
    k = 40
    big = replace(CROP_CFG, roi_points=512)  # more than any region holds
    feats, count = roi_crop(xyz, floor, boxes, big, torch.Generator().manual_seed(3))
    assert int(count.max()) <= 512
    want, want_n = roi_crop(xyz, floor, boxes, replace(big, roi_points=k,
                                                       roi_floor_cut=floor_cut),
                            torch.Generator().manual_seed(3))
    got, got_n = resample_crops(feats.flatten(0, 1), count.flatten(), k, None, floor_cut)
    torch.testing.assert_close(got, want.flatten(0, 1), rtol=0, atol=1e-6)
    assert torch.equal(got_n, want_n.flatten())
    n = want_n.flatten()
    assert (n >= k).any() and ((n > 0) & (n < k)).any() and (n == 0).any()  # every case
    if floor_cut:
        assert (want_n < count).any()  # the cut left points out


def test_plane_cut_keeps_each_crops_lowest_share_along_its_normal() -> None:
    """plane_cut against a brute-force loop: of each crop's valid slots, the ceil(keep * n)
    with the smallest projection on its normal (ties to the lower slot), nothing else."""
    g = torch.Generator().manual_seed(0)
    R, H = 40, 50
    xyz = torch.randint(-4, 5, (R, 3, H), generator=g).float() / 4  # ties on purpose
    valid = torch.arange(H)[None] < torch.randint(0, H + 1, (R, 1), generator=g)
    normal = torch.randn(R, 3, generator=g)
    normal = normal / normal.norm(dim=1, keepdim=True)
    keep = torch.rand(R, generator=g).clamp_min(0.01)
    keep[:3] = torch.tensor([1.0, 0.01, 0.5])
    got = plane_cut(xyz, valid, normal, keep)
    for r in range(R):
        slots = [h for h in range(H) if valid[r, h]]
        s = {h: float(normal[r] @ xyz[r, :, h]) for h in slots}
        ranked = sorted(slots, key=lambda h: (s[h], h))
        want = set(ranked[:int(torch.ceil(keep[r] * len(slots)))])  # float32, as the code
        assert {h for h in range(H) if got[r, h]} == want, r
    assert int(got[0].sum()) == int(valid[0].sum())  # keep 1: every valid slot


def test_random_cuts_cut_the_share_asked_by_a_half_space_and_resample_draws_what_is_left(
) -> None:
    """random_cuts: with prob 0 every crop keeps its points; with prob 1 each keeps a share
    in [keep_min, 1) of them, on one side of a plane (the generator's normal). resample_crops
    with the kept slots draws only those, and scales the count by the share kept."""
    rng = np.random.default_rng(0)
    R, H, k = 30, 64, 16
    count = torch.tensor(rng.integers(20, 200, R))
    feats = torch.tensor(rng.uniform(-1, 1, (R, ROI_IN, H)), dtype=torch.float32)
    valid = torch.arange(H)[None] < count.clamp(max=H)[:, None]
    assert torch.equal(random_cuts(feats, count, torch.Generator().manual_seed(1), 0.0, 0.25),
                       valid)
    kept = random_cuts(feats, count, torch.Generator().manual_seed(1), 1.0, 0.25)
    normal = torch.randn(R, 3, generator=torch.Generator().manual_seed(1))  # its first draw
    share = kept.sum(1) / valid.sum(1)
    assert torch.all(kept <= valid) and torch.all(share >= 0.25) and torch.all(share <= 1)
    assert share.min() < 0.5 and share.max() > 0.8
    for r in range(R):
        s, dropped = normal[r] @ feats[r, :3], valid[r] & ~kept[r]
        assert not dropped.any() or s[kept[r]].max() <= s[dropped].min(), r
    out, n = resample_crops(feats, count, k, torch.Generator().manual_seed(2), 0.0, kept)
    for r in range(R):
        allowed = {tuple(p) for p in feats[r, :, kept[r]].T.tolist()}
        assert {tuple(p) for p in out[r].T.tolist()} <= allowed
    full = count <= H  # the crop holds its region: the count is what is left exactly
    assert torch.equal(n[full], kept.sum(1)[full])
    assert torch.equal(n[~full], torch.round(count[~full] * share[~full]).long())
    assert full.any() and (~full).any()
    # With the floor cut the share is of the points above it, the floor's never kept.
    above = valid & (feats[:, 3] * 2.0 >= 0.5)
    kept = random_cuts(feats, count, torch.Generator().manual_seed(1), 1.0, 0.25, 0.5)
    assert torch.all(kept <= above)
    assert torch.all(kept.sum(1) >= torch.ceil(0.25 * above.sum(1)))


def test_mirrored_crops_are_the_crops_of_the_mirrored_cloud_and_negate_the_targets() -> None:
    """mirror_crops against ground truth: reflecting the cloud and the true box through a
    proposal's x-z plane and cropping again gives the crop with y negated (same draw: the
    region is symmetric in y); the truth's targets are the old ones with the offset's y and
    the heading correction negated; mirroring twice is the identity."""
    xyz, floor, boxes = _random_cloud_and_boxes(3, n=2000, m=5)
    cfg = CROP_CFG
    bt, gt = _boxes_and_truths(5, r=boxes.shape[1])
    bt, gt = boxes[0].double(), gt.double()
    gt[:, :3] = bt[:, :3] + 0.2 * (gt[:, :3] - gt[:, :3].mean(0))  # near each proposal
    inside = 0
    for j in range(len(bt)):
        box = bt[j:j + 1]
        # The reflection through the proposal's x-z plane, in the cloud's frame (brute force)
        c, s = math.cos(float(box[0, 6])), math.sin(float(box[0, 6]))
        rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        refl = rot @ torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64)) @ rot.T
        cloud = xyz[:1].double()
        mirrored = (cloud - box[:, :3]) @ refl.T + box[:, :3]
        f, n = roi_crop(cloud.float(), floor[:1], box[None].float(), cfg,
                        torch.Generator().manual_seed(9))
        fm, nm = roi_crop(mirrored.float(), floor[:1], box[None].float(), cfg,
                          torch.Generator().manual_seed(9))
        assert n.tolist() == nm.tolist()
        inside += int(n.sum() > 0)
        got, g_m = mirror_crops(f[0], box.float(), gt[j:j + 1].float())
        torch.testing.assert_close(got, fm[0], rtol=0, atol=1e-5)
        # The truth reflected as the cloud was: its centre by the matrix, its yaw mirrored
        want_c = (gt[j:j + 1, :3] - box[:, :3]) @ refl.T + box[:, :3]
        torch.testing.assert_close(g_m[:, :3].double(), want_c, rtol=0, atol=1e-5)
        fwd = torch.stack([torch.cos(gt[j, 6]), torch.sin(gt[j, 6]), torch.tensor(0.0).double()])
        want_fwd = refl @ fwd
        err = _wrap(float(g_m[0, 6]) - math.atan2(float(want_fwd[1]), float(want_fwd[0])))
        assert abs(err) < 1e-5
    assert inside >= 3  # crops with points in them
    offset, heading = roi_targets(bt, gt)
    _, g_m = mirror_crops(torch.zeros(len(bt), ROI_IN, 4, dtype=torch.float64), bt, gt)
    offset_m, heading_m = roi_targets(bt, g_m)
    flip = torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(offset_m, offset * flip)
    torch.testing.assert_close(heading_m, heading * flip[:2])
    torch.testing.assert_close(g_m[:, 3:6], gt[:, 3:6])
    _, back = mirror_crops(torch.zeros(len(bt), ROI_IN, 4, dtype=torch.float64), bt, g_m)
    torch.testing.assert_close(back[:, :6], gt[:, :6])
    assert np.abs(_wrap((back[:, 6] - gt[:, 6]).numpy())).max() < 1e-9


def test_a_head_with_heading_bins_trains_on_fewer_points_and_stacks_either_way(
    roi_run: RoiRun, tmp_path: Path
) -> None:
    """train-roi --heading-bins H --points K': a new head with H bins drawing K' of the
    crops' points; stacked before or after a direct head, each keeps its own heading and
    the cascade is the two heads run by hand."""
    from tests.test_cli import robocal

    held = Detector.load(roi_run.first, device="cpu").cfg.roi_points
    fewer = held // 2
    res = robocal("train-roi", *map(str, roi_run.crops), "--checkpoint", str(roi_run.first),
                  "--out", str(tmp_path / "bins"), "--heading-bins", "6", "--points",
                  str(fewer), "--groups", "4", "--time-budget", "0.05", "--threads", "1")
    assert res.returncode == 0, res.stderr
    best = tmp_path / "bins" / "best.pt"
    model, _ = load_checkpoint(best)
    assert (model.cfg.roi_heading_bins, model.cfg.roi_points) == (6, fewer)
    assert model.roi.fc[-1].out_features == 4 + 12
    with pytest.raises(ValueError, match=f"points {held + 1}: the crops hold {held}"):
        train_roi(roi_run.crops, roi_run.first, tmp_path / "x",
                  RoiTrainConfig(time_budget_min=0.05, points=held + 1), log=lambda _: None)
    # Resampled points and mirrored crops: the same head's shape, trained on with either.
    res = robocal("train-roi", *map(str, roi_run.crops), "--checkpoint", str(roi_run.first),
                  "--out", str(tmp_path / "aug"), "--heading-bins", "6", "--points",
                  str(fewer), "--groups", "4", "--time-budget", "0.05", "--threads", "1",
                  "--resample-points", "--mirror", "0.5", "--cut", "0.5")
    assert res.returncode == 0, res.stderr
    aug, _ = load_checkpoint(tmp_path / "aug" / "best.pt")
    assert (aug.cfg.roi_heading_bins, aug.cfg.roi_points) == (6, fewer)
    meta = read_checkpoint(tmp_path / "aug" / "best.pt")["meta"]["roi"]["roi_train_config"]
    assert (meta["resample"], meta["mirror_prob"], meta["cut_prob"]) == (True, 0.5, 0.5)
    # A head whose crops leave the floor out (--floor-cut) keeps its cut first or second in a
    # cascade, and the cascade is its heads run by hand, each with its own cut.
    res = robocal("train-roi", *map(str, roi_run.crops), "--checkpoint", str(roi_run.first),
                  "--out", str(tmp_path / "cut"), "--heading-bins", "6", "--points",
                  str(fewer), "--groups", "4", "--time-budget", "0.05", "--threads", "1",
                  "--floor-cut", "0.05")
    assert res.returncode == 0, res.stderr
    cut = tmp_path / "cut" / "best.pt"
    assert load_checkpoint(cut)[0].cfg.roi_floor_cut == 0.05
    for first, then, cuts in ((cut, roi_run.best, (0.05, 0.0)), (roi_run.best, cut, (0.0, 0.05))):
        det = Detector.load(export_weights(first, tmp_path / "c.pt", then=then), device="cpu")
        assert (det.cfg.roi_floor_cut, det.cfg.roi2_floor_cut) == cuts
        c = _cascade_by_hand(det, Dataset(roi_run.data).sample(0).points)
        torch.testing.assert_close(c.refined, c.by_hand)
    res = robocal("train-roi", *map(str, roi_run.crops), "--out", str(tmp_path / "y"),
                  "--heading-bins", "1")
    assert res.returncode == 2 and "--heading-bins 1" in res.stderr
    cloud = Dataset(roi_run.data).sample(0).points
    for first, then, bins in ((best, roi_run.best, (6, 0)), (roi_run.best, best, (0, 6))):
        det = Detector.load(export_weights(first, tmp_path / "c.pt", then=then), device="cpu")
        assert (det.cfg.roi_heading_bins, det.cfg.roi2_heading_bins) == bins
        c = _cascade_by_hand(det, cloud)
        torch.testing.assert_close(c.refined, c.by_hand)
        assert isinstance(det.detect(cloud), list)
    # --roi-heading-score: the same boxes, each score times the first head's certainty ** g
    cascade = export_weights(best, tmp_path / "c.pt", then=roi_run.best)
    scored = Detector.load(export_weights(cascade, tmp_path / "s.pt", {"roi_heading_score": 2.0}),
                           device="cpu")
    base = Detector.load(cascade, device="cpu")
    boxes, xyz, fl = _cascade_by_hand(base, cloud)[:3]
    ones = torch.ones(len(boxes))
    with torch.no_grad():
        b_base, p_base = base.model.refine(xyz, fl, boxes, ones, torch.Generator().manual_seed(0))
        b_s, p_s = scored.model.refine(xyz, fl, boxes, ones, torch.Generator().manual_seed(0))
        feats, count = roi_crop(xyz, fl, boxes[None], base.cfg, torch.Generator().manual_seed(0))
        q = heading_certainty(base.model.roi(feats[0], count[0]), 6)
    torch.testing.assert_close(b_s, b_base)
    torch.testing.assert_close(p_s, p_base * q ** 2)
    with pytest.raises(UsageError, match="roi_heading_score"):
        export_weights(roi_run.best, tmp_path / "x.pt", {"roi_heading_score": 1.0})


def test_export_then_stacks_a_head_on_the_same_first_stage(
    roi_run: RoiRun, tmp_path: Path
) -> None:
    from tests.test_cli import assert_usage_error, robocal

    rcfg = RoiTrainConfig(time_budget_min=0.05, max_epochs=1, batch_size=16, roi_groups=8)
    grouped = train_roi(roi_run.crops, roi_run.first, tmp_path / "g", rcfg, log=lambda _: None)
    out = tmp_path / "cascade.pt"
    res = robocal("export", str(grouped), str(out), "--then", str(roi_run.best))
    assert res.returncode == 0, res.stderr
    model, ckpt = load_checkpoint(out)  # strict
    assert model.cfg.roi_groups == 8 and model.cfg.roi2 and model.cfg.roi2_groups == 0
    a, b = read_checkpoint(grouped)["model"], read_checkpoint(roi_run.best)["model"]
    for k, v in a.items():
        assert torch.equal(ckpt["model"][k], v), k
    for k, v in b.items():
        if k.startswith("roi."):
            assert torch.equal(ckpt["model"]["roi2." + k[4:]], v), k
    assert ckpt["meta"]["roi2"]["from"] == str(roi_run.best)
    det = Detector.load(out)
    assert isinstance(det.detect(synthetic_scene(np.random.default_rng(1), True, 3000)[0]), list)
    # A grouped second head keeps its own shape.
    res = robocal("export", str(roi_run.best), str(tmp_path / "rev.pt"), "--then", str(grouped))
    assert res.returncode == 0, res.stderr
    rev = Detector.load(tmp_path / "rev.pt")
    assert rev.cfg.roi_groups == 0 and rev.cfg.roi2_groups == 8
    assert rev.model.roi2 is not None and rev.model.roi2.groups == 8
    assert isinstance(rev.detect(synthetic_scene(np.random.default_rng(2), True, 3000)[0]), list)
    # Refused, nothing written: a first stage alone, a cascade already, itself, a head run
    # with hypotheses, other settings, another first stage.
    for then, why in ((roi_run.first, "no second stage"), (out, "already has a second head"),
                      (grouped, "the same checkpoint")):
        assert_usage_error(robocal("export", str(grouped), str(tmp_path / "x.pt"), "--then",
                                   str(then)), why)
    export_weights(roi_run.best, tmp_path / "t4.pt", {"roi_turns": 4})
    with pytest.raises(UsageError, match="runs once on one hypothesis"):
        export_weights(grouped, tmp_path / "x.pt", then=tmp_path / "t4.pt")
    for views in ({"roi_draws": 2}, {"roi_mirror": True}):
        export_weights(roi_run.best, tmp_path / "v2.pt", views)
        with pytest.raises(UsageError, match="runs once on one view"):
            export_weights(grouped, tmp_path / "x.pt", then=tmp_path / "v2.pt")
    floor = read_checkpoint(roi_run.best)
    floor["config"]["floor_percentile"] = 5.0  # its crops' heights from another floor
    torch.save(floor, tmp_path / "floor.pt")
    with pytest.raises(UsageError, match=r"settings differ in \['floor_percentile'\]"):
        export_weights(grouped, tmp_path / "x.pt", then=tmp_path / "floor.pt")
    shifted = read_checkpoint(roi_run.best)
    k0 = next(k for k in shifted["model"] if not k.startswith("roi."))
    shifted["model"][k0] = shifted["model"][k0] + 1
    torch.save(shifted, tmp_path / "shifted.pt")
    with pytest.raises(UsageError, match="first stages differ"):
        export_weights(grouped, tmp_path / "x.pt", then=tmp_path / "shifted.pt")
    assert not (tmp_path / "x.pt").exists()
    # A cascade is not trained on: each head is trained alone, then stacked.
    rcfg0 = RoiTrainConfig(time_budget_min=0.05, max_epochs=1, batch_size=16)
    with pytest.raises(ValueError, match="cascade"):
        train_roi(roi_run.crops, out, tmp_path / "c", rcfg0, log=lambda _: None)


def test_export_heads_from_grafts_version_4s_heads_onto_a_first_stage(tmp_path: Path) -> None:
    """Version 4 is version 2's first stage under two heads, so grafting version 4's heads
    onto version 2 must give version 4 back, tensor for tensor and setting for setting."""
    from tests.test_cli import assert_usage_error, robocal

    v2 = DEFAULT_WEIGHTS.with_name("husky_iiwa-v2.pt")
    V4 = DEFAULT_WEIGHTS.with_name("husky_iiwa-v4.pt")
    out = tmp_path / "graft.pt"
    res = robocal("export", str(v2), str(out), "--heads-from", str(V4))
    assert res.returncode == 0, res.stderr
    got, v4 = read_checkpoint(out), read_checkpoint(V4)
    # (as configs: a field added since version 4 was saved reads as its default)
    assert VoteNetConfig.from_dict(got["config"]) == VoteNetConfig.from_dict(v4["config"])
    assert got["model"].keys() == v4["model"].keys()
    for k, v in v4["model"].items():
        assert torch.equal(got["model"][k], v), k
    assert got["meta"]["heads_from"] == str(V4)
    assert got["meta"]["roi2"] == v4["meta"]["roi2"]
    # The first stage's tensors are the graft's own: a changed one stays changed.
    moved = read_checkpoint(v2)
    k0 = next(iter(moved["model"]))
    moved["model"][k0] = moved["model"][k0] + 1
    torch.save(moved, tmp_path / "moved.pt")
    export_weights(tmp_path / "moved.pt", out, heads_from=V4)
    assert torch.equal(read_checkpoint(out)["model"][k0], moved["model"][k0])
    # Refused, nothing written: onto a second stage, from a first stage alone, another floor,
    # another backbone, both --then and --heads-from.
    bad = tmp_path / "x.pt"
    for src, heads, why in ((V4, V4, "already has a second stage"),
                            (v2, v2, "no second stage to graft")):
        assert_usage_error(robocal("export", str(src), str(bad), "--heads-from", str(heads)),
                           why)
    floor = read_checkpoint(v2)
    floor["config"]["floor_percentile"] = 5.0
    torch.save(floor, tmp_path / "floor.pt")
    with pytest.raises(UsageError, match=r"differ in \['floor_percentile'\]"):
        export_weights(tmp_path / "floor.pt", bad, heads_from=V4)
    wide = read_checkpoint(v2)
    wide["model"][k0] = torch.zeros(wide["model"][k0].shape[0] + 1, *wide["model"][k0].shape[1:])
    torch.save(wide, tmp_path / "wide.pt")
    with pytest.raises(UsageError, match="the first stage's tensors"):
        export_weights(tmp_path / "wide.pt", bad, heads_from=V4)
    with pytest.raises(UsageError, match="one at a time"):
        export_weights(v2, bad, then=V4, heads_from=V4)
    assert not bad.exists()


def test_export_no_heads_gives_the_first_stage_that_the_heads_graft_back_onto(
    tmp_path: Path,
) -> None:
    """--no-heads strips the shipped weights to their first stage (the heads' tensors gone,
    roi off, every first-stage tensor kept); grafting their heads back gives them again."""
    from tests.test_cli import assert_usage_error, robocal

    first = tmp_path / "first.pt"
    res = robocal("export", str(DEFAULT_WEIGHTS), str(first), "--no-heads")
    assert res.returncode == 0, res.stderr
    got, v5 = read_checkpoint(first), read_checkpoint(DEFAULT_WEIGHTS)
    assert not got["config"]["roi"] and not got["config"]["roi2"]
    assert not any(k.startswith(("roi.", "roi2.")) for k in got["model"])
    assert "roi" not in got["meta"] and "heads_from" not in got["meta"]
    for k, v in got["model"].items():
        assert torch.equal(v, v5["model"][k]), k
    model, _ = load_checkpoint(first)  # strict: loads as a first stage alone
    assert model.roi is None and model.roi2 is None
    back = export_weights(first, tmp_path / "back.pt", heads_from=DEFAULT_WEIGHTS)
    again = read_checkpoint(back)
    assert VoteNetConfig.from_dict(again["config"]) == VoteNetConfig.from_dict(v5["config"])
    assert again["model"].keys() == v5["model"].keys()
    for k, v in v5["model"].items():
        assert torch.equal(again["model"][k], v), k
    # Refused, nothing written: a first stage alone already; with anything to put on it.
    assert_usage_error(robocal("export", str(first), str(tmp_path / "x.pt"), "--no-heads"),
                       "a first stage alone already")
    with pytest.raises(UsageError, match="nothing to stack"):
        export_weights(DEFAULT_WEIGHTS, tmp_path / "x.pt", {"roi_points": 1024}, no_heads=True)
    assert not (tmp_path / "x.pt").exists()


def test_train_roi_ignores_build_crops_temporary_files(roi_run: RoiRun, tmp_path: Path) -> None:
    crops = tmp_path / "crops"
    crops.mkdir()
    real = crops / roi_run.crops[0].name
    shutil.copy(roi_run.crops[0], real)
    # What an interrupted build_crops leaves: the start of its temporary file.
    (crops / f".{real.name}.tmp.npz").write_bytes(real.read_bytes()[:200])
    _train_quickly(crops, roi_run.first, tmp_path / "run")
    meta = read_checkpoint(tmp_path / "run" / "last.pt")["meta"]["roi"]
    assert meta["crops"] == [str(real)]


# -----------------------------------------------------------------------------------------
# label_boxes, jittered_boxes


def test_label_boxes_near_between_far_and_no_robot() -> None:
    gt = np.array([[0.0, 0.0, 0.6, 1.3, 0.7, 1.2, 0.0], [5.0, 0.0, 0.6, 1.3, 0.7, 1.2, 1.0]])
    boxes = np.zeros((5, 7))
    boxes[:, :3] = [
        [0.1, 0.0, 0.6],
        [0.0, 0.45, 0.6],
        [2.5, 0.0, 0.6],
        [5.0, 0.2, 0.6],
        [4.0, 0.0, 0.6],
    ]
    label, near = label_boxes(boxes, gt, CCFG)
    assert label.dtype == np.int8
    np.testing.assert_array_equal(label, [1, -1, 0, 1, 0])
    assert near.dtype == np.float32
    np.testing.assert_allclose(near, gt[[0, 0, 0, 1, 1]], rtol=1e-6)  # the nearest true box
    label, near = label_boxes(boxes, np.zeros((0, 7)), CCFG)
    assert np.all(label == 0) and near.shape == (5, 7) and np.all(near == 0)


def test_jittered_boxes_counts_wrapping_and_flips() -> None:
    gt = np.array([[0.0, 1.0, 0.6, 1.3, 0.7, 1.2, 3.1], [2.0, 1.0, 0.6, 1.3, 0.7, 1.2, -3.1]])
    rng = np.random.default_rng(0)
    b = jittered_boxes(gt, 50, rng, CCFG)
    assert b.shape == (100, 7)
    assert np.all((b[:, 6] >= -np.pi) & (b[:, 6] < np.pi))
    np.testing.assert_array_equal(b[:, 3:6], np.repeat(gt[:, 3:6], 50, axis=0))  # size kept
    np.testing.assert_array_equal(b[:50, :2].mean(0).round(0), gt[0, :2])  # near its own box
    assert jittered_boxes(gt, 0, rng, CCFG).shape == (0, 7)
    assert jittered_boxes(np.zeros((0, 7)), 3, rng, CCFG).shape == (0, 7)
    # No jitter: the copies are the truth; every one flipped: turned by exactly pi.
    still = replace(CCFG, jitter_xy=0, jitter_z=0, jitter_yaw_deg=0, flip_prob=0)
    np.testing.assert_allclose(jittered_boxes(gt, 2, rng, still), np.repeat(gt, 2, axis=0))
    flipped = jittered_boxes(gt, 2, rng, replace(still, flip_prob=1.0))
    np.testing.assert_allclose(_wrap(flipped[:, 6] - np.repeat(gt[:, 6], 2) - np.pi), 0, atol=1e-12)


def test_jittered_boxes_any_heading_keeps_the_rest_of_the_draw() -> None:
    gt = np.array([[0.0, 1.0, 0.6, 1.3, 0.7, 1.2, 3.1], [2.0, 1.0, 0.6, 1.3, 0.7, 1.2, -0.5]])
    plain = jittered_boxes(gt, 1000, np.random.default_rng(4), CCFG)
    anyh = jittered_boxes(gt, 1000, np.random.default_rng(4), replace(CCFG, any_yaw_prob=1.0))
    # The same positions (drawn first); every heading replaced by one uniform about the truth.
    np.testing.assert_array_equal(anyh[:, :6], plain[:, :6])
    err = _wrap(anyh[:, 6] - np.repeat(gt[:, 6], 1000))
    quarter = np.histogram(err, bins=4, range=(-np.pi, np.pi))[0] / len(err)
    assert np.all((quarter > 0.2) & (quarter < 0.3)), quarter
    assert np.all((anyh[:, 6] >= -np.pi) & (anyh[:, 6] < np.pi))
    some = jittered_boxes(gt, 1000, np.random.default_rng(4), replace(CCFG, any_yaw_prob=0.25))
    changed = np.mean(some[:, 6] != plain[:, 6])
    assert 0.2 < changed < 0.3, changed


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_region_select_kernel_matches_the_torch_path(seed: int) -> None:
    """The CPU scan (numba) and the batched torch path (what CUDA runs) keep the same
    points in the same order, and count the same, for boxes dense and sparse in points."""
    g = torch.Generator().manual_seed(seed)
    B, N, M, K = 2, 3000, 5, 64
    xyz = torch.rand(B, N, 3, generator=g) * torch.tensor([4.0, 4.0, 2.0]) - 2.0
    boxes = torch.cat([torch.rand(B, M, 3, generator=g) * 3 - 1.5,
                       torch.tensor([1.31, 0.7, 1.24]).expand(B, M, 3),
                       torch.rand(B, M, 1, generator=g) * 6.3 - 3.15], dim=-1)
    offset = torch.rand(B, M, 3, generator=g) * 0.4 - 0.2
    half = torch.rand(B, M, 3, generator=g) * 0.6 + 0.05  # some regions hold < K points
    half[:, 0] = 1.0  # and one more than K
    order = torch.randperm(N, generator=g)
    idx, count = region_select(xyz, boxes, offset, half, order, K)
    ref_idx, ref_count = region_select_naive(xyz, boxes, offset, half, order, K)
    assert torch.equal(count, ref_count)
    assert (count < K).any() and (count > K).any()
    assert torch.equal(idx, ref_idx)
