"""The plant orchestrator: one 30-minute control slot of a batch of buildings with their microgrids.

Within a slot the commands are held; the plant integrates over sub-steps (default 5 minutes) on which
the exogenous inputs (outdoor temperature, gains, PV, non-HVAC load) are piecewise constant. On each
sub-step the bus balances exactly::

    import - export + pv_used + dg + discharge - charge = hvac + non_hvac        (served loads)

in this order of resort: the grid within its limits (zero while islanded); then the battery departs from
its command within its feasible range (``battery_balance_kw``: it balances the bus when the grid cannot);
on a deficit it cannot cover while islanded, a running generator picks up the rest, up to its rating and as
fast as its lag allows (``dg_pickup_kw``), before any load is shed; then HVAC load is shed (airflows scaled
down, so the zones see it) and then other load, both reported as unserved energy;
on a surplus, the battery charges more, then PV is curtailed and then the generator is throttled. Nothing
is absorbed silently: every departure from a command is an output.

With a moisture model (``PlantParams.moisture``) the state also holds each zone's humidity ratio, stepped
exactly sub-step by sub-step (``twin.moisture.zone_moisture_step``), and the chiller removes the coil's
latent load with its sensible load; without one the plant is sensible only (the paper's).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from . import battery as bat
from . import diesel as dg
from .grid import energy_cost_rs, grid_limits_kw, net_demand_kw, unserved_cost_rs
from .hvac import chiller_power_kw, coil_sensible_kw, fan_power_kw, outdoor_air_share
from .kpi import band_violation_integral_kh
from .moisture import default_zone_humidity_kg_kg, moisture_gain_kg_s, zone_moisture_step
from .params import PlantParams
from .zones import zone_input_k_s, zone_transition

#: a band edge no zone ever reaches (a slot without a comfort band) [C]
_NO_BAND_C = 1e6

__all__ = ["PlantState", "Command", "SlotInputs", "SlotResult", "CommandError", "step_slot", "validate_command",
           "step_buildings"]


class CommandError(ValueError):
    """A command that cannot be applied (NaN, inf or wrong shape); the message names field and building."""


@dataclass
class PlantState:
    """State of a batch of plants at a slot boundary."""

    zone_temperature_c: np.ndarray
    """(B, n) zone temperatures. [C]"""
    soc: np.ndarray
    """(B,) battery state of charge. [-]"""
    dg_power_kw: np.ndarray
    """(B,) diesel generator output (the lag state). [kW]"""
    zone_humidity_kg_kg: np.ndarray | None = None
    """(B, n) zone humidity ratios [kg/kg]; None: the plant's moisture model starts the zones at its
    ``initial_relative_humidity`` (50 %) at their temperatures. Unused by a plant without moisture model."""

    @property
    def batch(self) -> int:
        return self.zone_temperature_c.shape[0]

    def copy(self) -> PlantState:
        w = None if self.zone_humidity_kg_kg is None else self.zone_humidity_kg_kg.copy()
        return PlantState(self.zone_temperature_c.copy(), self.soc.copy(), self.dg_power_kw.copy(), w)


@dataclass
class Command:
    """Supervisory setpoints for one slot, for a batch of buildings."""

    flow_kg_s: np.ndarray
    """(B, n) supply airflow per zone. [kg/s]"""
    battery_kw: np.ndarray
    """(B,) battery power at the bus, positive charging. [kW]"""
    dg_kw: np.ndarray
    """(B,) diesel generator power command. [kW]"""


@dataclass
class SlotInputs:
    """Exogenous inputs of one slot, S sub-steps, for a batch of buildings."""

    outdoor_c: np.ndarray
    """(B, S) outdoor air temperature. [C]"""
    gains_kw: np.ndarray
    """(B, S, n) internal plus solar heat gains per zone. [kW]"""
    non_hvac_kw: np.ndarray
    """(B, S) electrical load other than the HVAC. [kW]"""
    pv_available_kw: np.ndarray
    """(B, S) PV output available before curtailment. [kW]"""
    price_rs_per_kwh: np.ndarray
    """(B,) buying price v_t. [Rs/kWh]"""
    sell_price_rs_per_kwh: np.ndarray
    """(B,) selling price sigma v_t. [Rs/kWh]"""
    grid_available: np.ndarray
    """(B,) False while islanded (outage). [-]"""
    comfort_lower_c: np.ndarray | None = None
    """(B,) lower edge of the slot's comfort band (None: no band, no discomfort). [C]"""
    comfort_upper_c: np.ndarray | None = None
    """(B,) upper edge of the slot's comfort band. [C]"""
    outdoor_humidity_kg_kg: np.ndarray | None = None
    """(B, S) outdoor humidity ratio (required by a plant with a moisture model). [kg/kg]"""
    latent_gains_kw: np.ndarray | None = None
    """(B, S, n) occupants' latent heat per zone (None: none). [kW]"""
    ventilation_kg_s: np.ndarray | None = None
    """(B, S) outdoor air the occupants need, mixed into the supply by the air handler (None: none). [kg/s]"""


@dataclass
class SlotResult:
    """What happened in a slot, per building: mean powers over the slot [kW] unless the name says."""

    zone_temperature_c: np.ndarray          # (B, n) at the end of the slot [C]
    zone_temperature_mean_c: np.ndarray     # (B, n) time mean over the slot [C]
    flow_kg_s: np.ndarray                   # (B, n) applied mean airflow [kg/s]
    flow_clip_kg_s: np.ndarray              # (B, n) command minus applied, from the bounds [kg/s]
    hvac_fan_kw: np.ndarray
    hvac_chiller_kw: np.ndarray             # (sensible + latent coil load) / COP
    coil_sensible_kw: np.ndarray            # sensible coil load, thermal [kW]
    coil_latent_kw: np.ndarray              # latent coil load (water condensed x h_fg), thermal [kW]
    outdoor_air_kg_s: np.ndarray            # outdoor air through the air handler [kg/s]
    zone_humidity_kg_kg: np.ndarray         # (B, n) at the end of the slot (NaN without moisture model) [kg/kg]
    hvac_kw: np.ndarray                     # served HVAC power (fan + chiller)
    hvac_shed_kw: np.ndarray                # HVAC demand not served (airflow scaled down)
    non_hvac_kw: np.ndarray                 # served non-HVAC load
    non_hvac_shed_kw: np.ndarray            # non-HVAC demand not served
    unserved_kw: np.ndarray                 # hvac_shed + non_hvac_shed
    pv_available_kw: np.ndarray
    pv_used_kw: np.ndarray
    pv_curtailed_kw: np.ndarray
    battery_command_kw: np.ndarray          # as sent (+ charge)
    battery_kw: np.ndarray                  # applied (+ charge)
    battery_charge_kw: np.ndarray
    battery_discharge_kw: np.ndarray
    battery_limit_clip_kw: np.ndarray       # command minus the feasible value (power and SOC limits)
    battery_balance_kw: np.ndarray          # applied minus feasible: the battery balancing the bus
    battery_loss_kw: np.ndarray             # conversion and self-discharge losses
    soc: np.ndarray                         # at the end of the slot [-]
    dg_command_kw: np.ndarray
    dg_setpoint_kw: np.ndarray              # after the on/off and min/max rule
    dg_kw: np.ndarray                       # delivered
    dg_throttled_kw: np.ndarray             # lag output not needed by the bus
    dg_pickup_kw: np.ndarray                # output beyond the setpoint's, picked up while islanded
    dg_state_kw: np.ndarray                 # lag state at the end of the slot
    dg_fuel_l: np.ndarray                   # fuel over the slot [L]
    grid_import_kw: np.ndarray
    grid_export_kw: np.ndarray
    grid_available: np.ndarray
    price_rs_per_kwh: np.ndarray
    sell_price_rs_per_kwh: np.ndarray
    import_cost_rs: np.ndarray
    export_revenue_rs: np.ndarray
    fuel_cost_rs: np.ndarray
    cost_rs: np.ndarray                     # import cost - export revenue + fuel cost, over the slot [Rs]
    unserved_cost_rs: np.ndarray            # unserved energy at the value of lost load [Rs]
    total_cost_rs: np.ndarray               # cost_rs + unserved_cost_rs [Rs]
    discomfort_kh: np.ndarray               # (B, n) time integral of the band violation over the slot [K h]

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def validate_command(command: Command, batch: int, n_zones: int) -> None:
    """Reject commands that are not finite or not of shape (B, n) / (B,); name what is wrong."""
    for name, shape in (("flow_kg_s", (batch, n_zones)), ("battery_kw", (batch,)), ("dg_kw", (batch,))):
        v = np.asarray(getattr(command, name), float)
        if v.shape != shape:
            raise CommandError(f"command.{name} must have shape {shape}, got {v.shape}")
        bad = ~np.isfinite(v)
        if bad.any():
            where = np.argwhere(bad)[0]
            raise CommandError(
                f"command.{name} must be finite, got {v[tuple(where)]!r} for building {int(where[0])}"
                + (f", zone {int(where[1])}" if v.ndim == 2 else "")
            )


def step_slot(params: PlantParams, state: PlantState, command: Command, inputs: SlotInputs,
              *, force_general: bool = False):
    """Advance a batch of plants by one control slot.

    Parameters
    ----------
    params : PlantParams
    state : PlantState
        State at the start of the slot (not modified).
    command : Command
        Setpoints for the slot. Out-of-range values are clipped and the clipped amount reported;
        NaN or inf raise :class:`CommandError`.
    inputs : SlotInputs
        Exogenous inputs over the slot's sub-steps.
    force_general : bool
        Use the sub-step-by-sub-step path for every building (the fast path is exact where it applies:
        for buildings whose bus balances within the grid limits at the commanded battery power, it
        integrates the slot in closed form, vectorised over sub-steps; tests compare the two).

    Returns
    -------
    (PlantState, SlotResult)
    """
    bld, hv, ds, gr = params.building, params.hvac, params.diesel, params.grid
    nb, nz = state.zone_temperature_c.shape
    validate_command(command, nb, nz)
    dt = float(params.substep_s)

    flow_cmd = np.asarray(command.flow_kg_s, float)
    flow = np.minimum(np.maximum(flow_cmd, hv.flow_lo), hv.flow_hi)
    bat_cmd = np.asarray(command.battery_kw, float)
    dg_cmd = np.asarray(command.dg_kw, float)
    dg_sp = dg.setpoint_kw(dg_cmd, ds)
    grid_ok = np.asarray(inputs.grid_available, bool)
    imp_lim, exp_lim = grid_limits_kw(gr, grid_ok)
    phi, gamma = zone_transition(flow, bld, hv, dt)
    t0 = np.asarray(state.zone_temperature_c, float)
    soc0 = np.asarray(state.soc, float)
    pdg0 = np.asarray(state.dg_power_kw, float)
    no_band = np.full(nb, _NO_BAND_C)
    band_lo = no_band * -1.0 if inputs.comfort_lower_c is None else np.asarray(inputs.comfort_lower_c, float)
    band_hi = no_band if inputs.comfort_upper_c is None else np.asarray(inputs.comfort_upper_c, float)
    air = _air_inputs(params, state, inputs, t0)
    args = (params, t0, soc0, pdg0, flow, bat_cmd, dg_sp, inputs.outdoor_c, inputs.gains_kw, inputs.non_hvac_kw,
            inputs.pv_available_kw, imp_lim, exp_lim, phi, gamma, band_lo, band_hi, ~grid_ok) + air
    if force_general:
        m = _general(*args)
    else:
        m, ok = _fast(*args)
        if not ok.all():
            rows = np.nonzero(~ok)[0]
            sub = tuple(a if isinstance(a, PlantParams) else a[rows] for a in args)
            g = _general(*sub)
            for key, val in g.items():
                m[key][rows] = val

    slot_h = params.slot_s / 3600.0
    price = np.asarray(inputs.price_rs_per_kwh, float)
    sell = np.asarray(inputs.sell_price_rs_per_kwh, float)
    import_cost = energy_cost_rs(m["imp"], 0.0, 0.0, price, sell, 0.0, slot_h)
    export_rev = -energy_cost_rs(0.0, m["exp"], 0.0, price, sell, 0.0, slot_h)
    fuel_cost = energy_cost_rs(0.0, 0.0, m["fuel"], price, sell, ds.fuel_price_rs_per_l, slot_h)
    unserved_cost = unserved_cost_rs(m["hvac_shed"] + m["nh_shed"], gr, slot_h)
    result = SlotResult(
        zone_temperature_c=m["t_end"],
        zone_temperature_mean_c=m["t_mean"],
        flow_kg_s=m["flow"],
        flow_clip_kg_s=flow_cmd - flow,
        hvac_fan_kw=m["fan"],
        hvac_chiller_kw=m["chiller"],
        coil_sensible_kw=m["coil_sens"],
        coil_latent_kw=m["coil_lat"],
        outdoor_air_kg_s=m["oa"],
        zone_humidity_kg_kg=m["w_end"] if params.moisture is not None else np.full((nb, nz), np.nan),
        hvac_kw=m["fan"] + m["chiller"],
        hvac_shed_kw=m["hvac_shed"],
        non_hvac_kw=m["nh"],
        non_hvac_shed_kw=m["nh_shed"],
        unserved_kw=m["hvac_shed"] + m["nh_shed"],
        pv_available_kw=m["pv"],
        pv_used_kw=m["pv"] - m["curt"],
        pv_curtailed_kw=m["curt"],
        battery_command_kw=bat_cmd.copy(),
        battery_kw=m["bat"],
        battery_charge_kw=m["ch"],
        battery_discharge_kw=m["dis"],
        battery_limit_clip_kw=bat_cmd - m["bat_feas"],
        battery_balance_kw=m["bat"] - m["bat_feas"],
        battery_loss_kw=m["loss"],
        soc=m["soc"],
        dg_command_kw=dg_cmd.copy(),
        dg_setpoint_kw=dg_sp,
        dg_kw=m["dg"],
        dg_throttled_kw=m["dg_thr"],
        dg_pickup_kw=m["dg_pick"],
        dg_state_kw=m["pdg"],
        dg_fuel_l=m["fuel"],
        grid_import_kw=m["imp"],
        grid_export_kw=m["exp"],
        grid_available=grid_ok.copy(),
        price_rs_per_kwh=price.copy(),
        sell_price_rs_per_kwh=sell.copy(),
        import_cost_rs=import_cost,
        export_revenue_rs=export_rev,
        fuel_cost_rs=fuel_cost,
        cost_rs=import_cost - export_rev + fuel_cost,
        unserved_cost_rs=unserved_cost,
        total_cost_rs=import_cost - export_rev + fuel_cost + unserved_cost,
        discomfort_kh=m["disc"],
    )
    w_next = m["w_end"] if params.moisture is not None else None
    return PlantState(m["t_end"], m["soc"], m["pdg"], w_next), result


def _air_inputs(params: PlantParams, state: PlantState, inputs: SlotInputs, t0: np.ndarray) -> tuple:
    """(zone humidity now (B, n), outdoor humidity (B, S), moisture gains (B, S, n) [kg/s], ventilation
    (B, S) [kg/s]) for the slot; zeros where the plant has no moisture model."""
    nb, n_sub = np.shape(inputs.outdoor_c)
    nz = t0.shape[1]
    vent = np.zeros((nb, n_sub)) if inputs.ventilation_kg_s is None else np.asarray(inputs.ventilation_kg_s, float)
    mo = params.moisture
    if mo is None:
        return np.zeros((nb, nz)), np.zeros((nb, n_sub)), np.zeros((nb, n_sub, nz)), vent
    if inputs.outdoor_humidity_kg_kg is None:
        raise ValueError("inputs.outdoor_humidity_kg_kg is required by the plant's moisture model, got None")
    w0 = (default_zone_humidity_kg_kg(t0, mo) if state.zone_humidity_kg_kg is None
          else np.asarray(state.zone_humidity_kg_kg, float))
    gain = (np.zeros((nb, n_sub, nz)) if inputs.latent_gains_kw is None
            else moisture_gain_kg_s(inputs.latent_gains_kw, mo))
    return w0, np.asarray(inputs.outdoor_humidity_kg_kg, float), gain, vent


def _moisture(params, w, flow, w_out, gain, share, dt):
    """One sub-step of the zones' humidity and the coil's latent load (zero without a moisture model)."""
    if params.moisture is None:
        return w, np.zeros(w.shape[0])
    w_next, latent, _, _ = zone_moisture_step(w, flow, w_out, gain, share, params.building, params.hvac,
                                              params.moisture, dt)
    return w_next, latent


def _fast(params, t0, soc0, pdg0, flow, bat_cmd, dg_sp, outdoor, gains, non_hvac, pv, imp_lim, exp_lim, phi, gamma,
          band_lo, band_hi, islanded, w0, w_out, moist, vent):
    """The slot assuming the bus balances on the grid at the commanded battery power (clipped to its power
    limits) with SOC inside its bounds throughout: the same component calls as :func:`_general`, without
    the order of resort, vectorised over buildings.

    Returns the slot means and a mask of the buildings for which that assumption holds; for the others
    the caller uses :func:`_general`.
    """
    bld, hv, bt, ds = params.building, params.hvac, params.battery, params.diesel
    n_sub, dt = params.substeps, float(params.substep_s)
    dt_h = dt / 3600.0
    nb = t0.shape[0]
    # zones: T_{s+1} = Phi T_s + Gamma b_s
    b = zone_input_k_s(outdoor, flow, gains, bld, hv)
    gb = np.einsum("bij,bsj->bsi", gamma, b)
    ts = np.empty((nb, n_sub + 1, t0.shape[1]))
    ts[:, 0] = t0
    for s in range(n_sub):
        ts[:, s + 1] = np.einsum("bij,bj->bi", phi, ts[:, s]) + gb[:, s]
    # HVAC: the sensible coil load from the temperatures at the start of each sub-step, the latent load
    # over each sub-step from the zones' humidity
    total = flow.sum(axis=-1)
    share = outdoor_air_share(total[:, None], vent, hv)
    sens = coil_sensible_kw(ts[:, :n_sub], flow[:, None, :], outdoor, hv, vent)
    lat = np.zeros((nb, n_sub))
    w = w0
    for s in range(n_sub):
        w, lat[:, s] = _moisture(params, w, flow, w_out[:, s], moist[:, s], share[:, s], dt)
    chil = chiller_power_kw(sens, hv, lat)
    fan = fan_power_kw(total, hv)  # the airflows are held over the slot
    # the battery at its command within its power limits, the generator's lag, the bus on the grid
    pb = bat.clip_power_kw(bat_cmd, bt)
    ch, dis = bat.split_power_kw(pb)
    on = dg.running(dg_sp)
    lag = dg.lag_start_kw(pdg0, on)
    e = soc0 * bt.capacity_kwh
    e_lo, e_hi = bat.energy_bounds_kwh(bt)
    ok = np.ones(nb, bool)
    dg_sum, loss_kwh, imp_sum, exp_sum = np.zeros(nb), np.zeros(nb), np.zeros(nb), np.zeros(nb)
    for s in range(n_sub):
        lag, dg_mean = dg.lag_step(lag, dg_sp, ds, dt)
        e_next = bat.stored_energy_kwh(e, ch, dis, bt, dt)
        ok &= (e_next >= e_lo) & (e_next <= e_hi)
        loss_kwh += e - e_next + pb * dt_h
        e = e_next
        r = net_demand_kw(fan + chil[:, s], non_hvac[:, s], ch, dis, pv[:, s], dg_mean)
        ok &= (r <= imp_lim) & (-r <= exp_lim)
        imp_sum += np.maximum(r, 0.0)
        exp_sum += np.maximum(-r, 0.0)
        dg_sum += dg_mean
    zero = np.zeros(nb)
    return {
        "t_end": ts[:, n_sub].copy(), "t_mean": 0.5 * (ts[:, :n_sub] + ts[:, 1:]).mean(axis=1),
        "disc": band_violation_integral_kh(ts[:, :n_sub], ts[:, 1:], band_lo[:, None, None], band_hi[:, None, None],
                                           dt_h).sum(axis=1),
        "flow": flow.copy(), "fan": fan, "chiller": chil.mean(axis=1), "hvac_shed": zero.copy(),
        "coil_sens": sens.mean(axis=1), "coil_lat": lat.mean(axis=1), "oa": (share * total[:, None]).mean(axis=1),
        "w_end": w,
        "nh": non_hvac.mean(axis=1), "nh_shed": zero.copy(), "pv": pv.mean(axis=1), "curt": zero.copy(),
        "bat": pb.copy(), "bat_feas": pb.copy(), "ch": ch, "dis": dis,
        "loss": loss_kwh / (n_sub * dt_h), "soc": np.minimum(np.maximum(e, e_lo), e_hi) / bt.capacity_kwh,
        "dg": dg_sum / n_sub, "dg_thr": zero.copy(), "dg_pick": zero.copy(), "pdg": lag,
        "fuel": dg.fuel_l(dg_sum / n_sub, on, ds, dt * n_sub), "imp": imp_sum / n_sub, "exp": exp_sum / n_sub,
    }, ok


def _general(params, t0, soc0, pdg0, flow, bat_cmd, dg_sp, outdoor, gains, non_hvac, pv_avail, imp_lim, exp_lim,
             phi, gamma, band_lo, band_hi, islanded, w0, w_out, moist, vent):
    """The slot sub-step by sub-step, with the bus's full order of resort (see the module docstring)."""
    bld, hv, bt, ds = params.building, params.hvac, params.battery, params.diesel
    n_sub, dt = params.substeps, float(params.substep_s)
    dt_h = dt / 3600.0
    nb, nz = t0.shape
    on = dg.running(dg_sp)
    t, soc, pdg, w = t0.copy(), soc0.copy(), pdg0.copy(), w0.copy()
    zeros = np.zeros(nb)
    acc = {k: zeros.copy() for k in (
        "fan", "chiller", "hvac_shed", "nh", "nh_shed", "pv", "curt", "bat", "ch", "dis",
        "bat_feas", "loss", "dg", "dg_thr", "dg_pick", "fuel", "imp", "exp", "coil_sens", "coil_lat", "oa")}

    def hvac_at(fl, rows, s):
        """Fan, chiller, sensible and latent coil load, outdoor air and the zones' humidity after the
        sub-step, for airflows ``fl`` of the buildings ``rows``."""
        m_ = fl.sum(axis=-1)
        share = outdoor_air_share(m_, vent[rows, s], hv)
        sens = coil_sensible_kw(t[rows], fl, outdoor[rows, s], hv, vent[rows, s])
        w_next, lat = _moisture(params, w[rows], fl, w_out[rows, s], moist[rows, s], share, dt)
        return fan_power_kw(m_, hv), chiller_power_kw(sens, hv, lat), sens, lat, share * m_, w_next
    flow_acc = np.zeros((nb, nz))
    t_mean = np.zeros((nb, nz))
    discomfort = np.zeros((nb, nz))

    everyone = np.arange(nb)
    for s in range(n_sub):
        tout = outdoor[:, s]
        fan_full, chil_full, sens_s, lat_s, oa_s, w_next = hvac_at(flow, everyone, s)
        hvac_dem = fan_full + chil_full
        nh = non_hvac[:, s]
        pv = pv_avail[:, s]
        z = dg.lag_start_kw(pdg, on)
        pdg_end, pdg_mean = dg.lag_step(z, dg_sp, ds, dt)
        lo, hi = bat.feasible_power_kw(soc, bt, dt)
        pb_feas = np.minimum(np.maximum(bat_cmd, lo), hi)
        pb = pb_feas.copy()

        ch0, dis0 = bat.split_power_kw(pb)
        r = net_demand_kw(hvac_dem, nh, ch0, dis0, pv, pdg_mean)
        imp = np.minimum(np.maximum(r, 0.0), imp_lim)
        exp = np.minimum(np.maximum(-r, 0.0), exp_lim)
        deficit = np.maximum(r - imp_lim, 0.0)
        surplus = np.maximum(-r - exp_lim, 0.0)
        # deficit: the battery discharges more (within its feasible range); islanded, a running generator
        # then picks up what is left, up to its rating and as fast as its lag allows; then HVAC is shed,
        # then other load
        extra = np.minimum(deficit, pb - lo)
        pb -= extra
        deficit -= extra
        _, reach = dg.lag_step(z, ds.rated_kw, ds, dt)
        pickup = np.where(on & islanded, np.minimum(deficit, np.maximum(reach - pdg_mean, 0.0)), 0.0)
        deficit -= pickup
        hvac_shed = np.minimum(deficit, hvac_dem)
        nh_shed = deficit - hvac_shed
        # surplus: the battery charges more, then PV is curtailed, then the generator throttled
        extra = np.minimum(surplus, hi - pb)
        pb += extra
        surplus -= extra
        curt = np.minimum(surplus, pv)
        surplus -= curt
        dg_thr = np.minimum(surplus, pdg_mean)
        pdg_used = pdg_mean - dg_thr + pickup
        # a set that delivered more or less than its setpoint gave ends where that output's setpoint leads
        u_eff = dg.effective_setpoint_kw(z, pdg_used, ds, dt)
        pdg = np.where((dg_thr > 0) | (pickup > 0), dg.lag_step(z, u_eff, ds, dt)[0], pdg_end)

        # HVAC actually served: the airflows scaled by alpha, alpha in [0, 1] the root of served(alpha) =
        # demand - shed (continuous, 0 at 0, the demand at 1), found by bisection to machine precision
        shed = hvac_shed > 1e-12
        flow_s, phi_s, gamma_s = flow, phi, gamma
        fan_s, chil_s = fan_full, chil_full
        if shed.any():
            rows = np.nonzero(shed)[0]
            target = (hvac_dem - hvac_shed)[rows]
            lo_a, hi_a = np.zeros(rows.size), np.ones(rows.size)
            for _ in range(60):
                mid = 0.5 * (lo_a + hi_a)
                f_, c_ = hvac_at(flow[rows] * mid[:, None], rows, s)[:2]
                up = f_ + c_ < target
                lo_a, hi_a = np.where(up, mid, lo_a), np.where(up, hi_a, mid)
            alpha = np.ones(nb)
            alpha[rows] = 0.5 * (lo_a + hi_a)
            flow_s = flow * alpha[:, None]
            phi_s, gamma_s = phi.copy(), gamma.copy()
            phi_s[shed], gamma_s[shed] = zone_transition(flow_s[shed], bld, hv, dt)
            fan_s, chil_s, sens_s, lat_s, oa_s, w_next = (a.copy() for a in (fan_s, chil_s, sens_s, lat_s, oa_s,
                                                                               w_next))
            got = hvac_at(flow_s[rows], rows, s)
            fan_s[rows], chil_s[rows], sens_s[rows], lat_s[rows], oa_s[rows], w_next[rows] = got

        b = zone_input_k_s(tout, flow_s, gains[:, s, :], bld, hv)
        t_next = np.einsum("bij,bj->bi", phi_s, t) + np.einsum("bij,bj->bi", gamma_s, b)
        soc_next, loss = bat.battery_step(soc, pb, bt, dt)
        ch, dis = bat.split_power_kw(pb)

        acc["fan"] += fan_s
        acc["chiller"] += chil_s
        acc["coil_sens"] += sens_s
        acc["coil_lat"] += lat_s
        acc["oa"] += oa_s
        acc["hvac_shed"] += hvac_shed
        acc["nh"] += nh - nh_shed
        acc["nh_shed"] += nh_shed
        acc["pv"] += pv
        acc["curt"] += curt
        acc["bat"] += pb
        acc["bat_feas"] += pb_feas
        acc["ch"] += ch
        acc["dis"] += dis
        acc["loss"] += loss / dt_h
        acc["dg"] += pdg_used
        acc["dg_thr"] += dg_thr
        acc["dg_pick"] += pickup
        acc["fuel"] += dg.fuel_l(pdg_used, on, ds, dt)
        acc["imp"] += imp
        acc["exp"] += exp
        flow_acc += flow_s
        t_mean += 0.5 * (t + t_next)
        discomfort += band_violation_integral_kh(t, t_next, band_lo[:, None], band_hi[:, None], dt_h)
        t, soc, w = t_next, soc_next, w_next

    m = {k: v / n_sub for k, v in acc.items()}
    m["fuel"] = acc["fuel"]  # litres over the slot, not a mean
    m.update(t_end=t, t_mean=t_mean / n_sub, flow=flow_acc / n_sub, soc=soc, pdg=pdg, disc=discomfort, w_end=w)
    return m


def step_buildings(parts, state: PlantState, command: Command):
    """Advance a batch whose buildings differ (a training batch over a building family) by one slot.

    ``parts`` is a list of ``(params, rows, inputs)``: the batch rows (an index array) that share one
    building's parameters, and those rows' :class:`SlotInputs`. The rows of all parts partition the
    batch. Each part goes through :func:`step_slot` with its own parameters (one code path for the physics;
    a part's buildings are vectorised together); the state and the result come back in the batch's order.
    One part holding every row, in order, is exactly :func:`step_slot`.
    """
    nb = state.batch
    got = np.concatenate([np.asarray(r, int) for _, r, _ in parts]) if parts else np.zeros(0, int)
    if np.sort(got).tolist() != list(range(nb)):
        raise ValueError(f"step_buildings: the parts' rows must partition the batch of {nb}, "
                         f"got {sorted(got.tolist())}")
    if len(parts) == 1 and np.array_equal(parts[0][1], np.arange(nb)):
        return step_slot(parts[0][0], state, command, parts[0][2])
    out_state, out_res = None, {}
    for params, rows, inputs in parts:
        rows = np.asarray(rows, int)
        sub_state = PlantState(state.zone_temperature_c[rows], state.soc[rows], state.dg_power_kw[rows],
                               None if state.zone_humidity_kg_kg is None else state.zone_humidity_kg_kg[rows])
        sub_cmd = Command(np.asarray(command.flow_kg_s, float)[rows], np.asarray(command.battery_kw, float)[rows],
                          np.asarray(command.dg_kw, float)[rows])
        st, res = step_slot(params, sub_state, sub_cmd, inputs)
        if out_state is None:
            def full(a):
                return np.empty((nb,) + np.shape(a)[1:], np.asarray(a).dtype)
            hum = None if st.zone_humidity_kg_kg is None else full(st.zone_humidity_kg_kg)
            out_state = PlantState(full(st.zone_temperature_c), full(st.soc), full(st.dg_power_kw), hum)
            out_res = {k: full(v) for k, v in res.as_dict().items()}
        out_state.zone_temperature_c[rows] = st.zone_temperature_c
        out_state.soc[rows] = st.soc
        out_state.dg_power_kw[rows] = st.dg_power_kw
        if out_state.zone_humidity_kg_kg is not None:
            if st.zone_humidity_kg_kg is None:
                raise ValueError("step_buildings: every part's plant must have a moisture model or none does")
            out_state.zone_humidity_kg_kg[rows] = st.zone_humidity_kg_kg
        for k, v in res.as_dict().items():
            out_res[k][rows] = v
    return out_state, SlotResult(**out_res)
