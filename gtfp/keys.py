"""The one key contract shared by CrowdNav and ETH-UCY windows, modules and losses.

Every dataset in :mod:`gtfp.data` yields TensorDicts with these keys and every module in
:mod:`gtfp.modules` and loss in :mod:`gtfp.objectives` reads and writes them by default (losses
can rename them with ``set_keys``). Positions are metres in a world frame; modules move to their
own local frame internally.

Shapes: ``B`` is the batch (any number of leading dims), ``H`` the number of other agents
("humans", masked), ``Th`` the history length, ``Tf`` the future length. Masks are optional where
a loss reads them: absent, every step exists.

======================================  ====================  ================================================
key                                     shape                 meaning
======================================  ====================  ================================================
``("robot", "history")``                ``[B, Th, 2]``        planning agent's past positions, ending now
``("robot", "future")``                 ``[B, Tf, 2]``        demonstrated future positions (xi_R)
``("robot", "future_mask")``            ``[B, Tf]``           True where the demonstrated step exists
``("robot", "goal")``                   ``[B, 2]``            private goal of the planning agent
``("robot", "plan")``                   ``[B, Tf, 2]``        written by a planner
``("humans", "history")``               ``[B, H, Th, 2]``     other agents' past positions
``("humans", "history_mask")``          ``[B, H, Th]``        True where observed
``("humans", "future")``                ``[B, H, Tf, 2]``     observed futures (xi_H)
``("humans", "future_mask")``           ``[B, H, Tf]``        True where the future exists
``("humans", "forecast")``              ``[B, H, Tf, 2]``     written by a forecaster
``("humans", "forecast_scale")``        ``[B, H, Tf, 2]``     its std, written by a Gaussian forecaster
``("humans", "forecast_modes")``        ``[B, H, K, Tf, 2]``  a K-mode forecaster's modes (K > 1 only)
``("humans", "forecast_modes_scale")``  ``[B, H, K, Tf, 2]``  each mode's position std
``("humans", "forecast_log_prob")``     ``[B, H, K]``         each mode's log probability (logsumexp 0 over K)
======================================  ====================  ================================================

A K-mode forecaster also writes its most likely mode as ``("humans", "forecast")`` (and its std as
``forecast_scale``), so a caller that reads one forecast per human works unchanged.

CrowdNav windows pad the robot's future past an episode's end with its final position (it stays
where the episode left it) and mark those steps False in ``("robot", "future_mask")``; the planner
losses train on them unless told to read the mask (``set_keys(robot_future_mask=ROBOT_FUTURE_MASK)``).
"""
from __future__ import annotations

__all__ = [
    "ROBOT",
    "HUMANS",
    "ROBOT_HISTORY",
    "ROBOT_FUTURE",
    "ROBOT_FUTURE_MASK",
    "ROBOT_GOAL",
    "ROBOT_PLAN",
    "HUMANS_HISTORY",
    "HUMANS_HISTORY_MASK",
    "HUMANS_FUTURE",
    "HUMANS_FUTURE_MASK",
    "HUMANS_FORECAST",
    "HUMANS_FORECAST_SCALE",
    "HUMANS_FORECAST_MODES",
    "HUMANS_FORECAST_MODES_SCALE",
    "HUMANS_FORECAST_LOG_PROB",
]

ROBOT = "robot"
HUMANS = "humans"

ROBOT_HISTORY = (ROBOT, "history")
ROBOT_FUTURE = (ROBOT, "future")
ROBOT_FUTURE_MASK = (ROBOT, "future_mask")
ROBOT_GOAL = (ROBOT, "goal")
ROBOT_PLAN = (ROBOT, "plan")
HUMANS_HISTORY = (HUMANS, "history")
HUMANS_HISTORY_MASK = (HUMANS, "history_mask")
HUMANS_FUTURE = (HUMANS, "future")
HUMANS_FUTURE_MASK = (HUMANS, "future_mask")
HUMANS_FORECAST = (HUMANS, "forecast")
HUMANS_FORECAST_SCALE = (HUMANS, "forecast_scale")
HUMANS_FORECAST_MODES = (HUMANS, "forecast_modes")
HUMANS_FORECAST_MODES_SCALE = (HUMANS, "forecast_modes_scale")
HUMANS_FORECAST_LOG_PROB = (HUMANS, "forecast_log_prob")
