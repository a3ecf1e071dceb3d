"""``dense``: 10 humans instead of 5, placed by CrowdNav's own rejection sampling.

A crowd twice as dense leaves the robot less room and its forecasts more interactions; nothing
is scripted.
"""
from __future__ import annotations

import dataclasses

from tensordict import TensorDict

from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.cases import crowdnav_cases

__all__ = ["Params", "cases", "config"]


@dataclasses.dataclass(frozen=True)
class Params:
    """The crowd's size."""

    human_num: int = 10


def config(base: CrowdNavConfig) -> CrowdNavConfig:
    return dataclasses.replace(base, human_num=Params().human_num)


def cases(split: str, count: int | None, config: CrowdNavConfig, params: Params) -> TensorDict:
    if config.human_num != params.human_num:
        raise ValueError(f"dense: the config has human_num {config.human_num}, the scenario {params.human_num}; "
                         "use scenario_config('dense')")
    return crowdnav_cases(config.scenario, split, count, config=config)
