"""ETH-UCY windows: a loop-by-loop reference on random scenes, the published counts and
constant-velocity numbers on the real data, rotation invariants and input errors."""
from __future__ import annotations

import hashlib
import math
import tracemalloc

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gtfp.data.augment import random_rotation
from gtfp.data.eth_ucy import eth_ucy_files, load_eth_ucy
from gtfp.keys import ROBOT_FUTURE, ROBOT_HISTORY
from gtfp.modules.constant_velocity import ConstantVelocityForecaster, constant_velocity_forecast
from gtfp.objectives.errors import ade, fde

# Trajectron++-style test windows and the constant-velocity ADE/FDE on them (reference notes).
REFERENCE = {
    "eth": (364, 1.08, 2.28),
    "hotel": (1197, 0.32, 0.61),
    "univ": (24334, 0.52, 1.17),
    "zara1": (2356, 0.43, 0.95),
    "zara2": (5910, 0.32, 0.72),
}


@pytest.mark.parametrize("scene", sorted(REFERENCE))
def test_test_split_counts_and_constant_velocity_reference(eth_ucy_root, scene):
    count, ade_ref, fde_ref = REFERENCE[scene]
    td = load_eth_ucy(eth_ucy_root, scene, "test", max_neighbors=0)
    assert td.batch_size == (count,)
    cv = ConstantVelocityForecaster(12, history_key=ROBOT_HISTORY, mask_key=None, out_key=("robot", "forecast"))
    forecast = cv(td)["robot", "forecast"]
    errors = ade(forecast, td[ROBOT_FUTURE]).item(), fde(forecast, td[ROBOT_FUTURE]).item()
    assert (round(errors[0], 2), round(errors[1], 2)) == (ade_ref, fde_ref)


def test_largest_split_humans_are_consistent(eth_ucy_root):
    td = load_eth_ucy(eth_ucy_root, "univ", "test")
    hist, hmask = td["humans", "history"], td["humans", "history_mask"]
    fut, fmask = td["humans", "future"], td["humans", "future_mask"]
    assert hist.shape[1] == 92 and torch.isfinite(hist).all() and torch.isfinite(fut).all()
    valid = td["humans", "ped_id"] >= 0
    assert (hmask.any(-1) | fmask.any(-1) | ~valid).all(), "every human slot is present in its window"
    assert not (hmask.any(-1) | fmask.any(-1))[~valid].any(), "empty slots are fully masked"
    assert (td["humans", "ped_id"] != td["ped_id"][:, None]).all(), "the robot is not its own human"
    robot_now = td[ROBOT_HISTORY][:, -1]
    dist = torch.where(valid, torch.linalg.norm(hist[..., -1, :] - robot_now[:, None], dim=-1), math.inf)
    assert (dist[:, 1:] >= dist[:, :-1] - 1e-5).all(), "human slots are sorted nearest first"
    step = torch.linalg.norm(td[ROBOT_HISTORY][:, -1] - td[ROBOT_HISTORY][:, -2], dim=-1)
    torch.testing.assert_close(torch.linalg.norm(td["robot", "velocity"], dim=-1), step / 0.4)


def test_max_neighbors_keeps_the_nearest(eth_ucy_root):
    full = load_eth_ucy(eth_ucy_root, "eth", "test")
    for k in (3, 60):
        near = load_eth_ucy(eth_ucy_root, "eth", "test", max_neighbors=k)
        assert near["humans", "history"].shape[1] == k
        m = min(k, full["humans", "history"].shape[1])
        for key, value in full["humans"].items():
            torch.testing.assert_close(near["humans", key][:, :m], value[:, :m])
        assert (near["humans", "ped_id"][:, m:] == -1).all()
        torch.testing.assert_close(near["robot"], full["robot"])


def test_random_rotation_preserves_geometry(eth_ucy_root):
    td = load_eth_ucy(eth_ucy_root, "hotel", "test", max_neighbors=4)
    out = random_rotation(td, torch.Generator().manual_seed(3))
    seeded = torch.Generator().manual_seed(3)
    again = load_eth_ucy(eth_ucy_root, "hotel", "test", max_neighbors=4, augment_rotation=True, generator=seeded)
    torch.testing.assert_close(again.to_dict(), out.to_dict())

    def points(t):  # [B, N, 2]: every position of the window
        b = t.batch_size[0]
        return torch.cat(
            [t[ROBOT_HISTORY], t[ROBOT_FUTURE], t["robot", "goal"][:, None],
             t["humans", "history"].reshape(b, -1, 2), t["humans", "future"].reshape(b, -1, 2)], dim=1)

    pairwise = lambda t: torch.cdist(*[points(t).double()] * 2, compute_mode="donot_use_mm_for_euclid_dist")
    torch.testing.assert_close(pairwise(out), pairwise(td), atol=1e-4, rtol=0)
    torch.testing.assert_close(out[ROBOT_HISTORY][:, -1], td[ROBOT_HISTORY][:, -1])
    torch.testing.assert_close(out["robot", "velocity"], (out[ROBOT_HISTORY][:, -1] - out[ROBOT_HISTORY][:, -2]) / 0.4)
    torch.testing.assert_close(
        torch.linalg.norm(out["humans", "velocity"], dim=-1), torch.linalg.norm(td["humans", "velocity"], dim=-1)
    )
    heading = lambda t: torch.atan2(*(t[ROBOT_FUTURE][:, -1] - t[ROBOT_HISTORY][:, -1]).unbind(-1)[::-1])
    turned = torch.remainder(heading(out) - heading(td), 2 * math.pi)
    assert turned.std() > 1.0, "angles are drawn per window over the whole circle"
    assert torch.equal(out["humans", "history_mask"], td["humans", "history_mask"])


def _reference_windows(tracks: dict[int, dict[int, tuple[float, float]]], history: int, horizon: int):
    """Loop-by-loop windows of one file: {(now, robot): {human: (positions [L, 2], mask [L])}}."""
    length = history + horizon
    out = {}
    for robot, track in tracks.items():
        for s in range(min(track), max(track) - length + 2):
            if not all(s + j in track for j in range(length)):
                continue
            humans = {}
            for q, other in tracks.items():
                if q == robot or not any(s + j in other for j in range(length)):
                    continue
                lo, hi = min(other), max(other)
                pos = np.array([other[min(max(s + j, lo), hi)] for j in range(length)])
                humans[q] = (pos, np.array([s + j in other for j in range(length)]))
            out[(s + history - 1, robot)] = (np.array([track[s + j] for j in range(length)]), humans)
    return out


@st.composite
def _scenes(draw):
    """One or two files of gap-free random tracks, plus window sizes."""
    files = []
    for _ in range(draw(st.integers(1, 2))):
        ids = draw(st.lists(st.integers(0, 500), min_size=1, max_size=5, unique=True))
        tracks = {}
        for pid in ids:
            first, n = draw(st.integers(0, 8)), draw(st.integers(1, 12))
            xy = draw(st.lists(st.tuples(st.integers(-900, 900), st.integers(-900, 900)), min_size=n, max_size=n))
            tracks[pid] = {first + j: (x / 100, y / 100) for j, (x, y) in enumerate(xy)}
        files.append((draw(st.integers(0, 30)), tracks, draw(st.randoms(use_true_random=False))))
    return files, draw(st.integers(2, 4)), draw(st.integers(1, 3))


@settings(max_examples=60, deadline=None)
@given(case=_scenes(), max_neighbors=st.sampled_from([None, 0, 1, 6]))
def test_windows_match_loop_reference(tmp_path_factory, case, max_neighbors):
    files, history, horizon = case
    split = tmp_path_factory.mktemp("eth_ucy") / "toy" / "test"
    split.mkdir(parents=True)
    expected = []
    for i, (frame0, tracks, rnd) in enumerate(files):
        seps = [rnd.choice(["\t", " ", "  "]) for _ in range(3)]
        rows = [f"{frame0 + 10 * t}{seps[0]}{float(pid)}{seps[1]}{x}{seps[2]}{y}"
                for pid, track in tracks.items() for t, (x, y) in track.items()]
        rnd.shuffle(rows)
        (split / f"file{i}.txt").write_text("\n".join(rows) + "\n")
        ref = _reference_windows(tracks, history, horizon)
        expected += [(i, frame0 + 10 * now, robot, *ref[(now, robot)]) for now, robot in sorted(ref)]
    td = load_eth_ucy(split.parents[1], "toy", "test", history=history, horizon=horizon, max_neighbors=max_neighbors)
    meta = list(zip(td["scene_id"].tolist(), td["frame"].tolist(), td["ped_id"].tolist()))
    assert meta == [e[:3] for e in expected], "windows ordered by file, current frame, pedestrian id"

    n_slots = max((len(e[4]) for e in expected), default=0) if max_neighbors is None else max_neighbors
    assert td["humans", "history"].shape == (len(expected), n_slots, history, 2)
    for b, (_, _, _, robot_pos, humans) in enumerate(expected):
        np.testing.assert_allclose(td[ROBOT_HISTORY][b], robot_pos[:history], atol=1e-5)
        np.testing.assert_allclose(td[ROBOT_FUTURE][b], robot_pos[history:], atol=1e-5)
        np.testing.assert_allclose(td["robot", "goal"][b], robot_pos[-1], atol=1e-5)
        np.testing.assert_allclose(td["robot", "velocity"][b], (robot_pos[history - 1] - robot_pos[history - 2]) / 0.4,
                                   atol=1e-4)
        now = robot_pos[history - 1]
        dist = {q: np.linalg.norm(pos[history - 1] - now) for q, (pos, _) in humans.items()}
        keep = sorted(dist.values())[:n_slots]
        ids = td["humans", "ped_id"][b].tolist()
        assert [dist[q] for q in ids if q >= 0] == pytest.approx(keep, abs=1e-5), "the nearest, nearest first"
        assert ids[: len(keep)] == [q for q in ids if q >= 0], "filled slots come first"
        for slot, q in enumerate(ids):
            positions = np.concatenate([td["humans", "history"][b, slot], td["humans", "future"][b, slot]])
            mask = np.concatenate([td["humans", "history_mask"][b, slot], td["humans", "future_mask"][b, slot]])
            if q < 0:
                assert not mask.any()
                np.testing.assert_allclose(positions, robot_pos, atol=1e-5)
                continue
            pos, seen = humans[q]
            np.testing.assert_allclose(positions, pos, atol=1e-5)
            assert (mask == seen).all()
            moving = seen[history - 1] and seen[history - 2]
            velocity = (pos[history - 1] - pos[history - 2]) / 0.4 if moving else np.zeros(2)
            np.testing.assert_allclose(td["humans", "velocity"][b, slot], velocity, atol=1e-4)


@settings(max_examples=50, deadline=None)
@given(
    start=st.tuples(st.floats(-10, 10), st.floats(-10, 10)),
    velocity=st.tuples(st.floats(-2, 2), st.floats(-2, 2)),
    history=st.integers(1, 10),
    horizon=st.integers(1, 15),
    data=st.data(),
)
def test_constant_velocity_is_exact_on_lines(start, velocity, history, horizon, data):
    """On straight constant-speed tracks observed over any contiguous stretch the forecast is exact."""
    first = data.draw(st.integers(0, history - 1))
    last = data.draw(st.integers(first, history - 1))
    t = torch.arange(history + horizon, dtype=torch.float64)[:, None]
    line = torch.tensor(start, dtype=torch.float64) + t * torch.tensor(velocity, dtype=torch.float64)
    mask = (t[:history, 0] >= first) & (t[:history, 0] <= last)
    padded = torch.where(mask[:, None], line[:history], line[last])
    batch = lambda x: x.expand(3, 2, *x.shape)  # any leading dims
    forecast = constant_velocity_forecast(batch(padded), horizon, batch(mask))
    target = line[history:] if last > first else line[last].expand(horizon, 2)
    torch.testing.assert_close(forecast, batch(target))


def _write(tmp_path, text, scene="s", split="test", name="bad.txt"):
    folder = tmp_path / scene / split
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(text)
    return folder / name


GOOD = "".join(f"{10 * t}\t1.0\t{t * 0.3:.2f}\t1.0\n" for t in range(20))


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (GOOD + "200\t1.0\t6.0\n", r"bad\.txt, line 21: expected 4 columns .* got 3"),
        ("0\t1\t0.1\t0.2\n\n10\t1\t0.x\t0.2\n", r"bad\.txt, line 3: non-numeric value '0\.x'"),
        ("0\t1\t0.1\tnan\n", r"bad\.txt, line 1: a value that is not finite in float32"),
        (GOOD + "200\t1\t1e39\t0.2\n", r"bad\.txt, line 21: a value that is not finite in float32"),
        ("0\t1.5\t0.1\t0.2\n", r"bad\.txt, line 1: frame and pedestrian ids must be integers"),
        (GOOD + "0\t7\t0.0\t0.0\n10\t7\t0.0\t0.0\n30\t7\t0.0\t0.0\n",
         r"bad\.txt, line 23: pedestrian 7 steps from frame 10 \(line 22\) to frame 30: .* got 20"),
        (GOOD + "190\t1.0\t0.0\t0.0\n",
         r"bad\.txt, line 21: duplicate row, pedestrian 1 at frame 190 is already on line 20"),
        ("0\tabc\t0.1\t0.2\n", r"bad\.txt, line 1: non-numeric value 'abc'"),
        (GOOD + "200\t1\t-inf\t0.2\n", r"bad\.txt, line 21: a value that is not finite in float32"),
        (GOOD + "200\t1.0000000000000001\t0.1\t0.2\n", r"bad\.txt, line 21: frame and pedestrian ids must be"),
        ("9223372036854775808\t1\t0.1\t0.2\n", r"bad\.txt, line 1: .* must be integers in int64 range"),
        ("0\tnan\t0.1\t0.2\n", r"bad\.txt, line 1: frame and pedestrian ids must be integers"),
        (GOOD + "5\t2\t0.0\t0.0\n", r"bad\.txt, line 21: frame 5 is off the file's 10-frame grid"),
    ],
)
def test_malformed_files_name_file_and_line(tmp_path, text, match):
    _write(tmp_path, GOOD, name="a_good.txt")
    _write(tmp_path, text)
    with pytest.raises(ValueError, match=match):
        load_eth_ucy(tmp_path, "s", "test")


def test_a_huge_frame_gap_is_refused_naming_the_line_before_allocating(tmp_path):
    _write(tmp_path, GOOD, name="a_good.txt")
    _write(tmp_path, "0\t1\t0.0\t0.0\n10\t1\t0.1\t0.0\n10000000000000.0\t2\t1.0\t1.0\n")
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=r"bad\.txt, line 3: frame 10000000000000 follows frame 10 \(line 2\) "
                                             r"with no frame between; frames 0\.\.10000000000000 .* over the"):
            load_eth_ucy(tmp_path, "s", "test")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20 * 2**20, f"{peak / 2**20:.0f} MiB allocated to refuse the file"


def test_ids_and_frames_past_2_53_are_read_exactly(tmp_path):
    """As floats, the two ids would be one pedestrian and frames 2**60 + 10 t would collide."""
    ids = ("9007199254740992.0", "9007199254740993.000000")  # 2**53 and 2**53 + 1
    rows = [f"{2**60 + 10 * t}\t{pid}\t{0.3 * t:.2f}\t{float(i)}\n" for t in range(20) for i, pid in enumerate(ids)]
    _write(tmp_path, "".join(rows))
    td = load_eth_ucy(tmp_path, "s", "test")
    assert td["ped_id"].tolist() == [2**53, 2**53 + 1]
    assert td["humans", "ped_id"][:, 0].tolist() == [2**53 + 1, 2**53]
    assert td["frame"].tolist() == [2**60 + 70] * 2


def test_utm_sized_coordinates_keep_their_relative_precision(tmp_path):
    """A scene written in UTM metres loads as the same scene near the origin, shifted: no 0.5 m float32 loss."""
    rnd = np.random.default_rng(0)
    tracks = [(pid, first, rnd.uniform(0, 20, 2), rnd.uniform(-1, 1, 2)) for pid, first in ((1, 0), (2, 2), (3, 5))]
    for scene, (dx, dy) in (("near", (0.0, 0.0)), ("utm", (512_345.0, 4_499_876.0))):
        rows = [f"{10 * (first + t)}\t{pid}\t{x0 + 0.4 * t * vx + dx:.3f}\t{y0 + 0.4 * t * vy + dy:.3f}\n"
                for pid, first, (x0, y0), (vx, vy) in tracks for t in range(24)]
        _write(tmp_path, "".join(rows), scene=scene, name="walk.txt")
    near, utm = load_eth_ucy(tmp_path, "near", "test"), load_eth_ucy(tmp_path, "utm", "test")
    assert near.shape[0] > 0
    shift = utm[ROBOT_HISTORY][0, 0] - near[ROBOT_HISTORY][0, 0]
    for key in (ROBOT_HISTORY, ROBOT_FUTURE, ("robot", "goal"), ("humans", "history"), ("humans", "future")):
        torch.testing.assert_close(utm[key] - shift, near[key], atol=2e-4, rtol=0)
    for key in (("robot", "velocity"), ("humans", "velocity")):
        torch.testing.assert_close(utm[key], near[key], atol=1e-3, rtol=0)
    for key in (("humans", "history_mask"), ("humans", "future_mask"), ("humans", "ped_id"), "frame", "ped_id"):
        assert torch.equal(utm[key], near[key])


# sha256 of every key of each test split as loaded before ids were parsed exactly and far-off files moved
REAL_DIGESTS = {
    "eth": "c879d76a0e0ccd88",
    "hotel": "afc18dbf40c18128",
    "univ": "3a338deb16c6b614",
    "zara1": "d616a6d4b484339d",
    "zara2": "a6d73b0c396b4d45",
}


@pytest.mark.parametrize("scene", sorted(REAL_DIGESTS))
def test_real_test_splits_load_bit_identically(eth_ucy_root, scene):
    td = load_eth_ucy(eth_ucy_root, scene, "test")
    digest = hashlib.sha256()
    flat = {"/".join(k if isinstance(k, tuple) else (k,)): v for k, v in td.items(True, True)}
    for key in sorted(flat):
        value = flat[key].contiguous()
        digest.update(f"{key}{value.dtype}{list(value.shape)}".encode())
        digest.update(value.numpy())
    assert digest.hexdigest()[:16] == REAL_DIGESTS[scene]


def test_a_binary_file_is_named_and_an_empty_one_skipped_with_a_warning(tmp_path):
    _write(tmp_path, GOOD, name="a_good.txt")
    (tmp_path / "s" / "test" / "bad.txt").write_bytes(b"\xee\x00\x01\xff")
    with pytest.raises(ValueError, match=r"bad\.txt: not a text file"):
        load_eth_ucy(tmp_path, "s", "test")
    (tmp_path / "s" / "test" / "bad.txt").write_text("")
    with pytest.warns(UserWarning, match=r"bad\.txt holds no observation; it is skipped"):
        assert load_eth_ucy(tmp_path, "s", "test").shape[0] == 1  # the good file's one 20-step track


def test_missing_scene_split_or_files_list_what_exists(tmp_path):
    _write(tmp_path, GOOD, scene="zara1", split="train")
    (tmp_path / "hotel" / "val").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"no scene 'eth' .* available scenes: hotel, zara1"):
        load_eth_ucy(tmp_path, "eth", "test")
    with pytest.raises(FileNotFoundError, match=r"no split 'test' .* available splits: train"):
        load_eth_ucy(tmp_path, "zara1", "test")
    with pytest.raises(FileNotFoundError, match=r"no \.txt files in .*hotel.val"):
        eth_ucy_files(tmp_path, "hotel", "val")
    for bad in ({"history": 1}, {"horizon": 0}, {"dt": 0.0}, {"max_neighbors": -1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            load_eth_ucy(tmp_path, "zara1", "train", **bad)
