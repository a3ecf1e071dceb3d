"""``python recipes/crowdnav_game.py --quick`` as a user runs it: outputs, resume and reuse, several seeds, bad input."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from conftest import run_recipe
from gtfp.atomic import save_json_atomic
from gtfp.pipeline.eval_command import main
from gtfp.model_ids import FORECASTS, MODELS, PLANNERS, PLANS

BASELINES = ("cv_forecaster", "cv_planner", "goal_planner")
CLOSED = ("expert", *(str(p) for p in PLANNERS), *(f"{p}_refined" for p in PLANNERS))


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
        assert value(m["episodes"]) == 16 and {"path_length", "jerk"} <= set(m)
        total = value(m["success_rate"]) + value(m["collision_rate"]) + value(m["timeout_rate"])
        assert total == pytest.approx(1.0)


@pytest.mark.slow
def test_quick_run_resume_and_seeds(tmp_path):
    out = tmp_path / "run"
    online = ["online.rounds=1", "online.num_envs=4", "online.states=20", "online.val_episodes=4"]
    args = ["--quick", "expert.policy=orca", *online, "--out", str(out), "--seed", "0", "--ablation", "released"]
    first = run_recipe("crowdnav_game.py", *args, tmp=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    saved = json.loads((out / "results.json").read_text())
    assert saved["seeds"] == [0] and saved["num_windows"]["test"] > 0
    _check_entry(saved, float)
    _check_entry(saved["ablations"]["released"], float)
    assert "observations" not in saved and set(saved["claims"]["paper"]) >= {"o1_nom_regret", "o1_game_regret", "o2_cost_gt", "o3_planner_ade"}
    assert saved["cost"]["demo"]["gt"] < saved["cost"]["nom"]["gt"]  # the demonstrator rarely touches anyone
    gifs = [f"closed_loop_{s}{p}.gif" for s in ("", "goal_change_", "distracted_", "randomized_", "dense_")
            for p in ("nom", "cost", "safe")]
    assert sorted(saved["plots"]) == sorted(["plots/fig3_matrix.png", *(f"seed_0/plots/{n}" for n in (
        "fig4_o1.png", "fig5_o2.png", "fig6_o3.png", "online_rounds.png", *gifs))])
    stress = saved["closed_loop_stress"]
    assert set(stress) == {"goal_change", "distracted", "randomized", "dense"}
    assert all(set(m) == set(CLOSED) and m["safe_planner"]["episodes"] == 4 for m in stress.values())
    assert set(saved["online"]) == {str(p) for p in PLANNERS}
    assert all(set(e["closed_loop"]) == set(e["closed_loop_refined"]) == {"standard", *stress}
               and set(e["val_rounds"]) == {"0", "1"} for e in saved["online"].values())
    assert set(saved["claims"]) == {"paper", "released"} and saved["claims"]["paper"]["o1_cost"]["basis"] == \
        "value (one seed)"
    gains = {claim: saved["claims"]["paper"][claim] for claim in ("adversary_gain", "cost_gain")}
    assert all(set(g) == {"standard", *stress} and set(g["standard"]) == {"raw", "refined"} for g in gains.values())
    assert set(saved["claims"]["released"]["adversary_gain"]) == {"standard", *stress}  # both signs on every set
    assert set(saved["ablations"]["released"]["closed_loop_stress"]) == set(stress)
    assert gains["adversary_gain"]["standard"]["raw"]["verdict"] in ("holds", "fails", "not shown")
    seed = json.loads((out / "seed_0" / "results.json").read_text())["results"]
    assert len(seed["closed_loop_cases"]["dense"]["cost_planner_refined"]) == 4 and "closed_loop_cases" not in saved
    released = seed["ablations"]["released"]["closed_loop_cases"]  # its shared planners' cases are the main test's
    assert released.keys() == seed["closed_loop_cases"].keys() and all(
        released[s][p] == seed["closed_loop_cases"][s][p] for s in released for p in released[s] if "safe" not in p)
    assert released["standard"].keys() == seed["closed_loop_cases"]["standard"].keys()
    assert all((out / p).stat().st_size > 5000 for p in saved["plots"])
    md = (out / "results.md").read_text()
    assert "| nom | " in md and "| mle_forecaster | " in md and "0.268" in md and "Ablation: released" in md
    for stage in ("mle_forecaster", "nom_planner", "cost_planner", "game", "game_released"):  # a logger run per stage
        assert list((out / "seed_0" / stage / "wandb").glob("offline-run-*")), stage
    assert list((out / "eval" / "wandb").glob("offline-run-*/files/media/images/plots/*.png"))

    # The same command again: nothing is trained or collected again, the results are the same.
    before, demos = _mtimes(out), sorted((out / "demos").iterdir())
    again = run_recipe("crowdnav_game.py", *args, tmp=tmp_path)
    assert again.returncode == 0 and "seed 0: reusing" in again.stdout
    assert _mtimes(out) == before and sorted((out / "demos").iterdir()) == demos
    resaved = json.loads((out / "results.json").read_text())
    assert resaved["cost"] == saved["cost"] and resaved["closed_loop"] == saved["closed_loop"]

    # A copy of the folder elsewhere resumes the same: the paths it stores are relative to it.
    moved = tmp_path / "moved"
    shutil.copytree(out, moved, symlinks=True)
    moved_args = [str(moved) if a == str(out) else a for a in args]
    resumed = run_recipe("crowdnav_game.py", *moved_args, "logger.backend=none", tmp=tmp_path)
    assert resumed.returncode == 0 and "seed 0: reusing" in resumed.stdout, resumed.stderr[-3000:]
    report = json.loads((moved / "results.json").read_text())
    assert report["plots"] == saved["plots"] and all((moved / p).is_file() for p in report["plots"])
    assert report["closed_loop"] == saved["closed_loop"] and report["claims"] == saved["claims"]

    # A hand-edited seed result, its checksum record recomputed, is refused by file and field, not published.
    seed_file = moved / "seed_0" / "results.json"
    edited = json.loads(seed_file.read_text())
    edited["results"]["closed_loop"]["nom_planner"]["success_rate"] += 0.25
    save_json_atomic(edited, seed_file)
    refused = run_recipe("crowdnav_game.py", *moved_args, "logger.backend=none", tmp=tmp_path)
    assert refused.returncode == 1 and f"{seed_file}: closed_loop.nom_planner: success " in refused.stderr
    assert "Traceback" not in refused.stderr and json.loads((moved / "results.json").read_text()) == report

    # Damaged caches are rebuilt into the same results: the demonstrations are collected again, the
    # games whose best.pt is altered are retrained, the lost expert metrics and seed results recomputed;
    # with a side process, which retrains the released game, recomputes the expert's closed loop and shares
    # the evaluation and the on-policy rounds (the first run had none: the test's one CPU).
    (position,) = (out / "demos").glob("demos-*/humans/position.memmap")
    position.write_bytes(position.read_bytes()[:100])
    for stage in ("game", "game_released"):
        best = out / "seed_0" / stage / "best.pt"
        best.write_bytes(best.read_bytes()[:-1] + b"x")
    (out / "expert_closed_loop.json").unlink()
    (out / "seed_0" / "results.json").write_text("{")
    repaired = run_recipe("crowdnav_game.py", *args, "stage_workers=1", tmp=tmp_path)
    assert repaired.returncode == 0, repaired.stderr[-3000:]
    assert "collecting the demonstrations again" in repaired.stdout and "retraining the stage" in repaired.stdout
    assert "cost_planner, game_released in a side process" in repaired.stdout
    assert f"game_released: {out / 'seed_0' / 'game_released'}" in repaired.stdout  # found in the side process
    rebuilt = json.loads((out / "results.json").read_text())
    for field in ("cost", "collision_rate", "ade", "fde", "closed_loop", "claims", "ablations", "online"):
        assert rebuilt[field] == saved[field], field
    before = _mtimes(out)

    # A second seed reuses seed 0 and the demonstrations; numbers become mean +- 95 % CI over the two.
    both = run_recipe("crowdnav_game.py", *args[:-4], "logger.backend=none", "--seeds", "0", "1", tmp=tmp_path)
    assert both.returncode == 0, both.stderr[-3000:]
    assert {k: v for k, v in _mtimes(out).items() if k.startswith("seed_0")} == before
    report = json.loads((out / "results.json").read_text())
    cell = report["cost"]["nom"]["adv"]
    assert set(cell) == {"mean", "ci95", "std", "n", "values"} and cell["n"] == 2
    assert cell["values"][0] == pytest.approx(saved["cost"]["nom"]["adv"])
    _check_entry(report, lambda x: x["mean"])
    assert " ± " in (out / "results.md").read_text()

    # The run's planners, before and after the on-policy rounds, on a stress scenario, over both seeds.
    table = main(["--policy", "nom", "cost", "safe", "cost_online", "safe_online", "--run", str(out), "--scenario",
                  "goal_change", "--episodes", "4", "--json", str(tmp_path / "stress.json")])
    assert set(table) == {"nom", "cost", "safe", "cost_online", "safe_online"}
    assert table["safe"]["goal_change"]["collision_rate"]["n"] == 2
    for policy in ("cost", "safe"):
        assert table[f"{policy}_online"]["goal_change"]["collision_rate"]["values"][0] == pytest.approx(
            saved["online"][f"{policy}_planner"]["closed_loop"]["goal_change"]["collision_rate"])
    refined = main(["--policy", "safe_online", "--run", str(out), "--seeds", "0", "--refine", "--scenario",
                    "goal_change", "--episodes", "4"])
    assert refined == saved["online"]["safe_planner"]["closed_loop_refined"]["goal_change"]

    # A changed trained setting is refused, naming the field; nothing is written.
    refused = run_recipe("crowdnav_game.py", *args, "game.cost_coeff=0.5", tmp=tmp_path)
    assert refused.returncode != 0 and "game.cost_coeff (saved 0.1, now 0.5)" in refused.stderr


def test_bad_input_fails_at_once_naming_the_field(tmp_path):
    out = tmp_path / "never"
    bad = run_recipe("crowdnav_game.py", "--quick", "--out", str(out), "game.cost_coeff=-1", tmp=tmp_path)
    assert bad.returncode == 2 and "game.cost_coeff must be a finite number >= 0" in bad.stderr
    assert "Traceback" not in bad.stderr and not out.exists()
    (tmp_path / "file").write_text("")
    on_file = run_recipe("crowdnav_game.py", "--quick", "--out", str(tmp_path / "file"), tmp=tmp_path)
    assert on_file.returncode == 1 and "is a file, not a run folder" in on_file.stderr
    assert "Traceback" not in on_file.stderr
