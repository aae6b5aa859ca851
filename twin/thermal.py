"""Zone thermal network and HVAC power: pure functions over arrays with a leading batch axis.

Zone balance (one node per zone, air plus furniture and structure)::

    C_i dT_i/dt = ua_i (T_out - T_i) + sum_j ua_ij (T_j - T_i) + mdot_i c_p (T_c - T_i) + Q_i

with Q_i the internal and solar gains [kW]. For airflows held constant over a sub-step and inputs
piecewise constant, the solution is exact: T+ = Phi T + Gamma b, Phi = exp(A dt),
Gamma = dt phi_1(A dt), A = -C^-1 (K + diag(c_p mdot)), b = C^-1 (ua T_out + c_p mdot T_c + Q).
The exponential is computed by a Taylor series with scaling and squaring, batched over buildings, so
the step is stable and accurate for any airflow and any capacitance (no step-size limit).
"""

from __future__ import annotations

import numpy as np

from .params import BuildingParams, HvacParams

__all__ = [
    "expm_phi1",
    "zone_system",
    "zone_transition",
    "zone_step",
    "mixed_air_temperature_c",
    "hvac_power_kw",
    "fan_power_kw",
    "chiller_power_kw",
]

_TAYLOR_ORDER = 8
_TAYLOR_NORM = 0.25


def expm_phi1(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Matrix exponential exp(Z) and phi_1(Z) = sum_k Z^k / (k+1)! of a batch of square matrices.

    Parameters
    ----------
    z : array (..., n, n)
        Matrices (dimensionless, e.g. A dt).

    Returns
    -------
    (exp(Z), phi_1(Z)), each (..., n, n). phi_1(Z) = Z^-1 (exp(Z) - I) where Z is invertible.
    """
    z = np.asarray(z, float)
    n = z.shape[-1]
    eye = np.eye(n)
    norm = float(np.max(np.abs(z).sum(axis=-2))) if z.size else 0.0
    s = max(0, int(np.ceil(np.log2(norm / _TAYLOR_NORM)))) if norm > _TAYLOR_NORM else 0
    zs = z / (2.0**s)
    # Horner for phi_1 = sum_{k=0}^{q} zs^k / (k+1)!
    fact = [1.0]
    for k in range(1, _TAYLOR_ORDER + 2):
        fact.append(fact[-1] * k)
    phi = eye / fact[_TAYLOR_ORDER + 1] + np.zeros_like(zs)
    for k in range(_TAYLOR_ORDER - 1, -1, -1):
        phi = eye / fact[k + 1] + zs @ phi
    e = eye + zs @ phi
    for _ in range(s):
        phi = 0.5 * phi @ (e + eye)
        e = e @ e
    return e, phi


def zone_system(flow_kg_s: np.ndarray, building: BuildingParams, hvac: HvacParams) -> np.ndarray:
    """System matrix A of the zone network for given airflows. [1/s]

    Parameters
    ----------
    flow_kg_s : array (B, n)
        Supply airflow per zone. [kg/s]

    Returns
    -------
    A : array (B, n, n), dT/dt = A T + b. [1/s]
    """
    flow = np.asarray(flow_kg_s, float)
    k = building.conductance_kw_k
    c = building.capacitance_kj_k
    a = -(k[None, :, :] + _diag(hvac.supply_cp_kj_kg_k * flow)) / c[None, :, None]
    return a


def zone_input_k_s(outdoor_c, flow_kg_s, gains_kw, building: BuildingParams, hvac: HvacParams) -> np.ndarray:
    """Input vector b of the zone network, dT/dt = A T + b. [K/s]

    Parameters
    ----------
    outdoor_c : array (B,) or (B, S)
        Outdoor air temperature. [C]
    flow_kg_s : array (B, n)
        Supply airflow per zone. [kg/s]
    gains_kw : array (B, n) or (B, S, n)
        Internal plus solar heat gains per zone. [kW]
    """
    outdoor = np.asarray(outdoor_c, float)[..., None]
    flow = np.asarray(flow_kg_s, float)
    if np.ndim(gains_kw) == 3:
        flow = flow[:, None, :]
    q = (building.ua_exterior_kw_k * outdoor + hvac.supply_cp_kj_kg_k * flow * hvac.coil_leaving_c
         + np.asarray(gains_kw, float))
    return q / building.capacitance_kj_k


def zone_transition(flow_kg_s, building: BuildingParams, hvac: HvacParams, dt_s: float):
    """Exact discrete-time transition over ``dt_s`` for airflows held constant.

    Returns
    -------
    (Phi, Gamma) : arrays (B, n, n); T(t + dt) = Phi T(t) + Gamma b with b from :func:`zone_input_k_s`.
    Gamma has units of seconds.
    """
    a = zone_system(flow_kg_s, building, hvac)
    e, phi = expm_phi1(a * dt_s)
    return e, phi * dt_s


def zone_step(temperature_c, flow_kg_s, outdoor_c, gains_kw, building: BuildingParams, hvac: HvacParams,
              dt_s: float) -> np.ndarray:
    """Zone temperatures after ``dt_s`` with airflow, outdoor temperature and gains held constant.

    Parameters
    ----------
    temperature_c : array (B, n)
        Zone temperatures now. [C]
    flow_kg_s : array (B, n)
        Supply airflow per zone. [kg/s]
    outdoor_c : array (B,)
        Outdoor air temperature. [C]
    gains_kw : array (B, n)
        Heat gains per zone. [kW]
    dt_s : float
        Step. [s]

    Returns
    -------
    array (B, n), zone temperatures after the step. [C]
    """
    phi, gamma = zone_transition(flow_kg_s, building, hvac, dt_s)
    b = zone_input_k_s(outdoor_c, flow_kg_s, gains_kw, building, hvac)
    return _matvec(phi, temperature_c) + _matvec(gamma, b)


def mixed_air_temperature_c(temperature_c, flow_kg_s, outdoor_c, hvac: HvacParams) -> np.ndarray:
    """Temperature T_s of the air entering the coil: flow-weighted return air mixed with outdoor air.

    With no flow the return temperature is the plain mean of the zones (the value is then unused).
    [C], shape (B,)
    """
    t = np.asarray(temperature_c, float)
    flow = np.asarray(flow_kg_s, float)
    total = flow.sum(axis=-1)
    safe = np.where(total > 0, total, 1.0)
    ret = np.where(total > 0, (flow * t).sum(axis=-1) / safe, t.mean(axis=-1))
    f = hvac.outdoor_air_fraction
    return (1.0 - f) * ret + f * np.asarray(outdoor_c, float)


def fan_power_kw(flow_kg_s, hvac: HvacParams) -> np.ndarray:
    """Supply fan power P_f = k_f M^2, M the total supply flow. [kW], shape (B,)"""
    total = np.asarray(flow_kg_s, float).sum(axis=-1)
    return hvac.fan_coefficient_kw_s2_kg2 * total**2


def chiller_power_kw(temperature_c, flow_kg_s, outdoor_c, hvac: HvacParams) -> np.ndarray:
    """Chiller power P_c = c_p / COP * M * max(T_s - T_c, 0). [kW], shape (B,)"""
    total = np.asarray(flow_kg_s, float).sum(axis=-1)
    ts = mixed_air_temperature_c(temperature_c, flow_kg_s, outdoor_c, hvac)
    return hvac.supply_cp_kj_kg_k / hvac.chiller_cop * total * np.maximum(ts - hvac.coil_leaving_c, 0.0)


def hvac_power_kw(temperature_c, flow_kg_s, outdoor_c, hvac: HvacParams) -> tuple[np.ndarray, np.ndarray]:
    """(fan, chiller) electrical power. [kW], each shape (B,)"""
    return fan_power_kw(flow_kg_s, hvac), chiller_power_kw(temperature_c, flow_kg_s, outdoor_c, hvac)


def _diag(v: np.ndarray) -> np.ndarray:
    n = v.shape[-1]
    out = np.zeros(v.shape + (n,))
    idx = np.arange(n)
    out[..., idx, idx] = v
    return out


def _matvec(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("bij,bj->bi", m, v)
