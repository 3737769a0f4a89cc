"""A ``robocal serve`` child process on a free loopback port (what ``robocal demo`` runs).

A separate process, not a thread of the client's: the server's Python work (decoding,
the protocol, the fusion) then does not share a GIL with the client, whose latency figures
would otherwise include it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx


def free_port() -> int:
    """A port nothing listens on now (the server binds it a moment later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Loopback:
    """The URLs of a robocal server listening on ``self.port`` of 127.0.0.1."""

    port: int

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/stream"


class ServerProcess(Loopback):
    def __init__(self, checkpoint: Path | None = None, port: int | None = None,
                 token: str | None = None, log_level: str = "warning",
                 env: dict[str, str] | None = None) -> None:
        self.port = port or free_port()
        self.checkpoint, self.token, self.log_level = checkpoint, token, log_level
        self.env = env or {}
        self.proc: subprocess.Popen | None = None
        # The child writes its log here for as long as it runs: no context manager fits.
        self.log = tempfile.NamedTemporaryFile(  # noqa: SIM115
            prefix="robocal-serve-", suffix=".log", delete=False)

    def start(self) -> ServerProcess:
        cmd = [sys.executable, "-m", "robocal", "serve", "--host", "127.0.0.1",
               "--port", str(self.port)]
        if self.checkpoint is not None:
            cmd += ["--checkpoint", str(self.checkpoint)]
        if self.token:
            cmd += ["--token", self.token]
        env = {**os.environ, "ROBOCAL_LOG_LEVEL": self.log_level, **self.env}
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT, env=env)
        return self

    def wait_ready(self, timeout_s: float = 90.0) -> float:
        """Seconds until /readyz said ready; RuntimeError if the process died or timed out."""
        assert self.proc is not None
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the server exited ({self.proc.returncode}):\n"
                                   f"{self.log_tail()}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.http}/readyz", timeout=2).status_code == 200:
                    return time.monotonic() - t0
            time.sleep(0.2)
        raise RuntimeError(f"the server was not ready within {timeout_s:.0f} s:\n"
                           f"{self.log_tail()}")

    def log_tail(self, n: int = 20) -> str:
        self.log.flush()
        lines = Path(self.log.name).read_text(errors="replace").splitlines()
        return "\n".join(lines[-n:])

    def stop(self, timeout_s: float = 20.0) -> int | None:
        """SIGTERM (the server drains and exits 0), then SIGKILL if it hangs."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.log.close()
        with contextlib.suppress(OSError):
            os.unlink(self.log.name)
        return self.proc.returncode

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
