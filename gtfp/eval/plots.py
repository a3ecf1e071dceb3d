"""The paper's figures from evaluation results: Fig. 3 (cost and collision bars) and Fig. 4-6 (panels of test windows).

Figures are drawn on the Agg canvas directly (no pyplot, no display) and written atomically.
Panels are drawn with :func:`gtfp.envs.render.plot_panel`, so collisions are red rings as in the
GIFs; :func:`select_panels` picks the windows that illustrate each observation of the paper from
the per-window output of :func:`gtfp.eval.open_loop.evaluate_open_loop`.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from tensordict import TensorDictBase
from torch import Tensor

from gtfp.atomic import atomic_path
from gtfp.envs.outcome import COLLISION, SUCCESS
from gtfp.envs.render import plot_panel
from gtfp.eval.claims import CLAIMS, claim_values, verdict
from gtfp.model_ids import FORECASTERS, FORECASTS, PLANNERS, PLANS, RISK_PLANNERS
from gtfp.keys import (
    HUMANS_FUTURE,
    HUMANS_FUTURE_MASK,
    HUMANS_HISTORY,
    HUMANS_HISTORY_MASK,
    ROBOT_FUTURE,
    ROBOT_GOAL,
    ROBOT_HISTORY,
)

__all__ = ["PANEL_KINDS", "pick_contrast_case", "plot_matrix", "plot_rounds", "plot_panels", "plot_selection", "plot_tradeoff", "save_figure",
           "panel_title", "select_panels"]

FORECAST_COLORS = {"gt": "tab:blue", "mle": "tab:purple", "adv": "tab:pink"}
PLAN_COLORS = {"demo": "tab:gray", "nom": "tab:orange", "cost": "tab:brown", "safe": "tab:green",
               "risk_mean": "tab:purple", "risk_cvar": "tab:pink", "risk_max": "tab:olive"}
PLAN_LABELS = {"demo": "Demonstration", **{p.short: p.label for p in (*PLANNERS, *RISK_PLANNERS)}}
FORECAST_LABELS = {"gt": "ground truth", **{f.short: f.label for f in FORECASTERS}}

PANEL_KINDS = {
    "o1": dict(plans=("nom",), forecasts=("mle", "adv"), gt=False,
               picked="windows where the Nom plan collides with the adversarial forecasts but neither with the MLE "
                      "forecasts nor with the true futures, ranked by C(nom, adv) - C(nom, mle)"),
    "o2": dict(plans=("nom", "safe"), forecasts=("adv",), gt=False,
               picked="windows where the Nom plan collides with the adversarial forecasts and the Safe plan does "
                      "not, neither colliding with the true futures, ranked by C(nom, adv) - C(safe, adv)"),
    "o3": dict(plans=("demo", "safe"), forecasts=("adv",), gt=True,
               picked="windows where the Safe plan is collision-free against the true futures, ranked by how far "
                      "the adversarial forecasts and the Safe plan deviate from what happened"),
}
"""What each panel figure shows (paper Fig. 4, 5, 6): plans, forecast sets, whether the true future is drawn,
and how its windows were picked (:func:`select_panels`; when too few meet the condition, the best-ranked
others fill in, one window per episode)."""


def _claim_text(name: str, values: Mapping[str, float | None]) -> str:
    value, claim = values[name], CLAIMS[name]
    if value is None:
        return f"{name} undefined"
    return (f"{name} {value:.3f} ({verdict([value], claim)['verdict']}: {'>' if claim.side == 'above' else '<'} "
            f"{claim.threshold:g})")


PANEL_CLAIMS = {"o1": ("o1_nom_regret", "o1_game_regret", "o1_cost"), "o2": ("o2_cost_gt", "o2_collisions_gt"),
                "o3": ("o3_forecaster_ade", "o3_planner_ade")}
"""The claims (:data:`gtfp.eval.claims.CLAIMS`) a panel figure's title states, as the report does."""


def panel_title(kind: str, result) -> str:
    """The title of a panel figure: its observation's claims as measured on the whole test set, the values
    and verdicts of ``results.md`` (:func:`gtfp.eval.claims.claim_values` of one seed).

    ``result`` is the :class:`~gtfp.eval.open_loop.OpenLoopResult` of the same windows.
    """
    values = claim_values(result.cost, result.collision_rate, result.ade)
    return f"{kind.upper()}: " + "; ".join(_claim_text(name, values) for name in PANEL_CLAIMS[kind])


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix) atomically."""
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
    return Path(path)


def _grid(values: Mapping[str, Mapping[str, float]], name: str) -> np.ndarray:
    """``values[plan][forecast]`` as a ``[plans, forecasts]`` array in :data:`PLANS` x :data:`FORECASTS` order."""
    try:
        return np.array([[float(values[p][f]) for f in FORECASTS] for p in PLANS])
    except KeyError as err:
        raise KeyError(f"{name}: missing entry {err}; need every plan {PLANS} x forecast {FORECASTS}") from None


def plot_matrix(
    cost: Mapping[str, Mapping[str, float]],
    collision_rate: Mapping[str, Mapping[str, float]],
    path: str | os.PathLike,
    *,
    cost_ci: Mapping[str, Mapping[str, float]] | None = None,
    collision_ci: Mapping[str, Mapping[str, float]] | None = None,
    title: str | None = None,
) -> Path:
    """Fig. 3: CHOMP cost (left) and collision rate (right) per plan, one bar per forecast set.

    ``cost[plan][forecast]`` and ``collision_rate[plan][forecast]`` as in ``results.json``; the
    optional ``*_ci`` trees of the same shape (95 % half-widths) become error bars.
    """
    fig = Figure(figsize=(9.0, 3.4))
    width = 0.8 / len(FORECASTS)
    x = np.arange(len(PLANS))
    panels = (("CHOMP cost", cost, cost_ci), ("collision rate", collision_rate, collision_ci))
    for k, (label, values, ci) in enumerate(panels):
        ax = fig.add_subplot(1, 2, k + 1)
        grid = _grid(values, label)
        err = None if ci is None else np.nan_to_num(_grid(ci, label + " ci"))
        for j, forecast in enumerate(FORECASTS):
            ax.bar(x + (j - (len(FORECASTS) - 1) / 2) * width, grid[:, j], width,
                   yerr=None if err is None else err[:, j], capsize=3,
                   color=FORECAST_COLORS[forecast], label=f"vs {FORECAST_LABELS[forecast]}")
        ax.set_xticks(x, [PLAN_LABELS[p] for p in PLANS])
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
        if k == 0:
            ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(0.0, -0.16), ncol=len(FORECASTS))
    if title is not None:
        fig.suptitle(title)
    return save_figure(fig, path)


def select_panels(per_window: TensorDictBase, kind: str, count: int, *, episode: Tensor | None = None,
                  eligible: Tensor | None = None) -> Tensor:
    """Indices of ``count`` windows that best illustrate observation ``kind`` (see :data:`PANEL_KINDS`).

    * ``"o1"``: the Nom plan collides with the adversarial forecasts but neither with the MLE ones
      nor with what happened (a counterfactual hazard), ranked by ``C(nom, adv) - C(nom, mle)``;
    * ``"o2"``: the Nom plan collides with the adversarial forecasts but not with what happened,
      and the Safe plan does not, ranked by ``C(nom, adv) - C(safe, adv)``;
    * ``"o3"``: the Safe plan is collision-free against the true futures, ranked by how far the
      adversarial forecasts and the Safe plan deviate from what happened.

    Windows meeting the condition (and ``eligible [W]``, e.g. a fully observed history) come first;
    when too few do, the best-ranked others fill in. With ``episode [W]`` at most one window per
    episode is picked, so the panels differ.
    """
    if kind not in PANEL_KINDS:
        raise ValueError(f"select_panels: kind must be one of {sorted(PANEL_KINDS)}, got {kind!r}")
    cost = lambda p, f: per_window.get(("cost", p, f))  # noqa: E731
    hit = lambda p, f: per_window.get(("collision", p, f))  # noqa: E731
    if kind == "o1":
        keep = hit("nom", "adv") & ~hit("nom", "mle") & ~hit("nom", "gt")
        score = cost("nom", "adv") - cost("nom", "mle")
    elif kind == "o2":
        keep = hit("nom", "adv") & ~hit("safe", "adv") & ~hit("nom", "gt")
        score = cost("nom", "adv") - cost("safe", "adv")
    else:
        keep = ~hit("safe", "gt")
        score = per_window.get(("ade", "adv_forecaster")) + per_window.get(("ade", "safe_planner"))
    if eligible is not None:
        keep = keep & eligible
    score = score.double()
    rank = torch.where(keep, score + (score.abs().max() * 2 + 1), score)
    order = rank.argsort(descending=True)
    if episode is not None:
        sorted_episode = episode[order]
        _, inverse = torch.unique(sorted_episode, return_inverse=True)
        first = torch.full((int(inverse.max()) + 1,), len(order), dtype=torch.long)
        first.scatter_reduce_(0, inverse, torch.arange(len(order)), reduce="amin")
        order = order[first.sort().values]
    return order[:count]


def plot_panels(
    windows: TensorDictBase,
    per_window: TensorDictBase,
    indices: Sequence[int] | Tensor,
    path: str | os.PathLike,
    kind: str,
    *,
    result=None,
    radius_sum: float = 0.6,
) -> Path:
    """One panel per window of ``indices``: what :data:`PANEL_KINDS` ``[kind]`` lists, collisions in red.

    A K-mode run's panels draw every mode of each forecast thin, as opaque as it is likely. The title states the
    observation as measured by ``result`` (the test set's
    :class:`~gtfp.eval.open_loop.OpenLoopResult`), and nothing when it is not given; the caption
    says how the windows were picked.
    """
    if kind not in PANEL_KINDS:
        raise ValueError(f"plot_panels: kind must be one of {sorted(PANEL_KINDS)}, got {kind!r}")
    spec = PANEL_KINDS[kind]
    colors = {**{PLAN_LABELS[n]: c for n, c in PLAN_COLORS.items()},
              **{FORECAST_LABELS[n]: c for n, c in FORECAST_COLORS.items() if n != "gt"}}
    indices = [int(i) for i in indices]
    if not indices:
        raise ValueError("plot_panels: no windows to draw")
    cols = min(3, len(indices))
    rows = math.ceil(len(indices) / cols)
    fig = Figure(figsize=(4.2 * cols, 4.2 * rows))
    for k, i in enumerate(indices):
        w, p = windows[i], per_window[i]
        plans = {PLAN_LABELS[n]: (w.get(ROBOT_FUTURE) if n == "demo" else p.get(("plan", n))) for n in spec["plans"]}
        forecasts = {FORECAST_LABELS[n]: p.get(("forecast", n)) for n in spec["forecasts"]}
        modes = {FORECAST_LABELS[n]: (p.get(("modes", n)), p.get(("mode_log_prob", n))) for n in spec["forecasts"]
                 if ("modes", n) in p.keys(include_nested=True)}
        ax = fig.add_subplot(rows, cols, k + 1)
        plot_panel(ax, w.get(ROBOT_HISTORY), plans, w.get(HUMANS_HISTORY),
                   w.get(HUMANS_FUTURE) if spec["gt"] else None, forecasts,
                   history_mask=w.get(HUMANS_HISTORY_MASK),
                   future_mask=w.get(HUMANS_FUTURE_MASK) if spec["gt"] else None,
                   robot_goal=w.get(ROBOT_GOAL), radius_sum=radius_sum, legend=False, title=f"window {i}",
                   colors=colors, forecast_modes=modes)
    handles = {}
    for ax in fig.axes:  # one legend for the figure, with every entry any panel drew
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    fig.legend(list(handles.values()), list(handles), loc="upper center", bbox_to_anchor=(0.5, 0.0),
               ncol=len(handles), fontsize="small")
    fig.text(0.5, -0.06, f"Picked: {spec['picked']}.", ha="center", va="top", fontsize="x-small", wrap=True)
    if result is not None:
        fig.suptitle(panel_title(kind, result), fontsize="medium")
    return save_figure(fig, path)


def pick_contrast_case(event_a: Tensor, event_b: Tensor) -> int:
    """A closed-loop case where policy A collides and policy B succeeds (e.g. Nom vs Safe), else
    where B succeeds, else case 0: the episode worth animating. ``event_* [E]`` CrowdNav event codes."""
    for candidates in ((event_a == COLLISION) & (event_b == SUCCESS), event_b == SUCCESS):
        if bool(candidates.any()):
            return int(candidates.nonzero()[0, 0])
    return 0


def plot_rounds(records: Mapping[str, Mapping[str, Mapping[str, float]]], path: str | os.PathLike, *,
                selected: Mapping[str, int] | None = None, title: str | None = None) -> Path:
    """Val closed-loop collision and success rate per on-policy round, one line per policy.

    ``records[name][round]`` are the round's val metrics (round ``"0"``: the offline model), as
    ``results.json`` keeps them under ``online[name]["val_rounds"]``; ``selected[name]`` is marked.
    """
    fig = Figure(figsize=(8.0, 3.2))
    colors = {str(p): PLAN_COLORS[p.short] for p in (*PLANNERS, *RISK_PLANNERS)}
    for k, (metric, label) in enumerate((("collision_rate", "val collision rate"), ("success_rate", "val success rate"))):
        ax = fig.add_subplot(1, 2, k + 1)
        for name, rounds in records.items():
            x = sorted(int(r) for r in rounds)
            y = [rounds[str(r)][metric] for r in x]
            ax.plot(x, y, marker="o", label=name.replace("_", " "), color=colors.get(name))
            if selected is not None and name in selected:
                ax.plot([selected[name]], [rounds[str(selected[name])][metric]], marker="*", ms=14, ls="",
                        color=colors.get(name), mec="black")
        ax.set_xlabel("on-policy round (0: offline)")
        ax.set_ylabel(label)
        ax.set_xticks(sorted({int(r) for rounds in records.values() for r in rounds}))
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize="small")
    if title is not None:
        fig.suptitle(title + ("; star: the round selected" if selected else ""))
    fig.tight_layout()
    return save_figure(fig, path)


MARGIN_MARKERS = ("s", "^", "D", "v", "P", "X")
"""Markers of the refined points, one per refiner margin in sweep order (raw points are circles)."""


def plot_tradeoff(points: Sequence[Mapping], sets: Sequence[str], path: str | os.PathLike, *,
                  title: str | None = None) -> Path:
    """Collision rate against nav time, one panel per case set: a point per (planner, lambda, margin) of
    :func:`gtfp.pipeline.tradeoff.tradeoff_points` with its 95 % intervals on both axes, the points of one
    planner and margin joined in lambda order, each labelled with its lambda; colour = planner, marker = margin."""
    margins = sorted({p["margin"] for p in points if p["margin"] is not None})
    fig = Figure(figsize=(4.6 * len(sets), 4.2))
    for k, case_set in enumerate(sets):
        ax = fig.add_subplot(1, len(sets), k + 1)
        for planner in PLANNERS:
            for margin in (None, *margins):
                line = sorted((p for p in points if p["planner"] == str(planner) and p["margin"] == margin),
                              key=lambda p: p["lambda"])
                if not line:
                    continue
                x = [p[case_set]["nav_time"]["mean"] for p in line]
                y = [p[case_set]["collision_rate"]["mean"] for p in line]
                xerr = [p[case_set]["nav_time"]["ci95"] or 0.0 for p in line]
                yerr = [p[case_set]["collision_rate"]["ci95"] or 0.0 for p in line]
                marker = "o" if margin is None else MARGIN_MARKERS[margins.index(margin) % len(MARGIN_MARKERS)]
                label = f"{planner.label}, " + ("raw" if margin is None else f"margin {margin:g} m")
                ax.errorbar(x, y, xerr=xerr, yerr=yerr, color=PLAN_COLORS[planner.short], marker=marker, ms=5,
                            lw=1, capsize=2, alpha=0.85, label=label if k == 0 else None)
                for p, xi, yi in zip(line, x, y):
                    ax.annotate(f"{p['lambda']:g}", (xi, yi), fontsize=6, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel("nav time of successful episodes (s)")
        ax.set_ylabel("collision rate")
        ax.set_title(case_set.replace("_", " "))
        ax.grid(alpha=0.3)
    fig.legend(fontsize="x-small", loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=max(1, len(margins) + 1))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_selection(choice: Mapping[str, Mapping], path: str | os.PathLike, *, title: str | None = None) -> Path:
    """Inner ADE of each candidate per held-out scene (:func:`gtfp.pipeline.eth_ucy_selection.choose`) as
    grouped bars with their 95 % intervals over seeds, constant velocity as a black tick, the chosen bar
    outlined: a candidate's margin over constant velocity and over the others, scene by scene."""
    scenes = list(choice)
    names = list(next(iter(choice.values()))["candidates"])
    width = 0.8 / len(names)
    fig = Figure(figsize=(max(5.0, 1.2 * len(scenes) * max(1, len(names)) ** 0.5 + 2), 4.2))
    ax = fig.add_subplot(1, 1, 1)
    for j, name in enumerate(names):
        x = [i - 0.4 + width * (j + 0.5) for i in range(len(scenes))]
        rows = [choice[t]["candidates"][name] for t in scenes]
        bars = ax.bar(x, [r["ade"] for r in rows], width, yerr=[r.get("ade_ci95", 0.0) for r in rows], capsize=2,
                      label=name, alpha=0.85)
        for bar, t in zip(bars, scenes):
            if choice[t]["chosen"] == name:
                bar.set_edgecolor("black")
                bar.set_linewidth(1.6)
    for i, t in enumerate(scenes):
        ax.hlines(choice[t]["constant_velocity"]["ade"], i - 0.42, i + 0.42, color="black", lw=1.5,
                  label="constant velocity" if i == 0 else None)
    ax.set_xticks(range(len(scenes)), [f"{t} held out" for t in scenes])
    ax.set_ylabel("inner ADE (m), mean over the four other scenes")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize="x-small", loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=min(3, len(names) + 1))
    if title:
        ax.set_title(title, fontsize="medium")
    fig.tight_layout()
    return save_figure(fig, path)
