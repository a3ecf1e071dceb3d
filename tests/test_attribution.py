"""The controls of the game: the Cost-Planner trains against frozen MLE forecasts, every planner is selected by one
rule, and the paired attribution claims give the known answer on hand-made cases."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict

from gtfp.eval.attribution import collided, encode_events, paired_claims, paired_verdict
from gtfp.envs.outcome import COLLISION, SUCCESS
from gtfp.modules.forecaster import Forecaster
from gtfp.modules.planner import Planner
from gtfp.pipeline.config import CostSection, GameSection, SelectionSection, TrainSection
from gtfp.pipeline.training import (StageContext, cost_planner_trainer, train_cost_planner, train_game,
                                    train_nom_planner)

H, TH, TF = 3, 4, 4
COST = CostSection(radius_sum=0.6, epsilon=0.2, risk="mean", alpha=0.2)
GAME = GameSection(epochs=3, batch_size=16, lr=1e-2, scheduler="none", lr_decay=1.0, planner_lr=1e-2, cost_coeff=0.5,
                   forecaster_cost_coeff=0.5, mle_coeff=1.0, mle_loss="mse", objective="paper", through_planner=True,
                   constraint_tolerance=10.0)
NOM = TrainSection(epochs=3, batch_size=16, lr=1e-2, scheduler="none", lr_decay=1.0)
SELECTION = SelectionSection(metric="gt_loss", nom="shared")


def _windows(n: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "robot": {"history": torch.randn(n, TH, 2, generator=g), "goal": torch.randn(n, 2, generator=g),
                  "future": 0.3 * torch.randn(n, TF, 2, generator=g)},
        "humans": {"history": torch.randn(n, H, TH, 2, generator=g), "history_mask": torch.ones(n, H, TH, dtype=torch.bool),
                   "future": 0.5 * torch.randn(n, H, TF, 2, generator=g),
                   "future_mask": torch.ones(n, H, TF, dtype=torch.bool)}}, [n])


DATA = {"train": _windows(64, 0), "val": _windows(32, 1)}
CTX = StageContext(seed=2, logger=lambda stage, run_dir: None, eval_batch_size=64, progress_bar=False)


def _networks():
    torch.manual_seed(0)
    return Forecaster(history=TH, horizon=TF, hidden=8), Planner(history=TH, horizon=TF, hidden=8)


def test_the_cost_planners_gradient_never_reaches_its_forecaster(tmp_path):
    forecaster, planner = _networks()
    before = {k: v.clone() for k, v in forecaster.state_dict().items()}
    start = [p.detach().clone() for p in planner.parameters()]
    trainer = cost_planner_trainer(forecaster, planner, GAME, COST, train_data=DATA["train"], val_data=DATA["val"],
                                   run_dir=tmp_path, epochs=1, batch_size=16, lr=123.0, progress_bar=False)
    assert trainer.players[0].optimizer.param_groups[0]["lr"] == GAME.planner_lr  # the Safe-Planner's rate, always
    trainer.fit()
    assert all(torch.equal(before[k], v) for k, v in forecaster.state_dict().items())
    assert all(p.grad is None for p in forecaster.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(start, planner.parameters()))


def _best(history: list[dict], metric: str, first: int = 0) -> int:
    eligible = [r for r in history if r["epoch"] >= first]
    return min(eligible, key=lambda r: (r[f"val/{metric}"], r["epoch"]))["epoch"]


@pytest.mark.parametrize("metric", ["gt_regret", "mse"])
def test_every_planner_is_selected_by_the_one_selection_field(tmp_path, metric):
    selection = SelectionSection(metric=metric, nom="shared")
    forecaster, planner = _networks()
    nom, nom_epoch = train_nom_planner(lambda: planner, forecaster, NOM, DATA, tmp_path / "nom", CTX,
                                       selection=selection, game=GAME, cost=COST)
    cost, cost_epoch = train_cost_planner(forecaster, nom, GAME, COST, selection, DATA, tmp_path / "cost", CTX)
    _, _, game_epoch = train_game(forecaster, nom, GAME, COST, selection, DATA, tmp_path / "game", CTX)
    read = {stage: json.loads((tmp_path / stage / "history.json").read_text()) for stage in ("nom", "cost", "game")}
    assert nom_epoch == _best(read["nom"], f"planner/{metric}")
    assert cost_epoch == _best(read["cost"], f"planner/{metric}", first=1)  # fine-tuned from Nom, as the game's
    assert game_epoch == _best(read["game"], f"planner/{metric}", first=1)
    # Its val gt_* against the game's, on the same windows with the same weights: the same measurement.
    assert read["cost"][0]["val/planner/gt_loss"] == pytest.approx(read["game"][0]["val/planner/gt_loss"], rel=1e-9)

    imitation, _ = train_nom_planner(lambda: _networks()[1], forecaster, NOM, DATA, tmp_path / "nom_imitation", CTX,
                                     selection=dataclasses.replace(selection, nom="imitation"), game=GAME, cost=COST)
    history = json.loads((tmp_path / "nom_imitation" / "history.json").read_text())
    assert "val/planner/gt_loss" not in history[0]  # the ablation: its own val loss only
    assert imitation is not None and _best(history, "loss_planner") == history[-1]["best_epoch"]


@pytest.mark.parametrize("modes", [1, 3])
def test_planner_stages_on_forecasts_computed_once_train_what_running_the_forecaster_trains(tmp_path, modes):
    """With no batch hook the Nom- and Cost-Planner stages read the frozen forecasts computed once per stage; with
    one (an identity here) the forecaster runs in the loss on every minibatch, as before: the same planners and
    val records, bit for bit."""
    risk = COST if modes == 1 else dataclasses.replace(COST, risk="cvar")
    trained = {}
    for name, ctx in (("once", CTX), ("per_batch", dataclasses.replace(CTX, batch_hook=lambda batch: None))):
        torch.manual_seed(0)
        forecaster = Forecaster(history=TH, horizon=TF, hidden=8, modes=modes)
        planner = Planner(history=TH, horizon=TF, hidden=8, modes=modes)
        nom, _ = train_nom_planner(lambda: planner, forecaster, NOM, DATA, tmp_path / name / "nom", ctx,
                                   selection=SELECTION, game=GAME, cost=risk)
        cost, _ = train_cost_planner(forecaster, nom, GAME, risk, SELECTION, DATA, tmp_path / name / "cost", ctx)
        history = {stage: [{k: v for k, v in r.items() if not k.startswith("time/")} for r in
                           json.loads((tmp_path / name / stage / "history.json").read_text())] for stage in ("nom", "cost")}
        trained[name] = (nom.state_dict(), cost.state_dict(), history)
    (nom_a, cost_a, history_a), (nom_b, cost_b, history_b) = trained["once"], trained["per_batch"]
    for a, b in ((nom_a, nom_b), (cost_a, cost_b)):
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(nom_a[k], cost_a[k]) for k in nom_a)  # the Cost-Planner did train
    assert history_a == history_b


def test_selection_rejects_what_no_planner_measures():
    with pytest.raises(ValueError, match="metric"):
        SelectionSection(metric="forecaster/ade", nom="shared")
    with pytest.raises(ValueError, match="nom"):
        SelectionSection(metric="gt_loss", nom="safe")


def test_paired_claims_on_hand_made_cases():
    cases = 100
    cost = np.zeros((2, cases), bool)
    cost[:, :12] = True  # the Cost-Planner collides on cases 0-11 of both seeds
    safe = np.zeros((2, cases), bool)
    safe[:, 10:12] = True  # the Safe-Planner on 10-11 only: 10 discordant cases per seed, all for Safe
    nom = cost.copy()
    letters = lambda flags: "".join("C" if f else "S" for f in flags)  # noqa: E731
    per_seed = [{"standard": {"nom_planner": letters(nom[s]), "cost_planner": letters(cost[s]),
                              "safe_planner": letters(safe[s])}} for s in range(2)]
    block = paired_claims(per_seed)
    gain = block["adversary_gain"]["standard"]["raw"]
    assert gain["difference"] == pytest.approx(-0.10) and gain["per_seed"] == pytest.approx([-0.10, -0.10])
    assert (gain["a_only"], gain["b_only"], gain["n"]) == (0, 20, 200)
    assert gain["p_value"] == pytest.approx(stats.binomtest(0, 20).pvalue) and gain["verdict"] == "holds"
    assert gain["ci95"][1] < 0 and gain["seeds_ci95"] == [pytest.approx(-0.10), pytest.approx(-0.10)]
    same = block["cost_gain"]["standard"]["raw"]  # Cost and Nom collide on the very same cases
    assert same["difference"] == 0 and same["p_value"] == 1.0 and same["verdict"] == "not shown"
    assert "refined" not in block["adversary_gain"]["standard"]  # no refined policies in these seeds
    worse = paired_verdict(cost, safe)  # the other way round: the claim fails
    assert worse["verdict"] == "fails" and worse["difference"] == pytest.approx(0.10)
    # Seeds that disagree leave it not shown, whatever the pooled cases say.
    mixed = paired_verdict(np.stack([safe[0], cost[1]]), np.stack([cost[0], safe[1]]))
    assert mixed["difference"] == pytest.approx(0.0) and mixed["verdict"] == "not shown"


def test_case_outcomes_round_trip():
    events = torch.tensor([SUCCESS, COLLISION, SUCCESS, COLLISION])
    assert collided(encode_events(events)).tolist() == [False, True, False, True]
    with pytest.raises(ValueError, match="event codes"):
        encode_events(torch.tensor([0, 99]))
