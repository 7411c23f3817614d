"""The standalone server binary in a subprocess, for tests, benchmarks and local use."""

from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import threading
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parents[3]


def find_binary() -> str:
    """The ``formation-server`` binary: ``$FORMATION_SERVER_BIN``, the one on ``PATH``, or the
    release build of a source checkout (``target/release/formation-server``).

    Raises:
        FileNotFoundError: none of these exists; the message says how to build it.
    """
    env = os.environ.get("FORMATION_SERVER_BIN")
    if env:
        return env
    on_path = shutil.which("formation-server")
    if on_path:
        return on_path
    built = _REPO / "target" / "release" / "formation-server"
    if built.is_file():
        return str(built)
    raise FileNotFoundError(
        "formation-server binary not found: build it with `cargo build -p formation-server --release` "
        "or set FORMATION_SERVER_BIN"
    )


class LocalServer:
    """``formation-server`` on 127.0.0.1 in a subprocess, on a free port.

    Args:
        *args: more command-line arguments (``--max-worlds 4``, ``--token-file F``, ...).
        binary: the binary (default: :func:`find_binary`).
        timeout: seconds to wait for the port.
        env: environment of the process (default: this one's).
        stderr: where its stderr goes (``subprocess.Popen``'s argument; default: this one's).

    Use as a context manager, or call :meth:`stop`. ``address`` is ``"127.0.0.1:PORT"``.
    """

    def __init__(
        self,
        *args: str,
        binary: str | None = None,
        timeout: float = 30.0,
        env: dict | None = None,
        stderr: Any = None,
    ):
        self.binary = binary or find_binary()
        self.proc = subprocess.Popen(
            [self.binary, "--port", "0", *args],
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            env=env,
        )
        lines: queue.Queue[str] = queue.Queue()
        stdout = self.proc.stdout
        assert stdout is not None  # stdout=PIPE

        def read() -> None:
            for line in stdout:
                lines.put(line)
            lines.put("")

        threading.Thread(target=read, daemon=True).start()
        try:
            first = lines.get(timeout=timeout)
        except queue.Empty:
            self.proc.kill()
            raise TimeoutError(f"formation-server did not report its port within {timeout} s") from None
        prefix = "formation-server listening on "
        if not first.startswith(prefix):
            code = self.proc.wait(timeout=5)
            raise RuntimeError(f"formation-server exited with code {code} before listening (see its stderr)")
        self.address = first[len(prefix) :].strip()
        self.port = int(self.address.rsplit(":", 1)[1])

    def alive(self) -> bool:
        """Whether the process still runs."""
        return self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> int:
        """SIGTERM (graceful: in-flight replies are sent), then SIGKILL after ``timeout``; the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return self.proc.returncode

    def __enter__(self) -> LocalServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
