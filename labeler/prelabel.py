"""Pre-labels: the detector's proposal for a frame, so that most frames take one key press.

A frame's proposal comes from, in order: its own label file when that is a ``proposed`` one
(``robocal serve --record`` stores the server's detection that way), else the detector of
``--checkpoint`` run on the frame's upright cloud. Proposals are in the world frame, like
labels. The detector loads in a background thread (torch's import alone takes seconds), so
the page is usable at once and proposals appear once it is ready.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robocal.geometry.transforms import inv_T, transform_points
from robocal.geometry.upright import T_world_upright
from robocal.labeler.store import LabelStore
from robocal.model.dataset import PROPOSED, RobotLabel

log = logging.getLogger("robocal.label")

# Below this score a proposal is shown as not confident: Enter does not accept it.
DEFAULT_MIN_SCORE = 0.3


@dataclass
class Proposal:
    source: str  # "recorded" (the label file's) or "detector"
    score: float | None
    robot: RobotLabel | None  # None: the detector found nothing


class Prelabeler:
    """The detector of a checkpoint, loaded in the background, one frame at a time."""

    def __init__(self, checkpoint: str | Path | None, device: str = "cpu",
                 cache_frames: int = 256) -> None:
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        self.device = device
        self.state = "unavailable" if checkpoint is None else "loading"
        self.error: str | None = None
        self._det: Any = None
        self._lock = threading.Lock()  # one detect at a time: the model is not re-entrant
        self._cache: OrderedDict[str, Proposal] = OrderedDict()
        self._cache_frames = cache_frames
        self._ready = threading.Event()
        if checkpoint is not None:
            threading.Thread(target=self._load, name="robocal-prelabel", daemon=True).start()
        else:
            self._ready.set()

    def _load(self) -> None:
        try:
            from robocal.model.detector import Detector

            self._det = Detector.load(self.checkpoint, device=self.device)
            self.state = "ready"
            log.info("pre-labels from %s", self.checkpoint)
        except Exception as e:  # noqa: BLE001 - shown on the page; the tool works without
            self.state, self.error = "failed", f"{type(e).__name__}: {e}"
            log.error("pre-labels unavailable: %s", self.error)
        finally:
            self._ready.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Until the detector loaded or failed; whether it is ready."""
        self._ready.wait(timeout)
        return self.state == "ready"

    def detect(self, store: LabelStore, fid: str) -> Proposal | None:
        """The detector's best box for the frame (cached); None while it is not ready."""
        if self.state != "ready":
            return None
        with self._lock:
            hit = self._cache.get(fid)
            if hit is not None:
                return hit
            cloud = store.cloud(fid)
            T_wu = T_world_upright(cloud.T_world_camera, store.ds.world_up)
            upright = transform_points(inv_T(T_wu).astype(np.float32), cloud.points)
            dets = self._det.detect(upright)
            if dets:
                d = dets[0]
                T_world_base = T_wu @ d.T_upright_base
                center = T_wu[:3, :3] @ d.box[:3] + T_wu[:3, 3]
                prop = Proposal("detector", float(d.score),
                                RobotLabel(T_world_base, np.asarray(d.box[3:6], float), center))
            else:
                prop = Proposal("detector", None, None)
            self._cache[fid] = prop
            while len(self._cache) > self._cache_frames:
                self._cache.popitem(last=False)
            return prop


def proposal_for(store: LabelStore, prelabeler: Prelabeler | None, fid: str
                 ) -> Proposal | None:
    """A recorded proposal (the label file's), else the detector's, else None."""
    label = store.label(fid)
    if label is not None and label.status == PROPOSED:
        score = label.extra.get("score")
        return Proposal("recorded", None if score is None else float(score),
                        label.robots[0] if label.robots else None)
    if prelabeler is None:
        return None
    return prelabeler.detect(store, fid)
