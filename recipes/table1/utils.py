"""Rows, jobs, tables and figures of ``recipes/table1/table1.py``.

Each method is a recipe config of ``recipes/conf`` plus overrides (``METHODS``); ``make_jobs``
turns the table config into one job per (protocol, method, seed); ``write_tables`` and
``make_figures`` turn the finished runs into ``table1.md``, ``table1.csv`` and the PNGs.
"""
from __future__ import annotations

import csv
import json
import math
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from compose import CONF  # noqa: F401 (the table's config folder)
from jobs import Job, JobOutcome

from torchrl_devdagger.evaluation import summarize
from torchrl_devdagger.factories import eval_seeds

PIX = ("env.from_pixels=true", "env.crop=null", "encoder=state_aux")  # the whole frame and the deep-kernel encoder these rows were measured with
# Visual DevDAgger: the expert drives (and labels) the first episode and a uniform random action
# replaces the executed one 20% of the time (DART-style), see docs/visual.md.
DEV = (*PIX, "gate.warmup_steps=100", "collector.random_action_prob=0.2")
# Visual DAgger labels all 1000 visited states: the novice is refitted after every 100-step
# episode (a DAgger iteration) and its encoder retrained when the dataset has tripled.
DAGGER = (*PIX, "collector.refit_every=100", "encoder.feature_growth=3", "+novice.pixels.warm_fit_iterations=10")


@dataclass(frozen=True)
class Method:
    """A table row: recipe, overrides, the paper's figures, and how its runs are scheduled."""

    title: str
    recipe: str | None  # None: a baseline policy (expert, random)
    overrides: tuple[str, ...] = ()
    paper: tuple[float, float] | None = None  # Table 1: (balanced duration, expert queries)
    visual: bool = False
    rate_from: str | None = None  # method whose measured query rate sets gate.rate
    quick: tuple[str, ...] = ()  # extra overrides under quick=true
    cost: float = 1.0
    curve: bool = True  # evaluate during training (learning curve)


METHODS: dict[str, Method] = {
    "expert": Method("PID expert", None, paper=None, cost=0.2, curve=False),
    "random": Method("Random policy", None, cost=0.1, curve=False),
    "state_il": Method("State-based IL (GP on expert demos)", "bc", paper=(67.1, 200.0), curve=False),
    "state_devdagger": Method("State-based DevDAgger", "devdagger", paper=(74.08, 178.4)),
    "visual_il": Method("Visual IL (1000 expert frames)", "bc", PIX, paper=(45.87, 1000.0), visual=True, cost=6, curve=False),
    "visual_dagger_0.995": Method("Visual vanilla DAgger (gamma = 0.995)", "dagger", (*DAGGER, "gate.gamma=0.995"),
                                  paper=(35.6, 1000.0), visual=True, cost=10),
    "visual_dagger_0.999": Method("Visual vanilla DAgger (gamma = 0.999)", "dagger", (*DAGGER, "gate.gamma=0.999"),
                                  paper=(45.3, 1000.0), visual=True, cost=10),
    "visual_devdagger": Method("Visual DevDAgger", "devdagger", DEV, paper=(43.15, 613.3), visual=True,
                               quick=("gate.warmup_steps=20",), cost=4),
    # ---- beyond the paper
    "state_random_gate": Method("State: random gate at DevDAgger's query rate", "devdagger", ("gate=random", "gate.warmup_steps=20"),
                                rate_from="state_devdagger"),
    "state_thrifty": Method("State: budgeted quantile gate (ThriftyDAgger-style) at DevDAgger's rate", "devdagger",
                            ("gate=quantile",), rate_from="state_devdagger"),
    "state_ensemble": Method("State: 5-MLP ensemble, spread gate at DevDAgger's rate (EnsembleDAgger-style)", "devdagger",
                             ("novice=ensemble", "gate=quantile", "gate.std=predictive"), rate_from="state_devdagger"),
    "visual_random_gate": Method("Visual: random gate at DevDAgger's query rate", "devdagger",
                                 (*DEV, "gate=random"), visual=True, rate_from="visual_devdagger",
                                 quick=("gate.warmup_steps=20",), cost=4),
    "visual_thrifty": Method("Visual: budgeted quantile gate at DevDAgger's rate", "devdagger",
                             (*DEV, "gate=quantile", "gate.warmup_steps=100"), visual=True, rate_from="visual_devdagger",
                             quick=("gate.warmup_steps=20",), cost=4),
    "visual_thrifty_budget": Method("Visual: budgeted quantile gate, 20% of steps after the warm-up", "devdagger",
                                    (*DEV, "gate=quantile", "gate.warmup_steps=100", "gate.rate=0.2"), visual=True,
                                    quick=("gate.warmup_steps=20",), cost=6),
    "visual_devdagger_paper_encoder": Method("Visual DevDAgger, the paper's encoder (no latent structure)", "devdagger",
                                             (*DEV, "encoder=paper"), visual=True, quick=("gate.warmup_steps=20",), cost=4),
    "visual_devdagger_spectral": Method("Visual DevDAgger, spectral-normalized residual encoder", "devdagger",
                                        (*DEV, "encoder=spectral"), visual=True, quick=("gate.warmup_steps=20",), cost=4),
    "visual_devdagger_self_supervised": Method("Visual DevDAgger, self-supervised (InfoNCE) encoder", "devdagger",
                                               (*DEV, "encoder=self_supervised"), visual=True, quick=("gate.warmup_steps=20",), cost=4),
}

QUICK = ("protocol.train_frames=60", "protocol.bc_demo_steps=60", "protocol.visual_bc_demo_steps=60",
         "diagnostics.episodes=1", "encoder.max_iterations=5")
PROTOCOLS = ("paper", "standard")


def protocols_of(value: str, field: str) -> list[str]:
    if value == "both":
        return list(PROTOCOLS)
    if value not in PROTOCOLS:
        raise ValueError(f"{field}={value!r}: choose paper, standard or both.")
    return [value]


def check_methods(names: Sequence[str], field: str) -> list[str]:
    names = list(names or [])
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise ValueError(f"{field}: unknown method(s) {unknown}; choose from {', '.join(METHODS)}.")
    return names


def _int(cfg: Mapping[str, Any], field: str, minimum: int) -> int:
    value = cfg.get(field)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{field}={value!r}: expected an integer >= {minimum}.")
    return value


def check_table_config(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The table config, checked before any run; quick mode applied."""
    cfg = dict(cfg)
    out = {
        "protocols": protocols_of(str(cfg.get("protocol")), "protocol"),
        "extra_protocols": protocols_of(str(cfg.get("extra_protocol")), "extra_protocol"),
        "methods": check_methods(cfg.get("methods"), "methods"),
        "extra_methods": check_methods(cfg.get("extra_methods"), "extra_methods"),
        "seeds": _int(cfg, "seeds", 1),
        "extra_seeds": _int(cfg, "extra_seeds", 1),
        "first_seed": _int(cfg, "first_seed", 0),
        "workers": _int(cfg, "workers", 1),
        "threads": _int(cfg, "threads", 1),
        "curve_episodes": _int(cfg, "curve_episodes", 1),
        "trials": None if cfg.get("trials") is None else _int(cfg, "trials", 1),
        "quick": bool(cfg.get("quick", False)),
        "rerun": bool(cfg.get("rerun", False)),
        "keep_checkpoints": bool(cfg.get("keep_checkpoints", False)),
        "figures": bool(cfg.get("figures", True)),
        "device": str(cfg.get("device", "cpu")),
        "curve_points": [float(p) for p in (cfg.get("curve_points") or [])],
        "curve_protocols": protocols_of(str(cfg.get("curve_protocol", "paper")), "curve_protocol"),
        "out": Path(str(cfg.get("out", "outputs/table1"))),
    }
    if out["device"] not in ("cpu", "cuda") and not out["device"].startswith("cuda:"):
        raise ValueError(f"device={out['device']!r}: choose cpu or cuda (cuda:<index>).")
    for p in out["curve_points"]:
        if not 0 < p <= 1:
            raise ValueError(f"curve_points: {p!r} is not a fraction in (0, 1] of the collection budget.")
    both = set(out["methods"]) & set(out["extra_methods"])
    if both:
        raise ValueError(f"methods and extra_methods both name {sorted(both)}: name each method once.")
    if out["quick"]:
        out.update(seeds=1, extra_seeds=1, trials=out["trials"] or 2, curve_points=[0.5] if out["curve_points"] else [],
                   curve_episodes=1)
    return out


def make_jobs(table: Mapping[str, Any]) -> list[Job]:
    """One job per (protocol, method, seed) of the table config (checked by :func:`check_table_config`)."""
    runs = table["out"] / "runs"
    plan = [(p, m, table["seeds"]) for p in table["protocols"] for m in table["methods"]]
    plan += [(p, m, table["extra_seeds"]) for p in table["extra_protocols"] for m in table["extra_methods"]]
    selected = {(p, m) for p, m, _ in plan}
    jobs = []
    for protocol, name, n_seeds in plan:
        method = METHODS[name]
        if method.rate_from is not None and (protocol, method.rate_from) not in selected:
            raise ValueError(f"{name} takes its query rate from {method.rate_from}: add {method.rate_from} to the "
                             f"{protocol} protocol's methods, or drop {name}.")
        for seed in range(table["first_seed"], table["first_seed"] + n_seeds):
            overrides = [f"protocol={protocol}"]
            if method.recipe is not None:
                overrides += [*method.overrides, "evaluation.baselines=false"]
                if table["device"] != "cpu":
                    overrides.append(f"device={table['device']}")
                if method.curve and table["curve_points"] and protocol in table["curve_protocols"]:
                    points = ",".join(f"{p:g}" for p in table["curve_points"])
                    overrides += [f"evaluation.curve_points=[{points}]", f"evaluation.curve_episodes={table['curve_episodes']}"]
                if seed == table["first_seed"] and table["figures"] and name in ("state_devdagger", "visual_devdagger"):
                    overrides.append("diagnostics.figures=true")
                if table["quick"]:
                    overrides += [*QUICK, *method.quick]
            if table["trials"] is not None:
                overrides.append(f"protocol.eval_episodes={table['trials']}")
            cost = method.cost * (1.5 if protocol == "standard" and method.visual else 1.0)
            jobs.append(Job(
                key=f"{protocol}/{name}/seed{seed}", group=f"{protocol}/{name}", seed=seed,
                run_dir=str(runs / protocol / name / f"seed{seed}"), recipe=method.recipe, overrides=tuple(overrides),
                baseline=name if method.recipe is None else None,
                rate_from=f"{protocol}/{method.rate_from}" if method.rate_from else None, cost=cost,
            ))
    return jobs


def clear_runs(jobs: Sequence[Job]) -> None:
    """Removes the run folders of ``jobs`` (``rerun=true``)."""
    for job in jobs:
        shutil.rmtree(job.run_dir, ignore_errors=True)


# ---------------------------------------------------------------- tables
@dataclass
class RowSummary:
    protocol: str
    name: str
    method: Method
    runs: list[dict[str, Any]]
    failed: int

    @property
    def stats(self):
        return summarize([x for r in self.runs for x in r["novice"]["episode_lengths"]])

    def mean(self, field: str, default: float = 0.0) -> float:
        values = [float(r.get(field, default)) for r in self.runs]
        return sum(values) / len(values)

    @property
    def minutes(self) -> float:
        return sum(r["train"].get("wall_seconds", 0.0) for r in self.runs) / len(self.runs) / 60


def summarize_rows(jobs: Sequence[Job], outcomes: Mapping[str, JobOutcome]) -> list[RowSummary]:
    rows: dict[str, RowSummary] = {}
    for job in jobs:
        protocol, name = job.group.split("/", 1)
        row = rows.setdefault(job.group, RowSummary(protocol, name, METHODS[name], [], 0))
        outcome = outcomes.get(job.key)
        if outcome is None or outcome.error or outcome.results is None:
            row.failed += 1
        else:
            row.runs.append(outcome.results)
    return list(rows.values())


def _fmt_row(row: RowSummary, *, paper_column: bool) -> str:
    if not row.runs:
        cells = [row.method.title, f"all {row.failed} runs failed", "-", "-"]
    else:
        s = row.stats
        labels = "-" if row.method.recipe is None else f"{row.mean('expert_labels'):.1f} ({row.mean('forced_labels'):.1f})"
        title = row.method.title + (f" ({row.failed} of {row.failed + len(row.runs)} runs failed)" if row.failed else "")
        cells = [title, f"{s.mean_balanced_duration:.1f} +- {s.ci95:.1f}", str(len(s.episode_lengths)), labels]
    if paper_column:
        cells.append(f"{row.method.paper[0]:g} with {row.method.paper[1]:g}" if row.method.paper else "-")
    cells.append("-" if row.method.recipe is None or not row.runs else f"{row.minutes:.1f}")
    return "| " + " | ".join(cells) + " |"


TITLES = {("paper", False): "Paper protocol: the paper's Table 1",
          ("standard", False): "Standard protocol (CartPole-v1 as shipped): the same rows",
          ("paper", True): "Paper protocol: beyond the paper",
          ("standard", True): "Standard protocol: beyond the paper"}


def format_tables(rows: Sequence[RowSummary], *, header: str, extra_methods: Sequence[str] = ()) -> str:
    """``table1.md``: per protocol, the Table 1 rows beside the paper's figures, then the extra rows."""
    lines = [header, ""]
    for protocol in PROTOCOLS:
        for extra in (False, True):
            selected = [r for r in rows if r.protocol == protocol and (r.name in extra_methods) == extra]
            if not selected:
                continue
            paper = protocol == "paper" and not extra
            cols = ["row", "balanced duration (95% CI)", "episodes", "expert labels (warm-up)",
                    *(["paper (duration with queries)"] if paper else []), "minutes a run"]
            lines += [f"### {TITLES[(protocol, extra)]}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            lines += [_fmt_row(r, paper_column=paper) for r in selected]
            lines.append("")
    return "\n".join(lines)


def write_csv(rows: Sequence[RowSummary], path: Path) -> None:
    """``table1.csv``: one line per evaluation episode (trial) of every run."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["protocol", "method", "seed", "trial", "eval_seed", "balanced_duration", "expert_labels",
                         "forced_labels", "train_seconds"])
        for row in rows:
            for run in row.runs:
                seeds = run.get("eval_seeds") or eval_seeds(run["seed"], len(run["novice"]["episode_lengths"]))
                for trial, (s, length) in enumerate(zip(seeds, run["novice"]["episode_lengths"])):
                    writer.writerow([row.protocol, row.name, run["seed"], trial, s, length, run["expert_labels"],
                                     run.get("forced_labels", 0), round(run["train"].get("wall_seconds", 0.0), 2)])


def write_json(rows: Sequence[RowSummary], path: Path) -> None:
    payload = []
    for r in rows:
        entry = {"protocol": r.protocol, "method": r.name, "title": r.method.title, "runs": len(r.runs), "failed": r.failed}
        if r.runs:
            s = r.stats
            entry.update(mean=s.mean_balanced_duration, ci95=s.ci95, episodes=len(s.episode_lengths),
                         expert_labels=r.mean("expert_labels"), forced_labels=r.mean("forced_labels"), minutes=r.minutes,
                         paper=list(r.method.paper) if r.method.paper else None)
            cal = [run["calibration"] for run in r.runs if run.get("calibration")]
            if cal:
                entry["calibration"] = {k: sum(c[k] for c in cal) / len(cal) for k in
                                        ("spearman_std_error", "auroc_far_near", "coverage_1sigma", "coverage_2sigma") if k in cal[0]}
        payload.append(entry)
    path.write_text(json.dumps(payload, indent=2))


# ---------------------------------------------------------------- figures
def make_figures(rows: Sequence[RowSummary], out: Path, *, first_seed: int) -> list[Path]:
    """Fig. 5 and Fig. 7 (copied from the first seed's runs), learning curves, query rate and threshold."""
    from torchrl_devdagger.evaluation.plots import plot_learning_curves, plot_query_rates

    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    written = []
    for name, source, target in (("state_devdagger", "uncertainty_map.png", "fig5_state_uncertainty.png"),
                                 ("visual_devdagger", "latent_space.png", "fig7_visual_latent_space.png"),
                                 ("visual_devdagger", "calibration.png", "visual_devdagger_calibration.png")):
        src = out / "runs" / "paper" / name / f"seed{first_seed}" / source
        if src.exists():
            shutil.copyfile(src, figures / target)
            written.append(figures / target)
    for protocol in PROTOCOLS:
        curves = {}
        for r in rows:
            if r.protocol != protocol or r.method.recipe is None or not r.runs:
                continue
            curves[r.method.title] = _mean_curve([run.get("curve") or [] for run in r.runs], r)
        if curves:
            written.append(plot_learning_curves(curves, figures / f"learning_curves_{protocol}.png",
                                                title=f"{protocol} protocol: balanced duration against expert labels"))
        series = {}
        for r in rows:
            if r.protocol != protocol or r.method.recipe != "devdagger" or not r.runs:
                continue
            series[r.method.title] = _mean_query_series(r.runs)
        if series:
            written.append(plot_query_rates(series, figures / f"query_rate_{protocol}.png",
                                            title=f"{protocol} protocol: query rate and threshold during collection"))
    return written


def _mean_curve(curves: Sequence[Sequence[Mapping[str, float]]], row: RowSummary) -> list[tuple[float, float]]:
    """The seeds' curves averaged point by point (x: mean labels, y: mean balanced duration)."""
    if not curves or not all(curves):
        s = row.stats
        return [(row.mean("expert_labels"), s.mean_balanced_duration)]
    n = min(len(c) for c in curves)
    return [(sum(c[i]["expert_labels"] for c in curves) / len(curves),
             sum(c[i]["mean_balanced_duration"] for c in curves) / len(curves)) for i in range(n)]


def _mean_query_series(runs: Sequence[Mapping[str, Any]]) -> dict[str, list[float]]:
    n = min(len(r["train"]["labels_per_batch"]) for r in runs)
    frames = runs[0]["train"]["frames"]
    batch = frames / max(len(runs[0]["train"]["labels_per_batch"]), 1)
    labels = [sum(r["train"]["labels_per_batch"][i] for r in runs) / len(runs) for i in range(n)]
    thresholds = []
    for i in range(n):
        values = [r["train"]["thresholds"][i] for r in runs if i < len(r["train"]["thresholds"])]
        values = [v for v in values if v is not None and math.isfinite(v)]
        thresholds.append(sum(values) / len(values) if values else math.nan)
    return {"steps": [batch * (i + 1) for i in range(n)], "rate": [x / batch for x in labels], "threshold": thresholds}
