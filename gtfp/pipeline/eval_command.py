"""``python -m gtfp.eval``: robot policies on fixed CrowdNav cases or the stress suite, with CrowdNav's metrics.

It lives in the pipeline layer because it reads pipeline run folders (``--run``); ``gtfp/eval/__main__.py``
only runs it.

Examples::

    python -m gtfp.eval --policy orca --scenario circle_crossing --cases test --episodes 500
    python -m gtfp.eval --policy sarl --json sarl_test.json
    python -m gtfp.eval --policy runs/sarl/sarl.pt --scenario square_crossing --render renders/
    python -m gtfp.eval --policy safe --run runs/crowdnav_game --scenario goal_change
    python -m gtfp.eval --policy safe_online --run runs/crowdnav_5 --refine --suite stress
    python -m gtfp.eval --policy sarl orca nom cost safe --run runs/crowdnav_game --suite stress --json stress.json

Policies: ``orca``, ``linear``, ``sarl`` (the committed expert), the path of a SARL checkpoint, and
``nom`` / ``cost`` / ``safe``: the Nom-Planner and the Cost-Planner (on the MLE-Forecaster) and the
Safe-Planner (on the Adv-Forecaster) of a pipeline run folder (``--run``), every trained seed of it (or
``--seeds``); ``nom_online`` / ``cost_online`` / ``safe_online``: the same after its on-policy rounds (``online.rounds``); with
``--refine`` these refine each plan against their forecasts by the run's ``eval.refine``
(:class:`~gtfp.modules.plan_refiner.PlanRefiner`).
Scenarios: CrowdNav's ``circle_crossing`` and ``square_crossing``, and the stress scenarios of
:mod:`gtfp.envs.scenarios`; ``--suite stress`` runs all four stress scenarios. With one policy,
one scenario and one seed the JSON is the metrics; otherwise it is ``results[policy][scenario]``,
each a metric, or with several seeds ``{mean, ci95, std, n, values}`` over them (95 % Student-t);
``--json -`` writes it to stdout (and the progress lines to stderr).

With ``--run`` every policy is evaluated in the run's own env (``env`` of its ``config.yaml``: the
number of humans, their radii, the scenario as the default ``--scenario``), as it was trained; a
planner never meets a crowd its run was not configured for without saying so.

``--replay SCENE`` drives the robot among the replayed pedestrians of an ETH-UCY scene's test split
instead (:mod:`gtfp.eval.replay`), with its own metrics::

    python -m gtfp.eval --replay zara1 --data ../shared/data/eth_ucy --policy recorded straight orca
    python -m gtfp.eval --replay zara1 --run runs/eth_ucy_game --policy cv_refined nom cost safe --refine

Its policies: ``recorded`` (the pedestrian itself), ``straight``, ``orca``, and with an ETH-UCY run folder
(``--run``: ``seed_<n>/<scene>/``) ``cv_refined`` and the scene's held-out ``nom`` / ``cost`` / ``safe``
planners (``--refine``: refined by the run's ``eval.replay.refine``), as the recipe runs them; the data
root is the run's ``data`` unless ``--data`` is given, the episodes the run's first ``eval.replay.episodes``
(``--episodes``: that many; all eligible without a run).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from tensordict.nn import TensorDictModuleBase

from gtfp.atomic import save_text_atomic, write_target
from gtfp.command import DefaultsHelpFormatter
from gtfp.config import load_config
from gtfp.data.replay_tracks import replay_episodes
from gtfp.envs.config import SCENARIOS, CrowdNavConfig
from gtfp.envs.replay import ReplayConfig
from gtfp.envs.scenarios import STRESS_SCENARIOS
from gtfp.envs.cases import SPLITS
from gtfp.envs.transforms import PositionHistory
from gtfp.eval.closed_loop import evaluate_cases, evaluate_policies, scenario_setup
from gtfp.eval.replay import evaluate_replay, replay_baselines, replay_transform
from gtfp.eval.stats import summarize
from gtfp.modules.robot_policies import LinearRobotPolicy, ORCARobotPolicy
from gtfp.modules.sarl import EXPERT_WEIGHTS, SARLPolicy
from gtfp.model_ids import RISK_PLANNERS, ModelId
from gtfp.pipeline.config import ETH_UCY_SCENES, CrowdNavGameConfig, EthUcyGameConfig
from gtfp.pipeline.crowdnav import TRAINED_POLICIES, trained_policy, trained_seeds
from gtfp.pipeline.eth_ucy import replay_policies
from gtfp.pipeline.training import load_trained_game

__all__ = ["main", "make_policy"]

BUILTIN = ("orca", "linear", "sarl")
REPLAY_BUILTIN = ("recorded", "straight", "orca")
"""``--replay`` policies that need no run folder; ``cv_refined`` and the planners need one."""
REPLAY_RUN = ("cv_refined", "nom", "cost", "safe")
REPLAY_PLANNERS = ("nom", "cost", "safe", *(p.short for p in RISK_PLANNERS))
"""The run's planners ``--replay`` drives (the risk-aware ones where the run has them: K > 1 modes)."""
SUITES = {"stress": tuple(STRESS_SCENARIOS)}


def make_policy(name: str, config: CrowdNavConfig, *, safety_space: float = 0.0) -> TensorDictModuleBase:
    """``orca`` / ``linear`` / ``sarl`` (the committed expert) or the path of a SARL checkpoint."""
    if name == "orca":
        return ORCARobotPolicy(safety_space, time_step=config.time_step)
    if name == "linear":
        return LinearRobotPolicy()
    path = EXPERT_WEIGHTS if name == "sarl" else Path(name)
    if not path.is_file():
        raise SystemExit(f"--policy: {name!r} is none of {BUILTIN + TRAINED_POLICIES} nor an existing checkpoint file")
    return SARLPolicy.from_checkpoint(path, config=config)


def run_env(run: Path, parser: argparse.ArgumentParser) -> CrowdNavConfig:
    """The env a pipeline run folder was trained in (``env`` of ``run/config.yaml``); a one-line error
    when ``run`` is no run folder or its config is unreadable."""
    path = run / "config.yaml"
    if not path.is_file():
        parser.error(f"--run {run} is not a pipeline run folder (no config.yaml)")
    try:
        env = load_config(CrowdNavGameConfig, path).env
    except (OSError, ValueError) as err:
        parser.error(f"--run: {err}")
    changed = {f.name: getattr(env, f.name) for f in dataclasses.fields(env)
               if getattr(env, f.name) != getattr(CrowdNavConfig(), f.name)}
    if changed:
        print(f"env of {path}: " + ", ".join(f"{k}={v}" for k, v in changed.items()), file=sys.stderr)
    return env


def _render(rollout, directory: Path, count: int, prefix: str, time_step: float) -> list[Path]:
    from gtfp.envs.render import render_episode

    written = []
    for k in range(min(count, rollout.shape[0])):
        overlays = {}
        if ("robot", "plan") in rollout.keys(True):  # a planning policy: its plans and forecasts, at every step
            overlays = dict(plans={"plan": rollout["robot", "plan"][k]},
                            forecasts={"forecast": rollout["humans", "forecast"][k]})
        written.append(render_episode(rollout, directory / f"{prefix}_{k:03d}.gif", batch_index=k,
                                      time_step=time_step, **overlays))
    return written


def _policies(args, parser, config: CrowdNavConfig) -> dict[str, list[tuple[int | None, Any, int | None]]]:
    """``name -> [(seed, policy, history window)]``: one entry per seed for a run's planner, one otherwise."""
    out = {}
    for name in args.policy:
        if name not in TRAINED_POLICIES:
            try:
                out[name] = [(None, make_policy(name, config, safety_space=args.safety_space), None)]
            except ValueError as err:
                parser.error(f"--policy: {err}")
            continue
        if args.run is None:
            parser.error(f"--policy {name} needs --run, the pipeline run folder it was trained in")
        seeds = args.seeds or trained_seeds(args.run)
        if not seeds:
            parser.error(f"--run {args.run}: no seed with a trained game (seed_<n>/game/best.pt)")
        try:
            runs = [trained_policy(args.run, name, seed, refine=args.refine) for seed in seeds]
        except (FileNotFoundError, ValueError, RuntimeError) as err:
            parser.error(f"--policy {name}: {err}")
        out[name] = [(seed, policy, cfg.model.history) for seed, (policy, cfg) in zip(seeds, runs)]
    return out


def _evaluate(policies: dict[str, list[tuple[int | None, Any, int | None]]], scenario: str, args,
              base: CrowdNavConfig) -> dict[tuple[str, int | None], tuple]:
    """``{(name, seed): (metrics, outcomes, rollout)}`` of every policy on ``scenario``'s cases: a run's planners
    (every seed) in one env per history window (:func:`~gtfp.eval.closed_loop.evaluate_policies`), each built-in
    policy alone."""
    config, cases = scenario_setup(scenario, split=args.cases, episodes=args.episodes, config=base)
    record = args.render is not None
    groups: dict[int | None, dict] = {}
    for name, runs in policies.items():
        for seed, policy, history in runs:
            groups.setdefault(history, {})[name, seed] = policy
    done = {}
    for history, group in groups.items():
        if history is None:
            done.update({key: evaluate_cases(policy, cases, config=config, record=record) for key, policy in group.items()})
        else:
            done.update(evaluate_policies(group, cases, config=config, transform=PositionHistory(history=history),
                                          record=record))
    return done


def _emit(result: Any, args) -> None:
    """Write ``result`` where ``--json`` says (``-``: stdout)."""
    if args.json == Path("-"):
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
    elif args.json is not None:
        save_text_atomic(json.dumps(result, indent=2) + "\n", args.json)


def replay_main(args, parser: argparse.ArgumentParser) -> dict:
    """``--replay SCENE``: each policy (and each seed of a run's planners) on the scene's replay test episodes."""
    known = (*REPLAY_BUILTIN, *REPLAY_RUN, *REPLAY_PLANNERS[3:])
    unknown = [p for p in args.policy if p not in known]
    if unknown:
        parser.error(f"--policy with --replay: {unknown} are none of {known}")
    for flag, given in (("--scenario", args.scenario), ("--suite", args.suite), ("--render", args.render)):
        if given is not None:
            parser.error(f"{flag} is CrowdNav's; --replay runs an ETH-UCY scene")
    need_run = [p for p in args.policy if p in REPLAY_RUN or p in REPLAY_PLANNERS]
    if need_run and args.run is None:
        parser.error(f"--policy {' '.join(need_run)} with --replay needs --run, an ETH-UCY pipeline run folder")
    if args.refine and not set(args.policy) & set(REPLAY_PLANNERS):
        parser.error(f"--refine refines the planners of a --run ({', '.join(REPLAY_PLANNERS)}); none was given")
    cfg = None
    if args.run is not None:
        if not (args.run / "config.yaml").is_file():
            parser.error(f"--run {args.run} is not a pipeline run folder (no config.yaml)")
        try:
            cfg = load_config(EthUcyGameConfig, args.run / "config.yaml")
        except (OSError, ValueError) as err:
            parser.error(f"--run: {err} (an ETH-UCY run folder of recipes/eth_ucy_game.py?)")
    root = args.data if args.data is not None else (Path(cfg.data) if cfg is not None else None)
    if root is None:
        parser.error("--replay needs --data, the ETH-UCY folder, or a --run whose config names it")
    count = args.episodes if args.episodes is not None else (cfg.eval.replay.episodes or None) if cfg else None
    if count is not None and count < 1:
        parser.error(f"--episodes must be >= 1, got {count}")
    try:
        found = replay_episodes(root, args.replay, "test", count=count, seed=0, at_most=True)
    except (FileNotFoundError, ValueError) as err:
        parser.error(f"--replay {args.replay}: {err}")
    episodes = found.episodes
    report = sys.stderr if args.json == Path("-") else sys.stdout
    print(f"{args.replay}: {episodes.batch_size[0]} of {found.eligible} eligible test episodes ({found.too_fast} too "
          f"fast, {found.stationary} stationary, {found.in_contact} in contact excluded)", file=report)
    runs: dict[str, list[tuple[int | None, Any, ReplayConfig]]] = {}
    if cfg is None:
        baselines = replay_baselines(episodes, ReplayConfig())
    else:
        baselines = replay_policies(None, episodes, cfg.eval, cfg.model, cfg.cost, cfg.windows)
        seeds = args.seeds or sorted(int(p.parent.parent.parent.name.removeprefix("seed_"))
                                     for p in args.run.glob(f"seed_*/{args.replay}/game/best.pt"))
        planners = [p for p in args.policy if p in REPLAY_PLANNERS]
        if planners and not seeds:
            parser.error(f"--run {args.run}: no seed with a trained game for {args.replay} "
                         f"(seed_<n>/{args.replay}/game/best.pt)")
        if args.refine and not cfg.eval.replay.refine.steps:
            parser.error(f"{args.run / 'config.yaml'}: eval.replay.refine.steps is 0, so its planners have no refinement")
        for seed in seeds if planners else ():
            try:
                game = load_trained_game(args.run / f"seed_{seed}" / args.replay, cfg.game.objective, cfg=cfg)
            except (FileNotFoundError, ValueError, RuntimeError) as err:
                parser.error(f"--run, seed {seed}: {err}")
            built = replay_policies(game, episodes, cfg.eval, cfg.model, cfg.cost, cfg.windows)
            for name in planners:
                key = str(ModelId.from_short(name)) + ("_refined" if args.refine else "")
                if key not in built:
                    parser.error(f"--policy {name}: {args.run} has no {ModelId.from_short(name)} (the risk-aware "
                                 "planners are trained with model.modes > 1)")
                runs.setdefault(name, []).append((seed, *built[key]))
    for name in args.policy:
        if name not in runs:
            if name not in baselines:
                parser.error(f"--policy {name}: the run's eval.replay.refine.steps is 0, so there is no {name}")
            runs[name] = [(None, *baselines[name])]
    results: dict[str, Any] = {}
    history = cfg.model.HISTORY if cfg is not None else 8
    for name in args.policy:
        per_seed = []
        for seed, policy, config in runs[name]:
            metrics, _ = evaluate_replay(policy, episodes, config=config, transform=replay_transform(history))
            tag = ("" if seed is None else f", seed {seed}") + (", refined" if args.refine and seed is not None else "")
            print(f"policy {name}{tag}, {args.replay} replay: {metrics.summary()}", file=report)
            per_seed.append(metrics.to_json())
        results.setdefault(name, {})[args.replay] = per_seed[0] if len(per_seed) == 1 else summarize(per_seed)
    single = len(args.policy) == 1 and len(runs[args.policy[0]]) == 1
    result = results[args.policy[0]][args.replay] if single else results
    _emit(result, args)
    return result


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m gtfp.eval", description=__doc__.splitlines()[0],
                                     formatter_class=DefaultsHelpFormatter)
    parser.add_argument("--policy", nargs="+", default=None,
                        help=f"one or more of {BUILTIN + TRAINED_POLICIES} or SARL checkpoint paths (default sarl); "
                             f"with --replay of {REPLAY_BUILTIN + REPLAY_RUN} (default: those the arguments allow)")
    parser.add_argument("--replay", choices=ETH_UCY_SCENES, default=None,
                        help="drive the robot among this ETH-UCY scene's replayed test pedestrians instead")
    parser.add_argument("--data", type=Path, default=None, help="with --replay: the ETH-UCY folder (default: the --run's)")
    parser.add_argument("--run", type=Path, default=None, help="the pipeline run folder of --policy nom, cost, safe, ...")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="the --run seeds (default: all trained)")
    parser.add_argument("--refine", action="store_true",
                        help="the --run planners refine each plan against their forecasts (the run's eval.refine)")
    scenarios = parser.add_mutually_exclusive_group()
    scenarios.add_argument("--scenario", default=None, choices=[*SCENARIOS, *STRESS_SCENARIOS],
                           help="default: the --run's env.scenario, else circle_crossing")
    scenarios.add_argument("--suite", choices=sorted(SUITES), default=None, help="every scenario of a suite")
    parser.add_argument("--cases", default="test", choices=[p for p in SPLITS if p != "train"],
                        help="which of CrowdNav's fixed case sets")
    parser.add_argument("--episodes", type=int, default=None, help="first N cases (all when omitted: 500 test, 100 val)")
    parser.add_argument("--robot-visible", action="store_true", help="humans react to the robot")
    parser.add_argument("--safety-space", type=float, default=0.0, help="ORCA robot's extra radius")
    parser.add_argument("--json", type=Path, default=None, help="write the metrics to this JSON file ('-': stdout)")
    parser.add_argument("--render", type=Path, default=None, help="write GIFs of the first episodes here")
    parser.add_argument("--render-count", type=int, default=5, help="how many episodes --render writes")
    args = parser.parse_args(argv)
    to_stdout = args.json == Path("-")
    if args.json is not None and not to_stdout:
        if args.json.is_dir():
            parser.error(f"--json {args.json} is a directory; give the path of a file to write")
        try:
            write_target(args.json)
        except ValueError as err:
            parser.error(f"--json: {err}")
    if args.replay is not None:
        if args.policy is None:
            args.policy = list(REPLAY_BUILTIN + (REPLAY_RUN if args.run is not None else ()))
        return replay_main(args, parser)
    if args.data is not None:
        parser.error("--data is the ETH-UCY folder of --replay")
    args.policy = args.policy or ["sarl"]
    size = SPLITS[args.cases][1]
    if args.episodes is not None and not 1 <= args.episodes <= size:
        parser.error(f"--episodes must be in [1, {size}] for --cases {args.cases}, got {args.episodes}")
    if args.refine and not set(args.policy) & set(TRAINED_POLICIES):
        parser.error(f"--refine refines the planners of a --run ({', '.join(TRAINED_POLICIES)}); none was given")
    if args.render_count < 1:
        parser.error(f"--render-count must be >= 1, got {args.render_count}")
    if args.render is not None and args.render.exists() and not args.render.is_dir():
        parser.error(f"--render {args.render} is a file; give a directory for the GIFs")

    base = run_env(args.run, parser) if args.run is not None else CrowdNavConfig()
    base = dataclasses.replace(base, robot_visible=args.robot_visible or base.robot_visible)
    names = SUITES[args.suite] if args.suite else (args.scenario or base.scenario,)
    report = sys.stderr if to_stdout else sys.stdout
    results: dict[str, dict[str, Any]] = {}
    visibility = "visible" if args.robot_visible else "invisible"
    policies = _policies(args, parser, base)
    done = {scenario: _evaluate(policies, scenario, args, base) for scenario in names}
    for name, runs in policies.items():
        for scenario in names:
            per_seed = []
            for seed, _, _ in runs:
                metrics, _, rollout = done[scenario][name, seed]
                tag = ("" if seed is None else f", seed {seed}") + (", refined" if args.refine and seed is not None else "")
                print(f"policy {name}{tag}, {scenario}, {metrics.episodes} {args.cases} cases, robot {visibility}",
                      file=report)
                print(metrics.summary(args.cases.upper()), file=report)
                per_seed.append(metrics.to_json())
                if args.render is not None:
                    label = name if name in BUILTIN + TRAINED_POLICIES else Path(name).stem
                    prefix = f"{label}{'' if seed is None else f'_seed{seed}'}_{scenario}_{args.cases}"
                    for path in _render(rollout, args.render, args.render_count, prefix, base.time_step):
                        print(f"wrote {path}", file=report)
            results.setdefault(name, {})[scenario] = per_seed[0] if len(per_seed) == 1 else summarize(per_seed)
    single = len(policies) == 1 and len(names) == 1 and all(len(runs) == 1 for runs in policies.values())
    result = results[args.policy[0]][names[0]] if single else results
    _emit(result, args)
    return result
