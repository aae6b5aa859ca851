"""``cotwin train`` and ``cotwin compare``: the learning supervisors' training and the paper's comparison.

Each subcommand wraps an importable function (:func:`run_train`, :func:`run_compare`) that the tests call
directly; results print as tables for people and as one JSON object with ``--json``; progress bars go to
stderr.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import logging
import sys
from pathlib import Path

import numpy as np

__all__ = ["add_subcommands", "run_train", "run_compare", "paper_table", "format_paper_table", "AGENTS",
           "DEFAULT_COMPARE"]

log = logging.getLogger("cotwin.learn")

#: agent -> (algorithm module, task, task fields that differ from the preset's); each agent is also a
#: controller of the same name (controllers/drl.py) with its shipped checkpoint under that name
AGENTS = {"ddpg": ("ddpg", "pure", {}), "td3": ("td3", "pure", {}), "combo": ("ddpg", "combo", {}),
          "combo-priced": ("ddpg", "combo", {"empc_energy": "priced"})}
DEFAULT_COMPARE = "rule,empc,mpc,oracle,combo,ddpg,td3"
PAPER_COLUMNS = (("power_kw", "hvac_power_mean_kw", "hvac_power_std_kw"),
                 ("temperature_c", "temperature_mean_c", "temperature_std_c"),
                 ("rmse_k", "paper_rmse_k", "paper_rmse_std_k"))


# ---------------------------------------------------------------------------------------------
# train


def run_train(agent: str = "ddpg", scenario: str = "kolkata-summer", episodes: int | None = None, seed: int = 1,
              out: str | None = None, preset: str = "default", algo: str | None = None, progress: bool = False,
              test_days: int | None = None, empc_factory=None, on_eval=None, **overrides) -> dict:
    """Train ``agent`` (ddpg, td3, combo or combo-priced) and write the run folder ``out``; returns the summary
    dict (with the trained ``actor``). ``overrides``: hyperparameters by name, task fields as ``task_<name>``
    (they win over the agent's own task fields)."""
    import importlib

    if agent not in AGENTS:
        raise ValueError(f"agent must be one of {', '.join(AGENTS)}, got {agent!r}")
    module, task, task_fields = AGENTS[agent]
    if algo is not None:
        if algo not in ("ddpg", "td3"):
            raise ValueError(f"algo must be ddpg or td3, got {algo!r}")
        module = algo
    alg = importlib.import_module(f"controllers.{module}")
    over = {f"task_{k}": v for k, v in task_fields.items()}
    over.update({k: v for k, v in overrides.items() if v is not None})
    if episodes is not None:
        over["episodes"] = episodes
    hp = alg.preset(preset, "combo" if task == "combo" else agent, seed=seed, scenario=scenario, **over)
    return alg.train(hp, out, agent=agent, progress=progress, empc_factory=empc_factory, test_days=test_days,
                     on_eval=on_eval)


def _summary_public(s: dict) -> dict:
    return {k: v for k, v in s.items() if k not in ("actor", "final_state", "run")}


def cmd_train(args) -> int:
    over = {"num_envs": args.num_envs, "task_layout": args.layout, "task_features": args.features,
            "task_reward": args.reward, "task_comfort_weight_rs_per_kh": args.comfort_weight,
            "validation_days": args.validation_days}
    s = run_train(args.agent, args.scenario, args.episodes, args.seed, args.out, args.preset, args.algo,
                  progress=not args.json, test_days=args.test_days, **over)
    pub = _summary_public(s)
    if args.ship:
        if not args.out:
            raise ValueError("--ship needs --out (the run folder to ship from)")
        from controllers.runs import ship_checkpoint

        pub["shipped"] = str(ship_checkpoint(args.out, args.agent, args.scenario, pub))
    if args.json:
        print(json.dumps(pub, default=str))
        return 0
    from twin.kpi import format_kpi_table

    print(f"cotwin train: {args.agent} ({s['algorithm']}, preset {args.preset}) on {args.scenario}, seed {args.seed}: "
          f"{s['episodes']} episodes, {s['env_steps']} env steps, {s['updates']} updates in {s['wall_s']:.1f} s "
          f"({s['env_steps_per_s']:.0f} env steps/s); selected episode {s['selected_episode']}")
    runs = {}
    if s.get("validation_kpis"):
        runs["validation"] = s["validation_kpis"]
    if s.get("test_kpis"):
        runs["test"] = s["test_kpis"]
    if runs:
        print(format_kpi_table(runs, "KPIs of the selected actor"))
    if args.out:
        print(f"\nrun folder: {args.out}")
    if pub.get("shipped"):
        print(f"shipped to {pub['shipped']} (with kpis.json)")
    return 0


# ---------------------------------------------------------------------------------------------
# compare


def paper_table(kpis: dict[str, dict]) -> list[dict]:
    """The paper's table, one row per controller: mean and standard deviation of HVAC power [kW], of the
    zone-average temperature [C] and of the paper's "RMSE" [K]."""
    rows = []
    for name, k in kpis.items():
        row = {"controller": name}
        for col, mean, std in PAPER_COLUMNS:
            row[f"{col}_mean"] = k[mean]
            row[f"{col}_std"] = k[std]
        rows.append(row)
    return rows


def format_paper_table(rows: list[dict], title: str = "") -> str:
    """The paper's layout: a block of means, then a block of standard deviations."""
    w = max([len(r["controller"]) for r in rows] + [10]) + 2
    head = f"{'':<{w}}{'power [kW]':>12}{'T avg [C]':>12}{'RMSE [K]':>12}"
    lines = [title] if title else []
    lines += [head, "-" * len(head)]
    for label, suffix in (("mean", "_mean"), ("standard deviation", "_std")):
        lines.append(f"{label}")
        for r in rows:
            lines.append(f"{r['controller']:<{w}}" + "".join(f"{r[c + suffix]:>12.3f}" for c, _, _ in PAPER_COLUMNS))
    return "\n".join(lines)


def _markdown(rows: list[dict], cols: list[str]) -> str:
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(_cell(r.get(c)) for c in cols) + " |")
    return "\n".join(out) + "\n"


def _cell(v) -> str:
    if isinstance(v, float):
        return "nan" if v != v else f"{v:.3f}" if abs(v) < 1000 else f"{v:,.0f}"
    return "" if v is None else str(v)


def _write_csv(path: Path, rows: list[dict], cols: list[str]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: (f"{r[c]:.9g}" if isinstance(r.get(c), float) else r.get(c)) for c in cols})


def run_compare(scenario: str = "kolkata-summer", controllers: str | list[str] = DEFAULT_COMPARE,
                days: int | None = None, seed: int = 0, out: str | None = None, progress: bool = False,
                options: dict | None = None, dates: list[dt.date] | None = None) -> dict:
    """Every controller on the same held-out test days (the first ``days``, or ``dates``).

    Controllers that are not registered (or have no checkpoint) are skipped and listed under ``missing``.
    Returns ``{"scenario", "dates", "kpis": {name: kpis}, "paper_table": rows, "cost_ratio_to_oracle",
    "missing": {name: reason}, "figures": [paths], "trajectories": {name: Trajectory}}``.
    """
    from controllers.base import make_controller
    from twin.kpi import compute_kpis
    from twin.scenario import load_scenario
    from twin.sim import run_dates, simulate

    sc = load_scenario(scenario)
    names = [c.strip() for c in (controllers.split(",") if isinstance(controllers, str) else controllers) if c.strip()]
    if not names:
        raise ValueError("compare needs at least one controller")
    run = run_dates(sc, days, dates)
    kpis, trajs, missing, timing = {}, {}, {}, {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(names) * len(run) * sc.params.slots_per_day, desc="compare", unit="slot",
                   file=sys.stderr, dynamic_ncols=True)
    done = 0
    for name in names:
        try:
            ctrl = make_controller(name, **(options or {}).get(name, {}))
        except (ValueError, FileNotFoundError) as e:
            missing[name] = str(e)
            if bar is not None:
                bar.update(len(run) * sc.params.slots_per_day)
            continue

        def cb(i, total, base=done, label=name):
            if bar is not None:
                bar.n = base + i
                bar.set_postfix_str(label)
                bar.refresh()

        try:
            traj = simulate(sc, ctrl, dates=run, seed=seed, progress=cb)
        except FileNotFoundError as e:  # a learned controller without a checkpoint
            missing[name] = str(e)
            done += len(run) * sc.params.slots_per_day
            continue
        done += len(run) * sc.params.slots_per_day
        trajs[name] = traj
        kpis[name] = compute_kpis(traj)
        act = np.asarray(traj.columns.get("ctrl_act_ms", [np.nan]), float)
        timing[name] = {"act_ms_mean": float(np.nanmean(act)), "act_ms_max": float(np.nanmax(act))}
    if bar is not None:
        bar.close()
    oracle = kpis.get("oracle", {}).get("cost_rs")
    ratio = {n: (k["cost_rs"] / oracle if oracle else None) for n, k in kpis.items()}
    result = {"scenario": scenario, "dates": [d.isoformat() for d in run], "seed": seed, "kpis": kpis,
              "paper_table": paper_table(kpis), "cost_ratio_to_oracle": ratio, "missing": missing,
              "timing": timing, "figures": [], "trajectories": trajs}
    if out:
        result["figures"] = write_compare_outputs(result, Path(out), sc)
    return result


def kpi_rows(result: dict) -> tuple[list[dict], list[str]]:
    from twin.kpi import KPI_UNITS

    cols = ["controller"] + [k for k in KPI_UNITS if all(k in v for v in result["kpis"].values())]
    cols.append("cost_ratio_to_oracle")
    rows = []
    for name, k in result["kpis"].items():
        row = {"controller": name, **{c: k[c] for c in cols[1:-1]}}
        row["cost_ratio_to_oracle"] = result["cost_ratio_to_oracle"].get(name)
        rows.append(row)
    return rows, cols


def write_compare_outputs(result: dict, out: Path, scenario) -> list[str]:
    """The tables (Markdown and CSV) and the paper's figures (PNG) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    ptab = result["paper_table"]
    pcols = ["controller"] + [f"{c}{s}" for c, _, _ in PAPER_COLUMNS for s in ("_mean", "_std")]
    _write_csv(out / "paper_table.csv", ptab, pcols)
    (out / "paper_table.md").write_text(
        f"Paper's table, scenario {result['scenario']}, test days {result['dates'][0]} to {result['dates'][-1]} "
        f"(power: HVAC [kW]; T avg: zone-average temperature [C]; RMSE: the paper's band-violation measure [K], "
        f"19-25 C)\n\n" + _markdown(ptab, pcols))
    rows, cols = kpi_rows(result)
    _write_csv(out / "kpis.csv", rows, cols)
    (out / "kpis.md").write_text(f"Twin KPIs, scenario {result['scenario']}, {len(result['dates'])} test day(s)\n\n"
                                 + _markdown(rows, cols))
    (out / "compare.json").write_text(json.dumps(_public(result), indent=2, default=str))
    if not result["trajectories"]:
        return []
    return plot_compare(result, out, scenario)


def plot_compare(result: dict, out: Path, scenario) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from twin.kpi import PAPER_BAND_C, paper_rmse

    trajs = result["trajectories"]
    names = list(trajs)
    zones = list(scenario.zone_names)
    n = len(zones)
    colors = {nm: plt.cm.tab10(i % 10) for i, nm in enumerate(names)}
    files = []
    first = next(iter(trajs.values()))
    t_h = np.asarray(first["time_h"], float) + 0.5  # end of each slot
    lo, hi = np.asarray(first["comfort_lower_c"], float), np.asarray(first["comfort_upper_c"], float)
    cols = 4
    rows_ = int(np.ceil((n + 1) / cols))

    # temperatures: one panel per zone and the average, with the comfort band
    fig, axes = plt.subplots(rows_, cols, figsize=(4.2 * cols, 2.8 * rows_), sharex=True, squeeze=False)
    for i in range(n + 1):
        ax = axes.flat[i]
        ax.fill_between(t_h, lo, hi, step="pre", color="0.85", label="comfort band")
        for nm, tr in trajs.items():
            temp = tr.zones("zone_temperature_c")
            y = temp[:, i] if i < n else temp.mean(axis=1)
            ax.plot(t_h, y, lw=1.0, color=colors[nm], label=nm)
        ax.set_title(f"zone {zones[i]}" if i < n else "average of all zones", fontsize=9)
        ax.set_ylabel("T [C]")
        ax.grid(alpha=0.3)
    for j in range(n + 1, rows_ * cols):
        axes.flat[j].axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time [h]")
    axes.flat[n].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Zone temperatures, {result['scenario']}, test days from {result['dates'][0]}", fontsize=10)
    fig.tight_layout()
    p = out / "temperatures.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    files.append(str(p))

    # the paper's RMSE per 3-hour chunk, per zone and for all zones
    fig, axes = plt.subplots(rows_, cols, figsize=(4.2 * cols, 2.6 * rows_), sharex=True, squeeze=False)
    for nm, tr in trajs.items():
        _, _, chunks, per_zone = paper_rmse(tr.zones("zone_temperature_c"))
        x = (np.arange(len(chunks)) + 0.5) * 3.0
        for i in range(n + 1):
            y = per_zone[:, i] if i < n else chunks
            axes.flat[i].plot(x, y, "o-", ms=2.5, lw=1.0, color=colors[nm], label=nm)
    for i in range(n + 1):
        ax = axes.flat[i]
        ax.set_title(f"zone {zones[i]}" if i < n else "all zones", fontsize=9)
        ax.set_ylabel("RMSE [K]")
        ax.grid(alpha=0.3)
    for j in range(n + 1, rows_ * cols):
        axes.flat[j].axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time [h] (3-h chunks)")
    axes.flat[n].legend(fontsize=7)
    fig.suptitle(f"Paper's RMSE (band {PAPER_BAND_C[0]:.0f}-{PAPER_BAND_C[1]:.0f} C) per 3-hour chunk", fontsize=10)
    fig.tight_layout()
    p = out / "rmse_chunks.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    files.append(str(p))

    # power: HVAC power, grid import and battery, and the price
    fig, axes = plt.subplots(3, 1, figsize=(12, 7.5), sharex=True)
    for nm, tr in trajs.items():
        axes[0].plot(t_h, tr["hvac_kw"], lw=1.0, color=colors[nm], label=nm)
        axes[1].plot(t_h, np.asarray(tr["grid_import_kw"]) - np.asarray(tr["grid_export_kw"]), lw=1.0,
                     color=colors[nm], label=nm)
        axes[2].plot(t_h, tr["soc"], lw=1.0, color=colors[nm], label=nm)
    ax_p = axes[1].twinx()
    ax_p.plot(t_h, first["price_rs_per_kwh"], color="0.4", lw=0.8, ls=":", label="price")
    ax_p.set_ylabel("price [Rs/kWh]", color="0.4")
    axes[0].set_ylabel("HVAC power [kW]")
    axes[1].set_ylabel("grid import - export [kW]")
    axes[2].set_ylabel("battery SOC [-]")
    axes[2].set_xlabel("time [h]")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=len(names), loc="upper left")
    fig.suptitle(f"Power use, {result['scenario']}", fontsize=10)
    fig.tight_layout()
    p = out / "power.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    files.append(str(p))
    return files


def _public(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "trajectories"}


def cmd_compare(args) -> int:
    from twin.kpi import format_kpi_table

    options: dict[str, dict] = {}
    for item in args.checkpoint or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--checkpoint takes NAME=FOLDER, got {item!r}")
        options.setdefault(name, {})["checkpoint"] = path
    res = run_compare(args.scenario, args.controllers, days=args.days, seed=args.seed, out=args.out,
                      progress=not args.json and sys.stderr.isatty(), options=options)
    if args.json:
        print(json.dumps(_public(res), default=str))
        return 0 if res["kpis"] else 1
    d = res["dates"]
    print(format_paper_table(res["paper_table"], f"cotwin compare: scenario {args.scenario}, {len(d)} test day(s) "
                                                 f"{d[0]} to {d[-1]}, seed {args.seed}\n\nThe paper's table"))
    if res["kpis"]:
        print()
        print(format_kpi_table(res["kpis"], "Twin KPIs"))
        print()
        print("cost ratio to the oracle: " + ", ".join(
            f"{n} {r:.3f}" if r is not None else f"{n} -" for n, r in res["cost_ratio_to_oracle"].items()))
    for name, why in res["missing"].items():
        print(f"missing: {name}: {why}")
    if args.out:
        print(f"\ntables and figures: {args.out}")
    return 0 if res["kpis"] else 1


# ---------------------------------------------------------------------------------------------


def add_subcommands(sub, add_controller_args) -> None:
    s = sub.add_parser("train", help="train a learning supervisor (ddpg, td3, combo) and write a run folder")
    s.add_argument("--agent", choices=list(AGENTS), default="ddpg")
    s.add_argument("--scenario", default="kolkata-summer")
    s.add_argument("--episodes", type=int, help="training episodes (building-days); default: the preset's")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--out", help="run folder (hyperparameters, episodes CSV, curve PNG, checkpoint)")
    s.add_argument("--preset", choices=["default", "paper"], default="default")
    s.add_argument("--algo", choices=["ddpg", "td3"], help="algorithm for combo (default ddpg, as the paper)")
    s.add_argument("--num-envs", type=int, help="buildings stepped together")
    s.add_argument("--layout", choices=["central", "zone"], help="pure DRL: central or the paper's per-zone policy")
    s.add_argument("--features", choices=["paper", "rich"], help="state features")
    s.add_argument("--reward", choices=["paper", "env"], help="reward definition")
    s.add_argument("--comfort-weight", type=float, help="W in the env reward [Rs/(K h)]")
    s.add_argument("--validation-days", type=int, help="training days held out for model selection")
    s.add_argument("--test-days", type=int, help="test days to report at the end (default all, 0 none)")
    s.add_argument("--ship", action="store_true",
                   help="copy the selected checkpoint into controllers/checkpoints/<scenario>/<agent>/ with its KPIs")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("compare", help="every controller on the same test days: the paper's table, KPIs, figures")
    s.add_argument("--scenario", default="kolkata-summer")
    s.add_argument("--controllers", default=DEFAULT_COMPARE, help="comma-separated controller names")
    s.add_argument("--days", type=int, help="number of test days (default all)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--out", help="folder for the tables (Markdown, CSV) and figures (PNG)")
    s.add_argument("--checkpoint", action="append", metavar="NAME=FOLDER",
                   help="use this checkpoint folder for controller NAME (repeatable; default: the shipped ones)")
    s.set_defaults(func=cmd_compare)
