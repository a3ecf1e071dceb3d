"""CrowdNav's closed-loop metrics and ``python -m gtfp.eval``."""
from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict

from gtfp.envs import CrowdNavConfig, crowdnav_cases
from gtfp.envs.outcome import COLLISION, SUCCESS, TIMEOUT
from gtfp.pipeline.eval_command import main
from gtfp.eval.closed_loop import crowdnav_metrics, evaluate_cases, max_episode_steps
from gtfp.modules.robot_policies import LinearRobotPolicy, ORCARobotPolicy

KEYS = {"success_rate", "collision_rate", "timeout_rate", "nav_time", "discomfort_freq", "min_dist", "reward",
        "path_length", "jerk"}


def test_metrics_by_hand():
    cfg = CrowdNavConfig()
    outcomes = TensorDict({
        "event": torch.tensor([SUCCESS, SUCCESS, COLLISION, TIMEOUT]),
        "steps": torch.tensor([40, 44, 10, 97]),
        "reward": torch.tensor([0.4, 0.3, -0.2, 0.0], dtype=torch.float64),
        "danger_steps": torch.tensor([2, 0, 3, 1]),
        "danger_dist": torch.tensor([0.2, 0.0, 0.15, 0.05], dtype=torch.float64),
        "path_length": torch.tensor([8.0, 9.0, 2.0, 5.0], dtype=torch.float64),
        "jerk_sum": torch.tensor([3.0, 0.0, 1.0, 4.0], dtype=torch.float64),
        "jerk_steps": torch.tensor([38, 42, 8, 95]),
    }, batch_size=[4])
    m = crowdnav_metrics(outcomes, cfg)
    assert (m.success_rate, m.collision_rate, m.timeout_rate) == (0.5, 0.25, 0.25)
    assert m.nav_time == pytest.approx(42 * 0.25)
    # a timeout counts as time_limit = 100 steps, not its 97
    assert m.discomfort_freq == pytest.approx(6 / (40 + 44 + 10 + 100))
    assert m.min_dist == pytest.approx(0.4 / 6)
    assert m.reward == pytest.approx(0.125)
    assert m.path_length == pytest.approx(8.5) and m.jerk == pytest.approx(8 / (38 + 42 + 8 + 95))
    none = outcomes[2:].clone()
    none["danger_steps"].zero_()
    none = crowdnav_metrics(none, cfg)
    assert none.nav_time == cfg.time_limit and math.isnan(none.min_dist) and none.to_json()["min_dist"] is None
    assert math.isnan(none.path_length) and none.to_json()["path_length"] is None
    assert max_episode_steps(cfg) == 97


def test_closed_loop_matches_single_episode_rollouts():
    """The one-batch evaluation equals stepping each case alone until it ends."""
    cfg = CrowdNavConfig()
    cases = crowdnav_cases("circle_crossing", "test", 4)
    metrics, outcomes, rollout = evaluate_cases(LinearRobotPolicy(), cases, config=cfg, record=True)
    from gtfp.envs import CrowdNavEnv

    for k in range(4):
        env = CrowdNavEnv(cfg, num_envs=1, seed=0, compile_step=False)
        td = env.rollout(100, LinearRobotPolicy(), auto_reset=False, tensordict=env.reset(cases=cases[k : k + 1]))
        last = td[0, -1]["next"]
        assert outcomes["event"][k] == last["event"].item() and outcomes["steps"][k] == last["episode_step"].item()
        rewards = td["next", "reward"][0, :, 0].double()
        total = sum(0.9 ** (t * 0.25) * r for t, r in enumerate(rewards.tolist()))
        assert outcomes["reward"][k].item() == pytest.approx(total, abs=1e-9)
    assert rollout.shape[0] == 4 and metrics.episodes == 4


def test_cli_writes_json(tmp_path, capsys):
    out = tmp_path / "m.json"
    result = main(["--policy", "orca", "--episodes", "6", "--json", str(out)])
    data = json.loads(out.read_text())
    assert KEYS <= set(data) and data == result
    assert data["success_rate"] + data["collision_rate"] + data["timeout_rate"] == pytest.approx(1.0)
    assert "TEST has success rate" in capsys.readouterr().out
    # the CLI evaluates the same episodes as the library call
    from gtfp.eval.closed_loop import evaluate_policy

    metrics, _, _ = evaluate_policy(ORCARobotPolicy(), episodes=6)
    assert metrics.to_json() == data


def test_cli_sarl_and_render(tmp_path, monkeypatch):
    """``--render`` hands each of the first episodes' rollout to :func:`gtfp.envs.render.render_episode`."""
    import gtfp.envs.render as render

    calls = []

    def fake_render(rollout, path, *, batch_index, time_step, **overlays):
        frames = render.episode_frames(rollout, batch_index)  # the real frame extraction must accept it
        calls.append((path.name, batch_index, len(frames), int(frames["event"][-1])))
        return path

    monkeypatch.setattr(render, "render_episode", fake_render)
    result = main(["--policy", "sarl", "--episodes", "3", "--scenario", "square_crossing", "--cases", "val",
                   "--render", str(tmp_path), "--render-count", "2"])
    assert KEYS <= set(result)
    assert [c[:2] for c in calls] == [("sarl_square_crossing_val_000.gif", 0), ("sarl_square_crossing_val_001.gif", 1)]
    assert all(c[2] >= 2 and c[3] != 0 for c in calls)  # each episode shown up to its terminal state


def test_cli_rejects_bad_arguments(tmp_path):
    with pytest.raises(SystemExit, match="is none of"):
        main(["--policy", str(tmp_path / "missing.pt"), "--episodes", "1"])
    with pytest.raises(SystemExit):
        main(["--episodes", "501"])


def test_cli_refine_needs_a_trained_planner(capsys):
    with pytest.raises(SystemExit):
        main(["--policy", "sarl", "--refine", "--episodes", "1"])
    assert "--refine refines the planners of a --run" in capsys.readouterr().err


def test_cli_names_a_garbage_checkpoint_and_a_json_directory(tmp_path, capsys):
    garbage = tmp_path / "sarl.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit):
        main(["--policy", str(garbage), "--episodes", "1"])
    assert f"--policy: {garbage}: not a SARL checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--policy", "orca", "--episodes", "1", "--json", str(tmp_path)])
    assert f"--json {tmp_path} is a directory" in capsys.readouterr().err


def test_cli_json_to_stdout_and_through_a_symlink_never_over_a_device(tmp_path, capsys):
    result = main(["--policy", "orca", "--episodes", "2", "--json", "-"])
    captured = capsys.readouterr()
    assert json.loads(captured.out) == result and "TEST has success rate" in captured.err
    target = tmp_path / "metrics.json"
    target.write_text("{}")
    (tmp_path / "link.json").symlink_to(target)
    main(["--policy", "orca", "--episodes", "2", "--json", str(tmp_path / "link.json")])
    assert (tmp_path / "link.json").is_symlink() and json.loads(target.read_text()) == result
    with pytest.raises(SystemExit):
        main(["--policy", "orca", "--episodes", "2", "--json", "/dev/full"])
    assert "--json: refusing to write /dev/full: it is a character device" in capsys.readouterr().err


def test_cli_evaluates_in_the_env_of_the_run(tmp_path, monkeypatch, capsys):
    """``--run`` evaluates in the run's ``env`` (its humans, its scenario by default), not the default one."""
    import gtfp.pipeline.eval_command as cli
    from gtfp.config import check_run_folder, load_config
    from gtfp.pipeline.config import CrowdNavGameConfig
    from conftest import ROOT

    cfg = load_config(CrowdNavGameConfig, ROOT / "recipes" / "crowdnav_game.yaml",
                      ["env.human_num=1", "env.scenario=square_crossing", f"out={tmp_path}"], quick=True)
    check_run_folder(cfg, tmp_path, cfg.RUN_LOCAL)
    seen, setup = [], cli.scenario_setup

    def spy(scenario, *, config, **kwargs):
        seen.append((scenario, config.human_num))
        return setup(scenario, config=config, **kwargs)

    monkeypatch.setattr(cli, "scenario_setup", spy)
    main(["--policy", "orca", "--run", str(tmp_path), "--episodes", "2"])
    main(["--policy", "orca", "--run", str(tmp_path), "--episodes", "2", "--scenario", "circle_crossing"])
    main(["--policy", "orca", "--episodes", "2"])
    assert seen == [("square_crossing", 1), ("circle_crossing", 1), ("circle_crossing", 5)]
    assert f"env of {tmp_path / 'config.yaml'}: " in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--policy", "orca", "--run", str(tmp_path / "nothing")])
    assert "is not a pipeline run folder (no config.yaml)" in capsys.readouterr().err


def test_the_env_demo_names_a_case_out_of_range(capsys):
    from gtfp.envs.__main__ import main as demo

    for case in ("-1", "500"):
        with pytest.raises(SystemExit):
            demo(["--case", case])
        assert f"--case must be in [0, 500) (CrowdNav's test cases), got {case}" in capsys.readouterr().err
    demo(["--case", "3"])
    assert capsys.readouterr().out.startswith("test case 3: success after")


def test_the_policy_compiles_when_the_env_does(monkeypatch):
    """An evaluation's policy (the ORCA robot's hot path) follows its env's ``compile_step``: the default
    ``"auto"`` keeps a short evaluation eager (a cold compile took 69 s of a 20-episode CLI call)."""
    from gtfp._compile import compile_enabled

    monkeypatch.delenv("GTFP_COMPILE", raising=False)
    seen = []

    class Spy(LinearRobotPolicy):
        def forward(self, td):
            seen.append(compile_enabled())
            return super().forward(td)

    cases = crowdnav_cases("circle_crossing", "test", 2)
    for compile_step in ("auto", False):
        evaluate_cases(Spy(), cases, compile_step=compile_step)
        assert set(seen) == {False}, compile_step
        seen.clear()
    from gtfp.envs import crowd_nav

    monkeypatch.setattr(crowd_nav.CrowdNavEnv, "compiled", property(lambda env: True))  # as once "auto" switched
    evaluate_cases(Spy(), cases)
    assert set(seen) == {True}


def test_an_evaluation_shows_its_progress_when_asked(capsys):
    """The expert closed loop took 7 silent minutes: with a label, each evaluation has a bar."""
    cases = crowdnav_cases("circle_crossing", "test", 3)
    quiet, _, _ = evaluate_cases(LinearRobotPolicy(), cases)
    assert capsys.readouterr().err == ""
    shown, _, _ = evaluate_cases(LinearRobotPolicy(), cases, progress="expert closed loop: standard")
    err = capsys.readouterr().err
    assert "expert closed loop: standard" in err and "/97 " in err and shown.to_json() == quiet.to_json()
