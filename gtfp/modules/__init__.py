"""gtfp.modules: robot policies (ORCA, linear, SARL, planning) and the forecasting / planning networks."""
from gtfp.modules.constant_velocity import ConstantVelocityForecaster, constant_velocity_forecast
from gtfp.modules.forecaster import Forecaster, ForecasterConfig
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.plan_refiner import PlanRefiner
from gtfp.modules.planner import Planner, PlannerConfig
from gtfp.modules.replay_policies import RecordedPedestrian, StraightToGoal, WindowPlanningPolicy
from gtfp.modules.robot_policies import LinearRobotPolicy, ORCARobotPolicy
from gtfp.modules.sarl import SARLPolicy, SARLValueNet, holonomic_action_space
from gtfp.modules.trajectron import TrajectronConfig, TrajectronForecaster, TrajectronPlanner

__all__ = [
    "ConstantVelocityForecaster",
    "constant_velocity_forecast",
    "Forecaster",
    "ForecasterConfig",
    "LinearRobotPolicy",
    "ORCARobotPolicy",
    "Planner",
    "PlannerConfig",
    "PlanningPolicy",
    "PlanRefiner",
    "RecordedPedestrian",
    "StraightToGoal",
    "WindowPlanningPolicy",
    "SARLPolicy",
    "SARLValueNet",
    "holonomic_action_space",
    "TrajectronConfig",
    "TrajectronForecaster",
    "TrajectronPlanner",
]
