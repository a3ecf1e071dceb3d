"""recipes/eth_ucy_game.py --quick on one real held-out scene: every output, its keys, resume, bad input."""
from __future__ import annotations

import importlib.util
import json
import math
import sys

import pytest
import torch

from conftest import ROOT

SPEC = importlib.util.spec_from_file_location("eth_ucy_game", ROOT / "recipes" / "eth_ucy_game.py")
recipe = importlib.util.module_from_spec(SPEC)
sys.modules[SPEC.name] = recipe  # dataclasses resolve annotations through it
SPEC.loader.exec_module(recipe)

MODELS = ("mle_forecaster", "adv_forecaster", "nom_planner", "safe_planner", "constant_velocity")
PLANS, FORECASTS = ("demo", "nom", "safe"), ("gt", "mle", "adv")
# Constant velocity on zara1's 2356 test windows is 0.43 / 0.95 (reference notes); a random 160 of them.
ZARA1_CV = (0.43, 0.95)


@pytest.fixture(scope="module")
def quick_run(eth_ucy_root, tmp_path_factory):
    threads = torch.get_num_threads()
    out = tmp_path_factory.mktemp("eth_ucy_quick")
    argv = ["--data", str(eth_ucy_root), "--scene", "zara1", "--quick", "--out", str(out), "progress_bar=false"]
    try:
        report = recipe.main(argv)
        yield out, report, argv
    finally:
        torch.set_num_threads(threads)


def test_quick_run_writes_every_output(quick_run):
    out, report, _ = quick_run
    results = json.loads((out / "results.json").read_text())
    assert results == json.loads(json.dumps(report))
    for metric in ("ade", "fde"):
        assert set(results[metric]) == set(MODELS)
        for model in MODELS:
            assert set(results[metric][model]) == {"zara1", "average"}
            value = results[metric][model]["zara1"]
            assert math.isfinite(value) and value >= 0 and results[metric][model]["average"] == value
    cv = results["ade"]["constant_velocity"]["zara1"], results["fde"]["constant_velocity"]["zara1"]
    assert abs(cv[0] - ZARA1_CV[0]) < 0.15 and abs(cv[1] - ZARA1_CV[1]) < 0.3
    for field in ("cost", "collision_rate"):
        grid = results[field]["zara1"]
        assert set(grid) == set(PLANS) and all(set(grid[p]) == set(FORECASTS) for p in PLANS)
        assert all(math.isfinite(grid[p][f]) and grid[p][f] >= 0 for p in PLANS for f in FORECASTS)
    assert all(0 <= results["collision_rate"]["zara1"][p][f] <= 1 for p in PLANS for f in FORECASTS)
    assert {"O1", "O2", "O3", "mle_beats_constant_velocity"} <= set(results["observations"]["zara1"])
    assert set(results["selected_epoch"]["zara1"]) == {"mle_forecaster", "nom_planner", "game"}
    assert results["num_windows"]["zara1"] == {"train": 160, "val": 160, "test": 160}
    for stage in ("mle_forecaster", "nom_planner", "game"):
        for name in ("last.pt", "best.pt", "history.json"):
            assert (out / "zara1" / stage / name).is_file(), f"{stage}/{name}"
    md = (out / "results.md").read_text()
    assert all(model in md for model in MODELS) and "| zara1 | average |" in md
    assert (out / "plots" / "zara1_matrix.png").stat().st_size > 0
    assert (out / "config.yaml").is_file() and list((out / "wandb").glob("offline-run-*"))


def test_second_run_resumes_from_the_saved_results(quick_run, capsys):
    out, report, argv = quick_run
    again = recipe.main(argv)
    assert "zara1: reusing" in capsys.readouterr().out
    assert again["ade"] == report["ade"] and again["cost"] == report["cost"]


def test_bad_invocations_are_rejected(quick_run, eth_ucy_root):
    out, _, argv = quick_run
    with pytest.raises(SystemExit):
        recipe.parse_args(["--data", str(eth_ucy_root), "--scene", "mars"])
    with pytest.raises(ValueError, match="unknown field 'mle.epoch'"):
        recipe.get_from_yaml(recipe.DEFAULT_CONFIG, ["data=x", "mle.epoch=3"])
    with pytest.raises(ValueError, match=r"mle.loss must be mse \| nll \| ade"):
        recipe.get_from_yaml(recipe.DEFAULT_CONFIG, ["data=x", "mle.loss=l1"])
    with pytest.raises(ValueError, match=r"different config in \['game'\]"):
        recipe.main([*argv, "game.cost_coeff=0.5"])
    with pytest.raises(FileNotFoundError, match="no scene 'zara1'"):
        recipe.main(["--data", str(out / "plots"), "--scene", "zara1", "--out", str(out / "other")])


@pytest.mark.parametrize("windows, min_steps", [(28577, 2000), (9874, 2000), (100, 50), (9874, 0)])
def test_min_steps_stretches_small_training_sets_to_the_same_final_lr(windows, min_steps):
    cfg = recipe.get_from_yaml(recipe.DEFAULT_CONFIG, ["data=x", f"mle.min_steps={min_steps}"]).mle
    stage, per_epoch = cfg.for_windows(windows), math.ceil(windows / cfg.batch_size)
    assert stage.epochs >= cfg.epochs and stage.epochs * per_epoch >= min_steps
    assert stage.epochs == cfg.epochs or (stage.epochs - 1) * per_epoch < min_steps  # no epoch more than needed
    assert math.isclose(stage.lr_decay ** stage.epochs, cfg.lr_decay ** cfg.epochs, rel_tol=1e-9)
    with pytest.raises(ValueError, match="mle.min_steps must be >= 0"):
        recipe.get_from_yaml(recipe.DEFAULT_CONFIG, ["data=x", "mle.min_steps=-1"])


def test_augmentation_touches_histories_only_and_forecastable_masks(eth_ucy_root):
    windows = recipe.load_eth_ucy(eth_ucy_root, "hotel", "test", max_neighbors=8)[:64]
    masked = recipe.forecastable(windows.clone())
    now = windows["humans", "history_mask"][..., -1]
    assert not masked["humans", "future_mask"][~now].any()
    assert torch.equal(masked["humans", "future_mask"][now], windows["humans", "future_mask"][now])
    torch.manual_seed(0)
    out = recipe.augment(windows.clone(), rotation=False, jitter=0.05)
    for key in (("robot", "future"), ("robot", "goal"), ("humans", "future")):
        assert torch.equal(out[key], windows[key])
    noise = out["robot", "history"] - windows["robot", "history"]
    assert 0 < noise.std() < 0.05
    turned = recipe.augment(windows.clone(), rotation=True, jitter=0.0)
    dist = lambda td: (td["robot", "future"] - td["robot", "history"][:, -1:]).norm(dim=-1)  # noqa: E731
    torch.testing.assert_close(dist(turned), dist(windows))
    assert not torch.allclose(turned["robot", "future"], windows["robot", "future"])
