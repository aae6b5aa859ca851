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
    ("[battery]\ncapacty_kwh = 5.0", r"unknown field\(s\) \['capacty_kwh'\] in \[battery\]"),
    ("[price]\nsource = \"spot\"", r"price.source must be one of .* got 'spot'"),
    ("[price]\nsource = \"flat\"", r"price.flat_rs_per_kwh must be > 0"),
    ("[forecast]\nerror = \"huge\"", r"forecast.error must be one of"),
    ("[days]\ntrain = [\"2024-05-20\"]\ntest = [\"2024-05-20\"]", r"days.train and days.test must be disjoint"),
    ("[days]\ntrain = [\"2024-13-01\"]\ntest = [\"2024-05-20\"]",
     r"days.train must be a date YYYY-MM-DD, got '2024-13-01'"),
    ("[hvac]\nmax_flow_kg_s = [0.1, 0.2]", r"hvac.max_flow_kg_s must be a number or a list of 7 flows"),
    ("[comfort]\noccupied_c = [26.0, 21.0]", r"comfort.occupied_c must be \[lower, upper\]"),
    ("[initial]\nsoc = 0.99", r"initial.soc must be in \[0.05, 0.95\], got 0.99"),
    ("[grid]\noutages = [{ date = \"2024-05-20\", start = \"25:00\", end = \"26:00\" }]",
     r"grid.outages.start must be a clock time 'HH:MM', got '25:00'"),
    ("[building]\nthermal_mass_class = \"granite\"", r"building.thermal_mass_class must be one of"),
    ("[diesel]\nmin_kw = 30.0", r"diesel.min_kw must be <= rated_kw"),
    ("colour = \"blue\"", r"unknown field\(s\) \['colour'\] in the top level"),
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
