"""What K forecast modes cost: a training step and a closed-loop decision with K modes, against K = 1 in the same run.

The recipes' models at their YAML sizes on random windows of the benchmark's shape:

* CrowdNav (``Forecaster`` / ``Planner``, hidden 64, 8 + 8 steps, 5 humans): a train step of the
  MLE-Forecaster (``mle.batch_size`` 128; K = 1 with ``mse``, K > 1 with ``mixture_nll``), of the game
  (the Adv-Forecaster's and the Safe-Planner's steps; K > 1 with ``cost.risk`` over the modes) and a
  closed-loop decision of ``PlanningPolicy`` for 500 envs (the test cases), raw and refined
  (``eval.refine``: 10 steps, every mode cleared);
* ETH-UCY (Trajectron++-style, 8 + 12 steps, 16 neighbours): the same at batch 64 and 200 episodes.

Every K > 1 model reads all modes (the planner as agents, the refiner as humans). Best of
``--repeats`` mean times over ``--steps`` calls; the ratio is to K = 1 of the same row.

    python benchmarks/forecast_modes.py                       # K = 1, 3, 5, 20 on both benchmarks
    python benchmarks/forecast_modes.py --modes 1 3 --bench crowdnav --threads 2
"""
from __future__ import annotations

import argparse
import json

import torch
from tensordict import TensorDict

from gtfp.modules.forecaster import Forecaster
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.plan_refiner import PlanRefiner
from gtfp.modules.planner import Planner
from gtfp.modules.trajectron import TrajectronForecaster, TrajectronPlanner
from gtfp.objectives import AdvForecasterLoss, MLEForecasterLoss, SafePlannerLoss
from sarl_decisions import best_seconds  # benchmarks/ is on the path of a script run from it

BENCHES = {  # name: (make forecaster, make planner, history, horizon, humans, train batch, envs)
    "crowdnav": (lambda k: Forecaster(modes=k), lambda k: Planner(modes=k), 8, 8, 5, 128, 500),
    "eth_ucy": (lambda k: TrajectronForecaster(modes=k), lambda k: TrajectronPlanner(modes=k), 8, 12, 16, 64, 200),
}


def _windows(n: int, humans: int, th: int, tf: int) -> TensorDict:
    """Random windows of walking people (positions a random walk, everyone observed) with the policy's keys."""
    g = torch.Generator().manual_seed(0)
    walk = lambda *shape: torch.randn(*shape, 2, generator=g).mul(0.3).cumsum(-2)  # noqa: E731
    history, future = walk(n, humans, th), walk(n, humans, tf)
    return TensorDict({"robot": {"history": walk(n, th), "goal": torch.randn(n, 2, generator=g) * 4,
                                 "future": walk(n, tf), "v_pref": torch.ones(n, 1), "radius": torch.full((n, 1), 0.3)},
                       "humans": {"history": history, "history_mask": torch.ones(n, humans, th, dtype=torch.bool),
                                  "future": future + history[..., -1:, :],
                                  "future_mask": torch.ones(n, humans, tf, dtype=torch.bool),
                                  "radius": torch.full((n, humans, 1), 0.3)},
                       "episode_step": torch.full((n, 1), th)}, [n])


def _rows(bench: str, k: int, steps: int, repeats: int) -> dict[str, float]:
    make_f, make_p, th, tf, humans, batch, envs = BENCHES[bench]
    torch.manual_seed(0)
    forecaster, planner = make_f(k), make_p(k)
    train, obs = _windows(batch, humans, th, tf), _windows(envs, humans, th, tf)
    mle = MLEForecasterLoss(forecaster, loss="mse" if k == 1 else "mixture_nll")
    adv = AdvForecasterLoss(forecaster, planner, mle_loss="mse" if k == 1 else "mixture_nll")
    safe = SafePlannerLoss(planner, forecaster)
    opt = torch.optim.Adam([*forecaster.parameters(), *planner.parameters()], lr=1e-4)

    def step(*losses):
        def run():
            for loss, key in losses:
                opt.zero_grad(set_to_none=True)
                loss(train)[key].backward()
                opt.step()
        return run

    raw = PlanningPolicy(forecaster, planner, time_step=0.25)
    refined = PlanningPolicy(forecaster, planner, time_step=0.25, refiner=PlanRefiner(10, 0.05, 1.0))
    out = {"mle_step": best_seconds(step((mle, "loss_forecaster")), steps, repeats),
           "game_step": best_seconds(step((adv, "loss_forecaster"), (safe, "loss_planner")), steps, repeats)}
    for name, policy in (("decision", raw), ("decision_refined", refined)):
        with torch.no_grad():
            out[name] = best_seconds(lambda: policy(obs.copy()), steps, repeats)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modes", type=int, nargs="+", default=[1, 3, 5, 20])
    parser.add_argument("--bench", nargs="+", choices=list(BENCHES), default=list(BENCHES))
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if 1 not in args.modes:
        parser.error("--modes must include 1, the reference")
    torch.set_num_threads(args.threads)
    results = {}
    for bench in args.bench:
        rows = {k: _rows(bench, k, args.steps, args.repeats) for k in sorted(args.modes)}
        results[bench] = rows
        print(f"\n{bench} ({args.threads} thread(s)): ms per call, and x K = 1")
        print(f"{'K':>3s} " + " ".join(f"{name:>22s}" for name in rows[1]))
        for k, row in rows.items():
            print(f"{k:>3d} " + " ".join(f"{1e3 * v:14.1f} ({v / rows[1][n]:4.1f}x)" for n, v in row.items()),
                  flush=True)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
