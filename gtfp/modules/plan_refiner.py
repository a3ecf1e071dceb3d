"""Test-time refinement of a learned plan: a few gradient steps on CHOMP's obstacle cost against the forecasts.

Beyond the paper. The Nom- and Safe-Planner are trained to imitate the demonstrator under a CHOMP
cost term, but in closed loop a regressed plan can still pass through a forecast human (mode
averaging between the expert's ways around). Refining each plan against the policy's own forecasts
before the first step is taken, the way CHOMP itself optimises a trajectory, removes most of those
collisions (RESULTS.md §5). The planner's training is unchanged; the refiner is part of the
deployed policy (:class:`~gtfp.modules.plan_policy.PlanningPolicy`'s ``refiner``).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from gtfp.geometry import RADIUS_SUM, check_plan_and_forecasts, chomp_penalty, chomp_penalty_slope

__all__ = ["PlanRefiner"]


class PlanRefiner(nn.Module):
    """``steps`` gradient steps on ``J(p) = sum_t ||p_t - p0_t||^2 + weight * sum_{h,t} c(||p_t - f_{h,t}|| - r_h)``.

    ``p0`` is the learned plan ``[*B, T, 2]`` and ``f`` the forecasts ``[*B, H, T, 2]``; ``c`` is
    CHOMP's penalty (:func:`gtfp.geometry.chomp_penalty`). The first term keeps the plan near what
    the planner learned; the second pushes every step out of each forecast human's margin. Unlike the
    training cost (:func:`gtfp.objectives.chomp.chomp_cost`, max over humans), it sums over humans,
    so a plan squeezed between two people is pushed by both. The penalty's slope is at most 1, so each
    human moves a step by at most ``weight / 2`` metres from the learned plan (for ``step_size <= 0.5``).

    The contact distance ``r_h`` is ``radius_sum``, or, given the observed ``radii`` (robot + human,
    ``[*B, H]``), the larger of the two: CrowdNav's humans can be larger than the nominal 0.3 m
    (``randomize_attributes``), and a refinement blind to that steers into them.

    The gradient is in closed form (no autograd, so it runs under ``torch.no_grad`` /
    ``inference_mode`` inside a policy): batched over every plan, human and step, a Python loop over
    the ``steps`` iterations only.

    Args:
        steps: gradient steps (0 returns the plan unchanged).
        step_size: the gradient step (m per unit gradient).
        weight: the CHOMP term's weight against the stay-near term.
        radius_sum: robot + human radius (m), where the clearance is measured from at least.
        epsilon: CHOMP's margin (m).

    Example:
        >>> refiner = PlanRefiner(steps=10, step_size=0.05, weight=1.0)
        >>> plan = torch.tensor([[[0.0, 0.0], [0.25, 0.0]]])  # [B=1, T=2, 2]
        >>> human = torch.tensor([[[[0.1, 0.3], [0.35, 0.3]]]])  # [B=1, H=1, T=2, 2], 0.3 m to the side
        >>> refined = refiner(plan, human)
        >>> bool(((refined - human[:, 0]).norm(dim=-1) > (plan - human[:, 0]).norm(dim=-1)).all())
        True
        >>> torch.equal(refiner(plan, human + 5.0), plan)  # nobody within the margin: unchanged
        True
    """

    def __init__(self, steps: int = 10, step_size: float = 0.05, weight: float = 1.0, *,
                 radius_sum: float = RADIUS_SUM, epsilon: float = 0.2) -> None:
        super().__init__()
        if not (isinstance(steps, int) and steps >= 0):
            raise ValueError(f"PlanRefiner: steps must be an int >= 0, got {steps!r}")
        for name, value, low_open in (("step_size", step_size, True), ("weight", weight, False),
                                      ("radius_sum", radius_sum, False), ("epsilon", epsilon, True)):
            if not (math.isfinite(value) and (value > 0 if low_open else value >= 0)):
                raise ValueError(f"PlanRefiner: {name} must be finite and {'>' if low_open else '>='} 0, got {value!r}")
        self.steps, self.step_size, self.weight = steps, float(step_size), float(weight)
        self.radius_sum, self.epsilon = float(radius_sum), float(epsilon)

    def extra_repr(self) -> str:
        return (f"steps={self.steps}, step_size={self.step_size}, weight={self.weight}, "
                f"radius_sum={self.radius_sum}, epsilon={self.epsilon}")

    def contact(self, radii: torch.Tensor | None = None) -> torch.Tensor | float:
        """``r_h``: ``radius_sum``, or ``max(radius_sum, radii)`` ``[*B, H, 1]`` for observed ``radii [*B, H]``."""
        return self.radius_sum if radii is None else radii.clamp_min(self.radius_sum).unsqueeze(-1)

    def objective(self, plan: torch.Tensor, learned: torch.Tensor, forecasts: torch.Tensor,
                  mask: torch.Tensor | None = None, radii: torch.Tensor | None = None) -> torch.Tensor:
        """``J(plan)`` ``[*B]`` around the ``learned`` plan (what :meth:`forward` descends)."""
        diff = plan.unsqueeze(-3) - forecasts  # [*B, H, T, 2]
        penalty = chomp_penalty(diff.norm(dim=-1) - self.contact(radii), self.epsilon)  # [*B, H, T]
        if mask is not None:
            penalty = torch.where(mask, penalty, torch.zeros_like(penalty))
        return (plan - learned).pow(2).sum((-1, -2)) + self.weight * penalty.sum((-1, -2))

    def gradient(self, plan: torch.Tensor, learned: torch.Tensor, forecasts: torch.Tensor,
                 mask: torch.Tensor | None = None, radii: torch.Tensor | None = None) -> torch.Tensor:
        """``dJ/dplan`` ``[*B, T, 2]`` in closed form (0 along a step that sits exactly on a forecast)."""
        diff = plan.unsqueeze(-3) - forecasts  # [*B, H, T, 2]
        dist = diff.norm(dim=-1)  # [*B, H, T]
        slope = chomp_penalty_slope(dist - self.contact(radii), self.epsilon)
        if mask is not None:
            slope = torch.where(mask, slope, torch.zeros_like(slope))
        dist, slope = dist.unsqueeze(-1), slope.unsqueeze(-1)  # [*B, H, T, 1]
        push = torch.where(dist > 0, slope * diff / dist.clamp_min(1e-12), torch.zeros_like(diff))
        return 2.0 * (plan - learned) + self.weight * push.sum(-3)

    def forward(self, plan: torch.Tensor, forecasts: torch.Tensor, mask: torch.Tensor | None = None,
                radii: torch.Tensor | None = None) -> torch.Tensor:
        """The refined plan ``[*B, T, 2]`` from the learned ``plan`` ``[*B, T, 2]`` and ``forecasts``
        ``[*B, H, T, 2]`` (``mask [*B, H, T]``: False steps push nothing; ``radii [*B, H]``: the
        observed robot + human radii)."""
        check_plan_and_forecasts(plan, forecasts, mask)
        if radii is not None and radii.shape != forecasts.shape[:-2]:
            raise ValueError(f"PlanRefiner: radii must be [*B, H] = {list(forecasts.shape[:-2])} like the "
                             f"forecasts' [*B, H, T, 2], got {list(radii.shape)}")
        learned, refined = plan.detach(), plan.detach()
        for _ in range(self.steps):
            refined = refined - self.step_size * self.gradient(refined, learned, forecasts, mask, radii)
        return refined
