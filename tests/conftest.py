"""Test-suite settings: eager torch (no compile), offline wandb, a fixed ETH-UCY location."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("GTFP_COMPILE", "0")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")

ROOT = Path(__file__).resolve().parents[1]
ETH_UCY_ROOT = Path(os.environ.get("GTFP_ETH_UCY", ROOT.parent / "shared" / "data" / "eth_ucy"))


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
