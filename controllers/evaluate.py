"""Evaluation of supervisors: every controller on the same days, the twin's KPIs, the paper's table, cost
ratios to the perfect-foresight oracle, and the comparison figures. ``cotwin compare`` is a thin command
line over :func:`run_compare`.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import logging
import sys
from pathlib import Path

import numpy as np

from twin.scenario import Scenario

from .registry import controller_entries

__all__ = ["run_compare", "paper_table", "format_paper_table", "kpi_rows", "write_compare_outputs", "plot_compare",
           "default_compare", "PAPER_COLUMNS", "public_result", "run_front", "plot_front", "lower_front",
           "cost_at_tdis", "FRONT_SWEEPS"]

log = logging.getLogger(__name__)

PAPER_COLUMNS = (("power_kw", "hvac_power_mean_kw", "hvac_power_std_kw"),
                 ("temperature_c", "temperature_mean_c", "temperature_std_c"),
                 ("rmse_k", "paper_rmse_k", "paper_rmse_std_k"))


def default_compare() -> str:
    """The controllers ``cotwin compare`` runs when none are named (the registry's ``in_compare`` ones)."""
    return ",".join(name for name, e in controller_entries().items() if e.in_compare)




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


def run_compare(scenario: str = "kolkata-summer", controllers: str | list[str] | None = None,
                days: int | None = None, seed: int = 0, out: str | None = None, progress: bool = False,
                options: dict | None = None, dates: list[dt.date] | None = None, split: str = "test",
                model: str | dict | None = None) -> dict:
    """Every controller on the same held-out days: the first ``days`` of the ``split`` (``test``, the final
    figures; ``validation``, the days design choices are made on), or ``dates``.

    ``scenario`` is a name, a path or a :class:`twin.scenario.Scenario` (a member of a building family);
    ``model`` a model file (``cotwin calibrate``) or a ``[model]`` table the model-based controllers are told
    instead of the scenario's own.

    Controllers that are not registered (or have no checkpoint) are skipped and listed under ``missing``.
    Returns ``{"scenario", "dates", "kpis": {name: kpis}, "paper_table": rows, "cost_ratio_to_oracle",
    "missing": {name: reason}, "figures": [paths], "trajectories": {name: Trajectory}}``.
    """
    from twin.kpi import compute_kpis
    from twin.scenario import load_scenario
    from twin.sim import run_dates, simulate

    from .registry import controller_label, make_controller

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if model is not None:
        sc = sc.with_model(model)
    scenario = sc.name
    controllers = default_compare() if controllers is None else controllers
    names = [c.strip() for c in (controllers.split(",") if isinstance(controllers, str) else controllers) if c.strip()]
    if not names:
        raise ValueError("compare needs at least one controller")
    run = run_dates(sc, days, dates, split)
    kpis, trajs, missing, timing = {}, {}, {}, {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(names) * len(run) * sc.params.slots_per_day, desc="compare", unit="slot",
                   file=sys.stderr, dynamic_ncols=True)
    done = 0
    for spec in names:
        name = spec
        try:
            name = controller_label(spec)  # an outside policy LABEL=SPEC is listed as LABEL
            ctrl = make_controller(spec, **(options or {}).get(name, {}))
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
    # rankings use the total cost: energy plus unserved energy at the value of lost load
    oracle = kpis.get("oracle", {}).get("total_cost_rs")
    ratio = {n: (k["total_cost_rs"] / oracle if oracle else None) for n, k in kpis.items()}
    result = {"scenario": scenario, "split": "dates" if dates is not None else split,
              "dates": [d.isoformat() for d in run], "seed": seed, "kpis": kpis,
              "paper_table": paper_table(kpis), "cost_ratio_to_oracle": ratio, "missing": missing,
              "timing": timing, "figures": [], "trajectories": trajs}
    result["model"] = sc.model_source
    if out:
        result["figures"] = write_compare_outputs(result, Path(out), sc)
    return result


def run_compare_family(scenario: str | Scenario = "kolkata-summer", n: int = 4, family_seed: int = 0,
                       **kwargs) -> dict:
    """:func:`run_compare` on each of ``n`` members of the building family of ``family_seed`` around the
    scenario (:func:`twin.family.building_family`), on the same days. Returns ``{"scenario", "family_seed",
    "members": [compare results without trajectories], "mean": {controller: {kpi: mean over members}}}``;
    a controller missing on any member is left out of the mean."""
    from twin.family import building_family
    from twin.scenario import load_scenario

    base = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    out = kwargs.pop("out", None)
    members = []
    for i, member in enumerate(building_family(base, n, family_seed)):
        res = run_compare(member, out=str(Path(out) / f"member{i}") if out else None, **kwargs)
        res.pop("trajectories", None)
        res["factors"] = member.raw["family"]["factors"]
        members.append(res)
    names = [c for c in members[0]["kpis"] if all(c in m["kpis"] for m in members)]
    mean = {c: {k: float(np.mean([m["kpis"][c][k] for m in members]))
                for k in members[0]["kpis"][c] if isinstance(members[0]["kpis"][c][k], (int, float))}
            for c in names}
    return {"scenario": base.name, "family_seed": int(family_seed), "n": int(n), "members": members, "mean": mean}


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
        f"Paper's table, scenario {result['scenario']}, {result.get('split', 'test')} days {result['dates'][0]} to "
        f"{result['dates'][-1]} "
        f"(power: HVAC [kW]; T avg: zone-average temperature [C]; RMSE: the paper's band-violation measure [K], "
        f"19-25 C)\n\n" + _markdown(ptab, pcols))
    rows, cols = kpi_rows(result)
    _write_csv(out / "kpis.csv", rows, cols)
    (out / "kpis.md").write_text(f"Twin KPIs, scenario {result['scenario']}, {len(result['dates'])} "
                                 f"{result.get('split', 'test')} day(s)\n\n"
                                 + _markdown(rows, cols))
    (out / "compare.json").write_text(json.dumps(public_result(result), indent=2, default=str))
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
    fig.suptitle(f"Zone temperatures, {result['scenario']}, {result.get('split', 'test')} days from "
                 f"{result['dates'][0]}", fontsize=10)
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


def public_result(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "trajectories"}


# ---------------------------------------------------------------------------------------------
# cost-comfort fronts

#: the settings each tunable controller is swept over for its front (constructor options)
FRONT_SWEEPS: dict[str, list[dict]] = {
    "oracle": [{"comfort_weight_rs_per_kh": w} for w in (2.0, 10.0, 50.0)] + [{"hard": True}],
    "mpc": [{"comfort_weight_rs_per_kh": w, "back_off_k": b} for w in (10.0, 50.0, 400.0) for b in (0.0, 0.1, 0.3)],
    "empc": [{"w_c": w, "w_e": round(1.0 - w, 3)} for w in (0.2, 0.5, 0.8)],
    "empc-priced": [{"w_c": w, "w_e": round(1.0 - w, 3)} for w in (0.2, 0.5, 0.8)],
    "rule": [{"deadband_k": d} for d in (0.5, 1.0, 2.0)],
}


def lower_front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The lower-left boundary of (tdis, cost) points: each kept point is cheaper than every point of
    lower or equal discomfort (sorted by tdis)."""
    out: list[tuple[float, float]] = []
    for t, c in sorted(points):
        if not out or c < out[-1][1]:
            out.append((t, c))
    return out


def cost_at_tdis(front: list[tuple[float, float]], tdis: float) -> float:
    """The front's total cost at a discomfort ``tdis`` [Rs]: piecewise linear between its points, the
    cheapest point's cost beyond its largest tdis, and (below its smallest tdis) the cost of its most
    comfortable point (a lower bound there: being more comfortable than that costs at least as much)."""
    ts = np.array([t for t, _ in front])
    cs = np.array([c for _, c in front])
    if tdis <= ts[0]:
        return float(cs[0])
    return float(np.interp(tdis, ts, cs))


def run_front(scenario: str = "kolkata-summer", controllers: str | list[str] | None = None, days: int | None = None,
              seed: int = 0, dates: list[dt.date] | None = None, sweeps: dict | None = None,
              progress: bool = False) -> dict:
    """Total cost against discomfort for every controller on the same days: the tunable ones swept over
    :data:`FRONT_SWEEPS` (their default setting included), the others a point each, and the oracle's front
    as the boundary. Returns ``{"scenario", "dates", "points": [{controller, options, total_cost_rs, tdis_kh}],
    "fronts": {controller: [(tdis, cost)]}, "ratio_at_equal_tdis": {controller: ratio}, "missing"}``: the
    ratio of each controller's default point to the oracle front's cost at the same discomfort."""
    from twin.kpi import compute_kpis
    from twin.scenario import load_scenario
    from twin.sim import run_dates, simulate

    from .registry import make_controller

    sc = load_scenario(scenario)
    sweeps = FRONT_SWEEPS if sweeps is None else sweeps
    names = _names(controllers if controllers is not None else default_compare())
    if "oracle" not in names:
        names.append("oracle")
    run = run_dates(sc, days, dates)
    jobs = [(n, opts) for n in names for opts in ([{}] + [o for o in sweeps.get(n, []) if o])]
    points, missing = [], {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="front", unit="run", file=sys.stderr, dynamic_ncols=True)
    for name, opts in jobs:
        if bar is not None:
            bar.set_postfix_str(f"{name} {opts}")
        try:
            k = compute_kpis(simulate(sc, make_controller(name, **opts), dates=run, seed=seed))
        except (ValueError, FileNotFoundError) as e:
            missing[name] = str(e)
        else:
            points.append({"controller": name, "options": opts, "total_cost_rs": k["total_cost_rs"],
                           "tdis_kh": k["tdis_kh"], "default": not opts})
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    fronts = {n: lower_front([(p["tdis_kh"], p["total_cost_rs"]) for p in points if p["controller"] == n])
              for n in names if any(p["controller"] == n for p in points)}
    ratio = {}
    if "oracle" in fronts:
        for p in points:
            if p["default"]:
                ratio[p["controller"]] = p["total_cost_rs"] / cost_at_tdis(fronts["oracle"], p["tdis_kh"])
    return {"scenario": scenario, "dates": [d.isoformat() for d in run], "points": points, "fronts": fronts,
            "ratio_at_equal_tdis": ratio, "missing": missing}


def _names(controllers: str | list[str]) -> list[str]:
    return [c.strip() for c in (controllers.split(",") if isinstance(controllers, str) else controllers) if c.strip()]


def plot_front(result: dict, path: Path) -> Path:
    """Total cost against discomfort, one colour per controller, the oracle's front as the boundary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    names = list(result["fronts"])
    colours = {n: plt.cm.tab10(i % 10) for i, n in enumerate(n for n in names if n != "oracle")}
    for n in names:
        pts = [p for p in result["points"] if p["controller"] == n]
        front = result["fronts"][n]
        if n == "oracle":
            ax.plot([t for t, _ in front], [c for _, c in front], "-", color="black", lw=2.2, zorder=3,
                    label="oracle (perfect foresight): the boundary")
            ax.scatter([p["tdis_kh"] for p in pts], [p["total_cost_rs"] for p in pts], color="black", s=18, zorder=4)
            continue
        col = colours[n]
        if len(front) > 1:
            ax.plot([t for t, _ in front], [c for _, c in front], "-", color=col, lw=1.2, alpha=0.8)
        ax.scatter([p["tdis_kh"] for p in pts], [p["total_cost_rs"] for p in pts], color=col, s=16, alpha=0.6)
        d = [p for p in pts if p["default"]]
        r = result["ratio_at_equal_tdis"].get(n)
        label = f"{n}" + (f" ({r:.3f} x oracle at equal tdis)" if r else "")
        ax.scatter([p["tdis_kh"] for p in d], [p["total_cost_rs"] for p in d], color=col, s=60, marker="D",
                   edgecolor="black", zorder=5, label=label)
    ax.set_xscale("symlog", linthresh=0.1)
    ax.set_xlabel("discomfort tdis [K h] (symmetric log scale)")
    ax.set_ylabel("total cost [Rs] (energy + unserved at VOLL - stored-energy credit)")
    ax.set_title(f"Cost-comfort fronts, {result['scenario']}, {len(result['dates'])} test day(s) from "
                 f"{result['dates'][0]} (diamonds: default settings)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="center right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
