"""The labeling tool's web app: the page (labeler/static/) and its JSON + binary API.

    GET  /api/info                     dataset, robot profile, pre-label state
    GET  /api/frames                   every frame's id and label status, counts
    GET  /api/frames/{id}              pose, point counts, its label
    GET  /api/frames/{id}/points       the world-frame cloud: float32 little-endian x,y,z
    GET  /api/frames/{id}/label        its label (404 if none)
    PUT  /api/frames/{id}/label        a person's decision: labelled | no_robot | skipped
    GET  /api/frames/{id}/prelabel     the recorded or the detector's proposal
    POST /api/box-from-corners         3 clicked corners -> the box
    POST /api/turn                     a box turned by quarter turns (f: flip the front)

Everything is in the world frame, like the label files. The page needs nothing from the
network: three.js is bundled in labeler/static/vendor/.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI, HTTPException
from fastapi.responses import Response
from fastapi.staticfiles import StaticFiles

from robocal.geometry.transforms import T_to_list, TransformError
from robocal.labeler.geometry import turn_box
from robocal.labeler.prelabel import DEFAULT_MIN_SCORE, Prelabeler, proposal_for
from robocal.labeler.schemas import (
    BoxOut,
    CornersIn,
    Counts,
    FrameDetail,
    FrameList,
    FrameSummary,
    InfoOut,
    LabelIn,
    LabelOut,
    PrelabelOut,
    ProfileOut,
    RobotBoxOut,
    TurnIn,
    Written,
)
from robocal.labeler.store import TOOL_NAME, LabelStore, UnknownFrame
from robocal.model.dataset import RobotLabel

STATIC = Path(__file__).parent / "static"


def _frame(store: LabelStore, fid: str) -> str:
    try:
        return store.check(fid)
    except UnknownFrame:
        raise HTTPException(404, f"no frame {fid!r} in {store.root}") from None


def create_label_app(store: LabelStore, prelabeler: Prelabeler | None = None,
                     min_score: float = DEFAULT_MIN_SCORE) -> FastAPI:
    app = FastAPI(title="robocal label", version=TOOL_NAME.split("/")[-1],
                  description="Label robot boxes in a dataset's point clouds (3 clicks on "
                              "the base's corners). docs/labeling.md.")
    app.state.store, app.state.prelabeler = store, prelabeler

    # Plain `def` routes: FastAPI runs them in its thread pool, so reading a frame or running
    # the detector never blocks the event loop.

    @app.get("/api/info", response_model=InfoOut)
    def info() -> InfoOut:
        p = store.ds.profile
        pre = prelabeler.state if prelabeler is not None else "unavailable"
        return InfoOut(
            tool=TOOL_NAME, dataset=str(store.root), frames=len(store.ids),
            world_up=list(store.ds.world_up),
            robot=ProfileOut(name=p.name, size=p.box_size.tolist(),
                             center_base=p.box_center_base.tolist()),
            max_height_m=store.cfg.max_height_m, max_display_points=store.max_display_points,
            prelabel=pre, prelabel_error=prelabeler.error if prelabeler else None,
            min_score=min_score)

    @app.get("/api/frames", response_model=FrameList)
    def frames() -> FrameList:
        st = store.statuses()
        return FrameList(frames=[FrameSummary(id=f, status=s) for f, s in st],
                         counts=Counts(**store.counts(st)))

    @app.get("/api/frames/{fid}", response_model=FrameDetail)
    def frame(fid: str) -> FrameDetail:
        _frame(store, fid)
        cloud = store.cloud(fid)
        shown, total = store.display_points(fid)
        label = store.label(fid)
        return FrameDetail(
            id=fid, index=store.ids.index(fid), total=len(store.ids), sequence=cloud.sequence,
            t=cloud.t, T_world_camera=T_to_list(cloud.T_world_camera),
            camera_position=cloud.T_world_camera[:3, 3].tolist(), n_points=total,
            n_display=len(shown), label=LabelOut.of(label) if label is not None else None)

    @app.get("/api/frames/{fid}/points", response_class=Response,
             responses={200: {"content": {"application/octet-stream": {}},
                              "description": "N x 3 float32 little-endian, world frame"}})
    def points(fid: str) -> Response:
        _frame(store, fid)
        shown, total = store.display_points(fid)
        return Response(shown.astype("<f4", copy=False).tobytes(),
                        media_type="application/octet-stream",
                        headers={"X-Points-Total": str(total), "X-Points-Shown": str(len(shown)),
                                 "Cache-Control": "no-cache"})

    @app.get("/api/frames/{fid}/label", response_model=LabelOut)
    def get_label(fid: str) -> LabelOut:
        _frame(store, fid)
        label = store.label(fid)
        if label is None:
            raise HTTPException(404, f"frame {fid!r} has no label")
        return LabelOut.of(label)

    @app.put("/api/frames/{fid}/label", response_model=Written)
    def put_label(fid: str, body: LabelIn) -> Written:
        _frame(store, fid)
        try:
            robots = [r.to_robot() for r in body.robots]
            label = store.write(fid, body.status, robots, body.extra)
        except (ValueError, TransformError) as e:
            raise HTTPException(400, str(e)) from e
        return Written(label=LabelOut.of(label),
                       counts=Counts(**store.counts(store.cached_statuses())))

    @app.get("/api/frames/{fid}/prelabel", response_model=PrelabelOut)
    def prelabel(fid: str) -> PrelabelOut:
        _frame(store, fid)
        state = prelabeler.state if prelabeler is not None else "unavailable"
        prop = proposal_for(store, prelabeler, fid)
        if prop is None:
            msg = {"loading": "the detector is loading", "failed": "the detector failed",
                   "unavailable": "no detector (--checkpoint) and no recorded proposal"}
            return PrelabelOut(state=state, source="none", message=msg.get(state, ""))
        confident = prop.robot is not None and (prop.score is None or prop.score >= min_score)
        if prop.robot is None:
            message = "the detector found no robot"
        elif not confident:
            message = f"low score {prop.score:.2f} (under {min_score:.2f})"
        else:
            message = ""
        return PrelabelOut(state=state, source=prop.source, score=prop.score,
                           confident=confident, message=message,
                           robot=RobotBoxOut.of(prop.robot) if prop.robot else None)

    @app.post("/api/box-from-corners", response_model=BoxOut)
    def box_from_corners(body: CornersIn) -> BoxOut:
        _frame(store, body.frame_id)
        try:
            b = store.box(body.frame_id, body.corners, body.front)
        except ValueError as e:
            raise HTTPException(400, str(e)) from e
        return BoxOut(robot=RobotBoxOut.of(RobotLabel(b.T_world_base, b.size, b.center)),
                      corners=b.corners.tolist(), corner_index=b.corner_index,
                      n_points=b.n_points, tilt_deg=b.tilt_deg, snapped=b.snapped)

    @app.post("/api/turn", response_model=RobotBoxOut)
    def turn(body: TurnIn) -> RobotBoxOut:
        try:
            r = body.robot.to_robot()
        except (ValueError, TransformError) as e:
            raise HTTPException(400, str(e)) from e
        T, size = turn_box(r.T_world_base, r.size, r.center, body.quarter_turns)
        return RobotBoxOut.of(RobotLabel(T, size, r.center))

    app.mount("/", StaticFiles(directory=STATIC, html=True), name="static")
    return app
