"""First-call latency of a compiled CrowdNavEnv in a fresh process: empty inductor cache against a warm one.

Two fresh processes run the same script with an empty ``$XDG_CACHE_HOME``, so gtfp's persistent
cache (``$XDG_CACHE_HOME/gtfp/inductor``, precompiled headers off; :func:`gtfp._compile.persistent_cache`)
starts empty: the first process compiles every graph (cold), the second finds them on disk
(warm). Each reports its first ``env.reset()`` and first ``env.step()`` (where the graphs are built
or loaded), a later step for reference, and its whole wall time with imports. Dynamo still traces
in every process; only inductor's output is cached.

    python benchmarks/compile_cache.py --envs 1024
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def child(num_envs: int) -> dict[str, float]:
    """Time one fresh process's first reset and steps (imports included in ``process``)."""
    start = time.perf_counter()
    import torch

    from gtfp.envs import CrowdNavEnv

    torch.set_num_threads(1)
    env = CrowdNavEnv(num_envs=num_envs, seed=0, compile_step=True)
    action = torch.tensor([[0.0, 1.0]]).expand(num_envs, 2)
    times = {}
    t0 = time.perf_counter()
    td = env.reset()
    times["first reset"] = time.perf_counter() - t0
    for name in ("first step", "second step"):
        t0 = time.perf_counter()
        td = env.step(td.set(("robot", "action"), action))["next"]
        times[name] = time.perf_counter() - t0
    times["process"] = time.perf_counter() - start
    return times


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.envs)))
        return
    with tempfile.TemporaryDirectory(prefix="gtfp-cache-") as home:
        env = {k: v for k, v in os.environ.items()
               if k not in ("GTFP_COMPILE", "TORCHINDUCTOR_CACHE_DIR", "TORCHINDUCTOR_CPP_CACHE_PRECOMPILE_HEADERS")}
        env["XDG_CACHE_HOME"] = home
        runs = {}
        for name in ("cold", "warm"):
            out = subprocess.run([sys.executable, __file__, "--child", "--envs", str(args.envs)], env=env,
                                 check=True, capture_output=True, text=True).stdout
            runs[name] = json.loads(out.splitlines()[-1])
        size = sum(p.stat().st_size for p in Path(home).rglob("*") if p.is_file())
        print(f"# {args.envs} envs, 1 torch thread; cache {size / 2**20:.1f} MiB in $XDG_CACHE_HOME/gtfp/inductor")
    print(f"{'':<14}{'cold s':>10}{'warm s':>10}{'warm/cold':>11}")
    for key in runs["cold"]:
        cold, warm = runs["cold"][key], runs["warm"][key]
        print(f"{key:<14}{cold:>10.3f}{warm:>10.3f}{warm / cold:>11.2f}")


if __name__ == "__main__":
    main()
