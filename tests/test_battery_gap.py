"""benchmarks/bench_battery_gap.py: the same-load battery LP against hand-worked cases."""

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
from numpy.testing import assert_allclose

_spec = importlib.util.spec_from_file_location(
    "bench_battery_gap", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_battery_gap.py")
gap = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gap)


def _traj(price, load_kw=10.0, sell=0.0, soc=0.5):
    n = len(price)
    z = np.zeros(n)
    return {"hvac_kw": np.full(n, load_kw), "non_hvac_kw": z, "pv_available_kw": z, "dg_kw": z,
            "price_rs_per_kwh": np.asarray(price, float), "sell_price_rs_per_kwh": np.full(n, sell),
            "grid_available": np.ones(n, bool), "fuel_cost_rs": z, "cost_rs": np.asarray(price) * load_kw * 0.5,
            "soc_start": np.full(n, soc)}


def test_cheap_then_dear_slot_shifts_the_dear_load_through_the_losses(params):
    """Slot 1 at 2 Rs/kWh, slot 2 at 10: the battery serves slot 2's 10 kW and recharges the same energy
    in slot 1 before it, paying for the round-trip losses; nothing is worth exporting at a zero price."""
    p = dataclasses.replace(params, battery=dataclasses.replace(params.battery, self_discharge_per_h=0.0))
    bt = p.battery
    r = gap.same_load_costs(_traj([2.0, 10.0]), p)
    assert_allclose(r["no_battery_rs"], 0.5 * 10 * (2 + 10), rtol=1e-9)
    assert_allclose(r["optimal_battery_rs"], 0.5 * 2 * (10 + 10 / (bt.charge_efficiency * bt.discharge_efficiency)),
                    rtol=1e-6)


def test_flat_price_the_battery_only_makes_up_its_self_discharge(params):
    bt = params.battery
    r = gap.same_load_costs(_traj([4.0] * 48), params)
    lost_kwh = 0.5 * bt.capacity_kwh * (1 - (1 - bt.self_discharge_per_h) ** 24)
    assert_allclose(r["optimal_battery_rs"] - r["no_battery_rs"], 4.0 * lost_kwh / bt.charge_efficiency, rtol=1e-3)
