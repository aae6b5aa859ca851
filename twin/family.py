"""A seeded family of buildings drawn around a scenario's plant, for generalisation tests.

Each member is the scenario with its plant's parameters multiplied by factors drawn uniformly (on a log
scale, so that x0.7 and x1/0.7 are equally likely) within :data:`FAMILY_RANGES`. Every member is a plant
in its own right: its controllers are told its own parameters (no ``[model]``), unless the scenario says
otherwise. The draw is a pure function of the seed and the member's index, so member 3 of seed 0 is the
same building in every run and on every machine.

========================  ==================================================  ===============
what                      how                                                 range (factor)
========================  ==================================================  ===============
zone capacitances         ``building.capacitance_scale``, per zone            0.6 - 1.6
envelope conductance      ``building.ua_exterior_scale``, per zone            0.7 - 1.4
inter-zone conductance    ``building.ua_interior_scale``                      0.6 - 1.6
glazing                   ``building.window_to_wall_ratio``                   0.7 - 1.3
solar aperture            ``building.solar_aperture_scale``, per zone         0.8 - 1.25
internal gains            ``loads.lighting_w_m2``, ``equipment_w_m2``,        0.8 - 1.25
                          ``people_per_m2`` (one factor)
chiller COP               ``hvac.chiller_cop``                                0.8 - 1.15
fan coefficient           ``hvac.fan_coefficient_kw_s2_kg2``                  0.8 - 1.25
PV                        ``pv.area_m2``                                      0.5 - 1.5
battery                   ``battery.capacity_kwh`` (and its power limits)     0.5 - 1.5
========================  ==================================================  ===============

Internal gains vary through the load densities (so that the heat and the electrical load that makes it
stay one), not through ``internal_gains_scale``, which is a model's parameter.

Splits (learners that generalise)
---------------------------------
The members of :data:`FAMILY_SEED` are split into disjoint sets, so that a learner trained over the family
(domain randomisation: the environment's ``buildings="train"`` option) is selected on buildings it never
trained on and reported on buildings neither its training nor its selection saw:

==============  ===============  ========================================================
split           member indices   used for
==============  ===============  ========================================================
``train``       0 - 23           the buildings training episodes are drawn from
``validation``  24 - 26          selecting the checkpoint (with the scenario's validation days)
``held-out``    27 - 30          the generalisation table only (with the scenario's test days)
==============  ===============  ========================================================
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .scenario import Scenario, ScenarioError, scenario_from_dict

__all__ = ["FAMILY_RANGES", "FamilyRange", "building_family", "family_member", "parse_family", "FAMILY_SEED",
           "FAMILY_SPLITS", "family_split", "split_members"]


@dataclasses.dataclass(frozen=True)
class FamilyRange:
    low: float
    """Smallest factor. [-]"""
    high: float
    """Largest factor. [-]"""
    per_zone: bool = False
    """One factor per zone (else one for the building)."""


#: what varies across the family and within which factors (see the module's table)
FAMILY_RANGES: dict[str, FamilyRange] = {
    "capacitance": FamilyRange(0.6, 1.6, True),
    "envelope_ua": FamilyRange(0.7, 1.4, True),
    "interior_ua": FamilyRange(0.6, 1.6),
    "glazing": FamilyRange(0.7, 1.3),
    "solar_aperture": FamilyRange(0.8, 1.25, True),
    "internal_gains": FamilyRange(0.8, 1.25),
    "chiller_cop": FamilyRange(0.8, 1.15),
    "fan_coefficient": FamilyRange(0.8, 1.25),
    "pv": FamilyRange(0.5, 1.5),
    "battery": FamilyRange(0.5, 1.5),
}


def _draw(rng: np.random.Generator, r: FamilyRange, n: int):
    x = np.exp(rng.uniform(math.log(r.low), math.log(r.high), n if r.per_zone else 1))
    return [round(float(v), 4) for v in x] if r.per_zone else round(float(x[0]), 4)


def family_member(scenario: Scenario, seed: int, index: int) -> Scenario:
    """Member ``index`` of the family of seed ``seed`` around ``scenario``'s plant (its name gets
    ``@family<seed>.<index>``; ``raw["family"]`` holds the factors drawn)."""
    if index < 0:
        raise ValueError(f"family index must be >= 0, got {index}")
    rng = np.random.default_rng([int(seed), int(index), 0xFA])
    n = scenario.n_zones
    f = {k: _draw(rng, r, n) for k, r in FAMILY_RANGES.items()}
    p = scenario.params
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in scenario.raw.items()}
    b = p.building

    def scaled(current, factor):
        c = (1.0,) * n if current is None else current
        return [float(a) * float(x) for a, x in zip(c, factor, strict=True)]

    raw["building"] = {**raw.get("building", {}),
                       "capacitance_scale": scaled(b.capacitance_scale, f["capacitance"]),
                       "ua_exterior_scale": scaled(b.ua_exterior_scale, f["envelope_ua"]),
                       "ua_interior_scale": b.ua_interior_scale * f["interior_ua"],
                       "window_to_wall_ratio": min(0.95, b.window_to_wall_ratio * f["glazing"]),
                       "solar_aperture_scale": scaled(b.solar_aperture_scale, f["solar_aperture"])}
    lo = scenario.loads
    raw["loads"] = {**raw.get("loads", {}), "lighting_w_m2": lo.lighting_w_m2 * f["internal_gains"],
                    "equipment_w_m2": lo.equipment_w_m2 * f["internal_gains"],
                    "people_per_m2": lo.people_per_m2 * f["internal_gains"]}
    raw["hvac"] = {**raw.get("hvac", {}), "chiller_cop": p.hvac.chiller_cop * f["chiller_cop"],
                   "fan_coefficient_kw_s2_kg2": p.hvac.fan_coefficient_kw_s2_kg2 * f["fan_coefficient"]}
    raw["pv"] = {**raw.get("pv", {}), "area_m2": p.pv.area_m2 * f["pv"]}
    bt = p.battery
    raw["battery"] = {**raw.get("battery", {}), "capacity_kwh": bt.capacity_kwh * f["battery"],
                      "max_charge_kw": bt.max_charge_kw * f["battery"],
                      "max_discharge_kw": bt.max_discharge_kw * f["battery"]}
    name = f"{scenario.name}@family{seed}.{index}"
    try:
        out = scenario_from_dict(raw, name=name, source=scenario.source)
    except ScenarioError as e:  # a range that leaves a parameter's bounds: a bug in FAMILY_RANGES, say which
        raise ScenarioError(f"building family {seed}.{index}: {e}") from None
    out.raw["family"] = {"seed": int(seed), "index": int(index), "factors": f}
    return out


def building_family(scenario: Scenario, n: int, seed: int = 0) -> list[Scenario]:
    """Members 0..n-1 of the family of seed ``seed`` around ``scenario``'s plant."""
    if n < 1:
        raise ValueError(f"a building family needs n >= 1 members, got {n}")
    return [family_member(scenario, seed, i) for i in range(n)]


def parse_family(text: str) -> tuple[int, int]:
    """``"N"`` or ``"N@SEED"`` (the ``--family`` flag) -> (n, seed)."""
    head, _, tail = str(text).partition("@")
    try:
        n, seed = int(head), int(tail) if tail else 0
    except ValueError:
        raise ValueError(f"--family must be N or N@SEED (members, seed), got {text!r}") from None
    if n < 1:
        raise ValueError(f"--family must have N >= 1 members, got {text!r}")
    return n, seed


#: the family whose members the learners train, select and are reported on (see the module's splits)
FAMILY_SEED = 0
#: disjoint member indices of :data:`FAMILY_SEED` per split (see the module's table)
FAMILY_SPLITS: dict[str, tuple[int, ...]] = {
    "train": tuple(range(0, 24)),
    "validation": tuple(range(24, 27)),
    "held-out": tuple(range(27, 31)),
}


def family_split(split: str) -> tuple[int, ...]:
    """The member indices of a split of the family (``train``, ``validation`` or ``held-out``)."""
    if split not in FAMILY_SPLITS:
        raise ValueError(f"family split must be one of {tuple(FAMILY_SPLITS)}, got {split!r}")
    return FAMILY_SPLITS[split]


def split_members(scenario: Scenario, split: str) -> list[Scenario]:
    """The members of a split of the family of :data:`FAMILY_SEED` around ``scenario``'s plant."""
    return [family_member(scenario, FAMILY_SEED, i) for i in family_split(split)]
