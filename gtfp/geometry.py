"""Clearance between a robot trajectory and human trajectories: the one collision test, and CHOMP's penalty.

The evaluation matrix (:func:`gtfp.objectives.chomp.collisions`), the scene figures and the
closed-loop animations (:mod:`gtfp.envs.render`) all mark a collision with :func:`step_collisions`,
so a red ring in a picture is exactly a collision counted in ``results.json``. The CHOMP penalty of
a clearance (and its slope) lives here too, below both the cost that trains the players
(:func:`gtfp.objectives.chomp.chomp_cost`) and the test-time plan refinement that optimises it
(:class:`gtfp.modules.plan_refiner.PlanRefiner`).
"""
from __future__ import annotations

import math

import torch

__all__ = ["RADIUS_SUM", "check_plan_and_forecasts", "chomp_penalty", "chomp_penalty_slope", "step_collisions"]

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


def check_plan_and_forecasts(plan: torch.Tensor, forecasts: torch.Tensor, mask: torch.Tensor | None = None) -> None:
    """Shapes: ``plan [*B, T, 2]``, ``forecasts [*B, H, T, 2]`` with the same ``*B`` (no broadcasting:
    forecasts missing their human axis would otherwise broadcast against the plan's batch), ``mask
    [*B, H, T]`` bool. Raises ``ValueError`` naming the shapes."""
    if plan.ndim < 2 or plan.shape[-1] != 2:
        raise ValueError(f"plan must be [*B, T, 2], got shape {list(plan.shape)}")
    if forecasts.ndim != plan.ndim + 1 or forecasts.shape[-1] != 2 or forecasts.shape[:-3] != plan.shape[:-2]:
        raise ValueError(
            f"forecasts must be [*B, H, T, 2] with the plan's *B = {list(plan.shape[:-2])}, got shape "
            f"{list(forecasts.shape)} for a plan of shape {list(plan.shape)}"
        )
    if forecasts.shape[-2] != plan.shape[-2]:
        raise ValueError(f"forecasts must be [*B, H, T, 2] with the plan's T: plan has T={plan.shape[-2]} steps "
                         f"but forecasts have T={forecasts.shape[-2]}")
    if mask is not None and (mask.shape != forecasts.shape[:-1] or mask.dtype != torch.bool):
        raise ValueError(
            f"mask must be bool [*B, H, T] = {list(forecasts.shape[:-1])}, got {mask.dtype} {list(mask.shape)}"
        )


def _check_epsilon(epsilon: float) -> None:
    if not (math.isfinite(epsilon) and epsilon > 0):
        raise ValueError(f"epsilon must be finite and > 0, got {epsilon}")


def chomp_penalty(d: torch.Tensor, epsilon: float = 0.2) -> torch.Tensor:
    """CHOMP penalty of a clearance ``d`` (any shape): linear inside, quadratic within ``epsilon``.

    ``c(d) = -d + eps/2`` for ``d < 0``, ``(d - eps)^2 / (2 eps)`` for ``0 <= d < eps``, else 0.
    It is C^1 at both knots, so gradients stay smooth as a plan enters the margin.

    >>> chomp_penalty(torch.tensor([-0.1, 0.0, 0.1, 0.3]), epsilon=0.2)
    tensor([0.2000, 0.1000, 0.0250, 0.0000])
    """
    _check_epsilon(epsilon)
    inside = -d + 0.5 * epsilon
    margin = (d - epsilon).pow(2) / (2.0 * epsilon)
    return torch.where(d < 0, inside, torch.where(d < epsilon, margin, torch.zeros_like(d)))


def chomp_penalty_slope(d: torch.Tensor, epsilon: float = 0.2) -> torch.Tensor:
    """``dc/dd`` of :func:`chomp_penalty`: -1 inside, ``(d - eps) / eps`` within the margin, 0 beyond.

    >>> chomp_penalty_slope(torch.tensor([-0.1, 0.0, 0.1, 0.3]), epsilon=0.2)
    tensor([-1.0000, -1.0000, -0.5000,  0.0000])
    """
    _check_epsilon(epsilon)
    return torch.where(d < 0, -torch.ones_like(d), torch.where(d < epsilon, (d - epsilon) / epsilon,
                                                                  torch.zeros_like(d)))
