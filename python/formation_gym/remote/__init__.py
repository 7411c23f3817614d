"""Clients of formation-gym's environment server (dm_env_rpc v1 over gRPC).

The server is the Rust crate ``formation-server`` (``rust/server``); start it with the
standalone binary (``formation-server --port 0`` prints the port it bound) or, from Python,
with :class:`LocalServer`. Any dm_env_rpc client can then create, join and step worlds;
:func:`connect` is dm_env_rpc's own client without its thread leak, and
:func:`parallel_env` and :class:`BatchEnv` are the in-process faces over a server world.

gRPC does not survive ``fork()`` with live channels: give subprocess vector envs (SuperSuit's
``concat_vec_envs_v1``, Gymnasium's ``AsyncVectorEnv``) the ``spawn`` or ``forkserver`` start
method; each worker unpickles the env into a new world of its own.

Needs the ``remote`` extra: ``pip install 'formation-gym[remote]'``.
"""

from __future__ import annotations

from formation_gym.remote._connection import connect
from formation_gym.remote._envs import BatchEnv, RemoteParallelEnv, parallel_env
from formation_gym.remote._server import LocalServer, find_binary
from formation_gym.remote._world import RemoteError, RemoteWorld

__all__ = [
    "BatchEnv",
    "LocalServer",
    "RemoteError",
    "RemoteParallelEnv",
    "RemoteWorld",
    "connect",
    "find_binary",
    "parallel_env",
]
