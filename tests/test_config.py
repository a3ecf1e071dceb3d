"""Recipe configs on OmegaConf: the shipped YAMLs load, bad input fails before any work naming where, run folders."""
from __future__ import annotations

import dataclasses

import pytest

from conftest import ROOT
from gtfp.config import check_run_folder, digest, load_config
from gtfp.pipeline.cli import config_from_args, game_parser, scene_configs
from gtfp.pipeline.config import CrowdNavGameConfig, EthUcyGameConfig
from gtfp.pipeline.eth_ucy import scene_key
from gtfp.trainers.sarl_config import SARLConfig

CROWDNAV = ROOT / "recipes" / "crowdnav_game.yaml"
ETH_UCY = ROOT / "recipes" / "eth_ucy_game.yaml"
SARL = ROOT / "recipes" / "train_sarl.yaml"


def crowdnav(*overrides: str, quick: bool = False) -> CrowdNavGameConfig:
    return load_config(CrowdNavGameConfig, CROWDNAV, overrides, quick=quick)


def test_the_shipped_yamls_load_with_their_quick_overrides():
    cfg = crowdnav(quick=True)
    assert cfg.demo.episodes == 60 and cfg.env.human_num == 5 and cfg.logger.backend == "wandb"
    eth = load_config(EthUcyGameConfig, ETH_UCY, ["data=x"], quick=True)
    assert eth.windows.max_windows == 160 and eth.game.mle_loss == eth.mle.loss == "ade"
    sarl = load_config(SARLConfig, SARL, ["rl.episodes=7", "il.lr=0.02"])
    assert sarl.rl.episodes == 7 and sarl.il.lr == 0.02 and sarl.il.epochs == 50


def test_interpolations_follow_the_values_they_read():
    cfg = crowdnav()
    assert cfg.cost.radius_sum == 0.6 and cfg.game.forecaster_cost_coeff == cfg.game.cost_coeff == 0.1
    cfg = crowdnav("env.human_radius=0.4", "game.cost_coeff=0.3")
    assert cfg.cost.radius_sum == pytest.approx(0.7) and cfg.game.forecaster_cost_coeff == 0.3
    cfg = crowdnav("game.cost_coeff=0.1", "game.forecaster_cost_coeff=0.3", "cost.epsilon=0.25")
    planner, forecaster = cfg.game.weights(cfg.cost)
    assert planner == dict(cost_coeff=0.1, mle_coeff=1.0, radius_sum=0.6, epsilon=0.25)
    assert forecaster == dict(planner, cost_coeff=0.3, mle_loss="mse", through_planner=True)


def test_scientific_notation_works_on_the_command_line_and_in_yaml(tmp_path):
    assert crowdnav("game.lr=1e-3").game.lr == 1e-3
    yaml = tmp_path / "c.yaml"
    yaml.write_text(CROWDNAV.read_text().replace("  lr: 0.001\n", "  lr: 1e-3\n"))
    assert load_config(CrowdNavGameConfig, yaml).mle.lr == 1e-3


@pytest.mark.parametrize("override, named", [
    ("game.cost_coeff=-1", "game.cost_coeff"), ("mle.epochs=two", "mle.epochs"), ("game.nope=1", "game.nope"),
    ("env.human_num=0", "env.human_num"), ("demo.split=[0.5,0.5]", "demo.split"),
    ("game.forecaster_cost_coeff=-0.1", "game.forecaster_cost_coeff"), ("nom.scheduler=cosine", "nom.scheduler"),
    ("game.lr=inf", "game.lr"), ("game.cost_coeff=nan", "game.cost_coeff"), ("cost.epsilon=inf", "cost.epsilon"),
    ("demo.noise=inf", "demo.noise"), ("ablations=[paper]", "ablations"), ("logger.backend=mlflow", "logger.backend"),
    ("eval.refine.steps=-1", "eval.refine.steps"), ("eval.refine.step_size=0", "eval.refine.step_size"),
    ("risk_baselines.risks=[mean,worst]", "risk_baselines.risks"), ("risk_baselines.risks=[max,max]", "risk_baselines.risks"),
    ("risk_baselines.cvar_alphas=[0]", "risk_baselines.cvar_alphas"),
    ("risk_baselines.cvar_alphas=[]", "risk_baselines.cvar_alphas"), ("expert_threads=-1", "expert_threads"),
    ("eval_threads=-1", "eval_threads"), ("stage_workers=-2", "stage_workers"),
])
def test_a_bad_override_is_named_by_override_and_field(override, named):
    with pytest.raises(ValueError) as err:
        crowdnav(override)
    assert f"override {override!r}" in str(err.value) and named in str(err.value)


@pytest.mark.parametrize("item, message", [
    ("game.epochs=[1", "malformed value"), ("seeds", "expected section.field=value"), ("=3", "expected"),
])
def test_a_malformed_override_is_named(item, message):
    with pytest.raises(ValueError, match=message) as err:
        crowdnav(item)
    assert repr(item) in str(err.value)


@pytest.mark.parametrize("text, message", [
    ("game: [1\n", "while parsing"), ("seeds: [0]\nseeds: [1]\n", "duplicate key"),
    ("- 1\n- 2\n", "a mapping"),
])
def test_a_malformed_yaml_file_is_named(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as err:
        load_config(CrowdNavGameConfig, path)
    assert str(path) in str(err.value)


def test_a_bad_or_missing_value_in_the_yaml_names_the_file_and_field(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(CROWDNAV.read_text().replace("  epsilon: 0.2 ", "  epsilon: -0.2 "))
    with pytest.raises(ValueError, match=r"c\.yaml: cost\.epsilon must be a finite number > 0"):
        load_config(CrowdNavGameConfig, path)
    path.write_text(CROWDNAV.read_text().replace("  gif: true", ""))
    with pytest.raises(ValueError, match=r"c\.yaml: .*eval\.gif"):
        load_config(CrowdNavGameConfig, path)


def test_run_folder_refuses_changed_trained_settings_naming_each_field(tmp_path):
    cfg = crowdnav(f"out={tmp_path}", quick=True)
    check_run_folder(cfg, cfg.out, (*cfg.RUN_LOCAL, *cfg.EVALUATION))
    again = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, panels=1), seeds=[3], num_threads=2)
    check_run_folder(again, cfg.out, (*cfg.RUN_LOCAL, *cfg.EVALUATION))  # run-local and evaluation fields may change
    changed = dataclasses.replace(cfg, game=dataclasses.replace(cfg.game, cost_coeff=0.5))
    with pytest.raises(ValueError, match=r"game\.cost_coeff \(saved 0\.1, now 0\.5\)"):
        check_run_folder(changed, cfg.out, (*cfg.RUN_LOCAL, *cfg.EVALUATION))
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="is a file, not a run folder"):
        check_run_folder(cfg, tmp_path / "file", cfg.RUN_LOCAL)


def test_digest_depends_on_content_not_order():
    assert digest({"a": 1, "b": [1, 2]}) == digest({"b": [1, 2], "a": 1}) != digest({"a": 1, "b": [2, 1]})


def test_overrides_may_follow_seeds_on_the_command_line():
    from gtfp.pipeline.cli import config_from_args, game_parser

    parser = game_parser("recipe", "a recipe", CROWDNAV)
    cfg = config_from_args(parser, parser.parse_intermixed_args(["--seeds", "0", "1", "game.planner_lr=0"]),
                           CrowdNavGameConfig)
    assert cfg.seeds == [0, 1] and cfg.game.planner_lr == 0.0
    with pytest.raises(SystemExit):
        config_from_args(parser, parser.parse_intermixed_args(["--seeds", "0", "one"]), CrowdNavGameConfig)


def test_out_of_range_seeds_and_a_partial_config_fail_before_any_work(tmp_path):
    with pytest.raises(ValueError, match=r"seeds must be .* in \[0, 2\*\*32\), got \[0, 4294967296\]"):
        crowdnav("seeds=[0,4294967296]")
    with pytest.raises(ValueError, match=r"demo\.seed must be in \[0, 2\*\*64\)"):
        crowdnav(f"demo.seed={2**64}")
    partial = tmp_path / "partial.yaml"
    partial.write_text("seeds: [0]\nquick:\n  game.epochs: 1\n")
    with pytest.raises(ValueError, match=rf"{partial} \(quick: game\.epochs\): section game is missing"):
        load_config(CrowdNavGameConfig, partial, quick=True)
    with pytest.raises(ValueError, match=rf"override 'mle.lr=0.5': section mle is missing from {partial}"):
        load_config(CrowdNavGameConfig, partial, ["mle.lr=0.5"])


_HOLD = """
import sys, time
from gtfp.config import lock_run_folder
with lock_run_folder(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_a_run_folder_is_held_by_one_process_at_a_time(tmp_path):
    """A second process into a held folder fails at once naming the folder and the holder's pid; the lock
    goes with its holder, however it ends."""
    import os
    import subprocess
    import sys

    from gtfp.config import LOCK, lock_run_folder

    folder = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(ValueError, match=rf"--out {folder} is in use by pid {holder.pid} on "):
            with lock_run_folder(folder):
                pass
    finally:
        holder.kill()  # killed: no cleanup ran, the kernel drops the lock
        holder.wait()
    with lock_run_folder(folder) as held:
        assert held == folder and (folder / LOCK).read_text().startswith(f"pid {os.getpid()} ")
        with pytest.raises(ValueError, match="is in use by"):  # another open file of this process: held too
            with lock_run_folder(folder):
                pass
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=rf"--out {tmp_path / 'file' / 'run'}: cannot create the run folder "
                                         rf"\({tmp_path / 'file'} is a file, not a directory\)"):
        with lock_run_folder(tmp_path / "file" / "run"):
            pass


def test_a_logger_backend_whose_package_is_missing_fails_before_any_work(monkeypatch):
    """TensorBoard absent was reported after the demonstrations and the expert closed loop (13 min)."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    with pytest.raises(ValueError, match=r"override 'logger.backend=tensorboard': logger\.backend must be a backend "
                                         r"whose package is installed \(tensorboard is not: pip install tensorboard"):
        crowdnav("logger.backend=tensorboard")
    assert crowdnav("logger.backend=csv").logger.backend == "csv"


@pytest.mark.parametrize("overrides, named", [
    (["model.modes=3"], "mle.loss"), (["mle.loss=mixture_nll"], "mle.loss"), (["model.modes=0"], "model.modes"),
    (["model.modes=3", "mle.loss=mixture_nll", "game.mle_loss=mse"], "game.mle_loss"),
])
def test_a_k_mode_forecaster_trains_by_its_mixture_and_only_it_does(overrides, named):
    with pytest.raises(ValueError, match="modes" if named == "model.modes" else "mixture_nll") as err:
        crowdnav(*overrides)
    assert named in str(err.value)
    cfg = crowdnav("model.modes=3", "mle.loss=mixture_nll")
    assert cfg.game.mle_loss == "mixture_nll" and cfg.model.modes == 3
    eth = load_config(EthUcyGameConfig, ETH_UCY, ["data=x", "model.modes=20", "mle.loss=mixture_nll"])
    assert eth.model.trajectron().modes == 20


def _eth_ucy_cli(*argv: str) -> tuple[EthUcyGameConfig, dict[str, EthUcyGameConfig]]:
    parser = game_parser("eth_ucy_game.py", "", ETH_UCY)
    args = parser.parse_intermixed_args(list(argv))
    cfg = config_from_args(parser, args, EthUcyGameConfig)
    return cfg, scene_configs(parser, args, cfg)


def test_scene_overrides_train_one_scene_as_the_same_settings_given_to_all(eth_ucy_root):
    given = ["mle.loss=mse", "windows.jitter=0.05"]
    _, scenes = _eth_ucy_cli(f"data={eth_ucy_root}", f"scene_overrides={{hotel: [{', '.join(given)}]}}", "mle.lr=0.003")
    _, everywhere = _eth_ucy_cli(f"data={eth_ucy_root}", *given, "mle.lr=0.003")
    _, plain = _eth_ucy_cli(f"data={eth_ucy_root}", "mle.lr=0.003")
    # the YAML's interpolations follow a scene's override as they follow the command line's
    assert scenes["hotel"] == everywhere["hotel"] and scenes["hotel"].game.mle_loss == "mse"
    assert scenes["eth"] == plain["eth"] != everywhere["eth"]
    # so a scene's results are keyed as those of a run given its settings for every scene
    assert scene_key(scenes["hotel"], "hotel", 0) == scene_key(everywhere["hotel"], "hotel", 0)
    assert scene_key(scenes["eth"], "eth", 0) == scene_key(plain["eth"], "eth", 0) != scene_key(everywhere["eth"], "eth", 0)


@pytest.mark.parametrize("value, named", [
    ("{hotle: [mle.loss=mse]}", "scene_overrides must be held-out scenes"),
    ("{hotel: [mle.lr=-1]}", "scene_overrides.hotel 'mle.lr=-1': mle.lr must be a finite number > 0"),
    ("{hotel: [mle.los=mse]}", "scene_overrides.hotel 'mle.los=mse': mle.los: Key 'los' not in"),
    ("{hotel: [model.modes=3]}", "scene_overrides.hotel must be fields of the sections"),
    ("{hotel: [game.objective=released]}", "scene_overrides.hotel must be fields of the sections"),
])
def test_a_bad_scene_override_is_refused_naming_the_scene(value, named, capsys):
    with pytest.raises(SystemExit):
        _eth_ucy_cli("data=x", f"scene_overrides={value}")
    assert named in capsys.readouterr().err
