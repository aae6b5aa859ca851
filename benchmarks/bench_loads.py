"""Cooling loads of the default building against the figures a building engineer expects.

For the first three test days of ``kolkata-summer`` and ``kolkata-monsoon``, under three controllers:

- ``ideal``: a thermostat that holds every zone at the setpoint, day and night (ASHRAE's design-load
  condition: the cooling that holds the space at its setpoint), from 24 C, with the scenario's forecasts;
- ``rule``: the rule baseline (night setback to 29 C, one hour of pre-cooling at full airflow);
- ``mpc``: the integrated economic MPC (pre-cools when power is cheap, which concentrates load);

the peak and the occupied-hours mean of the sensible and the latent coil load per m2 of floor, the latent
share of the coil load while occupied, the peak zone temperature while occupied, HVAC energy and cost.
The v0.1 default building (the paper's walls, U 2.29, SHGC 0.40, no ventilation air, sensible only) is
measured in the same run for comparison. Reference: peak sensible cooling 50-120 W/m2 of floor for offices
in a hot climate.

Then: zone temperatures after 12 days with the HVAC off (free-floating) against the outdoor air; the design
airflow per zone (1.2 times the airflow that holds 24 C at the zone's peak cooling on the hottest training
days, continuous operation) against the shipped bounds, and the fan's specific power at that design flow.

    python benchmarks/bench_loads.py [--json] [--days 3]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

import numpy as np

from controllers.base import Controller
from controllers.registry import make_controller
from twin import hvac as hv
from twin import zones
from twin.interface import Setpoints
from twin.scenario import load_scenario
from twin.sim import simulate

log = logging.getLogger("bench_loads")

#: Peak sensible cooling of offices in a hot climate [W/m2 of floor]
REFERENCE_SENSIBLE_PEAK_W_M2 = (50.0, 120.0)
#: Airflow margin over the design load the shipped bounds were sized with [-]
SIZING_MARGIN = 1.2
#: Standard air, for fan power per volume flow [kg/m3]
STANDARD_AIR_KG_M3 = 1.2

#: The v0.1 default building and HVAC, for comparison in the same run
V01 = {"building": {"file": "paper_7zone.toml"},
       "hvac": {"max_flow_kg_s": [0.36, 0.45, 0.63, 0.864, 0.63, 0.45, 0.36], "fan_coefficient_kw_s2_kg2": 0.30,
                "ventilation_l_s_per_person": 0.0, "ventilation_l_s_per_m2": 0.0},
       "moisture": {"enabled": False}}
#: The default building with the moisture model off: what the latent load adds
NO_LATENT = {"moisture": {"enabled": False}}


class IdealThermostat(Controller):
    """Holds every zone at the setpoint at the end of each slot (the zone model's cooling-power form solved
    for the cooling that lands on the setpoint, within the airflow bounds), all day."""

    name = "ideal"

    def reset(self, scenario, seed=None) -> None:
        super().reset(scenario, seed)
        self.phi0, self.b0 = zones.cooling_input_form(self.params.building, float(self.params.slot_s))

    def act(self, observation, forecast) -> Setpoints:
        p, sp = self.params, self.scenario.comfort.setpoint_c
        t = np.asarray(observation.zone_temperature_c, float)
        heat = zones.heat_input_kw(forecast.outdoor_c[0], forecast.gains_kw[0], p.building)
        cooling = np.maximum(heat - np.linalg.solve(self.b0, np.full(len(t), sp) - self.phi0 @ t), 0.0)
        return Setpoints(hv.airflow_for_cooling_kg_s(cooling, 0.5 * (t + sp), p.hvac), 0.0, 0.0)


class Off(Controller):
    """No airflow, battery idle, generator off: the building free-floating."""

    name = "off"

    def act(self, observation, forecast) -> Setpoints:
        return Setpoints(np.zeros(self.params.n_zones), 0.0, 0.0)


def _controller(name: str) -> Controller:
    return IdealThermostat() if name == "ideal" else make_controller(name)


def loads(scenario: str, controller: str, days: int, overrides: dict | None = None) -> dict:
    sc = load_scenario(scenario)
    if overrides:
        sc = sc.with_overrides(**overrides)
    if controller == "ideal":
        sc = sc.with_overrides(initial={"zone_temperature_c": sc.comfort.setpoint_c})
    area = float(sc.params.building.floor_area_m2.sum())
    tr = simulate(sc, _controller(controller), days=days)
    occ = tr["occupied"].astype(bool)
    sens = tr["coil_sensible_kw"] * 1000.0 / area
    lat = tr["coil_latent_kw"] * 1000.0 / area
    k = int(np.argmax(sens))
    return {
        "sensible_peak_w_m2": float(sens.max()), "sensible_peak_at": f"{tr['date'][k]} {tr['slot'][k] * 0.5:04.1f} h",
        "sensible_mean_w_m2": float(sens[occ].mean()), "latent_peak_w_m2": float(lat.max()),
        "latent_mean_w_m2": float(lat[occ].mean()),
        "latent_share": float(lat[occ].sum() / (lat[occ].sum() + sens[occ].sum())),
        "zone_max_occupied_c": float(tr.zones("zone_temperature_c")[occ].max()),
        "hvac_kwh": float(tr["hvac_kw"].sum() * sc.params.slot_h), "total_cost_rs": float(tr["total_cost_rs"].sum()),
        "tdis_kh": float(tr.zones("discomfort_kh").sum()),
    }


def free_floating(scenario: str, overrides: dict | None = None, days: int = 12) -> dict:
    sc = load_scenario(scenario)
    if overrides:
        sc = sc.with_overrides(**overrides)
    dates = list(sc.train_days[:days])
    tr = simulate(sc, Off(), dates=dates)
    spd = sc.params.slots_per_day
    t, out = tr.zones("zone_temperature_c")[-spd:], tr["outdoor_c"][-spd:]
    return {"zone_mean_c": float(t.mean()), "zone_max_c": float(t.max()), "outdoor_mean_c": float(out.mean()),
            "outdoor_max_c": float(out.max()), "dates": f"{dates[0]} .. {dates[-1]}"}


def design_airflow(scenario: str = "kolkata-summer") -> dict:
    """Per zone: the peak cooling that holds 24 C on the scenario's training days (continuous operation,
    perfect forecasts, the nominal loads, the first day left out as warm-up), the airflow that delivers
    it at 24 C times the margin, the shipped bounds and the fan's specific power at the design flow."""
    sc = load_scenario(scenario)
    shipped = sc.params.hvac
    big = sc.with_overrides(hvac={"max_flow_kg_s": 5.0}, forecast={"error": "none"},
                            loads={"daily_variation": 0.0}, initial={"zone_temperature_c": sc.comfort.setpoint_c})
    tr = simulate(big, IdealThermostat(), dates=list(sc.train_days))
    spd = sc.params.slots_per_day
    cp, tc = shipped.supply_cp_kj_kg_k, shipped.coil_leaving_c
    q = cp * tr.zones("flow_kg_s")[spd:] * (tr.zones("zone_temperature_mean_c")[spd:] - tc)
    peak = q.max(axis=0)
    flow = SIZING_MARGIN * peak / (cp * (sc.comfort.setpoint_c - tc))
    m_design = float(shipped.flow_hi.sum())
    sfp = hv.fan_power_kw(m_design, shipped) / (m_design / STANDARD_AIR_KG_M3)
    area = float(sc.params.building.floor_area_m2.sum())
    return {"zone_peak_cooling_kw": peak.round(2).tolist(), "design_flow_kg_s": flow.round(2).tolist(),
            "shipped_max_flow_kg_s": shipped.flow_hi.tolist(), "design_total_kg_s": float(flow.sum()),
            "shipped_total_kg_s": m_design, "supply_l_s_m2": m_design / STANDARD_AIR_KG_M3 * 1000.0 / area,
            "fan_kw_per_m3_s": float(sfp)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print only the JSON line")
    ap.add_argument("--days", type=int, default=3, help="test days per scenario")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING if args.json else logging.INFO, stream=sys.stderr,
                        format="%(message)s")
    logging.getLogger("controllers.mpc").setLevel(logging.ERROR)
    t0 = time.perf_counter()
    runs = [("kolkata-summer", None, "v0.2", ("ideal", "rule", "mpc")),
            ("kolkata-monsoon", None, "v0.2", ("ideal", "rule", "mpc")),
            ("kolkata-monsoon", NO_LATENT, "v0.2 sensible only", ("mpc",)),
            ("kolkata-summer", V01, "v0.1", ("ideal", "rule", "mpc"))]
    rows = []
    for scenario, over, label, controllers in runs:
        for ctrl in controllers:
            log.info("loads: %s (%s building), %s ... %.0f s", scenario, label, ctrl, time.perf_counter() - t0)
            rows.append({"scenario": scenario, "building": label, "controller": ctrl,
                         **loads(scenario, ctrl, args.days, over)})
    log.info("free-floating, 12 days ... %.0f s", time.perf_counter() - t0)
    free = {"v0.2": free_floating("kolkata-summer"), "v0.1": free_floating("kolkata-summer", V01)}
    log.info("design airflow from the training days ... %.0f s", time.perf_counter() - t0)
    design = design_airflow()

    if not args.json:
        lo, hi = REFERENCE_SENSIBLE_PEAK_W_M2
        print(f"Coil loads per m2 of floor, first {args.days} test days (reference: peak sensible {lo:.0f}-{hi:.0f} "
              "W/m2, offices in a hot climate)")
        print(f"{'scenario':16} {'building':18} {'ctrl':6} {'sens peak':>9} {'at':>16} {'sens mean':>9} "
              f"{'lat peak':>8} {'lat mean':>8} {'lat share':>9} {'T max occ':>9} {'HVAC kWh':>8} {'cost Rs':>8} "
              f"{'tdis Kh':>7}")
        for r in rows:
            print(f"{r['scenario']:16} {r['building']:18} {r['controller']:6} {r['sensible_peak_w_m2']:9.1f} "
                  f"{r['sensible_peak_at']:>16} {r['sensible_mean_w_m2']:9.1f} {r['latent_peak_w_m2']:8.1f} "
                  f"{r['latent_mean_w_m2']:8.1f} {100 * r['latent_share']:8.0f}% {r['zone_max_occupied_c']:9.2f} "
                  f"{r['hvac_kwh']:8.1f} {r['total_cost_rs']:8.1f} {r['tdis_kh']:7.2f}")
        print("\nFree-floating (HVAC off) on the last of 12 days, kolkata-summer training days "
              f"{free['v0.2']['dates']}:")
        for label, f in free.items():
            print(f"  {label}: zones mean {f['zone_mean_c']:.1f} C, max {f['zone_max_c']:.1f} C; outdoor mean "
                  f"{f['outdoor_mean_c']:.1f} C, max {f['outdoor_max_c']:.1f} C")
        print(f"\nDesign airflow ({SIZING_MARGIN} x the peak cooling at 24 C, training days):")
        print(f"  zone peak cooling [kW]   {design['zone_peak_cooling_kw']}")
        print(f"  design airflow [kg/s]    {design['design_flow_kg_s']}  total {design['design_total_kg_s']:.2f}")
        print(f"  shipped bounds [kg/s]    {design['shipped_max_flow_kg_s']}  total {design['shipped_total_kg_s']:.2f}"
              f" ({design['supply_l_s_m2']:.1f} L/s per m2)")
        print(f"  fan at the design flow   {design['fan_kw_per_m3_s']:.2f} kW per m3/s of standard air")
        print(f"\n{time.perf_counter() - t0:.0f} s")

    out = {}
    for r in rows:
        tag = r["building"].replace(".", "").replace(" sensible only", "_no_latent")
        key = f"{r['scenario'].removeprefix('kolkata-')}_{tag}_{r['controller']}"
        for name in ("sensible_peak_w_m2", "sensible_mean_w_m2", "latent_peak_w_m2", "latent_mean_w_m2",
                     "zone_max_occupied_c", "hvac_kwh", "total_cost_rs", "tdis_kh"):
            out[f"{key}_{name}"] = round(r[name], 3)
        out[f"{key}_latent_share_pct"] = round(100 * r["latent_share"], 2)
    for label, f in free.items():
        tag = label.replace(".", "")
        out[f"free_floating_{tag}_zone_mean_c"] = round(f["zone_mean_c"], 2)
        out[f"free_floating_{tag}_zone_max_c"] = round(f["zone_max_c"], 2)
        out[f"free_floating_{tag}_outdoor_mean_c"] = round(f["outdoor_mean_c"], 2)
    out["design_total_flow_kg_s"] = round(design["design_total_kg_s"], 3)
    out["shipped_total_flow_kg_s"] = round(design["shipped_total_kg_s"], 3)
    out["fan_kw_per_m3_s"] = round(design["fan_kw_per_m3_s"], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
