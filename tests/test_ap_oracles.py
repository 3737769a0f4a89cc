"""benchmarks/ap_oracles.py: the top-detection error classes and the oracles' APs."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from robocal.model.evaluate import FrameResult

_spec = importlib.util.spec_from_file_location(
    "ap_oracles", Path(__file__).parents[1] / "benchmarks" / "ap_oracles.py")
ap_oracles = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ap_oracles)

BOX = np.array([1.0, 2.0, 0.62, 1.31, 0.70, 1.24, 0.3])


def _frame(box: np.ndarray) -> FrameResult:
    return FrameResult(boxes=box[None], scores=np.array([0.9]), gt=BOX[None],
                       gt_hard=np.zeros(1, bool))


def test_each_error_is_its_own_class_and_only_its_oracle_mends_it() -> None:
    backwards = BOX.copy()
    backwards[6] += np.pi
    shifted = BOX.copy()
    shifted[:2] += 0.55 * np.array([np.cos(0.3), np.sin(0.3)])  # along its length: IoU < 0.5
    sideways = BOX.copy()
    sideways[6] += np.pi / 2
    far = BOX.copy()
    far[0] += 3.0
    frames = {"backwards": _frame(backwards), "misplaced": _frame(shifted),
              "sideways": _frame(sideways), "missed": _frame(far), "matched": _frame(BOX)}
    kinds = {k: ap_oracles.top_errors([f]) for k, f in frames.items()}
    assert kinds["backwards"]["backwards"] == 1.0
    assert kinds["misplaced"]["misplaced"] == 1.0
    assert kinds["sideways"]["misplaced"] == 1.0
    assert kinds["sideways"]["misplaced_yaw_median_deg"] == pytest.approx(90.0)
    assert kinds["missed"]["missed"] == 1.0 and kinds["matched"]["matched"] == 1.0

    def ap(kind: str, oracle: str | None = None) -> float:
        rs = [frames[kind]]
        return ap_oracles.ap50(rs if oracle is None else ap_oracles.with_oracle(rs, oracle))

    assert ap("matched") == 1.0
    assert all(ap("matched", o) == 1.0 for o in ap_oracles.ORACLES)
    assert ap("backwards") == 0.0
    assert ap("backwards", "yaw") == ap("backwards", "flip undone") == 1.0
    assert ap("backwards", "xy") == ap("backwards", "backwards dropped") == 0.0
    assert ap("misplaced") == 0.0 and ap("misplaced", "xy") == 1.0
    assert ap("misplaced", "yaw") == 0.0
    assert ap("sideways") == 0.0 and ap("sideways", "yaw") == 1.0
    assert ap("sideways", "flip undone") == 0.0
    assert all(ap("missed", o) == 0.0 for o in ap_oracles.ORACLES)
    assert frames["backwards"].boxes[0, 6] == backwards[6]  # the results are not changed


def test_dropping_a_backwards_detection_lets_the_right_one_rank_first() -> None:
    """Two detections on one robot: the backwards one scored higher. As evaluated it costs
    precision; dropped, the right one is a match at the top of the ranking."""
    backwards = BOX.copy()
    backwards[6] += np.pi
    moved = BOX.copy()
    moved[:2] += 5.0
    rs = [FrameResult(boxes=np.stack([backwards, moved]), scores=np.array([0.9, 0.8]),
                      gt=np.stack([BOX, moved]), gt_hard=np.zeros(2, bool)),
          FrameResult(boxes=np.stack([BOX]), scores=np.array([0.5]), gt=BOX[None],
                      gt_hard=np.zeros(1, bool))]
    assert ap_oracles.ap50(rs) < ap_oracles.ap50(ap_oracles.with_oracle(rs, "backwards dropped"))
