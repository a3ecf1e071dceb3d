"""The one key contract shared by CrowdNav and ETH-UCY windows, modules and losses.

Every dataset in :mod:`gtfp.data` yields TensorDicts with these keys and every module in
:mod:`gtfp.modules` and loss in :mod:`gtfp.objectives` reads and writes them by default (losses
can rename them with ``set_keys``). Positions are metres in a world frame; modules move to their
own local frame internally.

Shapes: ``B`` is the batch (any number of leading dims), ``H`` the number of other agents
("humans", masked), ``Th`` the history length, ``Tf`` the future length.

=================================  ===============  ==============================================
key                                shape            meaning
=================================  ===============  ==============================================
``("robot", "history")``           ``[B, Th, 2]``   planning agent's past positions, ending now
``("robot", "future")``            ``[B, Tf, 2]``   demonstrated future positions (xi_R)
``("robot", "goal")``              ``[B, 2]``       private goal of the planning agent
``("robot", "plan")``              ``[B, Tf, 2]``   written by a planner
``("humans", "history")``          ``[B, H, Th, 2]`` other agents' past positions
``("humans", "history_mask")``     ``[B, H, Th]``   True where observed
``("humans", "future")``           ``[B, H, Tf, 2]`` observed futures (xi_H)
``("humans", "future_mask")``      ``[B, H, Tf]``   True where the future exists
``("humans", "forecast")``         ``[B, H, Tf, 2]`` written by a forecaster
=================================  ===============  ==============================================
"""
from __future__ import annotations

ROBOT = "robot"
HUMANS = "humans"

ROBOT_HISTORY = (ROBOT, "history")
ROBOT_FUTURE = (ROBOT, "future")
ROBOT_GOAL = (ROBOT, "goal")
ROBOT_PLAN = (ROBOT, "plan")
HUMANS_HISTORY = (HUMANS, "history")
HUMANS_HISTORY_MASK = (HUMANS, "history_mask")
HUMANS_FUTURE = (HUMANS, "future")
HUMANS_FUTURE_MASK = (HUMANS, "future_mask")
HUMANS_FORECAST = (HUMANS, "forecast")
HUMANS_FORECAST_SCALE = (HUMANS, "forecast_scale")
