"""The batched env: alignment with single envs, autoreset, masks, threads, the VectorEnv."""

import gymnasium as gym
import numpy as np
import pytest

import formation_gym as fg
from formation_gym import ActionError
from formation_gym.envs import formation_v0

OPTS = dict(reset_noise=0.2, max_cycles=60, shield="cbf")


def test_batch_equals_single_envs_bit_for_bit_over_1000_steps_with_autoresets():
    B, steps = 6, 1000
    batch = fg.BatchEnv("paper_fig2_v0", B, num_threads=2, **OPTS)
    singles = [formation_v0.parallel_env("paper_fig2_v0", **OPTS) for _ in range(B)]
    obs, infos = batch.reset(seed=100)
    sobs = [e.reset(seed=100 + b)[0] for b, e in enumerate(singles)]
    for b in range(B):
        assert obs[b].tobytes() == np.stack(list(sobs[b].values())).tobytes()
    rng = np.random.default_rng(0)
    done = [False] * B
    resets = 0
    for t in range(steps):
        a = rng.uniform(-1.5, 1.5, (B, 3, 2))
        obs, rew, term, trunc, infos = batch.step(a)
        for b, e in enumerate(singles):
            if done[b]:  # NEXT_STEP: this step resets env b
                o, i = e.reset()
                r = {ag: 0.0 for ag in e.possible_agents}
                te = tr = False
                done[b] = False
                resets += 1
            else:
                o, r, te_d, tr_d, i = e.step({ag: a[b, k] for k, ag in enumerate(e.agents)})
                te, tr = te_d["agent_0"], tr_d["agent_0"]
                done[b] = te or tr
            assert obs[b].tobytes() == np.stack(list(o.values())).tobytes(), (t, b)
            assert rew[b].tolist() == [r[ag] for ag in e.possible_agents], (t, b)
            assert (term[b], trunc[b]) == (te, tr), (t, b)
            ref = np.stack([i[ag]["reference_action"] for ag in e.possible_agents])
            assert infos["reference_action"][b].tobytes() == ref.tobytes()
            assert infos["cost"][b].tolist() == [i[ag]["cost"] for ag in e.possible_agents]
    assert resets >= 5 * B, f"only {resets} autoresets"


def _rollout(threads, B=16, steps=150):
    env = fg.BatchEnv("paper_fig1_v0", B, num_threads=threads, **OPTS)
    env.reset(seed=3)
    rng = np.random.default_rng(1)
    out = []
    for _ in range(steps):
        obs, rew, term, trunc, infos = env.step(rng.uniform(-1, 1, (B, 3, 2)))
        out.append((obs.copy(), rew.copy(), term.copy(), infos["state"].copy()))
    return out


def test_results_do_not_depend_on_the_thread_count():
    a, b = _rollout(1), _rollout(2)
    assert all(x.tobytes() == y.tobytes() for s, t in zip(a, b) for x, y in zip(s, t))


def test_reset_by_mask_resets_only_those_envs():
    env = fg.BatchEnv("paper_fig1_v0", 4, mode="residual")
    obs0, _ = env.reset(seed=0)
    obs0 = obs0.copy()
    for _ in range(10):
        env.step(np.zeros((4, 3, 2)))
    moved = env.obs.copy()
    obs, _ = env.reset(mask=[True, False, True, False])
    np.testing.assert_array_equal(obs[[0, 2]], obs0[[0, 2]])
    np.testing.assert_array_equal(obs[[1, 3]], moved[[1, 3]])


def test_outputs_are_zero_copy_views_of_core_buffers():
    env = fg.BatchEnv("paper_fig1_v0", 2)
    o1, _ = env.reset()
    o2, *_ = env.step(np.zeros((2, 3, 2)))
    assert o1 is o2 and o1.dtype == np.float32 and o1.flags.c_contiguous


def test_batch_bad_actions():
    env = fg.BatchEnv("paper_fig1_v0", 3)
    env.reset()
    with pytest.raises(ActionError, match=r"expected shape \(3, 3, 2\)"):
        env.step(np.zeros((3, 2)))
    a = np.zeros((3, 3, 2))
    a[2, 1, 0] = np.nan
    with pytest.raises(ActionError, match="env 2, agent_1: action must be finite"):
        env.step(a)
    with pytest.raises(fg.OptionsError, match="num_envs: must be >= 1, got 0"):
        fg.BatchEnv("paper_fig1_v0", 0)


def test_sizes_are_checked_before_anything_is_allocated():
    # Each of these aborted the interpreter or raised a bare OverflowError before.
    with pytest.raises(fg.LimitError, match="num_envs: 100000000 envs x 3 robots is over the limit"):
        fg.BatchEnv("paper_fig1_v0", 10**8)
    with pytest.raises(fg.LimitError, match="num_envs"):
        fg.BatchEnv("paper_fig1_v0", 2**62)
    with pytest.raises(fg.OptionsError, match=r"num_envs: must be an integer in \[0, 2\*\*64\), got -1"):
        fg.BatchEnv("paper_fig1_v0", -1)
    with pytest.raises(fg.OptionsError, match="num_threads: must be an integer"):
        fg.BatchEnv("paper_fig1_v0", 2, num_threads=-1)
    with pytest.raises(fg.LimitError, match="num_threads: must be <= 256"):
        fg.BatchEnv("paper_fig1_v0", 2, num_threads=10**6)
    env = fg.BatchEnv("paper_fig1_v0", 2)
    with pytest.raises(fg.OptionsError, match="seed"):
        env.reset(seed=2**64 - 1)  # env 1 would get 2**64
    with pytest.raises(fg.OptionsError, match="seed"):
        env.reset(seed=-1)
    par = fg.parallel_env("paper_fig1_v0")
    with pytest.raises(fg.OptionsError, match=r"seed: must be an integer in \[0, 2\*\*64\), got -1"):
        par.reset(seed=-1)
    with pytest.raises(fg.OptionsError, match="seed"):
        fg.sample_scenario("random_sparse_v0", 2**64)


def test_disabled_autoreset_refuses_to_step_an_ended_env():
    env = fg.BatchEnv("paper_fig1_v0", 2, autoreset="disabled", max_cycles=2)
    env.reset()
    for _ in range(2):
        env.step(np.zeros((2, 3, 2)))
    with pytest.raises(fg.PreconditionError, match="env 0: its episode has ended; reset it first"):
        env.step(np.zeros((2, 3, 2)))


def test_vector_env_from_make_vec_follows_the_vector_api():
    B = 5
    v = gym.make_vec(
        "formation_gym/Formation-v0",
        num_envs=B,
        vectorization_mode="vector_entry_point",
        scenario="paper_fig2_v0",
        max_cycles=7,
    )
    assert isinstance(v.unwrapped, fg.FormationVectorEnv)
    assert v.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    obs, info = v.reset(seed=42)
    assert obs.shape == (B, *v.single_observation_space.shape) and obs.dtype == np.float32
    assert obs in v.observation_space
    obs2, _ = v.reset(seed=42)
    np.testing.assert_array_equal(obs, obs2)
    v.action_space.seed(0)
    for _ in range(7):
        obs, rew, term, trunc, info = v.step(v.action_space.sample())
        assert obs in v.observation_space and rew.shape == (B,) and rew.dtype == np.float64
        assert term.dtype == np.bool_ and trunc.dtype == np.bool_
    assert trunc.all()
    # NEXT_STEP: the step after the end returns the reset observation with reward 0.
    obs, rew, term, trunc, info = v.step(v.action_space.sample())
    np.testing.assert_array_equal(obs, obs2)
    assert (rew == 0).all() and not term.any() and not trunc.any()
    v.close()


def test_vector_env_equals_single_env_sequence():
    v = fg.FormationVectorEnv(2, "paper_fig1_v0", max_cycles=30, reset_noise=0.1)
    s = fg.make_single("paper_fig1_v0", max_cycles=30, reset_noise=0.1)
    ov, _ = v.reset(seed=[5, 9])
    os_, _ = s.reset(seed=9)
    np.testing.assert_array_equal(ov[1], os_)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, (2, 6)).astype(np.float32)
        ov, rv, *_ = v.step(a)
        os_, rs, *_ = s.step(a[1])
        np.testing.assert_array_equal(ov[1], os_)
        assert rv[1] == rs


def test_two_threads_sharing_one_env_wait_for_each_other():
    import threading

    from formation_gym import _core

    env = _core.Env(fg.load_scenario("paper_fig1_v0"), {"max_cycles": 10_000})
    batch = fg.BatchEnv("paper_fig1_v0", 8, max_cycles=10_000)
    errors = []

    def work():
        try:
            for _ in range(200):
                env.step(np.zeros((3, 2)))
                batch.step(np.zeros((8, 3, 2)))
        except Exception as e:  # any failure of a thread fails the test below
            errors.append(e)

    threads = [threading.Thread(target=work) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []  # never RuntimeError: Already borrowed
    assert env.cycles == 400


def test_ctrl_c_stops_a_long_batch_step_within_a_bounded_time():
    import os
    import signal
    import threading
    import time

    # Stiff gains under dopri5 (the law drives every robot in residual mode): one batch step
    # takes about 5 s on this 2-core machine.
    sc = fg.load_scenario("paper_fig1_v0").to_dict()
    sc["sim"] = {"integrator": "dopri5"}
    sc["gains"]["c_f"] = 3e5
    env = fg.BatchEnv(sc, 4096, max_cycles=100, mode="residual")
    env.reset(seed=0)
    threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        env.step(np.zeros((4096, 3, 2)))
    assert time.monotonic() - t0 < 1.5
    with pytest.raises(fg.PreconditionError, match="cancelled part way"):
        env.step(np.zeros((4096, 3, 2)))
    env.reset(seed=0, mask=np.arange(4096) < 10)  # a partial reset does not clear it
    with pytest.raises(fg.PreconditionError):
        env.step(np.zeros((4096, 3, 2)))


def test_pipelined_steps_equal_synchronous_steps_bit_for_bit():
    B = 9
    sync = fg.BatchEnv("paper_fig2_v0", B, num_threads=2, **OPTS)
    piped = fg.BatchEnv("paper_fig2_v0", B, num_threads=2, **OPTS)
    sync.reset(seed=4)
    piped.reset(seed=4)
    rng = np.random.default_rng(2)
    for t in range(200):
        a = rng.uniform(-1.5, 1.5, (B, 3, 2))
        want = sync.step(a)
        if t % 3:
            piped.step_async(a)
            got = piped.step_wait()
        else:
            got = piped.step(a)
        for x, y in zip(got[:4], want[:4]):
            assert x.tobytes() == y.tobytes(), t
        for k, v in sync.outputs.items():
            assert piped.outputs[k].tobytes() == v.tobytes(), (t, k)
        if t == 100:
            m = rng.random(B) < 0.5
            sync.reset(seed=list(range(B)), mask=m)
            piped.reset(seed=list(range(B)), mask=m)


def test_outputs_hold_the_previous_step_until_step_wait_and_misuse_is_a_precondition_error():
    env = fg.BatchEnv("paper_fig1_v0", 64, **OPTS)
    env.reset(seed=0)
    env.step(np.full((64, 3, 2), 0.3))
    before = {k: v.copy() for k, v in env.outputs.items()}
    with pytest.raises(fg.PreconditionError, match="no step in flight"):
        env.step_wait()
    assert not env.in_flight
    env.step_async(np.full((64, 3, 2), -0.3))
    assert env.in_flight
    for k, v in env.outputs.items():
        assert np.array_equal(v, before[k]), k  # untouched while the step runs (and after it ends)
    for call in (lambda: env.step(np.zeros((64, 3, 2))), lambda: env.step_async(np.zeros((64, 3, 2))), env.reset):
        with pytest.raises(fg.PreconditionError, match="a step is in flight"):
            call()
    obs, *_ = env.step_wait()
    assert not env.in_flight
    assert obs is env.outputs["obs"] and not np.array_equal(obs, before["obs"])
    with pytest.raises(fg.PreconditionError, match="no step in flight"):
        env.step_wait()
    # Bad actions are refused before anything starts.
    with pytest.raises(ActionError):
        env.step_async(np.zeros((64, 3, 3)))
    bad = np.zeros((64, 3, 2))
    bad[5, 1, 1] = np.inf
    with pytest.raises(ActionError, match="env 5, agent_1"):
        env.step_async(bad)
        env.step_wait()
    env.step(np.zeros((64, 3, 2)))
