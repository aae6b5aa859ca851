"""The plant's parameters gathered: :class:`PlantParams` holds one frozen dataclass per component, each
defined in its component's module beside its equations (``twin/zones.py``, ``twin/hvac.py``,
``twin/moisture.py``, ``twin/pv.py``, ``twin/battery.py``, ``twin/diesel.py``, ``twin/grid.py``). This module
re-exports them so that a consumer imports every parameter class from one place.

Every field carries its unit in its name or docstring; ``__post_init__`` validates each field and names
the field and the bad value in the message. Derived quantities (the thermal network, capacitances) are
properties of the component's dataclass, so that the simulator, the MPC and the estimator all derive
them from the same numbers.

Units: kW, kWh, kJ, K or C, kg/s, m, m2, m3, s; see ``docs/model.md`` for the glossary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from ._checks import ParameterError, check, positive
from .battery import BatteryParams
from .diesel import DieselParams
from .grid import GridParams
from .hvac import HvacParams
from .moisture import MoistureParams
from .pv import PvParams
from .zones import THERMAL_MASS_CLASSES_KJ_M2K, BuildingParams

__all__ = [
    "THERMAL_MASS_CLASSES_KJ_M2K",
    "BuildingParams",
    "HvacParams",
    "PvParams",
    "BatteryParams",
    "DieselParams",
    "GridParams",
    "MoistureParams",
    "PlantParams",
    "ParameterError",
    "dataclass_to_dict",
    "slots_in",
]


def slots_in(hours: float, slot_s: int) -> int:
    """The number of whole slots of ``slot_s`` closest to ``hours`` (at least 1): the one place that turns a
    duration into a slot count, so that nothing assumes 30-minute slots. [-]"""
    return max(1, int(math.floor(hours * 3600.0 / slot_s + 0.5)))


@dataclass(frozen=True)
class PlantParams:
    """Everything the plant needs, gathered; one instance is shared by a batch of buildings."""

    building: BuildingParams
    hvac: HvacParams
    pv: PvParams = field(default_factory=PvParams)
    battery: BatteryParams = field(default_factory=BatteryParams)
    diesel: DieselParams = field(default_factory=DieselParams)
    grid: GridParams = field(default_factory=GridParams)
    moisture: MoistureParams | None = None
    """The moisture model (zone humidity, the coil's latent load); None: sensible only, as the paper's plant."""
    base_load_kw: float = 2.0
    """Non-HVAC electrical load outside the zones, always on (lifts, pumps, IT room). [kW]"""
    slot_s: int = 1800
    """Control slot. [s]"""
    substep_s: int = 300
    """Plant integration sub-step; the exogenous inputs are piecewise constant over it. [s]"""

    def __post_init__(self) -> None:
        check(len(self.hvac.max_flow_kg_s) == self.building.n_zones, "hvac", "max_flow_kg_s",
              f"a list of {self.building.n_zones} flows (one per zone)", self.hvac.max_flow_kg_s)
        positive(self, "base_load_kw", strict=False)
        check(self.slot_s > 0 and self.substep_s > 0 and self.slot_s % self.substep_s == 0, "plant",
              "substep_s", f"a positive divisor of slot_s ({self.slot_s})", self.substep_s)
        check(86400 % self.slot_s == 0, "plant", "slot_s", "a divisor of 86400", self.slot_s)

    @property
    def n_zones(self) -> int:
        return self.building.n_zones

    @property
    def substeps(self) -> int:
        return self.slot_s // self.substep_s

    @property
    def slots_per_day(self) -> int:
        return 86400 // self.slot_s

    @property
    def slot_h(self) -> float:
        """Length of a control slot. [h]"""
        return self.slot_s / 3600.0

    def slots_in(self, hours: float) -> int:
        """Whole control slots closest to ``hours`` (at least 1), :func:`slots_in`. [-]"""
        return slots_in(hours, self.slot_s)


def dataclass_to_dict(obj) -> dict:
    """Plain-dict view of a (nested) parameter dataclass, for configs and recordings."""
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if hasattr(v, "__dataclass_fields__"):
            v = dataclass_to_dict(v)
        elif isinstance(v, tuple):
            v = [list(x) if isinstance(x, tuple) else x for x in v]
        out[f.name] = v
    return out
