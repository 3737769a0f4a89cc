"""VoteNet: shapes, loss falling on a tiny synthetic set, checkpoints, headings, detect()."""

# ruff: noqa: E402
from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path

# Before torch's first import: torch's and numba's OpenMP runtimes share the cores, and idle
# threads that spin (the default) starve the busy ones; passive waiting measured ~5x faster
# training steps on 2 cores. Has no effect if torch was imported already.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch

from robocal.errors import UsageError
from robocal.geometry.boxes import T_from_box
from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import make_T, rot_z
from robocal.geometry.upright import R_zup_from_yup
from robocal.model.dataset import NO_ROBOT, Dataset, DepthFrame, Label, RobotLabel
from robocal.model.profiles import load_profile
from robocal.model.votenet import (
    CPU,
    PAPER,
    VoteNet,
    angle_to_bin,
    bin_to_angle,
    decode_yaw,
    get_config,
    votenet_loss,
)

torch.set_num_threads(2)

FLOOR_Z = -1.5  # the camera (the upright origin) 1.5 m above the floor


# -----------------------------------------------------------------------------------------
# A tiny synthetic world: a floor, clutter boxes, and a box-shaped "robot" of the profile's
# size with an arm-like blob at its front (so front and back differ, as on the real robot).


def box_surface(box: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n,3) points on the visible faces (sides and top) of an upright (7,) box."""
    cx, cy, cz, length, width, height, yaw = box
    face = rng.integers(0, 5, n)
    u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n)
    local = np.stack([u * length, v * width, (rng.uniform(0, 1, n) - 0.5) * height], 1)
    local[face == 0, 0] = length / 2
    local[face == 1, 0] = -length / 2
    local[face == 2, 1] = width / 2
    local[face == 3, 1] = -width / 2
    local[face == 4, 2] = height / 2
    return local @ rot_z(yaw).T + np.array([cx, cy, cz])


def robot_points(box: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """A low body (the base) plus a tall narrow block at the front (the arm)."""
    length, width, height, yaw = box[3], box[4], box[5], box[6]
    R = rot_z(yaw)
    floor = box[2] - height / 2
    body_c = box[:3] + R @ np.array([-0.1 * length, 0, 0])
    body_c[2] = floor + 0.2 * height
    body = box_surface(np.array([*body_c, 0.8 * length, width, 0.4 * height, yaw]), n // 2, rng)
    arm_c = box[:3] + R @ np.array([0.3 * length, 0, 0])
    arm_c[2] = floor + 0.5 * height
    arm = box_surface(np.array([*arm_c, 0.35 * length, 0.3 * width, height, yaw]), n - n // 2,
                      rng)
    return np.concatenate([body, arm])


def synthetic_scene(rng: np.random.Generator, with_robot: bool, n: int = 3000,
                    size=(1.31, 0.70, 1.24)) -> tuple[np.ndarray, np.ndarray | None]:
    """(n,3) upright points and the robot's (7,) box (or None)."""
    floor = np.column_stack([rng.uniform(-3, 3, n // 2), rng.uniform(0.5, 5, n // 2),
                             np.full(n // 2, FLOOR_Z) + rng.normal(0, 0.01, n // 2)])
    clutter = []
    for _ in range(2):
        cl = np.array([rng.uniform(-2.5, 2.5), rng.uniform(1, 4.5), 0, *rng.uniform(0.3, 0.6, 3),
                       rng.uniform(-np.pi, np.pi)])
        cl[2] = FLOOR_Z + cl[5] / 2
        clutter.append(box_surface(cl, n // 8, rng))
    box = None
    parts = [floor, *clutter]
    if with_robot:
        yaw = rng.uniform(-np.pi, np.pi)
        box = np.array([rng.uniform(-1.5, 1.5), rng.uniform(1.5, 3.5), FLOOR_Z + size[2] / 2,
                        *size, yaw])
        parts.append(robot_points(box, n - sum(len(p) for p in parts), rng))
    pts = np.concatenate(parts).astype(np.float32)
    return pts, box


def make_dataset(root: Path, n_frames: int, seed: int = 0, no_robot_every: int = 4) -> Dataset:
    """A dataset dir of camera-frame point frames (HoloLens-style y-up world)."""
    profile = load_profile("husky_iiwa")
    sensor = Sensor.from_preset("hl2_longthrow")
    ds = Dataset.create(root, sensor, profile, world_up=(0.0, 1.0, 0.0))
    rng = np.random.default_rng(seed)
    # Camera frame == world frame (y up); upright z = world y. p_world = R_yz @ p_upright.
    R_yz = R_zup_from_yup().T
    for i in range(n_frames):
        with_robot = no_robot_every == 0 or i % no_robot_every != no_robot_every - 1
        pts_u, box = synthetic_scene(rng, with_robot, size=tuple(profile.box_size))
        fid = f"f{i:04d}"
        ds.write_frame(DepthFrame(id=fid, T_world_camera=np.eye(4), t=float(i), sequence="s0",
                                  points=(pts_u @ R_yz.T).astype(np.float32)))
        if box is None:
            ds.write_label(fid, Label(status=NO_ROBOT))
        else:
            T_ub = T_from_box(box, profile.box_center_base)
            T_wb = make_T(R_yz, np.zeros(3)) @ T_ub
            ds.write_label(fid, Label(status="labelled",
                                      robots=[RobotLabel.from_pose(T_wb, profile)]))
    return Dataset(root)


# A model small enough that a test trains it in seconds.
TINY = replace(CPU, name="tiny", num_points=2048, infer_points=2048,
               sa_npoint=(256, 128, 64, 32), sa_nsample=(16, 16, 8, 8),
               sa_mlp=((16, 16, 32), (32, 32, 64), (32, 32, 64), (32, 32, 64)),
               fp_mlp=((64, 64), (64, 64)), num_proposals=32, proposal_mlp=(32, 32, 32),
               head_hidden=(32, 32))


# -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper", "cpu"])
def test_forward_shapes(name: str) -> None:
    base = {"paper": PAPER, "cpu": CPU}[name]
    # Real widths, fewer points per layer so the test is fast.
    cfg = replace(base, sa_npoint=tuple(n // 8 for n in base.sa_npoint),
                  num_proposals=base.num_proposals // 4)
    torch.manual_seed(0)
    model = VoteNet(cfg).eval()
    B, N = 2, 2048
    rng = np.random.default_rng(0)
    xyz = torch.from_numpy(np.stack([synthetic_scene(rng, True, N)[0] for _ in range(B)]))
    with torch.no_grad():
        out = model(xyz)
    S, P = cfg.num_seeds, cfg.num_proposals
    assert out["seed_xyz"].shape == (B, S, 3)
    assert out["vote_xyz"].shape == (B, S, 3)
    assert out["objectness"].shape == (B, P, 2)
    assert out["center"].shape == (B, P, 3)
    if cfg.heading == "bins":
        assert out["heading_cls"].shape == (B, P, cfg.num_heading_bins)
    else:
        assert out["heading_vec"].shape == (B, P, 2)
    boxes, scores = model.decode(out)
    assert boxes.shape == (B, P, 7) and scores.shape == (B, P)
    assert torch.all((scores >= 0) & (scores <= 1))


def test_no_robot_frame_has_only_negatives_and_no_box_loss() -> None:
    torch.manual_seed(0)
    model = VoteNet(TINY)
    xyz = torch.from_numpy(synthetic_scene(np.random.default_rng(1), False, 2048)[0])[None]
    out = model(xyz)
    lt = votenet_loss(out, torch.zeros(1, 1, 7), torch.zeros(1, 1, dtype=torch.bool), TINY)
    assert lt.terms["vote"] == 0 and lt.terms["box"] == 0 and lt.terms["pos_frac"] == 0
    assert lt.terms["sem"] > 0
    lt.total.backward()  # finite gradients from the negatives alone
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


@pytest.mark.parametrize("heading", ["bins", "direct"])
def test_heading_full_circle(heading: str) -> None:
    """A box and the same box turned by 180 degrees decode to their own yaws."""
    cfg = replace(TINY, heading=heading)
    h = cfg.num_heading_bins
    for yaw in (0.3, 0.3 + math.pi, -2.0, -2.0 + math.pi):
        target = torch.tensor([[yaw]])
        if heading == "bins":
            cls, res = angle_to_bin(target, h)
            logits = torch.nn.functional.one_hot(cls, h).float() * 10
            out = {"heading_cls": logits, "heading_res":
                   (res / (math.pi / h)).unsqueeze(-1).expand(1, 1, h).contiguous()}
            assert torch.allclose(bin_to_angle(cls, res, h), _wrap(target), atol=1e-5)
        else:
            out = {"heading_vec": torch.stack([torch.cos(target), torch.sin(target)], -1)}
        got = float(decode_yaw(out, cfg))
        assert abs(_wrap(torch.tensor(got - yaw))) < 1e-4, (heading, yaw, got)


@pytest.mark.parametrize("heading", ["bins", "direct"])
def test_heading_loss_penalises_a_flip(heading: str) -> None:
    """Predicting the flipped yaw is a large heading loss; the right yaw a small one."""
    cfg = replace(TINY, heading=heading)
    torch.manual_seed(0)
    model = VoteNet(cfg)
    rng = np.random.default_rng(3)
    pts, box = synthetic_scene(rng, True, 2048)
    out = model(torch.from_numpy(pts)[None])
    gt = torch.tensor(box, dtype=torch.float32)[None, None]
    mask = torch.ones(1, 1, dtype=torch.bool)
    # Put every proposal on the true centre, so all are positives.
    out["proposal_xyz"] = gt[:, :, :3].expand_as(out["proposal_xyz"]).clone()
    losses = {}
    for name, yaw in (("right", box[6]), ("flipped", box[6] + math.pi)):
        t = torch.tensor([[yaw]], dtype=torch.float32).expand(1, cfg.num_proposals)
        o = dict(out)
        if heading == "bins":
            cls, res = angle_to_bin(t, cfg.num_heading_bins)
            o["heading_cls"] = torch.nn.functional.one_hot(cls, cfg.num_heading_bins).float() * 20
            o["heading_res"] = (res / (math.pi / cfg.num_heading_bins)).unsqueeze(-1).expand(
                -1, -1, cfg.num_heading_bins).contiguous()
        else:
            o["heading_vec"] = torch.stack([torch.cos(t), torch.sin(t)], -1)
        losses[name] = votenet_loss(o, gt, mask, cfg).terms["heading"]
    assert losses["right"] < 1e-3 and losses["flipped"] > 1.0, losses


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def test_loss_falls_when_training(tmp_path: Path) -> None:
    from robocal.model.train import train

    make_dataset(tmp_path / "data", 6, seed=0)
    res = train(tmp_path / "data", "cpu", tmp_path / "run", device="cpu", num_workers=0,
                model_overrides=_tiny_overrides(),
                train_overrides={"iterations": 60, "batch_size": 3, "lr": 3e-3,
                                 "augment": _no_aug(), "log_every": 5, "ckpt_every": 20,
                                 "val_every": 1000},
                progress=False)
    import json

    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if r["kind"] == "train"]
    assert res.iteration == 60 and res.stopped == "done"
    assert np.mean(losses[-3:]) < 0.6 * losses[0], losses
    assert (tmp_path / "run" / "loss.png").exists()
    assert (tmp_path / "run" / "last.pt").exists()


def _tiny_overrides() -> dict:
    keys = ("num_points", "infer_points", "sa_npoint", "sa_nsample", "sa_mlp", "fp_mlp",
            "num_proposals", "proposal_mlp", "head_hidden")
    return {k: getattr(TINY, k) for k in keys}


def _no_aug():
    from robocal.model.augment import AugmentConfig

    return AugmentConfig(flip_x=0, flip_y=0, rotate_deg=0, scale_min=1, scale_max=1)


def test_resume_and_checkpoint_round_trip(tmp_path: Path) -> None:
    from robocal.model.checkpoint import load_checkpoint
    from robocal.model.detector import Detector
    from robocal.model.train import train

    make_dataset(tmp_path / "data", 4, seed=1)
    kw = dict(device="cpu", num_workers=0, model_overrides=_tiny_overrides(), progress=False,
              val_dir=tmp_path / "data")
    tr = {"iterations": 6, "batch_size": 2, "log_every": 2, "ckpt_every": 3, "val_every": 3}
    # A run cut short, resumed, ends where an uninterrupted run ends.
    train(tmp_path / "data", "cpu", tmp_path / "a", train_overrides=tr, **kw)
    train(tmp_path / "data", "cpu", tmp_path / "b", train_overrides={**tr, "iterations": 6},
          max_minutes=0.0, **kw)  # stops after one iteration
    with pytest.raises(FileExistsError):
        train(tmp_path / "data", "cpu", tmp_path / "b", train_overrides=tr, **kw)
    res = train(tmp_path / "data", "cpu", tmp_path / "b", resume=True, **kw)
    assert res.iteration == 6 and res.best is not None
    ma, _ = load_checkpoint(tmp_path / "a" / "last.pt")
    mb, ckb = load_checkpoint(tmp_path / "b" / "last.pt")
    for (k, a), b in zip(ma.state_dict().items(), mb.state_dict().values(), strict=True):
        assert torch.allclose(a.float(), b.float(), atol=1e-5), k
    assert ckb["profile"]["name"] == "husky_iiwa" and ckb["config"]["name"] == "cpu"

    # Loading rebuilds the model with identical outputs.
    xyz = torch.from_numpy(synthetic_scene(np.random.default_rng(5), True, 2048)[0])[None]
    with torch.no_grad():
        o1, o2 = ma(xyz), load_checkpoint(tmp_path / "a" / "last.pt")[0](xyz)
    for k in o1:
        assert torch.equal(o1[k], o2[k]), k
    det = Detector.load(tmp_path / "a" / "last.pt", device="cpu")
    pts = xyz[0].numpy()
    d1, d2 = det.detect(pts), det.detect(pts)
    assert [d.score for d in d1] == [d.score for d in d2]


def test_detect_sorted_and_consistent(tmp_path: Path) -> None:
    from robocal.model.detector import Detection, Detector

    torch.manual_seed(0)
    profile = load_profile("husky_iiwa")
    cfg = replace(TINY, score_threshold=0.0)
    det = Detector(VoteNet(cfg).eval(), profile, device="cpu")
    rng = np.random.default_rng(2)
    clouds = [synthetic_scene(rng, True, n)[0] for n in (1500, 3000)]
    batched = det.detect(clouds)
    assert len(batched) == 2
    single = det.detect(clouds[1])
    assert isinstance(single, list) and all(isinstance(d, Detection) for d in single)
    for dets in batched:
        scores = [d.score for d in dets]
        assert scores == sorted(scores, reverse=True) and len(dets) > 0
        for d in dets:
            assert d.box.shape == (7,) and d.T_upright_base.shape == (4, 4)
            np.testing.assert_allclose(d.T_upright_base, T_from_box(d.box,
                                                                    profile.box_center_base))
            # the box centre is the profile's box centre carried by the base pose
            c = d.T_upright_base[:3, :3] @ profile.box_center_base + d.T_upright_base[:3, 3]
            np.testing.assert_allclose(c, d.box[:3], atol=1e-9)
    assert det.detect([]) == []


def test_detector_default_weights_missing(tmp_path: Path, monkeypatch) -> None:
    import robocal.model.detector as detector

    missing = tmp_path / "nope.pt"
    monkeypatch.setattr(detector, "DEFAULT_WEIGHTS", missing)
    with pytest.raises(UsageError, match=str(missing)):
        detector.Detector.load(None)


def _usage_error_line(fn, *args) -> str:
    with pytest.raises(UsageError) as e:
        fn(*args)
    msg = str(e.value)
    assert "\n" not in msg  # one line, for the CLI
    return msg


def test_load_checkpoint_refuses_bad_files_in_one_line(tmp_path: Path) -> None:
    from robocal.model.checkpoint import export_weights, load_checkpoint, make_checkpoint
    from robocal.model.detector import Detector
    from robocal.model.train import TRAIN_CPU

    assert "not found" in _usage_error_line(load_checkpoint, tmp_path / "missing.pt")
    assert "not found" in _usage_error_line(Detector.load, tmp_path / "missing.pt")
    assert "not found" in _usage_error_line(export_weights, tmp_path / "missing.pt",
                                            tmp_path / "out.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a zip, not a pickle")
    assert "not a robocal-votenet" in _usage_error_line(load_checkpoint, tmp_path / "junk.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    assert "not a robocal-votenet" in _usage_error_line(load_checkpoint, tmp_path / "other.pt")
    good = make_checkpoint(VoteNet(TINY), TRAIN_CPU, load_profile("husky_iiwa"), state={})
    torch.save({k: v for k, v in good.items() if k != "model"}, tmp_path / "nokeys.pt")
    assert "no model" in _usage_error_line(load_checkpoint, tmp_path / "nokeys.pt")
    # weights of another shape than the config says
    torch.save({**good, "config": CPU.to_dict()}, tmp_path / "mismatch.pt")
    assert "not a usable" in _usage_error_line(load_checkpoint, tmp_path / "mismatch.pt")
    torch.save({**good, "profile": {"name": "x"}}, tmp_path / "noprofile.pt")
    assert "bad robot profile" in _usage_error_line(Detector.load, tmp_path / "noprofile.pt")


def test_inference_imports_no_training() -> None:
    # A fresh interpreter: this one has imported training already.
    import subprocess
    import sys

    # torch itself imports tqdm (torch.hub): count only what inference adds on top of torch.
    code = ("import sys, torch; before = set(sys.modules); "
            "import robocal.model.detector, robocal.model.checkpoint; "
            "bad = sorted(m for m in set(sys.modules) - before if m == 'robocal.model.train' "
            "or m.split('.')[0] in ('matplotlib', 'pybullet', 'pybullet_data', 'tqdm')); "
            "print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_get_config_overrides() -> None:
    cfg = get_config("cpu", num_points=4096)
    assert cfg.num_points == 4096 and cfg.name == "cpu"
    assert type(cfg).from_dict(cfg.to_dict()) == cfg


def test_fine_tune_starts_from_the_given_weights(tmp_path: Path) -> None:
    from robocal.model.train import train

    make_dataset(tmp_path / "data", 4, seed=2)
    kw = dict(device="cpu", num_workers=0, model_overrides=_tiny_overrides(), progress=False)
    first = train(tmp_path / "data", "cpu", tmp_path / "a",
                  train_overrides={"iterations": 2, "batch_size": 2}, **kw)
    # lr 0: Adam moves nothing, so the fine-tune's weights are the initial ones
    second = train(tmp_path / "data", "cpu", tmp_path / "b", init_from=first.last,
                   train_overrides={"iterations": 1, "batch_size": 2, "lr": 0.0}, **kw)
    a = torch.load(first.last, weights_only=True)
    b = torch.load(second.last, weights_only=True)
    assert a["config"] == b["config"]
    assert b["meta"]["init_from"] == str(first.last)
    convs = [k for k in a["model"] if k.endswith(".weight") and a["model"][k].dim() > 1]
    assert convs
    for k in convs:
        torch.testing.assert_close(a["model"][k], b["model"][k])


def test_training_on_datasets_of_different_sensors(tmp_path: Path) -> None:
    """Several datasets train together, each frame decoded with its own dataset's LUT."""
    from robocal.model.checkpoint import read_checkpoint
    from robocal.model.train import TrainingSamples, train

    make_dataset(tmp_path / "a", 4, seed=2)
    # b: a pinhole sensor with planar depth, a flat wall 2 m away, no robot.
    pin = Sensor.from_intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5, depth_kind="planar")
    b = Dataset.create(tmp_path / "b", pin, load_profile("husky_iiwa"))
    for i in range(3):
        b.write_frame(DepthFrame(id=f"w{i}", T_world_camera=np.eye(4), t=float(i), sequence="w",
                                 depth=np.full((48, 64), 2000, np.uint16)))
        b.write_label(f"w{i}", Label(status=NO_ROBOT))
    samples = TrainingSamples([(tmp_path / "a", [0, 1, 2, 3]), (tmp_path / "b", [1, 2])],
                              2048, None, seed=0)
    assert len(samples) == 6
    pts, boxes = samples[(5, 0)]  # b's frame "w2"
    ref = Dataset(tmp_path / "b").sample(2).points
    # Every point lies on b's wall as b's own LUT places it (a's LUT would not).
    ref_set = {tuple(p) for p in np.round(ref, 4)}
    assert {tuple(p) for p in np.round(pts.numpy(), 4)} <= ref_set
    assert boxes.shape == (0, 7)
    res = train([tmp_path / "a", tmp_path / "b"], "cpu", tmp_path / "run", device="cpu",
                num_workers=0, model_overrides=_tiny_overrides(), progress=False,
                val_dir=[tmp_path / "b"],
                train_overrides={"iterations": 4, "batch_size": 2, "val_every": 2,
                                 "ckpt_every": 2, "augment": _no_aug()})
    meta = read_checkpoint(res.last)["meta"]
    assert meta["data_dir"] == [str(tmp_path / "a"), str(tmp_path / "b")]
    assert meta["train_frames"] == 7 and res.best is not None
    with pytest.raises(ValueError, match="profile"):
        other = load_profile("husky_iiwa").to_dict() | {"name": "other"}
        from robocal.model.profiles import RobotProfile

        Dataset.create(tmp_path / "c", pin, RobotProfile.from_dict(other))
        train([tmp_path / "a", tmp_path / "c"], "cpu", tmp_path / "run2", device="cpu",
              num_workers=0, model_overrides=_tiny_overrides(), progress=False)


def test_fold_batchnorm_gives_the_unfolded_networks_outputs() -> None:
    """The Detector's folded copy against the network as trained (the reference), on the
    shipped weights: both stages, convolution and linear BatchNorms, trained statistics."""
    from torch import nn

    from robocal.model.checkpoint import load_checkpoint
    from robocal.model.detector import DEFAULT_WEIGHTS, Detector, fold_batchnorm

    model, _ = load_checkpoint(DEFAULT_WEIGHTS, "cpu")
    n_bn = sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules())
    folded = fold_batchnorm(model)
    assert n_bn > 0
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in folded.modules())
    # a copy: the caller's network keeps its BatchNorms and still trains
    assert sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules()) == n_bn
    assert Detector(model, load_profile("husky_iiwa"), device="cpu").model is not model

    rng = np.random.default_rng(5)
    cloud, _ = synthetic_scene(rng, True, model.cfg.infer_points)
    xyz = torch.from_numpy(cloud.astype(np.float32))[None]
    with torch.inference_mode():
        want, got = model(xyz), folded(xyz)
        assert want.keys() == got.keys()
        for k in want:
            torch.testing.assert_close(got[k], want[k], atol=2e-4, rtol=1e-4, msg=k)
        boxes, scores = model.decode(want)
        top = scores[0].argsort(descending=True)[:8]
        refined = [m.refine(xyz, want["floor"], boxes[0, top], scores[0, top],
                            torch.Generator().manual_seed(0)) for m in (model, folded)]
    torch.testing.assert_close(refined[1][0], refined[0][0], atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(refined[1][1], refined[0][1], atol=2e-5, rtol=1e-4)
