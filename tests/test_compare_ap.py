"""benchmarks/compare_ap.py: the paired bootstrap the model card's comparisons quote."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from robocal.model.evaluate import FrameResult, compute_metrics

_spec = importlib.util.spec_from_file_location(
    "compare_ap", Path(__file__).parents[1] / "benchmarks" / "compare_ap.py")
compare_ap = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(compare_ap)

BOX = np.array([1.0, 2.0, 0.62, 1.31, 0.70, 1.24, 0.3])


def _frames(rng: np.random.Generator, n: int, p_found: float) -> list[FrameResult]:
    """n frames of one robot each: found (a box on it, facing its way) with p_found, else a
    box 3 m off; scores random, so the ranking mixes hits and misses."""
    out = []
    for _ in range(n):
        box = BOX.copy()
        if rng.random() >= p_found:
            box[0] += 3.0
        out.append(FrameResult(boxes=box[None], scores=rng.random(1), gt=BOX[None],
                               gt_hard=np.zeros(1, bool)))
    return out


def test_the_pooled_ap_is_the_evaluation_s_and_a_detector_equals_itself() -> None:
    rng = np.random.default_rng(0)
    sets = [_frames(rng, 40, 0.9), _frames(rng, 25, 0.3)]
    out = compare_ap.compare(sets, sets, resamples=200)
    for k, s in (("set 0", sets[0]), ("set 1", sets[1]), ("pooled", sets[0] + sets[1])):
        want = compute_metrics(s, np.array([0.155, 0.0, 0.62])).ap50
        assert out[k]["ap_a"] == out[k]["ap_b"] == want
        assert out[k]["diff"] == out[k]["diff_lo"] == out[k]["diff_hi"] == 0.0
        assert out[k]["p_b_better"] == 0.0
        assert out[k]["ap_a_lo"] <= want <= out[k]["ap_a_hi"]
    assert out["pooled"]["frames"] == 65


def test_a_detector_that_finds_more_is_better_in_every_resample_and_order_matters() -> None:
    rng = np.random.default_rng(1)
    a = _frames(rng, 60, 0.5)
    b = [FrameResult(boxes=BOX[None], scores=r.scores, gt=r.gt, gt_hard=r.gt_hard) for r in a]
    out = compare_ap.compare([a], [b], resamples=300)["set 0"]
    assert out["ap_b"] == 1.0 and out["diff"] > 0.3
    assert out["diff_lo"] > 0 and out["p_b_better"] == 1.0
    try:
        compare_ap.compare([a], [b[:-1]], resamples=10)
    except ValueError as e:
        assert "same frames" in str(e)
    else:
        raise AssertionError("frames of different sets were compared")


def test_scenes_are_drawn_whole() -> None:
    """One scene holding every frame: each resample is the whole set, so the interval is
    the point; two scenes: a resample holds whole scenes only (its AP is one of the few
    that whole scenes give)."""
    rng = np.random.default_rng(2)
    a = _frames(rng, 30, 0.6)
    b = _frames(rng, 30, 0.4)
    one = compare_ap.compare([a], [b], resamples=50, keys=[["s"] * 30])["set 0"]
    assert one["units"] == 1
    assert one["ap_a_lo"] == one["ap_a"] == one["ap_a_hi"]
    assert one["diff_lo"] == one["diff"] == one["diff_hi"]
    halves = [["x"] * 15 + ["y"] * 15]
    two = compare_ap.compare([a], [b], resamples=200, keys=halves)["set 0"]
    x, y = np.arange(15), np.arange(15, 30)
    parts = compare_ap.matched(a)
    possible = {compare_ap.ap_of(parts, i) for i in (np.r_[x, x], np.r_[y, y], np.r_[x, y])}
    assert two["units"] == 2 and {two["ap_a_lo"], two["ap_a_hi"]} <= possible
    try:
        compare_ap.compare([a], [b], resamples=5, keys=[["s"] * 29])
    except ValueError as e:
        assert "one scene key per frame" in str(e)
    else:
        raise AssertionError("keys of another length were taken")


def test_the_cache_is_keyed_by_the_weights_not_their_path(tmp_path: Path) -> None:
    """The shipped file's path names whichever version ships: weights written over it must
    not be served the results cached for the weights before them."""
    from tests.test_server_helpers import write_random_checkpoint
    from tests.test_votenet import make_dataset

    make_dataset(tmp_path / "data", 2, seed=5)
    data = tmp_path / "data"
    ckpt, kept = tmp_path / "shipped.pt", tmp_path / "kept.pt"
    write_random_checkpoint(ckpt, seed=1)
    kept.write_bytes(ckpt.read_bytes())
    first = compare_ap.frame_results(ckpt, [str(data)], tmp_path / "cache")
    assert len(list((tmp_path / "cache").iterdir())) == 1
    write_random_checkpoint(ckpt, seed=2)  # another version at the same path
    compare_ap.frame_results(ckpt, [str(data)], tmp_path / "cache")
    assert len(list((tmp_path / "cache").iterdir())) == 2
    ckpt.write_bytes(kept.read_bytes())  # the first again: its results, from the cache
    again = compare_ap.frame_results(ckpt, [str(data)], tmp_path / "cache")
    assert len(list((tmp_path / "cache").iterdir())) == 2
    assert [len(r.boxes) for r in again] == [len(r.boxes) for r in first]
