"""The MPC's solver option: any QP plugin of CasADi listed in ``controllers.mpc.QP_SOLVERS`` (PIQP stays the
default), from the registry's ``--solver`` flag to a real solve."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.launcher import _controller_argv
from controllers.mpc import QP_SOLVERS, IntegratedMpc
from controllers.registry import CONTROLLERS, OPTIONS, make_controller
from twin.sim import Simulator, run_dates


def test_the_default_solver_is_still_piqp():
    assert IntegratedMpc().solver == "piqp"
    assert make_controller("empc").solver == "piqp"


def test_solver_is_a_command_line_option_of_the_mpc_family():
    assert OPTIONS["solver"].flag == "solver"
    assert {n for n, e in CONTROLLERS.items() if "solver" in e.options} == {"mpc", "empc", "empc-priced"}
    assert _controller_argv({"solver": "osqp"}) == ["--solver", "osqp"]
    assert make_controller("mpc", solver="osqp").solver == "osqp"


def test_an_unknown_solver_is_refused_by_name():
    with pytest.raises(ValueError, match="solver must be one of .*got 'gurobi'"):
        IntegratedMpc(solver="gurobi")


def test_a_solver_that_cannot_take_the_problem_says_so(summer):
    ctrl = IntegratedMpc(horizon=12, solver="hpipm")
    with pytest.raises(ValueError, match="solver 'hpipm' cannot solve this problem"):
        ctrl.reset(summer, 0)


def test_osqp_finds_the_plan_piqp_finds(summer):
    assert "osqp" in QP_SOLVERS
    sim = Simulator(summer, run_dates(summer, 1))
    obs, fc = sim.observe(), sim.forecast(12)
    moves = {}
    for solver in ("piqp", "osqp"):
        ctrl = IntegratedMpc(horizon=12, solver=solver)
        ctrl.reset(summer, 0)
        sp = ctrl.act(obs, fc)
        assert ctrl.fallbacks == 0, solver
        moves[solver] = sp
    np.testing.assert_allclose(moves["osqp"].flow_kg_s, moves["piqp"].flow_kg_s, atol=2e-3)
    assert moves["osqp"].battery_kw == pytest.approx(moves["piqp"].battery_kw, abs=0.05)
