"""The standard ETH-UCY forecasting protocol: every fully observed pedestrian forecast once.

Trajectory-forecasting benchmarks score a forecaster on each pedestrian that is observed for the
whole 8 + 12 steps, with the other pedestrians of its scene as neighbours. In gtfp's ETH-UCY
windows every such pedestrian is the "robot" of exactly one window, so the protocol forecasts the
robot of each window as one more agent (:func:`robot_forecast`) and scores it against the robot's
future (:func:`standard_errors`). Planners are scored against the same futures, so every number
of the table is over the same pedestrians.
"""
from __future__ import annotations

from typing import Mapping

import torch
from tensordict import TensorDictBase

from gtfp.keys import HUMANS_HISTORY, HUMANS_HISTORY_MASK, ROBOT_FUTURE, ROBOT_HISTORY
from gtfp.modules.constant_velocity import constant_velocity_forecast
from gtfp.objectives.errors import ade, fde, min_ade, min_fde

__all__ = ["best_of_modes_errors", "robot_forecast", "standard_errors"]


@torch.no_grad()
def robot_forecast(forecaster, windows: TensorDictBase, batch_size: int = 1024, *, modes: bool = False) -> torch.Tensor:
    """``[W, Tf, 2]``: the forecaster's forecast of each window's robot, the humans its neighbours (``modes``:
    a K-mode forecaster's K modes of it, ``[W, K, Tf, 2]``).

    ``forecaster`` must offer ``forecast_agents(history [B, A, Th, 2], mask [B, A, Th])`` (and, for
    ``modes``, ``forecast_agents_modes``, as :class:`~gtfp.modules.trajectron.TrajectronForecaster`
    does); the robot is agent 0, always observed. Runs in eval mode and restores the forecaster's mode.
    """
    method = "forecast_agents_modes" if modes else "forecast_agents"
    if not callable(getattr(forecaster, method, None)):
        raise TypeError(f"robot_forecast: {type(forecaster).__name__} has no {method}(history, mask)")
    mode = forecaster.training
    forecaster.eval()
    try:
        out = []
        for chunk in windows.split(batch_size):
            humans = chunk.get(HUMANS_HISTORY_MASK)
            agents = torch.cat([chunk.get(ROBOT_HISTORY).unsqueeze(1), chunk.get(HUMANS_HISTORY)], dim=1)
            masks = torch.cat([humans.new_ones(humans.shape[0], 1, humans.shape[-1]), humans], dim=1)
            out.append(getattr(forecaster, method)(agents, masks)[0][:, 0])
        return torch.cat(out)
    finally:
        forecaster.train(mode)


def standard_errors(windows: TensorDictBase, forecasters: Mapping[str, object], plans: Mapping[str, torch.Tensor],
                    batch_size: int = 1024) -> tuple[dict[str, float], dict[str, float]]:
    """ADE and FDE (m) by the standard protocol, of each forecaster, of constant velocity and of each plan.

    Args:
        windows: ETH-UCY windows ``[W]``.
        forecasters: ``name -> forecaster`` (see :func:`robot_forecast`).
        plans: ``name -> [W, Tf, 2]`` plans of the windows' robots, scored against the same futures.

    Returns:
        ``(ade, fde)``, each ``name -> float``, with ``constant_velocity`` among them.
    """
    future = windows.get(ROBOT_FUTURE)
    predictions = {name: robot_forecast(f, windows, batch_size) for name, f in forecasters.items()}
    predictions["constant_velocity"] = constant_velocity_forecast(windows.get(ROBOT_HISTORY), future.shape[-2])
    predictions.update(plans)
    return ({name: ade(p, future).item() for name, p in predictions.items()},
            {name: fde(p, future).item() for name, p in predictions.items()})


def best_of_modes_errors(windows: TensorDictBase, forecasters: Mapping[str, object],
                         batch_size: int = 1024) -> tuple[dict[str, float], dict[str, float]]:
    """minADE_K and minFDE_K (m) by the standard protocol: each pedestrian's best of a K-mode forecaster's modes
    (:func:`~gtfp.objectives.errors.min_ade`), the field's best-of-K figure (best of 20 with ``modes=20``).

    ``forecasters``: ``name -> forecaster`` with ``forecast_agents_modes``; returns ``(min_ade, min_fde)``,
    each ``name -> float``.
    """
    future = windows.get(ROBOT_FUTURE)
    modes = {name: robot_forecast(f, windows, batch_size, modes=True) for name, f in forecasters.items()}
    return ({name: min_ade(m, future).item() for name, m in modes.items()},
            {name: min_fde(m, future).item() for name, m in modes.items()})
