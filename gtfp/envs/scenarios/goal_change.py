"""``goal_change``: a human suddenly changes its goal and cuts across the robot's path, at close range.

The paper's "humans suddenly change their goals". Each case is CrowdNav's circle-crossing case
``k`` plus one scripted goal switch (:mod:`gtfp.envs.scripted`): from a random time
``t0 ~ U(earliest)``, the first human within ``trigger_range`` of the robot (or, after
``patience`` seconds, the nearest one) heads for the point ``lead ~ U(lead)`` metres ahead of the
robot on its way to its goal and on ``beyond`` metres past it, and rushes there without looking,
timed to meet the robot there (at most ``top_speed``). A naive version (re-aimed at 1 to 6 s from
any distance) leaves SARL's one-step look-ahead, which sees the human's velocity, enough time to
turn: 1-2 % collisions on 100 val cases. Triggered at close range, the event leaves it about one
second. The defaults were calibrated on the val cases only (RESULTS.md, the stress suite).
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

SALT = 0x60A1C4A
"""Offset of this scenario's numpy seed from the case's CrowdNav seed: its own stream."""


@dataclasses.dataclass(frozen=True)
class Params:
    """The event's documented parameters.

    Attributes:
        earliest: the range of the time (s) from which the switch may fire, drawn per case.
        patience: seconds after that at which it fires anyway, for the nearest human.
        trigger_range: robot-human centre distance (m) that fires it.
        lead: the range of how far ahead of the robot (m) the new path crosses, drawn per case.
        beyond: how far past the crossing its new goal lies (m), out of the robot's way.
        top_speed: the switching human's top speed (m/s); it times itself to meet the robot.
    """

    earliest: tuple[float, float] = (1.0, 6.0)
    patience: float = 4.0
    trigger_range: float = 2.0
    lead: tuple[float, float] = (0.5, 1.5)
    beyond: float = 4.0
    top_speed: float = 2.0


def config(base: CrowdNavConfig) -> CrowdNavConfig:
    return base


def cases(split: str, count: int | None, config: CrowdNavConfig, params: Params) -> TensorDict:
    out = crowdnav_cases(config.scenario, split, count, config=config)
    draws = np.array([np.random.RandomState(int(seed) + SALT).uniform(size=2) for seed in out.get("seed").tolist()])
    t0 = params.earliest[0] + (params.earliest[1] - params.earliest[0]) * draws[:, 0]
    lead = params.lead[0] + (params.lead[1] - params.lead[0]) * draws[:, 1]
    e, h = out.batch_size[0], config.human_num
    out["script"] = switch_script(torch.ones(e, h, dtype=torch.bool), torch.full((e,), -2, dtype=torch.int64),
                                  np.stack([t0, t0 + params.patience], -1), trigger_range=params.trigger_range,
                                  lead=lead, beyond=params.beyond, top_speed=params.top_speed)
    return out
