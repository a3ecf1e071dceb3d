"""``distracted``: one human ignores everyone and walks straight across the robot's path.

The attentive-versus-distracted human types the paper cites. Each case is CrowdNav's
circle-crossing case ``k`` with human 0 replaced: it avoids nobody (:mod:`gtfp.envs.scripted`)
and walks straight, at ``speed ~ U(speed)``, along a line that crosses the robot's straight path
to its goal ``meet ~ U(meet)`` metres from the robot's start, at an angle ``~ U(angle)`` to it (from
either side), timed to reach the crossing when a robot walking straight at its ``v_pref`` would,
``offset ~ U(offset)`` seconds early or late. It continues as far again beyond. Its start is
redrawn until it is clear of the robot and the other humans, as CrowdNav places people. The
defaults were calibrated on the val cases only (RESULTS.md, the stress suite).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from tensordict import TensorDict

from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.scenes import crowdnav_cases

__all__ = ["SALT", "Params", "cases", "config"]

SALT = 0xD157AC7
"""Offset of this scenario's numpy seed from the case's CrowdNav seed: its own stream."""


@dataclasses.dataclass(frozen=True)
class Params:
    """The distracted human's documented parameters (ranges drawn per case).

    Attributes:
        meet: where its line crosses the robot's straight path, metres from the robot's start.
        angle: the crossing angle to the robot's heading (degrees), mirrored to either side.
        speed: its walking speed (m/s).
        offset: how early (< 0) or late it reaches the crossing, against the straight robot (s).
    """

    meet: tuple[float, float] = (2.0, 6.0)
    angle: tuple[float, float] = (45.0, 135.0)
    speed: tuple[float, float] = (1.0, 1.5)
    offset: tuple[float, float] = (-0.5, 0.5)


def config(base: CrowdNavConfig) -> CrowdNavConfig:
    return base


def _uniform(rng: np.random.RandomState, bounds: tuple[float, float]) -> float:
    return bounds[0] + (bounds[1] - bounds[0]) * rng.random_sample()


def cases(phase: str, count: int | None, config: CrowdNavConfig, params: Params) -> TensorDict:
    out = crowdnav_cases(config.scenario, phase, count, config=config)
    position, goal = out.get(("humans", "position")).clone(), out.get(("humans", "goal")).clone()
    v_pref, radius = out.get(("humans", "v_pref")).clone(), out.get(("humans", "radius"))
    start, end = np.array(config.robot_start), np.array(config.robot_goal)
    heading = (end - start) / np.linalg.norm(end - start)
    for k, seed in enumerate(out.get("seed").tolist()):  # one-off generation, sequential like CrowdNav's
        rng = np.random.RandomState(int(seed) + SALT)
        while True:
            meet = start + heading * _uniform(rng, params.meet)
            angle = math.radians(_uniform(rng, params.angle)) * (1 if rng.random_sample() < 0.5 else -1)
            speed = _uniform(rng, params.speed)
            arrival = max(0.0, np.linalg.norm(meet - start) / config.robot_v_pref + _uniform(rng, params.offset))
            c, s = math.cos(angle), math.sin(angle)
            direction = np.array([c * heading[0] - s * heading[1], s * heading[0] + c * heading[1]])
            origin = meet - direction * speed * arrival
            clear = np.linalg.norm(origin - start) >= config.robot_radius + radius[k, 0, 0].item() + \
                config.discomfort_dist and all(
                np.linalg.norm(origin - position[k, j].numpy()) >= radius[k, j, 0].item() + radius[k, 0, 0].item()
                + config.discomfort_dist for j in range(1, config.human_num))
            if clear:
                break
        position[k, 0], goal[k, 0] = torch.from_numpy(origin), torch.from_numpy(2 * meet - origin)
        v_pref[k, 0] = speed
    e, h = out.batch_size[0], config.human_num
    attentive = torch.ones(e, h, dtype=torch.bool)
    attentive[:, 0] = False
    out.set(("humans", "position"), position)
    out.set(("humans", "goal"), goal)
    out.set(("humans", "v_pref"), v_pref)
    out["script"] = TensorDict({
        "attentive": attentive, "switch_human": torch.full((e,), -1, dtype=torch.int64),
        "switch_window": torch.zeros(e, 2, dtype=torch.float64), "switch_range": torch.zeros(e, dtype=torch.float64),
        "switch_lead": torch.zeros(e, dtype=torch.float64), "switch_beyond": torch.zeros(e, dtype=torch.float64),
        "switch_v_pref": torch.zeros(e, dtype=torch.float64),
    }, batch_size=[e])
    return out
