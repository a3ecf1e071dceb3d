"""No artifact gtfp reads may run code (issue #24): every loader refuses a pickle payload, naming the file.

Each artifact is built small and real (the committed expert, a training checkpoint, a stage
checkpoint, a dumped replay buffer, a demonstrations entry), a payload that writes a marker file
when unpickled is put into it, and its checksum record or seal is recomputed, as an attacker who
can write the file would. ``test_every_payload_runs_when_unpickled`` shows each payload is live.
"""
from __future__ import annotations

import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyMemmapStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.objectives import LossModule

from gtfp import keys
from gtfp.atomic import DamagedArtifact, save_atomic, save_json_atomic, seal_directory
from gtfp.config import load_config
from gtfp.data import demonstrations
from gtfp.data import DemoConfig
from gtfp.data.demonstrations import demonstrations_entry, load_demonstrations
from gtfp.envs import CrowdNavConfig
from gtfp.modules.forecaster import Forecaster
from gtfp.modules.planner import Planner
from gtfp.modules.robot_policies import ORCARobotPolicy
from gtfp.modules.sarl import EXPERT_WEIGHTS, SARLPolicy
from gtfp.pipeline import online
from gtfp.pipeline.config import ExpertSection, OnlineSection
from gtfp.pipeline.factories import make_expert
from gtfp.pipeline.training import TrainedGame
from gtfp.trainers import SupervisedTrainer, load_checkpoint
from gtfp.pipeline.sarl import SARLTraining
from gtfp.trainers.sarl_config import SARLConfig

ROOT = Path(__file__).resolve().parents[1]
REFUSED = "something other than tensors and plain data"


def _named(path: Path) -> str:
    """A pattern matching ``path`` verbatim in an error message."""
    return re.escape(str(path))


class Payload:
    """Writes ``marker`` when unpickled (what a hostile artifact would run), then is None, so the load goes on."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return eval, (f"[__import__('pathlib').Path({self.marker!r}).write_text('ran'), None][1]",)


@pytest.fixture
def marker(tmp_path) -> Path:
    path = tmp_path / "payload-ran"
    yield path
    assert not path.exists(), "the payload ran"


def _expert_with_payload(path: Path, marker: Path) -> Path:
    """The committed expert's checkpoint with the payload beside its weights."""
    ckpt = torch.load(EXPERT_WEIGHTS, weights_only=True)
    torch.save({**ckpt, "note": Payload(marker)}, path)
    return path


def test_every_payload_runs_when_unpickled(tmp_path):
    """The payloads below are live: an unsafe load of each artifact runs them (so every test here can fail)."""
    marker = tmp_path / "ran"
    torch.load(_expert_with_payload(tmp_path / "expert.pt", marker), weights_only=False)
    assert marker.read_text() == "ran"
    marker.unlink()
    held = _buffer_with_payload(tmp_path / "online", marker)
    _small_buffer(tmp_path / "fresh").loads(held)
    assert marker.read_text() == "ran"
    marker.unlink()
    TensorDict.load_memmap(_demos_with_payload(tmp_path / "demos", marker), allow_pickle=True)
    assert marker.read_text() == "ran"


# ---------------------------------------------------------------------- SARL weights: --policy, expert.policy


def test_sarl_from_checkpoint_refuses_a_payload(tmp_path, marker):
    bad = _expert_with_payload(tmp_path / "expert.pt", marker)
    with pytest.raises(ValueError, match=rf"{_named(bad)}: not a SARL checkpoint: it holds {REFUSED} \(eval\)"):
        SARLPolicy.from_checkpoint(bad)


def test_expert_policy_file_is_refused_by_the_pipeline(tmp_path, marker):
    bad = _expert_with_payload(tmp_path / "expert.pt", marker)
    with pytest.raises(ValueError, match=rf"{_named(bad)}: .*{REFUSED}"):
        make_expert(ExpertSection(policy=str(bad), orca_safety_space=0.0, low_precision=False), CrowdNavConfig())


def test_the_eval_cli_exits_with_one_line_naming_the_file(tmp_path, marker):
    bad = _expert_with_payload(tmp_path / "expert.pt", marker)
    run = subprocess.run([sys.executable, "-m", "gtfp.eval", "--policy", str(bad), "--episodes", "1"], cwd=ROOT,
                         env=dict(os.environ, GTFP_COMPILE="0"), capture_output=True, text=True, timeout=300)
    assert run.returncode != 0 and "Traceback" not in run.stderr, run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert str(bad) in last and REFUSED in last, run.stderr


# ---------------------------------------------------------------------------- SARL training checkpoint.pt


def test_sarl_training_refuses_a_checkpoint_with_a_payload(tmp_path, marker):
    overrides = [f"run_dir={tmp_path / 'run'}", "logger.backend=none", "progress_bar=false"]
    cfg = load_config(SARLConfig, ROOT / "recipes" / "train_sarl.yaml", overrides)
    training = SARLTraining(cfg, evaluate=None)
    training.save()
    ckpt = torch.load(training.ckpt_path, weights_only=True)
    ckpt["train"]["history"]["note"] = Payload(marker)
    save_atomic(ckpt, training.ckpt_path)  # the checksum record matches the new content
    with pytest.raises(DamagedArtifact, match=rf"checkpoint\.pt is damaged: it holds {REFUSED} \(eval\).*"
                                              r"delete .*checkpoint\.pt to train from scratch"):
        SARLTraining(cfg, evaluate=None)


# ---------------------------------------------------------------------------- stage checkpoints last.pt / best.pt


class _MSELoss(LossModule):
    out_keys = ["loss_planner"]

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, td):
        err = (self.net(td[keys.ROBOT_HISTORY].flatten(-2)) - td[keys.ROBOT_FUTURE].flatten(-2)).pow(2).mean()
        return TensorDict(loss_planner=err)


def _stage(run_dir: Path) -> SupervisedTrainer:
    g = torch.Generator().manual_seed(0)
    data = TensorDict({keys.ROBOT_HISTORY: torch.randn(8, 2, 2, generator=g),
                       keys.ROBOT_FUTURE: torch.randn(8, 2, 2, generator=g)}, batch_size=[8])
    torch.manual_seed(0)
    net = nn.Linear(4, 4)
    return SupervisedTrainer(_MSELoss(net), net, train_data=data, val_data=data, run_dir=run_dir, epochs=1,
                             batch_size=4, lr=1e-2, scheduler=None, progress_bar=False, seed=0, resume=True)


@pytest.mark.parametrize("name", ["last.pt", "best.pt"])
def test_stage_checkpoints_refuse_a_payload(tmp_path, marker, name):
    _stage(tmp_path).fit()
    path = tmp_path / name
    state = load_checkpoint(path)
    save_atomic({**state, "note": Payload(marker)}, path)
    with pytest.raises(DamagedArtifact, match=rf"{_named(path)} is damaged"):
        _stage(tmp_path).load_best() if name == "best.pt" else _stage(tmp_path)


# ---------------------------------------------------------------------------- the on-policy replay buffer dumps


def _small_buffer(run_dir: Path) -> ReplayBuffer:
    storage = LazyMemmapStorage(16, scratch_dir=run_dir / "buffer", existsok=True)
    return ReplayBuffer(storage=storage, sampler=SamplerWithoutReplacement(drop_last=False), batch_size=4)


def _windows() -> TensorDict:
    return TensorDict({keys.ROBOT_FUTURE: torch.arange(20.0).view(10, 1, 2)}, batch_size=[10])


def _buffer_with_payload(run_dir: Path, marker: Path) -> Path:
    """A finished round's buffer dump, sealed, whose ``prefetch.pkl`` (``rb.loads`` unpickles it) is a payload."""
    rb = _small_buffer(run_dir)
    rb.extend(_windows())
    held = run_dir / "buffer_ckpt"
    rb.dumps(held)
    (held / "prefetch.pkl").write_bytes(pickle.dumps(Payload(marker)))
    save_json_atomic({"rounds": 1}, held / "rounds.json")
    seal_directory(held)
    return held


def test_a_dumped_buffer_round_trips_and_holds_no_pickle(tmp_path):
    rb = _small_buffer(tmp_path)
    rb.extend(_windows())
    held = tmp_path / "buffer_ckpt"
    for rounds in (1, 2):  # dumped again after the next round: resealed
        online._dump_buffer(rb, held, rounds)
    assert not [p for p in held.rglob("*") if p.suffix in (".pkl", ".pickle", ".pt", ".t")]
    again = _small_buffer(tmp_path / "resumed")
    assert online._load_buffer(again, held) == 2
    assert len(again) == 10 and torch.equal(again[:][keys.ROBOT_FUTURE], _windows()[keys.ROBOT_FUTURE])


def test_a_dumped_buffer_with_a_payload_is_refused(tmp_path, marker):
    held = _buffer_with_payload(tmp_path, marker)
    with pytest.raises(ValueError, match=rf"{_named(held / 'prefetch.pkl')}: not a memory-mapped tensor"):
        online._load_buffer(_small_buffer(tmp_path / "resumed"), held)


def test_a_buffer_dump_changed_after_sealing_is_damaged(tmp_path, marker):
    held = _buffer_with_payload(tmp_path, marker)
    (held / "prefetch.pkl").write_bytes(pickle.dumps(Payload(marker)) + b" ")
    with pytest.raises(DamagedArtifact, match=r"prefetch\.pkl is damaged.*delete .* to run the on-policy rounds"):
        online._load_buffer(_small_buffer(tmp_path / "resumed"), held)


def test_train_online_loads_the_buffer_through_the_checks(tmp_path, marker, monkeypatch):
    """``train_online`` resumes its buffer with :func:`~gtfp.pipeline.online._load_buffer`, before anything else."""
    held = _buffer_with_payload(tmp_path, marker)
    monkeypatch.setattr(online, "_val", lambda *args: {"collision_rate": 0.0, "success_rate": 1.0})
    section = OnlineSection(rounds=1, num_envs=1, states=1, epochs=1, val_episodes=1)
    train = type("Train", (), {"batch_size": 4})()
    modules = Forecaster(history=2, horizon=2, hidden=4), Planner(history=2, horizon=2, hidden=4)
    with pytest.raises(ValueError, match=rf"{_named(held / 'prefetch.pkl')}: not a memory-mapped tensor"):
        online.train_online("nom_planner", TrainedGame("paper", "game", *modules, modules[1], *modules, {}), section, train, None,
                            {"train": _windows()}, tmp_path, None, expert=None, env=CrowdNavConfig(), history=2,
                            horizon=2)


# ---------------------------------------------------------------------------- the demonstrations cache


SMALL = DemoConfig(episodes=4, num_envs=4, noise=0.2, seed=3)


def _demos_with_payload(cache_dir: Path, marker: Path) -> Path:
    """A finished ``demos-*`` entry with a pickled ``NonTensorData`` field (``other.pickle``), resealed."""
    entry = demonstrations_entry(cache_dir, "orca", SMALL)
    entry.mkdir(parents=True)
    episodes = TensorDict({"length": torch.arange(4)}, batch_size=[4])
    episodes.set_non_tensor("note", Payload(marker))
    episodes.memmap(entry)
    (entry / "gtfp.json").write_text("{}")
    seal_directory(entry)
    assert list(entry.rglob("other.pickle"))
    return entry


def test_a_demonstrations_entry_with_a_pickled_field_is_refused(tmp_path, marker, monkeypatch):
    entry = _demos_with_payload(tmp_path, marker)
    monkeypatch.setattr(demonstrations, "collect_episodes", lambda *a, **k: pytest.fail("collected again"))
    refused = rf"{_named(entry)}/.*other\.pickle: not a memory-mapped tensor.*delete {_named(entry)}"
    with pytest.raises(ValueError, match=refused):
        load_demonstrations(ORCARobotPolicy(0.15), "orca", SMALL, cache_dir=tmp_path, progress=False)
