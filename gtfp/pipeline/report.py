"""The results report of a game pipeline: ``results.json``, ``results.md`` and the plots, on disk and in the logger.

:func:`seed_summary` turns per-seed results into one tree (mean and 95 % interval at every number
when there are several seeds); :func:`write_report` is the one writer both pipelines use: it stores
the report's file paths relative to the run folder, writes ``results.json`` and ``results.md``
atomically and logs the tables, figures and animations to the evaluation's logger run. The
Markdown of each benchmark comes from :func:`crowdnav_markdown` and :func:`eth_ucy_markdown`.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from gtfp.atomic import save_json_atomic, save_text_atomic
from gtfp.eval.attribution import PAIRED_CLAIMS, paired_claims
from gtfp.eval.claims import CLAIMS, claim_values, claims_block
from gtfp.eval.stats import binomial_ci, summarize
from gtfp.model_ids import FORECASTS, MODELS, ModelId
from gtfp.loggers import LoggerSection, close_logger, log_media, make_logger, run_group, summary_scalars
from gtfp.pipeline.run_folder import CASES_KEY, relative_to

__all__ = ["BEST_OF_20_ANCHORS", "CROWDNAV_PAPER_ERRORS", "ETH_UCY_PAPER_ERRORS", "claims_markdown", "crowdnav_claims", "crowdnav_markdown",
           "eth_ucy_claims", "eth_ucy_markdown", "fmt", "means", "paired_markdown", "rate_cell", "replay_markdown",
           "report_tables", "seed_summary", "write_report", "SCALAR_FIELDS"]

CROWDNAV_PAPER_ERRORS = {"mle_forecaster": (0.268, 0.371), "adv_forecaster": (0.274, 0.383),
                         "nom_planner": (0.184, 0.268), "safe_planner": (0.193, 0.283)}
"""The paper's CrowdNav ADE / FDE (Table I), shown next to ours."""
ETH_UCY_PAPER_ERRORS = {"mle_forecaster": (0.387, 0.947), "adv_forecaster": (0.405, 0.950),
                        "nom_planner": (0.387, 0.947), "safe_planner": (0.391, 0.956)}
"""The paper's ETH-UCY ADE / FDE (Table I, scene average), shown next to ours."""
BEST_OF_20_ANCHORS = {"Social-GAN": (0.58, 1.18), "Trajectron++ (with its known future leak)": (0.19, 0.41),
                      "AgentFormer": (0.23, 0.39)}
"""Published ETH-UCY minADE_20 / minFDE_20 (mean over the five scenes), beside a 20-mode run's."""


def _without_cases(entry: Mapping[str, Any]) -> dict[str, Any]:
    """A seed entry without its per-case outcomes (:data:`~gtfp.pipeline.run_folder.CASES_KEY`), its ablations' too."""
    out = {k: v for k, v in entry.items() if k != CASES_KEY}
    if "ablations" in out:
        out["ablations"] = {name: _without_cases(e) for name, e in out["ablations"].items()}
    return out


def seed_summary(per_seed: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One seed's results as they are, several seeds' as ``{mean, ci95, std, n, values}`` at every number; the
    per-case outcomes stay in each seed's own results (the paired claims read them there)."""
    per_seed = [_without_cases(seed) for seed in per_seed]
    return per_seed[0] if len(per_seed) == 1 else summarize(per_seed)


def means(tree: Mapping[str, Any], field: str = "mean") -> dict:
    """``field`` (``mean`` or ``ci95``) of every summarized leaf of ``tree``, in its shape."""
    return {k: (v[field] if "mean" in v else means(v, field)) for k, v in tree.items()}


def _entry(seed: Mapping[str, Any], objective: str, main: str) -> Mapping[str, Any]:
    return seed if objective == main else seed["ablations"][objective]


def crowdnav_claims(per_seed: Sequence[Mapping[str, Any]], main: str, ablations: Sequence[str]) -> dict:
    """The ``claims`` block of a CrowdNav report: ``claims[objective][claim]`` over the seeds, closed loop included,
    and the paired attribution claims (:func:`~gtfp.eval.attribution.paired_claims`:
    ``claims[objective]["adversary_gain" | "cost_gain"][set]["raw" | "refined"]``)."""
    block = {}
    for objective in (main, *ablations):
        entries = [_entry(seed, objective, main) for seed in per_seed]
        block[objective] = claims_block([claim_values(e["cost"], e["collision_rate"], e["ade"], e["closed_loop"])
                                         for e in entries])
        if all(CASES_KEY in e for e in entries):
            block[objective].update(paired_claims([e[CASES_KEY] for e in entries]))
    return block


def eth_ucy_claims(per_seed: Sequence[Mapping[str, Any]], main: str, ablations: Sequence[str],
                   scenes: Sequence[str]) -> dict:
    """The ``claims`` block of an ETH-UCY report: ``claims[objective][scene | "average"][claim]`` over the seeds.

    A seed's ``average`` is the mean of its scenes' values (undefined when a scene's is)."""
    block = {}
    for objective in (main, *ablations):
        entries = [_entry(seed, objective, main) for seed in per_seed]
        values = {scene: [claim_values(e["cost"][scene], e["collision_rate"][scene],
                                       {m: e["ade"][m][scene] for m in e["ade"]}) for e in entries]
                  for scene in scenes}
        average = [{name: (None if any(values[s][i][name] is None for s in scenes)
                           else sum(values[s][i][name] for s in scenes) / len(scenes))
                    for name in values[scenes[0]][i]} for i in range(len(entries))]
        block[objective] = {**{scene: claims_block(v) for scene, v in values.items()}, "average": claims_block(average)}
    return block


SCALAR_FIELDS = ("cost", "collision_rate", "ade", "fde", "min_ade", "min_fde", "closed_loop", "closed_loop_stress",
                 "closed_loop_replay", "online", "claims", "ablations")
"""The report's fields whose numbers the evaluation's logger run gets as scalars."""


def report_tables(report: Mapping[str, Any]) -> dict[str, tuple[list[str], list[list[Any]]]]:
    """The report's plan x forecast matrices as logger tables of numbers (a seed summary as its mean):
    ``eval/<metric>`` or ``eval/<scene>/<metric>``."""
    tables = {}
    for metric in ("cost", "collision_rate"):
        values = report[metric]
        per_scene = values if not set(values) & {"demo", "nom", "safe"} else {"": values}
        for scene, grid in per_scene.items():
            name = f"eval/{scene}/{metric}" if scene else f"eval/{metric}"
            tables[name] = (["plan", *(f"vs {f}" for f in FORECASTS)],
                            [[plan, *(_number(row[f]) for f in FORECASTS)] for plan, row in grid.items()])
    return tables


def _number(x: Any) -> float | None:
    """A value, or a ``{mean, ci95, ...}`` summary's mean, as a table cell."""
    return x["mean"] if isinstance(x, Mapping) and "mean" in x else x


def write_report(out: str | Path, report: dict[str, Any], markdown: str, *, logger: LoggerSection,
                 config: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Write ``results.json`` and ``results.md`` into the run folder ``out``, and log them to the evaluation's run.

    ``report["plots"]`` (paths) are stored relative to ``out``. The evaluation's logger run (``out/eval``,
    named ``eval-<run folder>``, ``job_type`` ``eval``, grouped with the run's stages by
    :func:`~gtfp.loggers.run_group`) gets every number of the report as a scalar (``eval/closed_loop/...``,
    ``eval/ade/...``, ``eval/claims/...``: :func:`~gtfp.loggers.summary_scalars`, a seed summary as its
    mean and ``.../ci95``), the plan x forecast matrices as tables of numbers (:func:`report_tables`), its
    PNGs as images and its GIFs as videos. Returns the report as written.
    """
    out = Path(out)
    plots = [Path(p) for p in report.get("plots", [])]
    report = {**report, "plots": relative_to(out, plots)}
    save_json_atomic(report, out / "results.json")
    save_text_atomic(markdown, out / "results.md")
    run = make_logger(logger, out / "eval", exp_name=f"eval-{out.name}", group=run_group(out), job_type="eval",
                      config=config)
    try:
        if run is not None:
            run.log_metrics(summary_scalars({k: v for k, v in report.items() if k in SCALAR_FIELDS}, "eval"), step=0)
        log_media(run, images={f"plots/{p.stem}": p for p in plots if p.suffix == ".png"},
                  videos={f"plots/{p.stem}": p for p in plots if p.suffix == ".gif"}, tables=report_tables(report))
    finally:
        close_logger(run)
    return report


# ----------------------------------------------------------------------------- Markdown


def fmt(x: Any, digits: int = 3) -> str:
    """A number, a ``{mean, ci95}`` summary as ``mean ± ci``, a verdict as yes / no."""
    if isinstance(x, dict) and "mean" in x:
        ci = x["ci95"]
        return f"{x['mean']:.{digits}f}" + ("" if ci is None or math.isnan(ci) else f" ± {ci:.{digits}f}")
    if isinstance(x, bool):
        return "yes" if x else "no"
    if x is None:
        return "-"
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def matrix_rows(values: Mapping[str, Mapping[str, Any]]) -> list[list[str]]:
    """``values[plan][forecast]`` as table rows ``[plan, vs gt, vs mle, vs adv]``."""
    return [[plan, *(fmt(values[plan][f]) for f in FORECASTS)] for plan in values]


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows), ""]


def _matrix_md(title: str, values: Mapping) -> list[str]:
    return _table([title, "vs gt", "vs mle", "vs adv"], matrix_rows(values))


def rate_cell(metrics: Mapping[str, Any], key: str, digits: int = 2, *, interval: bool = False) -> str:
    """A closed-loop rate as a table cell; with ``interval``, the deterministic expert's way: its Clopper-Pearson
    95 % interval over the episodes (:func:`gtfp.eval.stats.binomial_ci`), since it has no seed spread.

    >>> rate_cell({"collision_rate": 0.004, "episodes": 500}, "collision_rate", 3, interval=True)
    '0.004 [0.0005, 0.0144]'
    """
    if not interval:
        return fmt(metrics[key], digits)
    rate, episodes = _number(metrics[key]), int(round(_number(metrics["episodes"])))
    low, high = binomial_ci(int(round(rate * episodes)), episodes)
    return f"{rate:.{digits}f} [{low:.{digits + 1}f}, {high:.{digits + 1}f}]"


def _closed_md(closed: Mapping[str, Mapping], expert: str) -> list[str]:
    rows = [[f"expert ({expert})" if name == "expert" else name,
             *(rate_cell(m, k, interval=name == "expert") for k in ("success_rate", "collision_rate", "timeout_rate")),
             *(fmt(m.get(k), 2) for k in ("nav_time", "discomfort_freq", "path_length", "jerk"))]
            for name, m in closed.items()]
    note = ["The expert is deterministic: its rates carry their Clopper-Pearson 95 % interval over the cases. "
            "Path length is over the successful episodes; jerk is the mean per-step |d³p/dt³| of every episode.", ""]
    return [*(note if "expert" in closed else []),
            *_table(["policy", "success", "collision", "timeout", "nav time (s)", "discomfort freq",
                     "path length (m)", "jerk (m/s³)"], rows)]


def _claim_cell(entry: Mapping[str, Any]) -> str:
    """``mean [interval]: verdict``; a ratio undefined on some seed shows the difference its verdict was read from."""
    one = " (one seed)" if entry["basis"].endswith("(one seed)") else ""
    if entry["mean"] is not None and not entry["basis"].startswith("regret difference"):
        ci = entry["ci95"]
        return f"{entry['mean']:.3f}" + (f" [{ci[0]:.3f}, {ci[1]:.3f}]" if ci else "") + f": **{entry['verdict']}**{one}"
    difference = entry.get("difference")
    if difference is None or difference["mean"] is None:
        return "undefined"
    ci = difference["ci95"]
    return (f"ratio undefined; difference {difference['mean']:.2g}" + (f" [{ci[0]:.2g}, {ci[1]:.2g}]" if ci else "")
            + f": **{entry['verdict']}**{one}")


def claims_markdown(claims: Mapping[str, Mapping[str, Any]], *, title: str = "## The paper's claims") -> list[str]:
    """A claims table, claim x objective: value [95 % interval]: verdict."""
    objectives = list(claims)
    names = [n for n in CLAIMS if n in claims[objectives[0]]]
    rows = []
    for name in names:
        rows.append([f"`{name}`", CLAIMS[name].description, f"{'>' if CLAIMS[name].side == 'above' else '<'} "
                     f"{CLAIMS[name].threshold:g}", *(_claim_cell(claims[o][name]) for o in objectives)])
        if name == "o3_planner_ade":
            rows.append(["", "ADE safe - nom (m)", "", *(fmt(claims[o][name]["difference_m"]["mean"]) for o in objectives)])
    return [title, "", "Mean over seeds [95 % Student-t interval]: verdict (holds / fails when the interval lies "
            "on one side of the threshold, not shown otherwise).", ""] + _table(
        ["claim", "what", "holds when", *(f"objective {o}" for o in objectives)], rows)


def paired_markdown(claims: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The attribution claims (:mod:`gtfp.eval.attribution`) as a table: per claim, case set and policy form, each
    objective's paired difference with its intervals, McNemar's p and the verdict; none when no claim is there."""
    objectives = [o for o in claims if any(c in claims[o] for c in PAIRED_CLAIMS)]
    if not objectives:
        return []

    def cell(entry: Mapping[str, Any] | None) -> str:
        return "-" if entry is None else _paired_cell(entry)

    first = claims[objectives[0]]
    rows = [[f"`{claim}`", case_set, form,
             *(cell(claims[o].get(claim, {}).get(case_set, {}).get(form)) for o in objectives)]
            for claim in PAIRED_CLAIMS if claim in first for case_set in first[claim] for form in first[claim][case_set]]
    return ["## What the adversary adds: paired closed-loop collisions", "",
            *(f"- `{claim}`: {description} (holds when < 0)." for claim, (_, _, description) in PAIRED_CLAIMS.items()
              if claim in first),
            "", "Difference of the collision rates on the same cases [95 % bootstrap over cases within seeds] "
            "(seeds [95 % Student-t over the seeds' differences]), McNemar's p on the discordant cases: holds / "
            "fails when every interval lies below / above 0 and p < 0.05, not shown otherwise.", "",
            *_table(["claim", "case set", "policy", *(f"objective {o}" for o in objectives)], rows)]


def crowdnav_markdown(report: Mapping[str, Any], *, expert: str, episodes: int, cost_coeff: float,
                      epochs: Mapping[str, int], closed_loop_episodes: int) -> str:
    """``results.md`` of the CrowdNav pipeline: the matrices, ADE / FDE with the paper's numbers, closed loop."""
    lines = ["# CrowdNav game pipeline", "",
             f"Seeds {report['seeds']}; expert `{expert}`; {episodes} demonstration episodes; "
             f"{report['num_windows']['test']} test windows"
             + (f" (seed {report['seeds'][0]}'s: every seed draws its own episodes)" if "num_windows_per_seed" in report
                else "") + f"; lambda = {cost_coeff}; "
             f"epochs MLE {epochs['mle']}, Nom {epochs['nom']}, game {epochs['game']}; "
             f"wall time {report['wall_time_s'] / 60:.1f} min. Values are mean ± 95 % CI over seeds when several.", "",
             "## Open loop: CHOMP cost (plan x forecast)", ""]
    lines += _matrix_md("plan", report["cost"])
    lines += ["## Open loop: collision rate (per frame)", ""] + _matrix_md("plan", report["collision_rate"])
    lines += ["## ADE / FDE (m) on the test windows", ""]
    lines += _table(["model", "ADE", "FDE", "paper ADE", "paper FDE"],
                    [[m, fmt(report["ade"][m]), fmt(report["fde"][m]),
                      *map(fmt, CROWDNAV_PAPER_ERRORS.get(m, (None, None)))] for m in report["ade"]])
    if "min_ade" in report:
        lines += ["Best of the K-mode forecasters' modes (minADE / minFDE, each human's closest mode; the table "
                  "scores the most likely one): " + "; ".join(
                      f"{m} {fmt(report['min_ade'][m])} / {fmt(report['min_fde'][m])}" for m in report["min_ade"]), ""]
    lines += [f"## Closed loop ({closed_loop_episodes} CrowdNav test cases, replanning every step)", ""]
    lines += _closed_md(report["closed_loop"], expert)
    timing = report["timing_s"]
    stages = {**timing["run"], **timing["seeds"][0]}
    lines += [f"Minutes per stage (seed {report['seeds'][0]}; each the time its artifact took to make): "
              + ", ".join(f"{k} {v / 60:.1f}" for k, v in stages.items()) + ".", ""]
    if "closed_loop_stress" in report:
        lines += [f"## Closed loop on the stress suite ({report['closed_loop_stress_episodes']} test cases each)", ""]
        lines += _stress_table(report["closed_loop_stress"])
    if "online" in report:
        lines += ["## The game on-policy, and its control (the Nom-Planner with the same aggregation)", ""]
        sets = list(next(iter(report["online"].values()))["closed_loop"])
        rows = [[kind + key.removeprefix("closed_loop"), fmt(entry["selected_round"]),
                 *(fmt(entry[key][s]["collision_rate"]) for s in sets)]
                for kind, entry in report["online"].items() for key in entry if key.startswith("closed_loop")]
        lines += ["Closed-loop collision rate on the test cases of each set, at the round selected on val:", ""]
        lines += _table(["policy", "selected round", *sets], rows)
    lines += claims_markdown(report["claims"])
    lines += paired_markdown(report["claims"])
    for name, entry in report.get("ablations", {}).items():
        lines += [f"## Ablation: {name}", ""] + _matrix_md("cost", entry["cost"])
        lines += _matrix_md("collision rate", entry["collision_rate"])
        lines += _table(["model", "ADE", "FDE"], [[m, fmt(entry["ade"][m]), fmt(entry["fde"][m])] for m in MODELS])
        lines += _closed_md({k: v for k, v in entry["closed_loop"].items() if k != "expert"}, expert)
        if "closed_loop_stress" in entry:  # its own planner's; the others are the main game's, above
            lines += ["Its Safe-Planner on the stress suite:", ""]
            lines += _stress_table(entry["closed_loop_stress"], only=str(ModelId.SAFE_PLANNER))
    return "\n".join(lines)


def _stress_table(stress: Mapping[str, Mapping[str, Any]], only: str = "") -> list[str]:
    """The stress suite's rates per scenario and policy (those whose name starts with ``only``), as table lines."""
    rows = [[scenario, name, *(rate_cell(m, k, 3, interval=name == "expert")
                               for k in ("success_rate", "collision_rate", "timeout_rate"))]
            for scenario, policies in stress.items() for name, m in policies.items() if name.startswith(only)]
    return _table(["scenario", "policy", "success", "collision", "timeout"], rows)


_REPLAY_COLUMNS = {"success_rate": ("success", 3), "collision_rate": ("collision", 3), "timeout_rate": ("timeout", 3),
                   "time_to_goal": ("time (s)", 1), "time_ratio": ("time ratio", 2), "path_length": ("path (m)", 1),
                   "path_ratio": ("path ratio", 2), "min_clearance": ("min clearance (m)", 2),
                   "discomfort_frac": ("discomfort", 3), "jerk": ("jerk (m/s³)", 2)}


def _paired_cell(entry: Mapping[str, Any]) -> str:
    low, high = entry["ci95"]
    seeds = entry["seeds_ci95"]
    return (f"{entry['difference']:+.3f} [{low:+.3f}, {high:+.3f}]"
            + (f" seeds [{seeds[0]:+.3f}, {seeds[1]:+.3f}]" if seeds else "")
            + f", p {entry['p_value']:.2g}: **{entry['verdict']}**")


def replay_markdown(report: Mapping[str, Any]) -> list[str]:
    """The closed loop among replayed pedestrians (``closed_loop_replay``, ``replay_episodes``,
    ``closed_loop_replay_paired``): one table per scene and the scene average, then the paired collisions;
    none when the run has no replay test."""
    if "closed_loop_replay" not in report:
        return []
    lines = ["## Closed loop among replayed pedestrians", "",
             "The robot takes a recorded test pedestrian's start, goal and 1.5 x its time among the others replayed as "
             "recorded (they do not react; radii 0.1 + 0.1 m, success within 0.1 m of the goal; "
             "`gtfp.eval.replay`). `recorded` is that pedestrian itself at its own speed: the data's own contact "
             "rate, and the reference of the ratios (time and path of the successful episodes over the recorded "
             "pedestrian's). Min clearance is the mean of each episode's smallest; discomfort the fraction of steps "
             "within 0.2 m of someone.", ""]
    for scene, policies in report["closed_loop_replay"].items():
        if scene == "average":
            title = "### Scene average"
        else:
            n = {k: int(round(_number(v))) for k, v in report["replay_episodes"][scene].items()}
            title = (f"### {scene}: {n['episodes']} of {n['eligible']} eligible test episodes ({n['too_fast']} too "
                     f"fast, {n['stationary']} stationary, {n['in_contact']} starting in contact excluded)")
        rows = [[name, *(fmt(m[k], d) for k, (_, d) in _REPLAY_COLUMNS.items())] for name, m in policies.items()]
        lines += [title, "", *_table(["policy", *(h for h, _ in _REPLAY_COLUMNS.values())], rows)]
    paired = report.get("closed_loop_replay_paired", {})
    if paired:
        rows = [[scene, f"`{pair}`", form, _paired_cell(entry)]
                for scene, pairs in paired.items() for pair, forms in pairs.items() for form, entry in forms.items()]
        lines += ["### Paired collisions on the same episodes", "",
                  "Difference of the collision rates [95 % bootstrap over episodes within seeds] (seeds [95 % "
                  "Student-t over the seeds' differences]), McNemar's p: holds / fails when every interval lies "
                  "below / above 0 and p < 0.05.", "", *_table(["scene", "comparison", "policy", "collision-rate difference"], rows)]
    return lines


def _modes_name(modes: int) -> str:
    return "unimodal" if modes == 1 else f"{modes}-mode"


def eth_ucy_markdown(report: Mapping[str, Any], *, reported: Sequence[str], cost_coeff: float,
                     epochs: Mapping[str, int]) -> str:
    """``results.md`` of the ETH-UCY pipeline: ADE / FDE per model and scene with the paper's averages,
    the matrices and the claims per scene, and the closed loop among replayed pedestrians (:func:`replay_markdown`)."""
    scenes = list(report["cost"])
    lines = ["# ETH-UCY game pipeline (leave one scene out)", "",
             f"Seeds {report['seeds']}; Trajectron++-style {_modes_name(report.get('modes', 1))} base; lambda = {cost_coeff}; epochs MLE "
             f"{epochs['mle']}, Nom {epochs['nom']}, game {epochs['game']}; wall time "
             f"{report['wall_time_s'] / 60:.1f} min. ADE / FDE (m) by the standard protocol (every fully observed "
             "pedestrian once, causal derivatives, no future leak). Values are mean ± 95 % CI over seeds when "
             "several.", "", "## ADE / FDE (m) on the held-out scenes", ""]
    rows = []
    for model in reported:
        paper = ETH_UCY_PAPER_ERRORS.get(model)
        rows.append([model, *(f"{fmt(report['ade'][model][s])} / {fmt(report['fde'][model][s])}"
                              for s in [*scenes, "average"]), "-" if paper is None else f"{paper[0]} / {paper[1]}"])
    lines += _table(["model", *scenes, "average", "paper average"], rows)
    if "min_ade" in report:
        k = report.get("modes", "K")
        lines += [f"## Best of {k} modes: minADE / minFDE (m) on the held-out scenes", "",
                  f"Each pedestrian's closest of the forecaster's {k} modes (the table above scores the most likely "
                  "one). Published best-of-20 scene means: " + "; ".join(
                      f"{name} {a} / {f}" for name, (a, f) in BEST_OF_20_ANCHORS.items()) + ".", ""]
        lines += _table(["model", *scenes, "average"], [
            [model, *(f"{fmt(report['min_ade'][model][s])} / {fmt(report['min_fde'][model][s])}"
                      for s in [*scenes, "average"])] for model in report["min_ade"]])
    lines += claims_markdown({o: block["average"] for o, block in report["claims"].items()},
                             title="## The paper's claims (scene average)")
    for scene in scenes:
        lines += [f"## {scene}: CHOMP cost / collision rate (plan x forecast)", ""]
        lines += _table(["plan", "vs gt", "vs mle", "vs adv"], [
            [plan, *(f"{fmt(row[f])} / {fmt(report['collision_rate'][scene][plan][f])}" for f in FORECASTS)]
            for plan, row in report["cost"][scene].items()])
        lines += claims_markdown({o: block[scene] for o, block in report["claims"].items()},
                                 title=f"### {scene}: the paper's claims")
    lines += replay_markdown(report)
    for name, entry in report.get("ablations", {}).items():
        lines += [f"## Ablation: {name}", ""]
        lines += _table(["model", *scenes, "average"], [
            [m, *(f"{fmt(entry['ade'][m][s])} / {fmt(entry['fde'][m][s])}" for s in [*scenes, "average"])]
            for m in reported])
        for scene in scenes:
            lines += [f"### {scene}", ""] + _matrix_md("cost", entry["cost"][scene])
    return "\n".join(lines) + "\n"
