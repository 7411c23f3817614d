"""Start the dm_env_rpc environment server from Python: ``formation_gym.serve(...)``.

The server is the Rust crate ``formation-server`` compiled into the extension module; it runs
on its own threads, so Python stays free (and the GIL is not held while it serves). Clients:
any dm_env_rpc client, or ``formation_gym.remote.parallel_env`` / ``formation_gym.remote.BatchEnv``.

Example:
    >>> import formation_gym as fg
    >>> server = fg.serve(port=0)           # port 0: a free port
    >>> server.port > 0, server.running
    (True, True)
    >>> server.stop(grace=1.0)
    >>> server.running
    False
"""

from __future__ import annotations

import os

from formation_gym import _core
from formation_gym.errors import OptionsError

__all__ = ["serve", "Server"]

Server = _core.Server

#: The environment variable read for the token when no ``token_file`` is given.
TOKEN_ENV = "FORMATION_GYM_TOKEN"


def serve(
    host: str = "127.0.0.1",
    port: int = 50051,
    *,
    threads: int = 2,
    token_file: str | os.PathLike[str] | None = None,
    insecure: bool = False,
    tls_cert: str | os.PathLike[str] | None = None,
    tls_key: str | os.PathLike[str] | None = None,
    max_connections: int | None = None,
    max_worlds: int | None = None,
    max_env_agents: int | None = None,
    max_message_mb: int | None = None,
) -> _core.Server:
    """Binds ``host:port`` and serves until ``.stop(grace)``; returns once the port is bound.

    Args:
        host: the address to bind (127.0.0.1 by default). Any other address needs a token, TLS,
            or ``insecure=True`` (which warns): anyone who reaches the port can run worlds.
        port: the port; 0 picks a free one (``server.port`` tells which).
        threads: threads of the server's runtime; a single-env step is answered on the thread that
            read it, a batched one moves that thread's other work elsewhere while it runs.
        token_file: a file whose first line is the token clients must send as
            ``authorization: Bearer <token>``; without it, the ``FORMATION_GYM_TOKEN``
            environment variable. The token is never logged.
        insecure: allow a non-loopback ``host`` without a token or TLS.
        tls_cert, tls_key: PEM files of the certificate chain and its private key: the server
            then speaks TLS (rustls) only, and clients connect with
            ``grpc.ssl_channel_credentials`` (``formation_gym.remote``'s ``tls_ca=``). Read
            once here; the key is never logged.
        max_connections, max_worlds: how many at once (None: the server's 256 and 64); past
            them the connection or CreateWorld gets RESOURCE_EXHAUSTED, which the remote clients
            raise as ``LimitError``.
        max_env_agents: the largest ``num_envs x robots`` of one world (None: 2^22).
        max_message_mb: the largest request or reply, MiB (None: 64); a world whose full step
            reply would be larger is refused at CreateWorld.

    Raises:
        OptionsError: a bad setting (port, threads, token file), naming it.
        OSError: the address cannot be bound (e.g. the port is in use).
    """
    token = None
    if token_file is not None:
        try:
            with open(token_file, encoding="utf-8") as f:
                token = f.readline().strip()
        except OSError as e:
            raise OptionsError(f"token_file: cannot read {os.fspath(token_file)!r}: {e.strerror}") from None
        if not token:
            raise OptionsError(f"token_file: {os.fspath(token_file)!r} holds no token on its first line")
    elif os.environ.get(TOKEN_ENV):
        token = os.environ[TOKEN_ENV].strip()
    if (tls_cert is None) != (tls_key is None):
        given, missing = ("tls_cert", "tls_key") if tls_key is None else ("tls_key", "tls_cert")
        raise OptionsError(f"{given}: needs {missing} too (a certificate and its private key)")
    pem = {}
    for name, path in (("tls_cert", tls_cert), ("tls_key", tls_key)):
        if path is not None:
            try:
                with open(path, "rb") as f:
                    pem[name] = f.read()
            except OSError as e:
                raise OptionsError(f"{name}: cannot read {os.fspath(path)!r}: {e.strerror}") from None
    return _core.serve(
        host,
        port,
        threads,
        token,
        insecure,
        pem.get("tls_cert"),
        pem.get("tls_key"),
        max_connections,
        max_worlds,
        max_env_agents,
        max_message_mb,
    )
