"""dm_env_rpc's client ``Connection``, without its thread leak and with a connect timeout.

dm_env_rpc's ``Connection.close()`` drops the request queue without ending it, so the gRPC
thread that consumes it blocks forever (one leaked thread per connection). Here ``close()``
first ends the queue, which half-closes the stream (the server sees it at once and frees the
connection's worlds), then closes the channel (in the background: grpcio's connectivity
poller would hold ``close()`` for up to 0.2 s).
"""

from __future__ import annotations

import importlib
import threading
from typing import Any


def connect(address: str, *, timeout: float = 10.0, token: str | None = None, credentials: Any = None) -> Any:
    """A dm_env_rpc ``Connection`` to the server at ``address`` (``"127.0.0.1:50051"``).

    Args:
        timeout: seconds to wait for the channel to be ready.
        token: sent as ``authorization: Bearer <token>`` (for a server started with a token).
        credentials: gRPC channel credentials; default ``grpc.local_channel_credentials()``
            (plaintext, loopback only).

    Raises:
        ConnectionError: the server cannot be reached within ``timeout``.
    """
    grpc = importlib.import_module("grpc")
    connection = importlib.import_module("dm_env_rpc.v1.connection")
    options = [("grpc.max_send_message_length", -1), ("grpc.max_receive_message_length", -1)]
    creds = credentials if credentials is not None else grpc.local_channel_credentials()
    channel = grpc.secure_channel(address, creds, options=options)
    try:
        grpc.channel_ready_future(channel).result(timeout)
    except grpc.FutureTimeoutError:
        channel.close()
        raise ConnectionError(f"cannot reach formation-server at {address} within {timeout} s") from None
    metadata = [("authorization", f"Bearer {token}")] if token else None

    base: Any = connection.Connection

    class Connection(base):
        def close(self) -> None:
            stream = self._stream
            if stream is not None:
                stream._requests.put(None)  # ends the request iterator: the stream half-closes
            super().close()
            # grpcio's connectivity poller (started by channel_ready_future) makes close()
            # wait up to 0.2 s for its next poll: close in the background instead.
            threading.Thread(target=channel.close, daemon=True).start()

        def __del__(self) -> None:
            self.close()

    return Connection(channel, metadata)
