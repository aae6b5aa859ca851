"""Every column a simulate run writes is documented in docs/trajectory.md (name as it is written, a
per-zone column as ``<name>.<zone>``, a controller's diagnostics as ``ctrl_<key>``)."""

import re
from pathlib import Path

import pytest

from controllers.registry import make_controller
from twin.scenario import load_scenario
from twin.sim import simulate

DOC = Path(__file__).resolve().parents[1] / "docs" / "trajectory.md"


def _documented() -> set[str]:
    names = set()
    for row in DOC.read_text().splitlines():
        if row.startswith("| `"):
            first_cell = row.split("|")[1]
            names.update(re.findall(r"`([^`]+)`", first_cell))
    return names


def _undocumented(columns, zone_names, documented) -> list[str]:
    missing = []
    for col in columns:
        name, _, zone = col.rpartition(".")
        key = f"{name}.<zone>" if zone in zone_names and name else col
        if key.startswith("ctrl_empc_") and "ctrl_empc_<key>" in documented:
            key = "ctrl_" + key.removeprefix("ctrl_empc_")
        if key not in documented:
            missing.append(col)
    return missing


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["rule", "mpc", "empc", "combo", "oracle"])
def test_every_trajectory_column_is_documented(controller):
    sc = load_scenario("kolkata-summer")
    tr = simulate(sc, make_controller(controller), days=1)
    assert _undocumented(tr.columns, sc.zone_names, _documented()) == []


def test_a_column_the_docs_do_not_know_is_caught():
    documented = _documented()
    assert _undocumented(["zone_temperature_c.z1", "ctrl_empc_solve_ms"], ("z1",), documented) == []
    assert _undocumented(["zone_mystery_c.z1", "ctrl_guess"], ("z1",), documented) == ["zone_mystery_c.z1",
                                                                                         "ctrl_guess"]
