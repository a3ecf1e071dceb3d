"""The CrowdNav stages of the game pipeline: the expert, its demonstrations, and the test in open and closed loop.

The training stages are :mod:`gtfp.pipeline.training`'s; these are the ones only CrowdNav has,
each taking the typed sections of :class:`~gtfp.pipeline.config.CrowdNavGameConfig`:

1. :func:`make_expert` and :func:`demonstrations`: the demonstrator's episodes (cached in the run
   folder) cut into train / val / test windows, split by episode;
2. :func:`make_forecaster` / :func:`make_planner`: the networks the training stages build;
3. :func:`expert_closed_loop` and :func:`evaluate_game`: the plan x forecast matrix on the test
   windows, and the planners driving the robot on CrowdNav's fixed test cases next to the expert;
4. :func:`scene_figures` and :func:`closed_loop_gifs`: the paper's Fig. 4-6 and one animated test case.
"""
from __future__ import annotations

import hashlib
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase

from gtfp.atomic import DamagedArtifact, load_json, save_json_atomic
from gtfp.config import digest
from gtfp.data.demonstrations import DemoConfig, load_demonstrations, make_windows, split_episodes
from gtfp.envs import CrowdNavConfig, render_episode
from gtfp.envs.outcome import SUCCESS
from gtfp.envs.transforms import PositionHistory
from gtfp.eval.closed_loop import evaluate_cases
from gtfp.eval.open_loop import OpenLoopResult, evaluate_open_loop
from gtfp.eval.plots import SCENE_KINDS, pick_contrast_case, plot_scenes, select_scenes
from gtfp.modules.forecaster import Forecaster
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.planner import Planner
from gtfp.modules.robot_policies import ORCARobotPolicy
from gtfp.modules.sarl import EXPERT_WEIGHTS, SARLPolicy
from gtfp.pipeline.config import CostSection, CrowdNavEvalSection, CrowdNavModelSection, DemoSection, ExpertSection

__all__ = [
    "closed_loop",
    "closed_loop_gifs",
    "demonstrations",
    "evaluate_game",
    "expert_closed_loop",
    "make_expert",
    "make_forecaster",
    "make_planner",
    "scene_figures",
]


def make_expert(expert: ExpertSection, env: CrowdNavConfig):
    """``(policy, policy_id)``: the demonstrator and a string that identifies its behaviour (cache keys)."""
    if expert.policy == "orca":
        return (ORCARobotPolicy(expert.orca_safety_space, time_step=env.time_step),
                f"orca:{expert.orca_safety_space}")
    path = EXPERT_WEIGHTS if expert.policy == "sarl" else Path(expert.policy)
    if not path.is_file():
        raise FileNotFoundError(f"expert.policy={expert.policy!r}: no SARL weights at {path}; train them with "
                                "recipes/train_sarl.py or pass expert.policy=orca")
    policy = SARLPolicy.from_checkpoint(path, config=env)
    policy.low_precision = expert.low_precision
    weights = hashlib.sha1(path.read_bytes()).hexdigest()[:16]
    return policy, f"sarl:{weights}:{'bf16' if expert.low_precision else 'fp32'}"


def make_forecaster(model: CrowdNavModelSection) -> Forecaster:
    return Forecaster(history_len=model.history, horizon=model.horizon, hidden=model.hidden,
                      robot_context=model.forecaster_robot_context)


def make_planner(model: CrowdNavModelSection) -> Planner:
    return Planner(history_len=model.history, horizon=model.horizon, hidden=model.hidden)


def demonstrations(demo: DemoSection, model: CrowdNavModelSection, env: CrowdNavConfig, expert, expert_id: str,
                   cache_dir: str | Path, *, progress_bar: bool = True) -> dict[str, TensorDictBase]:
    """Train / val / test windows ``[W]`` of the expert's demonstration episodes, split by episode.

    The episodes are collected once per ``(expert, demo, env)`` and cached in ``cache_dir``.
    Raises when a split has no window (too few successful episodes).
    """
    episodes = load_demonstrations(expert, expert_id, DemoConfig(demo.episodes, demo.num_envs, demo.noise, demo.seed),
                                   env, cache_dir=cache_dir, progress=progress_bar)
    ids = split_episodes(episodes.batch_size[0], tuple(demo.split), seed=demo.split_seed)
    data = {name: make_windows(episodes, idx, history=model.history, horizon=model.horizon,
                               keep_failed=demo.keep_failed) for name, idx in ids.items()}
    empty = [name for name, windows in data.items() if windows.shape[0] == 0]
    if empty:
        raise RuntimeError(f"no windows in split(s) {empty}: too few successful demonstration episodes "
                           f"({int((episodes['event'] == SUCCESS).sum())} of {episodes.batch_size[0]})")
    return data


def closed_loop(policy, cases: TensorDictBase, env: CrowdNavConfig, history: int | None) -> tuple[dict, torch.Tensor]:
    """CrowdNav's metrics of ``policy`` on ``cases`` and each case's event (position histories when ``history``)."""
    transform = PositionHistory(window=history) if history is not None else None
    metrics, outcomes, _ = evaluate_cases(policy, cases, config=env, transform=transform)
    return metrics.to_json(), outcomes["event"]


def expert_closed_loop(path: str | Path, expert, expert_id: str, cases: TensorDictBase,
                       env: CrowdNavConfig) -> tuple[dict, float]:
    """The expert's closed-loop metrics on ``cases`` and the seconds they took, computed once and kept at ``path``.

    A reused result reports the time it took to make (the timing rule of :mod:`gtfp.pipeline.training`).
    """
    path = Path(path)
    key = digest({"expert": expert_id, "cases": cases.get("seed").tolist(), "env": env.__dict__})
    if path.exists() or path.with_name(f".{path.name}.sha256").exists():
        try:
            saved = load_json(path)
            if saved.get("key") == key:
                return saved["metrics"], saved["time_s"]
        except DamagedArtifact as err:
            print(f"{err.path} is damaged ({err.why}); recomputing it", flush=True)
    start = time.perf_counter()
    metrics, _ = closed_loop(expert, cases, env, None)
    seconds = time.perf_counter() - start
    save_json_atomic({"key": key, "metrics": metrics, "time_s": seconds}, path)
    return metrics, seconds


def evaluate_game(windows: TensorDictBase, cases: TensorDictBase, env: CrowdNavConfig, model: CrowdNavModelSection,
                  cost: CostSection, eval_section: CrowdNavEvalSection, mle, nom, adv, safe):
    """The test of one game: the open-loop result and per-window values on ``windows``, and both
    planners driving the robot on ``cases``.

    Returns ``(result, per_window, closed, events, policies)``: :class:`OpenLoopResult`, the
    per-window TensorDict of :func:`evaluate_open_loop`, ``closed[planner]`` metrics,
    ``events[planner] [E]`` and the two closed-loop policies (for the GIFs).
    """
    result, per_window = evaluate_open_loop(
        windows, mle_forecaster=mle, adv_forecaster=adv, nom_planner=nom, safe_planner=safe,
        radius_sum=cost.radius_sum, epsilon=cost.epsilon, goal_step=env.robot_v_pref * env.time_step,
        batch_size=eval_section.batch_size)
    policies = {"nom_planner": PlanningPolicy(mle, nom, time_step=env.time_step),
                "safe_planner": PlanningPolicy(adv, safe, time_step=env.time_step)}
    closed, events = {}, {}
    for name, policy in policies.items():
        closed[name], events[name] = closed_loop(policy, cases, env, model.history)
    return result, per_window, closed, events, policies


def scene_figures(windows: TensorDictBase, per_window: TensorDictBase, result: OpenLoopResult, count: int,
                  cost: CostSection, plots: Path) -> list[Path]:
    """The paper's Fig. 4-6 (``count`` test windows each) under ``plots``; none when ``count`` is 0."""
    if count == 0:
        return []
    names = {"o1": "fig4_o1.png", "o2": "fig5_o2.png", "o3": "fig6_o3.png"}
    eligible = windows.get(("humans", "history_mask")).flatten(1).all(-1)
    return [plot_scenes(windows, per_window, select_scenes(per_window, kind, count, episode=windows.get("episode"),
                                                           eligible=eligible),
                        plots / names[kind], kind, result=result, radius_sum=cost.radius_sum)
            for kind in SCENE_KINDS]


def closed_loop_gifs(policies: dict, events: dict, cases: TensorDictBase, env: CrowdNavConfig,
                     model: CrowdNavModelSection, plots: Path) -> list[Path]:
    """One test case where Nom collides and Safe succeeds (when there is one), animated for both planners."""
    k = pick_contrast_case(events["nom_planner"], events["safe_planner"])
    forecast_names = {"nom_planner": "mle", "safe_planner": "adv"}
    written = []
    for name, policy in policies.items():
        _, _, rollout = evaluate_cases(policy, cases[k:k + 1], config=env, record=True,
                                       transform=PositionHistory(window=model.history))
        plan_name = name.removesuffix("_planner")
        written.append(render_episode(
            rollout, plots / f"closed_loop_{plan_name}.gif", batch_index=0, time_step=env.time_step,
            plans={plan_name: rollout["robot", "plan"][0]},
            forecasts={forecast_names[name]: rollout["humans", "forecast"][0]},
            title=f"{name}, test case {k}"))
    return written
