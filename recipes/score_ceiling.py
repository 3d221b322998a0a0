"""How well could any score that reads what a novice sees rank its mistakes? The ceiling, learned from labels.

For each finished run folder (``results.json`` and ``novice.pt`` of ``recipes/devdagger/devdagger.py``), the
script collects ``--episodes`` held-out episodes the way the calibration diagnostics do (the expert acts,
a uniform random action replaces its own with the run's ``diagnostics.random_action_prob``; seeds disjoint
from training, evaluation and the diagnostics), predicts with the saved novice, and compares on the last
``--test-episodes`` of them:

- the label-free scores a gate can use: the std it reads, P(wrong action) (the decision gate's score) and,
  for a sign action, the margin ``-|loc|``;
- a score learned from the expert's labels on ``n`` rows of the other episodes
  (:func:`~torchrl_devdagger.evaluation.learned_ceiling.score_ceiling`), reading what the novice's input shows
  and the novice's mean. ``--inputs previous_state`` (the default from pixels on cart-pole): the state one
  step earlier, which is what two stacked frames of an explicit-Euler cart-pole show (both steps' positions);
  ``state``: the state now (a state novice's input).

Each is judged by the visual-uncertainty issue's figures: Spearman with ``|error|`` and capture@20 of the
cost-weighted mistakes. Writes ``score_ceiling.json`` and ``score_ceiling.png`` to ``--out``.

Usage::

    python recipes/devdagger/devdagger.py protocol=paper env.from_pixels=true seed=0 hydra.run.dir=outputs/se_s0
    python recipes/score_ceiling.py outputs/se_s0 [more run folders] --out outputs/score_ceiling
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import torch

from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.dagger import mistake_costs, wrong_action_probability
from torchrl_devdagger.evaluation import collect_heldout_states, spearman
from torchrl_devdagger.evaluation.calibration import capture_at
from torchrl_devdagger.evaluation.diagnostics import labelling_expert
from torchrl_devdagger.evaluation.learned_ceiling import plot_score_ceiling, previous_rows, score_ceiling
from torchrl_devdagger.factories import eval_seeds, make_expert, make_task_env, probe
from torchrl_devdagger.modules import GPPolicy

#: The held-out episodes of this script: seeds disjoint from training (s, 1000 s + i), evaluation (1e6) and the
#: calibration diagnostics (2e6).
SCORE_CEILING_SEED_OFFSET = 3_000_000
INPUTS = ("previous_state", "state")


def parse_sizes(text: str) -> list[int | None]:
    """``"20,100,all"`` -> ``[20, 100, None]``."""
    sizes = []
    for part in text.split(","):
        part = part.strip()
        if part == "all":
            sizes.append(None)
        elif part.isdigit() and int(part) >= 2:
            sizes.append(int(part))
        else:
            raise SystemExit(f"--sizes: {part!r} is not allowed; give labelled-row counts >= 2 or 'all', comma-separated.")
    return sizes


def heldout_rows(cfg: RecipeConfig, episodes: int, state_key: str):
    """The run's held-out episodes, labelled by its expert at every step (as the calibration diagnostics label them)."""
    interface = probe(cfg.task, cfg.env)
    if interface.expert_key != "expert_action" and interface.num_actions is not None:
        raise SystemExit(f"task {cfg.task.name!r}: its expert writes only a discrete action, no label to measure errors against.")
    seeds = eval_seeds(cfg.seed, episodes, offset=SCORE_CEILING_SEED_OFFSET)
    held = collect_heldout_states(
        lambda s: make_task_env(cfg.task, cfg.env, max_steps=cfg.protocol.max_steps, seed=s), seeds, cfg.protocol.max_steps,
        expert=labelling_expert(make_expert(cfg.expert, cfg.task), interface.expert_key),
        behaviour_random_prob=cfg.diagnostics.random_action_prob, observation_key=state_key,
    )
    return held, interface


def measure(run_dir: Path, episodes: int, test_episodes: int, sizes, inputs: str | None, seed: int) -> dict:
    """The label-free scores and the learned ceiling of one run folder."""
    for name in ("results.json", "novice.pt"):
        if not (run_dir / name).is_file():
            raise SystemExit(f"{run_dir}: no {name}; pass the folder of a finished recipes/devdagger/devdagger.py run.")
    results = json.loads((run_dir / "results.json").read_text())
    cfg = RecipeConfig.from_dict(results["config"])
    inputs = inputs or ("previous_state" if cfg.env.from_pixels and cfg.task.is_cartpole else "state")
    state_key = "observation" if cfg.input_key == "pixels" else cfg.input_key  # the ground-truth state
    held, interface = heldout_rows(cfg, episodes, state_key)
    gp = GPPolicy.load(run_dir / "novice.pt")  # weights only: torch.load(weights_only=True)
    with torch.no_grad():
        loc, scale, latent = gp.predict(held.get(cfg.input_key))
    std = latent if getattr(cfg.gate, "std", None) == "latent" else scale
    label = held.get("expert_action").to(torch.float64).reshape(loc.shape)
    loc, std = loc.to(torch.float64), std.to(torch.float64)
    error = (loc - label).abs().mean(-1)
    cost, wrong = mistake_costs(loc, label, interface.action_mapping)
    episode = held.get("episode").reshape(-1)
    last = torch.unique(episode)[-test_episodes:]
    test = torch.isin(episode, last)
    state = held.get(state_key).to(torch.float64).reshape(episode.shape[0], -1)
    seen = previous_rows(state, episode) if inputs == "previous_state" else state
    label_free = {"the gate's std": std.amax(-1), "P(wrong action)": wrong_action_probability(loc, std, interface.action_mapping).reshape(-1)}
    if interface.action_mapping == "discrete":
        label_free["margin -|loc|"] = -loc[:, 0].abs()
    label_free = {name: {"spearman": spearman(s[test], error[test]), "capture": capture_at(s[test], cost[test], 0.2)}
                  for name, s in label_free.items()}
    oracle = {"|error| itself": {"spearman": 1.0, "capture": capture_at(error[test], cost[test], 0.2)},
              "the cost itself": {"spearman": spearman(cost[test], error[test]), "capture": 1.0}}
    points = score_ceiling(torch.cat([seen, loc], -1), error, cost, test, sizes=sizes, seed=seed)
    return {"run": str(run_dir), "commit": results.get("commit"), "seed": cfg.seed, "labels": results.get("expert_labels"),
            "gate": cfg.gate.name, "encoder": cfg.encoder.objective if cfg.env.from_pixels else None, "inputs": inputs,
            "rows": int(test.numel()), "test_rows": int(test.sum()), "test_mistakes": int(wrong[test].sum()),
            "label_free": label_free, "oracle": oracle, "points": points}


def print_run(m: dict) -> None:
    print(f"\n{m['run']} (seed {m['seed']}, gate {m['gate']}, {m['labels']} labels; {m['test_rows']} test rows, "
          f"{m['test_mistakes']} mistakes; inputs {m['inputs']} + the novice's mean)")
    print(f"  {'score':44s} {'spearman':>9s} {'capture@20':>11s}")
    for name, v in {**m["label_free"], **m["oracle"]}.items():
        print(f"  {name:44s} {v['spearman']:+9.3f} {v['capture']:11.3f}")
    for p in m["points"]:
        print(f"  {'learned on ' + str(p['labelled']) + ' labels, fit to ' + p['target']:44s} {p['spearman']:+9.3f} {p['capture']:11.3f}")


def summary(runs: list[dict]) -> dict:
    """Mean and range over runs of every figure (the learned one by its position in --sizes)."""
    def stats(values):
        values = [v for v in values if math.isfinite(v)]
        return {"mean": sum(values) / len(values), "min": min(values), "max": max(values), "n": len(values)} if values else None
    out = {}
    for name in runs[0]["label_free"]:
        out[name] = {f: stats([r["label_free"][name][f] for r in runs if name in r["label_free"]]) for f in ("spearman", "capture")}
    for name in runs[0]["oracle"]:
        out[name] = {f: stats([r["oracle"][name][f] for r in runs]) for f in ("spearman", "capture")}
    for i, p in enumerate(runs[0]["points"]):
        counts = sorted({r["points"][i]["labelled"] for r in runs})
        n = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
        out[f"learned on {n} labels, fit to {p['target']}"] = {f: stats([r["points"][i][f] for r in runs]) for f in ("spearman", "capture")}
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished run folders (results.json, novice.pt)")
    parser.add_argument("--episodes", type=int, default=100, help="held-out episodes a run (default 100)")
    parser.add_argument("--test-episodes", type=int, default=40, help="of them, the last ones the figures are measured on (default 40)")
    parser.add_argument("--sizes", default="20,100,300,1000,all", help="labelled rows of the learned score (default 20,100,300,1000,all)")
    parser.add_argument("--inputs", choices=INPUTS, default=None, help="what the learned score reads besides the novice's mean")
    parser.add_argument("--seed", type=int, default=0, help="the row draws and the regressors' seed")
    parser.add_argument("--out", type=Path, default=Path("outputs/score_ceiling"))
    args = parser.parse_args(argv)
    if not 2 <= args.test_episodes < args.episodes:
        raise SystemExit(f"--test-episodes={args.test_episodes} is not allowed: it must be at least 2 and below --episodes={args.episodes}.")
    sizes = parse_sizes(args.sizes)
    torch.set_num_threads(1)
    runs = []
    for run_dir in args.runs:
        runs.append(measure(run_dir, args.episodes, args.test_episodes, sizes, args.inputs, args.seed))
        print_run(runs[-1])
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"episodes": args.episodes, "test_episodes": args.test_episodes, "sizes": args.sizes, "seed": args.seed,
              "runs": runs, "summary": summary(runs)}
    (args.out / "score_ceiling.json").write_text(json.dumps(report, indent=1))
    print(f"\nover {len(runs)} runs (mean [min, max]):")
    for name, figures in report["summary"].items():
        text = "  ".join(f"{f} {v['mean']:+.3f} [{v['min']:+.3f}, {v['max']:+.3f}]" for f, v in figures.items() if v)
        print(f"  {name:60s} {text}")
    plot_score_ceiling({r["run"]: r for r in runs},  # keyed by folder: two runs may share a seed
                       args.out / "score_ceiling.png",
                       title=f"What a score could reach: {len(runs)} runs, {args.test_episodes} test episodes each")
    print(f"wrote {args.out / 'score_ceiling.json'} and {args.out / 'score_ceiling.png'}")


if __name__ == "__main__":
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    sys.exit(main())
