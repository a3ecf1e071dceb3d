"""gtfp.eval: the models scored open loop (the paper's plan x forecast matrix, ADE / FDE, the standard
ETH-UCY protocol), robot policies in closed loop on CrowdNav (``python -m gtfp.eval``) and among replayed
ETH-UCY pedestrians (:mod:`gtfp.eval.replay`), statistics over seeds and the paper's figures."""
from gtfp.eval.claims import CLAIMS, claim_values, claims_block, verdict
from gtfp.eval.closed_loop import (
    CrowdNavMetrics,
    crowdnav_metrics,
    evaluate_cases,
    evaluate_policies,
    evaluate_policy,
    max_episode_steps,
    policy_evaluator,
)
from gtfp.eval.open_loop import (
    OpenLoopResult,
    evaluate_open_loop,
    game_validation,
    mle_side,
    performance_gap,
    plan_forecast_matrix,
    predict,
    straight_to_goal,
    trajectory_errors,
    with_forecasts,
)
from gtfp.eval.plots import pick_contrast_case, plot_matrix, plot_panels, panel_title, select_panels
from gtfp.eval.protocol import robot_forecast, standard_errors
from gtfp.eval.replay import ReplayMetrics, evaluate_replay
from gtfp.eval.stats import mean_ci, summarize

__all__ = [
    "CLAIMS",
    "CrowdNavMetrics",
    "OpenLoopResult",
    "ReplayMetrics",
    "claim_values",
    "claims_block",
    "crowdnav_metrics",
    "evaluate_cases",
    "evaluate_open_loop",
    "evaluate_policies",
    "evaluate_policy",
    "evaluate_replay",
    "game_validation",
    "max_episode_steps",
    "mean_ci",
    "mle_side",
    "performance_gap",
    "pick_contrast_case",
    "plan_forecast_matrix",
    "plot_matrix",
    "plot_panels",
    "policy_evaluator",
    "predict",
    "robot_forecast",
    "panel_title",
    "select_panels",
    "standard_errors",
    "straight_to_goal",
    "summarize",
    "trajectory_errors",
    "with_forecasts",
    "verdict",
]
