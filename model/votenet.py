"""A single-class VoteNet for one robot in an upright point cloud, as in the seed paper.

Top to bottom: the config (``paper`` and ``cpu`` are one switch apart), the PointNet++ backbone
(4 set abstraction + 2 feature propagation layers), the voting module, the proposal module,
the optional second stage (a PointNet on each proposal's points, in its own frame: robot or
not, centre and heading corrected), the decoding of proposals into boxes and scores, and the
losses. Sizes follow votenet's
models/backbone_module.py, voting_module.py and proposal_module.py (facebookresearch/votenet);
the loss follows the paper: L = 100 L_vote + L_box + 20 L_sem.

Shapes: B clouds, N input points, S seeds, P proposals, K ground-truth boxes (padded), C
feature channels. Points are (B, N, 3) ``xyz``; features are channels-first (B, C, N) like the
reference, so 1x1 convolutions are the shared MLPs. Boxes are ``[cx, cy, cz, l, w, h, yaw]``
(robocal/geometry/boxes.py), yaw over the full circle.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from robocal.model.pointops import (
    ball_query,
    furthest_point_sample,
    gather_points,
    group_points,
    region_select,
    three_interpolate,
    three_nn,
)

# -----------------------------------------------------------------------------------------
# Config


@dataclass(frozen=True)
class VoteNetConfig:
    """Everything that shapes the network, its loss and its decoding (not the optimiser)."""

    name: str = "paper"
    # Input. Training clouds are subsampled to num_points; inference to infer_points (None:
    # the whole cloud, as the paper tests at batch 1).
    num_points: int = 25000
    infer_points: int | None = None
    floor_percentile: float = 0.99  # percent; floor = this percentile of z, as the reference
    # Backbone: 4 set abstraction layers (points, radius m, samples, MLP), 2 FP layers.
    sa_npoint: tuple[int, ...] = (2048, 1024, 512, 256)
    sa_radius: tuple[float, ...] = (0.2, 0.4, 0.8, 1.2)
    sa_nsample: tuple[int, ...] = (64, 32, 16, 16)
    sa_mlp: tuple[tuple[int, ...], ...] = ((64, 64, 128), (128, 128, 256), (128, 128, 256),
                                           (128, 128, 256))
    fp_mlp: tuple[tuple[int, ...], ...] = ((256, 256), (256, 256))
    # Proposals: vote clusters (FPS over votes, ball query), a PointNet, a 3-layer head.
    num_proposals: int = 256
    proposal_radius: float = 0.3
    proposal_nsample: int = 64  # the paper's groups of 64; the reference uses 16
    proposal_mlp: tuple[int, ...] = (128, 128, 128)
    head_hidden: tuple[int, ...] = (128, 128)
    # Heading: "bins" (the reference: 12 classes + residuals) or "direct" (regress the unit
    # vector (cos yaw, sin yaw); yaw = atan2). Both cover the full circle.
    heading: str = "direct"
    num_heading_bins: int = 12
    # The one size anchor (the robot profile's box size); sizes are residuals from it.
    anchor_size: tuple[float, float, float] = (1.31, 0.70, 1.24)
    # Loss (the paper's weights; thresholds from the reference).
    w_vote: float = 100.0
    w_box: float = 1.0
    w_sem: float = 20.0
    w_center: float = 10.0
    w_heading: float = 5.0
    w_size: float = 10.0
    heading_cls_weight: float = 1.0  # bins only: L_heading = w * CE(bin) + L1(residual)
    sem_alpha: float = 1.5  # VoxelNet's alpha, beta
    sem_beta: float = 1.0
    pos_dist: float = 0.3  # proposals within this of a true centre are positives
    neg_dist: float = 0.6  # and beyond this negatives; in between they are ignored
    # Inference.
    score_threshold: float = 0.05
    nms_iou: float = 0.25
    nms_pre_max: int = 64  # NMS only over the best this many (its IoU matrix grows as n^2)
    infer_seed: int = 0  # subsampling at inference is seeded, so a cloud gives one answer
    # Second stage (off in the weights before version 3): the best roi_proposals boxes after
    # NMS each take the points around them from the whole cloud, in the box's own frame, and
    # a PointNet says robot or not and corrects the centre and the heading (a flipped one
    # included). Vote clusters see the robot at 0.3-1.3 m receptive fields and pool what
    # voted, so a robot-sized cabinet votes like a robot; the crop sees the whole shape.
    roi: bool = False
    roi_proposals: int = 8
    roi_points: int = 512
    roi_margin_xy: float = 0.3  # m beyond the box on every side
    roi_margin_below: float = 0.2  # m below the box: the floor it stands on
    roi_margin_top: float = 0.8  # m above the box: the arm reaching up
    roi_mlp: tuple[int, ...] = (32, 64, 128)
    roi_fc: tuple[int, ...] = (128, 64)
    # Local features in the crop (a set abstraction, as the backbone's): roi_groups of the
    # crop's points each pool a PointNet over their roi_group_k nearest, and the head's MLP
    # runs on those centres. 0: the plain PointNet on every point (version 3). The plain one
    # sees the shape only through one max-pool over per-point features, so the wheel arches,
    # the bumper and the arm's mount, which tell the front from the back, blur together.
    roi_groups: int = 0
    roi_group_k: int = 16
    roi_group_mlp: tuple[int, ...] = (32, 64)
    # A second head after the first (a cascade, as Cascade R-CNN's stages): it crops again
    # around the first head's corrected boxes and corrects them once more, and its
    # probability multiplies the score. The first head is trained on crops with any heading
    # (it undoes gross errors), the second on small jitter and flips (it is the more precise
    # where the box is nearly right). Its shape is the first's but for roi2_groups. Off
    # before version 4; `robocal export A --then B` stacks B's head after A's.
    roi2: bool = False
    roi2_groups: int = 0
    # Points the second head's crop draws (0: roi_points, as before the tenth session): a
    # cascade may stack a head trained on 512 behind one trained on 2048; each draws what it
    # was trained on.
    roi2_points: int = 0
    # The heads' heading correction d: 0, the vector (cos d, sin d) regressed (versions 3 to
    # 5); H >= 2, H bins of d (a class each) and a residual in the chosen one, as the first
    # stage's "bins". A crop that leaves front and back or the axis uncertain has a posterior
    # with two or four modes: a regressed vector lands between them (on the composites, a
    # median 60 degrees off where the first head failed) and, being short, barely moves the
    # proposal, while a class picks one mode. roi2_heading_bins: the second head's.
    roi_heading_bins: int = 0
    roi2_heading_bins: int = 0
    # With heading bins, the score times q ** roi_heading_score, q the first head's
    # probability within 90 degrees of the heading it chose (``heading_certainty``): a crop
    # whose front and back the head cannot tell splits its mass between the two and ranks
    # below one it can. 0: the score as before.
    roi_heading_score: float = 0.0
    # Points within roi_floor_cut (m) of the floor are left out of the first head's crops
    # (roi2_floor_cut: the second head's). The crop region reaches 0.2 m below the box and
    # 0.3 m beyond it, and more than half of a robot's crop points are floor (55 % within 3
    # cm, the tenth session's crops), which says nothing of its front or back: cut, the head
    # draws twice the robot's points for the same K. 0: the floor kept (versions 3 to 7).
    roi_floor_cut: float = 0.0
    roi2_floor_cut: float = 0.0
    # "product": the second stage's probability times the first stage's score; "roi": the
    # second stage's alone. Measured on the validation set (seed 12000, 200 frames): AP@0.5
    # 0.940 against 0.939, robot-free frames fired on 0 of 33 against 5 (docs/model-card.md).
    roi_score: str = "product"
    roi_iters: int = 1  # passes of the head, each on the crops of the last one's boxes
    # Heading hypotheses per proposal: the head judges crops at yaw + 2 pi k / roi_turns; the
    # largest group of corrected boxes that agree is averaged (fuse_turns), and the
    # probabilities averaged for the score. A head trained on crops with any heading
    # (roi_train.CropConfig.any_yaw_prob) then corrects a proposal that is 90 degrees off
    # from the hypotheses that are nearly right. 1: version 3's single crop.
    roi_turns: int = 1
    # Views of each crop the first head judges, its outputs averaged (test-time
    # augmentation): roi_draws draws of the crop's points (each a new random subset of the
    # region's points, as ``train-roi --resample-points`` trains on), each also mirrored
    # through the box's x-z plane with roi_mirror (husky_iiwa's base is x-z symmetric and
    # its arm's mirrored pose is one it can take, so a mirrored crop shows the same robot;
    # ``--mirror`` trains on such crops; not for a robot that is not). One view's heading
    # posterior is noisy where the crop barely shows front from back; the mean of several
    # is less so. 1 and False: one view, as versions 3 to 7 (``fuse_views``).
    roi_draws: int = 1
    roi_mirror: bool = False

    def __post_init__(self) -> None:
        n = len(self.sa_npoint)
        if not (n == 4 and len(self.sa_radius) == n and len(self.sa_nsample) == n
                and len(self.sa_mlp) == n and len(self.fp_mlp) == 2):
            raise ValueError("VoteNetConfig needs 4 SA layers and 2 FP layers")
        if self.heading not in ("bins", "direct"):
            raise ValueError(f"heading must be 'bins' or 'direct', got {self.heading!r}")
        if self.roi_iters < 1:
            raise ValueError(f"roi_iters must be >= 1, got {self.roi_iters}")
        if self.roi_turns < 1:
            raise ValueError(f"roi_turns must be >= 1, got {self.roi_turns}")
        if self.roi_draws < 1:
            raise ValueError(f"roi_draws must be >= 1, got {self.roi_draws}")
        if self.roi_groups < 0 or self.roi_group_k < 1 or not self.roi_group_mlp:
            raise ValueError(f"roi_groups must be >= 0, roi_group_k >= 1 and roi_group_mlp "
                             f"non-empty, got {self.roi_groups}, {self.roi_group_k}, "
                             f"{self.roi_group_mlp}")
        if self.roi2 and not self.roi:
            raise ValueError("roi2 (a second head) needs roi (the first)")
        if self.roi2_groups < 0 or self.roi2_points < 0:
            raise ValueError(f"roi2_groups and roi2_points must be >= 0, got "
                             f"{self.roi2_groups}, {self.roi2_points}")
        if any(h == 1 or h < 0 for h in (self.roi_heading_bins, self.roi2_heading_bins)):
            raise ValueError(f"roi_heading_bins and roi2_heading_bins must be 0 (direct) or "
                             f">= 2, got {self.roi_heading_bins}, {self.roi2_heading_bins}")
        if self.roi_heading_score < 0 or (self.roi_heading_score and not self.roi_heading_bins):
            raise ValueError(f"roi_heading_score must be >= 0, and needs roi_heading_bins, got "
                             f"{self.roi_heading_score} with {self.roi_heading_bins} bins")
        if self.roi_floor_cut < 0 or self.roi2_floor_cut < 0:
            raise ValueError(f"roi_floor_cut and roi2_floor_cut must be >= 0, got "
                             f"{self.roi_floor_cut}, {self.roi2_floor_cut}")
        if self.roi_score not in ("roi", "product"):
            raise ValueError(f"roi_score must be 'roi' or 'product', got {self.roi_score!r}")

    @property
    def seed_dim(self) -> int:
        return self.fp_mlp[-1][-1]

    @property
    def num_seeds(self) -> int:
        return self.sa_npoint[1]  # seeds are the SA2 points, as the reference

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VoteNetConfig:
        """Inverse of to_dict; JSON/pickle turn tuples into lists, so turn them back."""

        def tup(v: Any) -> Any:
            return tuple(tup(x) for x in v) if isinstance(v, list | tuple) else v

        known = {f.name for f in fields(cls)}
        return cls(**{k: tup(v) for k, v in d.items() if k in known})


PAPER = VoteNetConfig()

# The CPU model: half the widths, half the points per layer, a quarter of the MLP compute,
# about 12k input points. It trains on 2 CPU cores in under two hours and runs a full HL2
# frame well under 250 ms (benchmarks/bench_detector.py). Radii grow a little because the
# layers sample sparser centres; the robot (1.3 x 0.7 x 1.2 m) is large next to them anyway.
CPU = replace(
    PAPER,
    name="cpu",
    num_points=12000,
    infer_points=12000,
    sa_npoint=(1024, 512, 256, 128),
    sa_radius=(0.25, 0.5, 0.9, 1.3),
    sa_nsample=(32, 16, 16, 8),
    sa_mlp=((32, 32, 64), (64, 64, 128), (64, 64, 128), (64, 64, 128)),
    fp_mlp=((128, 128), (128, 128)),
    num_proposals=128,
    proposal_radius=0.3,
    proposal_nsample=16,
    proposal_mlp=(64, 64, 64),
    head_hidden=(64, 64),
    # Measured (docs/model-card.md): after the same ~470 iterations on the same data, direct
    # regression reached AP@0.25 0.99 and a 12 deg median yaw error on the validation set,
    # the 12 bins 0.34 and 70 deg (43 % of headings flipped). The shipped model is direct.
    heading="direct",
)

CONFIGS: dict[str, VoteNetConfig] = {"paper": PAPER, "cpu": CPU}


def get_config(name: str, **overrides: Any) -> VoteNetConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown config {name!r}; known: {sorted(CONFIGS)}")
    return replace(CONFIGS[name], **overrides)


# -----------------------------------------------------------------------------------------
# Backbone: PointNet++ set abstraction and feature propagation


def shared_mlp(channels: list[int], dim: int = 2) -> nn.Sequential:
    """1x1 conv + BN + ReLU per layer: a PointNet MLP shared over points (and samples)."""
    conv, bn = (nn.Conv2d, nn.BatchNorm2d) if dim == 2 else (nn.Conv1d, nn.BatchNorm1d)
    layers: list[nn.Module] = []
    for c_in, c_out in zip(channels[:-1], channels[1:], strict=True):
        layers += [conv(c_in, c_out, 1, bias=False), bn(c_out), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


def gather_xyz(xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B,N,3), (B,M) -> (B,M,3)."""
    return gather_points(xyz.transpose(1, 2).contiguous(), idx).transpose(1, 2).contiguous()


class SetAbstraction(nn.Module):
    """FPS centres, ball-query groups around them, a PointNet on each group, max-pool."""

    def __init__(self, npoint: int, radius: float, nsample: int, in_dim: int,
                 mlp: tuple[int, ...]) -> None:
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp = shared_mlp([in_dim + 3, *mlp])  # +3: the group's local xyz (use_xyz)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None,
                centre_idx: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # xyz (B,N,3), features (B,C,N) -> centres (B,M,3), features (B,C',M), centre idx (B,M)
        with torch.no_grad():
            if centre_idx is None:
                centre_idx = furthest_point_sample(xyz, self.npoint)
            new_xyz = gather_xyz(xyz, centre_idx)
            group_idx = ball_query(xyz, new_xyz, self.radius, self.nsample)  # (B,M,K)
        grouped_xyz = group_points(xyz.transpose(1, 2).contiguous(), group_idx)  # (B,3,M,K)
        # Local coordinates, scaled by the radius so every layer sees O(1) inputs.
        grouped_xyz = (grouped_xyz - new_xyz.transpose(1, 2).unsqueeze(-1)) / self.radius
        if features is not None:
            grouped = torch.cat([grouped_xyz, group_points(features, group_idx)], dim=1)
        else:
            grouped = grouped_xyz
        new_features = self.mlp(grouped).max(dim=-1).values  # (B,C',M)
        return new_xyz, new_features, centre_idx


class FeaturePropagation(nn.Module):
    """Interpolate coarse features onto finer points (inverse distance, 3 nearest), fuse."""

    def __init__(self, in_dim: int, mlp: tuple[int, ...]) -> None:
        super().__init__()
        self.mlp = shared_mlp([in_dim, *mlp], dim=1)

    def forward(self, xyz_fine: torch.Tensor, xyz_coarse: torch.Tensor, feat_fine: torch.Tensor,
                feat_coarse: torch.Tensor) -> torch.Tensor:
        # (B,n,3), (B,m,3), (B,C1,n), (B,C2,m) -> (B,C',n)
        with torch.no_grad():
            dist2, idx = three_nn(xyz_fine, xyz_coarse)  # (B,n,3) each
            # Inverse *squared* distance, as PointNet++'s original TF code; VoteNet's PyTorch
            # port takes the square root first (pointops.interpolate_features does). Kept:
            # the shipped weights were trained this way.
            w = 1.0 / (dist2 + 1e-8)
            w = w / w.sum(dim=2, keepdim=True)
        interp = three_interpolate(feat_coarse, idx, w)  # (B,C2,n)
        return self.mlp(torch.cat([interp, feat_fine], dim=1))


class Backbone(nn.Module):
    """SA1..SA4 then FP(SA4->SA3), FP(SA3->SA2): seeds are the SA2 points."""

    def __init__(self, cfg: VoteNetConfig, in_dim: int = 1) -> None:
        super().__init__()
        dims = [in_dim] + [m[-1] for m in cfg.sa_mlp]
        self.sa = nn.ModuleList(
            SetAbstraction(cfg.sa_npoint[i], cfg.sa_radius[i], cfg.sa_nsample[i], dims[i],
                           cfg.sa_mlp[i])
            for i in range(4)
        )
        self.fp1 = FeaturePropagation(dims[4] + dims[3], cfg.fp_mlp[0])
        self.fp2 = FeaturePropagation(cfg.fp_mlp[0][-1] + dims[2], cfg.fp_mlp[1])

    def forward(self, xyz: torch.Tensor, features: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        # xyz (B,N,3), features (B,in_dim,N) -> seed xyz (B,S,3), seed features (B,C,S)
        xyzs, feats = [xyz], [features]
        for sa in self.sa:
            x, f, _ = sa(xyzs[-1], feats[-1])
            xyzs.append(x)
            feats.append(f)
        f3 = self.fp1(xyzs[3], xyzs[4], feats[3], feats[4])
        f2 = self.fp2(xyzs[2], xyzs[3], feats[2], f3)
        return xyzs[2], f2


# -----------------------------------------------------------------------------------------
# Voting and proposals


class Voting(nn.Module):
    """Each seed votes an offset to the robot's centre and a residual feature."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = shared_mlp([dim, dim, dim], dim=1)  # BN + ReLU on the first two layers
        self.out = nn.Conv1d(dim, 3 + dim, 1)

    def forward(self, seed_xyz: torch.Tensor, seed_feat: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        # (B,S,3), (B,C,S) -> vote xyz (B,S,3), vote features (B,C,S)
        out = self.out(self.mlp(seed_feat))
        vote_xyz = seed_xyz + out[:, :3].transpose(1, 2)
        vote_feat = seed_feat + out[:, 3:]  # residual features
        # The reference L2-normalises vote features before clustering.
        return vote_xyz, F.normalize(vote_feat, dim=1)


class Proposals(nn.Module):
    """Cluster votes (FPS + ball query), a PointNet per cluster, the 3-layer proposal head."""

    def __init__(self, cfg: VoteNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.cluster = SetAbstraction(cfg.num_proposals, cfg.proposal_radius,
                                      cfg.proposal_nsample, cfg.seed_dim, cfg.proposal_mlp)
        heading_dim = 2 * cfg.num_heading_bins if cfg.heading == "bins" else 2
        self.out_dim = 2 + 3 + heading_dim + 3  # objectness, centre, heading, size
        c = cfg.proposal_mlp[-1]
        self.head = nn.Sequential(shared_mlp([c, *cfg.head_hidden], dim=1),
                                  nn.Conv1d(cfg.head_hidden[-1], self.out_dim, 1))

    def forward(self, vote_xyz: torch.Tensor, vote_feat: torch.Tensor) -> dict[str, torch.Tensor]:
        # (B,S,3), (B,C,S) -> raw per-proposal outputs (see VoteNet.forward)
        xyz, feat, _ = self.cluster(vote_xyz, vote_feat)  # (B,P,3), (B,C',P)
        net = self.head(feat).transpose(1, 2)  # (B,P,out_dim)
        h = self.cfg.num_heading_bins
        out = {"proposal_xyz": xyz, "objectness": net[..., 0:2],
               "center": xyz + net[..., 2:5], "size_res": net[..., -3:]}
        if self.cfg.heading == "bins":
            out["heading_cls"] = net[..., 5:5 + h]  # (B,P,H) logits
            out["heading_res"] = net[..., 5 + h:5 + 2 * h]  # (B,P,H), in half-bin units
        else:
            out["heading_vec"] = net[..., 5:7]  # (B,P,2): (cos yaw, sin yaw), unnormalised
        return out


# -----------------------------------------------------------------------------------------
# Second stage: each proposal's neighbourhood, in the proposal's frame, judged and refined

_FAR = 1e6  # m: a point there is inside no crop region
ROI_IN = 4  # per crop point: x, y, z in the region (each in [-1, 1]), height above the floor


def wrap_yaw(a: torch.Tensor) -> torch.Tensor:
    """Angles (any shape, any range) -> [-pi, pi) (geometry.transforms.wrap_angle, in torch)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def rotate_yaw(v: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """(...,3) vectors rotated by yaw (...) about z: a box's frame to the cloud's; -yaw back."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1],
                        v[..., 2]], dim=-1)


def roi_region(boxes: torch.Tensor, cfg: VoteNetConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(...,7) boxes -> the crop region in each box's frame: centre (...,3) and half extents
    (...,3). The region is the box grown by the margins; its z is not symmetric about cz."""
    half = boxes[..., 3:6] / 2
    lo = torch.stack([-half[..., 0] - cfg.roi_margin_xy, -half[..., 1] - cfg.roi_margin_xy,
                      -half[..., 2] - cfg.roi_margin_below], dim=-1)
    hi = torch.stack([half[..., 0] + cfg.roi_margin_xy, half[..., 1] + cfg.roi_margin_xy,
                      half[..., 2] + cfg.roi_margin_top], dim=-1)
    return (lo + hi) / 2, (hi - lo) / 2


def roi_crop(xyz: torch.Tensor, floor: torch.Tensor, boxes: torch.Tensor, cfg: VoteNetConfig,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The points around each box, in the box's frame.

    xyz (B,N,3) upright, floor (B,) its z, boxes (B,M,7) -> features (B,M,ROI_IN,K) and
    count (B,M), the points in each region (K = cfg.roi_points). Features: the point in the
    region's frame scaled to [-1, 1] (x forward along the box's yaw), and its height above
    the floor / 2 m. K points drawn at random among those inside (``generator``: seeded at
    inference, so a cloud gives one answer); fewer inside: repeated; none: zeros. With
    ``cfg.roi_floor_cut`` the points below floor + cut are inside no region.
    """
    B, N, _ = xyz.shape
    M, K = boxes.shape[1], cfg.roi_points
    if N == 0:  # an empty cloud: nothing inside any region
        return (xyz.new_zeros(B, M, ROI_IN, K),
                torch.zeros(B, M, dtype=torch.long, device=xyz.device))
    centre, half = roi_region(boxes, cfg)  # (B,M,3) each, in the box's frame
    # The draw: the first K inside points in a random order of the cloud, a uniform subset.
    order = torch.randperm(N, generator=generator, device=xyz.device)
    inside = xyz
    if cfg.roi_floor_cut > 0:  # the floor's points moved far out of every region
        low = xyz[..., 2] < floor[:, None] + cfg.roi_floor_cut  # (B,N)
        inside = torch.where(low[..., None], xyz.new_tensor(_FAR), xyz)
    idx, count = region_select(inside, boxes, centre, half, order, K)  # (B,M,K), (B,M)
    # Fewer than K inside: slot j takes the (j mod count)-th drawn point (repeats).
    rep = torch.arange(K, device=xyz.device)[None, None] % count.clamp(min=1)[..., None]
    idx = idx.gather(-1, rep)  # (B,M,K)
    p = xyz.gather(1, idx.reshape(B, M * K, 1).expand(-1, -1, 3)).view(B, M, K, 3)
    local = rotate_yaw(p - boxes[:, :, None, :3], -boxes[..., 6:7])  # (B,M,K,3), box frame
    pts = (local - centre[:, :, None]) / half[:, :, None]
    height = (p[..., 2] - floor[:, None, None]) / 2.0
    feats = torch.cat([pts, height[..., None]], dim=-1)
    feats = torch.where((count > 0)[..., None, None], feats, torch.zeros_like(feats))
    return feats.transpose(2, 3).contiguous(), count


class RoiHead(nn.Module):
    """A PointNet on each crop: robot logit, centre offset (box frame, m), heading correction.

    The heading correction d is the angle to add to the proposal's yaw: a proposal facing
    backwards is corrected by d = pi, so flips are learnable. With ``cfg.roi_heading_bins``
    0 it is the vector (cos d, sin d); with H it is H bin logits and H residuals (each
    normalised by pi / H), d = bin * 2 pi / H + residual (``roi_correction``). With
    ``cfg.roi_groups`` the PointNet runs on local features of group centres (``group``).
    """

    def __init__(self, cfg: VoteNetConfig) -> None:
        super().__init__()
        self.groups, self.group_k = cfg.roi_groups, cfg.roi_group_k
        c_in = ROI_IN
        if self.groups:
            # over S*k points as one axis (Conv1d): the same MLP, faster here than Conv2d
            self.local = shared_mlp([ROI_IN, *cfg.roi_group_mlp], dim=1)
            c_in = ROI_IN + cfg.roi_group_mlp[-1]
        self.mlp = shared_mlp([c_in, *cfg.roi_mlp], dim=1)
        c = cfg.roi_mlp[-1]
        fc = [2 * c + 1, *cfg.roi_fc]  # max and mean pooled, log point count
        layers: list[nn.Module] = []
        for c_in, c_out in zip(fc[:-1], fc[1:], strict=True):
            layers += [nn.Linear(c_in, c_out, bias=False), nn.BatchNorm1d(c_out),
                       nn.ReLU(inplace=True)]
        heading = 2 * cfg.roi_heading_bins if cfg.roi_heading_bins else 2
        self.fc = nn.Sequential(*layers, nn.Linear(fc[-1], 1 + 3 + heading))

    def group(self, feats: torch.Tensor) -> torch.Tensor:
        """(R,ROI_IN,K) crops -> (R,ROI_IN+C,S): the first S = roi_groups points as centres
        (the crop's points are drawn at random, so they are a uniform subset), each with its
        own features and a max-pooled PointNet over its k nearest points (region xyz less the
        centre's, and height)."""
        R, _, K = feats.shape
        S, k = min(self.groups, K), min(self.group_k, K)
        centres = feats[:, :, :S]  # (R,ROI_IN,S)
        # exact distances (not the matmul form), so that CPU and CUDA order neighbours alike
        d = torch.cdist(centres[:, :3].transpose(1, 2), feats[:, :3].transpose(1, 2),
                        compute_mode="donot_use_mm_for_euclid_dist")
        idx = d.topk(k, dim=-1, largest=False).indices  # (R,S,k)
        nb = feats.gather(2, idx.reshape(R, 1, S * k).expand(-1, ROI_IN, -1))
        nb = nb.view(R, ROI_IN, S, k)
        rel = torch.cat([nb[:, :3] - centres[:, :3, :, None], nb[:, 3:]], dim=1)
        local = self.local(rel.view(R, ROI_IN, S * k)).view(R, -1, S, k).max(-1).values
        return torch.cat([centres, local], dim=1)

    def forward(self, feats: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
        """(R,ROI_IN,K), (R,) -> (R,4+2) logit, centre offset (3), (cos d, sin d); with H
        heading bins (R,4+2H): logit, offset, H bin logits, H normalised residuals."""
        f = self.mlp(self.group(feats) if self.groups else feats)  # (R,C,K or S)
        g = torch.cat([f.max(-1).values, f.mean(-1),
                       torch.log1p(count.float())[:, None] / 10.0], dim=1)
        return self.fc(g)


def roi_correction(roi_out: torch.Tensor, heading_bins: int = 0) -> torch.Tensor:
    """(R,4+2) or (R,4+2H) RoiHead outputs -> (R,) the heading correction d, radians: the
    regressed vector's angle, or the most probable bin's centre plus its residual."""
    if not heading_bins:
        return torch.atan2(roi_out[:, 5], roi_out[:, 4])
    H = heading_bins
    return decode_bins(roi_out[:, 4:4 + H], roi_out[:, 4 + H:4 + 2 * H], H)


def heading_certainty(roi_out: torch.Tensor, heading_bins: int) -> torch.Tensor:
    """(R,4+2H) outputs of a heading-bins head -> (R,) the softmax probability of the bins
    whose centres lie within 90 degrees (exclusive) of the chosen bin's: about 1 where the
    head is sure of the heading, about 1/2 where front and back are a toss-up."""
    H = heading_bins
    prob = roi_out[:, 4:4 + H].softmax(-1)
    cls = prob.argmax(-1)
    gap = torch.remainder(torch.arange(H, device=roi_out.device)[None] - cls[:, None], H)
    near = torch.minimum(gap, H - gap) * (2 * math.pi / H) < math.pi / 2 - 1e-6
    return (prob * near).sum(-1)


def mirror_feats(feats: torch.Tensor) -> torch.Tensor:
    """(R,ROI_IN,K) crops -> the same crops mirrored through each box's x-z plane: y negated
    (the region is symmetric in y, so that is the crop of the reflected cloud)."""
    out = feats.clone()
    out[:, 1] = -feats[:, 1]
    return out


def mirror_out(roi_out: torch.Tensor, heading_bins: int = 0) -> torch.Tensor:
    """(R,4+2) or (R,4+2H) RoiHead outputs on crops mirrored through the box's x-z plane
    (y negated) -> the outputs they stand for on the crops themselves: the offset's y and the
    correction d change sign (bin i of d, centred on 2 pi i / H, becomes bin -i mod H, its
    residual negated)."""
    out = roi_out.clone()
    out[:, 2] = -roi_out[:, 2]
    if not heading_bins:
        out[:, 5] = -roi_out[:, 5]
        return out
    H = heading_bins
    idx = torch.remainder(-torch.arange(H, device=roi_out.device), H)
    out[:, 4:4 + H] = roi_out[:, 4:4 + H][:, idx]
    out[:, 4 + H:4 + 2 * H] = -roi_out[:, 4 + H:4 + 2 * H][:, idx]
    return out


def fuse_views(views: torch.Tensor, heading_bins: int = 0) -> torch.Tensor:
    """(V,R,4+2) or (V,R,4+2H) RoiHead outputs of V views of the same R crops (each already
    as on the crop itself, ``mirror_out``) -> (R,...) one output that stands for their mean:
    the logit of the mean probability, the mean offset, and for the heading the mean vector
    or the log of the mean bin probabilities with the mean residual in each bin. One view:
    itself."""
    if len(views) == 1:
        return views[0]
    p = torch.sigmoid(views[..., 0]).mean(0).clamp(1e-7, 1 - 1e-7)
    out = views.mean(0)
    out[:, 0] = torch.log(p) - torch.log1p(-p)
    if heading_bins:
        H = heading_bins
        out[:, 4:4 + H] = views[..., 4:4 + H].softmax(-1).mean(0).clamp_min(1e-12).log()
    return out


def roi_apply(boxes: torch.Tensor, roi_out: torch.Tensor, heading_bins: int = 0
              ) -> torch.Tensor:
    """(R,7) proposals, (R,4+2) or (R,4+2H) RoiHead outputs -> (R,7) refined boxes (size
    kept)."""
    center = boxes[:, :3] + rotate_yaw(roi_out[:, 1:4], boxes[:, 6])
    yaw = boxes[:, 6] + roi_correction(roi_out, heading_bins)
    return torch.cat([center, boxes[:, 3:6], wrap_yaw(yaw)[:, None]], dim=-1)


def turned(boxes: torch.Tensor, turns: int) -> torch.Tensor:
    """(M,7) boxes -> (M*turns,7): each box at yaw + 2 pi k / turns, k = 0..turns-1 (box m's
    hypotheses are rows m*turns .. m*turns+turns-1); k = 0 is the box itself, untouched."""
    if turns == 1:
        return boxes
    k = torch.arange(1, turns, device=boxes.device, dtype=boxes.dtype) * (2 * math.pi / turns)
    out = boxes[:, None].repeat(1, turns, 1)
    out[:, 1:, 6] = wrap_yaw(out[:, 1:, 6] + k)
    return out.reshape(-1, 7)


def fuse_turns(boxes: torch.Tensor, p: torch.Tensor, agree_deg: float = 45.0) -> torch.Tensor:
    """(M,T,7) each proposal's refined hypotheses, (M,T) their probabilities -> (M,7).

    The consensus of the largest group of hypotheses that agree: each hypothesis's support is
    the summed p of those whose headings lie within ``agree_deg`` of its; the best supported
    one (ties: the more probable) and those agreeing with it are averaged, the centre weighted
    by p and the heading as the p-weighted vector mean, wrapped to [-pi, pi). The size is the
    proposal's (every hypothesis keeps it). The head's probability does not say whether its
    heading correction is right (its labels are by centre distance alone), so agreement, not
    the single most probable hypothesis, decides. p is floored at 1e-6 so that the weights
    never sum to 0.
    """
    w = p.clamp(min=1e-6)
    yaw = boxes[..., 6]
    agree = torch.cos(yaw[..., :, None] - yaw[..., None, :]) >= math.cos(math.radians(agree_deg))
    support = (agree * w[..., None, :]).sum(-1)  # (M,T): p agreeing with each hypothesis
    # the best supported, ties to the more probable (support differences below 1e-6 are ties)
    seed = (torch.round(support * 1e6) + w).argmax(-1)  # (M,)
    members = agree.gather(1, seed[:, None, None].expand(-1, 1, agree.shape[-1]))[:, 0]
    w = torch.where(members, w, torch.zeros_like(w))
    w = w / w.sum(-1, keepdim=True)
    centre = (w[..., None] * boxes[..., :3]).sum(1)  # (M,3)
    mean_yaw = torch.atan2((w * torch.sin(yaw)).sum(1), (w * torch.cos(yaw)).sum(1))
    return torch.cat([centre, boxes[:, 0, 3:6], wrap_yaw(mean_yaw)[:, None]], dim=-1)


def roi_targets(boxes: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(R,7) proposals, (R,7) their assigned true boxes -> centre offset (R,3) in the
    proposal's frame and heading correction (R,2) (cos d, sin d): what RoiHead regresses."""
    offset = rotate_yaw(gt[:, :3] - boxes[:, :3], -boxes[:, 6])
    dyaw = gt[:, 6] - boxes[:, 6]
    return offset, torch.stack([torch.cos(dyaw), torch.sin(dyaw)], dim=-1)


# -----------------------------------------------------------------------------------------
# The network


class VoteNet(nn.Module):
    def __init__(self, cfg: VoteNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg, in_dim=1)
        self.voting = Voting(cfg.seed_dim)
        self.proposals = Proposals(cfg)
        self.roi = RoiHead(cfg) if cfg.roi else None
        self.roi2 = RoiHead(replace(cfg, roi_groups=cfg.roi2_groups,
                                    roi_heading_bins=cfg.roi2_heading_bins,
                                    roi_heading_score=0.0)) if cfg.roi2 else None
        self.register_buffer("anchor", torch.tensor(cfg.anchor_size, dtype=torch.float32))

    def forward(self, xyz: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B,N,3) upright points -> per-proposal outputs, plus seeds and votes for the loss.

        seed_xyz (B,S,3), vote_xyz (B,S,3), proposal_xyz (B,P,3), objectness (B,P,2) logits,
        center (B,P,3), size_res (B,P,3) (normalised by the anchor), heading_cls/heading_res
        (B,P,H) or heading_vec (B,P,2).
        """
        # Height above the floor, the only input feature besides xyz (as the reference). The
        # floor is a low percentile of z: robust to a few points below the floor (noise).
        floor = torch.quantile(xyz[..., 2], self.cfg.floor_percentile / 100.0, dim=1)
        height = (xyz[..., 2] - floor[:, None]).unsqueeze(1)  # (B,1,N)
        seed_xyz, seed_feat = self.backbone(xyz.contiguous(), height.contiguous())
        vote_xyz, vote_feat = self.voting(seed_xyz, seed_feat)
        out = self.proposals(vote_xyz, vote_feat.contiguous())
        out["seed_xyz"], out["vote_xyz"], out["floor"] = seed_xyz, vote_xyz, floor
        return out

    @torch.no_grad()
    def refine(self, xyz: torch.Tensor, floor: torch.Tensor, boxes: torch.Tensor,
               scores: torch.Tensor, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """The second stage on one cloud: (1,N,3) the whole cloud, (1,) its floor, (M,7)
        proposals and (M,) their scores -> (M,7) refined boxes and (M,) scores: the first
        head (roi_iters passes, roi_turns hypotheses), then the second (roi2) if there is one,
        the score the first stage's (roi_score "product") times each head's probability."""
        if self.roi is None:
            raise RuntimeError("this network has no second stage (cfg.roi is False)")
        # Each further pass crops again around the corrected boxes (a cascade with one head:
        # corrected boxes lie within the jitter the head was trained on); the score is the
        # last pass's.
        M, T = len(boxes), self.cfg.roi_turns
        for _ in range(self.cfg.roi_iters):
            hyp = turned(boxes, T)  # (M*T,7)
            out = self._first_head(xyz, floor, hyp, generator)
            p = torch.sigmoid(out[:, 0]).view(M, T)
            if self.cfg.roi_heading_score:
                q = heading_certainty(out, self.cfg.roi_heading_bins).view(M, T)
                p = p * q ** self.cfg.roi_heading_score
            refined = roi_apply(hyp, out, self.cfg.roi_heading_bins)
            boxes = refined if T == 1 else fuse_turns(refined.view(M, T, 7), p)
        p = p.mean(-1)
        if self.roi2 is not None:
            cfg2 = replace(self.cfg, roi_points=self.cfg.roi2_points or self.cfg.roi_points,
                           roi_floor_cut=self.cfg.roi2_floor_cut)
            feats, count = roi_crop(xyz, floor, boxes[None], cfg2, generator)
            out = self.roi2(feats[0], count[0])
            boxes = roi_apply(boxes, out, self.cfg.roi2_heading_bins)
            p = p * torch.sigmoid(out[:, 0])
        return boxes, p * scores if self.cfg.roi_score == "product" else p

    def _first_head(self, xyz: torch.Tensor, floor: torch.Tensor, boxes: torch.Tensor,
                    generator: torch.Generator | None) -> torch.Tensor:
        """(1,N,3), (1,), (R,7) -> (R,4+2) or (R,4+2H) the first head's output on each box's
        crop, over cfg.roi_draws draws of its points (and their mirrors with cfg.roi_mirror), fused
        (``fuse_views``); all views in one batch."""
        cfg = self.cfg
        feats, counts = [], []
        for _ in range(cfg.roi_draws):  # each draw a new permutation of the same generator
            f, c = roi_crop(xyz, floor, boxes[None], cfg, generator)
            feats.append(f[0])
            counts.append(c[0])
            if cfg.roi_mirror:
                feats.append(mirror_feats(f[0]))
                counts.append(c[0])
        if len(feats) == 1:  # one view (every shipped version): no copy, no fusing
            return self.roi(feats[0], counts[0])
        R = len(boxes)
        out = self.roi(torch.cat(feats), torch.cat(counts)).view(len(feats), R, -1)
        if cfg.roi_mirror:
            H = cfg.roi_heading_bins
            out = torch.stack([mirror_out(o, H) if v % 2 else o for v, o in enumerate(out)])
        return fuse_views(out, cfg.roi_heading_bins)

    @torch.no_grad()
    def decode(self, out: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw outputs -> boxes (B,P,7) [c, size, yaw] and objectness scores (B,P) in [0,1]."""
        return decode_boxes(out, self.cfg, self.anchor), out["objectness"].softmax(-1)[..., 1]


# -----------------------------------------------------------------------------------------
# Heading and size encodings, shared by decoding and the loss


def angle_to_bin(yaw: torch.Tensor, num_bins: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Yaw (any range) -> bin in [0, H) and residual from the bin centre (radians).

    As the reference: bin i is centred on i * 2pi/H, so the residual lies in [-pi/H, pi/H).
    """
    step = 2 * math.pi / num_bins
    shifted = torch.remainder(yaw + step / 2, 2 * math.pi)
    cls = torch.clamp((shifted / step).long(), max=num_bins - 1)
    return cls, shifted - (cls.float() * step + step / 2)


def bin_to_angle(cls: torch.Tensor, res: torch.Tensor, num_bins: int) -> torch.Tensor:
    """Inverse of angle_to_bin, wrapped to [-pi, pi)."""
    a = cls.float() * (2 * math.pi / num_bins) + res
    return wrap_yaw(a)


def decode_bins(logits: torch.Tensor, res: torch.Tensor, num_bins: int) -> torch.Tensor:
    """(...,H) bin logits and residuals (normalised by pi / H) -> (...) the most probable
    bin's angle plus its own residual, wrapped to [-pi, pi)."""
    cls = logits.argmax(-1)
    r = res.gather(-1, cls.unsqueeze(-1)).squeeze(-1)
    return bin_to_angle(cls, r * (math.pi / num_bins), num_bins)


def bins_loss(logits: torch.Tensor, res: torch.Tensor, angle: torch.Tensor, num_bins: int,
              beta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(...,H) bin logits and normalised residuals, (...) true angles -> (...) cross-entropy
    on the true bin and (...) smooth L1 (``beta``) on its residual, unreduced."""
    cls, target = angle_to_bin(angle, num_bins)
    ce = F.cross_entropy(logits.reshape(-1, num_bins), cls.reshape(-1),
                         reduction="none").view(cls.shape)
    got = res.gather(-1, cls.unsqueeze(-1)).squeeze(-1)
    return ce, F.smooth_l1_loss(got, target / (math.pi / num_bins), reduction="none", beta=beta)


def decode_yaw(out: dict[str, torch.Tensor], cfg: VoteNetConfig) -> torch.Tensor:
    """(B,P) yaw in [-pi, pi)."""
    if cfg.heading == "bins":
        return decode_bins(out["heading_cls"], out["heading_res"], cfg.num_heading_bins)
    v = out["heading_vec"]
    return torch.atan2(v[..., 1], v[..., 0])


def decode_boxes(out: dict[str, torch.Tensor], cfg: VoteNetConfig,
                 anchor: torch.Tensor) -> torch.Tensor:
    size = anchor * (1.0 + out["size_res"])  # (B,P,3)
    return torch.cat([out["center"], size, decode_yaw(out, cfg).unsqueeze(-1)], dim=-1)


# -----------------------------------------------------------------------------------------
# Loss


def points_in_boxes(xyz: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """(B,N,3) points, (B,K,7) boxes -> (B,N,K) bool: point n inside box k."""
    d = xyz.unsqueeze(2) - boxes[:, None, :, :3]  # (B,N,K,3)
    c, s = torch.cos(boxes[..., 6])[:, None], torch.sin(boxes[..., 6])[:, None]  # (B,1,K)
    lx = c * d[..., 0] + s * d[..., 1]  # into the box's frame: rotate by -yaw
    ly = -s * d[..., 0] + c * d[..., 1]
    half = boxes[:, None, :, 3:6] / 2
    return ((lx.abs() <= half[..., 0]) & (ly.abs() <= half[..., 1])
            & (d[..., 2].abs() <= half[..., 2]))


@dataclass
class LossTerms:
    total: torch.Tensor
    terms: dict[str, float] = field(default_factory=dict)  # detached, for logging


def votenet_loss(out: dict[str, torch.Tensor], gt_boxes: torch.Tensor, gt_mask: torch.Tensor,
                 cfg: VoteNetConfig) -> LossTerms:
    """L = w_vote L_vote + w_box (w_c L_center + w_h L_heading + w_s L_size) + w_sem L_sem.

    gt_boxes (B,K,7) upright, gt_mask (B,K) bool (False: padding; a frame without a robot
    has no True). Such a frame adds no vote or box loss, and all its proposals are negatives.
    """
    eps = 1e-6
    gt_mask = gt_mask.bool()
    B, P = out["objectness"].shape[:2]
    gt_center = gt_boxes[..., :3]  # (B,K,3)
    big = torch.finfo(gt_boxes.dtype).max / 4

    # Vote loss (the reference): a seed inside a true box votes for its centre; L1 distance,
    # min over the boxes that contain it, averaged over such seeds.
    seed_xyz, vote_xyz = out["seed_xyz"], out["vote_xyz"]
    inside = points_in_boxes(seed_xyz, gt_boxes) & gt_mask[:, None, :]  # (B,S,K)
    vote_dist = (vote_xyz.unsqueeze(2) - gt_center.unsqueeze(1)).abs().sum(-1)  # (B,S,K)
    vote_dist = torch.where(inside, vote_dist, torch.full_like(vote_dist, big)).min(-1).values
    seed_pos = inside.any(-1).float()  # (B,S)
    vote_loss = (torch.where(seed_pos > 0, vote_dist, 0.0)).sum() / (seed_pos.sum() + eps)

    # Objectness targets from the proposal's cluster centre (a vote) to the nearest true
    # centre: positive within pos_dist, negative beyond neg_dist, ignored in between.
    dist = torch.cdist(out["proposal_xyz"], gt_center)  # (B,P,K)
    dist = torch.where(gt_mask[:, None, :], dist, torch.full_like(dist, big))
    near_dist, assign = dist.min(-1)  # (B,P): nearest true box (meaningless if none)
    pos = near_dist < cfg.pos_dist
    neg = near_dist > cfg.neg_dist
    n_pos, n_neg = pos.sum(), neg.sum()

    # Semantic loss as VoxelNet: alpha/N_pos sum_pos CE(p, 1) + beta/N_neg sum_neg CE(p, 0).
    logits = out["objectness"].reshape(-1, 2)
    ce1 = F.cross_entropy(logits, torch.ones(B * P, dtype=torch.long, device=logits.device),
                          reduction="none").view(B, P)
    ce0 = F.cross_entropy(logits, torch.zeros(B * P, dtype=torch.long, device=logits.device),
                          reduction="none").view(B, P)
    sem_loss = (cfg.sem_alpha * (ce1 * pos).sum() / n_pos.clamp(min=1)
                + cfg.sem_beta * (ce0 * neg).sum() / n_neg.clamp(min=1))

    # Box loss on positives, against the box they are assigned to.
    posf = pos.float()
    gt = gt_boxes.gather(1, assign.unsqueeze(-1).expand(-1, -1, 7))  # (B,P,7)

    # Centre: smooth L1 from each positive to its box, plus (as the reference) from each true
    # box to its nearest proposal, so that some proposal always reaches every robot.
    cdist = F.smooth_l1_loss(out["center"], gt[..., :3], reduction="none", beta=0.1).sum(-1)
    center_loss = (cdist * posf).sum() / (n_pos + eps)
    back = torch.cdist(gt_center, out["center"]).min(-1).values  # (B,K)
    center_loss = center_loss + (back * gt_mask).sum() / (gt_mask.sum() + eps)

    # Heading, over the full circle.
    if cfg.heading == "bins":
        cls_loss, res_loss = bins_loss(out["heading_cls"], out["heading_res"], gt[..., 6],
                                       cfg.num_heading_bins, beta=1.0)  # (B,P) each
        heading_loss = ((cfg.heading_cls_weight * cls_loss + res_loss) * posf).sum() / (n_pos + eps)
    else:
        # (cos, sin) regression: a flipped robot is 2 away in one component, never a match.
        target = torch.stack([torch.cos(gt[..., 6]), torch.sin(gt[..., 6])], dim=-1)
        hl = F.smooth_l1_loss(out["heading_vec"], target, reduction="none", beta=0.1).sum(-1)
        heading_loss = (hl * posf).sum() / (n_pos + eps)

    # Size: a residual from the one anchor, normalised by it.
    anchor = torch.as_tensor(cfg.anchor_size, dtype=gt.dtype, device=gt.device)
    size_target = gt[..., 3:6] / anchor - 1.0
    sl = F.smooth_l1_loss(out["size_res"], size_target, reduction="none", beta=0.1).sum(-1)
    size_loss = (sl * posf).sum() / (n_pos + eps)

    box_loss = cfg.w_center * center_loss + cfg.w_heading * heading_loss + cfg.w_size * size_loss
    total = cfg.w_vote * vote_loss + cfg.w_box * box_loss + cfg.w_sem * sem_loss
    terms = {"loss": total, "vote": vote_loss, "sem": sem_loss, "box": box_loss,
             "center": center_loss, "heading": heading_loss, "size": size_loss,
             "pos_frac": posf.mean()}
    return LossTerms(total, {k: float(v.detach()) for k, v in terms.items()})


def roi_loss(roi_out: torch.Tensor, boxes: torch.Tensor, gt: torch.Tensor,
             label: torch.Tensor, w_center: float = 10.0, w_heading: float = 2.0,
             heading_bins: int = 0) -> LossTerms:
    """BCE on robot-or-not plus, on positives, smooth L1 on the centre offset and heading.

    roi_out (R,4+2) or (R,4+2H), boxes (R,7) proposals, gt (R,7) the true box each is
    assigned (anything for negatives), label (R,) 1 robot, 0 not, -1 ignored (neither near
    nor far). With H heading bins the heading term is cross-entropy on the correction's bin
    plus smooth L1 on its normalised residual in the true bin (the first stage's bins loss).
    """
    eps = 1e-6
    cls_mask = label >= 0
    cls = F.binary_cross_entropy_with_logits(roi_out[:, 0], label.clamp(min=0).float(),
                                             reduction="none")
    cls_loss = torch.where(cls_mask, cls, 0.0).sum() / (cls_mask.sum() + eps)
    pos_mask = label == 1
    pos = pos_mask.float()
    # A non-positive's truth may be anything, NaN included: it regresses onto its own box,
    # masked out below, so that no NaN reaches the gradients (0 * NaN is NaN in backward).
    gt = torch.where(pos_mask[:, None], gt, boxes)
    offset, heading = roi_targets(boxes, gt)
    cl = F.smooth_l1_loss(roi_out[:, 1:4], offset, reduction="none", beta=0.05).sum(-1)
    if heading_bins:
        H = heading_bins
        ce, rl = bins_loss(roi_out[:, 4:4 + H], roi_out[:, 4 + H:4 + 2 * H],
                           torch.atan2(heading[:, 1], heading[:, 0]), H, beta=0.1)
        hl = ce + rl
    else:
        hl = F.smooth_l1_loss(roi_out[:, 4:6], heading, reduction="none", beta=0.1).sum(-1)
    center_loss = torch.where(pos_mask, cl, 0.0).sum() / (pos.sum() + eps)
    heading_loss = torch.where(pos_mask, hl, 0.0).sum() / (pos.sum() + eps)
    total = cls_loss + w_center * center_loss + w_heading * heading_loss
    terms = {"loss": total, "cls": cls_loss, "center": center_loss, "heading": heading_loss,
             "pos_frac": pos.mean()}
    return LossTerms(total, {k: float(v.detach()) for k, v in terms.items()})
