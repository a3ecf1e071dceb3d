"""gtfp: game-theoretic joint forecasting and planning around people, on TorchRL.

The main classes are here too, loaded on first use so that ``import gtfp`` stays cheap::

    >>> import gtfp
    >>> gtfp.CrowdNavEnv is gtfp.envs.CrowdNavEnv and gtfp.AdvForecasterLoss.__module__
    'gtfp.objectives.game'
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "gtfp.envs": ("CrowdNavConfig", "CrowdNavEnv", "CrowdNavParallelEnv", "PositionHistory", "crowdnav_cases"),
    "gtfp.modules": ("Forecaster", "Planner", "PlanningPolicy", "PlanRefiner", "SARLPolicy", "TrajectronForecaster",
                     "TrajectronPlanner", "ORCARobotPolicy"),
    "gtfp.objectives": ("MLEForecasterLoss", "NominalPlannerLoss", "AdvForecasterLoss", "SafePlannerLoss", "chomp_cost"),
    "gtfp.trainers": ("SupervisedTrainer", "GameTrainer", "SelectionRule"),
    "gtfp.data": ("load_demonstrations", "load_eth_ucy", "make_windows"),
    "gtfp.eval": ("evaluate_policy", "evaluate_cases", "evaluate_open_loop"),
    "gtfp.model_ids": ("ModelId",),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = ["__version__", *_WHERE]


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        value = getattr(importlib.import_module(_WHERE[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'gtfp' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
