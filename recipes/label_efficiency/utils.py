"""The label-efficiency benchmark's parts: its jobs (one recipe run per task, arm, budget and seed), the per-run
table, the summaries (score per budget, area under score against log2 labels, labels to a target, paired
differences against the random arm) and the figures."""
from __future__ import annotations

import csv
import json
import math
import random as _random
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from jobs import Job

from torchrl_devdagger.config.env import PROTOCOLS

from torchrl_devdagger.evaluation import mean_ci95

CONF = Path(__file__).resolve().parents[1] / "conf"

#: arm -> (recipe, overrides); the gated arms get the same warm-up and, for random and quantile, the rate that
#: spends the budget over the run. Every arm runs under ``collector.label_budget=K``.
ARMS = {
    "uncertainty": ("devdagger", ("gate=uncertainty",)),
    "decision": ("devdagger", ("gate=decision",)),
    "uncertainty_paced": ("devdagger", ("gate=uncertainty", "gate.pace=true")),  # the threshold keeps to the budget
    "decision_paced": ("devdagger", ("gate=decision", "gate.pace=true")),
    # the same, paced on log(sigma / margin): within the pacing's reach where log P(wrong) is far below it
    "decision_paced_margin": ("devdagger", ("gate=decision", "gate.pace=true", "gate.units=margin")),
    "random": ("devdagger", ("gate=random",)),
    # the same control at the budget's count: its Bernoulli rate paced to the schedule, so it ends at K (give or take
    # one) where `random` can end below it; every arm's area is also given against it when it runs
    "random_paced": ("devdagger", ("gate=random", "gate.pace=true")),
    "quantile": ("devdagger", ("gate=quantile",)),
    # the GP's std over its running quantile, paced: a score without the scale that a collapsed outputscale takes away
    "quantile_paced": ("devdagger", ("gate=quantile", "gate.pace=true")),
    "ensemble": ("devdagger", ("novice=ensemble", "gate=quantile", "gate.std=predictive")),  # its spread, budgeted
    "ensemble_random": ("devdagger", ("novice=ensemble", "gate=random")),  # the ensemble's own random control
    # its spread's running quantile, paced to the budget's schedule (no burst of near-duplicate states between refits)
    "ensemble_paced": ("devdagger", ("novice=ensemble", "gate=quantile", "gate.std=predictive", "gate.pace=true")),
    # a bound, not a method: the states where the novice's action is most wrong (read from the expert's label at every
    # step), paced to the budget; where it does not beat random, no better calibrated score would
    "oracle_paced": ("devdagger", ("gate=oracle", "gate.pace=true")),
    "bc": ("bc", ()),
    "dagger": ("dagger", ()),
}
GATED = ("uncertainty", "decision", "uncertainty_paced", "decision_paced", "decision_paced_margin", "random", "random_paced",
         "quantile", "quantile_paced", "ensemble", "ensemble_random", "ensemble_paced", "oracle_paced")
RATED = ("random", "random_paced", "quantile", "quantile_paced", "ensemble", "ensemble_random", "ensemble_paced")
#: arm -> the random gate with the same novice, its paired control beside ``random`` (the GP novice's)
SAME_NOVICE_RANDOM = {"ensemble": "ensemble_random", "ensemble_paced": "ensemble_random"}
#: the calibration report's capture@k figures carried into the table (GP novices only; None for the others)
CAPTURES = ("capture_at_10", "capture_at_20", "capture_unweighted_at_20", "capture_decision_at_20")
#: the recipe fields each cell sets: `overrides` may not set them
CONTROLLED = ("task", "protocol", "seed", "gate", "novice", "env.from_pixels", "collector.label_budget",
              "evaluation.baseline_cache", "gate.warmup_steps", "gate.rate", "gate.pace", "protocol.bc_demo_steps", "protocol.visual_bc_demo_steps")
#: every cell: no learning curve (no cell reads it; it evaluates the novice during training, about a sixth of a
#: lunar-lander run's time, and draws from no RNG the run uses, so the cells' results are the same without it)
UNREAD = ("evaluation.curve_points=[]",)
QUICK = ("protocol.eval_episodes=2", "diagnostics.episodes=0", "evaluation.figures=false")


def baseline_cache(out: Path) -> str:
    """Every cell's ``evaluation.baseline_cache``: ``out/baselines``. The expert's and the random policy's
    evaluations depend on the task and seed only, so the first cell of each (task, seed) evaluates them and the
    other cells read them (the same numbers as evaluating them again)."""
    return f"evaluation.baseline_cache={Path(out) / 'baselines'}"


def _int(cfg: Mapping[str, Any], field: str, minimum: int) -> int:
    value = cfg.get(field)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{field}={value!r} is not allowed: an integer >= {minimum}.")
    return value


#: benchmark tasks that are a task config seen through the pixel pipeline (``env.from_pixels=true``)
PIXEL_TASKS = {"cartpole_pixels": "cartpole"}


def base_task(task: str) -> str:
    """The task config a benchmark task runs (``cartpole_pixels``: ``cartpole``)."""
    return PIXEL_TASKS.get(task, task)


def check_config(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The benchmark config, checked before any run; quick mode applied."""
    tasks = list(cfg.get("tasks") or [])
    known = sorted([p.stem for p in (CONF / "task").glob("*.yaml") if p.stem != "custom"] + list(PIXEL_TASKS))
    for task in tasks:
        if task not in known:
            raise ValueError(f"tasks: {task!r} is not a shipped task; choose from {known}.")
    arms = list(cfg.get("arms") or [])
    for arm in arms:
        if arm not in ARMS:
            raise ValueError(f"arms: {arm!r} is not an arm; choose from {list(ARMS)}.")
    if "random" not in arms:
        raise ValueError("arms: the random arm is the benchmark's reference; keep it in `arms`.")
    arms_by_task = {}
    for task, own in dict(cfg.get("arms_by_task") or {}).items():
        if task not in known:
            raise ValueError(f"arms_by_task: {task!r} is not a shipped task; choose from {known}.")
        own = list(own or [])
        unknown = [a for a in own if a not in ARMS]
        if unknown or "random" not in own:
            raise ValueError(f"arms_by_task.{task}={own!r} is not allowed: a list of arms from {list(ARMS)} that "
                             "holds random, the reference.")
        arms_by_task[task] = own
    budgets = dict(cfg.get("budgets") or {})
    for task in tasks:
        values = budgets.get(task)
        if not values or any(isinstance(b, bool) or not isinstance(b, int) or b < 1 for b in values):
            raise ValueError(f"budgets.{task}={values!r} is not allowed: a list of label budgets, integers >= 1.")
        budgets[task] = sorted(set(values))
    fraction = float(cfg.get("warmup_fraction", 0.25))
    if not 0 <= fraction < 1:
        raise ValueError(f"warmup_fraction={fraction!r} is not allowed: a fraction in [0, 1).")
    extra = cfg.get("overrides") or []
    if isinstance(extra, str) or not all(isinstance(o, str) and "=" in o.lstrip("+~") for o in extra):
        raise ValueError(f"overrides={extra!r} is not allowed: a list of hydra overrides of the recipe, "
                         f"e.g. [novice.outputscale_lower_bound=0.5].")
    for o in extra:
        key = o.lstrip("+~").split("=", 1)[0]
        if key in CONTROLLED:
            raise ValueError(f"overrides: {o!r} sets {key}, which the benchmark sets per cell; the fields it "
                             f"controls are {sorted(CONTROLLED)}.")
    out = {
        "tasks": tasks, "arms": arms, "arms_by_task": arms_by_task, "budgets": budgets, "warmup_fraction": fraction, "overrides": list(extra),
        "seeds": _int(cfg, "seeds", 1), "first_seed": _int(cfg, "first_seed", 0),
        "workers": _int(cfg, "workers", 1), "threads": _int(cfg, "threads", 1),
        "target": float(cfg.get("target", 0.9)), "quick": bool(cfg.get("quick", False)),
        "figures": bool(cfg.get("figures", True)), "out": Path(str(cfg.get("out", "outputs/label_efficiency"))),
        "reuse": [str(p) for p in (cfg.get("reuse") or [])],
    }
    if out["quick"]:
        out["seeds"] = 1
        out["budgets"] = {t: b[:2] for t, b in budgets.items() if t in tasks}
    return out


def task_arms(cfg: Mapping[str, Any], task: str) -> list[str]:
    """The arms run on ``task``: its ``arms_by_task`` entry, else ``arms``."""
    return list((cfg.get("arms_by_task") or {}).get(task, cfg["arms"]))


def total_frames(task: str, quick: bool) -> int:
    """Collection steps of a run of ``task``: its protocol preset's ``train_frames`` (the ``protocol`` override in
    the task's defaults; cart-pole: the paper protocol)."""
    if quick:
        return 120
    import yaml

    preset = "paper"
    for entry in yaml.safe_load((CONF / "task" / f"{base_task(task)}.yaml").read_text()).get("defaults", []):
        if isinstance(entry, dict):
            preset = next((v for k, v in entry.items() if "protocol" in k), preset)
    return PROTOCOLS[preset].train_frames


def task_overrides(task: str) -> tuple[str, ...]:
    """The hydra overrides of a benchmark task (cart-pole: the paper protocol; ``*_pixels``: the pixel novice on the
    whole frame, ``env.crop=null``, which its committed results were measured with)."""
    name = base_task(task)
    overrides = (f"task={name}", "protocol=paper") if name in ("cartpole", "continuous_cartpole") else (f"task={name}",)
    return overrides + (("env.from_pixels=true", "env.crop=null") if task in PIXEL_TASKS else ())


def arm_overrides(arm: str, budget: int, frames: int, warmup_fraction: float) -> tuple[str, ...]:
    """The hydra overrides of one arm at budget ``budget``."""
    recipe, overrides = ARMS[arm]
    overrides = (*overrides, f"collector.label_budget={budget}")
    if arm in GATED:
        warmup = int(budget * warmup_fraction)
        overrides += (f"gate.warmup_steps={warmup}",)
        if arm in RATED:
            overrides += (f"gate.rate={min(1.0, (budget - warmup) / max(frames - warmup, 1)):.6g}",)
    if arm == "bc":  # the demonstrations of a state run or of a visual one
        overrides += (f"protocol.bc_demo_steps={budget}", f"protocol.visual_bc_demo_steps={budget}")
    return overrides


def make_jobs(cfg: Mapping[str, Any]) -> list[Job]:
    """One job per (task, arm, budget, seed), under ``out/runs/<task>/<arm>/b<budget>/seed<s>``."""
    jobs = []
    for task in cfg["tasks"]:
        frames = total_frames(task, cfg["quick"])
        base = (*task_overrides(task), *UNREAD, baseline_cache(cfg["out"]),
                *(QUICK + (f"collector.total_frames={frames}",) if cfg["quick"] else ()))
        for arm in task_arms(cfg, task):
            if arm.startswith("ensemble") and task in PIXEL_TASKS:
                continue  # the MLP ensemble learns from states only: no cells (its row reads "-")
            recipe = ARMS[arm][0]
            for budget in cfg["budgets"][task]:
                overrides = (*base, *arm_overrides(arm, budget, frames, cfg["warmup_fraction"]), *cfg.get("overrides", ()))
                if recipe == "bc" and cfg["quick"]:
                    overrides = tuple(o for o in overrides if not o.startswith("collector.total_frames="))
                for seed in range(cfg["first_seed"], cfg["first_seed"] + cfg["seeds"]):
                    run_dir = cfg["out"] / "runs" / task / arm / f"b{budget}" / f"seed{seed}"
                    jobs.append(Job(key=f"{task}/{arm}/b{budget}/seed{seed}", group=f"{task}/{arm}/b{budget}", seed=seed,
                                    run_dir=str(run_dir), recipe=recipe, overrides=overrides,
                                    cost=2.0 if task == "lunar_lander" else 1.0))
    return jobs


# ---------------------------------------------------------------- per-run rows
def run_row(job: Job, results: Mapping[str, Any], overrides: Sequence[str] = ()) -> dict[str, Any]:
    """The csv row of one run; ``overrides`` (the benchmark's, added to every run) are recorded as a JSON list."""
    task, arm, budget, _ = job.key.split("/")
    metric = results.get("metric", "return")
    novice = results["novice"]
    return {
        "task": task, "arm": arm, "budget": int(budget[1:]), "seed": job.seed,
        "expert_labels": int(results["expert_labels"]), "metric": metric,
        "value": novice.get("mean_return", novice.get("mean_balanced_duration")),
        "normalized_score": results.get("normalized_score"),
        "success_rate": novice.get("success_rate"), "commit": results.get("commit"),
        "wall_seconds": results.get("train", {}).get("wall_seconds"), "run_seconds": results.get("run_seconds"),
        **{key: (results.get("calibration") or {}).get(key) for key in CAPTURES},
        "overrides": json.dumps(list(overrides)),
    }


def write_csv(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    columns = ["task", "arm", "budget", "seed", "expert_labels", "metric", "value", "normalized_score", "success_rate",
               *CAPTURES, "commit", "wall_seconds", "run_seconds", "overrides"]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for row in sorted(rows, key=lambda r: (r["task"], r["arm"], r["budget"], r["seed"])):
            writer.writerow({c: row.get(c) for c in columns})


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a ``label_efficiency.csv`` (a committed run's), typed as :func:`run_row` makes them; a row
    without its key columns, or with a non-finite score, is refused."""
    rows = []
    with open(path, newline="") as f:
        for line, raw in enumerate(csv.DictReader(f), start=2):
            try:
                row = {**raw, "budget": int(raw["budget"]), "seed": int(raw["seed"]), "expert_labels": int(raw["expert_labels"])}
                for key in ("value", "normalized_score", "success_rate", "wall_seconds", "run_seconds", *CAPTURES):
                    row[key] = None if raw.get(key) in (None, "") else float(raw[key])
            except (KeyError, TypeError, ValueError) as err:
                raise ValueError(f"reuse: {path} line {line} is not a label_efficiency.csv row ({err!r}).") from None
            if row["normalized_score"] is not None and not math.isfinite(row["normalized_score"]):
                raise ValueError(f"reuse: {path} line {line} has normalized_score={raw['normalized_score']!r}; "
                                 "a reused row's score must be finite.")
            rows.append(row)
    return rows


def reused_rows(paths: Sequence[str | Path], jobs: Sequence[Job], overrides: Sequence[str] = ()) -> dict[str, dict[str, Any]]:
    """The rows of the csv files ``paths`` that are cells of ``jobs``, by job key (the first file holding a cell
    wins): the benchmark takes them as they are instead of running those jobs.

    A row that records other benchmark ``overrides`` than these is refused, naming the file, the cell and both
    lists. Rows written before the csv recorded them (no ``overrides`` column) are taken as they are:
    :func:`unrecorded_overrides` counts them, for a warning.
    """
    keys = {j.key for j in jobs}
    found: dict[str, dict[str, Any]] = {}
    for path in paths:
        if not Path(path).is_file():
            raise ValueError(f"reuse: {str(path)!r} is not a file; give label_efficiency.csv files of earlier runs.")
        for row in read_rows(Path(path)):
            key = f"{row['task']}/{row['arm']}/b{row['budget']}/seed{row['seed']}"
            if key not in keys or key in found:
                continue
            recorded = row.get("overrides")
            if recorded not in (None, "") and json.loads(recorded) != list(overrides):
                raise ValueError(
                    f"reuse: {path} holds the cell {key} run with overrides={json.loads(recorded)!r}, and this benchmark "
                    f"runs overrides={list(overrides)!r}: its score may not be this setting's. Remove that file from "
                    "`reuse`, or give a csv of only the cells the overrides do not change (e.g. the random arm's "
                    "rows, when the overrides change only the std the gates read)."
                )
            found[key] = row
    return found


def unrecorded_overrides(rows: Mapping[str, Mapping[str, Any]]) -> int:
    """How many reused rows do not record the benchmark overrides they were run with (csv files before 2026-12-24)."""
    return sum(row.get("overrides") in (None, "") for row in rows.values())


# ---------------------------------------------------------------- summaries
def area(budgets: Sequence[float], scores: Sequence[float]) -> float:
    """The mean normalized score over log2(labels): the trapezoid area under score against log2(budget), divided by
    the log2 span (a score of 1 at every budget gives 1). One budget: its score."""
    xs = [math.log2(b) for b in budgets]
    if len(xs) == 1:
        return float(scores[0])
    total = sum((xs[i + 1] - xs[i]) * (scores[i] + scores[i + 1]) / 2 for i in range(len(xs) - 1))
    return total / (xs[-1] - xs[0])


def labels_to_reach(budgets: Sequence[float], scores: Sequence[float], target: float) -> float | None:
    """The labels at which the mean score first reaches ``target`` (interpolated in log2 labels); None if never."""
    for i, (b, s) in enumerate(zip(budgets, scores)):
        if s >= target:
            if i == 0:
                return float(b)
            b0, s0 = budgets[i - 1], scores[i - 1]
            x0, x1 = math.log2(b0), math.log2(b)
            return float(2 ** (x0 + (target - s0) / (s - s0) * (x1 - x0)))
    return None


def bootstrap_ci(values: Sequence[float], draws: int = 4000, seed: int = 0) -> tuple[float, float]:
    """A percentile bootstrap 95% interval of the mean of ``values`` (seeded)."""
    rng = _random.Random(seed)
    n = len(values)
    means = sorted(sum(rng.choice(values) for _ in range(n)) / n for _ in range(draws))
    return means[int(0.025 * draws)], means[min(draws - 1, int(0.975 * draws))]


def paired_difference(areas: Mapping[int, float], reference: Mapping[int, float]) -> dict[str, Any] | None:
    """The mean per-seed difference ``areas - reference`` over the seeds both have, with its bootstrap 95%
    interval (the seeds in order, so the interval does not depend on the order the rows came in); None if they
    share no seed."""
    paired = [areas[s] - reference[s] for s in sorted(areas) if s in reference]
    if not paired:
        return None
    low, high = bootstrap_ci(paired)
    return {"mean": sum(paired) / len(paired), "ci95": [low, high], "seeds": len(paired)}


def summarize(rows: Sequence[Mapping[str, Any]], cfg: Mapping[str, Any]) -> dict[str, Any]:
    """Per task and arm: the mean score (95% interval) and labels used per budget, the area, the labels to the
    target; per arm against random: the paired (by seed) area difference with a bootstrap 95% interval."""
    summary: dict[str, Any] = {}
    for task in cfg["tasks"]:
        budgets = cfg["budgets"][task]
        per: dict[str, Any] = {}
        seed_areas: dict[str, dict[int, float]] = {}
        for arm in task_arms(cfg, task):
            cells = {}
            by_seed: dict[int, list[float]] = {}
            for budget in budgets:
                scores = [r for r in rows if r["task"] == task and r["arm"] == arm and r["budget"] == budget
                          and r["normalized_score"] is not None]
                if not scores:
                    continue
                mean, half = mean_ci95([r["normalized_score"] for r in scores])
                cells[budget] = {"score": mean, "ci95": half, "labels": sum(r["expert_labels"] for r in scores) / len(scores),
                                 "seeds": len(scores)}
                for key in ("capture_at_20", "capture_decision_at_20"):
                    values = [float(r[key]) for r in scores if r.get(key) not in (None, "") and math.isfinite(float(r[key]))]
                    cells[budget][key] = sum(values) / len(values) if values else None
                for r in scores:
                    by_seed.setdefault(r["seed"], []).append((budget, r["normalized_score"]))
            complete = {s: v for s, v in by_seed.items() if len(v) == len(budgets)}
            seed_areas[arm] = {s: area([b for b, _ in sorted(v)], [x for _, x in sorted(v)]) for s, v in complete.items()}
            means = [cells[b]["score"] for b in budgets if b in cells]
            per[arm] = {
                "budgets": cells,
                "area": area([b for b in budgets if b in cells], means) if means else None,
                "labels_to_target": labels_to_reach([b for b in budgets if b in cells], means, cfg["target"]) if means else None,
            }
        for arm in task_arms(cfg, task):
            for field, control in (("area_vs_random", "random"), ("area_vs_same_novice", SAME_NOVICE_RANDOM.get(arm)),
                                   ("area_vs_random_paced", "random_paced" if "random_paced" in per else None)):
                if arm == control or control is None:
                    continue
                versus = paired_difference(seed_areas.get(arm, {}), seed_areas.get(control, {}))
                if versus is not None:
                    per[arm][field] = versus
        summary[task] = per
    return summary


def run_minutes(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per task: the summed ``run_seconds`` of its rows in minutes (on W workers a part's wall time is about this / W)
    and how many rows had none (reused from a run before the field, or from another csv)."""
    out: dict[str, dict[str, Any]] = {}
    for r in rows:
        part = out.setdefault(r["task"], {"minutes": 0.0, "runs": 0, "untimed": 0})
        part["runs"] += 1
        seconds = r.get("run_seconds")
        if seconds is None or seconds == "":
            part["untimed"] += 1
        else:
            part["minutes"] += float(seconds) / 60
    return out


def format_run_minutes(parts: Mapping[str, Mapping[str, Any]]) -> str:
    """One line: each task's summed run time, e.g. ``cartpole 5.1 min (220 runs)``."""
    def part(task: str, p: Mapping[str, Any]) -> str:
        if p["untimed"] == p["runs"]:
            return f"{task} not timed ({p['runs']} runs from before run_seconds)"
        return f"{task} {p['minutes']:.1f} min ({p['runs']} runs" + (f", {p['untimed']} untimed)" if p["untimed"] else ")")

    return ("Summed run time per task (the wall time on W workers is about this / W): "
            + ", ".join(part(task, p) for task, p in parts.items()) + ".")


def _f(value: float | None, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _versus(versus: Mapping[str, Any] | None) -> str:
    return f"{versus['mean']:+.3f} [{versus['ci95'][0]:+.3f}, {versus['ci95'][1]:+.3f}]" if versus else "-"


def format_markdown(summary: Mapping[str, Any], cfg: Mapping[str, Any], header: str) -> str:
    lines = [header, ""]
    for task, per in summary.items():
        budgets = cfg["budgets"][task]
        paced = "random_paced" in per  # the control at the budget's count: a column against it
        lines += [f"## {task}", "", "Normalized score (mean over seeds +- 95% interval) at each label budget; labels used "
                  "in parentheses; area: mean score over log2(labels); vs random: paired area difference [bootstrap 95%].", "",
                  "| arm | " + " | ".join(f"K={b}" for b in budgets) + f" | area | labels to {cfg['target']:g} | vs random "
                  "| vs random, same novice |" + (" vs random_paced |" if paced else ""),
                  "|---|" + "---|" * (len(budgets) + 4 + paced)]
        for arm, s in per.items():
            cells = [f"{_f(s['budgets'][b]['score'])} +- {_f(s['budgets'][b]['ci95'])} ({s['budgets'][b]['labels']:.0f})"
                     if b in s["budgets"] else "-" for b in budgets]
            vs = "(reference)" if arm == "random" else _versus(s.get("area_vs_random"))
            same = _versus(s.get("area_vs_same_novice")) if arm in SAME_NOVICE_RANDOM else "-"
            reach = s["labels_to_target"]
            versus_paced = "(reference)" if arm == "random_paced" else _versus(s.get("area_vs_random_paced"))
            lines.append(f"| {arm} | " + " | ".join(cells) + f" | {_f(s['area'], 3)} | "
                         f"{'not reached' if reach is None else f'{reach:.0f}'} | {vs} | {same} |"
                         + (f" {versus_paced} |" if paced else ""))
        lines += ["", "capture@20 on held-out states (the share of the final novice's mistake cost in the 20% of states of "
                  "highest score; chance 0.20): the gate's std / the decision score, mean over seeds (GP novices only).", "",
                  "| arm | " + " | ".join(f"K={b}" for b in budgets) + " |", "|---|" + "---|" * len(budgets)]
        for arm, s in per.items():
            cells = [f"{_f(s['budgets'][b].get('capture_at_20'))} / {_f(s['budgets'][b].get('capture_decision_at_20'))}"
                     if b in s["budgets"] else "-" for b in budgets]
            lines.append(f"| {arm} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def write_json(summary: Mapping[str, Any], cfg: Mapping[str, Any], path: Path, extra: Mapping[str, Any]) -> None:
    plain = {**extra, "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.items()}, "summary": summary}
    path.write_text(json.dumps(plain, indent=2, default=str))


def make_figures(summary: Mapping[str, Any], cfg: Mapping[str, Any], folder: Path) -> list[Path]:
    """One figure per task: normalized score against expert labels (log scale), a line and a 95% band per arm."""
    import matplotlib

    from torchrl_devdagger.evaluation.plots import _figure, _save

    folder.mkdir(parents=True, exist_ok=True)
    palette = matplotlib.colormaps["tab20"]  # one colour per arm, the same in every figure (the default cycle has 10)
    colours = {arm: palette(i % palette.N) for i, arm in enumerate(ARMS)}
    colours["random"] = "black"  # the reference every arm is compared with
    paths = []
    for task, per in summary.items():
        fig, axes = _figure(1, 1, (7.5, 4.0))
        ax = axes[0][0]
        for arm, s in per.items():
            cells = [s["budgets"][b] for b in cfg["budgets"][task] if b in s["budgets"]]
            if not cells:
                continue
            x = [c["labels"] for c in cells]
            y = [c["score"] for c in cells]
            half = [0.0 if math.isnan(c["ci95"]) else c["ci95"] for c in cells]
            line, = ax.plot(x, y, marker="o", label=arm, linestyle="--" if arm == "random" else "-",
                            color=colours.get(arm), linewidth=2.5 if arm == "random" else 1.5)
            ax.fill_between(x, [a - h for a, h in zip(y, half)], [a + h for a, h in zip(y, half)], color=line.get_color(), alpha=0.12)
        ax.set_xscale("log", base=2)
        ax.axhline(cfg["target"], color="grey", linewidth=0.8, linestyle=":")
        ax.set_xlabel("expert labels (log scale)")
        ax.set_ylabel("normalized score")
        ax.set_title(f"{task}: score against labels at equal budgets")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: the bands stay visible
        path = folder / f"{task}.png"
        _save(fig, path)
        paths.append(path)
    return paths


# ---------------------------------------------------------------- verify: re-run committed cells
def verify_jobs(reference: Path, cells: int, out: Path) -> tuple[list[Job], dict[str, dict[str, Any]]]:
    """``cells`` runs of a committed benchmark (``reference``: its ``label_efficiency.json``, with the csv beside
    it), spread over its rows, as jobs under ``out``; and the committed row of each job, by key."""
    committed = json.loads(reference.read_text())
    cfg = check_config({**committed["config"], "out": str(out), "quick": committed["config"].get("quick", False)})
    with open(reference.with_suffix(".csv")) as f:
        rows = sorted(csv.DictReader(f), key=lambda r: (r["task"], r["arm"], int(r["budget"]), int(r["seed"])))
    if not rows:
        raise ValueError(f"verify: {reference.with_suffix('.csv')} has no rows.")
    step = max(1, len(rows) // max(1, cells))
    picked = {f"{r['task']}/{r['arm']}/b{r['budget']}/seed{r['seed']}": r for r in rows[::step][:cells]}
    jobs = [j for j in make_jobs(cfg) if j.key in picked]
    return jobs, picked


def compare(committed: Mapping[str, Any], results: Mapping[str, Any]) -> dict[str, Any]:
    """Whether a re-run gives the committed row: the same labels and normalized score (to 1e-9)."""
    score = results.get("normalized_score")
    want = float(committed["normalized_score"]) if committed.get("normalized_score") not in (None, "") else None
    same_score = (score is None and want is None) or (score is not None and want is not None and abs(score - want) <= 1e-9)
    same_labels = int(results["expert_labels"]) == int(committed["expert_labels"])
    return {"expert_labels": [int(committed["expert_labels"]), int(results["expert_labels"])],
            "normalized_score": [want, score], "match": bool(same_score and same_labels)}
