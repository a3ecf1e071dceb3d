"""The one collision test between a robot trajectory and human trajectories, at discrete steps.

The evaluation matrix (:func:`gtfp.objectives.chomp.collisions`), the scene figures and the
closed-loop animations (:mod:`gtfp.envs.render`) all mark a collision with this test, so a red
ring in a picture is exactly a collision counted in ``results.json``.
"""
from __future__ import annotations

import torch

__all__ = ["RADIUS_SUM", "step_collisions"]

RADIUS_SUM = 0.6
"""Centre distance below which a robot step collides with a human (robot 0.3 + human 0.3, as the paper)."""


def step_collisions(plan: torch.Tensor, humans: torch.Tensor, mask: torch.Tensor | None = None,
                    radius_sum: float = RADIUS_SUM) -> torch.Tensor:
    """Steps where the robot's centre is closer than ``radius_sum`` to a human's at the same step.

    Args:
        plan: ``[*B, T, 2]`` robot positions.
        humans: ``[*B, H, T, 2]`` human positions (forecast or observed).
        mask: optional bool broadcastable to ``[*B, H, T]``; False never collides.
        radius_sum: robot radius + human radius (m).

    Returns:
        ``[*B, H, T]`` bool.

    >>> plan = torch.zeros(1, 2)
    >>> step_collisions(plan, torch.tensor([[[0.5, 0.0], [0.7, 0.0]]]))
    tensor([[ True, False]])
    """
    hit = (plan.unsqueeze(-3) - humans).pow(2).sum(-1) < radius_sum**2
    return hit if mask is None else hit & mask
