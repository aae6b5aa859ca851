import datetime as dt

import pytest

from twin.scenario import ScenarioError, list_scenarios, load_scenario

NAMES = ["kolkata-summer", "kolkata-monsoon", "kolkata-winter", "kolkata-outage", "paper"]


def test_shipped_scenarios_are_listed_and_load():
    listed = [n for n, _ in list_scenarios()]
    for name in NAMES:
        assert name in listed
        sc = load_scenario(name)
        assert sc.name == name
        assert sc.train_days and sc.test_days
        assert not set(sc.train_days) & set(sc.test_days)


def test_outage_and_paper_scenarios():
    out = load_scenario("kolkata-outage")
    assert len(out.outages) > 5
    assert any(o.date in out.test_days for o in out.outages)
    paper = load_scenario("paper")
    assert paper.comfort.setpoint_c == 22.0
    assert paper.comfort.occupied_c == (19.0, 25.0) == paper.comfort.unoccupied_c
    assert paper.price.source == "paper" and paper.weather.source == "paper-day"
    assert paper.test_days == (dt.date(2024, 5, 15),)


def write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return str(p)


def test_user_file_extends_a_named_scenario(tmp_path):
    sc = load_scenario(write(tmp_path, 'extends = "kolkata-summer"\nname = "mine"\n[battery]\ncapacity_kwh = 60.0\n'))
    assert sc.name == "mine" and sc.params.battery.capacity_kwh == 60.0
    assert sc.params.pv.area_m2 == load_scenario("kolkata-summer").params.pv.area_m2


@pytest.mark.parametrize("body, match", [
    ("[battery]\ncapacity_kwh = -5.0", r"scenario 'bad': battery.capacity_kwh must be > 0, got -5.0"),
    ("[battery]\ncapacty_kwh = 5.0",
     r"unknown field 'capacty_kwh' in \[battery\] \(value 5.0; known here: capacity_kwh,"),
    ("[price]\nsource = \"spot\"", r"price.source must be one of .* got 'spot'"),
    ("[price]\nsource = \"flat\"", r"price.flat_rs_per_kwh must be > 0"),
    ("[forecast]\nerror = \"huge\"", r"forecast.error must be one of"),
    ("[days]\ntrain = [\"2024-05-20\"]\ntest = [\"2024-05-20\"]", r"days.train and days.test must be disjoint"),
    ("[days]\ntrain = [\"2024-13-01\"]\ntest = [\"2024-05-20\"]",
     r"days.train\[0\] must be a date YYYY-MM-DD, got '2024-13-01'"),
    ("[hvac]\nmax_flow_kg_s = [0.1, 0.2]", r"hvac.max_flow_kg_s must be a number or a list of 7 flows"),
    ("[comfort]\noccupied_c = [26.0, 21.0]", r"comfort.occupied_c must be \[lower, upper\]"),
    ("[initial]\nsoc = 0.99", r"initial.soc must be in \[0.05, 0.95\], got 0.99"),
    ("[grid]\noutages = [{ date = \"2024-05-20\", start = \"25:00\", end = \"26:00\" }]",
     r"grid.outages.start must be a clock time 'HH:MM', got '25:00'"),
    ("[building]\nthermal_mass_class = \"granite\"", r"building.thermal_mass_class must be one of"),
    ("[diesel]\nmin_kw = 30.0", r"diesel.min_kw must be <= rated_kw"),
    ("colour = \"blue\"", r"unknown field 'colour' in the top level \(value 'blue'"),
])
def test_bad_fields_are_named(tmp_path, body, match):
    path = write(tmp_path, f'extends = "kolkata-summer"\nname = "bad"\n{body}\n')
    with pytest.raises(ScenarioError, match=match):
        load_scenario(path)


def test_unknown_scenario_and_bad_toml(tmp_path):
    with pytest.raises(ScenarioError, match="unknown scenario 'nowhere'"):
        load_scenario("nowhere")
    with pytest.raises(ScenarioError, match="is not valid TOML"):
        load_scenario(write(tmp_path, "this is = = not toml"))
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(str(tmp_path / "missing.toml"))


@pytest.mark.parametrize("body, match", [
    # the cases of issue 8: each loaded (or failed without naming the field) in v0.1
    ('[forecast]\nprice_error = "no"', r"scenario 'bad': forecast.price_error must be true or false, got 'no'"),
    ("[forecast]\nseed = -4", r"scenario 'bad': forecast.seed must be an integer in \[0, 4294967295\], got -4"),
    ('[loads]\nseed = "eleven"', r"scenario 'bad': loads.seed must be an integer in \[0, 4294967295\], got 'eleven'"),
    ('[battery]\ncapacity_kwh = "30"', r"scenario 'bad': battery.capacity_kwh must be a number .*, got '30'"),
    # strict types: no integer written as a float, no boolean for a number
    ("[time]\nslot_s = 1800.0", r"time.slot_s must be an integer in \[1, 86400\], got 1800.0"),
    ("[pv]\narea_m2 = true", r"pv.area_m2 must be a number .*, got true"),
    ("[sensors]\nseed = 1.5", r"sensors.seed must be an integer .*, got 1.5"),
    ('[weather]\nseed = "7"', r"weather.seed must be an integer .*, got '7'"),
    ("[price]\nseed = 4294967296", r"price.seed must be an integer in \[0, 4294967295\], got 4294967296"),
    # bounded: no infinity, no absurd magnitude, no integer of hundreds of digits
    ("[battery]\ncapacity_kwh = inf", r"battery.capacity_kwh must be a number in \[-1e\+12, 1e\+12\], got inf"),
    ("[battery]\ncapacity_kwh = nan", r"battery.capacity_kwh must be a number .*, got nan"),
    ("[battery]\ncapacity_kwh = 1e400", r"battery.capacity_kwh must be a number .*, got inf"),
    ("[diesel]\nrated_kw = " + "9" * 400, r"diesel.rated_kw must be a number .*, got an integer of 400 digits"),
    ("[sensors]\nstuck_from_slot = " + "9" * 4000, r"sensors.stuck_from_slot must be an integer .*, got an integer"),
    ("[weather]\nseed = " + "9" * 5000, r"is not valid TOML: Exceeds the limit \(4300 digits\)"),
    # shapes and tables
    ("battery = 5", r"battery must be a table, got 5"),
    ("[comfort]\noccupied_c = [21.0]", r"comfort.occupied_c must be a list of 2 values .*, got \[21.0\]"),
    ("[loads]\nworkdays = [7]", r"loads.workdays\[0\] must be an integer in \[0, 6\], got 7"),
    ('[loads]\noccupied_start = "9am"', r"loads.occupied_start must be a clock time 'HH:MM', got '9am'"),
    ("[building]\nexterior_walls = [[0, 1, 2]]", r"building.exterior_walls\[0\]\[0\] must be an integer in \[1, 256\]"),
    ('[building]\nzone_names = ["z*", "b"]', r"building.zone_names\[0\] must be a label .*, got 'z\*'"),
    ('[grid]\noutages = [{ date = "2024-05-20", start = "10:00" }]', r"grid.outages\[0\].end is missing"),
    ('[grid]\noutages = [{ date = "2024-05-20", start = "12:00", end = "10:00", why = "x" }]',
     r"unknown field 'why' in \[\[grid.outages\]\]"),
    ('[site]\ntimezone = 5', r"site.timezone must be a string of at most 256 characters, got 5"),
    ('[building]\nfile = "nowhere.toml"', r"building.file must be a building TOML shipped in twin/data or a path, got "
                                          r"'nowhere.toml'"),
    ('extends = 3', r"extends must be the name of a shipped scenario, got 3"),
])
def test_strict_types_and_bounds_name_scenario_field_and_value(tmp_path, body, match):
    head = 'name = "bad"\n' if body.startswith("extends") else 'extends = "kolkata-summer"\nname = "bad"\n'
    path = write(tmp_path, f"{head}{body}\n")
    with pytest.raises(ScenarioError, match=match):
        load_scenario(path)


def test_a_bad_building_file_is_named(tmp_path):
    b = tmp_path / "b.toml"
    b.write_text('zone_names = ["a"]\nzone_volume_m3 = ["big"]\nexterior_walls = []\ninterior_walls = []\n')
    path = write(tmp_path, f'extends = "kolkata-summer"\nname = "bad"\n[building]\nfile = "{b}"\n')
    with pytest.raises(ScenarioError, match=rf"building file '{b}': zone_volume_m3\[0\] must be a number .* got 'big'"):
        load_scenario(path)


def test_overrides_are_checked_like_the_file(summer):
    with pytest.raises(ScenarioError, match=r"forecast.price_error must be true or false, got 'no'"):
        summer.with_overrides(forecast={"price_error": "no"})
    import numpy as np

    sc = summer.with_overrides(battery={"capacity_kwh": np.float64(60.0)}, sensors={"stuck_zones": (2,)})
    assert sc.params.battery.capacity_kwh == 60.0 and sc.sensors.stuck_zones == (2,)


def test_the_schema_has_a_field_for_every_dataclass_field():
    """The tables' fields are read from the dataclasses: a field added to a component is a field of its table."""
    import dataclasses

    from twin.params import BatteryParams, BuildingParams, DieselParams, GridParams, HvacParams, PvParams
    from twin.scenario import ForecastSpec, PriceSpec, SensorSpec, schema

    root = schema().root
    tables = dict(zip(root.__struct_fields__, [getattr(root, "__annotations__", {}).get(f) for f in
                                               root.__struct_fields__], strict=True))
    import typing

    hints = typing.get_type_hints(root)
    for name, cls in [("battery", BatteryParams), ("building", BuildingParams), ("diesel", DieselParams),
                      ("grid", GridParams), ("hvac", HvacParams), ("pv", PvParams), ("forecast", ForecastSpec),
                      ("price", PriceSpec), ("sensors", SensorSpec)]:
        table = hints[name]
        assert {f.name for f in dataclasses.fields(cls)} <= set(table.__struct_fields__), name
    assert tables


def test_every_shipped_scenario_rebuilds_from_its_self_contained_tables_without_a_file():
    from twin.scenario import scenario_from_dict, self_contained_tables

    for name, _ in list_scenarios():
        sc = load_scenario(name)
        tables = self_contained_tables(sc)
        assert "file" not in tables["building"]
        back = scenario_from_dict(tables, name=name, building_files="none")
        assert back.params == sc.params and back.test_days == sc.test_days and back.outages == sc.outages
        assert back.comfort == sc.comfort and back.sensors == sc.sensors and back.initial == sc.initial


# ---------------------------------------------------------------------------------------------
def _paths(value, prefix=()):
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value[:2]):
            yield from _paths(v, prefix + (i,))


_HOSTILE = [None, True, "no", "30", "", "*", -4, 0, 1.5, -1e308, 1e308, float("inf"), float("nan"), 10**400, 2**64,
            [], [1], [[1, 2]], {}, {"x": 1}, dt.date(2024, 5, 20), dt.datetime(2024, 5, 20, 1, 2), "25:00",
            "2024-13-01", ["a", "b"], {"start": "2024-05-20"}]


def test_mutated_scenario_tables_never_raise_anything_but_scenario_error():
    """The scenario decoder, fuzzed: every table and field of a real scenario set to hostile values, one at a
    time (Hypothesis, derandomised): a Scenario or a ScenarioError, nothing else."""
    import copy

    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from twin.scenario import scenario_from_dict

    base = load_scenario("kolkata-summer").raw
    paths = [p for p in _paths(base) if p]

    @settings(derandomize=True, max_examples=250, deadline=None, suppress_health_check=list(HealthCheck))
    @given(st.sampled_from(paths), st.sampled_from(_HOSTILE + ["__delete__"]))
    def run(path, value):
        doc = copy.deepcopy(base)
        cur = doc
        for p in path[:-1]:
            cur = cur[p]
        if value == "__delete__":
            del cur[path[-1]]
        else:
            cur[path[-1]] = value
        try:
            scenario_from_dict(doc, name="fuzz", building_files="package")
        except ScenarioError as e:
            assert "scenario 'fuzz'" in str(e), str(e)

    run()
