"""Matplotlib pictures of crowd scenes: one static scene plot, reused for every frame of an episode.

:func:`plot_panel` draws one case (histories, true futures, forecasts, plans, collisions in red)
into an ``Axes``; the paper-style figures and each frame of :func:`render_episode` both come from
it, so a GIF frame and a figure panel look the same. Figures are built on the Agg canvas directly
(no pyplot), so nothing here needs a display or changes the caller's matplotlib backend.

Example:
    >>> import torch
    >>> from matplotlib.figure import Figure
    >>> ax = Figure().add_subplot()
    >>> hist = torch.zeros(1, 3, 2)                      # one human standing at the origin
    >>> plan = torch.stack([torch.linspace(-1, 1, 4), torch.zeros(4)], -1)   # [Tf, 2]
    >>> out = plot_panel(ax, torch.tensor([[-2.0, 0.0]]), {"nom": plan}, hist,
    ...                  forecasts={"mle": torch.zeros(1, 4, 2)})
    >>> out["nom", "mle"].nonzero().tolist()             # plan steps within 0.6 m of the forecast
    [[0, 1], [0, 2]]
"""
from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from matplotlib import animation
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from PIL import Image
from tensordict import TensorDictBase
from torch import Tensor

from gtfp.atomic import atomic_path
from gtfp.envs.outcome import COLLISION, RUNNING, SUCCESS, TIMEOUT
from gtfp.geometry import RADIUS_SUM, step_collisions
from gtfp.keys import HUMANS_FORECAST_LOG_PROB, HUMANS_FORECAST_MODES

__all__ = ["EVENT_NAMES", "draw_frame", "episode_frames", "figure_rgb", "plot_panel", "recorded_modes", "render_episode",
           "scene_limits"]

EVENT_NAMES = {RUNNING: "running", SUCCESS: "success", COLLISION: "collision", TIMEOUT: "timeout"}
ROBOT_COLOR = "gold"
HUMAN_COLOR = "tab:blue"
COLLISION_COLOR = "red"
PLAN_COLORS = ("tab:orange", "tab:green", "tab:cyan", "tab:brown")
FORECAST_COLORS = ("tab:purple", "tab:pink", "tab:olive", "tab:gray")
SUFFIXES = (".gif", ".mp4")

_ROBOT_KEYS = (("robot", "position"), ("robot", "radius"), ("robot", "goal"))
_HUMAN_KEYS = (("humans", "position"), ("humans", "radius"))
_OPTIONAL_KEYS = (("humans", "goal"), ("humans", "mask"), "episode_step", "event")


def _points(x, name: str, shape: str) -> Tensor:
    """``x`` as a float CPU tensor whose dims match the ``shape`` spec (e.g. ``"H,T,2"``)."""
    t = torch.as_tensor(x).detach().to("cpu", torch.float64)
    dims = shape.split(",")
    if t.ndim != len(dims) or (dims[-1] == "2" and t.shape[-1] != 2):
        raise ValueError(f"{name}: expected shape [{shape}], got {list(t.shape)}")
    return t


def _human_points(x, name: str, n_humans: int) -> Tensor:
    t = _points(x, name, "H,Tf,2")
    if t.shape[0] != n_humans:
        raise ValueError(f"{name}: {t.shape[0]} humans, human_history has {n_humans}")
    return t


def _flags(x, name: str, shape: tuple[int, ...]) -> Tensor:
    t = torch.as_tensor(x).to("cpu", torch.bool)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name}: expected shape {list(shape)}, got {list(t.shape)}")
    return t


def _named(x, default: str) -> dict[str, Tensor]:
    """A single tensor becomes ``{default: x}``; a mapping is kept in order."""
    if x is None:
        return {}
    return dict(x) if isinstance(x, Mapping) else {default: x}


def _nan_where(points: Tensor, valid: Tensor) -> np.ndarray:
    """Invalid points become NaN so matplotlib breaks the line there. ``[..., T, 2]``."""
    return torch.where(valid.unsqueeze(-1), points, torch.nan).numpy()


def _circles(ax: Axes, centers: Tensor, radii: Tensor, color: str, **kw) -> None:
    """Circles of true radius (data units) at ``centers [K, 2]``."""
    d = (2 * radii).numpy()
    ax.add_collection(
        EllipseCollection(d, d, np.zeros_like(d), units="xy", offsets=centers.numpy(),
                          offset_transform=ax.transData, facecolors=color, edgecolors="black", **kw)
    )


def plot_panel(
    ax: Axes,
    robot_history,
    robot_plans=None,
    human_history=None,
    human_future=None,
    forecasts=None,
    mask=None,
    *,
    history_mask=None,
    future_mask=None,
    robot_goal=None,
    human_goals=None,
    robot_radius: float = 0.3,
    human_radius=0.3,
    radius_sum: float = RADIUS_SUM,
    limits: tuple[tuple[float, float], tuple[float, float]] | None = None,
    colors: Mapping[str, str] | None = None,
    legend: bool = True,
    title: str | None = None,
    forecast_modes: Mapping[str, tuple] | None = None,
) -> dict[tuple[str, str], Tensor]:
    """Draw one case: agents as circles at their current (last history) position, histories solid,
    the true human future dotted, forecasts and plans dashed, and collisions in red.

    Every plan is checked against every forecast set and against the true future (named ``"gt"``):
    a colliding plan step gets a red ring of radius ``radius_sum / 2`` and the colliding human
    points a red cross.

    Args:
        ax: the axes to draw into.
        robot_history: ``[Th, 2]`` robot positions ending now.
        robot_plans: ``[Tf, 2]`` or a mapping ``name -> [Tf, 2]`` (e.g. ``{"nom": ..., "safe": ...}``).
        human_history: ``[H, Th', 2]``.
        human_future: ``[H, Tf, 2]`` observed futures.
        forecasts: ``[H, Tf, 2]`` or a mapping ``name -> [H, Tf, 2]``.
        mask: ``[H]`` bool, the humans that exist (padding is False).
        history_mask, future_mask: ``[H, Th']`` / ``[H, Tf]`` bool, observed steps.
        robot_goal: ``[2]``; human_goals: ``[H, 2]``.
        robot_radius: float; human_radius: float or ``[H]``.
        limits: ``((xmin, xmax), (ymin, ymax))``; default: every drawn point plus a margin.
        colors: overrides of the colour per plan/forecast name.
        forecast_modes: a K-mode forecaster's modes, ``name -> (modes [H, K, Tf, 2], log_probs [H, K])``,
            drawn thin in the colour of the forecast ``name`` (the most likely mode), each as opaque as it is
            likely; they are not checked for collisions.

    Returns:
        ``{(plan_name, forecast_name): [H, Tf] bool}`` collision masks.
    """
    colors = dict(colors or {})
    robot_history = _points(robot_history, "robot_history", "Th,2")
    plans = {k: _points(v, f"robot_plans[{k!r}]", "Tf,2") for k, v in _named(robot_plans, "plan").items()}
    if human_history is None:
        human_history = torch.zeros(0, 1, 2, dtype=torch.float64)
    human_history = _points(human_history, "human_history", "H,Th,2")
    n_humans = human_history.shape[0]
    mask = torch.ones(n_humans, dtype=torch.bool) if mask is None else _flags(mask, "mask", (n_humans,))
    history_mask = (
        torch.ones(human_history.shape[:2], dtype=torch.bool)
        if history_mask is None
        else _flags(history_mask, "history_mask", tuple(human_history.shape[:2]))
    ) & mask[:, None]
    others, valid = {}, {}
    if human_future is not None:
        others["gt"] = _human_points(human_future, "human_future", n_humans)
        shape = tuple(others["gt"].shape[:2])
        fm = torch.ones(shape, dtype=torch.bool) if future_mask is None else future_mask
        valid["gt"] = _flags(fm, "future_mask", shape) & mask[:, None]
    for k, v in _named(forecasts, "forecast").items():
        if k in others:
            raise ValueError(f"forecasts[{k!r}]: the name 'gt' is reserved for human_future")
        others[k] = _human_points(v, f"forecasts[{k!r}]", n_humans)
        valid[k] = mask[:, None].expand(others[k].shape[:2])
    human_radius = torch.as_tensor(human_radius, dtype=torch.float64).reshape(-1)
    if human_radius.numel() not in (1, n_humans):
        raise ValueError(f"human_radius: expected a float or [{n_humans}], got {list(human_radius.shape)}")
    human_radius = human_radius.expand(n_humans)

    now_r = robot_history[-1]
    now_h = human_history[:, -1]
    present = history_mask[:, -1]
    drawn = [robot_history, human_history[history_mask]]

    ax.add_collection(LineCollection(_nan_where(human_history, history_mask), colors=HUMAN_COLOR, alpha=0.6))
    ax.plot(*robot_history.T.numpy(), color=ROBOT_COLOR, lw=2)
    for i, (name, pts) in enumerate(others.items()):
        path = torch.cat([now_h[:, None], pts], 1)
        ok = torch.cat([present[:, None], valid[name]], 1)
        default = FORECAST_COLORS[(i - ("gt" in others)) % len(FORECAST_COLORS)]
        color = colors.get(name, HUMAN_COLOR if name == "gt" else default)
        style = ":" if name == "gt" else "--"
        ax.add_collection(LineCollection(_nan_where(path, ok), colors=color, linestyles=style))
        ax.plot([], [], color=color, ls=style, label=name)
        drawn.append(pts[valid[name]])
    for name, (modes, log_probs) in (forecast_modes or {}).items():
        modes = _points(modes, f"forecast_modes[{name!r}]", "H,K,Tf,2")
        probs = torch.as_tensor(log_probs).detach().to("cpu", torch.float64).exp()
        if modes.shape[0] != n_humans or probs.shape != modes.shape[:2]:
            raise ValueError(f"forecast_modes[{name!r}]: modes {list(modes.shape)} and log_probs {list(probs.shape)} "
                             f"must be [{n_humans}, K, Tf, 2] and [{n_humans}, K]")
        index = list(others).index(name) if name in others else 0
        color = colors.get(name, FORECAST_COLORS[(index - ("gt" in others)) % len(FORECAST_COLORS)])
        starts = now_h[:, None, None].expand(-1, modes.shape[1], 1, 2)
        shown = present[:, None] & torch.isfinite(modes).flatten(-2).all(-1) & torch.isfinite(probs)  # [H, K]
        paths = torch.cat([starts, modes], 2)[shown]  # [shown, Tf + 1, 2]; NaN: a human the policy did not forecast
        alphas = (0.1 + 0.8 * probs[shown]).clamp(max=1.0).tolist()
        ax.add_collection(LineCollection(paths.numpy(), colors=[(*to_rgb(color), a) for a in alphas], linewidths=0.8,
                                         linestyles="--"))
        drawn.append(modes[shown].reshape(-1, 2))
    for i, (name, plan) in enumerate(plans.items()):
        color = colors.get(name, PLAN_COLORS[i % len(PLAN_COLORS)])
        path = torch.cat([now_r[None], plan]).numpy()
        ax.plot(*path.T, color=color, ls="--", marker=".", ms=4, lw=1.5, label=name)
        drawn.append(plan)
    if robot_goal is not None:
        goal = _points(robot_goal, "robot_goal", "2")
        ax.plot(*goal.numpy(), marker="*", ms=14, color=ROBOT_COLOR, mec="black", ls="", label="goal")
        drawn.append(goal[None])
    if human_goals is not None:
        goals = _points(human_goals, "human_goals", "H,2")
        if goals.shape[0] != n_humans:
            raise ValueError(f"human_goals: {goals.shape[0]} humans, human_history has {n_humans}")
        goals = goals[mask]
        ax.plot(*goals.T.numpy(), marker="x", color=HUMAN_COLOR, ls="", alpha=0.6)
        drawn.append(goals)

    _circles(ax, now_h[present], human_radius[present], HUMAN_COLOR, alpha=0.5, zorder=3)
    _circles(ax, now_r[None], torch.tensor([float(robot_radius)]), ROBOT_COLOR, zorder=4)

    collisions = {}
    for plan_name, plan in plans.items():
        for name, pts in others.items():
            if pts.shape[1] != plan.shape[0]:
                raise ValueError(f"robot_plans[{plan_name!r}] has {plan.shape[0]} steps, "
                                 f"{name!r} has {pts.shape[1]}; they must match to check collisions")
            hit = step_collisions(plan, pts, valid[name], radius_sum)
            collisions[plan_name, name] = hit
            ring = plan[hit.any(0)].numpy()
            d = np.full(len(ring), radius_sum)
            ax.add_collection(EllipseCollection(d, d, np.zeros_like(d), units="xy", offsets=ring,
                                                offset_transform=ax.transData, facecolors="none",
                                                edgecolors=COLLISION_COLOR, linewidths=1.5, zorder=5))
            ax.plot(*pts[hit].T.numpy(), marker="x", color=COLLISION_COLOR, ls="", zorder=5)
    if collisions:
        ax.plot([], [], marker="o", mfc="none", color=COLLISION_COLOR, ls="", label="collision")

    if limits is None:
        pts = torch.cat(drawn)
        pts = pts[pts.isfinite().all(-1)]
        margin = max(float(robot_radius), float(human_radius.max()) if n_humans else 0.0) + 0.5
        limits = ((pts[:, 0].min().item() - margin, pts[:, 0].max().item() + margin),
                  (pts[:, 1].min().item() - margin, pts[:, 1].max().item() + margin))
    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title is not None:
        ax.set_title(title)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize="small")
    return collisions


def episode_frames(rollout: TensorDictBase, batch_index: int | None = None) -> TensorDictBase:
    """The states of one episode, ``[F]``, from a rollout ``[T]`` or ``[N, T]``.

    The frames are the root states up to the first done step ``d`` followed by that step's
    ``"next"`` state (``F = d + 2``), so the terminal state is shown even when a sub-env was reset
    afterwards; without a ``"next"`` entry the ``T`` root states are the frames.
    """
    if rollout.batch_dims == 2:
        if batch_index is None:
            raise ValueError(f"rollout has batch {list(rollout.batch_size)} ([N, T]); pass batch_index")
        if not -rollout.shape[0] <= batch_index < rollout.shape[0]:
            raise IndexError(f"batch_index {batch_index} out of range for {rollout.shape[0]} envs")
        rollout = rollout[batch_index]
    elif rollout.batch_dims != 1:
        raise ValueError(f"rollout must have batch [T] or [N, T], got {list(rollout.batch_size)}")
    elif batch_index is not None:
        raise ValueError(f"rollout has batch {list(rollout.batch_size)} ([T]); batch_index must be None")
    keys = rollout.keys(include_nested=True)
    missing = [k for k in _ROBOT_KEYS + _HUMAN_KEYS if k not in keys]
    if missing:
        raise KeyError(f"rollout lacks {missing}")
    wanted = [k for k in _ROBOT_KEYS + _HUMAN_KEYS + _OPTIONAL_KEYS if k in keys]
    if ("next", "robot", "position") not in keys:
        return rollout.select(*wanted)
    done = rollout.get(("next", "done"), torch.zeros(rollout.shape[0], 1, dtype=torch.bool)).reshape(-1)
    end = int(done.to(torch.int64).argmax()) if done.any() else rollout.shape[0] - 1
    nxt = rollout.get("next")
    return torch.cat([rollout[: end + 1].select(*wanted), nxt[end : end + 1].select(*wanted)])


def scene_limits(frames: TensorDictBase, margin: float = 0.5) -> tuple[tuple[float, float], ...]:
    """Square axis limits covering every agent and goal of ``frames [F]`` (radius + ``margin`` padded); with
    ``("humans", "mask")`` ``[F, H]``, only the humans present."""
    humans = frames["humans", "position"]
    if ("humans", "mask") in frames.keys(include_nested=True):
        humans = humans[frames["humans", "mask"]]
    pts = [frames["robot", "position"].reshape(-1, 2), frames["robot", "goal"].reshape(-1, 2), humans.reshape(-1, 2)]
    if ("humans", "goal") in frames.keys(include_nested=True):
        pts.append(frames["humans", "goal"].reshape(-1, 2))
    pts = torch.cat(pts).double()
    pad = max(frames["robot", "radius"].max().item(),
              frames["humans", "radius"].max().item() if frames["humans", "radius"].numel() else 0.0) + margin
    lo, hi = pts.min(0).values - pad, pts.max(0).values + pad
    center, half = (lo + hi) / 2, (hi - lo).max().item() / 2
    return tuple((c - half, c + half) for c in center.tolist())


def draw_frame(
    ax: Axes,
    frames: TensorDictBase,
    index: int,
    *,
    forecasts=None,
    plans=None,
    time_step: float = 0.25,
    trail: int | None = None,
    radius_sum: float = RADIUS_SUM,
    limits=None,
    title: str | None = None,
    forecast_modes: Mapping[str, tuple] | None = None,
) -> dict[tuple[str, str], Tensor]:
    """Draw frame ``index`` of ``frames [F]`` (from :func:`episode_frames`) with :func:`plot_panel`.

    Trails are the last ``trail`` positions (all when None). ``forecasts`` (``name -> [H, Tf, 2]``),
    a K-mode forecaster's ``forecast_modes`` (``name -> (modes [H, K, Tf, 2], log_probs [H, K])``, as
    :func:`plot_panel` draws them) and ``plans`` (``name -> [Tf, 2]``) are the ones made at this frame; when plans are given the
    true human future (the next ``Tf`` frames, masked past the end) is drawn and checked too. With
    ``("humans", "mask")`` ``[F, H]`` (humans who come and go, as replayed pedestrians), a human is drawn
    only on the frames where it is present.
    """
    start = 0 if trail is None else max(0, index + 1 - trail)
    keys = frames.keys(include_nested=True)
    robot = frames["robot", "position"].double()
    humans = frames["humans", "position"].double().transpose(0, 1)  # [H, F, 2]
    present = (frames["humans", "mask"].transpose(0, 1) if ("humans", "mask") in keys
               else torch.ones(humans.shape[:2], dtype=torch.bool))  # [H, F]
    plans, forecasts = _named(plans, "plan"), _named(forecasts, "forecast")
    future = future_mask = None
    if plans:
        horizon = next(iter(plans.values())).shape[-2]
        steps = torch.arange(index + 1, index + 1 + horizon)
        future = humans[:, steps.clamp(max=humans.shape[1] - 1)]
        future_mask = (steps < humans.shape[1]) & present[:, steps.clamp(max=humans.shape[1] - 1)]
    step = int(frames["episode_step"][index].item()) if "episode_step" in keys else index
    event = int(frames["event"][index].item()) if "event" in keys else RUNNING
    label = f"step {step}   t = {step * time_step:.2f} s"
    if event != RUNNING:
        label += f"   {EVENT_NAMES.get(event, event)}"
    color = {SUCCESS: "tab:green", COLLISION: COLLISION_COLOR}.get(event, "black")
    ax.text(0.02, 0.98, label, transform=ax.transAxes, va="top", fontsize="small", color=color, zorder=6)
    return plot_panel(
        ax,
        robot[start : index + 1],
        plans,
        humans[:, start : index + 1],
        future,
        forecasts,
        history_mask=present[:, start : index + 1],
        future_mask=future_mask,
        robot_goal=frames["robot", "goal"][index],
        human_goals=frames["humans", "goal"][index] if ("humans", "goal") in keys else None,
        robot_radius=frames["robot", "radius"][index].item(),
        human_radius=frames["humans", "radius"][index].reshape(-1),
        radius_sum=radius_sum,
        limits=limits if limits is not None else scene_limits(frames),
        title=title,
        forecast_modes=forecast_modes,
    )


def figure_rgb(fig: Figure) -> np.ndarray:
    """Render ``fig`` on an Agg canvas and return its pixels, ``[height, width, 3]`` uint8."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _per_step(x, name: str, default: str, steps: int, frames: int, shape: str) -> dict[str, Tensor]:
    """Check ``name -> [T, *shape]`` against the rollout length and keep the first ``frames``."""
    out = {}
    for k, v in _named(x, default).items():
        v = _points(v, f"{name}[{k!r}]", "T," + shape)
        if v.shape[0] != steps:
            raise ValueError(f"{name}[{k!r}]: {v.shape[0]} steps, the rollout has {steps}")
        out[k] = v[:frames]
    return out


def recorded_modes(rollout: TensorDictBase, name: str, batch_index: int = 0) -> dict[str, tuple[Tensor, Tensor]]:
    """``{name: (modes [T, H, K, Tf, 2], log_probs [T, H, K])}`` of env ``batch_index`` of a recorded ``[N, T]``
    rollout whose policy had a K-mode forecaster (what :func:`render_episode`'s ``forecast_modes`` takes); ``{}``
    for a unimodal one."""
    if HUMANS_FORECAST_MODES not in rollout.keys(include_nested=True):
        return {}
    return {name: (rollout.get(HUMANS_FORECAST_MODES)[batch_index], rollout.get(HUMANS_FORECAST_LOG_PROB)[batch_index])}


def _moving(ax: Axes) -> list:
    """What :func:`plot_panel` and :func:`draw_frame` add to ``ax``: everything a frame redraws."""
    legend = [] if ax.get_legend() is None else [ax.get_legend()]
    return [*ax.lines, *ax.collections, *ax.texts, *legend]


def _background(canvas: FigureCanvasAgg, ax: Axes):
    """The figure without the frame's artists and the spines (drawn over them in z-order): ticks, labels, title."""
    hidden = [*_moving(ax), *ax.spines.values()]
    for artist in hidden:
        artist.set_visible(False)
    canvas.draw()
    for artist in hidden:
        artist.set_visible(True)
    return canvas.copy_from_bbox(canvas.figure.bbox)


def _blit(canvas: FigureCanvasAgg, ax: Axes, background) -> np.ndarray:
    """The frame's pixels ``[height, width, 4]``: ``background`` and the frame's artists drawn over it in the order
    ``Axes.draw`` draws them (a stable sort by z-order), so equal to a full redraw at a fraction of its cost (the
    ticks, labels and title, most of a redraw, stay as they are). A view of the canvas buffer."""
    drawn = {id(a) for a in (*_moving(ax), *ax.spines.values())}
    canvas.restore_region(background)
    renderer = canvas.get_renderer()
    for artist in sorted((a for a in ax.get_children() if id(a) in drawn), key=lambda a: a.zorder):
        artist.draw(renderer)
    return np.asarray(canvas.buffer_rgba())


def render_episode(
    rollout: TensorDictBase,
    path: str | os.PathLike,
    *,
    batch_index: int | None = None,
    forecasts=None,
    plans=None,
    time_step: float = 0.25,
    fps: float | None = None,
    trail: int | None = None,
    radius_sum: float = RADIUS_SUM,
    limits=None,
    figsize: tuple[float, float] = (5.0, 5.0),
    dpi: int = 80,
    title: str | None = None,
    forecast_modes: Mapping[str, tuple] | None = None,
) -> Path:
    """Write one episode of ``rollout`` to ``path`` (``.gif`` via Pillow, ``.mp4`` via ffmpeg).

    Args:
        rollout: ``[T]`` or ``[N, T]`` (then ``batch_index`` picks the env) with the CrowdNav keys.
        forecasts: ``[T, H, Tf, 2]`` or ``name -> [T, H, Tf, 2]``, made at each step.
        forecast_modes: a K-mode forecaster's, ``name -> (modes [T, H, K, Tf, 2], log_probs [T, H, K])``, made at
            each step; each mode drawn as opaque as it is likely (:func:`plot_panel`).
        plans: ``[T, Tf, 2]`` or ``name -> [T, Tf, 2]``, made at each step.
        time_step: seconds per env step, for the clock; ``fps`` defaults to real time.
        trail: how many past positions to draw (all when None).
        limits: fixed axis limits; default :func:`scene_limits` of the episode.

    Returns the path. The file is written to a temporary sibling and renamed, so a reader never
    sees a partial animation.
    """
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"{path}: unsupported output suffix {path.suffix!r}; use one of {SUFFIXES}")
    fps = 1.0 / time_step if fps is None else fps
    if path.suffix.lower() == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise RuntimeError(f"{path}: writing .mp4 needs ffmpeg on PATH; install it or write a .gif")
        writer = animation.FFMpegWriter(fps=fps)
    frames = episode_frames(rollout, batch_index)
    steps = rollout.shape[-1]
    # the decisions: one per root state shown (none at the terminal "next" state, though the rollout may go on)
    decided = len(frames) - (("next", "robot", "position") in rollout.keys(include_nested=True))
    n_humans = frames["humans", "position"].shape[-2]
    forecasts = _per_step(forecasts, "forecasts", "forecast", steps, decided, "H,Tf,2")
    plans = _per_step(plans, "plans", "plan", steps, decided, "Tf,2")
    for k, v in forecasts.items():
        if v.shape[1] != n_humans:
            raise ValueError(f"forecasts[{k!r}]: {v.shape[1]} humans, the rollout has {n_humans}")
    modes = {}
    for k, (m, lp) in (forecast_modes or {}).items():
        m = _per_step(m, "forecast_modes", k, steps, decided, "H,K,Tf,2")[k]
        lp = torch.as_tensor(lp)
        if m.shape[1] != n_humans or lp.shape[0] != steps:
            raise ValueError(f"forecast_modes[{k!r}]: modes {list(m.shape)} and log_probs {list(lp.shape)} must be "
                             f"[{steps}, {n_humans}, K, Tf, 2] and [{steps}, {n_humans}, K]")
        modes[k] = (m, lp[:decided])
    limits = scene_limits(frames) if limits is None else limits
    outcome = EVENT_NAMES.get(int(frames["event"][-1].item()), "?") if "event" in frames.keys() else None
    heading = " - ".join(s for s in (title, outcome and f"episode: {outcome}") if s) or None

    fig = Figure(figsize=figsize, dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    gif = path.suffix.lower() == ".gif"
    images, background = [], None
    with atomic_path(path) as tmp:
        if not gif:
            writer.setup(fig, tmp, dpi)
        try:
            for k in range(len(frames)):
                for artist in _moving(ax):
                    artist.remove()
                draw_frame(
                    ax, frames, k,
                    forecasts={n: v[k] for n, v in forecasts.items() if k < len(v)},
                    plans={n: v[k] for n, v in plans.items() if k < len(v)},
                    time_step=time_step, trail=trail, radius_sum=radius_sum, limits=limits, title=heading,
                    forecast_modes={n: (m[k], lp[k]) for n, (m, lp) in modes.items() if k < len(m)},
                )
                if gif:
                    background = _background(canvas, ax) if background is None else background
                    images.append(Image.fromarray(_blit(canvas, ax, background)).convert("RGB"))
                else:
                    writer.grab_frame()
        except BaseException:
            if not gif:
                with contextlib.suppress(Exception):
                    writer.finish()  # releases an ffmpeg pipe; the first error is the one to report
            raise
        if gif:  # what matplotlib's PillowWriter writes, from the blitted frames
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps),
                           loop=0)
        else:
            writer.finish()
    return path
