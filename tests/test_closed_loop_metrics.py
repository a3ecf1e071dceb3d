"""The robot's path length and jerk in the closed-loop evaluation: hand-made motions worked out by hand,
and ORCA-robot episodes against their recorded trajectories."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from gtfp.envs import CrowdNavConfig, crowdnav_cases
from gtfp.envs.outcome import SUCCESS, TIMEOUT
from gtfp.eval.closed_loop import evaluate_cases
from gtfp.modules.robot_policies import ORCARobotPolicy

FAR = [(10.0 + 2 * i, 10.0) for i in range(5)]
"""Human spots beyond reach of the robot's course; a human whose goal is its start stands still."""


def _cases(n_envs: int) -> TensorDict:
    """``[n_envs]`` cases with the humans standing still at :data:`FAR`."""
    pos = torch.tensor(FAR, dtype=torch.float64).expand(n_envs, -1, 2).clone()
    return TensorDict({("humans", "position"): pos, ("humans", "goal"): pos.clone()}, [n_envs])


class Velocities(TensorDictModuleBase):
    """Env ``i`` moves at ``velocity[i]`` (``[E, 2]``, within ``v_pref`` so never clipped), reversed at
    odd steps where ``alternate[i]`` (``[E]``)."""

    in_keys = ["episode_step", ("robot", "position")]
    out_keys = [("robot", "action")]

    def __init__(self, velocity: list[tuple[float, float]], alternate: list[bool]):
        super().__init__()
        self.velocity = torch.tensor(velocity, dtype=torch.float64)
        self.alternate = torch.tensor(alternate)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        odd = td["episode_step"].squeeze(-1) % 2 == 1
        sign = torch.where(self.alternate & odd, -1.0, 1.0).unsqueeze(-1)
        td["robot", "action"] = (self.velocity * sign).to(td["robot", "position"].dtype)
        return td


def test_path_length_and_jerk_of_known_motions():
    """Straight at 1 m/s (success in 31 steps), a +-1 m/s shuttle and a diagonal at 0.5 m/s (both time
    out after 97 steps): the shuttle's every sample is ``|v - (-2v) + v| dt / dt^3 = 4 v / dt^2``; the
    straight run's samples stop with its episode, though its sub-env then stands still."""
    cfg = CrowdNavConfig()
    dt = cfg.time_step
    policy = Velocities([(0.0, 1.0), (0.0, 1.0), (0.3, 0.4)], [False, True, False])
    metrics, outcomes, _ = evaluate_cases(policy, _cases(3), config=cfg, dtype=torch.float64)
    assert outcomes["event"].tolist() == [SUCCESS, TIMEOUT, TIMEOUT] and outcomes["steps"].tolist() == [31, 97, 97]
    steps = outcomes["steps"].double()
    speed = torch.tensor([1.0, 1.0, 0.5], dtype=torch.float64)
    torch.testing.assert_close(outcomes["path_length"], speed * dt * steps, atol=1e-6, rtol=0)
    assert outcomes["jerk_steps"].tolist() == [29, 95, 95]
    shuttle = 4 * 1.0 / dt**2
    torch.testing.assert_close(outcomes["jerk_sum"], torch.tensor([0.0, 95 * shuttle, 0.0], dtype=torch.float64),
                               atol=1e-6, rtol=1e-9)
    assert metrics.path_length == pytest.approx(31 * dt, abs=1e-6)  # the successful episode only
    assert metrics.jerk == pytest.approx(95 * shuttle / (29 + 95 + 95), rel=1e-9)


def test_default_precision_gives_the_same_path_and_jerk():
    """In the default float32 state the metrics still come out of float64 sums, close to the exact ones."""
    policy = Velocities([(0.0, 1.0), (0.0, 1.0)], [False, True])
    metrics, outcomes, _ = evaluate_cases(policy, _cases(2))
    assert outcomes["path_length"].dtype == outcomes["jerk_sum"].dtype == torch.float64
    assert outcomes["path_length"].tolist() == pytest.approx([31 * 0.25, 97 * 0.25], abs=1e-6)
    assert metrics.jerk == pytest.approx(95 * 64.0 / (29 + 95), rel=1e-6)


def test_episodes_shorter_than_three_steps_have_no_jerk():
    """Reaching the goal in 1 and 2 steps leaves fewer than 3 differences: no jerk samples, NaN jerk."""
    cfg = CrowdNavConfig(robot_start=(0.0, 3.5))
    metrics, outcomes, _ = evaluate_cases(Velocities([(0.0, 1.0), (0.0, 0.5)], [False, False]), _cases(2),
                                          config=cfg, dtype=torch.float64)
    assert outcomes["steps"].tolist() == [1, 2] and outcomes["jerk_steps"].tolist() == [0, 0]
    assert outcomes["path_length"].tolist() == pytest.approx([0.25, 0.25], abs=1e-9)
    assert metrics.success_rate == 1.0 and metrics.path_length == pytest.approx(0.25, abs=1e-9)
    assert math.isnan(metrics.jerk) and metrics.to_json()["jerk"] is None


def test_path_length_and_jerk_match_the_recorded_trajectories():
    """On CrowdNav test cases with the ORCA robot (episodes of different lengths and outcomes), the
    accumulated outcomes equal the metrics of each episode's recorded positions up to its final step."""
    cases = crowdnav_cases("circle_crossing", "test", 4)
    _, outcomes, rollout = evaluate_cases(ORCARobotPolicy(), cases, dtype=torch.float64, record=True)
    dt = CrowdNavConfig().time_step
    assert len(set(outcomes["steps"].tolist())) > 1
    for k, steps in enumerate(outcomes["steps"].tolist()):
        p = torch.cat([rollout[k, :1]["robot", "position"], rollout[k, :steps]["next", "robot", "position"]])
        assert outcomes["path_length"][k].item() == pytest.approx(p.diff(dim=0).norm(dim=-1).sum().item(), abs=1e-9)
        jerk = p.diff(n=3, dim=0).norm(dim=-1) / dt**3
        assert outcomes["jerk_steps"][k].item() == steps - 2 == len(jerk)
        assert outcomes["jerk_sum"][k].item() == pytest.approx(jerk.sum().item(), rel=1e-9)
