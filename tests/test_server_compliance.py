"""dm_env_rpc's own compliance suite against formation-server (the standalone binary).

All five classes against a single-env world (40 tests), and Step and Reset against a
batched world of 4 envs (21 tests). A subclass that misses an abstract property is silently
not collected, so a test counts the collected ids.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("dm_env_rpc")
from dm_env_rpc.v1 import compliance  # noqa: E402
from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb  # noqa: E402
from dm_env_rpc.v1 import tensor_utils as tu  # noqa: E402

from test_server_support import SERVER  # noqa: E402

SINGLE = {"scenario": tu.pack_tensor("paper_fig1_v0")}
BATCHED = {"scenario": tu.pack_tensor("paper_fig1_v0"), "num_envs": tu.pack_tensor(4), "num_threads": tu.pack_tensor(1)}


class _World:
    """A fresh connection and world for each test; `settings` says which world."""

    settings = SINGLE

    def setUp(self):
        self._conn = SERVER.connect()
        self._world = self._conn.send(pb.CreateWorldRequest(settings=self.settings)).world_name
        super().setUp()

    def tearDown(self):
        super().tearDown()  # JoinLeaveWorld sends LeaveWorld here
        try:
            self._conn.send(pb.LeaveWorldRequest())
            self._conn.send(pb.DestroyWorldRequest(world_name=self._world))
        finally:
            self._conn.close()

    @property
    def connection(self):
        return self._conn

    @property
    def world_name(self):
        return self._world


class _Joined(_World):
    def setUp(self):
        super().setUp()
        self._specs = self._conn.send(pb.JoinWorldRequest(world_name=self._world)).specs

    @property
    def specs(self):
        return self._specs

    @property
    def required_actions(self):
        return {uid: tu.pack_tensor(np.zeros(spec.shape, np.float32)) for uid, spec in self._specs.actions.items()}


class TestCreateDestroyWorld(compliance.CreateDestroyWorld):
    def setUp(self):
        self._conn = SERVER.connect()
        super().setUp()

    def tearDown(self):
        super().tearDown()
        self._conn.close()

    @property
    def connection(self):
        return self._conn

    @property
    def required_world_settings(self):
        return SINGLE

    @property
    def invalid_world_settings(self):
        return {
            "no_such_setting": tu.pack_tensor(1),
            "u_max": tu.pack_tensor(-1.0),
            "mode": tu.pack_tensor("sideways"),
            "num_envs": tu.pack_tensor(0),
            "seed": tu.pack_tensor("zero"),
            "autoreset": tu.pack_tensor("next_step"),  # only for a batched world
        }

    @property
    def has_multiple_world_support(self):
        return True


class TestJoinLeaveWorld(_World, compliance.JoinLeaveWorld):
    @property
    def invalid_join_settings(self):
        return {"no_such_setting": tu.pack_tensor(1)}


class TestReset(_World, compliance.Reset):
    def join_world(self):
        return self._conn.send(pb.JoinWorldRequest(world_name=self._world)).specs

    @property
    def required_reset_settings(self):
        return {"seed": tu.pack_tensor(3)}


class TestResetWorld(_World, compliance.ResetWorld):
    @property
    def required_reset_world_settings(self):
        return {"seed": tu.pack_tensor(3)}


class TestStep(_Joined, compliance.Step):
    pass


class TestResetBatched(TestReset):
    settings = BATCHED


class TestStepBatched(TestStep):
    settings = BATCHED


def test_all_61_compliance_tests_are_collected():
    # A subclass missing an abstract property is collected as nothing, silently.
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", __file__],
        capture_output=True,
        text=True,
        cwd=os.path.dirname(__file__),
        timeout=120,
    ).stdout
    ids = [line for line in out.splitlines() if "::Test" in line]
    per_class = {}
    for i in ids:
        cls = i.split("::")[1]
        per_class[cls] = per_class.get(cls, 0) + 1
    assert per_class == {
        "TestCreateDestroyWorld": 5,
        "TestJoinLeaveWorld": 11,
        "TestReset": 3,
        "TestResetWorld": 3,
        "TestStep": 18,
        "TestResetBatched": 3,
        "TestStepBatched": 18,
    }, out
    assert len(ids) == 61
