"""What evaluating the planners together saves: ``evaluate_policies`` against one ``evaluate_cases`` per policy.

The game's test drives six policies (the Nom-, Cost- and Safe-Planner, raw and refined) over the same cases.
One after another (the reference, measured in the same run) each policy has its own env; together they share one
env of ``6 x E`` rows, each policy called on its own rows. Both give the same numbers (checked here and in
``tests/test_open_loop.py``). With ``--run`` the policies are a finished run's (``gtfp.pipeline.crowdnav.trained_policy``);
without, networks of the recipe's size with fresh weights. Also times an episode's GIF, blitted (what
``render_episode`` does) against a full redraw per frame (the reference), and checks the two files are equal.

    python benchmarks/closed_loop_batch.py --episodes 16 --scenario goal_change
    python benchmarks/closed_loop_batch.py --run runs/crowdnav_game --episodes 500
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from matplotlib.figure import Figure
from PIL import Image

from gtfp.envs import render
from gtfp.envs.transforms import PositionHistory
from gtfp.eval.closed_loop import evaluate_cases, evaluate_policies, scenario_setup
from gtfp.modules import Forecaster, Planner, PlanningPolicy, PlanRefiner
from gtfp.pipeline.crowdnav import trained_policy


def _policies(run: str | None, seed: int) -> tuple[dict, int]:
    """Six policies and their history window: a run's planners raw and refined, or fresh networks."""
    if run is not None:
        out = {}
        for short in ("nom", "cost", "safe"):
            for refine in (False, True):
                policy, cfg = trained_policy(run, short, seed, refine=refine)
                out[short + ("_refined" if refine else "")] = policy
        return out, cfg.model.history
    torch.manual_seed(seed)
    refiner = PlanRefiner(steps=10, step_size=0.05, weight=1.0)
    pairs = {short: (Forecaster(history=8, horizon=12), Planner(history=8, horizon=12)) for short in ("nom", "cost", "safe")}
    out = {}
    for short, (f, p) in pairs.items():
        out[short] = PlanningPolicy(f, p, time_step=0.25)
        out[f"{short}_refined"] = PlanningPolicy(f, p, time_step=0.25, refiner=refiner)
    return out, 8


def _full_redraw_gif(rollout, plans, forecasts, path: Path, title: str) -> None:
    """The reference GIF: every frame drawn whole on cleared axes (what render_episode did before blitting)."""
    frames = render.episode_frames(rollout, 0)
    fig = Figure(figsize=(5.0, 5.0), dpi=80)
    ax = fig.add_subplot()
    decided = len(frames) - 1
    images = []
    for k in range(len(frames)):
        ax.clear()
        render.draw_frame(ax, frames, k, plans={n: v[k] for n, v in plans.items() if k < decided},
                          forecasts={n: v[k] for n, v in forecasts.items() if k < decided},
                          limits=render.scene_limits(frames), title=title)
        images.append(Image.fromarray(render.figure_rgb(fig)).convert("RGB"))
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=250, loop=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", default=None, help="a finished CrowdNav pipeline run folder (default: fresh networks)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenario", default="circle_crossing", help="circle_crossing or a stress scenario")
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    policies, history = _policies(args.run, args.seed)
    config, cases = scenario_setup(args.scenario, episodes=args.episodes)
    start = time.perf_counter()
    alone = {name: evaluate_cases(p, cases, config=config, transform=PositionHistory(history=history))
             for name, p in policies.items()}
    one_by_one = time.perf_counter() - start
    start = time.perf_counter()
    together = evaluate_policies(policies, cases, config=config, transform=PositionHistory(history=history))
    batched = time.perf_counter() - start
    same = all(json.dumps(alone[n][0].to_json()) == json.dumps(together[n][0].to_json()) for n in policies)
    print(f"{len(policies)} policies x {args.episodes} {args.scenario} cases, {args.threads} thread(s): one by one "
          f"{one_by_one:.2f} s, together {batched:.2f} s, {one_by_one / batched:.2f}x; same metrics: {same}")

    name = next(iter(policies))
    _, _, rollout = evaluate_cases(policies[name], cases[:1], config=config, transform=PositionHistory(history=history),
                                   record=True)
    plans, forecasts = {name: rollout["robot", "plan"][0]}, {"forecast": rollout["humans", "forecast"][0]}
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        fast = render.render_episode(rollout, Path(tmp) / "fast.gif", batch_index=0, plans=plans, forecasts=forecasts,
                                     title="case 0")
        blitted = time.perf_counter() - start
        outcome = render.EVENT_NAMES[int(render.episode_frames(rollout, 0)["event"][-1])]
        start = time.perf_counter()
        _full_redraw_gif(rollout, plans, forecasts, Path(tmp) / "full.gif", f"case 0 - episode: {outcome}")
        full = time.perf_counter() - start
        equal = fast.read_bytes() == (Path(tmp) / "full.gif").read_bytes()
    frames = len(render.episode_frames(rollout, 0))
    print(f"GIF of {frames} frames: full redraws {full:.2f} s ({full / frames * 1e3:.0f} ms/frame), blitted {blitted:.2f} s "
          f"({blitted / frames * 1e3:.0f} ms/frame), {full / blitted:.2f}x; byte-equal: {equal}")


if __name__ == "__main__":
    main()
