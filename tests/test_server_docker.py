"""docker/: what can be checked without a Docker engine. The command the images run exists,
and their port, health check path, copied paths and settings match the server's."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest
import yaml
from robocal.server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
DOCKERFILES = ["Dockerfile.cpu", "Dockerfile.cuda"]


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, continuation lines joined, comments dropped."""
    out, buf = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        buf += line[:-1] + " " if line.endswith("\\") else line
        if not line.endswith("\\"):
            word, _, rest = buf.partition(" ")
            out.append((word.upper(), rest.strip()))
            buf = ""
    return out


def healthcheck_url(cmd: str) -> str:
    m = re.search(r"https?://[^'\"\s]+", cmd)
    assert m, cmd
    return m.group(0)


def check_command(argv: list[str]) -> None:
    """argv runs `robocal serve`: the console script exists and has that command."""
    from typer.testing import CliRunner

    from robocal.cli import app

    assert argv[:2] == ["robocal", "serve"], argv
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["robocal"] == "robocal.cli:main"
    result = CliRunner().invoke(app, [*argv[1:], "--help"])
    assert result.exit_code == 0, result.output


def app_routes() -> set[str]:
    from robocal.server.app import create_app

    # The HTTP paths the app documents (routers included with include_router are not
    # flattened into app.routes in every FastAPI version; the OpenAPI document lists them).
    return set(create_app(Settings()).openapi()["paths"])


@pytest.mark.parametrize("name", DOCKERFILES)
def test_dockerfile(name: str) -> None:
    ins = instructions(DOCKER / name)
    kinds = [k for k, _ in ins]
    assert kinds[0] == "FROM"
    check_command(json.loads(dict(ins)["CMD"]))
    port = Settings().port
    assert dict(ins)["EXPOSE"] == str(port) == "8000"
    env = " ".join(v for k, v in ins if k == "ENV")
    assert "ROBOCAL_HOST=0.0.0.0" in env  # reachable from outside the container
    assert f"ROBOCAL_PORT={port}" in env
    device = "cuda" if name.endswith("cuda") else "cpu"
    assert f"ROBOCAL_DEVICE={device}" in env
    assert dict(ins)["STOPSIGNAL"] == "SIGTERM"  # the drain is on SIGTERM
    url = healthcheck_url(dict(ins)["HEALTHCHECK"])
    assert url == f"http://127.0.0.1:{port}/readyz" and "/readyz" in app_routes()
    for k, v in ins:
        if k == "COPY":
            *sources, _ = v.split()
            for src in sources:
                assert (ROOT / src).exists(), f"{name} copies {src}, which is not in the repo"
    # every package the project installs is copied
    folders = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-dir"].values()
    copied = {v.split()[0] for k, v in ins if k == "COPY"}
    for folder in folders:
        assert folder in copied, folder
    ignore = (DOCKER / f"{name}.dockerignore").read_text()
    for src in copied:
        assert f"!{src}" in ignore, f"{src} is copied but its .dockerignore leaves it out"


def test_compose() -> None:
    spec = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    port = Settings().port
    routes = app_routes()
    for name, svc in spec["services"].items():
        assert (DOCKER / svc["build"]["context"] / svc["build"]["dockerfile"]).exists(), name
        check_command(svc["command"])
        assert svc["ports"] == [f"{port}:{port}"]
        env = svc["environment"]
        assert env["ROBOCAL_HOST"] == "0.0.0.0" and int(env["ROBOCAL_PORT"]) == port
        Settings(**{k.removeprefix("ROBOCAL_").lower(): v for k, v in env.items()
                    if not str(v).startswith("${")})  # every variable is a valid setting
        hc = svc["healthcheck"]
        url = healthcheck_url(" ".join(hc["test"]))
        assert url == f"http://127.0.0.1:{port}/readyz" and "/readyz" in routes
        assert svc["stop_signal"] == "SIGTERM"
        grace = int(svc["stop_grace_period"].rstrip("s"))
        assert grace > Settings().drain_timeout_s
