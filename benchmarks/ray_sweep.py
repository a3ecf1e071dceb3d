"""A CrowdNav seed study run sequentially against the same seeds as Ray tasks (``--ray``), wall time and ratio.

Each run is the recipe as a user runs it, a fresh process into an empty run folder (so each
collects its own demonstrations and expert closed loop, then trains and tests every seed), and
the two ``results.json`` are checked equal in every number (timing fields aside). With ``--reuse RUN``
both run folders start from a copy of RUN's demonstration cache and expert closed loop instead,
so the pair times the seeds alone (the recipe reuses both when their config matches).

    python benchmarks/ray_sweep.py --seeds 0 1 2 3 4 --quick --root /tmp/sweep_quick
    python benchmarks/ray_sweep.py --seeds 0 1 2 3 4 --root /tmp/sweep_full      # about 6 h on 2 cores
    python benchmarks/ray_sweep.py --seeds 0 1 --reuse /tmp/sweep_full/sequential --root /tmp/sweep_full2

Extra arguments after ``--`` go to both runs (e.g. ``-- logger.backend=none``).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from gtfp.atomic import record_path

ROOT = Path(__file__).resolve().parents[1]
TIMING = ("timing_s", "wall_time_s", "pipeline_time_s")


def shared(run: Path) -> list[Path]:
    """What every seed of run folder ``run`` shares, computed before the seeds (what ``--reuse`` copies)."""
    return [run / "demos", run / "expert_closed_loop.json", record_path(run / "expert_closed_loop.json")]


def run(args: list[str], out: Path, reuse: Path | None) -> float:
    """Seconds of ``python recipes/crowdnav_game.py *args --out out``, output kept in ``out.log``; ``out``
    starts with a copy of ``reuse``'s shared artifacts (not timed) when it is given."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if reuse is not None:
        out.mkdir()
        for path in shared(reuse):
            (shutil.copytree if path.is_dir() else shutil.copy2)(path, out / path.name)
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
    parser.add_argument("--reuse", type=Path, metavar="RUN",
                        help="a run folder of the same config whose demonstrations and expert closed loop both "
                             "runs start from (default: each run computes its own)")
    parser.add_argument("extra", nargs="*", help="overrides for both runs")
    args = parser.parse_args(argv)
    if args.root.exists() and any(args.root.iterdir()):
        parser.error(f"--root {args.root} is not empty (both runs must start from nothing)")
    if args.reuse is not None:
        missing = [str(path) for path in shared(args.reuse) if not path.exists()]
        if missing:
            parser.error(f"--reuse {args.reuse}: no {', '.join(missing)} (run the recipe into it first)")
    common = ["progress_bar=false", *args.extra, *(["--quick"] if args.quick else []), "--seeds", *map(str, args.seeds)]
    load = os.getloadavg()[0]
    times = {"sequential": run(common, args.root / "sequential", args.reuse),
             "ray": run([*common, "--ray"], args.root / "ray", args.reuse)}
    reports = {name: json.loads((args.root / name / "results.json").read_text()) for name in times}
    equal = all({k: v for k, v in r.items() if k not in TIMING} == {k: v for k, v in reports["sequential"].items()
                                                                    if k not in TIMING} for r in reports.values())
    print(f"{len(args.seeds)} seeds{' --quick' if args.quick else ''}"
          f"{f'; shared artifacts from {args.reuse}' if args.reuse else ''}; load average at start {load:.1f}; "
          f"results equal in every number: {'yes' if equal else 'NO'}")
    print("| run | wall s | x sequential |\n|---|---:|---:|")
    for name, seconds in times.items():
        print(f"| {name} | {seconds:.0f} | {times['sequential'] / seconds:.2f} |")
    record = {"times_s": times, "equal": equal, "load": load, "reuse": str(args.reuse) if args.reuse else None}
    (args.root / "times.json").write_text(json.dumps(record))
    if not equal:
        raise SystemExit("the two reports differ")


if __name__ == "__main__":
    main()
