import numpy as np
import pytest
from numpy.testing import assert_allclose

from twin.kpi import band_violation_integral_kh, band_violation_k, compute_kpis, paper_rmse
from twin.plant import Command
from twin.trajectory import Trajectory


def hand_trajectory():
    """Two zones, four 30-minute slots, numbers chosen to be checked by hand."""
    zones = ["a", "b"]
    n = 4
    c = {
        "zone_temperature_start_c.a": np.array([26.0, 25.0, 24.0, 24.0]),
        "zone_temperature_c.a": np.array([25.0, 24.0, 24.0, 18.0]),
        "zone_temperature_start_c.b": np.array([22.0, 22.0, 22.0, 22.0]),
        "zone_temperature_c.b": np.array([22.0, 22.0, 22.0, 22.0]),
        "comfort_lower_c": np.full(n, 19.0), "comfort_upper_c": np.full(n, 25.0),
        "hvac_kw": np.array([2.0, 4.0, 0.0, 2.0]), "non_hvac_kw": np.full(n, 1.0),
        "grid_import_kw": np.array([3.0, 0.0, 0.0, 5.0]), "grid_export_kw": np.array([0.0, 2.0, 0.0, 0.0]),
        "pv_available_kw": np.array([0.0, 8.0, 2.0, 0.0]), "pv_used_kw": np.array([0.0, 7.0, 1.0, 0.0]),
        "pv_curtailed_kw": np.array([0.0, 1.0, 1.0, 0.0]),
        "battery_charge_kw": np.array([0.0, 0.0, 0.0, 0.0]), "battery_discharge_kw": np.array([0.0, 0.0, 0.0, 2.0]),
        "battery_loss_kw": np.array([0.0, 0.0, 0.0, 0.1]),
        "dg_kw": np.array([0.0, 0.0, 3.0, 0.0]), "dg_fuel_l": np.array([0.0, 0.0, 0.5, 0.0]),
        "unserved_kw": np.array([0.0, 0.0, 0.0, 0.5]),
        "cost_rs": np.array([7.5, -0.9, 45.38, 12.5]), "import_cost_rs": np.array([7.5, 0.0, 0.0, 12.5]),
        "export_revenue_rs": np.array([0.0, 0.9, 0.0, 0.0]), "fuel_cost_rs": np.array([0.0, 0.0, 45.38, 0.0]),
    }
    return Trajectory(c, {"zone_names": zones, "slot_s": 1800, "battery_capacity_kwh": 10.0})


def test_kpis_hand_computed():
    k = compute_kpis(hand_trajectory())
    # no plant integral in this trajectory: T linear within each slot. Zone a: slot 0 from 1 K above to the
    # edge, 0.5 K x 0.5 h; slot 3 from 24 to 18 C crosses 19 C at 5/6 of the slot, then 1 K below at the end:
    # the triangle 1 K x 0.5 h / 6 / 2
    assert_allclose(k["tdis_kh.a"], 0.25 + 0.5 / 12)
    assert_allclose(k["tdis_kh.b"], 0.0)
    assert_allclose(k["tdis_kh"], 0.25 + 0.5 / 12)
    assert_allclose(k["tdis_per_zone_kh"], (0.25 + 0.5 / 12) / 2)
    assert_allclose(k["cost_rs"], 64.48)
    assert_allclose(k["import_cost_rs"], 20.0)
    assert_allclose(k["export_revenue_rs"], 0.9)
    assert_allclose(k["fuel_cost_rs"], 45.38)
    assert_allclose(k["dg_fuel_l"], 0.5)
    assert_allclose(k["dg_energy_kwh"], 1.5)  # 3 kW for half an hour
    assert_allclose(k["battery_loss_kwh"], 0.05)
    assert_allclose(k["energy_kwh"], (8 + 4) * 0.5)
    assert_allclose(k["hvac_energy_kwh"], 4.0)
    assert_allclose(k["peak_import_kw"], 5.0)
    assert_allclose(k["grid_import_kwh"], 4.0)
    assert_allclose(k["grid_export_kwh"], 1.0)
    assert_allclose(k["battery_throughput_kwh"], 1.0)
    assert_allclose(k["battery_cycles"], 1.0 / 20.0)
    # PV: 10 kWh... available 5 kWh, used 4 kWh, of which 1 kWh (2 kW in slot 1) exported
    assert_allclose(k["pv_energy_kwh"], 5.0)
    assert_allclose(k["pv_self_consumption"], (4.0 - 1.0) / 5.0)
    assert_allclose(k["pv_curtailed_kwh"], 1.0)
    assert_allclose(k["unserved_kwh"], 0.25)
    assert_allclose(k["hvac_power_mean_kw"], 2.0)
    assert_allclose(k["hvac_power_std_kw"], np.std([2.0, 4.0, 0.0, 2.0]))
    avg = np.array([23.5, 23.0, 23.0, 20.0])
    assert_allclose(k["temperature_mean_c"], avg.mean())
    assert_allclose(k["temperature_std_c"], avg.std())


def test_paper_rmse_definition():
    # 12 slots = two chunks; zone temperatures at slot ends
    t = np.full((12, 7), 22.0)
    t[0, 0] = 26.0  # 1 K above 25 in one zone -> v = 1/7 in slot 0
    t[7, :] = 17.0  # 2 K below 19 in all zones -> v = 2 in slot 7
    mean, std, chunks, per_zone = paper_rmse(t)
    c0 = np.sqrt((1 / 7) ** 2 / 6)
    c1 = np.sqrt(4.0 / 6)
    assert_allclose(chunks, [c0, c1])
    assert_allclose(mean, (c0 + c1) / 2)
    assert_allclose(std, np.std([c0, c1]))
    assert_allclose(per_zone[0, 0], np.sqrt(1 / 6))
    assert per_zone.shape == (2, 7)


def test_paper_rmse_reproduces_a_constant_violation():
    # a day at 30.41 C everywhere (the unadjusted DRL of the paper) has RMSE 5.41
    mean, _, _, _ = paper_rmse(np.full((48, 7), 30.41))
    assert mean == pytest.approx(5.41)


def test_band_violation_and_discomfort_shapes():
    assert_allclose(band_violation_k(np.array([18.0, 20.0, 27.0]), 19.0, 25.0), [1.0, 0.0, 2.0])
    d = band_violation_integral_kh(np.full((3, 2), 26.0), np.full((3, 2), 26.0), 19.0, 25.0, 0.5).sum(axis=0)
    assert_allclose(d, [1.5, 1.5])


def test_band_violation_integral_is_exact_for_a_linear_trajectory():
    # 26 -> 24 C against an upper edge of 25 C over an hour: above it for the first half, 1 K at the start:
    # a triangle of 0.5 K h x 1/2
    assert_allclose(band_violation_integral_kh(26.0, 24.0, 19.0, 25.0, 1.0), 0.25)
    # through both edges: 18 -> 27 C with a 19-25 C band, 1 K below for 1/9 of the hour, 2 K above for 2/9
    assert_allclose(band_violation_integral_kh(18.0, 27.0, 19.0, 25.0, 1.0), 0.5 / 9 + 2.0 / 9)
    # a fine trapezoid of the same line agrees
    t = np.linspace(18.0, 27.0, 100001)
    v = band_violation_k(t, 19.0, 25.0)
    assert_allclose(0.5 * (v[1:] + v[:-1]).sum() / 100000, 0.5 / 9 + 2.0 / 9, rtol=1e-6)


def test_tdis_converges_with_the_plant_substep(summer):
    """BOPTEST's tdis is the integral over the plant's continuous trajectory. The plant integrates the band
    violation over each 5-minute sub-step of its exact solution; the same commands and inputs stepped at
    2.5 minutes (inputs held over each pair: the same continuous solution, sampled twice as finely) change
    tdis by less than 0.5 %, while the once-a-slot trapezoid of v0.1 was off by more than 3 % (4 % for the
    rule's morning pull-down, a factor 2 for an MPC that grazes the band edge). The MPC is given a low
    comfort weight (2 Rs/(K h)) so that its day has discomfort to integrate."""
    import dataclasses

    from controllers.registry import make_controller
    from twin.plant import PlantState, step_slot
    from twin.sim import simulate
    from twin.world import World

    world = World(summer)
    fine = dataclasses.replace(summer.params, substep_s=150)
    for name, options in (("rule", {}), ("mpc", {"comfort_weight_rs_per_kh": 2.0})):
        traj = simulate(summer, make_controller(name, **options), days=1)
        c = traj.columns
        state = PlantState(traj.zones("zone_temperature_start_c")[:1], c["soc_start"][:1], np.zeros(1))
        tdis_fine = 0.0
        for k in range(len(traj)):
            inp = world.slot_inputs([summer.test_days[0]], [k])
            for f in ("outdoor_c", "gains_kw", "non_hvac_kw", "pv_available_kw", "outdoor_humidity_kg_kg",
                      "latent_gains_kw", "ventilation_kg_s"):
                setattr(inp, f, np.repeat(getattr(inp, f), 2, axis=1))
            cmd = Command(traj.zones("flow_command_kg_s")[k:k + 1], c["battery_command_kw"][k:k + 1],
                          c["dg_command_kw"][k:k + 1])
            state, res = step_slot(fine, state, cmd, inp)
            tdis_fine += res.discomfort_kh.sum()
        tdis = compute_kpis(traj)["tdis_kh"]
        assert tdis > 0.05, name
        assert abs(tdis_fine / tdis - 1.0) < 0.005, (name, tdis, tdis_fine)
        trapezoid = (0.5 * (band_violation_k(traj.zones("zone_temperature_start_c"), c["comfort_lower_c"][:, None],
                                             c["comfort_upper_c"][:, None])
                            + band_violation_k(traj.zones("zone_temperature_c"), c["comfort_lower_c"][:, None],
                                               c["comfort_upper_c"][:, None])) * 0.5).sum()
        assert abs(trapezoid / tdis - 1.0) > 0.03, (name, trapezoid, tdis)
