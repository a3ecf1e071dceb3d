"""gtfp.envs: the batched CrowdNav simulator (TorchRL env), its ORCA and step outcome.

Names are imported on first use (PEP 562), so ``python -m gtfp.envs.crowd_nav`` runs the module
once, not after a package-level import of it.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "CrowdNavConfig": "gtfp.envs.crowd_nav",
    "CrowdNavEnv": "gtfp.envs.crowd_nav",
    "crowdnav_cases": "gtfp.envs.crowd_nav",
    "orca_velocities": "gtfp.envs.orca",
    "step_outcome": "gtfp.envs.outcome",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'gtfp.envs' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
