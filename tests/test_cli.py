"""The `robocal` command as a user meets it: a mistake is one line and exit 2, never a
traceback; --help lists every command, the choices, the environment variables and defaults.

The bad invocations run the real command in a child process (``python -m robocal``), as a
user's shell would, so that what is checked is what a user sees.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def robocal(*args: str, cwd: Path | None = None, timeout: float = 120
            ) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200"}
    env = {k: v for k, v in env.items() if not k.startswith("ROBOCAL_")}
    return subprocess.run([sys.executable, "-m", "robocal", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, env=env)


def assert_usage_error(res: subprocess.CompletedProcess[str], *words: str) -> None:
    shown = (res.stdout + res.stderr).strip()
    assert res.returncode == 2, shown
    assert "Traceback" not in shown, shown
    assert len(shown.splitlines()) == 1 and res.stderr.startswith("robocal: error: "), shown
    for w in words:
        assert w in shown, (w, shown)


@pytest.fixture(scope="module")
def fake_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Enough of a dataset for the CLI's own checks (a meta.json), which run before any
    library reads it."""
    root = tmp_path_factory.mktemp("cli") / "ds"
    root.mkdir()
    (root / "meta.json").write_text("{}")
    return root


@pytest.fixture(scope="module")
def corrupt_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "corrupt.pt"
    path.write_bytes(b"this is not a checkpoint\n" * 100)
    return path


@pytest.fixture()
def taken_port() -> Iterator[int]:
    """A port something listens on."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


@pytest.mark.parametrize("args, words", [
    (["eval", "--data", "missing"], ["--data missing", "no such directory"]),
    (["train", "--data", "missing", "--out", "OUT"], ["--data missing"]),
    (["train", "--device", "tpu", "--data", "x", "--out", "y"], ["--device", "tpu", "cuda"]),
    (["export", "missing.pt", "OUT"], ["missing.pt", "not found"]),
    (["train", "--data", "missing", "--out", "OUT", "--init", "missing.pt"], ["--data"]),
    (["sim", "--url", "http://127.0.0.1:8000/v1/stream"], ["ws://", "http://"]),
    (["load", "--url", "http://127.0.0.1:8000/v1/stream"], ["ws://"]),
    (["sim", "--url", "ws://127.0.0.1:1/v1/stream", "--codec", "jpeg"], ["--codec", "rvl"]),
    (["sim", "--url", "ws://127.0.0.1:1/v1/stream", "--dataset", "missing"], ["--dataset"]),
    (["mine", "missing", "--json", "m.json"], ["missing", "no such directory"]),
    (["mix", "missing", "--out", "mixed"], ["missing"]),
    (["label", "missing"], ["missing"]),
    (["serve", "--checkpoint", "missing.pt", "--port", "0"], ["missing.pt", "not found"]),
    (["synth", "--out", "x", "--distractors", "3", "1"], ["min <= max"]),
    (["synth", "--out", "x", "--look-down-pitch", "30", "90"], ["--look-down-pitch", "85"]),
    (["train", "--bogus"], ["--bogus"]),
    (["demo", "--checkpoint", "missing.pt"], ["missing.pt"]),
    (["crops", "missing", "--out", "OUT"], ["missing", "no such directory"]),
    (["train-roi", "missing", "--out", "OUT"], ["crops missing"]),
    (["crops", "missing", "--out", "OUT", "--any-yaw", "1.5"], ["--any-yaw", "less than"]),
    (["train-roi", "missing", "--out", "OUT", "--groups", "-1"], ["--groups", "greater"]),
    (["export", "missing.pt", "OUT", "--roi-turns", "0"], ["--roi-turns", "greater"]),
])
def test_a_mistake_is_one_line_and_exit_2(args: list[str], words: list[str],
                                           tmp_path: Path) -> None:
    assert_usage_error(robocal(*args, cwd=tmp_path), *words)
    assert not (tmp_path / "OUT").exists()  # train checks its data before creating OUT


def test_bad_checkpoints_are_one_line(fake_dataset: Path, corrupt_checkpoint: Path,
                                      tmp_path: Path) -> None:
    assert_usage_error(robocal("eval", "--data", str(fake_dataset), "--checkpoint",
                               str(tmp_path / "missing.pt")), "missing.pt", "not found")
    assert_usage_error(robocal("eval", "--data", str(fake_dataset), "--checkpoint",
                               str(corrupt_checkpoint)), "corrupt.pt", "not a robocal")
    assert_usage_error(robocal("export", str(corrupt_checkpoint), str(tmp_path / "w.pt")),
                       "corrupt.pt")
    assert not (tmp_path / "w.pt").exists()


def test_crops_and_train_roi_refuse_before_working(fake_dataset: Path, tmp_path: Path) -> None:
    d = str(fake_dataset)
    assert_usage_error(robocal("crops", d, d, "--passes", "1", "--passes", "2", "--passes",
                               "3", "--out", str(tmp_path / "c")), "--passes")
    assert not (tmp_path / "c").exists()
    (tmp_path / "empty").mkdir()  # a crops folder with no crops in it
    assert_usage_error(robocal("train-roi", str(tmp_path / "empty"), "--out",
                               str(tmp_path / "run")), "no crops")


def test_a_taken_port_is_one_line_before_anything_loads(taken_port: int,
                                                        fake_dataset: Path) -> None:
    for args in (["serve", "--port", str(taken_port)],
                 ["label", str(fake_dataset), "--port", str(taken_port)]):
        t0 = time.monotonic()
        res = robocal(*args)
        assert_usage_error(res, str(taken_port), "taken")
        assert time.monotonic() - t0 < 30, args  # no model, no dataset loaded first


def test_environment_mistakes_are_one_line_too(tmp_path: Path) -> None:
    env = {**os.environ, "ROBOCAL_DEVICE": "tpu"}
    res = subprocess.run([sys.executable, "-m", "robocal", "serve"], capture_output=True,
                         text=True, timeout=60, env=env)
    assert_usage_error(res, "ROBOCAL_DEVICE", "tpu")


def test_help_lists_every_command_and_the_exit_codes() -> None:
    from robocal.cli import app

    res = robocal("--help")
    assert res.returncode == 0, res.stderr
    commands = [c.name or c.callback.__name__ for c in app.registered_commands]
    assert len(commands) == 15  # ... relay, composite, crops, train-roi
    for name in commands:
        assert f"  {name} " in res.stdout, name
    assert "Exit codes" in res.stdout and "130" in res.stdout


def test_serve_help_shows_environment_variables_and_defaults() -> None:
    from robocal.server.settings import Settings

    out = " ".join(robocal("serve", "--help").stdout.split())  # as read, not as wrapped
    for var in ("ROBOCAL_HOST", "ROBOCAL_PORT", "ROBOCAL_CHECKPOINT", "ROBOCAL_DEVICE",
                "ROBOCAL_TOKEN", "ROBOCAL_RECORD_DIR", "ROBOCAL_LOG_LEVEL"):
        assert f"env var: {var}" in out, var
    # The defaults shown are the settings' own (the CLI passes None for an option not given).
    s = Settings()
    for shown in (s.host, str(s.port), s.device, s.log_level):
        assert f"default: ({shown})" in out, shown
    assert "<auto|cpu|cuda>" in out and "<debug|info|warning|error>" in out


def test_choices_are_the_libraries_own() -> None:
    from robocal.cli import Codec, Heading, LogLevel, SensorPreset, TrainConfigName
    from robocal.client_sim.wire import POINTS
    from robocal.geometry.sensors import PRESETS
    from robocal.model.train import TRAIN_CONFIGS
    from robocal.server.settings import Settings
    from robocal.wire.codecs import CODECS

    assert {c.value for c in Codec} == {*CODECS, POINTS}
    assert {s.value for s in SensorPreset} == set(PRESETS)
    assert {c.value for c in TrainConfigName} == set(TRAIN_CONFIGS)
    assert {h.value for h in Heading} == {"bins", "direct"}
    assert {v.value for v in LogLevel} == set(Settings.model_fields["log_level"].annotation
                                              .__args__)


def test_check_port_free(taken_port: int) -> None:
    from robocal.errors import UsageError
    from robocal.ports import check_port_free

    check_port_free("127.0.0.1", 0)
    with pytest.raises(UsageError, match="taken"):
        check_port_free("127.0.0.1", taken_port)
    with pytest.raises(UsageError, match="not an address|not a known host"):
        check_port_free("192.0.2.1", 8000)  # TEST-NET-1: no machine's own address


def test_sim_exits_1_when_it_reports_fail() -> None:
    from robocal.client_sim.sim import exit_code
    from robocal.client_sim.summary import ErrorStats, FusedVerdict, Percentiles, SessionSummary

    def summary(passed: bool | None, errors: int = 0) -> SessionSummary:
        fused = None if passed is None else FusedVerdict(
            at_robot_cm=1.0, worst_at_robot_cm=9.0 if not passed else 1.0, at_origin_cm=1.0,
            angle_deg=0.1, frames=5, inliers=5, passed=passed)
        return SessionSummary(source="t", codec="rvl", target_rate_hz=5.0, send_rate_hz=5.0,
                              duration_s=1.0, frames_sent=5, answered=5, dropped=0,
                              unanswered=0, errors=errors, late_frames=0,
                              frames_with_detection=5, bytes_per_frame=1.0,
                              latency_ms=Percentiles(n=0), server_ms=Percentiles(n=0),
                              frame_error=ErrorStats(n=0), fused=fused)

    assert exit_code(summary(True)) == 0
    assert exit_code(summary(False)) == 1  # FAIL
    assert exit_code(summary(True, errors=1)) == 1
    assert exit_code(summary(None)) == 0  # nothing to judge: sim is fine ...
    assert exit_code(summary(None), require_verdict=True) == 1  # ... the demo is not


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("ROBOCAL_SLOW_INSTALL") != "1",
                    reason="builds a venv (55 to 100 s here): set ROBOCAL_SLOW_INSTALL=1")
def test_client_extra_installs_no_torch_and_runs_sim_and_load(tmp_path: Path) -> None:
    """A fresh venv with only `pip install -e '.[client]'` (pip takes the packages from the
    local mirror): no torch, no FastAPI, and the client commands work."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", "-e", f"{ROOT}[client]"],
                   check=True, timeout=600, capture_output=True)
    missing = subprocess.run([str(py), "-c", "import importlib.util as u; "
                              "print([m for m in ('torch', 'fastapi') if u.find_spec(m)])"],
                             capture_output=True, text=True, check=True, cwd=tmp_path)
    assert missing.stdout.strip() == "[]"
    for args in (["--help"], ["sim", "--help"], ["load", "--help"]):
        res = subprocess.run([str(venv / "bin" / "robocal"), *args], capture_output=True,
                             text=True, timeout=60, cwd=tmp_path)
        assert res.returncode == 0 and "Usage: robocal" in res.stdout, (args, res.stderr)
    # A command of another extra says what is missing, in one line.
    res = subprocess.run([str(venv / "bin" / "robocal"), "export", "a.pt", "b.pt"],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert_usage_error(res, "torch", "robocal[")
