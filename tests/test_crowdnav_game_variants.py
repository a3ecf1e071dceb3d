"""``python recipes/crowdnav_game.py --quick`` in its variants: per-seed demonstrations, and K = 3 modes with the
risk-aware planners (apart from ``test_crowdnav_game_recipe.py`` so that pytest-xdist runs the two files side by side)."""
from __future__ import annotations

import json

import pytest

from conftest import run_recipe
from gtfp.pipeline.eval_command import main
from gtfp.model_ids import FORECASTS, RISK_PLANNERS
from test_crowdnav_game_recipe import _check_entry


@pytest.mark.slow
def test_per_seed_demonstrations_give_each_seed_its_own_episodes(tmp_path):
    out = tmp_path / "run"
    small = ["--quick", "expert.policy=orca", "demo.per_seed=true", "demo.episodes=24", "demo.num_envs=24",
             "eval.stress_episodes=0", "eval.gif=false", "eval.panels=0", "eval.closed_loop_episodes=4",
             "eval.refine.steps=0", "logger.backend=none", "progress_bar=false", "--out", str(out)]
    done = run_recipe("crowdnav_game.py", *small, "--seeds", "0", "1", tmp=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert len(list((out / "demos").glob("demos-*"))) == 2  # demo.seed 0 and 1, each collected once
    report = json.loads((out / "results.json").read_text())
    per_seed = report["num_windows_per_seed"]
    assert set(per_seed) == {"0", "1"} and report["num_windows"] == per_seed["0"]
    seeds = [json.loads((out / f"seed_{s}" / "results.json").read_text())["results"] for s in (0, 1)]
    assert seeds[0]["windows"] == per_seed["0"]["test"] and seeds[1]["windows"] == per_seed["1"]["test"]
    assert seeds[0]["cost"]["demo"] != seeds[1]["cost"]["demo"]  # other episodes, other demonstrated plans


@pytest.mark.slow
def test_a_three_mode_quick_run_trains_the_game_over_the_modes_and_the_risk_aware_planners(tmp_path):
    """``model.modes=3``: the mixture-trained forecasters, the Cost- and Safe-Planner's CVaR cost over the modes and
    the Adv-Forecaster moving them run every stage; the report adds each forecaster's best of its modes. The three
    risk-aware planners join every table, the on-policy rounds, the paired claims and ``gtfp.eval --policy``; with the
    game's own risk and alpha, ``risk_cvar`` is the Cost-Planner's stage itself, number for number."""
    out = tmp_path / "run"
    online = ["online.rounds=1", "online.num_envs=4", "online.states=20", "online.val_episodes=4"]
    done = run_recipe("crowdnav_game.py", "--quick", "expert.policy=orca", "--out", str(out), "eval.gif=false",
                      "eval.panels=0", "logger.backend=none", "model.modes=3", "mle.loss=mixture_nll", "cost.risk=cvar",
                      "risk_baselines.cvar_alphas=[0.5,0.2]", *online, tmp=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert set(results["min_ade"]) == {"mle_forecaster", "adv_forecaster"}
    for model in results["min_ade"]:
        assert 0 < results["min_ade"][model] <= results["ade"][model] + 1e-6
    md = (out / "results.md").read_text()
    assert "Best of the K-mode forecasters' modes" in md and "| risk_cvar | " in md and "`game_vs_risk_max`" in md
    _check_entry(results, lambda v: v)
    risk = [str(p) for p in RISK_PLANNERS]
    record = results["risk_baselines"]
    assert set(record) == set(risk) and record["risk_cvar_planner"]["alpha"] in (0.5, 0.2)
    scores = record["risk_cvar_planner"]["val"]
    assert record["risk_cvar_planner"]["alpha"] == min((0.5, 0.2), key=lambda a: (scores[f"{a:g}"], a != 0.5))
    for planner in risk:
        short = planner.removesuffix("_planner")
        assert set(results["cost"][short]) == set(FORECASTS) and results["ade"][planner] > 0
        assert {planner, f"{planner}_refined"} <= set(results["closed_loop"])
        assert all({planner, f"{planner}_refined"} <= set(m) for m in results["closed_loop_stress"].values())
        assert set(results["online"][planner]["closed_loop"]) == {"standard", *results["closed_loop_stress"]}
        assert results["claims"]["paper"][f"game_vs_{short}"]["standard"]["refined"]["verdict"] in (
            "holds", "fails", "not shown")
        assert results["selected_epoch"][planner] >= 1
    seed = json.loads((out / "seed_0" / "results.json").read_text())["results"]
    cases = seed["closed_loop_cases"]["standard"]
    if record["risk_cvar_planner"]["alpha"] == 0.2:  # the game's cost.alpha: the Cost-Planner's stage, retrained
        assert results["cost"]["risk_cvar"] == results["cost"]["cost"]
        assert cases["risk_cvar_planner"] == cases["cost_planner"]
    assert results["cost"]["risk_mean"] != results["cost"]["cost"]  # another risk, another planner
    table = main(["--policy", "risk_max", "risk_cvar_online", "--run", str(out), "--episodes", "16"])
    assert table["risk_max"]["circle_crossing"] == results["closed_loop"]["risk_max_planner"]
    assert table["risk_cvar_online"]["circle_crossing"] == results["online"]["risk_cvar_planner"]["closed_loop"]["standard"]
