"""The library's pipeline stages: the seeding and timing rules, finished-result keys, loggers and the report writer."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from gtfp.loggers import LoggerSection, close_logger, make_logger
from gtfp.modules.forecaster import Forecaster
from gtfp.pipeline.config import MLESection
from gtfp.pipeline.report import write_report
from gtfp.pipeline.run_folder import load_results, save_results
from gtfp.pipeline.training import StageContext, train_mle_forecaster, train_time

H, TH, TF = 3, 4, 4


def _windows(n: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "humans": {"history": torch.randn(n, H, TH, 2, generator=g), "history_mask": torch.ones(n, H, TH, dtype=torch.bool),
                   "future": torch.randn(n, H, TF, 2, generator=g), "future_mask": torch.ones(n, H, TF, dtype=torch.bool)},
    }, [n])


DATA = {"train": _windows(48, 0), "val": _windows(16, 1)}
MLE = MLESection(epochs=3, batch_size=16, lr=1e-2, scheduler="none", lr_decay=1.0, loss="mse", min_steps=0)


def _forecaster() -> Forecaster:
    return Forecaster(history=TH, horizon=TF, hidden=8)


def _ctx(**kwargs) -> StageContext:
    return StageContext(**{"seed": 3, "logger": lambda stage, run_dir: None, "eval_batch_size": 64,
                           "progress_bar": False, **kwargs})


def test_a_stage_depends_on_its_seed_and_inputs_only(tmp_path):
    first, _ = train_mle_forecaster(_forecaster, MLE, DATA, tmp_path / "a", _ctx())
    torch.rand(1000)  # whatever ran before in the process
    second, _ = train_mle_forecaster(_forecaster, MLE, DATA, tmp_path / "b", _ctx())
    for p, q in zip(first.parameters(), second.parameters()):
        assert torch.equal(p, q)
    other, _ = train_mle_forecaster(_forecaster, MLE, DATA, tmp_path / "c", _ctx(seed=4))
    assert not all(torch.equal(p, q) for p, q in zip(first.parameters(), other.parameters()))


def test_a_stage_time_is_its_trainers_over_every_resumed_run(tmp_path):
    calls = []
    ctx = _ctx(logger=lambda stage, run_dir: calls.append((stage, run_dir)))
    train_mle_forecaster(_forecaster, MLESection(**{**MLE.__dict__, "epochs": 1}), DATA, tmp_path, ctx)
    first = json.loads((tmp_path / "history.json").read_text())
    train_mle_forecaster(_forecaster, MLE, DATA, tmp_path, ctx)  # resumes for two more epochs
    history = json.loads((tmp_path / "history.json").read_text())
    assert history[:2] == first and len(history) == 4
    assert train_time(tmp_path) == pytest.approx(sum(r["time/epoch_s"] for r in history))
    train_mle_forecaster(_forecaster, MLE, DATA, tmp_path, ctx)  # finished: no logger run, nothing trained
    assert calls == [("mle_forecaster", tmp_path)] * 2 and json.loads((tmp_path / "history.json").read_text()) == history


def test_min_steps_stretches_small_training_sets_to_the_same_final_lr():
    cfg = MLESection(epochs=5, batch_size=64, lr=1e-3, scheduler="exponential", lr_decay=0.7, loss="ade",
                     min_steps=2000)
    for windows in (28577, 9874, 100):
        stage, per_epoch = cfg.for_windows(windows), -(-windows // cfg.batch_size)
        assert stage.epochs >= cfg.epochs and stage.epochs * per_epoch >= cfg.min_steps
        assert stage.epochs == cfg.epochs or (stage.epochs - 1) * per_epoch < cfg.min_steps
        assert stage.lr_decay ** stage.epochs == pytest.approx(cfg.lr_decay ** cfg.epochs, rel=1e-9)


def test_finished_results_are_keyed_and_damaged_ones_recomputed(tmp_path, capsys):
    path = tmp_path / "results.json"
    assert load_results(path, "k") is None
    save_results(path, "k", {"ade": 0.5})
    assert load_results(path, "k") == {"ade": 0.5} and load_results(path, "other") is None
    path.write_text(path.read_text()[:-5])
    assert load_results(path, "k") is None
    assert f"{path} is damaged (41 bytes, 46 were written); recomputing it" in capsys.readouterr().out


def test_wandb_runs_are_grouped_per_pipeline_and_a_resumed_stage_keeps_its_id(tmp_path):
    section = LoggerSection(backend="wandb", project="gtfp")
    logger = make_logger(section, tmp_path / "game", exp_name="game-seed0", group="run7", job_type="game")
    run = logger.experiment
    assert (run.group, run.job_type, run.name) == ("run7", "game", "game-seed0")
    first_id = run.id
    logger.log_metrics({"val/loss": 1.0}, step=0)
    close_logger(logger)
    again = make_logger(section, tmp_path / "game", exp_name="game-seed0", group="run7", job_type="game")
    assert again.experiment.id == first_id
    close_logger(again)
    other = make_logger(section, tmp_path / "mle", exp_name="mle-seed0", group="run7", job_type="mle_forecaster")
    assert other.experiment.id != first_id
    close_logger(other)
    assert make_logger(LoggerSection(backend="none", project="gtfp"), tmp_path, exp_name="x", group="g",
                       job_type="j") is None


def test_the_report_writer_stores_relative_paths_and_logs_tables(tmp_path):
    plot = tmp_path / "plots" / "fig.png"
    plot.parent.mkdir()
    plot.write_bytes(b"png")
    grid = {p: {f: 0.1 for f in ("gt", "mle", "adv")} for p in ("demo", "nom", "safe")}
    report = {"cost": grid, "collision_rate": grid, "plots": [str(plot)]}
    written = write_report(tmp_path, report, "# report\n", logger=LoggerSection(backend="csv", project="gtfp"))
    assert written["plots"] == ["plots/fig.png"]
    assert json.loads((tmp_path / "results.json").read_text()) == written
    assert (tmp_path / "results.md").read_text() == "# report\n"
    texts = sorted(p.name for p in Path(tmp_path / "eval").rglob("*.txt"))
    assert any("cost" in t for t in texts) and any("fig" in t for t in texts)
    run = tmp_path / "eval" / f"eval-{tmp_path.name}"  # the eval run is named after its run folder
    scalars = {p.relative_to(run / "scalars").as_posix(): p.read_text() for p in (run / "scalars").rglob("*.csv")}
    assert len(scalars) == 18 and scalars["eval/cost/nom/adv.csv"].strip().endswith("0.1")


def test_summary_scalars_and_run_groups():
    from gtfp.loggers import summary_scalars

    tree = {"closed_loop": {"safe": {"collision_rate": {"mean": 0.1, "ci95": 0.02, "n": 2, "values": [0.08, 0.12]},
                                     "episodes": 500}},
            "claims": {"o2": {"verdict": "holds", "holds": True}}, "plots": ["a.png"]}
    assert summary_scalars(tree, "eval") == {"eval/closed_loop/safe/collision_rate": 0.1,
                                             "eval/closed_loop/safe/collision_rate/ci95": 0.02,
                                             "eval/closed_loop/safe/episodes": 500.0, "eval/claims/o2/holds": 1.0}


def test_two_run_folders_of_one_name_get_two_groups_and_a_moved_one_keeps_its_own(tmp_path):
    import shutil

    from gtfp.loggers import run_group

    a, b = tmp_path / "x" / "run", tmp_path / "y" / "run"
    a.mkdir(parents=True), b.mkdir(parents=True)
    group = run_group(a)
    assert group.startswith("run-") and group == run_group(a) != run_group(b)
    shutil.copytree(a, tmp_path / "moved")
    assert run_group(tmp_path / "moved") == f"moved-{group.removeprefix('run-')}"
