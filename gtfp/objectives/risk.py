"""The planner's cost against a K-mode forecast: CHOMP's cost per mode, then a risk measure over the modes.

Each human's modes are its own (a K-mode forecaster gives no joint modes across humans), so the
cost of a plan is CHOMP's max over humans (:func:`~gtfp.objectives.chomp.chomp_cost`) of each
human's risk over its modes, the mode probabilities weighting them:

* ``"mean"``: the expected cost;
* ``"cvar"``: CVaR_alpha, the expected cost over the worst ``alpha`` of the probability mass (``alpha = 1``
  is the mean; as ``alpha`` falls to the likeliest bad mode's mass it becomes the worst mode);
* ``"max"``: the worst mode, whatever its probability.

With one mode every measure is that mode's cost, CHOMP's cost itself.
"""
from __future__ import annotations

import torch

from gtfp.objectives.chomp import per_human_cost

__all__ = ["RISKS", "chomp_risk", "risk_measure"]

RISKS = ("mean", "cvar", "max")
"""The risk measures over a K-mode forecast's modes (``cost.risk``)."""


def risk_measure(values: torch.Tensor, log_probs: torch.Tensor, risk: str, alpha: float = 1.0) -> torch.Tensor:
    """``[*batch, K] -> [*batch]``: the ``risk`` of discrete outcomes ``values`` of probabilities ``exp(log_probs)``.

    CVaR of a discrete distribution: the modes sorted worst first keep their mass up to ``alpha``
    in all (the boundary mode the part that fits), divided by ``alpha``. Differentiable in
    ``values`` and, for the mean and CVaR, in the probabilities.

    >>> v, lp = torch.tensor([1.0, 3.0, 2.0]), torch.tensor([0.5, 0.25, 0.25]).log()
    >>> [round(risk_measure(v, lp, r, 0.5).item(), 4) for r in RISKS]   # mean; (3 + 2) / 2; worst
    [1.75, 2.5, 3.0]
    >>> round(risk_measure(v, lp, "cvar", 1.0).item(), 4), round(risk_measure(v, lp, "cvar", 0.1).item(), 4)
    (1.75, 3.0)
    """
    if values.shape != log_probs.shape:
        raise ValueError(f"risk_measure: values {tuple(values.shape)} and log_probs {tuple(log_probs.shape)} differ")
    if risk == "max":
        return values.amax(-1)
    probs = log_probs.exp()
    if risk == "mean":
        return (probs * values).sum(-1)
    if risk == "cvar":
        if not (isinstance(alpha, (int, float)) and 0 < alpha <= 1):
            raise ValueError(f"risk_measure: cvar needs alpha in (0, 1], got {alpha!r}")
        order = values.argsort(dim=-1, descending=True, stable=True)
        worst, mass = values.gather(-1, order), probs.gather(-1, order)
        above = mass.cumsum(-1) - mass  # the mass of the modes worse than each one
        kept = (alpha - above).clamp(min=0).minimum(mass)
        return (kept * worst).sum(-1) / alpha
    raise ValueError(f"risk_measure: risk must be one of {RISKS}, got {risk!r}")


def chomp_risk(plan: torch.Tensor, modes: torch.Tensor, log_probs: torch.Tensor, *, mask: torch.Tensor | None = None,
               risk: str = "mean", alpha: float = 1.0, radius_sum: float = 0.6, epsilon: float = 0.2) -> torch.Tensor:
    """``[*batch]``: the max over humans of each human's :func:`risk_measure` of CHOMP's cost per mode.

    Args:
        plan: ``[*batch, T, 2]``; modes: ``[*batch, H, K, T, 2]``; log_probs: ``[*batch, H, K]``.
        mask: ``[*batch, H, T]`` bool, the human steps that exist (each mode's), as for
            :func:`~gtfp.objectives.chomp.chomp_cost`; a fully masked human costs 0.
        risk, alpha: the measure (:data:`RISKS`) and CVaR's tail mass.
        radius_sum, epsilon: CHOMP's clearance offset and margin (m).

    >>> plan = torch.zeros(1, 2, 2)
    >>> near, far = torch.tensor([[0.5, 0.0], [0.7, 0.0]]), torch.full((2, 2), 3.0)
    >>> modes = torch.stack([near, far])[None, None]                   # [1, H=1, K=2, T=2, 2]
    >>> lp = torch.tensor([[[0.2, 0.8]]]).log()
    >>> chomp_risk(plan, modes, lp, risk="mean"), chomp_risk(plan, modes, lp, risk="max")  # 0.2 x 0.225; 0.225
    (tensor([0.0450]), tensor([0.2250]))
    """
    if modes.ndim != plan.ndim + 2 or modes.shape[:-4] != plan.shape[:-2] or modes.shape[-2:] != plan.shape[-2:]:
        raise ValueError(f"chomp_risk: modes {tuple(modes.shape)} must be [*batch, H, K, T, 2] for the plan "
                         f"{tuple(plan.shape)}")
    if log_probs.shape != modes.shape[:-2]:
        raise ValueError(f"chomp_risk: log_probs {tuple(log_probs.shape)} must be {tuple(modes.shape[:-2])}")
    if mask is not None and mask.shape != modes.shape[:-3] + modes.shape[-2:-1]:
        raise ValueError(f"chomp_risk: mask {tuple(mask.shape)} must be {tuple(modes.shape[:-3] + modes.shape[-2:-1])}")
    h, k = modes.shape[-4:-2]
    step_mask = None if mask is None else mask.unsqueeze(-2).expand(modes.shape[:-1]).flatten(-3, -2)
    per_mode = per_human_cost(plan, modes.flatten(-4, -3), mask=step_mask, radius_sum=radius_sum,
                              epsilon=epsilon).unflatten(-1, (h, k))  # each mode a human: [*batch, H, K]
    per_human = risk_measure(per_mode, log_probs, risk, alpha)  # [*batch, H]
    if per_human.shape[-1] == 0:
        return per_human.sum(-1)
    return per_human.amax(-1)

