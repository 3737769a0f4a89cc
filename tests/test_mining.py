"""Hard-negative mining and training mixes: which frames are scored, what a mix links, refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from robocal.cli import app
from robocal.geometry.sensors import Sensor
from robocal.model.dataset import Dataset, DepthFrame
from robocal.model.detector import Detector
from robocal.model.mining import build_mix, mine, read_scores, write_scores
from robocal.model.profiles import load_profile
from tests.test_server_helpers import write_random_checkpoint
from tests.test_votenet import make_dataset


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # score_threshold 0: a random model always returns detections, so scores are not all 0
    return write_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


def test_mine_scores_exactly_the_robot_free_frames(tmp_path: Path, tiny_ckpt: Path) -> None:
    ds = make_dataset(tmp_path / "a", 8, no_robot_every=4)  # f0003 and f0007 have no robot
    scores = mine(tiny_ckpt, [tmp_path / "a"])
    assert list(scores) == [str((tmp_path / "a").resolve())]
    got = scores[str((tmp_path / "a").resolve())]
    assert sorted(got) == ["f0003", "f0007"]
    det = Detector.load(tiny_ckpt)
    for fid, score in got.items():
        assert 0.0 < score <= 1.0
        assert score == pytest.approx(det.detect(ds.sample(fid).points)[0].score)

    path = tmp_path / "mined.json"
    write_scores(scores, path, tiny_ckpt)
    assert read_scores(path) == scores
    (tmp_path / "bad.json").write_text(json.dumps({"f0003": 0.2}))
    with pytest.raises(ValueError, match="robocal mine"):
        read_scores(tmp_path / "bad.json")


def test_mix_repeats_robots_and_hard_negatives(tmp_path: Path) -> None:
    a = make_dataset(tmp_path / "a", 8, no_robot_every=4)  # 6 robot, 2 robot-free
    b = make_dataset(tmp_path / "b", 4, seed=1, no_robot_every=2)  # 2 robot, 2 robot-free
    ra, rb = str(a.root.resolve()), str(b.root.resolve())
    hard = {ra: {"f0003": 0.9, "f0007": 0.1}, rb: {"f0001": 0.3, "f0003": 0.29}}
    counts = build_mix(tmp_path / "mix", [a.root, b.root], robot_repeats=2, hard=hard,
                       hard_threshold=0.3, hard_repeats=3)
    assert counts == {"robot": 8, "robot_free": 4, "hard": 6, "frames": 8 * 2 + 4 + 6}

    mix = Dataset(tmp_path / "mix")
    assert len(mix) == counts["frames"]
    # ids never collide across sources (both have an f0001); repeats are _r<k>
    assert {"s0_f0000", "s0_f0000_r1", "s1_f0000", "s1_f0000_r1"} <= set(mix.ids)
    assert {"s0_f0003", "s0_f0003_r1", "s0_f0003_r2", "s0_f0003_r3"} <= set(mix.ids)
    assert "s0_f0007_r1" not in mix.ids and "s1_f0003_r1" not in mix.ids  # below threshold
    assert "s1_f0001_r3" in mix.ids  # exactly at the threshold is hard
    # each entry is its source's frame and label: same points, same boxes
    for mid, (src, fid) in {"s0_f0002_r1": (a, "f0002"), "s1_f0001_r2": (b, "f0001")}.items():
        got, want = mix.sample(mid), src.sample(fid)
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_array_equal(got.boxes, want.boxes)
        assert mix.label(mid).to_json() == src.label(fid).to_json()
    assert mix.meta["generator"]["name"] == "robocal mix"
    assert mix.meta["generator"]["sources"] == sorted([ra, rb])


def test_mix_refuses_and_leaves_nothing(tmp_path: Path) -> None:
    a = make_dataset(tmp_path / "a", 4)
    other = Dataset.create(tmp_path / "ahat", Sensor.from_preset("hl2_ahat"),
                           load_profile("husky_iiwa"))
    other.write_frame(DepthFrame(id="x", T_world_camera=np.eye(4), t=0.0, sequence="s",
                                 points=np.zeros((10, 3), np.float32)))
    with pytest.raises(ValueError, match="sensor"):
        build_mix(tmp_path / "mix", [a.root, other.root])
    with pytest.raises(ValueError, match="not sources"):
        build_mix(tmp_path / "mix", [a.root], hard={"/elsewhere": {"f0003": 1.0}})
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        build_mix(tmp_path / "full", [a.root])
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"
    assert not (tmp_path / "mix").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "ahat", "full"]  # no temp dirs


def test_cli_mine_then_mix(tmp_path: Path, tiny_ckpt: Path) -> None:
    make_dataset(tmp_path / "a", 8, no_robot_every=4)
    runner = CliRunner()
    r = runner.invoke(app, ["mine", str(tmp_path / "a"), "--json", str(tmp_path / "m.json"),
                            "--checkpoint", str(tiny_ckpt)])
    assert r.exit_code == 0, r.output
    assert "2 robot-free frames" in r.output
    r = runner.invoke(app, ["mix", str(tmp_path / "a"), "--out", str(tmp_path / "mix"),
                            "--robot-repeats", "2", "--hard", str(tmp_path / "m.json"),
                            "--hard-threshold", "0", "--hard-repeats", "1"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output.strip().splitlines()[-1]) == \
        {"robot": 6, "robot_free": 2, "hard": 2, "frames": 16}
    r = runner.invoke(app, ["mix", str(tmp_path / "a"), "--out", str(tmp_path / "mix")])
    assert r.exit_code == 2 and "exists" in r.output


def test_cli_synth_negatives_set(tmp_path: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["synth", "--out", str(tmp_path / "neg"), "--frames", "4",
                            "--seed", "5", "--frames-per-sequence", "2", "--robot-absent", "1",
                            "--distractors", "1", "2", "--boxes", "5", "5", "--look-away", "0",
                            "--decoys", "0.5"])
    assert r.exit_code == 0, r.output
    ds = Dataset(tmp_path / "neg")
    cfg = ds.meta["generator"]["config"]
    assert (cfg["p_robot_absent"], cfg["n_distractors"], cfg["n_boxes"], cfg["p_look_away"],
            cfg["p_decoy"]) == (1.0, [1, 2], [5, 5], 0.0, 0.5)
    assert all(ds.label(i).status == "no_robot" for i in range(len(ds)))
    r = runner.invoke(app, ["synth", "--out", str(tmp_path / "bad"), "--distractors", "3", "1"])
    assert r.exit_code == 2 and "min <= max" in r.output
    assert not (tmp_path / "bad").exists()


def test_mix_without_scores_has_no_hard_frames_whatever_the_threshold(tmp_path: Path) -> None:
    a = make_dataset(tmp_path / "a", 8, no_robot_every=4)
    counts = build_mix(tmp_path / "mix", [a.root], hard_threshold=0.0, hard_repeats=3)
    assert counts["hard"] == 0 and counts["frames"] == 8
