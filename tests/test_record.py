"""Recording (server/recorder.py): frames and proposals into the dataset format, per sensor."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import T_to_list
from robocal.model.dataset import Dataset
from robocal.server.prep import PrepLimits, check_frame, resolve_sensor
from robocal.server.recorder import Recorder, check_record_dir
from robocal.wire.codecs import encode_array
from robocal.wire.protocol import Detection, Frame
from robocal.wire.protocol import Sensor as SensorMsg
from tests.test_label_helpers import look_at

LIMITS = PrepLimits(max_points=512 * 512, max_array_bytes=512 * 512 * 12)
UP = np.array([0.0, 1.0, 0.0])


def profile():
    from robocal.model.profiles import load_profile

    return load_profile("husky_iiwa")


def depth_checked(preset: str, seq: int, seed: int = 0, world_up=UP):
    sensor = resolve_sensor(SensorMsg(preset=preset), LIMITS)
    rng = np.random.default_rng(seed)
    depth = rng.integers(500, 3000, (sensor.height, sensor.width), dtype=np.uint16)
    T_wc = look_at(np.array([0.0, 0.0, 0.0]), np.array([0.0, -1.0, -2.0]))
    msg = Frame.model_validate({"type": "frame", "seq": seq, "t": 0.2 * seq,
                                "depth": encode_array(depth, "zstd"),
                                "T_world_camera": T_to_list(T_wc),
                                "T_map_base": T_to_list(np.eye(4))})
    return check_frame(msg, sensor, np.asarray(world_up, float), LIMITS), depth, T_wc


def points_checked(seq: int, world_up=UP):
    pts = np.random.default_rng(seq).normal(0, 1, (500, 3)).astype(np.float32)
    pts[0] = np.nan  # an invalid point, as some clients send: dropped
    msg = Frame.model_validate({"type": "frame", "seq": seq, "t": float(seq),
                                "points": encode_array(pts, "raw"),
                                "T_world_camera": T_to_list(np.eye(4))})
    return check_frame(msg, None, np.asarray(world_up, float), LIMITS), pts


def detection(score: float) -> Detection:
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # base z = world y
    T[:3, 3] = [0.5, -1.6, -2.0]
    return Detection(score=score, center=[0.655, -0.98, -2.0], size=[1.31, 0.7, 1.24],
                     T_world_base=T_to_list(T))


def recorder(root: Path, **kw) -> Recorder:
    r = Recorder(root, LIMITS, **kw)
    r.set_model(profile(), {"server": "robocal/test", "model": {"checkpoint": "tiny.pt"}})
    return r


def test_record_dir_must_be_new_empty_or_a_dataset(tmp_path: Path) -> None:
    check_record_dir(tmp_path / "new")
    (tmp_path / "empty").mkdir()
    check_record_dir(tmp_path / "empty")
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="neither a dataset nor empty"):
        check_record_dir(tmp_path / "home")
    with pytest.raises(ValueError, match="not a directory"):
        check_record_dir(tmp_path / "home" / "notes.txt")
    Dataset.create(tmp_path / "ds", Sensor.from_preset("hl2_longthrow"), profile())
    check_record_dir(tmp_path / "ds")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "meta.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="not a readable dataset"):
        check_record_dir(tmp_path / "bad")


def test_sessions_frames_labels_and_sensors(tmp_path: Path) -> None:
    root = tmp_path / "rec"
    rec = recorder(root)
    rec.start()
    # Session a: long throw. Its first frame gets an answer, its second is never answered
    # (replaced by a newer one, say): recorded without a label.
    a = [rec.new_tag("sess-a", s) for s in (7, 8)]
    ca, depth_a, T_wc = depth_checked("hl2_longthrow", 7)
    rec.frame(a[0], ca)
    rec.frame(a[1], depth_checked("hl2_longthrow", 8, seed=1)[0])
    rec.propose(a[0], [detection(0.8), detection(0.4)])
    # Session b: AHAT, another sensor: a dataset of its own under root.
    b = rec.new_tag("sess-b", 0)
    rec.frame(b, depth_checked("hl2_ahat", 0)[0])
    rec.propose(b, [])
    # Session c: points (no LUT needed) join root; session d: points, another world_up.
    c = rec.new_tag("sess-c", 3)
    cc, pts = points_checked(3)
    rec.frame(c, cc)
    rec.propose(c, [detection(0.6)])
    d = rec.new_tag("predict-0123456789abcdef0123456789abcdef", 0)
    rec.frame(d, points_checked(0, world_up=(0.0, -1.0, 0.0))[0])
    # A label for a frame that was never recorded is dropped.
    rec.propose(rec.new_tag("sess-e", 0), [detection(0.9)])
    rec.close()
    assert rec.failures == 0 and rec.unrecorded == 0
    assert rec.frames_written == 5 and rec.labels_written == 3

    ds = Dataset(root)
    assert ds.sensor.preset == "hl2_longthrow" and ds.world_up == (0.0, 1.0, 0.0)
    np.testing.assert_array_equal(ds.sensor.lut, Sensor.from_preset("hl2_longthrow").lut)
    assert ds.meta["generator"]["server"] == "robocal/test" and ds.profile.name == "husky_iiwa"
    assert ds.ids == sorted([a[0].frame_id, a[1].frame_id, c.frame_id])
    assert a[0].frame_id.endswith("-sess-a-000000") and a[1].frame_id.endswith("-000001")
    f = ds.frame(a[0].frame_id)
    np.testing.assert_array_equal(f.depth, depth_a)  # exactly as sent
    np.testing.assert_array_equal(f.T_world_camera, T_wc)
    np.testing.assert_array_equal(f.T_map_base, np.eye(4))
    assert f.t == pytest.approx(1.4) and f.sequence == a[0].sequence
    lab = ds.label(a[0].frame_id)
    assert lab.status == "proposed" and lab.source == "detector" and not lab.usable
    assert lab.extra["score"] == 0.8 and len(lab.extra["detections"]) == 2
    assert lab.extra["seq"] == 7 and lab.extra["model"] == "tiny.pt"
    np.testing.assert_allclose(lab.robots[0].center, [0.655, -0.98, -2.0])
    assert ds.label(a[1].frame_id) is None  # never answered: unlabelled, still recorded
    fc = ds.frame(c.frame_id)
    assert fc.depth is None and len(fc.points) == 499  # the NaN point dropped
    np.testing.assert_array_equal(fc.points, pts[1:])

    subs = sorted(p for p in root.iterdir() if p.name.startswith("sensor-"))
    assert len(subs) == 2
    by_kind = {Dataset(p).sensor.width: Dataset(p) for p in subs}
    ahat, pts_ds = by_kind[512], by_kind[1]
    assert ahat.ids == [b.frame_id] and ahat.label(b.frame_id).robots == []
    assert ahat.label(b.frame_id).extra["score"] is None  # the detector found nothing
    assert pts_ds.world_up == (0.0, -1.0, 0.0) and pts_ds.meta["generator"]["points_only"]
    assert pts_ds.ids == [d.frame_id] and "predict-0123456789ab" in d.frame_id

    # A second run of the server: same sensor, same dataset; a label a person wrote first is
    # never replaced by a late proposal. A frame never replaces another: ids are unique.
    rec2 = recorder(root)
    rec2.start()
    t = rec2.new_tag("sess-f", 9)
    rec2.frame(t, depth_checked("hl2_longthrow", 9)[0])
    deadline = time.monotonic() + 10
    while not (root / "frames" / f"{t.frame_id}.npz").exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    (root / "labels" / f"{t.frame_id}.json").write_text(json.dumps(
        {"version": 1, "status": "no_robot", "source": "tool", "robots": []}))
    rec2.propose(t, [detection(0.99)])
    rec2.close()
    ds.refresh()
    assert t.frame_id in ds.ids and len(ds.ids) == 4 and t.sequence != a[0].sequence
    assert Dataset(root).label(t.frame_id).status == "no_robot"
    rec3 = recorder(root)  # even a reused id (it cannot happen: ids carry the session)
    rec3.start()
    rec3.frame(a[0], depth_checked("hl2_longthrow", 7, seed=5)[0])
    rec3.close()
    np.testing.assert_array_equal(Dataset(root).frame(a[0].frame_id).depth, depth_a)
    assert list(root.glob("**/.*.tmp")) == []


def test_a_full_queue_leaves_frames_unrecorded_not_the_server_blocked(tmp_path: Path) -> None:
    rec = recorder(tmp_path / "rec", queue_size=1)  # not started: nothing drains the queue
    checked = points_checked(0)[0]
    rec.frame(rec.new_tag("s", 0), checked)
    rec.frame(rec.new_tag("s", 1), checked)
    rec.propose(rec.new_tag("s", 2), [])
    assert rec.unrecorded == 2
