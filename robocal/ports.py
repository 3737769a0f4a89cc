"""Is a TCP port free to listen on? Asked before a server loads anything (``robocal serve``,
``robocal label``), so that a taken port is one line at once, not a failure after the model
has loaded."""

from __future__ import annotations

import errno
import socket

from robocal.errors import UsageError


def check_port_free(host: str, port: int) -> None:
    """UsageError if uvicorn could not bind ``host:port`` now (taken, not an address of this
    machine, a privileged port).

    The test binds the way uvicorn does (SO_REUSEADDR, IPv6 for an address with a colon), so
    that a port uvicorn can take passes (one in TIME_WAIT after a restart) and one it cannot
    (another process listening) fails. It is a check, not a reservation: a process may still
    take the port in the instant before the server binds it. Port 0 (any free port) is
    always free.
    """
    if port == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except socket.gaierror as e:
            raise UsageError(f"cannot listen on {host!r}: not a known host ({e.strerror})") from e
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise UsageError(f"port {port} on {host} is taken (another server running?): "
                                 "pick another with --port") from e
            if e.errno == errno.EADDRNOTAVAIL:
                raise UsageError(f"cannot listen on {host}: not an address of this "
                                 "machine") from e
            if e.errno == errno.EACCES:
                raise UsageError(f"no permission to listen on port {port} (ports under 1024 "
                                 "need privileges): pick another with --port") from e
            raise UsageError(f"cannot listen on {host}:{port}: {e.strerror}") from e
