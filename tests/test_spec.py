"""The core's spec is the only source of every face's spaces, and every face returns the one
output schema."""

from __future__ import annotations

import os

import numpy as np
import pytest

import formation_gym as fg
from formation_gym import _core
from formation_gym import spec as fspec
from formation_gym.envs import formation_v0

PKG = os.path.dirname(fg.__file__)


def _sources():
    """Both paper scenarios, the fixed-shape family, and a layout of every other family."""
    out = [("paper_fig1_v0", "paper_fig1_v0"), ("paper_fig2_v0", "paper_fig2_v0")]
    for name in fg.family_names():
        try:
            fg.parallel_env(name)
            out.append((name, name))
        except fg.ScenarioError:
            out.append((name, fg.sample_scenario(name, 1)))
    return out


SOURCES = _sources()


@pytest.mark.parametrize("name,source", SOURCES, ids=[n for n, _ in SOURCES])
@pytest.mark.parametrize("observation", ["local", "global"])
def test_every_space_of_every_face_comes_from_the_spec(name, source, observation):
    par = fg.parallel_env(source, observation=observation, shield="cbf", mode="residual")
    spec = par.spec
    k, dim = len(spec["agents"]), spec["observation"]["shape"][0]
    # The observation blocks tile the observation, in order.
    end = 0
    for b in spec["obs_blocks"]:
        assert b["offset"] == end, b
        end += b["slots"] * sum(w for _, w in b["slot"])
    assert end == dim
    # PettingZoo.
    obs, infos = par.reset(seed=4)
    assert par.possible_agents == spec["agents"]
    for a in par.agents:
        assert par.observation_space(a) == fspec.box(spec["observation"])
        assert par.action_space(a) == fspec.box(spec["action"])
        assert par.observation_space(a).contains(obs[a]), a
        assert sorted(infos[a]) == sorted(fspec.agent_info_keys(spec))
    assert par.state_space == fspec.box(spec["state"]) and par.state_space.contains(par.state())
    # The zeta block is the agent's own zeta in the state (p (2N) first, then zeta (2N)).
    n = spec["num_robots"]
    z = spec["obs_blocks"][0]
    assert z["name"] == "zeta"
    for kk, i in enumerate(spec["controlled"]):
        np.testing.assert_array_equal(
            obs[spec["agents"][kk]][z["offset"] : z["offset"] + 2], par.state()[2 * n + 2 * i : 2 * n + 2 * i + 2]
        )
    # The batch: every output has the spec's shape with a leading B, and the spec's dtype.
    b = fg.BatchEnv(source, 3, observation=observation, shield="cbf", mode="residual")
    assert b.spec == spec
    b.reset(seed=4)
    b.step(np.zeros((3, k, 2)))
    for o in spec["outputs"]:
        arr = b.outputs[o["name"]]
        assert arr.shape == (3, *o["shape"]), o["name"]
        assert arr.dtype == np.dtype(o["dtype"]), o["name"]
        assert np.isfinite(arr.astype(float)).all(), o["name"]
        if o["low"] is not None:
            assert (arr >= o["low"]).all() and (arr <= o["high"]).all(), o["name"]
    # Gymnasium's centralised faces.
    if k == n:
        s = fg.make_single(source, observation=observation)
        assert s.observation_space == fspec.box(spec["state"])
        assert s.action_space.shape == (2 * n,) and s.action_space == fspec.box(spec["action"], shape=(2 * n,))
        v = fg.FormationVectorEnv(2, source, observation=observation)
        assert v.single_observation_space == s.observation_space
        assert v.single_action_space == s.action_space
        ov, iv = v.reset(seed=0)
        assert v.observation_space.contains(ov)
        assert iv["is_success"].shape == (2,)


def test_no_observation_size_or_bound_is_written_in_python():
    faces = ("envs/formation_v0.py", "batch.py", "single.py", "spec.py", "bench/episodes.py")
    for root, _, files in os.walk(PKG):
        for f in files:
            if f.endswith(".py"):
                with open(os.path.join(root, f), encoding="utf-8") as fh:
                    text = fh.read()
                rel = os.path.relpath(os.path.join(root, f), PKG)
                if rel in faces:
                    for needle in ("OBS_BOUND", "spaces.Box(-", "np.float32)", 'f"agent_{'):
                        assert needle not in text, f"{rel} contains {needle!r}"


def _compare(batch_val, par_val, what):
    np.testing.assert_array_equal(np.asarray(batch_val), np.asarray(par_val), err_msg=what)


@pytest.mark.parametrize(
    "source,opts",
    [
        ("paper_fig1_v0", dict(shield="cbf", mode="residual", reset_noise=0.3, max_cycles=90)),
        ("paper_fig2_v0", dict(shield="paper", reset_noise=0.2, max_cycles=70, controlled=[0, 2])),
        ("random_n4_v0", dict(shield="none", max_cycles=60, terminate_on_collision=True)),
    ],
)
def test_batch_env_equals_parallel_envs_over_400_steps_with_autoresets(source, opts):
    B = 3
    batch = fg.BatchEnv(source, B, **opts)
    pars = [fg.parallel_env(source, **opts) for _ in range(B)]
    spec = batch.spec
    k = len(spec["agents"])
    bobs, binfos = batch.reset(seed=10)
    for j, p in enumerate(pars):
        obs, infos = p.reset(seed=10 + j)
        for kk, a in enumerate(p.possible_agents):
            _compare(bobs[j, kk], obs[a], "reset obs")
    rng = np.random.default_rng(1)
    ends = 0
    # 400 steps: at least 4 episode ends per env at these max_cycles (the 1,000-step run of
    # every output against single envs is tests/test_batch.py's).
    for step in range(400):
        act = rng.uniform(-1.2, 1.2, (B, k, 2))
        bobs, brew, bterm, btrunc, binfos = batch.step(act)
        for j, p in enumerate(pars):
            if not p.agents:  # NEXT_STEP: this step resets env j (its actions ignored)
                obs, infos = p.reset()
                rew = {a: 0.0 for a in p.possible_agents}
                term = trunc = {a: False for a in p.possible_agents}
                ends += 1
            else:
                obs, rew, term, trunc, infos = p.step({a: act[j, kk] for kk, a in enumerate(p.agents)})
            for kk, a in enumerate(p.possible_agents):
                where = f"step {step} env {j} {a}"
                _compare(bobs[j, kk], obs[a], where + " obs")
                assert brew[j, kk] == rew[a], where
                assert bterm[j] == term[a] and btrunc[j] == trunc[a], where
                for key in fspec.agent_info_keys(spec):
                    if key.startswith("reward/"):
                        col = spec["reward_terms"].index(key.split("/", 1)[1])
                        bv = binfos["reward_terms"][j, kk, col]
                    elif next(o for o in spec["outputs"] if o["name"] == key)["per_agent"]:
                        bv = binfos[key][j, kk]
                    else:
                        bv = binfos[key][j]
                    _compare(np.asarray(bv, dtype=float), np.asarray(infos[a][key], dtype=float), f"{where} {key}")
            _compare(binfos["state"][j], p.state(), f"step {step} env {j} state")
            _compare(binfos["positions"][j], p.positions(), f"step {step} env {j} positions")
    assert ends >= 4 * B, f"only {ends} episode ends"


def test_the_ending_step_reports_the_episode():
    env = fg.parallel_env("paper_fig1_v0", max_cycles=25)
    env.reset(seed=0)
    total = {a: 0.0 for a in env.agents}
    while env.agents:
        _, rew, _, trunc, infos = env.step({a: np.zeros(2) for a in env.agents})
        for a in rew:
            total[a] += rew[a]
        if env.agents:
            assert infos["agent_0"]["episode_length"] == 0.0
    for a, r in total.items():
        assert infos[a]["episode_length"] == 25.0
        assert infos[a]["episode_return"] == pytest.approx(r, rel=1e-12)
    assert infos["agent_0"]["episode_centroid_error"] > 0


def test_shield_correction_is_zero_without_a_shield_and_measures_the_cbf_filter():
    free = fg.BatchEnv("paper_fig1_v0", 2)
    free.reset(seed=0)
    _, _, _, _, inf = free.step(np.ones((2, 3, 2)))
    assert (inf["shield_correction"] == 0).all()
    cbf = fg.BatchEnv("paper_fig1_v0", 2, shield="cbf", max_cycles=400)
    cbf.reset(seed=0)
    seen = 0.0
    for _ in range(300):  # full speed at the first obstacle's centre: the filter must act
        p = cbf.outputs["positions"][:, :, :].copy()
        d = np.array([4.0, 7.0]) - p
        a = d / np.linalg.norm(d, axis=-1, keepdims=True)
        _, _, _, _, inf = cbf.step(a)
        seen = max(seen, float(inf["shield_correction"].max()))
        assert (inf["clearance"] >= 0.1 - 1e-9).all()
    assert seen > 0.1


def test_env_spec_of_the_core_is_the_batch_spec():
    sc = fg.load_scenario("paper_fig1_v0")
    assert _core.Env(sc).spec() == _core.BatchEnv(sc, 2).spec()
    assert formation_v0.parallel_env("paper_fig1_v0").spec == _core.Env(sc).spec()
