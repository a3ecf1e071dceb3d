"""Trainers on tiny self-made forecaster/planner losses over synthetic windows (gtfp.keys layout)."""
from __future__ import annotations

import json
import math
import shutil

import pytest
import torch
from hypothesis import given, settings, strategies as st
from tensordict import TensorDict
from torch import nn
from torch.optim.lr_scheduler import ReduceLROnPlateau
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, RandomSampler, ReplayBuffer, SamplerWithoutReplacement
from torchrl.objectives import LossModule
from torchrl.record.loggers import CSVLogger

from gtfp import keys
from gtfp.atomic import save_atomic
from gtfp.trainers import (
    GameTrainer,
    SelectionRule,
    SupervisedTrainer,
    TrainingDiverged,
    load_checkpoint,
)
from gtfp.trainers.base import CheckpointMismatch
from gtfp.modules.forecaster import Forecaster as GtfpForecaster
from gtfp.objectives import MLEForecasterLoss
from gtfp.trainers.checkpoint import STAGE_SCHEMA, load_network

H, TH, TF = 3, 4, 4
N_TRAIN, N_VAL, BATCH = 90, 40, 16  # 6 minibatches per epoch, the last one partial
STEPS_PER_EPOCH = math.ceil(N_TRAIN / BATCH)


def make_windows(n: int, seed: int) -> TensorDict:
    """Constant-velocity humans and a robot walking straight to its goal."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(-TH + 1, TF + 1, dtype=torch.float32)  # [Th + Tf]
    h0, hv = torch.randn(n, H, 1, 2, generator=g) * 2, torch.randn(n, H, 1, 2, generator=g) * 0.3
    humans = h0 + hv * t[:, None]  # [n, H, Th+Tf, 2]
    r0, rv = torch.randn(n, 1, 2, generator=g), torch.randn(n, 1, 2, generator=g) * 0.3
    robot = r0 + rv * t[:, None]  # [n, Th+Tf, 2]
    return TensorDict({
        keys.HUMANS_HISTORY: humans[:, :, :TH], keys.HUMANS_FUTURE: humans[:, :, TH:],
        keys.ROBOT_HISTORY: robot[:, :TH], keys.ROBOT_FUTURE: robot[:, TH:], keys.ROBOT_GOAL: robot[:, -1],
    }, batch_size=[n])


class Forecaster(nn.Module):
    """[B, H, Th, 2] -> [B, H, Tf, 2], one MLP shared over humans; dropout makes training use the global RNG."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(TH * 2, 32), nn.ReLU(), nn.Dropout(0.1), nn.Linear(32, TF * 2))

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        return self.net(history.flatten(-2)).unflatten(-1, (TF, 2))


class Planner(nn.Module):
    """(robot history [B, Th, 2], goal [B, 2], forecast [B, H, Tf, 2]) -> plan [B, Tf, 2]."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(TH * 2 + 2 + H * TF * 2, 32), nn.Tanh(), nn.Linear(32, TF * 2))

    def forward(self, history, goal, forecast):
        return self.net(torch.cat([history.flatten(-2), goal, forecast.flatten(-3)], -1)).unflatten(-1, (TF, 2))


def proximity_cost(plan: torch.Tensor, forecast: torch.Tensor) -> torch.Tensor:
    """Smooth closeness of the plan [B, Tf, 2] to forecasts [B, H, Tf, 2], mean over the batch."""
    return torch.exp(-(plan[:, None] - forecast).pow(2).sum(-1)).sum(-1).amax(-1).mean()


class MLELoss(LossModule):
    out_keys = ["loss_forecaster", "ade", "fde"]

    def __init__(self, forecaster: Forecaster) -> None:
        super().__init__()
        self.forecaster = forecaster

    def forward(self, td):
        err = (self.forecaster(td[keys.HUMANS_HISTORY]) - td[keys.HUMANS_FUTURE]).norm(dim=-1)  # [B, H, Tf]
        return TensorDict(loss_forecaster=err.pow(2).mean(), ade=err.mean(), fde=err[..., -1].mean())


class GameLoss(LossModule):
    """Adv-Forecaster (``loss_forecaster``) or Safe-Planner (``loss_planner``) toy game loss."""

    def __init__(self, forecaster: Forecaster, planner: Planner, player: str) -> None:
        super().__init__()
        self.forecaster, self.planner, self.player = forecaster, planner, player
        self.seen_planner_weights: list[torch.Tensor] = []

    def forward(self, td):
        forecast = self.forecaster(td[keys.HUMANS_HISTORY])
        plan = self.planner(td[keys.ROBOT_HISTORY], td[keys.ROBOT_GOAL], forecast)
        if self.training:
            self.seen_planner_weights.append(self.planner.net[0].weight.detach().clone())
        cost = proximity_cost(plan, forecast)
        ade = (forecast - td[keys.HUMANS_FUTURE]).norm(dim=-1).mean()
        if self.player == "forecaster":
            mse = (forecast - td[keys.HUMANS_FUTURE]).pow(2).mean()
            return TensorDict(loss_forecaster=mse - 0.1 * cost, ade=ade, plan_cost=cost)
        mse = (plan - td[keys.ROBOT_FUTURE]).pow(2).mean()
        return TensorDict(loss_planner=mse + 0.1 * cost, ade=ade, plan_cost=cost)


def fast_plateau(optimizer):
    """Decays almost every epoch, so a resume that lost the scheduler state would show."""
    return ReduceLROnPlateau(optimizer, patience=0, factor=0.5, threshold=0.9)


def supervised(run_dir, *, init_seed=1, train_data=None, val_data=None, **kw):
    torch.manual_seed(init_seed)
    forecaster = Forecaster()
    kw = {"epochs": 5, "batch_size": BATCH, "lr": 1e-2, "scheduler": fast_plateau, "selection_metric": "ade",
          "progress_bar": False, "seed": 7, **kw}
    trainer = SupervisedTrainer(MLELoss(forecaster), forecaster,
                                train_data=make_windows(N_TRAIN, 0) if train_data is None else train_data,
                                val_data=make_windows(N_VAL, 1) if val_data is None else val_data, run_dir=run_dir, **kw)
    return trainer, [forecaster]


def game(run_dir, *, init_seed=1, train_data=None, **kw):
    torch.manual_seed(init_seed)
    forecaster, planner = Forecaster(), Planner()
    kw = {"epochs": 5, "batch_size": BATCH, "lr": 1e-2, "scheduler": fast_plateau, "progress_bar": False,
          "seed": 7, **kw}
    trainer = GameTrainer(GameLoss(forecaster, planner, "forecaster"), GameLoss(forecaster, planner, "planner"),
                          forecaster_params=forecaster, planner_params=planner,
                          train_data=make_windows(N_TRAIN, 0) if train_data is None else train_data,
                          val_data=make_windows(N_VAL, 1), run_dir=run_dir, **kw)
    return trainer, [forecaster, planner]


def test_a_zero_planner_lr_freezes_the_planner_for_a_best_response(tmp_path):
    trainer, (forecaster, planner) = game(tmp_path, epochs=2, planner_lr=0.0)
    before = (params_of([forecaster]), params_of([planner]))
    trainer.fit()
    assert all(torch.equal(a, b) for a, b in zip(params_of([planner]), before[1]))
    assert not all(torch.equal(a, b) for a, b in zip(params_of([forecaster]), before[0]))
    assert trainer.history[-1]["lr/planner"] == 0.0 and trainer.history[-1]["lr/forecaster"] == 1e-2


def buffer_of(windows, storage=None, batch_size=BATCH, **sampler):
    """The windows in a torchrl replay buffer iterated as epochs, each window tagged with its id."""
    rb = ReplayBuffer(storage=storage or LazyTensorStorage(1000), sampler=SamplerWithoutReplacement(**sampler),
                      batch_size=batch_size)
    rb.extend(windows.clone().set("id", torch.arange(windows.shape[0])))
    return rb


def params_of(modules):
    return [p.detach().clone() for m in modules for p in m.parameters()]


def without_timing(history):
    return [{k: v for k, v in row.items() if not k.startswith("time/")} for row in history]


def test_supervised_learns_selects_best_and_logs(tmp_path):
    logger = CSVLogger("mle", log_dir=str(tmp_path / "logs"))
    trainer, (forecaster,) = supervised(tmp_path / "run", epochs=6, scheduler=None, logger=logger, val_batch_size=16)
    trainer.register_op("eval", lambda epoch: {"eval_mode": float(not forecaster.training), "epoch_seen": epoch})
    trainer.register_op("log", lambda epoch, record, scale: {"scaled": scale * record["val/ade"]}, scale=2.0)
    history = trainer.fit()
    assert all(row["val/eval_mode"] == 1.0 and row["val/epoch_seen"] == row["epoch"] for row in history)
    assert all(row["scaled"] == 2.0 * row["val/ade"] for row in history)
    assert forecaster.training

    assert [row["epoch"] for row in history] == list(range(7))
    assert history[-1]["optim_steps"] == 6 * STEPS_PER_EPOCH
    assert history[-1]["val/ade"] < 0.5 * history[0]["val/ade"]
    assert history[-1]["train/loss_forecaster"] < history[1]["train/loss_forecaster"]
    best = min(range(7), key=lambda e: history[e]["val/ade"])
    assert trainer.best_epoch == best
    assert json.loads((tmp_path / "run" / "history.json").read_text()) == history
    lines = (tmp_path / "logs" / "mle" / "scalars" / "val" / "ade.csv").read_text().splitlines()
    assert [float(line.split(",")[1]) for line in lines] == pytest.approx([row["val/ade"] for row in history])
    assert [int(line.split(",")[0]) for line in lines] == list(range(7))  # logged at step = epoch
    assert not (tmp_path / "logs" / "mle" / "scalars" / "step.csv").exists()  # no metric named step
    steps = (tmp_path / "logs" / "mle" / "scalars" / "optim_steps.csv").read_text().splitlines()
    assert [float(line.split(",")[1]) for line in steps] == [row["optim_steps"] for row in history]
    state = load_checkpoint(tmp_path / "run" / "last.pt")  # a checkpoint counts optimizer steps by the same name
    assert state["optim_steps"] == history[-1]["optim_steps"] and "step" not in state

    assert trainer.load_best() == best
    loss = MLELoss(forecaster).eval()
    with torch.no_grad():
        assert loss(trainer.val_data)["ade"].item() == pytest.approx(history[best]["val/ade"], rel=1e-6)


@pytest.mark.parametrize("make", [supervised, game], ids=["supervised", "game"])
@pytest.mark.parametrize("kill", ["raise_after_checkpoint", "request_stop"])
def test_resume_equals_uninterrupted_bitwise(tmp_path, make, kill):
    full, modules = make(tmp_path / "full")
    full_history = full.fit()
    expected = params_of(modules)
    assert len({row[k] for row in full_history for k in row if k.startswith("lr/")}) > 1, "lr never changed"

    class Killed(Exception):
        pass

    first, _ = make(tmp_path / "cut")
    if kill == "request_stop":
        first.register_op("post_epoch", lambda epoch, record: epoch == 2 and first.request_stop())
        assert first.fit()[-1]["epoch"] == 2
    else:
        def crash_after_epoch_2(path, epoch):
            if epoch == 2:
                raise Killed

        first.register_op("checkpoint", crash_after_epoch_2)
        with pytest.raises(Killed):
            first.fit()

    torch.rand(1000)  # disturb the global RNG: the resumed run must restore it
    with pytest.raises(CheckpointMismatch, match=r"players\.forecaster\.loss\.state \(saved"):
        make(tmp_path / "cut", init_seed=99, resume=True)  # other starting weights: another run
    resumed, resumed_modules = make(tmp_path / "cut", resume=True)  # built as the cut run was, then loaded
    assert resumed.epoch == 2
    history = resumed.fit()
    got = params_of(resumed_modules)
    assert len(got) == len(expected) and all(torch.equal(a, b) for a, b in zip(got, expected))
    assert without_timing(history) == without_timing(full_history)
    for p_full, p_res in zip(full.players, resumed.players):
        a, b = p_full.optimizer.state_dict()["state"], p_res.optimizer.state_dict()["state"]
        assert a.keys() == b.keys() and all(torch.equal(a[i]["exp_avg_sq"], b[i]["exp_avg_sq"]) for i in a)


@pytest.mark.parametrize("poison, why", [(math.nan, "is not finite"), (math.inf, "is not finite"),
                                         (1e9, "exceeds the divergence threshold")])
def test_divergence_stops_with_clear_error_and_keeps_last_good_checkpoint(tmp_path, poison, why):
    trainer, (forecaster,) = supervised(tmp_path, divergence_threshold=1e6)
    bad_step = 2 * STEPS_PER_EPOCH + 3
    calls = []
    saved = {}

    def poison_batch(batch):
        calls.append(None)
        if len(calls) == bad_step:
            batch = batch.clone()
            batch[keys.HUMANS_FUTURE] = batch[keys.HUMANS_FUTURE] * poison
            return batch

    trainer.register_op("batch", poison_batch)
    trainer.register_op("checkpoint", lambda path, epoch: saved.update({epoch: params_of([forecaster])}))
    with pytest.raises(TrainingDiverged) as info:
        trainer.fit()

    err = info.value
    assert (err.epoch, err.optim_step, err.loss_key) == (3, bad_step, "loss_forecaster")
    message = str(err)
    for part in ("loss_forecaster", "epoch 3", f"optimizer step {bad_step}", why, "epoch 2", str(tmp_path / "last.pt")):
        assert part in message
    state = load_checkpoint(tmp_path / "last.pt")
    assert state["epoch"] == 2 and len(state["history"]) == 3
    restored = Forecaster()
    restored.load_state_dict({k[len("forecaster."):]: v for k, v in state["modules"]["forecaster"].items()})
    assert all(torch.equal(a, b) for a, b in zip(params_of([restored]), saved[2]))
    files = sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".sha256"))  # not the checksum records
    assert files == ["best.pt", "history.json", "last.pt"]


def test_game_alternates_planner_then_forecaster_with_disjoint_optimizers(tmp_path):
    trainer, (forecaster, planner) = game(tmp_path, epochs=1)
    adv_loss = trainer.players[1].loss_module
    events = []
    trainer.register_op("post_optim", lambda player, losses: events.append(
        (player, params_of([forecaster]), params_of([planner]))))
    before = (params_of([forecaster]), params_of([planner]))
    trainer.fit()

    assert [e[0] for e in events] == ["planner", "forecaster"] * STEPS_PER_EPOCH
    prev_f, prev_p = before
    for i, (player, f, p) in enumerate(events):
        same_f = all(torch.equal(a, b) for a, b in zip(f, prev_f))
        same_p = all(torch.equal(a, b) for a, b in zip(p, prev_p))
        assert (same_f, same_p) == ((True, False) if player == "planner" else (False, True))
        if player == "planner":  # the forecaster step of this minibatch saw the just-updated planner
            assert torch.equal(adv_loss.seen_planner_weights[i // 2], p[0])
        prev_f, prev_p = f, p
    history = trainer.history
    assert {"train/planner/loss_planner", "train/forecaster/loss_forecaster", "val/forecaster/ade",
            "lr/planner", "lr/forecaster"} <= history[-1].keys()


@pytest.mark.parametrize("on", ["train", "val"])
def test_scheduler_steps_once_per_epoch_on_the_chosen_mean_loss(tmp_path, on):
    seen = []

    class Recording(ReduceLROnPlateau):
        def step(self, metrics):
            seen.append(metrics)
            super().step(metrics)

    trainer, _ = supervised(tmp_path, epochs=3, scheduler=Recording, scheduler_on=on)
    history = trainer.fit()
    assert seen == [row[f"{on}/loss_forecaster"] for row in history[1:]]


finite = st.floats(-10, 10, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.one_of(finite, st.just(math.nan)), finite), min_size=1, max_size=12),
       st.sampled_from(["min", "max"]), st.floats(0, 1), st.integers(0, 3))
def test_selection_rule_picks_the_best_feasible_earliest_epoch(rows, mode, tol, min_epoch):
    records = [{"epoch": e, "val/cost": c, "val/ade": a} for e, (c, a) in enumerate(rows)]
    best = SelectionRule("cost", mode=mode, constraint="ade", tolerance=tol, min_epoch=min_epoch).best_epoch(records)
    bound = rows[0][1] + tol * abs(rows[0][1])
    feasible = [e for e, (c, a) in enumerate(rows) if a <= bound and math.isfinite(c)]
    if not feasible:
        assert best is None
        return
    late = [e for e in feasible if e >= min_epoch]
    pool = late or feasible  # earlier epochs only when no later one qualifies
    sign = 1 if mode == "min" else -1
    target = min(sign * rows[e][0] for e in pool)
    assert best == min(e for e in pool if sign * rows[e][0] == target)


def test_invalid_configurations_are_rejected(tmp_path):
    f, p = Forecaster(), Planner()
    adv, safe = GameLoss(f, p, "forecaster"), GameLoss(f, p, "planner")
    data = make_windows(20, 0)
    common = {"train_data": data, "val_data": data, "run_dir": tmp_path / "g", "progress_bar": False}
    with pytest.raises(ValueError, match="owned by both"):
        GameTrainer(adv, safe, forecaster_params=f, planner_params=[*p.parameters(), f.net[0].weight], **common)
    with pytest.raises(ValueError, match="not parameters of GameLoss"):
        GameTrainer(adv, safe, forecaster_params=Forecaster(), planner_params=p, **common)
    with pytest.raises(ValueError, match="train_data must have at least one batch dim and some windows"):
        GameTrainer(adv, safe, forecaster_params=f, planner_params=p, **{**common, "train_data": data[:0]})
    rb = ReplayBuffer(storage=LazyTensorStorage(100), sampler=RandomSampler(), batch_size=20)
    rb.extend(data)
    with pytest.raises(TypeError, match="needs a SamplerWithoutReplacement"):
        SupervisedTrainer(MLELoss(f), f, **{**common, "train_data": rb, "batch_size": 20})
    with pytest.raises(ValueError, match="samples batch_size=16 but the trainer has batch_size=128"):
        SupervisedTrainer(MLELoss(f), f, **{**common, "train_data": buffer_of(data)})
    with pytest.raises(ValueError, match="sampler has drop_last=True but the trainer has drop_last=False"):
        SupervisedTrainer(MLELoss(f), f, **{**common, "train_data": buffer_of(data, drop_last=True), "batch_size": BATCH})
    with pytest.raises(ValueError, match="cannot infer loss_key"):
        SupervisedTrainer(GameLoss(f, p, "planner"), p, **common)

    trainer, _ = supervised(tmp_path / "s", epochs=1, selection_metric="minade")
    with pytest.raises(ValueError, match="unknown hook stage"):
        trainer.register_op("pre_optim", print)
    with pytest.raises(KeyError, match="'minade' is not among the val metrics \\['ade', 'fde', 'loss_forecaster'\\]"):
        trainer.fit()

    supervised(tmp_path / "r", epochs=1)[0].fit()
    with pytest.raises(FileExistsError, match="pass resume=True"):
        supervised(tmp_path / "r", epochs=1)
    with pytest.raises(CheckpointMismatch, match=r"trainer\.batch_size \(saved 16, now 8\)"):
        supervised(tmp_path / "r", epochs=1, batch_size=8, resume=True)


class WeightedMLELoss(MLELoss):
    """:class:`MLELoss` with a coefficient buffer and a plain setting, as the game losses have."""

    def __init__(self, forecaster: Forecaster, coeff: float = 1.0, objective: str = "paper") -> None:
        super().__init__(forecaster)
        self.objective = objective
        self.register_buffer("coeff", torch.tensor(coeff))

    def forward(self, td):
        out = super().forward(td)
        return out.set("loss_forecaster", self.coeff * out["loss_forecaster"])


def weighted(run_dir, *, coeff=1.0, objective="paper", train_data=None, **kw):
    torch.manual_seed(1)
    forecaster = Forecaster()
    kw = {"epochs": 2, "batch_size": BATCH, "lr": 1e-2, "selection_metric": "ade", "progress_bar": False, "seed": 7,
          "settings": {"mle": {"loss": "mse"}}, "resume": True, **kw}
    trainer = SupervisedTrainer(WeightedMLELoss(forecaster, coeff, objective), forecaster,
                                train_data=make_windows(N_TRAIN, 0) if train_data is None else train_data,
                                val_data=make_windows(N_VAL, 1), run_dir=run_dir, **kw)
    return trainer, [forecaster]


def scaled(windows: TensorDict, factor: float) -> TensorDict:
    return windows.apply(lambda x: x * factor)


@pytest.mark.parametrize("change, field", [
    ({"lr": 0.05}, r"players\.forecaster\.optimizer\.lr \(saved 0\.01, now 0\.05\)"),
    ({"coeff": 5.0}, r"players\.forecaster\.loss\.coeff \(saved 1\.0, now 5\.0\)"),
    ({"objective": "released"}, r"players\.forecaster\.loss\.objective \(saved 'paper', now 'released'\)"),
    ({"settings": {"mle": {"loss": "ade"}}}, r"mle\.loss \(saved 'mse', now 'ade'\)"),
    ({"train_data": scaled(make_windows(N_TRAIN, 0), 3.0)}, r"data\.train \(saved '\w+', now '\w+'\)"),
    ({"inputs": {"forecaster": "other"}}, r"inputs\.forecaster \(saved '<absent>', now 'other'\)"),
])
def test_a_checkpoint_records_what_it_was_trained_under(tmp_path, change, field):
    """Every setting, coefficient, objective and data digest is compared on resume and on load_best, naming
    the field; ``retrain=True`` trains again from scratch into what a fresh run gives."""
    first, _ = weighted(tmp_path / "run")
    first.fit()
    for path in ("last.pt", "best.pt"):
        assert load_checkpoint(tmp_path / "run" / path)["record"]["schema"] == STAGE_SCHEMA
    with pytest.raises(CheckpointMismatch, match=rf"{tmp_path / 'run' / 'last.pt'}: .*{field}.*retrain=True"):
        weighted(tmp_path / "run", **change)
    with pytest.raises(CheckpointMismatch, match=r"trainer\.epochs \(it has trained 2, now 1\)"):
        weighted(tmp_path / "run", epochs=1)  # fewer epochs than it trained: its selection saw more

    retrained, modules = weighted(tmp_path / "run", retrain=True, **change)
    assert retrained.epoch == -1 and retrained.history == []
    retrained.fit()
    fresh, fresh_modules = weighted(tmp_path / "fresh", **change)
    fresh.fit()
    assert all(torch.equal(a, b) for a, b in zip(params_of(modules), params_of(fresh_modules)))
    assert without_timing(retrained.history) == without_timing(fresh.history)

    weighted(tmp_path / "orig")[0].fit()
    for name in ("best.pt", ".best.pt.sha256"):  # the changed run's best.pt beside the original's last.pt
        shutil.copy(tmp_path / "fresh" / name, tmp_path / "orig" / name)
    name = field.split(r" \(")[0]  # saved and now the other way round
    with pytest.raises(CheckpointMismatch, match=rf"{tmp_path / 'orig' / 'best.pt'}: .*{name} \(saved"):
        weighted(tmp_path / "orig")[0].load_best()


def test_a_checkpoint_of_another_schema_or_an_older_gtfp_is_refused(tmp_path, monkeypatch):
    weighted(tmp_path / "run")[0].fit()
    import gtfp.trainers.base as base

    monkeypatch.setattr(base, "STAGE_SCHEMA", STAGE_SCHEMA + 1)
    with pytest.raises(CheckpointMismatch, match=rf"schema \(saved {STAGE_SCHEMA}, now {STAGE_SCHEMA + 1}\)"):
        weighted(tmp_path / "run")
    monkeypatch.undo()
    old = load_checkpoint(tmp_path / "run" / "last.pt")
    del old["record"]
    save_atomic(old, tmp_path / "run" / "last.pt")
    with pytest.raises(CheckpointMismatch, match="written by an older gtfp"):
        weighted(tmp_path / "run")


def test_a_diverged_run_continues_with_a_lower_lr_when_asked(tmp_path):
    """``allow_changed=("lr",)`` resumes with the new rate in place of the saved one: it is not loaded back."""
    first, _ = weighted(tmp_path / "run", lr=1e-2, epochs=1)
    first.fit()
    resumed, _ = weighted(tmp_path / "run", lr=1e-3, epochs=2, allow_changed=("lr",))
    assert resumed.epoch == 1
    assert [g["lr"] for g in resumed.players[0].optimizer.param_groups] == [pytest.approx(1e-3)]
    with pytest.raises(ValueError, match="allow_changed may name"):
        weighted(tmp_path / "run", allow_changed=("batch_size",))


def test_save_atomic_leaves_previous_file_intact_on_failure(tmp_path):
    path = tmp_path / "ckpt.pt"
    save_atomic({"w": torch.arange(3)}, path)
    with pytest.raises(Exception):
        save_atomic({"w": lambda: None}, path)
    assert torch.equal(load_checkpoint(path)["w"], torch.arange(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ckpt.pt.sha256", "ckpt.pt"]  # no temporary file left


def test_windows_with_more_batch_dims_are_flattened(tmp_path):
    flat, (f1,) = supervised(tmp_path / "flat", epochs=2)
    nested, (f2,) = supervised(tmp_path / "nested", epochs=2, train_data=make_windows(N_TRAIN, 0).reshape(9, 10),
                               val_data=make_windows(N_VAL, 1).reshape(4, 2, 5))
    assert without_timing(flat.fit()) == without_timing(nested.fit())
    assert all(torch.equal(a, b) for a, b in zip(params_of([f1]), params_of([f2])))


@pytest.mark.parametrize("make", [supervised, game], ids=["supervised", "game"])
def test_replay_buffer_epochs_visit_every_window_once_and_resume_bitwise(tmp_path, make):
    windows = make_windows(N_TRAIN, 0)
    full, modules = make(tmp_path / "full", train_data=buffer_of(windows, LazyMemmapStorage(1000, scratch_dir=tmp_path / "rb")))
    seen: dict[int, list] = {}
    full.register_op("batch", lambda batch: seen.setdefault(full.epoch + 1, []).append(batch["id"]))
    full_history = full.fit()
    assert all(torch.equal(torch.cat(ids).sort().values, torch.arange(N_TRAIN)) for ids in seen.values())
    assert len(seen) == 5 and len(seen[1]) == STEPS_PER_EPOCH
    assert not torch.equal(torch.cat(seen[1]), torch.cat(seen[2]))  # a fresh order every epoch

    first, _ = make(tmp_path / "cut", train_data=buffer_of(windows))
    first.register_op("post_epoch", lambda epoch, record: epoch == 2 and first.request_stop())
    first.fit()
    torch.rand(1000)  # disturb the global RNG, from which the buffer draws its order
    with pytest.raises(ValueError, match="holds 40 windows but held 90 at that checkpoint"):
        make(tmp_path / "cut", train_data=buffer_of(windows[:40]), resume=True)
    resumed, resumed_modules = make(tmp_path / "cut", resume=True, train_data=buffer_of(windows))
    assert without_timing(resumed.fit()) == without_timing(full_history)
    assert all(torch.equal(a, b) for a, b in zip(params_of(resumed_modules), params_of(modules)))


def test_a_growing_replay_buffer_trains_on_everything_it_holds(tmp_path):
    rb = buffer_of(make_windows(N_TRAIN, 0))
    trainer, _ = supervised(tmp_path, epochs=1, train_data=rb)
    sizes = []
    trainer.register_op("batch", lambda batch: sizes.append(batch.shape[0]))
    trainer.fit()
    rb.extend(make_windows(30, 5).set("id", torch.arange(N_TRAIN, N_TRAIN + 30)))  # a DAgger round's new windows
    trainer.epochs = 2
    history = trainer.fit()
    assert sum(sizes[:STEPS_PER_EPOCH]) == N_TRAIN and sum(sizes[STEPS_PER_EPOCH:]) == N_TRAIN + 30
    assert [row["epoch"] for row in history] == [0, 1, 2]


def test_a_checkpoint_keeps_each_trained_network_and_the_config_that_shapes_it(tmp_path):
    """No loss is rebuilt to load a model: gtfp's networks come back from their spec, any other into an instance."""
    trainer, (forecaster, planner) = game(tmp_path / "game", epochs=3)
    trainer.fit()
    trainer.load_best()
    for name, net in (("forecaster", forecaster), ("planner", planner)):
        fresh = type(net)()
        assert load_network(tmp_path / "game" / "best.pt", name, into=fresh) is fresh
        assert all(torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), net.state_dict().values()))
    with pytest.raises(ValueError, match="not one gtfp can rebuild; build it and pass it as into="):
        load_network(tmp_path / "game" / "best.pt", "planner")
    with pytest.raises(KeyError, match=r"no 'critic' network; it holds \['forecaster', 'planner'\]"):
        load_network(tmp_path / "game" / "last.pt", "critic")

    torch.manual_seed(0)
    net = GtfpForecaster(history=TH, horizon=TF, hidden=16)
    train, val = (make_windows(n, seed) for n, seed in ((N_TRAIN, 0), (N_VAL, 1)))
    for w in (train, val):
        w.set(keys.HUMANS_HISTORY_MASK, torch.ones(w.shape[0], H, TH, dtype=torch.bool))
        w.set(keys.HUMANS_FUTURE_MASK, torch.ones(w.shape[0], H, TF, dtype=torch.bool))
    SupervisedTrainer(MLEForecasterLoss(net), net, train_data=train, val_data=val, run_dir=tmp_path / "mle", epochs=2,
                      batch_size=BATCH, progress_bar=False).fit()
    rebuilt = load_network(tmp_path / "mle" / "last.pt", "forecaster")
    assert type(rebuilt) is GtfpForecaster and rebuilt.config == net.config
    assert all(torch.equal(a, b) for a, b in zip(rebuilt.state_dict().values(), net.state_dict().values()))
