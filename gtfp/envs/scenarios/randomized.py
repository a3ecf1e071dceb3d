"""``randomized``: CrowdNav's ``randomize_attributes``, each human's v_pref ~ U(0.5, 1.5) and radius ~ U(0.3, 0.5).

The draws are CrowdNav's own, in its order (:func:`~gtfp.envs.cases.crowdnav_cases`), so case
``k`` is CrowdNav's randomized case ``k``. Nothing is scripted: the humans are heterogeneous, not
hazardous by design.
"""
from __future__ import annotations

import dataclasses

from tensordict import TensorDict

from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.cases import crowdnav_cases

__all__ = ["Params", "cases", "config"]


@dataclasses.dataclass(frozen=True)
class Params:
    """No parameter beyond CrowdNav's ranges."""


def config(base: CrowdNavConfig) -> CrowdNavConfig:
    return dataclasses.replace(base, randomize_attributes=True)


def cases(split: str, count: int | None, config: CrowdNavConfig, params: Params) -> TensorDict:
    return crowdnav_cases(config.scenario, split, count, config=config)
