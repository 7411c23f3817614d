"""dm_env_rpc's client ``Connection``, without its thread leak, with a connect timeout and a
timeout on every reply.

dm_env_rpc's ``Connection.close()`` drops the request queue without ending it, so the gRPC
thread that consumes it blocks forever (one leaked thread per connection). Here ``close()``
first ends the queue, which half-closes the stream (the server sees it at once and frees the
connection's worlds), then closes the channel (in the background: grpcio's connectivity
poller would hold ``close()`` for up to 0.2 s).

A reply that does not come within ``timeout`` (a stopped, wedged or unreachable server: TCP
alone never notices a SIGSTOPped peer) cancels the stream, and the waiting call raises
:class:`RemoteError` ``DEADLINE_EXCEEDED``. gRPC has no per-message deadline on a stream, so
one daemon thread watches every connection's pending request; arming it costs a clock read.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
import threading
import time
import weakref
from typing import Any

#: Seconds to wait for the channel, and for each reply, unless told otherwise.
DEFAULT_TIMEOUT = 30.0


class RemoteError(RuntimeError):
    """The server could not be reached, went away, timed out, or answered with an error of no
    local kind.

    ``code`` is the gRPC status name (``"UNAVAILABLE"``, ``"DEADLINE_EXCEEDED"``, ...)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code


class _Watchdog:
    """Cancels the stream of a connection whose pending request is past its deadline."""

    def __init__(self) -> None:
        self._conns: weakref.WeakSet[Any] = weakref.WeakSet()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._tick = 1.0

    def watch(self, conn: Any) -> None:
        with self._lock:
            self._conns.add(conn)
            # Checked 10 times per shortest timeout: a late reply is noticed within 10 % of it.
            self._tick = min(self._tick, max(conn.timeout / 10, 0.01))
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="formation-gym-watchdog", daemon=True)
                self._thread.start()

    def _run(self) -> None:
        while True:
            time.sleep(self._tick)
            now = time.monotonic()
            with self._lock:
                conns = list(self._conns)
            for c in conns:
                deadline = c._deadline
                if deadline is not None and now > deadline:
                    c._expire()


_WATCHDOG = _Watchdog()


def connect(
    address: str,
    *,
    timeout: float = DEFAULT_TIMEOUT,
    token: str | None = None,
    tls_ca: str | os.PathLike[str] | bytes | None = None,
    credentials: Any = None,
) -> Any:
    """A dm_env_rpc ``Connection`` to the server at ``address`` (``"127.0.0.1:50051"``).

    Args:
        timeout: seconds to wait for the channel to be ready, and for each reply; past it
            the stream is cancelled and the call raises ``RemoteError("DEADLINE_EXCEEDED")``.
        token: sent as ``authorization: Bearer <token>`` (for a server started with a token).
        tls_ca: for a TLS server (``--tls-cert``), the PEM certificate(s) to trust, as a file
            or its bytes (for a self-signed server, its own certificate). The address's host
            must be in the certificate (a DNS name or an IP address).
        credentials: other gRPC channel credentials; default ``grpc.local_channel_credentials()``
            (plaintext, loopback only), or TLS from ``tls_ca``.

    Raises:
        ConnectionError: the server cannot be reached within ``timeout``.
    """
    if not (isinstance(timeout, (int, float)) and timeout > 0):
        raise ValueError(f"timeout: must be a number of seconds > 0, got {timeout!r}")
    grpc = importlib.import_module("grpc")
    connection = importlib.import_module("dm_env_rpc.v1.connection")
    message_utils = importlib.import_module("dm_env_rpc.v1.message_utils")
    options = [
        ("grpc.max_send_message_length", -1),
        ("grpc.max_receive_message_length", -1),
        # Batched replies are megabytes: 16 KiB HTTP/2 frames cost a header and a copy each.
        ("grpc.http2.max_frame_size", (1 << 24) - 1),
    ]
    if tls_ca is not None and credentials is not None:
        raise ValueError("tls_ca, credentials: give one or the other")
    if tls_ca is not None:
        if isinstance(tls_ca, bytes):
            pem = tls_ca
        else:
            with open(tls_ca, "rb") as f:
                pem = f.read()
        credentials = grpc.ssl_channel_credentials(root_certificates=pem)
    creds = credentials if credentials is not None else grpc.local_channel_credentials()
    channel = grpc.secure_channel(address, creds, options=options)
    try:
        grpc.channel_ready_future(channel).result(timeout)
    except grpc.FutureTimeoutError:
        channel.close()
        hint = "is it running, and a plaintext server?" if tls_ca is None else "is it running, and a TLS server?"
        raise ConnectionError(
            f"cannot reach formation-server at {address} within {timeout} s ({hint} A TLS server needs tls_ca="
            "its certificate; TLS to a plaintext server, or plaintext to a TLS one, never connects)"
        ) from None
    metadata = [("authorization", f"Bearer {token}")] if token else None

    base: Any = connection.Connection
    # Held by the closure: at interpreter exit, __del__ may run after the modules' globals are
    # cleared (sys would be None).
    is_finalizing, suppress, thread = sys.is_finalizing, contextlib.suppress, threading.Thread

    class Connection(base):
        _closed = False

        def __init__(self) -> None:
            super().__init__(channel, metadata)
            self.address = address
            self.timeout = float(timeout)
            self._deadline: float | None = None
            self._unread = 0
            self._expired = False
            _WATCHDOG.watch(self)

        def _expire(self) -> None:
            self._deadline = None
            self._expired = True
            stream = self._stream
            if stream is not None:
                stream._stream.cancel()  # the blocked read raises CANCELLED

        def exchange(self, request: Any, what: str) -> Any:
            """Writes one ``EnvironmentRequest`` and returns its ``EnvironmentResponse``, as
            dm_env_rpc does (a broken stream raises ``grpc.RpcError``, a closed one
            ``ValueError``), within ``timeout``.

            Raises:
                RemoteError: no reply within ``timeout`` (``DEADLINE_EXCEEDED``); the stream is
                    then cancelled, and so is every later request on it.
            """
            self.write(request, what)
            return self.read(what)

        def write(self, request: Any, what: str) -> None:
            """Writes one ``EnvironmentRequest``; its reply is due within ``timeout`` from now
            (``read`` takes it; replies come in order)."""
            stream = self._stream
            if stream is None:
                raise ValueError("Cannot send request after stream is closed.")
            if self._expired:
                raise self._deadline_error(what)
            if self._deadline is None:
                self._deadline = time.monotonic() + self.timeout
            self._unread += 1
            stream.write(request)

        def read(self, what: str) -> Any:
            """The next reply (see ``exchange``)."""
            stream = self._stream
            if stream is None:
                raise ValueError("Cannot send request after stream is closed.")
            if self._expired:
                raise self._deadline_error(what)
            try:
                return stream.read()
            except grpc.RpcError:
                if self._expired:
                    raise self._deadline_error(what) from None
                raise
            finally:
                self._unread -= 1
                # The next reply's deadline runs from now on (pipelined requests wait their turn).
                self._deadline = time.monotonic() + self.timeout if self._unread > 0 else None

        def _deadline_error(self, what: str) -> RemoteError:
            return RemoteError(
                "DEADLINE_EXCEEDED",
                f"formation-server at {address} sent no reply to {what} within timeout = {self.timeout} s "
                "(the server is stopped, overloaded or unreachable); this connection is cancelled",
            )

        def send(self, request: Any) -> Any:
            """dm_env_rpc's ``send``, within ``timeout``."""
            env_request, field = message_utils.pack_environment_request(request)
            return message_utils.unpack_environment_response(self.exchange(env_request, field), field)

        def close(self) -> None:
            if self._closed:
                return
            self._closed = True
            stream = self._stream
            if stream is not None:
                stream._requests.put(None)  # ends the request iterator: the stream half-closes
            super().close()
            # grpcio's connectivity poller (started by channel_ready_future) makes close()
            # wait up to 0.2 s for its next poll: close in the background instead.
            # At interpreter exit a new thread never starts (start() would wait for ever), and
            # the process is ending anyway.
            if not is_finalizing():
                with suppress(RuntimeError):
                    thread(target=channel.close, daemon=True).start()

        def __del__(self) -> None:
            self.close()

    return Connection()
