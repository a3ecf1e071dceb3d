"""gtfp.objectives: the CHOMP cost, trajectory errors, the four TorchRL losses of the game and the
value regression that trains the SARL expert.

The four game losses take ``reduction="mean" | "sum" | "none"`` as ``torchrl.objectives`` do.
Every term is defined per sample, a window (the batch dims ``*B`` in front of a plan
``[*B, Tf, 2]`` or a forecast ``[*B, H, Tf, 2]``): ``"none"`` returns those ``[*B]`` values (e.g.
priorities for a prioritized replay buffer), ``"sum"`` their sum. ``"mean"`` averages the costs
over the windows and pools each likelihood term over every valid entry of the batch, so a window
with more valid steps weighs more; without masks that is the mean of the per-window values. The
metrics (``cost_*``, ``regret``, ``mse``, ``ade``, ``fde``) follow the loss's reduction, and a mean
over no window is 0, not NaN.
"""
from gtfp.objectives.chomp import chomp_cost, chomp_penalty, collisions
from gtfp.objectives.errors import FORECAST_LOSSES, ade, fde, forecast_loss, gaussian_nll, masked_mse
from gtfp.objectives.game import AdvForecasterLoss, SafePlannerLoss
from gtfp.objectives.mle import MLEForecasterLoss, NominalPlannerLoss
from gtfp.objectives.value import ValueRegressionLoss, monte_carlo_returns

__all__ = [
    "chomp_cost",
    "chomp_penalty",
    "collisions",
    "ade",
    "fde",
    "forecast_loss",
    "FORECAST_LOSSES",
    "gaussian_nll",
    "masked_mse",
    "MLEForecasterLoss",
    "NominalPlannerLoss",
    "AdvForecasterLoss",
    "SafePlannerLoss",
    "ValueRegressionLoss",
    "monte_carlo_returns",
]
