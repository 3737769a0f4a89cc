"""server/serve.py's preflight: a taken port or a bad checkpoint is a one-line UsageError,
found before anything is loaded (or, for a checkpoint only loading can judge, once the server
has stopped)."""

from __future__ import annotations

import socket
import zipfile
from pathlib import Path

import pytest

from robocal.errors import UsageError
from robocal.ports import check_port_free
from robocal.server import serve
from robocal.server.serve import check_checkpoint, preflight
from robocal.server.settings import Settings
from tests.test_server_helpers import write_random_checkpoint


@pytest.fixture()
def listening() -> socket.socket:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    yield sock
    sock.close()


def test_taken_port_is_a_usage_error(listening: socket.socket) -> None:
    port = listening.getsockname()[1]
    with pytest.raises(UsageError, match=f"^port {port} on 127.0.0.1 is taken"):
        check_port_free("127.0.0.1", port)
    listening.close()
    check_port_free("127.0.0.1", port)  # free again (SO_REUSEADDR, as uvicorn binds)
    check_port_free("127.0.0.1", 0)
    with pytest.raises(UsageError, match="not an address of this machine"):
        check_port_free("192.0.2.1", 8000)  # TEST-NET-1: never local


def test_run_checks_the_port_before_loading_anything(listening: socket.socket,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    def no_server(*args: object, **kw: object) -> None:
        raise AssertionError("the server (and its model) was made before the port check")

    monkeypatch.setattr(serve, "make_server", no_server)
    settings = Settings(port=listening.getsockname()[1], checkpoint=Path("missing.pt"))
    with pytest.raises(UsageError, match="is taken"):
        serve.run(settings)


def test_missing_or_corrupt_checkpoints(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="checkpoint not found: .*missing.pt"):
        check_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(UsageError, match="checkpoint not found"):
        check_checkpoint(tmp_path)  # a directory
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(UsageError, match="not a checkpoint"):
        check_checkpoint(text)
    good = write_random_checkpoint(tmp_path / "tiny.pt")
    check_checkpoint(good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(UsageError, match="not a checkpoint"):
        check_checkpoint(truncated)
    other_zip = tmp_path / "other.pt"
    with zipfile.ZipFile(other_zip, "w") as z:
        z.writestr("readme.txt", "hello")
    with pytest.raises(UsageError, match="no torch data"):
        check_checkpoint(other_zip)
    for bad in (text, truncated, other_zip):  # one line each, no traceback to read
        with pytest.raises(UsageError) as e:
            check_checkpoint(bad)
        assert "\n" not in str(e.value)


def test_preflight_checks_the_record_dir(tmp_path: Path) -> None:
    ckpt = write_random_checkpoint(tmp_path / "tiny.pt")
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "stray.txt").write_text("x")
    with pytest.raises(UsageError, match="neither a dataset nor empty"):
        preflight(Settings(port=0, checkpoint=ckpt, record_dir=tmp_path / "rec"))
    preflight(Settings(port=0, checkpoint=ckpt))


def test_a_checkpoint_only_loading_rejects_ends_the_server_with_a_usage_error(
        tmp_path: Path) -> None:
    import torch

    ckpt = tmp_path / "not-ours.pt"
    torch.save({"weights": torch.zeros(3)}, ckpt)  # a torch archive, not a detector's
    check_checkpoint(ckpt)  # passes the cheap check
    with pytest.raises(UsageError, match="not a robocal-votenet checkpoint") as e:
        serve.run(Settings(host="127.0.0.1", port=0, checkpoint=ckpt, device="cpu"))
    assert "\n" not in str(e.value)
