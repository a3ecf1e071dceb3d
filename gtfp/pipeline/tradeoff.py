"""Safety bought with time: each planner's closed-loop collision rate against its nav time, over lambda and margin.

A timid planner collides less by taking longer, so one operating point per planner cannot say which planner
is safer. The trade-off sweep (``recipes/crowdnav_tradeoff.py``) trains one pipeline run per lambda
(``game.cost_coeff``, which the Cost- and Safe-Planner train with and every planner is selected with), then
:func:`tradeoff_points` drives every planner of every seed raw and refined at each refiner margin (the
refiner's CHOMP ``epsilon``: how far from each forecast human it pushes the plan) on CrowdNav's test cases
and the ``goal_change`` / ``distracted`` stress cases. A point is one (planner, lambda, margin) with the
mean over seeds and the 95 % Student-t half-width of its collision rate and nav time; :func:`pareto_front`
names the points no other point beats on both.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from gtfp.config import load_config
from gtfp.eval.stats import mean_ci
from gtfp.model_ids import PLANNERS
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.plan_refiner import PlanRefiner
from gtfp.pipeline.config import CrowdNavGameConfig
from gtfp.pipeline.crowdnav import case_sets, closed_loop_sets, trained_seeds
from gtfp.pipeline.training import load_trained_game

__all__ = ["LAMBDA_FREE_STAGES", "TRADEOFF_SETS", "pareto_front", "share_lambda_free_stages", "tradeoff_points"]

TRADEOFF_SETS = ("standard", "goal_change", "distracted")
"""The case sets of the trade-off: CrowdNav's test cases and the two stress scenarios where the planners part most."""


LAMBDA_FREE_STAGES = ("mle_forecaster",)
"""The stages lambda does not reach: the MLE-Forecaster trains and is selected by likelihood alone (the Nom-Planner
is selected with the game's lambda, so each run trains its own)."""


def share_lambda_free_stages(first: Path, others: Sequence[Path], seeds: Sequence[int]) -> None:
    """Point every run of ``others`` at ``first``'s :data:`LAMBDA_FREE_STAGES`, seed by seed (relative symlinks):
    the runs go one after another, so ``first`` has trained them when the next loads them, as any finished stage.

    A stage checks what it was trained under before it is reused (:mod:`gtfp.pipeline.training`), so a link never
    hands a run a stage of other settings; a run folder that has the stage itself keeps it.
    """
    for run in others:
        for seed in seeds:
            for stage in LAMBDA_FREE_STAGES:
                link = Path(run) / f"seed_{seed}" / stage
                if not link.exists() and not link.is_symlink():
                    link.parent.mkdir(parents=True, exist_ok=True)
                    link.symlink_to(Path("..") / ".." / Path(first).name / f"seed_{seed}" / stage,
                                    target_is_directory=True)


def _spread(values: Sequence[float]) -> dict[str, Any]:
    mean, half = mean_ci(values)
    return {"mean": mean, "ci95": None if math.isnan(half) else half, "values": list(values)}


def tradeoff_points(runs: Mapping[float, str | Path], margins: Sequence[float], *, stress_episodes: int,
                    progress: bool = False) -> list[dict[str, Any]]:
    """Every planner of every run (``{lambda: run folder}``) raw (margin None) and refined at each of ``margins``
    on :data:`TRADEOFF_SETS`: ``[{planner, lambda, margin, <set>: {collision_rate, nav_time, episodes}}]``.

    A run's CrowdNav cases are its ``eval.closed_loop_episodes``; each stress set has ``stress_episodes`` cases.
    The refiner is the run's ``eval.refine`` (its steps, step size and weight) with its margin replaced.
    """
    if any(not (math.isfinite(m) and m > 0) for m in margins):
        raise ValueError(f"tradeoff_points: every margin must be finite and > 0 (m), got {list(margins)}")
    points = []
    for lam, run in runs.items():
        run = Path(run)
        cfg = load_config(CrowdNavGameConfig, run / "config.yaml")
        if not cfg.eval.refine.steps:
            raise ValueError(f"{run / 'config.yaml'}: eval.refine.steps is 0, so no margin can be swept")
        seeds = trained_seeds(run)
        if not seeds:
            raise FileNotFoundError(f"{run} has no trained seed (seed_<n>/game/best.pt)")
        sets = {k: v for k, v in case_sets(cfg.env, cfg.eval.closed_loop_episodes, stress_episodes).items()
                if k in TRADEOFF_SETS}
        games = [load_trained_game(run / f"seed_{seed}", cfg.game.objective, cfg=cfg) for seed in seeds]
        refine = cfg.eval.refine
        grid = [(planner, margin) for planner in PLANNERS for margin in (None, *margins)]
        policies = {(planner, margin, seed): PlanningPolicy(*game.pair(planner), time_step=cfg.env.time_step, refiner=(
            None if margin is None else PlanRefiner(refine.steps, refine.step_size, refine.weight,
                                                    radius_sum=cfg.cost.radius_sum, epsilon=margin)))
                    for planner, margin in grid for seed, game in zip(seeds, games)}
        runs = closed_loop_sets(policies, sets, cfg.model.history, f"lambda {lam:g}" if progress else None)
        for planner, margin in grid:
            point: dict[str, Any] = {"planner": str(planner), "lambda": lam, "margin": margin, "seeds": seeds}
            for name in sets:
                rows = [runs[name][planner, margin, seed][0] for seed in seeds]
                point[name] = {"collision_rate": _spread([r["collision_rate"] for r in rows]),
                               "nav_time": _spread([r["nav_time"] for r in rows]), "episodes": rows[0]["episodes"]}
            points.append(point)
    return points


def pareto_front(points: Sequence[Mapping[str, Any]], case_set: str) -> list[Mapping[str, Any]]:
    """The points of ``case_set`` that no other point beats on both mean collision rate and mean nav time
    (lower is better on each, strictly on one), in order of nav time.

    >>> p = lambda planner, c, t: {"planner": planner, "s": {"collision_rate": {"mean": c}, "nav_time": {"mean": t}}}
    >>> [q["planner"] for q in pareto_front([p("a", 0.1, 12), p("b", 0.2, 10), p("c", 0.3, 12)], "s")]
    ['b', 'a']
    """
    def key(q):
        return q[case_set]["collision_rate"]["mean"], q[case_set]["nav_time"]["mean"]

    front = [q for q in points if not any(
        key(o)[0] <= key(q)[0] and key(o)[1] <= key(q)[1] and key(o) != key(q) for o in points)]
    return sorted(front, key=lambda q: key(q)[1])
