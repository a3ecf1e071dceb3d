"""The planners' safety against their time: a lambda x refiner-margin sweep of the CrowdNav pipeline.

Usage::

    python recipes/crowdnav_tradeoff.py --seeds 0 1 2 3 4 --out runs/crowdnav_tradeoff          # the study
    python recipes/crowdnav_tradeoff.py --seeds 0 1 2 3 4 --ray --out runs/crowdnav_tradeoff    # seeds as Ray tasks
    python recipes/crowdnav_tradeoff.py --quick --lambdas 0.1 0.4 --margins 0.2 --out /tmp/tradeoff  # minutes

One pipeline run of ``recipes/crowdnav_game.py`` per lambda (``game.cost_coeff``; every other option and
override, ``--config``, ``--quick``, ``--seeds`` and ``--ray`` included, goes to it as given), each in
``<out>/lambda_<lambda>`` with the demonstrations collected once (``<out>/demos``) and each seed's MLE-Forecaster
trained once (the first lambda's; lambda does not reach it), resumable like any run.
Its own stress suite and pictures are off: the sweep then drives the Nom-, Cost- and Safe-Planner of every
seed, raw and refined at each ``--margins`` (the refiner's CHOMP margin, m), on CrowdNav's test cases and on
``goal_change`` and ``distracted`` (``--stress-episodes`` cases each), and writes ``<out>/tradeoff.json``
(every point, with means and 95 % intervals over the seeds, and each case set's Pareto front) and
``<out>/plots/tradeoff.png`` (collision rate against nav time), logged to ``<out>/eval``'s logger run.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import crowdnav_game
from gtfp.atomic import save_json_atomic
from gtfp.command import run_command
from gtfp.eval.plots import plot_tradeoff
from gtfp.loggers import close_logger, log_media, make_logger, run_group
from gtfp.pipeline.cli import config_from_args, game_parser
from gtfp.pipeline.config import CrowdNavGameConfig
from gtfp.pipeline.tradeoff import TRADEOFF_SETS, pareto_front, share_lambda_free_stages, tradeoff_points

LAMBDAS = (0.05, 0.1, 0.2, 0.4)
MARGINS = (0.1, 0.2, 0.4)


def sweep_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python recipes/crowdnav_tradeoff.py", description=__doc__.splitlines()[0],
                                     epilog="Every other argument goes to recipes/crowdnav_game.py.")
    parser.add_argument("--lambdas", type=float, nargs="+", default=list(LAMBDAS),
                        help="game.cost_coeff of each pipeline run (default: %(default)s; 0.1 is the paper's)")
    parser.add_argument("--margins", type=float, nargs="+", default=list(MARGINS),
                        help="the refiner's CHOMP margins, m (default: %(default)s; 0.2 is the pipeline's)")
    parser.add_argument("--stress-episodes", type=int, default=None,
                        help="test cases of goal_change and distracted (default: 500, 4 with --quick)")
    parser.add_argument("--out", default="runs/crowdnav_tradeoff", help="the sweep's folder (default: %(default)s)")
    return parser


def main(argv: list[str] | None = None) -> dict:
    start = time.perf_counter()
    parser = sweep_parser()
    args, game_argv = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    if len(set(args.lambdas)) != len(args.lambdas) or any(not lam >= 0 for lam in args.lambdas):
        parser.error(f"--lambdas must be distinct and >= 0, got {args.lambdas}")
    if any(not m > 0 for m in args.margins):
        parser.error(f"--margins must be > 0 (m), got {args.margins}")
    stress = args.stress_episodes if args.stress_episodes is not None else (4 if "--quick" in game_argv else 500)
    if not 1 <= stress <= 500:
        parser.error(f"--stress-episodes must be in [1, 500], got {stress}")
    out = Path(args.out)
    runs = {lam: out / f"lambda_{lam:g}" for lam in args.lambdas}
    fixed = ["eval.stress_episodes=0", "eval.gif=false", "eval.panels=0"]
    game = game_parser("python recipes/crowdnav_game.py", "", crowdnav_game.DEFAULT_CONFIG)
    configs = [config_from_args(game, game.parse_intermixed_args([*game_argv, *fixed, f"game.cost_coeff={lam}",
                                                                  "--out", str(run)]), CrowdNavGameConfig)
               for lam, run in runs.items()]  # every run's config is checked before any trains
    (out / "demos").mkdir(parents=True, exist_ok=True)
    share_lambda_free_stages(runs[args.lambdas[0]], [runs[lam] for lam in args.lambdas[1:]], configs[0].seeds)
    for lam, run in runs.items():
        run.mkdir(parents=True, exist_ok=True)
        if not (run / "demos").exists():
            (run / "demos").symlink_to(Path("..") / "demos", target_is_directory=True)
        print(f"== lambda {lam:g}: {run}", flush=True)
        crowdnav_game.main([*game_argv, *fixed, f"game.cost_coeff={lam}", "--out", str(run)])
    points = tradeoff_points(runs, args.margins, stress_episodes=stress, progress=configs[0].progress_bar)
    fronts = {s: [{k: p[k] for k in ("planner", "lambda", "margin")} for p in pareto_front(points, s)]
              for s in TRADEOFF_SETS}
    figure = plot_tradeoff(points, TRADEOFF_SETS, out / "plots" / "tradeoff.png",
                           title=f"CrowdNav closed loop: collision rate against nav time, lambdas {args.lambdas}")
    report = {"lambdas": args.lambdas, "margins": args.margins, "stress_episodes": stress, "points": points,
              "pareto_front": fronts, "plots": ["plots/tradeoff.png"], "wall_time_s": time.perf_counter() - start}
    save_json_atomic(report, out / "tradeoff.json")
    logger = make_logger(configs[0].logger, out / "eval", exp_name=f"eval-{out.name}", group=run_group(out), job_type="eval")
    try:
        log_media(logger, images={"plots/tradeoff": figure})
    finally:
        close_logger(logger)
    for case_set, front in fronts.items():
        print(f"{case_set}: Pareto front (fewest collisions for the time) "
              + ", ".join(f"{p['planner']} lambda {p['lambda']:g} " + ("raw" if p["margin"] is None else
                                                                       f"margin {p['margin']:g}") for p in front))
    print(f"wrote {out / 'tradeoff.json'} and {figure}")
    return report


if __name__ == "__main__":
    run_command("crowdnav_tradeoff", main)
