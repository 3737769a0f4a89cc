"""The labeling tool's API and headless path: boxes, label files, pre-labels, large clouds."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from robocal.cli import app as cli
from robocal.geometry.boxes import box_from_T
from robocal.geometry.transforms import inv_T
from robocal.geometry.upright import T_world_upright
from robocal.labeler.app import create_label_app
from robocal.labeler.prelabel import Prelabeler
from robocal.labeler.store import LabelStore
from robocal.model.dataset import PROPOSED, Dataset, Label, RobotLabel
from tests.test_label_helpers import CENTER_BASE, SIZE, Truth, make_dataset

# Robot yaw and the headset's angle from the robot's front: frame 1 is seen from behind, so
# its default front (the side facing the headset) is the robot's back.
FRAMES = [(0.6, 35.0), (2.2, 150.0), (-1.0, -60.0)]


@pytest.fixture()
def data(tmp_path: Path) -> tuple[Path, list[Truth]]:
    root = tmp_path / "ds"
    return root, make_dataset(root, FRAMES)


def client(root: Path, prelabeler: Prelabeler | None = None, **kw) -> TestClient:
    return TestClient(create_label_app(LabelStore(root, **kw), prelabeler))


def corners_of(t: Truth, order=(0, 1, 3)) -> list[list[float]]:
    return t.corners[list(order)].tolist()


def assert_is_truth(robot: dict, t: Truth, atol: float = 1e-6) -> None:
    np.testing.assert_allclose(np.reshape(robot["T_world_base"], (4, 4)), t.T_world_base,
                               atol=atol)
    np.testing.assert_allclose(robot["size"], SIZE, atol=atol)
    np.testing.assert_allclose(robot["center"], t.center, atol=atol)


def test_frames_points_and_the_page(data) -> None:
    root, truths = data
    c = client(root)
    page = c.get("/")
    assert page.status_code == 200 and "robocal label" in page.text
    assert "vendor/three.module.min.js" in page.text  # no CDN: three.js is bundled
    for f in ("app.js", "style.css", "vendor/three.module.min.js", "vendor/three.core.min.js",
              "vendor/OrbitControls.js", "vendor/LICENSE"):
        assert c.get(f"/{f}").status_code == 200, f
    info = c.get("/api/info").json()
    assert info["frames"] == 3 and info["world_up"] == [0.0, 1.0, 0.0]
    assert info["robot"]["name"] == "husky_iiwa" and info["prelabel"] == "unavailable"
    listing = c.get("/api/frames").json()
    assert [f["id"] for f in listing["frames"]] == [t.fid for t in truths]
    assert listing["counts"] == {"total": 3, "done": 0, "labelled": 0, "no_robot": 0,
                                 "skipped": 0, "proposed": 0, "unlabelled": 3}
    d = c.get(f"/api/frames/{truths[0].fid}").json()
    assert d["index"] == 0 and d["total"] == 3 and d["label"] is None
    np.testing.assert_allclose(d["camera_position"], truths[0].T_world_camera[:3, 3])
    r = c.get(f"/api/frames/{truths[0].fid}/points")
    assert r.headers["content-type"] == "application/octet-stream"
    pts = np.frombuffer(r.content, "<f4").reshape(-1, 3)
    assert len(pts) == d["n_points"] == d["n_display"] == int(r.headers["X-Points-Total"])
    # world frame: the robot's corners are in the cloud where the truth puts them
    assert np.min(np.linalg.norm(pts - truths[0].corners[0], axis=1)) < 1e-5
    for bad in ("nope", "..%2Fmeta", "000000.json"):
        assert c.get(f"/api/frames/{bad}").status_code == 404
        assert c.get(f"/api/frames/{bad}/points").status_code == 404


def test_box_from_corners_and_flip(data) -> None:
    root, truths = data
    c = client(root)
    t = truths[0]
    for order in ((0, 1, 3), (3, 1, 0), (1, 0, 2), (2, 3, 1)):
        b = c.post("/api/box-from-corners", json={"frame_id": t.fid,
                                                  "corners": corners_of(t, order)})
        assert b.status_code == 200, b.text
        assert_is_truth(b.json()["robot"], t)  # the headset is on the robot's front side
        np.testing.assert_allclose(b.json()["corners"], t.corners, atol=1e-6)
    # Seen from behind, the default front faces the headset: the robot's back. f flips it.
    t1 = truths[1]
    b = c.post("/api/box-from-corners", json={"frame_id": t1.fid, "corners": corners_of(t1)})
    robot = b.json()["robot"]
    np.testing.assert_allclose(robot["front"], -t1.T_world_base[:3, 0], atol=1e-9)
    flipped = c.post("/api/turn", json={"robot": {k: robot[k] for k in
                                                  ("T_world_base", "size", "center")}})
    assert_is_truth(flipped.json(), t1)
    # ... or a front hint (the detector's proposal, the previous label) decides it.
    hinted = c.post("/api/box-from-corners", json={"frame_id": t1.fid, "corners":
                                                   corners_of(t1),
                                                   "front": t1.T_world_base[:3, 0].tolist()})
    assert_is_truth(hinted.json()["robot"], t1)
    # The outline the page draws is the box.
    outline = np.array(hinted.json()["robot"]["outline"])
    assert outline.shape == (8, 3)
    np.testing.assert_allclose(outline[:4], t1.corners, atol=1e-6)


def test_bad_clicks_are_400_with_the_reason(data) -> None:
    root, truths = data
    c = client(root)
    t = truths[0]
    k = t.corners
    cases = {"lie on a line": [k[0], (k[0] + k[1]) / 2, k[1]],
             "same corner": [k[0], k[0], k[1]],
             "no point inside": (k[[0, 1, 3]] + [5.0, 0, 5.0])}
    for message, corners in cases.items():
        r = c.post("/api/box-from-corners",
                   json={"frame_id": t.fid, "corners": np.asarray(corners).tolist()})
        assert r.status_code == 400 and message in r.json()["detail"], (message, r.text)
    r = c.post("/api/box-from-corners", json={"frame_id": t.fid, "corners": k[:2].tolist()})
    assert r.status_code == 422  # two corners: the body's schema says three
    r = c.post("/api/box-from-corners", json={"frame_id": "nope", "corners": corners_of(t)})
    assert r.status_code == 404


def test_labels_are_written_atomically_and_read_by_the_dataset(data, monkeypatch) -> None:
    root, truths = data
    c = client(root)
    t0, t1, t2 = truths
    box = c.post("/api/box-from-corners", json={"frame_id": t0.fid,
                                                "corners": corners_of(t0)}).json()
    robot = {k: box["robot"][k] for k in ("T_world_base", "size", "center")}
    w = c.put(f"/api/frames/{t0.fid}/label",
              json={"status": "labelled", "robots": [robot],
                    "extra": {"corners": corners_of(t0), "accepted": "clicks"}})
    assert w.status_code == 200, w.text
    assert w.json()["counts"]["labelled"] == 1 and w.json()["counts"]["done"] == 1
    assert c.put(f"/api/frames/{t1.fid}/label", json={"status": "no_robot"}).status_code == 200
    assert c.put(f"/api/frames/{t2.fid}/label", json={"status": "skipped"}).status_code == 200

    ds = Dataset(root)
    lab = ds.label(t0.fid)
    assert lab.status == "labelled" and lab.source == "tool" and lab.usable
    assert lab.extra["corners"] == corners_of(t0) and lab.extra["tool"].startswith("robocal")
    np.testing.assert_allclose(lab.robots[0].T_world_base, t0.T_world_base, atol=1e-6)
    assert ds.label(t1.fid).status == "no_robot" and ds.label(t1.fid).usable
    assert ds.label(t2.fid).status == "skipped" and not ds.label(t2.fid).usable
    # What training sees: the upright box is the truth's.
    s = ds.sample(t0.fid)
    T_uw = inv_T(T_world_upright(t0.T_world_camera, ds.world_up))
    np.testing.assert_allclose(s.boxes[0], box_from_T(T_uw @ t0.T_world_base, CENTER_BASE,
                                                      SIZE), atol=1e-6)
    assert json.loads((root / "labels" / f"{t0.fid}.json").read_text())["version"] == 1

    # Refused: a robot-less 'labelled', robots on 'no_robot', a scaled matrix, 'proposed'.
    bad_T = np.diag([2.0, 2.0, 2.0, 1.0]).reshape(16).tolist()
    for body, code in (({"status": "labelled"}, 400),
                       ({"status": "no_robot", "robots": [robot]}, 400),
                       ({"status": "labelled", "robots": [dict(robot, T_world_base=bad_T)]},
                        400),
                       ({"status": "labelled", "robots": [dict(robot, size=[1, 0, 1])]}, 400),
                       ({"status": "proposed"}, 422), ({"status": "labelled", "x": 1}, 422)):
        r = c.put(f"/api/frames/{t2.fid}/label", json=body)
        assert r.status_code == code, (body, r.text)
    assert ds.label(t2.fid).status == "skipped"  # unchanged

    # A crash while writing: the old label stays whole, no temporary file is left, no other
    # frame's label changes.
    before = {p.name: p.read_bytes() for p in (root / "labels").iterdir()}

    def crash(*a, **k):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        LabelStore(root).write(t2.fid, "no_robot")
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in (root / "labels").iterdir()} == before


def test_a_relabel_keeps_what_the_tool_does_not_decide(data) -> None:
    root, truths = data
    t = truths[0]
    ds = Dataset(root)
    ds.write_label(t.fid, Label(PROPOSED, [RobotLabel(t.T_world_base, SIZE, t.center)],
                                source="detector",
                                extra={"score": 0.8, "session": "abc", "truth": {"x": 1}}))
    store = LabelStore(root)
    store.write(t.fid, "no_robot")
    lab = ds.label(t.fid)
    assert lab.extra["truth"] == {"x": 1} and lab.extra["session"] == "abc"
    assert lab.extra["proposal"] == {"source": "detector", "score": 0.8, "robots": 1}
    assert "score" not in lab.extra


def test_prelabels_recorded_and_from_a_checkpoint(data, tmp_path: Path) -> None:
    from tests.test_server_helpers import write_random_checkpoint

    root, truths = data
    t0, t1 = truths[:2]
    c = client(root)
    p = c.get(f"/api/frames/{t0.fid}/prelabel").json()
    assert p["source"] == "none" and p["state"] == "unavailable" and p["robot"] is None
    # A recording's proposed label is the frame's pre-label, without any checkpoint.
    Dataset(root).write_label(t1.fid, Label(PROPOSED, [RobotLabel(t1.T_world_base, SIZE,
                                                                  t1.center)],
                                            source="detector", extra={"score": 0.9}))
    p = c.get(f"/api/frames/{t1.fid}/prelabel").json()
    assert p["source"] == "recorded" and p["confident"] and p["score"] == 0.9
    assert_is_truth(p["robot"], t1)
    # With a checkpoint, the detector proposes (a random tiny model: a box, any box).
    pre = Prelabeler(write_random_checkpoint(tmp_path / "tiny.pt"), device="cpu")
    assert pre.wait(120), pre.error
    c = client(root, pre)
    assert c.get("/api/info").json()["prelabel"] == "ready"
    p = c.get(f"/api/frames/{t0.fid}/prelabel").json()
    assert p["source"] == "detector" and p["robot"] is not None and 0 <= p["score"] <= 1
    T = np.reshape(p["robot"]["T_world_base"], (4, 4))
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-6)  # upright: base z = world up
    assert c.get(f"/api/frames/{t0.fid}/prelabel").json() == p  # cached, deterministic


def test_headless_cli(data) -> None:
    root, truths = data
    t = truths[1]
    corners = ";".join(",".join(f"{v:.9f}" for v in p) for p in t.corners[[2, 0, 1]])
    run = CliRunner().invoke(cli, ["label", str(root), "--frame", t.fid, "--corners",
                                   corners, "--flip", "--dry-run"])
    assert run.exit_code == 0, run.output
    out = json.loads(run.output)
    assert out["written"] is False and not (root / "labels" / f"{t.fid}.json").exists()
    assert_is_truth(out["robot"], t, atol=1e-6)  # seen from behind: --flip gives the front
    run = CliRunner().invoke(cli, ["label", str(root), "--frame", t.fid, "--corners",
                                   corners, "--front", ",".join(map(str, t.T_world_base[:3,
                                                                                         0]))])
    assert run.exit_code == 0 and json.loads(run.output)["status"] == "labelled"
    assert Dataset(root).label(t.fid).status == "labelled"
    for args, message in ((["--corners", "1,2,3"], "9 numbers"),
                          (["--frame", "nope", "--corners", corners], "no frame"),
                          (["--frame", t.fid, "--corners", "0,0,0;1,0,0;2,0,0"], "on a line")):
        run = CliRunner().invoke(cli, ["label", str(root), *args] +
                                 ([] if "--frame" in args else ["--frame", t.fid]))
        assert run.exit_code != 0 and message in run.output, (args, run.output)


def test_large_clouds_stay_fast(tmp_path: Path) -> None:
    """An HL1-sized frame (200k points): the cloud, its box and a decimated view are quick."""
    root = tmp_path / "big"
    (t,) = make_dataset(root, [(0.3, 20.0)], n=82_000)
    store = LabelStore(root)
    c = TestClient(create_label_app(store))
    t0 = time.perf_counter()
    r = c.get(f"/api/frames/{t.fid}/points")
    first = time.perf_counter() - t0
    n = int(r.headers["X-Points-Total"])
    assert n >= 200_000 and len(r.content) == 12 * n  # whole: under the display limit
    t0 = time.perf_counter()
    b = c.post("/api/box-from-corners", json={"frame_id": t.fid, "corners": corners_of(t)})
    box_s = time.perf_counter() - t0
    assert_is_truth(b.json()["robot"], t)
    assert first < 2.0 and box_s < 1.0, (first, box_s)  # generous: 2 shared cores
    small = TestClient(create_label_app(LabelStore(root, max_display_points=50_000)))
    r = small.get(f"/api/frames/{t.fid}/points")
    assert int(r.headers["X-Points-Shown"]) == 50_000 == len(r.content) // 12
    assert small.get(f"/api/frames/{t.fid}").json()["n_display"] == 50_000
    # the geometry still uses every point: the same box
    b2 = small.post("/api/box-from-corners", json={"frame_id": t.fid,
                                                   "corners": corners_of(t)}).json()
    assert b2["n_points"] == b.json()["n_points"]


def test_label_cli_help_and_serve_record_option() -> None:
    out = CliRunner().invoke(cli, ["label", "--help"], terminal_width=200).output
    for opt in ("--port", "--checkpoint", "--frame", "--corners", "--flip", "--dry-run"):
        assert opt in out
    assert "--record" in CliRunner().invoke(cli, ["serve", "--help"],
                                            terminal_width=200).output
