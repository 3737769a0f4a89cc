"""``robocal label``: the web tool, or (with --frame and --corners) one label, headless."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from robocal.geometry.transforms import T_to_list


def parse_numbers(text: str, n: int, what: str) -> list[float]:
    """'x,y,z; x,y,z' or 'x y z x y z' -> n floats; ValueError with the expected form."""
    parts = [p for p in re.split(r"[\s,;]+", text.strip()) if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != n or not np.all(np.isfinite(values)):
        raise ValueError(f"{what}: expected {n} numbers (e.g. 'x,y,z;x,y,z;x,y,z' in the "
                         f"world frame), got {text!r}")
    return values


def headless(data: Path, frame: str, corners: str, front: str | None = None,
             flip: bool = False, dry_run: bool = False, max_height_m: float | None = None
             ) -> dict[str, Any]:
    """Label one frame from 3 corners (world frame); the label is written unless dry_run.
    -> what was computed, JSON-able. Raises ValueError / KeyError (unknown frame)."""
    from robocal.labeler.geometry import DEFAULT_CONFIG, GeometryConfig
    from robocal.labeler.store import LabelStore, UnknownFrame

    cfg = DEFAULT_CONFIG if max_height_m is None else GeometryConfig(max_height_m=max_height_m)
    store = LabelStore(data, cfg=cfg)
    c = np.array(parse_numbers(corners, 9, "--corners")).reshape(3, 3)
    f = parse_numbers(front, 3, "--front") if front else None
    try:
        box, robot, label = store.label_from_corners(frame, c, front=f, flip=flip,
                                                     dry_run=dry_run)
    except UnknownFrame:
        raise KeyError(f"no frame {frame!r} in {data}") from None
    return {"frame": frame, "written": label is not None,
            "status": label.status if label else None,
            "robot": {"T_world_base": T_to_list(robot.T_world_base),
                      "size": robot.size.tolist(), "center": robot.center.tolist()},
            "corners": box.corners.tolist(), "corner_index": box.corner_index,
            "box_points": box.n_points, "tilt_deg": box.tilt_deg}


def dumps(obj: dict[str, Any]) -> str:
    return json.dumps(obj, indent=1)
