"""Nested leave-one-scene-out selection on the real ETH-UCY splits: no fold sees its held-out or inner scene,
the two folds of one inner training set share one run, and the recipe chooses the lowest inner ADE."""
from __future__ import annotations

import json

import pytest
import torch

from conftest import ROOT, run_recipe
from gtfp.config import load_config
from gtfp.data.eth_ucy import load_eth_ucy
from gtfp.keys import ROBOT_FUTURE, ROBOT_HISTORY
from gtfp.pipeline.config import EthUcyGameConfig
from gtfp.pipeline.eth_ucy_selection import inner_windows, run_pair

YAML = ROOT / "recipes" / "eth_ucy_game.yaml"


def _config(root, **extra: str) -> EthUcyGameConfig:
    overrides = [f"data={root}", "progress_bar=false", "logger.backend=none", *(f"{k}={v}" for k, v in extra.items())]
    return load_config(EthUcyGameConfig, YAML, overrides, quick=True)


def _tracks(windows) -> set[bytes]:
    """Each window's robot track (history + future, to the mm): the same pedestrian's same 20 steps in any file."""
    track = torch.cat([windows.get(ROBOT_HISTORY), windows.get(ROBOT_FUTURE)], dim=-2)
    return {row.tobytes() for row in (track * 1000).round().to(torch.int64).numpy()}


def test_inner_fold_never_sees_its_held_out_or_inner_scene(eth_ucy_root):
    # zara1 held out, univ (two recordings, students001 and students003) the inner val scene
    cfg = _config(eth_ucy_root, **{"windows.max_windows": 0})
    fold = inner_windows(eth_ucy_root, "zara1", "univ", cfg)
    recording = lambda scene: _tracks(load_eth_ucy(eth_ucy_root, scene, "test", horizon=12))  # noqa: E731
    univ, zara1 = recording("univ"), recording("zara1")
    train, val, test = (_tracks(fold[s]) for s in ("train", "val", "test"))
    assert not (train | val) & univ and not (train | val | test) & zara1
    assert test and test <= univ
    # the check has teeth: the held-out scene's own training folder does hold univ's windows
    assert _tracks(load_eth_ucy(eth_ucy_root, "zara1", "train", horizon=12)) & univ


def test_two_folds_share_one_inner_run(eth_ucy_root, tmp_path):
    cfg = _config(eth_ucy_root)
    folds = [("eth", "hotel"), ("hotel", "eth")]
    scores = run_pair(cfg, 0, ("eth", "hotel"), folds, tmp_path)
    run = tmp_path / "without_eth_hotel"
    assert sorted(p.name for p in run.glob("score_*.json")) == ["score_eth_hotel.json", "score_hotel_eth.json"]
    history = json.loads((run / "mle_forecaster" / "history.json").read_text())
    # trained once (epoch 0 is the untrained val record): the second fold's windows passed its digest check
    assert [record["epoch"] for record in history] == list(range(cfg.mle.epochs + 1))
    assert scores["eth/hotel"]["windows"] == 160 and scores["hotel/eth"]["ade"] != scores["eth/hotel"]["ade"]
    assert all(0 < s["ade"] < s["fde"] for s in scores.values())
    assert run_pair(cfg, 0, ("eth", "hotel"), folds, tmp_path) == scores  # reused, not recomputed


@pytest.mark.slow
def test_select_recipe_chooses_the_lowest_inner_ade(eth_ucy_root, tmp_path):
    out = tmp_path / "select"
    done = run_recipe("eth_ucy_select.py", "--data", str(eth_ucy_root), "--quick", "--scene", "hotel",
                      "--grid", "mle.loss=ade,mse", "--out", str(out), "progress_bar=false", "logger.backend=none",
                      tmp=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((out / "selection.json").read_text())
    hotel = report["selection"]["hotel"]
    rows = hotel["candidates"]
    assert set(rows) == {"loss=ade", "loss=mse"} and set(rows["loss=ade"]["inner"]) == {"eth", "univ", "zara1", "zara2"}
    assert hotel["chosen"] == min(rows, key=lambda n: rows[n]["ade"])
    assert hotel["overrides"] == [f"mle.{hotel['chosen']}"]
    for name, row in rows.items():
        assert row["ade"] == pytest.approx(sum(row["inner"].values()) / 4)
        assert len(list((out / name / "seed_0").glob("without_*/mle_forecaster/best.pt"))) == 4
    assert (out / "plots" / "selection.png").stat().st_size > 0 and "| `loss=ade` |" in (out / "selection.md").read_text()
    bad = run_recipe("eth_ucy_select.py", "--data", str(eth_ucy_root), "--grid", "mle.loss=ade,mse",
                     "--out", str(tmp_path / "bad"), "mle.loss=mse", tmp=tmp_path)
    assert bad.returncode == 2 and "sets a field --grid varies" in bad.stderr
