"""A CrowdNav seed study run sequentially against the same seeds as Ray tasks (``--ray``), wall time and ratio.

Each run is the recipe as a user runs it, a fresh process into an empty run folder (so each
collects its own demonstrations and expert closed loop, then trains and tests every seed), and
the two ``results.json`` are checked equal in every number (timing fields aside).

    python benchmarks/ray_sweep.py --seeds 0 1 2 3 4 --quick --root /tmp/sweep_quick
    python benchmarks/ray_sweep.py --seeds 0 1 2 3 4 --root /tmp/sweep_full      # about 2 h on 2 cores

Extra arguments after ``--`` go to both runs (e.g. ``-- logger.backend=none``).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TIMING = ("timing_s", "wall_time_s", "pipeline_time_s")


def run(args: list[str], out: Path) -> float:
    """Seconds of ``python recipes/crowdnav_game.py *args --out out``, output kept in ``out.log``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(out.with_suffix(".log"), "w") as log:
        subprocess.run([sys.executable, str(ROOT / "recipes" / "crowdnav_game.py"), *args, "--out", str(out)],
                       cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, check=True)
    return time.perf_counter() - start


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--root", type=Path, required=True, help="an empty folder for the two run folders")
    parser.add_argument("extra", nargs="*", help="overrides for both runs")
    args = parser.parse_args(argv)
    if args.root.exists() and any(args.root.iterdir()):
        parser.error(f"--root {args.root} is not empty (both runs must start from nothing)")
    common = ["progress_bar=false", *args.extra, *(["--quick"] if args.quick else []), "--seeds", *map(str, args.seeds)]
    load = os.getloadavg()[0]
    times = {"sequential": run(common, args.root / "sequential"), "ray": run([*common, "--ray"], args.root / "ray")}
    reports = {name: json.loads((args.root / name / "results.json").read_text()) for name in times}
    equal = all({k: v for k, v in r.items() if k not in TIMING} == {k: v for k, v in reports["sequential"].items()
                                                                    if k not in TIMING} for r in reports.values())
    print(f"{len(args.seeds)} seeds{' --quick' if args.quick else ''}; load average at start {load:.1f}; "
          f"results equal in every number: {'yes' if equal else 'NO'}")
    print("| run | wall s | x sequential |\n|---|---:|---:|")
    for name, seconds in times.items():
        print(f"| {name} | {seconds:.0f} | {times['sequential'] / seconds:.2f} |")
    (args.root / "times.json").write_text(json.dumps({"times_s": times, "equal": equal, "load": load}))
    if not equal:
        raise SystemExit("the two reports differ")


if __name__ == "__main__":
    main()
