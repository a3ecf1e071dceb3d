"""Every stored artifact is verified when read back: damage is rebuilt into the same result, or refused by path."""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest
import torch

from gtfp.atomic import SEAL, DamagedArtifact, load_json, save_json_atomic, seal_directory, verify, verify_directory
from gtfp.config import check_run_folder, load_config
from gtfp.data import DemoConfig
from gtfp.data.demonstrations import demonstrations_entry, load_demonstrations
from gtfp.envs import CrowdNavConfig
from gtfp.modules.robot_policies import ORCARobotPolicy
from gtfp.pipeline.config import CrowdNavGameConfig
from gtfp.pipeline.training import train_mle_forecaster
from test_pipeline import DATA, MLE, _ctx, _forecaster

ROOT = Path(__file__).resolve().parents[1]


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


DAMAGE = {"truncated": truncate, "flipped": flip, "deleted": Path.unlink}


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_file_is_refused_by_name(tmp_path, damage):
    path = save_json_atomic({"ade": 0.5}, tmp_path / "results.json")
    assert load_json(path) == {"ade": 0.5}
    DAMAGE[damage](path)
    with pytest.raises(DamagedArtifact, match=str(path)):
        load_json(path)


def test_a_file_without_its_checksum_record_was_never_completed(tmp_path):
    path = tmp_path / "history.json"
    path.write_text("[]")
    with pytest.raises(DamagedArtifact, match="checksum record"):
        verify(path)


class Killed(BaseException):
    """A kill -9 between two steps of a write: nothing after it runs."""


@pytest.mark.parametrize("kill_at", range(4))
@pytest.mark.parametrize("first", [True, False])
def test_a_write_killed_at_any_step_leaves_the_old_or_the_new_file_verified(tmp_path, monkeypatch, kill_at, first):
    path = tmp_path / "history.json"
    if not first:
        save_json_atomic([1], path)
    replaces, real_replace = [], os.replace

    def replace(src, dst):
        if len(replaces) == kill_at:
            raise Killed
        replaces.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    for _ in range(2):  # killed, and killed again at the same step when it resumes
        replaces.clear()
        try:
            save_json_atomic([1, 2], path)
            killed = False
        except Killed:
            killed = True
    monkeypatch.undo()
    if first and not path.exists():  # killed before the first version was in place: nothing to resume from
        with pytest.raises(DamagedArtifact, match="missing"):
            verify(path)
    else:
        assert load_json(path) == [1, 2] if not killed or path in replaces else load_json(path) in ([1], [1, 2])
    save_json_atomic([1, 2, 3], path)  # the resumed run writes on
    assert load_json(path) == [1, 2, 3]


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_sealed_directory_is_verified_file_by_file(tmp_path, damage):
    folder = tmp_path / "entry"
    (folder / "humans").mkdir(parents=True)
    (folder / "humans" / "position.memmap").write_bytes(bytes(range(256)) * 8)
    seal_directory(folder)
    verify_directory(folder)
    DAMAGE[damage](folder / "humans" / "position.memmap")
    with pytest.raises(DamagedArtifact, match="position.memmap"):
        verify_directory(folder)


@pytest.mark.parametrize("damage", DAMAGE)
def test_damaged_demonstrations_are_collected_again_into_the_same_episodes(tmp_path, damage):
    config, env = DemoConfig(episodes=6, num_envs=6, noise=0.2, seed=1), CrowdNavConfig()
    policy = ORCARobotPolicy(0.15, time_step=env.time_step)
    episodes = load_demonstrations(policy, "orca:0.15", config, env, cache_dir=tmp_path, progress=False)
    entry = demonstrations_entry(tmp_path, "orca:0.15", config, env)
    assert (entry / SEAL).is_file() and json.loads((entry / "gtfp.json").read_text())["collection_s"] > 0
    DAMAGE[damage](entry / "humans" / "position.memmap")
    again = load_demonstrations(policy, "orca:0.15", config, env, cache_dir=tmp_path, progress=False)
    assert (again == episodes).all()
    verify_directory(entry)


@pytest.mark.parametrize("name", ["last.pt", "best.pt", "history.json"])
@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_training_stage_is_retrained_into_the_same_model(tmp_path, name, damage, capsys):
    first, epoch = train_mle_forecaster(_forecaster, MLE, DATA, tmp_path, _ctx())
    DAMAGE[damage](tmp_path / name)
    again, again_epoch = train_mle_forecaster(_forecaster, MLE, DATA, tmp_path, _ctx())
    assert "retraining the stage from scratch" in capsys.readouterr().out
    assert epoch == again_epoch and all(torch.equal(p, q) for p, q in zip(first.parameters(), again.parameters()))
    for stage_file in ("last.pt", "best.pt", "history.json"):
        verify(tmp_path / stage_file)


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_run_config_is_refused_with_what_to_do(tmp_path, damage):
    """Never "delete it": the advice is a new --out or retrain=true, which rewrites it (each stage still checks
    its own checkpoint's record, so a deleted config.yaml is simply written again)."""
    cfg = load_config(CrowdNavGameConfig, ROOT / "recipes" / "crowdnav_game.yaml", [f"out={tmp_path}"], quick=True)
    check_run_folder(cfg, tmp_path, cfg.RUN_LOCAL)
    DAMAGE[damage](tmp_path / "config.yaml")
    if damage == "deleted":
        check_run_folder(cfg, tmp_path, cfg.RUN_LOCAL)
        return
    with pytest.raises(DamagedArtifact, match=rf"{tmp_path / 'config.yaml'} is damaged.*new --out.*retrain=true"):
        check_run_folder(cfg, tmp_path, cfg.RUN_LOCAL)
    check_run_folder(dataclasses.replace(cfg, retrain=True), tmp_path, cfg.RUN_LOCAL)
    check_run_folder(cfg, tmp_path, cfg.RUN_LOCAL)  # written again, whole


def test_a_non_finite_number_is_never_written_to_json(tmp_path):
    with pytest.raises(ValueError, match=r"claims\.o1_cost is inf"):
        save_json_atomic({"claims": {"o1_cost": float("inf")}}, tmp_path / "results.json")
    assert not (tmp_path / "results.json").exists()


def test_a_write_goes_through_a_symlink_and_never_replaces_what_is_not_a_file(tmp_path):
    from gtfp.atomic import save_text_atomic

    target = save_text_atomic("old", tmp_path / "real.json")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    save_text_atomic("new", link)
    assert link.is_symlink() and target.read_text() == "new" and verify(link).read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".real.json.sha256", "link.json", "real.json"]
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for path, kind in ((Path("/dev/full"), "a character device"), (fifo, "a fifo"), (tmp_path, "a directory")):
        with pytest.raises(ValueError, match=rf"refusing to write {path}: it is {kind}, not a regular file"):
            save_text_atomic("x", path)
    assert Path("/dev/full").is_char_device() and fifo.is_fifo()
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    with pytest.raises(ValueError, match=rf"refusing to write {loop}: its symlinks do not lead to a file"):
        save_text_atomic("x", loop)


@pytest.mark.parametrize("error, reason", [
    (OSError(28, "No space left on device"), "No space left on device"),
    (RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos 1023488 vs 1023376"),
     r"unexpected pos 1023488 vs 1023376 \(a short write: is the file system full\?\)"),
])
def test_a_failed_write_names_the_path_and_keeps_the_old_file(tmp_path, error, reason):
    from gtfp.atomic import WriteFailed, save_atomic, write_atomic

    path = save_atomic({"w": torch.ones(2)}, tmp_path / "last.pt")

    def full_disk(f):
        f.write(b"partial")
        raise error

    with pytest.raises(WriteFailed, match=rf"could not write {path}: .*{reason}") as failed:
        write_atomic(path, full_disk)
    assert failed.value.__cause__ is error and failed.value.errno == getattr(error, "errno", None)
    assert torch.equal(torch.load(verify(path), weights_only=True)["w"], torch.ones(2))
    assert sorted(p.name for p in tmp_path.iterdir()) == [".last.pt.sha256", "last.pt"]
