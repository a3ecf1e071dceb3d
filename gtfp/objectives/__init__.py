"""gtfp.objectives: the CHOMP cost, trajectory errors and the four TorchRL losses of the game."""
from gtfp.objectives.chomp import chomp_cost, chomp_penalty, collisions
from gtfp.objectives.errors import FORECAST_LOSSES, ade, fde, forecast_loss, gaussian_nll, masked_mse
from gtfp.objectives.game import AdvForecasterLoss, SafePlannerLoss
from gtfp.objectives.mle import MLEForecasterLoss, NominalPlannerLoss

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
]
