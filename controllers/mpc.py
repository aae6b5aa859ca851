"""Model-based supervisors on CasADi: the integrated economic MPC (the paper's scenario 1), the HVAC
economic MPC after Jana, Dey and Dasgupta (2020) that a learning agent tunes (scenario 2), and the
perfect-foresight optimum (``oracle``).

## The model: the twin's component models, traced into CasADi
Nothing here restates an equation of the plant: every constraint is built by calling the component
functions of ``twin/`` on CasADi symbols (they are plain arithmetic), with the parameters the controller
is given (by default the plant's own; a scenario can tell the controllers a different model).

- Zones (``twin.zones.cooling_input_form``): the zone cooling power Q_i = c_p mdot_i (T_i - T_c) [kW] is
  the decision instead of the airflow, which makes the network linear; it is discretised exactly for Q
  held over each interval, T+ = Phi0 T + B0 (ua T_out + G + d - Q).
- HVAC (``twin.hvac``): the chiller ((1 - f) sum Q + f c_p M (T_out - T_c) + latent) / COP is linear, with
  the outdoor air share f = max(f0, V / M_ref) (the forecast ventilation V over the reference airflow) and
  the latent coil load (``twin.moisture``) sum_i mdot_i beta_i linear in the zone airflows, beta_i =
  h_fg ((1 - f) W_i + f W_out - W_sat(T_c)) at the zones' humidity now (the observation's, held over the
  horizon) and the forecast outdoor humidity, 0 in the intervals where the coil is dry at the reference;
  the airflow
  bounds c_p mdot_min (T_avg - T_c) <= Q <= c_p mdot_max (T_avg - T_c) are linear in (Q, T). The fan
  k_f M^2 with M = sum_i Q_i / (c_p (T_avg,i - T_c)) is what remains nonlinear: the fast solver
  linearises M in (Q, T_avg) at a reference plan, takes the fan's tangent at the reference airflow in the
  power balance and its curvature as a proximal cost (priced at the interval's price), and solves the
  convex QP with PIQP (bundled with CasADi). One QP per slot linearised at the previous slot's plan
  shifted by one slot (real-time iteration) by default; ``scp_max_iter`` > 1 iterates until the first move
  and the linearised airflow settle. ``solver="ipopt"`` solves the same problem exactly (airflows as
  decisions, Q = c_p mdot (T_avg - T_c) as a bilinear equality, the fan exactly quadratic): the reference
  that ``benchmarks/bench_mpc.py`` compares the fast solver against.
- Battery (``twin.battery.stored_energy_kwh``): E+ = d E + eta_ch P_ch dt - P_dis / eta_dis dt, exact.
- Diesel (``twin.diesel``): the plant's model, exactly: a running indicator on_k, a setpoint
  u_k in {0} U [min, rated] (min on_k <= u_k <= rated on_k), the exact lag started from z_k, the output
  while running (z_k = P_k on_k, written with the exact McCormick inequalities of a binary times a
  bounded variable), and fuel f0 rated on_k + f1 P_used while running, so no-load fuel is paid whenever
  the set runs. The indicator is binary; it is solved by **relax-and-fix**: first with 0 <= on_k <= 1
  (the convex hull of each interval's on/off set, a lower bound), then, if any on_k is fractional, again
  with on_k fixed to whether the relaxed setpoint reaches half the minimum load (the plant's own switching
  rule). The second problem is the exact model with a fixed schedule, so the plan's first move and its
  predicted fuel are the plant's. The generator's output may be throttled below what the lag delivers
  (P_used <= mean output), as the plant throttles it on a surplus.
- Grid and bus (``twin.grid``): import - export = net demand - unserved, limits zero in outage slots, the
  bill by ``twin.grid.energy_cost_rs``.

The horizon (24 h by default, 48 slots of 30 minutes) is split into single slots over the first 6 h and
then intervals of an hour (move blocking), which keeps the QP small where the far future is only forecast
anyway. Decision variables are named (``x["T"]``, ``x["Q"]``, ``x["pch"]``, ...), never addressed by index.

Applied airflow of the first slot: mdot_i = Q_i / (c_p (T_avg,i - T_c)) (``twin.hvac.airflow_for_cooling_kg_s``),
T_avg the plan's mean zone temperature over the slot, clipped to the bounds.

Offset-free: the gains carry a per-zone disturbance d [kW], the estimator's when the observation has one,
else the MPC's own one-step observer (the zone temperatures it predicted for now against those it sees).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import threading
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from twin import battery as bat
from twin import diesel as dgen
from twin import grid as grd
from twin import hvac as hv
from twin import moisture as moist
from twin import zones
from twin.forecast import Forecast, model_gains_kw
from twin.interface import Observation, Setpoints
from twin.params import PlantParams
from twin.scenario import Scenario

from .base import Controller, controller_model
from .rule import RuleBasedController

__all__ = ["IntegratedMpc", "HvacEmpc", "PricedHvacEmpc", "Oracle", "QpResult", "predict_zones", "blocking",
           "QP_SOLVERS", "SOLVERS"]

log = logging.getLogger(__name__)

#: weight of the slots past the end of an oracle's run (zero would leave the QP degenerate there)
_PAST_THE_RUN = 0.1
#: convex iterations at a cold start (no previous plan to linearise the airflow at)
COLD_START_ITERATIONS = 8
#: a relaxed running indicator further than this from 0 and 1 is fractional (the first one is branched on)
_BINARY_TOL = 1e-6

#: The QP solvers (CasADi conic plugins) the fast MPC can be built with, and their options; ``ipopt`` solves
#: the exact problem instead. PIQP is the default; ``benchmarks/bench_mpc.py`` measures the others (time and
#: closed-loop cost against IPOPT) on the same days. ``hpipm`` and ``fatrop`` need the QP in stage order
#: ([x0 u0 x1 u1 ...], with only the dynamics coupling stages); this problem's layout (variables by kind,
#: airflow bounds and a smoothing cost spanning two intervals) is not, and building them says so.
QP_SOLVERS: dict[str, dict] = {
    "piqp": {"piqp": {"eps_abs": 1e-7, "eps_rel": 1e-8, "verbose": False, "max_iter": 1000}},
    "osqp": {"osqp": {"eps_abs": 1e-7, "eps_rel": 1e-7, "verbose": False, "max_iter": 20000, "polish": True}},
    "proxqp": {"proxqp": {"eps_abs": 1e-7, "max_iter": 1000, "verbose": False}},
    "qpoases": {"printLevel": "none", "sparse": True},
    "daqp": {},
    "hpipm": {},
    "fatrop": {"structure_detection": "auto"},
}
#: every solver the MPC family takes (``solver=``)
SOLVERS = (*QP_SOLVERS, "ipopt")


def predict_zones(params: PlantParams, t0, cooling_kw, outdoor_c, gains_kw, disturbance_kw=None) -> np.ndarray:
    """The MPC family's zone prediction over consecutive slots for cooling powers Q (H, n): the zone
    temperatures at the slot boundaries (H + 1, n). [C]"""
    phi, b0 = zones.cooling_input_form(params.building, float(params.slot_s))
    d = 0.0 if disturbance_kw is None else np.asarray(disturbance_kw, float)
    t = [np.asarray(t0, float)]
    for k in range(len(cooling_kw)):
        heat = zones.heat_input_kw(outdoor_c[k], np.asarray(gains_kw[k], float) + d, params.building)
        t.append(phi @ t[-1] + b0 @ (heat - np.asarray(cooling_kw[k], float)))
    return np.array(t)


@dataclass
class QpResult:
    ok: bool
    status: str
    iterations: int
    solve_ms: float
    objective: float
    x: dict
    residual: float
    solves: int = 1


def blocking(horizon: int, fine: int, coarse: int) -> list[int]:
    """Interval lengths in slots: ``fine`` single slots, then intervals of ``coarse`` slots (move blocking
    of the far horizon, which keeps the problem small; the first slots keep the slot resolution)."""
    steps = [1] * min(horizon, fine)
    rest = horizon - len(steps)
    steps += [coarse] * (rest // coarse)
    steps += [rest % coarse] if rest % coarse else []
    return steps


#: CasADi builds expressions and loads solver plugins through process-wide state that is not thread-safe: a
#: controller process serving two buildings (a thread each) crashed (SIGSEGV in ``ca.qpsol``) when both built
#: their problems at once, 1 start in ~40 of a two-building run here. Problems are built one at a time.
_BUILD_LOCK = threading.Lock()


def _built_one_at_a_time(init):
    @functools.wraps(init)
    def wrapper(*args, **kwargs):
        with _BUILD_LOCK:
            return init(*args, **kwargs)
    return wrapper


class _Problem:
    """One MPC problem over ``horizon`` slots in intervals of ``steps`` slots, built once, solved many times.

    ``integrated=True``: microgrid and HVAC (scenario 1). ``False``: HVAC only (the eMPC), with the
    energy weight w_E and comfort weight w_c as parameters.
    All forecast data enter through the constraint bounds and the parameter vector, never the structure.
    Per-slot data are averaged over each interval (:meth:`aggregate`); plans are expanded back to slots
    (:meth:`expand`). ``params`` is the model the controller is given.
    """

    @_built_one_at_a_time
    def __init__(self, params: PlantParams, horizon: int, *, integrated: bool, solver: str, comfort: str = "band",
                 criticality=None, setpoint_c: float = 24.0, comfort_weight: float = 50.0,
                 comfort_quadratic: float = 20.0, unserved_penalty: float | None = None, throughput_cost: float = 0.05,
                 smooth_weight: float = 1e-3, tracking_weight: float = 0.02, cf_epsilon_k: float = 0.1,
                 cf_scale: float = 20.0, steps: list[int] | None = None, input_weight: float = 0.0,
                 energy: str = "kwh", island_budget: bool = False):
        self.params, self.h, self.integrated = params, int(horizon), integrated
        self.island_budget = island_budget and not integrated
        self.comfort = comfort
        if comfort == "criticality":
            solver = "ipopt"  # the paper's comfort factor is not convex
        self.solver = solver
        if steps is None:  # single slots for the first 6 h, then one-hour intervals
            steps = blocking(self.h, params.slots_in(6.0), params.slots_in(1.0))
        self.steps = np.asarray(steps, int)
        if self.steps.sum() != self.h or np.any(self.steps < 1):
            raise ValueError(f"mpc: steps must be positive and sum to the horizon {self.h}, got {list(self.steps)}")
        self.K = K = len(self.steps)
        self.starts = np.concatenate([[0], np.cumsum(self.steps)])
        bld, hvp, bt, ds = params.building, params.hvac, params.battery, params.diesel
        n = self.n = bld.n_zones
        slot_s = float(params.slot_s)
        exact = solver == "ipopt"
        cr = np.full(n, 0.5) if criticality is None else np.asarray(criticality, float)
        self.cr = cr
        step_s = self.steps * slot_s
        hk = step_s / 3600.0  # interval lengths [h]
        phis, b0s = zones.cooling_input_form(bld, step_s)
        self.phis, self.bqs = list(phis), list(b0s)

        sym = ca.SX.sym
        blocks: list[tuple[str, tuple[int, ...]]] = [("T", (n, K + 1)), ("Q", (n, K)), ("shi", (n, K)), ("slo", (n, K))]
        if integrated:
            blocks += [("pch", (K,)), ("pdis", (K,)), ("E", (K + 1,)), ("u", (K,)), ("on", (K,)), ("z", (K,)),
                       ("P", (K + 1,)), ("g", (K,)), ("imp", (K,)), ("exp", (K,)), ("curt", (K,)), ("shed", (K,))]
        if exact:
            blocks += [("mdot", (n, K))]
        if self.island_budget:
            blocks += [("over", (1,))]
        xs, self.slices, off = [], {}, 0
        for name, shape in blocks:
            size = int(np.prod(shape))
            xs.append(sym(name, size))
            self.slices[name] = (slice(off, off + size), shape)
            off += size
        x = ca.vertcat(*xs)
        self.nx = off
        v = {name: self._view(xs[i], shape) for i, (name, shape) in enumerate(blocks)}

        # parameters: prices, the reference plan for the convex form, weights
        pp = {"price": sym("price", K), "sell": sym("sell", K), "tref": sym("tref", n * K), "mref": sym("mref", K),
              "eprice": sym("eprice", K),
              "qref": sym("qref", n * K), "tout": sym("tout", K), "oashare": sym("oashare", K),
              "latcoef": sym("latcoef", n * K), "wE": sym("wE"), "wc": sym("wc"),
              "eterm": sym("eterm", K + 1), "active": sym("active", K), "tset": sym("tset")}
        if self.island_budget:
            pp.update(island=sym("island", K), budget=sym("budget"), overw=sym("overw"))
        self.pnames = list(pp)
        pvec = ca.vertcat(*pp.values())
        tref = ca.reshape(pp["tref"], n, K)
        qref = ca.reshape(pp["qref"], n, K)
        latcoef = ca.reshape(pp["latcoef"], n, K)

        T, Q = v["T"], v["Q"]
        g, self.gnames = [], []

        def add(name, expr):
            g.append(ca.vec(expr))
            self.gnames.append((name, int(ca.vec(expr).numel())))

        # zone dynamics: T_{k+1} - Phi0_k T_k + B0_k Q_k = B0_k (ua T_out + G + d)   (rhs in the bounds)
        add("dyn", ca.horzcat(*[T[:, k + 1] - self.phis[k] @ T[:, k] + self.bqs[k] @ Q[:, k] for k in range(K)]))
        # comfort band at the end of each interval: T - shi <= hi ; T + slo >= lo
        add("hi", T[:, 1:] - v["shi"])
        add("lo", T[:, 1:] + v["slo"])
        tav = 0.5 * (T[:, :K] + T[:, 1:])
        flow_lo, flow_hi = ca.DM(hvp.flow_lo), ca.DM(hvp.flow_hi)
        fan, chil, mks, lat = [], [], [], []
        if exact:
            md = v["mdot"]
            add("qdef", Q - hv.zone_cooling_kw(tav, md, hvp))
            zone_flows = [md[:, k] for k in range(K)]
            mks = [ca.sum1(md[:, k]) for k in range(K)]
            fan = [hv.fan_power_kw(mk, hvp) for mk in mks]
        else:
            # airflow bounds: c_p mdot_lo (T_avg - T_c) <= Q <= c_p mdot_hi (T_avg - T_c), linear in (Q, T)
            if np.any(hvp.flow_lo > 0):  # else Q >= 0 is a plain bound
                add("qlo", ca.horzcat(*[Q[:, k] - hv.zone_cooling_kw(tav[:, k], flow_lo, hvp) for k in range(K)]))
            add("qhi", ca.horzcat(*[Q[:, k] - hv.zone_cooling_kw(tav[:, k], flow_hi, hvp) for k in range(K)]))
            zone_flows = [hv.airflow_linearised_kg_s(Q[:, k], tav[:, k], qref[:, k], tref[:, k], hvp)
                          for k in range(K)]
            mks = [ca.sum1(zf) for zf in zone_flows]
            fan = [hv.fan_power_tangent_kw(mks[k], pp["mref"][k], hvp) for k in range(K)]
        for k in range(K):
            coil = hv.coil_load_kw(ca.sum1(Q[:, k]), mks[k], pp["tout"][k], hvp, pp["oashare"][k])
            lat.append(ca.sum1(moist.latent_coil_load_kw(zone_flows[k], latcoef[:, k])))
            chil.append(hv.chiller_power_linear_kw(coil, hvp, lat[k]))
        fan, chil, lat = ca.vertcat(*fan), ca.vertcat(*chil), ca.vertcat(*lat)
        hvac = fan + chil
        self._hvac_fn = ca.Function("hvac", [x, pvec], [fan, chil, lat])

        # each interval's length [h] times the share of it that counts (1 but past the end of an oracle's
        # run, whose horizon is fixed while the run shrinks): the weight of every per-interval cost
        hk_dm = ca.DM(hk) * pp["active"]
        cost = 0
        viol = v["shi"] + v["slo"]
        if integrated:
            E, P, u, on, z, gen = v["E"], v["P"], v["u"], v["on"], v["z"], v["g"]
            ess, lag, mean, fuel = [], [], [], []
            for k in range(K):
                ess.append(E[k + 1] - bat.stored_energy_kwh(E[k], v["pch"][k], v["pdis"][k], bt, step_s[k]))
                p_end, p_mean = dgen.lag_step(z[k], u[k], ds, step_s[k])
                lag.append(P[k + 1] - p_end)
                mean.append(p_mean)
                fuel.append(dgen.fuel_l(gen[k], on[k], ds, step_s[k]))
            add("ess", ca.vertcat(*ess))
            add("dg", ca.vertcat(*lag))
            dgm, fuel_l = ca.vertcat(*mean), ca.vertcat(*fuel)
            # the generator: setpoint within [min, rated] while running, 0 when off; the lag starts from
            # z = P on (McCormick, exact for a binary on); the bus takes at most what the lag delivers
            add("u_min", u - ds.min_kw * on)          # >= 0
            add("u_max", u - ds.rated_kw * on)        # <= 0
            add("z_le_p", z - P[:K])                  # <= 0
            add("z_le_on", z - ds.rated_kw * on)      # <= 0
            add("z_ge", z - P[:K] - ds.rated_kw * on)  # >= -rated
            add("g_le", gen - dgm)                     # <= 0
            # bus: import - export = net demand - unserved
            demand = grd.net_demand_kw(hvac, 0.0, v["pch"], v["pdis"], -v["curt"], gen)
            add("bus", v["imp"] - v["exp"] - demand + v["shed"])  # = non_hvac - pv
            self._fuel_fn = ca.Function("fuel", [x], [fuel_l])
            cost += ca.sum1(grd.energy_cost_rs(v["imp"], v["exp"], fuel_l, pp["price"], pp["sell"],
                                               ds.fuel_price_rs_per_l, hk_dm))
            # unserved energy at the value of lost load the scenario prices it at (what the yardstick charges)
            voll = params.grid.value_of_lost_load_rs_per_kwh if unserved_penalty is None else unserved_penalty
            cost += voll * ca.dot(hk_dm, v["shed"])
            # the plant throttles a running set only for a surplus that neither the battery nor PV
            # curtailment can take; pricing throttled output above its fuel saving keeps the plan in that order
            throttle_penalty = 2.0 * dgen.marginal_fuel_cost_rs_per_kwh(ds)
            cost += throttle_penalty * ca.dot(hk_dm, dgm - gen)
            cost += throughput_cost * ca.dot(hk_dm, v["pch"] + v["pdis"])
            cost -= ca.dot(pp["eterm"], E)  # the value of stored energy: at the horizon's end (or the run's)
            cost += comfort_weight * ca.sum2(ca.sum1(viol) * hk_dm.T) + comfort_quadratic * ca.sum2(
                ca.sum1(viol**2) * hk_dm.T)
            if not exact:
                # proximal term: the fan's curvature k_f (M - M_ref)^2 around the reference airflow, priced
                # at the interval's marginal energy price (in the cooling powers only, which keeps the Hessian's
                # blocks n x n)
                for k in range(K):
                    mq = ca.sum1(hv.airflow_kg_s(Q[:, k], tref[:, k], hvp))
                    mq_ref = ca.sum1(hv.airflow_kg_s(qref[:, k], tref[:, k], hvp))
                    cost += pp["eprice"][k] * hv.fan_power_kw(mq - mq_ref, hvp) * hk_dm[k]
        else:
            # energy term: kWh (the paper's), or kWh weighted by the forecast price relative to its
            # mean over the horizon ("priced": same scale, but cooling moves to the cheap hours)
            weight = hk_dm if energy == "kwh" else hk_dm * pp["price"] / (ca.sum1(pp["price"]) / K + 1e-9)
            cost += pp["wE"] * ca.dot(weight, hvac)
            if self.island_budget:
                # the island's budget: the HVAC energy over the announced outage's intervals beyond what the
                # battery can carry ("over", >= 0) comes from the generator, weighed at ``overw`` grid kWh each
                add("island", ca.dot(hk_dm * pp["island"], hvac) - v["over"] - pp["budget"])  # <= 0
                cost += pp["wE"] * pp["overw"] * v["over"]
            if comfort == "tracking":
                # the textbook linear-quadratic objective (tests against LQR theory use it)
                w = ca.DM(cr)
                cost += pp["wc"] * 2.0 * tracking_weight * ca.dot(w, ca.mtimes((T[:, 1:] - pp["tset"]) ** 2, hk_dm))
                cost += comfort_weight * ca.sum1(ca.vec(viol))  # slacks priced, so they stay at zero
            elif comfort == "criticality":
                eps2 = cf_epsilon_k**2
                for i in range(n):
                    cf = ca.sum2(1.0 / ca.sqrt((T[i, 1:] - pp["tset"]) ** 2 + eps2))
                    cost += pp["wc"] * cf_scale * cr[i] / cf
            else:
                w = ca.DM(cr)
                per_zone = (comfort_weight * viol + comfort_quadratic * viol**2
                            + tracking_weight * (T[:, 1:] - pp["tset"]) ** 2)
                cost += pp["wc"] * 2.0 * ca.dot(w, ca.mtimes(per_zone, hk_dm))
        # a little smoothing so that equal-cost plans do not chatter
        cost += smooth_weight * ca.sumsqr(Q[:, 1:] - Q[:, :-1]) + input_weight * ca.sumsqr(Q)
        self.g = ca.vertcat(*g)
        self.x, self.p, self.f = x, pvec, cost
        prob = {"x": x, "p": pvec, "f": cost, "g": self.g}
        if exact:
            self.solver_fn = ca.nlpsol("mpc", "ipopt", prob, {
                "ipopt": {"print_level": 0, "tol": 1e-10, "acceptable_tol": 1e-9, "max_iter": 3000,
                          "mu_strategy": "adaptive", "linear_solver": "mumps", "sb": "yes"},
                "print_time": False, "error_on_fail": False})
        else:
            try:
                self.solver_fn = ca.qpsol("mpc", solver, prob, {"error_on_fail": False, "print_time": False,
                                                                **QP_SOLVERS[solver]})
            except RuntimeError as e:  # a plugin that cannot take the problem (hpipm, fatrop: see QP_SOLVERS)
                reason = str(e).strip().splitlines()[-1][:300]
                raise ValueError(f"mpc: solver {solver!r} cannot solve this problem: {reason}") from None
        self._g_fn = ca.Function("g", [x, pvec], [self.g, cost])
        self.x_prev: np.ndarray | None = None

    # ---- slots <-> intervals ----
    def aggregate(self, data: dict) -> dict:
        """Per-slot data (length H) to per-interval data (length K): means, and the tightest comfort band
        and grid availability within each interval."""
        out = dict(data)
        st = self.starts
        for key in ("tout", "gains", "pv", "non_hvac", "price", "sell", "active", "wout", "vent", "latent"):
            if key in data:
                out[key] = np.add.reduceat(np.asarray(data[key], float), st[:-1], axis=0) / (
                    self.steps[:, None] if np.ndim(data[key]) == 2 else self.steps)
        for key, how in (("grid", np.minimum), ("lower", np.maximum), ("upper", np.minimum)):
            if key in data:
                out[key] = how.reduceat(np.asarray(data[key], float), st[:-1])
        return out

    def to_intervals(self, per_slot: np.ndarray) -> np.ndarray:
        """Mean over each interval of a per-slot array (..., H) -> (..., K)."""
        a = np.asarray(per_slot, float)
        return np.add.reduceat(a, self.starts[:-1], axis=-1) / self.steps

    def expand(self, x: dict) -> dict:
        """A plan on intervals to slots: interval values repeated, boundary states interpolated."""
        out = {}
        reps = self.steps
        frac = np.concatenate([np.arange(m_) / m_ for m_ in reps] + [[1.0]])
        idx = np.concatenate([np.full(m_, k) for k, m_ in enumerate(reps)] + [[len(reps) - 1]])
        for name, val in x.items():
            val = np.asarray(val)
            if val.shape[-1] == self.K + 1:  # states at boundaries
                lo, hi = val[..., idx], val[..., np.minimum(idx + 1, self.K)]
                f = frac.copy()
                f[-1] = 1.0
                out[name] = lo + (hi - lo) * f
                out[name][..., -1] = val[..., -1]
            elif val.shape[-1] == self.K:
                out[name] = np.repeat(val, reps, axis=-1)
            else:
                out[name] = val
        return out

    # ---- packing helpers ----
    @staticmethod
    def _view(sx, shape):
        return ca.reshape(sx, shape[0], shape[1]) if len(shape) == 2 else sx

    def unpack(self, x: np.ndarray) -> dict[str, np.ndarray]:
        out = {}
        for name, (sl, shape) in self.slices.items():
            a = np.asarray(x[sl]).reshape(-1)
            out[name] = a.reshape(shape, order="F") if len(shape) == 2 else a
        return out

    def pack(self, parts: dict[str, np.ndarray], fill: float = 0.0) -> np.ndarray:
        x = np.full(self.nx, fill)
        for name, (sl, _shape) in self.slices.items():
            if name in parts:
                x[sl] = np.asarray(parts[name], float).reshape(-1, order="F")
        return x

    def fuel_l(self, x: dict) -> np.ndarray:
        """The fuel the plan burns in each interval, by the diesel model. [L]"""
        return np.asarray(self._fuel_fn(self.pack(x))).reshape(-1)

    def _g_bounds(self, data: dict) -> tuple[np.ndarray, np.ndarray]:
        K, n = self.K, self.n
        ds = self.params.diesel
        lo, hi = [], []
        for name, size in self.gnames:
            if name == "dyn":
                gains = np.asarray(data["gains"], float) + np.asarray(data["d"], float)[None, :]
                heat = zones.heat_input_kw(np.asarray(data["tout"], float)[:, None], gains, self.params.building)
                rhs = np.stack([self.bqs[k] @ heat[k] for k in range(K)], axis=1).reshape(-1, order="F")
                lo.append(rhs), hi.append(rhs)
            elif name == "hi":
                lo.append(np.full(size, -np.inf)), hi.append(np.tile(data["upper"], (n, 1)).reshape(-1, order="F"))
            elif name == "lo":
                lo.append(np.tile(data["lower"], (n, 1)).reshape(-1, order="F")), hi.append(np.full(size, np.inf))
            elif name in ("qlo", "u_min"):
                lo.append(np.zeros(size)), hi.append(np.full(size, np.inf))
            elif name in ("qhi", "u_max", "z_le_p", "z_le_on", "g_le", "island"):
                lo.append(np.full(size, -np.inf)), hi.append(np.zeros(size))
            elif name == "z_ge":
                lo.append(np.full(size, -ds.rated_kw)), hi.append(np.full(size, np.inf))
            elif name in ("qdef", "ess", "dg"):
                lo.append(np.zeros(size)), hi.append(np.zeros(size))
            elif name == "bus":
                rhs = data["non_hvac"] - data["pv"]
                lo.append(rhs), hi.append(rhs)
            else:  # pragma: no cover
                raise KeyError(name)
        return np.concatenate(lo), np.concatenate(hi)

    def _x_bounds(self, data: dict, on_fixed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        K, n = self.K, self.n
        p = self.params
        inf = np.inf
        lb = {"T": np.full((n, K + 1), -inf), "Q": np.zeros((n, K)), "shi": np.zeros((n, K)), "slo": np.zeros((n, K))}
        ub = {"T": np.full((n, K + 1), inf), "Q": np.full((n, K), inf), "shi": np.full((n, K), inf),
              "slo": np.full((n, K), inf)}
        lb["T"][:, 0] = ub["T"][:, 0] = data["t0"]
        if self.island_budget:
            lb["over"], ub["over"] = np.zeros(1), np.full(1, inf)
        if self.solver == "ipopt":
            lb["mdot"] = np.tile(p.hvac.flow_lo[:, None], (1, K))
            ub["mdot"] = np.tile(p.hvac.flow_hi[:, None], (1, K))
        if self.integrated:
            bt, ds, gr = p.battery, p.diesel, p.grid
            e_lo, e_hi = bat.energy_bounds_kwh(bt)
            avail = np.asarray(data["grid"], float)
            imp_lim, exp_lim = grd.grid_limits_kw(gr, avail > 0.5)
            on_lo, on_hi = np.zeros(K), np.ones(K)
            if on_fixed is not None:  # NaN: relaxed
                on_lo = np.where(np.isnan(on_fixed), 0.0, on_fixed)
                on_hi = np.where(np.isnan(on_fixed), 1.0, on_fixed)
            lb.update(pch=np.zeros(K), pdis=np.zeros(K), E=np.full(K + 1, e_lo), u=np.zeros(K), on=on_lo,
                      z=np.zeros(K), P=np.zeros(K + 1), g=np.zeros(K), imp=np.zeros(K), exp=np.zeros(K),
                      curt=np.zeros(K), shed=np.zeros(K))
            ub.update(pch=np.full(K, bt.max_charge_kw), pdis=np.full(K, bt.max_discharge_kw), E=np.full(K + 1, e_hi),
                      u=np.full(K, ds.rated_kw), on=on_hi, z=np.full(K, ds.rated_kw), P=np.full(K + 1, ds.rated_kw),
                      g=np.full(K, ds.rated_kw), imp=imp_lim, exp=exp_lim, curt=np.maximum(data["pv"], 0.0),
                      shed=np.full(K, inf))
            # past the end of an oracle's run the battery rests: the energy left at the end is credited
            # once, at the end, not also spent afterwards
            past = np.asarray(data.get("active", np.ones(K)), float) <= _PAST_THE_RUN + 1e-9
            ub["pch"][past] = ub["pdis"][past] = 0.0
            lb["E"][0] = ub["E"][0] = float(np.clip(data["e0"], e_lo, e_hi))
            lb["P"][0] = ub["P"][0] = float(np.clip(data["p0"], 0.0, ds.rated_kw))
        return self.pack(lb, -inf), self.pack(ub, inf)

    def param_vector(self, data: dict, tref: np.ndarray, mref: np.ndarray, qref=None) -> np.ndarray:
        qref = np.zeros_like(tref) if qref is None else qref
        price = np.asarray(data.get("price", np.zeros(self.K)), float)
        # the marginal kWh: bought from the grid, or (islanded) made by the generator
        islanded = np.asarray(data.get("grid", np.ones(self.K)), float) < 0.5
        eprice = np.where(islanded, np.maximum(price, dgen.marginal_fuel_cost_rs_per_kwh(self.params.diesel)), price)
        share, beta = self.air_parameters(data, tref, mref, qref)
        vals = {"price": price, "sell": data.get("sell", np.zeros(self.K)), "eprice": eprice,
                "tref": tref.reshape(-1, order="F"), "mref": mref, "qref": qref.reshape(-1, order="F"),
                "tout": data["tout"], "oashare": share, "latcoef": beta.reshape(-1, order="F"),
                "wE": data.get("w_e", 0.5), "wc": data.get("w_c", 0.5),
                "eterm": self._eterm(data), "active": data.get("active", np.ones(self.K)),
                "tset": data.get("tset", 24.0)}
        if self.island_budget:
            vals.update(island=islanded.astype(float), budget=data.get("island_budget_kwh", 0.0),
                        overw=data.get("island_weight", 1.0))
        return np.concatenate([np.atleast_1d(np.asarray(vals[k], float)).reshape(-1) for k in self.pnames])

    def _eterm(self, data: dict) -> np.ndarray:
        """Value of a kWh stored at each interval boundary (K + 1): ``eterm_k`` if given, else ``eterm`` at the
        horizon's end. [Rs/kWh]"""
        if "eterm_k" in data:
            return np.asarray(data["eterm_k"], float)
        out = np.zeros(self.K + 1)
        out[-1] = float(data.get("eterm", 0.0))
        return out

    def air_parameters(self, data: dict, tref: np.ndarray, mref: np.ndarray, qref: np.ndarray | None):
        """Per interval: the outdoor air share f = max(f0, V / M_ref) (K,) and the latent coefficients beta
        (n, K) of ``twin.moisture.latent_coil_coefficients_kj_kg``.

        The zones' humidity of each interval is the mean the moisture model's exact step
        (``twin.moisture.zone_moisture_step``) gives along the reference plan: from the zones' humidity now
        (``data["w0"]``), at the reference airflows, with the forecast outdoor humidity, ventilation and
        occupants' moisture. The latent load sum_i mdot_i beta_i is then exact at the reference airflows and
        linear around them (it leaves out that more air dries a zone further, within minutes). beta is 0 where
        the coil is dry along the reference, and everywhere for a model without moisture or data without zone
        humidity. At a cold start (no reference cooling) the reference airflow M_ref is spread over the zones
        in proportion to their maximum airflows."""
        K, n = self.K, self.n
        hvp, mo = self.params.hvac, self.params.moisture
        vent = np.asarray(data.get("vent", np.zeros(K)), float)
        mref = np.asarray(mref, float)
        share = hv.outdoor_air_share(mref, vent, hvp)
        if mo is None or data.get("w0") is None:
            return share, np.zeros((n, K))
        wout = np.asarray(data["wout"], float)
        gain = moist.moisture_gain_kg_s(np.asarray(data.get("latent", np.zeros((K, n))), float), mo)
        qref = np.zeros((n, K)) if qref is None else np.asarray(qref, float)
        flows = np.maximum(hv.airflow_kg_s(qref, np.asarray(tref, float), hvp), 0.0)  # (n, K)
        spread = mref[None, :] * hvp.flow_hi[:, None] / hvp.flow_hi.sum()
        flows = np.where(flows.sum(axis=0) > 0, flows, spread)
        beta = np.zeros((n, K))
        w = np.asarray(data["w0"], float)[None, :]
        for k in range(K):
            w, _, wet, w_mean = moist.zone_moisture_step(w, flows[:, k][None], wout[k:k + 1], gain[k][None],
                                                         share[k:k + 1], self.params.building, hvp, mo,
                                                         float(self.steps[k] * self.params.slot_s))
            if wet[0]:
                beta[:, k] = moist.latent_coil_coefficients_kj_kg(w_mean, wout[k:k + 1], share[k:k + 1], hvp, mo)[0]
        return share, beta

    def hvac_kw(self, x: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(fan, chiller, latent coil load) of a plan in each interval, by the model of the last solve. [kW]"""
        return tuple(np.asarray(v).reshape(-1) for v in self._hvac_fn(self.pack(x), self.last_p))

    def solve(self, data: dict, tref: np.ndarray, mref: np.ndarray, qref: np.ndarray | None = None,
              x0: np.ndarray | None = None) -> QpResult:
        """Solve with per-interval ``data`` (see :meth:`aggregate`) at the reference (tref, mref, qref); the
        generator's running indicator by relax-and-fix (see the module docstring)."""
        res = self._solve_once(data, tref, mref, qref, x0, None)
        if not (res.ok and self.integrated):
            return res
        on = res.x["on"]
        if _BINARY_TOL < on[0] < 1.0 - _BINARY_TOL:
            # the first interval's move is applied now: branch on its running indicator, the rest relaxed
            fixed = np.full(self.K, np.nan)
            best, spent = None, res.solve_ms
            for first in (0.0, 1.0):
                fixed[0] = first
                r = self._solve_once(data, tref, mref, qref, None, fixed)
                spent += r.solve_ms
                if r.ok and (best is None or r.objective < best.objective):
                    best = r
            if best is None:
                return r
            best.solve_ms, best.solves = spent, 3
            best.status = f"{best.status} (branched on/off)"
            return best
        return res

    def _solve_once(self, data, tref, mref, qref, x0, on_fixed) -> QpResult:
        lbx, ubx = self._x_bounds(data, on_fixed)
        lbg, ubg = self._g_bounds(data)
        pv = self.param_vector(data, tref, mref, qref)
        self.last_p = pv
        if x0 is None:
            x0 = self.x_prev if self.x_prev is not None else np.zeros(self.nx)
        x0 = np.clip(x0, np.where(np.isfinite(lbx), lbx, -1e6), np.where(np.isfinite(ubx), ubx, 1e6))
        t0 = time.perf_counter()
        sol = self.solver_fn(x0=x0, p=pv, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        ms = (time.perf_counter() - t0) * 1e3
        st = self.solver_fn.stats()
        x = np.asarray(sol["x"]).reshape(-1)
        # trust, but verify: some QP plugins report success on a wrong answer
        gval, fval = self._g_fn(x, pv)
        gval = np.asarray(gval).reshape(-1)
        scale = 1.0 + np.abs(np.where(np.isfinite(lbg), lbg, 0.0))
        res = float(max(np.max(np.maximum(lbg - gval, 0) / scale, initial=0.0),
                        np.max(np.maximum(gval - ubg, 0) / scale, initial=0.0),
                        np.max(np.maximum(lbx - x, 0), initial=0.0), np.max(np.maximum(x - ubx, 0), initial=0.0)))
        status = str(st.get("return_status", st.get("success", "")))
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(x))) and res < 1e-4
        iters = int(st.get("iter_count", -1))  # -1: the plugin does not report it (PIQP through CasADi)
        if ok:
            self.x_prev = x
        elif res >= 1e-4:
            status = f"{status} (residual {res:.2e})"
        return QpResult(ok, status, iters, ms, float(fval), self.unpack(x), res)


class _MpcBase(Controller):
    """What the MPC family shares: building the problem, the data of a solve, SCP, fallback."""

    horizon_h = 24.0

    def __init__(self, horizon: int | None = None, solver: str = "piqp", scp_max_iter: int = 1, scp_tol: float = 0.05,
                 comfort_weight_rs_per_kh: float = 50.0, comfort: str | None = None, observer_gain: float = 0.5,
                 back_off_k: float = 0.0, observer: str = "gain"):
        if horizon is not None and horizon < 2:
            raise ValueError(f"{self.name}: horizon must be >= 2 slots, got {horizon}")
        super().__init__(horizon)
        if solver not in SOLVERS:
            raise ValueError(f"{self.name}: solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.solver = solver
        self.scp_max_iter = scp_max_iter
        self.scp_tol = scp_tol
        self.comfort_weight = comfort_weight_rs_per_kh
        self.comfort_choice = comfort
        self.observer_gain = observer_gain
        if not (math.isfinite(back_off_k) and 0.0 <= back_off_k < 2.0):
            raise ValueError(f"{self.name}: back_off_k must be in [0, 2) K, got {back_off_k!r}")
        self.back_off_k = float(back_off_k)
        """The band the MPC plans for, tightened by this at both edges (a margin for forecast error). [K]"""
        if observer not in ("gain", "kalman"):
            raise ValueError(f"{self.name}: observer must be 'gain' or 'kalman', got {observer!r}")
        self.observer = observer
        """Where the offset-free disturbance comes from when the observation carries none: ``gain`` (a
        fixed-gain integrator on the one-slot prediction error) or ``kalman`` (the Kalman filter of
        :mod:`controllers.estimator`, run on the observations, with its model: the one this MPC is told)."""

    def _model_of(self, scenario: Scenario) -> PlantParams:
        """The model this controller plans with: the one the scenario tells controllers."""
        return controller_model(scenario)

    def reset(self, scenario: Scenario, seed=None) -> None:
        super().reset(scenario, seed)
        self.model: PlantParams = self._model_of(scenario)
        self.params = self.model
        self._b0_slot = zones.cooling_input_form(self.model.building, float(self.model.slot_s))[1]
        self.problem = self._build(scenario)
        self.plan: dict | None = None
        self.plan_age = 0
        self.d_hat = np.zeros(self.model.n_zones)
        self.t_pred: np.ndarray | None = None
        self.fallbacks = 0
        self._warned_humidity = False
        self.fallback_rule = RuleBasedController()
        self.fallback_rule.reset(scenario, seed)
        self.kalman = None
        self._kalman_fc: Forecast | None = None
        if self.observer == "kalman":
            from .estimator import ZoneEstimator

            self.kalman = ZoneEstimator(scenario)

    def _build(self, scenario: Scenario) -> _Problem:  # pragma: no cover - abstract
        raise NotImplementedError

    # ---- the data of one solve ----
    def _disturbance(self, obs: Observation, fc: Forecast | None = None) -> np.ndarray:
        if obs.disturbance_kw is not None:
            return np.asarray(obs.disturbance_kw, float)
        if self.kalman is not None:
            return self._kalman_disturbance(obs, fc)
        t = np.asarray(obs.zone_temperature_c, float)
        if self.t_pred is not None:
            # the one-slot error explained by a constant gain: e = Bq d  ->  d = Bq^-1 e
            innov = np.linalg.solve(self._b0_slot, t - self.t_pred)
            self.d_hat = np.clip(self.d_hat + self.observer_gain * innov, -3.0, 3.0)
        return self.d_hat

    def _kalman_disturbance(self, obs: Observation, fc: Forecast | None) -> np.ndarray:
        """The Kalman filter's per-zone disturbance after this observation (the filter predicts over the slot
        just past with its inputs: the airflows applied, the outdoor reading, the forecast of that slot)."""
        if self._kalman_fc is None or obs.flow_kg_s is None:
            self.kalman.reset(obs)
        else:
            self.kalman.update({"slot": obs.slot, "zone_temperature_c": list(obs.zone_temperature_c),
                                "soc": obs.soc, "flow_kg_s": list(obs.flow_kg_s),
                                "outdoor_temperature_c": obs.outdoor_temperature_c, "battery_kw": obs.battery_kw,
                                "forecast": self._kalman_fc})
        self._kalman_fc = fc
        self.d_hat = np.asarray(self.kalman.kf.x[self.model.n_zones:2 * self.model.n_zones, 0], float)
        return self.d_hat

    def _gains(self, fc: Forecast) -> np.ndarray:
        """The heat gains over the horizon by the controller's own model (``twin.forecast.model_gains_kw``). [kW]"""
        return model_gains_kw(fc, self.model.building, self.scenario.loads)

    def _data(self, obs: Observation, fc: Forecast, horizon: int) -> dict:
        H = horizon
        lower, upper = fc.comfort_lower_c[:H], fc.comfort_upper_c[:H]
        nxt_lo = np.append(lower[1:], lower[-1])
        nxt_hi = np.append(upper[1:], upper[-1])
        p = self.params
        return {
            "t0": np.asarray(obs.zone_temperature_c, float), "e0": obs.soc * p.battery.capacity_kwh,
            "p0": obs.dg_power_kw, "d": self._disturbance(obs, fc), "tout": fc.outdoor_c[:H],
            "gains": self._gains(fc)[:H],
            "pv": fc.pv_kw[:H], "non_hvac": fc.non_hvac_kw[:H], "price": fc.price_rs_per_kwh[:H],
            "sell": fc.sell_price_rs_per_kwh[:H], "grid": fc.grid_available[:H],
            # the band of slot k and of slot k+1 both hold at their shared boundary
            "lower": np.maximum(lower, nxt_lo) + self.back_off_k, "upper": np.minimum(upper, nxt_hi) - self.back_off_k,
            "tset": self.scenario.comfort.setpoint_c,
            # the value of a kWh left in store at the end: delivered at the horizon's lower-quartile price
            "eterm": float(bat.deliverable_kwh(1.0, p.battery)) * float(np.quantile(fc.price_rs_per_kwh[:H], 0.25)),
            **self._air_data(obs, fc, H),
        }

    def _air_data(self, obs: Observation, fc: Forecast, H: int) -> dict:
        """The zones' humidity now, the forecast outdoor humidity and ventilation: what the latent load and
        the outdoor air share are built from (``_Problem.air_parameters``)."""
        mo = self.model.moisture
        vent = np.zeros(H) if fc.ventilation_kg_s is None else np.asarray(fc.ventilation_kg_s[:H], float)
        if mo is None:
            return {"vent": vent}
        t = np.asarray(obs.zone_temperature_c, float)
        w0 = (moist.default_zone_humidity_kg_kg(t, mo) if obs.zone_humidity_kg_kg is None
              else np.asarray(obs.zone_humidity_kg_kg, float))
        if fc.outdoor_humidity_kg_kg is None:
            if not self._warned_humidity:
                log.warning("%s: the forecast has no outdoor humidity; the latent load leaves outdoor air out",
                            self.name)
                self._warned_humidity = True
            wout = np.full(H, float(w0.mean()))
        else:
            wout = np.asarray(fc.outdoor_humidity_kg_kg[:H], float)
        latent = np.zeros((H, len(t))) if fc.latent_gains_kw is None else np.asarray(fc.latent_gains_kw[:H], float)
        return {"w0": w0, "wout": wout, "vent": vent, "latent": latent}

    def _reference(self, data: dict, H: int):
        """Per-slot T_ref (n, H), M_ref (H,), Q_ref (n, H): the previous plan shifted by one slot, else a
        flat guess."""
        n = self.model.n_zones

        def shift(a):
            a = a[..., 1:]
            pad = max(0, H - a.shape[-1])
            return np.concatenate([a, np.repeat(a[..., -1:], pad, axis=-1)], axis=-1)[..., :H]

        if self.plan is not None and self.plan["Q"].shape[-1] >= 2:
            t = self.plan["T"]
            tav = shift(0.5 * (t[:, :-1] + t[:, 1:]))
            tav[:, 0] = 0.5 * (tav[:, 0] + data["t0"])
            m, q = shift(self.plan["M"]), shift(self.plan["Q"])
        else:
            tav = np.tile(np.minimum(data["t0"], data["upper"][0])[:, None], (1, H))
            m = np.full(H, 0.3 * self.model.hvac.flow_hi.sum())
            q = np.zeros((n, H))
        return np.maximum(tav, self.model.hvac.coil_leaving_c + 2.0), m, q

    def _solve(self, data: dict, H: int):
        """Sequential convex iterations on the interval problem (real-time iteration: one QP when the
        shifted plan is a good reference). Returns (result, iterations, per-interval T_ref)."""
        prob = self.problem
        agg = prob.aggregate(data)
        tref, mref, qref = self._reference(data, H)
        tref, mref, qref = prob.to_intervals(tref), prob.to_intervals(mref), prob.to_intervals(qref)
        res, it, prev_move = None, 0, None
        tc = self.model.hvac.coil_leaving_c
        spent_ms, solves = 0.0, 0
        # without a plan to linearise at (the first slot, or after a fallback) iterate until the airflow
        # agrees with its linearisation; with one, the shifted plan is a good reference (real-time iteration);
        # the same while islanded: a shortfall the linearisation hides there is made up by the generator
        # (or shed), not by the grid
        cold = (self.plan is None or not bool(np.asarray(data.get("grid", [1.0]))[0])) and self.solver != "ipopt"
        max_iter = max(self.scp_max_iter, COLD_START_ITERATIONS) if cold else self.scp_max_iter
        for it in range(1, max_iter + 1):  # noqa: B007 - the count is returned
            res = prob.solve(agg, tref, mref, qref)
            spent_ms, solves = spent_ms + res.solve_ms, solves + res.solves
            res.solve_ms, res.solves = spent_ms, solves  # every solver call of this slot, not only the last
            if not res.ok or self.solver == "ipopt":
                break
            t, q = res.x["T"], res.x["Q"]
            tav = np.maximum(0.5 * (t[:, :-1] + t[:, 1:]), tc + 2.0)
            m_new = hv.airflow_kg_s(q, tav, self.model.hvac).sum(axis=0)
            # converged when the model's airflow agrees with its linearisation, or the first move settles
            gap = float(np.max(np.abs(m_new - mref)))
            move = np.concatenate([hv.airflow_kg_s(q[:, 0], tav[:, 0], self.model.hvac),
                                   [res.x["pch"][0] - res.x["pdis"][0]] if "pch" in res.x else []])
            settled = not cold and prev_move is not None and float(np.max(np.abs(move - prev_move))) < self.scp_tol
            tref, mref, qref, prev_move = tav, np.maximum(m_new, 0.0), q, move
            if gap < self.scp_tol or settled:
                break
        return res, it, tref

    def _first_move(self, res: QpResult) -> np.ndarray:
        if self.solver == "ipopt":
            return np.clip(res.x["mdot"][:, 0], self.model.hvac.flow_lo, self.model.hvac.flow_hi)
        t = res.x["T"]
        return hv.airflow_for_cooling_kg_s(res.x["Q"][:, 0], 0.5 * (t[:, 0] + t[:, 1]), self.model.hvac)

    def _record_plan(self, res: QpResult) -> None:
        """Keep the plan, expanded to slots: the next slot's reference and the diagnostics."""
        x = dict(res.x)
        t = x["T"]
        if self.solver == "ipopt":
            x["M"] = x["mdot"].sum(axis=0)
        else:
            tav = np.maximum(0.5 * (t[:, :-1] + t[:, 1:]), self.model.hvac.coil_leaving_c + 2.0)
            x["M"] = hv.airflow_kg_s(x["Q"], tav, self.model.hvac).sum(axis=0)
        self.plan = self.problem.expand(x)
        self.plan_age = 0
        self.t_pred = self.plan["T"][:, 1].copy()

    def _plan_setpoints(self, j: int) -> Setpoints:
        """Slot ``j`` of the kept plan as setpoints."""
        t = self.plan["T"]
        flow = hv.airflow_for_cooling_kg_s(self.plan["Q"][:, j], 0.5 * (t[:, j] + t[:, j + 1]), self.model.hvac)
        if "pch" in self.plan:
            return Setpoints(flow, float(self.plan["pch"][j] - self.plan["pdis"][j]), float(self.plan["u"][j]))
        return Setpoints(flow, 0.0, 0.0)

    def _diag(self, res: QpResult | None, it: int, fallback: str = "") -> dict:
        d = {"solve_ms": res.solve_ms if res else float("nan"), "solves": res.solves if res else 0,
             "status": res.status if res else "not solved",
             "iterations": res.iterations if res else 0, "scp_iterations": it, "fallbacks": self.fallbacks,
             "objective": res.objective if res else float("nan"), "residual": res.residual if res else float("nan")}
        if fallback:
            d["fallback"] = fallback
        if res is not None and self.plan is not None and not fallback:
            d["zone_temperature_plan"] = self.plan["T"].T.tolist()
            if "E" in self.plan:
                d["soc_plan"] = (self.plan["E"] / self.params.battery.capacity_kwh).tolist()
                d["battery_plan"] = (self.plan["pch"] - self.plan["pdis"]).tolist()
                d["grid_import_plan"] = self.plan["imp"].tolist()
        return d


class IntegratedMpc(_MpcBase):
    """Scenario 1: one economic MPC over the microgrid and the HVAC, every model known.

    Cost over the horizon: sum (v_t import - sigma v_t export + fuel) dt + comfort penalty
    (``comfort_weight_rs_per_kh`` per K h of band violation, plus a quadratic term) + unserved energy
    (at the scenario's value of lost load, 112 Rs/kWh by default) + a small battery throughput cost
    (0.05 Rs/kWh) - the value of the energy left in the battery at the end (discharge efficiency times the
    horizon's lower-quartile price).
    """

    name = "mpc"

    def _build(self, scenario: Scenario) -> _Problem:
        return _Problem(self.model, self.horizon, integrated=True, solver=self.solver,
                        comfort_weight=self.comfort_weight, setpoint_c=scenario.comfort.setpoint_c)

    def act(self, observation: Observation, forecast: Forecast) -> Setpoints:
        H = min(self.horizon, forecast.horizon)
        if H != self.problem.h:
            keep = self.horizon
            self.horizon = H
            self.problem = self._build(self.scenario)
            self.horizon = keep
            self.plan = None
        data = self._data(observation, forecast, H)
        res, it, _ = self._solve(data, H)
        if res is None or not res.ok:
            return self._fallback(observation, forecast, res, it)
        self._record_plan(res)
        flow = self._first_move(res)
        x = res.x
        battery = float(x["pch"][0] - x["pdis"][0])
        dg = float(x["u"][0])
        self.diagnostics = self._diag(res, it)
        # the model's prediction for this slot (the first interval is one slot): fuel and generator output
        _, chil, lat = self.problem.hvac_kw(x)
        self.diagnostics.update(fuel_pred_l=float(self.problem.fuel_l(x)[0]), dg_pred_kw=float(x["g"][0]),
                                chiller_pred_kw=float(chil[0]), coil_latent_pred_kw=float(lat[0]),
                                dg_on=float(x["on"][0]))
        return Setpoints(flow, battery, dg)

    def _fallback(self, obs, fc, res, it) -> Setpoints:
        """Failed solve: the last feasible plan shifted, else the rule baseline's safe action."""
        self.fallbacks += 1
        log.warning("%s: solve failed (%s); falling back", self.name, res.status if res else "no result")
        if self.plan is not None and self.plan_age + 1 < self.plan["Q"].shape[1]:
            self.plan_age += 1
            sp = self._plan_setpoints(self.plan_age)
            self.t_pred = self.plan["T"][:, self.plan_age + 1].copy()
            how = "previous plan"
        else:
            sp = self.fallback_rule.act(obs, fc)
            how = "rule"
        if how == "rule":
            self.t_pred = None
        self.diagnostics = self._diag(res, it, how)
        return sp


class HvacEmpc(_MpcBase):
    """The HVAC economic MPC of the paper (after Jana, Dey, Dasgupta 2020), whose weights a learning
    agent tunes in scenario 2. It decides the zone airflows only.

    Objective over the horizon: w_E E_H + w_c * comfort, E_H the fan and chiller energy [kWh].
    Comfort (``comfort`` option, default the scenario's ``comfort.objective``):

    - ``"band"`` (default, well posed and convex): 2 sum_i CR_i sum_j [50 v_ij dt + 20 v_ij^2 dt
      + 0.02 (T_ij - T_desire)^2 dt], v the band violation [K]: the band is held, and inside it w_c
      pulls towards the setpoint against the energy weight.
    - ``"criticality"`` (the paper's): sum_i CR_i / CF_i with CF_i = sum_j 1 / |T_desire - T_ij(j)|,
      smoothed as 1 / sqrt((T_desire - T_ij)^2 + eps^2) with eps = 0.1 K so that it is differentiable
      where T meets the setpoint, scaled by 20; not convex, so solved with IPOPT. It rewards coming close
      to the setpoint at any one step rather than staying close, which is why it is not the default.

    ``energy="kwh"`` (default, the paper's) weighs the HVAC energy as it is; ``energy="priced"`` weighs each
    slot's energy by its forecast price relative to the horizon's mean (an extension: the same scale for
    w_E, but the eMPC then moves cooling to the cheap hours, which the paper's eMPC cannot).

    ``set_weights(w_e, w_c)`` changes the parameters of the built problem: no rebuild.
    ``island_budget=True`` (an extension for announced outages): the HVAC energy it plans over the forecast's
    islanded slots beyond a budget (``set_island_budget``: what the battery can carry of it) is weighed as
    the generator's: at its marginal fuel cost relative to the horizon's mean price, in grid kWh.
    The battery and the generator follow the rule baseline's rules (``battery="rule"``) or stay idle
    (``battery="idle"``); a learning agent replaces them in scenario 2.
    """

    name = "empc"
    horizon_h = 6.0

    def __init__(self, horizon: int | None = None, w_e: float = 0.5, w_c: float = 0.5, comfort: str | None = None,
                 battery: str = "rule", energy: str = "kwh", island_budget: bool = False, **kw):
        super().__init__(horizon=horizon, comfort=comfort, **kw)
        self.set_weights(w_e, w_c)
        self.island_budget = bool(island_budget)
        self.island_budget_kwh = 0.0
        if battery not in ("rule", "idle"):
            raise ValueError(f"empc: battery must be 'rule' or 'idle', got {battery!r}")
        if energy not in ("kwh", "priced"):
            raise ValueError(f"empc: energy must be 'kwh' or 'priced', got {energy!r}")
        self.battery_mode = battery
        self.energy = energy

    def set_weights(self, w_e: float, w_c: float) -> None:
        for name, v in (("w_e", w_e), ("w_c", w_c)):
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"empc: {name} must be in [0, 1], got {v!r}")
        self.w_e, self.w_c = float(w_e), float(w_c)

    def set_island_budget(self, kwh: float) -> None:
        """The HVAC energy the battery can carry through the announced outage (``island_budget``). [kWh]"""
        if not (math.isfinite(kwh) and kwh >= 0.0):
            raise ValueError(f"empc: the island budget must be a finite number of kWh >= 0, got {kwh!r}")
        self.island_budget_kwh = float(kwh)

    def _build(self, scenario: Scenario) -> _Problem:
        comfort = self.comfort_choice or scenario.comfort.objective
        return _Problem(self.model, self.horizon, integrated=False,
                        solver="ipopt" if comfort == "criticality" else self.solver, comfort=comfort,
                        criticality=scenario.criticality, setpoint_c=scenario.comfort.setpoint_c,
                        comfort_weight=self.comfort_weight, energy=self.energy, island_budget=self.island_budget)

    def airflows(self, observation: Observation, forecast: Forecast) -> np.ndarray:
        """The zone airflows for this slot with the current weights. [kg/s]"""
        H = min(self.horizon, forecast.horizon)
        if H != self.problem.h:
            self.horizon = H
            self.problem = self._build(self.scenario)
            self.plan = None
        data = self._data(observation, forecast, H)
        data["w_e"], data["w_c"] = self.w_e, self.w_c
        if self.island_budget:
            mean_price = max(float(np.mean(forecast.price_rs_per_kwh[:H])), 1e-9)
            data["island_budget_kwh"] = self.island_budget_kwh
            data["island_weight"] = dgen.marginal_fuel_cost_rs_per_kwh(self.model.diesel) / mean_price
        res, it, _ = self._solve(data, H)
        if res is None or not res.ok:
            self.fallbacks += 1
            log.warning("empc: solve failed (%s); thermostat fallback", res.status if res else "no result")
            self.t_pred = None
            self.diagnostics = self._diag(res, it, "rule")
            return np.asarray(self.fallback_rule.act(observation, forecast).flow_kg_s, float)
        self._record_plan(res)
        self.diagnostics = self._diag(res, it)
        self.diagnostics.update(w_e=self.w_e, w_c=self.w_c)
        return self._first_move(res)

    def act(self, observation: Observation, forecast: Forecast) -> Setpoints:
        flow = self.airflows(observation, forecast)
        if self.battery_mode == "idle":
            return Setpoints(flow, 0.0, 0.0)
        rule = self.fallback_rule.act(observation, forecast)
        return Setpoints(flow, rule.battery_kw, rule.dg_kw)


class PricedHvacEmpc(HvacEmpc):
    """The HVAC eMPC with its energy term priced (``energy="priced"``), under its own name so that a
    comparison can list it beside the paper's ``empc``: the fixed-weight baseline of ``combo-priced``."""

    name = "empc-priced"

    def __init__(self, horizon: int | None = None, w_e: float = 0.5, w_c: float = 0.5, energy: str = "priced", **kw):
        super().__init__(horizon=horizon, w_e=w_e, w_c=w_c, energy=energy, **kw)


class Oracle(IntegratedMpc):
    """Perfect foresight: the integrated MPC's problem over the whole run, with the true weather, prices,
    realised gains and outages (not the forecast), the plant's own diesel model, re-solved every slot over
    what remains of the run (the horizon stays the run's length, the slots past the run's end weigh
    nothing). Its total cost is the yardstick of every comparison.

    Re-solving every slot (``resolve_every=1``) keeps the slot model's small mismatch with the plant's
    sub-step physics from accumulating. Stored energy left at the end of the run is valued as the total cost
    values it for every controller (``twin.kpi.stored_energy_credit_rs``), so the oracle optimises exactly
    the total cost it is the yardstick of.
    ``comfort_weight_rs_per_kh`` sets its cost-comfort trade-off; ``hard=True`` prices discomfort so high
    (``HARD_COMFORT_RS_PER_KH``) that its cost is the cost of (near) zero discomfort where that is feasible.
    """

    name = "oracle"
    #: the comfort weight of the hard-comfort oracle [Rs/(K h)]
    HARD_COMFORT_RS_PER_KH = 1e4

    def __init__(self, resolve_every: int = 1, hard: bool = False, **kw):
        # re-solved every slot, the shifted plan is a good linearisation: one convex QP a slot after the cold
        # start (more iterations buy 0.04 % of cost on two summer days at three times the time)
        kw.setdefault("scp_max_iter", 1)
        if hard:
            kw["comfort_weight_rs_per_kh"] = self.HARD_COMFORT_RS_PER_KH
        kw["observer_gain"] = 0.0  # it knows the realised gains: no disturbance to estimate
        super().__init__(horizon=kw.pop("horizon", None), **kw)
        if not (isinstance(resolve_every, int) and resolve_every >= 1):
            raise ValueError(f"oracle: resolve_every must be an integer >= 1, got {resolve_every!r}")
        self.resolve_every = resolve_every
        self.hard = hard
        self.run_dates = None

    def prepare(self, dates) -> None:
        """The dates of the coming run (the loop calls this before ``reset``)."""
        self.run_dates = list(dates)

    def _model_of(self, scenario: Scenario) -> PlantParams:
        """The plant's truth, whatever model the scenario tells controllers: the oracle is the yardstick."""
        return scenario.params

    def _gains(self, fc: Forecast) -> np.ndarray:
        """The realised gains of the true building (:func:`_with_realised_gains`)."""
        return np.asarray(fc.gains_kw, float)

    def reset(self, scenario, seed=None) -> None:
        from twin.forecast import Forecaster
        from twin.world import World

        days = self.run_dates or []
        self.total = len(days) * scenario.params.slots_per_day if days else None
        if self.total:
            self.fixed_horizon = max(2, self.total)  # the problem is built once, over the run's length
        super().reset(scenario, seed)
        self.world = World(scenario)
        self.truth = Forecaster(self.world, error="none")
        prices = [self.world.day(d).price_rs_per_kwh for d in days] or [np.ones(1)]
        self.mean_price = float(np.mean(np.concatenate(prices)))  # the run's mean buying price [Rs/kWh]

    def _data(self, obs: Observation, fc: Forecast, horizon: int) -> dict:
        data = super()._data(obs, fc, horizon)
        left = self.total - self._position(obs) if self.total else horizon
        # past the run's end nothing counts (a small weight keeps the QP there well posed)
        data["active"] = np.where(np.arange(horizon) < left, 1.0, _PAST_THE_RUN)
        # energy left in store at the run's end is worth what the total cost credits it at (twin.kpi's
        # stored-energy credit: as delivered, at the run's mean buying price)
        eterm = np.zeros(self.problem.K + 1)
        end = int(np.searchsorted(self.problem.starts, min(left, horizon)))
        eterm[min(end, self.problem.K)] = float(bat.deliverable_kwh(1.0, self.params.battery)) * self.mean_price
        data["eterm_k"] = eterm
        return data

    def _position(self, obs: Observation) -> int:
        days = self.run_dates or [obs.date]
        return days.index(obs.date) * self.params.slots_per_day + obs.slot if obs.date in days else 0

    def act(self, observation: Observation, forecast: Forecast) -> Setpoints:
        if self.total is None:  # a run the oracle was not told about: plan over a day
            self.total = self.params.slots_per_day
        H = self.problem.h
        truth = _with_realised_gains(self.truth.forecast(observation.date, observation.slot, H), self.world)
        if self.plan is None or self.plan_age + 1 >= self.resolve_every:
            sp = IntegratedMpc.act(self, observation, truth)
        else:
            self.plan_age += 1
            sp = self._plan_setpoints(self.plan_age)
            self.t_pred = self.plan["T"][:, self.plan_age + 1].copy()
            self.diagnostics = {"solve_ms": 0.0, "status": "plan", "plan_age": self.plan_age}
        return sp


def _with_realised_gains(fc: Forecast, world) -> Forecast:
    """The perfect forecast with the realised internal gains and non-HVAC load (the truth)."""
    truth = world.horizon(fc.date, fc.slot, fc.horizon)
    return dataclasses.replace(fc, internal_gains_kw=truth["internal_gains_kw"], non_hvac_kw=truth["non_hvac_kw"],
                               latent_gains_kw=truth["latent_gains_kw"])
