"""Kalman estimator of the zone temperatures, an unmeasured heat gain per zone and the battery SOC.

State, for a building of ``n`` zones (``2n + 1`` entries)::

    x = [T_1 .. T_n  [C],  d_1 .. d_n  [kW],  SOC  [-]]

``d`` is the heat gain the forecast does not know (occupants' daily variation, solar forecast error, an
open door), modelled as a random walk; an MPC that adds it to its gain forecast is offset-free.

Over one control slot the zones follow the twin's own exact transition for the airflow that was applied
(:func:`twin.zones.zone_transition`, :func:`twin.zones.zone_input_k_s`), so the model is linear
and time-varying in the airflow::

    T+   = Phi T + Gamma C^-1 (ua T_out + c_p mdot T_c + Q_nominal + d)
    d+   = d
    SOC+ = decay SOC + (eta_ch P_ch - P_dis / eta_dis) dt_h / capacity

with the outdoor temperature, the nominal gains (the forecast) and the measured battery power of the
slot as known inputs. The measurements are the zone temperatures and the SOC, any of them missing.

Robustness, per measured component:

- **Innovation gating.** A reading whose innovation exceeds ``gate_sigma`` standard deviations of its
  predicted innovation (``|y_i| > gate_sigma sqrt(S_ii)``) is rejected and reported.
- **Stale and stuck sensors.** A temperature reading equal (within ``stuck_tolerance_c``) to the
  previous reading of its sensor is stale: it says nothing new, so it is not used again (the zone is
  predicted only), and it is reported as rejected once the prediction has moved outside the gate around
  it, or at the latest after ``stuck_slots`` repeats (the sensor is then reported stuck), until the
  reading changes. A live sensor with noise never repeats exactly; a coarsely quantised one may, so pass
  ``stuck_slots=None`` for such hardware (repeats are then used like any reading).
- **No lock-out.** Gating can lock a filter out of the truth after a real jump (every later reading
  looks like an outlier). A reading that changes from slot to slot and has been gated out on
  ``reaccept_after`` consecutive slots with innovations of the same sign is taken as the truth having
  moved: it is accepted, with that zone's variance widened by the innovation squared.

Defaults (per slot of ``params.slot_s``): measurement noise from the scenario's
:class:`twin.scenario.SensorSpec`, floored at 0.05 C and 0.002 so that R is never singular; process
noise 0.1 K on the temperatures (model error), 0.2 kW on the disturbance random walk, 0.002 on the SOC
(plus the power meter's noise carried through the SOC equation), and the outdoor sensor's noise carried
through the zone model.
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Mapping, Sequence

import numpy as np
from filterpy.kalman import KalmanFilter

from twin.battery import soc_affine
from twin.forecast import model_gains_kw
from twin.interface import Observation
from twin.params import PlantParams
from twin.zones import zone_input_k_s, zone_transition

from .base import controller_model

__all__ = [
    "ZoneEstimator",
    "PassThroughEstimator",
    "slot_model",
    "outdoor_input_gain",
    "default_process_noise_std",
    "default_measurement_noise_std",
    "TEMPERATURE_NOISE_FLOOR_C",
    "SOC_NOISE_FLOOR",
]

log = logging.getLogger(__name__)

#: Smallest standard deviation of a zone temperature reading the filter assumes (R never singular). [C]
TEMPERATURE_NOISE_FLOOR_C = 0.05
#: Smallest standard deviation of a SOC reading the filter assumes. [-]
SOC_NOISE_FLOOR = 0.002

#: Default process noise per slot, as standard deviations.
PROCESS_NOISE_STD = {
    "temperature_c": 0.1,   # zone model error per slot [K]
    "disturbance_kw": 0.2,  # random-walk step of the unmeasured gain per slot [kW]
    "soc": 0.002,           # SOC model error per slot [-]
}

#: Initial standard deviations after :meth:`ZoneEstimator.reset` (the temperature one applies to zones
#: missing from the initial values; zones given start at the sensor noise).
INITIAL_STD = {"temperature_c": 2.0, "disturbance_kw": 0.5, "soc": 0.05}


# ---- the model: pure functions of the plant parameters ----

def slot_model(params: PlantParams, flow_kg_s, outdoor_c: float, gains_kw, battery_kw: float = 0.0):
    """Transition of the estimator's state over one control slot, ``x+ = F x + u``.

    Parameters
    ----------
    params : PlantParams
    flow_kg_s : array (n,)
        Mean supply airflow per zone applied over the slot (held constant). [kg/s]
    outdoor_c : float
        Outdoor air temperature over the slot. [C]
    gains_kw : array (n,)
        Nominal (forecast) internal plus solar heat gains per zone over the slot. [kW]
    battery_kw : float
        Mean battery power at the bus over the slot, positive charging. [kW]

    Returns
    -------
    F : array (2n+1, 2n+1)
        State transition (temperatures, disturbances, SOC). [-, K/kW]
    u : array (2n+1,)
        Contribution of the known inputs. [C, kW, -]
    """
    bld, hv, bt = params.building, params.hvac, params.battery
    n = bld.n_zones
    dt_s = float(params.slot_s)
    flow = np.asarray(flow_kg_s, float).reshape(1, n)
    phi, gamma = zone_transition(flow, bld, hv, dt_s)
    b = zone_input_k_s(np.array([float(outdoor_c)]), flow, np.asarray(gains_kw, float).reshape(1, n), bld, hv)
    f = np.zeros((2 * n + 1, 2 * n + 1))
    f[:n, :n] = phi[0]
    # a disturbance enters like a gain: kW of d to K after the slot (Gamma C^-1, from the zone model)
    per_kw = zone_input_k_s(np.zeros(n), np.repeat(flow, n, axis=0), np.eye(n), bld, hv) - zone_input_k_s(
        np.zeros(n), np.repeat(flow, n, axis=0), np.zeros((n, n)), bld, hv)
    f[:n, n:2 * n] = gamma[0] @ per_kw.T
    f[n:2 * n, n:2 * n] = np.eye(n)
    f[2 * n, 2 * n], u_soc = soc_affine(bt, dt_s, float(battery_kw))
    u = np.zeros(2 * n + 1)
    u[:n] = gamma[0] @ b[0]
    u[2 * n] = u_soc
    return f, u


def outdoor_input_gain(params: PlantParams, flow_kg_s) -> np.ndarray:
    """Change of the zone temperatures after one slot per kelvin of outdoor temperature, Gamma C^-1 ua.
    [K/K], shape (n,)"""
    bld, hvp = params.building, params.hvac
    n = bld.n_zones
    flow = np.asarray(flow_kg_s, float).reshape(1, n)
    _, gamma = zone_transition(flow, bld, hvp, float(params.slot_s))
    zero = np.zeros((1, n))
    per_kelvin = zone_input_k_s(np.ones(1), flow, zero, bld, hvp) - zone_input_k_s(np.zeros(1), flow, zero, bld, hvp)
    return gamma[0] @ per_kelvin[0]


def default_measurement_noise_std(scenario) -> dict[str, float]:
    """Standard deviations of the readings from the scenario's sensors, floored (R never singular).

    Returns ``{"temperature_c": [C], "soc": [-]}``.
    """
    s = scenario.sensors
    return {"temperature_c": max(float(s.temperature_noise_c), TEMPERATURE_NOISE_FLOOR_C),
            "soc": max(float(s.soc_noise), SOC_NOISE_FLOOR)}


def default_process_noise_std(scenario) -> dict[str, float]:
    """Process noise per slot as standard deviations: the model errors of :data:`PROCESS_NOISE_STD`, the
    power meter's noise carried into the SOC, and the outdoor sensor's noise (``outdoor_c``), which the
    estimator carries through the zone model slot by slot.

    Returns ``{"temperature_c": [K], "disturbance_kw": [kW], "soc": [-], "outdoor_c": [K]}``.
    """
    p, s = controller_model(scenario), scenario.sensors
    meter_soc = float(s.power_noise_kw) * p.slot_s / 3600.0 / p.battery.capacity_kwh
    return {"temperature_c": PROCESS_NOISE_STD["temperature_c"],
            "disturbance_kw": PROCESS_NOISE_STD["disturbance_kw"],
            "soc": math.hypot(PROCESS_NOISE_STD["soc"], meter_soc),
            "outdoor_c": float(s.outdoor_noise_c)}


# ---- shadow mode ----

#: slots over which the shadow residual's RMS is taken (a day of half-hour slots)
SHADOW_WINDOW_SLOTS = 48


def shadow_reference_c(scenario) -> float:
    """The one-slot residual RMS of a model that fits: the calibration's own figure on its held-out days
    (``[calibration] residual_reference_c`` of the model file the controllers are told), else what the
    sensor noise alone gives (sqrt(2) times the zone sensor's noise, at least 0.05 C). [C]"""
    cal = (getattr(scenario, "model_table", None) or {}).get("calibration") or {}
    ref = cal.get("residual_reference_c")
    if isinstance(ref, (int, float)) and ref > 0:
        return float(ref)
    return max(math.sqrt(2.0) * float(scenario.sensors.temperature_noise_c), 0.05)


# ---- the estimator ----

class ZoneEstimator:
    """Kalman filter (``filterpy.kalman.KalmanFilter``) over zone temperatures, unmeasured gains and SOC.

    Parameters
    ----------
    scenario : twin.scenario.Scenario
        Gives the plant parameters (the model) and the sensors (the default measurement noise).
    process_noise : mapping or array, optional
        Either standard deviations per slot, ``{"temperature_c": K, "disturbance_kw": kW, "soc": -,
        "outdoor_c": K}`` (any subset; the first two may be per-zone lists; the rest from
        :func:`default_process_noise_std`), or a full covariance matrix (2n+1, 2n+1).
    measurement_noise : mapping or array, optional
        Either standard deviations ``{"temperature_c": C (or per-zone list), "soc": -}`` (any subset,
        the rest from :func:`default_measurement_noise_std`), or a full covariance matrix (n+1, n+1)
        ordered as the zones, then the SOC.
    gate_sigma : float
        Innovation gate in standard deviations of the predicted innovation (``inf`` turns gating off).
    stuck_slots : int or None
        Repeats of the same temperature reading after which the sensor is reported stuck; repeats are
        not used in the update (None: no stale or stuck detection, repeats are used like any reading).
    stuck_tolerance_c : float
        Two readings closer than this are "the same". [C]
    reaccept_after : int or None
        Consecutive same-sign gate rejections of a changing reading after which it is accepted again.

    Attributes
    ----------
    kf : filterpy.kalman.KalmanFilter
        The filter (``kf.x``, ``kf.P``, ``kf.P_prior`` after a prediction).
    Q, R : arrays
        Process noise (2n+1, 2n+1) and measurement noise (n+1, n+1) covariances.
    diagnostics : dict
        After each :meth:`update`: ``soc_rejected`` (bool), ``stuck_zones``, ``stale_zones``,
        ``reaccepted`` (zone indices), ``normalised_innovation`` (y_i / sqrt(S_ii) per zone then SOC,
        None where missing).
    """

    def __init__(self, scenario, *, process_noise=None, measurement_noise=None, gate_sigma: float = 4.0,
                 stuck_slots: int | None = 4, stuck_tolerance_c: float = 1e-6, reaccept_after: int | None = 3):
        self.scenario = scenario
        self.params: PlantParams = controller_model(scenario)
        n = self.n = self.params.n_zones
        if not (isinstance(gate_sigma, (int, float)) and gate_sigma > 0 and not math.isnan(gate_sigma)):
            raise ValueError(f"estimator: gate_sigma must be > 0, got {gate_sigma!r}")
        if stuck_slots is not None and not (isinstance(stuck_slots, int) and stuck_slots >= 1):
            raise ValueError(f"estimator: stuck_slots must be an integer >= 1 or None, got {stuck_slots!r}")
        if not (math.isfinite(stuck_tolerance_c) and stuck_tolerance_c >= 0):
            raise ValueError(f"estimator: stuck_tolerance_c must be >= 0, got {stuck_tolerance_c!r}")
        if reaccept_after is not None and not (isinstance(reaccept_after, int) and reaccept_after >= 1):
            raise ValueError(f"estimator: reaccept_after must be an integer >= 1 or None, got {reaccept_after!r}")
        self.gate_sigma = float(gate_sigma)
        self.stuck_slots = stuck_slots
        self.stuck_tolerance_c = float(stuck_tolerance_c)
        self.reaccept_after = reaccept_after
        self.Q, self.outdoor_noise_c = self._process_noise(process_noise)
        self.R = self._measurement_noise(measurement_noise)
        self.H = np.zeros((n + 1, 2 * n + 1))
        self.H[:n, :n] = np.eye(n)
        self.H[n, 2 * n] = 1.0
        self.kf = KalmanFilter(dim_x=2 * n + 1, dim_z=n + 1)
        self.kf.Q, self.kf.R, self.kf.H = self.Q.copy(), self.R.copy(), self.H.copy()
        self.diagnostics: dict = {}
        self._ready = False
        self.shadow_reference_c = shadow_reference_c(scenario)
        """The one-slot residual RMS that counts as a fit (drift score 1). [C]"""

    # ---- noise ----
    def _process_noise(self, spec) -> tuple[np.ndarray, float]:
        n = self.n
        std = default_process_noise_std(self.scenario)
        if spec is None or isinstance(spec, Mapping):
            spec = dict(spec or {})
            unknown = set(spec) - set(std)
            if unknown:
                raise ValueError(f"process_noise: unknown key(s) {sorted(unknown)}; known: {sorted(std)}")
            std.update(spec)
            t = _std_vector(std["temperature_c"], n, "process_noise.temperature_c")
            d = _std_vector(std["disturbance_kw"], n, "process_noise.disturbance_kw")
            s = _std_vector(std["soc"], 1, "process_noise.soc")
            out = _std_vector(std["outdoor_c"], 1, "process_noise.outdoor_c")[0]
            return np.diag(np.concatenate([t, d, s]) ** 2), float(out)
        q = _covariance(spec, 2 * n + 1, "process_noise", definite=False)
        return q, float(std["outdoor_c"])

    def _measurement_noise(self, spec) -> np.ndarray:
        n = self.n
        std = default_measurement_noise_std(self.scenario)
        if spec is None or isinstance(spec, Mapping):
            spec = dict(spec or {})
            unknown = set(spec) - set(std)
            if unknown:
                raise ValueError(f"measurement_noise: unknown key(s) {sorted(unknown)}; known: {sorted(std)}")
            std.update(spec)
            t = _std_vector(std["temperature_c"], n, "measurement_noise.temperature_c", positive=True)
            s = _std_vector(std["soc"], 1, "measurement_noise.soc", positive=True)
            return np.diag(np.concatenate([t, s]) ** 2)
        return _covariance(spec, n + 1, "measurement_noise", definite=True)

    # ---- the public calls ----
    def reset(self, observation_or_initial) -> None:
        """Start from an observation or ``{"zone_temperature_c": [...], "soc": float}`` with d = 0.

        Zones given start at their value with the sensor's variance; zones given as None start at the
        mean of the others with a 2 K standard deviation; a SOC of None (or absent) starts at the
        scenario's initial SOC with a 0.05 standard deviation. The disturbances start at 0 +- 0.5 kW.
        """
        n = self.n
        src = observation_or_initial
        if isinstance(src, Observation):
            temps, soc = src.zone_temperature_c, src.soc
        elif isinstance(src, Mapping):
            if "zone_temperature_c" not in src:
                raise ValueError("reset: zone_temperature_c is required")
            temps, soc = src["zone_temperature_c"], src.get("soc")
        else:
            raise ValueError(f"reset: expected an Observation or a dict, got {type(src).__name__}")
        t = _readings(temps, n, "zone_temperature_c")
        have = ~np.isnan(t)
        if not have.any():
            raise ValueError("reset: zone_temperature_c needs at least one value that is not None")
        soc_v = _optional_float(soc, "soc")
        x = np.zeros(2 * n + 1)
        var = np.zeros(2 * n + 1)
        x[:n] = np.where(have, t, float(np.mean(t[have])))
        var[:n] = np.where(have, np.diag(self.R)[:n], INITIAL_STD["temperature_c"] ** 2)
        var[n:2 * n] = INITIAL_STD["disturbance_kw"] ** 2
        if soc_v is None:
            x[2 * n], var[2 * n] = self.scenario.initial.soc, INITIAL_STD["soc"] ** 2
        else:
            x[2 * n], var[2 * n] = soc_v, self.R[n, n]
        self.kf.x = x[:, None].copy()
        self.kf.P = np.diag(var)
        self._first = True
        self._shadow: collections.deque = collections.deque(maxlen=SHADOW_WINDOW_SLOTS)
        self._ready = True
        self._last_reading = np.full(n, np.nan)
        self._repeats = np.zeros(n, int)
        self._gated_run = np.zeros(n + 1, int)
        self._gated_sign = np.zeros(n + 1)
        self.diagnostics = {}

    def update(self, measurement: Mapping) -> dict:
        """Predict one slot (except on the first call after :meth:`reset`), then correct with the readings.

        Parameters
        ----------
        measurement : mapping
            ``slot`` (int); ``zone_temperature_c`` (n readings [C], None where missing); ``soc`` ([-] or
            None); ``flow_kg_s`` (n, the mean airflow applied in the previous slot [kg/s]);
            ``outdoor_temperature_c`` (over the previous slot [C]; the reading at the slot boundary
            will do: 1 K of error over one slot moves a zone by 0.02-0.045 K); ``battery_kw`` (mean
            over the previous slot, + charging [kW], default 0); ``gains_forecast_kw`` (n, the nominal
            gains of the previous slot [kW], default 0, which leaves the whole gain to ``d``); ``forecast``
            (the :class:`twin.forecast.Forecast` of the previous slot: if given, the gains are this filter's
            model's, :func:`twin.forecast.model_gains_kw` of its lead 0, instead of ``gains_forecast_kw``).
            ``flow_kg_s`` and ``outdoor_temperature_c`` may be absent on the first call after a reset.

        Returns
        -------
        dict of plain lists and floats: ``zone_temperature_c``, ``disturbance_kw``, ``soc``,
        ``covariance`` ((2n+1) x (2n+1), a posteriori), ``zone_temperature_std_c``,
        ``innovation_rejected`` (zones whose reading was gated out, or is stale and outside the gate, or
        stuck), ``predicted_only`` (zones whose estimate is the prediction alone: reading missing, stale or
        rejected; a superset of ``innovation_rejected``), ``slot``.
        """
        if not self._ready:
            raise RuntimeError("estimator: call reset() before update()")
        n = self.n
        m = _parse_measurement(measurement, n, need_inputs=not self._first)
        fc = measurement.get("forecast")
        if fc is not None:  # the slot just past as forecast: the gains by this filter's own model
            m["gains_forecast_kw"] = model_gains_kw(fc, self.params.building, self.scenario.loads)[0]
        shadow = None
        if not self._first:
            f, u = slot_model(self.params, m["flow_kg_s"], m["outdoor_temperature_c"], m["gains_forecast_kw"],
                              m["battery_kw"])
            # shadow mode: the model alone (no disturbance) one slot ahead from the last estimate
            shadow = f[:n, :n] @ self.kf.x[:n, 0] + u[:n]
            q = self.Q
            if self.outdoor_noise_c > 0:
                g = np.zeros(2 * n + 1)
                g[:n] = outdoor_input_gain(self.params, m["flow_kg_s"])
                q = q + self.outdoor_noise_c**2 * np.outer(g, g)
            self.kf.predict(u=u[:, None], B=np.eye(2 * n + 1), F=f, Q=q)
        self._first = False

        z = np.concatenate([m["zone_temperature_c"], [np.nan if m["soc"] is None else m["soc"]]])
        present = ~np.isnan(z)
        x, p = self.kf.x[:, 0], self.kf.P
        y = np.where(present, z - self.H @ x, 0.0)
        s_diag = np.einsum("ij,jk,ik->i", self.H, p, self.H) + np.diag(self.R)
        normalised = y / np.sqrt(s_diag)

        stale, stuck = self._stale(z[:n], present[:n])
        fresh = present.copy()
        fresh[:n] &= ~stale
        gated = fresh & (np.abs(normalised) > self.gate_sigma)
        reaccepted = self._reaccept(gated, fresh, y, stuck)
        if reaccepted.any():
            idx = np.nonzero(reaccepted)[0]
            h = self.H[idx]
            self.kf.P = self.kf.P + h.T @ np.diag(y[idx] ** 2) @ h
            log.info("estimator: readings of %s accepted again after %d gated slots",
                     [int(i) for i in idx], self.reaccept_after)
        use = fresh & ~(gated & ~reaccepted)
        if use.any():
            rows = np.nonzero(use)[0]
            self.kf.update(z[rows][:, None], R=self.R[np.ix_(rows, rows)], H=self.H[rows])
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)

        outside = present & (np.abs(normalised) > self.gate_sigma)
        rejected = [int(i) for i in np.nonzero((gated[:n] & ~reaccepted[:n]) | stuck | (stale & outside[:n]))[0]]
        self.diagnostics = {
            **self._shadow_diagnostics(shadow, z[:n]),
            "soc_rejected": bool(gated[n] and not reaccepted[n]),
            "stuck_zones": [int(i) for i in np.nonzero(stuck)[0]],
            "stale_zones": [int(i) for i in np.nonzero(stale)[0]],
            "reaccepted": [int(i) for i in np.nonzero(reaccepted[:n])[0]],
            "normalised_innovation": [float(v) if ok else None for v, ok in zip(normalised, present, strict=True)],
        }
        return self.estimate(slot=m["slot"], rejected=rejected,
                             predicted_only=[int(i) for i in np.nonzero(~use[:n])[0]])

    def _shadow_diagnostics(self, predicted, readings) -> dict:
        """Shadow mode: each zone's reading minus the model's one-slot prediction from the last estimate
        without the disturbance (what the model alone explains), their RMS over the last day, and the
        drift score: that RMS over :attr:`shadow_reference_c` (about 1 while the model fits the building)."""
        if predicted is None:
            return {"shadow_residual_c": [None] * self.n, "shadow_rms_c": None, "drift_score": None}
        res = np.where(np.isnan(readings), np.nan, readings - predicted)
        self._shadow.append(res)
        window = np.array(self._shadow)
        ok = np.isfinite(window)
        rms = float(np.sqrt(np.mean(window[ok] ** 2))) if ok.any() else None
        return {"shadow_residual_c": [None if not np.isfinite(v) else float(v) for v in res],
                "shadow_rms_c": rms, "drift_score": None if rms is None else rms / self.shadow_reference_c}

    def estimate(self, *, slot: int | None = None, rejected=(), predicted_only=()) -> dict:
        """The current estimate as a JSON-ready dict (the shape :meth:`update` returns)."""
        n = self.n
        x, p = self.kf.x[:, 0], self.kf.P
        return {
            "zone_temperature_c": [float(v) for v in x[:n]],
            "disturbance_kw": [float(v) for v in x[n:2 * n]],
            "soc": float(x[2 * n]),
            "covariance": [[float(v) for v in row] for row in p],
            "zone_temperature_std_c": [float(v) for v in np.sqrt(np.maximum(np.diag(p)[:n], 0.0))],
            "innovation_rejected": list(rejected),
            "predicted_only": list(predicted_only),
            "slot": None if slot is None else int(slot),
        }

    # ---- sensor health ----
    def _stale(self, temps: np.ndarray, present: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Count repeats of each zone's reading. Returns (stale, stuck): a repeat is stale (it brings nothing
        new and is not used again); after ``stuck_slots`` repeats the sensor is reported stuck."""
        same = present & (np.abs(temps - self._last_reading) <= self.stuck_tolerance_c)
        self._repeats = np.where(present, np.where(same, self._repeats + 1, 0), self._repeats)
        self._last_reading = np.where(present, temps, self._last_reading)
        if self.stuck_slots is None:
            return np.zeros(self.n, bool), np.zeros(self.n, bool)
        stale = present & (self._repeats > 0)
        stuck = present & (self._repeats >= self.stuck_slots)
        newly = stuck & (self._repeats == self.stuck_slots)
        if newly.any():
            log.warning("estimator: temperature sensor(s) of zone(s) %s frozen for %d slots; ignored until they "
                        "change", [int(i) for i in np.nonzero(newly)[0]], self.stuck_slots)
        return stale, stuck

    def _reaccept(self, gated: np.ndarray, fresh: np.ndarray, y: np.ndarray, stuck: np.ndarray) -> np.ndarray:
        """Track runs of same-sign gate rejections of fresh readings (missing and stale readings leave a run
        as it is, a stuck sensor ends it); True where a run has passed ``reaccept_after``."""
        sign = np.sign(y)
        cont = gated & (sign == self._gated_sign)
        run = np.where(gated, np.where(cont, self._gated_run + 1, 1), np.where(fresh, 0, self._gated_run))
        run[: self.n] = np.where(stuck, 0, run[: self.n])
        self._gated_sign = np.where(gated, sign, np.where(fresh, 0.0, self._gated_sign))
        self._gated_sign[: self.n] = np.where(stuck, 0.0, self._gated_sign[: self.n])
        if self.reaccept_after is None:
            self._gated_run = run
            return np.zeros_like(gated)
        again = gated & (run > self.reaccept_after)
        self._gated_run = np.where(again, 0, run)
        return again


class PassThroughEstimator:
    """The readings as the estimate: missing ones hold their last value, disturbances 0, the variances of
    the sensors (:func:`default_measurement_noise_std`) growing with the age of a held reading. The
    estimator of a building whose model is not trusted, and the baseline a Kalman filter is judged
    against."""

    name = "passthrough"

    def __init__(self, scenario):
        self.n = scenario.n_zones
        std = default_measurement_noise_std(scenario)
        self.var_t = std["temperature_c"] ** 2
        self.var_soc = std["soc"] ** 2
        self.initial_soc = scenario.initial.soc
        self.diagnostics: dict = {}

    def reset(self, first: Mapping) -> None:
        t = [v for v in first["zone_temperature_c"] if v is not None]
        mean = float(np.mean(t)) if t else 25.0
        self.t = np.array([mean if v is None else v for v in first["zone_temperature_c"]], float)
        self.soc = first.get("soc") if first.get("soc") is not None else self.initial_soc
        self.age = np.zeros(self.n)

    def update(self, m: Mapping) -> dict:
        temps = m["zone_temperature_c"]
        missing = [i for i, v in enumerate(temps) if v is None]
        self.t = np.array([self.t[i] if v is None else v for i, v in enumerate(temps)], float)
        self.age = np.where([v is None for v in temps], self.age + 1, 0)
        if m.get("soc") is not None:
            self.soc = float(m["soc"])
        var = np.concatenate([self.var_t * (1 + self.age), np.ones(self.n), [self.var_soc]])
        return {"zone_temperature_c": self.t.tolist(), "disturbance_kw": [0.0] * self.n, "soc": float(self.soc),
                "covariance": np.diag(var).tolist(), "zone_temperature_std_c": np.sqrt(var[:self.n]).tolist(),
                "innovation_rejected": [], "predicted_only": missing}


# ---- input checking ----

def _readings(values, n: int, name: str) -> np.ndarray:
    """n readings, None (or absent) -> NaN; anything not finite or of the wrong length raises."""
    if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, np.ndarray)):
        raise ValueError(f"{name} must be a list of {n} values, got {values!r}")
    if len(values) != n:
        raise ValueError(f"{name} must have {n} entries (one per zone), got {len(values)}")
    out = np.full(n, np.nan)
    for i, v in enumerate(values):
        if v is None:
            continue
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{name}[{i}] must be a number or None, got {v!r}") from None
        if not math.isfinite(f):
            raise ValueError(f"{name}[{i}] must be finite (None for a missing reading), got {v!r}")
        out[i] = f
    return out


def _vector(values, n: int, name: str, *, nonnegative: bool = False) -> np.ndarray:
    v = _readings(values, n, name)
    if np.isnan(v).any():
        raise ValueError(f"{name}[{int(np.nonzero(np.isnan(v))[0][0])}] must be a number, got None")
    if nonnegative and (v < 0).any():
        i = int(np.nonzero(v < 0)[0][0])
        raise ValueError(f"{name}[{i}] must be >= 0, got {v[i]!r}")
    return v


def _optional_float(v, name: str) -> float | None:
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or None, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite (None for a missing reading), got {v!r}")
    return f


def _parse_measurement(m: Mapping, n: int, *, need_inputs: bool) -> dict:
    if not isinstance(m, Mapping):
        raise ValueError(f"measurement must be a dict, got {type(m).__name__}")
    slot = m.get("slot")
    if isinstance(slot, bool) or not isinstance(slot, (int, np.integer)):
        raise ValueError(f"measurement.slot must be an integer, got {slot!r}")
    if "zone_temperature_c" not in m:
        raise ValueError("measurement.zone_temperature_c is required (None entries for missing readings)")
    out = {"slot": int(slot),
           "zone_temperature_c": _readings(m["zone_temperature_c"], n, "measurement.zone_temperature_c"),
           "soc": _optional_float(m.get("soc"), "measurement.soc")}
    for key in ("flow_kg_s", "outdoor_temperature_c"):
        if need_inputs and m.get(key) is None:
            raise ValueError(f"measurement.{key} is required to predict over the previous slot")
    flow, outdoor = m.get("flow_kg_s"), m.get("outdoor_temperature_c")
    out["flow_kg_s"] = None if flow is None else _vector(flow, n, "measurement.flow_kg_s", nonnegative=True)
    out["outdoor_temperature_c"] = _optional_float(outdoor, "measurement.outdoor_temperature_c")
    battery = _optional_float(m.get("battery_kw"), "measurement.battery_kw")
    out["battery_kw"] = 0.0 if battery is None else battery
    gains = m.get("gains_forecast_kw")
    out["gains_forecast_kw"] = np.zeros(n) if gains is None else _vector(gains, n, "measurement.gains_forecast_kw")
    return out


def _std_vector(v, n: int, name: str, *, positive: bool = False) -> np.ndarray:
    arr = np.asarray(v, float).reshape(-1) if np.ndim(v) else np.full(n, float(v))
    if arr.shape != (n,):
        raise ValueError(f"{name} must be a number or a list of {n}, got {v!r}")
    ok = np.isfinite(arr) & ((arr > 0) if positive else (arr >= 0))
    if not ok.all():
        raise ValueError(f"{name} must be {'> 0' if positive else '>= 0'} and finite, got {v!r}")
    return arr


def _covariance(m, size: int, name: str, *, definite: bool) -> np.ndarray:
    a = np.asarray(m, float)
    if a.shape != (size, size):
        raise ValueError(f"{name} must be a mapping of standard deviations or a ({size}, {size}) covariance, "
                         f"got shape {a.shape}")
    if not np.isfinite(a).all() or not np.allclose(a, a.T):
        raise ValueError(f"{name} must be a finite symmetric matrix")
    low = float(np.linalg.eigvalsh(a).min())
    if low < (1e-12 if definite else -1e-12):
        raise ValueError(f"{name} must be positive {'definite' if definite else 'semi-definite'}, "
                         f"smallest eigenvalue {low!r}")
    return a.copy()
