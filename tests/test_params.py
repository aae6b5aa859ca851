"""Every parameter check of the component dataclasses: the edge of each range is accepted, a value beyond it
is refused with a message that names the component, the field, the rule and the value."""

import dataclasses
import re

import pytest

from twin.params import (
    BatteryParams,
    BuildingParams,
    DieselParams,
    GridParams,
    HvacParams,
    ParameterError,
    PlantParams,
    PvParams,
)

HVAC = HvacParams(min_flow_kg_s=(0.0, 0.0), max_flow_kg_s=(1.0, 1.0))
BUILDING = BuildingParams(zone_names=("a", "b"), zone_volume_m3=(30.0, 40.0),
                          exterior_walls=((0, 10.0, 180.0), (1, 12.0, 90.0)), interior_walls=((0, 1, 8.0),))

# (object, field, accepted edge, refused value, exact message)
CASES = [
    (BatteryParams(), "capacity_kwh", 1e-9, 0.0, "battery.capacity_kwh must be > 0, got 0.0"),
    (BatteryParams(), "max_charge_kw", 1e-9, -1.0, "battery.max_charge_kw must be > 0, got -1.0"),
    (BatteryParams(), "max_discharge_kw", 1e-9, float("nan"), "battery.max_discharge_kw must be > 0, got nan"),
    (BatteryParams(), "charge_efficiency", 1.0, 0.0, "battery.charge_efficiency must be in (0.0, 1.0], got 0.0"),
    (BatteryParams(), "discharge_efficiency", 1.0, 1.01,
     "battery.discharge_efficiency must be in (0.0, 1.0], got 1.01"),
    (BatteryParams(), "self_discharge_per_h", 0.5, 0.51,
     "battery.self_discharge_per_h must be in [0.0, 0.5], got 0.51"),
    (BatteryParams(), "soc_margin", 0.45, 0.46, "battery.soc_margin must be in [0.0, 0.45], got 0.46"),
    (BatteryParams(), "soc_margin", 0.0, -0.01, "battery.soc_margin must be in [0.0, 0.45], got -0.01"),
    (DieselParams(), "rated_kw", 7.5, 7.4, "diesel.min_kw must be <= rated_kw (7.4), got 7.5"),
    (DieselParams(), "lag_s", 1e-9, 0.0, "diesel.lag_s must be > 0, got 0.0"),
    (DieselParams(), "min_kw", 0.0, -0.1, "diesel.min_kw must be >= 0, got -0.1"),
    (DieselParams(), "fuel_slope_l_per_kwh", 0.0, -1.0, "diesel.fuel_slope_l_per_kwh must be >= 0, got -1.0"),
    (DieselParams(), "fuel_intercept_l_per_h_per_kw", 0.0, -1.0,
     "diesel.fuel_intercept_l_per_h_per_kw must be >= 0, got -1.0"),
    (DieselParams(), "fuel_price_rs_per_l", 0.0, -1.0, "diesel.fuel_price_rs_per_l must be >= 0, got -1.0"),
    (GridParams(), "import_limit_kw", 0.0, -1.0, "grid.import_limit_kw must be >= 0, got -1.0"),
    (GridParams(), "export_limit_kw", 0.0, -1.0, "grid.export_limit_kw must be >= 0, got -1.0"),
    (GridParams(), "value_of_lost_load_rs_per_kwh", 0.0, -1.0,
     "grid.value_of_lost_load_rs_per_kwh must be >= 0, got -1.0"),
    (GridParams(), "sell_price_ratio", 1.0, 1.5, "grid.sell_price_ratio must be in [0.0, 1.0], got 1.5"),
    (PvParams(), "area_m2", 0.0, -1.0, "pv.area_m2 must be >= 0, got -1.0"),
    (PvParams(), "panel_yield", 1.0, 1.1, "pv.panel_yield must be in [0.0, 1.0], got 1.1"),
    (PvParams(), "performance_ratio", 0.0, -0.1, "pv.performance_ratio must be in [0.0, 1.0], got -0.1"),
    (PvParams(), "tilt_deg", 90.0, 90.5, "pv.tilt_deg must be in [0, 90], got 90.5"),
    (PvParams(), "tilt_deg", 0.0, -0.5, "pv.tilt_deg must be in [0, 90], got -0.5"),
    (PvParams(), "azimuth_deg", 360.0, 360.5, "pv.azimuth_deg must be in [0, 360], got 360.5"),
    (PvParams(), "azimuth_deg", 0.0, -0.5, "pv.azimuth_deg must be in [0, 360], got -0.5"),
    (PvParams(), "temperature_coefficient_per_k", -0.02, -0.021,
     "pv.temperature_coefficient_per_k must be in [-0.02, 0], got -0.021"),
    (PvParams(), "temperature_coefficient_per_k", 0.0, 0.001,
     "pv.temperature_coefficient_per_k must be in [-0.02, 0], got 0.001"),
    (PvParams(), "noct_c", 100.0, 100.5, "pv.noct_c must be in (20, 100], got 100.5"),
    (PvParams(), "noct_c", 20.5, 20.0, "pv.noct_c must be in (20, 100], got 20.0"),
    (HVAC, "fan_coefficient_kw_s2_kg2", 1e-9, 0.0, "hvac.fan_coefficient_kw_s2_kg2 must be > 0, got 0.0"),
    (HVAC, "chiller_cop", 1e-9, 0.0, "hvac.chiller_cop must be > 0, got 0.0"),
    (HVAC, "supply_cp_kj_kg_k", 1e-9, 0.0, "hvac.supply_cp_kj_kg_k must be > 0, got 0.0"),
    (HVAC, "coil_leaving_c", 30.0, 30.5, "hvac.coil_leaving_c must be in [-10, 30] C, got 30.5"),
    (HVAC, "coil_leaving_c", -10.0, -10.5, "hvac.coil_leaving_c must be in [-10, 30] C, got -10.5"),
    (HVAC, "outdoor_air_fraction", 1.0, 1.5, "hvac.outdoor_air_fraction must be in [0.0, 1.0], got 1.5"),
    (HVAC, "min_flow_kg_s", (1.0, 0.0), (1.1, 0.0),
     "hvac.min_flow_kg_s must be <= max_flow_kg_s zone by zone, got (1.1, 0.0)"),
    (HVAC, "min_flow_kg_s", (0.0, 0.0), (0.0,), "hvac.min_flow_kg_s must be as long as max_flow_kg_s (2), got (0.0,)"),
    (HVAC, "min_flow_kg_s", (0.0, 0.0), (-0.1, 0.0), "hvac.min_flow_kg_s must be >= 0, got (-0.1, 0.0)"),
    (HVAC, "max_flow_kg_s", (0.1, 0.1), (0.0, 0.1), "hvac.max_flow_kg_s must be > 0, got (0.0, 0.1)"),
    (BUILDING, "window_to_wall_ratio", 1.0, 1.5, "building.window_to_wall_ratio must be in [0.0, 1.0], got 1.5"),
    (BUILDING, "window_shgc", 0.0, -0.1, "building.window_shgc must be in [0.0, 1.0], got -0.1"),
    (BUILDING, "wall_solar_absorptance", 1.0, 1.1, "building.wall_solar_absorptance must be in [0.0, 1.0], got 1.1"),
    (BUILDING, "roof_solar_absorptance", 1.0, 1.1, "building.roof_solar_absorptance must be in [0.0, 1.0], got 1.1"),
    (BUILDING, "zone_height_m", 1e-9, 0.0, "building.zone_height_m must be > 0, got 0.0"),
    (BUILDING, "air_density_kg_m3", 1e-9, 0.0, "building.air_density_kg_m3 must be > 0, got 0.0"),
    (BUILDING, "air_cp_kj_kg_k", 1e-9, 0.0, "building.air_cp_kj_kg_k must be > 0, got 0.0"),
    (BUILDING, "h_outside_w_m2k", 1e-9, 0.0, "building.h_outside_w_m2k must be > 0, got 0.0"),
    (BUILDING, "u_exterior_w_m2k", 0.0, -1.0, "building.u_exterior_w_m2k must be >= 0, got -1.0"),
    (BUILDING, "u_interior_w_m2k", 0.0, -1.0, "building.u_interior_w_m2k must be >= 0, got -1.0"),
    (BUILDING, "u_window_w_m2k", 0.0, -1.0, "building.u_window_w_m2k must be >= 0, got -1.0"),
    (BUILDING, "roof_u_w_m2k", 0.0, -1.0, "building.roof_u_w_m2k must be >= 0, got -1.0"),
    (BUILDING, "infiltration_ach", 0.0, -1.0, "building.infiltration_ach must be >= 0, got -1.0"),
    (BUILDING, "zone_volume_m3", (30.0, 40.0), (30.0,),
     "building.zone_volume_m3 must be a list of 2 volumes, got (30.0,)"),
    (BUILDING, "zone_volume_m3", (30.0, 40.0), (30.0, 0.0), "building.zone_volume_m3 must be > 0, got (30.0, 0.0)"),
    (BUILDING, "zone_names", ("a", "b"), (), "building.zone_names must be a non-empty list, got ()"),
    (BUILDING, "thermal_mass_class", "heavy", "granite",
     "building.thermal_mass_class must be one of ['heavy', 'light', 'medium', 'very-heavy', 'very-light'], "
     "got 'granite'"),
    (BUILDING, "extra_capacitance_kj_k", (1.0, 2.0), (1.0,),
     "building.extra_capacitance_kj_k must be a list of 2 values, got (1.0,)"),
    (BUILDING, "extra_capacitance_kj_k", (1.0, 2.0), (1.0, 0.0),
     "building.extra_capacitance_kj_k must be > 0, got (1.0, 0.0)"),
    (BUILDING, "exterior_walls", ((1, 0.1, 0.0),), ((2, 10.0, 0.0),),
     "building.exterior_walls[0] must be [zone 1..2, area > 0, azimuth], got (2, 10.0, 0.0)"),
    (BUILDING, "exterior_walls", ((0, 0.1, 0.0),), ((0, 0.0, 0.0),),
     "building.exterior_walls[0] must be [zone 1..2, area > 0, azimuth], got (0, 0.0, 0.0)"),
    (BUILDING, "interior_walls", ((1, 0, 0.1),), ((0, 2, 8.0),),
     "building.interior_walls[0] must be [zone, other zone, area > 0] with zones in 1..2, got (0, 2, 8.0)"),
    (BUILDING, "interior_walls", ((0, 1, 0.1),), ((1, 1, 8.0),),
     "building.interior_walls[0] must be [zone, other zone, area > 0] with zones in 1..2, got (1, 1, 8.0)"),
    (BUILDING, "interior_walls", ((0, 1, 0.1),), ((0, 1, 0.0),),
     "building.interior_walls[0] must be [zone, other zone, area > 0] with zones in 1..2, got (0, 1, 0.0)"),
]


@pytest.mark.parametrize(("obj", "name", "edge", "bad", "message"), CASES,
                         ids=[f"{type(c[0]).__name__}.{c[1]}={c[3]!r}" for c in CASES])
def test_each_check_accepts_its_edge_and_names_what_it_refuses(obj, name, edge, bad, message):
    if name == "rated_kw":  # the check is on min_kw against the rating
        dataclasses.replace(obj, rated_kw=edge)
    else:
        dataclasses.replace(obj, **{name: edge})
    with pytest.raises(ParameterError, match=f"^{re.escape(message)}$"):
        dataclasses.replace(obj, **{name: bad})


def test_the_plant_checks_its_components_fit(params):
    with pytest.raises(ParameterError, match=re.escape("hvac.max_flow_kg_s must be a list of 7 flows (one per zone)")):
        dataclasses.replace(params, hvac=HVAC)
    with pytest.raises(ParameterError, match=re.escape("plant.substep_s must be a positive divisor of slot_s (1800), "
                                                       "got 420")):
        dataclasses.replace(params, substep_s=420)
    with pytest.raises(ParameterError, match=re.escape("plant.slot_s must be a divisor of 86400, got 1700")):
        dataclasses.replace(params, slot_s=1700, substep_s=100)
    with pytest.raises(ParameterError, match=re.escape("plant.base_load_kw must be >= 0, got -1.0")):
        dataclasses.replace(params, base_load_kw=-1.0)
    assert isinstance(dataclasses.replace(params, slot_s=900, substep_s=300), PlantParams)
