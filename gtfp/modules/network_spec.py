"""A network as plain data, its class and the config that shapes it, so a checkpoint rebuilds it without its loss.

A trainer's checkpoint holds, per player, the trained network's ``state_dict`` and this spec
(:func:`network_spec`); :func:`build_network` turns the pair back into the module. Only gtfp's own
networks (:data:`NETWORKS`) are rebuilt from a name, never a class a file names; any other module
is loaded into an instance its owner builds.

>>> from gtfp.modules.forecaster import Forecaster
>>> net = Forecaster(history=6, hidden=32)
>>> spec = network_spec(net)
>>> spec["type"], spec["config"]["history"], spec["config"]["hidden"]
('Forecaster', 6, 32)
>>> again = build_network(spec, net.state_dict())
>>> all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), net.state_dict().values()))
True
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import torch
from torch import nn

from gtfp.modules.forecaster import Forecaster
from gtfp.modules.planner import Planner
from gtfp.modules.trajectron import TrajectronForecaster, TrajectronPlanner

__all__ = ["NETWORKS", "build_network", "network_spec"]

NETWORKS = {cls.__name__: cls for cls in (Forecaster, Planner, TrajectronForecaster, TrajectronPlanner)}
"""The networks a spec may name: gtfp's forecasters and planners."""


def _keys(keys) -> list:
    return [list(k) if isinstance(k, tuple) else k for k in keys]


def network_spec(module: nn.Module) -> dict[str, Any] | None:
    """``{"type", "config", "in_keys", "out_keys"}`` of one of :data:`NETWORKS` (None for any other module)."""
    cls = NETWORKS.get(type(module).__name__)
    if cls is None or type(module) is not cls:
        return None
    return {"type": cls.__name__, "config": dataclasses.asdict(module.config), "in_keys": _keys(module.in_keys),
            "out_keys": _keys(module.out_keys)}


def build_network(spec: Mapping[str, Any], state_dict: Mapping[str, torch.Tensor] | None = None) -> nn.Module:
    """The network ``spec`` describes (:func:`network_spec`), with ``state_dict`` loaded when given.

    Raises ValueError for a type outside :data:`NETWORKS` and for a network whose keys are not its
    class's defaults (build that one yourself and load the weights into it).
    """
    cls = NETWORKS.get(spec.get("type"))
    if cls is None:
        raise ValueError(f"network type {spec.get('type')!r} is none of gtfp's {sorted(NETWORKS)}; build the module "
                         "yourself and load its state_dict into it")
    module = cls(**spec["config"])
    for field in ("in_keys", "out_keys"):
        if _keys(getattr(module, field)) != list(spec[field]):
            raise ValueError(f"the {spec['type']} was trained with {field} {spec[field]}, not its defaults "
                             f"{_keys(getattr(module, field))}; build it with those keys and load its state_dict")
    if state_dict is not None:
        module.load_state_dict(state_dict)
    return module
