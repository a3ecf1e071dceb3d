"""The command line both game recipes share: ``key=value`` overrides, ``--config``, ``--quick``, ``--seed(s)``,
``--out`` and ``--ablation``, turned into a validated typed config before any work starts."""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence, TypeVar

from gtfp.config import load_config
from gtfp.pipeline.config import OBJECTIVES

__all__ = ["config_from_args", "game_parser"]

T = TypeVar("T")


def game_parser(prog: str, description: str, default_config: Path) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with the options every game recipe has; a recipe adds its own."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides of the YAML (values as YAML)")
    parser.add_argument("--config", type=Path, default=default_config, help="the YAML config (default: %(default)s)")
    parser.add_argument("--quick", action="store_true", help="apply the YAML's quick: overrides (a smoke run)")
    seeds = parser.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, help="run one seed")
    seeds.add_argument("--seeds", type=int, nargs="+", help="run these seeds and report means with 95 %% CIs")
    parser.add_argument("--out", help="run folder (re-running with the same one resumes)")
    parser.add_argument("--ablation", action="append", choices=OBJECTIVES, default=[],
                        help="also train and report a game with this objective")
    return parser


def config_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace, cls: type[T],
                     extra: Sequence[str] = ()) -> T:
    """The ``cls`` config of ``args`` (the flags become overrides after ``extra`` and the positional ones);
    a bad value exits through ``parser.error`` naming the file, override and field."""
    overrides = [*extra, *args.overrides]
    if args.seed is not None or args.seeds is not None:
        overrides.append(f"seeds={json.dumps([args.seed] if args.seed is not None else args.seeds)}")
    if args.out is not None:
        overrides.append(f"out={json.dumps(args.out)}")
    try:
        cfg = load_config(cls, args.config, overrides, quick=args.quick)
        if args.ablation:
            cfg.ablations = sorted(set(cfg.ablations) | set(args.ablation))
            cfg.validate()
    except ValueError as err:
        parser.error(str(err))
    return cfg
