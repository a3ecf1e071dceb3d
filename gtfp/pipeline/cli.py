"""The command line both game recipes share: ``key=value`` overrides, ``--config``, ``--quick``, ``--seed(s)``,
``--out``, ``--ablation`` and ``--ray [ADDRESS]``, turned into a validated typed config before any work starts."""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import re
from pathlib import Path
from typing import Mapping, Sequence, TypeVar

from gtfp.cluster import ray_cluster, require_ray
from gtfp.config import load_config
from gtfp.pipeline.config import OBJECTIVES, EthUcyGameConfig

__all__ = ["LOCAL_CLUSTER", "config_from_args", "game_parser", "ray_address", "ray_session", "require_ray_for",
           "scene_configs"]

LOCAL_CLUSTER = "local"
"""``--ray`` alone: start a Ray cluster on this machine for the run."""
_ADDRESS = re.compile(r"^(auto|(ray://)?[\w.-]+:\d+)$")
T = TypeVar("T")


def game_parser(prog: str, description: str, default_config: Path) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with the options every game recipe has; a recipe adds its own."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides of the YAML (values as YAML)")
    parser.add_argument("--config", type=Path, default=default_config, help="the YAML config (default: %(default)s)")
    parser.add_argument("--quick", action="store_true", help="apply the YAML's quick: overrides (a smoke run)")
    seeds = parser.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, help="run one seed")
    seeds.add_argument("--seeds", nargs="+", metavar="SEED",
                       help="run these seeds and report means with 95 %% CIs (overrides may follow them)")
    parser.add_argument("--out", help="run folder (re-running with the same one resumes)")
    parser.add_argument("--ablation", action="append", choices=OBJECTIVES, default=[],
                        help="also train and report a game with this objective")
    parser.add_argument("--ray", nargs="?", const=LOCAL_CLUSTER, metavar="ADDRESS",
                        help="run every seed as a Ray task: alone, on a Ray cluster started on this machine; with "
                             "ADDRESS (auto, host:port, ray://host:port), on that running cluster "
                             "(needs the ray extra)")
    parser.add_argument("--ray-dashboard", action="store_true",
                        help="start the Ray dashboard with the local cluster of --ray (off by default)")
    return parser


def require_ray_for(parser: argparse.ArgumentParser, flag: str) -> None:
    """Exit through ``parser.error`` at once, with the install command, when ``flag`` needs Ray and it is absent."""
    try:
        require_ray(flag)
    except RuntimeError as err:
        parser.error(str(err))


def ray_address(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str | None:
    """The cluster ``--ray`` names (None: a local one); exits through ``parser.error`` on a bad one."""
    if args.ray == LOCAL_CLUSTER:
        return None
    if not _ADDRESS.match(args.ray):
        parser.error(f"--ray ADDRESS must be auto, host:port or ray://host:port, got {args.ray!r}"
                     + (" (an override? put overrides before --ray, or write --ray local)" if "=" in args.ray else ""))
    return args.ray


def ray_session(parser: argparse.ArgumentParser, args: argparse.Namespace, needed: bool = False):
    """The Ray cluster of ``--ray`` for the block (:func:`gtfp.cluster.ray_cluster`), also a local one when
    ``needed`` by another flag; nothing when neither asks for Ray."""
    if args.ray is None and not needed:
        return contextlib.nullcontext()
    address = ray_address(parser, args) if args.ray is not None else None
    return ray_cluster(address, dashboard=args.ray_dashboard, what="--ray")


def config_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace, cls: type[T],
                     extra: Sequence[str] = (), last: Mapping[str, str] | None = None) -> T:
    """The ``cls`` config of ``args`` (the flags become overrides after ``extra`` and the positional ones; the
    overrides ``last``, ``{override: how errors name it}``, come after every other); a bad value exits through
    ``parser.error`` naming the file, override and field."""
    if args.ray is not None:
        require_ray_for(parser, "--ray")
        ray_address(parser, args)
    elif args.ray_dashboard:
        parser.error("--ray-dashboard needs --ray")
    overrides = [*extra, *args.overrides]
    seeds = [args.seed] if args.seed is not None else None
    if args.seeds is not None:  # --seeds takes what follows it: the ints are seeds, the key=value overrides
        bad = [t for t in args.seeds if not t.lstrip("-").isdigit() and "=" not in t]
        if bad:
            parser.error(f"argument --seeds: invalid int value: {bad[0]!r}")
        seeds = [int(t) for t in args.seeds if "=" not in t]
        overrides.extend(t for t in args.seeds if "=" in t)
    flags = {}  # the overrides the flags became -> the flags, as errors name them
    if seeds is not None:
        flags[f"seeds={json.dumps(seeds)}"] = f"--seed {args.seed}" if args.seed is not None else "--seeds"
    if args.out is not None:
        flags[f"out={json.dumps(args.out)}"] = f"--out {args.out}"
    overrides.extend(flags)
    flags.update(last or {})
    overrides.extend(last or {})
    try:
        cfg = load_config(cls, args.config, overrides, quick=args.quick)
        if args.ablation:
            cfg.ablations = sorted(set(cfg.ablations) | set(args.ablation))
            cfg.validate()
    except ValueError as err:
        message = str(err)
        for item, flag in flags.items():
            message = message.replace(f"override {item!r}", flag)
        parser.error(message)
    return cfg


def scene_configs(parser: argparse.ArgumentParser, args: argparse.Namespace, cfg: EthUcyGameConfig,
                  extra: Sequence[str] = ()) -> dict[str, EthUcyGameConfig]:
    """Each held-out scene's config (of ``cfg.scenes``): the command's, with the scene's ``scene_overrides`` after
    every other override, as if given on the command line (so the YAML's interpolations, ``game.mle_loss:
    ${mle.loss}``, follow them), and none left to apply. A bad one exits naming the scene and the override."""
    return {scene: dataclasses.replace(config_from_args(parser, args, EthUcyGameConfig, extra, {
        item: f"scene_overrides.{scene} {item!r}" for item in cfg.scene_overrides.get(scene, [])}), scene_overrides={})
        for scene in cfg.scenes}
