"""The model-based supervisors: against theory (LQR), against an independent solver (cvxpy), against the
plant, and in closed loop."""

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose

from controllers.mpc import HvacEmpc, IntegratedMpc, Oracle, _Problem, predict_zones
from controllers.rule import RuleBasedController
from twin.hvac import airflow_for_cooling_kg_s
from twin.kpi import compute_kpis
from twin.plant import Command, PlantState, step_slot
from twin.scenario import load_scenario
from twin.sim import Simulator, simulate
from twin.world import World
from twin.zones import cooling_input_form


def test_slot_model_matches_the_plant(summer):
    """The MPC's exact flow-free transition with Q = c_p m (T_avg - T_c) reproduces the plant's slot."""
    p = summer.params
    world = World(summer)
    d = summer.test_days[0]
    rng = np.random.default_rng(0)
    for k in (10, 24, 30):
        inp = world.slot_inputs([d], [k])
        t0 = rng.uniform(23, 29, 7)
        flow = rng.uniform(0, 1, 7) * p.hvac.flow_hi
        nxt, res = step_slot(p, PlantState(t0[None], np.array([0.5]), np.array([0.0])),
                             Command(flow[None], np.zeros(1), np.zeros(1)), inp)
        # the cooling the plant delivered, written out: c_p mdot (T_mean - T_c), c_p 1.006, T_c 12 C
        q = 1.006 * flow * (res.zone_temperature_mean_c[0] - 12.0)
        pred = predict_zones(p, t0, q[None], [inp.outdoor_c[0].mean()], inp.gains_kw[0].mean(axis=0)[None])
        assert np.max(np.abs(pred[1] - nxt.zone_temperature_c[0])) < 0.05
        # and the airflow that delivers that cooling is the one applied
        assert_allclose(airflow_for_cooling_kg_s(q, res.zone_temperature_mean_c[0], p.hvac), flow, rtol=1e-9)


def test_unconstrained_lq_first_move_equals_lqr(summer):
    """No active constraint, quadratic tracking and input costs: the first move's feedback is the LQR gain."""
    sc = summer.with_overrides(hvac={"max_flow_kg_s": 50.0})
    H, tw, rw = 96, 0.5, 0.05
    prob = _Problem(sc.params, H, integrated=False, solver="piqp", comfort="tracking", steps=[1] * H, smooth_weight=0.0,
                    input_weight=rw, tracking_weight=tw)
    n = sc.n_zones
    base = {"d": np.zeros(n), "tout": np.full(H, 32.0), "gains": np.full((H, n), 1.0), "lower": np.full(H, -100.0),
            "upper": np.full(H, 100.0), "w_e": 0.0, "w_c": 1.0, "tset": 22.0}
    tref, mref, qref = np.full((n, H), 25.0), np.full(H, 1.0), np.zeros((n, H))
    xa = np.full(n, 26.0) + np.linspace(0, 1, n)
    xb = xa + np.linspace(1.0, -0.5, n)
    ra = prob.solve(dict(base, t0=xa), tref, mref, qref)
    rb = prob.solve(dict(base, t0=xb), tref, mref, qref)
    assert ra.ok and rb.ok
    assert ra.x["Q"].min() > 0.1 and rb.x["Q"].min() > 0.1  # the bound Q >= 0 is not active
    dth = 0.5
    qw = np.diag(2.0 * tw * prob.cr * dth)
    phi0, b0 = cooling_input_form(sc.params.building, 1800.0)
    a, b = phi0, -b0
    p = scipy.linalg.solve_discrete_are(a, b, qw, rw * np.eye(n))
    k = np.linalg.solve(rw * np.eye(n) + b.T @ p @ b, b.T @ p @ a)
    assert_allclose(ra.x["Q"][:, 0] - rb.x["Q"][:, 0], -k @ (xa - xb), rtol=1e-4, atol=1e-5)


def test_convex_instance_matches_cvxpy(summer):
    """With the reference plan and the generator's on/off schedule fixed the integrated problem is a convex
    QP; cvxpy, given the model's equations written out independently (scipy's matrix exponential for the
    zones, the diesel lag, no-load fuel and minimum load by hand), finds the same optimum."""
    cp_ = pytest.importorskip("cvxpy")
    p = summer.params
    bt, hvp, bld = p.battery, p.hvac, p.building
    H, n = 6, bld.n_zones
    world = World(summer)
    truth = world.horizon(summer.test_days[0], 34, H)  # evening: sun setting, dear prices
    rng = np.random.default_rng(3)
    grid = np.array([1, 1, 0, 0, 1, 1.0])
    on = np.array([0, 0, 1, 1, 0, 0.0])  # the set runs while islanded
    data = {"t0": rng.uniform(24, 26, n), "e0": 0.6 * bt.capacity_kwh, "p0": 0.0, "d": rng.normal(0, 0.2, n),
            "tout": truth["outdoor_c"], "gains": truth["solar_gains_kw"] + truth["internal_gains_nominal_kw"],
            "pv": truth["pv_kw"], "non_hvac": truth["non_hvac_nominal_kw"] + 6.0, "price": truth["price_rs_per_kwh"],
            "sell": truth["sell_price_rs_per_kwh"], "grid": grid,
            "lower": np.full(H, 21.0), "upper": np.full(H, 24.5), "eterm": 3.0, "tset": 24.0,
            # humid outdoor air, ventilation, occupants' moisture: outdoor air share and latent load
            "w0": rng.uniform(0.009, 0.012, n), "wout": np.full(H, 0.020), "vent": np.full(H, 0.18),
            "latent": np.full((H, n), 0.15)}
    tref = rng.uniform(23, 26, (n, H))
    mref = rng.uniform(0.5, 2.0, H)
    qref = rng.uniform(0.5, 3.0, (n, H))
    prob = _Problem(p, H, integrated=True, solver="piqp", steps=[1] * H)
    res = prob._solve_once(data, tref, mref, qref, None, on)
    assert res.ok, res.status
    # the outdoor air share is the ventilation over the reference airflow; the coil is wet (humid air)
    share, latent_beta = prob.air_parameters(data, tref, mref, qref)
    assert_allclose(share, 0.18 / mref, rtol=1e-12)
    assert np.all(latent_beta > 0)

    # the zone model from the continuous network, discretised with scipy for Q held over 30 minutes
    dt_s, dth = 1800.0, 0.5
    a_c = -bld.conductance_kw_k / bld.capacitance_kj_k[:, None]
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n], big[:n, n:] = a_c * dt_s, np.diag(dt_s / bld.capacitance_kj_k)
    ex = scipy.linalg.expm(big)
    phi, bq = ex[:n, :n], ex[:n, n:]
    ua = bld.ua_exterior_kw_k
    ua_ground = bld.floor_area_m2 * 0.58e-3  # the slab, 0.58 W/(m2 K), to the ground at 26.9 C
    cpa, tc, kf, cop = 1.006, 12.0, 0.55, 4.0  # the default HVAC, written out
    a_lag = np.exp(-dt_s / 60.0)
    beta = 60.0 / dt_s * (1 - a_lag)
    decay = (1 - 0.0004) ** dth
    fuel_rs_per_l, no_load_l_per_h, slope_l_per_kwh = 90.76, 0.08415 * 25.0, 0.246
    # the fan's curvature is priced at the marginal kWh: the grid's, or islanded the generator's fuel
    eprice = np.where(grid > 0.5, data["price"], np.maximum(data["price"], slope_l_per_kwh * fuel_rs_per_l))

    T, Q = cp_.Variable((n, H + 1)), cp_.Variable((n, H), nonneg=True)
    shi, slo = cp_.Variable((n, H), nonneg=True), cp_.Variable((n, H), nonneg=True)
    pch, pdis = cp_.Variable(H, nonneg=True), cp_.Variable(H, nonneg=True)
    E, P = cp_.Variable(H + 1), cp_.Variable(H + 1)
    u, z, g = cp_.Variable(H, nonneg=True), cp_.Variable(H, nonneg=True), cp_.Variable(H, nonneg=True)
    imp, exp, curt, shed = (cp_.Variable(H, nonneg=True) for _ in range(4))
    cons = [T[:, 0] == data["t0"], E[0] == data["e0"], P[0] == data["p0"], pch <= 15.0, pdis <= 15.0,
            E[1:] >= 1.5, E[1:] <= 28.5, imp <= 40.0 * grid, exp <= 10.0 * grid, curt <= data["pv"],
            u >= 7.5 * on, u <= 25.0 * on, z <= P[:H], z <= 25.0 * on, z >= P[:H] - 25.0 * (1 - on), P <= 25.0]
    cost = 0
    for k in range(H):
        ext = ua * data["tout"][k] + ua_ground * 26.9 + data["gains"][k] + data["d"] - Q[:, k]
        cons.append(T[:, k + 1] == phi @ T[:, k] + bq @ ext)
        cons += [T[:, k + 1] - shi[:, k] <= data["upper"][k], T[:, k + 1] + slo[:, k] >= data["lower"][k]]
        tav = 0.5 * (T[:, k] + T[:, k + 1])
        cons.append(Q[:, k] <= cpa * cp_.multiply(hvp.flow_hi, tav - tc))
        dref = tref[:, k] - tc
        zone_m = (cp_.multiply(1 / dref, Q[:, k]) - cp_.multiply(qref[:, k] / dref**2, tav - tref[:, k])) / cpa
        mk = cp_.sum(zone_m)
        fan = kf * (2 * mref[k] * mk - mref[k] ** 2)
        # sensible coil load of the mixed air, plus the latent load linear in the zone airflows
        chil = ((1 - share[k]) * cp_.sum(Q[:, k]) + share[k] * cpa * mk * (data["tout"][k] - tc)
                + latent_beta[:, k] @ zone_m) / cop
        cons.append(E[k + 1] == decay * E[k] + 0.95 * pch[k] * dth - pdis[k] * dth / 0.95)
        cons.append(P[k + 1] == u[k] + (z[k] - u[k]) * a_lag)
        mean = u[k] + (z[k] - u[k]) * beta
        cons.append(g[k] <= mean)
        cons.append(imp[k] - exp[k] - curt[k] + g[k] + pdis[k] - pch[k] + shed[k] - fan - chil
                    == data["non_hvac"][k] - data["pv"][k])
        viol = shi[:, k] + slo[:, k]
        mq = cp_.sum(cp_.multiply(1 / dref, Q[:, k])) / cpa
        mq_ref = float(np.sum(qref[:, k] / dref)) / cpa
        fuel_l = (no_load_l_per_h * on[k] + slope_l_per_kwh * g[k]) * dth
        cost += (data["price"][k] * imp[k] - data["sell"][k] * exp[k]) * dth + fuel_rs_per_l * fuel_l
        cost += (112 * shed[k] + 2 * slope_l_per_kwh * fuel_rs_per_l * (mean - g[k]) + 0.05 * (pch[k] + pdis[k])
                 + 50 * cp_.sum(viol) + 20 * cp_.sum_squares(viol)
                 + eprice[k] * kf * cp_.square(mq - mq_ref)) * dth
    cost += -data["eterm"] * E[H] + 1e-3 * cp_.sum_squares(Q[:, 1:] - Q[:, :-1])
    ref = cp_.Problem(cp_.Minimize(cost), cons)
    ref.solve(solver=cp_.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert ref.status == "optimal"
    assert_allclose(res.objective, ref.value, rtol=1e-6, atol=1e-5)
    assert_allclose(res.x["imp"], imp.value, atol=1e-3)
    assert_allclose(res.x["Q"][:, 0], Q.value[:, 0], atol=1e-3)
    assert_allclose(res.x["pch"] - res.x["pdis"], pch.value - pdis.value, atol=1e-3)
    assert_allclose(res.x["g"], g.value, atol=1e-3)
    assert res.x["g"][2] > 7.0  # the islanded slots are served by the set, at or above its minimum load
    # the relaxation (on free in [0, 1]) is a lower bound of the fixed schedule's cost
    relaxed = prob._solve_once(data, tref, mref, qref, None, None)
    assert relaxed.ok and relaxed.objective <= res.objective + 1e-6


def test_closed_loop_mpc_beats_rule_and_nears_oracle(summer):
    days = summer.test_days[:2]
    rule = compute_kpis(simulate(summer, RuleBasedController(), dates=days))
    mpc_traj = simulate(summer, IntegratedMpc(), dates=days)
    mpc = compute_kpis(mpc_traj)
    oracle = compute_kpis(simulate(summer, Oracle(), dates=days))
    assert mpc["cost_rs"] < rule["cost_rs"]
    assert mpc["tdis_kh"] <= rule["tdis_kh"]
    assert oracle["cost_rs"] <= mpc["cost_rs"] * 1.001
    assert mpc["cost_rs"] <= oracle["cost_rs"] * 1.05
    # every command the MPC sent was within the plant's limits
    assert np.max(np.abs(mpc_traj["battery_limit_clip_kw"])) < 0.5
    assert np.max(np.abs(mpc_traj.zones("flow_clip_kg_s"))) == 0.0
    assert set(mpc_traj["ctrl_status"]) == {"solved"}


def test_flat_price_without_comfort_pressure_leaves_the_battery_alone(summer):
    """Flat price, no PV, a band nothing can leave: nothing to gain from the battery or the HVAC."""
    sc = summer.with_overrides(price={"source": "flat", "flat_rs_per_kwh": 6.0}, pv={"area_m2": 0.0},
                               comfort={"occupied_c": [0.0, 100.0], "unoccupied_c": [0.0, 100.0]},
                               initial={"soc": 0.05})
    traj = simulate(sc, IntegratedMpc(), days=1)
    k = compute_kpis(traj)
    assert k["battery_throughput_kwh"] < 0.1  # (self-discharge at the floor needs a trickle)
    assert k["hvac_energy_kwh"] < 0.1
    # with energy in store it is used, never bought back
    sc2 = sc.with_overrides(initial={"soc": 0.5})
    traj2 = simulate(sc2, IntegratedMpc(), days=1)
    assert np.sum(traj2["battery_charge_kw"]) * 0.5 < 0.1


def test_outage_serves_everything_it_can():
    sc = load_scenario("kolkata-outage")
    days = [d for d in sc.test_days if any(o.date == d for o in sc.outages)][:1]
    traj = simulate(sc, IntegratedMpc(), dates=days)
    k = compute_kpis(traj)
    islanded = ~traj["grid_available"].astype(bool)
    assert islanded.sum() >= 4
    assert k["unserved_kwh"] < 1e-6
    assert np.all(traj["grid_import_kw"][islanded] == 0)


def test_empc_weights_change_without_rebuild(summer):
    sim = Simulator(summer, summer.test_days[:1])
    empc = HvacEmpc()
    empc.reset(summer, 0)
    for _ in range(20):  # to mid-morning, when cooling matters
        sim.step(RuleBasedController.safe_setpoints(empc, sim.observe()))
    # zones inside the band but above the setpoint: the comfort weight pulls them down, the energy weight not
    sim.state.zone_temperature_c[:] = 24.8
    obs, fc = sim.observe(), sim.forecast(empc.horizon)
    problem = empc.problem
    empc.set_weights(0.9, 0.1)
    lean = empc.airflows(obs, fc).sum()
    empc.plan = None
    empc.set_weights(0.1, 0.9)
    keen = empc.airflows(obs, fc).sum()
    assert empc.problem is problem
    assert keen > lean
    with pytest.raises(ValueError, match="empc: w_c must be in"):
        empc.set_weights(0.5, 1.5)


def test_criticality_objective_solves(summer):
    sim = Simulator(summer, summer.test_days[:1])
    empc = HvacEmpc(comfort="criticality", horizon=6)
    empc.reset(summer, 0)
    sp = empc.act(sim.observe(), sim.forecast(6))
    assert empc.problem.solver == "ipopt"
    assert np.all(np.isfinite(sp.flow_kg_s))
    assert empc.diagnostics["status"] == "Solve_Succeeded"


def test_failed_solve_falls_back_and_the_loop_goes_on(summer):
    mpc = IntegratedMpc(horizon=12)
    mpc.reset(summer, 0)
    sim = Simulator(summer, summer.test_days[:1])
    sim.step(mpc.act(sim.observe(), sim.forecast(12)))
    # a real solver that cannot finish: one PIQP iteration
    prob = mpc.problem
    qp = {"x": prob.x, "p": prob.p, "f": prob.f, "g": prob.g}
    prob.solver_fn = ca.qpsol("short", "piqp", qp, {"error_on_fail": False, "piqp": {"max_iter": 1}})
    for _ in range(3):
        sp = mpc.act(sim.observe(), sim.forecast(12))
        sim.step(sp)
        assert mpc.diagnostics["fallback"] in ("previous plan", "rule")
        assert "max iter" in mpc.diagnostics["status"]
    assert mpc.fallbacks == 3
    assert np.all(np.isfinite(sp.flow_kg_s))


def test_bad_options_are_named():
    with pytest.raises(ValueError, match="mpc: horizon must be >= 2"):
        IntegratedMpc(horizon=1)
    with pytest.raises(ValueError, match="solver must be one of piqp, .*ipopt, got"):
        IntegratedMpc(solver="gurobi")


def test_priced_empc_moves_cooling_to_cheap_hours(summer):
    """The priced energy term is the eMPC's only way to see the price; it shifts cooling to cheap slots."""
    days = summer.test_days[:1]
    res = {}
    for energy in ("kwh", "priced"):
        traj = simulate(summer, HvacEmpc(energy=energy, battery="idle"), dates=days)
        hvac, price = traj["hvac_kw"], traj["price_rs_per_kwh"]
        res[energy] = float((hvac * price).sum() / hvac.sum())  # price paid per kWh of HVAC
    assert res["priced"] < res["kwh"]
    with pytest.raises(ValueError, match="empc: energy must be 'kwh' or 'priced'"):
        HvacEmpc(energy="cheap")


@pytest.fixture(scope="module")
def exact_outage():
    """The outage scenario with perfect forecasts and the nominal loads realised, so that the MPC's first
    slot can be compared with the plant's."""
    sc = load_scenario("kolkata-outage")
    return sc.with_overrides(forecast={"error": "none"}, loads={"daily_variation": 0.0})


@pytest.mark.parametrize(("case", "soc", "t0", "dg0"), [
    ("islanded, battery empty: the set starts", 0.06, 24.5, 0.0),
    ("islanded, battery full: the set stays off", 0.94, 24.5, 0.0),
    ("islanded, running set, battery low", 0.12, 24.8, 12.0),
    ("islanded, hot zones: airflow at its bounds", 0.5, 29.0, 0.0),
])
def test_one_slot_prediction_matches_the_plant_where_constraints_bind(exact_outage, case, soc, t0, dg0):
    """The MPC's own prediction of the slot it acts in (fuel, generator output, SOC, zone temperatures)
    against the plant stepping its first move, at the SOC limits, at the generator's minimum load, starting
    and stopping, and with the airflows at their bounds."""
    sc = exact_outage
    world = World(sc)
    # the first islanded slot of the test days, while the office is occupied
    day, slot = next((o.date, k) for o in sc.outages if o.date in sc.test_days for k in range(48)
                     if not world.day(o.date).grid_available[k] and world.day(o.date).occupied[k])
    sim = Simulator(sc, [day])
    sim.index = slot
    sim.state = PlantState(np.full((1, 7), t0), np.array([soc]), np.array([dg0]))
    mpc = IntegratedMpc()
    mpc.reset(sc, 0)
    obs = sim.observe()
    sp = mpc.act(obs, sim.forecast(mpc.horizon))
    d = mpc.diagnostics
    res = sim.step(sp)
    assert "fallback" not in d
    assert_allclose(d["fuel_pred_l"], res.dg_fuel_l[0], rtol=0.01, atol=1e-6, err_msg=case)
    assert_allclose(d["dg_pred_kw"], res.dg_kw[0], rtol=0.01, atol=1e-6, err_msg=case)
    assert_allclose(mpc.plan["E"][1] / 30.0, sim.state.soc[0], atol=0.01, err_msg=case)
    assert np.max(np.abs(mpc.plan["T"][:, 1] - sim.state.zone_temperature_c[0])) < 0.1, case
    assert res.unserved_kw[0] < 1e-6, case
    if soc < 0.1:
        assert res.dg_setpoint_kw[0] >= 7.5  # on, at or above its minimum load
    if soc > 0.9:
        assert res.dg_fuel_l[0] == 0.0
    if t0 > 28:
        assert_allclose(res.flow_kg_s[0], sc.params.hvac.flow_hi, rtol=1e-6)  # every box wide open


def test_predicted_fuel_over_an_outage_day_equals_the_plants(exact_outage):
    """Closed loop over an outage day with perfect forecasts: the fuel the MPC's model predicts for each slot
    it acts in, summed over the day, equals what the plant burns within 1 % (v0.1's relaxed diesel model
    predicted 37 % too little at the minimum load). The battery is shrunk to 6 kWh and 3 kW, so that it
    cannot carry the outage alone (the ECBC building's loads are small enough that the default battery,
    charged ahead of a forecast outage, would: the set never ran)."""
    sc = exact_outage.with_overrides(battery={"capacity_kwh": 6.0, "max_charge_kw": 3.0, "max_discharge_kw": 3.0})
    world = World(sc)
    # the test day islanded longest while the office is occupied: the battery alone cannot carry it
    day = [max((o.date for o in sc.outages if o.date in sc.test_days),
               key=lambda d: int(np.sum(~world.day(d).grid_available & world.day(d).occupied)))]
    traj = simulate(sc, IntegratedMpc(), dates=day)
    burnt = float(np.sum(traj["dg_fuel_l"]))
    assert burnt > 1.0  # the set ran
    assert_allclose(np.nansum(traj["ctrl_fuel_pred_l"]), burnt, rtol=0.01)


_THREADS_SCRIPT = """
import sys, threading
from controllers.mpc import _Problem
from twin.scenario import load_scenario
p = load_scenario("kolkata-summer").params
for _ in range(int(sys.argv[1])):
    bar = threading.Barrier(4)
    def build():
        bar.wait()
        _Problem(p, 12, integrated=True, solver="piqp", steps=[1] * 12)
    threads = [threading.Thread(target=build) for _ in range(4)]
    [t.start() for t in threads]
    [t.join() for t in threads]
print("built")
"""


@pytest.mark.timeout(240)
def test_problems_built_in_several_threads_at_once_do_not_crash_the_process():
    """A controller process serving several buildings builds one problem per building, a thread each: CasADi's
    construction is not thread-safe (a SIGSEGV in ``ca.qpsol``, 1 start in ~40 of a two-building run), so the
    problems are built one at a time. Four threads at once, 40 times, in a child process (a crash is its exit
    code); without the lock this crashed here in about one run of three."""
    import subprocess
    import sys
    from pathlib import Path

    out = subprocess.run([sys.executable, "-X", "faulthandler", "-c", _THREADS_SCRIPT, "40"], capture_output=True,
                         text=True, timeout=220, cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0 and "built" in out.stdout, (out.returncode, out.stderr[-3000:])
