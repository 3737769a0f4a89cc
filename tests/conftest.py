"""Shared fixtures: small synthetic datasets rendered once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from robocal.model.synth import SynthConfig, generate

# A seed whose 40 frames include a sequence without the robot, look-away frames and
# distractor robots (asserted in test_synth.py, so a generator change that loses them shows).
SMALL_SEED = 8
SMALL_FRAMES = 40


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "small"
    generate(out, SMALL_FRAMES, seed=SMALL_SEED, workers=1)
    return out


@pytest.fixture(scope="session")
def clean_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same scenes without time-of-flight artefacts: the geometry alone."""
    out = tmp_path_factory.mktemp("synth") / "clean"
    generate(out, 20, seed=SMALL_SEED, workers=1, cfg=SynthConfig(artefacts=False))
    return out
