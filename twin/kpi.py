"""Key performance indicators of a run, computed from its trajectory alone (definitions in docs/kpi.md).

BOPTEST-style: thermal discomfort ``tdis`` [K h] against the time-varying comfort band, energy, cost,
peak import; microgrid figures: import and export, fuel, battery throughput and equivalent full cycles,
PV self-consumption, curtailment, unserved energy; and the paper's metrics: mean and standard deviation
of HVAC power and of the zone-average temperature, and its "RMSE" (a band-violation measure, see
:func:`paper_rmse`).
"""

from __future__ import annotations

import numpy as np

from .trajectory import Trajectory

__all__ = ["compute_kpis", "band_violation_k", "band_violation_integral_kh", "slot_discomfort", "paper_rmse",
           "stored_energy_credit_rs", "KPI_UNITS", "format_kpi_table"]

PAPER_BAND_C = (19.0, 25.0)
PAPER_CHUNK_SLOTS = 6  # three hours of 30-minute slots

#: KPI name -> (unit, one-line meaning); the order is the table's order.
KPI_UNITS = {
    "total_cost_rs": ("Rs", "energy cost + unserved energy at the value of lost load - stored energy gained (what "
                            "rankings use)"),
    "cost_rs": ("Rs", "energy cost: grid import cost - export revenue + diesel fuel cost"),
    "unserved_cost_rs": ("Rs", "unserved energy at the scenario's value of lost load"),
    "stored_energy_credit_rs": ("Rs", "battery energy at the end minus at the start, as delivered, at the run's mean "
                                      "buying price"),
    "tdis_kh": ("K h", "thermal discomfort: time integral of the band violation, summed over zones"),
    "tdis_occupied_kh": ("K h", "thermal discomfort over the occupied slots, summed over zones"),
    "tdis_per_zone_kh": ("K h", "thermal discomfort, mean over zones"),
    "energy_kwh": ("kWh", "served electrical load (HVAC + other)"),
    "hvac_energy_kwh": ("kWh", "HVAC electrical energy (fan + chiller)"),
    "peak_import_kw": ("kW", "largest slot-mean grid import"),
    "grid_import_kwh": ("kWh", "energy bought"),
    "grid_export_kwh": ("kWh", "energy sold"),
    "import_cost_rs": ("Rs", "cost of energy bought"),
    "export_revenue_rs": ("Rs", "revenue of energy sold"),
    "fuel_cost_rs": ("Rs", "diesel fuel cost"),
    "dg_fuel_l": ("L", "diesel fuel burnt"),
    "dg_energy_kwh": ("kWh", "generator energy delivered"),
    "battery_throughput_kwh": ("kWh", "charge plus discharge energy at the bus"),
    "battery_cycles": ("-", "equivalent full cycles: throughput / (2 capacity)"),
    "battery_loss_kwh": ("kWh", "conversion and self-discharge losses"),
    "pv_energy_kwh": ("kWh", "PV energy available"),
    "pv_self_consumption": ("-", "share of available PV used on site (not exported, not curtailed)"),
    "pv_curtailed_kwh": ("kWh", "PV energy curtailed"),
    "unserved_kwh": ("kWh", "load that could not be served"),
    "hvac_power_mean_kw": ("kW", "paper: mean of slot HVAC power"),
    "hvac_power_std_kw": ("kW", "paper: standard deviation of slot HVAC power"),
    "temperature_mean_c": ("C", "paper: mean of the zone-average temperature"),
    "temperature_std_c": ("C", "paper: standard deviation of the zone-average temperature"),
    "paper_rmse_k": ("K", "paper's 'RMSE': mean over 3-h chunks of the RMS band violation (19-25 C)"),
    "paper_rmse_std_k": ("K", "standard deviation of the chunk values of the paper's 'RMSE'"),
    "slots": ("-", "slots simulated"),
}


def band_violation_k(temperature_c, lower_c, upper_c) -> np.ndarray:
    """max(T - upper, lower - T, 0), broadcast. [K]"""
    t = np.asarray(temperature_c, float)
    return np.maximum(np.maximum(t - upper_c, lower_c - t), 0.0)


def band_violation_integral_kh(start_c, end_c, lower_c, upper_c, dt_h: float) -> np.ndarray:
    """The time integral of the band violation max(T - upper, lower - T, 0) over a step in which T moves
    linearly from ``start_c`` to ``end_c`` [K h], exact, crossings of a band edge included.

    The plant calls it on every sub-step of its exact solution (``twin.plant``: the discomfort of the
    continuous trajectory, BOPTEST's tdis); shapes broadcast.
    """
    t0, t1 = np.asarray(start_c, float), np.asarray(end_c, float)
    total = 0.0
    for s0, s1 in ((t0 - upper_c, t1 - upper_c), (lower_c - t0, lower_c - t1)):
        both = (s0 >= 0) & (s1 >= 0)
        width = np.abs(s0) + np.abs(s1)
        one = np.maximum(s0, 0.0) ** 2 + np.maximum(s1, 0.0) ** 2  # only one endpoint is outside (or none)
        crossing = np.where(width > 0, one / (2.0 * np.where(width > 0, width, 1.0)), 0.0)
        total = total + np.where(both, 0.5 * (s0 + s1), crossing) * dt_h
    return total


def stored_energy_credit_rs(traj: Trajectory) -> float:
    """What the run leaves in (or takes out of) the battery: (E_end - E_start) as delivered (times the
    discharge efficiency) at the run's mean buying price [Rs]. Controllers end a run with different
    charge; the total cost credits (or charges) the difference, so that emptying the battery on the last
    day buys no rank, and the oracle optimises exactly this total (``controllers.mpc.Oracle``)."""
    c, m = traj.columns, traj.meta
    if "soc_start" not in c or not len(traj):
        return 0.0
    cap = float(m["battery_capacity_kwh"])
    eta = float(m.get("battery_discharge_efficiency", 1.0))
    start, end = float(c["soc_start"][0]), float(c["soc"][-1])
    if not (np.isfinite(start) and np.isfinite(end)):  # a reading missing at either end: no credit
        return 0.0
    gained_kwh = (end - start) * cap
    return gained_kwh * eta * float(np.mean(c["price_rs_per_kwh"]))


def slot_discomfort(traj: Trajectory) -> np.ndarray:
    """Discomfort of each slot and zone, (slots, n) [K h]: the plant's own integral of its continuous
    trajectory (the ``discomfort_kh.<zone>`` columns) where the trajectory has it; otherwise (a trajectory
    rebuilt from a recording's measurements, which hold the zone temperatures once a slot) the integral of
    the band violation with T linear between the slot's start and end, which misses what happens within
    the slot."""
    if all(f"discomfort_kh.{z}" in traj.columns for z in traj.zone_names):
        return traj.zones("discomfort_kh")
    c = traj.columns
    lo, hi = np.asarray(c["comfort_lower_c"], float)[:, None], np.asarray(c["comfort_upper_c"], float)[:, None]
    return band_violation_integral_kh(traj.zones("zone_temperature_start_c"), traj.zones("zone_temperature_c"), lo,
                                      hi, float(traj.meta["slot_s"]) / 3600.0)


def paper_rmse(temperature_c, *, band=PAPER_BAND_C, chunk=PAPER_CHUNK_SLOTS):
    """The paper's "RMSE" of temperature, exactly as the paper's released code computes it.

    v_s = mean over zones of max(T_z,s - 25, 19 - T_z,s, 0) for each slot s; the root mean square of v
    within each 3-hour chunk of 6 slots; the mean of the chunk values. A trailing partial chunk is dropped.

    Parameters
    ----------
    temperature_c : (slots, n) zone temperatures at the slot samples (the end of each slot). [C]

    Returns
    -------
    (mean, std, chunk_values (chunks,), per_zone_chunks (chunks, n)) in K.
    """
    t = np.asarray(temperature_c, float)
    viol = band_violation_k(t, band[0], band[1])
    n_chunks = t.shape[0] // chunk
    if n_chunks == 0:
        return float("nan"), float("nan"), np.zeros(0), np.zeros((0, t.shape[1]))
    viol = viol[: n_chunks * chunk]
    v = viol.mean(axis=1).reshape(n_chunks, chunk)
    values = np.sqrt((v**2).mean(axis=1))
    per_zone = np.sqrt((viol.reshape(n_chunks, chunk, -1) ** 2).mean(axis=1))
    return float(values.mean()), float(values.std()), values, per_zone


def compute_kpis(traj: Trajectory) -> dict[str, float]:
    """All KPIs of a trajectory (see :data:`KPI_UNITS`), as plain floats."""
    slot_h = float(traj.meta["slot_s"]) / 3600.0
    cap = float(traj.meta["battery_capacity_kwh"])
    c = traj.columns

    def energy(name):
        return float(np.sum(c[name]) * slot_h)

    end = traj.zones("zone_temperature_c")
    per_slot = slot_discomfort(traj)
    tdis = per_slot.sum(axis=0)
    occupied = np.asarray(c.get("occupied", np.ones(len(traj))), bool)
    pv_used, export = np.asarray(c["pv_used_kw"]), np.asarray(c["grid_export_kw"])
    pv_avail = energy("pv_available_kw")
    pv_exported = np.minimum(pv_used, export).sum() * slot_h
    pv_self = (pv_used.sum() * slot_h - pv_exported) / pv_avail if pv_avail > 0 else float("nan")
    throughput = energy("battery_charge_kw") + energy("battery_discharge_kw")
    avg_t = end.mean(axis=1)
    rmse, rmse_std, _, _ = paper_rmse(end)
    cost = float(np.sum(c["cost_rs"]))
    if "unserved_cost_rs" in c:
        unserved_cost = float(np.sum(c["unserved_cost_rs"]))
    else:  # a trajectory rebuilt from readings: the unserved energy at the value of lost load its meta gives
        unserved_cost = energy("unserved_kw") * float(traj.meta.get("value_of_lost_load_rs_per_kwh", 0.0))
    credit = stored_energy_credit_rs(traj)
    out = {
        "total_cost_rs": cost + unserved_cost - credit,
        "cost_rs": cost,
        "unserved_cost_rs": unserved_cost,
        "stored_energy_credit_rs": credit,
        "tdis_kh": float(tdis.sum()),
        "tdis_occupied_kh": float(per_slot[occupied].sum()),
        "tdis_per_zone_kh": float(tdis.mean()),
        "energy_kwh": energy("hvac_kw") + energy("non_hvac_kw"),
        "hvac_energy_kwh": energy("hvac_kw"),
        "peak_import_kw": float(np.max(c["grid_import_kw"])),
        "grid_import_kwh": energy("grid_import_kw"),
        "grid_export_kwh": energy("grid_export_kw"),
        "import_cost_rs": float(np.sum(c["import_cost_rs"])),
        "export_revenue_rs": float(np.sum(c["export_revenue_rs"])),
        "fuel_cost_rs": float(np.sum(c["fuel_cost_rs"])),
        "dg_fuel_l": float(np.sum(c["dg_fuel_l"])),
        "dg_energy_kwh": energy("dg_kw"),
        "battery_throughput_kwh": throughput,
        "battery_cycles": throughput / (2.0 * cap),
        "battery_loss_kwh": energy("battery_loss_kw"),
        "pv_energy_kwh": pv_avail,
        "pv_self_consumption": float(pv_self),
        "pv_curtailed_kwh": energy("pv_curtailed_kw"),
        "unserved_kwh": energy("unserved_kw"),
        "hvac_power_mean_kw": float(np.mean(c["hvac_kw"])),
        "hvac_power_std_kw": float(np.std(c["hvac_kw"])),
        "temperature_mean_c": float(avg_t.mean()),
        "temperature_std_c": float(avg_t.std()),
        "paper_rmse_k": rmse,
        "paper_rmse_std_k": rmse_std,
        "slots": float(len(traj)),
    }
    for z, v in zip(traj.zone_names, tdis, strict=True):
        out[f"tdis_kh.{z}"] = float(v)
    return out


def format_kpi_table(kpis: dict[str, dict[str, float]] | dict[str, float], title: str = "") -> str:
    """A readable table: one column per run (``{run: kpis}``) or a single run."""
    if kpis and not isinstance(next(iter(kpis.values())), dict):
        kpis = {"value": kpis}  # type: ignore[assignment]
    runs = list(kpis)
    names = [k for k in KPI_UNITS if all(k in kpis[r] for r in runs)]
    w0 = max(len(n) for n in names) + 2
    widths = [max(12, len(r) + 2) for r in runs]
    lines = []
    if title:
        lines.append(title)
    lines.append(f"{'kpi':<{w0}}{'unit':<6}" + "".join(f"{r:>{w}}" for r, w in zip(runs, widths, strict=True)))
    lines.append("-" * len(lines[-1]))
    for n in names:
        unit = KPI_UNITS[n][0]
        cells = "".join(f"{_fmt(kpis[r][n]):>{w}}" for r, w in zip(runs, widths, strict=True))
        lines.append(f"{n:<{w0}}{unit:<6}{cells}")
    return "\n".join(lines)


def _fmt(x: float) -> str:
    if x != x:
        return "nan"
    a = abs(x)
    if a >= 1000:
        return f"{x:,.0f}"
    if a >= 10:
        return f"{x:.1f}"
    return f"{x:.3f}"
