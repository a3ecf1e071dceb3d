"""Where one batched CrowdNav step spends its time: ms per call of each part, compiled, on CPU.

The parts of ``benchmarks/env_throughput.py``'s loop (ORCA robot policy, ``env.step``, partial
``env.reset``) are timed one by one on a state reached after ``--warmup`` steps of the test
cases. Each part starts from a shallow copy of that state, so repeated calls do the same work;
the three top-level parts add up to about one step of that loop.

    python benchmarks/env_step_parts.py --threads 1
    python benchmarks/env_step_parts.py --threads 2 --envs 4096 16384
"""
from __future__ import annotations

import argparse
import os
import time

import torch

os.environ.setdefault("GTFP_COMPILE", "1")

from gtfp.envs import CrowdNavConfig, CrowdNavEnv, crowdnav_cases  # noqa: E402
from gtfp.envs.transition import human_orca_agents, human_velocity  # noqa: E402
from gtfp.modules.robot_policies import ORCARobotPolicy  # noqa: E402


def _ms(fn, reps: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    return 1e3 * (time.perf_counter() - start) / reps


def parts(num_envs: int, warmup: int, reps: int, resets: int | None) -> tuple[int, dict[str, float]]:
    """ms per call of each part at ``num_envs`` envs, resetting ``resets`` envs in the reset rows
    (None: as many as finish per step in the loop)."""
    config = CrowdNavConfig()
    cases = crowdnav_cases("circle_crossing", "test", config=config)
    tiled = cases[torch.arange(num_envs) % cases.shape[0]]
    env, policy = CrowdNavEnv(config, num_envs=num_envs, seed=0), ORCARobotPolicy(time_step=config.time_step)

    finished = []

    def loop_step(td):
        td = env.step(policy(td))["next"]
        done = td["done"]
        finished.append(int(done.sum()))
        if done.any():
            td["_reset"] = done
            td = env.reset(td, cases=tiled)
        return td

    td = env.reset(cases=tiled)
    for _ in range(warmup):
        td = loop_step(td)
    if resets is None:  # what finishes per step in the loop, past the first episodes' end
        resets = max(1, round(sum(finished[-50:]) / len(finished[-50:])))
    state, action = env._state, policy(td.clone())  # the env never writes its state in place
    robot, humans = state[:2]
    agents = human_orca_agents(robot, humans, config.robot_visible)
    mask = torch.zeros(num_envs, 1, dtype=torch.bool)
    mask[torch.randperm(num_envs, generator=torch.Generator().manual_seed(0))[:resets]] = True
    reset_input = td.clone().set("_reset", mask)

    def at_state(fn):
        def run():
            env._state = state
            return fn()
        return run

    return resets, {
        "robot policy (ORCA, first=1)": _ms(lambda: policy(td.clone(recurse=False)), reps),
        "env.step": _ms(at_state(lambda: env.step(action.clone(recurse=False))), reps),
        "  env._step": _ms(at_state(lambda: env._step(action)), reps),
        "    action check (one sync)": _ms(lambda: env._action(action, robot["position"]), reps),
        "    humans' ORCA solve": _ms(lambda: human_velocity(agents, humans, config), reps),
        "env.reset (partial)": _ms(at_state(lambda: env.reset(reset_input.clone(recurse=False), cases=tiled)), reps),
        "  env._reset (partial)": _ms(at_state(lambda: env._reset(reset_input, cases=tiled)), reps),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[4096])
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--warmup", type=int, default=150, help="loop steps before timing (compilation, resets)")
    parser.add_argument("--reps", type=int, default=40)
    parser.add_argument("--resets", type=int, default=None,
                        help="envs reset per reset call (default: the loop's mean of finished envs per step)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads, ms per call")
    for n in args.envs:
        resets, times = parts(n, args.warmup, args.reps, args.resets)
        print(f"{n} envs, {resets} of them reset per partial reset")
        for name, ms in times.items():
            print(f"  {name:<34}{ms:>8.2f}")


if __name__ == "__main__":
    main()
