"""Scale-out on Ray: a ``--ray`` sweep gathers the sequential results through a killed worker, a
``RayCollector`` gives the local collector's demonstrations, per-seed demonstrations collect side by side as
Ray tasks, SARL collects on Ray, and every Ray
flag fails at once without the extra. Each test with Ray starts a local cluster over this machine's CPUs."""
from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from conftest import ROOT, run_recipe
from gtfp.atomic import DamagedArtifact, load_json
from gtfp.config import load_config
from gtfp.data import DemoConfig, collect_episodes, make_windows
from gtfp.envs import CrowdNavEnv
from gtfp.eval.closed_loop import policy_evaluator
from gtfp.modules.sarl import EXPERT_WEIGHTS, SARLPolicy
from gtfp.pipeline.config import CrowdNavGameConfig
from gtfp.pipeline.crowdnav import seed_demonstrations
from gtfp.pipeline.factories import make_expert
from gtfp.pipeline.sarl import SARLTraining
from gtfp.trainers.sarl_config import SARLConfig

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason='the ray extra: pip install -e ".[ray]"')
QUICK = ["--quick", "expert.policy=orca", "logger.backend=none", "eval.gif=false", "eval.panels=0", "eval.stress_episodes=0",
         "eval.refine.steps=0", "--seeds", "0", "1"]
TIMING = ("timing_s", "wall_time_s", "pipeline_time_s")


def _numbers(report: dict) -> dict:
    """A report without its timing fields (the only ones two runs of the same seeds may differ in)."""
    return {k: v for k, v in report.items() if k not in TIMING}


def _markdown(path: Path) -> list[str]:
    lines = path.read_text().splitlines()
    return [re.sub(r"wall time [\d.]+ min", "wall time", line) for line in lines if not line.startswith("Minutes per")]


def _descendants(root: int) -> set[int]:
    parents = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                parents[int(entry)] = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    found, frontier = set(), {root}
    while frontier:
        frontier = {pid for pid, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def _worker_of(task: str, root: int) -> int:
    """The pid of the Ray worker running the task named ``task``, among ``root``'s descendants."""
    for pid in _descendants(root):
        try:
            if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(f"ray::{task}".encode()):
                return pid
        except OSError:
            pass
    raise AssertionError(f"no Ray worker runs {task!r}")


def _sealed_epochs(history: Path) -> int:
    """Epochs in ``history.json`` as a resumed run reads it: verified against its checksum record (0 before)."""
    try:
        return len(load_json(history))
    except (DamagedArtifact, FileNotFoundError, json.JSONDecodeError):
        return 0


@pytest.mark.slow
@pytest.mark.ray
@needs_ray
def test_sweep_on_ray_gathers_the_sequential_results_through_a_killed_worker(tmp_path):
    sequential = run_recipe("crowdnav_game.py", *QUICK, "--out", str(tmp_path / "seq"), tmp=tmp_path)
    assert sequential.returncode == 0, sequential.stderr[-3000:]

    out = tmp_path / "ray"
    env = dict(os.environ, GTFP_COMPILE="0", WANDB_MODE="offline", WANDB_SILENT="true")
    swept = subprocess.Popen([sys.executable, str(ROOT / "recipes" / "crowdnav_game.py"), *QUICK, "--out", str(out),
                              "--ray"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # Once seed 1's Nom-Planner has an epoch on disk, its worker dies as a lost node's would.
        stage, history = out / "seed_1" / "nom_planner", out / "seed_1" / "nom_planner" / "history.json"
        deadline = time.monotonic() + 600
        while _sealed_epochs(history) < 2:
            assert swept.poll() is None and time.monotonic() < deadline, "the sweep ended before the kill"
            time.sleep(0.05)
        os.kill(_worker_of("gtfp seed 1", swept.pid), signal.SIGKILL)
        epoch_1 = json.loads(history.read_text())[1]
        mle = (out / "seed_1" / "mle_forecaster" / "last.pt").stat().st_mtime_ns
        stdout, stderr = swept.communicate(timeout=900)
    finally:
        swept.kill()
    assert swept.returncode == 0, stderr[-3000:]

    # The retried task resumed: the finished stage was not touched, the killed one kept its epoch 1
    # (its wall time too, which a retrained epoch would not have); the numbers are the sequential ones.
    assert (out / "seed_1" / "mle_forecaster" / "last.pt").stat().st_mtime_ns == mle
    assert json.loads(history.read_text())[1] == epoch_1 and (stage / "best.pt").is_file()
    ray_report, seq_report = (json.loads((d / "results.json").read_text()) for d in (out, tmp_path / "seq"))
    assert _numbers(ray_report) == _numbers(seq_report)
    assert _markdown(out / "results.md") == _markdown(tmp_path / "seq" / "results.md")
    for seed in (0, 1):  # one progress line per task and change, with its stage and epoch
        assert re.search(rf"^seed {seed}: (mle_forecaster|nom_planner|game) epoch \d+ \(", stdout, re.M), stdout
        assert re.search(rf"^seed {seed}: done \(", stdout, re.M), stdout


def test_an_env_slice_replays_its_rows_of_the_whole_batch():
    whole, part = CrowdNavEnv(num_envs=7, seed=5), CrowdNavEnv(num_envs=3, seed=5, first_index=4)
    td_whole, td_part = whole.reset(), part.reset()
    for _ in range(40):  # episodes end and restart on fresh scenes along the way
        assert (td_whole[4:] == td_part).all()
        action = torch.tensor([[0.3, 1.0]]).expand(7, 2)
        td_whole = whole.step_and_maybe_reset(td_whole.set(("robot", "action"), action))[1]
        td_part = part.step_and_maybe_reset(td_part.set(("robot", "action"), action[4:]))[1]
    with pytest.raises(ValueError, match="first_index must be an int >= 0"):
        CrowdNavEnv(num_envs=2, first_index=-1)


@pytest.mark.slow
@pytest.mark.ray
@needs_ray
def test_ray_collector_gives_the_local_collectors_demonstrations():
    from gtfp.cluster import ray_cluster

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the recipes collect; each Ray worker holds one CPU, one thread
    try:
        policy = SARLPolicy.from_checkpoint(EXPERT_WEIGHTS)
        config = DemoConfig(episodes=40, num_envs=25, noise=0.2, seed=3)  # 12 + 13 envs, most of them reset
        local = collect_episodes(policy, config, progress=False)
        with ray_cluster():
            ray = collect_episodes(policy, config, progress=False, workers=2)
    finally:
        torch.set_num_threads(threads)
    assert set(ray.keys(True, True)) == set(local.keys(True, True)) and (ray == local).all()
    windows, ray_windows = make_windows(local), make_windows(ray)
    assert windows.shape[0] > 500 and (ray_windows == windows).all()


@pytest.mark.slow
@pytest.mark.ray
@needs_ray
def test_per_seed_demonstrations_collect_side_by_side_in_ray_tasks_into_this_process_s_episodes(tmp_path, monkeypatch):
    from gtfp.cluster import ray_cluster

    cfg = load_config(CrowdNavGameConfig, ROOT / "recipes" / "crowdnav_game.yaml",
                      ["expert.policy=orca", "demo.per_seed=true", "demo.episodes=16", "demo.num_envs=16",
                       "seeds=[0,1,2]", "progress_bar=false"], quick=True)
    expert, expert_id = make_expert(cfg.expert, cfg.env)
    local = seed_demonstrations(cfg, expert, expert_id, tmp_path / "local")

    def refuse(*args, **kwargs):
        raise AssertionError("the driver collected a seed's demonstrations itself")

    monkeypatch.setattr("gtfp.data.demonstrations.collect_episodes", refuse)  # the Ray workers are other processes
    with ray_cluster():
        swept = seed_demonstrations(cfg, expert, expert_id, tmp_path / "ray", tasks=True)
    assert len(list((tmp_path / "ray").glob("demos-*"))) == 3
    for seed in (0, 1, 2):
        assert set(swept[seed]) == {"train", "val", "test"}
        assert all((swept[seed][split] == local[seed][split]).all() for split in local[seed])
    assert swept[0]["test"].shape != swept[1]["test"].shape or not (swept[0]["test"] == swept[1]["test"]).all()


@pytest.mark.slow
@pytest.mark.ray
@needs_ray
def test_sarl_collects_through_a_ray_collector(tmp_path):
    tiny = ["il.episodes=12", "il.epochs=4", "rl.episodes=8", "rl.batches_per_episode=3", "env.num_envs=6",
            "env.frames_per_env=6", "val_episodes=0", "test_episodes=4", "progress_bar=false", "logger.backend=none"]
    cfg = load_config(SARLConfig, ROOT / "recipes" / "train_sarl.yaml",
                      [*tiny, f"run_dir={tmp_path}", "env.backend=ray", "env.num_collectors=2"])
    summary = SARLTraining(cfg, evaluate=policy_evaluator(cfg.env_config())).run()
    assert summary["demos"]["episodes"] == 12 and summary["demos"]["memory"] > 0
    assert summary["history"]["rl_loss"][-1][0] >= 8 and summary["test"]["episodes"] == 4
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["train"]
    assert saved["config"]["env"]["backend"] == "ray"  # a trained setting: a local run may not resume it


@pytest.mark.slow
def test_ray_flags_without_ray_fail_at_once_with_the_install_command(tmp_path, eth_ucy_root):
    hide_ray = ("import runpy, sys; sys.modules['ray'] = None; sys.argv = sys.argv[1:]; "
                "runpy.run_path(sys.argv[0], run_name='__main__')")

    def run(script: str, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", hide_ray, str(ROOT / "recipes" / script), *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=300)

    out = tmp_path / "never"
    for script, args in (("crowdnav_game.py", ["--quick", "--ray", "--out", str(out)]),
                         ("crowdnav_game.py", ["--quick", "--demo-workers", "2", "--out", str(out)]),
                         ("eth_ucy_game.py", ["--data", str(eth_ucy_root), "--ray", "auto", "--out", str(out)]),
                         ("train_sarl.py", ["env.backend=ray", f"run_dir={out}"])):
        failed = run(script, *args)
        assert failed.returncode == 2, (script, args, failed.stderr[-2000:])
        assert 'needs Ray, which is not installed: pip install -e ".[ray]"' in failed.stderr
        assert "Traceback" not in failed.stderr and not out.exists()
    assert run("crowdnav_game.py", "--help").returncode == 0  # without --ray nothing asks for Ray
