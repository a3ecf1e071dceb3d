"""``python -m gtfp.pipeline.results_diff OLD NEW``: every number two ``results.json`` disagree on.

After a change that can move results, the README's first command is run again and its
``results.json`` compared with the one before, on the same machine (training is bit-equal per CPU
kind). Numbers are compared exactly, leaf by leaf; what measures time (``timing_s``, ``wall_time_s``,
``time_s``, ...) and the fields named with ``--ignore`` are left out. Exits 0 when the two agree, 1
when they do not, listing each differing or missing leaf.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Iterator

from gtfp.command import DefaultsHelpFormatter, run_command

__all__ = ["TIMING", "leaves", "results_diff"]

TIMING = ("timing_s", "wall_time_s", "time_s", "rollout_s", "label_s", "pipeline_time_s")
"""Keys that hold seconds, which differ between any two runs."""


def leaves(tree: Any, path: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    """``(path, value)`` of every leaf of a JSON tree (list items are indexed)."""
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from leaves(value, (*path, str(key)))
    elif isinstance(tree, list) and any(isinstance(x, (dict, list)) for x in tree):
        for i, value in enumerate(tree):
            yield from leaves(value, (*path, str(i)))
    else:
        yield path, tree


def results_diff(old: Any, new: Any, ignore: tuple[str, ...] = ()) -> list[str]:
    """One line per leaf that differs (``a.b.c: OLD -> NEW``, ``missing`` for an absent side), none when equal.

    >>> results_diff({"cost": {"nom": 0.5}, "timing_s": 3}, {"cost": {"nom": 0.5}, "timing_s": 4})
    []
    >>> results_diff({"cost": {"nom": 0.5}, "observations": 1}, {"cost": {"nom": 0.25}}, ignore=("observations",))
    ['cost.nom: 0.5 -> 0.25']
    """
    skip = (*TIMING, *ignore)

    def kept(tree: Any) -> dict[tuple[str, ...], Any]:
        return {p: v for p, v in leaves(tree) if not any(part in skip for part in p)}

    a, b = kept(old), kept(new)
    return [f"{'.'.join(p)}: {a.get(p, 'missing')!r} -> {b.get(p, 'missing')!r}"
            for p in sorted(set(a) | set(b)) if a.get(p, "missing") != b.get(p, "missing")]


def _read(path: Path) -> Any:
    """A results file as JSON; one copied without its checksum record is read all the same (it is only compared)."""
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not JSON (line {err.lineno}, column {err.colno}: {err.msg})") from None


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m gtfp.pipeline.results_diff", description=__doc__.splitlines()[0],
                                     formatter_class=DefaultsHelpFormatter)
    parser.add_argument("old", type=Path, help="the results.json before")
    parser.add_argument("new", type=Path, help="the results.json after")
    parser.add_argument("--ignore", nargs="*", default=[], metavar="FIELD",
                        help="fields left out wherever they stand (e.g. one the change removed)")
    args = parser.parse_args(argv)
    old, new = _read(args.old), _read(args.new)
    lines = results_diff(old, new, tuple(args.ignore))
    count = sum(1 for p, _ in leaves(new) if not any(part in (*TIMING, *args.ignore) for part in p))
    print(f"{args.old} -> {args.new}: {count} leaves compared, {len(lines)} differ")
    for line in lines:
        print(f"  {line}")
    if lines:
        raise SystemExit(1)
    return 0


if __name__ == "__main__":
    run_command("python -m gtfp.pipeline.results_diff", main)
