"""Model-based supervisors on CasADi: the integrated economic MPC (the paper's scenario 1), the HVAC
economic MPC after Jana, Dey and Dasgupta (2020) that a learning agent tunes (scenario 2), and the
perfect-foresight optimum (``oracle``).

## The model, derived from the twin's parameters
The zone term mdot_i c_p (T_c - T_i) is bilinear. The MPC takes the zone cooling power
Q_i = c_p mdot_i (T_i - T_c) [kW] as its decision instead: the zone network is then linear,
C dT/dt = -K T + ua T_out + G + d - Q, and is discretised exactly over each interval with the flow-free
transition of ``twin.thermal`` (Phi0 = exp(A0 dt)). The chiller is linear in Q,
P_c = ((1 - f) sum Q + f c_p M (T_out - T_c)) / COP, and the airflow bounds are linear in (Q, T):
c_p mdot_min (T_avg - T_c) <= Q <= c_p mdot_max (T_avg - T_c), T_avg the interval's mean zone
temperature. What remains nonlinear is the airflow M = sum_i Q_i / (c_p (T_avg,i - T_c)) in the fan
power k_f M^2. The fast solver linearises M in (Q, T_avg) at a reference plan, takes the fan's tangent at
the reference airflow in the power balance and its curvature as a proximal cost, and solves the convex
QP with PIQP (bundled with CasADi). By default that is one QP per slot linearised at the previous slot's
plan shifted by one slot (real-time iteration); ``scp_max_iter`` > 1 iterates until the first move and
the linearised airflow settle (``scp_tol``). ``solver="ipopt"`` solves the same problem exactly (airflows
as decisions, Q = c_p mdot (T_avg - T_c) as a bilinear equality, the fan exactly quadratic) with IPOPT
and exact Hessians: the reference that ``benchmarks/bench_mpc.py`` compares the fast solver against.

The horizon (48 slots by default) is split into 12 single slots and then intervals of two slots
(move blocking), which keeps the QP small where the far future is only forecast anyway.

Applied airflow of the first slot: mdot_i = Q_i / (c_p (T_avg,i - T_c)), T_avg the plan's mean zone
temperature over the slot, clipped to the bounds.

Offset-free: the gains carry a per-zone disturbance d [kW], the estimator's when the observation has one,
else the MPC's own one-step observer (the zone temperatures it predicted for now against those it sees).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from twin.battery import self_discharge_factor
from twin.forecast import Forecast
from twin.interface import Observation, Setpoints
from twin.params import PlantParams
from twin.scenario import Scenario
from twin.thermal import zone_transition

from .base import Controller, register
from .rule import RuleBasedController

__all__ = ["MpcModel", "IntegratedMpc", "HvacEmpc", "PricedHvacEmpc", "Oracle", "QpResult", "flows_from_cooling"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MpcModel:
    """The slot model of the MPC family, derived from the plant's parameters (never restated)."""

    n: int
    dt_s: float
    phi: np.ndarray          # (n, n) flow-free zone transition over a slot
    bq: np.ndarray           # (n, n) Gamma0 C^-1: kW per zone -> K after one slot
    ua: np.ndarray           # (n,) exterior conductance [kW/K]
    cp: float
    t_coil: float
    cop: float
    kf: float
    oa: float
    flow_lo: np.ndarray
    flow_hi: np.ndarray
    params: PlantParams

    @classmethod
    def from_params(cls, p: PlantParams) -> MpcModel:
        b, h = p.building, p.hvac
        phi, gamma = zone_transition(np.zeros((1, b.n_zones)), b, h, float(p.slot_s))
        return cls(n=b.n_zones, dt_s=float(p.slot_s), phi=phi[0], bq=gamma[0] / b.capacitance_kj_k[None, :],
                   ua=b.ua_exterior_kw_k.copy(), cp=h.supply_cp_kj_kg_k, t_coil=h.coil_leaving_c,
                   cop=h.chiller_cop, kf=h.fan_coefficient_kw_s2_kg2, oa=h.outdoor_air_fraction,
                   flow_lo=h.flow_lo.copy(), flow_hi=h.flow_hi.copy(), params=p)

    def predict(self, t0, cooling_kw, outdoor_c, gains_kw, disturbance_kw=None) -> np.ndarray:
        """Zone temperatures at the slot boundaries for cooling powers Q (H, n). Returns (H + 1, n). [C]"""
        d = np.zeros(self.n) if disturbance_kw is None else np.asarray(disturbance_kw, float)
        t = [np.asarray(t0, float)]
        for k in range(len(cooling_kw)):
            ext = self.ua * outdoor_c[k] + gains_kw[k] + d - cooling_kw[k]
            t.append(self.phi @ t[-1] + self.bq @ ext)
        return np.array(t)


def flows_from_cooling(cooling_kw, t_avg_c, model: MpcModel) -> np.ndarray:
    """Airflows that deliver cooling Q at zone temperature T: Q / (c_p (T - T_c)), within bounds. [kg/s]"""
    dt = np.maximum(np.asarray(t_avg_c, float) - model.t_coil, 0.5)
    return np.clip(np.asarray(cooling_kw, float) / (model.cp * dt), model.flow_lo, model.flow_hi)


@dataclass
class QpResult:
    ok: bool
    status: str
    iterations: int
    solve_ms: float
    objective: float
    x: dict
    residual: float


def blocking(horizon: int, fine: int = 12, coarse: int = 2) -> list[int]:
    """Interval lengths in slots: ``fine`` single slots, then intervals of ``coarse`` slots (move blocking
    of the far horizon, which keeps the problem small; the first slots keep the slot resolution)."""
    steps = [1] * min(horizon, fine)
    rest = horizon - len(steps)
    steps += [coarse] * (rest // coarse)
    steps += [rest % coarse] if rest % coarse else []
    return steps


class _Problem:
    """One MPC problem over ``horizon`` slots in intervals of ``steps`` slots, built once, solved many times.

    ``integrated=True``: microgrid and HVAC (scenario 1). ``False``: HVAC only (the eMPC), with the
    energy weight w_E and comfort weight w_c as parameters.
    All forecast data enter through the constraint bounds and the parameter vector, never the structure.
    Per-slot data are averaged over each interval (:meth:`aggregate`); plans are expanded back to slots
    (:meth:`expand`).
    """

    def __init__(self, model: MpcModel, horizon: int, *, integrated: bool, solver: str, comfort: str = "band",
                 criticality=None, setpoint_c: float = 24.0, comfort_weight: float = 50.0,
                 comfort_quadratic: float = 20.0, unserved_penalty: float = 200.0, throughput_cost: float = 0.05,
                 smooth_weight: float = 1e-3, tracking_weight: float = 0.02, cf_epsilon_k: float = 0.1,
                 cf_scale: float = 20.0, steps: list[int] | None = None, input_weight: float = 0.0,
                 energy: str = "kwh"):
        self.m, self.h, self.integrated = model, int(horizon), integrated
        self.comfort = comfort
        if comfort == "criticality":
            solver = "ipopt"  # the paper's comfort factor is not convex
        self.solver = solver
        self.steps = np.asarray(steps if steps is not None else blocking(self.h), int)
        if self.steps.sum() != self.h or np.any(self.steps < 1):
            raise ValueError(f"mpc: steps must be positive and sum to the horizon {self.h}, got {list(self.steps)}")
        self.K = K = len(self.steps)
        self.starts = np.concatenate([[0], np.cumsum(self.steps)])
        n = model.n
        p = model.params
        bt, ds = p.battery, p.diesel
        dth = model.dt_s / 3600.0
        exact = solver == "ipopt"
        cr = np.full(n, 0.5) if criticality is None else np.asarray(criticality, float)
        self.cr = cr
        hk = self.steps * dth  # interval lengths [h]
        # exact flow-free transitions for each interval length
        trans = {}
        for m_ in sorted(set(self.steps.tolist())):
            phi, gam = zone_transition(np.zeros((1, n)), p.building, p.hvac, m_ * model.dt_s)
            trans[m_] = (phi[0], gam[0] / p.building.capacitance_kj_k[None, :])
        self.phis = [trans[m_][0] for m_ in self.steps]
        self.bqs = [trans[m_][1] for m_ in self.steps]

        sym = ca.SX.sym
        blocks: list[tuple[str, tuple[int, ...]]] = [("T", (n, K + 1)), ("Q", (n, K)), ("shi", (n, K)), ("slo", (n, K))]
        if integrated:
            blocks += [("pch", (K,)), ("pdis", (K,)), ("E", (K + 1,)), ("u", (K,)), ("P", (K + 1,)),
                       ("imp", (K,)), ("exp", (K,)), ("curt", (K,)), ("shed", (K,))]
        if exact:
            blocks += [("mdot", (n, K))]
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
              "qref": sym("qref", n * K), "tout": sym("tout", K), "wE": sym("wE"), "wc": sym("wc"),
              "eterm": sym("eterm"), "tset": sym("tset")}
        self.pnames = list(pp)
        pvec = ca.vertcat(*pp.values())
        tref = ca.reshape(pp["tref"], n, K)
        qref = ca.reshape(pp["qref"], n, K)

        T, Q = v["T"], v["Q"]
        g, self.gnames = [], []

        def add(name, expr):
            g.append(ca.vec(expr))
            self.gnames.append((name, int(ca.vec(expr).numel())))

        # zone dynamics: T_{k+1} - Phi_k T_k + Bq_k Q_k = Bq_k (ua T_out + G + d)   (rhs in the bounds)
        add("dyn", ca.horzcat(*[T[:, k + 1] - self.phis[k] @ T[:, k] + self.bqs[k] @ Q[:, k] for k in range(K)]))
        # comfort band at the end of each interval: T - shi <= hi ; T + slo >= lo
        add("hi", T[:, 1:] - v["shi"])
        add("lo", T[:, 1:] + v["slo"])
        tav = 0.5 * (T[:, :K] + T[:, 1:])
        fan, chil = [], []
        if exact:
            md = v["mdot"]
            add("qdef", Q - model.cp * md * (tav - model.t_coil))
            mks = [ca.sum1(md[:, k]) for k in range(K)]
            fan = [model.kf * mk**2 for mk in mks]
        else:
            # airflow bounds: c_p mdot_lo (T_avg - T_c) <= Q <= c_p mdot_hi (T_avg - T_c), linear in (Q, T)
            if np.any(model.flow_lo > 0):  # else Q >= 0 is a plain bound
                add("qlo", Q - model.cp * (model.flow_lo[:, None] * (tav - model.t_coil)))
            add("qhi", Q - model.cp * (model.flow_hi[:, None] * (tav - model.t_coil)))
            # airflow M = sum Q / (c_p (T_avg - T_c)), linearised in (Q, T_avg) at the reference plan
            dref = tref - model.t_coil
            mks = [ca.sum1(Q[:, k] / dref[:, k] - qref[:, k] * (tav[:, k] - tref[:, k]) / dref[:, k] ** 2) / model.cp
                   for k in range(K)]
            fan = [model.kf * (2 * pp["mref"][k] * mks[k] - pp["mref"][k] ** 2) for k in range(K)]
        for k in range(K):
            outdoor_air = model.oa * model.cp * mks[k] * (pp["tout"][k] - model.t_coil)
            chil.append(((1 - model.oa) * ca.sum1(Q[:, k]) + outdoor_air) / model.cop)
        fan, chil = ca.vertcat(*fan), ca.vertcat(*chil)
        hvac = fan + chil
        self._hvac_fn = ca.Function("hvac", [x, pvec], [fan, chil])

        hk_dm = ca.DM(hk)
        cost = 0
        viol = v["shi"] + v["slo"]
        if integrated:
            ak = np.exp(-self.steps * model.dt_s / ds.lag_s)
            betak = ds.lag_s / (self.steps * model.dt_s) * (1 - ak)
            decayk = np.array([self_discharge_factor(bt, m_ * model.dt_s) for m_ in self.steps])
            E, P, u = v["E"], v["P"], v["u"]
            add("ess", E[1:] - ca.DM(decayk) * E[:K] - bt.charge_efficiency * v["pch"] * hk_dm
                + v["pdis"] * hk_dm / bt.discharge_efficiency)
            add("dg", P[1:] - u - (P[:K] - u) * ca.DM(ak))
            dgm = u + (P[:K] - u) * ca.DM(betak)
            # bus: imp - exp - curt + dg + dis - ch + shed - hvac = non_hvac - pv
            add("bus", v["imp"] - v["exp"] - v["curt"] + dgm + v["pdis"] - v["pch"] + v["shed"] - hvac)
            fuel_rs_per_kwh = ds.fuel_price_rs_per_l * (ds.fuel_slope_l_per_kwh + ds.fuel_intercept_l_per_h_per_kw)
            cost += ca.dot(pp["price"] * hk_dm, v["imp"]) - ca.dot(pp["sell"] * hk_dm, v["exp"])
            cost += fuel_rs_per_kwh * ca.dot(hk_dm, dgm)
            cost += unserved_penalty * ca.dot(hk_dm, v["shed"])
            cost += throughput_cost * ca.dot(hk_dm, v["pch"] + v["pdis"])
            cost -= pp["eterm"] * E[K]
            cost += comfort_weight * ca.sum2(ca.sum1(viol) * hk_dm.T) + comfort_quadratic * ca.sum2(
                ca.sum1(viol**2) * hk_dm.T)
            if not exact:
                # proximal term: the fan's curvature around the reference airflow, priced at the interval's
                # price (in the cooling powers only, which keeps the Hessian's blocks n x n)
                for k in range(K):
                    mq = ca.sum1(Q[:, k] / dref[:, k]) / model.cp
                    mq_ref = ca.sum1(qref[:, k] / dref[:, k]) / model.cp
                    cost += pp["price"][k] * model.kf * (mq - mq_ref) ** 2 * hk[k]
        else:
            # energy term: kWh (the paper's), or kWh weighted by the forecast price relative to its
            # mean over the horizon ("priced": same scale, but cooling moves to the cheap hours)
            weight = hk_dm if energy == "kwh" else hk_dm * pp["price"] / (ca.sum1(pp["price"]) / K + 1e-9)
            cost += pp["wE"] * ca.dot(weight, hvac)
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
            self.solver_fn = ca.qpsol("mpc", "piqp", prob, {
                "error_on_fail": False, "print_time": False,
                "piqp": {"eps_abs": 1e-7, "eps_rel": 1e-8, "verbose": False}})
        self._g_fn = ca.Function("g", [x, pvec], [self.g, cost])
        self.x_prev: np.ndarray | None = None

    # ---- slots <-> intervals ----
    def aggregate(self, data: dict) -> dict:
        """Per-slot data (length H) to per-interval data (length K): means, and the tightest comfort band
        and grid availability within each interval."""
        out = dict(data)
        st = self.starts
        for key in ("tout", "gains", "pv", "non_hvac", "price", "sell"):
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

    def _g_bounds(self, data: dict) -> tuple[np.ndarray, np.ndarray]:
        m, K, n = self.m, self.K, self.m.n
        lo, hi = [], []
        for name, size in self.gnames:
            if name == "dyn":
                ext = (m.ua[:, None] * data["tout"][None, :] + np.asarray(data["gains"]).T + data["d"][:, None])
                rhs = np.stack([self.bqs[k] @ ext[:, k] for k in range(K)], axis=1).reshape(-1, order="F")
                lo.append(rhs), hi.append(rhs)
            elif name == "hi":
                lo.append(np.full(size, -np.inf)), hi.append(np.tile(data["upper"], (n, 1)).reshape(-1, order="F"))
            elif name == "lo":
                lo.append(np.tile(data["lower"], (n, 1)).reshape(-1, order="F")), hi.append(np.full(size, np.inf))
            elif name == "qlo":
                lo.append(np.zeros(size)), hi.append(np.full(size, np.inf))
            elif name == "qhi":
                lo.append(np.full(size, -np.inf)), hi.append(np.zeros(size))
            elif name in ("qdef", "ess", "dg"):
                lo.append(np.zeros(size)), hi.append(np.zeros(size))
            elif name == "bus":
                rhs = data["non_hvac"] - data["pv"]
                lo.append(rhs), hi.append(rhs)
            else:  # pragma: no cover
                raise KeyError(name)
        return np.concatenate(lo), np.concatenate(hi)

    def _x_bounds(self, data: dict) -> tuple[np.ndarray, np.ndarray]:
        m, K, n = self.m, self.K, self.m.n
        p = m.params
        inf = np.inf
        lb = {"T": np.full((n, K + 1), -inf), "Q": np.zeros((n, K)), "shi": np.zeros((n, K)), "slo": np.zeros((n, K))}
        ub = {"T": np.full((n, K + 1), inf), "Q": np.full((n, K), inf), "shi": np.full((n, K), inf),
              "slo": np.full((n, K), inf)}
        lb["T"][:, 0] = ub["T"][:, 0] = data["t0"]
        if self.solver == "ipopt":
            lb["mdot"] = np.tile(m.flow_lo[:, None], (1, K))
            ub["mdot"] = np.tile(m.flow_hi[:, None], (1, K))
        if self.integrated:
            bt, ds, gr = p.battery, p.diesel, p.grid
            cap = bt.capacity_kwh
            avail = np.asarray(data["grid"], float)
            lb.update(pch=np.zeros(K), pdis=np.zeros(K), E=np.full(K + 1, bt.soc_min * cap), u=np.zeros(K),
                      P=np.full(K + 1, -inf), imp=np.zeros(K), exp=np.zeros(K), curt=np.zeros(K), shed=np.zeros(K))
            ub.update(pch=np.full(K, bt.max_charge_kw), pdis=np.full(K, bt.max_discharge_kw),
                      E=np.full(K + 1, bt.soc_max * cap), u=np.full(K, ds.rated_kw), P=np.full(K + 1, inf),
                      imp=gr.import_limit_kw * avail, exp=gr.export_limit_kw * avail,
                      curt=np.maximum(data["pv"], 0.0), shed=np.full(K, inf))
            e0 = float(np.clip(data["e0"], bt.soc_min * cap, bt.soc_max * cap))
            lb["E"][0] = ub["E"][0] = e0
            lb["P"][0] = ub["P"][0] = data["p0"]
        return self.pack(lb, -inf), self.pack(ub, inf)

    def param_vector(self, data: dict, tref: np.ndarray, mref: np.ndarray, qref=None) -> np.ndarray:
        qref = np.zeros_like(tref) if qref is None else qref
        vals = {"price": data.get("price", np.zeros(self.K)), "sell": data.get("sell", np.zeros(self.K)),
                "tref": tref.reshape(-1, order="F"), "mref": mref, "qref": qref.reshape(-1, order="F"),
                "tout": data["tout"], "wE": data.get("w_e", 0.5), "wc": data.get("w_c", 0.5),
                "eterm": data.get("eterm", 0.0), "tset": data.get("tset", 24.0)}
        return np.concatenate([np.atleast_1d(np.asarray(vals[k], float)).reshape(-1) for k in self.pnames])

    def solve(self, data: dict, tref: np.ndarray, mref: np.ndarray, qref: np.ndarray | None = None,
              x0: np.ndarray | None = None) -> QpResult:
        """Solve with per-interval ``data`` (see :meth:`aggregate`) at the reference (tref, mref, qref)."""
        lbx, ubx = self._x_bounds(data)
        lbg, ubg = self._g_bounds(data)
        pv = self.param_vector(data, tref, mref, qref)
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

    horizon = 48

    def __init__(self, horizon: int = 48, solver: str = "piqp", scp_max_iter: int = 1, scp_tol: float = 0.05,
                 comfort_weight_rs_per_kh: float = 50.0, comfort: str | None = None, observer_gain: float = 0.5):
        super().__init__()
        if horizon < 2:
            raise ValueError(f"{self.name}: horizon must be >= 2 slots, got {horizon}")
        if solver not in ("piqp", "ipopt"):
            raise ValueError(f"{self.name}: solver must be 'piqp' or 'ipopt', got {solver!r}")
        self.horizon = int(horizon)
        self.solver = solver
        self.scp_max_iter = scp_max_iter
        self.scp_tol = scp_tol
        self.comfort_weight = comfort_weight_rs_per_kh
        self.comfort_choice = comfort
        self.observer_gain = observer_gain

    def reset(self, scenario: Scenario, seed=None) -> None:
        super().reset(scenario, seed)
        self.model = MpcModel.from_params(scenario.params)
        self.problem = self._build(scenario)
        self.plan: dict | None = None
        self.plan_age = 0
        self.d_hat = np.zeros(self.model.n)
        self.t_pred: np.ndarray | None = None
        self.fallbacks = 0
        self.fallback_rule = RuleBasedController()
        self.fallback_rule.reset(scenario, seed)

    def _build(self, scenario: Scenario) -> _Problem:  # pragma: no cover - abstract
        raise NotImplementedError

    # ---- the data of one solve ----
    def _disturbance(self, obs: Observation) -> np.ndarray:
        if obs.disturbance_kw is not None:
            return np.asarray(obs.disturbance_kw, float)
        t = np.asarray(obs.zone_temperature_c, float)
        if self.t_pred is not None:
            # the one-slot error explained by a constant gain: e = Bq d  ->  d = Bq^-1 e
            innov = np.linalg.solve(self.model.bq, t - self.t_pred)
            self.d_hat = np.clip(self.d_hat + self.observer_gain * innov, -3.0, 3.0)
        return self.d_hat

    def _data(self, obs: Observation, fc: Forecast, horizon: int) -> dict:
        H = horizon
        lower, upper = fc.comfort_lower_c[:H], fc.comfort_upper_c[:H]
        nxt_lo = np.append(lower[1:], lower[-1])
        nxt_hi = np.append(upper[1:], upper[-1])
        p = self.params
        return {
            "t0": np.asarray(obs.zone_temperature_c, float), "e0": obs.soc * p.battery.capacity_kwh,
            "p0": obs.dg_power_kw, "d": self._disturbance(obs), "tout": fc.outdoor_c[:H], "gains": fc.gains_kw[:H],
            "pv": fc.pv_kw[:H], "non_hvac": fc.non_hvac_kw[:H], "price": fc.price_rs_per_kwh[:H],
            "sell": fc.sell_price_rs_per_kwh[:H], "grid": fc.grid_available[:H],
            # the band of slot k and of slot k+1 both hold at their shared boundary
            "lower": np.maximum(lower, nxt_lo), "upper": np.minimum(upper, nxt_hi),
            "tset": self.scenario.comfort.setpoint_c,
            "eterm": p.battery.discharge_efficiency * float(np.quantile(fc.price_rs_per_kwh[:H], 0.25)),
        }

    def _reference(self, data: dict, H: int):
        """Per-slot T_ref (n, H), M_ref (H,), Q_ref (n, H): the previous plan shifted by one slot, else a
        flat guess."""
        n = self.model.n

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
            m = np.full(H, 0.3 * self.model.flow_hi.sum())
            q = np.zeros((n, H))
        return np.maximum(tav, self.model.t_coil + 2.0), m, q

    def _solve(self, data: dict, H: int):
        """Sequential convex iterations on the interval problem (real-time iteration: one QP when the
        shifted plan is a good reference). Returns (result, iterations, per-interval T_ref)."""
        prob = self.problem
        agg = prob.aggregate(data)
        tref, mref, qref = self._reference(data, H)
        tref, mref, qref = prob.to_intervals(tref), prob.to_intervals(mref), prob.to_intervals(qref)
        res, it, prev_move = None, 0, None
        cp, tc = self.model.cp, self.model.t_coil
        for it in range(1, self.scp_max_iter + 1):  # noqa: B007 - the count is returned
            res = prob.solve(agg, tref, mref, qref)
            if not res.ok or self.solver == "ipopt":
                break
            t, q = res.x["T"], res.x["Q"]
            tav = np.maximum(0.5 * (t[:, :-1] + t[:, 1:]), tc + 2.0)
            m_new = (q / (cp * (tav - tc))).sum(axis=0)
            # converged when the model's airflow agrees with its linearisation, or the first move settles
            gap = float(np.max(np.abs(m_new - mref)))
            move = np.concatenate([q[:, 0] / (cp * (tav[:, 0] - tc)),
                                   [res.x["pch"][0] - res.x["pdis"][0]] if "pch" in res.x else []])
            settled = prev_move is not None and float(np.max(np.abs(move - prev_move))) < self.scp_tol
            tref, mref, qref, prev_move = tav, np.maximum(m_new, 0.0), q, move
            if gap < self.scp_tol or settled:
                break
        return res, it, tref

    def _first_move(self, res: QpResult) -> np.ndarray:
        if self.solver == "ipopt":
            return np.clip(res.x["mdot"][:, 0], self.model.flow_lo, self.model.flow_hi)
        t = res.x["T"]
        return flows_from_cooling(res.x["Q"][:, 0], 0.5 * (t[:, 0] + t[:, 1]), self.model)

    def _record_plan(self, res: QpResult) -> None:
        """Keep the plan, expanded to slots: the next slot's reference and the diagnostics."""
        x = dict(res.x)
        t = x["T"]
        if self.solver == "ipopt":
            x["M"] = x["mdot"].sum(axis=0)
        else:
            tav = np.maximum(0.5 * (t[:, :-1] + t[:, 1:]), self.model.t_coil + 2.0)
            x["M"] = (x["Q"] / (self.model.cp * (tav - self.model.t_coil))).sum(axis=0)
        self.plan = self.problem.expand(x)
        self.plan_age = 0
        self.t_pred = self.plan["T"][:, 1].copy()

    def _plan_setpoints(self, j: int) -> Setpoints:
        """Slot ``j`` of the kept plan as setpoints."""
        t = self.plan["T"]
        flow = flows_from_cooling(self.plan["Q"][:, j], 0.5 * (t[:, j] + t[:, j + 1]), self.model)
        if "pch" in self.plan:
            return Setpoints(flow, float(self.plan["pch"][j] - self.plan["pdis"][j]), float(self.plan["u"][j]))
        return Setpoints(flow, 0.0, 0.0)

    def _diag(self, res: QpResult | None, it: int, fallback: str = "") -> dict:
        d = {"solve_ms": res.solve_ms if res else float("nan"), "status": res.status if res else "not solved",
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


@register
class IntegratedMpc(_MpcBase):
    """Scenario 1: one economic MPC over the microgrid and the HVAC, every model known.

    Cost over the horizon: sum (v_t import - sigma v_t export + fuel) dt + comfort penalty
    (``comfort_weight_rs_per_kh`` per K h of band violation, plus a quadratic term) + unserved energy
    (200 Rs/kWh) + a small battery throughput cost (0.05 Rs/kWh) - the value of the energy left in the
    battery at the end (discharge efficiency times the horizon's lower-quartile price).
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


@register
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
    The battery and the generator follow the rule baseline's rules (``battery="rule"``) or stay idle
    (``battery="idle"``); a learning agent replaces them in scenario 2.
    """

    name = "empc"
    horizon = 12

    def __init__(self, horizon: int = 12, w_e: float = 0.5, w_c: float = 0.5, comfort: str | None = None,
                 battery: str = "rule", energy: str = "kwh", **kw):
        super().__init__(horizon=horizon, comfort=comfort, **kw)
        self.set_weights(w_e, w_c)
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

    def _build(self, scenario: Scenario) -> _Problem:
        comfort = self.comfort_choice or scenario.comfort.objective
        return _Problem(self.model, self.horizon, integrated=False,
                        solver="ipopt" if comfort == "criticality" else self.solver, comfort=comfort,
                        criticality=scenario.criticality, setpoint_c=scenario.comfort.setpoint_c,
                        comfort_weight=self.comfort_weight, energy=self.energy)

    def airflows(self, observation: Observation, forecast: Forecast) -> np.ndarray:
        """The zone airflows for this slot with the current weights. [kg/s]"""
        H = min(self.horizon, forecast.horizon)
        if H != self.problem.h:
            self.horizon = H
            self.problem = self._build(self.scenario)
            self.plan = None
        data = self._data(observation, forecast, H)
        data["w_e"], data["w_c"] = self.w_e, self.w_c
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


@register
class PricedHvacEmpc(HvacEmpc):
    """The HVAC eMPC with its energy term priced (``energy="priced"``), under its own name so that a
    comparison can list it beside the paper's ``empc``: the fixed-weight baseline of ``combo-priced``."""

    name = "empc-priced"

    def __init__(self, horizon: int = 12, w_e: float = 0.5, w_c: float = 0.5, energy: str = "priced", **kw):
        super().__init__(horizon=horizon, w_e=w_e, w_c=w_c, energy=energy, **kw)


@register
class Oracle(IntegratedMpc):
    """Perfect foresight: the integrated MPC's problem over the whole run at once, with the true weather,
    prices, realised gains and outages (not the forecast). Its cost is the yardstick of every comparison.

    The plan is solved once over the run (to convergence of the convex iterations) and re-solved every
    ``resolve_every`` slots over the remaining run, so the small mismatch between the MPC's slot model
    and the plant's sub-step physics does not accumulate.
    """

    name = "oracle"

    def __init__(self, resolve_every: int = 8, **kw):
        kw.setdefault("scp_max_iter", 6)
        kw.setdefault("scp_tol", 0.01)
        kw["observer_gain"] = 0.0  # it knows the realised gains: no disturbance to estimate
        super().__init__(horizon=kw.pop("horizon", 48), **kw)
        self.resolve_every = resolve_every
        self.run_dates = None

    def prepare(self, dates) -> None:
        """The dates of the coming run (the loop calls this before ``reset``)."""
        self.run_dates = list(dates)

    def reset(self, scenario, seed=None) -> None:
        from twin.forecast import Forecaster
        from twin.world import World

        super().reset(scenario, seed)
        self.world = World(scenario)
        self.truth = Forecaster(self.world, error="none")
        self.k = 0
        self.total = None

    def act(self, observation: Observation, forecast: Forecast) -> Setpoints:
        spd = self.params.slots_per_day
        if self.total is None:
            days = self.run_dates or [observation.date]
            self.total = len(days) * spd
            self.k = days.index(observation.date) * spd + observation.slot if observation.date in days else 0
        # one problem over the run's length; later re-solves look that far ahead (past the run's end)
        H = max(2, self.total)
        truth = _with_realised_gains(self.truth.forecast(observation.date, observation.slot, H), self.world)
        if self.plan is None or self.plan_age + 1 >= self.resolve_every:
            self.horizon = H
            sp = IntegratedMpc.act(self, observation, truth)
        else:
            self.plan_age += 1
            sp = self._plan_setpoints(self.plan_age)
            self.t_pred = self.plan["T"][:, self.plan_age + 1].copy()
            self.diagnostics = {"solve_ms": 0.0, "status": "plan", "plan_age": self.plan_age}
        self.k += 1
        return sp


def _with_realised_gains(fc: Forecast, world) -> Forecast:
    """The perfect forecast with the realised internal gains and non-HVAC load (the truth)."""
    truth = world.horizon(fc.date, fc.slot, fc.horizon)
    return dataclasses.replace(fc, internal_gains_kw=truth["internal_gains_kw"], non_hvac_kw=truth["non_hvac_kw"])
