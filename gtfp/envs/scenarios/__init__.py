"""The stress suite: four scenarios of rare or harder humans, each with fixed seeded val and test cases.

CrowdNav's test humans are deterministic ORCA agents that ignore the robot, so open-loop costs say
nothing about rare events. Each scenario here (one per file, VMAS style) is a generator of fixed
cases like :func:`~gtfp.envs.cases.crowdnav_cases`: case ``k`` of a split starts from CrowdNav's
case ``k`` (the same numpy legacy seed) and draws whatever the scenario adds from a stream of its
own, so a case is the same on every machine and in every run.

* :mod:`~gtfp.envs.scenarios.goal_change`: a human suddenly heads across the robot's path at close
  range (the paper's "humans suddenly change their goals");
* :mod:`~gtfp.envs.scenarios.distracted`: a human ignores everyone and walks straight, timed to
  cross the robot's path (attentive versus distracted human types);
* :mod:`~gtfp.envs.scenarios.randomized`: CrowdNav's ``randomize_attributes`` (v_pref and radius);
* :mod:`~gtfp.envs.scenarios.dense`: 10 humans.

The robot stays invisible to the humans in all of them. Run a scenario's cases in a
``CrowdNavEnv(config, scripted=True)`` (``gtfp.eval.closed_loop.evaluate_cases`` does), with
``config`` the scenario's :func:`scenario_config`.
"""
from __future__ import annotations

from types import ModuleType

from tensordict import TensorDict

from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.scenarios import dense, distracted, goal_change, randomized

__all__ = ["STRESS_SCENARIOS", "scenario_cases", "scenario_config"]

STRESS_SCENARIOS: dict[str, ModuleType] = {
    "goal_change": goal_change,
    "distracted": distracted,
    "randomized": randomized,
    "dense": dense,
}
"""The stress suite's scenarios, by name, in report order."""


def _scenario(name: str) -> ModuleType:
    if name not in STRESS_SCENARIOS:
        raise ValueError(f"unknown stress scenario {name!r}; the suite has {sorted(STRESS_SCENARIOS)}")
    return STRESS_SCENARIOS[name]


def scenario_config(name: str, base: CrowdNavConfig | None = None) -> CrowdNavConfig:
    """The env config of scenario ``name``, from ``base`` (CrowdNav's defaults: circle crossing, robot invisible)."""
    return _scenario(name).config(base or CrowdNavConfig())


def scenario_cases(name: str, split: str = "test", count: int | None = None, *,
                   config: CrowdNavConfig | None = None, **params) -> TensorDict:
    """The fixed ``split`` cases (``"val"``: 100, ``"test"``: 500) of scenario ``name``, the first ``count``.

    ``config`` is the scenario's (:func:`scenario_config`); ``params`` override the scenario's
    documented parameters (its ``Params`` dataclass), e.g. for calibration on the val cases.
    """
    scenario = _scenario(name)
    config = config or scenario_config(name)
    return scenario.cases(split, count, config, scenario.Params(**params))
