"""``python recipes/eth_ucy_game.py --quick`` on one real held-out scene: every output, its keys, resume, bad input."""
from __future__ import annotations

import json
import math
import shutil

import pytest
import torch
from PIL import Image

from conftest import run_recipe
from gtfp.data.augment import augment
from gtfp.data.eth_ucy import forecastable, load_eth_ucy
from gtfp.trainers.checkpoint import load_checkpoint

MODELS = ("mle_forecaster", "adv_forecaster", "nom_planner", "cost_planner", "safe_planner", "constant_velocity")
PLANS, FORECASTS = ("demo", "nom", "cost", "safe"), ("gt", "mle", "adv")
# Constant velocity on zara1's 2356 test windows is 0.43 / 0.95 (reference notes); a random 160 of them.
ZARA1_CV = (0.43, 0.95)
REPLAY_POLICIES = ("recorded", "straight", "orca", "cv_refined", "nom_planner", "cost_planner", "safe_planner",
                   "nom_planner_refined", "cost_planner_refined", "safe_planner_refined")


@pytest.fixture(scope="module")
def quick_run(eth_ucy_root, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eth_ucy_quick")
    args = ["--data", str(eth_ucy_root), "--scene", "zara1", "--quick", "--out", str(tmp / "run"),
            "progress_bar=false", "scene_overrides={zara1: [nom.lr_decay=0.5], eth: [nom.lr_decay=0.1]}"]
    done = run_recipe("eth_ucy_game.py", *args, tmp=tmp)
    assert done.returncode == 0, done.stderr[-3000:]
    return tmp, args, done


@pytest.mark.slow
def test_quick_run_writes_every_output(quick_run):
    tmp, _, _ = quick_run
    out = tmp / "run"
    results = json.loads((out / "results.json").read_text())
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
    assert "observations" not in results and {"o1_nom_regret", "o1_game_regret", "o2_cost_gt"} <= set(results["claims"]["paper"]["zara1"])
    assert set(results["selected_epoch"]["zara1"]) == {"mle_forecaster", "nom_planner", "cost_planner", "game"}
    assert results["num_windows"]["zara1"] == {"train": 160, "val": 160, "test": 160}
    for stage in ("mle_forecaster", "nom_planner", "cost_planner", "game"):
        for name in ("last.pt", "best.pt", "history.json"):
            assert (out / "seed_0" / "zara1" / stage / name).is_file(), f"{stage}/{name}"
        assert list((out / "seed_0" / "zara1" / stage / "wandb").glob("offline-run-*")), stage
    md = (out / "results.md").read_text()
    assert all(model in md for model in MODELS) and "| zara1 | average |" in md
    # the held-out scene trained under its own scene_overrides (the YAML's nom.lr_decay is 0.7), and says so
    assert load_checkpoint(out / "seed_0" / "zara1" / "nom_planner" / "last.pt")["record"]["nom"]["lr_decay"] == 0.5
    assert results["scene_overrides"]["zara1"] == ["nom.lr_decay=0.5"]
    gifs = [f"plots/zara1_replay_{p}.gif" for p in ("nom", "cost", "safe")]
    assert results["plots"] == ["plots/zara1_matrix.png", *gifs]
    assert all((out / p).stat().st_size > 0 for p in results["plots"])
    for gif in gifs:
        with Image.open(out / gif) as image:
            assert image.n_frames > 1, gif
    assert (out / "config.yaml").is_file()


@pytest.mark.slow
def test_quick_run_drives_every_policy_among_the_replayed_pedestrians(quick_run):
    tmp, _, _ = quick_run
    out = tmp / "run"
    results = json.loads((out / "results.json").read_text())
    assert set(results["closed_loop_replay"]) == {"zara1", "average"}
    rows = results["closed_loop_replay"]["zara1"]
    assert list(rows) == list(REPLAY_POLICIES) and results["closed_loop_replay"]["average"] == rows
    for name, row in rows.items():
        assert row["episodes"] == 8 and math.isclose(row["success_rate"] + row["collision_rate"] + row["timeout_rate"], 1)
    recorded = rows["recorded"]
    assert recorded["success_rate"] > 0 and recorded["time_ratio"] == 1.0 and abs(recorded["path_ratio"] - 1) < 1e-4
    assert results["replay_episodes"]["zara1"] == {"episodes": 8, "eligible": 132, "too_fast": 10, "stationary": 0,
                                                   "in_contact": 0}
    assert set(results["closed_loop_replay_paired"]["zara1"]) == {"safe_minus_nom", "safe_minus_cost",
                                                                  "cost_minus_nom"}
    assert all(set(forms) == {"raw", "refined"} for forms in results["closed_loop_replay_paired"]["zara1"].values())
    assert "closed_loop_cases" not in results  # the summary has no per-episode outcomes; the scene's results do
    scene = json.loads((out / "seed_0" / "zara1" / "results.json").read_text())["results"]
    letters = scene["closed_loop_cases"]["replay"]
    assert set(letters) == set(REPLAY_POLICIES) and all(len(v) == 8 and set(v) <= set("SCT") for v in letters.values())
    assert "## Closed loop among replayed pedestrians" in (out / "results.md").read_text()


@pytest.mark.slow
def test_the_eval_command_replays_the_runs_planners(quick_run, capsys):
    from gtfp.pipeline.eval_command import main

    tmp, _, _ = quick_run
    out = main(["--replay", "zara1", "--run", str(tmp / "run"), "--policy", "cv_refined", "safe", "--refine",
                "--episodes", "4"])
    assert set(out) == {"cv_refined", "safe"} and out["safe"]["zara1"]["episodes"] == 4
    assert "policy safe, seed 0, refined, zara1 replay: success" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # a one-mode run has no risk-aware planner
        main(["--replay", "zara1", "--run", str(tmp / "run"), "--policy", "risk_max", "--episodes", "4"])
    assert "model.modes > 1" in capsys.readouterr().err


@pytest.mark.slow
def test_second_run_resumes_from_the_saved_results(quick_run):
    tmp, args, _ = quick_run
    before = json.loads((tmp / "run" / "results.json").read_text())
    again = run_recipe("eth_ucy_game.py", *args, tmp=tmp)
    assert again.returncode == 0 and "zara1, seed 0: reusing" in again.stdout
    after = json.loads((tmp / "run" / "results.json").read_text())
    assert after["ade"] == before["ade"] and after["cost"] == before["cost"]


@pytest.mark.slow
def test_a_copied_run_folder_resumes_from_its_saved_results(quick_run):
    tmp, args, _ = quick_run
    shutil.copytree(tmp / "run", tmp / "copy", symlinks=True)
    copied = run_recipe("eth_ucy_game.py", *[str(tmp / "copy") if a == str(tmp / "run") else a for a in args],
                        "logger.backend=none", tmp=tmp)
    assert copied.returncode == 0 and "zara1, seed 0: reusing" in copied.stdout, copied.stderr[-3000:]
    before, after = (json.loads((tmp / d / "results.json").read_text()) for d in ("run", "copy"))
    assert after["plots"] == before["plots"] and after["ade"] == before["ade"] and after["claims"] == before["claims"]


@pytest.mark.slow
def test_bad_invocations_are_rejected(quick_run, eth_ucy_root):
    tmp, args, _ = quick_run
    mars = run_recipe("eth_ucy_game.py", "--data", str(eth_ucy_root), "--scene", "mars", tmp=tmp)
    assert mars.returncode == 2 and "invalid choice: 'mars'" in mars.stderr
    typo = run_recipe("eth_ucy_game.py", *args, "mle.epoch=3", tmp=tmp)
    assert typo.returncode == 2 and "mle.epoch" in typo.stderr and "Did you mean" in typo.stderr
    changed = run_recipe("eth_ucy_game.py", *args, "game.cost_coeff=0.5", tmp=tmp)
    assert changed.returncode == 1 and "game.cost_coeff (saved 0.1, now 0.5)" in changed.stderr
    no_data = run_recipe("eth_ucy_game.py", "--data", str(tmp), "--scene", "zara1", "--out", str(tmp / "o"), tmp=tmp)
    assert no_data.returncode == 1 and "no scene 'zara1'" in no_data.stderr and "Traceback" not in no_data.stderr


def test_augmentation_touches_histories_only_and_forecastable_masks(eth_ucy_root):
    windows = load_eth_ucy(eth_ucy_root, "hotel", "test", max_neighbors=8)[:64]
    masked = forecastable(windows.clone())
    now = windows["humans", "history_mask"][..., -1]
    assert not masked["humans", "future_mask"][~now].any()
    assert torch.equal(masked["humans", "future_mask"][now], windows["humans", "future_mask"][now])
    torch.manual_seed(0)
    out = augment(windows.clone(), rotation=False, jitter=0.05)
    for key in (("robot", "future"), ("robot", "goal"), ("humans", "future")):
        assert torch.equal(out[key], windows[key])
    noise = out["robot", "history"] - windows["robot", "history"]
    assert 0 < noise.std() < 0.05
    turned = augment(windows.clone(), rotation=True, jitter=0.0)
    dist = lambda td: (td["robot", "future"] - td["robot", "history"][:, -1:]).norm(dim=-1)  # noqa: E731
    torch.testing.assert_close(dist(turned), dist(windows))
    assert not torch.allclose(turned["robot", "future"], windows["robot", "future"])


@pytest.mark.slow
def test_a_three_mode_quick_run_reports_the_best_of_its_modes_and_the_risk_aware_planners(eth_ucy_root, tmp_path):
    """``model.modes=3``: the mixture-trained forecasters drive every stage, and the report adds minADE / minFDE
    (each pedestrian's best mode, never worse than the most likely one) beside the usual table; the risk-aware
    planners join the tables and drive among the replayed pedestrians, paired with the Safe-Planner."""
    out = tmp_path / "run"
    done = run_recipe("eth_ucy_game.py", "--data", str(eth_ucy_root), "--scene", "eth", "--quick", "--out", str(out),
                      "progress_bar=false", "logger.backend=none", "model.modes=3", "mle.loss=mixture_nll",
                      "risk_baselines.cvar_alphas=[0.5]", tmp=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert results["modes"] == 3 and set(results["min_ade"]) == set(results["min_fde"]) == {"mle_forecaster",
                                                                                            "adv_forecaster"}
    for model in ("mle_forecaster", "adv_forecaster"):
        assert 0 < results["min_ade"][model]["eth"] <= results["ade"][model]["eth"] + 1e-6
        assert 0 < results["min_fde"][model]["eth"] <= results["fde"][model]["eth"] + 1e-6
    md = (out / "results.md").read_text()
    assert "## Best of 3 modes" in md and "| risk_cvar_planner |" in md
    for planner in ("risk_mean_planner", "risk_cvar_planner", "risk_max_planner"):
        assert results["ade"][planner]["eth"] > 0 and results["selected_epoch"]["eth"][planner] >= 1
        assert {planner, f"{planner}_refined"} <= set(results["closed_loop_replay"]["eth"])
        pair = results["closed_loop_replay_paired"]["eth"][f"safe_minus_{planner.removesuffix('_planner')}"]
        assert set(pair) == {"raw", "refined"}
    from gtfp.pipeline.eval_command import main

    row = results["closed_loop_replay"]["eth"]["risk_max_planner"]
    assert main(["--replay", "eth", "--run", str(out), "--policy", "risk_max", "--episodes", str(row["episodes"])]) == row
    history = json.loads((out / "seed_0" / "eth" / "mle_forecaster" / "history.json").read_text())
    assert {"val/min_ade", "val/min_fde"} <= set(history[-1])
