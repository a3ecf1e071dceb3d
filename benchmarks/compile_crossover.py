"""Where compiling the env starts to pay: steady-state env-steps/s, eager against compiled, per num_envs.

Both envs of a row step the same cases (CrowdNav's test cases, each env slot replaying its own
case when it ends) with the robot walking straight at its goal, so the work is the env's alone:
``env.step`` plus the partial resets of the envs that finish. Compilation is excluded (``--warmup``
untimed steps first); eager and compiled are then timed in alternating slices over the same
window, so a load change on a shared machine hits both. The ratio compiled / eager, with the
compile's own price (``benchmarks/compile_cache.py``), is what ``CrowdNavEnv(compile_step="auto")`` is
set from: with no crossover in num_envs, ``"auto"`` compiles once an env has spent
``AUTO_COMPILE_AFTER_S`` seconds stepping eagerly.

    python benchmarks/compile_crossover.py
    python benchmarks/compile_crossover.py --envs 16 32 64 128 --threads 2
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import torch

from gtfp.envs import CrowdNavConfig, CrowdNavEnv, crowdnav_cases
from gtfp.envs.crowd_nav import AUTO_COMPILE_AFTER_S


def stepper(cases, num_envs: int, compile: bool):
    """A function running one loop step (step, then reset whoever finished) of a fresh env."""
    tiled = cases[torch.arange(num_envs) % cases.shape[0]]
    env = CrowdNavEnv(CrowdNavConfig(), num_envs=num_envs, seed=0, compile_step=compile)
    action = torch.tensor([[0.0, 1.0]]).expand(num_envs, 2)
    state = {"td": env.reset(cases=tiled)}

    def step() -> None:
        td = env.step(state["td"].set(("robot", "action"), action))["next"]
        done = td["done"]
        if done.any():
            td["_reset"] = done
            td = env.reset(td, cases=tiled)
        state["td"] = td

    return step


def rates(cases, num_envs: int, seconds: float, warmup: int, slices: int) -> dict[bool, float]:
    """Env-steps/s of the eager (False) and compiled (True) env at ``num_envs``."""
    steps = {mode: stepper(cases, num_envs, mode) for mode in (False, True)}
    for step in steps.values():
        for _ in range(warmup):
            step()
    count, spent = dict.fromkeys(steps, 0), dict.fromkeys(steps, 0.0)
    for _ in range(slices):
        for mode, step in steps.items():
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < seconds / slices:
                step()
                count[mode] += 1
            spent[mode] += time.perf_counter() - t0
    return {mode: num_envs * count[mode] / spent[mode] for mode in steps}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 4, 16, 64, 256, 1024, 4096])
    parser.add_argument("--seconds", type=float, default=4.0, help="measuring time per mode and row")
    parser.add_argument("--slices", type=int, default=4, help="alternating eager/compiled slices per row")
    parser.add_argument("--warmup", type=int, default=120,
                        help="untimed steps per env: compilation, including the first partial resets")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args(argv)
    if "GTFP_COMPILE" in os.environ:
        parser.error("unset GTFP_COMPILE: it would force one mode on both envs")
    torch.set_num_threads(args.threads)
    cases = crowdnav_cases("circle_crossing", "test", config=CrowdNavConfig())
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; AUTO_COMPILE_AFTER_S = {AUTO_COMPILE_AFTER_S}")
    print(f"{'num_envs':>9}{'eager':>14}{'compiled':>14}{'compiled/eager':>16}")
    faster = {}
    for n in args.envs:
        r = rates(cases, n, args.seconds, args.warmup, args.slices)
        faster[n] = r[True] > r[False]
        print(f"{n:>9}{r[False]:>14,.0f}{r[True]:>14,.0f}{r[True] / r[False]:>16.2f}", flush=True)
    crossover = next((n for n in sorted(faster) if all(faster[m] for m in faster if m >= n)), None)
    print(f"# compiled is faster from {crossover} envs on" if crossover else "# compiled never faster")


if __name__ == "__main__":
    main()
