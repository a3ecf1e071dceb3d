"""The game played on-policy: Algorithm 1 over rounds of the planner's own rollouts (DAgger), and its controls.

Each round ``r`` of :func:`train_online`:

1. the current policy (Adv-Forecaster -> Safe-Planner; for the controls, MLE-Forecaster ->
   Nom-Planner or Cost-Planner) drives ``online.num_envs`` sampled training cases through a torchrl collector
   (:func:`gtfp.data.onpolicy.rollout`; never CrowdNav's val or test cases);
2. ``online.states`` of the states it visited are labelled by the expert's continuation from each
   (:func:`~gtfp.data.onpolicy.expert_continuation`) and become windows;
3. they join a torchrl ``ReplayBuffer`` (``LazyMemmapStorage`` in the stage folder) that aggregates
   the demonstration windows and every round so far;
4. the players take ``online.epochs`` epochs of their steps on that buffer: the game's alternating
   Safe-Planner / Adv-Forecaster steps, or, for the controls, the Nom-Planner's imitation steps or the
   Cost-Planner's imitation + cost steps with the MLE-Forecaster frozen. The controls get the same
   aggregation and the same labels, so they differ in what the game adds, not in the data;
5. the policy drives CrowdNav's ``online.val_episodes`` val cases; that success and collision rate
   is the round's record, and selects the round (fewest collisions, then most successes; round 0 is
   the offline model).

Resumable like every stage: the buffer is dumped (``rb.dumps``, sealed) with the number of rounds it holds
right after a round extends it, each round's trainer checkpoints in ``round_<r>/``, and a finished
round leaves ``round_<r>/round.json`` (verified on load). Every round is a function of the seed, the
round and the models it starts from, so a killed run resumes into the same result.
"""
from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer, SamplerWithoutReplacement

from gtfp.atomic import (SEAL, DamagedArtifact, load_json, plain_directory, record_path, save_json_atomic,
                          seal_directory, verify_directory)
from gtfp.config import digest
from gtfp.data.onpolicy import expert_continuation, relabelled_windows, rollout, visited_states
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.cases import crowdnav_cases
from gtfp.envs.transforms import PositionHistory
from gtfp.eval.closed_loop import evaluate_cases
from gtfp.model_ids import PLANNERS, RISK_PLANNERS, ModelId
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.pipeline.config import CostSection, GameSection, OnlineSection, TrainSection
from gtfp.pipeline.training import StageContext, TrainedGame, cost_planner_trainer, game_trainer, nom_planner_trainer
from gtfp.trainers.checkpoint import load_network

__all__ = ["load_selected", "train_online"]


def _round_seed(seed: int, round_: int) -> int:
    """The training-case seed of a round: the same for the game and its control."""
    return int(digest({"online": seed, "round": round_}), 16) % 2**62


def _buffer(data: TensorDictBase, section: OnlineSection, batch_size: int, run_dir: Path) -> ReplayBuffer:
    storage = LazyMemmapStorage(data.shape[0] + section.rounds * section.states, scratch_dir=run_dir / "buffer",
                                existsok=True)
    return ReplayBuffer(storage=storage, sampler=SamplerWithoutReplacement(drop_last=False), batch_size=batch_size)


def _dump_buffer(rb: ReplayBuffer, held: Path, rounds: int) -> None:
    """``rb.dumps(held)`` with the number of rounds it holds, then sealed (unsealed while it is rewritten, so a
    dump cut off midway never verifies). torchrl's ``prefetch.pkl`` is dropped: a pickle, and this buffer
    prefetches nothing."""
    (held / SEAL).unlink(missing_ok=True)
    record_path(held / SEAL).unlink(missing_ok=True)
    rb.dumps(held)
    (held / "prefetch.pkl").unlink(missing_ok=True)
    save_json_atomic({"rounds": rounds}, held / "rounds.json")
    seal_directory(held)


def _load_buffer(rb: ReplayBuffer, held: Path) -> int:
    """Load a :func:`_dump_buffer` dump into ``rb``; return the rounds it holds. torchrl's ``loads`` unpickles any
    pickle in the folder, so the folder must verify against its seal and hold only tensors and JSON."""
    remedy = f"delete {held.parent} to run the on-policy rounds again"
    rb.loads(plain_directory(verify_directory(held, remedy), remedy))
    return load_json(held / "rounds.json", remedy)["rounds"]


def _trainer(kind: ModelId, forecaster, planner, section: TrainSection, cost: CostSection, objective: str,
             rb: ReplayBuffer, val: TensorDictBase, run_dir: Path, epochs: int, ctx: StageContext):
    """The round's trainer: the offline stages' own (:func:`~gtfp.pipeline.training.nom_planner_trainer`,
    :func:`~gtfp.pipeline.training.cost_planner_trainer`, :func:`~gtfp.pipeline.training.game_trainer`) on the
    aggregated buffer, no schedule, the last epoch kept."""
    common = dict(train_data=rb, val_data=val, run_dir=run_dir, epochs=epochs, batch_size=section.batch_size,
                  lr=section.lr, scheduler=None, seed=ctx.seed, progress_bar=ctx.progress_bar, resume=True)
    if kind is ModelId.NOM_PLANNER:
        return nom_planner_trainer(forecaster, planner, **common)
    if kind is ModelId.COST_PLANNER or kind in RISK_PLANNERS:  # a risk-aware planner: ``cost`` holds its risk
        return cost_planner_trainer(forecaster, planner, section, cost, **common)
    return game_trainer(forecaster, planner, section, cost, objective, selection_metric="planner/loss_planner",
                        constraint_metric=None, **common)


def _val(policy: PlanningPolicy, cases: TensorDictBase, env: CrowdNavConfig, history: int) -> dict:
    metrics, _, _ = evaluate_cases(policy, cases, config=env, transform=PositionHistory(history=history))
    return metrics.to_json()


def _selected(records: list[dict]) -> int:
    return min(records, key=lambda r: (r["val"]["collision_rate"], -r["val"]["success_rate"], r["round"]))["round"]


def train_online(planner_id: ModelId | str, game: TrainedGame, section: OnlineSection,
                 train: TrainSection | GameSection, cost: CostSection, data: dict[str, TensorDictBase],
                 run_dir: str | Path, ctx: StageContext, *, expert, env: CrowdNavConfig, history: int,
                 horizon: int) -> tuple[Any, Any, dict]:
    """``section.rounds`` on-policy rounds from copies of the offline ``game``'s pair of ``planner_id`` (the
    Safe-Planner on the Adv-Forecaster, the game played on-policy with ``game.objective``; the Nom- or
    Cost-Planner or a risk-aware planner on the MLE-Forecaster, its controls). ``cost`` is the run's: a
    risk-aware planner trains under its own risk (:meth:`~gtfp.pipeline.training.TrainedGame.cost_of`).

    ``game`` is left as it is. Returns the copies at the selected round's weights with the record
    ``{"selected_round", "rounds": [{round, val, windows, time_s, rollout_s, label_s}, ...]}``; round 0 is
    the starting model, its ``val`` the same closed-loop check.
    """
    kind = ModelId(planner_id)
    if not kind.is_planner:
        raise ValueError(f"train_online: {kind} is not a planner; one of {[str(p) for p in PLANNERS]}")
    cost = game.cost_of(kind, cost)
    forecaster, planner = map(copy.deepcopy, game.pair(kind))
    objective = game.objective
    run_dir = Path(run_dir)
    offline = [{k: v.clone() for k, v in m.state_dict().items()} for m in (forecaster, planner)]
    policy = PlanningPolicy(forecaster, planner, time_step=env.time_step)
    cases = crowdnav_cases(env.scenario, "val", section.val_episodes, config=env)
    records_path = run_dir / "rounds.json"
    try:
        records = load_json(records_path) if records_path.exists() else []
    except DamagedArtifact as err:
        print(f"{err.path} is damaged ({err.why}); the online rounds start over", flush=True)
        records = []
    if not records:
        start = time.perf_counter()
        records = [{"round": 0, "val": _val(policy, cases, env, history), "windows": int(data["train"].shape[0]),
                    "time_s": time.perf_counter() - start}]
        save_json_atomic(records, records_path)
    rb = _buffer(data["train"], section, train.batch_size, run_dir)
    held = run_dir / "buffer_ckpt"
    if (held / "rounds.json").exists():
        in_buffer = _load_buffer(rb, held)
    else:
        rb.extend(data["train"])
        in_buffer = 0
    for round_ in range(1, section.rounds + 1):
        round_dir = run_dir / f"round_{round_}"
        if round_ < len(records):  # finished: its weights are the next round's start
            _load_last(kind, forecaster, planner, round_dir)
            continue
        start = time.perf_counter()
        parts = {"rollout_s": 0.0, "label_s": 0.0}  # a resumed round's are 0: its windows were already in the buffer
        if in_buffer < round_:
            batch = rollout(policy, env, num_envs=section.num_envs, seed=_round_seed(ctx.seed, round_), history=history)
            states = visited_states(batch, section.states, torch.Generator().manual_seed(_round_seed(ctx.seed, round_)))
            parts["rollout_s"] = time.perf_counter() - start
            continuation = expert_continuation(states, expert, env, horizon)
            parts["label_s"] = time.perf_counter() - start - parts["rollout_s"]
            windows = relabelled_windows(states, continuation, episode=-round_)
            rb.extend(windows)
            _dump_buffer(rb, held, round_)
            in_buffer = round_
        trainer = _trainer(kind, forecaster, planner, train, cost, objective, rb, data["val"], round_dir,
                           section.epochs, ctx)
        trainer.fit()
        records.append({"round": round_, "val": _val(policy, cases, env, history), "windows": len(rb),
                        "time_s": time.perf_counter() - start, **parts})
        save_json_atomic(records, records_path)
        print(f"{kind} online round {round_}: val collision {records[-1]['val']['collision_rate']:.3f}, "
              f"success {records[-1]['val']['success_rate']:.3f}, {len(rb)} windows; rollout "
              f"{parts['rollout_s']:.0f} s, expert labels {parts['label_s']:.0f} s, round {records[-1]['time_s']:.0f} s",
              flush=True)
    forecaster.load_state_dict(offline[0])  # the selection starts from the offline weights, as load_selected does
    planner.load_state_dict(offline[1])
    best = _apply_selected(kind, forecaster, planner, records, run_dir)
    return forecaster, planner, {"selected_round": best, "rounds": records}


def load_selected(kind: ModelId | str, forecaster, planner, run_dir: str | Path, rounds: int) -> int:
    """Load the round a finished :func:`train_online` of ``rounds`` rounds selected into the modules (which hold
    the offline weights it started from; round 0 leaves them) and return that round."""
    path = Path(run_dir) / "rounds.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} has no on-policy rounds (no rounds.json); run the pipeline with "
                                f"online.rounds > 0")
    records = load_json(path)
    if len(records) < rounds + 1:
        raise FileNotFoundError(f"{path} holds {len(records) - 1} of the {rounds} on-policy rounds; finish the run")
    return _apply_selected(kind, forecaster, planner, records, Path(run_dir))


def _apply_selected(kind: str, forecaster, planner, records: list[dict], run_dir: Path) -> int:
    """The selected round of ``records``, its weights loaded into the modules (round 0: left as they are)."""
    best = _selected(records)
    if best > 0:
        _load_last(kind, forecaster, planner, run_dir / f"round_{best}")
    return best


def _load_last(kind: ModelId | str, forecaster, planner, round_dir: Path) -> None:
    """The weights a finished round left (its trainer's ``last.pt``) into the modules (the control trains only
    its planner)."""
    load_network(round_dir / "last.pt", "planner", into=planner)
    if ModelId(kind) is ModelId.SAFE_PLANNER:
        load_network(round_dir / "last.pt", "forecaster", into=forecaster)
