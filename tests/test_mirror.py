"""Mirror symmetry of a robot profile, and the mirroring options that need it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from robocal.errors import UsageError
from robocal.model.augment import AugmentConfig, for_profile
from robocal.model.checkpoint import export_weights, read_checkpoint
from robocal.model.detector import DEFAULT_WEIGHTS
from robocal.model.profiles import load_profile
from robocal.model.robot_model import (
    load_robot_model,
    mirror_gap,
    mirror_symmetric,
    require_mirror_symmetric,
)
from robocal.model.roi_train import RoiTrainConfig, train_roi


@pytest.fixture(scope="module")
def off_centre(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A profile whose Husky stands 0.2 m to the left of the base's origin: not symmetric
    about the base's x-z plane (its model cached beside the JSON)."""
    path = tmp_path_factory.mktemp("profile") / "husky_off_centre.json"
    path.write_text(json.dumps({
        "name": "husky_off_centre",
        "parts": [{"urdf": "husky/husky.urdf", "xyz": [0.0, 0.2, 0.0]}],
        "box_base": {"min": [-0.5, -0.15, 0.0], "max": [0.5, 0.55, 0.4]}}))
    return path


def test_mirror_gap_tells_the_symmetric_robot_from_one_off_its_centre_line(
        off_centre: Path) -> None:
    shipped = load_profile("husky_iiwa")
    assert mirror_gap(load_robot_model(shipped)) < 1e-3 and mirror_symmetric(shipped)
    off = load_profile(str(off_centre))
    assert mirror_gap(load_robot_model(off)) > 0.3 and mirror_symmetric(off) is False
    require_mirror_symmetric(shipped, "x")
    with pytest.raises(ValueError, match="'husky_off_centre' is not symmetric"):
        require_mirror_symmetric(off, "--mirror 0.5")


def test_flips_are_turned_off_for_a_robot_that_is_not_symmetric(off_centre: Path) -> None:
    cfg = AugmentConfig()
    same, why = for_profile(cfg, load_profile("husky_iiwa"))
    assert same == cfg and why is None
    off, why = for_profile(cfg, load_profile(str(off_centre)))
    assert (off.flip_x, off.flip_y) == (0.0, 0.0) and why and "flips off" in why
    assert (off.rotate_deg, off.scale_min, off.scale_max) == (cfg.rotate_deg, cfg.scale_min,
                                                              cfg.scale_max)


def test_mirroring_options_refuse_a_robot_that_is_not_symmetric(
        off_centre: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """export --roi-mirror and train-roi --mirror on weights of the off-centre robot: a clear
    refusal, nothing written; on the shipped robot export goes ahead."""
    monkeypatch.setenv("ROBOCAL_CACHE_DIR", str(tmp_path / "cache"))
    ckpt = read_checkpoint(DEFAULT_WEIGHTS)
    ckpt["profile"] = json.loads(off_centre.read_text())
    off = tmp_path / "off.pt"
    torch.save(ckpt, off)
    with pytest.raises(UsageError, match="not symmetric"):
        export_weights(off, tmp_path / "x.pt", {"roi_mirror": True})
    assert not (tmp_path / "x.pt").exists()
    export_weights(off, tmp_path / "y.pt", {"roi_draws": 2})  # no mirror: no check
    first = export_weights(off, tmp_path / "first.pt", no_heads=True)  # train-roi's input
    crops = tmp_path / "crops.npz"
    np.savez(crops, feats=np.zeros((2, 4, 8), np.float32), count=np.full(2, 8),
             boxes=np.zeros((2, 7), np.float32), gt=np.zeros((2, 7), np.float32),
             label=np.array([1, 0]), score1=np.ones(2, np.float32), frame=np.arange(2))
    with pytest.raises(ValueError, match=r"mirroring crops \(mirror_prob 0.5\) mirrors"):
        train_roi([crops], first, tmp_path / "run", RoiTrainConfig(mirror_prob=0.5))
    assert not (tmp_path / "run").exists()
    export_weights(DEFAULT_WEIGHTS, tmp_path / "z.pt", {"roi_mirror": True})


def test_training_turns_the_flips_off_for_a_robot_that_is_not_symmetric(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """train() on data whose robot is judged not symmetric: it says so and its checkpoint's
    training config has no flips; the shipped robot keeps them."""
    import robocal.model.robot_model as robot_model
    from robocal.model.train import train
    from tests.test_votenet import _tiny_overrides, make_dataset

    make_dataset(tmp_path / "data", 3, seed=1)
    kw = dict(device="cpu", num_workers=0, model_overrides=_tiny_overrides(), progress=False,
              train_overrides={"iterations": 1, "batch_size": 2, "val_every": 10})
    kept = read_checkpoint(train(tmp_path / "data", "cpu", tmp_path / "a", **kw).last)
    assert kept["train_config"]["augment"]["flip_x"] == 0.5
    monkeypatch.setattr(robot_model, "mirror_symmetric", lambda profile: False)
    off = read_checkpoint(train(tmp_path / "data", "cpu", tmp_path / "b", **kw).last)
    aug = off["train_config"]["augment"]
    assert (aug["flip_x"], aug["flip_y"]) == (0.0, 0.0)
    assert "flips off" in capsys.readouterr().out
