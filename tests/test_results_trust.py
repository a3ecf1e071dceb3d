"""A run folder reports only what this code computed: results of older code are recomputed, edited ones refused."""
from __future__ import annotations

import copy
import json
import pickle
import re
from pathlib import Path

import pytest

from gtfp.atomic import save_json_atomic
from gtfp.config import load_config
from gtfp.envs import CrowdNavConfig
from gtfp.pipeline import crowdnav, run_folder
from gtfp.pipeline.config import CrowdNavGameConfig, EthUcyGameConfig
from gtfp.pipeline.crowdnav import case_counts, case_sets, expert_closed_loop
from gtfp.pipeline.eth_ucy import scene_key
from gtfp.pipeline.run_folder import (InconsistentResults, check_results, load_results,
                                      results_key, save_results)

COST = {"demo": {"gt": 0.001, "mle": 0.36, "adv": 0.29}, "nom": {"gt": 0.068, "mle": 0.376, "adv": 0.26},
        "cost": {"gt": 0.083, "mle": 0.335, "adv": 0.266}, "safe": {"gt": 0.067, "mle": 0.319, "adv": 0.235}}
COLLISIONS = {"demo": {"gt": 0.0, "mle": 0.31, "adv": 0.26}, "nom": {"gt": 0.09, "mle": 0.3, "adv": 0.24},
              "cost": {"gt": 0.15, "mle": 0.32, "adv": 0.27}, "safe": {"gt": 0.12, "mle": 0.31, "adv": 0.26}}
ERRORS = {"mle_forecaster": 0.83, "adv_forecaster": 0.64, "cv_forecaster": 0.14, "nom_planner": 0.39,
          "cost_planner": 0.36, "safe_planner": 0.38, "cv_planner": 0.43}
EPISODES = {"standard": 16, "goal_change": 4}
RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def _row(success: float, collision: float, timeout: float, episodes: int) -> dict:
    return {"success_rate": success, "collision_rate": collision, "timeout_rate": timeout, "nav_time": 12.5,
            "episodes": episodes}


def crowdnav_seed() -> dict:
    """A seed's results as ``recipes/crowdnav_game.py`` saves them (one ablation, stress and online rows)."""
    entry = {"cost": COST, "collision_rate": COLLISIONS, "ade": ERRORS, "fde": ERRORS, "windows": 1326,
             "selected_epoch": {"game": 2}, "closed_loop": {"expert": _row(1.0, 0.0, 0.0, 16),
                                                            "nom_planner": _row(0.75, 0.0, 0.25, 16),
                                                            "safe_planner": _row(0.5, 0.25, 0.25, 16)},
             "closed_loop_cases": {"standard": {"nom_planner": "S" * 12 + "T" * 4,
                                                "safe_planner": "S" * 8 + "CCCC" + "T" * 4}}}
    results = {**copy.deepcopy(entry), "closed_loop_stress": {"goal_change": {"nom_planner": _row(0.0, 1.0, 0.0, 4)}},
               "ablations": {"released": entry},
               "online": {"safe_planner": {"selected_round": 1, "closed_loop": {"standard": _row(0.5, 0.5, 0.0, 16),
                                                                                "goal_change": _row(0.25, 0.75, 0.0, 4)}}},
               "plots": ["seed_0/plots/fig4_o1.png"], "timing_s": {"game": 1.5}}
    return json.loads(json.dumps(results))


def eth_ucy_scene() -> dict:
    """A held-out scene's results as ``recipes/eth_ucy_game.py`` saves them."""
    ade = {"mle_forecaster": 0.41, "adv_forecaster": 0.52, "nom_planner": 0.13, "cost_planner": 0.17,
           "safe_planner": 0.21, "constant_velocity": 0.41}
    entry = {"ade": ade, "fde": ade, "cost": COST, "collision_rate": COLLISIONS,
             "open_loop": {"cost": COST, "collision_rate": COLLISIONS, "ade": ERRORS, "fde": ERRORS, "windows": 160}}
    replay = {"closed_loop_replay": {"recorded": _row(1.0, 0.0, 0.0, 8), "safe_planner": _row(0.75, 0.125, 0.125, 8)},
              "closed_loop_cases": {"replay": {"recorded": "S" * 8, "safe_planner": "SSSSSSCT"}}}
    return json.loads(json.dumps({**entry, **replay, "num_windows": {"train": 160, "val": 160, "test": 160}}))


def test_a_result_key_holds_the_schema_version(tmp_path, monkeypatch, eth_ucy_root):
    cfg, path = load_config(CrowdNavGameConfig, RECIPES / "crowdnav_game.yaml", quick=True), tmp_path / "results.json"
    eth = load_config(EthUcyGameConfig, RECIPES / "eth_ucy_game.yaml", [f"data={eth_ucy_root}"], quick=True)
    now, scene_now = results_key(cfg, seed=0), scene_key(eth, "zara1", 0)
    monkeypatch.setattr(run_folder, "RESULTS_SCHEMA", run_folder.RESULTS_SCHEMA - 1)
    older = results_key(cfg, seed=0)
    assert older != now and scene_key(eth, "zara1", 0) != scene_now
    save_results(path, older, crowdnav_seed())
    monkeypatch.undo()
    assert results_key(cfg, seed=0) == now and load_results(path, now) is None


def test_the_expert_closed_loop_is_recomputed_after_an_upgrade_and_checked_on_reuse(tmp_path, monkeypatch):
    sets = case_sets(CrowdNavConfig(), 4, 0)
    calls = []

    def fake_closed_loop_sets(policies, sets, history, progress=None):
        calls.append(policies)
        return {name: {"expert": (_row(1.0, 0.0, 0.0, n), None)} for name, n in case_counts(sets).items()}

    monkeypatch.setattr(crowdnav, "closed_loop_sets", fake_closed_loop_sets)
    path = tmp_path / "expert_closed_loop.json"
    metrics, _ = expert_closed_loop(path, "expert", "orca:0.15", sets)
    assert expert_closed_loop(path, "expert", "orca:0.15", sets)[0] == metrics and len(calls) == 1
    monkeypatch.setattr(run_folder, "RESULTS_SCHEMA", run_folder.RESULTS_SCHEMA + 1)
    assert expert_closed_loop(path, "expert", "orca:0.15", sets)[0] == metrics and len(calls) == 2
    saved = json.loads(path.read_text())
    saved["results"]["metrics"]["standard"]["episodes"] = 3
    save_json_atomic(saved, path)
    with pytest.raises(InconsistentResults, match="metrics.standard: 3 episodes, but the run's standard case set has 4"):
        expert_closed_loop(path, "expert", "orca:0.15", sets)


def test_consistent_results_pass():
    check_results(crowdnav_seed(), "seed_0/results.json", episodes=EPISODES, windows=1326)
    check_results(eth_ucy_scene(), "seed_0/zara1/results.json")


def _set(results: dict, field: str, value) -> None:
    *parents, last = field.split(".")
    for key in parents:
        results = results[key]
    results[last] = value


EDITS = {  # field = value, and what the refusal says
    "rates": ({"closed_loop.nom_planner.success_rate": 1.0},
              "closed_loop.nom_planner: success 1.0 + collision 0.0 + timeout 0.25 = 1.25, not 1"),
    "fractional episodes": ({"closed_loop.safe_planner.collision_rate": 0.3, "closed_loop.safe_planner.timeout_rate": 0.2},
                            "closed_loop.safe_planner: collision 0.3 is not a whole number of its 16 episodes"),
    "stress episodes": ({"closed_loop_stress.goal_change.nom_planner.episodes": 16},
                        "closed_loop_stress.goal_change.nom_planner: 16 episodes, but the run's goal_change case set "
                        "has 4"),
    "online episodes": ({"online.safe_planner.closed_loop.goal_change.episodes": 8},
                        "online.safe_planner.closed_loop.goal_change: 8 episodes, but the run's goal_change"),
    "matrix entry": ({"ablations.released.cost.safe": {"gt": 0.1, "mle": 0.2}}, "ablations.released: lacks a field "
                     "or holds a wrong one (KeyError: 'adv')"),
    "not a number": ({"collision_rate.nom.gt": "0.1 %"}, "results: lacks a field or holds a wrong one (ValueError"),
    "windows": ({"windows": 1000}, "windows: 1000 test windows, but the run has 1326"),
    "absolute plot": ({"plots": ["/elsewhere/seed_0/plots/fig4_o1.png"]},
                      "plots: /elsewhere/seed_0/plots/fig4_o1.png is not a path inside the run folder"),
    "missing field": ({"ablations.released.ade": {}}, "ablations.released: lacks a field"),
    "case outcomes": ({"closed_loop_cases.standard.safe_planner": "S" * 9 + "CCC" + "T" * 4},
                      "closed_loop_cases.standard.safe_planner: 16 outcomes with 3 collisions, but its row has 16 "
                      "episodes at collision rate 0.25"),
    "case count": ({"ablations.released.closed_loop_cases.standard.nom_planner": "S" * 12},
                   "ablations.released.closed_loop_cases.standard.nom_planner: 12 outcomes with 0 collisions, but "
                   "its row has 16 episodes"),
}


@pytest.mark.parametrize("edit", EDITS)
def test_an_edited_crowdnav_result_is_refused_naming_the_field(edit):
    changes, message = EDITS[edit]
    results = crowdnav_seed()
    for field, value in changes.items():
        _set(results, field, value)
    with pytest.raises(InconsistentResults, match="^" + re.escape(f"seed_0/results.json: {message}")):
        check_results(results, "seed_0/results.json", episodes=EPISODES, windows=1326)


@pytest.mark.parametrize("field, value, message", [
    ("cost.safe.gt", 0.01, "cost: differs from open_loop.cost"),
    ("ade.nom_planner", None, "results: lacks a field or holds a wrong one"),
    ("num_windows.test", 200, "windows: 160 test windows, but the run has 200"),
    ("closed_loop_replay.safe_planner.timeout_rate", 0.25, r"closed_loop_replay\.safe_planner: success 0\.75 \+ "
     r"collision 0\.125 \+ timeout 0\.25 = 1\.125, not 1"),
    ("closed_loop_cases.replay.safe_planner", "SSSSSSCC", "closed_loop_cases.replay.safe_planner: 8 outcomes with 2 "
     "collisions, but its row has 8 episodes at collision rate 0.125"),
])
def test_an_edited_eth_ucy_result_is_refused_naming_the_field(field, value, message):
    results = eth_ucy_scene()
    _set(results, field, value)
    with pytest.raises(InconsistentResults, match=message):
        check_results(results, "seed_0/zara1/results.json")


def test_a_hand_edited_file_with_its_record_recomputed_is_refused_on_reuse(tmp_path):
    path = tmp_path / "seed_0" / "results.json"
    save_results(path, "k", crowdnav_seed())
    assert load_results(path, "k", episodes=EPISODES, windows=1326) == crowdnav_seed()
    saved = json.loads(path.read_text())
    saved["results"]["closed_loop"]["nom_planner"]["success_rate"] = 1.0
    save_json_atomic(saved, path)  # the checksum record matches the edit
    with pytest.raises(InconsistentResults) as refused:
        load_results(path, "k", episodes=EPISODES, windows=1326)
    assert str(refused.value).startswith(f"{path}: closed_loop.nom_planner: success 1.0 + collision 0.0 + timeout 0.25 "
                                         "= 1.25, not 1; refusing to reuse it")
    again = pickle.loads(pickle.dumps(refused.value))  # as a Ray task's exception comes back
    assert str(again) == str(refused.value) and again.field == "closed_loop.nom_planner"
