"""Test-suite settings: eager torch (no compile), offline wandb, a fixed ETH-UCY location, and under pytest-xdist
each worker on its own CPUs with the heaviest files handed out first."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

os.environ.setdefault("GTFP_COMPILE", "0")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")

ROOT = Path(__file__).resolve().parents[1]
ETH_UCY_ROOT = Path(os.environ.get("GTFP_ETH_UCY", ROOT.parent / "shared" / "data" / "eth_ucy"))


_CPUS = sorted(os.sched_getaffinity(0))
HEAVIEST_FIRST = ("test_crowdnav_game_recipe.py", "test_ray.py", "test_tradeoff.py", "test_eth_ucy_recipe.py",
                  "test_crowdnav_game_variants.py", "test_sarl.py", "test_modes.py")
"""The files that take longest (``--durations``: each over a minute), in that order. pytest-xdist's ``loadfile``
hands out files in collection order, so these go first and the many short files fill in behind them."""


def _worker_cpus() -> list[int]:
    """This xdist worker's share of the CPUs (worker ``i`` of ``n``: every ``n``-th CPU from the ``i``-th); all of
    them outside xdist or when there are fewer CPUs than workers."""
    worker, count = os.environ.get("PYTEST_XDIST_WORKER"), int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if worker is None or count < 2 or len(_CPUS) < count:
        return _CPUS
    return _CPUS[int(worker.removeprefix("gw")) % count::count]


# Two workers whose torch thread pools share the cores are both slowed (a quick crowdnav_game run beside another:
# 113 s each unpinned, 80 s each on a core of its own), so each worker, and every recipe it starts, keeps to its
# share, with as many torch threads.
os.sched_setaffinity(0, _worker_cpus())
torch.set_num_threads(len(_worker_cpus()))


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False  # keep the order below, not xdist's most-tests-first


def pytest_collection_modifyitems(config, items):
    """The files of :data:`HEAVIEST_FIRST` first, in its order; every other test after them, as collected."""
    rank = {name: i for i, name in enumerate(HEAVIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(autouse=True)
def _every_cpu(request):
    """A Ray test's cluster places its tasks on every CPU, and an ``every_cpu`` test runs several torch threads, so
    each starts with all of them."""
    if not any(request.node.get_closest_marker(m) for m in ("ray", "every_cpu")):
        yield
        return
    os.sched_setaffinity(0, _CPUS)
    try:
        yield
    finally:
        os.sched_setaffinity(0, _worker_cpus())


@pytest.fixture(scope="session")
def eth_ucy_root() -> Path:
    """The raw ETH-UCY splits (``../shared/data/eth_ucy`` beside the checkout, or $GTFP_ETH_UCY)."""
    if not ETH_UCY_ROOT.is_dir():
        pytest.fail(f"ETH-UCY data not found at {ETH_UCY_ROOT}; set GTFP_ETH_UCY")
    return ETH_UCY_ROOT


@pytest.fixture(autouse=True)
def _wandb_dirs(tmp_path, monkeypatch):
    """Keep any wandb run of a test inside its tmp dir."""
    for var in ("WANDB_DIR", "WANDB_CACHE_DIR", "WANDB_CONFIG_DIR"):
        monkeypatch.setenv(var, str(tmp_path / "wandb"))


def run_recipe(script: str, *args: str, tmp: Path) -> subprocess.CompletedProcess:
    """``python recipes/<script> *args`` in a fresh interpreter, as a user runs it: eager, wandb offline under ``tmp``."""
    env = dict(os.environ, GTFP_COMPILE="0", WANDB_MODE="offline", WANDB_SILENT="true",
               **{var: str(tmp / "wandb") for var in ("WANDB_DIR", "WANDB_CACHE_DIR", "WANDB_CONFIG_DIR")})
    return subprocess.run([sys.executable, str(ROOT / "recipes" / script), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=900)
