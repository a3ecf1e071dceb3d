"""The pipelines' ``make_*`` factories: a typed config section in, the object it describes out.

The configs (:mod:`gtfp.pipeline.config`) are data and only check themselves; everything a run
builds from them, the expert, the networks, the learning-rate schedule and the plan refiner, is
built here, so a recipe reads config -> factories -> stages.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Callable

import torch

from gtfp.envs.config import CrowdNavConfig
from gtfp.modules.forecaster import Forecaster
from gtfp.modules.plan_refiner import PlanRefiner
from gtfp.modules.planner import Planner
from gtfp.modules.robot_policies import ORCARobotPolicy
from gtfp.modules.sarl import EXPERT_WEIGHTS, SARLPolicy
from gtfp.modules.trajectron import TrajectronForecaster, TrajectronPlanner
from gtfp.pipeline.config import (CostSection, CrowdNavModelSection, EthUcyModelSection, ExpertSection, RefineSection,
                                  TrainSection)
from gtfp.trainers import reduce_on_plateau

__all__ = ["make_expert", "make_forecaster", "make_planner", "make_refiner", "make_scheduler"]


def make_expert(expert: ExpertSection, env: CrowdNavConfig, threads: int | None = None):
    """``(policy, policy_id)``: the demonstrator and a string that identifies its behaviour (cache keys); a SARL
    expert scores its look-ahead on ``threads`` threads (:class:`~gtfp.modules.sarl.SARLPolicy`; the same values)."""
    if expert.policy == "orca":
        return (ORCARobotPolicy(expert.orca_safety_space, time_step=env.time_step),
                f"orca:{expert.orca_safety_space}")
    path = EXPERT_WEIGHTS if expert.policy == "sarl" else Path(expert.policy)
    if not path.is_file():
        raise FileNotFoundError(f"expert.policy={expert.policy!r}: no SARL weights at {path}; train them with "
                                "recipes/train_sarl.py or pass expert.policy=orca")
    policy = SARLPolicy.from_checkpoint(path, config=env, threads=threads)
    policy.low_precision = expert.low_precision
    weights = hashlib.sha1(path.read_bytes()).hexdigest()[:16]
    return policy, f"sarl:{weights}:{'bf16' if expert.low_precision else 'fp32'}"


def make_forecaster(model: CrowdNavModelSection | EthUcyModelSection) -> Forecaster | TrajectronForecaster:
    """The forecaster a benchmark's model section describes: CrowdNav's :class:`~gtfp.modules.Forecaster`,
    ETH-UCY's Trajectron++-style one."""
    if isinstance(model, EthUcyModelSection):
        return TrajectronForecaster(model.trajectron())
    return Forecaster(history=model.history, horizon=model.horizon, hidden=model.hidden,
                      robot_context=model.forecaster_robot_context, modes=model.modes)


def make_planner(model: CrowdNavModelSection | EthUcyModelSection) -> Planner | TrajectronPlanner:
    """The planner of a benchmark's model section (as :func:`make_forecaster`)."""
    if isinstance(model, EthUcyModelSection):
        return TrajectronPlanner(model.trajectron())
    return Planner(history=model.history, horizon=model.horizon, hidden=model.hidden, modes=model.modes)


def make_scheduler(section: TrainSection) -> Callable | None:
    """A stage's per-epoch schedule (``optimizer -> scheduler``): the released plateau rule, ``lr *= lr_decay``
    every epoch, or none."""
    if section.scheduler == "plateau":
        return reduce_on_plateau
    if section.scheduler == "exponential":
        return lambda optimizer: torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=section.lr_decay)
    return None


def make_refiner(refine: RefineSection, cost: CostSection) -> PlanRefiner | None:
    """The test-time plan refiner on the run's CHOMP margin, clearing the observed radii or the run's CHOMP
    radius where that is larger; None when ``refine.steps`` is 0."""
    if not refine.steps:
        return None
    return PlanRefiner(refine.steps, refine.step_size, refine.weight, radius_sum=cost.radius_sum, epsilon=cost.epsilon)
