"""Episode animations and static scene plots."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.collections import EllipseCollection
from matplotlib.figure import Figure
from PIL import Image
from tensordict import TensorDict

from gtfp.envs import render
from gtfp.envs.render import episode_frames, plot_panel, render_episode
from gtfp.geometry import step_collisions

H = 3


def _states(steps: torch.Tensor) -> TensorDict:
    """CrowdNav-keyed states ``[*steps.shape]``: the robot walks up the y axis, humans circle."""
    shape = steps.shape
    t = steps.double().unsqueeze(-1)
    angle = t.unsqueeze(-1) * 0.3 + torch.arange(H) * 2.0  # [*S, 1, H]
    humans = 3 * torch.stack([angle.cos(), angle.sin()], -1).squeeze(-3)  # [*S, H, 2]
    return TensorDict(
        {
            "robot": {
                "position": torch.cat([torch.zeros_like(t), -4 + 0.5 * t], -1),
                "radius": torch.full((*shape, 1), 0.3),
                "goal": torch.tensor([0.0, 4.0]).expand(*shape, 2).clone(),
            },
            "humans": {"position": humans, "radius": torch.full((*shape, H, 1), 0.3), "goal": -humans},
            "episode_step": steps.unsqueeze(-1),
            "event": torch.zeros(*shape, 1, dtype=torch.int64),
        },
        list(shape),
    )


def _rollout(n: int, steps: int, done_at: list[int | None]) -> TensorDict:
    """A ``[n, steps]`` rollout; env ``i`` is done (success) at step ``done_at[i]`` and auto-reset."""
    count = torch.arange(steps).expand(n, steps)
    td = _states(count)
    nxt = _states(count + 1)
    nxt["done"] = torch.zeros(n, steps, 1, dtype=torch.bool)
    for i, d in enumerate(done_at):
        if d is not None:
            nxt["done"][i, d] = True
            nxt["event"][i, d] = 1
            td[i, d + 1 :] = _states(torch.arange(steps - d - 1))  # the auto-reset episode
    td["next"] = nxt
    return td


def test_gif_frames_follow_the_episode(tmp_path):
    td = _rollout(2, 6, [None, 2])
    full = render_episode(td, tmp_path / "full.gif", batch_index=0, plans=torch.zeros(6, 4, 2))
    cut = render_episode(td, tmp_path / "cut.gif", batch_index=1)
    with Image.open(full) as im:
        assert im.n_frames == 7  # 6 root states + the final next state
    with Image.open(cut) as im:
        assert im.n_frames == 4  # states 0..2 and the terminal state of step 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.gif", "full.gif"]  # no temp left


def test_an_episode_that_ends_early_renders_as_its_rollout_cut_at_its_end(tmp_path):
    """Env 1 ends at step 2 while the rollout goes on: its terminal frame has no decision, so it shows no plan
    made after the end, exactly as a rollout that stops there."""
    torch.manual_seed(1)
    td, plans, forecasts = _rollout(2, 6, [None, 2]), torch.randn(6, 4, 2), torch.randn(6, H, 4, 2)
    early = render_episode(td, tmp_path / "early.gif", batch_index=1, plans=plans, forecasts=forecasts)
    cut = render_episode(td[:, :3], tmp_path / "cut.gif", batch_index=1, plans=plans[:3], forecasts=forecasts[:3])
    assert early.read_bytes() == cut.read_bytes()


def test_gif_frames_are_full_redraws_of_each_frame(tmp_path):
    """render_episode redraws only what moves (blitting over the ticks, labels and title); its GIF is byte-equal to
    one made of full redraws of :func:`draw_frame` on cleared axes, with plans crossing the humans (collision rings,
    the legend over them) and paths leaving the axes."""
    td = _rollout(1, 10, [8])
    torch.manual_seed(0)
    plans = {"safe": torch.randn(10, 6, 2).cumsum(1), "nom": torch.zeros(10, 6, 2)}
    forecasts = {"adv": torch.randn(10, H, 6, 2).cumsum(2)}
    out = render_episode(td, tmp_path / "fast.gif", batch_index=0, plans=plans, forecasts=forecasts, title="case 0")
    frames = episode_frames(td, batch_index=0)
    fig = Figure(figsize=(5.0, 5.0), dpi=80)
    ax = fig.add_subplot()
    images, collided = [], False
    for k in range(len(frames)):
        ax.clear()
        hits = render.draw_frame(ax, frames, k, plans={n: v[k] for n, v in plans.items() if k < 9},
                                 forecasts={n: v[k] for n, v in forecasts.items() if k < 9},
                                 limits=render.scene_limits(frames), title="case 0 - episode: success")
        collided |= any(bool(h.any()) for h in hits.values())
        images.append(Image.fromarray(render.figure_rgb(fig)).convert("RGB"))
    reference = tmp_path / "full.gif"
    images[0].save(reference, format="GIF", save_all=True, append_images=images[1:], duration=250, loop=0)
    assert collided and out.read_bytes() == reference.read_bytes()


def test_crowdnav_rollout_renders_up_to_its_first_end(tmp_path):
    from gtfp.envs.crowd_nav import CrowdNavEnv

    def toward_goal(td):
        d = td["robot", "goal"] - td["robot", "position"]
        td["robot", "action"] = d / d.norm(dim=-1, keepdim=True).clamp_min(1.0)
        return td

    env = CrowdNavEnv(num_envs=2, seed=0, compile_step=False)
    rollout = env.rollout(40, toward_goal, break_when_any_done=False)  # [2, 40], sub-envs auto-reset
    end = rollout["next", "done"][1].reshape(-1).nonzero()[0, 0].item()
    out = render_episode(rollout, tmp_path / "ep.gif", batch_index=1, trail=8, title="toward goal")
    with Image.open(out) as im:
        assert im.n_frames == end + 2


def test_episode_frames_end_at_the_terminal_state():
    td = _rollout(2, 6, [None, 2])
    frames = episode_frames(td, batch_index=1)
    assert frames["episode_step"].reshape(-1).tolist() == [0, 1, 2, 3]
    assert frames["event"].reshape(-1).tolist() == [0, 0, 0, 1]
    torch.testing.assert_close(frames["robot", "position"][-1], td["next", "robot", "position"][1, 2])
    assert len(episode_frames(td[0].exclude("next"))) == 6


def test_bad_inputs_are_named(tmp_path):
    td = _rollout(2, 4, [None, None])
    with pytest.raises(ValueError, match=r"unsupported output suffix '\.png'"):
        render_episode(td, tmp_path / "x.png", batch_index=0)
    with pytest.raises(ValueError, match="batch_index"):
        render_episode(td, tmp_path / "x.gif")
    with pytest.raises(ValueError, match=r"forecasts\['forecast'\]: 3 steps, the rollout has 4"):
        render_episode(td, tmp_path / "x.gif", batch_index=0, forecasts=torch.zeros(3, H, 4, 2))
    with pytest.raises(KeyError, match="humans"):
        render_episode(td.exclude(("humans", "radius")), tmp_path / "x.gif", batch_index=0)
    assert list(tmp_path.iterdir()) == []


def test_mp4_needs_ffmpeg(tmp_path):
    td = _rollout(1, 3, [None])[0]
    if render.animation.writers.is_available("ffmpeg"):
        assert render_episode(td, tmp_path / "x.mp4").stat().st_size > 0
    else:
        with pytest.raises(RuntimeError, match="ffmpeg"):
            render_episode(td, tmp_path / "x.mp4")


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    def half_written(self, fp, *args, **kwargs):
        Path(fp).write_bytes(b"GIF89a")
        raise OSError("disk full")

    monkeypatch.setattr(render.Image.Image, "save", half_written)
    with pytest.raises(OSError, match="disk full"):
        render_episode(_rollout(1, 3, [None])[0], tmp_path / "x.gif")
    assert list(tmp_path.iterdir()) == []


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 4), st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_step_collisions_match_pairwise_distances(n_humans, horizon, seed):
    g = torch.Generator().manual_seed(seed)
    plan = torch.randn(horizon, 2, generator=g)
    humans = plan + torch.randn(n_humans, horizon, 2, generator=g) * 0.6
    mask = torch.rand(n_humans, 1, generator=g) > 0.3
    expected = np.array(
        [[mask[h, 0] and np.hypot(*(plan[t] - humans[h, t]).tolist()) < 0.6 for t in range(horizon)]
         for h in range(n_humans)],
        dtype=bool,
    ).reshape(n_humans, horizon)
    np.testing.assert_array_equal(step_collisions(plan, humans, mask).numpy(), expected)


def test_plot_scene_marks_collisions_in_red():
    ax = Figure().add_subplot()
    plan = torch.stack([torch.linspace(-1.5, 1.5, 4), torch.zeros(4)], -1)  # x = -1.5, -0.5, 0.5, 1.5
    history = torch.tensor([[[0.0, 3.0], [0.0, 2.0]], [[9.0, 9.0], [9.0, 9.0]]])  # [2, 2, 2]
    gt = torch.tensor([[0.0, 2.0]]).expand(2, 4, 2)  # never near the plan
    adv = torch.tensor([[-0.6, 0.1]]).expand(2, 4, 2)  # within 0.6 m of step 1 only ...
    hits = plot_panel(ax, torch.tensor([[-2.0, 0.0]]), {"nom": plan}, history, gt, {"adv": adv},
                      mask=torch.tensor([True, False]), robot_goal=torch.tensor([2.0, 0.0]))
    assert set(hits) == {("nom", "gt"), ("nom", "adv")}
    assert not hits["nom", "gt"].any()
    assert hits["nom", "adv"].tolist() == [[False, True, False, False], [False] * 4]  # ... masked 2nd human
    rings = [c for c in ax.collections if isinstance(c, EllipseCollection) and len(c.get_offsets())
             and (c.get_edgecolor()[:, :3] == (1, 0, 0)).all()]
    assert len(rings) == 1
    np.testing.assert_allclose(rings[0].get_offsets(), [[-0.5, 0.0]])
    assert ax.get_xlim()[0] < -2.0 and ax.get_xlim()[1] > 2.0 and ax.get_ylim()[1] > 3.0
    assert {t.get_text() for t in ax.get_legend().get_texts()} >= {"gt", "adv", "nom", "goal", "collision"}
    pixels = render.figure_rgb(ax.figure)
    assert pixels.shape == (480, 640, 3) and pixels.dtype == np.uint8
    assert ((pixels[..., 0] > 200) & (pixels[..., 1] < 50) & (pixels[..., 2] < 50)).any()  # red drawn


def test_plot_scene_rejects_bad_shapes():
    ax = Figure().add_subplot()
    with pytest.raises(ValueError, match=r"robot_history: expected shape \[Th,2\]"):
        plot_panel(ax, torch.zeros(3))
    with pytest.raises(ValueError, match=r"forecasts\['adv'\]: 1 humans, human_history has 2"):
        plot_panel(ax, torch.zeros(1, 2), None, torch.zeros(2, 1, 2), forecasts={"adv": torch.zeros(1, 3, 2)})
    with pytest.raises(ValueError, match=r"robot_plans\['nom'\] has 2 steps, 'gt' has 3"):
        plot_panel(ax, torch.zeros(1, 2), {"nom": torch.zeros(2, 2)}, torch.zeros(1, 1, 2), torch.zeros(1, 3, 2))
