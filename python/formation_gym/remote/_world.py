"""One world on a formation-server: create, join, reset, step, with outputs copied into NumPy
buffers shaped as the in-process env's (a leading env axis), and server errors re-raised as the
in-process exception types with the server's (the core's) message."""

from __future__ import annotations

import importlib
import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from formation_gym import _core
from formation_gym.errors import (
    ActionError,
    LimitError,
    OptionsError,
    PreconditionError,
    ScenarioError,
    SimulationError,
)
from formation_gym.remote._connection import RemoteError, connect
from formation_gym.scenarios import plain

_KIND_URL = "type.googleapis.com/google.protobuf.StringValue"
_KINDS: dict[str, type[Exception]] = {
    "Scenario": ScenarioError,
    "Options": OptionsError,
    "Action": ActionError,
    "Limit": LimitError,
    "Precondition": PreconditionError,
    "Diverged": SimulationError,
}
# gRPC codes (google.rpc.Code) when the server names no kind.
_BY_CODE: dict[int, type[Exception]] = {3: OptionsError, 8: LimitError, 9: PreconditionError, 13: SimulationError}


def _pb() -> Any:
    return importlib.import_module("dm_env_rpc.v1.dm_env_rpc_pb2")


def _kind(status: Any) -> str | None:
    for d in status.details:
        if d.type_url == _KIND_URL:
            wrappers = importlib.import_module("google.protobuf.wrappers_pb2")
            return str(wrappers.StringValue.FromString(d.value).value)
    return None


def _error(status: Any) -> Exception:
    cls = _KINDS.get(_kind(status) or "") or _BY_CODE.get(status.code)
    if cls is not None:
        return cls(status.message)
    grpc = importlib.import_module("grpc")
    name = next((c.name for c in grpc.StatusCode if c.value[0] == status.code), str(status.code))
    return RemoteError(name, status.message)


def scenario_text(scenario: Any) -> str:
    """What CreateWorld's `scenario` setting gets: a name or JSON text. Files are read here, on
    the client (the server never reads a file a client names)."""
    if isinstance(scenario, (_core.Scenario, _core.Family)):
        return scenario.to_json()
    if isinstance(scenario, dict):
        return json.dumps(plain(scenario))
    text = os.fspath(scenario)
    if os.path.isfile(text):
        with open(text, encoding="utf-8") as f:
            return f.read()
    return text


def _pack(name: str, value: Any) -> Any:
    pb = _pb()
    v = plain(value)
    if isinstance(v, bool):
        return pb.Tensor(bools=pb.Tensor.BoolArray(array=[v]))
    if isinstance(v, int):
        return pb.Tensor(int64s=pb.Tensor.Int64Array(array=[v]))
    if isinstance(v, float):
        return pb.Tensor(doubles=pb.Tensor.DoubleArray(array=[v]))
    if isinstance(v, str):
        return pb.Tensor(strings=pb.Tensor.StringArray(array=[v]))
    if isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) for x in v):
        return pb.Tensor(int64s=pb.Tensor.Int64Array(array=v), shape=[len(v)])
    if isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        return pb.Tensor(doubles=pb.Tensor.DoubleArray(array=v), shape=[len(v)])
    raise OptionsError(f"options.{name}: cannot send {value!r} to the server (a number, string, bool or list)")


def _varint(x: int) -> bytes:
    out = bytearray()
    while True:
        b, x = x & 0x7F, x >> 7
        if x:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _float_tensor_bytes(a: np.ndarray, shape: list[int]) -> bytes:
    """The wire bytes of ``Tensor(floats=FloatArray(array=a), shape=shape)``, written directly:
    protobuf's Python API copies a NumPy array element by element (3 ms for 24k floats), this
    is one copy (20 us). Field 1 (floats: field 1, packed float32 little-endian), field 15
    (shape, packed int32)."""
    raw = np.ascontiguousarray(a, dtype="<f4").tobytes()
    floats = b"\x0a" + _varint(len(raw)) + raw
    dims = b"".join(_varint(d) for d in shape)
    return b"\x0a" + _varint(len(floats)) + floats + b"\x7a" + _varint(len(dims)) + dims


_PAYLOAD = {"float32": "floats", "float64": "doubles", "bool": "bools", "uint32": "uint32s"}


def payload_of(dtype: str) -> str:
    """The Tensor payload field of an output's dtype (the schema's four)."""
    try:
        return _PAYLOAD[dtype]
    except KeyError:
        raise SimulationError(f"the server's spec has an output of dtype {dtype!r}: this client reads none") from None


class RemoteWorld:
    """A joined world over dm_env_rpc's grpcio client: ``spec`` (the core's EnvSpec, as the
    in-process ``spec()``), ``outputs`` (name -> array of shape (B, ...), B = 1 for a single
    env, overwritten by each reset/step).

    ``outputs`` names the outputs each step fetches (None: all of them); the server sends only
    those (dm_env_rpc's ``requested_observations``), so a trainer that needs five outputs does
    not pay for nineteen."""

    def __init__(
        self,
        address: str,
        scenario: Any,
        options: dict[str, Any],
        world: dict[str, Any],
        *,
        timeout: float,
        token: str | None,
        tls_ca: Any = None,
        outputs: Sequence[str] | None = None,
    ):
        self.address = address
        pb = _pb()
        self._pb = pb
        self._conn: Any = None
        self._conn = connect(address, timeout=timeout, token=token, tls_ca=tls_ca)
        settings = {"scenario": _pack("scenario", scenario_text(scenario))}
        for k, v in {**options, **world}.items():
            if v is not None:
                settings[k] = _pack(k, v)
        self.world_name = ""
        self.world_name = self._send("create_world", pb.CreateWorldRequest(settings=settings)).world_name
        specs = self._send("join_world", pb.JoinWorldRequest(world_name=self.world_name)).specs
        props = importlib.import_module("dm_env_rpc.v1.extensions.properties").PropertiesExtension(self._conn)
        self.spec: dict[str, Any] = json.loads(props["spec"])
        self.scenario_json: str = str(props["scenario"])
        self.num_envs = int(props["num_envs"]) or 1
        self._uid = {s.name: uid for uid, s in specs.observations.items()}
        self._action_shape = list(specs.actions[1].shape)
        action = self.spec["action"]
        self._action_bounds = (action["low"], action["high"])
        known = [o["name"] for o in self.spec["outputs"]]
        wanted = known if outputs is None else list(outputs)
        for name in wanted:
            if name not in known:
                self.close()
                raise OptionsError(f"outputs: unknown output {name!r} (outputs: {', '.join(known)})")
        self._wanted = wanted
        self.bind(None)
        self.state = pb.RUNNING

    def bind(self, buffers: dict[str, np.ndarray] | None) -> None:
        """Writes the fetched outputs into ``buffers`` (name -> array of this world's shape,
        e.g. its slice of a larger batch's buffers) from now on; None: arrays of its own."""
        self.outputs: dict[str, np.ndarray] = {}
        self._plan = []
        for o in self.spec["outputs"]:
            name = o["name"]
            if name not in self._wanted:
                continue
            shape = (self.num_envs, *o["shape"])
            buf = np.zeros(shape, np.dtype(o["dtype"])) if buffers is None else buffers[name]
            self.outputs[name] = buf
            self._plan.append((self._uid[name], payload_of(o["dtype"]), buf.reshape(-1), buf.size <= 32))
        self._requested = [uid for uid, *_ in self._plan]

    def _raise(self, e: Exception) -> None:
        grpc = importlib.import_module("grpc")
        if isinstance(e, grpc.RpcError):
            raise RemoteError(e.code().name, f"formation-server at {self.address}: {e.details()}") from None
        if isinstance(e, StopIteration):
            raise RemoteError("UNAVAILABLE", f"formation-server at {self.address} closed the stream") from None
        raise e

    def _write(self, field: str, request: Any) -> None:
        conn = self._conn
        if conn is None:
            raise PreconditionError("this remote env is closed")
        try:
            conn.write(self._pb.EnvironmentRequest(**{field: request}), field)
        except Exception as e:
            self._raise(e)

    def _take(self, field: str) -> Any:
        conn = self._conn
        if conn is None:
            raise PreconditionError("this remote env is closed")
        try:
            reply = conn.read(field)
        except Exception as e:
            self._raise(e)
        if reply.WhichOneof("payload") == "error":
            raise _error(reply.error)
        return getattr(reply, field)

    def _send(self, field: str, request: Any) -> Any:
        self._write(field, request)
        return self._take(field)

    def _read(self, reply: Any) -> None:
        obs = reply.observations
        for uid, payload, flat, small in self._plan:
            values = getattr(obs[uid], payload).array
            # NumPy takes a protobuf repeated field as a sequence (about 4 us a call): a list
            # is faster for a few values, the field itself for many.
            flat[:] = list(values) if small else values
        self.state = reply.state

    def send_reset(self, seed: Any = None, mask: Any = None) -> None:
        """Writes a reset and the step that returns its observations (``recv_reset`` reads both)."""
        pb = self._pb
        settings = {}
        if seed is not None:
            if isinstance(seed, (list, tuple)):
                settings["seed"] = pb.Tensor(uint64s=pb.Tensor.Uint64Array(array=seed), shape=[len(seed)])
            else:
                settings["seed"] = pb.Tensor(uint64s=pb.Tensor.Uint64Array(array=[int(seed)]))
        if mask is not None:
            settings["mask"] = pb.Tensor(bools=pb.Tensor.BoolArray(array=mask), shape=[len(mask)])
        self._write("reset", pb.ResetRequest(settings=settings))
        # The first step of a sequence ignores actions and returns the reset's outputs.
        self._write("step", pb.StepRequest(requested_observations=self._requested))

    def recv_reset(self) -> None:
        self._take("reset")
        self._read(self._take("step"))

    def reset(self, seed: Any = None, mask: Any = None) -> None:
        self.send_reset(seed, mask)
        self.recv_reset()

    def send_step(self, actions: np.ndarray) -> None:
        """Writes a step with ``actions`` of the action shape, finite (checked by the caller);
        clipped to the action box, as the in-process env clips, and sent as the action spec's
        FLOAT."""
        pb = self._pb
        lo, hi = self._action_bounds
        tensor = pb.Tensor.FromString(_float_tensor_bytes(np.clip(actions, lo, hi), self._action_shape))
        self._write("step", pb.StepRequest(actions={1: tensor}, requested_observations=self._requested))

    def recv_step(self) -> None:
        self._read(self._take("step"))

    def step(self, actions: np.ndarray) -> None:
        self.send_step(actions)
        self.recv_step()

    def close(self, leave: bool = True) -> None:
        """Leaves and destroys the world (``leave``), and closes the connection. Errors are
        ignored: the server frees a gone client's worlds anyway, so a garbage-collected env
        (``leave=False``) only closes, never waiting on the server (at interpreter exit, the
        gRPC threads that would deliver a reply may be gone)."""
        conn = self._conn
        if conn is None:
            return
        try:
            if leave and conn._unread == 0:
                pb = self._pb
                conn.exchange(pb.EnvironmentRequest(leave_world=pb.LeaveWorldRequest()), "leave_world")
                conn.exchange(
                    pb.EnvironmentRequest(destroy_world=pb.DestroyWorldRequest(world_name=self.world_name)),
                    "destroy_world",
                )
        except Exception:
            pass
        finally:
            self._conn = None
            conn.close()


def shard_sizes(num_envs: int, n: int) -> list[tuple[int, int]]:
    """Contiguous slices [lo, hi) of ``num_envs`` envs over ``n`` servers, the first
    ``num_envs % n`` one env larger (the Rust client splits alike)."""
    if num_envs < n:
        raise OptionsError(f"num_envs: {num_envs} envs cannot be split over {n} servers (each needs at least one env)")
    out, lo = [], 0
    for j in range(n):
        size = num_envs // n + (j < num_envs % n)
        out.append((lo, lo + size))
        lo += size
    return out


class GrpcioCore:
    """The remote core over dm_env_rpc's grpcio client (``client="grpcio"``): the methods of
    ``_core.RemoteCore``, one ``RemoteWorld`` per server, each writing its slice of the
    batch's buffers. Requests go to every server before any reply is read."""

    def __init__(
        self,
        addresses: Sequence[str],
        settings: dict[str, Any],
        num_envs: int | None = None,
        outputs: Sequence[str] | None = None,
        num_threads: int = 0,
        timeout: float = 30.0,
        token: str | None = None,
        tls_ca: Any = None,
    ):
        addresses = list(addresses)
        if not addresses:
            raise OptionsError("address: no server address given")
        if num_envs is None and len(addresses) > 1:
            raise OptionsError(f"address: a single env runs on one server, got {len(addresses)} addresses")
        b = 1 if num_envs is None else int(num_envs)
        slices = shard_sizes(b, len(addresses))
        scenario = settings["scenario"]
        options = {k: v for k, v in settings.items() if k != "scenario"}
        self.addresses = addresses
        self.num_envs = b
        self.num_threads = num_threads
        self.shards = [(a, lo, hi) for a, (lo, hi) in zip(addresses, slices)]
        self._single = num_envs is None
        self._worlds: list[RemoteWorld] = []
        self._buffers: dict[str, np.ndarray] = {}
        self._pending: str | None = None
        try:
            for a, lo, hi in self.shards:
                world = dict(options)
                if not self._single:
                    world["num_envs"] = hi - lo
                w = RemoteWorld(a, scenario, {}, world, timeout=timeout, token=token, tls_ca=tls_ca, outputs=outputs)
                self._worlds.append(w)
                if len(self._worlds) == 1:
                    # The batch's buffers, shaped by the first server's spec.
                    self._buffers = {k: np.zeros((b, *v.shape[1:]), v.dtype) for k, v in w.outputs.items()}
                elif w.spec != self._worlds[0].spec:
                    raise RuntimeError(f"the server at {a} gives another spec than the one at {addresses[0]}")
                w.bind({k: v[lo:hi] for k, v in self._buffers.items()})
        except BaseException:
            self.close(leave=False)
            raise
        self.scenario_json = self._worlds[0].scenario_json
        self._spec = self._worlds[0].spec

    def spec(self) -> dict[str, Any]:
        return json.loads(json.dumps(self._spec))

    def outputs(self) -> dict[str, np.ndarray]:
        return self._buffers

    @property
    def in_flight(self) -> bool:
        return self._pending is not None

    def _idle(self, what: str) -> None:
        if self._pending is not None:
            raise PreconditionError(f"{what}: a step is in flight (call step_wait first)")

    def reset(self, seeds: Sequence[int] | None = None, mask: Sequence[bool] | None = None) -> None:
        self._idle("reset")
        if mask is not None and self._single:
            raise OptionsError("mask: only a batch takes a mask")
        for w, (_, lo, hi) in zip(self._worlds, self.shards):
            s = None if seeds is None else (int(seeds[0]) if self._single else list(seeds[lo:hi]))
            w.send_reset(s, None if mask is None else list(mask[lo:hi]))
        for w in self._worlds:
            w.recv_reset()

    def step_async(self, actions: np.ndarray) -> None:
        self._idle("step_async")
        a = np.asarray(actions)
        for w, (_, lo, hi) in zip(self._worlds, self.shards):
            w.send_step(a[0] if self._single else a[lo:hi])
        self._pending = "step"

    def step_wait(self) -> None:
        if self._pending is None:
            raise PreconditionError("step_wait: no step in flight (call step_async first)")
        self._pending = None
        for w in self._worlds:
            w.recv_step()

    def step(self, actions: np.ndarray) -> None:
        self._idle("step")
        self.step_async(actions)
        self.step_wait()

    def close(self, leave: bool = True) -> None:
        worlds, self._worlds = self._worlds, []
        for w in worlds:
            w.close(leave=leave and self._pending is None)
