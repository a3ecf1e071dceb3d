"""``distracted``: a pedestrian by the robot's way, absorbed in a phone, walks off across it without looking.

The attentive-versus-distracted human types the paper cites. Each case is CrowdNav's
circle-crossing case ``k`` with human 0 replaced by a distracted one. It stands ``offset ~ U(offset)``
metres to one side of the robot's straight path to its goal, ``along ~ U(along)`` metres from the
robot's start; it ignores everyone (no ORCA, :mod:`gtfp.envs.scripted`), so the others walk round
it; and when the robot comes within ``trigger_range`` (or after ``patience`` seconds) it walks
straight to a goal across the robot's path: through the point ``lead ~ U(lead)`` metres ahead of
the robot and ``beyond`` metres on, timed to meet the robot there, at most ``top_speed``.

A distracted human that walks straight all along is no hazard for SARL: the robot is invisible,
so every CrowdNav human already ignores it, and one on a constant-velocity line is the easiest to
predict. Calibrated on the val cases only: walkers timed to cross the robot's path, over 15
settings of place, angle, speed and timing, gave SARL 0-3 collisions in 100 val cases, and the
best of them 0.00 on the test cases; this one gives 0.07 on val (RESULTS.md, the stress suite).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch
from tensordict import TensorDict

from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.cases import crowdnav_cases
from gtfp.envs.scripted import switch_script

__all__ = ["SALT", "Params", "cases", "config"]

SALT = 0xD157AC7
"""Offset of this scenario's numpy seed from the case's CrowdNav seed: its own stream."""


@dataclasses.dataclass(frozen=True)
class Params:
    """The distracted human's documented parameters (ranges drawn per case).

    Attributes:
        along: where it stands along the robot's straight path, metres from the robot's start.
        offset: how far to the side of that path it stands (m), either side.
        trigger_range: robot-human centre distance (m) at which it walks off.
        patience: seconds after which it walks off anyway.
        lead: how far ahead of the robot its path crosses the robot's (m).
        beyond: how far past the crossing its goal lies (m).
        top_speed: its top walking speed (m/s); it times itself to meet the robot.
    """

    along: tuple[float, float] = (2.0, 6.0)
    offset: tuple[float, float] = (0.8, 1.6)
    trigger_range: float = 2.0
    patience: float = 20.0
    lead: tuple[float, float] = (0.5, 1.5)
    beyond: float = 4.0
    top_speed: float = 1.5


def config(base: CrowdNavConfig) -> CrowdNavConfig:
    return base


def _uniform(rng: np.random.RandomState, bounds: tuple[float, float]) -> float:
    return bounds[0] + (bounds[1] - bounds[0]) * rng.random_sample()


def cases(split: str, count: int | None, config: CrowdNavConfig, params: Params) -> TensorDict:
    out = crowdnav_cases(config.scenario, split, count, config=config)
    position, goal = out.get(("humans", "position")).clone(), out.get(("humans", "goal")).clone()
    radius = out.get(("humans", "radius"))
    start, end = np.array(config.robot_start), np.array(config.robot_goal)
    heading = (end - start) / np.linalg.norm(end - start)
    side = np.array([-heading[1], heading[0]])
    e, h = out.batch_size[0], config.human_num
    lead = np.zeros(e)
    for k, seed in enumerate(out.get("seed").tolist()):  # one-off generation, sequential like CrowdNav's
        rng = np.random.RandomState(int(seed) + SALT)
        while True:
            spot = start + heading * _uniform(rng, params.along) + side * _uniform(rng, params.offset) * (
                1 if rng.random_sample() < 0.5 else -1)
            lead[k] = _uniform(rng, params.lead)
            clear = all(np.linalg.norm(spot - position[k, j].numpy()) >= radius[k, j, 0].item() + radius[k, 0, 0].item()
                        + config.discomfort_dist for j in range(1, h))
            if clear:
                break
        position[k, 0] = goal[k, 0] = torch.from_numpy(spot)  # standing: its goal is where it is
    out.set(("humans", "position"), position)
    out.set(("humans", "goal"), goal)
    attentive = torch.ones(e, h, dtype=torch.bool)
    attentive[:, 0] = False
    out["script"] = switch_script(attentive, torch.zeros(e, dtype=torch.int64), np.tile([0.0, params.patience], (e, 1)),
                                  trigger_range=params.trigger_range, lead=lead, beyond=params.beyond,
                                  top_speed=params.top_speed)
    return out
