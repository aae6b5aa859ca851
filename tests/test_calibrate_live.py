"""A live run on a calibrated model: the estimator and the MPC are given a model file that cotwin calibrate
wrote from a recording (never the plant's parameters), end to end over Zenoh; the shadow-mode diagnostics
are in the recording."""

import pytest

from bridge.calibrate_commands import run_calibrate
from bridge.inspect_rrd import read_recording
from bridge.launcher import RunOptions, run

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]


def test_live_run_with_the_calibrated_model(tmp_path):
    model = tmp_path / "model.toml"
    run_calibrate("recordings/sample-noisy-summer-rule-kalman.rrd", model, validation_days=0)
    rec = tmp_path / "run.rrd"
    result = run(RunOptions(scenario="examples/noisy-summer.toml", controller="mpc", estimator="kalman",
                            model=str(model), record=str(rec), log_dir=str(tmp_path / "logs"), days=1, seed=0))
    assert result["complete"], result
    recording = read_recording(rec)
    prefix = recording.buildings[0]
    # the twin stood in for a plant that publishes no building model: the processes never got one
    tables = recording.config(prefix).tables
    assert not {"building", "hvac", "model"} & set(tables), sorted(tables)
    for role in ("estimator", "controller"):
        diags = recording.messages(f"{prefix}/diagnostics/{role}")
        assert diags, role
        assert diags[-1].data["model"] == f"file:{model.resolve()}", role
    est = [d.data["estimator_diagnostics"] for d in recording.messages(f"{prefix}/diagnostics/estimator")
           if "estimator_diagnostics" in d.data]
    scores = [d["drift_score"] for d in est if d.get("drift_score") is not None]
    assert len(scores) >= 40
    assert all(len(d["shadow_residual_c"]) == 7 for d in est)
    assert 0.2 < scores[-1] < 5.0
