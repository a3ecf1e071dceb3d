"""The CrowdNav stages of the game pipeline: the expert, its demonstrations, and the test in open and closed loop.

The training stages are :mod:`gtfp.pipeline.training`'s; these are the ones only CrowdNav has,
each taking the typed sections of :class:`~gtfp.pipeline.config.CrowdNavGameConfig`:

1. :func:`demonstrations`: the demonstrator's episodes (cached in the run folder) cut into train /
   val / test windows, split by episode (the expert and the networks are
   :mod:`gtfp.pipeline.factories`'); :func:`seed_demonstrations` gives every seed its own, with ``--ray``
   collecting them side by side;
2. :func:`case_sets`, :func:`expert_closed_loop` and :func:`evaluate_game`: the plan x forecast
   matrix on the test windows, and the planners driving the robot on CrowdNav's fixed test cases
   and on the stress suite's, next to the expert (and, by :func:`planning_policies`, the same
   planners refining each plan against their forecasts);
3. :func:`panel_figures` and :func:`closed_loop_gifs`: the paper's Fig. 4-6 and one animated test case.
"""
from __future__ import annotations

import functools
import time
from pathlib import Path
from collections.abc import Hashable
from typing import Any, Callable, Mapping, Sequence

import torch
from tqdm.auto import tqdm
from tensordict import TensorDictBase

from gtfp.config import load_config
from gtfp.data import DemoConfig, load_demonstrations, make_windows, split_episodes
from gtfp.data.demonstrations import demonstrations_entry
from gtfp.envs import CrowdNavConfig, crowdnav_cases, render_episode
from gtfp.envs.render import recorded_modes
from gtfp.envs.scenarios import STRESS_SCENARIOS, scenario_cases, scenario_config
from gtfp.envs.outcome import SUCCESS
from gtfp.envs.transforms import PositionHistory
from gtfp.eval.closed_loop import evaluate_policies
from gtfp.eval.open_loop import OpenLoopResult, evaluate_open_loop
from gtfp.eval.plots import PANEL_KINDS, pick_contrast_case, plot_panels, select_panels
from gtfp.model_ids import PLANNERS, RISK_PLANNERS, ModelId
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.pipeline.config import (CostSection, CrowdNavEvalSection, CrowdNavGameConfig, CrowdNavModelSection,
                                  ExpertSection, OnlineSection)
from gtfp.pipeline.factories import make_expert, make_refiner
from gtfp.pipeline.online import load_selected
from gtfp.pipeline.run_folder import load_results, results_key, save_results
from gtfp.pipeline.stage_pool import Deferred, StagePool
from gtfp.pipeline.sweep import SweepTask, run_sweep
from gtfp.threads import torch_threads
from gtfp.pipeline.training import TrainedGame, load_trained_game

__all__ = [
    "case_counts",
    "case_sets",
    "closed_loop_gifs",
    "closed_loop_sets",
    "demonstrations",
    "evaluate_game",
    "expert_closed_loop",
    "expert_closed_loop_stage",
    "start_expert_closed_loop",
    "planning_policies",
    "seed_demonstrations",
    "panel_figures",
    "TRAINED_POLICIES",
    "trained_policy",
    "trained_seeds",
]

TRAINED_POLICIES = (*(p.short for p in (*PLANNERS, *RISK_PLANNERS)),
                    *(f"{p.short}_online" for p in (*PLANNERS, *RISK_PLANNERS)))
"""What :func:`trained_policy` loads from a run folder (``*_online``: after the on-policy rounds; ``risk_*``: the
risk-aware planners of a K-mode run)."""


def demonstrations(demo: DemoConfig, model: CrowdNavModelSection, env: CrowdNavConfig, expert, expert_id: str,
                   cache_dir: str | Path, *, progress_bar: bool = True, workers: int = 0) -> dict[str, TensorDictBase]:
    """Train / val / test windows ``[W]`` of the expert's demonstration episodes, split by episode.

    The episodes are collected once per ``(expert, demo, env)`` and cached in ``cache_dir``, in this
    process or through a ``RayCollector`` of ``workers`` workers (the same episodes).
    Raises when a split has no window (too few successful episodes).
    """
    episodes = load_demonstrations(expert, expert_id, demo,
                                   env, cache_dir=cache_dir, progress=progress_bar, workers=workers)
    ids = split_episodes(episodes.batch_size[0], tuple(demo.split), seed=demo.split_seed)
    data = {name: make_windows(episodes, idx, history=model.history, horizon=model.horizon,
                               keep_failed=demo.keep_failed) for name, idx in ids.items()}
    empty = [name for name, windows in data.items() if windows.shape[0] == 0]
    if empty:
        raise RuntimeError(f"no windows in split(s) {empty}: too few successful demonstration episodes "
                           f"({int((episodes['event'] == SUCCESS).sum())} of {episodes.batch_size[0]})")
    return data


def seed_demonstrations(cfg: CrowdNavGameConfig, expert, expert_id: str, cache_dir: str | Path, *,
                        workers: int = 0, tasks: bool = False) -> dict[int, dict[str, TensorDictBase]]:
    """Each seed of ``cfg.seeds``'s windows (:func:`demonstrations`): one collection per distinct demo config, one
    for all seeds or, with ``demo.per_seed``, one each.

    With ``tasks`` (``--ray``: a connected cluster), the collections missing from ``cache_dir`` first run side by
    side, each a Ray task of ``cfg.num_threads`` CPUs that writes its cache entry, instead of one after another in
    this process; the entries are those this process would write (SARL's values do not depend on its thread
    count), and are then read as any cached ones. ``workers``: a ``RayCollector`` per collection instead.
    """
    demos = {demo.seed: demo for demo in (cfg.demo.for_seed(seed) for seed in cfg.seeds)}
    missing = [demo for demo in demos.values()
               if not demonstrations_entry(cache_dir, expert_id, demo, cfg.env).exists()]
    if tasks and not workers and len(missing) > 1:
        def collect(demo: DemoConfig) -> None:
            policy, policy_id = make_expert(cfg.expert, cfg.env, threads=cfg.num_threads)
            load_demonstrations(policy, policy_id, demo, cfg.env, cache_dir=cache_dir, progress=False)

        run_sweep(collect, [SweepTask(f"demonstrations {demo.seed}", Path(cache_dir), {"demo": demo})
                            for demo in missing], num_cpus=cfg.num_threads)
    collected = {key: demonstrations(demo, cfg.model, cfg.env, expert, expert_id, cache_dir,
                                     progress_bar=cfg.progress_bar, workers=workers) for key, demo in demos.items()}
    return {seed: collected[cfg.demo.for_seed(seed).seed] for seed in cfg.seeds}


def case_sets(env: CrowdNavConfig, episodes: int, stress_episodes: int) -> dict[str, tuple[CrowdNavConfig, TensorDictBase]]:
    """The closed-loop test: ``"standard"`` (CrowdNav's first ``episodes`` test cases under ``env``) and,
    when ``stress_episodes``, every stress scenario's first ``stress_episodes`` test cases (:mod:`gtfp.envs.scenarios`),
    each as ``(config, cases)``."""
    sets = {"standard": (env, crowdnav_cases(env.scenario, "test", episodes, config=env))}
    if stress_episodes:
        for name in STRESS_SCENARIOS:
            config = scenario_config(name, env)
            sets[name] = (config, scenario_cases(name, "test", stress_episodes, config=config))
    return sets


def case_counts(sets: Mapping[str, tuple[CrowdNavConfig, TensorDictBase]],
                online: OnlineSection | None = None) -> dict[str, int]:
    """``{set: episodes}`` of :func:`case_sets`: what every closed-loop row of the run must count
    (:func:`~gtfp.pipeline.run_folder.check_results`); with ``online``, also its rounds' val rows
    (``val_rounds``: ``online.val_episodes`` val cases each)."""
    counts = {name: int(cases.shape[0]) for name, (_, cases) in sets.items()}
    return counts if online is None else {**counts, "val_rounds": online.val_episodes}


def _closed_loop_set(policies: Mapping[Hashable, Any], name: str, config: CrowdNavConfig, cases: TensorDictBase,
                     history: int | None, progress: str | None, threads: int | None) -> dict[Hashable, tuple[dict, torch.Tensor]]:
    transform = PositionHistory(history=history) if history is not None else None
    runs = evaluate_policies(policies, cases, config=config, transform=transform,
                             progress=progress and f"{progress}: {name}", policy_threads=threads)
    return {key: (metrics.to_json(), outcomes["event"]) for key, (metrics, outcomes, _) in runs.items()}


def closed_loop_sets(policies: Mapping[Hashable, Any], sets: Mapping[str, tuple[CrowdNavConfig, TensorDictBase]],
                     history: int | None, progress: str | None = None,
                     threads: int | None = None) -> dict[str, dict[Hashable, tuple[dict, torch.Tensor]]]:
    """Every policy's closed-loop metrics and per-case events on every case set of :func:`case_sets`,
    ``{set: {policy: (metrics, events [E])}}``: all the policies in one env per set
    (:func:`~gtfp.eval.closed_loop.evaluate_policies`; position histories of ``history`` steps when given; their
    calls on ``threads``), with a progress bar per set, ``<progress>: <set>``, when ``progress`` is given."""
    return {name: _closed_loop_set(policies, name, config, cases, history, progress, threads)
            for name, (config, cases) in sets.items()}


def expert_closed_loop(path: str | Path, expert, expert_id: str, sets: Mapping[str, tuple[CrowdNavConfig, TensorDictBase]],
                       *, progress_bar: bool = False) -> tuple[dict, float]:
    """The expert's closed-loop metrics on every case set of :func:`case_sets` (``name -> metrics``) and the
    seconds they took, computed once and kept at ``path`` (with ``progress_bar``, a bar per set).

    A reused result reports the time it took to make (the timing rule of :mod:`gtfp.pipeline.training`),
    and is checked like every finished result (:func:`~gtfp.pipeline.run_folder.load_results`).
    """
    key = results_key(None, expert=expert_id, sets={name: {"cases": cases.get("seed").tolist(), "env": config.__dict__}
                                                    for name, (config, cases) in sets.items()})
    saved = load_results(path, key, episodes=case_counts(sets))
    if saved is not None:
        return saved["metrics"], saved["time_s"]
    start = time.perf_counter()
    runs = closed_loop_sets({"expert": expert}, sets, None, "expert closed loop" if progress_bar else None)
    metrics = {name: run["expert"][0] for name, run in runs.items()}
    seconds = time.perf_counter() - start
    save_results(path, key, {"metrics": metrics, "time_s": seconds})
    return metrics, seconds


def expert_closed_loop_stage(path: str | Path, expert: ExpertSection, env: CrowdNavConfig,
                             sets: Mapping[str, tuple[CrowdNavConfig, TensorDictBase]],
                             threads: int | None = None) -> tuple[dict, float]:
    """:func:`expert_closed_loop` of the expert ``expert`` describes, built here on ``threads`` threads: the
    form a side process runs, which gets the expert's config rather than its network."""
    policy, policy_id = make_expert(expert, env, threads=threads)
    return expert_closed_loop(path, policy, policy_id, sets)


def start_expert_closed_loop(pool: StagePool, path: str | Path, cfg: CrowdNavGameConfig, expert, expert_id: str,
                             sets: Mapping[str, tuple[CrowdNavConfig, TensorDictBase]]) -> Callable[[], tuple[dict, float]]:
    """:func:`expert_closed_loop`, started in ``pool``'s side process when it has one (on ``cfg.num_threads``
    threads, beside the first seed's training), else run here now (on ``expert``'s threads, with its bars).

    Returns ``() -> (metrics, seconds)``, which waits for a side process's.
    """
    if pool.workers:
        stage = pool.submit(expert_closed_loop_stage, path, cfg.expert, cfg.env, sets, cfg.num_threads)
        print("expert closed loop: in a side process, beside the training", flush=True)
    else:
        stage = Deferred(expert_closed_loop, (path, expert, expert_id, sets), {"progress_bar": cfg.progress_bar})
        stage.result()
    return functools.partial(pool.take, stage)


def evaluate_game(windows: TensorDictBase, sets: Mapping[str, tuple[CrowdNavConfig, TensorDictBase]],
                  model: CrowdNavModelSection, cost: CostSection, eval_section: CrowdNavEvalSection, game: TrainedGame,
                  *, progress_bar: bool = False, threads: int | None = None, pool: StagePool | None = None,
                  planners: Sequence[str] | None = None):
    """The test of one game: the open-loop result and per-window values on ``windows``, and every planner
    (the Nom-, Cost- and Safe-Planner; only those named in ``planners`` when given) driving the robot on every
    closed-loop case set of :func:`case_sets`.
    The models' passes run on ``threads`` (None: the caller's), the env and every sum on the caller's. With a
    ``pool`` that has workers, the open loop and each set's closed loop are stages shared between it and this
    process (:meth:`~gtfp.pipeline.stage_pool.StagePool.take_all`), each on one thread: the same values.

    Returns ``(result, per_window, closed, events, policies)``: :class:`OpenLoopResult`, the
    per-window TensorDict of :func:`evaluate_open_loop`, ``closed[set][planner]`` metrics,
    ``events[set][planner] [E]`` and the closed-loop policies of :func:`planning_policies` (for the GIFs).
    """
    env = sets["standard"][0]
    open_loop = dict(mle_forecaster=game.mle, adv_forecaster=game.adv, nom_planner=game.nom, safe_planner=game.safe,
                     cost_planner=game.cost, risk_planners=game.risk_by_short(), radius_sum=cost.radius_sum,
                     epsilon=cost.epsilon, goal_step=env.robot_v_pref * env.time_step,
                     batch_size=eval_section.batch_size)
    pairs = {name: pair for name, pair in game.pairs().items() if planners is None or name in planners}
    policies = planning_policies(pairs, env, make_refiner(eval_section.refine, cost))
    if pool is not None and pool.workers:  # the open loop and each set's closed loop shared with the side process
        stages = [pool.submit(evaluate_open_loop, windows, **open_loop, threads=1),
                  *(pool.submit(_closed_loop_set, policies, name, config, cases, model.history, None, 1)
                    for name, (config, cases) in sets.items())]
        if progress_bar:
            print(f"evaluation: the open loop and {len(sets)} closed-loop sets, shared with a side process", flush=True)
        with torch_threads(1):
            (result, per_window), *per_set = pool.take_all(stages)
        runs = dict(zip(sets, per_set))
    else:
        result, per_window = evaluate_open_loop(windows, **open_loop, threads=threads)
        runs = closed_loop_sets(policies, sets, model.history, "closed loop" if progress_bar else None, threads=threads)
    closed = {name: {planner: run[0] for planner, run in per_set.items()} for name, per_set in runs.items()}
    events = {name: {planner: run[1] for planner, run in per_set.items()} for name, per_set in runs.items()}
    return result, per_window, closed, events, policies


def panel_figures(windows: TensorDictBase, per_window: TensorDictBase, result: OpenLoopResult, count: int,
                  cost: CostSection, plots: Path) -> list[Path]:
    """The paper's Fig. 4-6 (``count`` test windows each) under ``plots``; none when ``count`` is 0."""
    if count == 0:
        return []
    names = {"o1": "fig4_o1.png", "o2": "fig5_o2.png", "o3": "fig6_o3.png"}
    eligible = windows.get(("humans", "history_mask")).flatten(1).all(-1)
    return [plot_panels(windows, per_window, select_panels(per_window, kind, count, episode=windows.get("episode"),
                                                           eligible=eligible),
                        plots / names[kind], kind, result=result, radius_sum=cost.radius_sum)
            for kind in PANEL_KINDS]


def planning_policies(pairs: Mapping[str, tuple[Any, Any]], env: CrowdNavConfig, refiner=None) -> dict:
    """``{planner: PlanningPolicy}`` of each ``planner: (forecaster, planner)`` pair and, with a ``refiner``
    (:meth:`RefineSection.refiner`), the same pairs refining their plans, as ``<planner>_refined``."""
    policies = {name: PlanningPolicy(f, p, time_step=env.time_step) for name, (f, p) in pairs.items()}
    if refiner is not None:
        policies.update({f"{name}_refined": PlanningPolicy(f, p, time_step=env.time_step, refiner=refiner)
                         for name, (f, p) in pairs.items()})
    return policies


def _set_gifs(policies: dict, events: dict, set_name: str, config: CrowdNavConfig, cases: TensorDictBase,
              history: int, plots: Path) -> list[Path]:
    """:func:`closed_loop_gifs` of one case set."""
    k = pick_contrast_case(events["nom_planner"], events["safe_planner"])
    runs = evaluate_policies({str(p): policies[str(p)] for p in PLANNERS}, cases[k:k + 1], config=config,
                             record=True, transform=PositionHistory(history=history))
    written = []
    for planner in PLANNERS:
        rollout = runs[str(planner)][2]
        stem = f"closed_loop_{planner.short}" if set_name == "standard" else f"closed_loop_{set_name}_{planner.short}"
        written.append(render_episode(
            rollout, plots / f"{stem}.gif", batch_index=0, time_step=config.time_step,
            plans={planner.short: rollout["robot", "plan"][0]},
            forecasts={planner.forecaster.short: rollout["humans", "forecast"][0]},
            forecast_modes=recorded_modes(rollout, planner.forecaster.short),
            title=f"{planner}, {set_name.replace('_', ' ')} test case {k}"))
    return written


def closed_loop_gifs(policies: dict, events: dict, sets: Mapping[str, tuple[CrowdNavConfig, TensorDictBase]],
                     model: CrowdNavModelSection, plots: Path, *, progress_bar: bool = False,
                     pool: StagePool | None = None) -> Callable[[], list[Path]]:
    """Per case set, one test case where Nom collides and Safe succeeds (when there is one), animated for
    every raw planner with its forecasts (every mode of a K-mode one) and plans: ``closed_loop_<set>_<planner>.gif`` (no set in the
    name for the standard cases).

    Returns ``() -> paths``, which draws them: with a ``pool`` that has workers, each set is a stage shared between
    it and this process, started now (so that the caller can draw something else meanwhile); else they are drawn
    when it is called, a bar per set with ``progress_bar``.
    """
    if pool is None or not pool.workers:
        def draw() -> list[Path]:
            return [path for name, (config, cases) in tqdm(sets.items(), desc="closed-loop GIFs", unit="set",
                                                           disable=not progress_bar)
                    for path in _set_gifs(policies, events[name], name, config, cases, model.history, plots)]
        return draw
    stages = [pool.submit(_set_gifs, {str(p): policies[str(p)] for p in PLANNERS}, events[name], name, config, cases,
                          model.history, plots) for name, (config, cases) in sets.items()]
    return lambda: [path for paths in pool.take_all(stages) for path in paths]


def trained_policy(out: str | Path, which: str, seed: int, *,
                   refine: bool = False) -> tuple[PlanningPolicy, CrowdNavGameConfig]:
    """The closed-loop policy of a finished pipeline run: ``"nom"`` or ``"cost"`` (the Nom- or Cost-Planner on the
    MLE-Forecaster) or ``"safe"`` (the Safe-Planner on the Adv-Forecaster) of ``seed``, from ``out/seed_<seed>``'s selected
    checkpoints (verified; :func:`~gtfp.pipeline.training.load_trained_game`), and the run's config
    (``out/config.yaml``); a K-mode run's ``"risk_mean"`` / ``"risk_cvar"`` / ``"risk_max"`` (its risk-aware planners on the
    MLE-Forecaster) too. ``"nom_online"`` / ``"cost_online"`` / ``"safe_online"`` / ... are the same after the on-policy rounds
    (``online.rounds``), at the round selected on val. With ``refine``, the policy refines its plans by the
    run's ``eval.refine``."""
    out = Path(out)
    if which not in TRAINED_POLICIES:
        raise ValueError(f"trained_policy: which must be one of {TRAINED_POLICIES}, got {which!r}")
    if not (out / "config.yaml").is_file():
        raise FileNotFoundError(f"{out} is not a pipeline run folder (no config.yaml)")
    cfg = load_config(CrowdNavGameConfig, out / "config.yaml")
    seed_dir = out / f"seed_{seed}"
    refiner = make_refiner(cfg.eval.refine, cfg.cost) if refine else None
    if refine and refiner is None:
        raise ValueError(f"{out / 'config.yaml'}: eval.refine.steps is 0, so its planners have no refinement")
    planner_id = ModelId.from_short(which.removesuffix("_online"))
    forecaster, planner = load_trained_game(seed_dir, cfg.game.objective, cfg=cfg).pair(planner_id)
    if which.endswith("_online"):
        load_selected(planner_id, forecaster, planner, seed_dir / f"online_{planner_id}", cfg.online.rounds)
    return PlanningPolicy(forecaster.eval(), planner.eval(), time_step=cfg.env.time_step, refiner=refiner), cfg


def trained_seeds(out: str | Path) -> list[int]:
    """The seeds of a pipeline run folder whose game has been trained (``seed_<n>/game/best.pt``)."""
    return sorted(int(p.parent.parent.name.removeprefix("seed_")) for p in Path(out).glob("seed_*/game/best.pt"))
