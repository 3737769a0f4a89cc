"""Hard negatives: where a detector fires on frames without the robot, and mixes that repeat them.

A detector that has met a robot-sized cabinet a few times in thousands of frames goes on to
call the next one a robot. The objectness loss (VoxelNet's, as the paper) averages over all
of a batch's negative proposals, so the few that sit on such a cabinet barely move it. Mining
scores every robot-free frame with a checkpoint; a mix is a dataset of links to other
datasets' frames and labels in which the frames it fired on come back several times an
epoch: hard-negative mining at the level of frames, with the loss left as the paper's.

    scores = mine("runs/a/last.pt", ["data/train", "data/neg"])   # {root: {id: score}}
    build_mix("data/mix", ["data/train", "data/neg"], robot_repeats=2,
              hard=scores, hard_threshold=0.3, hard_repeats=3)
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from robocal.model.dataset import _UMASK, Dataset, write_atomic


def mine(checkpoint: str | Path | None, roots: Sequence[str | Path], device: str = "auto",
         progress: Callable[[int], None] | None = None) -> dict[str, dict[str, float]]:
    """The top detection score on every usable robot-free frame of each dataset.

    Returns {resolved root: {frame id: score}}; a frame with no detection scores 0.
    checkpoint None: the shipped weights. progress(1) after every frame looked at.
    """
    from robocal.model.detector import Detector

    det = Detector.load(checkpoint, device=device)
    out: dict[str, dict[str, float]] = {}
    for root in roots:
        ds = Dataset(root)
        scores: dict[str, float] = {}
        for fid in ds.ids:
            label = ds.label(fid)
            if label is not None and label.usable and not label.robots:
                dets = det.detect(ds.sample(fid, label=label).points)
                scores[fid] = dets[0].score if dets else 0.0
            if progress:
                progress(1)
        out[str(Path(root).resolve())] = scores
    return out


def write_scores(scores: Mapping[str, Mapping[str, float]], path: str | Path,
                 checkpoint: str | Path | None) -> None:
    doc = {"checkpoint": str(checkpoint) if checkpoint else "default", "scores": scores}
    write_atomic(Path(path), json.dumps(doc, indent=1).encode())


def read_scores(path: str | Path) -> dict[str, dict[str, float]]:
    doc = json.loads(Path(path).read_text())
    if not isinstance(doc, dict) or not isinstance(doc.get("scores"), dict):
        raise ValueError(f"{path}: not a file written by `robocal mine` (no 'scores')")
    return {str(Path(k).resolve()): v for k, v in doc["scores"].items()}


def _same_sensor(a: Dataset, b: Dataset) -> str | None:
    """Why b's frames cannot go with a's meta.json and LUT (None: they can)."""
    if a.sensor.to_meta() != b.sensor.to_meta():
        return "sensor"
    if not np.array_equal(a.sensor.lut, b.sensor.lut):
        return "lut"
    if a.profile.to_dict() != b.profile.to_dict():
        return "robot profile"
    if tuple(a.world_up) != tuple(b.world_up):
        return "world_up"
    return None


def build_mix(out: str | Path, sources: Sequence[str | Path], robot_repeats: int = 1,
              hard: Mapping[str, Mapping[str, float]] | None = None,
              hard_threshold: float = 0.3, hard_repeats: int = 0) -> dict[str, int]:
    """A new dataset at ``out`` of symlinks to the sources' usable frames and labels.

    Every usable frame appears once; frames with a robot ``robot_repeats`` times; robot-free
    frames whose mined score (``hard``, from mine()) reaches ``hard_threshold`` another
    ``hard_repeats`` times. Link names are ``s<source>_<id>`` (``_r<k>`` for repeats), so ids
    from different sources never collide. All sources must share sensor, LUT, robot profile
    and world_up: the mix has one meta.json. The directory appears whole or not at all.
    Returns counts: robot, robot_free, hard (extra copies), frames.
    """
    if robot_repeats < 1 or hard_repeats < 0:
        raise ValueError("robot_repeats must be >= 1 and hard_repeats >= 0")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not an empty directory")
    if not sources:
        raise ValueError("a mix needs at least one source dataset")
    datasets = [Dataset(s) for s in sources]
    first = datasets[0]
    for src, ds in zip(sources[1:], datasets[1:], strict=True):
        why = _same_sensor(first, ds)
        if why:
            raise ValueError(f"{src}: its {why} differs from {sources[0]}'s; a mix has one")
    hard = hard or {}
    known = {str(Path(s).resolve()) for s in sources}
    unknown = set(hard) - known
    if unknown:
        raise ValueError(f"mined scores name datasets that are not sources: {sorted(unknown)}")

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        os.chmod(tmp, 0o777 & ~_UMASK)  # mkdtemp's 0700 would outlive the rename
        generator = {"name": "robocal mix", "sources": sorted(known),
                     "robot_repeats": robot_repeats, "hard_threshold": hard_threshold,
                     "hard_repeats": hard_repeats if hard else 0}
        Dataset.create(tmp, first.sensor, first.profile, first.world_up, generator=generator)
        counts = {"robot": 0, "robot_free": 0, "hard": 0, "frames": 0}
        for s, (src, ds) in enumerate(zip(sources, datasets, strict=True)):
            root = Path(src).resolve()
            mined = hard.get(str(root), {})
            for fid in ds.ids:
                label = ds.label(fid)
                if label is None or not label.usable:
                    continue
                if label.robots:
                    copies = robot_repeats
                    counts["robot"] += 1
                else:
                    # only a scored frame can be hard (a threshold <= 0 must not make all)
                    extra = hard_repeats if fid in mined and mined[fid] >= hard_threshold else 0
                    copies = 1 + extra
                    counts["robot_free"] += 1
                    counts["hard"] += extra
                for k in range(copies):
                    name = f"s{s}_{fid}" + (f"_r{k}" if k else "")
                    os.symlink(root / "frames" / f"{fid}.npz", tmp / "frames" / f"{name}.npz")
                    os.symlink(root / "labels" / f"{fid}.json", tmp / "labels" / f"{name}.json")
                    counts["frames"] += 1
        if out.exists():
            out.rmdir()  # empty, checked above
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return counts
