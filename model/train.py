"""Train the robot VoteNet (model/votenet.py) on a dataset directory (model/dataset.py).

    from robocal.model.train import train
    train("data/synth", "cpu", "runs/cpu")                 # fresh run
    train("data/synth", "cpu", "runs/cpu", resume=True)    # go on from runs/cpu/last.pt

``paper`` is the seed paper's schedule (Adam 1e-3, batch 8, 480 epochs, lr/10 at epochs 200
and 400, 25k points per cloud). ``cpu`` is sized to train a good model on 2 CPU cores in under
two hours. out_dir gets metrics.jsonl (JSON lines), loss.png, last.pt (every ckpt_every
iterations, each epoch end, on Ctrl-C/SIGTERM, at the end) and best.pt (lowest val loss).

Every random draw is a function of (seed, epoch, frame index): the epoch's order, each
sample's subsampling and augmentation. So a run is reproducible whatever num_workers is, and a
resumed run sees exactly the batches the interrupted one would have seen.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from robocal.model.augment import AugmentConfig, augment, subsample
from robocal.model.augment import for_profile as augment_for_profile
from robocal.model.checkpoint import (  # noqa: F401  export_weights: robocal/cli.py's name
    export_weights,
    make_checkpoint,
    pick_device,
    read_checkpoint,
    save_atomic,
)
from robocal.model.dataset import Dataset
from robocal.model.plot import plot_losses
from robocal.model.votenet import VoteNet, VoteNetConfig, get_config, votenet_loss

VAL_EPOCH = 2**30  # the epoch key of validation samples (no epoch reaches it)

# -----------------------------------------------------------------------------------------
# Config


@dataclass(frozen=True)
class TrainConfig:
    """The optimiser and schedule. A schedule is `epochs` or `iterations` (one of them)."""

    name: str = "paper"
    batch_size: int = 8
    epochs: int | None = 480
    iterations: int | None = None
    # With a budget the run ends when its training time (val included, summed over resumes)
    # reaches it, whichever comes first; lr and BN schedules follow that progress.
    time_budget_min: float | None = None
    lr: float = 1e-3
    weight_decay: float = 0.0
    lr_steps: tuple[float, ...] = (200 / 480, 400 / 480)  # fractions of the schedule: lr/10
    lr_gamma: float = 0.1
    # BN momentum (PyTorch convention) as the reference: 0.5, halved every 20 of its 180
    # epochs, clipped at 0.001. Here "every" is a fraction of the schedule.
    bn_momentum: float = 0.5
    bn_decay: float = 0.5
    bn_decay_every: float = 20 / 480
    bn_momentum_min: float = 0.001
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    num_workers: int = 2
    ckpt_every: int = 500  # iterations
    val_every: int = 500  # iterations (and at the end)
    val_max_frames: int = 300  # a fixed, evenly spread subset of val frames
    log_every: int = 10  # iterations per metrics line
    seed: int = 0
    threads: int | None = None  # torch intra-op threads; None: all cores

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if k in known}
        if isinstance(d.get("augment"), dict):
            d["augment"] = AugmentConfig(**d["augment"])
        if "lr_steps" in d:
            d["lr_steps"] = tuple(d["lr_steps"])
        return cls(**d)


TRAIN_PAPER = TrainConfig()

# cpu: about 1 s per batch of 8 clouds of 12k points on 2 free cores (several times that
# while other jobs share them), so the run is bounded by time, not iterations: 105 minutes of
# training plus validation, ending at 12,000 iterations (96k samples) on a faster machine.
# The lr (2e-3: a short schedule) drops at 70% and 90% of the run; the BN momentum halves
# every ninth of it, from 0.5 to the reference's 0.001 floor at the end.
TRAIN_CPU = replace(
    TRAIN_PAPER,
    name="cpu",
    epochs=None,
    iterations=12000,
    time_budget_min=105.0,
    lr=2e-3,
    lr_steps=(0.7, 0.9),
    bn_decay_every=1 / 9,
    num_workers=1,
    ckpt_every=200,
    val_every=500,
    val_max_frames=200,
)

TRAIN_CONFIGS: dict[str, TrainConfig] = {"paper": TRAIN_PAPER, "cpu": TRAIN_CPU}


# -----------------------------------------------------------------------------------------
# Data


def _roots(d: str | Path | Sequence[str | Path]) -> list[Path]:
    """One dataset root or several, as a list."""
    return [Path(d)] if isinstance(d, str | Path) else [Path(x) for x in d]


def _meta_roots(roots: list[Path]) -> str | list[str] | None:
    """How a checkpoint's meta names its datasets: one path as before, several as a list."""
    if not roots:
        return None
    return str(roots[0]) if len(roots) == 1 else [str(r) for r in roots]


def usable_indices(ds: Dataset) -> list[int]:
    """Frames whose label is usable ("labelled" or "no_robot"); unlabelled ones are skipped."""
    out = []
    for i in range(len(ds)):
        label = ds.label(i)
        if label is not None and label.usable:
            out.append(i)
    return out


class TrainingSamples(torch.utils.data.Dataset):
    """Upright clouds subsampled to a fixed count, augmented, with their boxes.

    ``sources``: (dataset root, frame indices) pairs, concatenated in order: datasets of
    different sensors (lenses, real recordings) train together, each read with its own LUT.
    Indexed by (position, epoch): the pair seeds the sample's own RNG, so the draw does not
    depend on which worker loads it, or on whether the run was resumed.
    """

    def __init__(self, sources: Sequence[tuple[str | Path, list[int]]], num_points: int,
                 aug: AugmentConfig | None, seed: int) -> None:
        self.datasets = [Dataset(root) for root, _ in sources]
        self.items = [(k, i) for k, (_, idx) in enumerate(sources) for i in idx]
        self.num_points, self.aug, self.seed = num_points, aug, seed

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, key: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        pos, epoch = key
        rng = np.random.default_rng([self.seed, epoch, pos])
        k, i = self.items[pos]
        s = self.datasets[k].sample(i)
        pts = s.points[np.isfinite(s.points).all(axis=1)]
        if len(pts) == 0:  # a frame with no valid depth: one point at the origin, no robot
            pts = np.zeros((1, 3), np.float32)
        # Subsample first: the augmentations are per point, so the order does not matter
        # and augmenting 12k points is cheaper than 90k.
        pts = subsample(pts, self.num_points, rng)
        boxes = s.boxes
        if self.aug is not None:
            pts, boxes = augment(pts, boxes, rng, self.aug)
        return (torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32)),
                torch.from_numpy(np.asarray(boxes, dtype=np.float32).reshape(-1, 7)))


def collate(batch: list[tuple[torch.Tensor, torch.Tensor]]
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> points (B,N,3), boxes (B,K,7) zero-padded, mask (B,K) bool; K >= 1."""
    pts = torch.stack([p for p, _ in batch])
    k = max(1, max(len(b) for _, b in batch))
    boxes = torch.zeros(len(batch), k, 7)
    mask = torch.zeros(len(batch), k, dtype=torch.bool)
    for i, (_, b) in enumerate(batch):
        boxes[i, :len(b)] = b
        mask[i, :len(b)] = True
    return pts, boxes, mask


def epoch_batches(n: int, batch_size: int, epoch: int, seed: int) -> list[list[tuple[int, int]]]:
    """The epoch's batches of (position, epoch) keys: a seeded permutation, full batches only
    (BatchNorm dislikes a last batch of one), unless the set is smaller than one batch."""
    order = np.random.default_rng([seed, epoch, 2**31 - 1]).permutation(n)
    bs = min(batch_size, n)
    return [[(int(i), epoch) for i in order[j:j + bs]] for j in range(0, n - bs + 1, bs)]


# -----------------------------------------------------------------------------------------
# Helpers


def set_bn_momentum(model: torch.nn.Module, momentum: float) -> None:
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = momentum


class Schedule:
    """Where a run stands, and the lr and BN momentum that follow from it.

    Progress runs from 0 to 1: iterations done over the total or, with a time budget, the
    training time spent over the budget, whichever is further. The lr drops (x lr_gamma) and
    the BN momentum halvings sit at fixed fractions of progress, so on a slower machine a
    time-budgeted run keeps the shape of its schedule, only with fewer iterations.
    """

    def __init__(self, tcfg: TrainConfig, total: int, budget_s: float | None) -> None:
        self.tcfg, self.total, self.budget_s = tcfg, total, budget_s
        self.iteration = 0
        self.seconds = 0.0  # training wall time, summed over resumed calls
        self._last: float | None = None

    def tick(self) -> None:
        """Add the wall time since the previous tick (of this process) to the run's time."""
        now = time.monotonic()
        if self._last is not None:
            self.seconds += now - self._last
        self._last = now

    def progress(self) -> float:
        p = self.iteration / self.total
        return max(p, self.seconds / self.budget_s) if self.budget_s else p

    def done(self) -> bool:
        return self.progress() >= 1.0

    def lr(self) -> float:
        p = self.progress()
        return self.tcfg.lr * self.tcfg.lr_gamma ** sum(p >= f for f in self.tcfg.lr_steps)

    def bn_momentum(self) -> float:
        t = self.tcfg
        m = t.bn_momentum * t.bn_decay ** math.floor(self.progress() / t.bn_decay_every)
        return max(m, t.bn_momentum_min)

    def state_dict(self) -> dict[str, Any]:
        return {"iteration": self.iteration, "seconds": self.seconds, "total": self.total,
                "budget_s": self.budget_s}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.iteration, self.seconds = int(d["iteration"]), float(d["seconds"])


@torch.no_grad()
def evaluate(model: VoteNet, loader: DataLoader, device: torch.device) -> dict[str, float]:
    """Mean loss terms over a loader, in eval mode (BN running stats, as at inference)."""
    model.eval()
    sums: dict[str, float] = defaultdict(float)
    n = 0
    for pts, boxes, mask in loader:
        out = model(pts.to(device))
        lt = votenet_loss(out, boxes.to(device), mask.to(device), model.cfg)
        for k, v in lt.terms.items():
            sums[k] += v * len(pts)
        n += len(pts)
    model.train()
    return {k: v / max(n, 1) for k, v in sums.items()}


class StopFlag:
    """SIGINT/SIGTERM set a flag: the loop saves last.pt and returns. A second Ctrl-C kills."""

    def __init__(self) -> None:
        self.reason: str | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopFlag:
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.reason is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.reason = signal.Signals(signum).name

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


@dataclass
class TrainResult:
    out_dir: Path
    last: Path
    best: Path | None
    iteration: int
    epoch: int
    stopped: str  # "done" | "time" | "SIGINT" | "SIGTERM"
    best_val: float | None


# -----------------------------------------------------------------------------------------
# Training


def train(
    data_dir: str | Path | Sequence[str | Path],
    config_name: str = "cpu",
    out_dir: str | Path = "runs/votenet",
    resume: bool = False,
    device: str = "auto",
    val_dir: str | Path | Sequence[str | Path] | None = None,
    max_minutes: float | None = None,
    num_workers: int | None = None,
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    progress: bool = True,
    init_from: str | Path | None = None,
) -> TrainResult:
    """Train config ``config_name`` ("paper" | "cpu") on data_dir; see the module docstring.

    data_dir, val_dir: one dataset or several (their sensors may differ: different lenses,
    real recordings; the robot profile must be the same), used together.

    resume: go on from out_dir/last.pt (its configs win over the arguments, but for the speed
    settings num_workers and train_overrides["threads"]). Without resume,
    an out_dir that already holds last.pt is refused rather than overwritten. max_minutes
    stops (and checkpoints) after that much wall time in this call. The overrides replace
    fields of VoteNetConfig / TrainConfig (e.g. {"iterations": 2000}).
    init_from: start a new run from a checkpoint's weights (fine-tuning): its network config
    is kept (the weights fix its shape), the schedule is the one asked for.
    """
    t_start = time.monotonic()
    # The inputs first: a bad device or a missing dataset must not leave an empty out_dir.
    dev = pick_device(device)
    data_dirs = _roots(data_dir)
    val_dirs = _roots(val_dir) if val_dir is not None else []
    if not data_dirs:
        raise ValueError("no training dataset given")
    datasets = [Dataset(d) for d in data_dirs]
    val_datasets = [Dataset(d) for d in val_dirs]
    profile = datasets[0].profile
    for d, other in zip(data_dirs + val_dirs, datasets + val_datasets, strict=True):
        if other.profile.to_dict() != profile.to_dict():
            raise ValueError(f"{d}: robot profile {other.profile.name!r} differs from "
                             f"{data_dirs[0]}'s {profile.name!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    last_path, best_path, metrics_path = out / "last.pt", out / "best.pt", out / "metrics.jsonl"
    ckpt: dict[str, Any] | None = None
    if resume and last_path.exists():
        ckpt = read_checkpoint(last_path)
        cfg = VoteNetConfig.from_dict(ckpt["config"])
        tcfg = TrainConfig.from_dict(ckpt["train_config"])
        # What may change on resume is only what sets the speed: loader workers, threads.
        if num_workers is not None:
            tcfg = replace(tcfg, num_workers=num_workers)
        if train_overrides and "threads" in train_overrides:
            tcfg = replace(tcfg, threads=train_overrides["threads"])
        if ckpt["profile"]["name"] != profile.name:
            raise ValueError(f"{last_path} is for robot {ckpt['profile']['name']!r}, "
                             f"the data for {profile.name!r}")
    else:
        if last_path.exists():
            raise FileExistsError(f"{last_path} exists: pass resume=True, or another out_dir")
        if init_from is not None:
            init = read_checkpoint(init_from)
            cfg = replace(VoteNetConfig.from_dict(init["config"]), **(model_overrides or {}))
        else:
            cfg = get_config(config_name,
                             anchor_size=tuple(float(x) for x in profile.box_size),
                             **(model_overrides or {}))
        tcfg = replace(TRAIN_CONFIGS[config_name], **(train_overrides or {}))
        if num_workers is not None:
            tcfg = replace(tcfg, num_workers=num_workers)
        metrics_path.unlink(missing_ok=True)
        best_path.unlink(missing_ok=True)

    # Flips off for a robot that is not mirror-symmetric, a resumed run's too (one begun
    # before this check existed would otherwise go on flipping).
    aug, why = augment_for_profile(tcfg.augment, profile)
    if why:
        print(why)
        tcfg = replace(tcfg, augment=aug)

    # 2 cores: all of them for torch's intra-op threads; a loader worker mostly waits on
    # zlib/numpy while the main process computes.
    torch.set_num_threads(tcfg.threads or os.cpu_count() or 1)
    torch.manual_seed(tcfg.seed)

    train_sources = [(d, usable_indices(x)) for d, x in zip(data_dirs, datasets, strict=True)]
    train_set = TrainingSamples(train_sources, cfg.num_points, tcfg.augment, tcfg.seed)
    if not len(train_set):
        raise ValueError(f"{', '.join(map(str, data_dirs))}: no frames with a usable label "
                         "(labelled / no_robot)")
    val_loader = None
    if val_datasets:
        val_sources = [(d, usable_indices(x)) for d, x in zip(val_dirs, val_datasets, strict=True)]
        n_val = sum(len(idx) for _, idx in val_sources)
        if n_val > tcfg.val_max_frames:  # evenly spread, so every sequence shows up
            keep = tcfg.val_max_frames / n_val
            val_sources = [(d, [idx[int(j)] for j in np.unique(
                np.linspace(0, len(idx) - 1, max(1, round(keep * len(idx)))).round())])
                for d, idx in val_sources if idx]
        if any(idx for _, idx in val_sources):
            # No augmentation; seeded subsampling (a fixed epoch key): the same set every time.
            val_set = TrainingSamples(val_sources, cfg.num_points, None, tcfg.seed)
            keys = [(i, VAL_EPOCH) for i in range(len(val_set))]
            val_loader = DataLoader(
                val_set, batch_sampler=[keys[j:j + tcfg.batch_size]
                                        for j in range(0, len(keys), tcfg.batch_size)],
                collate_fn=collate, num_workers=tcfg.num_workers)

    iters_per_epoch = len(epoch_batches(len(train_set), tcfg.batch_size, 0, tcfg.seed))
    total = tcfg.iterations if tcfg.iterations is not None else tcfg.epochs * iters_per_epoch
    budget = 60 * tcfg.time_budget_min if tcfg.time_budget_min else None
    sched = Schedule(tcfg, total, budget)

    model = VoteNet(cfg).to(dev)
    if ckpt is None and init_from is not None:
        model.load_state_dict(init["model"])
    optimizer = torch.optim.Adam(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    best_val = math.inf
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        best_val = float(ckpt["meta"].get("best_val") or math.inf)
        torch.set_rng_state(ckpt["rng"]["torch"])
        if "cuda" in ckpt["rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ckpt["rng"]["cuda"])
    model.train()

    n_params = sum(p.numel() for p in model.parameters())
    weights = {"vote": cfg.w_vote, "sem": cfg.w_sem, "center": cfg.w_box * cfg.w_center,
               "heading": cfg.w_box * cfg.w_heading, "size": cfg.w_box * cfg.w_size}

    def state() -> dict[str, Any]:
        return {"iteration": sched.iteration, "epoch": sched.iteration // iters_per_epoch,
                "progress": sched.progress(), "train_minutes": sched.seconds / 60,
                "total_iterations": total, "iters_per_epoch": iters_per_epoch,
                "best_val": best_val if best_val < math.inf else None,
                "data_dir": _meta_roots(data_dirs), "val_dir": _meta_roots(val_dirs),
                "train_frames": len(train_set), "device": str(dev), "params": n_params,
                "init_from": str(init_from) if init_from is not None else None}

    def save_last() -> None:
        save_atomic(make_checkpoint(model, tcfg, profile, state(), optimizer, sched), last_path)

    def log(row: dict[str, Any]) -> None:
        with metrics_path.open("a") as f:
            f.write(json.dumps(row) + "\n")

    def validate() -> None:
        nonlocal best_val
        if val_loader is None:
            return
        v = evaluate(model, val_loader, dev)
        log({"kind": "val", "iteration": sched.iteration,
             "epoch": sched.iteration // iters_per_epoch, **v})
        if v["loss"] < best_val:
            best_val = v["loss"]
            save_atomic(make_checkpoint(model, tcfg, profile, state()), best_path)

    def plot() -> None:
        try:
            plot_losses(metrics_path, out / "loss.png")
        except Exception as e:  # a plot must never kill a long run
            print(f"loss.png not written: {e}")

    from tqdm import tqdm

    bar = tqdm(total=total, initial=sched.iteration, disable=not progress, dynamic_ncols=True,
               desc=f"{cfg.name} {dev.type}")
    window: dict[str, float] = defaultdict(float)
    n_window, t_window = 0, time.monotonic()
    stopped = "done"
    with StopFlag() as stop:
        while not sched.done() and stopped == "done":
            epoch = sched.iteration // iters_per_epoch
            batches = epoch_batches(len(train_set), tcfg.batch_size, epoch, tcfg.seed)
            batches = batches[sched.iteration % iters_per_epoch:]  # resume mid-epoch
            loader = DataLoader(train_set, batch_sampler=batches, collate_fn=collate,
                                num_workers=tcfg.num_workers, pin_memory=dev.type == "cuda")
            sched.tick()  # loader start-up counts as training time; idle time between calls not
            for pts, boxes, mask in loader:
                lr, bn = sched.lr(), sched.bn_momentum()
                for g in optimizer.param_groups:
                    g["lr"] = lr
                set_bn_momentum(model, bn)
                out_ = model(pts.to(dev, non_blocking=True))
                lt = votenet_loss(out_, boxes.to(dev), mask.to(dev), cfg)
                optimizer.zero_grad(set_to_none=True)
                lt.total.backward()
                optimizer.step()
                sched.iteration += 1
                sched.tick()

                for k, v in lt.terms.items():
                    window[k] += v
                n_window += 1
                bar.update(1)
                bar.set_postfix({k: f"{lt.terms[k]:.3g}" for k in
                                 ("loss", "vote", "sem", "center", "heading", "size")})
                if stop.reason is not None:
                    stopped = stop.reason
                elif max_minutes is not None and time.monotonic() - t_start > 60 * max_minutes:
                    stopped = "time"
                if n_window >= tcfg.log_every or sched.done() or stopped != "done":
                    now = time.monotonic()
                    log({"kind": "train", "iteration": sched.iteration, "epoch": epoch,
                         "progress": sched.progress(), "lr": lr, "bn_momentum": bn,
                         "s_per_iter": (now - t_window) / n_window,
                         "train_min": sched.seconds / 60, "weights": weights,
                         **{k: v / n_window for k, v in window.items()}})
                    window.clear()
                    n_window, t_window = 0, now
                if sched.iteration % tcfg.val_every == 0:
                    validate()
                    sched.tick()
                if sched.iteration % tcfg.ckpt_every == 0:
                    save_last()
                    plot()
                if stopped != "done" or sched.done():
                    break
            save_last()  # epoch end, a stop, or the end
    bar.close()
    if stopped == "done" and sched.iteration % tcfg.val_every != 0:
        validate()
        save_last()
    plot()
    return TrainResult(out_dir=out, last=last_path, best=best_path if best_path.exists() else None,
                       iteration=sched.iteration, epoch=sched.iteration // iters_per_epoch,
                       stopped=stopped,
                       best_val=best_val if best_val < math.inf else None)
