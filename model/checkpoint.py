"""The checkpoint format: what model/train.py writes and inference loads.

A checkpoint is a dict saved with torch.save (tensors and plain containers only)::

    format, version      "robocal-votenet", 1
    config               the network's VoteNetConfig, as a dict
    train_config         the schedule it was trained with (model/train.py's TrainConfig)
    profile              the robot profile (model/profiles.py)
    model                the network's state_dict
    meta                 where the run stood, torch version, host, time
    rng, optimizer, scheduler   resume state; export_weights strips them for shipping

Inference imports this module, never model/train.py: no data loading, schedule or plotting.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path
from typing import Any, Protocol

import torch

from robocal.errors import UsageError
from robocal.model.profiles import RobotProfile
from robocal.model.robot_model import require_mirror_symmetric
from robocal.model.votenet import VoteNet, VoteNetConfig

CHECKPOINT_FORMAT = "robocal-votenet"
CHECKPOINT_VERSION = 1
# What load_checkpoint needs to rebuild a detector; a file without them is not one of ours.
REQUIRED_KEYS = ("config", "profile", "model")
# What only resuming a training run needs: export_weights strips these for shipping.
TRAINING_ONLY_KEYS = ("optimizer", "scheduler", "rng")


class _Config(Protocol):
    def to_dict(self) -> dict[str, Any]: ...


class _Stateful(Protocol):
    def state_dict(self) -> dict[str, Any]: ...


def pick_device(device: str) -> torch.device:
    """"auto" (CUDA if there is one, else CPU), "cpu", "cuda", "cuda:1", ..."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device='cuda' but CUDA is not available")
    return torch.device(device)


def save_atomic(obj: dict[str, Any], path: Path) -> None:
    """torch.save to a temporary name, then rename: a crash never leaves half a file."""
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def make_checkpoint(model: VoteNet, tcfg: _Config, profile: RobotProfile, state: dict,
                    optimizer: _Stateful | None = None, scheduler: _Stateful | None = None,
                    ) -> dict[str, Any]:
    """Everything to rebuild the model (config, profile, weights) and to resume training.

    tcfg: the TrainConfig; optimizer, scheduler: the torch optimiser and train.Schedule.
    """
    ckpt: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": model.cfg.to_dict(),
        "train_config": tcfg.to_dict(),
        "profile": profile.to_dict(),
        "model": model.state_dict(),
        "meta": {**state, "torch": str(torch.__version__), "host": platform.node(),
                 "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S")},
        "rng": {"torch": torch.get_rng_state()},
    }
    if torch.cuda.is_available():
        ckpt["rng"]["cuda"] = torch.cuda.get_rng_state_all()
    if optimizer is not None:
        ckpt["optimizer"] = optimizer.state_dict()
    if scheduler is not None:
        ckpt["scheduler"] = scheduler.state_dict()
    return ckpt


def read_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict at path, its tensors on device.

    Raises UsageError (one line) for a missing file or one that is not a robocal checkpoint:
    the path is the user's input, so a traceback would only hide the message.
    """
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"checkpoint not found: {path}")
    try:
        # weights_only: a checkpoint holds only tensors and plain containers, so never
        # unpickle code from a file someone sent.
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # torch reports a bad file as any of several error types
        raise UsageError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint (unreadable: "
                         f"{type(e).__name__})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise UsageError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise UsageError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint (no {', '.join(missing)})")
    return ckpt


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu"
                    ) -> tuple[VoteNet, dict[str, Any]]:
    """A checkpoint -> (model in eval mode on device, the checkpoint dict).

    UsageError, as read_checkpoint, also when its config or weights do not make a VoteNet.
    """
    ckpt = read_checkpoint(path, device)
    try:
        model = VoteNet(VoteNetConfig.from_dict(ckpt["config"])).to(device)
        model.load_state_dict(ckpt["model"])
    except (TypeError, ValueError, KeyError, RuntimeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UsageError(f"{path}: not a usable {CHECKPOINT_FORMAT} checkpoint ({first})") from e
    return model.eval(), ckpt


# Config fields that only change how inference runs the trained weights, so an export may set
# them (chosen on validation after training): the second stage's heading hypotheses, and the
# points each head's crop draws (a PointNet pools over any number of them; stacking keeps each
# head's own, roi_points the first's and roi2_points the second's), and how much the first
# head's heading certainty weighs in the score, and the views of each crop the first head
# averages (roi_draws, roi_mirror).
INFERENCE_FIELDS = ("roi_turns", "roi_points", "roi2_points", "roi_heading_score",
                    "roi_draws", "roi_mirror")


# Config fields a head stacked after another (``then``) may differ in: its own shape, and how
# inference runs the first head (the cascade runs the second once, on the first's boxes, with
# the first's proposals and score mode). Every other field, the profile and every first-stage
# tensor must be the same: the crop, the floor, the points the head was trained on.
_OWN_HEAD_FIELDS = ("roi_groups", "roi_proposals", "roi_score", "roi_turns", "roi_iters",
                    "roi_points", "roi_heading_bins", "roi_heading_score", "roi_floor_cut",
                    "roi_draws", "roi_mirror")


# Meta a second stage brings with it: what --heads-from copies and --no-heads drops.
_HEAD_META_KEYS = ("roi", "roi_saved_at", "roi2")


def _first_stage(state: dict[str, Any]) -> dict[str, Any]:
    """A state_dict's first-stage tensors: all but the heads' (roi., roi2.)."""
    return {k: v for k, v in state.items() if not k.startswith(("roi.", "roi2."))}


def _stack_head(ckpt: dict[str, Any], path: str | Path, then: str | Path) -> None:
    """Put ``then``'s head after ``ckpt``'s as its second head (cfg.roi2), in place. Both must
    be second stages on the same first stage with the same settings (_OWN_HEAD_FIELDS apart),
    neither with a second head yet, and ``then`` not run with hypotheses, passes or views the
    cascade would drop."""
    if Path(then).resolve() == Path(path).resolve():
        raise UsageError(f"--then {then}: the same checkpoint; its head would run twice")
    other = read_checkpoint(then)
    try:
        a, b = VoteNetConfig.from_dict(ckpt["config"]), VoteNetConfig.from_dict(other["config"])
    except ValueError as e:
        raise UsageError(f"{path} or {then}: {e}") from e
    if not (a.roi and b.roi):
        raise UsageError(f"{path if not a.roi else then}: no second stage to stack")
    if a.roi2 or b.roi2:
        raise UsageError(f"{path if a.roi2 else then}: already has a second head")
    if b.roi_turns != 1 or b.roi_iters != 1:
        raise UsageError(f"{then}: roi_turns {b.roi_turns}, roi_iters {b.roi_iters}; a second "
                         "head runs once on one hypothesis (export it with --roi-turns 1)")
    if b.roi_draws != 1 or b.roi_mirror:
        raise UsageError(f"{then}: roi_draws {b.roi_draws}, roi_mirror {b.roi_mirror}; a second "
                         "head runs once on one view (export it with --roi-draws 1 "
                         "--no-roi-mirror)")
    da, db = a.to_dict(), b.to_dict()
    diff = [k for k in da if k not in _OWN_HEAD_FIELDS and da[k] != db.get(k)]
    if ckpt.get("profile") != other.get("profile"):
        diff.append("profile")
    first_a, first_b = _first_stage(ckpt["model"]), _first_stage(other["model"])
    if diff or first_a.keys() != first_b.keys() or any(
            not torch.equal(v, first_b[k]) for k, v in first_a.items()):
        why = f"their settings differ in {diff}" if diff else "their first stages differ"
        raise UsageError(f"{then} cannot follow {path}: {why}")
    ckpt["model"] = {**ckpt["model"], **{"roi2." + k[4:]: v for k, v in other["model"].items()
                                         if k.startswith("roi.")}}
    # The second head's points written out, not left to follow roi_points: an export that
    # later sets the first head's leaves the second drawing what it was trained on.
    ckpt["config"] = {**ckpt["config"], "roi2": True, "roi2_groups": b.roi_groups,
                      "roi2_points": b.roi_points, "roi2_heading_bins": b.roi_heading_bins,
                      "roi2_floor_cut": b.roi_floor_cut}
    meta_b = other.get("meta", {})
    ckpt["meta"] = {**ckpt.get("meta", {}), "roi2": {
        **meta_b.get("roi", {}), "roi_saved_at": meta_b.get("roi_saved_at"), "from": str(then)}}


# Config fields that only say how inference runs a first stage (its thresholds, NMS and
# subsample): a graft takes the heads' checkpoint's, the ones its cascade was selected with.
_FIRST_STAGE_INFERENCE_FIELDS = ("score_threshold", "nms_iou", "nms_pre_max", "infer_seed",
                                 "infer_points")


def _graft_heads(ckpt: dict[str, Any], path: str | Path, heads_from: str | Path) -> None:
    """Put ``heads_from``'s second stage (its head, and its second head if it has one) on
    ``ckpt``'s first stage, in place: a first stage retrained after its heads were.

    The heads crop the whole cloud around the boxes they are given, so they do not read the
    first stage's features and run on any first stage of the same shape; their crop is in
    the floor's frame, so every setting that shapes the first stage or its floor must match.
    ``ckpt`` must be a first stage alone, ``heads_from`` a second stage."""
    other = read_checkpoint(heads_from)
    try:
        a, b = VoteNetConfig.from_dict(ckpt["config"]), VoteNetConfig.from_dict(other["config"])
    except ValueError as e:
        raise UsageError(f"{path} or {heads_from}: {e}") from e
    if a.roi:
        raise UsageError(f"{path}: already has a second stage; graft onto a first stage alone")
    if not b.roi:
        raise UsageError(f"{heads_from}: no second stage to graft")
    da, db = a.to_dict(), b.to_dict()
    diff = [k for k in da if not k.startswith("roi") and k not in _FIRST_STAGE_INFERENCE_FIELDS
            and da[k] != db.get(k)]
    if ckpt.get("profile") != other.get("profile"):
        diff.append("profile")
    first_a, first_b = ckpt["model"], _first_stage(other["model"])
    if first_a.keys() != first_b.keys() or any(
            v.shape != first_b[k].shape for k, v in first_a.items()):
        diff.append("the first stage's tensors")
    if diff:
        raise UsageError(f"{heads_from}'s heads cannot go on {path}: they differ in {diff}")
    heads = {k: v for k, v in other["model"].items() if k not in first_b}
    ckpt["model"] = {**first_a, **heads}
    ckpt["config"] = db
    meta_b = other.get("meta", {})
    ckpt["meta"] = {**ckpt.get("meta", {}), "heads_from": str(heads_from),
                    **{k: meta_b[k] for k in _HEAD_META_KEYS if k in meta_b}}


def export_weights(checkpoint: str | Path, out: str | Path,
                   inference: dict[str, Any] | None = None,
                   then: str | Path | None = None,
                   heads_from: str | Path | None = None, no_heads: bool = False) -> Path:
    """Strip a training checkpoint to what inference needs (no optimiser state): to ship.

    inference: INFERENCE_FIELDS to set in the exported config (UsageError for others, or for
    a second-stage field on weights without a second stage). then: a checkpoint whose head
    becomes the second head (_stack_head). heads_from: a checkpoint whose second stage goes
    on this first stage (_graft_heads)."""
    ckpt = read_checkpoint(checkpoint)
    for k in TRAINING_ONLY_KEYS:
        ckpt.pop(k, None)
    if then is not None and heads_from is not None:
        raise UsageError("--then and --heads-from: one at a time (graft a cascade whole)")
    if no_heads:
        if then is not None or heads_from is not None or inference:
            raise UsageError("--no-heads writes a first stage alone: nothing to stack, graft "
                             "or set on it")
        if not ckpt["config"].get("roi"):
            raise UsageError(f"{checkpoint}: a first stage alone already")
        ckpt["model"] = _first_stage(ckpt["model"])
        ckpt["config"] = {**ckpt["config"], "roi": False, "roi2": False}
        ckpt["meta"] = {k: v for k, v in ckpt.get("meta", {}).items()
                        if k not in (*_HEAD_META_KEYS, "heads_from")}
    if then is not None:
        _stack_head(ckpt, checkpoint, then)
    if heads_from is not None:
        _graft_heads(ckpt, checkpoint, heads_from)
    for k, v in (inference or {}).items():
        if k not in INFERENCE_FIELDS:
            raise UsageError(f"{k}: not an inference setting (one of {list(INFERENCE_FIELDS)})")
        if k.startswith("roi_") and not ckpt["config"].get("roi"):
            raise UsageError(f"{checkpoint}: no second stage, so {k} means nothing")
        if k.startswith("roi2_") and not ckpt["config"].get("roi2"):
            raise UsageError(f"{checkpoint}: no second head, so {k} means nothing")
        try:
            ckpt["config"] = VoteNetConfig.from_dict({**ckpt["config"], k: v}).to_dict()
        except ValueError as e:
            raise UsageError(f"{k}: {e}") from e
        if k == "roi_mirror" and v:
            try:
                require_mirror_symmetric(RobotProfile.from_dict(ckpt["profile"]), "roi_mirror")
            except ValueError as e:
                raise UsageError(str(e)) from e
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_atomic(ckpt, out)
    return out
