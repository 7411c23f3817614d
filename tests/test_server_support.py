"""Shared by the tests/test_server_*.py files (no tests here): the formation-server binary,
built once per session from this checkout, and one server process for the whole session.

`FORMATION_SERVER_BIN` names a prebuilt binary instead.
"""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
_BINARY: list[str] = []


def server_binary() -> str:
    """The release binary of this checkout (`cargo build -p formation-server --release`, once)."""
    if _BINARY:
        return _BINARY[0]
    env = os.environ.get("FORMATION_SERVER_BIN")
    if env:
        _BINARY.append(env)
        return env
    if shutil.which("cargo") is None:
        pytest.skip("cargo not found: cannot build formation-server (set FORMATION_SERVER_BIN)")
    subprocess.run(
        ["cargo", "build", "--quiet", "-p", "formation-server", "--release"], cwd=REPO, check=True, timeout=1200
    )
    _BINARY.append(str(REPO / "target" / "release" / "formation-server"))
    return _BINARY[0]


def start(*args: str, **kwargs):
    """A new server process (stop it yourself)."""
    from formation_gym.remote import LocalServer

    return LocalServer(*args, binary=server_binary(), **kwargs)


class _Shared:
    """One server for the session, started on first use (8 MiB messages, to test the limit)."""

    def __init__(self) -> None:
        self._server: Any = None

    @property
    def server(self):
        if self._server is None:
            self._server = start("--max-message-mb", "8")
            atexit.register(self._server.stop)
        return self._server

    @property
    def address(self) -> str:
        return self.server.address

    def connect(self, **kwargs):
        from formation_gym.remote import connect

        return connect(self.address, **kwargs)


SERVER = _Shared()
