"""``python -m gtfp.pipeline.results_diff``: the before / after check of a change that can move results."""
from __future__ import annotations

import json
import subprocess
import sys

from gtfp.pipeline.results_diff import results_diff


def _write(path, tree):
    path.write_text(json.dumps(tree))
    return path


def test_a_moved_number_is_named_and_fails_the_command_while_timings_do_not(tmp_path):
    before = {"cost": {"nom": {"gt": 0.25}}, "closed_loop": {"safe_planner": {"success_rate": 0.9}},
              "observations": {"O1": True}, "timing_s": {"run": {"demos": 500.0}}, "wall_time_s": 1900.0,
              "plots": ["plots/fig3_matrix.png"]}
    same = {**before, "timing_s": {"run": {"demos": 420.0}}, "wall_time_s": 1700.0}
    moved = json.loads(json.dumps(same))
    moved["closed_loop"]["safe_planner"]["success_rate"] = 0.902
    old, new, bad = _write(tmp_path / "old.json", before), _write(tmp_path / "new.json", same), _write(
        tmp_path / "moved.json", moved)
    assert results_diff(before, same) == []
    assert results_diff(before, moved) == ["closed_loop.safe_planner.success_rate: 0.9 -> 0.902"]
    gone = {k: v for k, v in same.items() if k != "observations"}
    assert results_diff(before, gone) == ["observations.O1: True -> 'missing'"]
    assert results_diff(before, gone, ignore=("observations",)) == []

    run = lambda *args: subprocess.run([sys.executable, "-m", "gtfp.pipeline.results_diff", *map(str, args)],  # noqa: E731
                                       capture_output=True, text=True)
    agree = run(old, new)
    assert agree.returncode == 0 and "4 leaves compared, 0 differ" in agree.stdout
    differ = run(old, bad)
    assert differ.returncode == 1 and "closed_loop.safe_planner.success_rate: 0.9 -> 0.902" in differ.stdout
    (tmp_path / "broken.json").write_text('{"cost": ')
    broken = run(old, tmp_path / "broken.json")
    assert broken.returncode == 1 and "broken.json: not JSON (line 1" in broken.stderr
