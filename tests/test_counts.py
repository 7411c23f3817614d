"""Counts and sizes that must be positive are refused where they are read, by name, through the
binding (the core's own checks: rust/core/tests/validation.rs)."""

import json

import numpy as np
import pytest

import formation_gym as fg
from formation_gym.envs import formation_v0
from formation_gym.errors import OptionsError, ScenarioError


@pytest.mark.parametrize("key", ["max_rhs_evals", "substeps", "max_events"])
def test_a_zero_count_in_a_scenario_sim_section_is_a_scenario_error_at_load(key):
    with pytest.raises(ScenarioError, match=f"sim.{key}: must be .*got 0"):
        fg.load_scenario({**json.loads(fg.load_scenario("paper_fig1_v0").to_json()), "sim": {key: 0}})
    # The same through simulate's overrides: refused before the first step.
    with pytest.raises(ScenarioError, match=f"sim.{key}"):
        fg.simulate("paper_fig1_v0", sim={key: 0})


@pytest.mark.parametrize("key", ["max_rhs_evals", "substeps", "max_events"])
def test_a_zero_count_in_a_family_sim_section_is_a_scenario_error_at_load(key):
    fam = json.loads(fg.load_family("random_large_v0").to_json())
    fam["sim"][key] = 0
    with pytest.raises(ScenarioError, match=f"sim.{key}: must be .*got 0"):
        fg.load_family(fam)


@pytest.mark.parametrize(("option", "value"), [("action_repeat", 0), ("max_cycles", 0), ("controlled", [])])
def test_a_zero_count_in_the_env_options_is_an_options_error(option, value):
    with pytest.raises(OptionsError, match=f"options.{option}"):
        formation_v0.parallel_env(**{option: value})


def test_a_batch_of_zero_envs_is_refused_and_zero_threads_means_all_cores():
    with pytest.raises(OptionsError, match="num_envs: must be >= 1, got 0"):
        fg.BatchEnv("paper_fig1_v0", num_envs=0)
    env = fg.BatchEnv("paper_fig1_v0", num_envs=2, num_threads=0)
    env.reset(seed=0)
    obs, *_ = env.step(np.zeros((2, 3, 2)))
    assert np.isfinite(obs).all()
