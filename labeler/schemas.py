"""The labeling tool's HTTP API bodies (pydantic). Everything is in the world frame."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from robocal.geometry.transforms import T_from_list, T_to_list
from robocal.labeler.geometry import box_outline
from robocal.model.dataset import Label, RobotLabel

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Transform = Annotated[list[float], Field(min_length=16, max_length=16,
                                         description="T_world_base, 4x4 row-major")]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RobotBox(_Body):
    """A robot as a label stores it (docs/dataset.md)."""

    T_world_base: Transform
    size: Vec3 = Field(description="full sizes along base x, base y, up (m)")
    center: Vec3 = Field(description="box centre, world frame")

    def to_robot(self) -> RobotLabel:
        """-> RobotLabel; raises ValueError for a matrix that is not a rigid transform or a
        size that is not positive."""
        if min(self.size) <= 0:
            raise ValueError(f"box sizes must be positive, got {self.size}")
        return RobotLabel(T_from_list(self.T_world_base), np.asarray(self.size, float),
                          np.asarray(self.center, float))


class RobotBoxOut(RobotBox):
    """A robot box plus what the page draws: its 8 corners and its front direction."""

    model_config = ConfigDict(extra="ignore")
    outline: list[Vec3] = Field(description="8 corners: bottom face, then top (box_corners)")
    front: Vec3 = Field(description="base x, the robot's front, unit, world frame")

    @classmethod
    def of(cls, r: RobotLabel) -> RobotBoxOut:
        return cls(T_world_base=T_to_list(r.T_world_base), size=[float(x) for x in r.size],
                   center=[float(x) for x in r.center],
                   outline=box_outline(r.T_world_base, r.size, r.center).tolist(),
                   front=[float(x) for x in r.T_world_base[:3, 0]])


class LabelIn(_Body):
    status: Literal["labelled", "no_robot", "skipped"]
    robots: list[RobotBox] = Field(default_factory=list)
    extra: dict[str, Any] = Field(default_factory=dict,
                                  description="kept in the label file (corners, ...)")


class LabelOut(BaseModel):
    status: str
    source: str
    robots: list[RobotBoxOut]
    extra: dict[str, Any]

    @classmethod
    def of(cls, label: Label) -> LabelOut:
        return cls(status=label.status, source=label.source,
                   robots=[RobotBoxOut.of(r) for r in label.robots], extra=label.extra)


class Counts(BaseModel):
    total: int
    done: int = Field(description="labelled + no_robot: what training uses")
    labelled: int
    no_robot: int
    skipped: int
    proposed: int
    unlabelled: int


class FrameSummary(BaseModel):
    id: str
    status: str = Field(description="labelled | no_robot | skipped | proposed | unlabelled")


class FrameList(BaseModel):
    frames: list[FrameSummary]
    counts: Counts


class FrameDetail(BaseModel):
    id: str
    index: int
    total: int
    sequence: str
    t: float
    T_world_camera: Transform
    camera_position: Vec3
    n_points: int = Field(description="points in the frame's cloud")
    n_display: int = Field(description="points /points sends: fewer when decimated")
    label: LabelOut | None


class CornersIn(_Body):
    frame_id: str
    corners: Annotated[list[Vec3], Field(min_length=3, max_length=3)]
    front: Vec3 | None = Field(None, description="where the front should roughly point "
                                                 "(world direction); default: the headset")


class BoxOut(BaseModel):
    robot: RobotBoxOut
    corners: list[Vec3] = Field(description="the base rectangle: front-left, back-left, "
                                            "back-right, front-right")
    corner_index: int = Field(description="which click was the right-angle corner")
    n_points: int = Field(description="robot points inside the box")
    tilt_deg: float
    snapped: bool


class TurnIn(_Body):
    robot: RobotBox
    quarter_turns: int = Field(2, description="2: flip the front; 1: a quarter turn CCW")


class PrelabelOut(BaseModel):
    state: Literal["ready", "loading", "failed", "unavailable"] = Field(
        description="the detector's: unavailable without --checkpoint")
    source: Literal["recorded", "detector", "none"]
    score: float | None = None
    confident: bool = Field(False, description="score at least min_score: Enter accepts it")
    robot: RobotBoxOut | None = None
    message: str = ""


class Written(BaseModel):
    label: LabelOut
    counts: Counts


class ProfileOut(BaseModel):
    name: str
    size: Vec3
    center_base: Vec3


class InfoOut(BaseModel):
    tool: str
    dataset: str
    frames: int
    world_up: Vec3
    robot: ProfileOut
    max_height_m: float
    max_display_points: int
    prelabel: str = Field(description="the detector's state")
    prelabel_error: str | None = None
    min_score: float
