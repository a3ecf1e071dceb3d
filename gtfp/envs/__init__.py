"""gtfp.envs: the batched CrowdNav simulator (TorchRL env), its cases, ORCA, transforms and views.

Names are imported on first use (PEP 562): ``from gtfp.envs import CrowdNavEnv`` does not load
matplotlib (:mod:`~gtfp.envs.render`) or PettingZoo and gymnasium (:mod:`~gtfp.envs.pettingzoo`).
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "CrowdNavConfig": "gtfp.envs.config",
    "CrowdNavEnv": "gtfp.envs.crowd_nav",
    "CrowdNavParallelEnv": "gtfp.envs.pettingzoo",
    "JointStateTransform": "gtfp.envs.transforms",
    "PositionHistory": "gtfp.envs.transforms",
    "PresenceHistory": "gtfp.envs.transforms",
    "ReplayConfig": "gtfp.envs.replay",
    "ReplayEnv": "gtfp.envs.replay",
    "crowdnav_cases": "gtfp.envs.cases",
    "joint_state_env": "gtfp.envs.transforms",
    "orca_velocities": "gtfp.envs.orca",
    "plot_panel": "gtfp.envs.render",
    "render_episode": "gtfp.envs.render",
    "robot_centric_features": "gtfp.envs.transforms",
    "robot_orca_action": "gtfp.envs.transition",
    "step_outcome": "gtfp.envs.outcome",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'gtfp.envs' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
