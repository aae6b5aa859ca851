"""The learning recipe's design choices, decided on the validation days only.

Each variant is the default recipe with one change (the paper's per-zone layout against a central
policy, the net-load battery map against the paper's power map, the SOC shaping on or off, the comfort
weight, the feature set; Combo on the paper's kWh eMPC against the priced eMPC). Each is trained with
the same budget and seed, its actor selected on the scenario's validation days, and reported by the
validation KPIs of that selected actor: the test days are not touched (they give the final table only,
``cotwin compare``). A run folder that already holds a ``summary.json`` is read instead of retrained.
Prints a table, writes a figure of the validation curves, then one JSON line.

    python benchmarks/bench_design.py [--variants default central ...] [--seeds 1] [--out runs/design]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

#: variant -> (agent, overrides of the default recipe)
VARIANTS = {
    "default": ("ddpg", {}),
    "central": ("ddpg", {"task_layout": "central"}),
    "battery-power": ("ddpg", {"task_battery_mode": "power"}),
    "no-shaping": ("ddpg", {"task_soc_shaping": False}),
    "w60": ("ddpg", {"task_comfort_weight_rs_per_kh": 60.0}),
    "paper-features": ("ddpg", {"task_features": "paper"}),
    "td3": ("td3", {}),
    "combo": ("combo", {}),
    "combo-priced": ("combo-priced", {}),
}


def run_variant(name: str, seed: int, out: Path, scenario: str) -> dict:
    from controllers.runs import run_train

    folder = out / f"{name}-seed{seed}"
    agent, over = VARIANTS[name]
    if (folder / "summary.json").exists():
        s = json.loads((folder / "summary.json").read_text())
        evals = list(_csv(folder / "evaluations.csv"))
    else:
        s = run_train(agent, scenario, seed=seed, out=str(folder), progress=True, test_days=0, **over)
        evals = s["run"].evaluations
    k = s["validation_kpis"]
    return {"variant": name, "agent": agent, "seed": seed, "train_s": s["train_s"],
            "selected_episode": s["selected_episode"], "val_total_cost_rs": k["total_cost_rs"],
            "val_cost_rs": k["cost_rs"], "val_tdis_kh": k["tdis_kh"],
            "val_score_w40_rs": k["total_cost_rs"] + 40.0 * k["tdis_kh"],
            "curve": [(float(e["episode"]), float(e["val_total_cost_rs"]), float(e["val_tdis_kh"])) for e in evals]}


def _csv(path: Path):
    import csv

    with open(path) as f:
        yield from csv.DictReader(f)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--scenario", default="kolkata-summer")
    ap.add_argument("--out", default="runs/design", help="run folders (reused when they hold summary.json)")
    ap.add_argument("--figure", default=str(Path(__file__).resolve().parents[1] / "docs" / "figures" /
                                             "design_validation.png"))
    args = ap.parse_args(argv)
    out = Path(args.out)
    results = [run_variant(v, seed, out, args.scenario) for v in args.variants for seed in args.seeds]

    print(f"design choices on {args.scenario}'s validation days (the selected actor of each run)")
    print(f"{'variant':<16}{'seed':>5}{'total cost [Rs]':>17}{'tdis [K h]':>12}{'cost + 40 tdis':>16}{'selected':>10}")
    for r in results:
        print(f"{r['variant']:<16}{r['seed']:>5}{r['val_total_cost_rs']:>17,.0f}{r['val_tdis_kh']:>12.2f}"
              f"{r['val_score_w40_rs']:>16,.0f}{r['selected_episode']:>10}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 3.8))
    for r in results:
        if not r["curve"]:
            continue
        ep, cost, tdis = zip(*r["curve"], strict=True)
        lab = f"{r['variant']} s{r['seed']}"
        ax[0].plot(ep, cost, "o-", ms=3, alpha=0.8, label=lab)
        ax[1].plot(ep, tdis, "o-", ms=3, alpha=0.8, label=lab)
    ax[0].set(xlabel="episode", ylabel="validation total cost [Rs]", title="validation days (held out)")
    ax[1].set(xlabel="episode", ylabel="validation tdis [K h]", yscale="symlog")
    for a in ax:
        a.grid(alpha=0.3)
    ax[1].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=110)
    print(json.dumps({"scenario": args.scenario, "results": [{k: v for k, v in r.items() if k != "curve"}
                                                             for r in results], "figure": args.figure}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
