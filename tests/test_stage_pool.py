"""Side stages: the stages that wait on nothing still running train in a side process the models they train here,
and the pool hands back results and errors whole."""
from __future__ import annotations

import dataclasses
import json
import os
import time
from types import SimpleNamespace

import pytest
import torch

from gtfp.loggers import LoggerSection
from gtfp.modules.forecaster import Forecaster
from gtfp.modules.planner import Planner
from gtfp.pipeline.config import MLESection, RiskBaselinesSection
from gtfp.pipeline.stage_pool import StagePool, side_workers
from gtfp.pipeline.training import StageContext, stage_loggers, train_cost_planner, trained_games
from gtfp.threads import torch_threads
from gtfp.trainers.base import CheckpointMismatch
from test_attribution import COST, DATA, GAME, NOM, SELECTION, TF, TH

CTX = StageContext(seed=3, logger=stage_loggers(LoggerSection("none", "gtfp"), "g", "seed3"), eval_batch_size=64,
                   progress_bar=False)
def _cfg(modes: int) -> SimpleNamespace:
    """A run's config with the released game as an ablation and, with K > 1 modes, two risk-aware planners."""
    loss = "mse" if modes == 1 else "mixture_nll"
    return SimpleNamespace(model=SimpleNamespace(modes=modes), nom=NOM, game=dataclasses.replace(GAME, mle_loss=loss),
                           cost=COST, selection=SELECTION,
                           mle=MLESection(epochs=2, batch_size=16, lr=1e-2, scheduler="none", lr_decay=1.0, loss=loss,
                                          min_steps=0),
                           risk_baselines=RiskBaselinesSection(risks=["mean", "max"], cvar_alphas=[0.2]),
                           ablations=["released"], retrain=False)


def _trained(run_dir, pool, modes):
    timing = {}
    games = list(trained_games(_cfg(modes), lambda: Forecaster(history=TH, horizon=TF, hidden=8, modes=modes),
                               lambda: Planner(history=TH, horizon=TF, hidden=8, modes=modes), DATA, run_dir, CTX,
                               timing, pool))
    stages = ("mle_forecaster", "nom_planner", "cost_planner", "game", "game_released",
              *(("risk_mean_planner", "risk_max_planner") if modes > 1 else ()))
    histories = {stage: [{k: v for k, v in r.items() if not k.startswith("time/")}
                         for r in json.loads((run_dir / stage / "history.json").read_text())] for stage in stages}
    return games, sorted(timing), histories


@pytest.mark.parametrize("modes", [1, 3])
def test_side_stages_in_a_second_process_train_the_models_trained_here(tmp_path, modes):
    """The Cost-Planner, the risk-aware planners (K > 1) and the released game in the side process (or taken back
    while still queued), the main game here: every model, selected epoch and val record as with every stage in
    this process, on the side process's one thread as the recipes run it (``num_threads``: two threads would train
    other weights)."""
    with torch_threads(1):
        here = _trained(tmp_path / "here", None, modes)
        with StagePool(1, threads=1) as pool:
            side = _trained(tmp_path / "side", pool, modes)
    for a, b in zip(here[0], side[0]):
        assert (a.objective, a.stage, a.selected_epoch) == (b.objective, b.stage, b.selected_epoch)
        assert len(a.models()) == (5 if modes == 1 else 7)
        for model in a.models():
            first, second = a[model].state_dict(), b[model].state_dict()
            assert all(torch.equal(first[k], second[k]) for k in first), model
    assert here[1:] == side[1:]
    assert [g.objective for g in side[0]] == ["paper", "released"]


def _networks():
    torch.manual_seed(0)
    return Forecaster(history=TH, horizon=TF, hidden=8), Planner(history=TH, horizon=TF, hidden=8)


def test_a_queued_stage_runs_here_and_a_side_error_comes_back_whole(tmp_path):
    forecaster, planner = _networks()
    train_cost_planner(forecaster, planner, GAME, COST, SELECTION, DATA, tmp_path, CTX)
    with StagePool(1, threads=1) as pool:
        busy = pool.submit(time.sleep, 2)
        queued = pool.submit(os.getpid)
        assert pool.take(queued) == os.getpid()  # no worker had started it: run here
        assert pool.take(busy) is None
        refused = pool.submit(train_cost_planner, forecaster, planner, dataclasses.replace(GAME, cost_coeff=0.7),
                              COST, SELECTION, DATA, tmp_path, CTX)
        with pytest.raises(CheckpointMismatch, match="cost_coeff") as err:
            pool.take(refused)
    assert any("cost_coeff" in field for field in err.value.changed)


@dataclasses.dataclass
class _Holder:
    weights: torch.Tensor


def test_a_stage_s_tensors_are_in_shared_memory_when_submit_returns():
    # The executor pickles a call in its own thread, and torch's pickler moves each tensor into shared memory
    # there, freeing the buffer a reader in this thread may be hashing (a segfault); submit moves them first.
    forecaster, _ = _networks()
    data, held = {"train": DATA["train"].clone(), "extra": [torch.randn(100)]}, _Holder(torch.randn(50))
    assert not data["train"].is_shared()
    with StagePool(1, threads=1) as pool:
        busy = pool.submit(time.sleep, 1)
        queued = pool.submit(len, [data, forecaster, held])  # queued behind busy: nothing has pickled it yet
        assert data["train"].is_shared() and data["extra"][0].is_shared() and held.weights.is_shared()
        assert all(p.is_shared() for p in forecaster.parameters())
        pool.take(busy)
        assert pool.take(queued) == 3


def test_a_failed_run_ends_its_side_stages_at_once():
    start = time.perf_counter()
    with pytest.raises(RuntimeError, match="the chain failed"):
        with StagePool(1, threads=1) as pool:
            running = pool.submit(time.sleep, 120)
            time.sleep(0.5)
            raise RuntimeError("the chain failed")
    assert time.perf_counter() - start < 60 and running.exception(timeout=10) is not None


def test_the_side_workers_a_run_gets(monkeypatch):
    monkeypatch.setattr("gtfp.pipeline.stage_pool.cpu_count", lambda: 2)
    assert (side_workers(-1, 1), side_workers(-1, 2), side_workers(0, 1), side_workers(3, 1)) == (1, 0, 0, 3)
    monkeypatch.setattr("gtfp.pipeline.stage_pool.cpu_count", lambda: 1)
    assert side_workers(-1, 1) == 0
    with pytest.raises(ValueError, match="workers"):
        StagePool(-1, threads=1)
