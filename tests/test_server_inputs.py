"""Bad input to formation-server gets an in-band error naming the field and the value; the
stream stays usable and the server up. Also: properties, and dm_env's EnvironmentTestMixin
over dm_env_rpc's DmEnvAdaptor."""

from __future__ import annotations

import json
import unittest

import numpy as np
import pytest

pytest.importorskip("dm_env_rpc")
import grpc  # noqa: E402
from dm_env.test_utils import EnvironmentTestMixin  # noqa: E402
from dm_env_rpc.v1 import dm_env_adaptor, error  # noqa: E402
from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb  # noqa: E402
from dm_env_rpc.v1 import tensor_utils as tu  # noqa: E402
from dm_env_rpc.v1.extensions import properties  # noqa: E402
from google.protobuf import any_pb2  # noqa: E402

import formation_gym  # noqa: E402
import formation_gym.remote  # noqa: E402
from formation_gym.errors import ScenarioError  # noqa: E402
from test_server_support import SERVER  # noqa: E402

INVALID, PRECONDITION, NOT_FOUND, EXHAUSTED, UNIMPLEMENTED = (
    grpc.StatusCode.INVALID_ARGUMENT.value[0],
    grpc.StatusCode.FAILED_PRECONDITION.value[0],
    grpc.StatusCode.NOT_FOUND.value[0],
    grpc.StatusCode.RESOURCE_EXHAUSTED.value[0],
    grpc.StatusCode.UNIMPLEMENTED.value[0],
)


def settings(**kw):
    kw.setdefault("scenario", "paper_fig1_v0")
    return {k: tu.pack_tensor(v) for k, v in kw.items()}


@pytest.fixture
def conn():
    c = SERVER.connect()
    yield c
    c.close()


@pytest.fixture
def joined(conn):
    """(connection, specs) joined to a fresh single-env world, after the first step."""
    world = conn.send(pb.CreateWorldRequest(settings=settings(max_cycles=100_000))).world_name
    specs = conn.send(pb.JoinWorldRequest(world_name=world)).specs
    conn.send(pb.StepRequest())
    yield conn, specs
    conn.send(pb.LeaveWorldRequest())
    conn.send(pb.DestroyWorldRequest(world_name=world))


def step(conn, action=None, observations=()):
    actions = {} if action is None else {1: action}
    return conn.send(pb.StepRequest(actions=actions, requested_observations=list(observations)))


def fails(code, fn, *args, match=None):
    with pytest.raises(error.DmEnvRpcError) as e:
        fn(*args)
    assert e.value.code == code, e.value
    if match is not None:
        assert match in e.value.message, e.value.message
    return e.value.message


def ok_action(k=3, value=0.0):
    return tu.pack_tensor(np.full((k, 2), value, np.float32))


def worlds(conn) -> int:
    return int(properties.PropertiesExtension(conn)["server.worlds"])


@pytest.mark.parametrize(
    "tensor, match",
    [
        (tu.pack_tensor(np.zeros((3, 2), np.float64)), "expected a FLOAT (float32) tensor, got DOUBLE"),
        (tu.pack_tensor(np.zeros((3, 2, 1), np.float32)), "expected shape [3, 2], got [3, 2, 1]"),
        (tu.pack_tensor(np.zeros((2, 2), np.float32)), "expected shape [3, 2], got [2, 2]"),
        (tu.pack_tensor(np.array(["a"] * 6).reshape(3, 2)), "got STRING"),
        (pb.Tensor(floats=pb.Tensor.FloatArray(array=[0.0] * 5), shape=[3, 2]), "the payload has 5"),
        (pb.Tensor(floats=pb.Tensor.FloatArray(array=[0.0] * 6), shape=[-1, -1]), "2 variable (-1) dimensions"),
        (pb.Tensor(floats=pb.Tensor.FloatArray(array=[0.0] * 6), shape=[-1, 4]), "does not divide"),
        (pb.Tensor(shape=[3, 2]), "got no payload"),
        (tu.pack_tensor(np.array([[0, 0], [0, np.nan], [0, 0]], np.float32)), "agent_1: action must be finite"),
        (
            tu.pack_tensor(np.array([[0, 0], [0, 0], [1.5, 0]], np.float32)),
            "agent_2: action must be in [-1, 1], got [1.5, 0]",
        ),
        (
            tu.pack_tensor(np.array([[0, -np.inf], [0, 0], [0, 0]], np.float32)),
            "agent_0: action must be finite, got [0, -inf]",
        ),
    ],
)
def test_bad_actions_are_invalid_argument_and_the_stream_stays_usable(joined, tensor, match):
    conn, _ = joined
    message = fails(INVALID, step, conn, tensor, match=match)
    assert message.startswith(("action", "agent_")), message
    step(conn, ok_action())  # the next valid step works


def test_missing_and_unknown_action_uids(joined):
    conn, _ = joined
    fails(INVALID, step, conn, None, match="action (uid 1) is missing")
    msg = fails(INVALID, lambda: conn.send(pb.StepRequest(actions={7: ok_action()})))
    assert "7" in msg
    step(conn, ok_action())


def test_absurd_declared_shapes_allocate_nothing(joined):
    conn, _ = joined
    rss = _rss_kb(SERVER.server.proc.pid)
    huge = pb.Tensor(floats=pb.Tensor.FloatArray(array=[0.0]), shape=[2**31 - 1, 2**31 - 1])
    fails(INVALID, step, conn, huge, match="expected shape [3, 2]")
    huge = pb.Tensor(int64s=pb.Tensor.Int64Array(array=[1]), shape=[2**31 - 1] * 4)
    fails(INVALID, lambda: conn.send(pb.ResetRequest(settings={"seed": huge})), match="too many elements")
    assert _rss_kb(SERVER.server.proc.pid) - rss < 10_000
    step(conn, ok_action())


def _rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def test_unknown_observation_uid_is_named(joined):
    conn, specs = joined
    bad = max(specs.observations) + 1
    fails(INVALID, step, conn, ok_action(), [bad], match=str(bad))
    fails(INVALID, step, conn, ok_action(), [0], match="uid 0")
    out = step(conn, ok_action(), [1, 1])
    assert list(out.observations) == [1]


def test_empty_request_and_unknown_extension(conn):
    stream = conn._stream
    stream.write(pb.EnvironmentRequest())
    reply = stream.read()
    assert reply.WhichOneof("payload") == "error" and reply.error.code == INVALID
    packed = any_pb2.Any(type_url="type.googleapis.com/no.such.Extension", value=b"")
    fails(UNIMPLEMENTED, conn.send, packed, match="no.such.Extension")
    assert worlds(conn) >= 0  # the stream still works


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"no_such_setting": 1}, "no_such_setting"),
        ({"u_max": -1.0}, "options.u_max"),
        ({"u_max": "fast"}, "options.u_max"),
        ({"mode": "sideways"}, "options.mode"),
        ({"controlled": [0, 7]}, "options.controlled"),
        ({"seed": -3}, "seed"),
        ({"num_envs": 0}, "num_envs: must be >= 1"),
        ({"autoreset": "next_step"}, "autoreset: only a batched world"),
        ({"scenario": "{not json"}, "scenario"),
        ({"scenario": '{"name": "x"}'}, ""),
    ],
)
def test_bad_settings_create_no_world(conn, kw, match):
    before = worlds(conn)
    fails(INVALID, conn.send, pb.CreateWorldRequest(settings=settings(**kw)), match=match)
    assert worlds(conn) == before


@pytest.mark.parametrize("name", ["no_such_v0", "/etc/passwd", "../envs/paper_fig1_v0.json"])
def test_scenario_errors_read_as_in_process_and_no_file_is_read(conn, name):
    with pytest.raises(ScenarioError) as local:
        formation_gym.Scenario.builtin(name)
    message = fails(INVALID, conn.send, pb.CreateWorldRequest(settings=settings(scenario=name)))
    assert message == str(local.value)


def test_missing_scenario_and_oversize_batches(conn):
    fails(INVALID, conn.send, pb.CreateWorldRequest(settings={"seed": tu.pack_tensor(1)}), match="scenario: required")
    fails(EXHAUSTED, conn.send, pb.CreateWorldRequest(settings=settings(num_envs=10**7)), match="limit")


def test_wrong_states(conn):
    fails(PRECONDITION, step, conn, None, match="not joined")
    fails(PRECONDITION, conn.send, pb.ResetRequest(), match="not joined")
    fails(NOT_FOUND, conn.send, pb.JoinWorldRequest(world_name="nope"), match="nope")
    fails(NOT_FOUND, conn.send, pb.ResetWorldRequest(world_name="nope"))
    fails(NOT_FOUND, conn.send, pb.DestroyWorldRequest(world_name="nope"))
    world = conn.send(pb.CreateWorldRequest(settings=settings())).world_name
    conn.send(pb.JoinWorldRequest(world_name=world))
    other = SERVER.connect()
    try:
        fails(PRECONDITION, other.send, pb.JoinWorldRequest(world_name=world), match="joined by another")
        fails(PRECONDITION, other.send, pb.DestroyWorldRequest(world_name=world), match="leave it")
    finally:
        other.close()
    fails(PRECONDITION, conn.send, pb.JoinWorldRequest(world_name=world), match="already joined")
    conn.send(pb.LeaveWorldRequest())
    conn.send(pb.DestroyWorldRequest(world_name=world))


def test_undecodable_bytes_end_only_that_stream():
    channel = grpc.insecure_channel(SERVER.address)
    try:
        process = channel.stream_stream("/dm_env_rpc.v1.Environment/Process")  # bytes in, bytes out
        with pytest.raises(grpc.RpcError) as e:
            list(process(iter([b"\xff\xff\xff\xff"]), timeout=10))
        assert e.value.code() != grpc.StatusCode.OK
    finally:
        channel.close()
    c = SERVER.connect()
    try:
        assert worlds(c) >= 0
    finally:
        c.close()


def test_oversize_message_is_resource_exhausted():
    c = SERVER.connect()
    try:
        big = pb.Tensor(floats=pb.Tensor.FloatArray(array=np.zeros(3 << 20, np.float32)), shape=[3 << 20])
        with pytest.raises(grpc.RpcError) as e:
            c.send(pb.CreateWorldRequest(settings={"scenario": big}))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, e.value
    finally:
        c.close()
    c = SERVER.connect()
    try:
        assert worlds(c) >= 0
    finally:
        c.close()


def test_properties_describe_the_world_and_the_server(conn):
    ext = properties.PropertiesExtension(conn)
    with pytest.raises(error.DmEnvRpcError):
        ext["agents"]  # a world's property: join first
    before = int(ext["server.worlds"])
    assert int(ext["server.connections"]) >= 1
    world = conn.send(pb.CreateWorldRequest(settings=settings(controlled=[0, 2], max_cycles=77))).world_name
    assert int(ext["server.worlds"]) == before + 1
    conn.send(pb.JoinWorldRequest(world_name=world))
    assert list(ext["agents"]) == ["agent_0", "agent_2"]
    assert int(ext["max_cycles"]) == 77
    local = formation_gym.Scenario.builtin("paper_fig1_v0")
    assert json.loads(ext["scenario"]) == json.loads(local.to_json())
    assert float(ext["dt"]) == local.to_dict()["sim"]["dt"]
    spec = json.loads(ext["spec"])
    assert spec["agents"] == ["agent_0", "agent_2"]
    assert {"agents", "scenario", "spec", "dt", "max_cycles", "server"} <= set(ext.specs())
    assert set(ext.specs("server")) == {"server.worlds", "server.connections"}
    with pytest.raises(KeyError):
        ext["no.such"]  # NOT_FOUND
    conn.send(pb.LeaveWorldRequest())
    conn.send(pb.DestroyWorldRequest(world_name=world))
    assert int(ext["server.worlds"]) == before


def test_fuzz_10000_random_requests_get_valid_replies():
    rng = np.random.default_rng(0)
    c = SERVER.connect()
    stream = c._stream
    world = c.send(pb.CreateWorldRequest(settings=settings(max_cycles=50))).world_name
    dtypes = [np.float32, np.float64, np.int32, np.int64, np.uint8, np.bool_]
    names = [world, "nope", ""]
    try:
        for _ in range(10_000):
            kind = rng.integers(8)
            shape = [int(x) for x in rng.integers(-2, 5, size=rng.integers(0, 4))]
            dt = dtypes[rng.integers(len(dtypes))]
            values: np.ndarray = rng.uniform(-2, 2, size=int(rng.integers(0, 8))).astype(dt)
            t = tu.pack_tensor(values)
            t.shape[:] = shape
            if kind == 0:
                uids = [int(x) for x in rng.integers(0, 25, size=3)]
                payload = {"step": pb.StepRequest(actions={int(rng.integers(3)): t}, requested_observations=uids)}
            elif kind == 1:
                payload = {"reset": pb.ResetRequest(settings={"seed": t})}
            elif kind == 2:
                payload = {"join_world": pb.JoinWorldRequest(world_name=names[rng.integers(3)])}
            elif kind == 3:
                payload = {"leave_world": pb.LeaveWorldRequest()}
            elif kind == 4:
                name = names[rng.integers(3)]
                payload = {"reset_world": pb.ResetWorldRequest(world_name=name, settings={"mask": t})}
            elif kind == 5:
                bad = {"scenario": tu.pack_tensor("nope"), "u_max": t}
                payload = {"create_world": pb.CreateWorldRequest(settings=bad)}
            elif kind == 6:
                action = tu.pack_tensor(rng.uniform(-1, 1, (3, 2)).astype(np.float32))
                payload = {"step": pb.StepRequest(actions={1: action}, requested_observations=[1, 2])}
            else:
                payload = {}
            req = pb.EnvironmentRequest(**payload)
            stream.write(req)
            reply = stream.read()
            assert reply.WhichOneof("payload") is not None
    finally:
        stream.write(pb.EnvironmentRequest(leave_world=pb.LeaveWorldRequest()))
        stream.read()
        c.send(pb.DestroyWorldRequest(world_name=world))
        c.close()
    assert SERVER.server.alive()


class TestDmEnvAdaptor(EnvironmentTestMixin, unittest.TestCase):
    """dm_env's own checks of dm_env_rpc's adaptor over a server world with short episodes."""

    def make_object_under_test(self):
        self._conn = SERVER.connect()
        env, self._world = dm_env_adaptor.create_and_join_world(
            self._conn, create_world_settings={"scenario": "paper_fig1_v0", "max_cycles": 7}, join_world_settings={}
        )
        return env

    def make_action_sequence(self):
        for _ in range(30):  # several truncations at max_cycles = 7
            yield self.make_action()

    def tearDown(self):
        super().tearDown()  # closes the adaptor (LeaveWorld)
        self._conn.send(pb.DestroyWorldRequest(world_name=self._world))
        self._conn.close()

    def test_truncation_is_last_with_discount_one(self):
        env = self.environment
        env.reset()
        steps = [env.step({"action": np.zeros((3, 2), np.float32)}) for _ in range(7)]
        assert steps[-1].last() and steps[-1].discount == 1.0
        assert all(s.mid() for s in steps[:-1])
        assert env.step({"action": np.zeros((3, 2), np.float32)}).first()
        assert "discount" not in env.observation_spec()


def test_reset_world_from_another_connection_interrupts_the_joined_one(joined):
    conn, specs = joined
    obs_uid = next(uid for uid, s in specs.observations.items() if s.name == "obs")
    conn.send(pb.LeaveWorldRequest())  # the fixture's world; this test makes its own
    other = SERVER.connect()
    try:
        name = conn.send(pb.CreateWorldRequest(settings=settings())).world_name
        conn.send(pb.JoinWorldRequest(world_name=name))
        step(conn)  # first step of the sequence
        step(conn, ok_action())
        other.send(pb.ResetWorldRequest(world_name=name, settings={"seed": tu.pack_tensor(5)}))
        assert step(conn, ok_action()).state == pb.INTERRUPTED
        first = step(conn, ok_action(), [obs_uid])
        assert first.state == pb.RUNNING
        local = formation_gym.parallel_env("paper_fig1_v0")
        obs, _ = local.reset(seed=5)
        got = np.array(first.observations[obs_uid].floats.array, np.float32).reshape(3, -1)
        np.testing.assert_array_equal(got, np.stack([obs[a] for a in local.possible_agents]))
        conn.send(pb.LeaveWorldRequest())
        conn.send(pb.DestroyWorldRequest(world_name=name))
    finally:
        other.close()


def _stiff_scenario() -> str:
    """paper_fig1_v0 out of formation with c_f = 1e9 under dopri5 and a small work budget: the
    first residual step fails inside the core (sim.max_rhs_evals), a real SimulationError."""
    sc = json.loads(formation_gym.load_scenario("paper_fig1_v0").to_json())
    sc["gains"]["c_f"] = 1e9
    sc["sim"].update(integrator="dopri5", exact_free_space=False, max_rhs_evals=1000)
    sc["agents"][1]["position"] = [6.0, 13.0]
    return json.dumps(sc)


def test_a_step_that_fails_inside_the_core_is_internal_and_breaks_the_world(conn):
    INTERNAL = grpc.StatusCode.INTERNAL.value[0]
    stiff = _stiff_scenario()
    local = formation_gym.parallel_env(json.loads(stiff), mode="residual")
    local.reset(seed=0)
    with pytest.raises(formation_gym.SimulationError) as want:
        local.step({a: np.zeros(2, np.float32) for a in local.agents})
    world = conn.send(pb.CreateWorldRequest(settings=settings(scenario=stiff, mode="residual", seed=0))).world_name
    conn.send(pb.JoinWorldRequest(world_name=world))
    step(conn)
    message = fails(INTERNAL, step, conn, ok_action())
    assert message == str(want.value)  # the core's own words, "... sim.max_rhs_evals ..."
    assert "sim.max_rhs_evals" in message
    fails(PRECONDITION, step, conn, ok_action(), match="the world is broken by an earlier failure")
    fails(PRECONDITION, step, conn, match="reset it")
    # The server is up: another connection steps a healthy world meanwhile.
    other = SERVER.connect()
    try:
        w2 = other.send(pb.CreateWorldRequest(settings=settings())).world_name
        other.send(pb.JoinWorldRequest(world_name=w2))
        step(other)
        step(other, ok_action())
        other.send(pb.LeaveWorldRequest())
        other.send(pb.DestroyWorldRequest(world_name=w2))
    finally:
        other.close()
    # A reset mends the world (its first step returns the reset's observations).
    conn.send(pb.ResetRequest(settings={"seed": tu.pack_tensor(1)}))
    assert step(conn).state == pb.RUNNING
    conn.send(pb.LeaveWorldRequest())
    conn.send(pb.DestroyWorldRequest(world_name=world))


def test_a_remote_env_whose_step_fails_inside_the_core_raises_the_local_error():
    env = formation_gym.remote.parallel_env(SERVER.address, _stiff_scenario(), mode="residual")
    try:
        env.reset(seed=0)
        with pytest.raises(formation_gym.SimulationError, match="sim.max_rhs_evals"):
            env.step({a: np.zeros(2, np.float32) for a in env.agents})
        with pytest.raises(formation_gym.PreconditionError, match="broken by an earlier failure"):
            env.step({a: np.zeros(2, np.float32) for a in env.agents})
    finally:
        env.close()
