import numpy as np
import pytest

from robocal.model.evaluate import FrameResult, average_precision, compute_metrics, match_frame

CB = np.array([0.155, 0.0, 0.62])
GT = np.array([1.0, 2.0, 0.62, 1.31, 0.7, 1.24, 0.5])


def fr(boxes, scores, gts=(GT,), hard=None):
    gts = np.array(gts).reshape(-1, 7)
    return FrameResult(np.array(boxes).reshape(-1, 7), np.array(scores, float), gts,
                       np.zeros(len(gts), bool) if hard is None else np.array(hard))


def test_average_precision_hand_cases():
    assert average_precision(np.array([0.9]), np.array([True]), 1) == pytest.approx(1.0)
    # TP, FP, TP over 2 robots: precision envelope 1 up to recall 0.5, then 2/3 to recall 1
    ap = average_precision(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 2)
    assert ap == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    # a missed robot caps recall
    assert average_precision(np.array([0.9]), np.array([True]), 2) == pytest.approx(0.5)
    assert average_precision(np.array([]), np.array([], bool), 1) == 0.0


def test_flipped_heading_is_never_a_match():
    flipped = GT.copy()
    flipped[6] += np.pi
    scores, tps = match_frame(fr([flipped], [0.9]), 0.25)
    assert tps == [False]
    m = compute_metrics([fr([flipped], [0.9])], CB)
    assert m.flip_rate == 1.0 and m.top1_recall == 0.0
    assert m.yaw_err_median_deg == pytest.approx(180.0)


def test_duplicates_count_once_and_hard_robots_are_ignored():
    near = GT + [0.05, 0, 0, 0, 0, 0, 0.02]
    _, tps = match_frame(fr([GT, near], [0.9, 0.8]), 0.5)
    assert tps == [True, False]
    scores, tps = match_frame(fr([GT], [0.9], hard=[True]), 0.25)
    assert scores == [] and tps == []


def test_metrics_errors_and_empty_frame_false_positives():
    off = GT + [0.03, 0.04, 0, 0.1, 0, 0, np.radians(2)]
    results = [fr([off], [0.95]), fr([GT + [5, 0, 0, 0, 0, 0, 0]], [0.6], gts=()),
               fr([], [], gts=())]
    m = compute_metrics(results, CB)
    assert m.robot_frames == 1 and m.empty_frames == 2
    assert m.ap25 == pytest.approx(1.0) and m.top1_recall == 1.0
    assert m.yaw_err_median_deg == pytest.approx(2.0)
    assert m.size_err_mean_m[0] == pytest.approx(0.1)
    assert m.fp_rate_empty == pytest.approx(0.5)
    # the base sits 0.155 m behind the box centre along each box's own heading
    def base(b):
        return b[:2] - 0.155 * np.array([np.cos(b[6]), np.sin(b[6])])

    assert m.pos_err_median_m == pytest.approx(np.linalg.norm(base(off) - base(GT)))
    assert m.pos_err_median_m != pytest.approx(0.05)  # the heading's lever arm counts
    assert m.fp_empty_frames == 1 and "50.00 % (1 of 2)" in m.table()


def test_a_set_without_robots_reports_na_and_writes_valid_json(tmp_path):
    import json

    from robocal.model.evaluate import write_json

    m = compute_metrics([fr([GT], [0.7], gts=()), fr([], [], gts=())], CB)
    assert m.fp_rate_empty == pytest.approx(0.5) and np.isnan(m.top1_recall)
    assert "| AP@0.25" in m.table() and "n/a" in m.table() and "nan" not in m.table()
    write_json(m, tmp_path / "m.json", data="neg")
    doc = json.loads((tmp_path / "m.json").read_text())  # strict JSON: no NaN
    assert doc["ap25"] is None and doc["top1_recall"] is None and doc["fp_rate_empty"] == 0.5
    assert doc["size_err_mean_m"] == [None, None, None]
