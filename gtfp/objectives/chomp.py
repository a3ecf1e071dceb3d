"""CHOMP obstacle cost between a robot trajectory and human trajectories (paper Eq. 7).

The cost of a plan against a set of forecasts is the per-step CHOMP penalty on the clearance
``d = ||plan_t - forecast_{h,t}|| - radius_sum``, summed over time and maxed over humans: the
human the plan is most in conflict with sets the price. Unlike the released code, padded steps and
padded humans are masked out, so the same cost works for 5 CrowdNav humans and for ETH-UCY scenes
with any number of pedestrians.
"""
from __future__ import annotations

import math

import torch

from gtfp._compile import require
from gtfp.geometry import check_plan_and_forecasts, chomp_penalty, step_collisions

__all__ = ["chomp_penalty", "chomp_cost", "collisions", "per_human_cost"]


def _check(plan: torch.Tensor, forecasts: torch.Tensor, mask: torch.Tensor | None) -> None:
    """The shapes (:func:`gtfp.geometry.check_plan_and_forecasts`), then finiteness of every value the mask keeps."""
    check_plan_and_forecasts(plan, forecasts, mask)
    require(torch.isfinite(plan), "plan has non-finite values")
    finite = torch.isfinite(forecasts).all(-1)
    require(finite if mask is None else finite | ~mask, "forecasts have non-finite values at steps the mask keeps")


def _check_parameters(radius_sum: float, epsilon: float) -> None:
    if not (math.isfinite(radius_sum) and radius_sum >= 0):
        raise ValueError(f"radius_sum must be finite and >= 0, got {radius_sum}")
    if not (math.isfinite(epsilon) and epsilon > 0):
        raise ValueError(f"epsilon must be finite and > 0, got {epsilon}")


def _safe_norm(x: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last dim whose gradient at 0 is 0 instead of NaN."""
    sq = x.pow(2).sum(-1)
    positive = sq > 0
    return torch.where(positive, torch.where(positive, sq, 1.0).sqrt(), 0.0)


def chomp_cost(
    plan: torch.Tensor,
    forecasts: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    radius_sum: float = 0.6,
    epsilon: float = 0.2,
) -> torch.Tensor:
    """Per-sample CHOMP cost ``max_h sum_t c(||plan_t - forecast_{h,t}|| - radius_sum)``.

    Args:
        plan: ``[*batch, T, 2]`` robot positions, finite.
        forecasts: ``[*batch, H, T, 2]`` human positions with exactly the plan's batch dims (no
            broadcasting), finite wherever ``mask`` keeps them.
        mask: ``[*batch, H, T]`` bool, True where the human step exists; masked steps add nothing,
            whatever they hold (NaN included, in value and gradient), and a fully masked human
            costs 0 (costs are >= 0, so it never wins the max).
        radius_sum: robot radius + human radius (m): the clearance is measured from here.
        epsilon: width of the quadratic margin (m).

    Returns:
        ``[*batch]`` costs; 0 when there are no humans.

    Raises:
        ValueError: on mismatched shapes, a non-finite plan or kept forecast step, or a
            non-finite / out-of-range ``radius_sum`` or ``epsilon``.

    >>> plan = torch.zeros(1, 2, 2)
    >>> humans = torch.tensor([[[[0.5, 0.0], [0.7, 0.0]], [[3.0, 0.0], [3.0, 0.0]]]])
    >>> chomp_cost(plan, humans)  # d = -0.1 then 0.1 for the first human: 0.2 + 0.025
    tensor([0.2250])
    >>> chomp_cost(plan, humans, mask=torch.tensor([[[False, True], [True, True]]]))
    tensor([0.0250])
    """
    per_human = per_human_cost(plan, forecasts, mask=mask, radius_sum=radius_sum, epsilon=epsilon)
    if per_human.shape[-1] == 0:
        return per_human.sum(-1)
    return per_human.amax(-1)


def per_human_cost(
    plan: torch.Tensor,
    forecasts: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    radius_sum: float = 0.6,
    epsilon: float = 0.2,
) -> torch.Tensor:
    """``[*batch, H]``: each human's ``sum_t c(||plan_t - forecast_{h,t}|| - radius_sum)``, what
    :func:`chomp_cost` maxes over (inputs and checks as there)."""
    _check(plan, forecasts, mask)
    _check_parameters(radius_sum, epsilon)
    diff = plan.unsqueeze(-3) - forecasts
    if mask is not None:  # select first: a masked step's garbage gets no gradient (nan * 0 is nan)
        diff = torch.where(mask.unsqueeze(-1), diff, 0.0)
    per_step = chomp_penalty(_safe_norm(diff) - radius_sum, epsilon)
    if mask is not None:
        per_step = torch.where(mask, per_step, torch.zeros_like(per_step))
    return per_step.sum(-1)


def collisions(
    plan: torch.Tensor,
    forecasts: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    radius_sum: float = 0.6,
) -> torch.Tensor:
    """``[*batch]`` bool: whether any valid step has centre distance below ``radius_sum``.

    Inputs as for :func:`chomp_cost` (same checks). Checked at the discrete steps only, as in the paper's evaluation (no swept check), by
    :func:`gtfp.geometry.step_collisions`.

    >>> plan = torch.zeros(2, 1, 2)
    >>> collisions(plan, torch.tensor([[[[0.5, 0.0]]], [[[0.7, 0.0]]]]))
    tensor([ True, False])
    """
    _check(plan, forecasts, mask)
    return step_collisions(plan, forecasts, mask, radius_sum).flatten(-2).any(-1)
