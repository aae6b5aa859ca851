"""Each shipped checkpoint still evaluates to the KPIs recorded beside it (controllers/checkpoints/)."""

import datetime as dt
import json
from pathlib import Path

import pytest
from numpy.testing import assert_allclose

from controllers.base import make_controller
from controllers.drl import CHECKPOINTS
from twin.kpi import compute_kpis
from twin.scenario import load_scenario
from twin.sim import simulate

FOLDERS = sorted(p.parent for p in CHECKPOINTS.glob("*/*/kpis.json"))


def _mpc_available() -> bool:
    try:
        import controllers.mpc  # noqa: F401
    except ModuleNotFoundError:
        return False
    return True


def test_default_and_outage_scenarios_ship_the_four_agents():
    for scenario in ("kolkata-summer", "kolkata-outage"):
        names = {p.name for p in FOLDERS if p.parent.name == scenario}
        assert {"ddpg", "td3", "combo", "combo-priced"} <= names, (scenario, names)


@pytest.mark.parametrize("folder", FOLDERS, ids=[f"{p.parent.name}/{p.name}" for p in FOLDERS])
def test_shipped_checkpoint_is_the_one_its_record_describes(folder: Path):
    """kpis.json records the SHA-256 of actor.pt (what a retraining with the same seed reproduces), the
    scenario's validation and test days it was evaluated on, and the training's selection."""
    import hashlib

    rec = json.loads((folder / "kpis.json").read_text())
    assert rec["actor_sha256"] == hashlib.sha256((folder / "actor.pt").read_bytes()).hexdigest()
    sc = load_scenario(rec["scenario"])
    assert rec["validation"]["dates"] == [d.isoformat() for d in sc.validation_days]
    assert rec["test"]["dates"] == [d.isoformat() for d in sc.test_days]
    cfg = json.loads((folder / "config.json").read_text())
    if cfg["hyperparameters"].get("seasons"):  # selected over the family around each season, on its own days
        from controllers.runs import validation_buildings

        hp = cfg["hyperparameters"]
        now = {b.name: [d.isoformat() for d in b.validation_days]
               for b in validation_buildings(sc, hp["buildings"], hp["seasons"])}
        # a day that moved from a season's training days to its validation days after the training is named
        added = rec["training"].get("validation_days_added_since", {})
        assert {b: sorted(set(d) | set(added.get(b, []))) for b, d in rec["training"]["validation_dates"].items()} \
            == {b: sorted(d) for b, d in now.items()}
    else:
        # selected on the scenario's validation days; or, for an actor trained before days moved from its
        # training days to validation, on the others, with the moved days named (its score there is in-sample)
        selected_on, now = rec["training"]["validation_dates"], rec["validation"]["dates"]
        moved = sorted(set(now) - set(selected_on))
        assert selected_on in ([], now) or (set(selected_on) < set(now)
                                            and rec["validation"].get("in_training") == moved), (selected_on, now)
    assert cfg["state_version"] == 5 and cfg["hyperparameters"]["scenario"] == rec["scenario"]


@pytest.mark.parametrize("folder", FOLDERS, ids=[f"{p.parent.name}/{p.name}" for p in FOLDERS])
def test_shipped_checkpoint_reproduces_its_recorded_kpis(folder: Path):
    rec = json.loads((folder / "kpis.json").read_text())
    if rec["agent"].startswith("combo") and not _mpc_available():
        pytest.skip("combo needs controllers.mpc (the eMPC)")
    sc = load_scenario(rec["scenario"])
    dates = [dt.date.fromisoformat(d) for d in rec["check"]["dates"]]
    ctrl = make_controller(rec["agent"], checkpoint=str(folder))
    kpis = compute_kpis(simulate(sc, ctrl, dates=dates, seed=rec["seed"]))
    for name in rec["checked_kpis"]:
        assert_allclose(kpis[name], rec["check"]["kpis"][name], rtol=1e-6, atol=1e-6, err_msg=name)


def test_shipped_checkpoints_load_by_name():
    for agent in ("ddpg", "td3"):
        ctrl = make_controller(agent)
        ctrl.reset(load_scenario("kolkata-summer"), 0)
        assert ctrl.actor is not None
