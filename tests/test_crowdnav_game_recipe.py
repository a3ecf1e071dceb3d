"""recipes/crowdnav_game.py end to end at --quick scale: outputs, resume / reuse, several seeds, bad configs."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from gtfp.eval.open_loop import FORECASTS, MODELS, PLANS

ROOT = Path(__file__).resolve().parents[1]
BASELINES = ("cv_forecaster", "cv_planner", "goal_planner")
CLOSED = ("expert", "nom_planner", "safe_planner")


def _recipe():
    spec = importlib.util.spec_from_file_location("crowdnav_game", ROOT / "recipes" / "crowdnav_game.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through it
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def recipe():
    return _recipe()


def _mtimes(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*.pt")}


def _check_entry(entry: dict, value) -> None:
    for p in PLANS:
        for f in FORECASTS:
            assert value(entry["cost"][p][f]) >= 0 and 0 <= value(entry["collision_rate"][p][f]) <= 1
    for model in (*MODELS, *BASELINES):
        assert value(entry["ade"][model]) > 0 and value(entry["fde"][model]) > 0
    for name in CLOSED:
        m = entry["closed_loop"][name]
        assert value(m["episodes"]) == 16
        total = value(m["success_rate"]) + value(m["collision_rate"]) + value(m["timeout_rate"])
        assert total == pytest.approx(1.0)


def test_quick_run_resume_and_seeds(recipe, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--quick", "expert.policy=orca", "--out", str(out), "--seed", "0", "--ablation", "released"]
    report = recipe.main(args)
    saved = json.loads((out / "results.json").read_text())
    assert saved["seeds"] == [0] and saved["num_windows"]["test"] > 0
    _check_entry(saved, float)
    _check_entry(saved["ablations"]["released"], float)
    assert set(saved["observations"]) >= {"O1", "O2", "O3", "O1_cost_ratio", "O3_adv_ade_ratio"}
    assert saved["cost"]["demo"]["gt"] < saved["cost"]["nom"]["gt"]  # the demonstrator rarely touches anyone
    names = {Path(p).name for p in saved["plots"]}
    assert names == {"fig3_matrix.png", "fig4_o1.png", "fig5_o2.png", "fig6_o3.png",
                     "closed_loop_nom.gif", "closed_loop_safe.gif"}
    assert all(Path(p).is_file() and Path(p).stat().st_size > 5000 for p in saved["plots"])
    md = (out / "results.md").read_text()
    assert "| nom | " in md and "| mle_forecaster | " in md and "0.268" in md and "Ablation: released" in md
    assert any((out / "seed_0" / "game").glob("wandb/offline-run-*")), "no offline wandb run"
    assert report["cost"] == saved["cost"]

    # Same command again: nothing is trained or collected again, the results are the same.
    before, demos = _mtimes(out), sorted((out / "demos").iterdir())
    capsys.readouterr()
    again = recipe.main(args)
    assert "seed 0: reusing" in capsys.readouterr().out
    assert _mtimes(out) == before and sorted((out / "demos").iterdir()) == demos
    assert again["cost"] == saved["cost"] and again["closed_loop"] == saved["closed_loop"]

    # A second seed reuses seed 0 and the demonstrations; numbers become mean +- 95 % CI over the two.
    both = recipe.main([*args[:-4], "logger.wandb=false", "--seeds", "0", "1"])
    assert {k: v for k, v in _mtimes(out).items() if k.startswith("seed_0")} == before
    cell = both["cost"]["nom"]["adv"]
    assert set(cell) == {"mean", "ci95", "std", "n", "values"} and cell["n"] == 2
    assert cell["values"][0] == pytest.approx(saved["cost"]["nom"]["adv"])
    _check_entry(both, lambda x: x["mean"])
    assert " ± " in (out / "results.md").read_text()


def test_bad_configs_are_rejected_before_any_work(recipe, tmp_path, capsys):
    out = tmp_path / "never"
    for override, field in (("game.cost_coeff=-1", "game.cost_coeff"), ("mle.epochs=two", "mle.epochs"),
                            ("game.nope=1", "game.nope"), ("env.human_num=0", "human_num"),
                            ("demo.split=[0.5,0.5]", "demo.split"),
                            ("game.forecaster_cost_coeff=-0.1", "game.forecaster_cost_coeff"),
                            ("nom.scheduler=cosine", "nom.scheduler")):
        with pytest.raises(SystemExit):
            recipe.main(["--quick", "--out", str(out), override])
        assert field in capsys.readouterr().err
    assert not out.exists()


def test_changed_training_config_refuses_the_old_run_folder(recipe, tmp_path):
    cfg = recipe.get_from_yaml(overrides=[f"out={tmp_path}"], quick=True)
    recipe.check_run_folder(cfg)
    cfg.eval.scenes = 1  # evaluation settings may change
    recipe.check_run_folder(cfg)
    cfg.game.cost_coeff = 0.5
    with pytest.raises(ValueError, match=r"different config in \['game'\]"):
        recipe.check_run_folder(cfg)


def test_each_player_gets_its_own_lambda(recipe):
    cfg = recipe.get_from_yaml(overrides=["game.cost_coeff=0.1", "game.forecaster_cost_coeff=0.3", "cost.epsilon=0.25"])
    planner, forecaster = cfg.game.weights(cfg.cost)
    assert planner == dict(cost_coeff=0.1, mle_coeff=1.0, radius_sum=0.6, epsilon=0.25)
    assert forecaster == dict(planner, cost_coeff=0.3, mle_loss="mse", through_planner=True)
