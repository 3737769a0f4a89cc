"""Serving the labeling tool (``robocal label DIR``): uvicorn on loopback by default.

The tool has no authentication: whoever reaches its port can rewrite the dataset's labels.
It binds 127.0.0.1 unless told otherwise.
"""

from __future__ import annotations

import logging
from pathlib import Path

import uvicorn
from fastapi import FastAPI

from robocal.labeler.app import create_label_app
from robocal.labeler.geometry import DEFAULT_CONFIG, GeometryConfig
from robocal.labeler.prelabel import DEFAULT_MIN_SCORE, Prelabeler
from robocal.labeler.store import DEFAULT_MAX_DISPLAY_POINTS, LabelStore

log = logging.getLogger("robocal.label")


def make_app(data: str | Path, checkpoint: str | Path | None = None, device: str = "cpu",
             max_height_m: float | None = None, min_score: float = DEFAULT_MIN_SCORE,
             max_display_points: int = DEFAULT_MAX_DISPLAY_POINTS) -> FastAPI:
    cfg = DEFAULT_CONFIG if max_height_m is None else GeometryConfig(max_height_m=max_height_m)
    store = LabelStore(data, cfg=cfg, max_display_points=max_display_points)
    pre = Prelabeler(checkpoint, device=device) if checkpoint is not None else None
    return create_label_app(store, pre, min_score=min_score)


def make_server(app: FastAPI, host: str = "127.0.0.1", port: int = 8001,
                **overrides: object) -> uvicorn.Server:
    kw: dict = dict(host=host, port=port, log_level="info", access_log=False, log_config=None,
                    lifespan="off")
    kw.update(overrides)
    return uvicorn.Server(uvicorn.Config(app, **kw))


def run(app: FastAPI, host: str = "127.0.0.1", port: int = 8001) -> None:
    logging.basicConfig(level="INFO", format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    store: LabelStore = app.state.store
    log.info("labeling %s (%d frames) on http://%s:%d/", store.root, len(store.ids), host, port)
    make_server(app, host, port).run()
