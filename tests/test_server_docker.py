"""docker/: what can be checked without a Docker engine. The command the images run exists,
and their port, health check path, copied paths and settings match the server's; they install
the server extra only (no pybullet, no matplotlib), and keep numba's cache, filled at build
time by docker/warm_numba.py, inside the image where the service user can write."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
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


# -- the server extra only, and numba's cache in the image ------------------------------------

SERVICE_USER = "robocal"
# Packages the server must not need: the simulated headset's and training's.
NOT_SERVER = ("pybullet", "matplotlib")


def _requirement_names(reqs: list[str]) -> set[str]:
    return {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower() for r in reqs}


def test_server_extra() -> None:
    """The server extra holds what `robocal serve` imports, and neither pybullet nor
    matplotlib (they come with the client and train extras)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    server = _requirement_names(project["optional-dependencies"]["server"])
    assert {"torch", "fastapi", "uvicorn", "websockets"} <= server
    assert not server & set(NOT_SERVER)
    assert not _requirement_names(project["dependencies"]) & set(NOT_SERVER)


def _env(ins: list[tuple[str, str]]) -> dict[str, str]:
    out = {}
    for k, v in ins:
        if k == "ENV":
            out.update(dict(pair.split("=", 1) for pair in shlex.split(v)))
    return out


@pytest.mark.parametrize("name", DOCKERFILES)
def test_dockerfile_installs_server_extra_and_warms_numba(name: str) -> None:
    ins = instructions(DOCKER / name)
    runs = [v for k, v in ins if k == "RUN"]
    installs = [r for r in runs if "pip install" in r and "torch==" not in r]
    assert len(installs) == 1, installs
    assert "pip install '.[server]'" in installs[0], installs[0]  # the server extra only
    assert not re.search(r"pip install \.(\s|$)|\[(all|client|train|test)", installs[0])

    # numba's cache: a folder inside the image (not /tmp, which a runtime may mount empty),
    # owned by the service user (numba only uses a cache folder it can write to).
    cache = _env(ins).get("NUMBA_CACHE_DIR")
    assert cache and cache.startswith("/") and not cache.startswith("/tmp"), cache
    assert re.search(rf'chown {SERVICE_USER} "?(\$NUMBA_CACHE_DIR|{re.escape(cache)})"?',
                     installs[0]), installs[0]

    # The warm-up runs after the install, as the service user, before the command.
    order = [(k, v) for k, v in ins if k in ("RUN", "USER", "CMD")]
    i_install = order.index(("RUN", installs[0]))
    i_user = order.index(("USER", SERVICE_USER))
    warm = [i for i, (k, v) in enumerate(order) if k == "RUN" and "docker/warm_numba.py" in v]
    assert len(warm) == 1 and i_install < i_user < warm[0] < len(order) - 1, order
    copied = {v.split()[0] for k, v in ins if k == "COPY"}
    assert "docker/warm_numba.py" in copied


def test_server_imports_without_client_and_training_packages() -> None:
    """What the image runs imports with pybullet and matplotlib missing (the server extra)."""
    blocked = "; ".join(f"sys.modules[{m!r}] = None" for m in (*NOT_SERVER, "pybullet_data"))
    code = (f"import sys; {blocked}; import robocal.server.serve, robocal.server.warmup, "
            "robocal.model.detector; from robocal.server.app import create_app; "
            "from robocal.server.settings import Settings; create_app(Settings())")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.mark.slow
def test_warm_numba_fills_the_cache_once(tmp_path: Path) -> None:
    """docker/warm_numba.py compiles the point ops and the rvl codec into NUMBA_CACHE_DIR;
    a second process (a container starting) loads them and compiles nothing."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    script = str(DOCKER / "warm_numba.py")
    first = subprocess.run([sys.executable, script], env=env, capture_output=True, text=True,
                           timeout=600)
    assert first.returncode == 0, first.stderr[-2000:]
    for module in ("pointops", "codecs"):
        assert list(tmp_path.rglob(f"{module}.*.nbc")), module
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    second = subprocess.run([sys.executable, script], env=env, capture_output=True, text=True,
                            timeout=600)
    assert second.returncode == 0, second.stderr[-2000:]
    after = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before  # nothing recompiled, nothing rewritten


def test_warm_numba_checks_every_kernel_module() -> None:
    """Every module of the server's packages with numba kernels is one warm_numba.py checks
    (a new one would otherwise compile in every container, unnoticed)."""
    sys.path.insert(0, str(DOCKER))
    try:
        import warm_numba
    finally:
        sys.path.remove(str(DOCKER))
    with_kernels = {p.stem for folder in ("robocal", "model", "server")
                    for p in (ROOT / folder).rglob("*.py") if "@njit" in p.read_text()}
    assert with_kernels == set(warm_numba.KERNEL_MODULES)


def test_warm_numba_needs_a_cache_dir() -> None:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    r = subprocess.run([sys.executable, str(DOCKER / "warm_numba.py")], env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "NUMBA_CACHE_DIR" in r.stderr
