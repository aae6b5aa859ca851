"""The plant's world for a scenario: weather, gains, PV, loads, prices, outages and comfort bands, day by day.

A :class:`World` turns a scenario into the exogenous inputs of each date at the plant's sub-step
resolution (:class:`DayExogenous`), cached, and cuts them into slots for the plant and into horizons for
the forecasts. Nothing in it depends on the controller.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

import numpy as np

from .hvac import ventilation_kg_s
from .occupancy import internal_loads
from .plant import SlotInputs
from .prices import price_profile_rs_per_kwh
from .pv import plane_of_array_irradiance_w_m2, pv_power_kw
from .scenario import Scenario
from .weather import kolkata_weather, paper_day_weather
from .zones import FACADE_AZIMUTHS_DEG, solar_gains_kw

__all__ = ["DayExogenous", "World", "facade_irradiance_w_m2"]

_SLOT_FIELDS = ("outdoor_c", "gains_kw", "non_hvac_kw", "pv_available_kw", "price_rs_per_kwh", "sell_price_rs_per_kwh",
                "grid_available", "comfort_lower_c", "comfort_upper_c", "outdoor_humidity_kg_kg", "latent_gains_kw",
                "ventilation_kg_s")


@dataclass(frozen=True)
class DayExogenous:
    """One date's exogenous inputs. Sub-step arrays have N = 86400 / substep_s rows; slot arrays 48."""

    date: dt.date
    outdoor_c: np.ndarray              # (N,) [C]
    outdoor_humidity_kg_kg: np.ndarray  # (N,) humidity ratio [kg/kg]
    ghi_w_m2: np.ndarray               # (N,) [W/m2]
    facade_irradiance_w_m2: np.ndarray  # (N, 4) on vertical planes facing N, E, S, W [W/m2]
    solar_gains_kw: np.ndarray         # (N, n) [kW]
    internal_gains_kw: np.ndarray      # (N, n) realised [kW]
    internal_gains_nominal_kw: np.ndarray  # (N, n) the schedule a controller may know [kW]
    latent_gains_kw: np.ndarray        # (N, n) occupants' latent heat, realised [kW]
    latent_gains_nominal_kw: np.ndarray  # (N, n) the schedule's [kW]
    ventilation_kg_s: np.ndarray       # (N,) outdoor air the occupants need (the nominal schedule) [kg/s]
    non_hvac_kw: np.ndarray            # (N,) realised [kW]
    non_hvac_nominal_kw: np.ndarray    # (N,) [kW]
    pv_available_kw: np.ndarray        # (N,) [kW]
    occupancy: np.ndarray              # (N,) nominal occupied share [-]
    price_rs_per_kwh: np.ndarray       # (slots,) [Rs/kWh]
    sell_price_rs_per_kwh: np.ndarray  # (slots,) [Rs/kWh]
    grid_available: np.ndarray         # (slots,) bool
    occupied: np.ndarray               # (slots,) bool: the occupied comfort band applies
    comfort_lower_c: np.ndarray        # (slots,) [C]
    comfort_upper_c: np.ndarray        # (slots,) [C]

    @property
    def gains_kw(self) -> np.ndarray:
        return self.solar_gains_kw + self.internal_gains_kw


def facade_irradiance_w_m2(weather, building, per_azimuth: dict | None = None) -> np.ndarray:
    """Irradiance on the plane of each exterior wall (vertical, facing its azimuth). [W/m2], (N, walls)

    ``per_azimuth`` (azimuth -> (N,) irradiance) holds planes already computed and receives the new ones."""
    per_azimuth = {} if per_azimuth is None else per_azimuth
    cols = []
    for _zone, _area, azimuth in building.exterior_walls:
        if azimuth not in per_azimuth:
            per_azimuth[azimuth] = plane_of_array_irradiance_w_m2(weather, 90.0, float(azimuth))
        cols.append(per_azimuth[azimuth])
    return np.stack(cols, axis=1)


class World:
    """Exogenous inputs of a scenario, date by date (cached)."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.params = scenario.params
        self._cache: dict[dt.date, DayExogenous] = {}
        self._slot_tab: dict = {"ids": {}}
        self._means: dict[dt.date, dict[str, np.ndarray]] = {}
        self._outages: dict[dt.date, list[tuple[float, float]]] = {}
        for o in scenario.outages:
            self._outages.setdefault(o.date, []).append((o.start_h, o.end_h))

    @property
    def slots_per_day(self) -> int:
        return self.params.slots_per_day

    @property
    def substeps(self) -> int:
        return self.params.substeps

    def day(self, date: dt.date) -> DayExogenous:
        """The exogenous inputs of ``date`` (computed once)."""
        got = self._cache.get(date)
        if got is None:
            got = self._cache[date] = self._build(date)
        return got

    def prefetch(self, dates) -> None:
        """Compute the inputs of many dates at once (one weather call)."""
        missing = sorted({d for d in dates if d not in self._cache})
        if missing:
            for d, w in zip(missing, self._weather(missing), strict=True):
                self._cache[d] = self._build(d, w)

    def _weather(self, dates):
        sc = self.scenario
        if sc.weather.source == "paper-day":
            return paper_day_weather(dates, site=sc.site, step_s=self.params.substep_s, seed=sc.weather.seed)
        return kolkata_weather(dates, seed=sc.weather.seed, site=sc.site, step_s=self.params.substep_s)

    def _build(self, date: dt.date, weather=None) -> DayExogenous:
        sc, p = self.scenario, self.params
        if weather is None:
            weather = self._weather([date])[0]
        bld = p.building
        n_sub = 86400 // p.substep_s
        hours = (np.arange(n_sub) + 0.5) * p.substep_s / 3600.0
        outdoor = np.asarray(weather.outdoor_temperature_c, float)
        ghi = np.asarray(weather.ghi_w_m2, float)
        planes = {az: plane_of_array_irradiance_w_m2(weather, 90.0, az) for az in FACADE_AZIMUTHS_DEG}
        facades = np.stack([planes[az] for az in FACADE_AZIMUTHS_DEG], axis=1)
        sol = solar_gains_kw(facade_irradiance_w_m2(weather, bld, planes), weather.ghi_w_m2, bld)
        poa = plane_of_array_irradiance_w_m2(weather, p.pv.tilt_deg, p.pv.azimuth_deg)
        derate = p.pv.temperature_coefficient_per_k != 0
        if p.pv.area_m2 > 0 and p.pv.panel_yield > 0 and p.pv.performance_ratio > 0:
            pv = pv_power_kw(poa, area_m2=p.pv.area_m2, panel_yield=p.pv.panel_yield,
                             performance_ratio=p.pv.performance_ratio,
                             temperature_c=outdoor if derate else None,
                             temperature_coefficient_per_k=p.pv.temperature_coefficient_per_k, noct_c=p.pv.noct_c)
        else:  # a site without PV
            pv = np.zeros_like(poa)
        gains, occ, nh, latent = internal_loads(date, hours, bld.floor_area_m2, sc.loads, p.base_load_kw,
                                                realised=True)
        gains_nom, _, nh_nom, latent_nom = internal_loads(date, hours, bld.floor_area_m2, sc.loads, p.base_load_kw,
                                                 realised=False)
        area = float(bld.floor_area_m2.sum())
        vent = ventilation_kg_s(sc.loads.people_per_m2 * area * occ, area, occ, p.hvac)
        if bld.internal_gains_scale is not None:
            gains, gains_nom = gains * bld.internal_gains_scale, gains_nom * bld.internal_gains_scale
        flat = sc.price.flat_rs_per_kwh if sc.price.source == "flat" else None
        price = price_profile_rs_per_kwh(sc.price.source, [date], slot_s=p.slot_s, seed=sc.price.seed,
                                         flat_rs_per_kwh=flat)[0]
        slots = p.slots_per_day
        slot_h = p.slot_s / 3600.0
        start = np.arange(slots) * slot_h
        grid_ok = np.ones(slots, bool)
        for a, b in self._outages.get(date, []):
            grid_ok &= ~((start < b) & (start + slot_h > a))
        occ_slot = occ.reshape(slots, -1).mean(axis=1)
        occupied = occ_slot >= 0.5
        lo = np.where(occupied, sc.comfort.occupied_c[0], sc.comfort.unoccupied_c[0])
        hi = np.where(occupied, sc.comfort.occupied_c[1], sc.comfort.unoccupied_c[1])
        return DayExogenous(
            date=date, outdoor_c=outdoor,
            outdoor_humidity_kg_kg=np.asarray(weather.outdoor_humidity_ratio_kg_kg, float),
            ghi_w_m2=ghi, facade_irradiance_w_m2=facades, solar_gains_kw=sol, internal_gains_kw=gains,
            internal_gains_nominal_kw=gains_nom, latent_gains_kw=latent,
            latent_gains_nominal_kw=latent_nom, ventilation_kg_s=vent,
            non_hvac_kw=nh, non_hvac_nominal_kw=nh_nom,
            pv_available_kw=pv, occupancy=occ, price_rs_per_kwh=price,
            sell_price_rs_per_kwh=price * p.grid.sell_price_ratio, grid_available=grid_ok,
            occupied=occupied, comfort_lower_c=lo.astype(float), comfort_upper_c=hi.astype(float),
        )

    # ---- cutting into slots ----
    def _slot_table_ids(self, dates) -> np.ndarray:
        """Rows of the dates in the slot table: each date's inputs cut into slots, once, then gathered."""
        tab = self._slot_tab
        missing = [d for d in dict.fromkeys(dates) if d not in tab["ids"]]
        if missing:
            spd, s = self.slots_per_day, self.substeps
            new: dict[str, list] = {}
            for d in missing:
                day = self.day(d)
                tab["ids"][d] = len(tab["ids"])
                for key, val in (
                    ("outdoor_c", day.outdoor_c.reshape(spd, s)),
                    ("gains_kw", (day.solar_gains_kw + day.internal_gains_kw).reshape(spd, s, -1)),
                    ("non_hvac_kw", day.non_hvac_kw.reshape(spd, s)),
                    ("pv_available_kw", day.pv_available_kw.reshape(spd, s)),
                    ("price_rs_per_kwh", day.price_rs_per_kwh), ("sell_price_rs_per_kwh", day.sell_price_rs_per_kwh),
                    ("grid_available", day.grid_available), ("comfort_lower_c", day.comfort_lower_c),
                    ("comfort_upper_c", day.comfort_upper_c),
                    ("outdoor_humidity_kg_kg", day.outdoor_humidity_kg_kg.reshape(spd, s)),
                    ("latent_gains_kw", day.latent_gains_kw.reshape(spd, s, -1)),
                    ("ventilation_kg_s", day.ventilation_kg_s.reshape(spd, s)),
                ):
                    new.setdefault(key, []).append(val)
            for key, rows in new.items():
                add = np.stack(rows)
                tab[key] = add if key not in tab else np.concatenate([tab[key], add])
        return np.array([tab["ids"][d] for d in dates])

    def slot_inputs(self, dates, slots) -> SlotInputs:
        """Plant inputs of one slot for a batch of buildings, building b on ``dates[b]`` at ``slots[b]``
        (gathered from each date's inputs cut into slots once: a training batch has many buildings on few
        dates)."""
        ids = self._slot_table_ids(dates)
        k = np.broadcast_to(np.asarray(slots, int), ids.shape)
        tab = self._slot_tab
        return SlotInputs(**{key: tab[key][ids, k] for key in _SLOT_FIELDS})

    def _slot_means(self, date: dt.date) -> dict[str, np.ndarray]:
        """A day's series as slot means (sub-step series averaged over each slot, per-slot series as they
        are), computed once per date: what :meth:`horizon` slices."""
        got = self._means.get(date)
        if got is not None:
            return got
        spd, s = self.slots_per_day, self.substeps
        day = self.day(date)

        def slot_mean(x):
            return x.reshape((spd, s) + x.shape[1:]).mean(axis=1)

        got = self._means[date] = {
            "outdoor_c": slot_mean(day.outdoor_c), "ghi_w_m2": slot_mean(day.ghi_w_m2),
            "facade_irradiance_w_m2": slot_mean(day.facade_irradiance_w_m2),
            "occupancy": slot_mean(day.occupancy),
            "outdoor_humidity_kg_kg": slot_mean(day.outdoor_humidity_kg_kg),
            "ventilation_kg_s": slot_mean(day.ventilation_kg_s),
            "latent_gains_kw": slot_mean(day.latent_gains_kw),
            "latent_gains_nominal_kw": slot_mean(day.latent_gains_nominal_kw),
            "pv_kw": slot_mean(day.pv_available_kw), "solar_gains_kw": slot_mean(day.solar_gains_kw),
            "internal_gains_kw": slot_mean(day.internal_gains_kw),
            "internal_gains_nominal_kw": slot_mean(day.internal_gains_nominal_kw),
            "non_hvac_kw": slot_mean(day.non_hvac_kw), "non_hvac_nominal_kw": slot_mean(day.non_hvac_nominal_kw),
            "price_rs_per_kwh": day.price_rs_per_kwh, "sell_price_rs_per_kwh": day.sell_price_rs_per_kwh,
            "grid_available": day.grid_available, "occupied": day.occupied,
            "comfort_lower_c": day.comfort_lower_c, "comfort_upper_c": day.comfort_upper_c,
        }
        return got

    def horizon(self, date: dt.date, slot: int, horizon: int) -> dict[str, np.ndarray]:
        """The true slot-mean series over ``horizon`` slots from (``date``, ``slot``), across midnight.

        Keys: outdoor_c, outdoor_humidity_kg_kg, ventilation_kg_s, ghi_w_m2, facade_irradiance_w_m2 (H, 4: N, E,
        S, W), occupancy (nominal share), pv_kw, solar_gains_kw (H, n),
        internal_gains_kw (H, n) realised, latent_gains_kw (H, n) realised, latent_gains_nominal_kw (H, n),
        internal_gains_nominal_kw, non_hvac_kw, non_hvac_nominal_kw, price_rs_per_kwh,
        sell_price_rs_per_kwh, grid_available, occupied, comfort_lower_c, comfort_upper_c.
        """
        parts: dict[str, list] = {}
        k, d, left = slot, date, horizon
        while left > 0:
            means = self._slot_means(d)
            take = min(left, self.slots_per_day - k)
            for key, val in means.items():
                parts.setdefault(key, []).append(val[k:k + take])
            left -= take
            k, d = 0, d + dt.timedelta(days=1)
        return {key: np.concatenate(v) for key, v in parts.items()}
