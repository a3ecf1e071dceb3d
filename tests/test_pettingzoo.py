"""The PettingZoo view of CrowdNav: API compliance, seeding, and agreement with the TorchRL env."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test
from tensordict import TensorDict
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.crowd_nav import CrowdNavEnv
from gtfp.envs.pettingzoo import CrowdNavParallelEnv

CONFIG = CrowdNavConfig(human_num=3)


def test_parallel_api_test_without_warnings():
    env = CrowdNavParallelEnv(CONFIG, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports soft failures as warnings
        parallel_api_test(env, num_cycles=120)  # > the 97-step time limit: episodes end inside
    assert env.agents == []


def test_parallel_seed_test_and_full_episode_determinism():
    parallel_seed_test(lambda: CrowdNavParallelEnv(CONFIG), num_cycles=50)

    def episode(seed):
        env = CrowdNavParallelEnv(CONFIG)
        env.action_space("robot").seed(7)
        out = [env.reset(seed=seed)]
        while env.agents:
            out.append(env.step({"robot": env.action_space("robot").sample()}))
        return out

    a, b, c = episode(42), episode(42), episode(43)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_equal(x, y)
    assert not np.array_equal(a[0][0]["human_0"]["self"], c[0][0]["human_0"]["self"])


def test_matches_the_torchrl_env_step_for_step():
    """Driving the robot straight at its goal gives the same states, rewards and end as CrowdNavEnv."""
    env = CrowdNavParallelEnv(CONFIG)
    obs, _ = env.reset(seed=5)
    ref = CrowdNavEnv(CONFIG, num_envs=1, seed=5, compile_step=False)
    state = ref.reset()
    action = torch.tensor([[0.0, 1.0]])
    steps = 0
    while env.agents:
        np.testing.assert_allclose(obs["robot"]["self"][:2], state["robot", "position"][0])
        np.testing.assert_allclose(obs["robot"]["others"][:, :2], state["humans", "position"][0])
        np.testing.assert_allclose(obs["human_1"]["self"][4:6], state["humans", "goal"][0, 1])
        obs, rew, term, trunc, infos = env.step({"robot": action[0].numpy(), "human_0": np.zeros(0)})
        nxt = ref.step(TensorDict({("robot", "action"): action}, [1]))["next"]
        state = nxt
        steps += 1
        assert rew["robot"] == nxt["reward"].item() and rew["human_2"] == 0.0
        assert set(term.values()) == {nxt["terminated"].item()}
        assert set(trunc.values()) == {nxt["truncated"].item()}
        assert infos["human_2"]["event"] == nxt["event"].item() and infos["robot"]["episode_step"] == steps
    assert nxt["done"].item() and infos["robot"]["event"] in (1, 2)  # straight at 1 m/s ends before timeout


def test_each_agent_sees_itself_and_the_others():
    env = CrowdNavParallelEnv(CONFIG)
    obs, _ = env.reset(seed=1)
    for _ in range(3):
        obs, *_ = env.step({"robot": np.array([0.3, 0.8], np.float32)})
    state = env.state()  # [A, 8] full states, robot first
    observable = state[:, [0, 1, 2, 3, 6]]
    for i, agent in enumerate(env.possible_agents):
        np.testing.assert_array_equal(obs[agent]["self"], state[i])
        np.testing.assert_array_equal(obs[agent]["others"], np.delete(observable, i, axis=0))
        assert env.observation_space(agent).contains(obs[agent])
    np.testing.assert_allclose(state[0, 2:4], [0.3, 0.8])  # robot velocity is its last action


def test_bad_actions_and_calls_are_rejected():
    with pytest.raises(ValueError, match="render_mode"):
        CrowdNavParallelEnv(CONFIG, render_mode="human")
    env = CrowdNavParallelEnv(CONFIG)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"robot": [0.0, 1.0]})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="missing the 'robot' action"):
        env.step({})
    with pytest.raises(ValueError, match="2 finite numbers"):
        env.step({"robot": [0.0, 1.0, 2.0]})
    with pytest.raises(ValueError, match=r"humans are driven by ORCA.*\['human_1'\]"):
        env.step({"robot": [0.0, 1.0], "human_1": [1.0, 0.0]})
    with pytest.raises(ValueError, match=r"not alive: \['ghost'\]"):
        env.step({"robot": [0.0, 1.0], "ghost": []})
    while env.agents:
        env.step({"robot": [0.0, -1.0]})  # walk away from the goal until the timeout
    with pytest.raises(RuntimeError, match="no live agents"):
        env.step({"robot": [0.0, 1.0]})


def test_compile_keyword_and_action_space_follow_the_env(monkeypatch):
    monkeypatch.delenv("GTFP_COMPILE")
    assert CrowdNavParallelEnv(CONFIG).env.compiled is CrowdNavEnv(CONFIG).compiled  # the env's "auto"
    assert not CrowdNavParallelEnv(CONFIG, compile_step=False).env.compiled
    assert CrowdNavParallelEnv(CONFIG, compile_step=True).env.compiled
    with pytest.raises(ValueError, match="compile_step must be True, False or 'auto'"):
        CrowdNavParallelEnv(CONFIG, compile_step="sometimes")
    assert CrowdNavParallelEnv(CONFIG).action_space("robot").high.tolist() == [1.0, 1.0]
    free = CrowdNavParallelEnv(CrowdNavConfig(human_num=3, clip_action=False))
    assert np.isinf(free.action_space("robot").high).all()  # applied as given, like the env's Unbounded spec


def test_render_rgb_array():
    env = CrowdNavParallelEnv(CONFIG, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    env.step({"robot": [0.0, 1.0]})
    second = env.render()
    assert first.shape == second.shape == (400, 400, 3) and first.dtype == np.uint8
    assert (first != second).any()
    quiet = CrowdNavParallelEnv(CONFIG)
    quiet.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert quiet.render() is None


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL:UserWarning")
def test_torchrl_pettingzoo_wrapper_round_trip():
    env = PettingZooWrapper(CrowdNavParallelEnv(CONFIG, seed=0), categorical_actions=False)
    assert set(env.group_map) == {"robot", "human"} and len(env.group_map["human"]) == 3
    check_env_specs(env)
    assert env.rollout(4)["next", "robot", "observation", "others"].shape == (4, 1, 3, 5)
