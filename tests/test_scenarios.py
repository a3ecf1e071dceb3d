"""The stress suite: fixed reproducible cases, CrowdNav kept bit for bit, and each scenario's event happens."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from gtfp.envs import CrowdNavConfig, CrowdNavEnv, crowdnav_cases
from gtfp.envs.scenarios import STRESS_SCENARIOS, scenario_cases, scenario_config
from gtfp.eval.closed_loop import evaluate_cases
from gtfp.modules.robot_policies import LinearRobotPolicy


@pytest.mark.parametrize("name", STRESS_SCENARIOS)
def test_cases_are_fixed_and_seeded_like_crowdnavs(name):
    config = scenario_config(name)
    val, again = scenario_cases(name, "val", 20, config=config), scenario_cases(name, "val", 20, config=config)
    assert (val == again).all() and val.get("seed").tolist() == list(range(20))
    test = scenario_cases(name, "test", config=config)
    assert test.batch_size[0] == 500 and test.get("seed")[0] == 1000
    assert not torch.equal(val.get(("humans", "position")), test[:20].get(("humans", "position")))
    assert val.get(("humans", "position")).shape[1] == config.human_num == (10 if name == "dense" else 5)


def test_randomized_draws_crowdnavs_attributes():
    cases = scenario_cases("randomized", "test", 50)
    radius, v_pref = cases.get(("humans", "radius")), cases.get(("humans", "v_pref"))
    assert 0.3 <= radius.min() < radius.max() <= 0.5 and 0.5 <= v_pref.min() < v_pref.max() <= 1.5


def _rollout(env, cases, policy, steps=60):
    td, frames = env.reset(cases=cases), []
    for _ in range(steps):
        td = env.step(policy(td))
        frames.append(td["next"].clone())
        td = td["next"]
    return torch.stack(frames, 1)


def test_a_scripted_env_without_a_script_is_crowdnav_bit_for_bit():
    cases = crowdnav_cases("circle_crossing", "test", 6)
    plain = _rollout(CrowdNavEnv(num_envs=6, seed=0), cases, LinearRobotPolicy())
    scripted = _rollout(CrowdNavEnv(num_envs=6, seed=0, scripted=True), cases, LinearRobotPolicy())
    for key in plain.keys(True, True):
        assert torch.equal(plain[key], scripted[key]), key
    assert not scripted["script", "switched"].any()


def test_the_distracted_human_stands_then_walks_straight_across_and_the_others_avoid():
    config = scenario_config("distracted")
    cases = scenario_cases("distracted", "test", 8, config=config)
    still = TensorDictModule(lambda p: torch.zeros_like(p), in_keys=[("robot", "position")], out_keys=[("robot", "action")])
    _, _, rollout = evaluate_cases(still, cases, config=config, record=True)
    velocity = rollout["next", "humans", "velocity"][:, :, 0]  # [E, T, 2], human 0
    switched = rollout["next", "script", "switched"].squeeze(-1)
    assert switched[:, -1].all() and (rollout["next", "script", "switcher"][:, -1] == 0).all()  # every event fired
    for k in range(8):
        t = int(switched[k].float().argmax())
        assert velocity[k, :t].abs().max() == 0  # standing, absorbed, until it walks off
        walking = velocity[k, t + 1:t + 6]  # then one straight line, at one speed
        torch.testing.assert_close(walking, walking[:1].expand_as(walking))
        assert 0 < walking[0].norm() <= 1.5 + 1e-5
    others = rollout["next", "humans", "velocity"][:, :, 1:]  # ORCA humans turn as they avoid
    assert (others[:, 1:] - others[:, :-1]).abs().max() > 1e-3


def test_every_goal_change_fires_and_the_human_cuts_across_the_robots_path():
    config = scenario_config("goal_change")
    cases = scenario_cases("goal_change", "val", 40, config=config)
    still = TensorDictModule(lambda p: torch.zeros_like(p), in_keys=[("robot", "position")], out_keys=[("robot", "action")])
    _, outcomes, rollout = evaluate_cases(still, cases, config=config, record=True)  # nobody walks into a still robot
    window_end = cases.get(("script", "switch_window"))[:, 1]
    lasted = (outcomes["steps"] * config.time_step >= window_end) | (outcomes["event"] == 3)
    assert lasted.float().mean() > 0.8
    switched = rollout["next", "script", "switched"].squeeze(-1).any(-1)
    assert switched[lasted].all(), "a goal switch did not fire before its window closed"
    for k in switched.nonzero().squeeze(-1).tolist():
        t = int(rollout["next", "script", "switched"][k].squeeze(-1).float().argmax())
        who = int(rollout["next", "script", "switcher"][k, t])
        before, after = rollout["humans", "goal"][k, t, who], rollout["next", "humans", "goal"][k, t, who]
        robot = rollout["next", "robot", "position"][k, t]
        assert not torch.equal(before, after)
        # the new path passes within lead of the robot's straight way ahead: a crossing, not a detour away
        lead = cases.get(("script", "switch_lead"))[k].item()
        start = rollout["next", "humans", "position"][k, t, who]
        path = after - start
        aim = robot + lead * (torch.tensor(config.robot_goal) - robot) / (torch.tensor(config.robot_goal) - robot).norm()
        closest = start + path * ((aim - start) @ path / (path @ path)).clamp(0, 1)
        assert (closest - aim).norm() < 1e-3


def test_bad_scripts_are_refused_by_key():
    cases = scenario_cases("goal_change", "val", 2)
    env = CrowdNavEnv(num_envs=2, seed=0, scripted=True)
    broken = cases.clone()
    broken["script"] = TensorDict({"attentive": torch.ones(2, 5, dtype=torch.bool)}, batch_size=[2])
    with pytest.raises(ValueError, match=r"cases has a 'script' without \('script', 'switch_human'\)"):
        env.reset(cases=broken)
    broken = cases.clone()
    broken["script", "switch_human"] = torch.tensor([7, 0])
    with pytest.raises(ValueError, match="switch_human"):
        env.reset(cases=broken)
    with pytest.raises(ValueError, match="unknown stress scenario 'fog'"):
        scenario_cases("fog")
    with pytest.raises(ValueError, match="use scenario_config"):
        scenario_cases("dense", config=CrowdNavConfig())
