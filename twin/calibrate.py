"""Grey-box identification of a building's model from measurements (``cotwin calibrate``).

What is identified
------------------
The zone network of :mod:`twin.zones` with the building's geometry as drawn (floor areas, walls, windows:
the prior building) and a multiplier on each quantity a drawing does not pin down:

=========================  ==============================================  ==========  =====
parameter                  multiplies                                      per zone    prior
=========================  ==============================================  ==========  =====
``capacitance``            zone capacitance ``C_i``                         yes         x1, factor 2
``envelope_ua``            conductance to outdoors ``ua_i``                 yes         x1, factor 2
``interior_ua``            every interior wall's conductance                no          x1, factor 2
``solar_aperture``         the solar gains of the zone's windows and walls  yes         x1, factor 1.6
``internal_gains``         the scheduled internal gains reaching the zone   yes         x1, factor 1.6
=========================  ==============================================  ==========  =====

The multipliers are the :class:`twin.zones.BuildingParams` fields ``capacitance_scale``,
``ua_exterior_scale``, ``ua_interior_scale``, ``solar_aperture_scale`` and ``internal_gains_scale``, so the
calibrated model is a building every consumer already understands. The chiller's COP and the fan
coefficient follow from the HVAC meter by linear least squares on the component model of
:mod:`twin.hvac` (``P = k_f M^2 + (coil sensible + coil latent) / COP``).

How
---
Output-error estimation by direct **multiple shooting**: a zone-temperature state at every slot boundary,
the zone ODE of :mod:`twin.zones` integrated over each slot (RK4, airflow, outdoor temperature and gains
held at their slot means) as an equality constraint, the misfit of the measured temperatures plus a
Gaussian prior on the log-multipliers as the objective, solved by IPOPT through CasADi. Multiple shooting
rather than single shooting: the slow modes of a 7-zone building over 14 days make a single-shooting
objective badly conditioned, while the shooting states keep the problem sparse (one block per slot) and
start from the measurements. Output error rather than a one-step (equation-error) fit: a model for a 24 h
open-loop MPC must predict a day, not a slot, and the sensor noise would bias an equation-error fit.

IPOPT runs on a limited-memory (L-BFGS) Hessian first: the exact Hessian of the mapped RK4 model gives
the same optimum in fewer iterations, but building it costs more than the whole solve (13 s against 5 s
for 14 days of 7 zones). Where L-BFGS stalls (data that hardly see a zone make the problem badly
conditioned: 265 iterations and a failed step), the exact Hessian takes over from where it stopped.
Standard errors come from the Gauss-Newton Hessian of the objective at the optimum, reduced to the null
space of the shooting constraints (the states eliminated: a Laplace approximation of the posterior),
scaled by the residual variance. A multiplier whose posterior spread is not much below its prior's
(:data:`UNIDENTIFIED_RATIO`) is reported as not identified by the data.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .forecast import gain_parts_kw
from .params import PlantParams
from .zones import BuildingParams, zone_heat_balance_kw, zone_step

__all__ = ["CalibrationData", "CalibrationResult", "ParameterEstimate", "PARAMETER_GROUPS", "identify",
           "predict_one_slot", "predict_open_loop", "validate", "fit_hvac", "calibrated_params", "drop_stuck",
           "UNIDENTIFIED_RATIO", "prior_building"]

log = logging.getLogger(__name__)

#: group -> (per zone, prior standard deviation of the log-multiplier, unit of the physical value)
PARAMETER_GROUPS = {
    "capacitance": (True, math.log(2.0), "kJ/K"),
    "envelope_ua": (True, math.log(2.0), "kW/K"),
    "interior_ua": (False, math.log(2.0), "-"),
    "solar_aperture": (True, math.log(1.6), "-"),
    "internal_gains": (True, math.log(1.6), "-"),
}
#: bounds of every multiplier [-]
SCALE_BOUNDS = (0.2, 5.0)
#: posterior / prior standard deviation above which a multiplier counts as not identified
UNIDENTIFIED_RATIO = 0.5
#: RK4 steps per slot of the shooting model
RK4_STEPS = 3


@dataclass
class CalibrationData:
    """Measurements of a building over consecutive slots: what a calibration needs and nothing of the truth.

    ``temperature_c`` holds the readings at the N+1 slot boundaries (NaN: no reading); the inputs are slot
    means over the N slots. ``solar_basis_kw`` and ``internal_basis_kw`` are the gains of the prior building
    at multiplier 1 (from the forecast's facade irradiance, horizontal irradiance and occupancy)."""

    dates: list[dt.date]
    """Date of each slot. (N,)"""
    slot_of_day: np.ndarray
    slot_s: float
    temperature_c: np.ndarray
    """Zone readings at the slot boundaries. [C], (N+1, n)"""
    flow_kg_s: np.ndarray
    """Supply airflow applied over each slot. [kg/s], (N, n)"""
    outdoor_c: np.ndarray
    """Outdoor temperature over each slot. [C], (N,)"""
    solar_basis_kw: np.ndarray
    internal_basis_kw: np.ndarray
    hvac_kw: np.ndarray | None = None
    """Metered HVAC power over each slot (NaN: none). [kW], (N,)"""
    ventilation_kg_s: np.ndarray | None = None
    latent_kw: np.ndarray | None = None
    """Latent coil load over each slot, from the humidity readings (None: a sensible-only site). [kW], (N,)"""
    breaks: np.ndarray | None = None
    """Slot k starts a new segment (the readings are not continuous from slot k-1). (N,) bool"""
    truth_c: np.ndarray | None = None
    """The plant's true zone temperatures at the boundaries, if the source has them (judging only). (N+1, n)"""
    source: str = ""
    warnings: list[str] = field(default_factory=list)

    @property
    def n_slots(self) -> int:
        return len(self.outdoor_c)

    @property
    def n_zones(self) -> int:
        return self.temperature_c.shape[1]

    def days(self) -> list[dt.date]:
        return sorted(set(self.dates))

    def select(self, days) -> CalibrationData:
        """The slots of ``days`` (a new segment wherever the days are not consecutive in the data)."""
        keep = np.array([d in set(days) for d in self.dates])
        idx = np.flatnonzero(keep)
        if idx.size == 0:
            raise ValueError(f"no slots on the days {sorted(days)[:3]}...")
        bidx = np.append(idx, idx[-1] + 1)
        brk = np.ones(idx.size, bool)
        brk[1:] = np.diff(idx) != 1
        if self.breaks is not None:
            brk |= self.breaks[idx]

        def cut(a, boundary=False):
            return None if a is None else np.asarray(a)[bidx if boundary else idx]

        out = dataclasses.replace(
            self, dates=[self.dates[i] for i in idx], slot_of_day=self.slot_of_day[idx],
            temperature_c=cut(self.temperature_c, True), flow_kg_s=cut(self.flow_kg_s), outdoor_c=cut(self.outdoor_c),
            solar_basis_kw=cut(self.solar_basis_kw), internal_basis_kw=cut(self.internal_basis_kw),
            hvac_kw=cut(self.hvac_kw), ventilation_kg_s=cut(self.ventilation_kg_s), latent_kw=cut(self.latent_kw),
            breaks=brk, truth_c=cut(self.truth_c, True), warnings=list(self.warnings))
        return out

    def segments(self) -> list[tuple[int, int]]:
        """Contiguous runs of slots [start, end)."""
        brk = np.zeros(self.n_slots, bool) if self.breaks is None else np.asarray(self.breaks, bool).copy()
        brk[0] = True
        starts = list(np.flatnonzero(brk)) + [self.n_slots]
        return [(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:], strict=True) if b > a]


def drop_stuck(data: CalibrationData, min_slots: int = 6) -> CalibrationData:
    """Readings that repeat one value exactly for ``min_slots`` boundaries or more (a frozen sensor: real
    noise never repeats) are set missing, with a warning naming the zone."""
    t = data.temperature_c.copy()
    for i in range(t.shape[1]):
        col = t[:, i]
        run = 1
        flagged = 0
        first = None
        for k in range(1, len(col)):
            if np.isfinite(col[k]) and col[k] == col[k - 1]:
                run += 1
                if run == min_slots:
                    col[k - min_slots + 1:k + 1] = np.nan
                    flagged += min_slots
                    first = k - min_slots + 1 if first is None else first
                elif run > min_slots:
                    col[k] = np.nan
                    flagged += 1
            else:
                run = 1
            if run > min_slots:  # keep comparing with the frozen value
                col[k] = np.nan
        if flagged:
            data.warnings.append(f"zone {i + 1}: the sensor repeats one reading for {flagged} readings from boundary "
                                 f"{first} on (stuck?): treated as missing")
        t[:, i] = col
    return dataclasses.replace(data, temperature_c=t)


def prior_building(building: BuildingParams) -> BuildingParams:
    """The prior's geometry with its multipliers removed (the gain bases are computed at multiplier 1)."""
    return dataclasses.replace(building, capacitance_scale=None, ua_exterior_scale=None, ua_interior_scale=1.0,
                               solar_aperture_scale=None, internal_gains_scale=None)


def gain_bases_kw(facade_w_m2, ghi_w_m2, occupancy, building: BuildingParams, loads):
    """Solar and internal gains of the prior building at multiplier 1 (:func:`twin.forecast.gain_parts_kw`)."""
    return gain_parts_kw(facade_w_m2, ghi_w_m2, occupancy, prior_building(building), loads)


# ---- the parameter vector ----

def _layout(n: int) -> list[tuple[str, int | None]]:
    out = []
    for g, (per_zone, _sd, _u) in PARAMETER_GROUPS.items():
        out += [(g, i) for i in range(n)] if per_zone else [(g, None)]
    return out


def _scales_of(theta: np.ndarray, n: int) -> dict:
    s = np.exp(np.asarray(theta, float))
    out, k = {}, 0
    for g, (per_zone, _sd, _u) in PARAMETER_GROUPS.items():
        m = n if per_zone else 1
        out[g] = s[k:k + m] if per_zone else float(s[k])
        k += m
    return out


def scaled_building(prior: BuildingParams, scales: dict) -> BuildingParams:
    """The prior building (its own multipliers times ``scales``): the model a calibration hands on."""
    b = prior

    def mul(current, f):
        c = np.ones(b.n_zones) if current is None else np.asarray(current, float)
        return tuple(float(x) for x in c * np.asarray(f, float))

    return dataclasses.replace(b, capacitance_scale=mul(b.capacitance_scale, scales["capacitance"]),
                               ua_exterior_scale=mul(b.ua_exterior_scale, scales["envelope_ua"]),
                               ua_interior_scale=float(b.ua_interior_scale * scales["interior_ua"]),
                               solar_aperture_scale=mul(b.solar_aperture_scale, scales["solar_aperture"]),
                               internal_gains_scale=mul(b.internal_gains_scale, scales["internal_gains"]))


def _base_theta(prior: BuildingParams) -> np.ndarray:
    """The prior's own multipliers as log-multipliers on the bare geometry (the prior mean)."""
    n = prior.n_zones
    one = np.ones(n)

    def arr(v):
        return one if v is None else np.asarray(v, float)

    vals = {"capacitance": arr(prior.capacitance_scale), "envelope_ua": arr(prior.ua_exterior_scale),
            "interior_ua": np.array([prior.ua_interior_scale]), "solar_aperture": arr(prior.solar_aperture_scale),
            "internal_gains": arr(prior.internal_gains_scale)}
    return np.log(np.concatenate([vals[g] for g in PARAMETER_GROUPS]))


# ---- the shooting model (CasADi) ----

def _slot_function(bare: BuildingParams, hvac, slot_s: float):
    """CasADi function (T, flow, outdoor, solar basis, internal basis, theta) -> T after one slot: the zone
    balance of :mod:`twin.zones` with the bare geometry's derived network times the multipliers."""
    import casadi as ca

    n = bare.n_zones
    T = ca.SX.sym("T", n)
    m = ca.SX.sym("m", n)
    tout = ca.SX.sym("tout")
    qs = ca.SX.sym("qs", n)
    qi = ca.SX.sym("qi", n)
    th = ca.SX.sym("th", len(_layout(n)))
    s = ca.exp(th)
    c = s[0:n] * bare.capacitance_kj_k
    ua = s[n:2 * n] * bare.ua_exterior_kw_k
    lam = s[2 * n]
    sa = s[2 * n + 1:3 * n + 1]
    gi = s[3 * n + 1:4 * n + 1]
    def f(t):
        return zone_heat_balance_kw(t, m, tout, sa * qs + gi * qi, bare, hvac, ua_exterior_kw_k=ua,
                                    interior_scale=lam) / c

    h = float(slot_s) / RK4_STEPS
    x = T
    for _ in range(RK4_STEPS):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("slot", [T, m, tout, qs, qi, th], [x])


class _Progress:
    """An IPOPT iteration callback (CasADi Callback) that reports (iteration, objective)."""

    def __new__(cls, nx: int, ng: int, report: Callable[[int, float], None]):
        import casadi as ca

        class Cb(ca.Callback):
            def __init__(self):
                ca.Callback.__init__(self)
                self.k = 0
                self.construct("progress", {})

            def get_n_in(self):
                return ca.nlpsol_n_out()

            def get_n_out(self):
                return 1

            def get_name_in(self, i):
                return ca.nlpsol_out(i)

            def get_name_out(self, i):
                return "ret"

            def get_sparsity_in(self, i):
                name = ca.nlpsol_out(i)
                if name == "f":
                    return ca.Sparsity.scalar()
                if name in ("x", "lam_x"):
                    return ca.Sparsity.dense(nx)
                if name in ("g", "lam_g"):
                    return ca.Sparsity.dense(ng)
                return ca.Sparsity(0, 0)

            def eval(self, arg):
                self.k += 1
                report(self.k, float(arg[1]))
                return [0]

        return Cb()


@dataclass
class ParameterEstimate:
    name: str
    zone: str
    value: float
    """The identified physical value (kJ/K, kW/K) or multiplier. [unit]"""
    prior: float
    lower: float
    upper: float
    unit: str
    std_error: float
    multiplier: float
    identifiable: bool
    truth: float | None = None


@dataclass
class CalibrationResult:
    building: BuildingParams
    parameters: list[ParameterEstimate]
    theta: np.ndarray
    theta_std: np.ndarray
    residual_rms_c: float
    iterations: int
    status: str
    solve_s: float
    warnings: list[str]


def identify(data: CalibrationData, prior: BuildingParams, hvac, *, noise_c: float = 0.3,
             progress: Callable[[int, float], None] | None = None, max_iter: int = 300,
             hessian: str = "auto") -> CalibrationResult:
    """The building model that best explains ``data`` (multiple shooting, IPOPT); see the module."""
    import casadi as ca

    t_start = time.perf_counter()
    n = data.n_zones
    if n != prior.n_zones:
        raise ValueError(f"the data hold {n} zones, the prior building {prior.n_zones}")
    bare = prior_building(prior)
    layout = _layout(n)
    p = len(layout)
    theta0 = _base_theta(prior)
    sd = np.array([PARAMETER_GROUPS[g][1] for g, _ in layout])
    F = _slot_function(bare, hvac, data.slot_s)
    N = data.n_slots
    segs = data.segments()
    y = data.temperature_c
    meas = np.isfinite(y)
    if meas.sum() < 10 * p:
        raise ValueError(f"{int(meas.sum())} zone readings cannot identify {p} parameters")
    # states: one per boundary and segment ([a, b] boundaries a..b); the slot model mapped over the slots
    fill = _filled(y)
    cols, col_of = [], {}
    for a, b in segs:
        for k in range(a, b + 1):
            col_of[(a, k)] = len(cols)
            cols.append(k)
    X = ca.MX.sym("X", n, len(cols))
    th = ca.MX.sym("th", p)
    start_cols = np.array([col_of[(a, k)] for a, b in segs for k in range(a, b)])
    Fm = F.map(N, "serial")
    nxt = Fm(X[:, list(start_cols)], ca.DM(data.flow_kg_s.T), ca.DM(data.outdoor_c[None, :]),
             ca.DM(data.solar_basis_kw.T), ca.DM(data.internal_basis_kw.T), ca.repmat(th, 1, N))
    g = ca.vec(X[:, list(start_cols + 1)] - nxt)
    cols = np.array(cols)
    mask = meas[cols].T.astype(float)  # (n, columns)
    for a, b in segs:  # the reading at a break is the next segment's start, not this one's end
        if b < N:
            mask[:, col_of[(a, b)]] = 0.0
    yv = np.where(meas, y, 0.0)[cols].T
    r = (X - ca.DM(yv)) * ca.DM(mask) / noise_c
    f = 0.5 * ca.sumsqr(r) + 0.5 * ca.sumsqr((th - ca.DM(theta0)) / ca.DM(sd))
    w = ca.veccat(X, th)
    nlp = {"x": w, "f": f, "g": g}
    lo = np.concatenate([np.full(X.numel(), -50.0), np.full(p, math.log(SCALE_BOUNDS[0]))])
    hi = np.concatenate([np.full(X.numel(), 100.0), np.full(p, math.log(SCALE_BOUNDS[1]))])
    x0 = np.concatenate([fill[cols].T.ravel(order="F"), np.clip(theta0, lo[-p:], hi[-p:])])
    if hessian not in ("auto", "exact", "limited-memory"):
        raise ValueError(f"hessian must be auto, exact or limited-memory, got {hessian!r}")
    # auto: L-BFGS first (cheap to build); where it stalls (a zone the data hardly see makes the problem
    # badly conditioned), the exact Hessian from where it stopped
    plan = {"auto": ["limited-memory", "exact"], "exact": ["exact"], "limited-memory": ["limited-memory"]}[hessian]
    iters = 0
    for k, approx in enumerate(plan):
        opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-8, "ipopt.sb": "yes",
                "ipopt.hessian_approximation": approx,
                "ipopt.max_iter": int(max_iter) if k == len(plan) - 1 else min(int(max_iter), 60)}
        if progress is not None:
            opts["iteration_callback"] = _Progress(w.shape[0], g.shape[0], progress)
        solver = ca.nlpsol("calibrate", "ipopt", nlp, opts)
        t_built = time.perf_counter()
        sol = solver(x0=x0, lbx=lo, ubx=hi, lbg=0.0, ubg=0.0)
        stats = solver.stats()
        iters += int(stats.get("iter_count", 0))
        log.info("calibrate: %s Hessian, NLP built and solved in %.1f s (%.1f s solving), %s", approx,
                 time.perf_counter() - t_start, time.perf_counter() - t_built, stats.get("return_status"))
        if stats.get("success", False):
            break
        x0 = np.asarray(sol["x"]).ravel()
    t_solved = time.perf_counter()
    stats = dict(stats, iter_count=iters)
    wopt = np.asarray(sol["x"]).ravel()
    theta = wopt[-p:]
    resid = (wopt[:X.numel()].reshape(n, -1, order="F") - yv) * mask
    rms = float(np.sqrt((resid**2).sum() / mask.sum()))
    # reduced Hessian: states that a segment's first state and theta determine, eliminated on the null space
    # Gauss-Newton: the objective's own Hessian (the constraints' curvature left out), on the null space of
    # the shooting constraints' Jacobian
    import scipy.sparse as sp

    A = ca.Function("A", [w], [ca.jacobian(g, w)])(wopt)
    hdiag = np.concatenate([(mask / noise_c**2).ravel(order="F"), 1.0 / sd**2])
    cov = _reduced_covariance(sp.diags(hdiag), A.sparse(), n, segs, col_of, p)
    log.info("calibrate: covariance in %.1f s", time.perf_counter() - t_solved)
    dof = max(int(mask.sum()) - p - n * len(segs), 1)
    s2 = float((resid**2).sum() / dof) / noise_c**2
    theta_std = np.sqrt(np.maximum(np.diag(cov) * max(s2, 1.0), 0.0))
    solve_s = time.perf_counter() - t_start
    warnings = list(data.warnings)
    scales = _scales_of(theta, n)
    building = scaled_building(bare, scales)
    params = _estimates(layout, theta, theta_std, theta0, sd, bare, prior, building, warnings)
    status = str(stats.get("return_status", ""))
    if not stats.get("success", False):
        warnings.append(f"IPOPT did not converge: {status} after {stats.get('iter_count')} iterations")
    return CalibrationResult(building=building, parameters=params, theta=theta, theta_std=theta_std,
                             residual_rms_c=rms, iterations=int(stats.get("iter_count", -1)), status=status,
                             solve_s=solve_s, warnings=warnings)


def _filled(y: np.ndarray) -> np.ndarray:
    """Readings with the gaps filled by linear interpolation per zone (an initial guess only)."""
    out = y.copy()
    k = np.arange(len(y))
    for i in range(y.shape[1]):
        ok = np.isfinite(y[:, i])
        out[:, i] = np.interp(k, k[ok], y[ok, i]) if ok.any() else np.nanmean(y)
    return out


def _reduced_covariance(H, A, n, segs, col_of, p):
    """inv(Z' H Z) for Z the null space basis of the shooting constraints A dw = 0, free directions the first
    state of each segment and theta."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spl

    nw = H.shape[0]
    nx = nw - p
    free_state = np.concatenate([np.arange(col_of[(a, a)] * n, col_of[(a, a)] * n + n) for a, _b in segs])
    free = np.concatenate([free_state, np.arange(nx, nw)])
    dep = np.setdiff1d(np.arange(nw), free)
    A = sp.csc_matrix(A)
    Ad, Af = A[:, dep], A[:, free]
    sol = spl.splu(sp.csc_matrix(Ad)).solve(np.asarray(Af.todense()))
    Z = np.zeros((nw, len(free)))
    Z[free, np.arange(len(free))] = 1.0
    Z[dep, :] = -sol
    H = sp.csc_matrix(H)
    R = Z.T @ (H @ Z)
    R = 0.5 * (R + R.T)
    cov = np.linalg.pinv(R)
    return cov[-p:, -p:]


def _estimates(layout, theta, theta_std, theta0, sd, bare, prior, building, warnings):
    names = bare.zone_names
    out = []
    for k, (g, i) in enumerate(layout):
        mult, m0 = math.exp(theta[k]), math.exp(theta0[k])
        if g == "capacitance":
            base, unit = bare.capacitance_kj_k[i], "kJ/K"
        elif g == "envelope_ua":
            base, unit = bare.ua_exterior_kw_k[i], "kW/K"
        else:
            base, unit = 1.0, "-"
        ident = bool(theta_std[k] < UNIDENTIFIED_RATIO * sd[k])
        zone = names[i] if i is not None else ""
        if not ident:
            warnings.append(f"{g}{' of zone ' + zone if zone else ''} is not identified by the data (posterior "
                            f"spread {theta_std[k] / sd[k]:.0%} of the prior's): its value rests largely on the "
                            f"prior's ({m0 * base:.4g} {unit})")
        out.append(ParameterEstimate(name=g, zone=zone, value=mult * base, prior=m0 * base,
                                     lower=SCALE_BOUNDS[0] * base, upper=SCALE_BOUNDS[1] * base, unit=unit,
                                     std_error=mult * base * theta_std[k], multiplier=mult, identifiable=ident))
    return out


# ---- prediction with the twin's own zone model (validation, shadow mode) ----

def _gains(data: CalibrationData, building: BuildingParams, bare: BuildingParams) -> np.ndarray:
    """The model's gains over the data's slots: its multipliers on the bases (computed for ``bare``)."""
    def arr(v):
        return np.ones(building.n_zones) if v is None else np.asarray(v, float)

    return data.solar_basis_kw * arr(building.solar_aperture_scale) + data.internal_basis_kw * arr(
        building.internal_gains_scale)


def predict_one_slot(data: CalibrationData, building: BuildingParams, hvac) -> np.ndarray:
    """Each slot's end temperature from the reading at its start by the twin's zone model
    (:func:`twin.zones.zone_step`). [C], (N, n): NaN where the start reading is missing."""
    g = _gains(data, building, prior_building(building))
    t0 = data.temperature_c[:-1]
    ok = np.all(np.isfinite(t0), axis=1)
    out = np.full(t0.shape, np.nan)
    if ok.any():
        out[ok] = zone_step(t0[ok], data.flow_kg_s[ok], data.outdoor_c[ok], g[ok], building, hvac, data.slot_s)
    return out


def predict_open_loop(data: CalibrationData, building: BuildingParams, hvac, start: int, slots: int) -> np.ndarray:
    """Open-loop prediction over ``slots`` slots from the (gap-filled) readings at boundary ``start``:
    the temperatures at the boundaries start+1 .. start+slots. [C], (slots, n)"""
    g = _gains(data, building, prior_building(building))
    t = _filled(data.temperature_c)[start][None, :]
    out = []
    for k in range(start, start + slots):
        t = zone_step(t, data.flow_kg_s[k][None], data.outdoor_c[k:k + 1], g[k][None], building, hvac, data.slot_s)
        out.append(t[0])
    return np.array(out)


def validate(data: CalibrationData, building: BuildingParams, hvac) -> dict:
    """One-slot and 24-hour open-loop prediction RMSE per zone on ``data`` (held-out days) against the
    readings (and against the truth, if the data carry it). 24-hour windows start at each midnight with a
    full day of data after it. [K]"""
    y = data.temperature_c[1:].copy()
    if data.breaks is not None:  # the reading after a slot that ends a segment is another segment's start
        y[np.flatnonzero(data.breaks[1:])] = np.nan
    one = predict_one_slot(data, building, hvac)
    ok = np.isfinite(one) & np.isfinite(y)
    one_rmse = [float(np.sqrt(np.mean((one[ok[:, i], i] - y[ok[:, i], i]) ** 2))) for i in range(data.n_zones)]
    spd = int(round(86400 / data.slot_s))
    day_err, day_err_truth, windows = [], [], []
    for a, b in data.segments():
        for s in range(a, b - spd + 1):
            if data.slot_of_day[s] != 0:
                continue
            pred = predict_open_loop(data, building, hvac, s, spd)
            day_err.append(pred - data.temperature_c[s + 1:s + spd + 1])
            if data.truth_c is not None:
                day_err_truth.append(pred - data.truth_c[s + 1:s + spd + 1])
            windows.append(data.dates[s].isoformat())
    out = {"one_slot_rmse_c": one_rmse, "day_windows": windows, "residual_reference_c": float(
        np.sqrt(np.nanmean((one - y) ** 2)))}
    if day_err:
        e = np.concatenate(day_err)
        out["day_rmse_c"] = [float(np.sqrt(np.nanmean(e[:, i] ** 2))) for i in range(data.n_zones)]
        if day_err_truth:
            et = np.concatenate(day_err_truth)
            out["day_rmse_truth_c"] = [float(np.sqrt(np.mean(et[:, i] ** 2))) for i in range(data.n_zones)]
    if data.truth_c is not None:
        t1 = data.truth_c[1:]
        okt = np.isfinite(one)
        out["one_slot_rmse_truth_c"] = [float(np.sqrt(np.mean((one[okt[:, i], i] - t1[okt[:, i], i]) ** 2)))
                                        for i in range(data.n_zones)]
    return out


# ---- the HVAC meter ----

def fit_hvac(data: CalibrationData, hvac, warnings: list[str] | None = None) -> tuple[float, float, dict]:
    """Chiller COP and fan coefficient from the HVAC meter by linear least squares on the component model
    (:func:`twin.hvac.fan_power_kw`, :func:`twin.hvac.coil_sensible_kw`): P = k_f M^2 + (S + L) / COP.
    Returns (cop, k_f, info); the prior's values where the data cannot tell them (with a warning)."""
    from .hvac import coil_sensible_kw

    warnings = [] if warnings is None else warnings
    if data.hvac_kw is None or not np.isfinite(data.hvac_kw).any():
        warnings.append("no HVAC meter readings: chiller COP and fan coefficient stay at the prior's")
        return hvac.chiller_cop, hvac.fan_coefficient_kw_s2_kg2, {"slots": 0}
    tz = _filled(data.temperature_c)
    tmid = 0.5 * (tz[:-1] + tz[1:])
    vent = np.zeros(data.n_slots) if data.ventilation_kg_s is None else data.ventilation_kg_s
    sens = coil_sensible_kw(tmid, data.flow_kg_s, data.outdoor_c, hvac, vent)
    lat = np.zeros(data.n_slots) if data.latent_kw is None else np.asarray(data.latent_kw, float)
    m2 = data.flow_kg_s.sum(axis=1) ** 2
    ok = np.isfinite(data.hvac_kw) & (m2 > 0) & np.isfinite(lat)
    if ok.sum() < 10 or np.ptp(m2[ok]) <= 0:
        warnings.append("the HVAC ran in fewer than 10 slots: chiller COP and fan coefficient stay at the prior's")
        return hvac.chiller_cop, hvac.fan_coefficient_kw_s2_kg2, {"slots": int(ok.sum())}
    X = np.column_stack([m2[ok], sens[ok] + lat[ok]])
    corr = float(np.corrcoef(X[:, 0], X[:, 1])[0, 1])
    if corr > 0.95:
        warnings.append(f"the fan's and the chiller's power rise together in these data (correlation {corr:.2f}: "
                        f"the airflows hardly vary but for on and off): COP and fan coefficient are poorly "
                        f"separated")
    coef, *_ = np.linalg.lstsq(X, data.hvac_kw[ok], rcond=None)
    res = data.hvac_kw[ok] - X @ coef
    s2 = float(res @ res) / max(int(ok.sum()) - 2, 1)
    cov = s2 * np.linalg.inv(X.T @ X)
    kf, inv_cop = float(coef[0]), float(coef[1])
    if not (inv_cop > 0 and kf > 0):
        warnings.append(f"the HVAC meter gives a non-physical fit (k_f {kf:.3g}, 1/COP {inv_cop:.3g}): the prior's "
                        f"values are kept")
        return hvac.chiller_cop, hvac.fan_coefficient_kw_s2_kg2, {"slots": int(ok.sum())}
    cop = 1.0 / inv_cop
    info = {"slots": int(ok.sum()), "cop_std": float(cop**2 * math.sqrt(cov[1, 1])), "k_f_std": float(math.sqrt(
        cov[0, 0])), "rms_kw": float(math.sqrt(np.mean(res**2))), "latent": data.latent_kw is not None}
    return cop, kf, info


def calibrated_params(prior: PlantParams, building: BuildingParams, cop: float, kf: float) -> PlantParams:
    """The prior plant model with the calibrated building, COP and fan coefficient."""
    hv = dataclasses.replace(prior.hvac, chiller_cop=float(cop), fan_coefficient_kw_s2_kg2=float(kf))
    return dataclasses.replace(prior, building=building, hvac=hv)
