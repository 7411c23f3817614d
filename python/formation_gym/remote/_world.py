"""One world on a formation-server: create, join, reset, step, with outputs copied into NumPy
buffers shaped as the in-process env's (a leading env axis), and server errors re-raised as the
in-process exception types with the server's (the core's) message."""

from __future__ import annotations

import importlib
import json
import os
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
from formation_gym.remote._connection import connect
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


class RemoteError(RuntimeError):
    """The server could not be reached, went away, or answered with an error of no local kind.

    ``code`` is the gRPC status name (``"UNAVAILABLE"``, ``"NOT_FOUND"``, ...)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code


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


_NUMPY = {"float32": np.float32, "float64": np.float64, "bool": np.bool_, "uint32": np.uint32}
_PAYLOAD = {"float32": "floats", "float64": "doubles", "bool": "bools", "uint32": "uint32s"}


class RemoteWorld:
    """A joined world: ``spec`` (the core's EnvSpec, as the in-process ``spec()``), ``outputs``
    (name -> array of shape (B, ...), B = 1 for a single env, overwritten by each reset/step)."""

    def __init__(
        self,
        address: str,
        scenario: Any,
        options: dict[str, Any],
        world: dict[str, Any],
        *,
        timeout: float,
        token: str | None,
    ):
        self.address = address
        pb = _pb()
        self._pb = pb
        self._conn = connect(address, timeout=timeout, token=token)
        self._stream = self._conn._stream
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
        self.outputs: dict[str, np.ndarray] = {}
        self._plan = []
        for o in self.spec["outputs"]:
            name = o["name"]
            buf = np.zeros((self.num_envs, *o["shape"]), _NUMPY[o["dtype"]])
            self.outputs[name] = buf
            self._plan.append((self._uid[name], name, _PAYLOAD[o["dtype"]], buf))
        self._requested = [uid for uid, *_ in self._plan]
        self._plan_flat = [(uid, payload, buf.reshape(-1), buf.size <= 32) for uid, _, payload, buf in self._plan]
        self.state = pb.RUNNING

    def _send(self, field: str, request: Any) -> Any:
        grpc = importlib.import_module("grpc")
        try:
            self._stream.write(self._pb.EnvironmentRequest(**{field: request}))
            reply = self._stream.read()
        except grpc.RpcError as e:
            raise RemoteError(e.code().name, f"formation-server at {self.address}: {e.details()}") from None
        except StopIteration:
            raise RemoteError("UNAVAILABLE", f"formation-server at {self.address} closed the stream") from None
        if reply.WhichOneof("payload") == "error":
            raise _error(reply.error)
        return getattr(reply, field)

    def _read(self, reply: Any) -> None:
        obs = reply.observations
        for uid, payload, flat, small in self._plan_flat:
            values = getattr(obs[uid], payload).array
            # NumPy takes a protobuf repeated field as a sequence (about 4 us a call): a list
            # is faster for a few values, the field itself for many.
            flat[:] = list(values) if small else values
        self.state = reply.state

    def reset(self, seed: Any = None, mask: Any = None) -> None:
        pb = self._pb
        settings = {}
        if seed is not None:
            if isinstance(seed, (list, tuple)):
                settings["seed"] = pb.Tensor(uint64s=pb.Tensor.Uint64Array(array=seed), shape=[len(seed)])
            else:
                settings["seed"] = pb.Tensor(uint64s=pb.Tensor.Uint64Array(array=[int(seed)]))
        if mask is not None:
            settings["mask"] = pb.Tensor(bools=pb.Tensor.BoolArray(array=mask), shape=[len(mask)])
        self._send("reset", pb.ResetRequest(settings=settings))
        # The first step of a sequence ignores actions and returns the reset's outputs.
        self._read(self._send("step", pb.StepRequest(requested_observations=self._requested)))

    def step(self, actions: np.ndarray) -> None:
        """``actions`` float32 of the action shape, already within bounds."""
        pb = self._pb
        tensor = pb.Tensor.FromString(_float_tensor_bytes(actions, self._action_shape))
        self._read(self._send("step", pb.StepRequest(actions={1: tensor}, requested_observations=self._requested)))

    def close(self) -> None:
        """Leaves and destroys the world, and closes the connection (errors ignored: the server
        frees a gone client's worlds anyway)."""
        conn, self._conn = self._conn, None
        if conn is None:
            return
        try:
            pb = self._pb
            self._send("leave_world", pb.LeaveWorldRequest())
            self._send("destroy_world", pb.DestroyWorldRequest(world_name=self.world_name))
        except Exception:
            pass
        finally:
            conn.close()
